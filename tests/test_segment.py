"""Segmentation of the topmost part (thesis §3.4): each step on hand-made arrays, then whole scans."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skimage import measure, morphology

from database.build import DatabaseConfig, build_database
from registration.locate import LocateConfig
from registration.segment import (Regions, SegmentConfig, algorithm_one, algorithm_two, beyond_window, bridge,
                                  crop_window, cut_below, depth_edges, floor_labels, label_regions, oversized_tops,
                                  reclaim_edges, segment_topmost, split_at_necks, surface_peak)
from scanner.calibration import Calibration
from scanner.compiled import in_labels
from scanner.ivc3d import IVC3DConfig
from scanner.scene import SceneConfig, scan_pile, simulate_piles
from scanner.spikes import remove_spikes

from helpers import benchmark_sequence_scene, random_heights
from poses import FLOOR_MM, lying_flat, lying_pose, resting_on


# -- reference: Matlab's bwmorph(bw, 'bridge') ---------------------------------------------------------------------
def matlab_bridge(mask: np.ndarray) -> np.ndarray:
    """bwmorph(mask, 'bridge') by the rules of Pratt's "Digital Image Processing" that Matlab's and
    Octave's lookup tables encode (119 of the 256 neighbourhoods of a 0-pixel set it).

    Neighbours, counter-clockwise from east: x0 E, x1 NE, x2 N, x3 NW, x4 W, x5 SW, x6 S, x7 SE.
    """
    padded = np.pad(mask.astype(bool), 1)
    out = mask.astype(bool).copy()
    for r, c in zip(*np.nonzero(~out)):
        n = padded[r:r + 3, c:c + 3]
        x = [n[1, 2], n[0, 2], n[0, 1], n[0, 0], n[1, 0], n[2, 0], n[2, 1], n[2, 2]]

        def only(*on):
            return all(x[i] == (i in on) for i in range(8))

        # two diagonal corners on one side, nothing else: not bridged
        corners_only = only(1, 3) or only(3, 5) or only(5, 7) or only(1, 7)
        out[r, c] = bool(
            (not x[2] and not x[6] and (x[3] or x[4] or x[5]) and (x[0] or x[1] or x[7]) and not corners_only)
            or (not x[0] and not x[4] and (x[1] or x[2] or x[3]) and (x[5] or x[6] or x[7]) and not corners_only)
            or (not x[0] and not x[6] and x[7] and (x[2] or x[3] or x[4]))
            or (not x[0] and not x[2] and x[1] and (x[4] or x[5] or x[6]))
            or (not x[2] and not x[4] and x[3] and (x[0] or x[6] or x[7]))
            or (not x[4] and not x[6] and x[5] and (x[0] or x[1] or x[2])))
    return out


def _neighbourhoods() -> list[np.ndarray]:
    """All 256 3 x 3 masks with an unset centre."""
    ring = [(1, 2), (0, 2), (0, 1), (0, 0), (1, 0), (2, 0), (2, 1), (2, 2)]
    masks = []
    for bits in range(256):
        m = np.zeros((3, 3), bool)
        for i, (r, c) in enumerate(ring):
            m[r, c] = bool(bits >> i & 1)
        masks.append(m)
    return masks


def test_reference_bridge_sets_119_neighbourhoods():
    # the count Octave's bwmorph test asserts for the same table
    assert sum(matlab_bridge(m)[1, 1] for m in _neighbourhoods()) == 119


# -- bridge ----------------------------------------------------------------------------------------------------------
def test_bridge_joins_two_diagonal_pixels_across_a_gap():
    mask = np.zeros((5, 5), bool)
    mask[1, 1] = mask[3, 3] = True
    assert measure.label(mask, connectivity=2).max() == 2
    bridged = bridge(mask)
    assert bridged[2, 2]
    assert measure.label(bridged, connectivity=2).max() == 1
    assert bridged.sum() == 3  # nothing but the gap is set


def test_bridge_joins_two_pixels_across_a_straight_gap():
    mask = np.zeros((5, 5), bool)
    mask[2, 1] = mask[2, 3] = True
    bridged = bridge(mask)
    assert bridged[2, 2]
    assert measure.label(bridged, connectivity=2).max() == 1
    assert not bridged[:, 0].any() and not bridged[:, 4].any()


def test_bridge_matches_the_matlab_documentation_example():
    mask = np.array([[1, 0, 0], [1, 0, 1], [0, 0, 1]], bool)
    np.testing.assert_array_equal(bridge(mask), np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], bool))


def test_bridge_does_not_set_a_pixel_with_one_neighbour():
    for r, c in [(0, 0), (0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1), (2, 2)]:
        mask = np.zeros((3, 3), bool)
        mask[r, c] = True
        np.testing.assert_array_equal(bridge(mask), mask)


def test_bridge_keeps_set_pixels_and_leaves_solid_blocks_alone():
    mask = np.zeros((8, 8), bool)
    mask[2:6, 2:6] = True
    np.testing.assert_array_equal(bridge(mask), mask)
    rng = np.random.default_rng(0)
    random = rng.random((20, 20)) < 0.3
    assert (bridge(random) >= random).all()


def test_bridge_does_not_set_a_pixel_whose_neighbours_already_touch():
    # N and E touch diagonally: nothing to bridge (Matlab leaves the centre unset)
    corner = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]], bool)
    np.testing.assert_array_equal(bridge(corner), matlab_bridge(corner))
    np.testing.assert_array_equal(bridge(corner), corner)
    # Matlab's exceptions: two pixels across a straight gap, or two corners on one side, are joined
    # along the line between them only
    straight = np.array([[0, 0, 0], [1, 0, 1], [0, 0, 0]], bool)
    np.testing.assert_array_equal(bridge(straight), np.array([[0, 0, 0], [1, 1, 1], [0, 0, 0]], bool))
    corners = np.array([[1, 0, 1], [0, 0, 0], [0, 0, 0]], bool)
    np.testing.assert_array_equal(bridge(corners), np.array([[1, 1, 1], [0, 0, 0], [0, 0, 0]], bool))


def test_bridge_equals_matlab_bwmorph_bridge():
    for m in _neighbourhoods():
        np.testing.assert_array_equal(bridge(m), matlab_bridge(m), err_msg=str(m.astype(int)))
    rng = np.random.default_rng(1)
    random = rng.random((30, 30)) < 0.3
    np.testing.assert_array_equal(bridge(random), matlab_bridge(random))


# -- depth_edges, label_regions -----------------------------------------------------------------------------------------
def _expected_edges(heights: np.ndarray, jump: float, missing_counts: bool) -> np.ndarray:
    """Edges written out pixel by pixel: a valid pixel with an 8-neighbour (inside the image) more than `jump`
    away, or (if `missing_counts`) a missing 8-neighbour."""
    rows, cols = heights.shape
    out = np.zeros(heights.shape, bool)
    for r in range(rows):
        for c in range(cols):
            if not np.isfinite(heights[r, c]):
                continue
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (dr, dc) == (0, 0) or not (0 <= rr < rows and 0 <= cc < cols):
                        continue
                    other = heights[rr, cc]
                    if np.isfinite(other) and abs(heights[r, c] - other) > jump:
                        out[r, c] = True
                    if missing_counts and not np.isfinite(other):
                        out[r, c] = True
    return out


def test_depth_edges_mark_exactly_the_pixels_beside_a_height_step():
    heights = np.full((8, 10), 5.0)
    heights[:, 5:] = 7.0         # a 2 mm step: edge at jump 1
    heights[:, 8:] = 7.5         # a 0.5 mm step: no edge
    heights[6, 1] = 5.9          # a 0.9 mm bump: no edge
    edges = depth_edges(heights, 1.0)
    expected = np.zeros(heights.shape, bool)
    expected[:, 4:6] = True
    np.testing.assert_array_equal(edges, expected)
    np.testing.assert_array_equal(edges, _expected_edges(heights, 1.0, missing_counts=False))
    # a step equal to the jump is not an edge (strictly more than jump_mm)
    assert not depth_edges(heights, 2.0).any()


def test_depth_edges_never_mark_missing_pixels():
    heights = np.full((6, 6), 5.0)
    heights[2:4, 2:4] = np.nan
    heights[0, :] = 20.0
    edges = depth_edges(heights, 1.0)
    assert not edges[~np.isfinite(heights)].any()
    assert edges[0].all() and edges[1].all()


def test_missing_data_makes_no_depth_edge():
    # labels are taken over valid pixels only, so a hole separates them without edges eating into the part
    heights = np.full((8, 8), 5.0)
    heights[3, 4] = np.nan
    assert not depth_edges(heights, 1.0).any()
    heights[6, 6] = 9.0  # a step next to the hole's neighbours still is one
    edges = depth_edges(heights, 1.0)
    expected = np.zeros(heights.shape, bool)
    expected[5:8, 5:8] = True
    np.testing.assert_array_equal(edges, expected)


def test_label_regions_split_two_touching_boxes_of_different_height():
    heights = np.full((20, 30), 5.0)
    heights[:, 15:] = 8.0
    labels = label_regions(heights, np.ones(heights.shape, bool), 1.0)
    assert labels.max() == 2
    left, right = np.unique(labels[:, :12]), np.unique(labels[:, 18:])
    assert len(left) == 1 and len(right) == 1 and left[0] != right[0] and 0 not in (left[0], right[0])
    # the step's pixels (edges, dilated) belong to neither
    assert (labels[:, 13:17] == 0).all()
    # a step below the jump does not split them
    assert label_regions(heights, np.ones(heights.shape, bool), 3.5).max() == 1


def test_label_regions_leave_out_pixels_not_kept():
    heights = np.full((10, 10), 5.0)
    keep = np.ones(heights.shape, bool)
    keep[:, 5] = False
    labels = label_regions(heights, keep, 1.0)
    assert (labels[~keep] == 0).all()
    assert labels.max() == 2


def _random_heights(seed: int, count: int = 25):
    """Seeded random height maps: rough slopes with steps and missing pixels, 1 to 39 px a side."""
    return random_heights(seed, count, largest_px=40, sigma_mm=1.5, missing=0.4)


def test_depth_edges_equal_the_pixel_by_pixel_reference_on_random_maps():
    for heights in _random_heights(11):
        np.testing.assert_array_equal(depth_edges(heights, 1.0), _expected_edges(heights, 1.0, missing_counts=False))


def test_label_regions_equal_the_scikit_image_pipeline_on_random_maps():
    """Edges dilated by skimage's 8-connected dilation, bridged, and the rest labelled 4-connected by skimage."""
    rng = np.random.default_rng(12)
    for heights in _random_heights(12, 40):
        keep = np.isfinite(heights) & (rng.random(heights.shape) < 0.95)
        if rng.random() < 0.5:  # a band of the map only, as oversized_tops labels
            keep &= heights > np.nanpercentile(heights, 70) if np.isfinite(heights).any() else keep
        edges = depth_edges(np.where(keep, heights, np.nan), 2.0)
        expected = measure.label(keep & ~matlab_bridge(morphology.dilation(edges, np.ones((3, 3), bool))),
                                 connectivity=1)
        np.testing.assert_array_equal(label_regions(heights, keep, 2.0), expected)


