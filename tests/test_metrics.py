"""registration.metrics and registration.match: pose errors computed by hand, symmetries, thresholds, matching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from registration.match import match_pick
from registration.metrics import (
    CONTINUOUS_SAMPLES,
    DEFAULT_THRESHOLDS,
    PoseErrors,
    Threshold,
    add,
    add_s,
    axis_error_deg,
    mssd,
    pose_errors,
    rotation_distances_deg,
    rotation_error_deg,
    symmetry_rotations,
    translation_error_mm,
)
from scanner.parts import Symmetry

X, Y, Z = np.eye(3)
FOURFOLD_Z = Symmetry(Z.copy(), order=4)
ROUND_Z = Symmetry(Z.copy(), order=0)
# arc cosines near 0 and 180 degrees amplify float round-off: about 1e-6 degrees for exact rotations
ANGLE_TOL = 1e-5
# four points on the unit circle in the xy plane: a set that a quarter turn about z maps onto itself
SQUARE = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot(axis, deg: float) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def pose(rotation=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    p = np.eye(4)
    if rotation is not None:
        p[:3, :3] = rotation
    p[:3, 3] = t
    return p


@pytest.fixture
def random_poses():
    rng = np.random.default_rng(7)
    rotations = Rotation.random(20, random_state=7).as_matrix()
    return [pose(r, rng.normal(0, 5, 3)) for r in rotations]


# --------------------------------------------------------------------------- rotation_error_deg
@pytest.mark.parametrize("axis, deg", [(Z, 30.0), (X, 90.0), (Y, 179.0), (X, 180.0), ((1, 1, 1), 45.0)])
def test_rotation_error_of_a_single_turn_is_its_angle(axis, deg):
    unit = np.asarray(axis, float) / np.linalg.norm(axis)
    assert rotation_error_deg(rot(unit, deg), np.eye(3)) == pytest.approx(deg, abs=ANGLE_TOL)
    assert rotation_error_deg(np.eye(3), rot(unit, deg)) == pytest.approx(deg, abs=ANGLE_TOL)


def test_rotation_error_of_compositions():
    # same axis: angles add; 30 and -20 about z are 50 apart
    assert rotation_error_deg(rot(Z, 30), rot(Z, -20)) == pytest.approx(50.0, abs=ANGLE_TOL)
    # 90 about z then 90 about x: trace = cos a + cos b + cos a cos b = 0, so cos(angle) = -1/2: 120 degrees
    assert rotation_error_deg(rot(Z, 90) @ rot(X, 90), np.eye(3)) == pytest.approx(120.0, abs=ANGLE_TOL)
    # two 180-degree turns about perpendicular axes make the third: 180 degrees
    assert rotation_error_deg(rot(X, 180) @ rot(Y, 180), np.eye(3)) == pytest.approx(180.0, abs=ANGLE_TOL)


def test_rotation_error_is_invariant_to_a_common_turn_on_either_side(random_poses):
    a, b, q = (p[:3, :3] for p in random_poses[:3])
    error = rotation_error_deg(a, b)
    assert 0.0 < error <= 180.0
    assert rotation_error_deg(q @ a, q @ b) == pytest.approx(error, abs=ANGLE_TOL)
    assert rotation_error_deg(a @ q, b @ q) == pytest.approx(error, abs=ANGLE_TOL)


def test_rotation_error_takes_the_rotation_of_4x4_poses_and_ignores_translation():
    assert rotation_error_deg(pose(rot(Z, 30), (5, 6, 7)), pose(None, (-1, 0, 9))) == pytest.approx(30.0, abs=ANGLE_TOL)


@pytest.mark.parametrize("deg, expected", [(90.0, 0.0), (180.0, 0.0), (270.0, 0.0), (100.0, 10.0), (80.0, 10.0),
                                           (45.0, 45.0), (30.0, 30.0), (-100.0, 10.0)])
def test_rotation_error_of_a_fourfold_part_is_taken_to_the_nearest_quarter_turn(deg, expected):
    assert rotation_error_deg(rot(Z, deg), np.eye(3), FOURFOLD_Z) == pytest.approx(expected, abs=ANGLE_TOL)


def test_fourfold_symmetry_does_not_forgive_a_turn_about_another_axis():
    assert rotation_error_deg(rot(X, 90), np.eye(3), FOURFOLD_Z) == pytest.approx(90.0, abs=ANGLE_TOL)
    # a quarter turn about z on top of a 20-degree tilt: only the tilt is left
    assert rotation_error_deg(rot(X, 20) @ rot(Z, 90), rot(X, 20), FOURFOLD_Z) == pytest.approx(0.0, abs=ANGLE_TOL)


def test_symmetry_acts_in_the_model_frame_not_the_scanner_frame():
    # a twofold part about model x, lying turned by 90 degrees about z
    twofold_x = Symmetry(X.copy(), order=2)
    truth = rot(Z, 90)
    assert rotation_error_deg(truth @ rot(X, 180), truth, twofold_x) == pytest.approx(0.0, abs=ANGLE_TOL)
    # the same half turn about the *scanner's* x is a 180-degree turn about model -y: a real error
    assert rotation_error_deg(rot(X, 180) @ truth, truth, twofold_x) == pytest.approx(180.0, abs=ANGLE_TOL)


def test_no_symmetry_and_order_one_agree(random_poses):
    a, b = random_poses[0], random_poses[1]
    assert rotation_error_deg(a, b, Symmetry(Z.copy(), order=1)) == rotation_error_deg(a, b)


@pytest.mark.parametrize("estimate, expected", [(rot(Z, 77), 0.0), (rot(X, 30), 30.0),
                                                (rot(Z, 50) @ rot(Y, 40), 40.0), (rot(X, 180), 180.0)])
def test_continuous_symmetry_leaves_only_the_axis(estimate, expected):
    assert rotation_error_deg(estimate, np.eye(3), ROUND_Z) == pytest.approx(expected, abs=ANGLE_TOL)


def test_continuous_symmetry_rotation_error_equals_axis_error(random_poses):
    for a, b in zip(random_poses[::2], random_poses[1::2]):
        assert rotation_error_deg(a, b, ROUND_Z) == axis_error_deg(a, b, ROUND_Z)
        assert rotation_error_deg(a, b, ROUND_Z) <= rotation_error_deg(a, b) + 1e-9


def test_a_rounded_pose_has_no_error_against_itself():
    rotations = Rotation.random(200, random_state=3).as_matrix().round(6)
    worst_axis = max(axis_error_deg(r, r) for r in rotations)
    worst_rotation = max(rotation_error_deg(r, r) for r in rotations)
    assert worst_axis < 1e-3 and worst_rotation < 1e-3




@pytest.mark.parametrize("symmetry", [None, FOURFOLD_Z, Symmetry(Z.copy(), order=6, flip_axis=X.copy()), ROUND_Z,
                                      Symmetry(Z.copy(), order=0, flip_axis=X.copy())],
                         ids=["none", "fourfold", "hexagonal with a flip", "round", "round with a flip"])
def test_rotation_distances_from_one_to_many_are_rotation_errors(symmetry):
    # the search's distances (by the trace, many at once) are the reported errors', far from and near the rotation
    rng = np.random.default_rng(3)
    rotation = Rotation.random(random_state=3).as_matrix()
    far = Rotation.random(50, random_state=4).as_matrix()
    near = (Rotation.from_matrix(rotation) * Rotation.from_rotvec(rng.normal(0, 0.05, (50, 3)))).as_matrix()
    for others in (far, near):
        distances = rotation_distances_deg(pose(rotation), others, symmetry)
        assert distances.shape == (50,)
        np.testing.assert_allclose(distances, [rotation_error_deg(rotation, o, symmetry) for o in others],
                                   atol=ANGLE_TOL)
    # a half turn about the axis is nothing to a part symmetric about it, 180 degrees to one without symmetry
    turned = rotation @ rot(Z, 180.0)
    expected = 180.0 if symmetry is None else 0.0
    np.testing.assert_allclose(rotation_distances_deg(rotation, turned[None], symmetry), [expected],
                               atol=0.01)

# --------------------------------------------------------------------------- symmetry_rotations
@pytest.mark.parametrize("symmetry, count", [(None, 1), (Symmetry(Z.copy(), 1), 1), (Symmetry(Z.copy(), 2), 2),
                                             (FOURFOLD_Z, 4), (Symmetry(Y.copy(), 6), 6),
                                             (ROUND_Z, CONTINUOUS_SAMPLES)])
def test_symmetry_rotations_are_turns_about_the_axis(symmetry, count):
    rotations = symmetry_rotations(symmetry)
    assert rotations.shape == (count, 3, 3)
    np.testing.assert_allclose(rotations[0], np.eye(3), atol=1e-12)
    axis = Z if symmetry is None else symmetry.axis
    for r in rotations:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(r @ axis, axis, atol=1e-12)
    if count > 1:  # evenly spaced: the second is a turn of 360 / n
        assert rotation_error_deg(rotations[1], np.eye(3)) == pytest.approx(360.0 / count, abs=ANGLE_TOL)


def test_symmetry_axis_need_not_be_unit():
    rotations = symmetry_rotations(Symmetry(np.array([0.0, 0.0, 5.0]), order=4))
    np.testing.assert_allclose(rotations[1], rot(Z, 90), atol=1e-12)


# --------------------------------------------------------------------------- axis_error_deg
def test_axis_error_of_a_flipped_axis_is_180():
    assert axis_error_deg(rot(X, 180), np.eye(3)) == pytest.approx(180.0, abs=ANGLE_TOL)
    assert axis_error_deg(rot(Y, 180), np.eye(3), ROUND_Z) == pytest.approx(180.0, abs=ANGLE_TOL)


def test_axis_error_ignores_the_turn_about_the_axis_and_sees_the_tilt():
    assert axis_error_deg(rot(Z, 123), np.eye(3)) == pytest.approx(0.0, abs=ANGLE_TOL)
    assert axis_error_deg(rot(X, 30) @ rot(Z, 50), np.eye(3)) == pytest.approx(30.0, abs=ANGLE_TOL)
    assert axis_error_deg(pose(rot(Y, 25), (9, 9, 9)), pose(rot(Y, -10))) == pytest.approx(35.0, abs=ANGLE_TOL)


def test_axis_error_uses_the_symmetry_axis():
    along_x = Symmetry(X.copy(), order=0)
    assert axis_error_deg(rot(X, 50), np.eye(3), along_x) == pytest.approx(0.0, abs=ANGLE_TOL)
    assert axis_error_deg(rot(Z, 90), np.eye(3), along_x) == pytest.approx(90.0, abs=ANGLE_TOL)
    assert axis_error_deg(rot(Z, 90), np.eye(3)) == pytest.approx(0.0, abs=ANGLE_TOL)   # default axis: z


# --------------------------------------------------------------------------- translation_error_mm
def test_translation_error_is_the_distance_between_origins():
    assert translation_error_mm(pose(None, (3, 4, 0)), pose()) == pytest.approx(5.0)
    assert translation_error_mm(pose(rot(X, 90), (1, 2, 3)), pose(rot(Z, 45), (1, 2, 3))) == 0.0
    assert translation_error_mm(pose(None, (1, 2, 3)), pose(None, (2, 4, 5))) == pytest.approx(3.0)


# --------------------------------------------------------------------------- ADD, ADD-S
def test_add_of_a_pure_translation_is_its_length():
    points = np.random.default_rng(1).normal(0, 10, (50, 3))
    truth = pose(rot((1, 2, 2), 40), (10, 20, 30))
    estimate = truth.copy()
    estimate[:3, 3] += (2.0, -3.0, 6.0)                      # |t| = 7
    assert add(estimate, truth, points) == pytest.approx(7.0, abs=1e-12)


def test_add_of_a_quarter_turn_by_hand():
    points = np.eye(3)   # (1,0,0) and (0,1,0) move by sqrt(2) about z; (0,0,1) stays
    assert add(pose(rot(Z, 90)), pose(), points) == pytest.approx(2 * math.sqrt(2) / 3, abs=1e-12)


def test_add_s_of_a_symmetric_turn_of_a_symmetric_set_is_zero_while_add_is_not():
    estimate, truth = pose(rot(Z, 90), (4, 5, 6)), pose(None, (4, 5, 6))
    assert add_s(estimate, truth, SQUARE) == pytest.approx(0.0, abs=1e-12)
    assert add(estimate, truth, SQUARE) == pytest.approx(math.sqrt(2), abs=1e-12)   # each corner to the next


def test_add_s_of_a_single_point_is_its_displacement():
    assert add_s(pose(None, (0, 3, 4)), pose(), np.zeros((1, 3))) == pytest.approx(5.0)


def test_add_s_never_exceeds_add(random_poses):
    points = np.random.default_rng(2).normal(0, 8, (80, 3))
    for a, b in zip(random_poses[::2], random_poses[1::2]):
        assert add_s(a, b, points) <= add(a, b, points) + 1e-12
        assert add_s(a, a, points) == 0.0 and add(a, a, points) == 0.0


# --------------------------------------------------------------------------- MSSD
def test_mssd_of_a_pure_translation_is_its_length():
    points = np.random.default_rng(3).normal(0, 10, (30, 3))
    truth = pose(rot(Y, 70), (1, 1, 1))
    estimate = truth.copy()
    estimate[:3, 3] += (1.0, 2.0, 2.0)                       # |t| = 3
    assert mssd(estimate, truth, points) == pytest.approx(3.0, abs=1e-12)
    assert mssd(estimate, truth, points, FOURFOLD_Z) == pytest.approx(3.0, abs=1e-9)


def test_mssd_of_a_rotation_is_the_largest_point_displacement():
    points = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]])
    # about z: |(1,0,0)->(0,1,0)| = sqrt2, |(0,2,0)->(-2,0,0)| = 2 sqrt2, (0,0,3) stays
    assert mssd(pose(rot(Z, 90)), pose(), points) == pytest.approx(2 * math.sqrt(2), abs=1e-12)
    # about x: (1,0,0) stays, (0,2,0)->(0,0,2): 2 sqrt2, (0,0,3)->(0,-3,0): 3 sqrt2
    assert mssd(pose(rot(X, 90)), pose(), points) == pytest.approx(3 * math.sqrt(2), abs=1e-12)
    # half a turn about z: (0,2,0) goes to (0,-2,0), 4 mm
    assert mssd(pose(rot(Z, 180)), pose(), points) == pytest.approx(4.0, abs=1e-12)


def test_mssd_with_symmetry_takes_the_best_equivalent_pose():
    assert mssd(pose(rot(Z, 90)), pose(), SQUARE, FOURFOLD_Z) == pytest.approx(0.0, abs=1e-12)
    # 100 degrees is 10 from the nearest quarter turn: a unit-radius point moves by the chord 2 sin(5 deg)
    assert mssd(pose(rot(Z, 100)), pose(), SQUARE, FOURFOLD_Z) == pytest.approx(2 * math.sin(math.radians(5)))
    assert mssd(pose(rot(Z, 100)), pose(), SQUARE) == pytest.approx(2 * math.sin(math.radians(50)))
    assert mssd(pose(rot(Z, 90), (0, 0, 2)), pose(), SQUARE, FOURFOLD_Z) == pytest.approx(2.0, abs=1e-12)


def test_mssd_bounds_add_from_above(random_poses):
    points = np.random.default_rng(4).normal(0, 8, (60, 3))
    for a, b in zip(random_poses[::2], random_poses[1::2]):
        assert mssd(a, b, points) >= add(a, b, points)


def test_mssd_of_an_integer_truth_pose_is_the_same_as_of_a_float_one():
    corners = 10.0 * np.array([[1.0, 0, 0], [-0.5, math.sqrt(3) / 2, 0], [-0.5, -math.sqrt(3) / 2, 0]])
    threefold = Symmetry(Z.copy(), order=3)
    truth = np.eye(4, dtype=int)
    assert mssd(pose(rot(Z, 120)), truth, corners, threefold) == pytest.approx(0.0, abs=1e-9)


# --------------------------------------------------------------------------- pose_errors
def test_pose_errors_gathers_every_metric():
    points = np.random.default_rng(5).normal(0, 5, (40, 3))
    estimate, truth = pose(rot(X, 10) @ rot(Z, 100), (1, 2, 2)), pose()
    errors = pose_errors(estimate, truth, points, FOURFOLD_Z)
    assert errors == PoseErrors(
        rotation_deg=rotation_error_deg(estimate, truth, FOURFOLD_Z),
        axis_deg=axis_error_deg(estimate, truth, FOURFOLD_Z),
        translation_mm=translation_error_mm(estimate, truth),
        add_mm=add(estimate, truth, points),
        add_s_mm=add_s(estimate, truth, points),
        mssd_mm=mssd(estimate, truth, points, FOURFOLD_Z),
    )
    assert errors.translation_mm == pytest.approx(3.0)
    assert errors.axis_deg == pytest.approx(10.0, abs=ANGLE_TOL)
    assert errors.to_dict()["translation_mm"] == 3.0
    assert set(errors.to_dict()) == {"rotation_deg", "axis_deg", "translation_mm", "add_mm", "add_s_mm", "mssd_mm"}
    assert all(round(v, 4) == v for v in errors.to_dict().values())


# --------------------------------------------------------------------------- Threshold
def errors_of(add_s_mm=0.0, translation_mm=0.0, axis_deg=0.0) -> PoseErrors:
    return PoseErrors(rotation_deg=axis_deg, axis_deg=axis_deg, translation_mm=translation_mm, add_mm=add_s_mm,
                      add_s_mm=add_s_mm, mssd_mm=add_s_mm)


@pytest.mark.parametrize("add_s_mm, passes", [(0.0, True), (0.999, True), (1.0, False), (1.001, False)])
def test_add_s_threshold_is_a_strict_fraction_of_the_diameter(add_s_mm, passes):
    loose = Threshold("loose", add_s_fraction=0.10)
    assert loose.passes(errors_of(add_s_mm=add_s_mm), diameter_mm=10.0) is passes


@pytest.mark.parametrize("translation_mm, axis_deg, passes", [
    (0.0, 0.0, True), (0.4999, 1.9999, True), (0.5, 0.0, False), (0.0, 2.0, False),
    (0.51, 1.0, False), (0.1, 2.01, False), (0.6, 3.0, False)])
def test_strict_threshold_needs_both_translation_and_axis_below_their_limits(translation_mm, axis_deg, passes):
    strict = Threshold("strict", translation_mm=0.5, axis_deg=2.0)
    # ADD-S is not part of the strict level: a huge one does not matter
    errors = errors_of(add_s_mm=100.0, translation_mm=translation_mm, axis_deg=axis_deg)
    assert strict.passes(errors, diameter_mm=10.0) is passes


def test_a_threshold_without_limits_passes_everything():
    assert Threshold("any").passes(errors_of(1e6, 1e6, 180.0), diameter_mm=1.0)


def test_default_thresholds():
    assert [t.name for t in DEFAULT_THRESHOLDS] == ["add-s<10%", "strict 0.5mm/2deg"]
    loose, strict = DEFAULT_THRESHOLDS
    assert (loose.add_s_fraction, loose.translation_mm, loose.axis_deg) == (0.10, None, None)
    assert (strict.add_s_fraction, strict.translation_mm, strict.axis_deg) == (None, 0.5, 2.0)


# --------------------------------------------------------------------------- match_pick
# a stick along model z: 21 points, -10 .. 10 mm
STICK = np.column_stack([np.zeros(21), np.zeros(21), np.arange(-10.0, 11.0)])
LYING = rot(Y, 90)                       # the stick along scanner x


def synthetic_truth(topmost=11, free=(True, False, False)) -> dict:
    """Three sticks: id 10 upright at the origin, id 11 lying along x at x = 3, id 12 far away."""
    poses = [pose(), pose(LYING, (3.0, 0.0, 0.0)), pose(None, (50.0, 0.0, 0.0))]
    return {"topmost": topmost,
            "instances": [{"id": 10 + k, "pose": p.tolist(), "pickable": f} for k, (p, f) in
                          enumerate(zip(poses, free))]}


def test_match_takes_the_least_add_s_among_the_nearest_origins_not_the_nearest_origin():
    # the pick lies along x at x = 1: 1 mm from the upright stick's origin, 2 mm from the lying one's
    pick, rough = pose(LYING, (1.0, 0.0, 0.0)), pose(LYING, (1.0, 0.0, 4.0))
    match = match_pick(pick, rough, synthetic_truth(), STICK, ROUND_Z)
    assert match.instance == 11            # the id, not the index
    # points at x = -9 and -8 are 2 and 1 mm from the lying stick's end at -7; the rest overlap
    assert match.errors["add_s_mm"] == pytest.approx(round(3 / 21, 4))
    assert match.errors["translation_mm"] == pytest.approx(2.0)
    assert match.errors["axis_deg"] == pytest.approx(0.0, abs=1e-4)
    assert match.errors["rough_translation_mm"] == pytest.approx(round(math.hypot(2.0, 4.0), 4))
    assert match.errors["rough_axis_deg"] == pytest.approx(0.0, abs=1e-4)
    assert {"rotation_deg", "add_mm", "mssd_mm", "rough_add_s_mm", "rough_rotation_deg"} <= set(match.errors)


def test_match_of_an_exact_pick_has_zero_errors():
    truth = synthetic_truth()
    match = match_pick(pose(), pose(None, (0.0, 0.0, 1.0)), truth, STICK, ROUND_Z)
    assert match.instance == 10
    assert match.errors["translation_mm"] == 0.0 and match.errors["add_s_mm"] == 0.0
    assert match.errors["rough_translation_mm"] == pytest.approx(1.0)
    # shifting a stick along itself by 1 mm: only the end point is 1 mm from the nearest point
    assert match.errors["rough_add_s_mm"] == pytest.approx(round(1 / 21, 4))


@pytest.mark.parametrize("topmost, free, expected", [
    (11, (False, True, False), (True, True, True)),      # free and topmost
    (10, (False, True, False), (True, False, True)),     # free, not topmost
    (11, (True, False, True), (False, True, True)),      # covered but topmost
    (10, (True, False, True), (False, False, False)),    # covered and not topmost: not pickable
    (None, (True, False, True), (False, False, False)),  # nothing visible
])
def test_match_reports_free_topmost_and_pickable(topmost, free, expected):
    match = match_pick(pose(LYING, (3.0, 0.0, 0.0)), pose(LYING, (3.0, 0.0, 0.0)),
                       synthetic_truth(topmost, free), STICK, ROUND_Z)
    assert match.instance == 11
    assert (match.free, match.topmost, match.pickable) == expected


def test_match_of_a_far_instance():
    match = match_pick(pose(None, (49.0, 0.0, 0.0)), pose(None, (49.0, 0.0, 0.0)), synthetic_truth(), STICK, None)
    assert match.instance == 12
    assert match.errors["translation_mm"] == pytest.approx(1.0)
    assert (match.free, match.topmost, match.pickable) == (False, False, False)


def test_match_of_a_scene_without_instances_is_none():
    assert match_pick(pose(), pose(), {"topmost": None, "instances": []}, STICK, ROUND_Z) is None


def test_axis_error_is_the_angle_numpy_gives_to_the_bit():
    """axis_error_deg is written with few numpy calls; its numbers are those of norm and cross."""
    rng = np.random.default_rng(3)
    estimates = Rotation.random(300, random_state=4).as_matrix()
    truths = (Rotation.from_matrix(estimates) * Rotation.from_rotvec(rng.normal(0, 0.05, (300, 3)))).as_matrix()
    for r, t in zip(estimates, truths):
        a, b = r @ [0.0, 0.0, 1.0], t @ [0.0, 0.0, 1.0]
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        expected = math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))
        assert axis_error_deg(r, t) == expected


def test_rotation_error_over_a_group_is_the_least_of_each_turn_to_the_bit():
    """rotation_error_deg turns by every symmetry at once; the angle is the least of them taken one by one."""
    symmetry = Symmetry(axis=(0.0, 0.0, 1.0), order=6, flip_axis=(0.0, 1.0, 0.0))
    estimates = Rotation.random(200, random_state=5).as_matrix()
    truths = Rotation.random(200, random_state=6).as_matrix()
    for r, t in zip(estimates, truths):
        one_by_one = min(math.degrees(Rotation.from_matrix(r.T @ t @ s).magnitude())
                         for s in symmetry.rotations(360))
        assert rotation_error_deg(r, t, symmetry) == one_by_one


def test_symmetry_groups_are_made_once_and_are_the_symmetrys_own():
    from registration.metrics import symmetry_rotations

    symmetry = Symmetry(axis=np.array([0.0, 0.6, 0.8]), order=6, flip_axis=np.array([1.0, 0.0, 0.0]))
    group = symmetry_rotations(symmetry)
    np.testing.assert_array_equal(group, symmetry.rotations(360))
    assert symmetry_rotations(symmetry) is group and not group.flags.writeable
