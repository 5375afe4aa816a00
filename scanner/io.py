"""Reading and writing range images and point clouds.

Formats (DESIGN.md, "Scan on disk"):

- 16-bit PNG or TIFF of raw range values, 0 = missing, with the calibration JSON
  beside it (``NAME.png`` + ``NAME.json``) or given explicitly;
- CSV/TXT height matrices in mm, as a Matlab export writes them (NaN or 0 = missing);
- ``.npy`` height arrays in mm (NaN or 0 = missing);
- PLY/PCD point clouds from other sensors, resampled onto the calibration's grid
  (the highest point per pixel);
- SICK's iCon frames (``NAME.xml`` + ``NAME.dat``, Ranger3 / Ruler3000 / RangerE), whose
  calibration comes from the XML's traits and the encoder marks (`scanner.icon`).

Every failure raises `ScanError` (or `CalibrationError`) with the file and the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .calibration import Calibration, CalibrationError
from .icon import ICON_SUFFIXES, read_icon, write_icon
from .scan import Scan, ScanError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
TEXT_SUFFIXES = (".csv", ".txt")
ARRAY_SUFFIXES = (".npy",)
CLOUD_SUFFIXES = (".ply", ".pcd")
SCAN_SUFFIXES = IMAGE_SUFFIXES + TEXT_SUFFIXES + ARRAY_SUFFIXES + CLOUD_SUFFIXES + ICON_SUFFIXES


def calibration_path(scan_path: str | Path) -> Path:
    """The calibration JSON that belongs beside a scan file (``NAME.json``)."""
    return Path(scan_path).with_suffix(".json")


def find_calibration(scan_path: str | Path, calibration: Calibration | str | Path | None) -> Calibration:
    """The calibration to use for `scan_path`: the one given, or the JSON beside the scan."""
    if isinstance(calibration, Calibration):
        return calibration
    if calibration is not None:
        return Calibration.load(calibration)
    beside = calibration_path(scan_path)
    if not beside.exists():
        raise CalibrationError(
            f"{scan_path}: no calibration; expected {beside.name} beside the scan or an explicit calibration")
    return Calibration.load(beside)


def read_scan(path: str | Path, calibration: Calibration | str | Path | None = None) -> Scan:
    """Read a range image or point cloud as a `Scan`.

    Parameters
    ----------
    path : str or Path
        A ``.png``/``.tif(f)`` range image, a ``.csv``/``.txt``/``.npy`` height matrix
        in mm, a ``.ply``/``.pcd`` point cloud, or an iCon frame's ``.xml`` (or ``.dat``).
    calibration : Calibration, path or None
        The scanner calibration; by default the JSON file beside the scan. For
        height matrices and point clouds without one, the thesis's calibration is
        used with the matrix's shape. An iCon frame carries its own; a calibration
        given only fills in what the frame does not say.

    Returns
    -------
    Scan

    Raises
    ------
    ScanError
        For a missing, corrupt, truncated, empty or all-missing file, or one of the
        wrong kind (bit depth, dimensions).
    CalibrationError
        For a bad or missing calibration, or one that disagrees with the image.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise ScanError(f"{path}: unknown scan format {suffix or '(no suffix)'!r}; "
                        f"expected one of {', '.join(SCAN_SUFFIXES)}")
    if not path.is_file():
        raise ScanError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise ScanError(f"{path}: file is empty")
    if suffix in IMAGE_SUFFIXES:
        scan = Scan.from_raw(_read_raw_image(path), find_calibration(path, calibration), str(path))
    elif suffix in ICON_SUFFIXES:
        scan = read_icon(path, calibration)
    elif suffix in CLOUD_SUFFIXES:
        scan = _read_cloud(path, _optional_calibration(path, calibration))
    else:
        heights = _read_text_heights(path) if suffix in TEXT_SUFFIXES else _read_npy_heights(path)
        heights[heights == 0] = np.nan
        cal = _optional_calibration(path, calibration) or Calibration().with_shape(heights.shape)
        scan = Scan(heights, cal, str(path))
    if not scan.valid.any():
        raise ScanError(f"{path}: the scan has no valid pixels (every value is missing)")
    return scan


