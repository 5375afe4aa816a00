"""The main job end to end: seeded simulated piles, picks measured against the ground truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from database.build import DatabaseConfig, build_database
from database.store import DatabaseError
from registration import Locator, locate
from registration.match import match_pick
from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.pile import Bin
from scanner.scan import Scan, ScanError
from scanner.scene import SceneConfig, scan_pile, simulate_piles

# The bar for the test set: the first pick is a bolt nothing lies on, within these.
MAX_ADD_S_MM = 1.0
MAX_AXIS_DEG = 3.0
MIN_FOUND = 0.95
SMALL_BIN = Bin((50.0, 50.0), (64.0, 64.0))

# 20 piles over varied settings: camera side and angle, bin rim in view, standing bolts, crowding.
PILE_SETS = [
    ("default", SceneConfig(parts=10, bin=SMALL_BIN), 4),
    ("rim", SceneConfig(parts=10, bin=SMALL_BIN, bin_walls=True), 4),
    ("camera -y 25deg", SceneConfig(parts=10, bin=SMALL_BIN,
                                    sensor=IVC3DConfig(camera_side=-1, triangulation_angle_deg=25)), 4),
    ("standing", SceneConfig(parts=8, bin=SMALL_BIN, standing=3), 4),
    ("crowded", SceneConfig(parts=16, bin=Bin((50.0, 50.0), (56.0, 56.0))), 4),
]


@pytest.fixture(scope="session")
def database(bolt):
    return build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry),
                          part_name=bolt.name)


@pytest.fixture(scope="session")
def locator(database):
    return Locator(database)


@pytest.fixture(scope="module")
def outcomes(bolt, locator, database):
    """(set name, scene, result, match) for every pile of the test set."""
    rows = []
    for index, (name, config, count) in enumerate(PILE_SETS):
        for scene in simulate_piles(count, seed=1000 + 100 * index, config=config, part=bolt):
            result = locator.locate(scene.scan)
            match = None
            if result.picks:
                pick = result.picks[0]
                match = match_pick(pick.pose, pick.rough_pose, scene.truth, database.mesh_vertices, database.symmetry)
            rows.append((name, scene, result, match))
    return rows


def test_the_topmost_free_bolt_is_found_in_95_percent_of_piles(outcomes):
    found = [m is not None and m.free and m.errors["add_s_mm"] < MAX_ADD_S_MM and m.errors["axis_deg"] < MAX_AXIS_DEG
             for _, _, _, m in outcomes]
    misses = [(name, scene.name) for (name, scene, _, _), ok in zip(outcomes, found) if not ok]
    assert len(outcomes) >= 20
    assert np.mean(found) >= MIN_FOUND, f"missed: {misses}"


def test_refinement_improves_on_the_rough_pose(outcomes):
    matched = [m for *_, m in outcomes if m is not None]
    rough_t = np.median([m.errors["rough_translation_mm"] for m in matched])
    refined_t = np.median([m.errors["translation_mm"] for m in matched])
    rough_a = np.median([m.errors["rough_axis_deg"] for m in matched])
    refined_a = np.median([m.errors["axis_deg"] for m in matched])
    assert refined_t < rough_t and refined_a < rough_a
    better = np.mean([m.errors["add_s_mm"] < m.errors["rough_add_s_mm"] for m in matched])
    assert better > 0.5
    # and refined poses are precise: the strict level of the issue, 0.5 mm and 2 degrees, in the median
    assert refined_t < 0.5 and refined_a < 2.0


def test_no_confident_pick_is_wrong(outcomes):
    wrong = [(name, scene.name, m.errors) for name, scene, result, m in outcomes
             if m is not None and not (m.pickable and m.errors["add_s_mm"] < 0.1 * scene.truth["diameter_mm"])]
    assert not wrong


def test_standing_bolts_are_found_and_posed(bolt, locator, database):
    """Bolts on their head and on their tip, which the thesis left out, alone on the floor."""
    upright = np.eye(4)
    head_down = np.diag([1.0, -1.0, -1.0, 1.0])        # turned over: the head rests on the floor
    lowest_up = float(-bolt.mesh.vertices[:, 2].min())
    lowest_down = float(bolt.mesh.vertices[:, 2].max())
    floor = SMALL_BIN.floor_z_mm
    poses = []
    for pose, lift, xy in ((upright, lowest_up, (40.0, 45.0)), (head_down, lowest_down, (62.0, 55.0))):
        placed = pose.copy()
        placed[:3, 3] = (*xy, floor + lift)
        poses.append(placed)
    for k in range(2):  # each alone, so that it is the topmost
        scene = scan_pile(bolt, np.array([poses[k]]), SceneConfig(bin=SMALL_BIN), rng=k)
        picks = locator.locate(scene.scan).picks
        assert picks, f"standing bolt {k} not found"
        match = match_pick(picks[0].pose, picks[0].rough_pose, scene.truth, database.mesh_vertices,
                           database.symmetry)
        assert match.errors["translation_mm"] < 0.5 and match.errors["axis_deg"] < 2.0, match.errors


def test_the_bin_rim_is_not_taken_for_a_part(bolt, locator):
    # one bolt lying in a bin whose rim towers over it
    lying = np.eye(4)
    lying[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    lying[:3, 3] = (50.0, 50.0, SMALL_BIN.floor_z_mm + 6.5)
    scene = scan_pile(bolt, np.array([lying]), SceneConfig(bin=SMALL_BIN, bin_walls=True), rng=3)
    result = locator.locate(scene.scan)
    assert result.picks
    assert np.linalg.norm(result.picks[0].pose[:3, 3] - lying[:3, 3]) < 0.5


def test_an_empty_bin_gives_no_pick(bolt, locator):
    for walls in (False, True):
        scene = scan_pile(bolt, np.zeros((0, 4, 4)), SceneConfig(bin=SMALL_BIN, bin_walls=walls), rng=0)
        assert locate(scene.scan, locator.database, locator.config) == []


def test_a_scan_without_valid_pixels_is_an_error(locator):
    scan = Scan(np.full((200, 200), np.nan), Calibration(), "empty.png")
    with pytest.raises(ScanError, match="empty.png: the scan has no valid pixels"):
        locator.locate(scan)


def test_a_database_for_another_calibration_is_refused(locator):
    other = Calibration(profile_distance_mm=0.25, number_of_profiles=400)
    scan = Scan(np.full(other.shape, 12.0), other, "fine.png")
    with pytest.raises(DatabaseError, match=r"y pitch of 0\.5 mm, but fine\.png has a y pitch of 0\.25 mm"):
        locator.locate(scan)


def test_a_scan_smaller_than_a_template_gives_no_confident_pick(locator, bolt):
    small = Calibration(number_of_profiles=40, width_px=40)
    heights = np.full(small.shape, 10.0)
    heights[10:30, 15:25] = 18.0  # a block, smaller than the bolt's template
    picks = locator.locate(Scan(heights, small, "tiny.png")).picks
    assert picks == []


def test_locate_keeps_its_promises_on_a_pile(outcomes):
    name, scene, result, match = outcomes[0]
    pick = result.picks[0]
    assert set(result.timing_ms) == {"segment", "ncc", "icp", "total"}
    assert result.timing_ms["total"] >= result.timing_ms["ncc"] > 0
    assert 0.0 < pick.confidence <= 1.0 and pick.fitness > 0.5 and pick.rmse_mm < 0.5
    np.testing.assert_allclose(pick.pose[:3, :3] @ pick.pose[:3, :3].T, np.eye(3), atol=1e-9)
    assert pick.segmentation in (1, 2)
    record = pick.to_dict()
    assert set(record) >= {"pose", "rough_pose", "ncc", "fitness", "rmse_mm", "confidence", "template", "xyz_mm",
                           "quaternion_wxyz", "kuka_abc_deg"}


def test_every_grouping_searched_is_recorded_with_what_its_search_found(outcomes):
    # what benchmarks/explain.py prints: each candidate's groupings in the order tried, up to the accepted one
    for name, scene, result, match in outcomes:
        assert [s.candidate for s in result.searches] == sorted(s.candidate for s in result.searches)
        assert {s.candidate for s in result.searches} == set(range(len(result.candidates)))
        for k, candidate in enumerate(result.candidates):
            searches = [s for s in result.searches if s.candidate == k]
            names = [candidate.name_of(g) for g in candidate.groupings][:len(searches)]
            assert [s.grouping for s in searches] == names and names[0] == "mask"
            assert searches[0].pixels == candidate.area_px
            assert not any(s.accepted for s in searches[:-1])        # the next grouping only if the one before fails
        accepted = [s.estimate for s in result.searches if s.accepted]
        assert all(any(p is e for e in accepted) for p in result.picks)   # the bolt: no turnover replaces a pick
        assert len(accepted) >= len(result.picks)                         # (picks beyond max_picks dropped)


def test_config_changes_reach_the_stages(database, bolt):
    config = replace(Locator(database).config, max_picks=3, max_candidates=6)
    scene = next(simulate_piles(1, seed=7, config=SceneConfig(parts=12, bin=SMALL_BIN), part=bolt))
    picks = Locator(database, config).locate(scene.scan).picks
    assert 1 <= len(picks) <= 3
    centres = np.array([p.pose[:3, 3] for p in picks])
    if len(picks) > 1:  # different parts, not the same one twice
        assert min(np.linalg.norm(a - b) for i, a in enumerate(centres) for b in centres[i + 1:]) > 5.0


# Piles of the accuracy benchmark that binpick once got wrong, each for its own reason.
ONCE_MISSED = [
    # the floor between sparse parts was joined to a standing bolt's top
    ("sparse", 15020, SceneConfig(parts=5)),
    # a standing bolt's flat top framed by shadow: its outline was not laid on the border of missing data
    ("standing, 40 deg, noisy", 12002, SceneConfig(sensor=IVC3DConfig(triangulation_angle_deg=40.0,
                                                                      noise_sigma_mm=0.08))),
    # the free bolt was the fifth part from the top
    ("crowded", 14021, SceneConfig(parts=20, bin=Bin((50.0, 50.0), (60.0, 60.0)))),
    # the first bolt found has 2 % of it under a neighbour's head, of which the scan shows half
    ("touching, camera -y", 13, SceneConfig(parts=5, sensor=IVC3DConfig(camera_side=-1,
                                                                         triangulation_angle_deg=31.7))),
    # every pick doubtful, and the first found top down a bolt 1.9 % covered; the free bolt found after it was 0.0 %
    # covered, doubtful for 4.5 % in the wall's shadow (rim-0009 of the accuracy benchmark's seeds 50000)
    ("rim, covered first", 51009, SceneConfig(bin_walls=True)),
]


@pytest.mark.parametrize("name, seed, config", ONCE_MISSED, ids=[m[0] for m in ONCE_MISSED])
def test_piles_once_missed_give_a_free_bolt_at_the_strict_level(bolt, locator, database, name, seed, config):
    scene = next(simulate_piles(1, seed=seed, config=config, part=bolt))
    picks = locator.locate(scene.scan).picks
    assert picks
    match = match_pick(picks[0].pose, picks[0].rough_pose, scene.truth, database.mesh_vertices, database.symmetry)
    assert match.free
    assert match.errors["translation_mm"] < 0.5 and match.errors["axis_deg"] < 2.0, match.errors


def _one_bolt_scan(bolt, rng: int = 5):
    """One bolt lying in the small bin, scanned, and a copy of its heights to draw on."""
    from poses import lying_pose

    pose = lying_pose(bolt.mesh, 40.0, 45.0, yaw_deg=30.0, floor=SMALL_BIN.floor_z_mm)
    scene = scan_pile(bolt, pose[None], SceneConfig(bin=SMALL_BIN), rng=rng)
    return pose, scene.scan, scene.scan.heights.copy()


def test_a_spike_blob_lower_than_the_top_is_removed_once_it_is_the_top(bolt, locator):
    # development bracket pile-0002 of seeds 1100000: a 33 px reflection 22 mm above the floor, lower than the parts,
    # survived the scan's spike removal and, once the parts above it were set aside, was segmented with the floor
    # around it and searched, one of the scan's six candidates
    pose, scan, heights = _one_bolt_scan(bolt)
    blob = np.zeros(heights.shape, bool)
    blob[150:157, 150:155] = True                       # 35 px, 8 mm above the floor: below the bolt's top
    heights[blob] = SMALL_BIN.floor_z_mm + 8.0 + np.random.default_rng(0).normal(0.0, 0.3, blob.sum())
    result = Locator(locator.database, replace(locator.config, max_picks=2)).locate(
        Scan(heights, scan.calibration, "blob.png"))
    assert result.picks and np.linalg.norm(result.picks[0].pose[:3, 3] - pose[:3, 3]) < 0.5
    assert not any((c.mask & blob).any() for c in result.candidates)


def test_no_candidate_is_cut_out_of_the_floor(bolt, locator):
    # development bracket crowded-0008 of seeds 1100000: below the parts, four candidates were pieces of the floor,
    # cut apart by shadows, each searched (3 s), none a part
    pose, scan, heights = _one_bolt_scan(bolt)
    heights[:, 120::15] = np.nan                        # the floor beside the bolt in pieces of 14 x 14 px
    heights[::15, 120:] = np.nan
    result = Locator(locator.database, replace(locator.config, max_picks=2)).locate(
        Scan(heights, scan.calibration, "floor.png"))
    assert result.picks and np.linalg.norm(result.picks[0].pose[:3, 3] - pose[:3, 3]) < 0.5
    assert len(result.candidates) == 1


class HigherDoubtful(Locator):
    """Takes every pick left of x = 50 mm for doubtful."""

    def doubtful(self, pick):
        return pick.pose[0, 3] < 50.0 or super().doubtful(pick)


class HigherRefused(Locator):
    """Refuses every pose left of x = 50 mm."""

    def search(self, *args, **kwargs):
        found, accepted, score = super().search(*args, **kwargs)
        return found, accepted and (found is None or found.pose[0, 3] > 50.0), score


@pytest.mark.parametrize("kind", [HigherDoubtful, HigherRefused])
def test_a_scan_with_no_pick_sure_of_being_free_looks_further_down(bolt, locator, kind):
    # development bracket pile-0002 of seeds 1100000: the six highest parts held no free one, and the pick was a
    # bracket 2 % covered; the seventh was free. Development plate crowded-0006 of seeds 1300000: three of the six
    # candidates went to one peak, each segment another covered plate's, and no pose was accepted; the seventh was
    # the free plate. Here the higher of two bolts is taken for doubtful, or refused.
    from poses import lying_pose

    high = np.eye(4)
    high[:3, 3] = (35.0, 40.0, SMALL_BIN.floor_z_mm - bolt.mesh.vertices[:, 2].min())   # standing on its tip...
    low = lying_pose(bolt.mesh, 65.0, 60.0, yaw_deg=30.0, floor=SMALL_BIN.floor_z_mm)  # ...above one lying
    scene = scan_pile(bolt, np.stack([high, low]), SceneConfig(bin=SMALL_BIN), rng=6)

    config = replace(locator.config, max_candidates=1, doubt_candidates=1)
    result = kind(locator.database, config).locate(scene.scan)
    assert len(result.candidates) == 2
    assert np.linalg.norm(result.picks[0].pose[:3, 3] - low[:3, 3]) < 0.5
    alone = kind(locator.database, replace(config, doubt_candidates=0)).locate(scene.scan)
    assert len(alone.candidates) == 1
    if kind is HigherRefused:
        assert not alone.picks
    else:
        assert alone.picks[0].pose[0, 3] < 50.0                            # without: the doubtful one



def test_the_search_s_rotation_distances_are_the_reported_errors_exactly_where_they_tie_with_distinct_deg(
        database, locator):
    # on the thesis's grid of views many pairs lie exactly `distinct_deg` apart: there the fast angles (by the trace)
    # are replaced by `rotation_error_deg`'s, whose numbers decided those ties before (the same hypotheses kept)
    from registration.metrics import rotation_error_deg

    rotations = database.rotations
    first = rotations[0]
    angles = locator.rotation_distance(first, rotations)
    exact = np.array([rotation_error_deg(first, other, database.symmetry) for other in rotations])
    np.testing.assert_allclose(angles, exact, rtol=0, atol=1e-9)
    tied = np.abs(exact - locator.config.rough.distinct_deg) < 1e-6
    assert tied.sum() >= 10
    np.testing.assert_array_equal(angles[tied], exact[tied])


def _refined(confidence, explanation, rmse_mm=0.2, template=0):
    from registration.pose import PoseEstimate

    return PoseEstimate(np.eye(4), np.eye(4), 0.5, 0.9, rmse_mm, confidence, template, explanation=explanation)


def test_of_refined_poses_explaining_alike_the_one_the_scan_agrees_with_most_wins(locator):
    # development nut seq04-0007 of seeds 2200000: three poses 0.15-0.30 mm from the nut at 0.968-0.969 and one
    # turned 13 deg at 0.961 that explained a pixel more (0.752 against 0.750); it was picked
    right = [_refined(0.968, 0.750, template=1), _refined(0.969, 0.749, template=3), _refined(0.968, 0.750, 0.3, 10)]
    turned = _refined(0.961, 0.752, template=7)
    best, accepted = locator.best_refined([(e, True) for e in right] + [(turned, True)])
    assert accepted and best.template == 3
    # a score higher by more than the tie still wins, whatever the agreement
    explains_more = _refined(0.95, 0.750 + locator.config.explanation_tie + 0.005, template=5)
    assert locator.best_refined([(e, True) for e in right] + [(explains_more, True)])[0].template == 5
    # accepted first; of equals, the least residual, then the first refined
    refused = _refined(0.99, 0.9, template=8)
    assert locator.best_refined([(refused, False), (turned, True)]) == (turned, True)
    assert locator.best_refined([(refused, False)]) == (refused, False)
    ties = [_refined(0.97, 0.8, 0.3, 20), _refined(0.97, 0.8, 0.2, 21), _refined(0.97, 0.8, 0.2, 22)]
    assert locator.best_refined([(e, True) for e in ties])[0].template == 21


def _verdict(accepted, confidence, covered, overhung):
    from registration.verify import Verdict

    return Verdict(confidence, covered, 0.0, 0.0, 0.0, 0.9, np.zeros((1, 1), bool), np.zeros((1, 1)), accepted,
                   overhung=overhung)


def test_a_slid_pose_is_taken_only_accepted_agreed_with_more_and_neither_covered_nor_overhung_beyond_the_bound(
        locator):
    # development bracket crowded-0003 of seeds 2200000 and seq00-0005 of 2400000: brackets 3.8 % and 2.6 % covered
    # in truth were slid right, accepted at 0.93 (2.8 % seen covered, 1.2 % overhung) and 0.99 (1.0 %, 2.2 %), and
    # picked from piles with no free part, where the poses they were slid from had been refused
    refused = _verdict(False, 0.74, 0.10, 0.01)
    assert not locator.slid_better(_verdict(True, 0.934, 0.028, 0.012), refused)
    assert not locator.slid_better(_verdict(True, 0.990, 0.010, 0.022), refused)
    # the free channel slid back onto its scan (development channel seq03-0007 of 2300000), and one 0.4 mm off its
    # truth whose thin walls miss their scan over 2 %
    assert locator.slid_better(_verdict(True, 0.978, 0.008, 0.0), _verdict(False, 0.76, 0.19, 0.01))
    assert locator.slid_better(_verdict(True, 0.967, 0.0195, 0.0), _verdict(False, 0.76, 0.19, 0.01))
    # agreed with less, or refused, it is not taken
    assert not locator.slid_better(_verdict(True, 0.96, 0.0, 0.0), _verdict(True, 0.965, 0.0, 0.0))
    assert not locator.slid_better(_verdict(False, 0.99, 0.0, 0.0), refused)
