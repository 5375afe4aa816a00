"""The virtual IVC-3D: a laser-triangulation model on a real raycaster.

At every profile (image row) a laser sheet goes straight down (-z) through the
scanner frame's plane y = y_row; a camera beside the laser, displaced along y,
watches the line under the triangulation angle. The sensor reports, per column, the
height of the surface on the vertical line x = x_col (its calibrated, rectified
output), but only where

1. the laser reaches that point (with a fan laser of finite stand-off, tall parts
   cast laser shadows sideways along x), and
2. the camera sees it (parts hide the laser line from the camera on the side away
   from it: camera occlusion, the IVC-3D's typical "shadow"), and
3. enough light comes back: faces steep to the laser or the camera drop out.

What is measured gets Gaussian range noise and is quantized to 16 bit through the
calibration; a few specular spikes far above the surface are added (thesis Fig. 20).
Everything is raycast by Open3D's `RaycastingScene` (Embree).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .calibration import Calibration
from .scan import RAW_MAX, Scan, pixel_coordinates

# Rays start this far above the highest vertex of the scene.
RAY_START_MARGIN_MM = 10.0
# Occlusion rays start this far off the surface so that they do not hit their own face.
SURFACE_EPSILON_MM = 1e-3


@dataclass(frozen=True)
class IVC3DConfig:
    """Optics and imperfections of the virtual IVC-3D.

    Attributes
    ----------
    triangulation_angle_deg : float
        Angle between the laser (vertical) and the camera's line of sight, in the y-z plane.
    camera_side : int
        +1 if the camera sits toward +y of the laser sheet, -1 toward -y.
    laser_standoff_mm : float or None
        Height of the laser's fan origin above the reference plane, over the middle
        of the line; None for a parallel sheet (no laser shadow).
    camera_standoff_mm : float or None
        Height of the camera's centre; None for a distant (orthographic) camera.
    noise_sigma_mm : float
        Standard deviation of the Gaussian range noise.
    dropout_start_deg, dropout_full_deg : float
        Incidence angle (from the surface normal, to the laser or to the camera,
        whichever is larger) where dropouts start, and where no point survives;
        the dropout probability rises linearly in between.
    spike_count : tuple of int
        Least and most number of specular spikes per scan.
    spike_area_px : tuple of int
        Least and most pixels of one spike (under the thesis's 100).
    spike_height_mm : tuple of float
        Least and most height of a spike above the surface under it.
    spike_roughness_mm : float
        Standard deviation of the heights within one spike.
    """

    triangulation_angle_deg: float = 30.0
    camera_side: int = 1
    laser_standoff_mm: float | None = None
    camera_standoff_mm: float | None = None
    noise_sigma_mm: float = 0.05
    dropout_start_deg: float = 70.0
    dropout_full_deg: float = 85.0
    spike_count: tuple[int, int] = (1, 3)
    spike_area_px: tuple[int, int] = (4, 60)
    spike_height_mm: tuple[float, float] = (15.0, 60.0)
    spike_roughness_mm: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.triangulation_angle_deg < 90:
            raise ValueError(f"triangulation_angle_deg must lie in (0, 90), got {self.triangulation_angle_deg}")
        if self.camera_side not in (1, -1):
            raise ValueError(f"camera_side must be +1 or -1, got {self.camera_side}")
        if self.noise_sigma_mm < 0:
            raise ValueError(f"noise_sigma_mm must be >= 0, got {self.noise_sigma_mm}")
        if not 0 <= self.dropout_start_deg <= self.dropout_full_deg <= 90:
            raise ValueError("need 0 <= dropout_start_deg <= dropout_full_deg <= 90, got "
                             f"{self.dropout_start_deg}, {self.dropout_full_deg}")
        if max(self.spike_area_px) > 0 and min(self.spike_area_px) < 1:
            raise ValueError(f"spike_area_px must be positive, got {self.spike_area_px}")

    def noise_free(self) -> "IVC3DConfig":
        """The same optics without noise, random dropouts or spikes; shadows and occlusion stay."""
        return dataclasses.replace(self, noise_sigma_mm=0.0, dropout_start_deg=90.0, dropout_full_deg=90.0,
                                   spike_count=(0, 0))


@dataclass
class VirtualScan:
    """A simulated scan and what the simulator knows about it.

    Attributes
    ----------
    scan : Scan
        What the sensor reports (heights quantized through the calibration).
    surface : (H, W) ndarray
        Noise-free height of the topmost surface on each pixel's vertical line (NaN: nothing there).
    hit_id : (H, W) ndarray of int
        Index of the mesh that surface belongs to; -1 where there is none.
    measured : (H, W) ndarray of bool
        Where the sensor returned the surface (lit, seen and not dropped out).
    laser_shadow, camera_occlusion, dropout, spikes : (H, W) ndarray of bool
        Why a pixel is missing, or where a spike replaced it.
    """

    scan: Scan
    surface: np.ndarray
    hit_id: np.ndarray
    measured: np.ndarray
    laser_shadow: np.ndarray
    camera_occlusion: np.ndarray
    dropout: np.ndarray
    spikes: np.ndarray


class VirtualIVC3D:
    """Scans a scene of triangle meshes the way a laser-triangulation sensor does.

    Parameters
    ----------
    calibration : Calibration
        Pixel grid and height quantization of the scans.
    config : IVC3DConfig, optional
    """

    def __init__(self, calibration: Calibration | None = None, config: IVC3DConfig | None = None):
        self.calibration = calibration or Calibration()
        self.config = config or IVC3DConfig()

    def scan(self, meshes, rng: np.random.Generator | int | None = 0, source: str = "<virtual IVC-3D>") -> VirtualScan:
        """Scan a scene.

        Parameters
        ----------
        meshes : sequence of trimesh.Trimesh
            The scene in the scanner frame (mm); their order gives `VirtualScan.hit_id`.
        rng : numpy Generator or seed
            Source of the noise, dropouts and spikes.
        source : str
            Name given to the scan in messages.

        Returns
        -------
        VirtualScan
        """
        rng = np.random.default_rng(rng)
        scene = raycasting_scene(meshes)
        top = max(float(np.max(m.vertices[:, 2])) for m in meshes) + RAY_START_MARGIN_MM
        x, y = pixel_coordinates(self.calibration.shape, self.calibration)
        surface, hit_id, normals = cast_down(scene, x, y, top)
        hit = hit_id >= 0
        points = np.stack([x, y, surface], axis=-1)[hit]
        n = normals[hit]

        to_laser = self._laser_directions(points)
        to_camera = self._camera_directions(points)
        laser_shadow = np.zeros(hit.shape, bool)
        camera_occlusion = np.zeros(hit.shape, bool)
        laser_shadow[hit] = occluded(scene, points, n, to_laser, self._laser_distance(points))
        camera_occlusion[hit] = occluded(scene, points, n, to_camera, self._camera_distance(points))

        incidence = np.maximum(_angle_deg(n, to_laser), _angle_deg(n, to_camera))
        dropout = np.zeros(hit.shape, bool)
        dropout[hit] = rng.random(incidence.shape) < _dropout_probability(incidence, self.config)

        measured = hit & ~laser_shadow & ~camera_occlusion & ~dropout
        heights = np.where(measured, surface, np.nan)
        if self.config.noise_sigma_mm > 0:
            heights = heights + rng.normal(0.0, self.config.noise_sigma_mm, heights.shape)
        spikes = add_spikes(heights, measured, self.config, rng)
        heights = quantize(heights, self.calibration)
        return VirtualScan(Scan(heights, self.calibration, source), surface, hit_id, measured,
                           laser_shadow, camera_occlusion, dropout, spikes)

    # -- geometry of the sensor ------------------------------------------------------
    def _line_middle_x(self) -> float:
        return 0.5 * (self.calibration.width_px - 1) * self.calibration.x_pitch_mm

    def _laser_directions(self, points: np.ndarray) -> np.ndarray:
        if self.config.laser_standoff_mm is None:
            return np.tile([0.0, 0.0, 1.0], (len(points), 1))
        origin = np.column_stack([np.full(len(points), self._line_middle_x()), points[:, 1],
                                  np.full(len(points), self.config.laser_standoff_mm)])
        return _unit(origin - points)

    def _laser_distance(self, points: np.ndarray) -> np.ndarray | float:
        if self.config.laser_standoff_mm is None:
            return np.inf
        origin = np.column_stack([np.full(len(points), self._line_middle_x()), points[:, 1],
                                  np.full(len(points), self.config.laser_standoff_mm)])
        return np.linalg.norm(origin - points, axis=1)

    def _camera_origin(self, points: np.ndarray) -> np.ndarray:
        h = self.config.camera_standoff_mm
        baseline = h * math.tan(math.radians(self.config.triangulation_angle_deg))
        return np.column_stack([np.full(len(points), self._line_middle_x()),
                                points[:, 1] + self.config.camera_side * baseline, np.full(len(points), h)])

    def _camera_directions(self, points: np.ndarray) -> np.ndarray:
        if self.config.camera_standoff_mm is None:
            a = math.radians(self.config.triangulation_angle_deg)
            return np.tile([0.0, self.config.camera_side * math.sin(a), math.cos(a)], (len(points), 1))
        return _unit(self._camera_origin(points) - points)

    def _camera_distance(self, points: np.ndarray) -> np.ndarray | float:
        if self.config.camera_standoff_mm is None:
            return np.inf
        return np.linalg.norm(self._camera_origin(points) - points, axis=1)


def raycasting_scene(meshes):
    """An Open3D `RaycastingScene` holding `meshes`, geometry id i for the i-th mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    return scene


def cast_down(scene, x: np.ndarray, y: np.ndarray, start_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast vertical rays down from `start_z` through the (x, y) grid.

    Returns
    -------
    heights : ndarray
        Height of the first surface hit; NaN where none is.
    ids : ndarray of int
        Geometry id of the hit; -1 where none is.
    normals : ndarray
        Unit normal of the face hit, (..., 3).
    """
    import open3d as o3d

    shape = x.shape
    rays = np.zeros(shape + (6,), dtype=np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 5] = x, y, start_z, -1.0
    result = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    t_hit = result["t_hit"].numpy().reshape(shape).astype(np.float64)
    ids = result["geometry_ids"].numpy().reshape(shape).astype(np.int64)
    hit = np.isfinite(t_hit)
    ids[~hit] = -1
    heights = np.where(hit, start_z - t_hit, np.nan)
    normals = result["primitive_normals"].numpy().reshape(shape + (3,)).astype(np.float64)
    return heights, ids, normals


def occluded(scene, points: np.ndarray, normals: np.ndarray, directions: np.ndarray,
             distance: np.ndarray | float = np.inf) -> np.ndarray:
    """Whether the segment from each surface point along `directions` (up to `distance`) hits anything."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0, bool)
    # Back-facing: the light or the line of sight arrives from inside the part.
    facing = np.einsum("ij,ij->i", normals, directions) > 0
    origins = points + SURFACE_EPSILON_MM * (normals + directions)
    rays = np.hstack([origins, directions]).astype(np.float32)
    tfar = np.broadcast_to(np.asarray(distance, dtype=np.float32), (len(points),)).copy()
    hits = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return ~facing | (hits < tfar)


def quantize(heights: np.ndarray, calibration: Calibration) -> np.ndarray:
    """Heights as the 16-bit sensor reports them: rounded to z_scale_mm; out of range is missing."""
    raw = np.rint((heights - calibration.z_offset_mm) / calibration.z_scale_mm)
    inside = np.isfinite(raw) & (raw >= 1) & (raw <= RAW_MAX)
    return np.where(inside, raw * calibration.z_scale_mm + calibration.z_offset_mm, np.nan)


def add_spikes(heights: np.ndarray, measured: np.ndarray, config: IVC3DConfig, rng: np.random.Generator) -> np.ndarray:
    """Put a few specular spikes (compact blobs far above the surface) into `heights`, in place.

    Returns
    -------
    (H, W) ndarray of bool
        The spike pixels.
    """
    spikes = np.zeros(heights.shape, bool)
    count = rng.integers(config.spike_count[0], config.spike_count[1] + 1)
    candidates = np.argwhere(measured)
    if count == 0 or len(candidates) == 0:
        return spikes
    rows, cols = np.indices(heights.shape)
    for _ in range(count):
        r0, c0 = candidates[rng.integers(len(candidates))]
        area = rng.integers(config.spike_area_px[0], config.spike_area_px[1] + 1)
        aspect = rng.uniform(0.5, 2.0)
        radius_r = math.sqrt(area / math.pi * aspect)
        radius_c = math.sqrt(area / math.pi / aspect)
        blob = ((rows - r0) / radius_r) ** 2 + ((cols - c0) / radius_c) ** 2 <= 1.0
        blob &= np.isfinite(heights)
        if not blob.any():
            continue
        base = np.nanmax(heights[blob]) + rng.uniform(*config.spike_height_mm)
        heights[blob] = base + rng.normal(0.0, config.spike_roughness_mm, blob.sum())
        spikes |= blob
    return spikes


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
    cos = np.clip(np.abs(np.einsum("ij,ij->i", normals, directions)), 0.0, 1.0)
    return np.degrees(np.arccos(cos))


def _dropout_probability(incidence_deg: np.ndarray, config: IVC3DConfig) -> np.ndarray:
    span = config.dropout_full_deg - config.dropout_start_deg
    if span <= 0:
        return (incidence_deg > config.dropout_full_deg).astype(float)
    return np.clip((incidence_deg - config.dropout_start_deg) / span, 0.0, 1.0)
