"""Time per scan of `locate` with the 5-degree database (2592 templates), split by stage.

    .venv/bin/python benchmarks/locate_speed.py [--scans 20] [--repeats 3]

Every scan is located `repeats` times and the median taken; the table gives the
median over scans of each stage. In the same run, on the same candidates, a baseline
is timed: the thesis's comparison written plainly with OpenCV, ``matchTemplate``
(TM_CCOEFF_NORMED, the thesis's ``normxcorr2``) of every template over the search
window at full resolution, which binpick replaces by its coarse-to-fine search. The
thesis's Matlab took 20.45 s per scan with 2600 templates. Writes
benchmarks/results/locate_speed.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import machine_line, write_report  # noqa: E402
from benchmarks.scenes import scene_set  # noqa: E402
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cached_database  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.segment import segment_topmost  # noqa: E402
from scanner.parts import bundled_bolt  # noqa: E402

THESIS_SECONDS = {690: 5.523, 2600: 20.45}
STAGES = ("segment", "ncc", "icp", "total")


def exhaustive_match_ms(locator: Locator, scan) -> float:
    """Milliseconds to correlate every template with the candidate's search window by cv2.matchTemplate."""
    import cv2

    state = locator.prepare(scan)
    candidate = segment_topmost(state.heights, state.calibration, locator.config.segment, state.exclude)
    if candidate is None:
        return float("nan")
    db = locator.database
    h, w = db.template_shape
    rows, cols = np.nonzero(candidate.mask)
    reach = int(np.ceil(locator.config.rough.search_mm / scan.calibration.x_pitch_mm))
    r0, c0 = int(rows.mean()) - h // 2 - reach, int(cols.mean()) - w // 2 - reach
    heights = np.where(np.isfinite(state.heights), state.heights, 0.0)
    padded = np.pad(heights, h + reach)
    window = padded[r0 + h + reach:r0 + 2 * h + 3 * reach, c0 + h + reach:c0 + 2 * w + 3 * reach].astype(np.float32)
    started = time.perf_counter()
    for k in range(len(db)):
        cv2.matchTemplate(window, db.depth[k], cv2.TM_CCOEFF_NORMED, mask=db.mask[k].astype(np.float32))
    return (time.perf_counter() - started) * 1e3


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=5000)
    parser.add_argument("--baseline-scans", type=int, default=5, help="scans to time the exhaustive baseline on")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "locate_speed.md"))
    args = parser.parse_args(argv)

    scenes = scene_set("thesis", args.scans, args.seed)
    bolt = bundled_bolt()
    database, _ = cached_database(bolt.mesh, scenes[0].scan.calibration,
                                  DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry), bolt.name)
    locator = Locator(database)
    locator.locate(scenes[0].scan)  # warm up Open3D and the caches
    per_scan = {stage: [] for stage in STAGES}
    for scene in scenes:
        runs = [locator.locate(scene.scan).timing_ms for _ in range(args.repeats)]
        for stage in STAGES:
            per_scan[stage].append(statistics.median(run[stage] for run in runs))
    medians = {stage: statistics.median(values) for stage, values in per_scan.items()}
    p90 = float(np.percentile(per_scan["total"], 90))
    baseline = [exhaustive_match_ms(locator, scene.scan) for scene in scenes[:args.baseline_scans]]
    baseline_ms = statistics.median(b for b in baseline if np.isfinite(b))
    thesis_ms = THESIS_SECONDS[2600] * 1e3
    table = "\n".join([
        "| stage | median ms per scan |", "|---|---|",
        *(f"| {stage} | {medians[stage]:.1f} |" for stage in STAGES),
        f"| total, 90th percentile | {p90:.1f} |",
    ])
    comparison = "\n".join([
        "| comparison (same run, same scans) | ms per scan | binpick is faster by |", "|---|---|---|",
        f"| binpick, whole scan (segmentation, NCC, ICP, depth check) | {medians['total']:.1f} | 1x |",
        f"| NCC of all {len(database)} templates by cv2.matchTemplate at full resolution "
        f"(median of {len(baseline)} scans, NCC only) | {baseline_ms:.0f} | {baseline_ms / medians['total']:.1f}x |",
        f"| the thesis, Matlab 2012, 2600 templates | {thesis_ms:.0f} | {thesis_ms / medians['total']:.0f}x |",
    ])
    print(table)
    print(comparison)
    write_report(args.out, "Time per scan of locate", [
        f"{args.scans} scans of the `thesis` scene set (15 bolts, 200 x 200 px), database of {len(database)} "
        f"templates (5 deg grid), each scan located {args.repeats} times and the median taken. Targets: under "
        "100 ms per scan (issue), 20 ms (DESIGN.md).",
        machine_line(), table, comparison], " ".join(sys.argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