def test_regions_tell_what_regionprops_tells():
    rng = np.random.default_rng(13)
    for heights in _random_heights(13, 10):
        labels = measure.label(np.isfinite(heights), connectivity=1)
        labels[labels == 2] = 0  # a label with no pixels is left out
        regions = Regions(labels)
        props = measure.regionprops(labels)
        assert list(regions) == [r.label for r in props]
        values = rng.normal(size=labels.shape)
        for r in props:
            assert regions.area(r.label) == r.area and regions.bbox(r.label) == r.bbox
            np.testing.assert_array_equal(regions.coords(r.label), r.coords)
            np.testing.assert_array_equal(regions.values(values, r.label), values[tuple(r.coords.T)])
            assert regions.highest(values)[r.label] == values[tuple(r.coords.T)].max()
        np.testing.assert_array_equal(in_labels(labels, [1, 3]), np.isin(labels, [1, 3]))


# -- cut_below, crop_window ---------------------------------------------------------------------------------------------
def test_cut_below_keeps_valid_pixels_within_the_depth_of_the_top():
    heights = np.array([[30.0, 25.0, 20.0], [np.nan, 20.01, 19.99], [10.0, 29.0, np.nan]])
    keep = cut_below(heights, 30.0, 10.0)
    np.testing.assert_array_equal(keep, [[True, True, False], [False, True, False], [False, True, False]])


