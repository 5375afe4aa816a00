"""The depth-consistency check of a posed model against the scan (Park et al.'s depth and cover errors)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from database.build import DatabaseConfig, build_database
from registration.locate import LocateConfig
from registration.verify import (PosedModel, beside_higher, expected_missing, measured_ring_share, outline_continued,
                                 verify_pose)
from scanner.calibration import Calibration
from scanner.compiled import dilate
from scanner.ivc3d import IVC3DConfig
from scanner.scene import SceneConfig, scan_pile
from scanner.shadows import Camera
from scanner.spikes import SpikeConfig, remove_spikes

from poses import FLOOR_MM, lying_pose, resting_on

CAMERA = Camera(30.0, 1)  # the default virtual IVC-3D's


def _scan(bolt, poses, sensor, seed=2):
    scene = scan_pile(bolt, np.asarray(poses), SceneConfig(parts=len(poses), sensor=sensor),
                      np.random.default_rng(seed))
    calibration = scene.scan.calibration
    heights = remove_spikes(scene.scan.heights, calibration.z_scale_mm, SpikeConfig()).heights
    return scene, heights, calibration


@pytest.fixture(scope="module")
def config(bolt):
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    return LocateConfig.for_database(database).verify


@pytest.fixture(scope="module")
def model(bolt):
    return PosedModel(bolt.mesh)


# -- PosedModel ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw", [0.0, 30.0, 75.0])
def test_posed_model_heights_are_the_ideal_scan_heights(bolt, model, yaw):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, yaw)
    scene, _, calibration = _scan(bolt, [truth], IVC3DConfig().noise_free())
    heights = model.heights(truth, calibration)
    seen = (scene.virtual.hit_id == 0) & scene.virtual.measured
    both = seen & np.isfinite(heights)
    assert both.sum() >= seen.sum() - 2            # a grazing ray at the silhouette may miss
    np.testing.assert_allclose(heights[both], scene.scan.heights[both], atol=0.01)
    # the footprint is where the bolt is seen from straight above
    assert (np.isfinite(heights) != (scene.virtual.hit_id == 0)).sum() <= 2


def test_posed_model_window_holds_the_footprint(bolt, model):
    calibration = Calibration()
    pose = lying_pose(bolt.mesh, 3.0, 97.0, 40.0)   # at the scan's corner: clipped
    window = model.window(pose, calibration)
    heights = model.heights(pose, calibration)
    outside = np.isfinite(heights).copy()
    outside[window] = False
    assert np.isfinite(heights).any() and not outside.any()
    assert window[0].start >= 0 and window[1].start == 0 and window[0].stop == calibration.shape[0]


@pytest.mark.parametrize("name", ["bracket", "bolt", "washer"])
def test_the_model_is_raycast_over_its_vertices_extent_only_and_gives_the_same_heights(name):
    # rays over the bounding circle's square but off the vertices' extent meet nothing: the heights are the same
    # to the bit, for about half the rays of a part lying long and thin
    from scanner.zoo import zoo_part

    model, circle = PosedModel(zoo_part(name).mesh), PosedModel(zoo_part(name).mesh)
    circle.hit_window = circle.window                            # every ray of the bounding circle's square
    calibration = Calibration()
    narrow = whole = 0
    for k in range(40):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=k).as_matrix()
        pose[:3, 3] = [-5.0 + 2.8 * k, 105.0 - 2.8 * k, 25.0]     # across the scan, off its edges at both ends
        np.testing.assert_array_equal(model.heights(pose, calibration), circle.heights(pose, calibration))
        narrow += np.prod([s.stop - s.start for s in model.hit_window(pose, calibration)])
        whole += np.prod([s.stop - s.start for s in model.window(pose, calibration)])
    assert narrow < 0.8 * whole


# -- verify_pose ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw", [0.0, 30.0, 75.0])
def test_verdict_at_the_ground_truth_of_a_free_bolt(bolt, model, config, yaw):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, yaw)
    _, heights, calibration = _scan(bolt, [truth], IVC3DConfig())
    verdict = verify_pose(heights, model, truth, calibration, config, CAMERA)
    assert verdict.accepted
    assert verdict.confidence > 0.95
    assert verdict.covered < 0.01
    assert verdict.violated < 0.01 and verdict.unexplained < 0.02
    assert verdict.continued <= config.max_continued
    assert verdict.measured >= config.min_measured
    assert verdict.shadowed < 0.01


@pytest.mark.parametrize("shift", [(3.0, 0.0), (-3.0, 0.0), (0.0, 3.0), (0.0, -3.0)])
@pytest.mark.parametrize("yaw", [0.0, 30.0, 75.0])
def test_verdict_rejects_a_bolt_shifted_sideways(bolt, model, config, yaw, shift):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, yaw)
    _, heights, calibration = _scan(bolt, [truth], IVC3DConfig())
    moved = truth.copy()
    moved[:2, 3] += shift
    verdict = verify_pose(heights, model, moved, calibration, config, CAMERA)
    assert not verdict.accepted
    assert verdict.confidence < config.min_confidence


@pytest.fixture(scope="module")
def crossed(bolt):
    """A bolt lying on the floor with another lying across it, centre over centre."""
    lower = lying_pose(bolt.mesh, 50.0, 50.0, 0.0)
    upper = resting_on(bolt.mesh, lower, lying_pose(bolt.mesh, 50.0, 50.0, 90.0))
    scene, heights, calibration = _scan(bolt, [lower, upper], IVC3DConfig())
    assert scene.truth["instances"][0]["covered_fraction"] > 0.2
    return lower, upper, heights, calibration


def test_verdict_rejects_a_bolt_with_another_lying_across_it(model, config, crossed):
    lower, _, heights, calibration = crossed
    verdict = verify_pose(heights, model, lower, calibration, config, CAMERA)
    assert verdict.covered > config.max_covered
    assert not verdict.accepted


def test_verdict_accepts_the_bolt_lying_on_top(model, config, crossed):
    _, upper, heights, calibration = crossed
    verdict = verify_pose(heights, model, upper, calibration, config, CAMERA)
    assert verdict.accepted and verdict.covered < 0.01


@pytest.mark.parametrize("turn", [0.0, 17.0])
def test_a_flat_top_laid_flush_into_the_floor_is_rejected_by_its_outline(bolt, model, config, turn):
    # a bolt elsewhere in the bin; the floor around (25, 25) is bare
    _, heights, calibration = _scan(bolt, [lying_pose(bolt.mesh, 65.0, 65.0, 30.0)], IVC3DConfig())
    rotation = Rotation.from_euler("z", turn, degrees=True).as_matrix()     # standing, head up
    flush = np.eye(4)
    flush[:3, :3] = rotation
    flush[:3, 3] = (25.0, 25.0, FLOOR_MM - float((bolt.mesh.vertices @ rotation.T)[:, 2].max()))
    model_heights = model.heights(flush, calibration)
    assert np.nanmax(model_heights) == pytest.approx(FLOOR_MM, abs=1e-3)
    continued = outline_continued(heights, model_heights, np.isfinite(model_heights), config)
    assert continued > config.max_continued
    verdict = verify_pose(heights, model, flush, calibration, config, CAMERA)
    assert verdict.continued == pytest.approx(continued)
    assert not verdict.accepted
    # the floor agrees with the flat top: only the outline tells
    assert verdict.confidence > config.min_confidence


def test_a_neighbour_at_the_part_s_height_across_a_gap_does_not_carry_it_on(config):
    # a strip at the model's height, one pixel of floor beyond the ring's gap: a neighbour beside the part (nested
    # brackets standing on their edges, development bracket seq00-0005 of seeds 1500000); joined to it, a surface
    # the part carries on over
    model_heights = np.full((40, 40), np.nan)
    model_heights[10:30, 10:30] = 18.0
    footprint = np.isfinite(model_heights)
    heights = np.full((40, 40), 2.0)
    heights[footprint] = 18.0
    beside = heights.copy()
    beside[8:32, 31:34] = 18.0          # columns 31-33: past column 30, floor, beside the footprint's last column 29
    assert outline_continued(beside, model_heights, footprint, config) == 0.0
    joined = beside.copy()
    joined[8:32, 30] = 18.0             # the floor between them filled at the part's height: one surface
    assert outline_continued(joined, model_heights, footprint, config) > config.max_continued


def test_outline_continued_is_zero_around_a_real_edge(config):
    heights = np.full((40, 40), 10.0)
    model_heights = np.full((40, 40), np.nan)
    model_heights[15:25, 15:25] = 18.0
    heights[15:25, 15:25] = 18.0
    footprint = np.isfinite(model_heights)
    assert outline_continued(heights, model_heights, footprint, config) == 0.0
    # the scan carrying on at the model's height all around: all of the ring continues
    assert outline_continued(np.full((40, 40), 18.0), model_heights, footprint, config) == 1.0
    # a ring that is mostly missing says nothing
    sparse = np.full((40, 40), np.nan)
    sparse[15:25, 15:25] = 18.0
    sparse[0, 0] = 18.0
    assert outline_continued(sparse, model_heights, footprint, config) == 0.0


def test_measured_ring_share_counts_the_ring_beyond_the_gap_the_scan_measures(config):
    footprint = np.zeros((40, 40), bool)
    footprint[15:25, 15:25] = True
    heights = np.full((40, 40), 10.0)
    assert measured_ring_share(heights, footprint, config) == 1.0
    # the ring lies ring_gap_px beyond the outline, ring_px wide: missing data inside the gap does not count
    gap = np.where(dilate(footprint, config.ring_gap_px), np.nan, heights)
    assert measured_ring_share(gap, footprint, config) == 1.0
    # the half of the ring right of the footprint's middle column in shadow
    shadowed = heights.copy()
    shadowed[:, 20:] = np.nan
    assert measured_ring_share(shadowed, footprint, config) == pytest.approx(0.5, abs=0.05)
    assert measured_ring_share(np.full((40, 40), np.nan), footprint, config) == 0.0
    assert measured_ring_share(heights, np.zeros((40, 40), bool), config) == 1.0


def test_verdict_needs_the_scan_to_show_the_footprint(bolt, model, config):
    calibration = Calibration()
    nothing = np.full(calibration.shape, np.nan)
    verdict = verify_pose(nothing, model, lying_pose(bolt.mesh, 50.0, 50.0, 0.0), calibration, config, CAMERA)
    assert verdict.measured == 0.0 and not verdict.accepted


# -- expected_missing -----------------------------------------------------------------------------------------------
def test_expected_missing_explains_the_bolts_own_camera_shadow(bolt, model, config):
    truth = lying_pose(bolt.mesh, 50.0, 50.0, 30.0)
    scene, heights, calibration = _scan(bolt, [truth], IVC3DConfig().noise_free())
    model_heights = model.heights(truth, calibration)
    unseen = expected_missing(heights, model_heights, calibration, config, CAMERA)
    occluded = scene.virtual.camera_occlusion & (scene.virtual.hit_id == 0) & np.isfinite(model_heights)
    assert occluded.sum() > 10
    assert (unseen & occluded).sum() >= 0.9 * occluded.sum()
    assert not (unseen & ~np.isfinite(model_heights)).any()
    # with the camera on the other side the same pixels are not all explained
    other = expected_missing(heights, model_heights, calibration, config, Camera(30.0, -1))
    assert (other & occluded).sum() < (unseen & occluded).sum()


# -- beside_higher ------------------------------------------------------------------------------------------------
def test_beside_higher_reaches_in_from_a_higher_surface_at_the_outline(config):
    model_heights = np.full((40, 40), np.nan)
    model_heights[10:30, 10:30] = 15.0
    footprint = np.isfinite(model_heights)
    heights = np.full((40, 40), 10.0)                 # the floor around, lower
    heights[10:30, 32:36] = 22.0                      # something higher, two pixels right of the outline
    marked = beside_higher(heights, model_heights, footprint, config)
    inside = marked & footprint
    assert inside[10:30, 30 - (config.overhang_px - 2):30].all()     # reached in from column 32
    assert not inside[:, :30 - (config.overhang_px - 2)].any()
    # lower surfaces around, or higher ones farther off than the reach, mark nothing
    assert not beside_higher(np.full((40, 40), 10.0), model_heights, footprint, config).any()
    far = np.full((40, 40), 10.0)
    far[10:30, 30 + config.overhang_px + 1:] = 22.0
    assert not (beside_higher(far, model_heights, footprint, config) & footprint).any()


def test_a_part_missing_beside_something_higher_is_shadowed(bolt, model, config):
    # a bolt standing on its head, alone; then its head's edge on one side goes missing and, just
    # outside, something higher shows: a neighbour that may lie over the edge unseen
    head_down = np.diag([1.0, -1.0, -1.0, 1.0])
    head_down[:3, 3] = (50.0, 50.0, FLOOR_MM + float(bolt.mesh.vertices[:, 2].max()))
    _, heights, calibration = _scan(bolt, [head_down], IVC3DConfig().noise_free())
    clean = verify_pose(heights, model, head_down, calibration, config, CAMERA)
    assert clean.accepted and clean.shadowed < 0.01
    footprint = clean.footprint
    cols = np.flatnonzero(footprint.any(axis=0))
    edge = footprint & (np.arange(footprint.shape[1]) >= cols.max() - 2)      # three columns at the right edge
    leaning = heights.copy()
    leaning[edge] = np.nan
    beside = ~footprint & np.roll(edge, 3, axis=1)
    leaning[beside] = np.nanmax(clean.model_heights) + 5.0
    verdict = verify_pose(leaning, model, head_down, calibration, config, CAMERA)
    assert verdict.shadowed > config.max_doubt


# -- the crop: verify_pose judges on the model's window grown by judged_margin_px ------------------------------------
def _full_image_verdict(heights, model, pose, calibration, config, camera):
    """The plain reference: every test on the whole image, with scipy's morphology (verify_pose before the crop)."""
    from scipy import ndimage

    from registration.verify import edge_heights

    model_heights = model.heights(pose, calibration)
    footprint = np.isfinite(model_heights)
    judged = ndimage.binary_erosion(footprint, iterations=config.edge_px)
    scanned = np.isfinite(heights)
    measured = judged & scanned
    difference = heights[measured] - model_heights[measured]
    agree = int((np.abs(difference) <= config.agree_mm).sum())
    above, below = int((difference > config.agree_mm).sum()), int((difference < -config.agree_mm).sum())
    edge = edge_heights(model_heights)
    occluders = np.fmax(heights, model_heights)
    from scanner.scan import grid_normals
    normals = grid_normals(model_heights, calibration)
    grazing = np.minimum(normals[..., 2], normals @ camera.direction) < np.cos(np.radians(config.steep_deg))
    unseen = camera.hidden(model_heights, occluders, calibration, margin_mm=config.agree_mm) | (grazing & footprint)
    unexplained = int((judged & ~scanned & ~unseen).sum())
    by_others = camera.hidden(model_heights, np.where(footprint, np.nan, heights), calibration,
                              margin_mm=config.agree_mm)
    near = ndimage.binary_dilation(footprint, iterations=config.overhang_px) & ~footprint & scanned
    higher = np.zeros(footprint.shape, bool)
    higher[near] = heights[near] > edge[near] + config.agree_mm
    beside = ndimage.binary_dilation(higher, iterations=config.overhang_px)
    shadowed = int((judged & ~scanned & (by_others | beside)).sum())
    inside = ndimage.binary_dilation(footprint, iterations=config.ring_gap_px)
    around = ndimage.binary_dilation(inside, iterations=config.ring_px) & ~inside
    ring = around & scanned
    # carried on: at the edge's height, and joined to the footprint through pixels at that height
    at_edge = ndimage.binary_dilation(inside, iterations=config.ring_px) & scanned
    at_edge[at_edge] = np.abs(heights[at_edge] - edge[at_edge]) <= config.agree_mm
    labels, _ = ndimage.label(at_edge | footprint, structure=np.ones((3, 3)))
    joined = np.isin(labels, np.unique(labels[footprint]))
    continued = 0.0 if ring.sum() < config.min_ring_measured * max(int(around.sum()), 1) \
        else float((ring & at_edge & joined).sum()) / float(ring.sum())
    n = max(agree + above + below + unexplained, 1)
    return {"confidence": agree / n, "covered": above / n, "violated": below / n, "unexplained": unexplained / n,
            "continued": continued, "measured": float(measured.sum()) / max(int(judged.sum()), 1),
            "shadowed": shadowed / max(int(judged.sum()), 1)}


