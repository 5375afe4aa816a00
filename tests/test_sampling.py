"""database.sampling: the orientations templates are rendered at, and the symmetries that thin them out."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from database.sampling import (detect_symmetry, grid_rotations, rot_x, rot_z, so3_rotations, sphere_directions,
                               symmetry_equivalents)
from scanner.parts import Symmetry, bundled_bolt

Z = np.array([0.0, 0.0, 1.0])
X = np.array([1.0, 0.0, 0.0])


def _rot(axis, deg) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * math.radians(deg)).as_matrix()


def _assert_rotations(R: np.ndarray) -> None:
    np.testing.assert_allclose(R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


# --------------------------------------------------------------------------- the thesis's grid
@pytest.mark.parametrize("step, count", [(10, 648), (5, 2592), (30, 72), (45, 32)])
def test_grid_count_is_360_over_step_times_180_over_step(step, count):
    R = grid_rotations(step)
    assert R.shape == (count, 3, 3)
    assert count == (360 // step) * (180 // step)


def test_grid_matrices_are_rotations():
    _assert_rotations(grid_rotations(10))


@pytest.mark.parametrize("step", [10, 30])
def test_grid_is_rz_b_times_rx_a_b_major(step):
    R = grid_rotations(step)
    n_a, n_b = 360 // step, 180 // step
    for ib in range(n_b):
        for ia in range(n_a):
            k = ib * n_a + ia
            np.testing.assert_allclose(R[k], rot_z(ib * step) @ rot_x(ia * step), atol=1e-12)
    # the explicit matrices, not only through the helpers
    a, b = math.radians(step), math.radians(step)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    rz = np.array([[math.cos(b), -math.sin(b), 0], [math.sin(b), math.cos(b), 0], [0, 0, 1]])
    np.testing.assert_allclose(R[1], rx, atol=1e-12)            # ib = 0, ia = 1
    np.testing.assert_allclose(R[n_a], rz, atol=1e-12)          # ib = 1, ia = 0
    np.testing.assert_allclose(R[n_a + 1], rz @ rx, atol=1e-12)


def test_grid_has_no_duplicate_orientations():
    R = grid_rotations(10).reshape(-1, 9)
    distance, _ = cKDTree(R).query(R, k=2)
    assert distance[:, 1].min() > 1e-3


@pytest.mark.parametrize("step", [10, 5])
def test_grid_axis_directions_cover_the_sphere(step):
    axes = grid_rotations(step)[:, :, 2]
    probes = sphere_directions(3)
    nearest = np.degrees(np.arccos(np.clip((probes @ axes.T).max(axis=1), -1, 1)))
    assert nearest.max() < 0.75 * step
    # and not trivially: the axes do spread over both hemispheres
    assert axes[:, 2].min() < -0.99 and axes[:, 2].max() > 0.99


# --------------------------------------------------------------------------- Fibonacci directions
@pytest.mark.parametrize("spacing", [5, 10, 20, 30])
def test_sphere_direction_count_matches_hexagonal_cells(spacing):
    d = sphere_directions(spacing)
    expected = 4 * math.pi / (math.sqrt(3) / 2 * math.radians(spacing) ** 2)
    assert abs(len(d) - expected) <= 1
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("spacing", [5, 10, 20, 30])
def test_sphere_direction_nearest_neighbour_spacing(spacing):
    d = sphere_directions(spacing)
    distance, _ = cKDTree(d).query(d, k=2)
    angles = np.degrees(2 * np.arcsin(distance[:, 1] / 2))
    assert abs(np.median(angles) - spacing) <= 0.25 * spacing
    # near-uniform: no clumps, no big gaps
    assert angles.min() > 0.75 * spacing * 0.9 and angles.max() < 1.25 * spacing
    # and balanced: the mean direction is near zero
    assert np.linalg.norm(d.mean(axis=0)) < 0.05


# --------------------------------------------------------------------------- SO(3) sampling
def test_so3_without_symmetry_at_20_deg():
    R = so3_rotations(20)
    n_dirs = len(sphere_directions(20))
    assert R.shape == (n_dirs * 18, 3, 3)
    _assert_rotations(R)
    # direction-major: each block of 18 shares the axis, which is the lattice direction
    np.testing.assert_allclose(R[::18] @ Z, sphere_directions(20), atol=1e-12)


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_so3_count_with_n_fold_symmetry_at_20_deg(n):
    n_dirs = len(sphere_directions(20))
    R = so3_rotations(20, Symmetry(Z, n))
    assert len(R) == n_dirs * math.ceil(18 / n)


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_so3_n_fold_reduction_is_exactly_one_nth_when_the_step_divides(n):
    step = 30  # 12 turns: 360/n is a multiple of 30 for n = 2, 3, 4, 6
    full = so3_rotations(step)
    reduced = so3_rotations(step, Symmetry(Z, n))
    assert len(full) % n == 0
    assert len(reduced) == len(full) // n


def _equivalence_checks(full: np.ndarray, reduced: np.ndarray, axis: np.ndarray, n: int) -> None:
    turns = np.array([_rot(axis, k * 360.0 / n) for k in range(n)])
    tree = cKDTree(reduced.reshape(-1, 9))
    # every full rotation has a reduced one equal to R @ Rot(axis, k 360/n) for some k
    candidates = np.einsum("fij,kjl->fkil", full, turns).reshape(len(full), n, 9)
    distance, _ = tree.query(candidates.reshape(-1, 9))
    best = distance.reshape(len(full), n).min(axis=1)
    assert best.max() < 1e-9
    # no two reduced rotations are equivalent (nor equal)
    others = np.einsum("fij,kjl->fkil", reduced, turns[1:]).reshape(-1, 9)
    distance, index = tree.query(others)
    assert distance.min() > 1e-3
    distance, _ = tree.query(reduced.reshape(-1, 9), k=2)
    assert distance[:, 1].min() > 1e-3


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_so3_symmetry_removes_exactly_the_equivalent_orientations(n):
    step = 30
    full = so3_rotations(step)
    reduced = so3_rotations(step, Symmetry(Z, n))
    _equivalence_checks(full, reduced, Z, n)


@pytest.mark.parametrize("n", [2, 4])
def test_so3_symmetry_about_x_removes_exactly_the_equivalent_orientations(n):
    step = 30
    full = so3_rotations(step, Symmetry(X, 1))
    reduced = so3_rotations(step, Symmetry(X, n))
    assert len(reduced) * n == len(full)
    _equivalence_checks(full, reduced, X, n)
    np.testing.assert_allclose(reduced[:: 12 // n] @ X, sphere_directions(step), atol=1e-12)


def test_so3_continuous_symmetry_gives_one_rotation_per_lattice_direction():
    R = so3_rotations(20, Symmetry(Z, 0))
    d = sphere_directions(20)
    assert R.shape == (len(d), 3, 3)
    _assert_rotations(R)
    np.testing.assert_allclose(R @ Z, d, atol=1e-12)


@pytest.mark.parametrize("axis", [X, np.array([0.0, 1.0, 0.0]), np.array([1.0, 1.0, 1.0]) / math.sqrt(3)])
def test_so3_continuous_symmetry_about_another_axis(axis):
    R = so3_rotations(20, Symmetry(axis, 0))
    d = sphere_directions(20)
    assert len(R) == len(d)
    _assert_rotations(R)
    np.testing.assert_allclose(R @ axis, d, atol=1e-12)
    # the carrying rotation is the shortest one: its angle equals the angle between axis and direction
    angles = np.degrees(Rotation.from_matrix(R).magnitude())
    np.testing.assert_allclose(angles, _angles_deg(np.broadcast_to(axis, d.shape), d), atol=1e-7)


def test_so3_covers_all_orientations_of_an_asymmetric_part():
    R = so3_rotations(20)
    probes = Rotation.random(300, random_state=np.random.default_rng(3)).as_matrix()
    # angle between every probe and every sample: arccos((trace(R^T P) - 1) / 2)
    trace = np.einsum("kij,pij->pk", R, probes)
    nearest = np.degrees(np.arccos(np.clip((trace.max(axis=1) - 1) / 2, -1, 1)))
    assert nearest.max() < 20.0
    assert np.median(nearest) > 2.0  # the probes are not the samples themselves


# --------------------------------------------------------------------------- equivalents
@pytest.mark.parametrize("n", [2, 3, 6])
def test_symmetry_equivalents_returns_n_rotations(n):
    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    eq = symmetry_equivalents(R, Symmetry(Z, n))
    assert eq.shape == (n, 3, 3)
    _assert_rotations(eq)
    np.testing.assert_allclose(eq[0], R, atol=1e-12)
    for k in range(n):
        np.testing.assert_allclose(eq[k], R @ rot_z(k * 360.0 / n), atol=1e-12)
        np.testing.assert_allclose(eq[k] @ Z, R @ Z, atol=1e-12)  # the axis stays put
    distance, _ = cKDTree(eq.reshape(n, 9)).query(eq.reshape(n, 9), k=2)
    assert distance[:, 1].min() > 1e-3


def test_symmetry_equivalents_of_continuous_and_none():
    R = rot_x(40)
    assert symmetry_equivalents(R, Symmetry(Z, 0), samples=12).shape == (12, 3, 3)
    none = symmetry_equivalents(R, Symmetry(Z, 1))
    assert none.shape == (1, 3, 3)
    np.testing.assert_allclose(none[0], R, atol=1e-12)


# --------------------------------------------------------------------------- detection
def _is_symmetry(mesh, axis, deg) -> bool:
    moved = Rotation.from_rotvec(np.asarray(axis) * math.radians(deg)).apply(mesh.vertices)
    distance, _ = cKDTree(mesh.vertices).query(moved)
    return distance.max() < 1e-6


def test_detect_box_is_two_fold_about_one_of_its_axes():
    box = trimesh.creation.box((10, 20, 30))
    s = detect_symmetry(box)
    assert s.order == 2
    assert np.isclose(np.abs(s.axis), 1.0).sum() == 1  # a coordinate axis
    assert _is_symmetry(box, s.axis, 180)


def test_detect_square_prism_is_four_fold_about_z():
    s = detect_symmetry(trimesh.creation.box((10, 10, 30)))
    assert s.order == 4
    np.testing.assert_allclose(s.axis, Z, atol=1e-9)


def test_detect_hexagonal_prism_is_six_fold():
    prism = trimesh.creation.cylinder(radius=5, height=20, sections=6)
    s = detect_symmetry(prism)
    assert s.order == 6
    np.testing.assert_allclose(s.axis, Z, atol=1e-9)


def test_detect_fine_cylinder_is_continuous_about_z():
    s = detect_symmetry(trimesh.creation.cylinder(radius=5, height=20, sections=64))
    assert s.continuous and s.order == 0
    np.testing.assert_allclose(s.axis, Z, atol=1e-9)


def test_detect_cylinder_lying_along_x_is_continuous_about_x():
    cyl = trimesh.creation.cylinder(radius=5, height=20, sections=64)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
    s = detect_symmetry(cyl)
    assert s.continuous
    np.testing.assert_allclose(s.axis, X, atol=1e-6)


def test_detect_bundled_bolt_is_six_fold_about_z_not_continuous():
    s = detect_symmetry(bundled_bolt().mesh)
    assert s.order == 6 and not s.continuous
    np.testing.assert_allclose(s.axis, Z, atol=1e-6)


def test_detect_asymmetric_union_has_order_one():
    big = trimesh.creation.box((10, 10, 10))
    small = trimesh.creation.box((4, 6, 8))
    small.apply_translation((7, 2, 1))
    union = trimesh.boolean.union([big, small], engine="manifold")
    assert union.is_watertight
    s = detect_symmetry(union)
    assert s.order == 1 and not s.continuous


# --------------------------------------------------------------------------- bad steps
@pytest.mark.parametrize("step", [0, -5, 100, float("nan"), float("inf")])
@pytest.mark.parametrize("function", [grid_rotations, sphere_directions, so3_rotations])
def test_bad_step_raises_value_error_naming_it(function, step):
    with pytest.raises(ValueError, match="step") as info:
        function(step)
    assert str(step) in str(info.value)
