"""database.store: the database file round-trips exactly and refuses what it cannot trust."""

from __future__ import annotations

import json

import numpy as np
import pytest

from database.build import DatabaseConfig, build_database
from database.mesh import mesh_sha256
from database.render import TemplateGrid, render_templates
from database.sampling import so3_rotations
from database.store import ARRAYS, FORMAT_VERSION, TEMPLATE_ARRAYS, CompactTemplates, DatabaseError, TemplateDatabase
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
def bolt5(tmp_path_factory):
    """The bolt's default database (the thesis's 5-degree grid), built once for the module, and its plan."""
    bolt = bundled_bolt()
    plans = []
    db = build_database(bolt.mesh, Calibration(), DatabaseConfig(symmetry=bolt.symmetry), part_name=bolt.name,
                        check=plans.append)
    return db.save(tmp_path_factory.mktemp("db5") / "bolt5.npz"), plans[0]


def _rewrite(source, target, change=None, drop=(), compressed=False):
    """Copy a database file's arrays, optionally changing the arrays or the header dict."""
    with np.load(source) as data:
        arrays = {name: data[name] for name in data.files if name not in drop}
    if change is not None:
        change(arrays)
    with open(target, "wb") as handle:
        (np.savez_compressed if compressed else np.savez)(handle, **arrays)
    return target


def _edit_header(edit):
    """A `_rewrite` change that edits the header dict in place."""
    def change(arrays):
        header = json.loads(str(arrays["header"]))
        edit(header)
        arrays["header"] = np.array(json.dumps(header))
    return change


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
        original = getattr(small_db.templates if name in TEMPLATE_ARRAYS else small_db, name)
        back = getattr(loaded.templates if name in TEMPLATE_ARRAYS else loaded, name)
        assert back.dtype == original.dtype, name
        assert back.shape == original.shape, name
        np.testing.assert_array_equal(back, original, err_msg=name)
    assert loaded.depth.dtype == np.float32 and loaded.mask.dtype == bool
    assert loaded.depth.shape == loaded.mask.shape == (72, 61, 61)
    np.testing.assert_array_equal(loaded.depth[:], small_db.depth[:])
    np.testing.assert_array_equal(loaded.mask[:], small_db.mask[:])


def test_round_trip_keeps_header_calibration_and_shape(small_db, saved):
    loaded = TemplateDatabase.load(saved)
    assert loaded.header == small_db.header
    assert set(loaded.header) == {"part", "mesh_sha256", "sampling", "step_choice", "symmetry", "mesh_symmetry",
                                  "occlusion", "margin_px", "template_mesh", "symmetry_reason"}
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


def test_saved_header_records_version_grid_step_and_checksum(saved):
    with np.load(saved) as data:
        header = json.loads(str(data["header"]))
        assert set(ARRAYS) | {"header"} == set(data.files)   # no view tree unless one was built
    assert header["format_version"] == FORMAT_VERSION == 2
    assert len(header["sha256"]) == 64
    assert header["calibration"] == Calibration().to_dict()
    assert header["template_shape"] == [61, 61]
    assert header["z_step_mm"] == Calibration().z_scale_mm


def test_heights_are_memory_mapped_and_read_on_demand(saved):
    loaded = TemplateDatabase.load(saved)
    assert isinstance(loaded.templates.heights, np.memmap)
    assert isinstance(loaded.templates.bits, np.memmap)
    depth = loaded.depth[5]                          # one template, expanded alone
    assert depth.shape == (61, 61) and depth.dtype == np.float32
    np.testing.assert_array_equal(loaded.depth[[5, 7]][0], depth)
    assert loaded.mask[5].sum() == loaded.template_areas[5]


# --------------------------------------------------------------------------- compact templates
@pytest.fixture(scope="module")
def rendered():
    """Raw rendered templates of the bolt (not a surface of revolution) at a few SO(3) rotations."""
    bolt = bundled_bolt()
    rotations = so3_rotations(40.0)
    radius = float(np.linalg.norm(bolt.mesh.vertices, axis=1).max())
    return rotations, render_templates(bolt.mesh, rotations, TemplateGrid.for_part(radius, Calibration()))


def test_compact_store_round_trips_within_half_a_z_step(rendered, tmp_path):
    rotations, raw = rendered
    calibration = Calibration()
    k = len(rotations)
    origin_px = np.tile([30.0, 30.0], (k, 1))
    bolt = bundled_bolt()
    db = TemplateDatabase.from_dense(rotations, raw.depth, raw.mask, origin_px, raw.origin_z,
                                     bolt.mesh.vertices, bolt.mesh.faces, calibration,
                                     {"part": "bolt", "mesh_sha256": "x", "sampling": {"kind": "so3", "step_deg": 40},
                                      "symmetry": {"axis": [0.0, 0.0, 1.0], "order": 1}})
    loaded = TemplateDatabase.load(db.save(tmp_path / "raw.npz"))
    depth, mask = loaded.depth[:], loaded.mask[:]
    np.testing.assert_array_equal(mask, raw.mask)                       # masks exactly
    error = np.abs(depth - raw.depth)[raw.mask]
    assert error.max() <= calibration.z_scale_mm / 2 + 1e-5             # heights within half a z step
    assert error.max() > 0                                              # (they were rounded)
    assert np.all(depth[~mask] == 0)
    np.testing.assert_array_equal(loaded.rotations, rotations)          # the rest exactly
    np.testing.assert_array_equal(loaded.origin_px, origin_px)
    np.testing.assert_array_equal(loaded.origin_z, raw.origin_z)
    np.testing.assert_array_equal(loaded.template_areas, raw.mask.sum(axis=(1, 2)))


