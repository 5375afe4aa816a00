"""The first pick for every part of the zoo, over scene sets a user meets.

    .venv/bin/python benchmarks/parts.py [--parts bolt,nut,...] [--sets pile,rim,...] [--count 20] [--seed 1100000]
    .venv/bin/python benchmarks/parts.py --model part.stl --sets pile --count 10 --seed 100 --verbose  # develop

Scenes are simulated independently of binpick's own settings as the issue tried them:
the camera on -y at 25 deg, 0.06 mm noise, spikes and dropouts, the thesis's 43 pulses per
profile. Scene sets: a random pile; the same with a 12 mm bin rim in view; a crowded
bin; parts standing on their axis (parts that have one); a sequence emptied part by
part with the rim in view (thesis Test 1). The database is what `build-db` makes with
its defaults for the part's mesh (symmetry detected, step chosen by build-db).

A first pick is right when it is a part nothing lies on and every vertex of the
model lies within 1 mm of the truth, least over the part's symmetries (MSSD); for the
bundled bolt, as in `benchmarks/accuracy.py`, its origin within 0.5 mm and its axis
within 2 deg. It is confidently wrong when it is returned but not within ADD-S 10 % of
the diameter of a part that can be picked (nothing on it, or the topmost). In a
sequence, every scan that still holds a free part should get a pick.
Writes benchmarks/results/parts.md. Read a miss with `benchmarks/explain.py PART SET INDEX --seed SEED`.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import machine_line, write_report  # noqa: E402
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cached_database  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.match import match_pick  # noqa: E402
from scanner.io import read_scan  # noqa: E402
from scanner.ivc3d import IVC3DConfig  # noqa: E402
from scanner.pile import Bin  # noqa: E402
from scanner.scene import SceneConfig, load_ground_truth, simulate_piles, simulate_sequence  # noqa: E402

CACHE = Path(__file__).resolve().parent / "cache" / "parts"
RIGHT_MSSD_MM = 1.0
BOLT_MM, BOLT_DEG = 0.5, 2.0
LOOSE_FRACTION = 0.10
SENSOR = IVC3DConfig(camera_side=-1, triangulation_angle_deg=25.0, noise_sigma_mm=0.06)
RIM_MM = 12.0
# Development used seeds 100-999 and, for the bracket, the plate and the channel, report runs from 70000, 80000,
# 90000, 110000, 120000 and 130000 whose misses were then read (December 2026); the report runs on seeds from 140000,
# each read after it was reported (140000-180000 and 300000-1000000 are development now; 1000000 was reported on
# at da7ae33, then its misses read; 1100000, reported on at bf748df, was read from 2026-12-22 and is development now;
# 1200000, reported on at 949f2c2, was read on 2026-12-24; 1300000 was reported on at 354007b, its misses read
# after; development now; 1400000 was reported on at 1875550 (2026-12-24) and read on 2026-12-24 (the day's third
# session): development now; 1500000 was reported on at ed7b03f (that session), then read; 1600000 was reported on
# at 61067ef (the same session); 1700000 was reported on at 014f60f (against d78d3d4) in the day's fourth session
# and read in it; 1800000 was reported on at 2faad00 (against 014f60f) at its end; 1900000 at 92e2f42 (against
# 3c65ce4, 2026-12-24, the day's fifth session), its bracket misses read after; 2000000 at 4580748 (against
# 555ef26, the same session); 2100000 at a5c6b4c (against 73f94db, the day's sixth session, with --sequences 5), its
# misses read after; 2200000 at f76c7cf (against 254d656, the same session, --sequences 5), its misses not read;
# 2300000 at 906594d and ccd77df (the day's seventh session), read after; 2400000 at c128d85 (2026-12-24, the
# eighth), read after; 2500000 at 8f5ccc5 (2026-12-25, the ninth), read after; 2600000 at b17487c (2026-12-25,
# the tenth), read after; 2700000 at d8888bd (2026-12-25, the eleventh), read after; 2800000 at bb70c66 (the
# twelfth), read after; 2900000 at aa4a3cf (the thirteenth), read after; 3000000 at 2a6021c (the fourteenth), read
# after; 3100000 is the next report's).
# A report's part seeds run from
# its seed to seed + 74000 (`part_seed`): the next report's seed lies beyond them. The scenes of a seed are the same
# only with the library versions constraints.txt pins: the reports before 500000 were made with an older MuJoCo.
REPORT_SEED = 3100000


@dataclass(frozen=True)
class SceneSet:
    name: str
    parts: int
    bin_walls: bool = False
    crowded: bool = False
    standing: int = 0
    sequence: bool = False

    def config(self, part_count: int, calibration=None) -> SceneConfig:
        config = SceneConfig(parts=part_count, sensor=SENSOR)
        extent = config.calibration.extent_mm
        bin = Bin.for_field_of_view(extent, wall_height_mm=RIM_MM)
        if self.crowded:
            bin = Bin(bin.centre_mm, (0.75 * bin.inner_size_mm[0], 0.75 * bin.inner_size_mm[1]), bin.floor_z_mm,
                      RIM_MM, bin.wall_thickness_mm)
        return replace(config, bin=bin, bin_walls=self.bin_walls, standing=min(self.standing, part_count))


SCENE_SETS = {
    "pile": SceneSet("pile", parts=10),
    "rim": SceneSet("rim", parts=10, bin_walls=True),
    "crowded": SceneSet("crowded", parts=14, crowded=True),
    "standing": SceneSet("standing", parts=8, standing=3),
    "sequence": SceneSet("sequence", parts=8, bin_walls=True, sequence=True),
}


def part_by_name(name: str):
    """A zoo part, or a part from a mesh file."""
    if Path(name).suffix.lower() in (".stl", ".obj", ".ply", ".off"):
        from database.mesh import load_part

        return load_part(name)
    from scanner.zoo import zoo_part

    return zoo_part(name)


def part_seed(seed: int, part_name: str, set_name: str) -> int:
    """The first seed of a part's scene set: the same whichever parts and sets a run takes."""
    from scanner.zoo import ZOO

    names = [entry.build().name if name == "bolt" else name for name, entry in ZOO.items()]
    i = names.index(part_name) if part_name in names else len(names)
    return seed + 1000 * (10 * i + list(SCENE_SETS).index(set_name))


