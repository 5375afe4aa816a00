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
Readers check what the libraries under them report instead of trusting it, and refuse
sizes before they allocate:

- only regular files are opened (a FIFO would block the read for ever);
- a PNG's or TIFF's size is read from its header (the PNG's IHDR chunk, PIL for TIFF)
  and checked against the calibration before the image is decoded;
- a ``.npy`` array's shape is read from its header (memory-mapped) before it is loaded;
- a point cloud's header is parsed here: a binary PLY or PCD shorter than its header
  promises, or one Open3D reads fewer points of than declared, is refused (Open3D only
  prints a warning and hands back points at 0 or garbage); so is a cloud with
  non-finite coordinates, and one whose grid would exceed the calibration or
  `scanner.calibration.MAX_PIXELS`, or most of whose points fall off the grid.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .calibration import MAX_PIXELS, Calibration, CalibrationError
from .files import atomic_output, atomic_path, require_regular_file
from .icon import ICON_SUFFIXES, read_icon, write_icon
from .scan import Scan, ScanError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
TEXT_SUFFIXES = (".csv", ".txt")
ARRAY_SUFFIXES = (".npy",)
CLOUD_SUFFIXES = (".ply", ".pcd")
SCAN_SUFFIXES = IMAGE_SUFFIXES + TEXT_SUFFIXES + ARRAY_SUFFIXES + CLOUD_SUFFIXES + ICON_SUFFIXES

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# A point cloud most of whose points fall off the calibration's grid is in another frame or garbage.
MIN_ON_GRID_FRACTION = 0.5
# Bytes of the PLY/PCD scalar types.
PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
                  "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
# A point-cloud header is at most this long.
CLOUD_HEADER_BYTES = 1 << 16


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
    try:
        require_regular_file(path, "scan")
    except FileNotFoundError:
        raise ScanError(f"{path}: file not found") from None
    except ValueError as exc:
        raise ScanError(str(exc)) from None
    if path.stat().st_size == 0:
        raise ScanError(f"{path}: file is empty")
    if suffix in IMAGE_SUFFIXES:
        shape = image_header_shape(path)
        cal = find_calibration(path, calibration)
        cal.check_image(shape, str(path))  # before decoding: a header may claim gigapixels
        scan = Scan.from_raw(_read_raw_image(path), cal, str(path))
    elif suffix in ICON_SUFFIXES:
        scan = read_icon(path, calibration)
    elif suffix in CLOUD_SUFFIXES:
        scan = _read_cloud(path, _optional_calibration(path, calibration))
    else:
        given = _optional_calibration(path, calibration)
        heights = _read_text_heights(path) if suffix in TEXT_SUFFIXES else _read_npy_heights(path, given)
        infinite = int(np.isinf(heights).sum())
        if infinite:
            raise ScanError(f"{path}: {infinite} height(s) are infinite; a height matrix marks missing data "
                            "with NaN or 0")
        heights[heights == 0] = np.nan
        cal = given or _default_calibration(heights.shape, path)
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
    if suffix in ICON_SUFFIXES:
        return write_icon(scan, path)
    if suffix in IMAGE_SUFFIXES:
        encoded, data = cv2.imencode(suffix, scan.to_raw())
        if not encoded:
            raise ScanError(f"{path}: could not encode the image")
        with atomic_output(path, "wb") as handle:
            handle.write(data.tobytes())
    elif suffix in TEXT_SUFFIXES:
        with atomic_output(path, "wb") as handle:
            np.savetxt(handle, scan.heights, delimiter=",", fmt="%.4f")
    elif suffix in ARRAY_SUFFIXES:
        with atomic_output(path, "wb") as handle:
            np.save(handle, scan.heights)
    elif suffix in CLOUD_SUFFIXES:
        import open3d as o3d

        with atomic_path(path) as temporary:
            if not o3d.io.write_point_cloud(str(temporary), scan.to_pointcloud(), write_ascii=False):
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


def _default_calibration(shape: tuple[int, int], path: Path) -> Calibration:
    """The thesis's calibration with the shape of a matrix read without one."""
    if shape[0] * shape[1] > MAX_PIXELS:
        raise ScanError(f"{path}: {shape[0]} x {shape[1]} pixels is more than the {MAX_PIXELS} binpick reads "
                        "(scanner.calibration.MAX_PIXELS)")
    return Calibration().with_shape(shape)


def image_header_shape(path: str | Path) -> tuple[int, int]:
    """(rows, columns) of a PNG or TIFF from its header alone, without decoding the image.

    A PNG's size is in its IHDR chunk (the first after the signature); a TIFF's is
    read by PIL, which opens lazily.
    """
    path = Path(path)
    with path.open("rb") as handle:
        head = handle.read(24)
    if head[:8] == PNG_SIGNATURE:
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise ScanError(f"{path}: cannot decode the image (corrupt or truncated file)")
        width, height = struct.unpack(">II", head[16:24])
        return (height, width)
    if path.suffix.lower() == ".png":
        raise ScanError(f"{path}: cannot decode the image (corrupt or truncated file)")
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PIL warns of damaged tags that the decoder then refuses
            with Image.open(path) as image:
                width, height = image.size
    except Image.DecompressionBombError as exc:
        raise ScanError(f"{path}: the image header gives a size too large to read ({exc})") from None
    except Exception:  # noqa: BLE001 -- PIL raises many kinds on a damaged header
        raise ScanError(f"{path}: cannot decode the image (corrupt or truncated file)") from None
    return (height, width)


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


def _read_npy_heights(path: Path, calibration: Calibration | None = None) -> np.ndarray:
    """The array of a ``.npy`` file, its shape checked from the header (memory-mapped) before it is read."""
    try:
        heights = np.load(path, allow_pickle=False, mmap_mode="r")
    except (ValueError, OSError, EOFError) as exc:
        raise ScanError(f"{path}: cannot read the .npy array (corrupt or truncated file: {exc})") from None
    if heights.ndim != 2:
        raise ScanError(f"{path}: a height matrix has 2 dimensions, got shape {heights.shape}")
    if heights.size == 0:
        raise ScanError(f"{path}: the height matrix is empty, shape {heights.shape}")
    if not np.issubdtype(heights.dtype, np.number):
        raise ScanError(f"{path}: a height matrix holds numbers, got dtype {heights.dtype}")
    if calibration is not None:
        calibration.check_image(heights.shape, str(path))
    elif heights.size > MAX_PIXELS:
        _default_calibration(heights.shape, path)
    return np.array(heights, dtype=np.float64)


def cloud_header(path: str | Path) -> tuple[int, int | None, int, list[int] | None]:
    """What a PLY or PCD header declares.

    Returns
    -------
    points : int
    body : int or None
        Bytes of the body a binary file promises: for a PLY the vertex element and every
        element before it of fixed-size properties, for a PCD POINTS times its fields'
        sizes. None for ASCII.
    header : int
        Bytes of the header.
    columns : list of int or None
        For an ASCII file whose points come first: the columns of x, y and z in a row.

    Raises `ScanError` for a header that cannot be parsed.
    """
    path = Path(path)
    with path.open("rb") as handle:
        head = handle.read(CLOUD_HEADER_BYTES)
    parse = _ply_header if path.suffix.lower() == ".ply" else _pcd_header
    try:
        return parse(head)
    except (ValueError, KeyError, IndexError, UnicodeDecodeError):
        raise ScanError(f"{path}: not a readable {path.suffix[1:].upper()} point cloud (bad header)") from None


def _ply_header(head: bytes) -> tuple[int, int | None, int]:
    end = head.index(b"end_header")
    length = head.index(b"\n", end) + 1
    lines = head[:length].decode("ascii").splitlines()
    if lines[0].strip() != "ply":
        raise ValueError("not a PLY")
    binary = any(line.split()[:2] == ["format", "binary_little_endian"] or
                 line.split()[:2] == ["format", "binary_big_endian"] for line in lines)
    elements: list[list] = []  # [name, count, bytes per item or None]
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and elements:
            if words[1] == "list":
                elements[-1][2] = None
            elif elements[-1][2] is not None:
                elements[-1][2] += PLY_TYPE_BYTES[words[1]]
    vertex = next(i for i, e in enumerate(elements) if e[0] == "vertex")
    body = None
    if binary and all(e[2] is not None for e in elements[:vertex + 1]):
        body = sum(e[1] * e[2] for e in elements[:vertex + 1])
    columns = None
    if not binary and vertex == 0:
        names = []
        for line in lines[lines.index(next(x for x in lines if x.split()[:2] == ["element", "vertex"])) + 1:]:
            words = line.split()
            if words[:1] != ["property"]:
                break
            names.append(words[-1])
        columns = [names.index(axis) for axis in ("x", "y", "z")]
    return elements[vertex][1], body, length, columns


def _pcd_header(head: bytes) -> tuple[int, int | None, int]:
    fields: dict[str, list[str]] = {}
    offset = 0
    for raw in head.split(b"\n"):
        offset += len(raw) + 1
        line = raw.decode("ascii").strip()
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            break
    if "DATA" not in fields:
        raise ValueError("no DATA line")
    points = int(fields["POINTS"][0]) if "POINTS" in fields else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
    sizes = [int(v) for v in fields["SIZE"]]
    counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    body = columns = None
    if fields["DATA"][0].lower() == "binary":
        body = points * sum(size * count for size, count in zip(sizes, counts))
    elif fields["DATA"][0].lower() == "ascii":
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
        names = list(fields["FIELDS"])
        columns = [int(starts[names.index(axis)]) for axis in ("x", "y", "z")]
    return points, body, offset, columns


def _read_cloud_points(path: Path) -> np.ndarray:
    """The (N, 3) points of a PLY or PCD, refused unless Open3D read every point the header declares."""
    import open3d as o3d

    declared, body, header, columns = cloud_header(path)
    if declared == 0:
        raise ScanError(f"{path}: the point cloud is empty or could not be read")
    size = path.stat().st_size
    if body is not None and size < header + body:
        raise ScanError(f"{path}: the point cloud is truncated: its header declares {declared} points in "
                        f"{header + body} bytes, the file has {size}")
    if columns is not None:  # ASCII: parsed here, since Open3D hands back uninitialized memory for text it cannot read
        points = _read_ascii_points(path, header, declared, columns)
    else:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
        points = np.asarray(cloud.points)
    if len(points) != declared:
        raise ScanError(f"{path}: the point cloud could not be read: {len(points)} of the {declared} points "
                        "its header declares (corrupt or truncated file)")
    bad = int((~np.all(np.isfinite(points), axis=1)).sum())
    if bad:
        raise ScanError(f"{path}: {bad} of the {declared} points have non-finite coordinates (NaN or infinity); "
                        "corrupt file, or remove them before")
    return points


def _read_ascii_points(path: Path, header: int, declared: int, columns: list[int]) -> np.ndarray:
    """The x, y, z columns of the first `declared` rows after an ASCII header."""
    with path.open("rb") as handle:
        handle.seek(header)
        try:
            table = np.loadtxt(handle, dtype=np.float64, max_rows=declared, ndmin=2, usecols=columns)
        except (ValueError, IndexError) as exc:
            raise ScanError(f"{path}: the point cloud's rows are not numbers ({' '.join(str(exc).split())[:80]})") \
                from None
    if len(table) != declared:
        raise ScanError(f"{path}: the point cloud is truncated: its header declares {declared} points, "
                        f"the file has {len(table)}")
    return table


def _read_cloud(path: Path, calibration: Calibration | None) -> Scan:
    """Resample a point cloud onto the pixel grid: the highest point per pixel.

    Without a calibration the grid is the thesis's pitch over the cloud's extent from
    the origin, refused before it is allocated if it would exceed `MAX_PIXELS`.
    """
    points = _read_cloud_points(path)
    if calibration is None:
        base = Calibration()
        cols = int(np.floor(max(points[:, 0].max(), 0.0) / base.x_pitch_mm + 0.5)) + 1
        rows = int(np.floor(max(points[:, 1].max(), 0.0) / base.y_pitch_mm + 0.5)) + 1
        if rows * cols > MAX_PIXELS:
            raise ScanError(f"{path}: the cloud reaches x = {points[:, 0].max():.6g}, y = {points[:, 1].max():.6g} mm: "
                            f"a grid of {rows} x {cols} pixels at the thesis's pitch, more than the {MAX_PIXELS} "
                            "binpick reads; give the scanner's calibration (--calibration) or crop the cloud")
        calibration = base.with_shape((rows, cols))
    c = np.floor(points[:, 0] / calibration.x_pitch_mm + 0.5)
    r = np.floor(points[:, 1] / calibration.y_pitch_mm + 0.5)
    rows, cols = calibration.shape
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    if not inside.any():
        raise ScanError(f"{path}: no point lies on the calibration's {rows} x {cols} pixel grid "
                        "(the scanner frame has its origin at pixel (0, 0))")
    if inside.mean() < MIN_ON_GRID_FRACTION:
        raise ScanError(f"{path}: only {int(inside.sum())} of {len(points)} points lie on the calibration's "
                        f"{rows} x {cols} pixel grid (another frame, or a corrupt file)")
    heights = np.full((rows, cols), -np.inf)
    np.maximum.at(heights, (r[inside].astype(np.int64), c[inside].astype(np.int64)), points[inside, 2])
    heights[np.isinf(heights)] = np.nan
    return Scan(heights, calibration, str(path))
