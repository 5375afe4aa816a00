"""database.store: the database file round-trips exactly and refuses what it cannot trust."""

from __future__ import annotations

import json

import numpy as np
import pytest

from database.build import DatabaseConfig, build_database
from database.mesh import mesh_sha256
from database.store import ARRAYS, FORMAT_VERSION, DatabaseError, TemplateDatabase
from scanner.calibration import Calibration
from scanner.parts import bundled_bolt


@pytest.fixture(scope="module")
def small_db():
    bolt = bundled_bolt()
    return build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=30, symmetry=bolt.symmetry),
                          part_name=bolt.name)


@pytest.fixture(scope="module")
def saved(small_db, tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "bolt30.npz"
    assert small_db.save(path) == path
    return path


@pytest.fixture(scope="module")
def bolt5_path(tmp_path_factory):
    """The thesis's 5-degree bolt database, built once for the module."""
    bolt = bundled_bolt()
    db = build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=5, symmetry=bolt.symmetry),
                        part_name=bolt.name)
    return db.save(tmp_path_factory.mktemp("db5") / "bolt5.npz")


def _rewrite(source, target, change=None, drop=()):
    """Copy a database file's arrays, optionally changing the arrays or the header dict."""
    with np.load(source) as data:
        arrays = {name: data[name] for name in data.files if name not in drop}
    if change is not None:
        change(arrays)
    with open(target, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return target


# --------------------------------------------------------------------------- round trip
def test_small_database_is_what_was_asked_for(small_db):
    assert len(small_db) == 12 * 6               # the grid at 30 deg
    assert small_db.header["sampling"] == {"kind": "grid", "step_deg": 30}
    assert small_db.header["symmetry"] == {"axis": [0.0, 0.0, 1.0], "order": 0}
    assert small_db.template_shape == (61, 61)
    np.testing.assert_array_equal(small_db.origin_px, np.tile([30.0, 30.0], (72, 1)))


def test_round_trip_keeps_every_array_and_its_dtype(small_db, saved):
    loaded = TemplateDatabase.load(saved)
    for name in ARRAYS:
        original, back = getattr(small_db, name), getattr(loaded, name)
        assert back.dtype == original.dtype, name
        assert back.shape == original.shape, name
        np.testing.assert_array_equal(back, original, err_msg=name)
    assert loaded.depth.dtype == np.float32 and loaded.mask.dtype == bool


def test_round_trip_keeps_header_calibration_and_shape(small_db, saved):
    loaded = TemplateDatabase.load(saved)
    assert loaded.header == small_db.header
    assert set(loaded.header) == {"part", "mesh_sha256", "sampling", "symmetry", "mesh_symmetry", "occlusion",
                                  "margin_px", "template_mesh", "symmetry_reason"}
    assert loaded.header["template_mesh"] == "surface of revolution"   # round templates for a round sampling
    assert loaded.calibration == small_db.calibration == Calibration()
    assert len(loaded) == len(small_db) == 72
    assert loaded.template_shape == small_db.template_shape
    assert loaded.symmetry.continuous
    assert loaded.mesh_symmetry.order == 6   # the hex head: what the sampling took as round
    assert loaded.source == str(saved)
    assert loaded.part_diameter_mm == pytest.approx(bundled_bolt().diameter_mm)


def test_round_trip_keeps_the_mesh(saved):
    loaded = TemplateDatabase.load(saved)
    bolt = bundled_bolt().mesh
    mesh = loaded.mesh
    np.testing.assert_array_equal(mesh.vertices, bolt.vertices)
    np.testing.assert_array_equal(mesh.faces, bolt.faces)
    assert mesh.is_watertight
    assert mesh_sha256(mesh) == loaded.header["mesh_sha256"] == mesh_sha256(bolt)


def test_saved_header_records_version_and_checksum(saved):
    with np.load(saved) as data:
        header = json.loads(str(data["header"]))
        assert set(ARRAYS) | {"header"} == set(data.files)
    assert header["format_version"] == FORMAT_VERSION
    assert len(header["arrays_sha256"]) == 64
    assert header["calibration"] == Calibration().to_dict()


def test_save_does_not_append_npz_and_creates_folders(small_db, tmp_path):
    path = small_db.save(tmp_path / "deep" / "folder" / "bolt.db")
    assert path.is_file() and path.name == "bolt.db"
    assert len(TemplateDatabase.load(path)) == 72


# --------------------------------------------------------------------------- calibration
def test_check_calibration_accepts_the_same_pitch(saved):
    TemplateDatabase.load(saved).check_calibration(Calibration())
    TemplateDatabase.load(saved).check_calibration(Calibration(number_of_profiles=400, width_px=300))


def test_check_calibration_refuses_another_y_pitch_naming_both(saved):
    db = TemplateDatabase.load(saved)
    with pytest.raises(DatabaseError) as info:
        db.check_calibration(Calibration(profile_distance_mm=0.25), source="scan.png")
    message = str(info.value)
    assert "0.5" in message and "0.25" in message and "y pitch" in message
    assert str(saved) in message and "scan.png" in message and "rebuild" in message


def test_check_calibration_refuses_another_x_pitch(saved):
    db = TemplateDatabase.load(saved)
    with pytest.raises(DatabaseError, match="x pitch") as info:
        db.check_calibration(Calibration(x_resolution_mm=0.25))
    assert "0.5" in str(info.value) and "0.25" in str(info.value)


# --------------------------------------------------------------------------- refusals
def test_tampered_depth_is_refused_by_the_checksum(saved, tmp_path):
    def tamper(arrays):
        depth = arrays["depth"].copy()
        k, r, c = np.argwhere(arrays["mask"])[100]
        depth[k, r, c] += 0.01
        arrays["depth"] = depth

    path = _rewrite(saved, tmp_path / "tampered.npz", tamper)
    with pytest.raises(DatabaseError, match="checksum") as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


def test_unchanged_rewrite_still_loads(saved, tmp_path):
    # the checksum is over the arrays, not the file's bytes: a plain re-save is fine
    path = _rewrite(saved, tmp_path / "copy.npz")
    assert len(TemplateDatabase.load(path)) == 72


def test_older_format_version_is_refused_asking_for_a_rebuild(saved, tmp_path):
    def older(arrays):
        header = json.loads(str(arrays["header"]))
        header["format_version"] = 0
        arrays["header"] = np.array(json.dumps(header))

    path = _rewrite(saved, tmp_path / "old.npz", older)
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    message = str(info.value)
    assert "version 0" in message and "rebuild" in message and str(path) in message


def test_truncated_file_is_refused_naming_it(saved, tmp_path):
    data = saved.read_bytes()
    path = tmp_path / "truncated.npz"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value) and "truncated" in str(info.value)