def write_scan(scan: Scan, path: str | Path, write_calibration: bool = True) -> Path:
    """Write a scan; the format follows the suffix, as `read_scan` reads it.

    ``.png``/``.tif`` store raw 16-bit values, ``.csv``/``.txt``/``.npy`` heights in mm
    with NaN for missing, ``.ply``/``.pcd`` the valid points, ``.xml``/``.dat`` an iCon
    frame (both files; the calibration is in its traits and marks, and the path of the
    ``.xml`` is returned). With `write_calibration`, the calibration JSON is written
    beside the file (not for iCon).
    """
    import cv2

    path = Path(path)
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix in ICON_SUFFIXES:
        return write_icon(scan, path)
    if suffix in IMAGE_SUFFIXES:
        if not cv2.imwrite(str(path), scan.to_raw()):
            raise ScanError(f"{path}: could not write the image")
    elif suffix in TEXT_SUFFIXES:
        np.savetxt(path, scan.heights, delimiter=",", fmt="%.4f")
    elif suffix in ARRAY_SUFFIXES:
        np.save(path, scan.heights)
    elif suffix in CLOUD_SUFFIXES:
        import open3d as o3d

        if not o3d.io.write_point_cloud(str(path), scan.to_pointcloud(), write_ascii=False):
            raise ScanError(f"{path}: could not write the point cloud")
    else:
        raise ScanError(f"{path}: unknown scan format {suffix!r}; expected one of {', '.join(SCAN_SUFFIXES)}")
    if write_calibration:
        scan.calibration.save(calibration_path(path))
    return path


def _optional_calibration(path: Path, calibration: Calibration | str | Path | None) -> Calibration | None:
    if calibration is None and not calibration_path(path).exists():
        return None
    return find_calibration(path, calibration)


def _read_raw_image(path: Path) -> np.ndarray:
    import cv2

    raw = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ScanError(f"{path}: cannot decode the image (corrupt or truncated file)")
    if raw.ndim != 2:
        raise ScanError(f"{path}: a range image has one channel, got {raw.shape[2]} channels")
    if raw.dtype != np.uint16:
        bits = raw.dtype.itemsize * 8
        raise ScanError(f"{path}: wrong bit depth: {bits}-bit {raw.dtype} image, a range image is 16-bit unsigned")
    return raw


def _read_text_heights(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ScanError(f"{path}: not a text height matrix (binary content)") from None
    lines = [line for line in text.splitlines() if line.strip()]
    if not lines:
        raise ScanError(f"{path}: file holds no numbers")
    delimiter = next((d for d in (",", ";", "\t") if d in lines[0]), None)
    rows = []
    for number, line in enumerate(lines, start=1):
        fields = line.split(delimiter) if delimiter else line.split()
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise ScanError(f"{path}: line {number} is not a row of numbers: {line[:60]!r}") from None
        if len(rows[-1]) != len(rows[0]):
            raise ScanError(f"{path}: line {number} has {len(rows[-1])} values, line 1 has {len(rows[0])} "
                            "(truncated or ragged matrix)")
    return np.array(rows, dtype=np.float64)


def _read_npy_heights(path: Path) -> np.ndarray:
    try:
        heights = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ScanError(f"{path}: cannot read the .npy array (corrupt or truncated file: {exc})") from None
    if heights.ndim != 2:
        raise ScanError(f"{path}: a height matrix has 2 dimensions, got shape {heights.shape}")
    if heights.size == 0:
        raise ScanError(f"{path}: the height matrix is empty, shape {heights.shape}")
    if not np.issubdtype(heights.dtype, np.number):
        raise ScanError(f"{path}: a height matrix holds numbers, got dtype {heights.dtype}")
    return heights.astype(np.float64)


def _read_cloud(path: Path, calibration: Calibration | None) -> Scan:
    """Resample a point cloud onto the pixel grid: the highest point per pixel."""
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points)
    if points.size == 0:
        raise ScanError(f"{path}: the point cloud is empty or could not be read")
    points = points[np.all(np.isfinite(points), axis=1)]
    if points.size == 0:
        raise ScanError(f"{path}: the point cloud has no finite points")
    if calibration is None:
        base = Calibration()
        cols = int(np.floor(points[:, 0].max() / base.x_pitch_mm + 0.5)) + 1
        rows = int(np.floor(points[:, 1].max() / base.y_pitch_mm + 0.5)) + 1
        calibration = base.with_shape((max(rows, 1), max(cols, 1)))
    c = np.floor(points[:, 0] / calibration.x_pitch_mm + 0.5).astype(np.int64)
    r = np.floor(points[:, 1] / calibration.y_pitch_mm + 0.5).astype(np.int64)
    rows, cols = calibration.shape
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    if not inside.any():
        raise ScanError(f"{path}: no point lies on the calibration's {rows} x {cols} pixel grid "
                        "(the scanner frame has its origin at pixel (0, 0))")
    heights = np.full((rows, cols), -np.inf)
    np.maximum.at(heights, (r[inside], c[inside]), points[inside, 2])
    heights[np.isinf(heights)] = np.nan
    return Scan(heights, calibration, str(path))