def test_crop_window_in_the_middle():
    calibration = Calibration()  # 0.5 mm both ways
    window = crop_window((40, 50), (20, 25), 2.0, calibration)
    assert window == (slice(16, 25), slice(21, 30))


def test_crop_window_clips_at_the_borders():
    calibration = Calibration()
    assert crop_window((10, 12), (1, 10), 1.0, calibration) == (slice(0, 4), slice(8, 12))
    assert crop_window((10, 12), (9, 0), 1.0, calibration) == (slice(7, 10), slice(0, 3))


def test_crop_window_takes_rows_from_y_and_columns_from_x():
    calibration = Calibration(profile_distance_mm=1.0)  # rows 1 mm apart, columns 0.5 mm
    assert calibration.y_pitch_mm == pytest.approx(1.0)
    # half 1.2 mm: ceil(1.2) = 2 rows, ceil(2.4) = 3 columns
    assert crop_window((20, 20), (10, 10), 1.2, calibration) == (slice(8, 13), slice(7, 14))


# -- SegmentConfig.for_part ---------------------------------------------------------------------------------------
def test_segment_config_for_part_derives_its_thresholds():
    calibration = Calibration(profile_distance_mm=1.0)  # the coarser pitch, 1 mm, sets the jump
    config = SegmentConfig.for_part(24.0, np.array([500, 800, 1000]), calibration)
    assert config.cut_depth_mm == config.window_half_mm == 24.0
    assert config.edge_jump_mm == pytest.approx(math.tan(math.radians(75.0)))
    assert config.fine_edge_jump_mm == pytest.approx(config.edge_jump_mm / 2)
    assert (config.min_area_px, config.max_area_px, config.fragment_area_px) == (200, 1100, 50)
    assert config.join_distance_mm == 12.0
    assert config.max_top_extent_mm == pytest.approx(26.4)


# -- oversized_tops ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def box_config():
    """The thresholds of a part 27 mm across: tops wider than 30 mm are set aside."""
    return SegmentConfig(cut_depth_mm=27.0, window_half_mm=27.0, edge_jump_mm=1.87, fine_edge_jump_mm=0.93,
                         min_area_px=200, max_area_px=1000, fragment_area_px=50, join_distance_mm=13.5,
                         max_top_extent_mm=30.0)


def test_oversized_tops_set_aside_a_rim_higher_than_a_small_box(box_config):
    calibration = Calibration()
    heights = np.full(calibration.shape, FLOOR_MM)
    rim = np.zeros(calibration.shape, bool)
    rim[:16], rim[-16:], rim[:, :16], rim[:, -16:] = True, True, True, True   # 8 mm wide
    heights[rim] = 45.0
    box = np.zeros(calibration.shape, bool)
    box[90:110, 90:110] = True     # 10 x 10 mm, a part's size
    heights[box] = 20.0
    aside = oversized_tops(heights, calibration, box_config)
    assert not (aside & ~rim).any()      # neither the box nor the floor
    assert (aside & rim).sum() >= 0.75 * rim.sum()  # all but the edge along its inside


def test_oversized_tops_set_aside_an_empty_flat_floor_entirely(box_config):
    calibration = Calibration()
    rng = np.random.default_rng(2)
    heights = FLOOR_MM + rng.normal(0.0, 0.02, calibration.shape)
    aside = oversized_tops(heights, calibration, box_config)
    assert aside.all()


