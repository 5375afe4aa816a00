"""Every zoo part through simulate -> build-db -> locate, and the regressions of parts other than the bolt."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from database.build import DatabaseConfig, build_database
from registration.locate import LocateConfig, Locator, explanation_score, unexplained_share
from registration.match import match_pick
from registration.metrics import mssd, rotation_error_deg
from registration.pose import PoseEstimate
from registration.segment import segment_topmost
from registration.verify import PosedModel, VerifyConfig, measured_ring_share, verify_pose
from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.pile import Bin
from scanner.scene import SceneConfig, scan_pile, simulate_piles
from scanner.zoo import ChannelSize, zoo_part

from helpers import benchmark_scene, benchmark_sequence_scene
from poses import lying_flat, resting_on

FLOOR_MM = 10.0
RIGHT_MSSD_MM = 1.0
# ...within 1 mm at every vertex, except where the suite's coarse database leaves ICP a 7.5 deg start: the
# benchmark (benchmarks/parts.py) holds every part to 1 mm at build-db's default step.
COARSE_MSSD_MM = {"channel": 1.5, "bracket": 1.5, "plate": 1.5}
SMALL_BIN = Bin((50.0, 50.0), (70.0, 70.0))
SENSOR = IVC3DConfig(camera_side=-1, triangulation_angle_deg=25.0, noise_sigma_mm=0.06)
# A coarse database keeps the suite fast; ICP brings the rough pose in from half a step.
STEP_DEG = {"bolt": 10.0, "nut": 10.0, "dowel": 10.0, "bushing": 10.0, "washer": 10.0,
            "channel": 15.0, "bracket": 15.0, "plate": 15.0}


@pytest.fixture(scope="module")
def bracket():
    return zoo_part("bracket")


def test_a_bracket_leg_put_pointing_down_under_it_is_refused_by_the_floor(bracket):
    # lying on its long leg, the short leg up: the scan cannot see under the long leg, where the
    # short leg would be if the bracket were turned over about the long leg's axis
    truth = lying_flat(bracket.mesh)
    scene = scan_pile(bracket, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(1), name="bracket")
    heights, calibration = scene.scan.heights, scene.scan.calibration
    # (the standing leg's top edge lies over this footprint: let "covered" not decide, only the floor)
    model, config = PosedModel(bracket.mesh), VerifyConfig(agree_mm=0.5, max_covered=1.0)
    flipped = truth.copy()   # turned over about the long leg's axis...
    flipped[:3, :3] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    # ...and lowered until its long leg's top face lies where the true one's does: from above, the same plate
    true_top, flipped_top = model.heights(truth, calibration), model.heights(flipped, calibration)
    leg = np.isfinite(true_top) & np.isfinite(flipped_top) & (true_top < FLOOR_MM + 3.0)
    flipped[2, 3] += float(np.median(true_top[leg] - flipped_top[leg]))
    good = verify_pose(heights, model, truth, calibration, config, None, floor_mm=FLOOR_MM)
    bad = verify_pose(heights, model, flipped, calibration, config, None, floor_mm=FLOOR_MM)
    assert good.accepted and good.sunk_mm == 0.0
    assert bad.sunk_mm > 10.0 and not bad.accepted
    blind = verify_pose(heights, model, flipped, calibration, config, None)   # without the floor...
    assert blind.sunk_mm == 0.0 and blind.accepted and blind.confidence > 0.9   # ...the scan cannot refute it


def test_a_hypothesis_that_leaves_the_segmented_part_unexplained_ranks_lower(bracket):
    truth = lying_flat(bracket.mesh)
    scene = scan_pile(bracket, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(2), name="bracket")
    heights, calibration = scene.scan.heights, scene.scan.calibration
    model, config = PosedModel(bracket.mesh), VerifyConfig(agree_mm=0.5)
    from scipy import ndimage

    footprint = np.isfinite(model.heights(truth, calibration))
    segment = ndimage.binary_erosion(footprint, iterations=config.edge_px) & np.isfinite(heights)
    shifted = truth.copy()
    shifted[0, 3] += 6.0
    good = unexplained_share(segment, verify_pose(heights, model, truth, calibration, config))
    bad = unexplained_share(segment, verify_pose(heights, model, shifted, calibration, config))
    assert good < 0.1 and bad > good + 0.2


# (the channel's first pile was a known miss until a turnover turned about the middle of the part's extent:
# its topmost channel, on its side, was picked turned half over, and is now flagged ambiguous and left for another)
@pytest.mark.parametrize("name", list(STEP_DEG))
def test_every_zoo_part_round_trips_simulate_build_db_locate(name):
    part = zoo_part(name)
    calibration = Calibration()
    config = SceneConfig(parts=4, bin=SMALL_BIN, sensor=SENSOR, calibration=calibration)
    database = build_database(part.mesh, calibration, DatabaseConfig(step_deg=STEP_DEG[name]), part_name=name)
    locator = Locator(database)
    right = 0
    for scene in simulate_piles(2, seed=300, config=config, part=part):
        picks = locator.locate(scene.scan).picks
        assert picks, f"{name}/{scene.name}: no pick"
        match = match_pick(picks[0].pose, picks[0].rough_pose, scene.truth, database.mesh_vertices,
                           database.mesh_symmetry)
        right += match.free and match.errors["mssd_mm"] < COARSE_MSSD_MM.get(name, RIGHT_MSSD_MM)
    assert right == 2


@pytest.fixture(scope="module")
def channel_locator():
    channel = zoo_part("channel")
    database = build_database(channel.mesh, Calibration(), DatabaseConfig(step_deg=60.0), part_name="channel")
    return channel, Locator(database)


@pytest.mark.parametrize("on_its_side, ambiguous", [(True, True), (False, False)])
def test_a_channel_on_its_side_is_ambiguous_on_its_back_it_is_not(channel_locator, on_its_side, ambiguous):
    # on its side, the scanner sees one flat wall whichever way the channel opens; on its back, both walls
    from registration.pose import PoseEstimate

    channel, locator = channel_locator
    rotation = Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix() if on_its_side else np.eye(3)
    truth = lying_flat(channel.mesh, rotation=rotation)
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(4), name="channel")
    state = locator.prepare(scene.scan)
    verdict = locator.verdict(state, truth)
    assert verdict.accepted
    estimate = PoseEstimate(truth, truth, 1.0, 1.0, 0.0, verdict.confidence, 0)
    segment = verdict.agree
    turned = locator.turn_over(state, estimate, segment, explanation_score(verdict, segment))
    assert turned.ambiguous == ambiguous
    np.testing.assert_allclose(turned.pose, truth)   # the pick stays: nothing explains the scan better


def test_a_pick_a_little_off_is_ambiguous_where_its_turnover_explains_the_scan_as_well(channel_locator):
    # a channel on its side, its pick 1 mm and 3 deg off: refined again, the pose turned over (opening the other
    # way) explains the scan as well as the pick does; judged against the pick as it came, before its own second
    # refinement, the turnover seemed better and replaced it, unflagged (seq04-0004 of the development seeds)
    from registration.pose import PoseEstimate

    channel, locator = channel_locator
    truth = lying_flat(channel.mesh, rotation=Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix())
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN, sensor=SENSOR), np.random.default_rng(4),
                      name="channel")
    state = locator.prepare(scene.scan)
    off = truth.copy()
    off[:3, :3] = Rotation.from_euler("z", 3.0, degrees=True).as_matrix() @ truth[:3, :3]
    off[:3, 3] += (1.0, 0.0, 0.0)
    segment = locator.verdict(state, truth).agree
    verdict = locator.verdict(state, off)
    picked = locator.turn_over(state, PoseEstimate(off, off, 1.0, 1.0, 0.0, verdict.confidence, 0), segment,
                               explanation_score(verdict, segment))
    assert picked.ambiguous
    assert mssd(picked.pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_a_turnover_turns_about_the_middle_of_what_the_scan_shows_and_leaves_it_in_place(channel_locator):
    # the channel's centre of mass lies 1.5 mm off the middle of its extent, toward its web: turned over about it,
    # a channel on its side would open the other way 3 mm beside where it lies, beyond ICP's reach on a flat top
    from registration.locate import turned_about

    channel, locator = channel_locator
    pose = lying_flat(channel.mesh, rotation=Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix())
    scene = scan_pile(channel, pose[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(4), name="channel")
    state = locator.prepare(scene.scan)
    turn = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    centre = locator.seen_centre(state, pose, locator.verdict(state, pose).agree)
    model, calibration = locator.model, state.calibration
    before = np.isfinite(model.heights(pose, calibration))
    after = np.isfinite(model.heights(turned_about(pose, turn, centre), calibration))
    about_mass = np.isfinite(model.heights(turned_about(pose, turn, np.zeros(3)), calibration))
    assert (before & after).sum() / (before | after).sum() > 0.97
    assert (before & about_mass).sum() / (before | about_mass).sum() < 0.8


@pytest.fixture(scope="module")
def channel_database_10deg():
    channel = zoo_part("channel")
    return channel, build_database(channel.mesh, Calibration(), DatabaseConfig(step_deg=10.0), part_name="channel")


def test_a_lone_channel_open_side_up_is_picked(channel_database_10deg):
    # its walls' tops, eaten by their edges, were left out of the segment: every pose fitted to the web alone
    # reached through the floor, and the last channel of a sequence got no pick (seq05-0007, seq07-0007 of the
    # development seeds); the candidate regrouped with its walls is tried next
    channel, database = channel_database_10deg
    truth = lying_flat(channel.mesh, 42.0, 65.7, Rotation.from_euler("z", 95.6, degrees=True).as_matrix())
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN, sensor=SENSOR), np.random.default_rng(0),
                      name="channel")

    picks = Locator(database).locate(scene.scan).picks
    assert picks and mssd(picks[0].pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_a_pick_turned_over_that_explains_the_scan_better_replaces_it(channel_locator):
    # a channel on its back, offered upside down (its walls where the scan shows its floor): turned over, it is right
    from registration.pose import PoseEstimate

    channel, locator = channel_locator
    truth = lying_flat(channel.mesh)
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(6), name="channel")
    state = locator.prepare(scene.scan)
    upside_down = truth.copy()
    upside_down[:3, :3] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    upside_down = locator.refine(state, locator.source_points(state, upside_down), upside_down).pose  # as ICP leaves it
    segment = locator.verdict(state, truth).agree
    offered = PoseEstimate(upside_down, upside_down, 1.0, 1.0, 0.0, 0.5, 0)
    turned = locator.turn_over(state, offered, segment,
                               explanation_score(locator.verdict(state, upside_down), segment))

    assert mssd(turned.pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM
    assert turned.confidence > 0.9 and not turned.ambiguous


@pytest.mark.parametrize("shape", ["block", "cylinder"])
def test_a_part_that_is_not_the_database_s_is_not_picked(shape):
    # a 10 x 20 x 5 mm block (or an 8 x 16 mm cylinder) in a bolt database: the issue saw the block picked with
    # confidence 0.89, the bolt's origin below the floor; whatever pose fits its top, the rest of the bolt
    # would reach through the floor (refused) or be seen through
    import trimesh

    from scanner.parts import Part, Symmetry, bundled_bolt

    mesh = trimesh.creation.box((10.0, 20.0, 5.0)) if shape == "block" else \
        trimesh.creation.cylinder(radius=4.0, height=16.0, sections=48)
    other = Part(shape, mesh, [mesh.copy()], Symmetry())
    scene = scan_pile(other, lying_flat(other.mesh)[None], SceneConfig(bin=SMALL_BIN, sensor=SENSOR),
                      np.random.default_rng(5), name=shape)
    bolt = bundled_bolt()
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    result = Locator(database).locate(scene.scan)
    assert not result.picks, [(p.confidence, p.pose[:3, 3]) for p in result.picks]


@pytest.mark.parametrize("turned_deg", [0.0, 3.0, -3.5])
def test_a_flat_face_up_gets_its_turn_about_the_vertical_from_its_outline(turned_deg):
    # a plate lying flat: ICP sees only horizontal faces and cannot observe the turn about the vertical
    from registration.refine import RefineConfig, align_outline

    plate = zoo_part("plate")
    truth = lying_flat(plate.mesh)
    scene = scan_pile(plate, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(7), name="plate")
    calibration = scene.scan.calibration
    start = truth.copy()
    start[:3, :3] = Rotation.from_euler("z", turned_deg, degrees=True).as_matrix() @ truth[:3, :3]
    model = PosedModel(plate.mesh)
    weak = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])   # both horizontal directions unobserved
    aligned = align_outline(start, weak, scene.scan.heights, model.heights(start, calibration), calibration,
                            RefineConfig(max_shift_mm=2.0), edge_jump_mm=1.5, agree_mm=0.5, turn_deg=4.5)
    # a plate already turned right stays (the turns tried run through 0); one 3 or 3.5 deg off (between the turns
    # tried first, every 2 deg) comes back to within the outline's resolution
    assert rotation_error_deg(aligned, truth) < (0.2 if turned_deg == 0 else 0.75)
    assert np.linalg.norm(aligned[:2, 3] - truth[:2, 3]) < 0.5


@pytest.fixture(scope="module")
def bracket_locator_60deg(bracket):
    database = build_database(bracket.mesh, Calibration(), DatabaseConfig(step_deg=60.0), part_name="bracket")
    return Locator(database)


def test_a_standing_part_s_flat_top_turned_by_most_of_a_sampling_step_is_turned_back_by_its_outline(channel_locator):
    # a channel standing on its end shows its U-shaped end face alone: ICP cannot observe the turn about the
    # vertical, and NCC's rough pose may be a whole sampling step off in that turn (development channel
    # standing-0002 of seeds 180000: 8.2 deg at a 7.5 deg step, left 1.6 mm off where the outline was turned
    # within half a step only); the outline is turned within a whole step
    channel, locator = channel_locator
    step = locator.database.header["sampling"]["step_deg"]
    truth = lying_flat(channel.mesh, rotation=Rotation.from_euler("y", -90.0, degrees=True).as_matrix())
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(4), name="channel")
    state = locator.prepare(scene.scan)
    centre = truth[:3, :3] @ locator.middle + truth[:3, 3]
    turn = Rotation.from_euler("z", 0.8 * step, degrees=True).as_matrix()
    start = np.eye(4)
    start[:3, :3] = turn @ truth[:3, :3]
    start[:3, 3] = centre + turn @ (truth[:3, 3] - centre)
    refined = locator.refine(state, locator.source_points(state, start), start)
    assert refined.unobserved == 2                    # the end face pins down neither horizontal direction
    assert mssd(refined.pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_a_pose_the_scan_agrees_with_better_than_with_its_refinement_is_settled_where_it_is():
    # a plate lying flat shows ICP one face and its outline, whose slide and turn ICP on the scan's points let
    # drift: from the truth it moved 1.8 mm (0.95 against 0.99 at the truth). Its turnover, which had landed
    # 0.4 mm from the truth, was refused so, and the pick, the plate upside down, was kept (development plate
    # pile-0001 of seeds 400000, simulated here as the benchmark does)
    plate = zoo_part("plate")
    config = SceneConfig(parts=10, sensor=SENSOR)
    config = replace(config, bin=Bin.for_field_of_view(config.calibration.extent_mm, wall_height_mm=12.0))
    scene = next(simulate_piles(1, seed=410001, config=config, part=plate))
    database = build_database(plate.mesh, Calibration(), DatabaseConfig(step_deg=60.0), part_name="plate")
    # ICP's and the outline's reach as at build-db's 9 deg step for the plate, not the coarse database's
    locate_config = LocateConfig.for_database(database)
    locator = Locator(database, replace(locate_config, refine=replace(locate_config.refine, max_turn_deg=27.0)))
    locator.outline_turn_deg = 9.0
    state = locator.prepare(scene.scan)
    truth = np.asarray(scene.truth["instances"][9]["pose"])
    at_truth = locator.verdict(state, truth)
    assert at_truth.accepted and at_truth.confidence > 0.98
    settled, verdict = locator.settle(state, truth)
    assert mssd(settled.pose, truth, plate.mesh.vertices, plate.symmetry) < 0.1
    assert verdict.confidence >= at_truth.confidence


def test_an_accepted_pose_that_explains_little_of_its_candidate_is_searched_wider(channel_database_10deg):
    # development channel seq00-0001 of seeds 180000: a channel on its back, lying on another part, was taken for
    # one on its side, the outer face of its upper wall laid on the web and the two walls beside left unexplained
    # (24 mm off, accepted at 0.96); the right pose, accepted and explaining more, was among the wider search's
    # templates. Here NCC's first hypothesis is made that pose on its side, and refining it leaves it there: ICP does
    # (its wall's flat face shows ICP nothing of where it lies sideways), and the outline lays it 3 mm over, where the
    # scan refutes it, on one machine and not on another (their arithmetic decides between two edges)
    from registration.locate import StageTimer
    from registration.refine import refine_pose
    from registration.rough import Hypothesis
    from registration.segment import Candidate

    channel, database = channel_database_10deg
    below = lying_flat(channel.mesh, rotation=Rotation.from_euler("y", -90.0, degrees=True).as_matrix())
    truth = resting_on(channel.mesh, below, lying_flat(channel.mesh))      # on its back, on a channel standing
    scene = scan_pile(channel, np.stack([below, truth]), SceneConfig(bin=SMALL_BIN), np.random.default_rng(4),
                      name="channel")
    low, high = channel.mesh.bounds
    web = float(np.nanmin(PosedModel(channel.mesh).heights(truth, scene.scan.calibration)))   # the web's inner face
    side = np.eye(4)
    side[:3, :3] = Rotation.from_euler("x", 90.0, degrees=True).as_matrix()     # model y up, z towards -y
    side[:3, 3] = (truth[0, 3], truth[1, 3] + (low[2] + high[2]) / 2, web - high[1])
    first = Hypothesis(-1, 0.5, side, (0.0, 0.0))

    class FirstOnItsSide(Locator):
        def rough(self, state, grouping, exhaustive=False, wider=False, ranking=None, piece=False):
            return super().rough(state, grouping, exhaustive, wider, ranking) if wider else [first]

        def refine(self, state, points, rough_pose):
            if rough_pose is side:
                return refine_pose(points, side, self.surface, self.config.refine)     # ICP alone
            return super().refine(state, points, rough_pose)

    located = FirstOnItsSide(database)
    state = located.prepare(scene.scan)
    whole = located.verdict(state, truth).agree                             # the web and both walls
    candidate = Candidate(whole, 1, web, (slice(None), slice(None)))
    _, accepted, score = located.refine_and_verify(state, candidate, [first], whole)
    assert accepted and score < located.config.verify.min_confidence       # the scan does not refute it
    found, accepted, _ = located.search(state, candidate, whole, StageTimer())
    assert accepted and mssd(found.pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_the_hypotheses_a_sure_pose_that_explains_little_ended_are_searched_wider(channel_database_10deg):
    # development channel crowded-0001 of seeds 1200000, simulated here as the benchmark does: a free channel on
    # its back at the top of a crowded pile. NCC's first hypothesis was a channel on its side, its outer wall laid
    # on the web and the rest sunk under it where the scan cannot refute it: agreed at 1.00, it ended the
    # hypotheses, and the right pose, next in line, was never refined, in the first search nor in the wider one
    # (24 mm off, picked). Nor may the wider search end at the other such pose, its opening the other way, sure as
    # well and explaining no more (development channel standing-0008 of seeds 1300000).
    from registration.locate import StageTimer
    from registration.rough import Hypothesis
    from registration.segment import Candidate

    channel, database = channel_database_10deg
    scene = benchmark_scene(channel, "crowded", 1222001)
    truth = np.asarray(next(r["pose"] for r in scene.truth["instances"] if r["id"] == 13))   # free, on its back
    low, high = channel.mesh.bounds
    side = np.eye(4)     # in the truth's frame: on its side, its outer wall's face on the web's inner face
    side[:3, :3] = Rotation.from_euler("x", 90.0, degrees=True).as_matrix()
    side[:3, 3] = (0.0, (low[2] + high[2]) / 2, low[2] + ChannelSize().wall_mm - high[1])
    near = np.eye(4)     # the right pose, off by what ICP brings in
    near[:3, :3] = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()
    near[:3, 3] = (0.4, -0.3, 0.0)
    turned = np.diag([-1.0, -1.0, 1.0, 1.0])     # the same on its side, turned about the vertical
    hypotheses = [Hypothesis(-1, 0.5, truth @ side, (0.0, 0.0)),
                  Hypothesis(-3, 0.45, truth @ turned @ side, (0.0, 0.0)),
                  Hypothesis(-2, 0.4, truth @ near, (0.0, 0.0))]

    class SideFirst(Locator):
        def rough(self, state, grouping, exhaustive=False, wider=False, ranking=None, piece=False):
            return hypotheses

    locator = SideFirst(database)
    state = locator.prepare(scene.scan)
    whole = locator.verdict(state, truth).agree                             # the web and both walls
    candidate = Candidate(whole, 1, float(np.nanmax(state.heights[whole])), (slice(None), slice(None)))
    for hypothesis in hypotheses[:2]:
        first, accepted, score = locator.refine_and_verify(state, candidate, [hypothesis], whole)
        assert accepted and first.confidence >= locator.config.verify.sure_confidence  # the scan does not refute it
        assert mssd(first.pose, truth, channel.mesh.vertices, channel.symmetry) > 20.0
        assert score < locator.config.verify.min_confidence                 # ...but it leaves the walls unexplained
    found, accepted, score = locator.search(state, candidate, whole, StageTimer())
    assert accepted and score >= locator.config.verify.min_confidence
    assert mssd(found.pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_the_turnovers_of_a_turnover_hold_the_pose_it_came_from(channel_locator):
    # a channel on its side picked 2 deg off upright (development standing-0007: ICP left it 1 mm off) was told
    # apart from its turnover, upright, by the tilt alone, and replaced by it unflagged, 19 mm off; the pick turned
    # back from the turnover is registered as well as the turnover is, and the scan cannot tell the two apart
    channel, locator = channel_locator
    truth = lying_flat(channel.mesh, rotation=Rotation.from_euler("xyz", [-90.0, 0.0, 175.4], degrees=True).as_matrix())
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(3), name="channel")
    state = locator.prepare(scene.scan)
    tilted = truth.copy()
    tilted[:3, :3] = Rotation.from_euler("x", 2.0, degrees=True).as_matrix() @ truth[:3, :3]
    tilted_verdict = locator.verdict(state, tilted)
    turnover, turnover_verdict = min(locator.turned_over(state, tilted, tilted_verdict),
                                     key=lambda found: mssd(found[0].pose, truth, locator.check_points))
    assert mssd(turnover.pose, truth, channel.mesh.vertices, channel.symmetry) > 15.0   # opening the other way
    back = [found for found in locator.turned_over(state, turnover.pose, turnover_verdict)
            if mssd(found[0].pose, truth, channel.mesh.vertices, channel.symmetry) < 0.5]
    assert back and locator.told_apart(state, turnover_verdict, back[0][1]) == 0


def test_a_tilted_face_laid_on_its_outline_slides_in_its_own_plane():
    # a plate on a 30 deg slope, 1 mm off up the slope: ICP cannot observe where it lies in its plane, the outline
    # can; shifted across only (x, y), it left the plate 0.5 mm above the scan, which the depth check then read as
    # seen through (a bracket's short leg on a slope, turned over, was refused so: development crowded-0001)
    from registration.refine import RefineConfig, align_outline

    plate = zoo_part("plate")
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("x", 30.0, degrees=True).as_matrix()
    truth[:3, 3] = (50.0, 50.0, 25.0)
    scene = scan_pile(plate, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(7), name="plate")
    calibration = scene.scan.calibration
    start = truth.copy()
    start[:3, 3] += truth[:3, 1]                       # 1 mm along the plate's own y, up the slope
    model = PosedModel(plate.mesh)
    aligned = align_outline(start, truth[:3, :2], scene.scan.heights, model.heights(start, calibration), calibration,
                            RefineConfig(max_shift_mm=2.0), edge_jump_mm=1.5, agree_mm=0.5)
    off = aligned[:3, 3] - truth[:3, 3]
    assert np.linalg.norm(off) < 0.5                   # back toward the truth...
    assert abs(float(off @ truth[:3, 2])) < 0.05       # ...along the plate, not off it


def test_a_bracket_turned_over_about_the_leg_it_shows_lands_on_that_leg(bracket, bracket_locator_60deg):
    # its short leg face up, its long leg hanging into the pile from one edge: turned over about the leg's own axis
    # (the model's x, 24 deg off every principal axis of inertia) through the middle of what the scan shows, the
    # long leg hangs from the other edge and the scan from above is the same (development crowded-0000: picked
    # 36 mm off, unflagged, the true pose among no turnover tried)
    from registration.locate import turned_about

    locator = bracket_locator_60deg
    half_x = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    assert min(rotation_error_deg(half_x, turn) for turn in locator.turnovers) < 1.0
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec([0.0, -np.pi / 2, 0.0]).as_matrix()   # model +x up
    pose[:3, 3] = (50.0, 50.0, 45.0)
    scene = scan_pile(bracket, pose[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(8), name="bracket")
    state = locator.prepare(scene.scan)
    centre = locator.seen_centre(state, pose, locator.verdict(state, pose).agree)
    placed = locator.seated(state, turned_about(pose, half_x, centre))
    seen, turned = (np.isfinite(locator.model.heights(p, state.calibration)) for p in (pose, placed))
    assert (seen & turned).sum() / (seen | turned).sum() > 0.85
    assert mssd(placed, pose, bracket.mesh.vertices, bracket.symmetry) > 15.0   # another pose, not the same one


def bracket_short_leg_up(bracket, locator: Locator):
    """A lone bracket, its short leg face up on a slope and its long leg running on down it in view: its pose, and
    the scan of it as `locator` prepares it."""
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("xyz", [-179.0, 60.0, 116.4], degrees=True).as_matrix()
    truth[:3, 3] = (50.0, 50.0, 40.0)
    scene = scan_pile(bracket, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(8), name="bracket")
    return truth, locator.prepare(scene.scan)


def test_a_bracket_picked_with_its_long_leg_folded_under_is_turned_over_to_the_leg_the_scan_shows(
        bracket, bracket_locator_60deg):
    # its short leg face up on a slope, its long leg running on down the slope in view: offered with the long leg
    # turned under the short one, where the scan cannot see it, the turnover about the short leg's axis shows the
    # long leg. Placed so that its outline from above (both legs) was centred on the pick's (the short leg
    # alone), it started 8 mm off the truth and was refused (development crowded-0001, 26 mm off at 0.99); turned
    # about the middle of the short leg the scan shows, it starts on it
    from registration.locate import turned_about
    from registration.pose import PoseEstimate

    locator = bracket_locator_60deg
    truth, state = bracket_short_leg_up(bracket, locator)
    vertices = np.asarray(bracket.mesh.vertices)
    sheet = 2.0   # the zoo bracket's: the short leg spans x from the model's least x to it, and z above the long leg
    short_leg_middle = np.array([vertices[:, 0].min() + sheet / 2, 0.0,
                                 (vertices[:, 2].min() + sheet + vertices[:, 2].max()) / 2])
    folded = turned_about(truth, Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix(), short_leg_middle)
    verdict = locator.verdict(state, folded)
    assert verdict.accepted and mssd(folded, truth, vertices, bracket.symmetry) > 20.0   # the scan does not refute it
    segment = locator.verdict(state, truth).agree
    picked = locator.turn_over(state, PoseEstimate(folded, folded, 1.0, 1.0, 0.0, verdict.confidence, 0), segment,
                               explanation_score(verdict, segment))
    assert mssd(picked.pose, truth, vertices, bracket.symmetry) < RIGHT_MSSD_MM
    assert not picked.ambiguous


def test_a_turnover_the_scan_refutes_before_icp_is_not_refined_and_the_pick_is_the_same(
        bracket, bracket_locator_60deg, monkeypatch):
    # a free bracket, its short leg face up, picked right: of its turnovers, those that put a leg where the scan
    # shows the floor are refuted as they start, and ICP, which moves a pose a few millimetres, would not bring
    # them back (of 720 such turnovers of development brackets, 350 below 0.2 were refined, none accepted)
    locator = bracket_locator_60deg
    truth, state = bracket_short_leg_up(bracket, locator)
    verdict = locator.verdict(state, truth)
    segment = verdict.agree
    starts, refined = [], []
    seated, refine = locator.seated, locator.refine
    monkeypatch.setattr(locator, "seated", lambda state, pose: starts.append(seated(state, pose)) or starts[-1])
    monkeypatch.setattr(locator, "refine", lambda *a: refined.append(a[2]) or refine(*a))

    def picked(min_confidence):
        starts.clear(), refined.clear()
        monkeypatch.setattr(locator, "config", replace(locator.config, turnover_min_confidence=min_confidence))
        estimate = PoseEstimate(truth, truth, 1.0, 1.0, 0.0, verdict.confidence, 0)
        return locator.turn_over(state, estimate, segment, explanation_score(verdict, segment)), list(starts), \
            list(refined)

    every, every_start, every_refined = picked(0.0)
    default, default_start, default_refined = picked(LocateConfig.turnover_min_confidence)
    refuted = [start for start in default_start if locator.verdict(state, start).confidence < 0.2]
    assert refuted and len(default_refined) == len(every_refined) - len(refuted)
    np.testing.assert_array_equal(default.pose, every.pose)
    assert default.ambiguous == every.ambiguous and mssd(default.pose, truth, bracket.mesh.vertices,
                                                          bracket.symmetry) < RIGHT_MSSD_MM


def test_a_refused_pose_the_scan_mostly_agrees_with_is_turned_over_to_the_pose_it_shows(
        bracket, bracket_locator_60deg):
    # NCC ranks views by the face they show: the best view of a bracket's leg may put its other leg on the wrong
    # edge, where the scan refutes it, while the true pose is among no hypothesis (development bracket seq00-0004
    # of seeds 160000: the best pose refused as covered, 95 % of it agreeing, no pick, a free bracket left)
    from registration.locate import turned_about
    from registration.pose import PoseEstimate

    locator = bracket_locator_60deg
    truth = lying_flat(bracket.mesh)     # on its long leg, the short leg standing at one edge
    scene = scan_pile(bracket, truth[None], SceneConfig(bin=SMALL_BIN), np.random.default_rng(1), name="bracket")
    state = locator.prepare(scene.scan)
    seen = locator.verdict(state, truth)
    centre = locator.seen_centre(state, truth, seen.agree)
    refuted = []
    for turn in locator.turnovers:
        wrong = locator.seated(state, turned_about(truth, turn, centre))
        verdict = locator.verdict(state, wrong)
        # refused by what the scan shows (seen through, or covered), not by the floor
        if not verdict.accepted and verdict.confidence >= locator.config.verify.min_confidence \
                and verdict.sunk_mm == 0.0:
            refuted.append((wrong, verdict))
    assert refuted
    for wrong, verdict in refuted:
        assert mssd(wrong, truth, bracket.mesh.vertices, bracket.symmetry) > 20.0
        found = locator.turned_instead(state, PoseEstimate(wrong, wrong, 1.0, 1.0, 0.0, verdict.confidence, 0),
                                       seen.agree)
        assert found is not None and found[1]
        assert mssd(found[0].pose, truth, bracket.mesh.vertices, bracket.symmetry) < RIGHT_MSSD_MM


def test_a_wider_search_on_retry_adds_to_the_first_and_does_not_replace_it(channel_database_10deg):
    # re-scoring 64 templates instead of 16 changes which six distinct hypotheses are refined: a bracket whose
    # alternative grouping the first search fitted right (0.41 mm) was fitted 1.25 mm off by the wider one alone,
    # refused, and the scan got no pick; the wider search runs only where the first accepts nothing
    from registration.locate import StageTimer
    from registration.segment import segment_topmost

    channel, database = channel_database_10deg
    truth = lying_flat(channel.mesh, 50.0, 55.0, Rotation.from_euler("z", 30.0, degrees=True).as_matrix())
    scene = scan_pile(channel, truth[None], SceneConfig(bin=SMALL_BIN, sensor=SENSOR), np.random.default_rng(0),
                      name="channel")
    locator = Locator(database)
    state = locator.prepare(scene.scan)
    candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.exclude)
    first = locator.search(state, candidate, candidate.mask, StageTimer())
    again = locator.search(state, candidate, candidate.mask, StageTimer(), wider=True)
    assert first[1] and again[1]
    np.testing.assert_array_equal(again[0].pose, first[0].pose)
    assert mssd(first[0].pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_of_doubtful_picks_one_whose_pose_the_scan_shows_comes_before_an_ambiguous_one(channel_locator):
    # every pick of a crowded channel bin was doubtful: the first found, on its side and ambiguous, came first and
    # was 19 mm off; two picks after it were right to 0.3 mm, doubtful for 1-2 % of their footprint in shadow
    # (development channel crowded-0008 of seeds 150000)
    from registration.pose import PoseEstimate

    _, locator = channel_locator
    doubt = locator.config.verify.max_doubt
    ambiguous = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.97, 0, ambiguous=True)
    shadowed = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.96, 1, shadowed=2 * doubt)
    free = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.90, 2)
    assert locator.doubtful(ambiguous) and locator.doubtful(shadowed) and not locator.doubtful(free)
    found = [ambiguous, shadowed, free]          # top down, as found
    assert sorted(found, key=locator.rank) == [free, shadowed, ambiguous]
    assert sorted([ambiguous, shadowed], key=locator.rank)[0] is shadowed


def test_of_doubtful_picks_one_seen_covered_over_a_few_percent_comes_after_an_ambiguous_one(channel_locator):
    # fresh channel crowded-0003 of seeds 2500000: a channel 4 % covered in truth (3.0 % seen, 1.1 % overhung) was
    # picked before a free one posed right and flagged ambiguous, confidently wrong; of the development picks seen
    # covered so a quarter were right, of the ambiguous 41 % (`LocateConfig.max_ranked_cover`)
    _, locator = channel_locator
    bound = locator.config.max_ranked_cover
    covered = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.964, 0, covered=0.030, shadowed=0.006,
                           overhung=0.011, explanation=0.53)
    shadowed = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.943, 1, covered=0.025, shadowed=0.096,
                            overhung=0.008, explanation=0.86)
    ambiguous = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.998, 2, shadowed=0.005, explanation=0.89,
                             ambiguous=True)
    assert all(p.covered + p.overhung > bound for p in (covered, shadowed))
    assert all(locator.doubtful(p) for p in (covered, shadowed, ambiguous))
    assert [p.template for p in sorted([covered, shadowed, ambiguous], key=locator.rank)] == [2, 0, 1]
    # within the bound, a pick the scan shows comes before an ambiguous one, as it did
    little = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.97, 3, covered=bound / 2, overhung=bound / 4)
    assert [p.template for p in sorted([ambiguous, little], key=locator.rank)] == [3, 2]


def test_of_doubtful_picks_an_outline_overhung_counts_as_covered(channel_locator):
    # fresh bracket pile-0000 of seeds 2500000: a bracket 3 % covered in truth, seen covered 1.2 % and overhung
    # 1.2 %, was picked before a free one 12 % in shadow and covered nowhere, confidently wrong
    _, locator = channel_locator
    overhung = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.983, 0, covered=0.012, shadowed=0.021,
                            overhung=0.012, explanation=0.45)
    in_shadow = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.974, 1, shadowed=0.124, explanation=0.41)
    assert all(locator.doubtful(p) for p in (overhung, in_shadow))
    assert [p.template for p in sorted([overhung, in_shadow], key=locator.rank)] == [1, 0]


def test_of_doubtful_picks_the_one_seen_covered_less_comes_first_however_shadowed(channel_locator):
    # covered is seen, shadowed only possible: the first doubtful pick found, 1.9 % covered, came before a free part
    # 0.0 % covered and 4.5 % in the wall's shadow (the bolt's rim-0009 of seeds 50000); ties stay top down, and
    # of two parts equally covered the one less shadowed comes first (`LocateConfig.shadow_weight`)
    _, locator = channel_locator
    covered = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.95, 0, covered=0.019, shadowed=0.006)
    shadowed = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 1.00, 1, covered=0.0, shadowed=0.045)
    also_shadowed = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 1.00, 2, covered=0.0, shadowed=0.045)
    less_shadowed = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 1.00, 3, covered=0.0, shadowed=0.02)
    assert all(locator.doubtful(p) for p in (covered, shadowed, also_shadowed, less_shadowed))
    order = sorted([covered, shadowed, also_shadowed, less_shadowed], key=locator.rank)
    assert [p.template for p in order] == [3, 1, 2, 0]


def test_of_doubtful_picks_one_a_fifth_in_shadow_comes_after_one_a_little_covered(channel_locator):
    # development channel standing-0003 of seeds 1200000: a channel 0.3 % covered and 21 % shadowed (30 % covered in
    # truth) was picked before a free one 1.2 % covered and 1.8 % shadowed, covered alone deciding
    _, locator = channel_locator
    in_shadow = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.81, 0, covered=0.003, shadowed=0.214)
    little_covered = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.94, 1, covered=0.012, shadowed=0.018)
    assert all(locator.doubtful(p) for p in (in_shadow, little_covered))
    assert [p.template for p in sorted([in_shadow, little_covered], key=locator.rank)] == [1, 0]


def test_of_doubtful_picks_one_that_explains_its_segment_comes_before_one_less_shadowed_that_does_not(
        channel_locator):
    # development bracket pile-0006 of seeds 1200000: a bracket posed 42 mm off, explaining 38 % of its segment,
    # 0.9 % shadowed, was picked before two right ones 2.0 % and 3.8 % shadowed that explained 88 % of theirs
    _, locator = channel_locator
    explains = locator.config.verify.min_confidence
    right = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.98, 0, shadowed=0.038, explanation=explains + 0.08)
    also = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 1.00, 1, shadowed=0.020, explanation=explains + 0.01)
    wrong = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.92, 2, shadowed=0.009, overhung=0.003,
                         explanation=explains - 0.42)
    unknown = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, 0.92, 3, shadowed=0.030)   # (a round part's)
    assert all(locator.doubtful(p) for p in (right, also, wrong, unknown))
    order = sorted([right, also, wrong, unknown], key=locator.rank)
    assert [p.template for p in order] == [1, 3, 0, 2]


def test_a_doubtful_pick_that_explains_its_segment_is_picked_before_one_far_off_that_does_not():
    # development bracket pile-0006 of seeds 1200000, simulated here as the benchmark does (the order above)
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "pile", 1200006)
    locator = coarse_locator(bracket, STEP_DEG["bracket"])
    pick = locator.locate(scene.scan).picks[0]
    match = match_pick(pick.pose, pick.rough_pose, scene.truth, bracket.mesh.vertices, bracket.symmetry)
    # (since coarse templates leave their depth edges out, a free bracket nothing shadows is found here as well, and
    # comes first; the order of the doubtful ones is the test above's)
    assert not locator.doubtful(pick) or locator.explains(pick.explanation)
    assert match.free and match.errors["mssd_mm"] < COARSE_MSSD_MM["bracket"]


def test_parts_touching_at_one_height_inside_the_bin_are_not_set_aside_as_the_bin_s(bracket, bracket_locator_60deg):
    # the last two brackets of a sequence, standing on their edges and leaning on each other: their tops, touching
    # at one height, were wider than any part's top and set aside as the bin's, then the rim below them and the
    # floor, and nothing was left to segment (development bracket seq01-0006 of seeds 2500000, simulated here as the
    # benchmark does: no pick). The rim is found below them (`rim.frame_in_layers`), and inside it, above the
    # floor, what is wide is parts (`rim.above_the_floor_inside`)
    from benchmarks.parts import RIM_MM

    scene = benchmark_sequence_scene(bracket, 2504001, 6)
    locator = bracket_locator_60deg
    state = locator.prepare(scene.scan)
    model = PosedModel(bracket.mesh)
    seen = np.isfinite(state.heights)
    for instance in scene.truth["instances"]:
        on_it = np.isfinite(model.heights(np.asarray(instance["pose"]), state.calibration)) & seen
        assert on_it.sum() > 100 and state.exclude[on_it].mean() < 0.05
    rim = seen & (state.heights > state.floor_mm + 0.5 * RIM_MM)
    rim &= ~np.any([np.isfinite(model.heights(np.asarray(r["pose"]), state.calibration))
                    for r in scene.truth["instances"]], axis=0)
    assert state.exclude[rim].mean() > 0.95                                  # the walls' tops stay the bin's
    assert locator.locate(scene.scan).candidates                             # something to search


def test_a_rim_below_heaped_parts_is_kept_out_of_segmentation_not_out_of_the_templates_view():
    # a bolt lying 8 mm above a 12 mm rim: the top-down search finds no rim; once a part fails, the rim is found
    # layer by layer and no part is segmented on it (plate rim-0002 of seeds 160000: five of six candidates were
    # its pieces); templates are still compared with it, or the rough pose of a part by the wall changes
    # (bracket seq00-0001 of seeds 150000: right before, no pick)
    from scanner.parts import bundled_bolt

    from poses import lying_pose

    bolt = bundled_bolt()
    bin = Bin((50.0, 50.0), (84.0, 80.0), 10.0, 12.0, 4.0)
    poses = np.array([lying_pose(bolt.mesh, 45.0, 50.0, 30.0, floor=bin.rim_z_mm + 8.0)])
    scene = scan_pile(bolt, poses, SceneConfig(bin=bin, bin_walls=True), np.random.default_rng(3), name="rim")
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    locator = Locator(database)
    state = locator.prepare(scene.scan)
    assert not state.rim_sought and state.beyond is None
    searchable = state.searchable()
    locator.look_for_rim(state)
    rim = np.isfinite(state.heights) & (np.abs(state.heights - bin.rim_z_mm) < 0.5)
    bolt_pixels = np.isfinite(state.heights) & (state.heights > bin.rim_z_mm + 8.5)
    assert state.rim_sought and rim.sum() > 500 and bolt_pixels.sum() > 50
    assert state.unsegmented()[rim].mean() > 0.99 and not state.unsegmented()[bolt_pixels].any()
    np.testing.assert_array_equal(state.searchable(), searchable)


def icp_then_slide(locator: Locator, state, start: np.ndarray) -> tuple:
    """ICP from `start` (`Locator.refine`), the depth check's verdict on it, and the pose `Locator.slid` makes of it."""
    refined = locator.refine(state, locator.source_points(state, start), start)
    verdict = locator.verdict(state, refined.pose)
    return refined, verdict, locator.slid(state, refined, verdict)


