"""ICP refinement (Park et al. 2010): convergence on a scanned bolt, the translation guard, the spin search."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from database.build import DatabaseConfig, build_database
from registration.locate import LocateConfig
from registration.metrics import axis_error_deg, rotation_error_deg, translation_error_mm
from registration.refine import (ModelSurface, RefineConfig, agreeing_pixels, align_outline, best_spin, guard_translation,
                                 least_observed, refine_pose, slide_in_plane)
from registration.verify import PosedModel
from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.parts import Symmetry
from scanner.scan import organized_points
from scanner.scene import SceneConfig, scan_pile

from poses import lying_pose

HEX = Symmetry(np.array([0.0, 0.0, 1.0]), order=6)
Z = np.array([0.0, 0.0, 1.0])


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


@pytest.fixture(scope="module")
def config(bolt):
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    return LocateConfig.for_database(database).refine


@pytest.fixture(scope="module")
def surface(bolt):
    return ModelSurface(bolt.mesh, spacing_mm=0.5, seed=0)


def _scan_points(bolt, pose):
    """Metric points of the bolt's measured pixels in a noise-free scan of it alone in the bin."""
    scene = scan_pile(bolt, pose[None], SceneConfig(parts=1, sensor=IVC3DConfig().noise_free()),
                      np.random.default_rng(0))
    seen = (scene.virtual.hit_id == 0) & scene.virtual.measured
    return organized_points(scene.scan.heights, scene.scan.calibration)[seen]


def _perturbed(pose, rng, turn_deg=3.0, shift_mm=0.8):
    """`pose` tilted by `turn_deg` about an axis square to the bolt's and moved by `shift_mm` in a random direction."""
    axis = pose[:3, 2]
    square = np.cross(axis, rng.normal(size=3))
    square /= np.linalg.norm(square)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rough = pose.copy()
    rough[:3, :3] = Rotation.from_rotvec(square * math.radians(turn_deg)).as_matrix() @ pose[:3, :3]
    rough[:3, 3] += shift_mm * direction
    return rough


# -- ModelSurface ----------------------------------------------------------------------------------------------------
def test_model_surface_samples_lie_on_the_mesh(bolt, surface):
    import open3d as o3d

    from scanner.ivc3d import raycasting_scene

    assert len(surface.points) >= bolt.mesh.area / 0.25
    distance = raycasting_scene([bolt.mesh]).compute_distance(o3d.core.Tensor(surface.points.astype(np.float32)))
    assert distance.numpy().max() < 1e-3   # float32 raycaster
    np.testing.assert_allclose(np.linalg.norm(surface.normals, axis=1), 1.0, atol=1e-9)
    assert surface.radius_mm == pytest.approx(bolt.diameter_mm / 2)


def test_model_surface_facing_keeps_the_points_facing_the_scanner(surface):
    up = surface.facing(np.eye(3), 80.0)
    assert (surface.normals[up] @ Z > math.cos(math.radians(80.0))).all()
    # turned upside down, the other side faces the scanner
    down = surface.facing(Rotation.from_euler("x", 180.0, degrees=True).as_matrix(), 80.0)
    assert (surface.normals[down] @ Z < -math.cos(math.radians(80.0))).all()
    assert not np.intersect1d(up, down).size


# -- refine_pose -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw", [0.0, 30.0, 75.0])
def test_refine_pose_converges_from_a_perturbed_pose(bolt, config, surface, yaw):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, yaw)
    points = _scan_points(bolt, truth)
    rng = np.random.default_rng(int(yaw))
    rough = _perturbed(truth, rng)
    assert axis_error_deg(rough, truth) == pytest.approx(3.0, abs=1e-6)
    assert translation_error_mm(rough, truth) == pytest.approx(0.8)
    refined = refine_pose(points, rough, surface, config)
    assert translation_error_mm(refined.pose, truth) < 0.1
    assert axis_error_deg(refined.pose, truth) < 0.3
    assert rotation_error_deg(refined.pose, truth, HEX) < 0.3      # the hexagon's turn too
    assert refined.unobserved == 0 and not refined.clamped
    assert 0.8 < refined.fitness <= 1.0
    assert refined.rmse_mm < config.correspondence_mm[-1]


def test_refine_pose_leaves_a_right_pose_where_it_is(bolt, config, surface):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, 30.0)
    refined = refine_pose(_scan_points(bolt, truth), truth, surface, config)
    assert translation_error_mm(refined.pose, truth) < 0.05
    assert rotation_error_deg(refined.pose, truth, HEX) < 0.1