def test_oversized_tops_keep_a_part_sized_box(box_config):
    calibration = Calibration()
    heights = np.full(calibration.shape, FLOOR_MM)
    heights[60:92, 60:92] = 25.0   # 16 x 16 mm: a diagonal of 22.6 mm
    aside = oversized_tops(heights, calibration, box_config)
    assert not aside.any()


def test_oversized_tops_set_aside_a_wide_top_but_stop_at_the_part_below(box_config):
    calibration = Calibration()
    heights = np.full(calibration.shape, FLOOR_MM)
    plate = np.zeros(calibration.shape, bool)
    plate[20:50, 20:120] = True   # 15 x 50 mm plate: too wide for a part
    heights[plate] = 30.0
    heights[120:150, 120:150] = 22.0  # a part-sized box lower down
    aside = oversized_tops(heights, calibration, box_config)
    assert (aside & plate).sum() >= 0.75 * plate.sum()
    assert not (aside & ~plate).any()


# -- algorithm_one ------------------------------------------------------------------------------------------------------
def _two_labels():
    labels = np.zeros((30, 30), int)
    heights = np.full((30, 30), np.nan)
    labels[2:12, 2:12] = 1            # 100 px, low
    heights[2:12, 2:12] = 5.0
    labels[15:20, 15:25] = 2          # 50 px, highest
    heights[15:20, 15:25] = 9.0
    return labels, heights


def _areas(min_area: int, max_area: int) -> SegmentConfig:
    return SegmentConfig(cut_depth_mm=10.0, window_half_mm=10.0, edge_jump_mm=1.0, fine_edge_jump_mm=0.5,
                         min_area_px=min_area, max_area_px=max_area, fragment_area_px=5, join_distance_mm=5.0)


def test_algorithm_one_returns_the_highest_label_of_a_parts_area():
    labels, heights = _two_labels()
    assert algorithm_one(labels, heights, _areas(40, 80)) == 2
    assert algorithm_one(labels, heights, _areas(50, 50)) == 2   # both bounds inclusive


def test_algorithm_one_returns_none_when_the_highest_label_is_not_a_parts_area():
    labels, heights = _two_labels()
    assert algorithm_one(labels, heights, _areas(51, 200)) is None   # too small, though label 1 would fit
    assert algorithm_one(labels, heights, _areas(10, 49)) is None    # too large
    assert algorithm_one(np.zeros((5, 5), int), np.zeros((5, 5)), _areas(1, 10)) is None


# -- algorithm_two ------------------------------------------------------------------------------------------------------
def _fragments():
    """Labels of a head (1), its shank (2), a far fragment (3), a low fragment beside the head (4),
    a floor-sized label (5), a long thin strip (6) and a speck (7), on a 0.5 mm grid; cut at 0 mm."""
    shape = (100, 100)
    labels = np.zeros(shape, int)
    heights = np.full(shape, np.nan)

    def put(label, rows, cols, z):
        labels[rows, cols] = label
        heights[rows, cols] = z

    put(1, slice(40, 50), slice(40, 50), 20.0)   # head: centre (44.5, 44.5) px
    put(2, slice(42, 48), slice(52, 72), 15.0)   # shank: centre (44.5, 61.5) px, 8.5 mm from the head's
    put(3, slice(5, 15), slice(5, 15), 18.0)     # 27.9 mm away
    put(4, slice(55, 65), slice(40, 50), 3.0)    # 7.5 mm away, but 3 < 0.2 * 20 above the cut
    put(5, slice(80, 100), slice(0, 100), 25.0)  # 2000 px: more than a part
    put(6, slice(30, 31), slice(0, 100), 30.0)   # 100 px, but 50 mm long
    put(7, slice(60, 62), slice(80, 82), 40.0)   # 4 px: smaller than a fragment
    return labels, heights


@pytest.fixture(scope="module")
def fragment_config():
    return SegmentConfig(cut_depth_mm=27.0, window_half_mm=27.0, edge_jump_mm=1.87, fine_edge_jump_mm=0.93,
                         min_area_px=200, max_area_px=1000, fragment_area_px=20, join_distance_mm=13.6,
                         master_fraction=0.2, max_top_extent_mm=30.0)


def test_algorithm_two_joins_head_and_shank_and_drops_the_rest(fragment_config):
    labels, heights = _fragments()
    joined = algorithm_two(labels, heights, 0.0, Calibration(), fragment_config)
    assert joined[0] == 1          # the master: highest mean among the kept labels
    assert sorted(joined) == [1, 2]


def test_algorithm_two_does_not_join_a_shank_beyond_the_join_distance(fragment_config):
    labels, heights = _fragments()
    shank = labels == 2
    labels[shank], heights[shank] = 0, np.nan
    labels[42:48, 75:95], heights[42:48, 75:95] = 2, 15.0   # centre 40 px = 20 mm from the head's
    assert sorted(algorithm_two(labels, heights, 0.0, Calibration(), fragment_config)) == [1]


def test_algorithm_two_measures_heights_above_the_cut(fragment_config):
    labels, heights = _fragments()
    # 3 mm above a cut at -10 mm is 13 above it: over 0.2 * 30, and the low fragment joins
    joined = algorithm_two(labels, heights, -10.0, Calibration(), fragment_config)
    assert sorted(joined) == [1, 2, 4]


