"""Time per scan of `locate`, for the bolt and every zoo part, and the coarse search against the number of templates.

    .venv/bin/python benchmarks/locate_speed.py [--scans 10] [--repeats 3] [--baseline /path/to/older/checkout]

1. Per part (the bundled bolt on the `thesis` scene set; each zoo part on the pile
   scenes of benchmarks/parts.py, development seeds from 90000), one process, every
   thread pool pinned to one thread: each scan is located `repeats` times and the
   fastest run kept (the machine is shared; the minimum is the least disturbed run);
   the table gives the median, 90th percentile and maximum over scans, the split by
   stage, the thread CPU time beside the wall time, and the Python function calls per
   scan (cProfile's count, one extra run). With ``--baseline`` the same scans are timed
   in the same run by an older checkout of binpick, and the ratio is given: each part is
   timed by the two checkouts in turns, each in its own subprocess (this checkout, the
   baseline, the baseline, this checkout), and each scan's fastest of its checkout's two
   turns kept, so that a quiet or a loaded spell of the machine falls on both alike
   (timed one after the other, the same code's ratio swung from 0.59 to 0.67 between two
   runs).
2. The coarse search (step 1 of `registration.rough`, the part that grows with the
   database) against the number of templates: the plate's templates (no symmetry, 79 x
   79 px) taken 1 000, 5 000 and 20 000 at a time, and 50 000 by repeating them, on the
   search windows of its pile scenes; the compiled exhaustive search (`coarse_search`),
   the same with its scores computed by numpy as before (`registration.rough.numpy_placement_error`), and
   the view tree's descent (`tree_search`), with how often the descent misses the
   template the exhaustive search ranks first. A table, and a plot
   (benchmarks/results/locate_speed.png).
3. Batch throughput of ``binpick locate`` with ``--workers 1`` and ``2``
   (benchmarks/throughput.py), where it is there.

Writes benchmarks/results/locate_speed.md.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import math
import os
import pstats
import statistics
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

# binpick from this checkout, or (the baseline's subprocess) from the checkout named by BINPICK_LIBRARY
sys.path.insert(0, os.environ.get("BINPICK_LIBRARY", str(Path(__file__).resolve().parents[1])))

from benchmarks.report import machine_line, write_report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
STAGES = ("segment", "ncc", "icp", "total")
ZOO_SEED = 90000
TEMPLATE_COUNTS = (1000, 5000, 20000, 50000)
THESIS_MS = 20450.0
# Scenes whose first search window the coarse-search comparison uses.
WINDOW_SCANS = 10


def pin_one_thread() -> None:
    """Every thread pool of the process to one thread (issue 11: on two cores one thread per scan was faster)."""
    try:
        from registration.threads import pin_threads
        pin_threads(1)
        return
    except ImportError:
        pass
    import cv2
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    cv2.setNumThreads(1)


def part_scans(name: str, count: int):
    """(database, [scan, ...]) of a part: the bolt's thesis scenes, or a zoo part's pile scenes."""
    from database.build import DatabaseConfig
    from database.cache import cached_database

    if name == "bolt":
        from benchmarks.scenes import scene_set
        from scanner.parts import bundled_bolt

        scenes = scene_set("thesis", count, 5000)
        bolt = bundled_bolt()
        database, _ = cached_database(bolt.mesh, scenes[0].scan.calibration,
                                      DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry), bolt.name)
        return database, [scene.scan for scene in scenes]
    from benchmarks.parts import SCENE_SETS, default_database_config, part_by_name, part_seed, scenes

    part = part_by_name(name)
    items = scenes(part, SCENE_SETS["pile"], count, part_seed(ZOO_SEED, part.name, "pile"))
    database, _ = cached_database(part.mesh, items[0][1].calibration, default_database_config(part), part.name)
    return database, [scan for _, scan, _ in items]


def time_scans(locator, scans, repeats: int) -> list[dict]:
    """Per scan: the fastest of `repeats` runs (its stages, wall and thread CPU ms) and the Python calls of one more."""
    rows = []
    locator.locate(scans[0])  # warm up: Open3D's first call, numba's compiled functions, the caches
    for scan in scans:
        best = None
        for _ in range(repeats):
            cpu = time.thread_time()
            result = locator.locate(scan)
            run = dict(result.timing_ms, cpu=(time.thread_time() - cpu) * 1e3, picks=len(result.picks))
            if best is None or run["total"] < best["total"]:
                best = run
        profile = cProfile.Profile()
        profile.enable()
        locator.locate(scan)
        profile.disable()
        best["calls"] = pstats.Stats(profile).total_calls
        rows.append(best)
    return rows


def summary(rows: list[dict]) -> dict:
    total = [r["total"] for r in rows]
    out = {stage: statistics.median(r.get(stage, 0.0) for r in rows) for stage in STAGES}
    out.update(p90=float(np.percentile(total, 90)), max=max(total), cpu=statistics.median(r["cpu"] for r in rows),
               calls=statistics.median(r["calls"] for r in rows), scans=len(rows))
    return out


def measure_parts(names: list[str], count: int, repeats: int) -> dict:
    """{part: {"templates": K, "rows": [...]}} timed in this process."""
    from registration.locate import Locator

    measured = {}
    for name in names:
        database, scans = part_scans(name, count)
        rows = time_scans(Locator(database), scans, repeats)
        measured[name] = {"templates": len(database), "rows": rows}
        print(f"{name}: {summary(rows)}", flush=True)
    return measured


def measure_checkout(checkout: Path, names: list[str], count: int, repeats: int) -> dict:
    """`measure_parts` by a checkout of binpick, in a subprocess with it first on the path."""
    env = dict(os.environ, BINPICK_LIBRARY=str(checkout), PYTHONPATH=str(checkout), OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1")
    command = [sys.executable, str(Path(__file__).resolve()), "--time-only", "--parts", ",".join(names),
               "--scans", str(count), "--repeats", str(repeats)]
    done = subprocess.run(command, env=env, cwd=checkout, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def fastest_turns(turns: list[dict]) -> dict:
    """One part's measurement from several turns of the same checkout: each scan's fastest run."""
    rows = [min(runs, key=lambda run: run["total"]) for runs in zip(*(turn["rows"] for turn in turns))]
    return {"templates": turns[0]["templates"], "rows": rows}


def measure_in_turns(checkout: Path, baseline: Path, names: list[str], count: int,
                     repeats: int) -> tuple[dict, dict]:
    """Each part timed by `checkout` and `baseline` in turns (A B B A, each in a subprocess): (measured, baseline)."""
    measured, before = {}, {}
    for name in names:
        turns = {checkout: [], baseline: []}
        for which in (checkout, baseline, baseline, checkout):
            turns[which].append(measure_checkout(which, [name], count, repeats)[name])
        measured[name], before[name] = fastest_turns(turns[checkout]), fastest_turns(turns[baseline])
        print(f"{name}: {summary(measured[name]['rows'])}; before: {summary(before[name]['rows'])}", flush=True)
    return measured, before


# -- 2. the coarse search against the number of templates --------------------------------------------------------------
@contextmanager
def scores_by_numpy():
    from registration import rough

    compiled = rough.placement_error
    rough.placement_error = rough.numpy_placement_error
    try:
        yield
    finally:
        rough.placement_error = compiled


def search_windows(locator, scans) -> list[tuple]:
    """The first search window (and reach) of each scan, as `rough_poses` cuts them."""
    from registration.rough import search_window
    from registration.segment import segment_topmost

    windows = []
    for scan in scans:
        state = locator.prepare(scan)
        candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.exclude,
                                    locator.config.spikes.max_spike_px)
        if candidate is None:
            continue
        windows.append(search_window(state.heights, state.searchable(), candidate.mask, locator.index,
                                     state.calibration, locator.config.rough))
    return windows


def index_of(index, features, chosen: np.ndarray, start_nodes: int):
    """The search index of the templates `chosen` (indices, repeats allowed) of `index`, with their view tree."""
    from database.tree import build_view_tree
    from registration.rough import SearchTree

    coarse = index.coarse.subset(chosen)
    tree = build_view_tree(features[chosen])
    return replace(index, coarse=coarse, view=None, tree=SearchTree.of(tree, coarse, start_nodes))


def min_ms(function, repeats: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeats):
        began = time.perf_counter()
        out = function()
        best = min(best, (time.perf_counter() - began) * 1e3)
    return best, out


def measure_scaling(count: int, repeats: int) -> list[dict]:
    """The coarse search's ms per window against the number of templates (see the module's description)."""
    from database.tree import view_features
    from registration.locate import Locator
    from registration.rough import coarse_search, tree_search

    database, scans = part_scans("plate", count)
    locator = Locator(database)
    config = locator.config.rough
    windows = search_windows(locator, scans[:WINDOW_SCANS])
    features = view_features(database.templates)
    rng = np.random.default_rng(0)
    rows = []
    for k in TEMPLATE_COUNTS:
        chosen = (rng.permutation(len(database))[:k] if k <= len(database)
                  else np.resize(rng.permutation(len(database)), k))
        index = index_of(locator.index, features, chosen, config.tree_start_nodes)
        tree_config = replace(config, search="tree")
        times = {"exhaustive": [], "numpy": [], "tree": []}
        missed = 0
        for window, reach in windows:
            ms, exhaustive = min_ms(lambda: coarse_search(index, window, reach, config), repeats)
            times["exhaustive"].append(ms)
            with scores_by_numpy():
                times["numpy"].append(min_ms(lambda: coarse_search(index, window, reach, config), 1)[0])
            ms, tree = min_ms(lambda: tree_search(index, window, reach, tree_config), repeats)
            times["tree"].append(ms)
            if len(exhaustive[0]):
                # a repeated template is the same view: compare what the templates show, not their numbers
                best_view = chosen[exhaustive[0][0]]
                missed += best_view not in set(chosen[tree[0]].tolist())
        row = {"templates": k, "windows": len(windows), "tree_missed": missed}
        row.update({name: statistics.median(values) for name, values in times.items()})
        rows.append(row)
        print(f"templates {k}: {row}", flush=True)
    return rows


def scaling_plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = [r["templates"] for r in rows]
    figure, axes = plt.subplots(figsize=(6.4, 4.2))
    for name, label in (("numpy", "exhaustive, scores by numpy (before)"), ("exhaustive", "exhaustive, compiled"),
                        ("tree", "view tree descent (misses, see table)")):
        axes.loglog(counts, [r[name] for r in rows], "o-", label=label)
    axes.set_xlabel("templates in the database")
    axes.set_ylabel("ms per search window (coarse step)")
    axes.set_title("Coarse search against the number of templates (plate, 79 x 79 px)")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend()
    figure.tight_layout()
    from scanner.files import atomic_output

    with atomic_output(path) as handle:
        figure.savefig(handle, format="png", dpi=110)
    plt.close(figure)


# -- the report ------------------------------------------------------------------------------------------------------
def parts_table(measured: dict, baseline: dict | None) -> str:
    head = ("| part | templates | scans | median ms | p90 ms | max ms | p90 / median | segment | ncc | icp "
            "| thread CPU ms | Python calls |")
    lines = [head + (" before: median ms | faster by |" if baseline else ""),
             "|---" * (12 + (2 if baseline else 0)) + "|"]
    for name, entry in measured.items():
        s = summary(entry["rows"])
        line = (f"| {name} | {entry['templates']} | {s['scans']} | {s['total']:.1f} | {s['p90']:.1f} | "
                f"{s['max']:.1f} | {s['p90'] / s['total']:.2f} | {s['segment']:.1f} | {s['ncc']:.1f} | "
                f"{s['icp']:.1f} | {s['cpu']:.1f} | {s['calls']:.0f} |")
        if baseline:
            before = summary(baseline[name]["rows"]) if name in baseline else None
            line += (f" {before['total']:.1f} | {before['total'] / s['total']:.2f}x |" if before else " | |")
        lines.append(line)
    return "\n".join(lines)


def scaling_table(rows: list[dict]) -> str:
    lines = ["| templates | windows | exhaustive, numpy scores (before) ms | exhaustive, compiled ms | "
             "view tree ms | view tree missed the best template |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['templates']} | {r['windows']} | {r['numpy']:.1f} | {r['exhaustive']:.1f} | "
                     f"{r['tree']:.1f} | {r['tree_missed']}/{r['windows']} |")
    return "\n".join(lines)


def throughput_section(count: int) -> str:
    """Batch throughput of `locate_batch` (``binpick locate``) over the bolt's scans with 1 and 2 worker processes."""
    try:
        from benchmarks.throughput import batch_throughput
    except ImportError:
        return "Batch throughput: benchmarks/throughput.py is not in this checkout."
    from benchmarks.scenes import scene_set

    database, _ = part_scans("bolt", count)
    paths = [scene.path for scene in scene_set("thesis", count, 5000)]
    runs = [batch_throughput(paths, database.source, workers) for workers in (1, 2)]
    lines = [f"{count} bolt scans (the `thesis` set) through `locate_batch`, each worker process pinned to one thread "
             "(benchmarks/throughput.py has the full comparison); 'running': from the first line written to the last.\n",
             "| workers | scans/s | ms per scan | first line s | scans/s running | load before, after |",
             "|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['workers']} | {r['scans_per_s']:.1f} | {r['ms_per_scan']:.0f} | {r['first_record_s']:.2f} | "
                     f"{r['running_scans_per_s']:.1f} | {r['load'][0]:.1f}, {r['load'][1]:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=10, help="scans per part")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--parts", default="bolt,nut,washer,dowel,bushing,bracket,plate,channel")
    parser.add_argument("--baseline", default=None, help="an older checkout of binpick to time on the same scans")
    parser.add_argument("--no-scaling", action="store_true")
    parser.add_argument("--no-throughput", action="store_true")
    parser.add_argument("--time-only", action="store_true", help=argparse.SUPPRESS)   # the baseline's subprocess
    parser.add_argument("--out", default=str(RESULTS / "locate_speed.md"))
    args = parser.parse_args(argv)
    names = args.parts.split(",")

    pin_one_thread()
    if args.baseline:
        measured, baseline = measure_in_turns(Path(__file__).resolve().parents[1], Path(args.baseline), names,
                                              args.scans, args.repeats)
    else:
        measured, baseline = measure_parts(names, args.scans, args.repeats), None
    if args.time_only:
        print(json.dumps(measured))
        return 0
    sections = [
        f"Per part: {args.scans} scans each (the bolt: the `thesis` scene set, seed 5000; the zoo's parts: the pile "
        f"scenes of benchmarks/parts.py from seed {ZOO_SEED}), every thread pool pinned to one thread, each scan "
        f"located {args.repeats} times and its fastest run kept; median, 90th percentile and maximum over the scans. "
        "Targets (issue 11): 20 ms for the bolt, 40 ms for any part, p90 at most twice the median; fewer than "
        f"2 000 Python calls a scan. The thesis took {THESIS_MS:.0f} ms a scan with 2 600 templates.",
        machine_line() + f" Load average at the start: {os.getloadavg()[0]:.1f}.",
        parts_table(measured, baseline),
    ]
    if baseline:
        sections.append(f"Before: the same scans timed in the same run by the checkout at `{args.baseline}` "
                        f"({baseline_commit(Path(args.baseline))}), each part by both checkouts in turns (this one, "
                        "the baseline, the baseline, this one; each in a subprocess), each scan's fastest turn kept.")
    if not args.no_scaling:
        rows = measure_scaling(args.scans, args.repeats)
        scaling_plot(rows, RESULTS / "locate_speed.png")
        sections += ["## The coarse search against the number of templates",
                     "The plate's templates (no symmetry, 79 x 79 px) 1 000, 5 000 and 20 000 at a time (a seeded "
                     "choice), 50 000 by repeating them; the first search window of each of its pile scenes; ms per "
                     "window, the fastest of the repeats, median over windows. 'Missed': windows where the view "
                     "tree's ranking does not hold the template the exhaustive search ranks first.",
                     scaling_table(rows), "![coarse search time against templates](locate_speed.png)"]
    if not args.no_throughput:
        sections += ["## Batch throughput", throughput_section(args.scans)]
    write_report(args.out, "Time per scan of locate", sections, " ".join(sys.argv))
    return 0


def baseline_commit(checkout: Path) -> str:
    try:
        done = subprocess.run(["git", "-C", str(checkout), "log", "-1", "--format=%h %s"], capture_output=True,
                              text=True, check=True)
        return done.stdout.strip()[:100]
    except (OSError, subprocess.CalledProcessError):
        return "not a git checkout"


if __name__ == "__main__":
    sys.exit(main())