def coarse_locator(part, step_deg: float) -> Locator:
    """A locator on a database of `part` far coarser than build-db's, for tests of what follows the search; the
    database is built once per mesh and step for the whole suite (tests change a locator's configuration, never its
    database)."""
    key = (part.mesh.identifier_hash, part.name, step_deg)
    if key not in COARSE_DATABASES:
        COARSE_DATABASES[key] = build_database(part.mesh, Calibration(), DatabaseConfig(step_deg=step_deg),
                                               part_name=part.name)
    return Locator(COARSE_DATABASES[key])


COARSE_DATABASES: dict = {}


def test_a_plate_on_its_edge_whose_holes_the_scanner_cannot_see_is_flagged_ambiguous():
    # standing on its long edge in a crowded bin, a plate shows the scanner the top of that edge and nothing of
    # its holes: upside down, it shows the same. Turned about the middle of what the scan shows of it, 4 mm along
    # the edge from the plate's middle, each turnover moved it and was refused, and the plate upside down was
    # picked at 1.00, not flagged ambiguous (development plate crowded-0004 of seeds 500000, simulated here as the
    # benchmark does); about the plate's own middle, the turnover is a pose the scan cannot tell from it
    plate = zoo_part("plate")
    scene = benchmark_scene(plate, "crowded", 512004)
    truth = np.asarray(scene.truth["instances"][13]["pose"])
    locator = coarse_locator(plate, 60.0)
    state = locator.prepare(scene.scan)
    verdict = locator.verdict(state, truth)
    assert verdict.accepted
    upside_down = [(refined, other) for refined, other in locator.turned_over(state, truth, verdict)
                   if mssd(refined.pose, truth, plate.mesh.vertices, plate.symmetry) > 10.0]
    assert upside_down and all(locator.told_apart(state, verdict, other) == 0 for _, other in upside_down)
    estimate = PoseEstimate(truth, truth, 1.0, 1.0, 0.0, verdict.confidence, 0, verdict.covered,
                            shadowed=verdict.shadowed, footprint=verdict.footprint)
    picked = locator.turn_over(state, estimate, verdict.agree, explanation_score(verdict, verdict.agree))
    assert picked.ambiguous and mssd(picked.pose, truth, plate.mesh.vertices, plate.symmetry) < RIGHT_MSSD_MM


