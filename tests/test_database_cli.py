"""`binpick build-db` and `binpick show-db`: databases from the command line, one-line errors on bad input."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from database.store import TemplateDatabase
from registration.cli import main
from scanner.calibration import Calibration
from scanner.parts import bundled_bolt

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def runner():
    return CliRunner()


@pytest.fixture(scope="module")
def bolt_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "bolt.npz"
    result = CliRunner().invoke(main, ["build-db", "-o", str(path), "--step", "30"])
    assert result.exit_code == 0, result.output
    return path, result


@pytest.fixture
def box_stl(tmp_path):
    path = tmp_path / "box.stl"
    trimesh.creation.box((10.0, 20.0, 30.0)).export(path, file_type="stl")
    return path


def _bad_input(result, *fragments):
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("binpick: error:"), lines[0]
    assert "Traceback" not in result.output and "Traceback" not in result.stderr
    assert isinstance(result.exception, SystemExit)
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------- build-db
def test_build_db_of_the_bundled_bolt(bolt_db):
    path, result = bolt_db
    assert path.is_file()
    assert "72 templates" in result.stdout and "grid" in result.stdout
    db = TemplateDatabase.load(path)
    assert len(db) == 72                       # 12 x 6 at 30 degrees
    assert db.header["sampling"] == {"kind": "grid", "step_deg": 30.0}
    assert db.symmetry.continuous
    np.testing.assert_allclose(db.symmetry.axis, [0, 0, 1])
    assert db.header["part"] == bundled_bolt().name
    assert db.calibration == Calibration()
    assert db.header["occlusion"] is None
    np.testing.assert_array_equal(db.mesh_vertices, bundled_bolt().mesh.vertices)


def test_build_db_of_a_box_stl_with_so3_and_four_fold_symmetry(runner, box_stl, tmp_path):
    out = tmp_path / "box.npz"
    result = runner.invoke(main, ["build-db", str(box_stl), "-o", str(out), "--step", "45",
                                  "--sampling", "so3", "--symmetry", "4"])
    assert result.exit_code == 0, result.output
    db = TemplateDatabase.load(out)
    assert db.header["sampling"] == {"kind": "so3", "step_deg": 45.0}
    assert db.symmetry.order == 4 and not db.symmetry.continuous
    np.testing.assert_allclose(db.symmetry.axis, [0, 0, 1])
    from database.sampling import sphere_directions
    assert len(db) == len(sphere_directions(45)) * 2  # turns 0 and 45 over 90 degrees
    assert db.header["part"] == "box"


def test_build_db_with_calibration_occlusion_and_axis(runner, box_stl, tmp_path):
    calibration = Calibration(profile_distance_mm=0.25)
    cal_path = calibration.save(tmp_path / "cal.json")
    out = tmp_path / "box_occ.npz"
    result = runner.invoke(main, ["build-db", str(box_stl), "-o", str(out), "--step", "45", "--symmetry", "axial",
                                  "--axis", "1,0,0", "--occlusion", "--camera-side", "-y",
                                  "--calibration", str(cal_path)])
    assert result.exit_code == 0, result.output
    db = TemplateDatabase.load(out)
    assert db.calibration == calibration
    assert db.symmetry.continuous
    np.testing.assert_allclose(db.symmetry.axis, [1, 0, 0])
    assert db.header["sampling"]["kind"] == "so3"  # auto: the grid only for parts symmetric about z
    assert db.header["occlusion"] == {"triangulation_angle_deg": 30.0, "camera_side": -1}
    radius = float(np.linalg.norm([5.0, 10.0, 15.0]))  # the box's corner
    rows, cols = db.template_shape
    assert (rows, cols) == (2 * (math.ceil(radius / 0.25) + 2) + 1, 2 * (math.ceil(radius / 0.5) + 2) + 1)


# --------------------------------------------------------------------------- show-db
def test_show_db_writes_a_png_montage(runner, bolt_db, tmp_path):
    path, _ = bolt_db
    out = tmp_path / "out.png"
    result = runner.invoke(main, ["show-db", str(path), "-o", str(out), "--count", "9"])
    assert result.exit_code == 0, result.output
    assert str(out) in result.stdout
    assert out.read_bytes()[:8] == PNG_SIGNATURE
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 100 and image.shape[0] > 100
    assert image.std() > 5  # not a blank picture


def test_show_db_default_output_beside_the_database(runner, bolt_db, tmp_path):
    path, _ = bolt_db
    copy = tmp_path / "copy.npz"
    copy.write_bytes(path.read_bytes())
    result = runner.invoke(main, ["show-db", str(copy), "--count", "4"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "copy.montage.png").read_bytes()[:8] == PNG_SIGNATURE


# --------------------------------------------------------------------------- bad input
def test_missing_model_file(runner, tmp_path):
    model = tmp_path / "missing.stl"
    _bad_input(runner.invoke(main, ["build-db", str(model), "-o", str(tmp_path / "x.npz")]),
               str(model), "not found")
    assert not (tmp_path / "x.npz").exists()


def test_empty_stl(runner, tmp_path):
    model = tmp_path / "empty.stl"
    model.write_bytes(b"")
    _bad_input(runner.invoke(main, ["build-db", str(model), "-o", str(tmp_path / "x.npz")]), str(model), "empty")


@pytest.mark.parametrize("symmetry", ["foo", "0", "-2", "2.5"])
def test_bad_symmetry(runner, tmp_path, symmetry):
    _bad_input(runner.invoke(main, ["build-db", "-o", str(tmp_path / "x.npz"), "--symmetry", symmetry]),
               "--symmetry")


@pytest.mark.parametrize("axis", ["1,2", "0,0,0", "a,b,c", "1,2,3,4"])
def test_bad_axis(runner, tmp_path, axis):
    _bad_input(runner.invoke(main, ["build-db", "-o", str(tmp_path / "x.npz"), "--axis", axis]), "--axis")


def test_missing_calibration_file(runner, tmp_path):
    cal = tmp_path / "nope.json"
    _bad_input(runner.invoke(main, ["build-db", "-o", str(tmp_path / "x.npz"), "--calibration", str(cal)]),
               str(cal), "not found")


def test_malformed_calibration_file(runner, tmp_path):
    cal = tmp_path / "bad.json"
    cal.write_text(json.dumps({"pulses_per_mm": -1}))
    _bad_input(runner.invoke(main, ["build-db", "-o", str(tmp_path / "x.npz"), "--calibration", str(cal)]),
               str(cal))


def test_step_out_of_range_exits_2_with_the_error(runner, tmp_path):
    result = runner.invoke(main, ["build-db", "-o", str(tmp_path / "x.npz"), "--step", "100"])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines()[-1] == (
        "binpick: error: Invalid value for '--step': 100.0 is not in the range 0<x<=90. (see binpick build-db --help)")
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.npz").exists()


def test_step_out_of_range_is_a_one_line_error(runner, tmp_path):
    _bad_input(runner.invoke(main, ["build-db", "-o", str(tmp_path / "x.npz"), "--step", "100"]), "100")


def test_show_db_on_a_garbage_file(runner, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_text("this is not a database\n" * 10)
    _bad_input(runner.invoke(main, ["show-db", str(garbage), "-o", str(tmp_path / "g.png")]), str(garbage))
    assert not (tmp_path / "g.png").exists()


def test_show_db_on_a_missing_file(runner, tmp_path):
    _bad_input(runner.invoke(main, ["show-db", str(tmp_path / "none.npz")]), "not found")


@pytest.mark.parametrize("command", ["build-db", "show-db"])
def test_help(runner, command):
    result = runner.invoke(main, [command, "--help"])
    assert result.exit_code == 0
    assert result.stdout.startswith("Usage:")
    assert "--out" in result.stdout
