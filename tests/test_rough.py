"""Rough pose by masked NCC and depth error (thesis §3.3): each step on small seeded arrays, then whole scans."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from database.build import DatabaseConfig, build_database
from database.render import lowest_z
from registration.locate import LocateConfig
from registration.metrics import axis_error_deg, rotation_distances_deg, rotation_error_deg, translation_error_mm
from registration.rough import (EDGE_BLOCKS_MAX_SHARE, RoughConfig, SearchWindow, TemplateIndex, TemplateStack,
                                coarse_search, coarse_templates, distinct, fine_search, inner_masks, masked_ncc,
                                numpy_placement_error, placement_error, placement_hypothesis, pool, rough_poses,
                                search_window, shifted_patches, template_pose, tree_search, truncated_depth_error)
from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.scene import SceneConfig, scan_pile
from scanner.spikes import SpikeConfig, remove_spikes

FLOOR_MM = 10.0


# -- masked_ncc ---------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def random_case():
    """A 9 x 11 template with a ragged mask over a 20 x 25 scan, heights in the scanner's range."""
    rng = np.random.default_rng(7)
    h, w = 9, 11
    depth = rng.normal(5.0, 2.0, (h, w))
    mask = rng.random((h, w)) < 0.7
    image = 15.0 + rng.normal(0.0, 1.5, (20, 25))
    corners = np.array([(i, j) for i in range(20 - h + 1) for j in range(25 - w + 1)])
    return depth, mask, image, corners


def test_masked_ncc_equals_opencv_masked_tm_ccoeff_normed(random_case):
    depth, mask, image, corners = random_case
    h, w = depth.shape
    patches, valid = shifted_patches(image, np.ones(image.shape, bool), (h, w), corners)
    ncc, overlap, _ = masked_ncc(TemplateStack.of(depth[None], mask[None]), patches, valid)
    reference = cv2.matchTemplate(image.astype(np.float32), depth.astype(np.float32), cv2.TM_CCOEFF_NORMED,
                                  mask=mask.astype(np.float32))
    assert ncc.shape == (1, len(corners))
    np.testing.assert_allclose(ncc.reshape(reference.shape), reference, atol=1e-4)
    assert (overlap == mask.sum()).all()


def test_masked_ncc_rms_is_the_depth_error_without_its_offset(random_case):
    depth, mask, image, corners = random_case
    h, w = depth.shape
    patches, valid = shifted_patches(image, np.ones(image.shape, bool), (h, w), corners)
    _, _, rms = masked_ncc(TemplateStack.of(depth[None], mask[None]), patches, valid)
    by_hand = []
    for r, c in corners:
        d = image[r:r + h, c:c + w][mask] - depth[mask]
        by_hand.append(math.sqrt(np.mean((d - d.mean()) ** 2)))
    np.testing.assert_allclose(rms[0], by_hand, rtol=1e-4, atol=1e-5)


