"""Accuracy of the first pick over scene sets that vary the simulator's settings.

    .venv/bin/python benchmarks/accuracy.py [--count 30] [--sets thesis,rim,...] [--step 5]

For every scan the first pick is matched with the ground truth. It is right (strict)
when its origin lies within 0.5 mm and its axis within 2 degrees of a bolt nothing
lies on (the issue's target: 99 %), and confidently wrong when it is returned but is
not within ADD-S 10 % of the diameter of a pickable bolt (target: at most 0.5 %).
Writes benchmarks/results/accuracy.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import machine_line, write_report  # noqa: E402
from benchmarks.scenes import SCENE_SETS, scene_set  # noqa: E402
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cached_database  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.match import match_pick  # noqa: E402
from scanner.parts import bundled_bolt  # noqa: E402

STRICT_MM, STRICT_DEG = 0.5, 2.0
LOOSE_FRACTION = 0.10


def evaluate_set(name: str, count: int, seed: int, step: float, verbose: bool = False) -> dict:
    scenes = scene_set(name, count, seed)
    bolt = bundled_bolt()
    calibration = scenes[0].scan.calibration
    database, _ = cached_database(bolt.mesh, calibration, DatabaseConfig(step_deg=step, symmetry=bolt.symmetry),
                                  bolt.name)
    locator = Locator(database)
    rows = []
    for scene in scenes:
        started = time.perf_counter()
        result = locator.locate(scene.scan)
        elapsed = (time.perf_counter() - started) * 1e3
        row = {"scene": scene.name, "ms": elapsed, "status": "ok" if result.picks else "none",
               "strict": False, "free_strict": False, "wrong": False}
        if result.picks:
            pick = result.picks[0]
            match = match_pick(pick.pose, pick.rough_pose, scene.truth, database.mesh_vertices, database.symmetry)
            loose = match.errors["add_s_mm"] < LOOSE_FRACTION * database.part_diameter_mm
            close = match.errors["translation_mm"] < STRICT_MM and match.errors["axis_deg"] < STRICT_DEG
            row.update(strict=close and match.free, topmost_or_free=close and match.pickable,
                       wrong=not (loose and match.pickable), free=match.free, errors=match.errors,
                       confidence=pick.confidence, segmentation=pick.segmentation)
        rows.append(row)
        if verbose and not row["strict"]:
            print(f"  {name}/{scene.name}: {row['status']} free={row.get('free')} "
                  f"errors={ {k: round(v, 2) for k, v in row.get('errors', {}).items() if 'add' not in k} } "
                  f"confidence={row.get('confidence')}")
    return {"set": name, "rows": rows}


def set_seed(seed: int, name: str) -> int:
    """The first seed of scene set `name`: by its place in `SCENE_SETS`, so that `--sets rim` gives the rim scenes
    of the full run."""
    if name not in SCENE_SETS:
        raise SystemExit(f"unknown scene set {name!r}; the sets are {', '.join(SCENE_SETS)}")
    return seed + 1000 * list(SCENE_SETS).index(name)


def summarize(rows: list[dict]) -> dict:
    n = len(rows)
    picked = [r for r in rows if r["status"] == "ok"]
    return {
        "scans": n,
        "strict": sum(r["strict"] for r in rows) / n,
        "strict_topmost_or_free": sum(r.get("topmost_or_free", False) for r in rows) / n,
        "wrong": sum(r["wrong"] for r in rows) / n,
        "none": sum(r["status"] == "none" for r in rows) / n,
        "median_mm": float(np.median([r["errors"]["translation_mm"] for r in picked])) if picked else float("nan"),
        "median_deg": float(np.median([r["errors"]["axis_deg"] for r in picked])) if picked else float("nan"),
        "rough_median_mm": float(np.median([r["errors"]["rough_translation_mm"] for r in picked])) if picked else
        float("nan"),
        "rough_median_deg": float(np.median([r["errors"]["rough_axis_deg"] for r in picked])) if picked else
        float("nan"),
        "median_ms": float(np.median([r["ms"] for r in rows])),
    }


def table(results: list[dict]) -> str:
    lines = ["| scene set | scans | right (0.5 mm, 2 deg, free) | right (topmost or free) | confidently wrong | "
             "no pick | median error refined (rough) | median ms/scan |",
             "|---|---|---|---|---|---|---|---|"]
    everything = []
    for result in results + [{"set": "**all**", "rows": None}]:
        rows = result["rows"] if result["rows"] is not None else everything
        if result["rows"] is not None:
            everything += rows
        s = summarize(rows)
        lines.append(f"| {result['set']} | {s['scans']} | {s['strict']:.1%} | {s['strict_topmost_or_free']:.1%} | "
                     f"{s['wrong']:.1%} | {s['none']:.1%} | {s['median_mm']:.3f} mm, {s['median_deg']:.2f} deg "
                     f"({s['rough_median_mm']:.2f} mm, {s['rough_median_deg']:.1f} deg) | {s['median_ms']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=30, help="scenes per set")
    # Seeds 5000 on were the scenes binpick was developed against; 9000 on were held out until their misses
    # were studied and fixed, and 20000 on until the doubt threshold was last set (December 2026). The report
    # measures fresh ones.
    # 40000 on were the fresh seeds of the report of 2026-12-14; 50000 on, of 2026-12-15 (before and after that
    # session's changes, in the same session); they and 60000 on were read on 2026-12-21 (development now); 70000 on
    # were the fresh seeds of the report at b0c65a4 (reported on since), 80000 on those of the report after it, 90000
    # on those of the report at 8c1095f (2026-12-22), 100000 on those of the report at da7ae33, 110000 on those
    # of the report at bf748df (2026-12-22), 120000 on those of the report at 949f2c2, 130000 on those of the
    # report at 354007b (2026-12-24), 140000 on those of the report at 1875550 (2026-12-24, the day's second
    # session), 150000 on those of the report at ed7b03f (the day's third) and 160000 on those of the report at
    # 61067ef (the same session; the default, which makes accuracy.md again), 170000 and 180000 on those of the
    # reports at 014f60f and 2faad00 (the day's fourth session), 190000 and 200000 on those of the reports at
    # 92e2f42 and 4580748 (the day's fifth), 210000 and 220000 on those of the reports at 73f94db and a5c6b4c, and
    # 254d656 and f76c7cf (the day's sixth), 230000 on those of the reports at 906594d and ccd77df (the seventh),
    # 240000 on those of the reports at c128d85 and 541757a (the eighth), 250000 on those of the reports at 8f5ccc5
    # and c40cc05 (2026-12-25, the ninth), 260000 on those of the reports at b17487c and after it (the tenth), 270000
    # on those of the reports at d8888bd and after it (the eleventh), 280000 on those of the reports at bb70c66 and
    # after it (the twelfth), 290000 on those of the reports at aa4a3cf and after it (the thirteenth), 300000 on those
    # of the reports at 2a6021c and after it (the fourteenth). The next fresh ones: 310000 on.
    parser.add_argument("--seed", type=int, default=160000)
    parser.add_argument("--sets", default=",".join(SCENE_SETS), help="comma-separated scene sets")
    parser.add_argument("--step", type=float, default=5.0, help="database step in degrees")
    parser.add_argument("--verbose", action="store_true", help="print every scan that is not right")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "accuracy.md"))
    parser.add_argument("--no-report", action="store_true", help="print only, write no report")
    args = parser.parse_args(argv)
    results = []
    for name in args.sets.split(","):
        results.append(evaluate_set(name, args.count, set_seed(args.seed, name), args.step, args.verbose))
        print(table(results[-1:]).splitlines()[-2], flush=True)
    text = table(results)
    print(text)
    if not args.no_report:
        write_report(args.out, "Accuracy of the first pick", [
            f"Scene sets of `benchmarks/scenes.py`, {args.count} scans each (seeds from {args.seed}), database step "
            f"{args.step:g} deg. Right: origin within {STRICT_MM} mm and axis within {STRICT_DEG} deg of a bolt "
            "nothing lies on (or, second column, of the topmost bolt). Confidently wrong: a pick that is not within "
            f"ADD-S {LOOSE_FRACTION:.0%} of the diameter of a pickable bolt.",
            machine_line(), text], " ".join(sys.argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