def test_a_plate_a_neighbour_leans_on_by_its_outline_is_doubtful_though_the_scan_shows_nothing_on_it():
    # a plate leaning on one that lies flat reaches over its edge by a pixel, on the outline the depth check leaves
    # unjudged: 2.6 % of the flat one is covered in the truth, none of it seen, and it was picked at 1.00 before the
    # free plates above it were looked at (plate pile-0006 of seeds 700000, simulated here as the benchmark does)
    plate = zoo_part("plate")
    scene = benchmark_scene(plate, "pile", 710006)
    locator = coarse_locator(plate, 60.0)
    state = locator.prepare(scene.scan)
    doubt = locator.config.verify.max_doubt

    def judged(instance):
        pose = np.asarray(instance["pose"])
        verdict = locator.verdict(state, pose)
        return verdict, PoseEstimate(pose, pose, 1.0, 1.0, 0.0, verdict.confidence, 0, verdict.covered,
                                     shadowed=verdict.shadowed, overhung=verdict.overhung)

    leaned_on = scene.truth["instances"][3]
    verdict, estimate = judged(leaned_on)
    assert leaned_on["covered_fraction"] > 0.02 and not leaned_on["pickable"]
    assert verdict.accepted and verdict.covered + verdict.shadowed < doubt < verdict.overhung
    assert locator.doubtful(estimate)
    free = [judged(instance) for instance in scene.truth["instances"] if instance["pickable"]]
    assert len(free) == 3
    assert all(verdict.accepted and verdict.overhung == 0.0 and not locator.doubtful(e) for verdict, e in free)


