"""database.mesh: reading a part's CAD model in mm, refusing what is not a usable mesh."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from database.mesh import MeshError, load_mesh, mesh_sha256
from scanner.parts import bundled_bolt

LOGGER = "database.mesh"


def _box(size=(10.0, 20.0, 30.0)) -> trimesh.Trimesh:
    # Corners at +-5, +-10, +-15: exact in float32 (STL) and float64 (PLY) alike.
    return trimesh.creation.box(size)


def _same_surface(a: trimesh.Trimesh, b: trimesh.Trimesh) -> None:
    """The same triangles, whatever the vertex and face order."""
    def triangles(mesh):
        tri = np.round(np.asarray(mesh.triangles), 6)
        # each triangle as a sorted tuple of its corners, then all triangles sorted
        return sorted(tuple(map(tuple, sorted(map(tuple, t)))) for t in tri)

    assert triangles(a) == triangles(b)


# --------------------------------------------------------------------------- formats
@pytest.mark.parametrize("file_type", ["stl", "stl_ascii"])
def test_stl_round_trip_binary_and_ascii(tmp_path, file_type):
    box = _box()
    path = tmp_path / "box.stl"
    box.export(path, file_type=file_type)
    if file_type == "stl_ascii":
        assert path.read_text().lstrip().startswith("solid")
    else:
        assert not path.read_bytes()[:5].startswith(b"solid")
    mesh = load_mesh(path)
    assert isinstance(mesh, trimesh.Trimesh)
    assert len(mesh.faces) == 12
    assert len(mesh.vertices) == 8  # the STL's per-triangle corners are merged
    np.testing.assert_allclose(mesh.extents, [10.0, 20.0, 30.0], atol=1e-6)
    np.testing.assert_allclose(mesh.bounds, box.bounds, atol=1e-6)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(6000.0, rel=1e-6)
    _same_surface(mesh, box)


def test_binary_and_ascii_stl_of_the_same_mesh_load_identically(tmp_path):
    box = _box()
    box.export(tmp_path / "b.stl", file_type="stl")
    box.export(tmp_path / "a.stl", file_type="stl_ascii")
    binary, ascii_ = load_mesh(tmp_path / "b.stl"), load_mesh(tmp_path / "a.stl")
    np.testing.assert_array_equal(binary.vertices, ascii_.vertices)
    np.testing.assert_array_equal(binary.faces, ascii_.faces)
    assert mesh_sha256(binary) == mesh_sha256(ascii_)


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_obj_and_ply_load(tmp_path, suffix):
    bolt = bundled_bolt().mesh
    path = tmp_path / f"bolt{suffix}"
    bolt.export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == len(bolt.faces)
    np.testing.assert_allclose(mesh.extents, bolt.extents, atol=1e-5)
    assert mesh.volume == pytest.approx(bolt.volume, rel=1e-5)
    assert mesh.is_watertight


def test_uppercase_suffix_is_accepted(tmp_path):
    path = tmp_path / "BOX.STL"
    _box().export(path, file_type="stl")
    assert len(load_mesh(path).faces) == 12


# --------------------------------------------------------------------------- refusals
def _refused(path, match: str, **kwargs) -> str:
    with pytest.raises(MeshError) as info:
        load_mesh(path, **kwargs)
    message = str(info.value)
    assert str(path) in message, message
    assert match in message, message
    return message


def test_missing_file_is_refused_naming_it(tmp_path):
    _refused(tmp_path / "nothing.stl", "not found")


def test_empty_file_is_refused(tmp_path):
    path = tmp_path / "empty.stl"
    path.write_bytes(b"")
    _refused(path, "empty")


def test_text_garbage_named_stl_is_refused(tmp_path):
    path = tmp_path / "garbage.stl"
    path.write_text("this is not a mesh at all\n" * 20)
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    message = str(info.value)
    assert str(path) in message
    assert "no triangles" in message or "not a readable mesh" in message


def test_binary_garbage_named_stl_is_refused(tmp_path):
    path = tmp_path / "noise.stl"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 333, dtype=np.uint8).tobytes())
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    assert str(path) in str(info.value)


def test_stl_without_triangles_is_refused(tmp_path):
    path = tmp_path / "hollow.stl"
    path.write_text("solid nothing\nendsolid nothing\n")
    _refused(path, "no triangles")


def test_ply_point_cloud_without_faces_is_refused(tmp_path):
    path = tmp_path / "points.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    _refused(path, "no triangles")


def test_non_finite_vertices_are_refused(tmp_path):
    path = tmp_path / "nan.stl"
    path.write_text(
        "solid t\n"
        " facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n   vertex 0 1 0\n  endloop\n endfacet\n"
        " facet normal 0 0 1\n  outer loop\n   vertex 1 0 0\n   vertex 1 1 0\n   vertex nan 1 0\n  endloop\n endfacet\n"
        "endsolid t\n")
    _refused(path, "non-finite")


def test_unknown_suffix_is_refused_naming_the_suffix(tmp_path):
    path = tmp_path / "part.xyz"
    path.write_text("0 0 0\n1 0 0\n")
    message = _refused(path, "unknown mesh format")
    assert "'.xyz'" in message and ".stl" in message


@pytest.mark.parametrize("scale", [0.0, -1.0, float("nan"), float("inf")])
def test_non_positive_or_non_finite_scale_is_refused(tmp_path, scale):
    path = tmp_path / "box.stl"
    _box().export(path, file_type="stl")
    message = _refused(path, "scale", scale=scale)
    assert "positive" in message


# --------------------------------------------------------------------------- warnings
def test_watertight_mm_part_loads_without_warnings(tmp_path, caplog):
    path = tmp_path / "bolt.stl"
    bundled_bolt().mesh.export(path, file_type="stl")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        load_mesh(path)
    assert [r for r in caplog.records if r.name == LOGGER] == []


def test_non_watertight_mesh_loads_with_a_warning(tmp_path, caplog):
    box = _box()
    # drop the two triangles of one side: a box with one face removed
    normals = box.face_normals
    keep = ~np.isclose(normals[:, 2], 1.0)
    assert keep.sum() == 10
    open_box = trimesh.Trimesh(box.vertices, box.faces[keep], process=False)
    path = tmp_path / "open.stl"
    open_box.export(path, file_type="stl")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        mesh = load_mesh(path)
    assert len(mesh.faces) == 10
    messages = [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(messages) == 1, messages
    assert "watertight" in messages[0] and str(path) in messages[0]


def test_bolt_in_metres_warns_and_suggests_scale_1000(tmp_path, caplog):
    metres = bundled_bolt().mesh.copy()
    metres.apply_scale(0.001)
    path = tmp_path / "bolt_m.stl"
    metres.export(path, file_type="stl")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        load_mesh(path)
    messages = [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(messages) == 1, messages
    assert "--scale 1000" in messages[0] and "implausible" in messages[0]


def test_huge_part_warns_and_suggests_a_small_scale(tmp_path, caplog):
    micrometres = _box()
    micrometres.apply_scale(1000.0)  # 10 x 20 x 30 m
    path = tmp_path / "box_um.stl"
    micrometres.export(path, file_type="stl")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        load_mesh(path)
    messages = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert any("--scale 0.001" in m for m in messages), messages


def test_scale_1000_turns_a_metre_model_into_mm(tmp_path, caplog):
    bolt = bundled_bolt().mesh
    metres = bolt.copy()
    metres.apply_scale(0.001)
    path = tmp_path / "bolt_m.stl"
    metres.export(path, file_type="stl")
    raw = load_mesh(path)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        mesh = load_mesh(path, scale=1000)
    np.testing.assert_allclose(mesh.extents, raw.extents * 1000, rtol=1e-9)
    np.testing.assert_allclose(mesh.extents, bolt.extents, atol=1e-3)
    assert not any("--scale" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- checksum
def test_sha256_is_deterministic_and_sensitive_to_one_vertex(tmp_path):
    path = tmp_path / "box.stl"
    _box().export(path, file_type="stl")
    a, b = load_mesh(path), load_mesh(path)
    assert mesh_sha256(a) == mesh_sha256(b)
    assert len(mesh_sha256(a)) == 64 and int(mesh_sha256(a), 16) >= 0
    moved = a.copy()
    vertices = np.array(moved.vertices)
    vertices[3, 0] += 1e-6
    moved = trimesh.Trimesh(vertices, moved.faces, process=False)
    assert mesh_sha256(moved) != mesh_sha256(a)
    # and the faces count: the same vertices in other triangles differ too
    flipped = trimesh.Trimesh(a.vertices, a.faces[:, ::-1], process=False)
    assert mesh_sha256(flipped) != mesh_sha256(a)


def test_sha256_differs_after_moving_one_vertex_in_the_file(tmp_path):
    box = _box()
    box.export(tmp_path / "a.stl", file_type="stl")
    vertices = np.array(box.vertices)
    vertices[0] += [0.25, 0.0, 0.0]
    trimesh.Trimesh(vertices, box.faces, process=False).export(tmp_path / "b.stl", file_type="stl")
    assert mesh_sha256(load_mesh(tmp_path / "a.stl")) != mesh_sha256(load_mesh(tmp_path / "b.stl"))


def test_sha256_is_the_same_for_the_same_geometry_as_stl_and_as_ply(tmp_path):
    box = _box()
    box.export(tmp_path / "box.stl", file_type="stl")
    box.export(tmp_path / "box.ply")
    stl, ply = load_mesh(tmp_path / "box.stl"), load_mesh(tmp_path / "box.ply")
    _same_surface(stl, ply)  # truly the same geometry, exact coordinates
    np.testing.assert_array_equal(np.unique(stl.vertices, axis=0), np.unique(ply.vertices, axis=0))
    assert mesh_sha256(stl) == mesh_sha256(ply)