# -- least_observed -----------------------------------------------------------------------------------------------
def test_the_least_observed_direction_of_a_prism_seen_from_above_is_its_length():
    # a channel open side up, along y: its walls' sides face x, its tops z, and only its two end faces y
    rng = np.random.default_rng(5)
    turn = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    normals = np.vstack([np.tile([[1.0, 0, 0], [-1.0, 0, 0]], (200, 1)), np.tile([[0, 0, 1.0]], (400, 1)),
                         np.tile([[0, 1.0, 0], [0, -1.0, 0]], (15, 1))])
    normals = normals + rng.normal(0.0, 0.05, normals.shape)
    least = least_observed(normals @ turn.T)
    assert least.shape == (3, 1)
    assert abs(float(least[:, 0] @ (turn @ [0.0, 1.0, 0.0]))) > 0.99
    assert least_observed(normals[:2]).shape == (3, 0)


# -- guard_translation --------------------------------------------------------------------------------------------
@pytest.fixture
def guard_config():
    return RefineConfig(max_shift_mm=4.0, max_turn_deg=15.0, observed_ratio=0.02)


def _count(weak) -> int:
    """Directions left to the rough pose, from guard_translation's second result: their count, or the
    directions themselves as (3, n) unit columns."""
    return int(weak) if np.ndim(weak) == 0 else np.shape(weak)[1]


def _moved(rough, shift=(0.0, 0.0, 0.0), turn=np.eye(3)):
    pose = rough.copy()
    pose[:3, :3] = turn @ rough[:3, :3]
    pose[:3, 3] = rough[:3, 3] + np.asarray(shift)
    return pose


@pytest.fixture
def rough_pose():
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("zyx", [20.0, -35.0, 50.0], degrees=True).as_matrix()
    pose[:3, 3] = (40.0, 55.0, 18.0)
    return pose


def test_guard_reverts_a_sideways_shift_that_a_flat_top_does_not_observe(rough_pose, guard_config):
    normals = np.tile(Z, (50, 1))
    pose = _moved(rough_pose, shift=(2.0, 0.0, 0.0))
    guarded, weak, clamped = guard_translation(rough_pose, pose, normals, guard_config)
    np.testing.assert_allclose(guarded[:3, 3], rough_pose[:3, 3], atol=1e-12)
    assert _count(weak) == 2 and not clamped
    if np.ndim(weak) == 2:  # the directions themselves: the horizontal plane
        np.testing.assert_allclose(np.asarray(weak).T @ Z, 0.0, atol=1e-12)


def test_guard_keeps_a_vertical_shift_that_a_flat_top_observes(rough_pose, guard_config):
    normals = np.tile(Z, (50, 1))
    pose = _moved(rough_pose, shift=(2.0, -1.0, 0.7))
    guarded, weak, clamped = guard_translation(rough_pose, pose, normals, guard_config)
    np.testing.assert_allclose(guarded[:3, 3] - rough_pose[:3, 3], [0.0, 0.0, 0.7], atol=1e-12)
    np.testing.assert_array_equal(guarded[:3, :3], pose[:3, :3])   # the rotation is ICP's
    assert _count(weak) == 2 and not clamped


def test_guard_keeps_every_shift_that_the_normals_observe(rough_pose, guard_config):
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    pose = _moved(rough_pose, shift=(1.0, -2.0, 0.5))
    guarded, weak, clamped = guard_translation(rough_pose, pose, normals, guard_config)
    np.testing.assert_allclose(guarded, pose, atol=1e-12)
    assert _count(weak) == 0 and not clamped


def test_guard_clamps_a_shift_over_max_shift(rough_pose, guard_config):
    normals = np.repeat(np.eye(3), 20, axis=0)
    pose = _moved(rough_pose, shift=(6.0, 0.0, 8.0))   # 10 mm
    guarded, weak, clamped = guard_translation(rough_pose, pose, normals, guard_config)
    np.testing.assert_allclose(guarded[:3, 3] - rough_pose[:3, 3], [2.4, 0.0, 3.2], atol=1e-12)
    assert clamped and _count(weak) == 0


def test_guard_clamps_a_turn_over_max_turn(rough_pose, guard_config):
    normals = np.repeat(np.eye(3), 20, axis=0)
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    turn = Rotation.from_rotvec(axis * math.radians(25.0)).as_matrix()
    guarded, _, clamped = guard_translation(rough_pose, _moved(rough_pose, turn=turn), normals, guard_config)
    expected = Rotation.from_rotvec(axis * math.radians(15.0)).as_matrix() @ rough_pose[:3, :3]
    np.testing.assert_allclose(guarded[:3, :3], expected, atol=1e-9)
    assert clamped
    # a turn within the bound is left alone
    small = Rotation.from_rotvec(axis * math.radians(5.0)).as_matrix()
    guarded, _, clamped = guard_translation(rough_pose, _moved(rough_pose, turn=small), normals, guard_config)
    np.testing.assert_allclose(guarded[:3, :3], small @ rough_pose[:3, :3], atol=1e-12)
    assert not clamped


