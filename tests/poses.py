"""Poses of bolts placed by hand in the default bin, shared by the registration tests."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from database.render import lowest_z
from scanner.ivc3d import cast_down, raycasting_scene

FLOOR_MM = 10.0  # the default bin's floor
RESTING_TILT_DEG = -13.0  # a lying M8x16 rests on its head's rim and its shank's tip: the head a little up


def lying_pose(mesh, x, y, yaw_deg, roll_deg=0.0, tilt_deg=RESTING_TILT_DEG, floor=FLOOR_MM) -> np.ndarray:
    """A bolt lying along yaw (head toward -y before the yaw), turned by roll about its own axis, its lowest
    point on the floor."""
    rotation = (Rotation.from_euler("xz", [90.0 + tilt_deg, yaw_deg], degrees=True).as_matrix()  # Rz(yaw) Rx(90+tilt)
                @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix())
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = (x, y, floor - lowest_z(mesh, rotation))
    return pose


def lying_flat(mesh, x: float = 50.0, y: float = 50.0, rotation: np.ndarray | None = None,
               floor: float = FLOOR_MM) -> np.ndarray:
    """A part turned by `rotation` (default: as modelled), its lowest vertex on the floor at (x, y)."""
    pose = np.eye(4)
    pose[:3, :3] = np.eye(3) if rotation is None else rotation
    lowest = (np.asarray(mesh.vertices) @ pose[:3, :3].T)[:, 2].min()
    pose[:3, 3] = (x, y, floor - lowest)
    return pose


def resting_on(mesh, lower: np.ndarray, upper: np.ndarray, clearance_mm: float = 0.05) -> np.ndarray:
    """`upper` lifted until it clears the part at `lower`: it lies on it."""
    import trimesh

    below = raycasting_scene([mesh.copy().apply_transform(lower)])
    points = trimesh.sample.sample_surface(mesh, 20000, seed=1)[0] @ upper[:3, :3].T + upper[:3, 3]
    z, _, _ = cast_down(below, points[:, 0], points[:, 1], 200.0)
    lift = float(np.nanmax(z - points[:, 2])) if np.isfinite(z).any() else 0.0
    lifted = upper.copy()
    lifted[2, 3] += max(lift, 0.0) + clearance_mm
    return lifted