def test_algorithm_two_returns_nothing_without_fragments(fragment_config):
    labels = np.zeros((20, 20), int)
    labels[5:7, 5:7] = 1
    heights = np.where(labels > 0, 10.0, np.nan)
    assert algorithm_two(labels, heights, 0.0, Calibration(), fragment_config) == []


def test_beyond_window_names_the_labels_that_run_past_an_inner_side():
    labels = np.zeros((10, 12), int)
    labels[0, 2:5] = 1       # on the top side
    labels[4:6, 4:6] = 2     # inside
    labels[3:7, 11] = 3      # on the right side
    labels[9, 6] = 4         # on the bottom side
    inner = (slice(20, 30), slice(20, 32))
    assert beyond_window(labels, inner, (100, 100)).tolist() == [1, 3, 4]
    # sides on the scan's own border are not the window's: a part may lie against them
    at_corner = (slice(0, 10), slice(88, 100))
    assert beyond_window(labels, at_corner, (100, 100)).tolist() == [4]
    assert beyond_window(labels, (slice(0, 10), slice(0, 12)), (10, 12)).tolist() == []


def test_floor_labels_name_the_labels_whose_mean_height_is_below_the_floors_top():
    labels = np.zeros((10, 10), int)
    heights = np.full((10, 10), np.nan)
    labels[0:3, 0:3], heights[0:3, 0:3] = 1, 10.2     # floor, within its clearance
    labels[5:8, 0:3], heights[5:8, 0:3] = 2, 10.2     # the same, with a pixel of a part's edge in it:
    heights[5, 0] = 12.0                              # mean 10.4, still floor
    labels[0:3, 5:8], heights[0:3, 5:8] = 3, 12.0     # a part lying flat, above the clearance
    labels[5:8, 5:8], heights[5:8, 5:8] = 4, 10.2     # floor, but for a missing pixel (it counts for nothing)
    heights[6, 6] = np.nan
    labels[9, 9] = 0
    assert floor_labels(labels, heights, 10.5).tolist() == [1, 2, 4]
    assert floor_labels(labels, heights, 10.1).tolist() == []
    assert floor_labels(np.zeros((4, 4), int), np.zeros((4, 4)), 10.5).tolist() == []


# -- reclaim_edges ------------------------------------------------------------------------------------------------
def test_reclaim_edges_grows_back_over_the_same_surface_only():
    heights = np.full((12, 12), 5.0)
    heights[:, 8:] = 9.0                         # a real edge at column 8
    mask = np.zeros(heights.shape, bool)
    mask[4:8, 3:6] = True
    grown = reclaim_edges(mask, heights, 0.93, pixels=2)
    expected = np.zeros(heights.shape, bool)
    expected[2:10, 1:8] = True
    np.testing.assert_array_equal(grown, expected)


def _rolled_reclaim(mask, heights, jump_mm, pixels=2):
    """The plain reference: whole-array shifts by np.roll, which reach round the image's sides."""
    grown = mask.copy()
    for _ in range(pixels):
        front = morphology.dilation(grown, np.ones((3, 3), bool)) & ~grown & np.isfinite(heights)
        if not front.any():
            break
        close = np.zeros(heights.shape, bool)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == dc == 0:
                    continue
                neighbour_in = np.roll(np.roll(grown, dr, axis=0), dc, axis=1)
                neighbour_z = np.roll(np.roll(heights, dr, axis=0), dc, axis=1)
                with np.errstate(invalid="ignore"):
                    close |= neighbour_in & (np.abs(heights - neighbour_z) <= jump_mm)
        grown |= front & close
    return grown


def test_reclaim_edges_equals_the_whole_array_reference_on_random_maps():
    rng = np.random.default_rng(14)
    for heights in _random_heights(14, 40):
        mask = np.isfinite(heights) & (rng.random(heights.shape) < 0.2)
        mask[:, -1] |= np.isfinite(heights[:, -1]) & (rng.random(heights.shape[0]) < 0.5)  # at a side: the roll
        for pixels in (1, 2, 3):
            np.testing.assert_array_equal(reclaim_edges(mask, heights, 1.0, pixels),
                                          _rolled_reclaim(mask, heights, 1.0, pixels))


# -- split_at_necks ------------------------------------------------------------------------------------------------
def _discs(*discs, shape=(80, 120)):
    """(mask, [disc masks]) of discs given as (row, col, radius) px."""
    rows, cols = np.ogrid[:shape[0], :shape[1]]
    each = [(rows - r) ** 2 + (cols - c) ** 2 <= radius ** 2 for r, c, radius in discs]
    return np.logical_or.reduce(each), each


def test_split_at_necks_parts_two_discs_joined_by_a_narrow_bridge_where_it_is_narrowest():
    mask, (left, right) = _discs((40, 30, 16), (40, 85, 16))
    mask[38:43, 30:86] = True                           # a 5 px bridge between them
    pieces = split_at_necks(mask, 0.5, 100)
    assert len(pieces) == 2
    np.testing.assert_array_equal(np.logical_or.reduce(pieces), mask)
    assert not (pieces[0] & pieces[1]).any()
    first, second = (pieces[0], pieces[1]) if pieces[0][40, 30] else (pieces[1], pieces[0])
    assert (first & left).sum() == left.sum() and (second & right).sum() == right.sum()
    # each keeps half the bridge: the cut lies at its middle, 27 or 28 px from either centre
    assert abs(int((first & ~left).sum()) - int((second & ~right).sum())) <= 5