def test_guard_keeps_the_rough_position_without_correspondences(rough_pose, guard_config):
    pose = _moved(rough_pose, shift=(1.0, 1.0, 1.0))
    guarded, weak, clamped = guard_translation(rough_pose, pose, np.zeros((2, 3)), guard_config)
    np.testing.assert_allclose(guarded[:3, 3], rough_pose[:3, 3])
    assert _count(weak) == 3 and not clamped


# -- best_spin --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw, roll", [(30.0, 0.0), (75.0, 12.0), (0.0, 40.0)])
@pytest.mark.parametrize("turn", [20.0, 22.0])
def test_best_spin_recovers_the_turn_of_the_hex_head(bolt, config, surface, yaw, roll, turn):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, yaw, roll)
    points = _scan_points(bolt, truth)
    turned = truth.copy()
    turned[:3, :3] = truth[:3, :3] @ _rz(turn)
    assert rotation_error_deg(turned, truth, HEX) == pytest.approx(turn)
    back = best_spin(points, turned, surface, Z, np.arange(0.0, 60.0, 5.0), config.correspondence_mm[0])
    assert rotation_error_deg(back, truth, HEX) < 5.0
    # only the turn about the axis changes
    np.testing.assert_array_equal(back[:3, 3], turned[:3, 3])
    assert axis_error_deg(back, turned) < 1e-6


def test_best_spin_keeps_the_pose_when_no_turn_is_better(bolt, config, surface):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, 30.0)
    points = _scan_points(bolt, truth)
    back = best_spin(points, truth, surface, Z, np.arange(-10.0, 10.1, 2.5), config.correspondence_mm[-1])
    np.testing.assert_allclose(back, truth, atol=1e-12)


def test_refine_config_for_database_bounds_the_motion(config):
    # derived from the pitch (0.5 mm) and the sampling step (10 degrees)
    assert config.correspondence_mm == (2.0, 1.0, 0.5)
    assert config.max_shift_mm == pytest.approx(4.0)
    assert config.max_turn_deg == pytest.approx(30.0)
    assert replace(config, max_shift_mm=1.0).max_shift_mm == 1.0


# -- align_outline --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shift", [(0.8, -0.6), (-1.0, 0.5)])
def test_align_outline_lays_a_flat_top_framed_by_missing_data_on_its_outline(bolt, config, shift):
    # a bolt standing on its tip: ICP sees a flat hexagon and cannot tell where it lies sideways;
    # all around it the scan is missing (shadow), so its outline is the border of missing data
    calibration = Calibration()
    truth = np.eye(4)
    truth[:3, 3] = (50.0, 50.0, 30.0)
    model = PosedModel(bolt.mesh)
    top = model.heights(truth, calibration)
    heights = np.where(top >= np.nanmax(top) - 0.5, top, np.nan)          # only the flat top is measured
    start = truth.copy()
    start[:2, 3] += shift
    weak = np.eye(3)[:, :2]                                               # x and y unobserved
    aligned = align_outline(start, weak, heights, model.heights(start, calibration), calibration, config,
                            edge_jump_mm=1.87, agree_mm=0.5)
    assert np.linalg.norm(aligned[:2, 3] - truth[:2, 3]) < 0.5 * calibration.x_pitch_mm     # within half a pixel
    np.testing.assert_array_equal(aligned[:3, :3], start[:3, :3])
    assert aligned[2, 3] == start[2, 3]


def test_sample_bilinear_is_scipy_linear_interpolation_with_the_border_repeated():
    from scipy import ndimage

    from registration.refine import sample_bilinear

    rng = np.random.default_rng(5)
    image = rng.random((30, 40)).astype(np.float32)
    cols, rows = rng.uniform(-3.0, 43.0, (4, 7, 50)), rng.uniform(-3.0, 33.0, (4, 7, 50))
    values = sample_bilinear(image, cols, rows)
    assert values.shape == (4, 7, 50)
    expected = ndimage.map_coordinates(image.astype(float), [rows.ravel(), cols.ravel()], order=1, mode="nearest")
    np.testing.assert_allclose(values.ravel(), expected, atol=1e-5)