def test_masked_ncc_of_a_template_against_itself_shifted_in_height():
    rng = np.random.default_rng(8)
    depth = rng.normal(3.0, 1.0, (7, 7))
    mask = np.ones((7, 7), bool)
    patch = (depth + 12.5).reshape(1, -1)   # the same shape, 12.5 mm higher
    ncc, overlap, rms = masked_ncc(TemplateStack.of(depth[None], mask[None]), patch, np.ones_like(patch, bool))
    assert ncc[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert rms[0, 0] == pytest.approx(0.0, abs=1e-3)
    assert overlap[0, 0] == 49


def test_masked_ncc_ignores_invalid_scan_pixels():
    rng = np.random.default_rng(9)
    depth = rng.normal(3.0, 1.0, (6, 6))
    mask = np.ones((6, 6), bool)
    scan = depth + rng.normal(0.0, 0.1, depth.shape)
    valid = rng.random(depth.shape) < 0.7
    garbage = np.where(valid, scan, 1e4)   # what lies under invalid pixels must not count
    ncc, overlap, rms = masked_ncc(TemplateStack.of(depth[None], mask[None]), garbage.reshape(1, -1),
                                   valid.reshape(1, -1))
    m = valid
    d = scan[m] - depth[m]
    assert overlap[0, 0] == m.sum()
    assert ncc[0, 0] == pytest.approx(np.corrcoef(scan[m], depth[m])[0, 1], abs=1e-4)
    assert rms[0, 0] == pytest.approx(math.sqrt(np.mean((d - d.mean()) ** 2)), abs=1e-4)


def test_masked_ncc_is_undefined_on_small_overlaps_and_flat_patches():
    depth = np.arange(25.0).reshape(5, 5)
    mask = np.ones((5, 5), bool)
    stack = TemplateStack.of(depth[None], mask[None])
    flat = np.full((1, 25), 10.0)
    ncc, _, rms = masked_ncc(stack, flat, np.ones_like(flat, bool))
    assert ncc[0, 0] == -1.0 and np.isinf(rms[0, 0])
    few = np.zeros((1, 25), bool)
    few[0, :7] = True   # 7 < MIN_OVERLAP_PX
    ncc, overlap, rms = masked_ncc(stack, depth.reshape(1, -1), few)
    assert overlap[0, 0] == 7 and ncc[0, 0] == -1.0 and np.isinf(rms[0, 0])


def test_shared_and_per_template_patches_give_the_same_numbers():
    rng = np.random.default_rng(10)
    k, s, shape = 3, 12, (6, 8)
    depth = rng.normal(4.0, 1.5, (k, *shape))
    mask = rng.random((k, *shape)) < 0.75
    stack = TemplateStack.of(depth, mask)
    p = shape[0] * shape[1]
    patches = 20.0 + rng.normal(0.0, 1.0, (s, p))
    valid = rng.random((s, p)) < 0.85
    extra = rng.random((s, p)) < 0.5
    shared = masked_ncc(stack, patches, valid, extra=extra)
    own = masked_ncc(stack, np.broadcast_to(patches, (k, s, p)).copy(), np.broadcast_to(valid, (k, s, p)).copy(),
                     extra=np.broadcast_to(extra, (k, s, p)).copy())
    for a, b in zip(shared, own):
        assert a.shape == (k, s)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    # extra overlap: template mask pixels in `extra`, counted by hand
    np.testing.assert_array_equal(shared[3], mask.reshape(k, -1).astype(int) @ extra.T.astype(int))


# -- truncated_depth_error --------------------------------------------------------------------------------------------
def _small_residuals():
    rng = np.random.default_rng(12)
    k, s, shape = 2, 5, (8, 8)
    depth = rng.normal(4.0, 1.5, (k, *shape))
    mask = np.zeros((k, *shape), bool)
    mask[:, 1:7, 1:7] = True
    stack = TemplateStack.of(depth, mask)
    offsets = rng.uniform(5.0, 15.0, (k, s, 1))
    patches = depth.reshape(k, 1, -1) + offsets + rng.normal(0.0, 0.1, (k, s, 64))
    valid = np.ones(patches.shape, bool)
    return stack, patches, valid, mask


def test_truncated_depth_error_equals_the_rms_without_outliers():
    stack, patches, valid, _ = _small_residuals()
    robust = truncated_depth_error(stack, patches, valid, limit_mm=2.0)
    _, _, rms = masked_ncc(stack, patches, valid)
    assert robust.shape == rms.shape == (2, 5)
    np.testing.assert_allclose(robust, rms, rtol=1e-3, atol=1e-4)
    assert (rms > 0.05).all() and (rms < 0.2).all()


def test_truncated_depth_error_caps_a_single_huge_outlier():
    stack, patches, valid, mask = _small_residuals()
    clean = truncated_depth_error(stack, patches, valid, limit_mm=2.0)
    inside = np.flatnonzero(mask[0].ravel())[0]
    spiked = patches.copy()
    spiked[0, 0, inside] += 100.0
    limit = 2.0
    robust = truncated_depth_error(stack, spiked, valid, limit_mm=limit)
    _, _, plain = masked_ncc(stack, spiked, valid)
    n = mask[0].sum()
    # the outlier counts as limit^2 instead of 100^2
    capped = math.sqrt(((n - 1) * clean[0, 0] ** 2 + limit**2) / n)
    assert robust[0, 0] == pytest.approx(capped, rel=0.05)
    assert plain[0, 0] > 10 * robust[0, 0]
    # the other placements are untouched
    np.testing.assert_allclose(robust[0, 1:], clean[0, 1:], rtol=1e-5)
    np.testing.assert_allclose(robust[1], clean[1], rtol=1e-5)


def test_truncated_depth_error_ignores_invalid_pixels():
    stack, patches, valid, mask = _small_residuals()
    clean = truncated_depth_error(stack, patches, valid, limit_mm=2.0)
    spoiled, holes = patches.copy(), valid.copy()
    inside = np.flatnonzero(mask[1].ravel())[:3]
    spoiled[1, 2, inside] = 1e4
    holes[1, 2, inside] = False
    robust = truncated_depth_error(stack, spoiled, holes, limit_mm=2.0)
    assert robust[1, 2] == pytest.approx(clean[1, 2], rel=0.2)


# -- pool -----------------------------------------------------------------------------------------------------------------
def test_pool_of_a_constant_block_is_the_constant():
    stack = np.full((2, 8, 8), 3.0)
    pooled, valid = pool(stack, np.ones(stack.shape, bool), 4)
    assert pooled.shape == (2, 2, 2)
    np.testing.assert_array_equal(pooled, 3.0)
    assert valid.all()


def test_pool_drops_rows_and_columns_beyond_a_whole_block():
    pooled, valid = pool(np.ones((9, 10)), np.ones((9, 10), bool), 4)
    assert pooled.shape == valid.shape == (2, 2)


def test_pool_takes_the_median_of_the_valid_pixels():
    values = np.zeros((4, 4))
    values.flat[:4] = [1.0, 2.0, 3.0, 100.0]
    mask = np.zeros((4, 4), bool)
    mask.flat[:4] = True
    pooled, valid = pool(values, mask, 4)
    assert valid[0, 0] and pooled[0, 0] == pytest.approx(2.5)


def test_pool_respects_the_share_rule():
    values = np.full((4, 8), 7.0)
    mask = np.zeros((4, 8), bool)
    mask[0, :4] = True        # left block: 4 of 16 valid, a quarter
    mask[0, 4:7] = True       # right block: 3 of 16
    pooled, valid = pool(values, mask, 4, share=0.25)
    np.testing.assert_array_equal(valid, [[True, False]])
    np.testing.assert_array_equal(pooled, [[7.0, 0.0]])
    # a template's inner mask needs most of a block
    _, strict = pool(values, mask, 4, share=0.75)
    assert not strict.any()


def test_a_coarse_template_leaves_out_the_blocks_on_a_depth_edge_inside_it():
    # a bracket's standing leg (18 mm up, 4 px thick) beside the flat leg it stands on, as a 40 x 40 px template
    # pooled by 4: a block holding both surfaces has a median of one, the other or between, and a placement half a
    # block off compares it with the other surface (development bracket pile-0008 of seeds 1400000)
    depth = np.full((1, 40, 40), 2.0)
    depth[0, :, 18:22] = 20.0            # the standing leg's top, across blocks 4 (cols 16-19) and 5 (20-23)
    mask = np.ones((1, 40, 40), bool)
    config = RoughConfig()
    span = config.edge_span_mm(Calibration())
    assert 2.0 < span < 18.0             # a steep face across a block, but not a leg
    kept = coarse_templates(depth, mask, config.coarse_factor, 1, span).weights[0].reshape(10, 10) > 0
    every = coarse_templates(depth, mask, config.coarse_factor, 1).weights[0].reshape(10, 10) > 0
    assert (kept[:, 4:6].sum() + 0.0) / every.sum() < EDGE_BLOCKS_MAX_SHARE     # (of every block: 16 of 96)
    np.testing.assert_array_equal(every[1:-1, 4], True)
    np.testing.assert_array_equal(kept[:, 4:6], False)
    np.testing.assert_array_equal(kept[1:-1, [3, 6]], True)   # each surface on its own, in from the outline
    # a surface sloping at the steepest the depth check judges is one surface
    slope = np.tile(np.arange(40.0) * 0.5 * math.tan(math.radians(config.edge_slope_deg - 1.0)), (1, 40, 1))
    assert (coarse_templates(slope, mask, config.coarse_factor, 1, span).weights[0].reshape(10, 10) > 0)[1:-1].all()
    # a template that is mostly edges (a U-channel standing on end, a plate on its edge: a thin top beside steep
    # walls) keeps them: compared over the rest, its few flat blocks fit anything flat, and with none left it has no
    # score (development plate pile scans of seeds 90000, channel pile-0007 of seeds 1400000)
    steep = np.tile(np.arange(40.0) * 0.5 * math.tan(math.radians(80.0)), (1, 40, 1))
    np.testing.assert_array_equal(coarse_templates(steep, mask, config.coarse_factor, 1, span).weights[0],
                                  coarse_templates(steep, mask, config.coarse_factor, 1).weights[0])
    assert (coarse_templates(steep, mask, config.coarse_factor, 1, span).weights[0] > 0).sum() == 96  # (not corners)


def test_pool_by_one_is_the_identity():
    values = np.arange(12.0).reshape(3, 4)
    mask = values > 3
    pooled, valid = pool(values, mask, 1)
    assert pooled is values and valid is mask


# -- SearchWindow ------------------------------------------------------------------------------------------------------
def test_search_window_past_the_border_is_invalid():
    heights = np.arange(100.0).reshape(10, 10)
    valid = np.ones((10, 10), bool)
    candidate = np.zeros((10, 10), bool)
    candidate[0:2, 0:2] = True                       # centre (0.5, 0.5) -> rounds to (0, 0)
    window = SearchWindow.around(heights, valid, candidate, (5, 5), (2, 2))
    assert (window.top, window.left) == (-4, -4)
    assert window.heights.shape == (9, 9)
    np.testing.assert_array_equal(window.valid[:4], False)
    np.testing.assert_array_equal(window.valid[:, :4], False)
    np.testing.assert_array_equal(window.heights[4:, 4:], heights[:5, :5])
    assert window.candidate.sum() == 4 and window.candidate[4:6, 4:6].all()


# -- distinct ----------------------------------------------------------------------------------------------------------------
def _rx(deg):
    return Rotation.from_euler("x", deg, degrees=True).as_matrix()


def test_distinct_drops_a_placement_close_to_a_better_one():
    rotations = np.array([np.eye(3), _rx(5.0), _rx(30.0), _rx(33.0), _rx(60.0)])
    placements = [(k, np.array([float(k), 0.0])) for k in (0, 1, 2, 3, 4)]
    chosen = distinct(placements, rotations, rotation_distances_deg, RoughConfig(distinct_deg=10.0, top_k=6))
    assert [k for k, _ in chosen] == [0, 2, 4]
    np.testing.assert_array_equal(chosen[1][1], [2.0, 0.0])   # corners travel with their templates


def test_distinct_keeps_order_and_stops_at_top_k():
    rotations = np.array([_rx(a) for a in (0.0, 20.0, 40.0, 60.0)])
    placements = [(k, np.zeros(2)) for k in (3, 1, 2, 0)]
    config = RoughConfig(distinct_deg=10.0, top_k=2)
    assert [k for k, _ in distinct(placements, rotations, rotation_distances_deg, config)] == [3, 1]
    # without a distance every placement is distinct
    assert [k for k, _ in distinct(placements, rotations, None, RoughConfig(top_k=6))] == [3, 1, 2, 0]


# -- with a database ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def database(bolt):
    return build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                          part_name=bolt.name)


