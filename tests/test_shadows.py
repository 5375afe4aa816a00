"""The camera read off a scan's shadows, and the strip a box hides from the camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.parts import bundled_bolt
from scanner.pile import Bin
from scanner.scene import SceneConfig, simulate_piles
from scanner.shadows import Camera, estimate_camera
from scanner.spikes import SpikeConfig, remove_spikes

SMALL_PILE = dict(parts=8, bin=Bin((50.0, 50.0), (70.0, 70.0)))
ANGLE_TOLERANCE_DEG = 2.0


@pytest.fixture(scope="module")
def part():
    return bundled_bolt()


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("angle", [20.0, 30.0, 40.0])
def test_estimate_camera_reads_side_and_angle_off_a_pile(part, angle, side):
    config = SceneConfig(**SMALL_PILE, sensor=IVC3DConfig(triangulation_angle_deg=angle, camera_side=side))
    seed = 300 + int(angle) + (0 if side > 0 else 1)
    scene = next(simulate_piles(1, seed=seed, config=config, part=part))
    calibration = scene.scan.calibration
    # as the pipeline sees the scan: spikes removed first
    heights = remove_spikes(scene.scan.heights, calibration.z_scale_mm, SpikeConfig()).heights
    camera = estimate_camera(heights, calibration)
    assert camera is not None
    assert camera.side == side
    assert camera.triangulation_angle_deg == pytest.approx(angle, abs=ANGLE_TOLERANCE_DEG)


def test_estimate_camera_finds_nothing_on_a_flat_plane():
    calibration = Calibration()
    heights = np.full(calibration.shape, 10.0)
    assert estimate_camera(heights, calibration) is None


def test_estimate_camera_takes_dropouts_on_a_flat_plane_for_no_shadows():
    calibration = Calibration()
    rng = np.random.default_rng(3)
    heights = 10.0 + rng.normal(0.0, 0.05, calibration.shape)
    holes = rng.random(calibration.shape) < 0.05
    heights[holes] = np.nan
    assert estimate_camera(heights, calibration) is None


def _box_on_floor(height_mm: float):
    """A 60 x 20 px scan at 0.5 mm: floor at 10 mm, a box `height_mm` high on rows 25-34, cols 5-14."""
    calibration = Calibration(number_of_profiles=60, width_px=20)
    floor = 10.0
    heights = np.full(calibration.shape, floor)
    rows, cols = slice(25, 35), slice(5, 15)
    heights[rows, cols] = floor + height_mm
    box = np.zeros(calibration.shape, bool)
    box[rows, cols] = True
    return heights, box, calibration, rows, cols


def _expected_strip(calibration, rows, cols, height_mm, angle_deg, side):
    """Floor pixels closer to the box than height * tan(angle), on the side away from the camera."""
    length_px = height_mm * math.tan(math.radians(angle_deg)) / calibration.y_pitch_mm
    expected = np.zeros(calibration.shape, bool)
    r = np.arange(calibration.shape[0])
    # camera toward +y: the box hides floor rows before it (smaller y); toward -y: after it
    distance = rows.start - r if side > 0 else r - (rows.stop - 1)
    strip = (distance >= 1) & (distance < length_px)
    expected[np.ix_(strip, np.arange(cols.start, cols.stop))] = True
    return expected, length_px


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("angle, height", [(30.0, 5.0), (20.0, 7.3), (40.0, 4.1)])
def test_hidden_marks_the_floor_strip_behind_a_box(angle, height, side):
    heights, box, calibration, rows, cols = _box_on_floor(height)
    camera = Camera(angle, side)
    hidden = camera.hidden(heights, heights, calibration)
    expected, length_px = _expected_strip(calibration, rows, cols, height, angle, side)
    assert abs(length_px - round(length_px)) > 0.1  # the strip's end does not fall on a pixel
    assert expected.sum() == int(math.ceil(length_px) - 1) * (cols.stop - cols.start)
    np.testing.assert_array_equal(hidden, expected)
    assert not (hidden & box).any()


def test_hidden_strip_grows_with_the_angle():
    heights, _, calibration, _, cols = _box_on_floor(5.0)
    lengths = [Camera(a, 1).hidden(heights, heights, calibration)[:, cols.start].sum() for a in (20.0, 30.0, 40.0)]
    assert lengths[0] < lengths[1] < lengths[2]


def test_hidden_tests_only_the_given_surface_and_respects_the_margin():
    heights, box, calibration, rows, cols = _box_on_floor(5.0)
    floor_only = np.where(box, np.nan, heights)
    camera = Camera(30.0, 1)
    # the box as occluder, the floor as the surface tested: the same strip
    hidden = camera.hidden(floor_only, heights, calibration)
    expected, _ = _expected_strip(calibration, rows, cols, 5.0, 30.0, 1)
    np.testing.assert_array_equal(hidden, expected)
    # an occluder must stand margin_mm above the line of sight: the strip shortens by margin * tan(angle)
    margin = 2.0
    shorter, _ = _expected_strip(calibration, rows, cols, 5.0 - margin, 30.0, 1)
    np.testing.assert_array_equal(camera.hidden(floor_only, heights, calibration, margin_mm=margin), shorter)
    # without occluders nothing is hidden
    assert not camera.hidden(floor_only, np.full(heights.shape, np.nan), calibration).any()
