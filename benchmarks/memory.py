"""Memory and time of `build-db` and `locate` at their default settings, for every part, as a user runs them.

    .venv/bin/python benchmarks/memory.py [--scans 5] [--parts bolt,bracket]

For each part (the bundled bolt and the parts of `scanner.zoo`; without a zoo, an
angle bracket made here from two boxes), in child processes of the ``binpick`` command:

1. ``binpick build-db --part NAME -o NAME.npz`` with no other option: the step it chose,
   templates, the file's size, the wall time and the peak resident memory of the build;
2. ``binpick simulate --part NAME`` of a few piles (not measured);
3. ``binpick locate`` over them: peak resident memory and the median time per scan
   (``timing_ms.total`` of the results), and `registration.evaluate`: first picks right.

Peak resident memory is the child's own ``ru_maxrss`` (``os.wait4``). Targets at
defaults: database <= 200 MB, ``locate`` <= 2 GB resident, build <= 30 s for every
part; the bolt's database no larger than the dense format's 7.0 MiB (format 1, measured
by benchmarks/build_speed.py on 2026-12-14). Writes benchmarks/results/memory.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import ROOT, machine_line, write_report  # noqa: E402

FILE_TARGET_BYTES = 200 * 10**6
LOCATE_TARGET_BYTES = 2 * 10**9
BUILD_TARGET_S = 30.0
BOLT_DENSE_FILE_BYTES = 7.0 * 2**20   # the bolt's 5-degree database in store format 1
LOAD_REPEATS = 5
BRACKET_LEGS_MM = ((30.0, 16.0, 2.0), (2.0, 16.0, 20.0))


@dataclass
class PartRun:
    """What one part's build and locate cost."""

    name: str
    step: str = ""
    templates: int = 0
    file_bytes: int = 0
    build_s: float = float("nan")
    build_cpu_s: float = float("nan")
    build_rss: int = 0
    locate_rss: int = 0
    median_ms: float = float("nan")
    scans: int = 0
    right: str = "n/a"
    load_s: float = float("nan")
    load: float = float("nan")
    notes: list[str] = field(default_factory=list)


def bracket_mesh():
    """The issue's worst case, where there is no zoo: an L of two plates, 30 x 16 x 2 and 20 x 16 x 2 mm."""
    import trimesh

    base = trimesh.creation.box(BRACKET_LEGS_MM[0])
    base.apply_translation((0.0, 0.0, 1.0))
    leg = trimesh.creation.box(BRACKET_LEGS_MM[1])
    leg.apply_translation((-14.0, 0.0, 10.0))
    mesh = base.union(leg)
    mesh.apply_translation(-mesh.center_mass)
    return mesh


def parts(folder: Path, wanted: list[str] | None) -> dict[str, list[str]]:
    """The ``build-db`` / ``simulate`` arguments that name each part: the bundled bolt (none), the zoo's parts."""
    try:
        from scanner.zoo import zoo_names
    except ImportError:  # no zoo: the bolt and an angle bracket made here
        path = folder / "bracket.stl"
        bracket_mesh().export(path)
        found = {"bolt": [], "bracket": [str(path)]}
    else:
        found = {"bolt": [], **{name: ["--part", name] for name in zoo_names() if name != "bolt"}}
    return {name: args for name, args in found.items() if wanted is None or name in wanted}