@pytest.fixture(scope="module")
def index(database):
    return TemplateIndex.build(database, LocateConfig.for_database(database).rough)


def test_template_pose_places_the_origin_over_the_peak(database):
    calibration = Calibration(profile_distance_mm=1.0)   # rows 1 mm apart, columns 0.5 mm: no swap goes unseen
    k = 116
    pose = template_pose(database, k, (12.25, 40.5), 10.0, calibration)
    np.testing.assert_array_equal(pose[:3, :3], database.rotations[k])
    np.testing.assert_allclose(pose[:3, 3], [40.5 * 0.5, 12.25 * 1.0, 10.0 + database.origin_z[k]])
    np.testing.assert_array_equal(pose[3], [0.0, 0.0, 0.0, 1.0])


def test_template_index_pools_the_templates(database, index):
    f = index.factor
    h, w = database.template_shape
    assert index.coarse_shape == (h // f, w // f)
    assert len(index.coarse) == len(database)
    # pooled inner pixels lie inside the pooled outline
    inner, outline = index.coarse.weights[0] > 0, index.coarse.outline > 0
    assert not (inner & ~outline).any()
    np.testing.assert_array_equal(index.coarse.area, outline.sum(axis=1))


def _grid_rotation(database, x_deg, z_deg) -> int:
    """Index of the database template Rz(z) Rx(x) (the thesis's grid)."""
    target = Rotation.from_euler("ZX", [z_deg, x_deg], degrees=True).as_matrix()
    errors = np.linalg.norm(database.rotations - target, axis=(1, 2))
    k = int(np.argmin(errors))
    assert errors[k] < 1e-9
    return k


def _scan_at_grid_pose(bolt, database, k, sensor, seed):
    """A bolt at template k's rotation, resting on the floor, its origin over pixel (100, 96)."""
    rotation = database.rotations[k]
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = (96 * 0.5, 100 * 0.5, FLOOR_MM - lowest_z(bolt.mesh, rotation))
    scene = scan_pile(bolt, pose[None], SceneConfig(parts=1, sensor=sensor), np.random.default_rng(seed))
    calibration = scene.scan.calibration
    heights = remove_spikes(scene.scan.heights, calibration.z_scale_mm, SpikeConfig()).heights
    valid = np.isfinite(heights)
    candidate = (scene.virtual.hit_id == 0) & scene.virtual.measured & valid
    return pose, heights, valid, candidate, calibration


GRID_POSES = [(80.0, 30.0), (90.0, 120.0), (60.0, 0.0), (30.0, 50.0), (100.0, 170.0), (120.0, 60.0)]


@pytest.mark.parametrize("x_deg, z_deg", GRID_POSES)
def test_rough_poses_find_a_bolt_at_a_grid_pose(bolt, database, index, x_deg, z_deg):
    k = _grid_rotation(database, x_deg, z_deg)
    pose, heights, valid, candidate, calibration = _scan_at_grid_pose(bolt, database, k, IVC3DConfig(), seed=4)
    config = LocateConfig.for_database(database).rough
    hypotheses = rough_poses(heights, valid, candidate, index, calibration, config,
                             distance=lambda a, b: rotation_distances_deg(a, b, database.symmetry))
    assert 1 <= len(hypotheses) <= config.top_k
    best = hypotheses[0]
    assert axis_error_deg(best.pose, pose) < 5.0
    assert translation_error_mm(best.pose, pose) < 1.0
    assert -1.0 <= best.score <= 1.0
    # the hypotheses are distinct orientations
    for i, a in enumerate(hypotheses):
        for b in hypotheses[i + 1:]:
            assert rotation_error_deg(a.pose, b.pose, database.symmetry) >= config.distinct_deg - 1e-6


def test_coarse_search_ranks_the_right_template(bolt, database, index):
    k = _grid_rotation(database, 80.0, 30.0)
    _, heights, valid, candidate, calibration = _scan_at_grid_pose(bolt, database, k, IVC3DConfig(), seed=4)
    config = LocateConfig.for_database(database).rough
    f = index.factor
    window, reach = search_window(heights, valid, candidate, index, calibration, config)
    ranked, corners = coarse_search(index, window, reach, config)
    assert len(ranked) == len(corners) <= config.refine_count
    close = [rotation_error_deg(database.rotations[j], database.rotations[k], database.symmetry) <= 10.0 + 1e-6
             for j in ranked[:3]]
    assert any(close)
    assert (corners % f == 0).all()


@pytest.mark.parametrize("x_deg, z_deg", GRID_POSES[:3])
def test_tree_search_descends_to_the_right_template(bolt, database, x_deg, z_deg):
    """The view tree's descent finds, on a clean scan of a bolt at a grid pose, a template the exhaustive search
    ranks first, for a small share of its work (the tree's first level and a few branches)."""
    config = replace(LocateConfig.for_database(database).rough, search="tree", tree_start_nodes=16)
    index = TemplateIndex.build(database, config)
    assert 16 <= len(index.tree.first) < len(database) / 4
    k = _grid_rotation(database, x_deg, z_deg)
    _, heights, valid, candidate, calibration = _scan_at_grid_pose(bolt, database, k, IVC3DConfig(), seed=4)
    f = index.factor
    window, reach = search_window(heights, valid, candidate, index, calibration, config)
    ranked, corners = tree_search(index, window, reach, config)
    exhaustive, exhaustive_corners = coarse_search(index, window, reach, config)
    assert ranked[0] == exhaustive[0]
    np.testing.assert_array_equal(corners[0], exhaustive_corners[0])
    # (the coarse level, its depth edges left out as the locator's index has them, ranks first a neighbour on the
    # grid: within a diagonal step of the 10 deg grid; the fine search picks among the best of it)
    assert rotation_error_deg(database.rotations[ranked[0]], database.rotations[k], database.symmetry) \
        <= math.sqrt(2) * 10.0 + 1e-6
    assert (corners % f == 0).all() and len(ranked) <= config.refine_count


def test_fine_search_and_placement_hypothesis_put_the_template_on_the_bolt(bolt, database):
    k = _grid_rotation(database, 80.0, 30.0)
    pose, heights, valid, candidate, calibration = _scan_at_grid_pose(bolt, database, k, IVC3DConfig(), seed=4)
    config = LocateConfig.for_database(database).rough
    h, w = database.template_shape
    reach = (16, 16)
    window = SearchWindow.around(heights, valid, candidate, (h, w), reach)
    # the bolt's origin is over scan pixel (100, 96): the template's centre pixel belongs there
    truth = np.array([100 - h // 2 - window.top, 96 - w // 2 - window.left])
    found = fine_search(database, window, np.array([k]), (truth + (2, -1))[None], 2, config.min_coverage,
                        robust_mm=config.robust_mm)
    assert [j for j, _ in found] == [k]
    corner = found[0][1]
    assert np.abs(corner - truth).max() <= 0.5
    hypothesis = placement_hypothesis(database, window, k, corner, calibration)
    assert hypothesis.template == k
    assert hypothesis.score > 0.5
    assert translation_error_mm(hypothesis.pose, pose) < 0.5
    np.testing.assert_allclose(hypothesis.peak_px, (window.top + corner[0] + h // 2, window.left + corner[1] + w // 2))


def test_rough_poses_find_a_bolt_on_a_noise_free_scan(bolt, database, index):
    k = _grid_rotation(database, 80.0, 30.0)
    pose, heights, valid, candidate, calibration = _scan_at_grid_pose(bolt, database, k, IVC3DConfig().noise_free(),
                                                                      seed=4)
    config = LocateConfig.for_database(database).rough
    best = rough_poses(heights, valid, candidate, index, calibration, config,
                       distance=lambda a, b: rotation_distances_deg(a, b, database.symmetry))[0]
    assert axis_error_deg(best.pose, pose) < 5.0
    assert translation_error_mm(best.pose, pose) < 1.0


def _flat_against_fitting():
    """Two templates on 10 x 10 px, a flat disc and a dome, and two placements of each: on flat floor that the
    candidate part reaches into by three pixels at the disc's rim, and on the part itself."""
    rows, cols = np.indices((10, 10))
    disc = (rows - 4.5) ** 2 + (cols - 4.5) ** 2 <= 16
    flat = np.where(disc, 5.0, 0.0)
    dome = np.where(disc, 5.0 - 0.2 * ((rows - 4.5) ** 2 + (cols - 4.5) ** 2), 0.0)
    stack = TemplateStack.of(np.stack([flat, dome]), np.stack([disc, disc]))
    rng = np.random.default_rng(13)
    on_part = np.where(disc, dome + FLOOR_MM + rng.normal(0.0, 0.1, dome.shape), FLOOR_MM)
    floor = np.full((10, 10), FLOOR_MM)
    rim = np.zeros((10, 10), bool)
    rim[1, 3:6] = True
    assert (rim <= disc).all()
    patches = np.broadcast_to(np.stack([floor.ravel(), on_part.ravel()]), (2, 2, 100)).copy()   # (K, S, P)
    valid = np.ones(patches.shape, bool)
    candidate = np.broadcast_to(np.stack([rim.ravel(), disc.ravel()]), (2, 2, 100)).copy()
    return stack, patches, valid, candidate


def test_placement_error_prefers_the_template_that_fits_the_candidate():
    stack, patches, valid, candidate = _flat_against_fitting()
    error = placement_error(stack, patches, valid, candidate, min_coverage=0.4)
    assert error[1, 1] < error[0, 0]          # the dome on the part beats the flat disc on the floor
    assert np.isinf(error[0, 0])              # a flat patch says nothing (masked_ncc's guard)


def test_robust_placement_error_prefers_the_template_that_fits_the_candidate():
    stack, patches, valid, candidate = _flat_against_fitting()
    # a flat template on a flat floor beside the candidate fits perfectly: the overlap bound rules it out
    error = placement_error(stack, patches, valid, candidate, min_coverage=0.4, robust_mm=2.0,
                            min_iou=RoughConfig().min_iou)
    assert error[1, 1] < error[0, 0]


# -- the compiled passes of placement_error -----------------------------------------------------------------------------
def _random_placements(seed: int, own_placements: bool = False):
    rng = np.random.default_rng(seed)
    k, s, shape = 40, 30, (7, 9)
    depth = rng.normal(24.0, 1.5, (k, *shape))         # tens of millimetres up, as a part lies in the bin
    mask = rng.random((k, *shape)) < 0.75
    mask[0] = False                                    # no footprint: never a placement
    depth[1], mask[1] = 3.0, True                      # a flat template: masked_ncc's guard
    stack = TemplateStack.of(depth, mask, inner_masks(mask, 1))
    p = shape[0] * shape[1]
    patches = 20.0 + rng.normal(0.0, 1.0, (s, p))
    valid = rng.random((s, p)) < 0.8
    valid[3] = False                                   # a placement with no scan data
    candidate = valid & (rng.random((s, p)) < 0.7)
    if own_placements:
        patches, valid, candidate = (np.broadcast_to(x, (k, s, p)).copy() for x in (patches, valid, candidate))
    return stack, patches, valid, candidate


def _float64_placement_error(stack, patches, valid, candidate, min_coverage, min_iou):
    """rms / IoU over shared placements with every sum in float64: the numbers both float32 passes approximate."""
    weights, outline = stack.weights.astype(np.float64), stack.outline.astype(np.float64)
    seen = valid.astype(np.float64)
    scan = np.where(valid, patches - patches[valid].mean(), 0.0)
    n, sum_t, sum_t2 = (w @ seen.T for w in weights)
    sum_s, sum_s2, sum_ts = weights[0] @ scan.T, weights[0] @ (scan * scan).T, weights[1] @ scan.T
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.maximum((sum_t2 - sum_t**2 / n) + (sum_s2 - sum_s**2 / n) - 2 * (sum_ts - sum_t * sum_s / n),
                                 0.0) / n)
    overlap, shared = outline @ seen.T, outline @ candidate.astype(np.float64).T
    iou = shared / np.maximum(overlap + candidate.sum(axis=1) - shared, 1.0)
    return rms / np.maximum(iou, 1e-6)


def test_compiled_placement_error_over_each_template_s_own_placements_is_numpys_to_the_bit():
    """The fine search's rankings must not move: every number as numpy computed it, infinities included."""
    stack, patches, valid, candidate = _random_placements(21, own_placements=True)
    compiled = placement_error(stack, patches, valid, candidate, 0.4, min_iou=0.25)
    reference = numpy_placement_error(stack, patches, valid, candidate, 0.4, min_iou=0.25)
    assert compiled.dtype == reference.dtype and compiled.shape == (40, 30)
    assert np.isinf(compiled[0]).all() and np.isinf(compiled[:, 3]).all()
    assert np.isfinite(compiled).sum() > compiled.size // 4   # most placements are scored
    np.testing.assert_array_equal(compiled, reference)


def test_the_coarse_search_s_pass_over_template_pixels_scores_what_numpy_does_at_least_as_precisely():
    """Over shared placements the sums run over each template's own pixels (`sparse_placement_error`), not over
    the square all templates share: the same placements scored (and a flat template too), the same numbers to
    float32 rounding, and nearer the float64 sums than numpy's float32 products (depths about each template's
    mean)."""
    stack, patches, valid, candidate = _random_placements(21)
    compiled = placement_error(stack, patches, valid, candidate, 0.4, min_iou=0.25)
    reference = numpy_placement_error(stack, patches, valid, candidate, 0.4, min_iou=0.25)
    exact = _float64_placement_error(stack, patches, valid, candidate, 0.4, 0.25)
    assert compiled.dtype == np.float64 and compiled.shape == (40, 30)
    # the flat template (1) is scored, its depth error the spread of the scan, where masked_ncc's guard refuses it
    assert np.isinf(reference[1]).all() and np.isfinite(compiled[1]).sum() > 10
    flat = np.isfinite(compiled[1])
    np.testing.assert_allclose(compiled[1][flat], exact[1][flat], rtol=1e-5)
    compiled[1], exact[1] = reference[1], reference[1]
    np.testing.assert_array_equal(np.isfinite(compiled), np.isfinite(reference))
    assert np.isinf(compiled[0]).all() and np.isinf(compiled[:, 3]).all()
    scored = np.isfinite(compiled)
    assert scored.sum() > compiled.size // 4
    np.testing.assert_allclose(compiled[scored], reference[scored], rtol=1e-3)   # numpy's own float32 error
    ours, numpys = (np.abs(e[scored] - exact[scored]) / exact[scored] for e in (compiled, reference))
    assert ours.max() < numpys.max() / 4 and np.median(ours) < np.median(numpys) / 4   # 1e-5 against 1e-4 here


def test_a_template_s_coarse_scores_do_not_depend_on_the_templates_scored_with_it():
    """Only templates with a placement the outline allows get a depth error, and each template's numbers are the
    same to the bit alone, in a block and among all (the coarse search's blocks rank as all at once)."""
    rng = np.random.default_rng(22)
    k, s, shape = 40, 30, (7, 9)
    depth = rng.normal(4.0, 1.5, (k, *shape))
    mask = np.zeros((k, *shape), bool)
    mask[:10, :, :5] = True                            # ten templates on the left of the window...
    mask[10:, :, 5:] = True                            # ...thirty on its right
    stack = TemplateStack.of(depth, mask, inner_masks(mask, 1))
    p = shape[0] * shape[1]
    patches = 20.0 + rng.normal(0.0, 1.0, (s, p))
    valid = rng.random((s, p)) < 0.9
    candidate = valid & (np.arange(p) % shape[1] < 5)  # the candidate lies on the left only
    error = placement_error(stack, patches, valid, candidate, 0.4, min_iou=0.25)
    assert np.isfinite(error[:10]).all() and np.isinf(error[10:]).all()
    for index in ([3], slice(0, 7), [9, 2, 30, 5]):
        np.testing.assert_array_equal(placement_error(stack.subset(index), patches, valid, candidate, 0.4,
                                                      min_iou=0.25), error[index])
    nowhere = np.zeros_like(candidate)                 # a candidate no template can overlap
    assert np.isinf(placement_error(stack, patches, valid, nowhere, 0.4, min_iou=0.25)).all()


def _footprint_error_in_numpy(pixels, window, placed, shape, min_coverage, robust_mm, min_iou):
    """footprint_error as binpick wrote it with numpy before its passes were compiled: the reference."""
    from registration.rough import MIN_OVERLAP_PX, TRUNCATION_ROUNDS

    width = window.heights.shape[1]
    index = ((placed[..., 0:1] + pixels.rows[:, None, :]) * width + placed[..., 1:2] + pixels.cols[:, None, :])
    used = pixels.used[:, None, :]
    valid = window.valid.ravel()[index] & used
    candidate = window.candidate.ravel()[index] & used
    values = window.heights.ravel()[index]
    table = np.pad(window.candidate.astype(np.int64), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    r, c = placed[..., 0], placed[..., 1]
    h, w = shape
    in_box = table[r + h, c + w] - table[r, c + w] - table[r + h, c] + table[r, c]
    inner = valid & pixels.inner[:, None, :]
    count = np.maximum(inner.sum(axis=-1), 1)
    residual = (values - pixels.depth[:, None, :]).astype(np.float32)
    weight = inner.astype(np.float32)
    offset = (weight * residual).sum(axis=-1) / count
    if robust_mm is not None:
        limit = np.float32(robust_mm)
        for _ in range(TRUNCATION_ROUNDS):
            offset += (weight * np.clip(residual - offset[..., None], -limit, limit)).sum(axis=-1) / count
        squared = np.minimum(np.square(residual - offset[..., None]), limit * limit)
    else:
        squared = np.square(residual - offset[..., None])
    rms = np.sqrt((weight * squared).sum(axis=-1) / count)
    overlap, shared = valid.sum(axis=-1), candidate.sum(axis=-1)
    iou = shared / np.maximum(overlap + in_box - shared, 1)
    coverage = overlap / np.maximum(pixels.used.sum(axis=1)[:, None], 1)
    ok = (coverage >= min_coverage) & (iou > min_iou) & (inner.sum(axis=-1) >= MIN_OVERLAP_PX)
    return np.where(ok, rms / np.maximum(iou, 1e-6), np.inf)


@pytest.mark.parametrize("robust_mm, shape", [(None, (9, 11)), (0.8, (9, 11)), (2.0, (45, 41)), (2.0, (23, 7))])
def test_compiled_fine_search_error_is_numpys_to_the_bit(robust_mm, shape):
    """The fine search's compiled passes give numpy's numbers exactly, infinities included: its ranking of
    near-equal placements must not move (a float64 version moved a plate pick)."""
    from registration.rough import TemplatePixels, footprint_error

    rng = np.random.default_rng(22 + shape[0])
    k = 6
    depth = rng.normal(4.0, 1.5, (k, *shape)).astype(np.float32)
    mask = rng.random((k, *shape)) < 0.8
    mask[1, :, :] = False
    mask[1, 4, 5] = True                                          # one pixel: too few to compare
    pixels = TemplatePixels.of(depth, mask, edge_px=1)
    heights = 20.0 + rng.normal(0.0, 1.0, (shape[0] + 20, shape[1] + 24))
    valid = rng.random(heights.shape) < 0.85
    candidate = valid & (rng.random(heights.shape) < 0.7)
    window = SearchWindow(np.where(valid, heights, 0.0), valid, candidate, 0, 0)
    placed = rng.integers(0, 20, size=(k, 9, 2))
    compiled = footprint_error(pixels, window, placed, shape, 0.4, robust_mm, 0.1)
    reference = _footprint_error_in_numpy(pixels, window, placed, shape, 0.4, robust_mm, 0.1)
    assert np.isinf(compiled[1]).all()
    assert np.isfinite(compiled).sum() > k * 9 // 2
    assert compiled.dtype == reference.dtype
    np.testing.assert_array_equal(compiled, reference)


@pytest.mark.parametrize("count", [16, 64])
def test_one_coarse_ranking_serves_a_search_and_a_wider_one(bolt, database, index, count):
    # Locator.search ranks the templates once and re-scores the best 16, then (where none is accepted) the best 64:
    # each must be what a search of its own finds, to the bit
    from dataclasses import replace

    from registration.rough import coarse_ranking

    k = _grid_rotation(database, 60.0, 0.0)
    _, heights, valid, candidate, calibration = _scan_at_grid_pose(bolt, database, k, IVC3DConfig(), seed=4)
    config = LocateConfig.for_database(database).rough

    def distance(a, b):
        return rotation_distances_deg(a, b, database.symmetry)

    ranking = coarse_ranking(heights, valid, candidate, index, calibration, replace(config, refine_count=64))
    searched = replace(config, refine_count=count)
    alone = rough_poses(heights, valid, candidate, index, calibration, searched, distance=distance)
    shared = rough_poses(heights, valid, candidate, index, calibration, searched, distance=distance, ranking=ranking)
    assert len(alone) == len(shared) > 0
    for a, b in zip(alone, shared):
        assert a.template == b.template
        np.testing.assert_array_equal(a.pose, b.pose)
