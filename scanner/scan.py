"""A range image with its calibration, and its conversion to metric 3D points.

DESIGN.md fixes the mapping: pixel (row r, col c) with raw value v != 0 is the point

    x = c * x_resolution_mm,  y = r * pulses_per_profile / pulses_per_mm,
    z = v * z_scale_mm + z_offset_mm,

in the scanner frame (x along the laser line, y along the motion, z up). A `Scan`
keeps the heights already in mm (NaN = missing), so that every reader, the
simulator and the registration share one representation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .calibration import Calibration

RAW_MAX = 65535  # 16-bit range; raw 0 means missing data


class ScanError(ValueError):
    """A range image that cannot be read or used; the message names the file."""


@dataclass
class Scan:
    """Heights in mm on the scanner's pixel grid.

    Attributes
    ----------
    heights : (H, W) float64 ndarray
        Height above the reference plane in mm; NaN where the scanner has no data.
    calibration : Calibration
        Pixel pitch and height scale; its shape equals ``heights.shape``.
    source : str
        Where the scan came from (a path, or a short description), used in messages.
    intensity : (H, W) ndarray or None
        The laser line's intensity (reflectance) per pixel where the sensor gives one
        (an iCon frame's Intensity or Scatter), for overlays; None otherwise.
    profile_gaps : list of (int, int)
        Profiles the scanner dropped (overtrig): (row, number of missing profiles) for
        each gap, as the reader found them; empty when none were dropped or the format
        cannot tell.
    """

    heights: np.ndarray
    calibration: Calibration = field(default_factory=Calibration)
    source: str = "<array>"
    intensity: np.ndarray | None = None
    profile_gaps: list[tuple[int, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        heights = np.asarray(self.heights, dtype=np.float64)
        if heights.ndim != 2 or heights.size == 0:
            raise ScanError(f"{self.source}: a range image is a non-empty 2-D array, got shape {heights.shape}")
        heights = np.where(np.isfinite(heights), heights, np.nan)
        self.heights = heights
        self.calibration.check_image(heights.shape, self.source)
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity)
            if self.intensity.shape != heights.shape:
                raise ScanError(f"{self.source}: intensity image of shape {self.intensity.shape} does not match "
                                f"the range image's {heights.shape}")
        self.profile_gaps = [(int(row), int(count)) for row, count in self.profile_gaps]

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: where the scanner measured a height."""
        return np.isfinite(self.heights)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    # -- raw 16-bit values -------------------------------------------------------
    @classmethod
    def from_raw(cls, raw: np.ndarray, calibration: Calibration, source: str = "<array>") -> "Scan":
        """Scan from raw 16-bit range values (0 = missing)."""
        return cls(raw_to_heights(raw, calibration), calibration, source)

    def to_raw(self) -> np.ndarray:
        """Raw 16-bit range values (0 = missing) of this scan."""
        return heights_to_raw(self.heights, self.calibration, self.source)

    # -- metric points ---------------------------------------------------------------
    def to_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Organized points: an (H, W, 3) array in mm and the (H, W) validity mask."""
        return organized_points(self.heights, self.calibration), self.valid

    def to_points(self) -> np.ndarray:
        """The valid points as an (N, 3) array in mm, in row-major pixel order."""
        grid, valid = self.to_grid()
        return grid[valid]

    def to_pointcloud(self):
        """Open3D point cloud of the valid points, with normals estimated from the grid."""
        import open3d as o3d

        grid, valid = self.to_grid()
        normals = grid_normals(self.heights, self.calibration)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(grid[valid]))
        cloud.normals = o3d.utility.Vector3dVector(normals[valid])
        return cloud


def raw_to_heights(raw: np.ndarray, calibration: Calibration) -> np.ndarray:
    """Heights in mm from raw range values; raw 0 becomes NaN (missing)."""
    raw = np.asarray(raw)
    heights = raw.astype(np.float64) * calibration.z_scale_mm + calibration.z_offset_mm
    heights[raw == 0] = np.nan
    return heights


def heights_to_raw(heights: np.ndarray, calibration: Calibration, source: str = "<array>") -> np.ndarray:
    """Raw 16-bit range values from heights in mm; NaN becomes 0.

    Raises `ScanError` if a height does not fit in the range 1..65535 of the calibration.
    """
    heights = np.asarray(heights, dtype=np.float64)
    valid = np.isfinite(heights)
    raw = np.zeros(heights.shape, dtype=np.uint16)
    values = np.rint((heights[valid] - calibration.z_offset_mm) / calibration.z_scale_mm)
    if values.size and (values.min() < 1 or values.max() > RAW_MAX):
        lo = calibration.z_offset_mm + calibration.z_scale_mm
        raise ScanError(
            f"{source}: heights {np.nanmin(heights):.3f}..{np.nanmax(heights):.3f} mm do not fit the 16-bit range "
            f"{lo:.3f}..{calibration.z_max_mm:.3f} mm of z_scale_mm={calibration.z_scale_mm}, "
            f"z_offset_mm={calibration.z_offset_mm}")
    raw[valid] = values.astype(np.uint16)
    return raw


def pixel_coordinates(shape: tuple[int, int], calibration: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """x and y in mm of every pixel of an image of `shape`, as two (H, W) arrays."""
    rows, cols = shape
    x = np.arange(cols) * calibration.x_pitch_mm
    y = np.arange(rows) * calibration.y_pitch_mm
    return np.meshgrid(x, y)


def organized_points(heights: np.ndarray, calibration: Calibration) -> np.ndarray:
    """(H, W, 3) metric points of a height map; missing pixels have z = NaN."""
    x, y = pixel_coordinates(heights.shape, calibration)
    return np.stack([x, y, heights], axis=-1)


def grid_normals(heights: np.ndarray, calibration: Calibration) -> np.ndarray:
    """Unit surface normals (H, W, 3), pointing up (+z), from height differences on the grid.

    Central differences where both neighbours are valid, one-sided where only one is;
    where neither is, the slope along that axis is taken as zero.
    """
    dzdx = _slope(heights, axis=1, pitch=calibration.x_pitch_mm)
    dzdy = _slope(heights, axis=0, pitch=calibration.y_pitch_mm)
    normals = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
    return normals / np.linalg.norm(normals, axis=-1, keepdims=True)


def _slope(heights: np.ndarray, axis: int, pitch: float) -> np.ndarray:
    """Height derivative along one image axis, tolerant of missing neighbours."""
    z = np.moveaxis(heights, axis, 0)
    prev = np.full_like(z, np.nan)
    nxt = np.full_like(z, np.nan)
    prev[1:] = z[:-1]
    nxt[:-1] = z[1:]
    central = (nxt - prev) / (2 * pitch)
    forward = (nxt - z) / pitch
    backward = (z - prev) / pitch
    slope = np.where(np.isfinite(central), central, np.where(np.isfinite(forward), forward, backward))
    slope = np.where(np.isfinite(slope), slope, 0.0)
    return np.moveaxis(slope, 0, axis)
