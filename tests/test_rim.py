"""The bin's rim and walls are never a part: a given bin, or one estimated from the scan's wide tops."""

import numpy as np
import pytest

from registration.rim import InnerBox, RimConfig, estimate_inner_box, outside_bin, rim_exclusion
from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.pile import Bin
from scanner.scene import SceneConfig, scan_pile

from poses import lying_pose

CALIBRATION = Calibration()
CONFIG = RimConfig.for_part(24.0, CALIBRATION)


def rim_scene(bin: Bin, sensor: IVC3DConfig | None = None):
    from scanner.parts import bundled_bolt

    bolt = bundled_bolt()
    poses = np.array([lying_pose(bolt.mesh, 45.0, 50.0, 30.0)])
    config = SceneConfig(bin=bin, bin_walls=True, sensor=sensor or IVC3DConfig())
    return scan_pile(bolt, poses, config, np.random.default_rng(3), name="rim")


def wide_tops(heights: np.ndarray, diameter_mm: float = 24.0) -> np.ndarray:
    from registration.segment import SegmentConfig, oversized_tops

    config = SegmentConfig.for_part(diameter_mm, np.array([300, 600]), CALIBRATION)
    return oversized_tops(heights, CALIBRATION, config)


def test_a_scanned_rim_gives_the_bin_inside_within_a_pixel_or_two():
    bin = Bin((50.0, 50.0), (84.0, 80.0), 10.0, 20.0, 4.0)
    scene = rim_scene(bin, IVC3DConfig(camera_side=-1, triangulation_angle_deg=25.0))
    heights = scene.scan.heights
    box = estimate_inner_box(wide_tops(heights), CALIBRATION, CONFIG)
    assert box is not None
    np.testing.assert_allclose(box.centre_mm, bin.centre_mm, atol=1.0)
    assert sorted(box.size_mm) == pytest.approx(sorted(bin.inner_size_mm), abs=1.5)


def test_every_piece_of_the_rim_is_set_aside_even_a_corner_cut_off_by_missing_data():
    # the corner of a rim, cut from the rest by a dropout, is an L in depth the size of a bracket
    bin = Bin((50.0, 50.0), (84.0, 84.0), 10.0, 20.0, 4.0)
    heights = rim_scene(bin).scan.heights.copy()
    # the walls stand from 4 to 8 mm (pixels 8 to 16) on each side: gaps 10 mm from the -x, -y corner
    heights[36:38, :] = np.nan
    heights[:, 36:38] = np.nan
    aside = wide_tops(heights)
    corner = np.zeros(heights.shape, bool)
    corner[:36, :36] = np.isfinite(heights[:36, :36]) & (heights[:36, :36] > 25.0)
    assert corner.sum() > 20 and not (aside & corner).any()   # the oversized-top test alone misses the corner
    exclude, box = rim_exclusion(heights, aside, CALIBRATION, CONFIG, bin.floor_z_mm)
    assert box is not None
    assert exclude[corner].all()
    # ...and the bolt inside the bin stays searchable
    bolt_pixels = np.isfinite(heights) & (heights > 10.5) & ~aside & ~corner
    bolt_pixels[:38], bolt_pixels[-16:], bolt_pixels[:, :38], bolt_pixels[:, -16:] = False, False, False, False
    assert bolt_pixels.sum() > 100 and not exclude[bolt_pixels].any()


def test_an_empty_floor_or_a_scene_without_walls_is_no_bin():
    floor = np.full(CALIBRATION.shape, 10.0)
    assert estimate_inner_box(wide_tops(floor), CALIBRATION, CONFIG) is None
    exclude, box = rim_exclusion(floor, wide_tops(floor), CALIBRATION, CONFIG, floor_mm=10.0)
    assert box is None and not exclude.any()


