"""The pick the gripper can make: gripper and pick-point files, the swept-volume check on seeded scenes."""

from __future__ import annotations

import copy
import json
import re
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from database.build import DatabaseConfig, build_database
from registration import Locator
from registration.batch import result_record
from registration.grasp import (GraspConfig, Grasp, Gripper, NoGrasp, ParallelJaw, PickPoint, Prism, SuctionCup,
                                default_pick_points, load_pick_points, lowest_on_verticals, plan_grasp,
                                save_pick_points, tool_frame)
from registration.match import match_pick
from registration.pose import kuka_abc_deg
from registration.verify import PosedModel
from scanner.calibration import Calibration
from scanner.pile import Bin
from scanner.scene import SceneConfig, scan_pile

SMALL_BIN = Bin((50.0, 50.0), (64.0, 64.0))  # inner walls at x = 18 and x = 82
WALL_X = 82.0
CUP = SuctionCup(radius_mm=3.0, length_mm=20.0)
JAWS = ParallelJaw(opening_mm=16.0, finger_mm=(3.0, 8.0, 12.0))


@pytest.fixture(scope="module")
def database(bolt):
    return build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry),
                          part_name=bolt.name)


@pytest.fixture(scope="module")
def locator(database):
    return Locator(database)


def with_config(locator: Locator, **changes) -> Locator:
    """The module's locator (its precomputed index shared) with other settings."""
    changed = copy.copy(locator)
    changed.config = replace(locator.config, **changes)
    return changed


@pytest.fixture(scope="module")
def model(bolt):
    return PosedModel(bolt.mesh)


def standing(bolt, x: float, y: float = 50.0) -> np.ndarray:
    """The bolt upright on its tip on the bin's floor, flats facing +-x."""
    pose = np.eye(4)
    pose[:3, 3] = (x, y, SMALL_BIN.floor_z_mm - bolt.mesh.vertices[:, 2].min())
    return pose


def lying(x: float, y: float = 50.0) -> np.ndarray:
    """The bolt on a flat of its head, axis along +x (head toward +x)."""
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    pose[:3, 3] = (x, y, SMALL_BIN.floor_z_mm + 6.5)
    return pose


def head_top(bolt) -> PickPoint:
    return PickPoint(np.array([0.0, 0.0, bolt.mesh.vertices[:, 2].max()]), np.array([0.0, 0.0, -1.0]), True)


# --------------------------------------------------------------------------- files
def test_grippers_and_pick_points_round_trip_through_json(tmp_path):
    for gripper in (CUP, JAWS):
        path = gripper.save(tmp_path / f"{gripper.kind}.json")
        assert Gripper.load(path) == gripper
        assert json.loads(path.read_text())["kind"] == gripper.kind
    points = [PickPoint(np.array([0.0, 0.0, 7.9]), np.array([0.0, 0.0, -1.0]), True),
              PickPoint(np.array([0.0, 0.0, -5.4]), np.array([-1.0, 0.0, 0.0]), False, np.array([0.0, -1.0, 0.0]))]
    loaded = load_pick_points(save_pick_points(points, tmp_path / "points.json"))
    for a, b in zip(points, loaded):
        np.testing.assert_allclose(a.position, b.position)
        np.testing.assert_allclose(a.approach, b.approach)
        assert a.free_turn == b.free_turn
    np.testing.assert_allclose(loaded[1].x_axis, [0.0, -1.0, 0.0])
    # an approach is a direction: normalised on reading
    (tmp_path / "long.json").write_text(json.dumps([{"position": [0, 0, 0], "approach": [0, 0, -5]}]))
    np.testing.assert_allclose(load_pick_points(tmp_path / "long.json")[0].approach, [0, 0, -1])


@pytest.mark.parametrize("data, words", [
    ([1, 2], "JSON object"),
    ({"kind": "vacuum", "radius_mm": 3}, "kind"),
    ({"kind": "suction", "radius_mm": 3}, "length_mm"),
    ({"kind": "suction", "radius_mm": -3, "length_mm": 10}, "radius_mm must be positive"),
    ({"kind": "suction", "radius_mm": "wide", "length_mm": 10}, "radius_mm must be a number"),
    ({"kind": "suction", "radius_mm": 3, "length_mm": 10, "colour": "red"}, "unknown field 'colour'"),
    ({"kind": "parallel", "opening_mm": 10, "finger_mm": [3, 8]}, "finger_mm must be 3 numbers"),
    ({"kind": "parallel", "finger_mm": [3, 8, 12]}, "opening_mm"),
])
def test_a_bad_gripper_file_is_refused_with_the_field_named(tmp_path, data, words):
    path = tmp_path / "g.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=words) as error:
        Gripper.load(path)
    assert str(path) in str(error.value)


