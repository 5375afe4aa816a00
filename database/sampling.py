"""Orientations to render templates at, and the part symmetries that thin them out.

Two samplings:

- `grid_rotations`, the thesis's (§3.2, Table 2): rotate about x over 0-360 deg and
  about z over 0-180 deg at one step, R = Rz(b) Rx(a). It leaves out the rotation
  about the part's own z axis, so it covers all orientations only of parts
  symmetric about their z axis, like the bolt. The thesis counted both ends of the
  z range (0 and 180 deg, the same template twice for such a part): 36 x 19 = 684
  at 10 deg ("690"), 72 x 37 = 2664 at 5 deg ("2600"). Here the ranges are half
  open, so each orientation comes once: 648 and 2592.
- `so3_rotations`, for any part: where the part's symmetry axis points (near-uniform
  directions on the sphere, a Fibonacci lattice at the angular spacing) times the
  turn about that axis (every `step` deg over 360/n deg for an n-fold symmetric part,
  once for a continuously symmetric one, over 360 deg for a part with none).
  Symmetry reduction is exact: rotations R and R @ Rot(axis, 360/n) are the same view,
  and only one of them is kept.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from scanner.parts import Symmetry

# Angles tried for continuous symmetry: arbitrary, so that no n-fold symmetry passes them all.
CONTINUOUS_PROBE_DEG = (23.0, 71.0, 137.0)
MAX_FOLD = 12
# Flip axes are tried through vertices farther than this from the symmetry axis, at angles rounded to
# this many decimals (degrees), this many at most.
FLIP_MIN_RADIUS_MM = 1e-3
FLIP_ANGLE_DECIMALS = 3
MAX_FLIP_CANDIDATES = 720
# Area of the sphere per lattice point, in units of spacing^2: a hexagonal lattice.
HEX_CELL = math.sqrt(3.0) / 2.0


def rot_x(deg: float | np.ndarray) -> np.ndarray:
    return Rotation.from_euler("x", deg, degrees=True).as_matrix()


def rot_z(deg: float | np.ndarray) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def grid_rotations(step_deg: float, x_range_deg: float = 360.0, z_range_deg: float = 180.0) -> np.ndarray:
    """The thesis's grid: R = Rz(b) @ Rx(a), a in [0, 360), b in [0, 180) at `step_deg`.

    Returns
    -------
    (K, 3, 3) ndarray
        Model -> scanner rotations, z-major as in the thesis (all x angles for z = 0 first).
    """
    _check_step(step_deg)
    a = np.arange(0.0, x_range_deg - 1e-9, step_deg)
    b = np.arange(0.0, z_range_deg - 1e-9, step_deg)
    bb, aa = np.meshgrid(b, a, indexing="ij")
    return Rotation.from_euler("ZX", np.column_stack([bb.ravel(), aa.ravel()]), degrees=True).as_matrix()


def sphere_directions(spacing_deg: float) -> np.ndarray:
    """Near-uniform unit vectors on the sphere (Fibonacci lattice), about `spacing_deg` apart.

    Returns
    -------
    (N, 3) ndarray
    """
    _check_step(spacing_deg)
    spacing = math.radians(spacing_deg)
    n = max(2, int(round(4 * math.pi / (HEX_CELL * spacing**2))))
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + math.sqrt(5.0)) * i
    r = np.sqrt(1 - z**2)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def so3_rotations(step_deg: float, symmetry: Symmetry | None = None) -> np.ndarray:
    """Near-uniform rotations at `step_deg`, one per class of rotations equivalent under `symmetry`.

    Each rotation turns the part by psi about its own symmetry axis, then carries that
    axis onto a lattice direction d by the shortest rotation.

    Returns
    -------
    (K, 3, 3) ndarray
        Model -> scanner rotations, direction-major.
    """
    symmetry = symmetry or Symmetry()
    axis = np.asarray(symmetry.axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    directions = sphere_directions(step_deg)
    if symmetry.dihedral:  # a flip carries the axis onto its opposite: one hemisphere of directions is enough
        directions = directions[directions[:, 2] >= 0]
    if symmetry.continuous:
        turns = np.zeros(1)
    else:
        span = 360.0 / max(symmetry.order, 1)
        turns = np.arange(0.0, span - 1e-9, step_deg)
    spins = Rotation.from_rotvec(np.outer(np.radians(turns), axis))
    carry = [_shortest_rotation(axis, d) for d in directions]
    return np.array([(c * s).as_matrix() for c in carry for s in spins])


def symmetry_equivalents(rotation: np.ndarray, symmetry: Symmetry, samples: int = 36) -> np.ndarray:
    """Rotations equivalent to `rotation` under `symmetry` (a sample of them if continuous).

    Returns
    -------
    (n, 3, 3) ndarray
        ``rotation @ S`` for every rotation S of the group (`Symmetry.rotations`).
    """
    return rotation @ symmetry.rotations(samples)


def detect_symmetry(mesh, tolerance_mm: float = 0.05, samples: int = 4000, seed: int = 0) -> Symmetry:
    """The rotational symmetry of a mesh about an axis through its origin.

    Candidate axes are the mesh's principal axes of inertia; a rotation is a symmetry
    when it moves points sampled on the surface no farther than `tolerance_mm` off it.

    Returns
    -------
    Symmetry
        order 0 (continuous), n >= 2, or 1 (none found; axis z).
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    # points spread over the surface by area, plus the vertices, which carry the corners
    points = np.vstack([trimesh.sample.sample_surface(mesh, samples, seed=seed)[0], mesh.vertices])

    def symmetric(axis: np.ndarray, deg: float) -> bool:
        moved = Rotation.from_rotvec(axis * math.radians(deg)).apply(points)
        distance = scene.compute_distance(o3d.core.Tensor(moved.astype(np.float32))).numpy()
        return float(distance.max()) <= tolerance_mm

    best = Symmetry(np.array([0.0, 0.0, 1.0]), 1)
    for axis in np.asarray(mesh.principal_inertia_vectors, dtype=float):
        axis = axis / np.linalg.norm(axis)
        if all(symmetric(axis, deg) for deg in CONTINUOUS_PROBE_DEG):
            best = Symmetry(_canonical(axis), 0)
            break
        for order in range(MAX_FOLD, 1, -1):
            if order > best.order and symmetric(axis, 360.0 / order):
                best = Symmetry(_canonical(axis), order)
                break
    if best.order == 1:
        return best
    for flip in flip_candidates(mesh, best):
        if symmetric(flip, 180.0):
            return Symmetry(best.axis, best.order, _canonical(flip))
    return best