def test_a_free_plate_a_neighbour_meets_at_its_edge_height_along_one_side_is_accepted():
    # the topmost plate of a crowded bin, nothing on it, right to 0.1 mm at 0.997, refused: the one accepted after it
    # was a plate 2.75 % covered (plate crowded-0003 of seeds 700000, simulated here as the benchmark does). Its
    # neighbour meets it at its edge height along one side, 0.30 of the measured ring; judged so, it was refused
    # (an expected failure from 2026-12-21: the ring carried on against the model's plane, reached across the gap,
    # or the outer ring and the holes' rings apart, did not tell it from the plate's turnovers, refused at
    # 0.26-0.44). Sure as it is, it is judged on its whole ring now (`verify.measured_ring_share`)
    plate = zoo_part("plate")
    scene = benchmark_scene(plate, "crowded", 712003)
    free = scene.truth["instances"][13]
    assert free["pickable"] and free["covered_fraction"] == 0.0
    locator = coarse_locator(plate, 60.0)
    verdict = locator.verdict(locator.prepare(scene.scan), np.asarray(free["pose"]))
    assert verdict.confidence > 0.99 and verdict.covered == 0.0
    assert verdict.accepted


def test_a_free_bracket_a_neighbour_meets_at_its_edge_height_where_its_ring_is_in_shadow_is_accepted():
    # bracket crowded-0001 of seeds 2600000 (development), simulated as the benchmark does: the free bracket, posed
    # right at 0.98, was refused, a quarter of its ring measured and 31 % of that on a neighbour's top at its edge
    # height; a bracket something lay on was picked (confidently wrong)
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "crowded", 2602001)
    free = scene.truth["instances"][13]
    assert free["pickable"] and [r["id"] for r in scene.truth["instances"] if r["pickable"]] == [13]
    locator = coarse_locator(bracket, 60.0)
    config = locator.config.verify
    state = locator.prepare(scene.scan)
    verdict = locator.verdict(state, np.asarray(free["pose"]))
    assert verdict.confidence >= config.sure_confidence and verdict.covered == 0.0
    assert verdict.continued > config.max_continued
    assert measured_ring_share(state.heights, verdict.footprint, config) < 0.5
    assert verdict.accepted


