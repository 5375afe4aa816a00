"""Small seeded inputs that several test modules share."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from click.testing import CliRunner


def simulated_workspace(folder: Path, count: int, parts: int, seed: int) -> Path:
    """`folder` with `count` simulated scans of `parts` bolts (``scans/``) and a 10-degree bolt database
    (``db.npz``), both made through the command line."""
    from registration.cli import main

    runner = CliRunner()
    result = runner.invoke(main, ["simulate", "-o", str(folder / "scans"), "--count", str(count), "--seed", str(seed),
                                  "--parts", str(parts)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(main, ["build-db", "-o", str(folder / "db.npz"), "--step", "10"])
    assert result.exit_code == 0, result.output
    return folder


def random_heights(seed: int, count: int, largest_px: int, sigma_mm: float, missing: float):
    """Seeded random height maps: rough slopes with steps, 1 to `largest_px` - 1 px a side, each with up to
    `missing` of its pixels missing (NaN)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        shape = tuple(int(v) for v in rng.integers(1, largest_px, 2))
        heights = rng.normal(0.0, sigma_mm, shape).cumsum(axis=int(rng.integers(0, 2)))
        heights[rng.random(shape) < rng.random() * missing] = np.nan
        yield heights


def benchmark_scene(part, set_name: str, seed: int):
    """One scene of a `benchmarks/parts.py` scene set, simulated as the benchmark does: its scene k of a set whose
    first seed is S (`part_seed`) is seed S + k."""
    from benchmarks.parts import SCENE_SETS
    from scanner.scene import simulate_piles

    scene_set = SCENE_SETS[set_name]
    return next(simulate_piles(1, seed=seed, config=scene_set.config(scene_set.parts), part=part))


def benchmark_sequence_scene(part, seed: int, index: int):
    """Scan `index` of a `benchmarks/parts.py` sequence whose first seed is `seed` (`part_seed`), simulated as the
    benchmark does (its sequence k is seed S + k; this is sequence 0)."""
    from benchmarks.parts import SCENE_SETS
    from scanner.scene import simulate_sequence

    sequence = SCENE_SETS["sequence"]
    return next(s for s in simulate_sequence(seed, sequence.config(sequence.parts), part)
                if s.name.endswith(f"{index:04d}"))