def test_split_at_necks_leaves_a_part_without_a_neck_whole():
    disc, _ = _discs((40, 60, 20))
    plate = np.zeros((80, 120), bool)
    plate[10:70, 20:100] = True
    plate[20:30, 70:80] = False                         # a hole near one side narrows it, but not to a neck
    for mask in (disc, plate, np.zeros((80, 120), bool)):
        assert split_at_necks(mask, 0.5, 100) == []


def test_split_at_necks_leaves_out_pieces_smaller_than_asked_and_a_split_into_one_piece():
    mask, _ = _discs((40, 30, 16), (40, 70, 6))
    mask[39:42, 30:70] = True
    assert len(split_at_necks(mask, 0.3, 50)) == 2      # the small disc is a piece of 113 px...
    assert split_at_necks(mask, 0.3, 200) == []         # ...which is too small: one piece is no split
    pieces = split_at_necks(mask, 0.3, 50, max_piece_px=500)
    assert len(pieces) == 1 and pieces[0].sum() < 200   # the large one is more than a part: the small one is left


# -- the window's peak ------------------------------------------------------------------------------------------------
def _fragment_beside_a_block() -> np.ndarray:
    """A floor at 0 mm; a block at 10 mm of 400 px; a face rising 2.5 mm a pixel to 17 mm, all depth edges; and,
    highest of all, a fragment at 20 mm of 25 px (the top of a part lying under others)."""
    heights = np.zeros((160, 160))
    heights[70:90, 20:40] = 10.0
    heights[100:110, 60:63] = 12.0 + 2.5 * np.arange(3)
    heights[60:65, 120:125] = 20.0
    return heights


def test_surface_peak_is_the_highest_point_of_a_label_the_algorithms_can_take_not_of_edges_or_a_fragment(box_config):
    heights = _fragment_beside_a_block()
    keep = np.ones(heights.shape, bool)
    row, col = surface_peak(heights, keep, box_config)
    assert 70 <= row < 90 and 20 <= col < 40       # the block, below the fragment and the steep face
    assert surface_peak(heights, heights > 11.0, box_config) in {(r, c) for r in range(60, 65) for c in range(120, 125)}


def test_a_top_that_is_no_surface_gets_one_window_then_the_window_is_centred_on_a_surface(box_config):
    # the fragment lies 85 mm from the block: a window centred on it (27 mm to a side) does not reach the block
    heights = _fragment_beside_a_block()
    first = segment_topmost(heights, Calibration(), box_config, max_spike_px=10)
    assert first.peak[0] in range(60, 65) and first.peak[1] in range(120, 125)
    assert not first.mask[70:90, 20:40].any()      # the thesis's window: round the highest pixel
    again = segment_topmost(heights, Calibration(), box_config, max_spike_px=10, centred={first.peak})
    assert again.algorithm == 1 and again.mask[70:90, 20:40].all() and not again.mask[60:65, 120:125].any()
    assert 70 <= again.peak[0] < 90 and 20 <= again.peak[1] < 40


# -- segment_topmost on scans -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def segment_config(bolt):
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    return LocateConfig.for_database(database).segment


NOISE_FREE = SceneConfig(parts=1, sensor=IVC3DConfig().noise_free())


@pytest.mark.parametrize("yaw", [0.0, 30.0, 60.0, 90.0])
def test_segment_topmost_takes_a_lying_bolt_and_nothing_else(bolt, segment_config, yaw):
    pose = lying_pose(bolt.mesh, 50.0, 50.0, yaw)
    scene = scan_pile(bolt, pose[None], NOISE_FREE, np.random.default_rng(0))
    visible = (scene.virtual.hit_id == 0) & scene.virtual.measured
    candidate = segment_topmost(scene.scan.heights, scene.scan.calibration, segment_config)
    assert candidate is not None
    assert (candidate.mask & visible).sum() >= 0.8 * visible.sum()
    assert not (candidate.mask & ~visible).any()
    assert candidate.algorithm in (1, 2)
    # the true top: the virtual plane lowered in raw steps (0.01 mm) until more than 100 px lie above it
    # (heights are multiples of the step: compared to half a step)
    heights = scene.scan.heights
    assert (heights > candidate.top_mm - 0.005).sum() > 100
    assert (heights > candidate.top_mm + 0.015).sum() <= 100


@pytest.fixture(scope="module")
def crossed(bolt):
    """Two bolts: one lying, the other lying across it, centre over centre."""
    lower = lying_pose(bolt.mesh, 50.0, 50.0, 0.0)
    upper = resting_on(bolt.mesh, lower, lying_pose(bolt.mesh, 50.0, 50.0, 90.0))
    scene = scan_pile(bolt, np.array([lower, upper]), NOISE_FREE, np.random.default_rng(0))
    assert scene.truth["instances"][1]["covered_fraction"] == 0.0
    assert scene.truth["instances"][0]["covered_fraction"] > 0.2
    return scene