@pytest.mark.parametrize("text, words", [
    ("{}", "non-empty JSON list"),
    ("[]", "non-empty JSON list"),
    ('[{"position": [0, 0, 0]}]', "pick point 0: a pick point needs 'approach'"),
    ('[{"position": [0, 0], "approach": [0, 0, -1]}]', "position must be 3 numbers"),
    ('[{"position": [0, 0, 0], "approach": [0, 0, 0]}]', "approach must be a direction"),
    ('[{"position": [0, 0, 0], "approach": [0, 0, -1], "free_turn": "yes"}]', "free_turn must be true or false"),
    ('[{"position": [0, 0, 0], "approach": [0, 0, -1], "x_axis": [0, 0, 2]}]', "x_axis must not be parallel"),
    ('[{"position": [0, 0, 0], "approach": [0, 0, -1], "turn": 3}]', "unknown field 'turn'"),
    ("not json", "not a pick points JSON file"),
])
def test_a_bad_pick_points_file_is_refused_with_the_entry_named(tmp_path, text, words):
    path = tmp_path / "p.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=words) as error:
        load_pick_points(path)
    assert str(path) in str(error.value)
    with pytest.raises(ValueError, match="file not found"):
        load_pick_points(tmp_path / "missing.json")


# --------------------------------------------------------------------------- pick points from the mesh
def test_the_bolts_pick_points_are_its_head_top_and_across_its_shank(bolt):
    top_z = bolt.mesh.vertices[:, 2].max()
    cup_points = default_pick_points(bolt.mesh, CUP, bolt.name)
    # the largest flat face is the head's top: on the axis, approached straight down the axis
    np.testing.assert_allclose(cup_points[0].position, [0, 0, top_z], atol=1e-6)
    np.testing.assert_allclose(cup_points[0].approach, [0, 0, -1], atol=1e-9)
    # and the six flats of the hexagon, approached along their inward normals, on the flats
    flats = [p for p in cup_points if abs(p.approach[2]) < 1e-9]
    assert len(flats) == 6
    for point in flats:
        assert abs(-point.approach[:2] @ point.position[:2] - 6.5) < 1e-6  # 13 mm across flats
    # the shank's end (for a bolt standing on its head), approached from below the model, down the axis
    tip_z = bolt.mesh.vertices[:, 2].min()
    assert any(np.allclose(p.position, [0, 0, tip_z], atol=1e-6) and np.allclose(p.approach, [0, 0, 1])
               for p in cup_points)
    jaw_points = default_pick_points(bolt.mesh, JAWS, bolt.name)
    shank = [p for p in jaw_points if abs(p.approach[2]) < 1e-9]
    assert len(shank) == 24
    bearing_z = top_z - 5.3  # ISO 4017 head of M8: k = 5.3
    for point in shank:
        np.testing.assert_allclose(point.position, [0, 0, (tip_z + bearing_z) / 2], atol=1e-6)
        assert not point.free_turn and abs(point.x_axis @ point.approach) < 1e-9 and abs(point.x_axis[2]) < 1e-9
    head = [p for p in jaw_points if abs(p.approach[2]) > 0.5]
    assert len(head) == 3 and all(abs(p.x_axis[2]) < 1e-9 for p in head)


def test_any_mesh_gets_pick_points_on_its_large_flat_faces():
    box = trimesh.creation.box((30.0, 20.0, 10.0))
    points = default_pick_points(box, CUP)
    assert len(points) == 6  # every face of this box is at least a third of the largest
    for point in points:
        # the centre of the face, approached along the inward normal
        assert np.isclose(np.abs(point.position).max(), np.abs(point.position) @ np.abs(point.approach))
        assert np.count_nonzero(np.abs(point.position) > 1e-9) == 1
    jaws = default_pick_points(box, ParallelJaw(opening_mm=22.0, finger_mm=(3.0, 5.0, 10.0)))
    # opposite faces no farther apart than the opening: across the 20 and the 10, not the 30
    assert {round(float(abs(p.x_axis) @ [30, 20, 10])) for p in jaws} == {20, 10}


