"""The zoo of generated test parts: their meshes, exact convex pieces, symmetries, piles and pictures."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from registration.cli import main
from scanner.calibration import Calibration
from scanner.parts import part_from_name
from scanner.pile import Bin, Pile, PileConfig
from scanner.scene import instance_labels, load_ground_truth
from scanner.zoo import HOLE_SAGITTA_MM, ZOO, _sides, clip_convex, zoo_entry, zoo_names, zoo_part

NAMES = zoo_names()
FIELD_BIN = Bin.for_field_of_view(Calibration().extent_mm)  # the bin `binpick simulate` drops into

# Main sizes (extents of the mesh along model x, y, z) in mm.
EXTENTS = {
    "bracket": (30.0, 16.0, 20.0),
    "plate": (30.0, 20.0, 3.0),
    "channel": (30.0, 16.0, 10.0),
    "nut": (16.0, 16.0 / np.cos(np.pi / 6), 8.4),
    "dowel": (6.0, 6.0, 24.0),
    "bushing": (18.0, 18.0, 16.0),
    "bolt": (13.0, 13.0 / np.cos(np.pi / 6), 21.3),
    "washer": (16.0, 16.0, 1.6),
}
ON_SURFACE_MM = 0.01     # on the surface, up to rounding and the sign of points on edges
POLYGON_MM = HOLE_SAGITTA_MM + 0.01  # a round surface's polygon departs from its circle by at most this
ASYMMETRIC_MM = 0.5      # a symmetry the part does not have moves some vertex at least this far off the surface


@pytest.fixture(scope="module", params=NAMES)
def named_part(request):
    return request.param, zoo_part(request.param)


def raycasting(mesh: trimesh.Trimesh):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    return scene


def signed_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Signed distance of `points` to the closed `mesh`, negative inside."""
    return raycasting(mesh).compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return raycasting(mesh).compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def surface_points(mesh: trimesh.Trimesh, count: int = 3000) -> np.ndarray:
    sampled, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    return np.vstack([sampled, mesh.vertices])


def departure(mesh: trimesh.Trimesh, rotation: Rotation) -> float:
    """How far points of the turned surface lie off the surface, at most: 0 for a symmetry."""
    return float(surface_distance(mesh, rotation.apply(surface_points(mesh))).max())


def penetration_mm(part, poses: np.ndarray) -> float:
    """Deepest that a point of one posed part lies inside another."""
    points = surface_points(part.mesh, 1500)
    deepest = 0.0
    for j, pose_j in enumerate(poses):
        other = part.mesh.copy().apply_transform(pose_j)
        for i, pose_i in enumerate(poses):
            if i != j and np.linalg.norm(pose_i[:3, 3] - pose_j[:3, 3]) < part.diameter_mm:
                depth = -signed_distance(other, points @ pose_i[:3, :3].T + pose_i[:3, 3]).min()
                deepest = max(deepest, depth)
    return deepest


# -- the table ------------------------------------------------------------------------------
def test_the_zoo_holds_one_part_per_symmetry_class_a_user_brings():
    assert len(NAMES) >= 7
    classes = {ZOO[name].symmetry_class for name in NAMES}
    assert classes == {"none", "2-fold", "6-fold+flip", "axial", "axial+flip", "nearly axial", "thin flat"}
    for name in NAMES:
        entry = ZOO[name]
        assert entry.name == name and len(entry.description) > 10 and "\n" not in entry.description
    assert [n for n in NAMES if ZOO[n].flip] == ["nut", "dowel", "washer"]
    assert [n for n in NAMES if not ZOO[n].stands] == ["bracket", "plate"]


def test_zoo_names_resolve_as_ground_truth_names_do():
    for name in NAMES:
        part = zoo_part(name)
        again = part_from_name(part.name)
        assert again.name == part.name and again.mesh.volume == pytest.approx(part.mesh.volume)
        assert zoo_part(name.upper()).name == part.name
    assert part_from_name("bolt").name == part_from_name("M8x16").name == "M8x16"   # the bundled bolt, unchanged
    with pytest.raises(ValueError, match="gear.*bracket.*washer"):
        zoo_entry("gear")
    with pytest.raises(ValueError, match="gear.*nut.*M8x16"):
        part_from_name("gear")


# -- meshes and pieces --------------------------------------------------------------------------
def test_mesh_is_watertight_in_mm_about_its_centre_of_mass(named_part):
    name, part = named_part
    assert part.mesh.is_watertight and part.mesh.is_volume
    np.testing.assert_allclose(part.mesh.center_mass, 0.0, atol=1e-6)
    np.testing.assert_allclose(part.mesh.extents, EXTENTS[name], atol=1e-3)
    assert part.name == (name if name != "bolt" else "M8x16")
    # small enough that a dozen lie in the bin: footprint lying on its largest face
    largest_face = np.prod(np.sort(part.mesh.extents)[1:])
    assert 10 * largest_face < np.prod(FIELD_BIN.inner_size_mm)