def test_a_given_bin_sets_aside_its_walls_and_what_lies_outside():
    bin = Bin((50.0, 50.0), (60.2, 40.2), 10.0, 20.0, 4.0)
    outside = outside_bin(CALIBRATION.shape, CALIBRATION, bin)
    rows, cols = CALIBRATION.shape
    x = np.arange(cols) * CALIBRATION.x_pitch_mm
    y = np.arange(rows) * CALIBRATION.y_pitch_mm
    expected = ~((np.abs(x[None, :] - 50) <= 30.1) & (np.abs(y[:, None] - 50) <= 20.1))
    np.testing.assert_array_equal(outside, expected)
    turned = InnerBox((50.0, 50.0), (60.2, 40.2), 90.0).outside(CALIBRATION.shape, CALIBRATION)
    np.testing.assert_array_equal(turned, expected.T)


def test_a_rim_under_parts_heaped_above_it_is_found_layer_by_layer():
    # a bolt lying 8 mm above a 12 mm rim: the top-down search stops at the bolt's top, narrow enough to be a
    # part's, and sets nothing aside; the rim's pieces were then segmented as parts (development plate rim-0007:
    # four of the six candidates a scan looks at, no pick)
    from scanner.parts import bundled_bolt
    from registration.rim import frame_in_layers
    from registration.segment import SegmentConfig, wide_surfaces

    bin = Bin((50.0, 50.0), (84.0, 80.0), 10.0, 12.0, 4.0)
    bolt = bundled_bolt()
    poses = np.array([lying_pose(bolt.mesh, 45.0, 50.0, 30.0, floor=bin.rim_z_mm + 8.0)])
    scene = scan_pile(bolt, poses, SceneConfig(bin=bin, bin_walls=True), np.random.default_rng(3), name="rim")
    heights = scene.scan.heights
    exclude, box = rim_exclusion(heights, wide_tops(heights), CALIBRATION, CONFIG, bin.floor_z_mm)
    assert box is None and not exclude.any()
    segment = SegmentConfig.for_part(24.0, np.array([300, 600]), CALIBRATION)
    box = frame_in_layers(heights, wide_surfaces(heights, CALIBRATION, segment), CALIBRATION, CONFIG,
                          floor_mm=bin.floor_z_mm)
    assert box is not None
    np.testing.assert_allclose(box.centre_mm, bin.centre_mm, atol=1.0)
    assert sorted(box.size_mm) == pytest.approx(sorted(bin.inner_size_mm), abs=1.5)


def test_a_floor_round_a_heap_is_no_rim():
    # the floor seen round a heap in the middle of a scene without walls is a wide surface too
    from registration.rim import frame_in_layers
    from registration.segment import SegmentConfig, wide_surfaces

    heights = np.full(CALIBRATION.shape, 10.0)
    heights[40:160, 40:160] = 25.0       # a heap's flat top, 60 mm square, 15 mm above the floor
    segment = SegmentConfig.for_part(24.0, np.array([300, 600]), CALIBRATION)
    wide = wide_surfaces(heights, CALIBRATION, segment)
    assert wide[0, 0] and wide[100, 100]             # the floor and the heap's top are both wider than a part
    assert frame_in_layers(heights, wide, CALIBRATION, CONFIG, floor_mm=10.0) is None


def test_a_part_joined_to_the_rim_along_a_stretch_of_wall_leaves_the_bin_its_size():
    # a band 4 mm thick round a 90 mm bin, and a part at the rim's height joined to it along 20 mm of one wall,
    # reaching 20 mm into the bin (development bracket sequences of seeds 170000: a bracket standing by the wall;
    # a percentile of every band pixel's depth read the wall as 12 mm and the bin as 74.5 mm)
    pitch = CALIBRATION.x_pitch_mm
    band = np.zeros(CALIBRATION.shape, bool)
    outer, wall = round(1.0 / pitch), round(4.0 / pitch)          # the walls' outer faces 1 mm in from the scene's edge
    band[outer:-outer, outer:-outer] = True
    band[outer + wall:-outer - wall, outer + wall:-outer - wall] = False
    inside = band.shape[1] - outer - wall
    band[80:120, inside - round(20.0 / pitch):inside] = True
    box = estimate_inner_box(band, CALIBRATION, CONFIG)
    assert box is not None
    np.testing.assert_allclose(box.centre_mm, (49.75, 49.75), atol=0.5)
    # pixel centres: the band spans 97.5 mm from outermost to outermost, its wall 3.5 mm from outer edge to inner
    assert box.size_mm == pytest.approx((90.5, 90.5), abs=0.5)