# --------------------------------------------------------------------------- the swept volume
def test_the_lowest_point_of_a_tilted_prism_on_a_vertical_line_is_exact():
    rng = np.random.default_rng(4)
    approach = np.array([np.sin(np.radians(25)), 0.1, -np.cos(np.radians(25))])
    tool = tool_frame(np.array([10.0, 20.0, 30.0]), approach / np.linalg.norm(approach), None, 35.0)
    for prism in (Prism(0.0, radius_mm=4.0), Prism(-2.0, (3.0, 0.0), half_size_mm=(1.5, 4.0))):
        xy = np.array([10.0, 20.0]) + rng.uniform(-8, 8, size=(300, 2))
        lowest = lowest_on_verticals(prism, tool, xy, grow_mm=0.5)
        # brute force: points on each vertical line, taken into the tool frame, tested against the prism
        z = np.linspace(20.0, 60.0, 40001)
        for (x, y), expected in zip(xy[:40], lowest[:40]):
            q = (np.column_stack([np.full_like(z, x), np.full_like(z, y), z]) - tool[:3, 3]) @ tool[:3, :3]
            if prism.radius_mm is not None:
                across = np.linalg.norm(q[:, :2] - prism.centre_mm, axis=1) <= prism.radius_mm + 0.5
            else:
                across = np.all(np.abs(q[:, :2] - prism.centre_mm) <= np.array(prism.half_size_mm) + 0.5, axis=1)
            inside = across & (q[:, 2] <= prism.front_mm + 0.5)
            if inside.any():
                assert abs(z[inside][0] - expected) < 2e-3
            else:
                assert not np.isfinite(expected) or expected > 59.0


def test_an_approach_from_below_or_too_steep_is_refused(bolt, model):
    pose = standing(bolt, 50.0)
    scene = scan_pile(bolt, np.array([pose]), SceneConfig(bin=SMALL_BIN), rng=0)
    heights, calibration = scene.scan.heights, scene.scan.calibration
    part = model.heights(pose, calibration)
    top = head_top(bolt)
    up = PickPoint(top.position, np.array([0.0, 0.0, 1.0]))
    steep = PickPoint(top.position, np.array([np.sin(np.radians(40)), 0.0, -np.cos(np.radians(40))]))
    found = plan_grasp(pose, heights, part, calibration, CUP, [up, steep])
    assert isinstance(found, NoGrasp)
    assert found.reasons == [(0, "the approach comes from below or the side"),
                             (1, "the approach is more than 30 deg from vertical (40 deg)")]
    # 40 degrees is allowed where the limit says so: the cup on the head's rim then leaves the face
    loose = GraspConfig(max_tilt_deg=45.0)
    assert isinstance(plan_grasp(pose, heights, part, calibration, CUP, [steep], loose), NoGrasp)
    assert isinstance(plan_grasp(pose, heights, part, calibration, CUP, [top], loose), Grasp)


# --------------------------------------------------------------------------- scenes with a rim
@pytest.fixture(scope="module")
def by_the_wall(bolt):
    """A bolt standing 2 mm from the bin's +x wall (its flat at x = 80), the rim in view."""
    pose = standing(bolt, WALL_X - 6.5 - 2.0)
    return pose, scan_pile(bolt, np.array([pose]), SceneConfig(bin=SMALL_BIN, bin_walls=True), rng=11)