def test_pieces_are_convex_and_their_union_is_the_mesh(named_part):
    name, part = named_part
    assert all(piece.is_convex and piece.is_volume for piece in part.pieces)
    volumes = sum(piece.volume for piece in part.pieces)
    assert volumes == pytest.approx(part.mesh.volume, rel=1e-3)      # no gaps, no overlaps
    pieces = trimesh.util.concatenate(part.pieces)
    # every point of the surface lies on some piece's surface ...
    assert surface_distance(pieces, surface_points(part.mesh)).max() < ON_SURFACE_MM
    # ... and every point of every piece lies inside the mesh or on its surface
    for piece in part.pieces:
        assert signed_distance(part.mesh, surface_points(piece, 200)).max() < ON_SURFACE_MM


def test_holes_are_cut_into_one_wedge_per_edge():
    counts = {name: len(zoo_part(name).pieces) for name in NAMES}
    assert counts["channel"] == 3 and counts["dowel"] == 1 and counts["bolt"] == 2
    assert counts["bracket"] == _sides(5.5 / 2) + 1                 # + the short leg
    assert counts["plate"] == _sides(6.6 / 2) + _sides(4.5 / 2)
    assert counts["nut"] == _sides(8.5 / 2, multiple=6) >= 12       # the bore's polygon keeps the 6 folds
    assert counts["washer"] == _sides(8.4 / 2) and counts["bushing"] == 2 * _sides(8.0 / 2)  # flange + sleeve


def test_clip_convex_keeps_the_side_each_plane_asks_for():
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    half = clip_convex(box, [np.array([1.0, 0.0, 0.0, -0.5])])          # x <= 0.5
    assert half.volume == pytest.approx(6.0) and half.bounds[1][0] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="nothing"):
        clip_convex(box, [np.array([-1.0, 0.0, 0.0, 2.0])])             # x >= 2: outside the box


# -- symmetry -------------------------------------------------------------------------------------
def test_declared_symmetry_maps_the_part_onto_itself_and_no_more(named_part):
    name, part = named_part
    entry, symmetry = ZOO[name], part.symmetry
    np.testing.assert_allclose(symmetry.axis, [0.0, 0.0, 1.0])
    turn = Rotation.from_rotvec
    flip = departure(part.mesh, turn([np.pi, 0.0, 0.0]))
    assert (flip < ON_SURFACE_MM) if entry.flip else (flip > ASYMMETRIC_MM), flip
    if symmetry.order == 0:  # continuous: any turn about z, up to the polygons of round surfaces
        off = max(departure(part.mesh, turn([0.0, 0.0, a])) for a in (0.3, 1.1, 2.5))
        if entry.symmetry_class == "nearly axial":   # the bolt's hexagon: corners 0.5 mm beyond the flats
            assert ASYMMETRIC_MM < off < 1.1
        else:
            assert off < POLYGON_MM
    elif symmetry.order == 1:  # none: no half turn about any model axis
        for axis in np.eye(3):
            assert departure(part.mesh, turn(np.pi * axis)) > ASYMMETRIC_MM
    else:
        assert departure(part.mesh, turn([0.0, 0.0, 2 * np.pi / symmetry.order])) < ON_SURFACE_MM
        assert departure(part.mesh, turn([0.0, 0.0, np.pi / symmetry.order])) > ASYMMETRIC_MM


# -- settling -----------------------------------------------------------------------------------------
def assert_settled_well(part, pile: Pile, poses: np.ndarray, by_itself: bool = True) -> None:
    """Inside the bin, on or above the floor, not in one another, at rest (`by_itself`: before
    `PileConfig.max_settle_s`)."""
    bin = pile.bin
    for pose in poses:
        vertices = part.mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        assert vertices[:, 2].min() > bin.floor_z_mm - 0.1                      # not sunk into the floor
        assert np.all(np.abs(vertices[:, :2] - bin.centre_mm) < np.array(bin.inner_size_mm) / 2 + 0.1)
    assert penetration_mm(part, poses) < 0.1
    if by_itself:
        assert pile.settle_time_s < pile.config.max_settle_s
    again = pile.settle()                                                       # and stays there
    moved = np.linalg.norm(again[:, :3, 3] - poses[:, :3, 3], axis=1)
    turned = Rotation.from_matrix(again[:, :3, :3] @ np.transpose(poses[:, :3, :3], (0, 2, 1))).magnitude()
    assert moved.max() < 0.5 and np.degrees(turned.max()) < 2.0, (moved.max(), np.degrees(turned.max()))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_dropped_pile_settles_in_the_bin(named_part, seed):
    name, part = named_part
    pile = Pile(part, FIELD_BIN, ZOO[name].pile)
    poses = pile.drop(6, rng=seed)
    assert len(poses) == 6
    # the bolt's piles, kept as they were, may end at max_settle_s with a bolt still turning slowly
    assert_settled_well(part, pile, poses, by_itself=name != "bolt")


def test_the_penetration_check_sees_parts_in_one_another():
    part = zoo_part("washer")
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 2, 3] = 1.0                    # 1.6 mm thick, 1 mm apart
    assert penetration_mm(part, poses) > 0.5


