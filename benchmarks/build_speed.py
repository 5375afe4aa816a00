"""Time to build and to load the bolt's databases, and to scan a simulated pile.

    .venv/bin/python benchmarks/build_speed.py [--repeats 5]

- build: the 5-degree thesis grid (2592 templates; target under 5 s) and the
  10-degree one (648), median of several builds; baseline in the same run: the same
  templates rendered one at a time (one raycast call per template), as a plain loop would;
- load: the saved 5-degree file (target: well under a second);
- scan: the virtual IVC-3D on 15 settled bolts, 200 x 200 px (target: under a second).
Writes benchmarks/results/build_speed.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import machine_line, write_report  # noqa: E402
from database.build import DatabaseConfig, build_database  # noqa: E402
from database.render import TemplateGrid, render_templates  # noqa: E402
from database.sampling import grid_rotations  # noqa: E402
from database.store import TemplateDatabase  # noqa: E402
from scanner.calibration import Calibration  # noqa: E402
from scanner.ivc3d import VirtualIVC3D  # noqa: E402
from scanner.parts import bundled_bolt  # noqa: E402
from scanner.pile import Bin, Pile  # noqa: E402


def timed(function, repeats: int) -> tuple[float, object]:
    """Median seconds of `repeats` calls, and the last result."""
    times, result = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - started)
    return statistics.median(times), result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "build_speed.md"))
    args = parser.parse_args(argv)
    bolt, calibration = bundled_bolt(), Calibration()
    rows = []
    build_database(bolt.mesh, calibration, DatabaseConfig(step_deg=30, symmetry=bolt.symmetry))  # warm up Open3D
    for step in (5.0, 10.0):
        config = DatabaseConfig(step_deg=step, symmetry=bolt.symmetry)
        seconds, db = timed(lambda: build_database(bolt.mesh, calibration, config, bolt.name), args.repeats)
        rows.append((f"build, {step:g} deg grid ({len(db)} templates)", seconds))
    rotations = grid_rotations(5.0)
    grid = TemplateGrid.for_part(float(np.linalg.norm(bolt.mesh.vertices, axis=1).max()), calibration)
    one_by_one, _ = timed(lambda: [render_templates(bolt.mesh, r[None], grid) for r in rotations], 1)
    rows.append((f"baseline: the same {len(rotations)} templates, one raycast call each", one_by_one))
    with tempfile.TemporaryDirectory() as folder:
        db5 = build_database(bolt.mesh, calibration, DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry), bolt.name)
        path = db5.save(Path(folder) / "bolt5.npz")
        seconds, _ = timed(lambda: TemplateDatabase.load(path), args.repeats)
        rows.append((f"load the 5 deg database ({path.stat().st_size / 2**20:.1f} MiB on disk)", seconds))
    pile = Pile(bolt, Bin.for_field_of_view(calibration.extent_mm))
    poses = pile.drop(15, rng=0)
    meshes = [bolt.mesh.copy().apply_transform(p) for p in poses] + [pile.bin.floor_mesh()]
    sensor = VirtualIVC3D(calibration)
    sensor.scan(meshes, rng=0)  # warm up
    seconds, _ = timed(lambda: sensor.scan(meshes, rng=1), args.repeats)
    rows.append(("virtual IVC-3D scan of 15 bolts, 200 x 200 px", seconds))
    seconds, _ = timed(lambda: Pile(bolt, pile.bin).drop(15, rng=2), max(1, args.repeats // 2))
    rows.append(("MuJoCo: drop and settle 15 bolts", seconds))
    table = "\n".join(["| what | median seconds |", "|---|---|", *(f"| {name} | {s:.3f} |" for name, s in rows)])
    ratio = rows[2][1] / rows[0][1]
    print(table)
    print(f"batched rendering is {ratio:.1f}x faster than one call per template")
    write_report(args.out, "Database build, load and simulated scan", [
        f"Median of {args.repeats} runs each. Targets: build of the 5 deg grid under 5 s, load well under 1 s, "
        f"a 15-bolt scan under 1 s. Batched rendering (all templates' rays in a few calls) is {ratio:.1f}x faster "
        "than one raycast call per template, measured in the same run.",
        machine_line(), table], " ".join(sys.argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