@pytest.mark.parametrize("content", [b"", b"garbage" * 50, b"PK\x03\x04" + b"\x00" * 40])
def test_garbage_file_is_refused_naming_it(tmp_path, content):
    path = tmp_path / "garbage.npz"
    path.write_bytes(content)
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


def test_npz_that_is_not_a_database_is_refused(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, x=np.arange(3))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


def test_npy_file_given_as_database_is_refused(tmp_path):
    path = tmp_path / "array.npz"
    with open(path, "wb") as handle:
        np.save(handle, np.zeros(3))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


def test_header_that_is_not_a_json_object_is_refused(tmp_path):
    path = tmp_path / "listheader.npz"
    with open(path, "wb") as handle:
        np.savez_compressed(handle, header=np.array("[1, 2]"))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "absent.npz"
    with pytest.raises(DatabaseError, match="not found") as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("array", ["origin_z", "depth", "mesh_faces"])
def test_file_lacking_an_array_is_refused_naming_it(saved, tmp_path, array):
    path = _rewrite(saved, tmp_path / f"no_{array}.npz", drop=(array,))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert repr(array) in str(info.value) and str(path) in str(info.value)


# --------------------------------------------------------------------------- the thesis's database
def test_five_degree_bolt_database_loads_with_2592_templates(bolt5_path):
    db = TemplateDatabase.load(bolt5_path)
    assert len(db) == 2592
    assert db.depth.shape == (2592, 61, 61) and db.mask.shape == (2592, 61, 61)
    assert db.header["sampling"] == {"kind": "grid", "step_deg": 5}
    assert db.mask.any(axis=(1, 2)).all()  # every template shows the part