def test_a_clear_part_gets_the_clearance_worked_out_by_hand(bolt, model, by_the_wall, locator):
    pose, scene = by_the_wall
    heights, calibration = scene.scan.heights, scene.scan.calibration
    top = head_top(bolt)
    # By hand: the cup (radius 3) on the head's top at x = 73.5 ends at x = 76.5, the wall's inner face
    # stands at x = 82, above the head: 5.5 mm sideways. The floor, 21.3 mm below the head's top, is
    # farther than the search goes (10 mm); the walls at y = 18 and 82, 29 mm away.
    expected = WALL_X - (pose[0, 3] + CUP.radius_mm)
    for bin in (SMALL_BIN, None):  # the bin's model, or only the rim the scan shows
        found = plan_grasp(pose, heights, model.heights(pose, calibration), calibration, CUP, [top], bin=bin)
        assert isinstance(found, Grasp), getattr(found, "reason", "")
        assert abs(found.clearance_mm - expected) <= 0.5 * calibration.x_pitch_mm + 0.02
        if bin is not None:
            assert abs(found.clearance_mm - expected) < 0.02
        np.testing.assert_allclose(found.xyz_mm, pose[:3, :3] @ top.position + pose[:3, 3], atol=1e-9)
        np.testing.assert_allclose(found.approach, [0, 0, -1], atol=1e-9)
        np.testing.assert_allclose(found.kuka_abc_deg, kuka_abc_deg(found.tool_pose))
    # and through locate, with the located pose
    result = with_config(locator, gripper=CUP, pick_points=(top,), bin=SMALL_BIN).locate(scene.scan)
    assert result.picks, [r.no_grasp for r in result.rejected]
    pick = result.picks[0]
    assert np.linalg.norm(pick.pose[:3, 3] - pose[:3, 3]) < 0.5
    # the same sum at the located pose (the TCP a tenth of a millimetre off, the approach within a degree)
    located = WALL_X - (pick.grasp.xyz_mm[0] + CUP.radius_mm)
    assert abs(pick.grasp.clearance_mm - located) < 0.03
    record = pick.to_dict()["grasp"]
    assert set(record) >= {"tool_pose", "approach", "clearance_mm", "pick_point", "kuka_abc_deg"}
    assert record["pick_point"] == 0 and abs(record["clearance_mm"] - located) < 0.03
    assert "grasp" in result.timing_ms


def test_a_suction_cup_too_wide_for_the_gap_is_refused(bolt, model, by_the_wall):
    pose, scene = by_the_wall
    heights, calibration = scene.scan.heights, scene.scan.calibration
    part = model.heights(pose, calibration)
    magnet = GraspConfig(min_seal=0.0)  # no seal to make: only the gap decides
    # the gap between the head's centre and the wall is 8.5 mm: a cup of radius 9 does not go in
    wide = SuctionCup(radius_mm=9.0, length_mm=20.0)
    for bin, what in ((SMALL_BIN, "the bin's wall"), (None, "the scene")):
        found = plan_grasp(pose, heights, part, calibration, wide, [head_top(bolt)], magnet, bin=bin)
        assert isinstance(found, NoGrasp) and f"runs into {what}" in found.reason
    # radius 7.8 goes in, but leaves less than the clearance asked for
    found = plan_grasp(pose, heights, part, calibration, SuctionCup(7.8, 20.0), [head_top(bolt)], magnet,
                       bin=SMALL_BIN)
    assert isinstance(found, NoGrasp) and re.search(r"less than 1 mm clear \(0\.(69|70) mm\)", found.reason)
    # and a cup wider than the head's top face makes no seal on it
    found = plan_grasp(pose, heights, part, calibration, SuctionCup(7.0, 20.0), [head_top(bolt)], bin=SMALL_BIN)
    assert isinstance(found, NoGrasp) and "lip lies on the part's face" in found.reason


def test_the_part_against_the_wall_is_passed_over_for_a_free_one(bolt, database, locator):
    """The topmost, best-posed bolt stands against the wall where the jaws cannot close round its head;
    a bolt lying free on the floor is picked instead, across its shank. Alone, nothing is picked."""
    against = standing(bolt, WALL_X - 6.5 - 2.0)
    free = lying(40.0)
    locator = with_config(locator, gripper=JAWS, bin=SMALL_BIN, max_candidates=4)
    scene = scan_pile(bolt, np.array([against, free]), SceneConfig(bin=SMALL_BIN, bin_walls=True), rng=5)
    result = locator.locate(scene.scan)
    assert result.picks and result.rejected
    pick = result.picks[0]
    match = match_pick(pick.pose, pick.rough_pose, scene.truth, database.mesh_vertices, database.symmetry)
    assert match.instance == 1 and match.errors["translation_mm"] < 0.5
    assert abs(pick.grasp.approach @ [0, 0, -1]) > np.cos(np.radians(30))
    np.testing.assert_allclose(np.abs(pick.grasp.tool_pose[:3, 0]), [0, 1, 0], atol=0.05)  # across the shank
    wall = result.rejected[0]
    assert np.linalg.norm(wall.pose[:3, 3] - against[:3, 3]) < 0.5
    # the three grips across the head's flats run into the wall (the third, the pose a tenth of a millimetre
    # farther from it, clears it by less than the margin); the shank's approaches come from the side
    assert re.match(r"no free grasp: pick points 24, 25(, 26)?: the gripper runs into the bin's wall; "
                    r"(pick point 26: less than 1 mm clear \([0-9.]+ mm\); )?\d+ pick points: the approach",
                    wall.no_grasp), wall.no_grasp
    assert "26" in wall.no_grasp.split("; ")[0] or "pick point 26: less than" in wall.no_grasp
    assert wall.grasp is None
    # alone in the bin: no pick, and the reason kept
    alone = scan_pile(bolt, np.array([against]), SceneConfig(bin=SMALL_BIN, bin_walls=True), rng=6)
    result = locator.locate(alone.scan)
    assert result.picks == []
    assert any(r.no_grasp and "wall" in r.no_grasp for r in result.rejected)
    record = result_record("alone.png", result)
    assert record["status"] == "no_candidate" and record["picks"] == []
    assert len(record["unreachable"]) == 1 and "runs into the bin's wall" in record["unreachable"][0]["reason"]
    np.testing.assert_allclose(record["unreachable"][0]["xyz_mm"], against[:3, 3], atol=0.5)


