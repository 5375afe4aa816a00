"""database.render: depth templates raycast at the scanner's pixel pitch.

Pixel centres of a template lie at multiples of the pitch from the model origin's
projection, so the shapes below have their edges between pixel centres (never on
one) and the footprints have exact pixel counts.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import database.render as render
from database.render import TemplateGrid, lowest_z, render_templates
from scanner.shadows import Camera
from database.sampling import rot_x, rot_z
from scanner.calibration import Calibration
from scanner.parts import bundled_bolt

PITCH = 0.5
CAL = Calibration()                                  # 0.5 x 0.5 mm
CAL_FINE_Y = Calibration(profile_distance_mm=0.25)   # 0.5 mm along x, 0.25 mm along y


def _box(size, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    box = trimesh.creation.box(size)
    box.apply_translation(centre)
    return box


def _grid(mesh, calibration=CAL) -> TemplateGrid:
    return TemplateGrid.for_part(float(np.linalg.norm(mesh.vertices, axis=1).max()), calibration)


def _extent_px(mask: np.ndarray) -> tuple[int, int]:
    rows, cols = np.nonzero(mask)
    return rows.max() - rows.min() + 1, cols.max() - cols.min() + 1


def _centre_px(mask: np.ndarray) -> tuple[float, float]:
    rows, cols = np.nonzero(mask)
    return (rows.min() + rows.max()) / 2, (cols.min() + cols.max()) / 2


def _rot_y(deg):
    return Rotation.from_euler("y", deg, degrees=True).as_matrix()


# --------------------------------------------------------------------------- grid
def test_grid_for_part_is_odd_and_square_around_the_circumscribed_disc():
    for radius, margin in [(13.6, 2), (5.0, 2), (5.01, 0), (7.3, 4)]:
        grid = TemplateGrid.for_part(radius, CAL, margin)
        side = 2 * (math.ceil(radius / PITCH) + margin) + 1
        assert grid.shape == (side, side)
        assert grid.shape[0] % 2 == 1
        assert grid.centre_px == (side // 2, side // 2)
        assert (grid.x_pitch_mm, grid.y_pitch_mm) == (0.5, 0.5)


def test_grid_for_anisotropic_calibration_has_twice_the_rows():
    grid = TemplateGrid.for_part(10.0, CAL_FINE_Y, 2)
    assert grid.shape == (2 * (40 + 2) + 1, 2 * (20 + 2) + 1)
    assert grid.y_pitch_mm == pytest.approx(0.25)


def test_bundled_bolt_grid_is_about_the_thesis_64_by_64():
    bolt = bundled_bolt().mesh
    grid = _grid(bolt)
    radius = float(np.linalg.norm(bolt.vertices, axis=1).max())
    assert grid.shape == (2 * (math.ceil(radius / PITCH) + 2) + 1,) * 2
    assert grid.shape == (61, 61)


def test_grid_coordinates_are_mm_from_the_centre_pixel():
    grid = TemplateGrid((5, 7), 0.5, 0.25)
    x, y = grid.coordinates()
    assert x.shape == y.shape == (5, 7)
    assert x[2, 3] == 0 and y[2, 3] == 0
    np.testing.assert_allclose(x[0], (np.arange(7) - 3) * 0.5)   # x along columns
    np.testing.assert_allclose(y[:, 0], (np.arange(5) - 2) * 0.25)  # y along rows


# --------------------------------------------------------------------------- boxes
def test_box_flat_footprint_heights_and_origin_z():
    box = _box((10.5, 6.5, 4.5))
    grid = _grid(box)
    t = render_templates(box, np.eye(3)[None], grid)
    assert t.depth.shape == t.mask.shape == (1,) + grid.shape
    assert t.depth.dtype == np.float32 and t.mask.dtype == bool
    mask = t.mask[0]
    assert mask.sum() == 21 * 13
    assert _extent_px(mask) == (13, 21)       # rows along y (6.5 mm), columns along x (10.5 mm)
    assert _centre_px(mask) == grid.centre_px
    np.testing.assert_allclose(t.depth[0][mask], 4.5, atol=1e-4)
    assert np.all(t.depth[0][~mask] == 0)
    assert t.origin_z[0] == pytest.approx(2.25, abs=1e-9)


def test_box_turned_90_deg_about_x_stands_on_its_side():
    box = _box((10.5, 6.5, 4.5))
    grid = _grid(box)
    t = render_templates(box, rot_x(90)[None], grid)
    mask = t.mask[0]
    assert mask.sum() == 21 * 9
    assert _extent_px(mask) == (9, 21)        # y now spans the old z (4.5 mm)
    np.testing.assert_allclose(t.depth[0][mask], 6.5, atol=1e-4)
    assert t.origin_z[0] == pytest.approx(3.25, abs=1e-9)


def test_box_turned_90_deg_about_z_swaps_rows_and_columns():
    box = _box((10.5, 6.5, 4.5))
    t = render_templates(box, rot_z(90)[None], _grid(box))
    assert _extent_px(t.mask[0]) == (21, 13)
    np.testing.assert_allclose(t.depth[0][t.mask[0]], 4.5, atol=1e-4)


def test_tilted_box_top_is_a_plane_with_the_tilt_slope():
    box = _box((10.5, 10.5, 2.5))
    grid = _grid(box)
    t = render_templates(box, rot_x(20)[None], grid)
    x, y = grid.coordinates()
    mask = t.mask[0]
    # the top face's height changes by tan(20 deg) per mm along y, not along x
    inner = mask & (np.abs(y) < 3) & (np.abs(x) < 4)
    a = np.column_stack([x[inner], y[inner], np.ones(inner.sum())])
    coef, *_ = np.linalg.lstsq(a, t.depth[0][inner], rcond=None)
    assert coef[0] == pytest.approx(0.0, abs=1e-4)
    assert coef[1] == pytest.approx(math.tan(math.radians(20)), abs=1e-4)
    assert t.origin_z[0] == pytest.approx(-lowest_z(box, rot_x(20)), abs=1e-9)
    assert t.depth[0].max() == pytest.approx(np.ptp(box.vertices @ rot_x(20)[2]), abs=0.25)


def test_origin_projects_onto_the_centre_pixel():
    # a box off the origin: its footprint moves by its offset in pixels (x -> +columns, y -> +rows)
    box = _box((4.5, 2.5, 2.0), centre=(3.0, -2.0, 0.0))
    grid = TemplateGrid((41, 41), 0.5, 0.5)
    t = render_templates(box, np.eye(3)[None], grid)
    r0, c0 = grid.centre_px
    assert _centre_px(t.mask[0]) == (r0 - 4, c0 + 6)
    assert _extent_px(t.mask[0]) == (5, 9)


def test_anisotropic_calibration_doubles_the_rows_of_the_footprint():
    # y from 0.1 to 6.6 mm: rows at 0.5 ... 6.5 (13) at 0.5 mm, at 0.25 ... 6.5 (26) at 0.25 mm
    box = _box((10.5, 6.5, 4.5), centre=(0.0, 3.35, 0.0))
    coarse = render_templates(box, np.eye(3)[None], _grid(box, CAL))
    fine = render_templates(box, np.eye(3)[None], _grid(box, CAL_FINE_Y))
    assert _extent_px(coarse.mask[0]) == (13, 21)
    assert _extent_px(fine.mask[0]) == (26, 21)
    assert fine.mask[0].sum() == 2 * coarse.mask[0].sum()
    np.testing.assert_allclose(fine.depth[0][fine.mask[0]], 4.5, atol=1e-4)


# --------------------------------------------------------------------------- cylinder
@pytest.fixture(scope="module")
def lying_cylinder():
    cylinder = trimesh.creation.cylinder(radius=5.0, height=20.0, sections=128)
    grid = _grid(cylinder)
    return cylinder, grid, render_templates(cylinder, _rot_y(90)[None], grid)


def test_lying_cylinder_footprint_is_2r_by_length(lying_cylinder):
    _, grid, t = lying_cylinder
    rows, cols = _extent_px(t.mask[0])
    # edges fall on pixel centres here (y = +-5, x = +-10): one pixel either way
    assert abs(rows - 10 / PITCH) <= 1
    assert abs(cols - 20 / PITCH) <= 1
    r, c = _centre_px(t.mask[0])
    assert abs(r - grid.centre_px[0]) <= 0.5 and abs(c - grid.centre_px[1]) <= 0.5
    assert t.origin_z[0] == pytest.approx(5.0, abs=1e-9)


def test_lying_cylinder_depth_profile_follows_the_circle(lying_cylinder):
    _, grid, t = lying_cylinder
    x, y = grid.coordinates()
    mask = t.mask[0] & (np.abs(y) < 5 - 1e-6) & (np.abs(x) < 9.5)
    assert mask.sum() == 19 * 37  # rows y = -4.5 .. 4.5, columns x = -9 .. 9
    expected = 5 + np.sqrt(25 - y[mask] ** 2)
    np.testing.assert_allclose(t.depth[0][mask], expected, atol=0.05)
    # constant along the axis
    for row in np.unique(np.nonzero(mask)[0]):
        assert np.ptp(t.depth[0][row][mask[row]]) < 1e-4


# --------------------------------------------------------------------------- many rotations
def test_bolt_templates_match_the_highest_point_of_each_rotation():
    bolt = bundled_bolt().mesh
    grid = _grid(bolt)
    rotations = Rotation.random(6, random_state=np.random.default_rng(5)).as_matrix()
    t = render_templates(bolt, rotations, grid)
    for k, R in enumerate(rotations):
        heights = bolt.vertices @ R[2]
        assert t.origin_z[k] == pytest.approx(-heights.min(), abs=1e-9)
        assert t.depth[k].max() == pytest.approx(np.ptp(heights), abs=0.3)  # highest point, to a pixel
        assert t.depth[k].min() >= 0
        assert np.all(t.depth[k][~t.mask[k]] == 0)
        # the footprint lies inside the grid with its margin of empty pixels
        assert not t.mask[k][:2].any() and not t.mask[k][-2:].any()
        assert not t.mask[k][:, :2].any() and not t.mask[k][:, -2:].any()


def test_progress_is_reported_per_batch_and_sums_to_the_count(monkeypatch):
    box = _box((10.5, 6.5, 4.5))
    grid = _grid(box)
    rotations = np.array([rot_x(a) for a in range(0, 360, 36)])  # 10
    whole = render_templates(box, rotations, grid)
    monkeypatch.setattr(render, "RAYS_PER_BATCH", 3 * grid.shape[0] * grid.shape[1])  # 3 templates a batch
    calls = []
    batched = render_templates(box, rotations, grid, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(3, 10), (3, 10), (3, 10), (1, 10)]
    assert sum(done for done, _ in calls) == len(rotations)
    np.testing.assert_array_equal(batched.mask, whole.mask)
    np.testing.assert_array_equal(batched.depth, whole.depth)


def test_progress_once_for_a_small_database():
    box = _box((10.5, 6.5, 4.5))
    calls = []
    render_templates(box, np.array([np.eye(3), rot_x(90)]), _grid(box), progress=lambda *a: calls.append(a))
    assert calls == [(2, 2)]


# --------------------------------------------------------------------------- occlusion
def test_occlusion_camera_direction():
    np.testing.assert_allclose(Camera(30, 1).direction, [0, 0.5, math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(Camera(30, -1).direction, [0, -0.5, math.sqrt(3) / 2], atol=1e-12)


@pytest.mark.parametrize("side", [1, -1])
def test_occlusion_hides_nothing_of_a_convex_box_on_the_plane(side):
    box = _box((10.5, 6.5, 4.5))
    grid = _grid(box)
    rotations = np.array([np.eye(3), rot_x(90), rot_z(30)])
    plain = render_templates(box, rotations, grid)
    seen = render_templates(box, rotations, grid, Camera(30, side))
    np.testing.assert_array_equal(seen.mask, plain.mask)
    np.testing.assert_array_equal(seen.depth, plain.depth)


# An L-shaped part: a slab (z 0..2, y -6.15..6.15) with a wall on it (y 1.1..3.2, up to z 8.1).
WALL_Y = (1.1, 3.2)
WALL_TOP, SLAB_TOP = 8.1, 2.0


@pytest.fixture(scope="module")
def l_shape():
    slab = _box((10.3, 12.3, 2.0), (0.0, 0.0, 1.0))
    wall = _box((10.3, 2.1, 6.2), (0.0, 2.15, 5.0))
    mesh = trimesh.boolean.union([slab, wall], engine="manifold")
    assert mesh.is_watertight
    return mesh, _grid(mesh)


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("turn_deg", [0, 180])
def test_occlusion_hides_the_floor_behind_the_wall_away_from_the_camera(l_shape, side, turn_deg):
    mesh, grid = l_shape
    R = rot_z(turn_deg)[None]
    plain = render_templates(mesh, R, grid)
    seen = render_templates(mesh, R, grid, Camera(30, side))
    removed = plain.mask[0] & ~seen.mask[0]
    assert not (seen.mask[0] & ~plain.mask[0]).any()  # a strict subset ...
    assert removed.any()                               # ... that loses pixels
    np.testing.assert_array_equal(seen.depth[0][seen.mask[0]], plain.depth[0][seen.mask[0]])
    # the removed pixels are the slab floor in the wall's shadow, on the side away from the camera
    _, y = grid.coordinates()
    low, high = (WALL_Y if turn_deg == 0 else (-WALL_Y[1], -WALL_Y[0]))  # the wall in the scanner frame
    shadow = (WALL_TOP - SLAB_TOP) * math.tan(math.radians(30))
    np.testing.assert_allclose(plain.depth[0][removed], SLAB_TOP, atol=1e-4)
    if side == 1:    # camera toward +y: hidden behind the wall's -y face
        assert y[removed].max() < low
        expected = plain.mask[0] & (y < low) & (y > low - shadow)
    else:            # camera toward -y: hidden behind the +y face
        assert y[removed].min() > high
        expected = plain.mask[0] & (y > high) & (y < high + shadow)
    np.testing.assert_array_equal(removed, expected)