def test_icp_may_turn_a_nut_about_its_axis_by_half_the_period_of_its_hexagon():
    # a nut lying flat, its rough pose 21 deg off about its axis (NCC tells a hexagon's turns apart by its corners
    # alone): ICP turned it back, and its turn bounded at three sampling steps (15 deg at build-db's 5) left it
    # 6 deg off, 1.07 mm at a corner (fresh nut seq00-0004 of seeds 2900000); bounded at half the hexagon's
    # 60 deg, it is right
    import copy

    from registration.locate import polygon_turn_deg

    nut = zoo_part("nut")
    assert polygon_turn_deg(nut.symmetry) == 60.0
    assert polygon_turn_deg(zoo_part("channel").symmetry) == 0.0 and polygon_turn_deg(zoo_part("bolt").symmetry) == 0.0
    scene = benchmark_sequence_scene(nut, 2934000, 4)
    truth = np.asarray(scene.truth["instances"][2]["pose"])
    rough = np.array([[0.93969, -0.34183, 0.01174, 65.2702], [0.34203, 0.9392, -0.0302, 67.50171],
                      [-0.0007, 0.03239, 0.99948, 14.17691], [0.0, 0.0, 0.0, 1.0]])
    database = coarse_locator(nut, 60.0).database
    at_5deg = copy.copy(database)      # build-db's step for the nut: the bounds ICP gets from it
    at_5deg.header = dict(database.header, sampling=dict(database.header["sampling"], step_deg=5.0))
    refine = LocateConfig.for_database(at_5deg).refine
    assert refine.max_turn_deg == 30.0
    errors = []
    for max_turn_deg in (15.0, refine.max_turn_deg):
        locator = Locator(database, replace(LocateConfig.for_database(database),
                                            refine=replace(refine, max_turn_deg=max_turn_deg)))
        state = locator.prepare(scene.scan)
        refined = locator.refine(state, locator.source_points(state, rough), rough)
        errors.append(mssd(refined.pose, truth, locator.check_points, database.mesh_symmetry))
    assert errors[0] > RIGHT_MSSD_MM and errors[1] < 0.5


def test_an_ambiguous_pick_the_scan_shows_something_on_is_no_pick():
    # a bracket's flat leg, its other leg hidden below: posed with that leg turned down along another edge, 26 mm
    # off the bracket it lies on, agreed with at 0.97, ambiguous (its turnover fits as well) and seen covered 2.9 %
    # and overhung 3.4 %; it was the scan's only pick (fresh bracket crowded-0003 of seeds 2900000, confidently
    # wrong)
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "crowded", 2902003)
    wrong = np.array([[-0.02289, -0.00392, 0.99973, 68.53997], [0.39019, 0.92065, 0.01254, 51.92488],
                      [-0.92045, 0.39037, -0.01954, 33.95751], [0.0, 0.0, 0.0, 1.0]])
    assert min(mssd(wrong, np.asarray(r["pose"]), bracket.mesh.vertices, bracket.symmetry)
               for r in scene.truth["instances"]) > 20.0
    locator = coarse_locator(bracket, 60.0)
    state = locator.prepare(scene.scan)
    verdict = locator.verdict(state, wrong)
    assert verdict.accepted and verdict.confidence >= locator.config.verify.sure_confidence
    segment = verdict.agree
    picked = locator.turn_over(state, PoseEstimate(wrong, wrong, 1.0, 1.0, 0.0, verdict.confidence, 0,
                                                   verdict.covered, overhung=verdict.overhung),
                               segment, explanation_score(verdict, segment))
    assert picked.ambiguous and picked.covered + picked.overhung > locator.config.max_ranked_cover
    assert not locator.explains_little(picked) and not locator.too_unsure(picked)
    assert locator.refused(picked)


@pytest.mark.xfail(strict=True, reason="BUG: registration/segment.py algorithm_two() joins to a master label (a "
                   "bracket's standing leg, 116 px) the legs of its neighbours within join_distance, into a grouping "
                   "larger than any view of the part (4 422 px, max_area_px 2 517); refused, all of it is set aside, "
                   "and with it two free brackets that touch at one height and share one fine label (development "
                   "bracket pile-0009 of seeds 700000: no pick, 2026-12-21). Joining the nearest labels first while the "
                   "grouping, its outline reclaimed, stays within max_area_px fixed it and made two development bracket "
                   "scans of seeds 1100000 worse (rim-0001: a covered bracket picked; crowded-0001: no pick), where the "
                   "oversized grouping's search had reached the free part, 2026-12-24")
def test_the_topmost_grouping_of_touching_brackets_is_no_larger_than_a_bracket():
    from registration.segment import segment_topmost

    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "pile", 700009)
    locator = coarse_locator(bracket, 30.0)     # at 60 deg the segmentation's areas differ: no bug
    state = locator.prepare(scene.scan)
    candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.unsegmented(),
                                locator.config.spikes.max_spike_px)
    assert candidate.algorithm == 2
    assert candidate.mask.sum() <= locator.config.segment.max_area_px


def test_a_free_bracket_touching_another_at_one_height_is_found_from_its_piece_of_their_label():
    # the only free bracket of a crowded bin touches a covered one where both lie at one height: algorithm 1 took
    # the two for one label of a part's size, no template matched it whole, and all of it was set aside (bracket
    # crowded-0001 of seeds 800000, simulated here as the benchmark does: no pick). Their label narrows where they
    # touch, and the piece cut there is the free bracket
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "crowded", 802001)
    free = next(r["id"] for r in scene.truth["instances"] if r["pickable"])
    seen = (scene.virtual.hit_id == free) & scene.virtual.measured
    locator = coarse_locator(bracket, STEP_DEG["bracket"])
    result = locator.locate(scene.scan)
    holding = next(c for c in result.candidates if (c.mask & seen).sum() > 0.5 * seen.sum())
    assert (holding.mask & ~seen).sum() > (holding.mask & seen).sum()  # the label holds more of the others
    piece = next(p for p in holding.pieces if (p & seen).any())
    assert (piece & seen).sum() > 0.9 * (holding.mask & seen).sum() and (piece & seen).sum() > 0.6 * piece.sum()
    match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth, locator.database.mesh_vertices,
                       locator.database.mesh_symmetry)
    assert match.instance == free and match.errors["mssd_mm"] < RIGHT_MSSD_MM