def flip_candidates(mesh, symmetry: Symmetry) -> np.ndarray:
    """Axes perpendicular to the symmetry axis that a flip of the part may turn about.

    A half turn that maps a part onto itself carries its vertices onto vertices, so
    its axis runs through a vertex's projection on the plane perpendicular to the
    symmetry axis or half-way between two (a hex nut's corners and the middles of its
    flats). For a part round about its axis any perpendicular axis is one. Candidates
    are taken once per turn of the part's own symmetry.

    Returns
    -------
    (n, 3) ndarray
        Unit vectors, perpendicular to `symmetry.axis`.
    """
    axis = np.asarray(symmetry.axis, float) / np.linalg.norm(symmetry.axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    if symmetry.continuous:
        return u[None]
    flat = np.asarray(mesh.vertices, float)
    x, y = flat @ u, flat @ v
    far = np.hypot(x, y) > FLIP_MIN_RADIUS_MM
    period = 360.0 / max(symmetry.order, 1) / 2  # a flip axis and the one turned by half a period are both tried
    angles = np.degrees(np.arctan2(y[far], x[far])) % period
    angles = np.unique(np.round(np.concatenate([angles, (angles + period / 2) % period]), FLIP_ANGLE_DECIMALS))
    if len(angles) > MAX_FLIP_CANDIDATES:
        angles = angles[np.linspace(0, len(angles) - 1, MAX_FLIP_CANDIDATES).astype(int)]
    radians = np.radians(angles)
    return np.outer(np.cos(radians), u) + np.outer(np.sin(radians), v)


def _canonical(axis: np.ndarray) -> np.ndarray:
    """The axis with its largest component positive, rounded where it is a coordinate axis."""
    axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
    rounded = np.round(axis, 6) + 0.0  # + 0.0 turns -0.0 into 0.0
    return rounded / np.linalg.norm(rounded)


def _shortest_rotation(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The rotation by the smallest angle that carries unit vector a onto unit vector b."""
    cross = np.cross(a, b)
    sin, cos = np.linalg.norm(cross), float(np.dot(a, b))
    if sin < 1e-12:
        if cos > 0:
            return Rotation.identity()
        perpendicular = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(math.pi * perpendicular / np.linalg.norm(perpendicular))
    return Rotation.from_rotvec(cross / sin * math.atan2(sin, cos))


def _check_step(step_deg: float) -> None:
    if not (np.isfinite(step_deg) and 0 < step_deg <= 90):
        raise ValueError(f"angular step must lie in (0, 90] degrees, got {step_deg}")