def can_stand(part) -> bool:
    return part.symmetry.order != 1


def scenes(part, scene_set: SceneSet, count: int, seed: int):
    """Cached scans (PNG, calibration, ground truth) of one scene set: `count` piles, or one sequence per count."""
    folder = CACHE / f"{part.name}-{scene_set.name}-{seed}-{count}"
    pngs = sorted(folder.glob("*.png")) if folder.exists() else []
    if not pngs:
        folder.mkdir(parents=True, exist_ok=True)
        config = scene_set.config(scene_set.parts)
        if scene_set.sequence:
            for k in range(count):
                for scene in simulate_sequence(seed + k, config, part, prefix=f"seq{k:02d}-"):
                    scene.write(folder)
        else:
            for scene in simulate_piles(count, seed, config, part, prefix=f"{scene_set.name}-"):
                scene.write(folder)
        pngs = sorted(folder.glob("*.png"))
    return [(p, read_scan(p), load_ground_truth(p)) for p in pngs]


def judge(pick, truth: dict, database, bolt: bool) -> dict:
    match = match_pick(pick.pose, pick.rough_pose, truth, database.mesh_vertices, database.mesh_symmetry)
    errors = match.errors
    if bolt:
        close = errors["translation_mm"] < BOLT_MM and errors["axis_deg"] < BOLT_DEG
    else:
        close = errors["mssd_mm"] < RIGHT_MSSD_MM
    loose = errors["add_s_mm"] < LOOSE_FRACTION * database.part_diameter_mm
    return {"right": close and match.free, "wrong": not (loose and match.pickable), "free": match.free,
            "instance": match.instance, "mssd_mm": errors["mssd_mm"], "rough_mssd_mm": None,
            "translation_mm": errors["translation_mm"], "rotation_deg": errors["rotation_deg"],
            "confidence": pick.confidence, "ambiguous": pick.ambiguous}


def evaluate(part, scene_set: SceneSet, count: int, seed: int, verbose: bool = False,
             step_deg: float | None = None) -> dict:
    items = scenes(part, scene_set, count, seed)
    calibration = items[0][1].calibration
    started = time.perf_counter()
    config = default_database_config(part)
    if step_deg is not None:
        config = replace(config, step_deg=step_deg)
    database, _ = cached_database(part.mesh, calibration, config, part.name)
    build_s = time.perf_counter() - started
    locator = Locator(database)
    bolt = part.name == "M8x16"
    rows = []
    for path, scan, truth in items:
        began = time.perf_counter()
        result = locator.locate(scan)
        row = {"scene": path.stem, "ms": (time.perf_counter() - began) * 1e3, "picked": bool(result.picks),
               "has_free": any(r["pickable"] for r in truth["instances"]), "right": False, "wrong": False}
        if result.picks:
            row.update(judge(result.picks[0], truth, database, bolt))
        rows.append(row)
        if verbose and not row["right"]:
            detail = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()
                      if k in ("instance", "free", "mssd_mm", "translation_mm", "rotation_deg", "confidence",
                               "ambiguous")}
            print(f"  {part.name}/{scene_set.name}/{path.stem}: {'pick' if row['picked'] else 'no pick'} {detail}",
                  flush=True)
    return {"part": part.name, "set": scene_set.name, "rows": rows, "templates": len(database),
            "sampling": database.header["sampling"], "symmetry": database.symmetry.describe(), "build_s": build_s}