@pytest.mark.parametrize("name, seed", [("plate", 1312006), ("bracket", 1302002)])
def test_a_window_at_a_peak_that_had_one_already_is_of_the_part_at_the_peak(name, seed):
    # development plate crowded-0006 and bracket crowded-0002 of seeds 1300000, simulated here as the benchmark
    # does: a peak's window gave a candidate of another part across the window (algorithm 2's master), the peak
    # stayed, and its next windows gave the next parts across it, three to five candidates at one peak; the plate
    # scan's free plate was never reached (no pick). A window at a peak that had one is of the part at the peak.
    # (On the suite's coarse database the plate scan's windows differ, and hold this without the fix too.)
    part = zoo_part(name)
    scene = benchmark_scene(part, "crowded", seed)
    result = coarse_locator(part, STEP_DEG[name]).locate(scene.scan)
    ids = np.where(scene.virtual.measured, scene.virtual.hit_id, -1)
    peaks = [c.peak for c in result.candidates]
    again = [c for k, c in enumerate(result.candidates) if c.peak in peaks[:k]]
    assert again and len(set(peaks)) >= len(peaks) - 2
    for candidate in again:
        assert (ids[candidate.mask] == ids[candidate.peak]).mean() > 0.8
    if name == "plate":
        free = [r["id"] for r in scene.truth["instances"] if r["pickable"]]
        match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth,
                           part.mesh.vertices, part.symmetry)
        assert match.instance in free and match.errors["mssd_mm"] < COARSE_MSSD_MM["plate"]


def test_a_pose_of_what_lies_at_the_peak_where_neither_algorithm_made_a_part_is_taken_only_if_sure():
    # development bracket crowded-0002 of seeds 1300000, simulated here as the benchmark does: every bracket of the
    # crowded bin lies under another. Where the same peak had had four windows, neither algorithm made a part of
    # it, and the label at the peak, one leg of a covered bracket, was handed on (algorithm 0): the pose fitted to
    # it laid the other leg over a shadow, 32 mm off, and was picked at 0.87-0.89. Such a grouping is a guess, as
    # a piece is: its pose is taken only where the scan agrees with it surely.
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "crowded", 1302002)
    assert not any(r["pickable"] for r in scene.truth["instances"])
    result = coarse_locator(bracket, STEP_DEG["bracket"]).locate(scene.scan)
    assert any(c.algorithm == 0 for c in result.candidates)
    assert not result.picks


def test_a_window_centred_on_edges_again_is_centred_on_a_surface_and_reaches_the_free_channel_beside_them():
    # the highest pixels of a rim scene are depth edges and fragments of a channel lying under another. Every
    # window was centred on them, algorithm 2 made its part of the labels round them, and six candidates went to
    # covered channels and patches of the floor; the free channel beside them, its label cut by the window's edge,
    # was never segmented, and a covered one was picked (channel rim-0003 of seeds 900000, simulated here as the
    # benchmark does). Once such a pixel has had its window, the next is centred on the highest point of a surface
    channel = zoo_part("channel")
    scene = benchmark_scene(channel, "rim", 921003)
    free = [r["id"] for r in scene.truth["instances"] if r["pickable"]]
    locator = coarse_locator(channel, STEP_DEG["channel"])
    result = locator.locate(scene.scan)
    seen = (scene.virtual.hit_id == free[0]) & scene.virtual.measured
    holding = next(k for k, c in enumerate(result.candidates) if (c.mask & seen).sum() > 0.8 * seen.sum())
    assert holding > 0 and scene.virtual.hit_id[result.candidates[holding].peak] == free[0]
    assert scene.virtual.hit_id[result.candidates[holding - 1].peak] not in free  # the edges' window came first
    match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth, locator.database.mesh_vertices,
                       locator.database.mesh_symmetry)
    assert match.instance in free and match.errors["mssd_mm"] < RIGHT_MSSD_MM


@pytest.mark.xfail(strict=True, reason="BUG: registration/segment.py algorithm_two() takes for its master the highest "
                   "label anywhere in the window: two channels open side up (the last of a sequence), the edges ate the "
                   "walls' tops of the one at the window's top to fragments, and the master was the longest wall top of "
                   "the other channel across the window, 40 mm away; no pose of it was accepted (channel "
                   "seq00-0006 of seeds 1200000 at build-db's defaults; picked from a later window since the pose of "
                   "a grouping regrouped needs only explain it, 2026-12-24). The master taken among the labels within "
                   "join_distance of the peak fixed it and made development bracket rim-0007 of seeds 1100000 worse "
                   "(a covered bracket picked): there the peaks are the rim's top, itself a row of fragments, and the "
                   "labels beside the wall are not the part to take, 2026-12-24")
def test_the_segment_of_a_window_is_of_the_part_at_its_top_not_of_another_across_the_window():
    # channel seq00-0006 of seeds 1200000, simulated here as the benchmark does
    from benchmarks.parts import part_seed
    from registration.segment import segment_topmost

    channel = zoo_part("channel")
    scene = benchmark_sequence_scene(channel, part_seed(1200000, "channel", "sequence"), 6)
    locator = coarse_locator(channel, 60.0)
    state = locator.prepare(scene.scan)
    candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.unsegmented(),
                                locator.config.spikes.max_spike_px)
    ids = np.where(scene.virtual.measured, scene.virtual.hit_id, -1)
    at_top = ids[candidate.peak]
    assert at_top >= 0 and (ids[candidate.mask] == at_top).mean() > 0.9


def test_a_pose_that_explains_the_grouping_regrouped_with_its_eaten_faces_needs_not_be_sure(channel_locator):
    # development channel seq00-0006 of seeds 1200000: the last channel of a sequence, open side up, found from
    # its web and the walls' tops its edges ate (`Candidate.regrouped`, a grouping neither algorithm made), was
    # refused at 0.961-0.967 for not being sure (0.97), 0.3 mm off and explaining 86 % of its web and walls
    _, locator = channel_locator
    sure, explains = locator.config.verify.sure_confidence, locator.config.verify.min_confidence
    pose = PoseEstimate(np.eye(4), np.eye(4), 1.0, 1.0, 0.0, sure - 0.003, 0)
    assert locator.surely((pose, True, explains + 0.06), True, or_explained=True)[1]
    assert not locator.surely((pose, True, explains + 0.06), True)[1]                    # a piece's pose: sure only
    assert not locator.surely((pose, True, explains - 0.3), True, or_explained=True)[1]  # explaining little
    assert locator.surely((pose, True, explains - 0.3), False)[1]                        # a grouping the algorithms made


def test_the_last_channel_of_a_sequence_open_side_up_is_picked_from_its_web_and_walls():
    # the scan above, simulated as the benchmark does, on a database at 7.5 deg (at 10-15 deg the web alone gives a
    # pose the scan accepts)
    from benchmarks.parts import part_seed

    channel = zoo_part("channel")
    scene = benchmark_sequence_scene(channel, part_seed(1200000, "channel", "sequence"), 6)
    result = coarse_locator(channel, 7.5).locate(scene.scan)
    assert any(s.grouping == "regrouped" and s.accepted for s in result.searches)
    match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth, channel.mesh.vertices,
                       channel.symmetry)
    assert match.free and match.errors["mssd_mm"] < RIGHT_MSSD_MM


@pytest.fixture(scope="module")
def channel_locator_15deg():
    channel = zoo_part("channel")
    return channel, coarse_locator(channel, STEP_DEG["channel"])


def refined_and_slid(locator: Locator, scan, truth: np.ndarray, start: np.ndarray):
    """From the rough pose `start`: the pose `Locator.refine` makes of it, its verdict, and the pose
    `Locator.refine_and_verify` makes of it (slid where it is not sure) on a candidate of what the scan shows of the
    part at `truth`, and whether that is accepted."""
    from registration.rough import Hypothesis
    from registration.segment import Candidate

    state = locator.prepare(scan)
    refined = locator.refine(state, locator.source_points(state, start), start)
    seen = locator.verdict(state, truth).agree
    candidate = Candidate(seen, 1, float(np.nanmax(state.heights[seen])), (slice(None), slice(None)))
    estimate, accepted, _ = locator.refine_and_verify(state, candidate, [Hypothesis(0, 0.5, start, (0.0, 0.0))])
    return refined, locator.verdict(state, refined.pose), estimate, accepted


def test_a_channel_on_its_back_started_off_along_the_floor_is_refined_to_where_the_scan_agrees(
        channel_locator_15deg):
    # a channel lying on its back, its flat web telling ICP nothing along the floor, was left where align_outline put
    # it: 1.3-1.4 mm along its length, one end in a neighbour's shadow and the other beside missing data (the scan
    # agreed with it at 0.96-0.97, with the truth at 0.993; channel seq00-0002 of seeds 900000 at build-db's
    # defaults: picked 1.42 mm off at 0.96). slide_to_agree slid only along one weak direction, and the web leaves
    # two: slide_in_plane slides within both
    channel, locator = channel_locator_15deg
    scene = benchmark_sequence_scene(channel, 924000, 2)
    truth = np.asarray(scene.truth["instances"][4]["pose"])
    assert truth[2, 2] < -0.99                                            # on its back: the web on top, flat
    start = truth.copy()
    start[:3, 3] += (-0.42, 1.64, -0.02)                                  # where build-db's database put it
    refined, _, estimate, accepted = refined_and_slid(locator, scene.scan, truth, start)
    assert refined.unobserved == 2 and mssd(refined.pose, truth, channel.mesh.vertices, channel.symmetry) > 1.0
    assert accepted and mssd(estimate.pose, truth, channel.mesh.vertices, channel.symmetry) < 0.75


def test_a_channel_placed_far_along_its_length_into_missing_data_is_slid_back_onto_its_scan(channel_locator_15deg):
    # the last channel of a sequence, open side up, its far end in the bin wall's band of missing data: the view
    # that fits (4 deg off) was placed 7.8 mm along the channel's length into the band, where nothing contradicts
    # it, and ICP and the outline move a pose 4 mm at most (RefineConfig.max_shift_mm): refused at 0.76, the truth
    # accepted at 0.98, and nothing picked (development channel seq03-0007 of seeds 2300000, simulated here as the
    # benchmark does). Slid as far as the NCC search may have put it off, and refined again, it is accepted
    channel, locator = channel_locator_15deg
    scene = benchmark_sequence_scene(channel, 2324003, 7)
    truth = np.asarray(scene.truth["instances"][0]["pose"])
    start = np.eye(4)                                                     # the rough pose of that view
    start[:3, :3] = Rotation.from_rotvec(np.radians([2.62, 0.94, 3.13])).as_matrix() @ truth[:3, :3]
    start[:3, 3] = truth[:3, 3] + (-1.47, -7.8, -0.22)
    refined, verdict, estimate, accepted = refined_and_slid(locator, scene.scan, truth, start)
    assert mssd(refined.pose, truth, channel.mesh.vertices, channel.symmetry) > 7.0 and not verdict.accepted
    assert accepted and mssd(estimate.pose, truth, channel.mesh.vertices, channel.symmetry) < RIGHT_MSSD_MM


