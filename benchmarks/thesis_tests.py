"""The thesis's two tests (§4), reproduced on simulated piles, with the pose errors it could not measure.

    .venv/bin/python benchmarks/thesis_tests.py [--sequences 7] [--piles 100] [--quick]

- Test 1: a pile of 15 bolts; binpick picks, the bolt it picked is taken out, the pile
  settles and is scanned again, until the bin is empty (a wrong or missing pick takes
  out the topmost bolt nothing lies on, and counts as a failure);
- Test 2: 10 independent random piles, one pick each.

Each with the 10-degree database (648 templates, the thesis's "690") and the
5-degree one (2592, its "2600"). The first sequence and the first 10 piles are
printed in the thesis's form (scan, which segmentation algorithm found the part, best
NCC %, time) with the pose errors; then both tests run on more piles for a success
rate that means something. Writes benchmarks/results/thesis_tests.md.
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
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cached_database  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.match import match_pick  # noqa: E402
from scanner.parts import bundled_bolt  # noqa: E402
from scanner.pile import Pile  # noqa: E402
from scanner.scene import SceneConfig, scan_pile, simulate_piles  # noqa: E402

STRICT_MM, STRICT_DEG = 0.5, 2.0
# The thesis's averages (Tables 4-6): best match % and seconds per scan.
THESIS = {("Test 1", 648): (81.34, 5.523), ("Test 1", 2592): (82.13, 20.45), ("Test 2", 648): (80.90, 7.27)}


def judge(locator: Locator, scene) -> dict:
    """Locate the first pick of one scene and score it against the ground truth."""
    started = time.perf_counter()
    result = locator.locate(scene.scan)
    row = {"ms": (time.perf_counter() - started) * 1e3, "picked": None, "right": False}
    if result.picks:
        pick = result.picks[0]
        db = locator.database
        match = match_pick(pick.pose, pick.rough_pose, scene.truth, db.mesh_vertices, db.symmetry)
        row.update(picked=match.instance, algorithm=pick.segmentation, ncc=100 * pick.ncc,
                   translation=match.errors["translation_mm"], axis=match.errors["axis_deg"],
                   rough_translation=match.errors["rough_translation_mm"], rough_axis=match.errors["rough_axis_deg"],
                   right=bool(match.free and match.errors["translation_mm"] < STRICT_MM
                              and match.errors["axis_deg"] < STRICT_DEG))
    return row


def test_one(locator: Locator, seed: int, config: SceneConfig, part) -> list[dict]:
    """One pile emptied by binpick's own picks."""
    rng = np.random.default_rng(seed)
    pile = Pile(part, config.resolved_bin(), config.pile)
    poses = pile.drop(config.parts, rng)
    rows = []
    while len(poses):
        scene = scan_pile(part, poses, config, rng, f"seq{seed}-{len(rows) + 1:02d}", seed)
        row = judge(locator, scene)
        rows.append(row)
        truth = scene.truth
        fallback = truth["pick_order"][0] if truth["pick_order"] else int(np.argmax(poses[:, 2, 3]))
        poses = pile.remove(row["picked"] if row["right"] else fallback)
    return rows


def test_two(locator: Locator, count: int, seed: int, config: SceneConfig, part) -> list[dict]:
    return [judge(locator, scene) for scene in simulate_piles(count, seed, config, part)]


def thesis_table(rows: list[dict], title: str) -> str:
    lines = [f"**{title}**", "",
             "| scan | which algorithm found the object | best match [%] | time [ms] | origin error [mm] | "
             "axis error [deg] | rough: origin [mm], axis [deg] | right |",
             "|---|---|---|---|---|---|---|---|"]
    for k, row in enumerate(rows, start=1):
        if row["picked"] is None:
            lines.append(f"| {k} | - | - | {row['ms']:.0f} | - | - | - | no pick |")
            continue
        lines.append(f"| {k} | {row['algorithm']} | {row['ncc']:.2f} | {row['ms']:.0f} | {row['translation']:.3f} | "
                     f"{row['axis']:.2f} | {row['rough_translation']:.2f}, {row['rough_axis']:.1f} | "
                     f"{'yes' if row['right'] else 'no'} |")
    return "\n".join(lines)


def summary(rows: list[dict]) -> dict:
    picked = [r for r in rows if r["picked"] is not None]
    return {"scans": len(rows), "right": sum(r["right"] for r in rows) / len(rows),
            "ncc": statistics.mean(r["ncc"] for r in picked) if picked else float("nan"),
            "ms": statistics.median(r["ms"] for r in rows),
            "translation": statistics.median(r["translation"] for r in picked) if picked else float("nan"),
            "axis": statistics.median(r["axis"] for r in picked) if picked else float("nan")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequences", type=int, default=7, help="Test 1 piles emptied (15 scans each)")
    parser.add_argument("--piles", type=int, default=100, help="Test 2 independent piles")
    parser.add_argument("--seed", type=int, default=2012)
    parser.add_argument("--quick", action="store_true", help="1 sequence and 10 piles only")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "thesis_tests.md"))
    args = parser.parse_args(argv)
    if args.quick:
        args.sequences, args.piles = 1, 10
    part, config = bundled_bolt(), SceneConfig()
    sections, totals = [], []
    for step in (10.0, 5.0):
        database, _ = cached_database(part.mesh, config.calibration, DatabaseConfig(step_deg=step,
                                                                                      symmetry=part.symmetry), part.name)
        locator = Locator(database)
        locator.locate(next(simulate_piles(1, args.seed, config, part)).scan)  # warm up
        sequences = [test_one(locator, args.seed + k, config, part) for k in range(args.sequences)]
        piles = test_two(locator, args.piles, args.seed + 100, config, part)
        n = len(database)
        sections.append(thesis_table(sequences[0], f"Test 1 with {n} templates: one pile of 15 bolts emptied"))
        sections.append(thesis_table(piles[:10], f"Test 2 with {n} templates: 10 independent piles"))
        for name, rows in (("Test 1", [r for s in sequences for r in s]), ("Test 2", piles)):
            s = summary(rows)
            thesis = THESIS.get((name, n))
            totals.append(f"| {name} | {n} | {s['scans']} | {s['right']:.1%} | {s['translation']:.3f} mm, "
                          f"{s['axis']:.2f} deg | {s['ncc']:.2f} % | {s['ms']:.0f} ms | "
                          + (f"{thesis[0]:.2f} % | {thesis[1]:.2f} s (\"100 %\" by eye) |" if thesis else "- | - |"))
            print(totals[-1], flush=True)
    total_table = "\n".join([
        "| test | templates | scans | right (0.5 mm, 2 deg, free) | median error | mean best NCC | median time | "
        "thesis: mean best match | thesis: time per scan |", "|---|---|---|---|---|---|---|---|---|", *totals])
    print(total_table)
    write_report(args.out, "The thesis's tests, reproduced", [
        f"Test 1: {args.sequences} piles of 15 bolts emptied by binpick's own picks ({args.sequences * 15} scans); "
        f"Test 2: {args.piles} independent piles. Simulated with the thesis's scanner settings (2 px/mm, camera at "
        "30 deg); seeds from " f"{args.seed}. 'Right' asks what the thesis could not measure: the pick's origin within "
        f"{STRICT_MM} mm and axis within {STRICT_DEG} deg of a bolt nothing lies on.",
        machine_line(), total_table, *sections], " ".join(sys.argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