def default_database_config(part) -> DatabaseConfig:
    """What `build-db` does for this part's mesh with no options (the bundled bolt: its declared symmetry)."""
    if part.name == "M8x16":
        return DatabaseConfig(symmetry=part.symmetry)
    return DatabaseConfig()


def summarize(rows: list[dict]) -> dict:
    n = max(len(rows), 1)
    with_free = [r for r in rows if r["has_free"]]
    ms = [r["ms"] for r in rows] or [float("nan")]
    return {"scans": len(rows), "right": sum(r["right"] for r in rows) / n, "wrong": sum(r["wrong"] for r in rows) / n,
            "none": sum(not r["picked"] for r in rows) / n,
            "free_picked": sum(r["picked"] for r in with_free) / max(len(with_free), 1),
            "ambiguous": sum(r.get("ambiguous", False) for r in rows) / n,
            "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90))}


def table(results: list[dict]) -> str:
    lines = ["| part | scene set | templates | scans | right | confidently wrong | no pick | "
             "first pick flagged ambiguous | scans with a free part that got a pick | median ms | p90 ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for result in results:
        s = summarize(result["rows"])
        lines.append(f"| {result['part']} | {result['set']} | {result['templates']} | {s['scans']} | {s['right']:.1%} | "
                     f"{s['wrong']:.1%} | {s['none']:.1%} | {s['ambiguous']:.1%} | {s['free_picked']:.1%} | "
                     f"{s['median_ms']:.0f} | "
                     f"{s['p90_ms']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default=None, help="comma-separated zoo parts (default: the whole zoo)")
    parser.add_argument("--model", default=None, help="a mesh file instead of the zoo (development)")
    parser.add_argument("--sets", default=",".join(SCENE_SETS), help="comma-separated scene sets")
    parser.add_argument("--count", type=int, default=20, help="piles per set (sequences: one per 8 counted)")
    parser.add_argument("--sequences", type=int, default=None,
                        help="sequences emptied per part instead (each some 8 scans; sequence k is seed + k)")
    parser.add_argument("--seed", type=int, default=REPORT_SEED)
    parser.add_argument("--verbose", action="store_true", help="print every scan that is not right")
    parser.add_argument("--step", type=float, default=None, help="database step (default: build-db's)")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "parts.md"))
    parser.add_argument("--no-report", action="store_true")
    args = parser.parse_args(argv)
    if args.model:
        parts = [part_by_name(args.model)]
    else:
        from scanner.zoo import ZOO

        parts = [part_by_name(name) for name in (args.parts.split(",") if args.parts else ZOO)]
    results = []
    for part in parts:
        for name in args.sets.split(","):
            scene_set = SCENE_SETS[name]
            if scene_set.standing and not can_stand(part):
                continue
            count = args.count
            if scene_set.sequence:
                count = args.sequences if args.sequences else max(1, args.count // scene_set.parts)
            results.append(evaluate(part, scene_set, count, part_seed(args.seed, part.name, name), args.verbose,
                                    args.step))
            print(table(results[-1:]).splitlines()[-1], flush=True)
    text = table(results)
    print(text)
    if not args.no_report:
        databases = sorted({(r["part"], r["templates"], r["symmetry"], r["sampling"]["kind"],
                             r["sampling"]["step_deg"]) for r in results})
        write_report(args.out, "The first pick for every part", [
            __doc__.split("\n\n", 2)[2].strip(),
            f"Seeds from {args.seed}, {args.count} piles per set"
            + (f", {args.sequences} sequences per part." if args.sequences else "."),
            "Databases (build-db's defaults): " + "; ".join(
                f"{p}: {n} templates, {kind} at {step:g} deg, symmetry {sym}" for p, n, sym, kind, step in databases),
            machine_line(), text], " ".join(sys.argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