def test_a_lying_dowel_off_along_its_axis_is_slid_to_where_its_footprint_agrees_with_the_scan():
    # a lying dowel's side tells ICP nothing about where it lies along its axis, and neither end of a pose off along
    # it agrees with the scan (one end on the dowel's shadow, the other inside its scan), so the outline had no edge
    # to lay them on: picked 1.9 mm off at 0.93 (dowel seq00-0002 of seeds 600000, simulated here as the benchmark
    # does)
    dowel = zoo_part("dowel")
    scene = benchmark_sequence_scene(dowel, 644000, 2)
    truth = np.asarray(scene.truth["instances"][0]["pose"])
    database = build_database(dowel.mesh, Calibration(), DatabaseConfig(step_deg=STEP_DEG["dowel"]),
                              part_name="dowel")
    locator = Locator(database)
    state = locator.prepare(scene.scan)
    start = truth.copy()
    start[:3, 3] += 1.9 * truth[:3, 2]                                    # along the dowel's axis, as picked
    refined = locator.refine(state, locator.source_points(state, start), start)
    assert refined.unobserved == 1
    assert mssd(refined.pose, truth, dowel.mesh.vertices, dowel.symmetry) < 0.5


def test_a_standing_bushing_its_flat_top_off_in_the_plane_is_slid_back_where_its_footprint_agrees():
    # the last bushing of a sequence, standing on its flange by the bin's wall, the flange's far side in the wall's
    # band of missing data: its flat tops tell ICP nothing of where it stands, the outline left it 0.5 mm off,
    # 4.8 % seen covered where the flange's model lay on the ring's scan, refused, and the scan got no pick
    # (development bushing seq01-0007 of seeds 2500000, simulated here as the benchmark does). A part sampled as
    # round is slid in the plane where two directions are left (`Locator.slid`)
    bushing = zoo_part("bushing")
    scene = benchmark_sequence_scene(bushing, 2554001, 7)
    truth = np.asarray(scene.truth["instances"][0]["pose"])
    locator = coarse_locator(bushing, STEP_DEG["bushing"])
    state = locator.prepare(scene.scan)
    start = truth.copy()
    start[1, 3] += 1.0                                                      # away from the wall
    refined, verdict, slid = icp_then_slide(locator, state, start)
    assert refined.unobserved == 2 and not verdict.accepted
    assert slid is not None and locator.slid_better(locator.verdict(state, slid.pose), verdict)
    assert mssd(slid.pose, truth, bushing.mesh.vertices, bushing.symmetry) < 0.1


def test_a_channel_left_off_along_its_length_by_its_rough_pose_is_slid_along_the_direction_icp_observed_least():
    # a channel open side up by the bin's wall, its length pinned only by its end faces: a rough pose 3 mm off along
    # it is beyond ICP's correspondences (2 mm), which kept it there at 0.90, and it was picked 3.1 mm off
    # (development channel rim-0007 of seeds 2600000, simulated here as the benchmark does). ICP observed every
    # direction; the pose is slid along the one it observed least (`Refinement.least`)
    channel = zoo_part("channel")
    scene = benchmark_scene(channel, "rim", 2621007)
    truth = np.asarray(scene.truth["instances"][6]["pose"])
    assert scene.truth["instances"][6]["pickable"]
    locator = coarse_locator(channel, STEP_DEG["channel"])
    state = locator.prepare(scene.scan)
    length = truth[:3, int(np.argmax(np.ptp(channel.mesh.vertices, axis=0)))]
    start = truth.copy()
    start[:3, 3] += 3.0 * length                                          # as the rough pose left it
    refined, verdict, slid = icp_then_slide(locator, state, start)
    assert refined.unobserved == 0 and verdict.confidence < locator.config.verify.sure_confidence
    assert mssd(refined.pose, truth, channel.mesh.vertices, channel.symmetry) > 2.0
    assert abs(float(refined.least[:, 0] @ length)) > 0.9
    assert slid is not None and locator.slid_better(locator.verdict(state, slid.pose), verdict)
    assert mssd(slid.pose, truth, channel.mesh.vertices, channel.symmetry) < 0.5


def test_a_piece_whose_pose_the_scan_accepts_though_not_surely_is_left_to_later_candidates():
    # the one free channel of a crowded bin, its scan full of dropouts, was posed right from a piece of the first
    # candidate's mask at 0.95, refused as not sure (a piece is a guess at a part's extent), and set aside with the
    # mask: the scan got no pick (development channel crowded-0000 of seeds 2600000, simulated here as the
    # benchmark does; so on the suite's 15 deg database too). The piece is left to later candidates
    channel = zoo_part("channel")
    scene = benchmark_scene(channel, "crowded", 2622000)
    assert [r["id"] for r in scene.truth["instances"] if r["pickable"]] == [13]
    result = coarse_locator(channel, STEP_DEG["channel"]).locate(scene.scan)
    assert result.picks
    match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth, channel.mesh.vertices,
                       channel.symmetry)
    assert match.instance == 13 and match.errors["mssd_mm"] < COARSE_MSSD_MM["channel"]


def test_a_bracket_whose_leg_runs_down_to_the_floor_is_handed_on_without_the_floor():
    # the last bracket of a sequence lies by the bin's wall, its leg sloping down to the floor without a jump: with
    # neither algorithm making a part of the top, the surface at the peak was handed on, the floor round the bracket
    # with it (17 344 px, three quarters of them on the floor), and refused; nothing else was left (development bracket
    # seq04-0007 of seeds 2700000, no pick, simulated here as the benchmark does). It is handed on without the floor
    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, 2704004, 7)
    truth = np.asarray(scene.truth["instances"][0]["pose"])
    locator = coarse_locator(bracket, STEP_DEG["bracket"])
    state = locator.prepare(scene.scan)
    segment, floor_top = locator.config.segment, locator.floor_top(state)
    floor = state.heights < floor_top
    model = locator.model.heights(truth, state.calibration)
    on_bracket = np.isfinite(model) & (np.abs(state.heights - model) < locator.config.verify.agree_mm)
    with_floor = segment_topmost(state.heights, state.calibration, segment, state.unsegmented(),
                                 locator.config.spikes.max_spike_px)
    assert with_floor.algorithm == 0 and (with_floor.mask & floor).sum() > 0.7 * with_floor.mask.sum()
    candidate = segment_topmost(state.heights, state.calibration, segment, state.unsegmented(),
                                locator.config.spikes.max_spike_px, floor_mm=floor_top)
    assert not (candidate.mask & floor).any()
    assert (candidate.mask & on_bracket).sum() > 0.9 * (on_bracket & ~floor).sum()
    picks = locator.locate(scene.scan).picks
    assert picks and mssd(picks[0].pose, truth, bracket.mesh.vertices, bracket.symmetry) < COARSE_MSSD_MM["bracket"]


def test_the_rest_of_a_segment_an_accepted_pose_leaves_unexplained_is_searched_for_further_parts():
    # development bracket rim-0003 of seeds 1400000, simulated here as the benchmark does: the first candidate's
    # mask held three brackets, the two free ones and one beneath them. The pose of the one beneath was accepted,
    # doubtful (17 % of it in shadow, 8 % covered in truth), explaining a quarter of the mask, and the whole mask
    # was set aside with it: the two free brackets were never segmented again, and the covered one was picked.
    # Only the pose's footprint is set aside where it does not explain its segment.
    # (On the suite's 15 deg database the pose beneath is refused and the free ones found without the fix; at 14 deg
    # it is accepted, as on build-db's.)
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "rim", 1401003)
    result = coarse_locator(bracket, 14.0).locate(scene.scan)
    free = {r["id"] for r in scene.truth["instances"] if r["pickable"]}
    ids = np.where(scene.virtual.measured, scene.virtual.hit_id, -1)
    first = result.candidates[0]
    assert len(free & set(np.unique(ids[first.mask]))) == 2
    match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth, bracket.mesh.vertices,
                       bracket.symmetry)
    assert match.instance in free and match.errors["mssd_mm"] < COARSE_MSSD_MM["bracket"]


def test_a_free_bracket_with_a_leg_standing_up_is_found_from_its_own_segment():
    # development bracket pile-0008 of seeds 1400000, simulated here as the benchmark does: a free bracket, its long
    # leg flat and its short one standing up, its own segment; the coarse search compared the standing leg's blocks
    # with the flat leg a placement off, the right template ranked 611th, and the pose found put a leg down into
    # the floor (refused). Blocks on a depth edge inside a template are not compared (`coarse_templates`).
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "pile", 1400008)
    result = coarse_locator(bracket, STEP_DEG["bracket"]).locate(scene.scan)
    first = result.searches[0]
    assert first.candidate == 0 and first.grouping == "mask" and first.accepted
    match = match_pick(first.estimate.pose, first.estimate.rough_pose, scene.truth, bracket.mesh.vertices,
                       bracket.symmetry)
    assert match.free and match.errors["mssd_mm"] < COARSE_MSSD_MM["bracket"]



def test_a_bracket_standing_on_its_edge_nested_in_others_is_not_refused_for_its_neighbours_tops(bracket_locator_60deg):
    # development bracket seq00-0005 of seeds 1500000, simulated here as the benchmark does: three free brackets
    # standing on their edges, nested one in the other a millimetre or two apart; each one's true pose was refused,
    # the ring around its outline carrying on at its height over 28-72 % (the neighbours' tops), and the bin was
    # not emptied. Only a surface that joins the footprint at that height carries the part on.
    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, 1504000, 5)
    locator = bracket_locator_60deg
    state = locator.prepare(scene.scan)
    free = [r for r in scene.truth["instances"] if r["pickable"]]
    assert len(free) == 3
    verdicts = [locator.verdict(state, np.asarray(r["pose"])) for r in free]
    assert sum(v.accepted for v in verdicts) >= 2
    assert all(v.confidence > 0.99 for v in verdicts)


def test_a_bolt_standing_upright_is_matched_by_its_own_level_view():
    # its top (the end of the shank, or the head) is level: the view of an upright bolt is flat, its NCC undefined,
    # its depth error not. Guarded as NCC is, the coarse search scored it only where float32 rounding left its
    # variance above zero; with the depths about their mean it never did, and the bolt was picked from the view
    # 5 deg off, 0.63 mm off (development M8x16 standing-0002 of seeds 1700000)
    from scanner.parts import bundled_bolt

    bolt = bundled_bolt()
    scene = benchmark_scene(bolt, "standing", 1763002)
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    pick = Locator(database).locate(scene.scan).picks[0]
    match = match_pick(pick.pose, pick.rough_pose, scene.truth, database.mesh_vertices, database.mesh_symmetry)
    assert match.free and match.errors["rough_axis_deg"] < 1.0
    assert match.errors["translation_mm"] < 0.5 and match.errors["axis_deg"] < 2.0


@pytest.fixture(scope="module")
def bracket_default_database():
    """The bracket's database as `build-db` makes it with no options (`benchmarks.parts.default_database_config`),
    at the benchmark scenes' calibration."""
    from benchmarks.parts import SCENE_SETS, default_database_config

    bracket = zoo_part("bracket")
    calibration = SCENE_SETS["pile"].config(1).calibration
    return build_database(bracket.mesh, calibration, default_database_config(bracket), part_name=bracket.name)