def run_measured(arguments: list[str], log: Path) -> tuple[int, float, int, float]:
    """Run ``binpick ARGUMENTS`` in a child process: exit status, wall seconds, peak resident bytes, CPU seconds."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with log.open("w") as out:
        started = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-m", "registration.cli", *arguments], stdout=out,
                                 stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        _, status, usage = os.wait4(child.pid, 0)
        seconds = time.perf_counter() - started
    child.returncode = os.waitstatus_to_exitcode(status)
    # ru_maxrss is in KiB on Linux
    return child.returncode, seconds, usage.ru_maxrss * 1024, usage.ru_utime + usage.ru_stime


def run_part(name: str, part_args: list[str], folder: Path, scans: int, options: tuple[str, ...] = ()) -> PartRun:
    run = PartRun(name if not options else f"{name} `{' '.join(options)}`")
    db = folder / f"{name}{'-'.join(options)}.npz"
    run.load = os.getloadavg()[0]
    status, run.build_s, run.build_rss, run.build_cpu_s = run_measured(
        ["build-db", *part_args, "-o", str(db), *options], folder / f"{name}.build.log")
    text = (folder / f"{name}.build.log").read_text()
    for line in text.splitlines():
        if line.startswith("build-db: ") and (": auto" in line or "as given" in line):
            run.step = line.split(": ", 2)[-1]
    if status != 0:
        run.notes.append(f"build-db failed: {text.strip().splitlines()[-1] if text.strip() else status}")
        return run
    from database.store import TemplateDatabase

    times = []
    for _ in range(LOAD_REPEATS):
        started = time.perf_counter()
        database = TemplateDatabase.load(db)
        times.append(time.perf_counter() - started)
    run.load_s = statistics.median(times)
    run.templates, run.file_bytes = len(database), db.stat().st_size
    scenes = folder / f"{name}-scans"
    model = part_args[0] if part_args and not part_args[0].startswith("--") else None
    simulate = ["simulate", "-o", str(scenes), "--count", str(scans), "--seed", "7",
                *(["--model", model] if model else part_args)]
    status, *_ = run_measured(simulate, folder / f"{name}.simulate.log")
    if status != 0:
        run.notes.append("simulate failed: " + (folder / f"{name}.simulate.log").read_text().strip()[-200:])
        return run
    results = folder / f"{name}.jsonl"
    status, _, run.locate_rss, _ = run_measured(["locate", str(scenes), "--db", str(db), "-o", str(results)],
                                             folder / f"{name}.locate.log")
    records = [json.loads(line) for line in results.read_text().splitlines()] if results.exists() else []
    totals = [r["timing_ms"]["total"] for r in records if r.get("timing_ms")]
    run.scans = len(records)
    run.median_ms = statistics.median(totals) if totals else float("nan")
    if status not in (0, 1):
        run.notes.append(f"locate exited {status}: " + (folder / f"{name}.locate.log").read_text().strip()[-200:])
        return run
    run.right = first_picks_right(results, scenes, Path(model) if model else None)
    return run


def first_picks_right(results: Path, scenes: Path, model: Path | None) -> str:
    """``right/scans, wrong-and-confident`` of the first picks (`registration.evaluate`, its loosest threshold)."""
    import trimesh

    from registration.evaluate import evaluate

    points = None if model is None else np.asarray(trimesh.load(model, force="mesh").vertices)
    summary = evaluate(results, scenes, model_points=points).summary()
    loose, rate = next(iter(summary["success_rate"].items()))
    scans = summary["scans"]
    return (f"{round(rate * scans)}/{scans} right ({loose}), "
            f"{round(summary['false_pick_rate'] * scans)} confidently wrong")


def table(runs: list[PartRun]) -> str:
    rows = ["| part | step (auto) | templates | file (load) | build wall (CPU) | build peak RSS | locate peak RSS | "
            "locate median per scan | first picks | load avg |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        rows.append(f"| {r.name} | {r.step or '–'} | {r.templates} | {r.file_bytes / 1e6:.1f} MB ({r.load_s:.2f} s) | "
                    f"{r.build_s:.1f} s ({r.build_cpu_s:.1f} s) | "
                    f"{r.build_rss / 1e9:.2f} GB | {r.locate_rss / 1e9:.2f} GB | {r.median_ms:.0f} ms "
                    f"({r.scans} scans) | {r.right} | {r.load:.1f} |")
    return "\n".join(rows)


def verdicts(runs: list[PartRun]) -> list[str]:
    lines = []
    for r in runs:
        if "--force" in r.name:
            lines.append(f"- {r.name}: not a default build (the issue's); shown for locate's memory"
                         + (f" ({'; '.join(r.notes)})" if r.notes else ""))
            continue
        met = {
            "database <= 200 MB": 0 < r.file_bytes <= FILE_TARGET_BYTES,
            "locate <= 2 GB": 0 < r.locate_rss <= LOCATE_TARGET_BYTES,
            "build <= 30 s": r.build_s <= BUILD_TARGET_S,
        }
        if r.name == "bolt":
            met["no larger than the dense 7.0 MiB"] = 0 < r.file_bytes <= BOLT_DENSE_FILE_BYTES
        text = ", ".join(f"{target}: {'met' if ok else 'NOT met'}" for target, ok in met.items())
        notes = f" ({'; '.join(r.notes)})" if r.notes else ""
        lines.append(f"- {r.name}: {text}{notes}")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=5, help="Simulated piles per part.")
    parser.add_argument("--parts", default=None, help="Comma-separated part names (default: all).")
    parser.add_argument("--issue-case", action="store_true",
                        help="Also the issue's build: the bracket at --step 5 --force (137 160 templates).")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "memory.md"))
    args = parser.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        chosen = parts(folder, args.parts.split(",") if args.parts else None)
        for name, part_args in chosen.items():
            print(f"{name} ...", flush=True)
            runs.append(run_part(name, part_args, folder, args.scans))
            print(table(runs[-1:]).splitlines()[-1], flush=True)
        if args.issue_case:
            print("bracket --step 5 --force ...", flush=True)
            bracket = parts(folder, ["bracket"])["bracket"]
            runs.append(run_part("bracket", bracket, folder, args.scans, ("--step", "5", "--force")))
            print(table(runs[-1:]).splitlines()[-1], flush=True)
    sections = [
        "Each part at default settings, as a user runs it: `binpick build-db --part NAME -o NAME.npz` (the bolt: "
        f"`binpick build-db -o bolt.npz`), `binpick locate` over {args.scans} simulated piles of 15 parts "
        "(`binpick simulate --part NAME`), "
        "`registration.evaluate` (first picks right at its loosest threshold, and confidently wrong). Peak resident memory is each child process's own `ru_maxrss` (os.wait4); build "
        "time is the command's wall time (imports included) and its CPU time (user + system, both cores); locate's time is the median of the results' "
        "`timing_ms.total` per scan. The machine is shared with other jobs: times are noisy, and *load avg* is the "
        "one-minute load average when the part's build started (2 cores: above 2, every process waits). "
        "*(load)* in the file column is `TemplateDatabase.load`, median of 5 (the dense format 1 took 0.32 s "
        "for the bolt's 7.0 MiB file, benchmarks/build_speed.py).",
        machine_line(),
        table(runs),
        "Targets (database <= 200 MB, locate <= 2 GB resident, build <= 30 s; the bolt's database no larger "
        "than the dense format's 7.0 MiB):",
        "\n".join(verdicts(runs)),
    ]
    command = " ".join([Path(sys.executable).name, *sys.argv])
    path = write_report(args.out, "Memory and time at default settings", sections, command)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