def test_segment_topmost_takes_the_upper_of_two_crossed_bolts(crossed, segment_config):
    lower = (crossed.virtual.hit_id == 0) & crossed.virtual.measured
    upper = (crossed.virtual.hit_id == 1) & crossed.virtual.measured
    candidate = segment_topmost(crossed.scan.heights, crossed.scan.calibration, segment_config)
    assert (candidate.mask & upper).sum() >= 0.8 * upper.sum()
    assert (candidate.mask & upper).sum() > 2 * (candidate.mask & lower).sum()


@pytest.mark.xfail(strict=True, reason="BUG: registration/segment.py algorithm_two() joins the visible "
                   "part of a lower bolt to the upper one lying across it: its bbox centre is within join_distance "
                   "of the master's and its mean height above the cut is over master_fraction of the master's")
def test_segment_topmost_leaves_out_the_lower_of_two_crossed_bolts(crossed, segment_config):
    lower = (crossed.virtual.hit_id == 0) & crossed.virtual.measured
    candidate = segment_topmost(crossed.scan.heights, crossed.scan.calibration, segment_config)
    assert (candidate.mask & lower).sum() <= 0.05 * lower.sum()


def test_segment_topmost_respects_exclude(bolt, segment_config):
    first = lying_pose(bolt.mesh, 30.0, 30.0, 30.0)
    second = lying_pose(bolt.mesh, 70.0, 70.0, -20.0, floor=FLOOR_MM - 3.0)  # lower down
    scene = scan_pile(bolt, np.array([first, second]), NOISE_FREE, np.random.default_rng(0))
    heights, calibration = scene.scan.heights, scene.scan.calibration
    seen = [(scene.virtual.hit_id == k) & scene.virtual.measured for k in (0, 1)]
    top = segment_topmost(heights, calibration, segment_config)
    assert (top.mask & seen[0]).sum() >= 0.8 * seen[0].sum()
    assert not (top.mask & seen[1]).any()
    exclude = np.zeros(heights.shape, bool)
    exclude[:, :100] = True   # the first bolt's half of the scan
    rest = segment_topmost(heights, calibration, segment_config, exclude=exclude)
    assert not (rest.mask & exclude).any()
    assert (rest.mask & seen[1]).sum() >= 0.8 * seen[1].sum()
    assert segment_topmost(heights, calibration, segment_config, exclude=np.ones(heights.shape, bool)) is None


def test_segment_topmost_offers_the_master_label_alone_when_algorithm_two_joined_more(segment_config):
    # a disc too small for a whole part (algorithm 1 finds none) and a lower fragment beside it, apart by a gap
    calibration = Calibration()
    heights = np.full(calibration.shape, np.nan)
    rows, cols = np.ogrid[:200, :200]
    disc = (rows - 100) ** 2 + (cols - 100) ** 2 <= 8 ** 2
    fragment = (abs(rows - 100) <= 4) & (cols >= 111) & (cols <= 126)
    heights[disc], heights[fragment] = 30.0, 24.0
    assert disc.sum() < segment_config.min_area_px
    candidate = segment_topmost(heights, calibration, segment_config)
    assert candidate.algorithm == 2
    np.testing.assert_array_equal(candidate.mask, disc | fragment)
    np.testing.assert_array_equal(candidate.alternative, disc)


def test_segment_topmost_leaves_out_the_floor_between_the_parts_of_a_sparse_pile(bolt, segment_config):
    # five bolts, three standing: the cut lies below the floor, and the parts' shadows cut the floor into
    # pieces, one of which algorithm 2 joined to the highest bolt before the labels running past the window
    # were left out
    # (spikes removed first, as the pipeline does: with MuJoCo 4.2's pile a spike beside it was the highest point)
    scene = next(simulate_piles(1, seed=15020, config=SceneConfig(parts=5), part=bolt))
    parts = (scene.virtual.hit_id >= 0) & (scene.virtual.hit_id < len(scene.poses))
    heights = remove_spikes(scene.scan.heights, scene.scan.calibration.z_scale_mm).heights
    candidate = segment_topmost(heights, scene.scan.calibration, segment_config)
    assert candidate.mask.sum() > segment_config.fragment_area_px
    assert (candidate.mask & ~parts).sum() <= 0.02 * candidate.mask.sum()


# -- parts other than the bolt -----------------------------------------------------------------------------------------
def _disc(shape, centre_px, radius_px, inner_px=0.0):
    rows, cols = np.indices(shape)
    distance = np.hypot(rows - centre_px[0], cols - centre_px[1])
    return (distance <= radius_px) & (distance >= inner_px)


def test_a_compact_top_turned_45_degrees_is_not_taken_for_a_rim():
    # a square top 14 mm a side turned 45 deg: its Feret diameter is 19.8 mm, its bounding box's diagonal 28 mm
    calibration = Calibration()
    config = SegmentConfig.for_part(20.0, np.array([400, 800]), calibration)   # tops over 22 mm are set aside
    heights = np.full(calibration.shape, FLOOR_MM)
    rows, cols = np.indices(calibration.shape)
    heights[np.abs(rows - 100) + np.abs(cols - 100) <= 20] = 18.0
    aside = oversized_tops(heights, calibration, config)
    assert not aside[100, 100]


