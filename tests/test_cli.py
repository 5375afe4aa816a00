"""The binpick command: simulate, show, locate, evaluate and demo, and their handling of bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from registration.cli import main
from scanner.scene import load_ground_truth

from helpers import simulated_workspace

SUBCOMMANDS = ["simulate", "show", "build-db", "show-db", "locate", "evaluate", "demo"]


@pytest.fixture
def runner():
    return CliRunner()


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Two simulated scans, a corrupt one, and a 10-degree database."""
    return simulated_workspace(tmp_path_factory.mktemp("cli"), count=2, parts=6, seed=4)


def one_line_error(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("binpick: error:"), result.stderr
    assert "Traceback" not in result.output
    return lines[0]


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_subcommand_has_help(runner, command):
    result = runner.invoke(main, [command, "--help"])
    assert result.exit_code == 0 and "Usage:" in result.output


def test_simulate_writes_scan_calibration_and_ground_truth(workspace):
    scans = sorted((workspace / "scans").glob("*.png"))
    assert [p.name for p in scans] == ["pile0000.png", "pile0001.png"]
    truth = load_ground_truth(scans[0])
    assert len(truth["instances"]) == 6 and (workspace / "scans" / "pile0000.json").exists()


def test_simulate_sequence_writes_one_scan_per_part(runner, tmp_path):
    result = runner.invoke(main, ["simulate", "-o", str(tmp_path), "--sequence", "--parts", "3", "--bin-walls",
                                  "--camera-side", "-y", "--angle", "25"])
    assert result.exit_code == 0, result.output
    truths = [load_ground_truth(p) for p in sorted(tmp_path.glob("*.png"))]
    assert [len(t["instances"]) for t in truths] == [3, 2, 1]
    assert truths[0]["bin_walls"] and truths[0]["sensor"]["camera_side"] == -1


def test_show_writes_a_picture(runner, workspace, tmp_path):
    out = tmp_path / "view.png"
    result = runner.invoke(main, ["show", str(workspace / "scans" / "pile0000.png"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 300 and image.shape[2] == 3


def test_locate_writes_one_line_per_scan_and_reports_bad_files(runner, workspace, tmp_path):
    scans = workspace / "scans"
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    out, overlays = tmp_path / "results.jsonl", tmp_path / "overlays"
    result = runner.invoke(main, ["locate", str(scans), str(bad), "--db", str(workspace / "db.npz"),
                                  "-o", str(out), "--overlay", str(overlays)])
    assert result.exit_code == 1  # one scan failed: its line says why, the batch went on
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["status"] for r in records] == ["ok", "ok", "error"]
    assert "bad.png" in records[2]["error"] and "cannot decode" in records[2]["error"]
    pick = records[0]["picks"][0]
    assert set(pick) >= {"pose", "rough_pose", "ncc", "fitness", "rmse_mm", "confidence", "template", "xyz_mm",
                         "quaternion_wxyz", "kuka_abc_deg"}
    assert set(records[0]["timing_ms"]) == {"segment", "ncc", "icp", "total"}
    truth = load_ground_truth(scans / "pile0000.png")
    origins = np.array([np.asarray(r["pose"])[:3, 3] for r in truth["instances"]])
    assert np.min(np.linalg.norm(origins - pick["xyz_mm"], axis=1)) < 0.5
    assert sorted(p.name for p in overlays.iterdir()) == ["pile0000.overlay.png", "pile0001.overlay.png"]


def test_evaluate_scores_the_results(runner, workspace, tmp_path):
    out = tmp_path / "results.jsonl"
    assert runner.invoke(main, ["locate", str(workspace / "scans"), "--db", str(workspace / "db.npz"),
                                "-o", str(out)]).exit_code == 0
    result = runner.invoke(main, ["evaluate", str(out), "--gt", str(workspace / "scans")])
    assert result.exit_code == 0, result.output
    assert "pile0000.png" in result.output and "success" in result.output
    summary = json.loads(out.with_suffix(".summary.json").read_text())["summary"]
    assert summary["scans"] == 2 and summary["false_pick_rate"] == 0.0


def test_demo_runs_the_main_job(runner, tmp_path, monkeypatch):
    monkeypatch.setenv("BINPICK_CACHE", str(tmp_path / "cache"))
    result = runner.invoke(main, ["demo", "--out", str(tmp_path / "demo")])
    assert result.exit_code == 0, result.output
    assert "pick xyz" in result.output and "ground truth" in result.output
    assert (tmp_path / "demo" / "demo.overlay.png").exists()
    picks = json.loads((tmp_path / "demo" / "demo.results.json").read_text())["picks"]
    assert picks and 0 < picks[0]["confidence"] <= 1
    again = runner.invoke(main, ["demo", "--out", str(tmp_path / "demo")])
    assert "reused from cache" in again.output


@pytest.mark.parametrize("args, message", [
    (["show", "nowhere.png"], "nowhere.png: file not found"),
    (["locate", "nowhere.png", "--db", "nowhere.npz", "-o", "x.jsonl"], "nowhere.npz: database file not found"),
    (["simulate", "-o", "out", "--calibration", "nowhere.json"], "nowhere.json: calibration file not found"),
    (["simulate", "-o", "out", "--parts", "2", "--standing", "5"], "standing"),
    (["build-db", "-o", "db.npz", "--symmetry", "sideways"], "--symmetry"),
    (["locate", "x.png", "--db", "db.npz", "-o", "r.jsonl", "--roi", "1,2,3"], "--roi"),
    (["nosuchcommand"], "No such command"),
])
def test_bad_input_is_one_line(runner, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    if "db.npz" in args:  # a real database, so that the option, not the file, is what is wrong
        assert runner.invoke(main, ["build-db", "-o", "db.npz", "--step", "45"]).exit_code == 0
    assert message in one_line_error(runner.invoke(main, args))


def test_locate_with_a_database_for_another_pitch_names_both(runner, workspace, tmp_path):
    fine = tmp_path / "fine.json"
    fine.write_text(json.dumps({"pulses_per_mm": 86.916, "profile_distance_mm": 0.25, "number_of_profiles": 200,
                                "x_resolution_mm": 0.5, "width_px": 200, "z_scale_mm": 0.01, "z_offset_mm": 0.0}))
    out = tmp_path / "r.jsonl"
    result = runner.invoke(main, ["locate", str(workspace / "scans" / "pile0000.png"), "--db",
                                  str(workspace / "db.npz"), "--calibration", str(fine), "-o", str(out)])
    assert result.exit_code == 1
    record = json.loads(out.read_text())
    assert record["status"] == "error" and "0.5 mm" in record["error"] and "0.25 mm" in record["error"]