@pytest.mark.parametrize("name", ["nut", "dowel", "bushing", "washer", "channel"])
def test_parts_with_an_axis_stand_on_it(name):
    part = zoo_part(name)
    pile = Pile(part, FIELD_BIN, ZOO[name].pile)
    poses = pile.drop(3, rng=4, standing=3)
    assert np.all(np.abs(poses[:, 2, :3] @ part.symmetry.axis) > 0.99)       # axis still vertical
    assert_settled_well(part, pile, poses)


@pytest.mark.parametrize("name, count, standing, seed", [
    ("bracket", 2, 1, 1),   # stood on its head (the short leg's edge): topples over onto its long leg's end
    ("bracket", 2, 1, 2),   # stood on its long leg: stays
    ("plate", 4, 4, 1),
    ("plate", 4, 4, 2),
])
def test_parts_without_an_axis_stood_on_model_z_come_to_rest_physically(name, count, standing, seed):
    part = zoo_part(name)
    pile = Pile(part, FIELD_BIN, ZOO[name].pile)
    poses = pile.drop(count, rng=seed, standing=standing)
    assert_settled_well(part, pile, poses)
    if name == "plate":
        assert np.all(np.abs(poses[:standing, 2, 2]) > 0.99)           # stood on a face: lies flat


def test_parts_that_roll_resist_rolling_and_the_bolt_keeps_its_piles():
    assert [name for name in NAMES if ZOO[name].pile.resist_rolling] == ["nut", "dowel", "bushing", "washer"]
    assert ZOO["bolt"].pile == PileConfig()
    bolt_xml = Pile(zoo_part("bolt"))._xml()
    assert 'friction="0.5 0.005 0.0001"' in bolt_xml and 'condim="3"' in bolt_xml


# -- the command line -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    folder = tmp_path_factory.mktemp("zoo")
    result = CliRunner().invoke(main, ["simulate", "-o", str(folder), "--part", "channel", "--parts", "8",
                                       "--seed", "3"])
    assert result.exit_code == 0, result.output
    return folder


def test_simulate_part_writes_ground_truth_that_names_the_zoo_part(simulated):
    truth = load_ground_truth(simulated / "pile0000.png")
    assert truth["part"] == "channel" and len(truth["instances"]) == 8
    assert truth["symmetry"] == {"axis": [0.0, 0.0, 1.0], "order": 2}
    part = zoo_part("channel")
    for record in truth["instances"]:
        vertices = part.mesh.vertices @ record["pose"][:3, :3].T + record["pose"][:3, 3]
        assert vertices[:, 2].min() > FIELD_BIN.floor_z_mm - 0.1


def test_show_outlines_the_ground_truth_of_a_zoo_pile(simulated, tmp_path):
    runner = CliRunner()
    with_gt, without = tmp_path / "gt.png", tmp_path / "plain.png"
    scan = str(simulated / "pile0000.png")
    assert runner.invoke(main, ["show", scan, "-o", str(with_gt)]).exit_code == 0
    assert runner.invoke(main, ["show", scan, "-o", str(without), "--no-gt"]).exit_code == 0
    a, b = cv2.imread(str(with_gt)), cv2.imread(str(without))
    assert a.shape == b.shape and a.shape[0] > 300
    changed = np.any(a != b, axis=2)
    assert changed.sum() > 2000                                   # outlines of eight channels and their legend
    red = (a[..., 2] > 200) & (a[..., 1] < 60) & (a[..., 0] < 60)   # the topmost part's outline (BGR)
    assert red.sum() > 50
    # the outlines are those of the channel at its ground-truth poses, all eight of them seen from above
    truth = load_ground_truth(scan)
    labels = instance_labels(zoo_part("channel"), np.array([r["pose"] for r in truth["instances"]]),
                             Calibration.load(simulated / "pile0000.json"))
    assert set(np.unique(labels)) - {-1} == set(range(8))


def test_build_db_part_builds_for_the_zoo_part_with_its_declared_symmetry(tmp_path):
    out = tmp_path / "washer.npz"
    result = CliRunner().invoke(main, ["build-db", "--part", "washer", "--step", "30", "-o", str(out)])
    assert result.exit_code == 0, result.output
    # the thesis's grid at 30 deg, over half the x turns since a washer looks the same upside down
    assert "36 templates of washer (grid" in result.output and "symmetry axial with a flip" in result.output


@pytest.mark.parametrize("args, message", [
    (["simulate", "-o", "out", "--part", "nut", "--model", "nut.stl"], "--model or --part, not both"),
    (["build-db", "nut.stl", "--part", "nut", "-o", "db.npz"], "MODEL or --part, not both"),
    (["simulate", "-o", "out", "--part", "gear"], "'gear' is not one of 'bracket'"),
])
def test_bad_part_options_end_in_one_line(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "nut.stl").write_text(json.dumps("not read"))
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("binpick: error:") and message in lines[0], result.stderr