def test_each_template_is_cropped_to_its_own_footprint(rendered):
    _, raw = rendered
    compact = CompactTemplates.from_dense(raw.depth, raw.mask, 0.01)
    for k in range(len(raw.mask)):
        (top, left), depth, mask = compact.cropped(k)
        rows, cols = np.nonzero(raw.mask[k])
        assert (top, left) == (rows.min(), cols.min())
        assert mask.shape == (np.ptp(rows) + 1, np.ptp(cols) + 1)
        np.testing.assert_array_equal(mask, raw.mask[k][top:top + mask.shape[0], left:left + mask.shape[1]])
    dense_bytes = raw.depth.nbytes + raw.mask.nbytes
    assert compact.nbytes < dense_bytes / 4      # a bolt fills a fraction of its 61 x 61 square
    assert compact.heights.dtype == np.uint16


def test_an_empty_template_round_trips():
    depth = np.zeros((2, 5, 7), np.float32)
    mask = np.zeros((2, 5, 7), bool)
    mask[1, 2, 3], depth[1, 2, 3] = True, 1.234
    compact = CompactTemplates.from_dense(depth, mask, 0.01)
    back_depth, back_mask = compact.dense(slice(None))
    np.testing.assert_array_equal(back_mask, mask)
    assert back_depth[1, 2, 3] == pytest.approx(1.23, abs=1e-6) and not back_depth[0].any()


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
def test_tampered_heights_are_refused_by_the_checksum(saved, tmp_path):
    def tamper(arrays):
        heights = arrays["heights"].copy()
        heights[100] += 1
        arrays["heights"] = heights

    path = _rewrite(saved, tmp_path / "tampered.npz", tamper)
    with pytest.raises(DatabaseError, match="checksum") as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("edit", [
    lambda header: header.update(symmetry={"axis": [1.0, 0.0, 0.0], "order": 0}),
    lambda header: header["sampling"].update(step_deg=10.0),
    lambda header: header.update(z_step_mm=0.02),
    lambda header: header["calibration"].update(x_resolution_mm=0.25),
], ids=["symmetry", "step", "z_step", "calibration"])
def test_header_edited_by_hand_is_refused_by_the_checksum(saved, tmp_path, edit):
    path = _rewrite(saved, tmp_path / "edited.npz", _edit_header(edit))
    with pytest.raises(DatabaseError, match="checksum") as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value) and "header" in str(info.value)


@pytest.mark.parametrize("key", ["calibration", "symmetry", "sampling", "part", "mesh_sha256", "template_shape",
                                 "z_step_mm", "sha256"])
def test_header_lacking_a_key_is_refused_naming_it(saved, tmp_path, key):
    path = _rewrite(saved, tmp_path / f"no_{key}.npz", _edit_header(lambda header: header.pop(key)))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    message = str(info.value)
    assert repr(key) in message and str(path) in message and "lacks" in message


def test_symmetry_lacking_its_axis_is_refused_naming_it(saved, tmp_path):
    path = _rewrite(saved, tmp_path / "no_axis.npz", _edit_header(lambda header: header["symmetry"].pop("axis")))
    with pytest.raises(DatabaseError, match="'symmetry'") as info:
        TemplateDatabase.load(path)
    assert str(path) in str(info.value)


def test_unchanged_rewrite_still_loads_even_compressed(saved, tmp_path):
    # the checksum is over the header's content and the arrays, not the file's bytes
    for compressed in (False, True):
        path = _rewrite(saved, tmp_path / f"copy{compressed}.npz", compressed=compressed)
        loaded = TemplateDatabase.load(path)
        assert len(loaded) == 72
        assert isinstance(loaded.templates.heights, np.memmap) != compressed   # deflated members are read


def test_older_format_version_is_refused_asking_for_a_rebuild(saved, tmp_path):
    path = _rewrite(saved, tmp_path / "old.npz", _edit_header(lambda header: header.update(format_version=1)))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    message = str(info.value)
    assert "version 1" in message and "rebuild" in message and str(path) in message


def test_version_one_file_of_dense_templates_is_refused_asking_for_a_rebuild(tmp_path):
    path = tmp_path / "v1.npz"
    header = {"format_version": 1, "arrays_sha256": "0" * 64}
    with open(path, "wb") as handle:
        np.savez_compressed(handle, header=np.array(json.dumps(header)), depth=np.zeros((2, 3, 3), np.float32),
                            mask=np.zeros((2, 3, 3), bool))
    with pytest.raises(DatabaseError, match="rebuild it with binpick build-db") as info:
        TemplateDatabase.load(path)
    assert "version 1" in str(info.value)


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


@pytest.mark.parametrize("array", ["origin_z", "heights", "boxes", "mesh_faces"])
def test_file_lacking_an_array_is_refused_naming_it(saved, tmp_path, array):
    path = _rewrite(saved, tmp_path / f"no_{array}.npz", drop=(array,))
    with pytest.raises(DatabaseError) as info:
        TemplateDatabase.load(path)
    assert repr(array) in str(info.value) and str(path) in str(info.value)


# --------------------------------------------------------------------------- the thesis's database
def test_default_bolt_database_is_the_thesis_grid_of_2592_templates(bolt5):
    path, plan = bolt5
    db = TemplateDatabase.load(path)
    assert len(db) == 2592 == plan.templates and not plan.problems()
    assert db.depth.shape == (2592, 61, 61) and db.mask.shape == (2592, 61, 61)
    assert db.header["sampling"] == {"kind": "grid", "step_deg": 5}
    assert "thesis" in db.header["step_choice"]
    assert (db.template_areas > 0).all()  # every template shows the part
    assert path.stat().st_size < 7.0 * 2**20   # no larger than the dense format's 7.0 MiB
    assert plan.file_bytes == pytest.approx(path.stat().st_size, rel=0.25)   # the plan's estimate
