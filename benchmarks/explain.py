"""Why one scan of `benchmarks/parts.py` got the first pick it got: truth, candidates, searches, picks.

    .venv/bin/python benchmarks/explain.py channel crowded 1 --seed 1200000 [--picture out.png]

Reads the scene as `parts.py` simulated it (PART, SET, INDEX of the set, the report's
--seed and --count) and prints:

- every part of the ground truth: its pixel (row, col), height, how much of it is covered
  and seen, and whether it is pickable (nothing on it);
- every candidate `Locator.locate` segmented: its peak and which part the peak is on, its
  algorithm, its top and size, and which part most of its pixels are;
- every grouping searched (`LocateResult.searches`): the pose its search found, which part
  that pose is nearest (`match_pick`), its error (MSSD), and the depth check's verdict on
  it (confidence, covered, shadowed, seen through, unexplained, outline carried on,
  measured, sunk below the floor) with its `explanation_score`;
- the picks in their order, and the poses refused.

Read a miss here first, then tune: each miss has a cause in the method.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.parts import REPORT_SEED, SCENE_SETS, default_database_config, part_by_name, part_seed, scenes  # noqa
from database.cache import cached_database  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.match import match_pick  # noqa: E402
from registration.verify import PosedModel  # noqa: E402


def seen_instances(truth: dict, mesh, calibration) -> np.ndarray:
    """(H, W) int: at each pixel the id of the ground-truth part highest there seen from above, -1 off every part."""
    model = PosedModel(mesh)
    top = np.full(calibration.shape, -np.inf)
    ids = np.full(calibration.shape, -1)
    for instance in truth["instances"]:
        heights = model.heights(np.asarray(instance["pose"]), calibration)
        higher = np.isfinite(heights) & (heights > top)
        top[higher], ids[higher] = heights[higher], instance["id"]
    return ids


def majority(ids: np.ndarray, mask: np.ndarray) -> str:
    """The part most of `mask` lies on, and its share: "7 (82 %)"; "floor" where most lies on none."""
    values, counts = np.unique(ids[mask], return_counts=True)
    if not len(values):
        return "-"
    best = int(np.argmax(counts))
    name = "floor" if values[best] < 0 else str(values[best])
    return f"{name} ({counts[best] / counts.sum():.0%})"


def pose_line(estimate, truth: dict, database, locator: Locator, state) -> str:
    """Which part a pose is nearest, its error, and the depth check's verdict on it."""
    match = match_pick(estimate.pose, estimate.rough_pose, truth, database.mesh_vertices, database.mesh_symmetry)
    verdict = locator.verdict(state, estimate.pose)
    return (f"part {match.instance} {'free' if match.free else 'not free'} mssd {match.errors['mssd_mm']:.2f} mm | "
            f"confidence {verdict.confidence:.3f} covered {verdict.covered:.3f} shadowed {verdict.shadowed:.3f} "
            f"overhung {verdict.overhung:.3f} seen through {verdict.violated:.3f} unexplained {verdict.unexplained:.3f} "
            f"carried on {verdict.continued:.3f} measured {verdict.measured:.2f} sunk {verdict.sunk_mm:.1f} mm"
            f"{' ambiguous' if estimate.ambiguous else ''}{' doubtful' if locator.doubtful(estimate) else ''}")


def explain(part, set_name: str, index: int | str, seed: int, count: int, picture: str | None = None,
            sequences: int | None = None) -> None:
    scene_set = SCENE_SETS[set_name]
    if scene_set.sequence:
        count = sequences if sequences else max(1, count // scene_set.parts)
    items = scenes(part, scene_set, count, part_seed(seed, part.name, set_name))
    if isinstance(index, str):     # a scan's name: seq03-0004
        names = [path.stem for path, _, _ in items]
        if index not in names:
            raise SystemExit(f"{part.name}/{set_name} of seed {seed} has no scan {index} (it has {', '.join(names)})")
        index = names.index(index)
    if not 0 <= index < len(items):
        raise SystemExit(f"{part.name}/{set_name} of seed {seed} has {len(items)} scans: no scan {index}")
    path, scan, truth = items[index]
    calibration = scan.calibration
    database, _ = cached_database(part.mesh, calibration, default_database_config(part), part.name)
    locator = Locator(database)
    print(f"{path}  ({len(database)} templates)")
    ids = seen_instances(truth, part.mesh, calibration)
    for instance in truth["instances"]:
        pose = np.asarray(instance["pose"])
        print(f"  part {instance['id']:2d} at ({pose[1, 3] / calibration.y_pitch_mm:4.0f}, "
              f"{pose[0, 3] / calibration.x_pitch_mm:4.0f}) z {pose[2, 3]:5.1f} mm, covered "
              f"{instance['covered_fraction']:.2f}, seen {int((ids == instance['id']).sum()):5d} px"
              f"{'  PICKABLE' if instance['pickable'] else ''}")
    result = locator.locate(scan)
    state = locator.prepare(scan)     # the verdicts below are on the scan as prepared (before lower tops' spikes)
    for k, candidate in enumerate(result.candidates):
        print(f"candidate {k}: peak {candidate.peak} on part {ids[candidate.peak] if candidate.peak else '-'}, "
              f"algorithm {candidate.algorithm}, top {candidate.top_mm:.1f} mm, {candidate.area_px} px, "
              f"mostly part {majority(ids, candidate.mask)}")
        for search in (s for s in result.searches if s.candidate == k):
            mostly = majority(ids, search_mask(candidate, search))
            head = (f"    {search.grouping} ({search.pixels} px, mostly part {mostly}): "
                    f"{'ACCEPTED' if search.accepted else 'refused'}, score {search.score:.3f}")
            print(head + ("" if search.estimate is None else "\n      "
                          + pose_line(search.estimate, truth, database, locator, state)))
    for rank, pick in enumerate(result.picks):
        print(f"pick {rank}: {pose_line(pick, truth, database, locator, state)}")
    for pose in result.rejected:
        print(f"refused: {pose_line(pose, truth, database, locator, state)}")
    print("timing (ms):", {stage: round(ms) for stage, ms in result.timing_ms.items()})
    if picture:
        from registration.overlay import save_overlay

        print("picture:", save_overlay(scan, result, locator, picture, title=f"{part.name} {set_name} {path.stem}"))


def search_mask(candidate, search) -> np.ndarray:
    """The grouping a search was made on."""
    return next(g for g in candidate.groupings if candidate.name_of(g) == search.grouping)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("part", help="a zoo part's name (bolt: the bundled M8x16) or a mesh file")
    parser.add_argument("set", choices=list(SCENE_SETS))
    parser.add_argument("index", help="the scan's index in its set (crowded-0004: 4; seq00-0006: 6), or its name")
    parser.add_argument("--seed", type=int, default=REPORT_SEED, help="the report's seed (parts.py --seed)")
    parser.add_argument("--count", type=int, default=10, help="the report's --count")
    parser.add_argument("--sequences", type=int, default=None, help="the report's --sequences")
    parser.add_argument("--picture", default=None, help="write the overlay of the result here (PNG)")
    args = parser.parse_args(argv)
    index = int(args.index) if args.index.isdigit() else args.index
    explain(part_by_name(args.part), args.set, index, args.seed, args.count, args.picture, args.sequences)
    return 0


if __name__ == "__main__":
    sys.exit(main())