def test_outline_cost_of_every_turn_and_shift_at_once_is_each_one_by_itself():
    from scipy import ndimage

    from registration.refine import OutlineCost, shift_grid, turn_about

    rng = np.random.default_rng(6)
    distance = (rng.random((40, 50)) * 3.0).astype(np.float32)
    outline = rng.uniform(10.0, 20.0, (30, 2))                   # mm (x, y), pitch 0.5 mm
    centre = outline.mean(axis=0)
    angles = np.array([-1.0, 0.0, 2.5])
    basis = np.linalg.qr(np.array([[1.0, 0.3], [0.2, 1.0]]))[0]
    shifts = np.stack([shift_grid(1.0, 0.5, 2) + k for k in range(3)])                 # (3, 25, 2)
    cost = OutlineCost(distance, turn_about(outline, centre, angles) / 0.5, basis / 0.5, cap=2.0)(shifts)
    for a, angle in enumerate(angles):
        cos, sin = math.cos(math.radians(angle)), math.sin(math.radians(angle))
        turned = centre + (outline - centre) @ np.array([[cos, sin], [-sin, cos]])
        for s, shift in enumerate(shifts[a]):
            x, y = (turned + basis @ shift).T / 0.5
            value = ndimage.map_coordinates(distance.astype(float), [y, x], order=1, mode="nearest")
            assert cost[a, s] == pytest.approx(np.minimum(value, 2.0).mean(), abs=1e-5)


# -- slide_in_plane ----------------------------------------------------------------------------------------------------

def test_agreeing_pixels_counts_as_numpy_does_at_half_pixel_shifts_off_the_scan_and_on_missing_data():
    rng = np.random.default_rng(7)
    heights = rng.normal(10.0, 0.4, (40, 50))
    heights[rng.random(heights.shape) < 0.1] = np.nan
    rows, cols = rng.integers(0, 40, 300), rng.integers(0, 50, 300)
    model = heights[rows, cols] + rng.normal(0.0, 0.3, 300)
    row_shifts = np.r_[np.arange(-45.0, 46.0, 0.5), 0.5, -0.5, 2.5]      # off the scan both ways, and halves
    col_shifts = np.resize(np.arange(-3.0, 3.5, 0.5), len(row_shifts))
    rises = np.resize([0.0, 0.25, -0.4], len(row_shifts))
    at_rows = np.rint(rows[None, :] + row_shifts[:, None]).astype(int)
    at_cols = np.rint(cols[None, :] + col_shifts[:, None]).astype(int)
    inside = (at_rows >= 0) & (at_rows < 40) & (at_cols >= 0) & (at_cols < 50)
    scan = np.where(inside, heights[np.clip(at_rows, 0, 39), np.clip(at_cols, 0, 49)], np.nan)
    with np.errstate(invalid="ignore"):
        expected = (np.abs(scan - model[None, :] - rises[:, None]) <= 0.3).sum(axis=1)
    counts = agreeing_pixels(heights, rows, cols, model, row_shifts, col_shifts, rises, 0.3)
    np.testing.assert_array_equal(counts, expected)
    assert counts.min() == 0 and counts.max() > 50


def test_slide_in_plane_brings_a_flat_top_back_within_a_pixel_from_beyond_the_outline_s_reach():
    # a flat box face up tells ICP nothing across it: started 6 mm off along one side and 3 mm along the other,
    # beyond RefineConfig.max_shift_mm, it is slid back to where its footprint agrees with the scan
    calibration = Calibration()
    heights = np.full(calibration.shape, 0.0)
    truth = np.zeros(calibration.shape, bool)
    truth[40:80, 50:70] = True
    heights[truth] = 5.0
    model_heights = np.full(calibration.shape, np.nan)
    off_rows, off_cols = int(round(3.0 / calibration.y_pitch_mm)), int(round(6.0 / calibration.x_pitch_mm))
    model_heights[40 + off_rows:80 + off_rows, 50 + off_cols:70 + off_cols] = 5.0
    pose = np.eye(4)
    pose[:3, 3] = (6.0, 3.0, 5.0)                       # the truth at (0, 0, 5)
    assert RefineConfig().max_shift_mm < 6.0
    slid = slide_in_plane(pose, np.eye(3)[:, :2], heights, model_heights, calibration, 8.0, 0.5, 0.03)
    assert np.abs(slid[:2, 3]).max() < max(calibration.x_pitch_mm, calibration.y_pitch_mm) and slid[2, 3] == 5.0
    unmoved = slide_in_plane(slid, np.eye(3)[:, :2], heights, np.where(truth, 5.0, np.nan), calibration, 8.0, 0.5, 0.0)
    assert unmoved is slid                              # where it agrees most already, it stays