def test_a_washer_on_the_floor_is_cut_from_it_by_an_edge_its_thickness_makes():
    # 1.6 mm above the floor: less than the 1.87 mm a 75 deg slope makes between 0.5 mm pixels
    calibration = Calibration()
    areas = np.array([600, 700])
    washer = _disc(calibration.shape, (100, 100), 16.0, 8.4)
    heights = np.where(washer, FLOOR_MM + 1.6, FLOOR_MM)
    plain = SegmentConfig.for_part(16.0, areas, calibration)
    assert oversized_tops(heights, calibration, plain)[washer].all()        # the washer goes with the floor
    thin = SegmentConfig.for_part(16.0, areas, calibration, thickness_mm=1.6)
    assert thin.edge_jump_mm == pytest.approx(0.8)
    aside = oversized_tops(heights, calibration, thin)
    assert not aside[washer].any()
    candidate = segment_topmost(heights, calibration, thin, exclude=aside)
    assert candidate is not None and (candidate.mask & washer).sum() > 0.5 * washer.sum()


def test_a_channel_open_side_up_is_regrouped_with_the_walls_its_edges_ate():
    # the walls' tops are 2 mm (4 px) wide: the edges on both sides of each eat them whole, and the segmentation
    # holds the web alone (seq05-0007 of the parts benchmark's development seeds: no pick, every pose of the web
    # alone reaching through the floor); regrouped, the walls come back and the floor round the channel stays out
    from scipy.spatial.transform import Rotation

    from registration.verify import PosedModel
    from scanner.pile import Bin
    from scanner.zoo import zoo_part

    channel = zoo_part("channel")
    truth = lying_flat(channel.mesh, 42.0, 65.7, Rotation.from_euler("z", 95.6, degrees=True).as_matrix())
    sensor = IVC3DConfig(camera_side=-1, triangulation_angle_deg=25.0, noise_sigma_mm=0.06)
    scene = scan_pile(channel, truth[None], SceneConfig(bin=Bin((50.0, 50.0), (70.0, 70.0)), sensor=sensor),
                      np.random.default_rng(0), name="channel")
    from registration.locate import Locator

    locator = Locator(_channel_database())
    state = locator.prepare(scene.scan)   # the floor set aside
    heights, calibration = state.heights, state.calibration
    top = PosedModel(channel.mesh).heights(truth, calibration)
    walls = np.isfinite(top) & (top > top[np.isfinite(top)].max() - 0.5) & np.isfinite(heights)
    seen = np.isfinite(top) & np.isfinite(heights)
    candidate = segment_topmost(heights, calibration, locator.config.segment, state.exclude)
    assert candidate.algorithm == 2 and (candidate.mask & walls).sum() < 0.2 * walls.sum()
    assert candidate.regrouped is not None and (candidate.regrouped & walls).sum() > 0.8 * walls.sum()
    assert (candidate.regrouped & ~seen).sum() < 0.02 * candidate.regrouped.sum()
    assert list(candidate.groupings)[-1 - len(candidate.pieces)] is candidate.regrouped


def _channel_database():
    from scanner.zoo import zoo_part

    return build_database(zoo_part("channel").mesh, Calibration(), DatabaseConfig(step_deg=60.0), part_name="channel")


@pytest.mark.parametrize("band_mm", [None, 0.0])
def test_a_bracket_standing_on_its_legs_edges_is_regrouped_with_the_level_strips_its_edges_ate(band_mm):
    # the last bracket of a sequence, standing on its legs' edges (development bracket seq00-0007 of seeds 1900000,
    # simulated as the benchmark does; 1700000 alike: no pick): seen from above, a V of two 2-mm (4-px) strips 16 mm
    # above the floor, the shadow beside them; the edges cut the strips to fragments of 12 px, and what lies at the
    # peak is a few of them. Regrouped, the strips come back whole, those below the grouping's median height by the
    # scan's noise too
    from dataclasses import replace

    from registration.locate import Locator, thinnest_extent_mm
    from registration.verify import PosedModel
    from scanner.zoo import zoo_part

    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, 1904000, 7)
    truth = np.asarray(scene.truth["instances"][0]["pose"])
    calibration = scene.scan.calibration
    top = PosedModel(bracket.mesh).heights(truth, calibration)
    strips = np.isfinite(top) & np.isfinite(scene.scan.heights) & (scene.scan.heights > FLOOR_MM + 8.0)
    database = build_database(bracket.mesh, calibration, DatabaseConfig(step_deg=30.0), part_name=bracket.name)
    # the thresholds of build-db's database for the bracket (its templates cover 390-2 305 px)
    segment = replace(SegmentConfig.for_part(database.part_diameter_mm, np.array([390, 2305]), calibration,
                                             thickness_mm=thinnest_extent_mm(bracket.mesh)), regroup_band_mm=band_mm)
    locator = Locator(database, replace(LocateConfig.for_database(database), segment=segment))
    state = locator.prepare(scene.scan)
    candidate = segment_topmost(state.heights, calibration, segment, state.exclude)
    assert strips.sum() > 350 and (candidate.mask & strips).sum() < 0.2 * strips.sum()
    regrouped = candidate.regrouped if candidate.regrouped is not None else candidate.mask
    if band_mm is None:     # the default: half the fine edge step
        assert (regrouped & strips).sum() > 0.95 * strips.sum()
    else:                   # only the strips' pixels above the median (as it was)
        assert (regrouped & strips).sum() < 0.5 * strips.sum()