def test_binpick_locate_with_a_gripper_and_a_bin(tmp_path, bolt, by_the_wall):
    from click.testing import CliRunner

    from registration.cli import main

    pose, scene = by_the_wall
    png = scene.write(tmp_path / "scans")
    database = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    database.save(tmp_path / "db.npz")
    CUP.save(tmp_path / "cup.json")
    (tmp_path / "bin.json").write_text(json.dumps(SMALL_BIN.to_dict()))
    save_pick_points([head_top(bolt)], tmp_path / "points.json")
    runner = CliRunner()
    args = ["locate", str(png), "--db", str(tmp_path / "db.npz"), "-o", str(tmp_path / "out.jsonl"),
            "--gripper", str(tmp_path / "cup.json"), "--pick-points", str(tmp_path / "points.json"),
            "--bin", str(tmp_path / "bin.json"), "--overlay", str(tmp_path / "overlays")]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    record = json.loads((tmp_path / "out.jsonl").read_text())
    grasp = record["picks"][0]["grasp"]
    assert grasp["pick_point"] == 0 and abs(grasp["clearance_mm"] - (WALL_X - grasp["xyz_mm"][0] - 3.0)) < 0.03
    assert (tmp_path / "overlays" / f"{png.stem}.overlay.png").stat().st_size > 0
    # a gripper file that names no kind: one line, status 2
    (tmp_path / "bad.json").write_text('{"radius_mm": 3}')
    bad = runner.invoke(main, args[:6] + ["--gripper", str(tmp_path / "bad.json")])
    assert bad.exit_code == 2 and "gripper kind must be 'suction' or 'parallel'" in bad.stderr


def test_the_overlay_draws_the_footprint_and_the_approach(bolt, model, by_the_wall):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from registration.grasp import draw_grasp

    pose, scene = by_the_wall
    calibration = scene.scan.calibration
    tilted = PickPoint(head_top(bolt).position, np.array([np.sin(np.radians(25)), 0.0, -np.cos(np.radians(25))]))
    soft = GraspConfig(seal_mm=2.0, min_seal=0.0)  # a soft cup, tilted 25 deg on the head: its lip 1.3 mm up
    grasp = plan_grasp(pose, scene.scan.heights, model.heights(pose, calibration), calibration, CUP, [tilted],
                       soft, bin=SMALL_BIN)
    assert isinstance(grasp, Grasp), grasp
    fig, ax = plt.subplots()
    draw_grasp(ax, grasp, calibration)
    (ring,) = ax.patches
    # the cup's mouth seen from above: an ellipse about the TCP, 3 mm across the tilt, 3 cos(25 deg) along it
    offsets = ring.get_xy()[:-1] - grasp.xyz_mm[:2]
    np.testing.assert_allclose(np.abs(offsets).max(axis=0), [3.0 * np.cos(np.radians(25)), 3.0], atol=0.01)
    (arrow,) = ax.texts[:1]
    assert arrow.xy == pytest.approx(tuple(grasp.xyz_mm[:2]))
    assert arrow.xyann[0] < grasp.xyz_mm[0]  # it comes in from -x, moving toward +x
    plt.close(fig)
