"""Fault injection (issue 10): nothing a user gives binpick destroys data, stops a batch, or changes the answer.

Each test is one case of the issue, seeded and small, and fails without its fix. The
larger table of bad inputs is `benchmarks/faults.py`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from registration.cli import main
from scanner.calibration import Calibration, CalibrationError
from scanner.files import JsonLinesWriter, OutputError, read_json_lines
from scanner.io import read_scan, write_scan
from scanner.scan import Scan, ScanError
from scanner.scene import GroundTruthError, load_ground_truth

PYTHON = sys.executable
# Per-process timeout of the subprocess tests: a hang fails the test instead of the suite.
SUBPROCESS_TIMEOUT_S = 120


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Two small simulated scans (seeds 5 and 6, 15 bolts), and a 10-degree bolt database."""
    folder = tmp_path_factory.mktemp("faults")
    runner = CliRunner()
    result = runner.invoke(main, ["simulate", "-o", str(folder / "scans"), "--count", "2", "--seed", "5"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(main, ["build-db", "-o", str(folder / "db.npz"), "--step", "10"])
    assert result.exit_code == 0, result.output
    return folder


@pytest.fixture
def runner():
    return CliRunner()


@pytest.fixture(scope="module")
def located(work):
    """``binpick locate`` of the first scan, once: a results file to evaluate (copy it before changing it)."""
    path = work / "located.jsonl"
    result = CliRunner().invoke(main, ["locate", str(work / "scans" / "pile0000.png"), "--db", str(work / "db.npz"),
                                       "-o", str(path)])
    assert result.exit_code == 0, result.output
    return path


@contextmanager
def deadline(seconds: int):
    """Fail instead of hanging: SIGALRM interrupts a blocked open() and raises."""
    def expired(signum, frame):
        raise TimeoutError(f"still blocked after {seconds} s")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def one_line_error(result, *fragments) -> str:
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.strip().splitlines() if "scan/s]" not in line]  # a progress bar is no error
    assert len(lines) == 1 and lines[0].startswith("binpick: error:"), result.stderr
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def records(path: Path) -> list[dict]:
    text = path.read_text()
    assert text.endswith("\n") or not text, "a partial last line"
    return [json.loads(line) for line in text.splitlines()]


def run(code: str, *args, env=None, timeout=SUBPROCESS_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-c", textwrap.dedent(code), *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=timeout)


# --------------------------------------------------------------------------- data lost
@pytest.mark.parametrize("target", ["scans/pile0000.png", "db.npz", "scans/pile0000.json"])
def test_locate_refuses_an_input_as_its_output(runner, work, target):
    victim = work / target
    before = victim.read_bytes()
    result = runner.invoke(main, ["locate", str(work / "scans" / "pile0000.png"), "--db", str(work / "db.npz"),
                                  "-o", str(victim)])
    one_line_error(result, str(victim), "the output is also an input")
    assert victim.read_bytes() == before


def test_evaluate_show_and_build_db_refuse_an_input_as_their_output(runner, work, located, tmp_path):
    results = Path(shutil.copy(located, tmp_path / "r.jsonl"))
    before = results.read_bytes()
    one_line_error(runner.invoke(main, ["evaluate", str(results), "--gt", str(work / "scans"),
                                        "--summary", str(results)]), "the output is also an input")
    assert results.read_bytes() == before
    scan = work / "scans" / "pile0000.png"
    before = scan.read_bytes()
    one_line_error(runner.invoke(main, ["show", str(scan), "-o", str(scan)]), "the output is also an input")
    assert scan.read_bytes() == before
    part = tmp_path / "part.stl"
    trimesh.creation.box((10.0, 20.0, 5.0)).export(part)
    before = part.read_bytes()
    one_line_error(runner.invoke(main, ["build-db", str(part), "-o", str(part)]), "the output is also an input")
    assert part.read_bytes() == before


def test_simulate_into_a_folder_of_earlier_scans_needs_force(runner, tmp_path):
    out = tmp_path / "scans"
    assert runner.invoke(main, ["simulate", "-o", str(out), "--parts", "3", "--seed", "1"]).exit_code == 0
    before = (out / "pile0000.png").read_bytes()
    one_line_error(runner.invoke(main, ["simulate", "-o", str(out), "--parts", "3", "--seed", "2"]),
                   "holds", "--force")
    assert (out / "pile0000.png").read_bytes() == before
    calibration = out / "pile0000.json"
    one_line_error(runner.invoke(main, ["simulate", "-o", str(out), "--parts", "3", "--force",
                                        "--calibration", str(calibration)]), "the output is also an input")
    assert runner.invoke(main, ["simulate", "-o", str(out), "--parts", "3", "--seed", "2", "--force"]).exit_code == 0
    assert load_ground_truth(out / "pile0000.gt.json")["seed"] == 2


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_device_is_one_line_naming_it(runner, work):
    result = runner.invoke(main, ["locate", str(work / "scans" / "pile0000.png"), "--db", str(work / "db.npz"),
                                  "-o", "/dev/full"])
    one_line_error(result, "/dev/full", "No space left on device")


def test_an_output_under_a_file_names_the_file(runner, work, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = runner.invoke(main, ["locate", str(work / "scans" / "pile0000.png"), "--db", str(work / "db.npz"),
                                  "-o", str(blocker / "r.jsonl")])
    one_line_error(result, f"{blocker} is a file, not a folder")


def test_a_disk_that_fills_mid_batch_keeps_the_whole_lines_before(work, tmp_path):
    """A file-size limit (RLIMIT_FSIZE) makes the kernel refuse a write half way, as a full disk does."""
    out = tmp_path / "r.jsonl"
    scans = [work / "scans" / "pile0000.png", work / "scans" / "pile0001.png"]
    code = """
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), resource.RLIM_INFINITY))
        from registration.cli import main
        main(sys.argv[2:])
    """
    one_record = 1500  # a record with one pick is about 1.2 KB: the limit falls inside the second
    done = run(code, one_record, "locate", *scans, "--db", work / "db.npz", "-o", out)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith(f"binpick: error: {out}: cannot write")
    kept = records(out)
    assert len(kept) == 1 and kept[0]["scan"] == str(scans[0]) and kept[0]["status"] == "ok"


def test_two_runs_writing_one_results_file_do_not_interleave(tmp_path):
    out = tmp_path / "r.jsonl"
    with JsonLinesWriter(out) as first:
        first.write({"scan": "a", "n": 1})
        with pytest.raises(OutputError, match="another binpick run is writing this file"):
            JsonLinesWriter(out)
        first.write({"scan": "a", "n": 2})
    assert [r["n"] for r in records(out)] == [1, 2]


def test_a_cut_off_last_line_is_skipped_and_reported(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text('{"scan": "a", "status": "ok"}\n{"scan": "b", "sta')
    found, warning = read_json_lines(path)
    assert [r["scan"] for r in found] == ["a"]
    assert "line 2 is cut off" in warning


def test_a_failed_overlay_is_a_warning_beside_the_record(runner, work, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = tmp_path / "r.jsonl"
    result = runner.invoke(main, ["locate", str(work / "scans" / "pile0000.png"), "--db", str(work / "db.npz"),
                                  "-o", str(out), "--overlay", str(blocker / "pictures")])
    assert result.exit_code == 0, result.output
    (record,) = records(out)
    assert record["status"] == "ok" and record["picks"]
    assert "overlay not written" in record["warnings"][0] and str(blocker) in record["warnings"][0]


def test_every_writer_renames_a_temporary_into_place(tmp_path, monkeypatch):
    from registration.evaluate import EvaluationReport, write_summary
    from scanner.show import save_height_picture

    renamed = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (renamed.append(Path(b).name), real_replace(a, b)))
    calibration = Calibration().with_shape((20, 30))
    heights = np.random.default_rng(0).uniform(1, 20, calibration.shape)
    scan = Scan(heights, calibration)
    for suffix in (".png", ".tif", ".csv", ".npy", ".ply"):
        write_scan(scan, tmp_path / f"s{suffix}")
    calibration.save(tmp_path / "c.json")
    write_summary(EvaluationReport([]), tmp_path / "summary.json")
    save_height_picture(heights, calibration, tmp_path / "view.png")
    expected = {"s.png", "s.tif", "s.csv", "s.npy", "s.ply", "s.json", "c.json", "summary.json", "view.png"}
    assert expected <= set(renamed)


def test_a_write_that_fails_half_way_leaves_the_old_scan(tmp_path, monkeypatch):
    calibration = Calibration().with_shape((20, 30))
    old = Scan(np.full(calibration.shape, 5.0), calibration)
    path = write_scan(old, tmp_path / "s.csv", write_calibration=False)
    before = path.read_bytes()

    def half_then_fail(handle, *args, **kwargs):
        handle.write(b"1.0,2.0")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(np, "savetxt", half_then_fail)
    with pytest.raises(OutputError, match="No space left on device"):
        write_scan(Scan(np.full(calibration.shape, 7.0), calibration), path, write_calibration=False)
    assert path.read_bytes() == before


# --------------------------------------------------------------------------- silent wrong answers
@pytest.fixture(scope="module")
def cloud(work):
    """A binary PLY of the first scan, with its calibration beside it."""
    folder = work / "clouds"
    path = write_scan(read_scan(work / "scans" / "pile0000.png"), folder / "pile.ply")
    return path


def test_a_binary_ply_cut_in_half_is_refused(cloud, tmp_path):
    half = tmp_path / "half.ply"
    data = cloud.read_bytes()
    half.write_bytes(data[: len(data) // 2])
    (tmp_path / "half.json").write_bytes(cloud.with_suffix(".json").read_bytes())
    with pytest.raises(ScanError, match=r"half\.ply: the point cloud is truncated"):
        read_scan(half)


def test_a_ply_with_a_garbage_body_or_nan_values_is_refused(cloud, tmp_path):
    data = cloud.read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")]
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(header + np.random.default_rng(0).bytes(len(data) - len(header)))
    with pytest.raises(ScanError, match=r"garbage\.ply: "):
        read_scan(garbage, read_scan(cloud).calibration)
    body = np.frombuffer(data[len(header):], dtype="<f8").copy().reshape(-1, 6)
    body[::3, 2] = np.nan
    nan = tmp_path / "nan.ply"
    nan.write_bytes(header + body.tobytes())
    with pytest.raises(ScanError, match=r"nan\.ply: \d+ of the \d+ points have non-finite coordinates"):
        read_scan(nan, read_scan(cloud).calibration)


def test_an_ascii_ply_with_text_for_numbers_is_refused(tmp_path):
    """Open3D hands back uninitialized memory for it: once a 1 x 1 scan of a random height."""
    path = tmp_path / "text.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\nthis is not\na point cloud\n")
    with pytest.raises(ScanError, match=r"text\.ply: the point cloud's rows are not numbers"):
        read_scan(path)
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n1 2 3\n")
    with pytest.raises(ScanError, match=r"text\.ply: the point cloud is truncated: .* 3 points, the file has 1"):
        read_scan(path)


def test_an_infinite_height_is_refused(tmp_path):
    path = tmp_path / "inf.csv"
    path.write_text("1,2,inf\n4,nan,6\n")
    with pytest.raises(ScanError, match=r"inf\.csv: 1 height\(s\) are infinite"):
        read_scan(path)


@pytest.mark.parametrize("args", [
    ["build-db", "--occlusion", "--angle", "nan"], ["build-db", "--occlusion", "--angle", "0"],
    ["build-db", "--occlusion", "--angle", "90"], ["build-db", "--occlusion", "--angle=-10"],
    ["build-db", "--occlusion", "--angle", "200"], ["build-db", "--step", "nan"], ["build-db", "--scale", "inf"],
    ["build-db", "--axis", "0,nan,1"], ["simulate", "--angle", "nan"], ["simulate", "--noise", "nan"],
    ["simulate", "--seed=-1"], ["locate", "x.png", "--db", "db.npz", "--camera-angle", "nan", "--camera-side", "+y"],
    ["locate", "x.png", "--db", "db.npz", "--camera-angle", "95", "--camera-side", "+y"],
    ["locate", "x.png", "--db", "db.npz", "--roi", "0,0,inf,10"],
    ["evaluate", "r.jsonl", "--gt", ".", "--confident", "nan"],
])
def test_every_numeric_option_is_checked_where_it_is_parsed(runner, tmp_path, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "r.jsonl").write_text("")
    out = ["-o", str(tmp_path / ("out" if args[0] == "simulate" else "out.file"))]
    option = next(a for a in args if a.startswith("--") and a not in ("--occlusion", "--db", "--gt",
                                                                      "--camera-side")).split("=")[0]
    one_line_error(runner.invoke(main, args + ([] if args[0] == "evaluate" else out)), option)
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.file").exists()


def test_evaluate_refuses_the_ground_truth_of_another_scene_with_the_same_name(runner, work, located, tmp_path):
    results = Path(shutil.copy(located, tmp_path / "r.jsonl"))
    other = tmp_path / "other"
    assert runner.invoke(main, ["simulate", "-o", str(other), "--parts", "4", "--seed", "9"]).exit_code == 0
    one_line_error(runner.invoke(main, ["evaluate", str(results), "--gt", str(other)]),
                   "pile0000.png", "other than the one of the scene")
    assert runner.invoke(main, ["evaluate", str(results), "--gt", str(work / "scans"),
                                "--summary", str(tmp_path / "s.json")]).exit_code == 0


def test_old_results_without_the_scan_identity_are_still_read(runner, work, located, tmp_path):
    results = tmp_path / "r.jsonl"
    (record,) = records(located)
    del record["scan_sha256"], record["scan_bytes"]
    results.write_text(json.dumps(record) + "\n")
    assert runner.invoke(main, ["evaluate", str(results), "--gt", str(work / "scans")]).exit_code == 0


# --------------------------------------------------------------------------- a batch stopped
def png_header_only(width: int, height: int) -> bytes:
    """A 16-bit greyscale PNG's signature and IHDR chunk, and a little of nothing after."""
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + bytes(64)


def test_a_png_header_of_15000_by_15000_is_refused_from_the_header_alone(tmp_path, monkeypatch):
    import cv2

    path = tmp_path / "huge.png"
    path.write_bytes(png_header_only(15000, 15000))
    Calibration().save(tmp_path / "huge.json")

    def no_decoding(*args, **kwargs):
        raise AssertionError("the image was decoded")
    monkeypatch.setattr(cv2, "imdecode", no_decoding)
    with pytest.raises(CalibrationError, match=r"huge\.png: image width 15000 px disagrees"):
        read_scan(path)


def test_a_point_far_off_is_refused_before_the_grid_is_allocated(tmp_path):
    import open3d as o3d

    path = tmp_path / "far.ply"
    points = np.array([[1.0, 1.0, 5.0], [2.0, 1.0, 5.0], [50000.0, 50000.0, 5.0]])
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    with pytest.raises(ScanError, match=r"far\.ply: the cloud reaches x = 50000.*more than the \d+ binpick reads"):
        read_scan(path)


def test_a_part_one_metre_off_its_origin_is_refused(runner, tmp_path):
    part = tmp_path / "far.stl"
    trimesh.creation.box((10.0, 20.0, 5.0)).apply_translation((1000.0, 0.0, 0.0)).export(part)
    one_line_error(runner.invoke(main, ["build-db", str(part), "-o", str(tmp_path / "db.npz")]),
                   str(part), "origin lies", "mm from the part")


def test_an_unreadable_scan_named_on_the_command_line_is_its_own_error_record(runner, work, tmp_path):
    unreadable = tmp_path / ("x" * 300) / "scan.png"   # the name is too long to look at (ENAMETOOLONG)
    out = tmp_path / "r.jsonl"
    result = runner.invoke(main, ["locate", str(unreadable), str(work / "scans" / "pile0000.png"),
                                  "--db", str(work / "db.npz"), "-o", str(out)])
    assert result.exit_code == 1, result.output
    first, second = records(out)
    assert first["status"] == "error" and "File name too long" in first["error"]
    assert second["status"] == "ok"


def test_a_folder_that_cannot_be_listed_is_its_own_error_record(runner, work, tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    real_iterdir = Path.iterdir

    def iterdir(self):
        if self == locked:
            raise PermissionError(13, "Permission denied", str(self))  # as chmod 000 does, but for root
        return real_iterdir(self)
    monkeypatch.setattr(Path, "iterdir", iterdir)
    out = tmp_path / "r.jsonl"
    result = runner.invoke(main, ["locate", str(locked), str(work / "scans" / "pile0000.png"),
                                  "--db", str(work / "db.npz"), "-o", str(out)])
    assert result.exit_code == 1, result.output
    first, second = records(out)
    assert first["error"] == f"{locked}: cannot list the folder (Permission denied)"
    assert second["status"] == "ok"


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_as_calibration_or_scan_does_not_hang(runner, work, tmp_path):
    fifo, scan_fifo = tmp_path / "pipe.json", tmp_path / "pipe.png"
    os.mkfifo(fifo)
    os.mkfifo(scan_fifo)
    scan = work / "scans" / "pile0000.png"
    with deadline(30):
        with pytest.raises(CalibrationError, match="pipe.json: is a FIFO"):
            Calibration.load(fifo)
        with pytest.raises(ScanError, match="pipe.png: is a FIFO"):
            read_scan(scan_fifo, Calibration())
        one_line_error(runner.invoke(main, ["locate", str(scan), "--db", str(work / "db.npz"), "-o",
                                            str(tmp_path / "a.jsonl"), "--calibration", str(fifo)]),
                       "is a FIFO, not a regular file")


@pytest.mark.parametrize("fault, cause", [
    (MemoryError(), "out of memory while locating"),
    (OSError(5, "Input/output error"), "Input/output error"),
    (np.linalg.LinAlgError("Eigenvalues did not converge"), "locating failed: Eigenvalues did not converge"),
    (ValueError("cannot convert float NaN to integer"), "locating failed: cannot convert float NaN to integer"),
])
def test_a_fault_while_locating_one_scan_is_that_scans_record(work, tmp_path, fault, cause):
    from database.store import TemplateDatabase
    from registration.batch import locate_batch
    from registration.locate import Locator

    locator = Locator(TemplateDatabase.load(work / "db.npz"))
    real_locate = locator.locate
    calls = []

    def failing_first(scan):
        calls.append(scan.source)
        if len(calls) == 1:
            raise fault
        return real_locate(scan)
    locator.locate = failing_first
    scans = [work / "scans" / "pile0000.png", work / "scans" / "pile0001.png"]
    summary = locate_batch(scans, locator, tmp_path / "r.jsonl")
    first, second = records(tmp_path / "r.jsonl")
    assert first["status"] == "error" and first["error"].startswith(f"{scans[0]}: ") and cause in first["error"]
    assert second["status"] == "ok" and (summary.error, summary.ok) == (1, 1)


@pytest.mark.parametrize("content, message", [
    ("{}", "not a ground truth: missing key 'part'"),
    ('{"part": "M8x16"}', "missing key 'instances'"),
    ('{"part": "M8x16", "instances": [{"id": 0, "pickable": true}]}', "instance 0 has no 'pose'"),
    ('{"part": "M8x16", "instances": [{"id": 0, "pickable": true, "pose": [[1, 2]]}]}', "not a 4 x 4 matrix"),
    ("[1, 2]", "a ground truth is a JSON object"),
    ("{not json", "not valid JSON"),
])
def test_a_broken_ground_truth_is_a_named_error(runner, located, tmp_path, content, message):
    path = tmp_path / "pile0000.gt.json"
    path.write_text(content)
    with pytest.raises(GroundTruthError, match=message):
        load_ground_truth(path)
    one_line_error(runner.invoke(main, ["evaluate", str(located), "--gt", str(tmp_path),
                                        "--summary", str(tmp_path / "s.json")]), str(path), message)


# --------------------------------------------------------------------------- the same scan, the same answer
def test_refining_one_hypothesis_again_gives_the_same_pose(work):
    """The issue's five refinements of one hypothesis in one process: x = 22.5, 22.4999, 22.4998, 19.93, 22.5."""
    import open3d as o3d

    from database.store import TemplateDatabase
    from registration.locate import Locator
    from registration.refine import refine_pose
    from registration.segment import segment_topmost

    locator = Locator(TemplateDatabase.load(work / "db.npz"))
    scan = read_scan(work / "scans" / "pile0000.png")
    state = locator.prepare(scan)
    candidate = segment_topmost(
        state.heights, state.calibration, locator.config.segment, state.exclude, locator.config.spikes.max_spike_px)
    hypotheses = locator.rough(state, candidate.mask)
    o3d.utility.set_max_threads(0)  # Open3D's own default: every core
    for hypothesis in hypotheses:
        points = locator.source_points(state, hypothesis.pose)
        poses = [refine_pose(points, hypothesis.pose, locator.surface, locator.config.refine).pose for _ in range(5)]
        assert max(np.abs(p - poses[0]).max() for p in poses) <= 1e-9


def test_one_scan_gives_the_same_picks_across_processes_and_thread_counts(work):
    code = """
        import json, sys
        from database.store import TemplateDatabase
        from registration.locate import Locator
        from scanner.io import read_scan
        locator = Locator(TemplateDatabase.load(sys.argv[1]))
        scan = read_scan(sys.argv[2])
        print(json.dumps([[p.pose.tolist() for p in locator.locate(scan).picks]]))
    """
    processes = [subprocess.Popen([PYTHON, "-c", textwrap.dedent(code), str(work / "db.npz"),
                                   str(work / "scans" / "pile0000.png")], stdout=subprocess.PIPE, text=True,
                                  env={**os.environ, "OMP_NUM_THREADS": str(threads),
                                       "OPENBLAS_NUM_THREADS": str(threads)})
                 for threads in (1, 2)]
    runs = []
    for process in processes:
        out, _ = process.communicate(timeout=SUBPROCESS_TIMEOUT_S)
        assert process.returncode == 0
        runs += json.loads(out)
    assert all(len(r) == len(runs[0]) > 0 for r in runs)
    reference = np.array(runs[0])
    for other in runs[1:]:
        assert np.abs(np.array(other)[..., :3, 3] - reference[..., :3, 3]).max() <= 1e-6
        assert np.abs(np.array(other) - reference).max() <= 1e-6


def test_the_locator_cache_never_hands_out_a_locator_for_another_config(work):
    """`locate` caches by id(): an id that a garbage-collected config had must not find that config's Locator."""
    from dataclasses import replace

    from database.store import TemplateDatabase
    from registration import locate as locate_module  # noqa: F401 -- the package exports the function
    from registration.locate import LocateConfig, Locator

    module = sys.modules["registration.locate"]
    database = TemplateDatabase.load(work / "db.npz")
    first = LocateConfig.for_database(database)
    second = replace(first, max_picks=3)
    module._LOCATORS.clear()
    module._LOCATORS[(id(database), id(second))] = Locator(database, first)  # as a reused id would leave it
    assert module._locator(database, second).config is second