def test_a_free_bracket_whose_best_views_leave_its_standing_leg_out_is_found_further_down_the_wider_search(
        bracket_default_database):
    # development bracket crowded-0003 of seeds 1800000, simulated as the benchmark does, on build-db's database: the
    # free bracket's own piece is its long leg, tilted; its short leg stands nearly on edge, a strip cut apart by its
    # depth edge. The views that fit the leg best leave the short leg out (hidden under the long one), each over
    # part of the leg: the wider search's six distinct best were all refused, and the views nearest the truth,
    # their depth error raised by the standing leg a few degrees off, came tenth
    from registration.locate import StageTimer
    from registration.segment import segment_topmost

    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "crowded", 1802003)
    truth = np.asarray(next(r["pose"] for r in scene.truth["instances"] if r["id"] == 13))
    assert scene.scan.calibration == bracket_default_database.calibration
    locator = Locator(bracket_default_database)
    state = locator.prepare(scene.scan)
    candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.unsegmented(),
                                locator.config.spikes.max_spike_px)
    piece = next(g for g in candidate.groupings if candidate.name_of(g) == "piece 0")
    assert piece.sum() > 1000     # the long leg alone: the search a retry makes of it
    found = {}
    for top_k in (6, LocateConfig.piece_top_k):
        locator.config = replace(locator.config, piece_top_k=top_k)   # the index is the same for both
        found[top_k] = locator.search(state, candidate, piece, StageTimer(), wider=True,   # as `locate` searches it
                                      sure=candidate.guessed(piece))
    estimate, accepted, _ = found[6]
    assert not accepted and mssd(estimate.pose, truth, bracket.mesh.vertices, bracket.symmetry) > 20.0
    estimate, accepted, _ = found[LocateConfig.piece_top_k]
    assert accepted and mssd(estimate.pose, truth, bracket.mesh.vertices, bracket.symmetry) < RIGHT_MSSD_MM


def the_only_accepted_pose_of_a_scan_with_no_pick(database, seed: int, index: int):
    """Scan `index` of the bracket sequence of `seed`, located: it has no pick, and one pose was accepted (then
    refused as a pick). Returns the locator, that pose, and how far it lies from the nearest part (MSSD, mm)."""
    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, seed, index)
    locator = Locator(database)
    result = locator.locate(scene.scan)
    assert result.picks == []
    accepted = [search.estimate for search in result.searches if search.accepted]
    assert len(accepted) == 1
    poses = [np.asarray(r["pose"]) for r in scene.truth["instances"]]
    return locator, accepted[0], min(mssd(accepted[0].pose, pose, bracket.mesh.vertices, bracket.symmetry)
                                     for pose in poses)


def test_a_doubtful_bracket_pose_that_explains_little_of_its_segment_is_no_pick(bracket_default_database):
    # development bracket seq03-0003 of seeds 1500000 (a sequence the benchmark does not run), simulated as the
    # benchmark does: no candidate gave a sure pose; the only one accepted was doubtful (shadowed, its outline
    # reached over), left most of its segment unexplained (`explanation_score` 0.04) and lay 30 mm from any part;
    # picked at 0.89, it was confidently wrong. Refused, the scan has no pick.
    locator, refused, off_mm = the_only_accepted_pose_of_a_scan_with_no_pick(bracket_default_database, 1504000 + 3, 3)
    assert locator.explains_little(refused) and refused.explanation < 0.1 and off_mm > 20.0


@pytest.mark.parametrize("seed, sequence", [(1604000, 7), (1504000, 0)])
def test_the_last_bracket_standing_on_its_edge_is_picked_though_no_label_holds_its_top(bracket_default_database,
                                                                                        seed, sequence):
    # development bracket seq07-0007 of seeds 1600000 and seq00-0007 of 1500000 (sequences' last scans, simulated
    # as the benchmark does): the last bracket stands on its legs' edges; its top, an L of 2 mm walls four pixels
    # wide, is all depth edges once they are dilated, and neither algorithm made a label of it. The whole window
    # (27 344 px, the floor round it) was handed on and refused: the bin was not emptied. The top at the peak is
    # the L (`segment.top_at`)
    from registration.segment import segment_topmost

    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, seed + sequence, 7)
    free = [r for r in scene.truth["instances"] if r["pickable"]]
    assert len(scene.truth["instances"]) == 1 and len(free) == 1
    locator = Locator(bracket_default_database)
    state = locator.prepare(scene.scan)
    candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.unsegmented(),
                                locator.config.spikes.max_spike_px)
    seen = scene.scan.heights > 12.0      # the part's pixels: the floor lies at 10 mm
    assert candidate.algorithm == 0 and 250 <= candidate.mask.sum() <= 500
    assert (candidate.mask & seen).sum() >= 0.95 * candidate.mask.sum()
    pick = locator.locate(scene.scan).picks[0]
    assert mssd(pick.pose, np.asarray(free[0]["pose"]), bracket.mesh.vertices, bracket.symmetry) < RIGHT_MSSD_MM


def test_of_doubtful_picks_a_free_one_explaining_most_of_its_segment_comes_before_a_covered_one(
        bracket_default_database):
    # bracket crowded-0008 of seeds 2300000 (fresh for a report, then read), simulated as the benchmark does: the free
    # bracket, a leg standing steeply (a third of its footprint without data), was found 0.07 mm off at 0.99, doubtful,
    # explaining 61 % of its segment; a bracket 2 % covered that explained its own came first: confidently wrong
    bracket = zoo_part("bracket")
    scene = benchmark_scene(bracket, "crowded", 2302008)
    locator = Locator(bracket_default_database)
    picks = locator.locate(scene.scan).picks
    free = [np.asarray(r["pose"]) for r in scene.truth["instances"] if r["pickable"]]
    assert picks and locator.doubtful(picks[0])
    assert locator.config.min_ranked_explanation <= picks[0].explanation < locator.config.verify.min_confidence
    assert min(mssd(picks[0].pose, pose, bracket.mesh.vertices, bracket.symmetry) for pose in free) < RIGHT_MSSD_MM


def test_the_last_bracket_standing_on_its_edges_round_a_pocket_of_floor_is_picked(bracket_default_database):
    # the last bracket of a sequence, standing on its legs' edges by the bin's wall, walls a pocket of floor in (its
    # 2 mm walls eaten by the dilated edges): algorithm 2 took the floor for its master, a segment 90 % floor that no
    # pose explained, and the bin was not emptied (fresh bracket seq03-0007 of seeds 2300000, and again fresh
    # seq00-0007 of 2800000). Algorithm 2 takes no label of the floor now (`segment.floor_labels`)
    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, 2304000 + 3, 7)
    free = [r for r in scene.truth["instances"] if r["pickable"]]
    assert len(scene.truth["instances"]) == 1 and len(free) == 1
    picks = Locator(bracket_default_database).locate(scene.scan).picks
    assert picks and mssd(picks[0].pose, np.asarray(free[0]["pose"]), bracket.mesh.vertices,
                          bracket.symmetry) < RIGHT_MSSD_MM


def test_a_pose_agreed_with_too_little_for_what_it_leaves_unexplained_is_no_pick_and_the_search_goes_on(
        bracket_default_database):
    # bracket seq03-0000 of seeds 2100000 (fresh for a report, then read), simulated as the benchmark does: a bracket
    # leaning on the bin's wall, its upper end in the wall's shadow; a view turned end for end fitted the face the
    # scan shows, far off, not doubtful, at 0.88, explaining 0.42 of its segment: confidently wrong. Refused after
    # the candidates, it had ended the search (not doubtful, `max_picks` reached) with no pick: the free brackets
    # further down were never searched
    bracket = zoo_part("bracket")
    scene = benchmark_sequence_scene(bracket, 2104000 + 3, 0)
    locator = Locator(bracket_default_database)
    result = locator.locate(scene.scan)
    first = result.searches[0]
    assert first.accepted and locator.too_unsure(first.estimate) and not locator.doubtful(first.estimate)
    parts = [(np.asarray(r["pose"]), r["pickable"]) for r in scene.truth["instances"]]
    assert min(mssd(first.estimate.pose, pose, bracket.mesh.vertices, bracket.symmetry) for pose, _ in parts) > 10.0
    assert all(pick is not first.estimate for pick in result.picks)
    # the search went on, and reached a free bracket
    assert len(result.candidates) > 1
    assert any(search.estimate is not None and search.candidate > 0
               and min(mssd(search.estimate.pose, pose, bracket.mesh.vertices, bracket.symmetry)
                       for pose, free in parts if free) < RIGHT_MSSD_MM for search in result.searches)


def test_a_covered_channel_left_along_its_length_off_its_cover_is_stepped_back_under_it_and_refused(
        channel_locator_15deg):
    # a channel open side up by the bin's rim, one end under a neighbour's edge and the other beside missing data:
    # the rough pose lay 2.0 mm along its length off the cover, where ICP observes nothing, and the footprint's
    # agreeing pixels along the length are flat within 1 % (slide_in_plane did not move it); accepted at 0.92, 2.2 %
    # seen through at its far end, and picked (development channel rim-0006 of seeds 3000000: confidently wrong).
    # The depth check's agreement along the length peaks at the truth (0.95), where it is 4 % covered
    channel, locator = channel_locator_15deg
    scene = benchmark_scene(channel, "rim", 3021006)
    truth = np.asarray(scene.truth["instances"][7]["pose"])
    start = truth.copy()
    start[:3, 3] += 2.46 * truth[:3, 0]                                   # along its length, off the cover
    refined, verdict, estimate, accepted = refined_and_slid(locator, scene.scan, truth, start)
    assert verdict.accepted and mssd(refined.pose, truth, channel.mesh.vertices, channel.symmetry) > 2.0
    assert not accepted and mssd(estimate.pose, truth, channel.mesh.vertices, channel.symmetry) < 0.3


def test_a_channel_open_side_up_seen_through_at_an_end_is_moved_across_both_free_directions(channel_locator_15deg):
    # a channel lying open side up, its web telling ICP nothing along the floor: refined 0.53 mm off (turned 0.6 deg
    # about the vertical), accepted at 0.96, 2.2 % seen through (development channel seq04-0004 of seeds 2700000,
    # simulated here as the benchmark does). The scan's agreement is a ridge across the two free directions: moved
    # along one and then the other the pose stopped on it 1.08 mm off at 0.977; by the diagonals too, 0.31 mm
    from benchmarks.parts import part_seed

    channel, locator = channel_locator_15deg
    scene = benchmark_sequence_scene(channel, part_seed(2700000, "channel", "sequence") + 4, 4)
    truth = np.asarray(scene.truth["instances"][2]["pose"])
    start = truth.copy()
    start[:3, :3] = Rotation.from_euler("z", 179.395, degrees=True).as_matrix() @ truth[:3, :3]
    start[:3, 3] += (0.083, -0.345, -0.001)                               # where ICP left it
    refined, verdict, estimate, accepted = refined_and_slid(locator, scene.scan, truth, start)
    assert refined.unobserved == 2 and verdict.violated > locator.config.climb_min_violated
    assert accepted and mssd(estimate.pose, truth, channel.mesh.vertices, channel.symmetry) < 0.4