@pytest.mark.parametrize("x, y, yaw, dx", [(50.0, 50.0, 20.0, 0.0), (50.0, 50.0, 20.0, 2.5), (4.0, 96.0, 60.0, 0.0),
                                           (97.0, 3.0, 110.0, 1.0)])
def test_verdict_on_the_crop_equals_the_whole_image_reference(bolt, model, config, x, y, yaw, dx):
    """Free bolts, one shifted off its place, and bolts at the scan's corners (their window clipped), with a
    second bolt beside them to shadow and cover."""
    truth = lying_pose(bolt.mesh, x, y, yaw)
    other = lying_pose(bolt.mesh, x + 12.0 * (1 if x < 50 else -1), y, yaw + 70.0)
    _, heights, calibration = _scan(bolt, [truth, other], IVC3DConfig())
    pose = truth.copy()
    pose[0, 3] += dx
    verdict = verify_pose(heights, model, pose, calibration, config, CAMERA)
    expected = _full_image_verdict(heights, model, pose, calibration, config, CAMERA)
    assert {key: getattr(verdict, key) for key in expected} == expected
    np.testing.assert_array_equal(verdict.footprint, np.isfinite(model.heights(pose, calibration)))


def test_two_poses_are_weighed_where_they_differ_only():
    # an L seen from above, its short leg at the left edge (first) or the right (second) of a shared top
    from registration.verify import VerifyConfig, compare_poses

    config = VerifyConfig(agree_mm=0.5, differ_mm=2.0, edge_px=1)
    top = np.full((20, 30), np.nan)
    top[5:15, 5:25] = 30.0
    first, second = top.copy(), top.copy()
    first[5:15, 2:5] = 20.0     # the leg at the left, 10 mm below the top
    second[5:15, 25:28] = 20.0  # ...or at the right
    scan = np.full(top.shape, 10.0)            # the floor around
    scan[5:15, 5:25] = 30.1                    # the shared top, as seen
    scan[5:15, 2:5] = 20.2                     # the left leg, as seen
    comparison = compare_poses(scan, first, second, config)
    # the left leg's pixels off both outlines' edges agree with the first; where the second puts its leg the scan
    # sees the floor, through it; the shared top counts for neither
    leg = 8 * 2          # rows 6-13 and two of the leg's three columns: the outermost lies on the outline's edge
    assert comparison.pixels == 2 * leg
    assert comparison.first == leg and comparison.second == -leg

    scan[5:15, 25:28] = 35.0                   # something lies across where the second puts its leg
    covered = compare_poses(scan, first, second, config)
    assert covered.first == leg and covered.second == 0   # a scan above a pose says nothing against it

    scan[5:15, 2:5] = np.nan                   # the left leg in shadow: the scan cannot tell the two apart
    assert compare_poses(scan, first, second, config).first == 0
