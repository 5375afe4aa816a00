"""Bad inputs and faults through the ``binpick`` command, each in its own process (issue 10).

    .venv/bin/python benchmarks/faults.py [--out benchmarks/results/faults.md]

Every case sets up its files in a scratch folder (two simulated 15-bolt scans of seed 5,
a 10-degree database, a box STL), runs one ``binpick`` command in a fresh process (a
hang is a failure after `TIMEOUT_S`; some cases run under a file-size or memory limit,
or on a 64 KiB tmpfs when the script may mount one), and checks

- the **exit status** and the **message**: bad input ends with one line
  ``binpick: error: ...`` and status 2; a bad scan in a batch is that scan's record
  (``status: error``), the batch goes on, status 1;
- that the **records are intact**: inputs byte for byte as they were, a results file of
  whole lines only, the good scans' records there.

A case is **clean** when all of that holds and no traceback was printed. Writes
benchmarks/results/faults.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.report import machine_line, write_report  # noqa: E402

# A case that runs longer than this hangs.
TIMEOUT_S = 180
# The memory limit (address space) of the memory cases: enough for binpick and its libraries.
MEMORY_LIMIT_BYTES = 6 << 30
# The file-size limit of the "disk fills mid-batch" case: inside the second record.
FILE_LIMIT_BYTES = 1500
# Size of the tiny tmpfs of the "full disk" case.
TMPFS_SIZE = "64k"
# What the tmpfs's filler takes: all but one 4 KiB page, where four records of about 0.9 KB fit.
TMPFS_ROOM_FILLER = 64 * 1024 - 4096
# The first of the two concurrent runs locates this many scans, so that the second starts while it runs.
CONCURRENT_SCANS = 40
# The message column shows this many characters at most.
MESSAGE_CHARS = 150

REFUSED, RECORD, OK = "refused", "record", "ok"


@dataclass
class Case:
    """One bad input.

    Attributes
    ----------
    name : str
    args : list of str
        The ``binpick`` arguments; ``{w}`` is the scratch folder.
    expect : str
        `REFUSED` (one line, exit 2), `RECORD` (exit 1, the first scan's record is an
        error, the others ok) or `OK` (exit 0).
    setup : callable, optional
        ``setup(w)`` makes the case's files.
    intact : list of str
        Files that must be byte for byte as before (``{w}``-relative).
    results : str or None
        The results file whose lines must be whole, and hold the expected records.
    limit : (resource, bytes) or None
        An rlimit to run under.
    fragment : str
        Text the message must hold.
    record_check : callable, optional
        ``record_check(records) -> bool``, more to ask of the records.
    """

    name: str
    args: list[str]
    expect: str = REFUSED
    setup: Callable[[Path], None] | None = None
    intact: list[str] = field(default_factory=list)
    results: str | None = None
    limit: tuple[int, int] | None = None
    fragment: str = ""
    record_check: Callable[[list[dict]], bool] | None = None


# --------------------------------------------------------------------------- setups
def png_header_only(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + bytes(484_000)


def huge_png(w: Path) -> None:
    (w / "huge.png").write_bytes(png_header_only(15000, 15000))
    shutil.copy(w / "scans/pile0000.json", w / "huge.json")


def cloud(w: Path) -> Path:
    from scanner.io import read_scan, write_scan

    return write_scan(read_scan(w / "scans/pile0000.png"), w / "cloud.ply")


def ply_half(w: Path) -> None:
    data = cloud(w).read_bytes()
    (w / "half.ply").write_bytes(data[: len(data) // 2])
    shutil.copy(w / "cloud.json", w / "half.json")


def _ply_header(data: bytes) -> bytes:
    return data[: data.index(b"end_header\n") + len(b"end_header\n")]


def ply_garbage(w: Path) -> None:
    data = cloud(w).read_bytes()
    header = _ply_header(data)
    (w / "garbage.ply").write_bytes(header + np.random.default_rng(0).bytes(len(data) - len(header)))
    shutil.copy(w / "cloud.json", w / "garbage.json")


def ply_nan(w: Path) -> None:
    data = cloud(w).read_bytes()
    header = _ply_header(data)
    body = np.frombuffer(data[len(header):], "<f8").copy().reshape(-1, 6)
    body[::2, 2] = np.nan
    (w / "nan.ply").write_bytes(header + body.tobytes())
    shutil.copy(w / "cloud.json", w / "nan.json")


def ply_far(w: Path) -> None:
    (w / "far.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                               "property float z\nend_header\n1 1 5\n2 1 5\n50000 50000 5\n")


def ply_text(w: Path) -> None:
    (w / "text.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                "property float z\nend_header\nthis is not\na point cloud\n")


def png_cut(w: Path) -> None:
    data = (w / "scans/pile0000.png").read_bytes()
    (w / "cut.png").write_bytes(data[: len(data) // 2])
    shutil.copy(w / "scans/pile0000.json", w / "cut.json")


def png_8bit(w: Path) -> None:
    import cv2

    cv2.imwrite(str(w / "eight.png"), np.full((200, 200), 7, np.uint8))
    shutil.copy(w / "scans/pile0000.json", w / "eight.json")


def empty_scan(w: Path) -> None:
    (w / "empty.png").write_bytes(b"")


def fifo(name: str) -> Callable[[Path], None]:
    def make(w: Path) -> None:
        if not (w / name).exists():
            os.mkfifo(w / name)
    return make


def calibration_with(name: str, change: Callable[[dict], dict], raw: str | None = None) -> Callable[[Path], None]:
    def make(w: Path) -> None:
        shutil.copy(w / "scans/pile0000.png", w / f"{name}.png")
        data = change(json.loads((w / "scans/pile0000.json").read_text()))
        (w / f"{name}.json").write_text(raw if raw is not None else json.dumps(data))
    return make


def npy_fake_header(w: Path) -> None:
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (100000, 100000), }"
    header += " " * (118 - len(header)) + "\n"
    (w / "bomb.npy").write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + bytes(64))


def csv_inf(w: Path) -> None:
    (w / "inf.csv").write_text("1,2,inf\n4,nan,6\n")


def garbage_db(w: Path) -> None:
    (w / "garbage.npz").write_bytes(np.random.default_rng(1).bytes(4096))


def far_part(w: Path) -> None:
    import trimesh

    trimesh.creation.box((10.0, 20.0, 5.0)).apply_translation((1000.0, 0.0, 0.0)).export(w / "far.stl")


def empty_stl(w: Path) -> None:
    (w / "empty.stl").write_bytes(b"")


def other_scene(w: Path) -> None:
    if not (w / "other").exists():
        run_cli(["simulate", "-o", str(w / "other"), "--parts", "4", "--seed", "9"])


def gt_folder(content: str) -> Callable[[Path], None]:
    def make(w: Path) -> None:
        folder = w / f"gt-{hashlib.sha1(content.encode()).hexdigest()[:8]}"
        folder.mkdir(exist_ok=True)
        (folder / "pile0000.gt.json").write_text(content)
    return make


def gt_name(content: str) -> str:
    return f"{{w}}/gt-{hashlib.sha1(content.encode()).hexdigest()[:8]}"


def cut_results(w: Path) -> None:
    text = (w / "base.jsonl").read_text()
    (w / "cut.jsonl").write_text(text + text[: len(text) // 2])


def symlink_to_scan(w: Path) -> None:
    if not (w / "link.jsonl").exists():
        os.symlink(w / "scans/pile0000.png", w / "link.jsonl")


def blocker_file(w: Path) -> None:
    (w / "afile").write_text("")


# --------------------------------------------------------------------------- the table
SCAN = "{w}/scans/pile0000.png"
SCAN2 = "{w}/scans/pile0001.png"
DB = "{w}/db.npz"
GOOD_AFTER = [SCAN2]
LOCATE = ["locate", "--db", DB]


def record_ok_with_warning(records: list[dict]) -> bool:
    return len(records) == 1 and records[0]["status"] == "ok" and bool(records[0].get("warnings"))


def cases() -> list[Case]:
    nan_gt = '{"part": "M8x16", "instances": [{"id": 0, "pickable": true, "pose": [[1, 2]]}]}'
    table = [
        # outputs that are inputs
        Case("locate -o the scan", [*LOCATE, SCAN, "-o", SCAN], intact=["scans/pile0000.png"],
             fragment="the output is also an input"),
        Case("locate -o the database", [*LOCATE, SCAN, "-o", DB], intact=["db.npz"],
             fragment="the output is also an input"),
        Case("locate -o the calibration beside the scan", [*LOCATE, SCAN, "-o", "{w}/scans/pile0000.json"],
             intact=["scans/pile0000.json"], fragment="the output is also an input"),
        Case("locate -o the --calibration file", [*LOCATE, SCAN, "--calibration", "{w}/scans/pile0001.json", "-o",
                                                  "{w}/scans/pile0001.json"], intact=["scans/pile0001.json"],
             fragment="the output is also an input"),
        Case("locate -o a symlink to the scan", [*LOCATE, SCAN, "-o", "{w}/link.jsonl"], setup=symlink_to_scan,
             intact=["scans/pile0000.png"], fragment="the output is also an input"),
        Case("evaluate --summary the results", ["evaluate", "{w}/base.jsonl", "--gt", "{w}/scans", "--summary",
                                                "{w}/base.jsonl"], intact=["base.jsonl"],
             fragment="the output is also an input"),
        Case("evaluate --summary a ground-truth file", ["evaluate", "{w}/base.jsonl", "--gt", "{w}/scans",
                                                        "--summary", "{w}/scans/pile0000.gt.json"],
             intact=["scans/pile0000.gt.json"], fragment="the output is also an input"),
        Case("show -o the scan", ["show", SCAN, "-o", SCAN], intact=["scans/pile0000.png"],
             fragment="the output is also an input"),
        Case("show -o its ground truth", ["show", SCAN, "-o", "{w}/scans/pile0000.gt.json"],
             intact=["scans/pile0000.gt.json"], fragment="the output is also an input"),
        Case("build-db -o the model", ["build-db", "{w}/box.stl", "-o", "{w}/box.stl"], intact=["box.stl"],
             fragment="the output is also an input"),
        Case("build-db -o the calibration", ["build-db", "--calibration", "{w}/scans/pile0000.json", "-o",
                                             "{w}/scans/pile0000.json"], intact=["scans/pile0000.json"],
             fragment="the output is also an input"),
        Case("show-db -o the database", ["show-db", DB, "-o", DB], intact=["db.npz"],
             fragment="the output is also an input"),
        Case("simulate into a folder of earlier scans", ["simulate", "-o", "{w}/scans", "--seed", "7"],
             intact=["scans/pile0000.png", "scans/pile0000.gt.json"], fragment="--force"),
        Case("simulate --force over its own --calibration", ["simulate", "-o", "{w}/scans", "--force",
                                                             "--calibration", "{w}/scans/pile0000.json"],
             intact=["scans/pile0000.json", "scans/pile0000.png"], fragment="the output is also an input"),
        # writing faults
        Case("locate -o /dev/full", [*LOCATE, SCAN, "-o", "/dev/full"], fragment="No space left on device"),
        Case("locate -o under a file", [*LOCATE, SCAN, "-o", "{w}/afile/r.jsonl"], setup=blocker_file,
             fragment="is a file, not a folder"),
        Case("locate -o a folder", [*LOCATE, SCAN, "-o", "{w}/scans"], fragment="is a directory"),
        Case("locate: the disk fills in the second record (file-size limit)",
             [*LOCATE, SCAN, SCAN2, "-o", "{w}/fsize.jsonl"], results="{w}/fsize.jsonl",
             limit=(resource.RLIMIT_FSIZE, FILE_LIMIT_BYTES), fragment="cannot write",
             record_check=lambda r: len(r) == 1 and r[0]["status"] == "ok"),
        Case("locate --overlay under a file", [*LOCATE, SCAN, "-o", "{w}/ov.jsonl", "--overlay", "{w}/afile/pics"],
             expect=OK, setup=blocker_file, results="{w}/ov.jsonl", record_check=record_ok_with_warning),
        Case("simulate -o under a file", ["simulate", "-o", "{w}/afile/scans"], setup=blocker_file,
             fragment="is a file, not a folder"),
        Case("show -o /dev/full", ["show", SCAN, "-o", "/dev/full"], fragment="No space left on device"),
        Case("evaluate --summary /dev/full", ["evaluate", "{w}/base.jsonl", "--gt", "{w}/scans", "--summary",
                                              "/dev/full"], fragment="No space left on device"),
        Case("build-db -o /dev/full", ["build-db", "--step", "30", "-o", "/dev/full"], fragment="/dev/full"),
        # readers
        Case("binary PLY cut in half", [*LOCATE, "{w}/half.ply", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             ply_half, results="{w}/r.jsonl", fragment="truncated"),
        Case("PLY with a garbage body", [*LOCATE, "{w}/garbage.ply", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             ply_garbage, results="{w}/r.jsonl", fragment="garbage.ply"),
        Case("PLY with NaN coordinates", [*LOCATE, "{w}/nan.ply", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             ply_nan, results="{w}/r.jsonl", fragment="non-finite"),
        Case("ASCII PLY with text for numbers", [*LOCATE, "{w}/text.ply", *GOOD_AFTER, "-o", "{w}/r.jsonl"],
             RECORD, ply_text, results="{w}/r.jsonl", fragment="text.ply"),
        Case("PLY with a point at (50000, 50000) mm, no calibration",
             [*LOCATE, "{w}/far.ply", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD, ply_far, results="{w}/r.jsonl",
             fragment="more than"),
        Case("PNG whose header says 15000 x 15000", [*LOCATE, "{w}/huge.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"],
             RECORD, huge_png, results="{w}/r.jsonl", fragment="15000"),
        Case("the same under a 6 GiB memory limit", [*LOCATE, "{w}/huge.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"],
             RECORD, huge_png, results="{w}/r.jsonl", limit=(resource.RLIMIT_AS, MEMORY_LIMIT_BYTES),
             fragment="15000"),
        Case("PNG cut in half", [*LOCATE, "{w}/cut.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD, png_cut,
             results="{w}/r.jsonl", fragment="cannot decode"),
        Case("8-bit PNG", [*LOCATE, "{w}/eight.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD, png_8bit,
             results="{w}/r.jsonl", fragment="bit depth"),
        Case("empty scan file", [*LOCATE, "{w}/empty.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD, empty_scan,
             results="{w}/r.jsonl", fragment="empty"),
        Case(".npy whose header says 100000 x 100000", [*LOCATE, "{w}/bomb.npy", *GOOD_AFTER, "-o", "{w}/r.jsonl"],
             RECORD, npy_fake_header, results="{w}/r.jsonl", fragment="bomb.npy"),
        Case("CSV with inf", [*LOCATE, "{w}/inf.csv", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD, csv_inf,
             results="{w}/r.jsonl", fragment="infinite"),
        Case("a FIFO as a scan", [*LOCATE, "{w}/pipe.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             fifo("pipe.png"), results="{w}/r.jsonl", fragment="FIFO"),
        Case("a FIFO as --calibration", [*LOCATE, SCAN, "--calibration", "{w}/pipe.json", "-o", "{w}/r.jsonl"],
             setup=fifo("pipe.json"), fragment="FIFO"),
        Case("a FIFO as --db", ["locate", SCAN, "--db", "{w}/pipe.npz", "-o", "{w}/r.jsonl"],
             setup=fifo("pipe.npz"), fragment="FIFO"),
        Case("a FIFO as the model", ["build-db", "{w}/pipe.stl", "-o", "{w}/x.npz"], setup=fifo("pipe.stl"),
             fragment="FIFO"),
        Case("a scan name too long to look at", [*LOCATE, "{w}/" + "x" * 300 + "/s.png", *GOOD_AFTER, "-o",
                                                 "{w}/r.jsonl"], RECORD, results="{w}/r.jsonl",
             fragment="File name too long"),
        Case("a scan that does not exist", [*LOCATE, "{w}/nowhere.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             results="{w}/r.jsonl", fragment="not found"),
        Case("calibration with NaN", [*LOCATE, "{w}/calnan.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             calibration_with("calnan", lambda d: {**d, "x_resolution_mm": float("nan")}), results="{w}/r.jsonl",
             fragment="x_resolution_mm"),
        Case("calibration without a key", [*LOCATE, "{w}/calkey.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             calibration_with("calkey", lambda d: {k: v for k, v in d.items() if k != "width_px"}),
             results="{w}/r.jsonl", fragment="width_px"),
        Case("calibration of 10^9 profiles", [*LOCATE, "{w}/calbig.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             calibration_with("calbig", lambda d: {**d, "number_of_profiles": 10**9}), results="{w}/r.jsonl",
             fragment="pixels"),
        Case("calibration that is not JSON", [*LOCATE, "{w}/caljson.png", *GOOD_AFTER, "-o", "{w}/r.jsonl"], RECORD,
             calibration_with("caljson", lambda d: d, raw="{not json"), results="{w}/r.jsonl",
             fragment="not valid JSON"),
        Case("a database of random bytes", ["locate", SCAN, "--db", "{w}/garbage.npz", "-o", "{w}/r.jsonl"],
             setup=garbage_db, fragment="garbage.npz"),
        Case("build-db of a part 1 m off its origin", ["build-db", "{w}/far.stl", "-o", "{w}/x.npz"],
             setup=far_part, fragment="origin lies"),
        Case("build-db of an empty STL", ["build-db", "{w}/empty.stl", "-o", "{w}/x.npz"], setup=empty_stl,
             fragment="empty"),
        Case("evaluate: ground truth {}", ["evaluate", "{w}/base.jsonl", "--gt", gt_name("{}"), "--summary",
                                           "{w}/s.json"], setup=gt_folder("{}"), fragment="missing key 'part'"),
        Case("evaluate: a pose of the wrong shape", ["evaluate", "{w}/base.jsonl", "--gt", gt_name(nan_gt),
                                                     "--summary", "{w}/s.json"], setup=gt_folder(nan_gt),
             fragment="4 x 4"),
        Case("evaluate: another scene of the same name", ["evaluate", "{w}/base.jsonl", "--gt", "{w}/other",
                                                          "--summary", "{w}/s.json"], setup=other_scene,
             fragment="other than the one of the scene"),
        Case("evaluate: results cut off in the last line", ["evaluate", "{w}/cut.jsonl", "--gt", "{w}/scans",
                                                            "--summary", "{w}/s.json"], expect=OK,
             setup=cut_results, fragment="cut off"),
        Case("evaluate: results that are not JSON", ["evaluate", "{w}/box.stl", "--gt", "{w}/scans", "--summary",
                                                     "{w}/s.json"], fragment="box.stl"),
    ]
    numeric = [
        ("build-db", ["--occlusion", "--angle", "nan"]), ("build-db", ["--occlusion", "--angle", "0"]),
        ("build-db", ["--occlusion", "--angle", "90"]), ("build-db", ["--occlusion", "--angle=-10"]),
        ("build-db", ["--occlusion", "--angle", "200"]), ("build-db", ["--step", "nan"]),
        ("build-db", ["--step", "0"]), ("build-db", ["--step", "100"]), ("build-db", ["--scale", "nan"]),
        ("build-db", ["--scale", "inf"]), ("build-db", ["--scale", "0"]), ("build-db", ["--axis", "0,nan,1"]),
        ("build-db", ["--axis", "0,0,0"]), ("simulate", ["--angle", "nan"]), ("simulate", ["--angle", "90"]),
        ("simulate", ["--noise", "nan"]), ("simulate", ["--noise=-1"]), ("simulate", ["--seed=-1"]),
        ("simulate", ["--count", "0"]), ("locate", ["--camera-angle", "nan", "--camera-side", "+y"]),
        ("locate", ["--camera-angle", "0", "--camera-side", "+y"]), ("locate", ["--roi", "0,0,nan,10"]),
        ("locate", ["--roi", "10,10,0,0"]), ("locate", ["--picks", "0"]), ("evaluate", ["--confident", "nan"]),
        ("evaluate", ["--confident", "1.5"]), ("show-db", ["--count", "0"]), ("demo", ["--seed=-3"]),
    ]
    fixed = {"build-db": ["-o", "{w}/n.npz"], "simulate": ["-o", "{w}/n-scans"], "locate": [SCAN, "--db", DB, "-o",
                                                                                            "{w}/n.jsonl"],
             "evaluate": ["{w}/base.jsonl", "--gt", "{w}/scans", "--summary", "{w}/n.json"], "show-db": [DB],
             "demo": ["-o", "{w}/n-demo"]}
    for command, options in numeric:
        option = next(o for o in options if o.startswith("--") and o not in ("--occlusion", "--camera-side"))
        table.append(Case(f"{command} {' '.join(options)}", [command, *options, *fixed[command]],
                          fragment=option.split("=")[0]))
    return table


# --------------------------------------------------------------------------- running
def run_cli(args: list[str], limit: tuple[int, int] | None = None) -> subprocess.CompletedProcess:
    def restrict():
        if limit:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(limit[0], (limit[1], resource.RLIM_INFINITY))
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "registration.cli", *args], capture_output=True, text=True,
                          timeout=TIMEOUT_S, env=env, preexec_fn=restrict, cwd=ROOT)


def digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def judge(case: Case, w: Path, done: subprocess.CompletedProcess | None, before: dict) -> dict:
    """The table row of a finished case."""
    if done is None:
        return {"case": case.name, "status": "hang", "message": f"no answer in {TIMEOUT_S} s", "intact": "-",
                "clean": False}
    errors = [line for line in done.stderr.splitlines() if line.startswith("binpick: error:")]
    message, intact, clean = (errors[-1] if errors else ""), True, "Traceback" not in done.stderr
    records = None
    if case.results:
        path = Path(case.results.format(w=w))
        text = path.read_text() if path.is_file() else ""
        whole = text.endswith("\n") or not text
        records = [json.loads(line) for line in text.splitlines()] if whole else []
        intact &= whole
    if case.expect == REFUSED:
        clean &= done.returncode == 2 and len(errors) == 1
    elif case.expect == RECORD:
        clean &= done.returncode == 1 and bool(records) and records[0]["status"] == "error"
        clean &= all(r["status"] == "ok" for r in records[1:]) and len(records) == 1 + case.args.count(SCAN2)
        message = (records[0]["error"] or f"status {records[0]['status']}") if records else message
    else:
        clean &= done.returncode == 0
        warned = [line for line in done.stderr.splitlines() if "WARNING" in line]
        message = message or (warned[-1] if warned else (records[0].get("warnings", [""])[0] if records else ""))
    if case.record_check is not None:
        clean &= records is not None and case.record_check(records)
    clean &= case.fragment in message
    for name, value in before.items():
        intact &= digest(w / name) == value
    intact_cell = "yes" if intact else "no"
    if not case.intact and not case.results:
        intact_cell = "-"
    clean &= intact
    return {"case": case.name, "status": done.returncode, "message": message[:MESSAGE_CHARS], "intact": intact_cell,
            "clean": clean}


def run_case(case: Case, w: Path) -> dict:
    if case.setup:
        case.setup(w)
    if case.results:
        Path(case.results.format(w=w)).unlink(missing_ok=True)
    before = {name: digest(w / name) for name in case.intact}
    try:
        done = run_cli([a.format(w=w) for a in case.args], case.limit)
    except subprocess.TimeoutExpired:
        done = None
    return judge(case, w, done, before)


def full_disk_case(w: Path) -> dict | None:
    """``locate`` onto a 64 KiB tmpfs that fills in the batch; None where no tmpfs can be mounted."""
    mount = w / "tiny"
    mount.mkdir(exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        return None
    try:
        (mount / "filler").write_bytes(bytes(TMPFS_ROOM_FILLER))  # one 4 KiB page left: four records
        scans = [str(w / "scans/pile0000.png"), str(w / "scans/pile0001.png")] * 4
        case = Case(f"locate onto a {TMPFS_SIZE} tmpfs that fills in the batch",
                    ["locate", "--db", str(w / "db.npz"), *scans, "-o", str(mount / "r.jsonl")],
                    results=str(mount / "r.jsonl"), fragment="No space left on device",
                    record_check=lambda r: 1 <= len(r) < len(scans) and all(x["status"] == "ok" for x in r))
        return run_case(case, w)
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def concurrent_case(w: Path) -> dict:
    """Two ``locate`` runs started together on one results file: one writes, the other is refused."""
    out = w / "both.jsonl"
    out.unlink(missing_ok=True)
    scans = [str(w / "scans/pile0000.png"), str(w / "scans/pile0001.png")] * (CONCURRENT_SCANS // 2)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    command = [sys.executable, "-m", "registration.cli", "locate", "--db", str(w / "db.npz"), *scans, "-o", str(out)]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline and first.poll() is None and not (out.exists() and out.stat().st_size):
        time.sleep(0.05)  # until the first run has written its first line
    second = subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT, timeout=TIMEOUT_S)
    first.communicate(timeout=TIMEOUT_S)
    text = out.read_text()
    lines = text.splitlines()
    errors = [line for line in second.stderr.splitlines() if line.startswith("binpick: error:")]
    intact = text.endswith("\n") and len(lines) == len(scans) and \
        [json.loads(line)["scan"] for line in lines] == scans
    clean = first.returncode == 0 and second.returncode == 2 and intact and "another binpick run" in errors[-1]
    return {"case": "two locate runs writing one results file at once", "status": f"{first.returncode}, "
            f"{second.returncode}", "message": (errors[-1] if errors else "")[:MESSAGE_CHARS],
            "intact": "yes" if intact else "no", "clean": clean}


def determinism_case(w: Path) -> dict:
    """One scan located by three processes, ``OMP_NUM_THREADS`` 1, 2 and 1: the same picks to 1e-6 mm."""
    poses = []
    for threads in (1, 2, 1):
        out = w / f"det{threads}-{len(poses)}.jsonl"
        env = {**os.environ, "OMP_NUM_THREADS": str(threads),
               "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        subprocess.run([sys.executable, "-m", "registration.cli", "locate", "--db", str(w / "db.npz"),
                        str(w / "seed5/pile0000.png"), "-o", str(out), "--picks", "3"], capture_output=True,
                       env=env, cwd=ROOT, timeout=TIMEOUT_S)
        poses.append(np.array([p["pose"] for p in json.loads(out.read_text())["picks"]]))
    same = all(p.shape == poses[0].shape for p in poses)
    spread = max(float(np.abs(p - poses[0]).max()) for p in poses) if same else float("inf")
    return {"case": "seed 5's scan, three processes, OMP_NUM_THREADS 1, 2, 1", "status": 0,
            "message": f"{len(poses[0])} picks each; largest difference {spread:.1e} (poses written to 1e-6)",
            "intact": "-", "clean": same and spread <= 1e-6}


def prepare(w: Path) -> None:
    import trimesh

    for args in (["simulate", "-o", str(w / "scans"), "--count", "2", "--seed", "5"],
                 ["build-db", "-o", str(w / "db.npz"), "--step", "10"],
                 ["locate", "--db", str(w / "db.npz"), str(w / "scans/pile0000.png"), "-o", str(w / "base.jsonl")]):
        done = run_cli(args)
        if done.returncode != 0:
            raise SystemExit(f"setting up failed: {' '.join(args)}: {done.stderr}")
    (w / "seed5").mkdir()
    for name in ("pile0000.png", "pile0000.json"):
        shutil.copy(w / "scans" / name, w / "seed5" / name)
    trimesh.creation.box((10.0, 20.0, 30.0)).export(w / "box.stl")


def markdown(rows: list[dict]) -> str:
    lines = ["| case | exit status | message | records intact | clean |", "|---|---|---|---|---|"]
    for row in rows:
        message = row["message"].replace("|", "\\|").replace(str(row.get("w", "")), "")
        lines.append(f"| {row['case']} | {row['status']} | {message} | {row['intact']} | "
                     f"{'yes' if row['clean'] else '**no**'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "faults.md"))
    parser.add_argument("--only", help="run only the cases whose name holds this text (to check a case)")
    args = parser.parse_args(argv)
    wanted = (lambda name: args.only in name) if args.only else (lambda name: True)
    w = Path(tempfile.mkdtemp(prefix="binpick-faults-"))
    try:
        prepare(w)
        rows = []
        for case in filter(lambda c: wanted(c.name), cases()):
            rows.append(run_case(case, w))
            print(f"{'clean' if rows[-1]['clean'] else 'NOT CLEAN'}  {case.name}: {rows[-1]['message']}", flush=True)
        for make in (full_disk_case, concurrent_case, determinism_case):
            extra = make(w) if wanted(make.__doc__) else None
            if extra is not None:
                rows.append(extra)
                print(f"{'clean' if extra['clean'] else 'NOT CLEAN'}  {extra['case']}: {extra['message']}",
                      flush=True)
        for row in rows:
            row["message"] = row["message"].replace(f"{w}/", "")
    finally:
        subprocess.run(["umount", str(w / "tiny")], capture_output=True)
        shutil.rmtree(w, ignore_errors=True)
    clean = sum(row["clean"] for row in rows)
    intro = (f"{len(rows)} bad inputs and faults, each through `binpick` in a fresh process; {clean} of "
             f"{len(rows)} clean. Clean: the exit status and the message are as the README promises (bad input: "
             "one line `binpick: error: ...`, status 2; a bad scan in a batch: its own `error` record, the other "
             "scans `ok`, status 1), no traceback, and the records intact (inputs byte for byte as before, "
             "results files of whole lines with the good scans' records). Scratch paths are shown relative to the "
             "scratch folder. Memory cases run under an address-space limit, the mid-batch disk-full case under "
             f"a file-size limit of {FILE_LIMIT_BYTES} bytes (RLIMIT_FSIZE) and on a {TMPFS_SIZE} tmpfs.")
    write_report(args.out, "Bad inputs and faults", [intro, machine_line(), markdown(rows)],
                 "benchmarks/faults.py")
    print(f"wrote {args.out}: {clean} of {len(rows)} clean")
    return 0 if clean == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
