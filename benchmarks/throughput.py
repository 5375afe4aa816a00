"""Batch throughput of `binpick locate` with 1 and 2 worker processes, and the time per scan with pinned pools.

    .venv/bin/python benchmarks/throughput.py [--scans 20] [--workers 1 2] [--pinning-scans 10]

Two figures that answer different questions, reported apart (issue 11, item 4):

- **per scan**: one process, one scan at a time, as `Locator.locate` runs it: wall time
  and CPU time of each scan with the thread pools pinned to one thread
  (`registration.threads`) and as the libraries ship them (a thread per core). Each
  scan is located `--repeats` times in each setting, interleaved, and the minimum taken;
  the table gives the median over scans. CPU is ``time.process_time`` (every thread
  of the process) and ``time.thread_time`` (the calling thread alone): their
  difference is what the pools' own threads spent.
- **batch throughput**: `registration.batch.locate_batch`, the function behind
  ``binpick locate``, over `--scans` scans into a results file, with ``--workers 1``
  and ``2``: scans per second and milliseconds per scan over the whole batch (worker
  start-up included), and once the workers are running (from the first record to the
  last). Each is run `--batch-repeats` times; the first run with workers also starts
  the fork server.

`batch_throughput(paths, database_path, workers)` is the measurement itself, for
`benchmarks/locate_speed.py` to import. Writes benchmarks/results/throughput.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import machine_line, write_report  # noqa: E402
from benchmarks.scenes import scene_set  # noqa: E402
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cached_database  # noqa: E402
from database.store import TemplateDatabase  # noqa: E402
from registration.batch import locate_batch  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.threads import pin_threads, restore_threads, thread_limits  # noqa: E402
from scanner.parts import bundled_bolt  # noqa: E402

# The scene set and seed the speed benchmark draws from; its cache holds 25 scans.
SCENE_SET, SEED, CACHED_COUNT = "thesis", 5000, 25


def workers_cpu_s() -> float:
    """CPU seconds the worker processes of this process have used so far (Linux's /proc; NaN elsewhere)."""
    import multiprocessing

    total = 0.0
    for child in multiprocessing.active_children():
        try:
            fields = Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            return float("nan")
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    return total


def batch_throughput(paths: list[Path], database_path: str | Path, workers: int, threads: int = 1) -> dict:
    """Time `locate_batch` over `paths` with `workers` processes, as ``binpick locate --workers`` runs it.

    The database is loaded and the Locator built first, as the command does, outside
    the time; this process's pools are pinned to `threads` as the command pins them,
    and given back after; the results go to a temporary file.

    Returns
    -------
    dict
        ``workers``, ``scans``; ``wall_s`` of the batch (worker start-up included),
        ``scans_per_s`` and ``ms_per_scan`` over it; ``first_record_s`` (until the first
        line is written: start-up and one scan); ``running_scans_per_s`` and
        ``running_ms_per_scan`` from the first line to the last; ``status`` counts;
        ``load`` the machine's one-minute load average before and after (other work on it
        slows every figure); ``cpu_ms_per_scan``, CPU time of this process and its workers
        (their start-up included) per scan, which other work does not change.
    """
    locator = Locator(TemplateDatabase.load(database_path))
    written: list[float] = []
    statuses: dict[str, int] = {}

    workers_cpu = [0.0]

    def progress(record: dict) -> None:
        written.append(time.perf_counter())
        statuses[record["status"]] = statuses.get(record["status"], 0) + 1
        if len(written) == len(paths) and workers > 1:  # the workers are still there: read what they used
            workers_cpu[0] = workers_cpu_s()

    load_before = os.getloadavg()[0]
    before = pin_threads(threads)  # this process's pools, as `binpick locate --threads` pins them
    try:
        with tempfile.TemporaryDirectory(prefix="binpick-throughput-") as folder:
            started, cpu_started = time.perf_counter(), time.process_time()
            locate_batch(list(paths), locator, Path(folder) / "results.jsonl", progress=progress,
                         workers=workers, threads=threads)
            wall = time.perf_counter() - started
            cpu = time.process_time() - cpu_started + workers_cpu[0]
    finally:
        restore_threads(before)
    count = len(written)
    running = (written[-1] - written[0]) / (count - 1) if count > 1 else float("nan")
    return {"workers": workers, "scans": count, "wall_s": wall, "scans_per_s": count / wall,
            "ms_per_scan": wall / count * 1e3, "first_record_s": written[0] - started,
            "running_scans_per_s": 1.0 / running, "running_ms_per_scan": running * 1e3, "status": statuses,
            "load": (load_before, os.getloadavg()[0]), "cpu_ms_per_scan": cpu / count * 1e3}


def scan_times(locator: Locator, scan, repeats: int) -> dict:
    """Least wall, process CPU and thread CPU milliseconds of `repeats` locates of `scan`."""
    wall, process, thread = [], [], []
    for _ in range(repeats):
        w, p, t = time.perf_counter(), time.process_time(), time.thread_time()
        locator.locate(scan)
        wall.append(time.perf_counter() - w)
        process.append(time.process_time() - p)
        thread.append(time.thread_time() - t)
    return {"wall": min(wall) * 1e3, "cpu": min(process) * 1e3, "thread_cpu": min(thread) * 1e3}


def pinning_comparison(locator: Locator, scans: list, repeats: int) -> tuple[dict, dict, str, str]:
    """Median over `scans` of the per-scan times pinned to one thread and as shipped, with the pools' counts."""
    shipped = thread_limits()
    pin_threads(1)
    one = thread_limits()
    restore_threads(shipped)
    pinned, unpinned = [], []
    locator.locate(scans[0])  # warm up Open3D and the caches
    for k, scan in enumerate(scans):  # interleaved, first one then the other, so a busy spell hits both alike
        for setting in ((one, pinned), (shipped, unpinned))[:: 1 if k % 2 == 0 else -1]:
            limits, times = setting
            restore_threads(limits)
            times.append(scan_times(locator, scan, repeats))
    restore_threads(shipped)

    def medians(runs: list[dict]) -> dict:
        summary = {key: statistics.median(run[key] for run in runs) for key in runs[0]}
        summary["mean_wall"] = statistics.mean(run["wall"] for run in runs)  # what a batch's throughput follows
        return summary
    return medians(pinned), medians(unpinned), one.describe(), shipped.describe()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=20, help=f"scans of the batch (at most {CACHED_COUNT})")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch-repeats", type=int, default=2)
    parser.add_argument("--pinning-scans", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3, help="locates of each scan in each setting")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "throughput.md"))
    args = parser.parse_args(argv)

    scenes = scene_set(SCENE_SET, max(CACHED_COUNT, args.scans, args.pinning_scans), SEED)
    bolt = bundled_bolt()
    database, _ = cached_database(bolt.mesh, scenes[0].scan.calibration,
                                  DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry), bolt.name)
    locator = Locator(database)

    load_before = os.getloadavg()[0]
    pinned, shipped, pinned_pools, shipped_pools = pinning_comparison(
        locator, [s.scan for s in scenes[:args.pinning_scans]], args.repeats)
    load = f"Load average of the machine (2 cores, shared): {load_before:.1f} before, {os.getloadavg()[0]:.1f} after."
    per_scan = "\n".join([
        "| pools | wall ms | CPU ms (all threads) | CPU ms (calling thread) | CPU / wall | mean wall ms |",
        "|---|---|---|---|---|---|",
        *(f"| {name} ({pools}) | {t['wall']:.1f} | {t['cpu']:.1f} | {t['thread_cpu']:.1f} | "
          f"{t['cpu'] / t['wall']:.2f} | {t['mean_wall']:.1f} |"
          for name, pools, t in (("pinned to 1", pinned_pools, pinned), ("as shipped", shipped_pools, shipped))),
    ])
    print(per_scan)

    paths = [s.path for s in scenes[:args.scans]]
    runs = [batch_throughput(paths, database.source, workers) for workers in args.workers
            for _ in range(args.batch_repeats)]
    for run in runs:
        print(run)
    batch = "\n".join([
        "| workers | run | scans | wall s | scans/s | ms per scan | first line s | scans/s running | "
        "ms per scan running | CPU ms per scan | load before, after |", "|---|---|---|---|---|---|---|---|---|---|---|",
        *(f"| {r['workers']} | {i % args.batch_repeats + 1} | {r['scans']} | {r['wall_s']:.2f} | "
          f"{r['scans_per_s']:.1f} | {r['ms_per_scan']:.0f} | {r['first_record_s']:.2f} | "
          f"{r['running_scans_per_s']:.1f} | {r['running_ms_per_scan']:.0f} | {r['cpu_ms_per_scan']:.0f} | "
          f"{r['load'][0]:.1f}, {r['load'][1]:.1f} |"
          for i, r in enumerate(runs)),
    ])
    print(batch)
    write_report(args.out, "Batch throughput and pinned thread pools", [
        "## Per scan: one process, one scan at a time",
        f"{args.pinning_scans} scans of the `{SCENE_SET}` scene set (seed {SEED}), database of {len(database)} "
        f"templates (5 deg grid); each scan located {args.repeats} times with the pools pinned to one thread and "
        f"{args.repeats} times as shipped, interleaved; the least of each taken, then the median over scans "
        "(the mean in the last column: a few slow scans make it larger, and a batch's time per scan follows it).",
        machine_line(), load, per_scan,
        "## Batch throughput: `locate_batch` (`binpick locate`) over a folder of scans",
        f"{args.scans} scans of the same set, each worker process pinned to one thread; {args.batch_repeats} runs "
        "of each; the first run with workers starts the fork server too. 'running': from the first line "
        "written to the last, once the workers are up. CPU: of this process and the workers, their start-up "
        "included. Two workers can only be faster where the machine has a second core free: the load average "
        "(runnable processes, ours included) says how busy it was.", batch], " ".join(sys.argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
