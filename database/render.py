"""Depth templates: the part seen from the scanner, raycast at the scanner's pixel pitch.

The thesis projected mesh vertices into a 64 x 64 matrix and had to fill triangles
with extra points to close the holes (§3.2, Fig. 26). Raycasting the mesh (Open3D
`RaycastingScene`) gives every pixel its exact height instead.

A template is a height map on a (h, w) grid with the scanner's x and y pitch, with
the model origin projecting onto the centre pixel. Heights are measured from the
lowest point of the rotated part, as if it lay on a plane: the origin lies
``origin_z`` above that plane. So if the template's centre pixel sits on scan pixel
(r, c) and the template's plane at scan height z0, the origin is at
``(c * x_pitch, r * y_pitch, z0 + origin_z)`` in the scanner frame.

With ``occlusion=True`` a template shows only what the IVC-3D would see: points the
camera cannot see under the triangulation angle are left out, as in a real scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scanner.calibration import Calibration
from scanner.ivc3d import occluded
from scanner.shadows import Camera

# Empty pixels around the part's circumscribed disc, so that the outline has background on every side.
TEMPLATE_MARGIN_PX = 2
# Rays per Open3D call: memory stays below ~50 MB whatever the database size.
RAYS_PER_BATCH = 2_000_000


@dataclass(frozen=True)
class TemplateGrid:
    """The pixel grid shared by all templates of a database.

    Attributes
    ----------
    shape : (int, int)
        Rows and columns, both odd.
    x_pitch_mm, y_pitch_mm : float
    """

    shape: tuple[int, int]
    x_pitch_mm: float
    y_pitch_mm: float

    @property
    def centre_px(self) -> tuple[int, int]:
        """(row, col) onto which the model origin projects."""
        return (self.shape[0] // 2, self.shape[1] // 2)

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """x and y in mm of every template pixel, relative to the origin's projection."""
        rows, cols = np.indices(self.shape)
        r0, c0 = self.centre_px
        return (cols - c0) * self.x_pitch_mm, (rows - r0) * self.y_pitch_mm

    @classmethod
    def for_part(cls, radius_mm: float, calibration: Calibration, margin_px: int = TEMPLATE_MARGIN_PX) -> "TemplateGrid":
        """The smallest grid that holds the part's circumscribed sphere about the origin, in any orientation."""
        half_rows = math.ceil(radius_mm / calibration.y_pitch_mm) + margin_px
        half_cols = math.ceil(radius_mm / calibration.x_pitch_mm) + margin_px
        return cls((2 * half_rows + 1, 2 * half_cols + 1), calibration.x_pitch_mm, calibration.y_pitch_mm)


@dataclass
class Templates:
    """Rendered templates.

    Attributes
    ----------
    depth : (K, h, w) float32 ndarray
        Heights above the template's base plane in mm; 0 outside the mask.
    mask : (K, h, w) bool ndarray
        Where the part is seen.
    origin_z : (K,) ndarray
        Height of the model origin above the base plane.
    """

    depth: np.ndarray
    mask: np.ndarray
    origin_z: np.ndarray


def render_templates(mesh, rotations: np.ndarray, grid: TemplateGrid, occlusion: Camera | None = None,
                     progress=None) -> Templates:
    """Raycast `mesh` from straight above at each rotation.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The part in its model frame, mm.
    rotations : (K, 3, 3) ndarray
        Model -> scanner rotations.
    grid : TemplateGrid
    occlusion : Camera, optional
        The scanner's camera: leave out what it would not see.
    progress : callable, optional
        Called as ``progress(done, total)`` after each batch with the templates it rendered.

    Returns
    -------
    Templates
    """
    import open3d as o3d

    from scanner.ivc3d import raycasting_scene

    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    scene = raycasting_scene([mesh])
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    start = radius + 1.0  # rays start above the part, whatever the rotation
    x, y = grid.coordinates()
    pixels = np.stack([x.ravel(), y.ravel(), np.full(x.size, start)], axis=1).astype(np.float32)
    count, n_px = len(rotations), x.size
    depth = np.zeros((count, n_px), np.float32)
    mask = np.zeros((count, n_px), bool)
    lowest = np.array([lowest_z(mesh, r) for r in rotations])
    per_batch = max(1, RAYS_PER_BATCH // n_px)
    for first in range(0, count, per_batch):
        batch = rotations[first:first + per_batch].astype(np.float32)
        k = slice(first, first + len(batch))
        # Rays in the model frame: turn the scanner-frame rays by R^T instead of moving the mesh
        # (a row vector p times R is R^T p).
        rays = np.empty((len(batch), n_px, 6), np.float32)
        rays[..., :3] = pixels[None] @ batch
        rays[..., 3:] = -batch[:, None, 2, :]
        result = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
        t_hit = result["t_hit"].numpy().reshape(len(batch), n_px)
        hit = np.isfinite(t_hit)
        if occlusion is not None:
            normals = result["primitive_normals"].numpy().reshape(len(batch), n_px, 3)
            hit &= ~_hidden_from_camera(scene, batch, rays, t_hit, hit, normals, occlusion)
        # height above the base plane = (start - t) - lowest
        depth[k] = np.where(hit, (start - lowest[k, None]) - t_hit, 0.0)
        mask[k] = hit
        if progress is not None:
            progress(len(batch), count)
    shape = (count,) + grid.shape
    return Templates(depth.reshape(shape), mask.reshape(shape), -lowest)


def lowest_z(mesh, rotation: np.ndarray) -> float:
    """Height of the lowest point of the part turned by `rotation`, relative to its origin (<= 0)."""
    return float((np.asarray(mesh.vertices) @ rotation[2]).min())


def _hidden_from_camera(scene, rotations, rays, t_hit, hit, normals, camera: Camera) -> np.ndarray:
    """Which hits the scanner's camera cannot see, computed in the model frame."""
    direction = camera.direction.astype(np.float32) @ rotations  # R^T c, per template
    direction = np.broadcast_to(direction[:, None, :], rays[..., :3].shape)
    points = rays[..., :3] + rays[..., 3:] * np.where(hit, t_hit, 0.0)[..., None]
    hidden = np.zeros(hit.shape, bool)
    hidden[hit] = occluded(scene, points[hit].astype(np.float64), normals[hit].astype(np.float64),
                           direction[hit].astype(np.float64))
    return hidden
