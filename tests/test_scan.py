"""Tests for scanner.scan: metric conversion, normals and raw 16-bit values."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from scanner.calibration import Calibration, CalibrationError
from scanner.scan import RAW_MAX, Scan, ScanError, grid_normals, heights_to_raw, raw_to_heights

# pulses_per_mm=100, profile_distance_mm=0.25 -> 25 pulses per profile, y pitch 0.25 mm,
# while the x resolution is 0.4 mm: rows and columns have different pitches.
ANISO = Calibration(pulses_per_mm=100.0, profile_distance_mm=0.25, number_of_profiles=40,
                    x_resolution_mm=0.4, width_px=50, z_scale_mm=0.01, z_offset_mm=0.0)


def expected_xy(shape, x_res, y_pitch):
    rows, cols = np.indices(shape)
    return cols * x_res, rows * y_pitch


# -- metric conversion ------------------------------------------------------------------

def test_plane_at_known_height_thesis_calibration():
    cal = Calibration().with_shape((30, 40))
    scan = Scan(np.full(cal.shape, 12.34), cal)
    grid, valid = scan.to_grid()
    assert grid.shape == (30, 40, 3)
    assert valid.all()
    x, y = expected_xy(cal.shape, 0.5, 43.458 / 86.916)
    np.testing.assert_allclose(grid[..., 0], x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grid[..., 1], y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grid[..., 2], 12.34, rtol=0, atol=1e-12)
    assert grid[29, 39, 0] == pytest.approx(39 * 0.5)
    assert grid[29, 39, 1] == pytest.approx(29 * 0.5)


def test_plane_at_known_height_anisotropic_calibration():
    scan = Scan(np.full(ANISO.shape, 12.34), ANISO)
    points = scan.to_points()
    x, y = expected_xy(ANISO.shape, 0.4, 25.0 / 100.0)
    np.testing.assert_allclose(points[:, 0], x.ravel(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(points[:, 1], y.ravel(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(points[:, 2], 12.34, rtol=0, atol=1e-12)
    # the row pitch is the encoder's 0.25 mm, not the 0.4 mm column pitch
    grid, _ = scan.to_grid()
    np.testing.assert_allclose(np.diff(grid[:, 0, 1]), 0.25, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.diff(grid[0, :, 0]), 0.4, rtol=0, atol=1e-12)
    assert points[:, 1].max() == pytest.approx(39 * 0.25)
    assert points[:, 0].max() == pytest.approx(49 * 0.4)


def test_y_follows_pulses_per_profile_not_profile_distance():
    # pulses_per_profile 25.02 is accepted (within rounding of 100 * 0.25); y must use it.
    cal = Calibration(pulses_per_mm=100.0, profile_distance_mm=0.25, pulses_per_profile=25.02,
                      number_of_profiles=10, x_resolution_mm=0.4, width_px=5)
    grid, _ = Scan(np.full(cal.shape, 1.0), cal).to_grid()
    np.testing.assert_allclose(grid[:, 0, 1], np.arange(10) * 25.02 / 100.0, rtol=0, atol=1e-12)


def test_box_of_known_size():
    """A 10 x 6 mm box, 5 mm high, on a floor at 2 mm, comes back with its metric size."""
    floor, height = 2.0, 5.0
    heights = np.full(ANISO.shape, floor)
    c0, r0 = 10, 8
    n_cols = round(10.0 / 0.4)   # 25 columns of 0.4 mm
    n_rows = round(6.0 / 0.25)   # 24 rows of 0.25 mm
    heights[r0:r0 + n_rows, c0:c0 + n_cols] = floor + height
    points = Scan(heights, ANISO).to_points()
    top = points[points[:, 2] > floor + height / 2]
    assert len(top) == n_rows * n_cols
    x_extent = np.ptp(top[:, 0])
    y_extent = np.ptp(top[:, 1])
    assert abs(x_extent - 10.0) <= 0.4 + 1e-9
    assert abs(y_extent - 6.0) <= 0.25 + 1e-9
    assert x_extent == pytest.approx((n_cols - 1) * 0.4)
    assert y_extent == pytest.approx((n_rows - 1) * 0.25)
    assert top[:, 0].min() == pytest.approx(c0 * 0.4)
    assert top[:, 1].min() == pytest.approx(r0 * 0.25)
    box_height = top[:, 2].mean() - np.median(points[:, 2])
    assert box_height == pytest.approx(5.0, abs=1e-12)


def test_to_points_shape_equals_valid_count():
    rng = np.random.default_rng(0)
    heights = rng.uniform(1.0, 30.0, ANISO.shape)
    heights[rng.random(ANISO.shape) < 0.3] = np.nan
    scan = Scan(heights, ANISO)
    points = scan.to_points()
    n_valid = int(np.isfinite(heights).sum())
    assert 0 < n_valid < heights.size
    assert points.shape == (n_valid, 3)
    assert scan.valid.sum() == n_valid
    assert np.isfinite(points).all()
    # row-major order: points are the valid pixels in order, with their metric x, y
    rows, cols = np.nonzero(np.isfinite(heights))
    np.testing.assert_allclose(points[:, 0], cols * 0.4, rtol=0, atol=1e-12)
    np.testing.assert_allclose(points[:, 1], rows * 0.25, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(points[:, 2], heights[rows, cols])


def test_non_finite_heights_become_missing():
    heights = np.full(ANISO.shape, 3.0)
    heights[0, 0] = np.inf
    heights[1, 1] = -np.inf
    heights[2, 2] = np.nan
    scan = Scan(heights, ANISO)
    assert np.isnan(scan.heights[[0, 1, 2], [0, 1, 2]]).all()
    assert scan.valid.sum() == heights.size - 3
    assert scan.to_points().shape == (heights.size - 3, 3)


def test_scan_rejects_shape_that_disagrees_with_calibration():
    with pytest.raises(CalibrationError, match=r"my scan: image width 49 px disagrees with calibration width_px 50"):
        Scan(np.ones((40, 49)), ANISO, source="my scan")


@pytest.mark.parametrize("heights", [np.ones(5), np.ones((0, 3)), np.ones((2, 2, 2))])
def test_scan_rejects_non_2d_or_empty(heights):
    with pytest.raises(ScanError, match=r"my scan: a range image is a non-empty 2-D array"):
        Scan(heights, ANISO, source="my scan")


# -- Open3D cloud and normals ---------------------------------------------------------

def test_pointcloud_of_a_plane_has_upward_normals():
    scan = Scan(np.full(ANISO.shape, 7.5), ANISO)
    cloud = scan.to_pointcloud()
    assert isinstance(cloud, o3d.geometry.PointCloud)
    assert cloud.has_normals()
    points = np.asarray(cloud.points)
    normals = np.asarray(cloud.normals)
    assert points.shape == normals.shape == (ANISO.shape[0] * ANISO.shape[1], 3)
    np.testing.assert_allclose(points, scan.to_points(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(normals, np.tile([0.0, 0.0, 1.0], (len(normals), 1)), rtol=0, atol=1e-12)


@pytest.mark.parametrize("a", [0.3, -1.2])
def test_pointcloud_of_inclined_plane_in_x(a):
    x, _ = expected_xy(ANISO.shape, 0.4, 0.25)
    scan = Scan(10.0 + a * x, ANISO)
    cloud = scan.to_pointcloud()
    normals = np.asarray(cloud.normals)
    expected = np.array([-a, 0.0, 1.0]) / np.hypot(a, 1.0)
    np.testing.assert_allclose(normals, np.tile(expected, (len(normals), 1)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=0, atol=1e-12)


def test_inclined_plane_in_y_uses_the_row_pitch():
    b = 0.5
    _, y = expected_xy(ANISO.shape, 0.4, 0.25)
    normals = np.asarray(Scan(10.0 + b * y, ANISO).to_pointcloud().normals)
    expected = np.array([0.0, -b, 1.0]) / np.hypot(b, 1.0)
    np.testing.assert_allclose(normals, np.tile(expected, (len(normals), 1)), rtol=0, atol=1e-9)


def test_normals_next_to_missing_data_use_one_sided_differences():
    a, b = 0.3, -0.7
    x, y = expected_xy(ANISO.shape, 0.4, 0.25)
    heights = 10.0 + a * x + b * y
    heights[10:20, 15:30] = np.nan   # a hole: its border pixels have one neighbour per axis
    heights[:, 0] = np.nan           # a missing first column
    scan = Scan(heights, ANISO)
    normals = np.asarray(scan.to_pointcloud().normals)
    assert len(normals) == scan.valid.sum()
    expected = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    np.testing.assert_allclose(normals, np.tile(expected, (len(normals), 1)), rtol=0, atol=1e-9)


def test_grid_normals_of_a_step_tilt_towards_the_drop():
    heights = np.full((5, 5), 1.0)
    heights[:, 3:] = 2.0
    normals = grid_normals(heights, Calibration().with_shape((5, 5)))
    assert normals.shape == (5, 5, 3)
    # central difference across the step: (2 - 1) / (2 * 0.5) = 1 -> normal (-1, 0, 1)/sqrt(2)
    np.testing.assert_allclose(normals[2, 2], [-1 / np.sqrt(2), 0.0, 1 / np.sqrt(2)], atol=1e-12)
    np.testing.assert_allclose(normals[2, 0], [0.0, 0.0, 1.0], atol=1e-12)
    assert (normals[..., 2] > 0).all()


# -- raw 16-bit values ---------------------------------------------------------------

def test_raw_to_heights_and_back():
    rng = np.random.default_rng(0)
    cal = ANISO
    raw = rng.integers(0, RAW_MAX + 1, cal.shape).astype(np.uint16)
    raw[0, 0], raw[0, 1], raw[0, 2] = 0, 1, RAW_MAX
    raw[rng.random(cal.shape) < 0.2] = 0
    scan = Scan.from_raw(raw, cal, source="raw.png")
    assert scan.source == "raw.png"
    np.testing.assert_array_equal(np.isnan(scan.heights), raw == 0)
    valid = raw != 0
    np.testing.assert_allclose(scan.heights[valid], raw[valid] * 0.01, rtol=0, atol=1e-9)
    back = scan.to_raw()
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, raw)


def test_raw_round_trip_with_offset():
    cal = Calibration(number_of_profiles=3, width_px=4, z_scale_mm=0.02, z_offset_mm=-50.0)
    raw = np.array([[0, 1, 2, 3], [2500, 0, 65535, 40000], [100, 200, 300, 0]], dtype=np.uint16)
    heights = raw_to_heights(raw, cal)
    assert heights[1, 0] == pytest.approx(2500 * 0.02 - 50.0)   # 0 mm
    assert heights[0, 1] == pytest.approx(-49.98)
    assert heights[1, 2] == pytest.approx(65535 * 0.02 - 50.0)
    np.testing.assert_array_equal(np.isnan(heights), raw == 0)
    np.testing.assert_array_equal(heights_to_raw(heights, cal), raw)


def test_heights_round_trip_within_half_a_raw_step():
    rng = np.random.default_rng(0)
    heights = rng.uniform(0.5, 600.0, ANISO.shape)
    heights[rng.random(ANISO.shape) < 0.1] = np.nan
    scan = Scan(heights, ANISO)
    again = Scan.from_raw(scan.to_raw(), ANISO)
    np.testing.assert_array_equal(np.isnan(again.heights), np.isnan(heights))
    assert np.nanmax(np.abs(again.heights - heights)) <= 0.01 / 2 + 1e-9


def test_nan_becomes_raw_zero():
    heights = np.full(ANISO.shape, 5.0)
    heights[3, 4] = np.nan
    raw = Scan(heights, ANISO).to_raw()
    assert raw[3, 4] == 0
    assert (np.delete(raw.ravel(), 3 * 50 + 4) == 500).all()


@pytest.mark.parametrize("bad", [700.0, -1.0, 0.0])
def test_heights_out_of_16_bit_range_raise_naming_the_source(bad):
    heights = np.full(ANISO.shape, 5.0)
    heights[7, 7] = bad
    scan = Scan(heights, ANISO, source="scans/0001.npy")
    with pytest.raises(ScanError, match=r"^scans/0001\.npy: heights .* mm do not fit the 16-bit range "
                                        r"0\.010\.\.655\.350 mm"):
        scan.to_raw()


def test_heights_to_raw_names_the_source():
    with pytest.raises(ScanError, match=r"^bin\.csv: heights -3\.000\.\.5\.000 mm do not fit"):
        heights_to_raw(np.array([[5.0, -3.0]]), Calibration().with_shape((1, 2)), "bin.csv")
