"""The main job on embedded defaults: simulate a pile of bundled bolts, build (or reuse) the database,
locate the best pick and measure it against the ground truth.

Every file the demo writes (scan, calibration, ground truth, overlay, result) goes through
a temporary file renamed into place (`scanner.files`)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from database.build import DatabaseConfig
from database.cache import cached_database
from scanner.files import write_text_atomic
from scanner.parts import bundled_bolt
from scanner.scene import SceneConfig, simulate_piles

from .locate import Locator
from .match import match_pick
from .overlay import save_overlay


@dataclass
class DemoReport:
    """What the demo did and found."""

    scan: Path
    overlay: Path
    results: Path
    database_reused: bool
    database_s: float
    locate_ms: dict
    pick: dict | None
    errors: dict | None
    instance: int | None
    pickable: bool | None

    def lines(self) -> list[str]:
        lines = [f"scan          {self.scan}",
                 f"database      {'reused from cache' if self.database_reused else 'built'} in {self.database_s:.1f} s",
                 "locate        " + ", ".join(f"{k} {v:.1f} ms" for k, v in self.locate_ms.items())]
        if self.pick is None:
            lines.append("pick          none: nothing pickable found")
        else:
            lines += [f"pick xyz      {self.pick['xyz_mm']} mm  (confidence {self.pick['confidence']:.2f})",
                      f"pick KUKA ABC {self.pick['kuka_abc_deg']} deg",
                      f"ground truth  bolt {self.instance} ({'nothing lies on it' if self.pickable else 'covered'}): "
                      f"origin off by {self.errors['translation_mm']:.3f} mm, axis by {self.errors['axis_deg']:.2f} deg "
                      f"(rough: {self.errors['rough_translation_mm']:.2f} mm, {self.errors['rough_axis_deg']:.1f} deg)"]
        lines += [f"overlay       {self.overlay}", f"results       {self.results}"]
        return lines


def run_demo(out_dir: str | Path = "demo-output", seed: int = 0, step_deg: float = 5.0, progress=None) -> DemoReport:
    """Simulate a 15-bolt pile, locate the best pick and compare it with the ground truth.

    Parameters
    ----------
    out_dir : str or Path
        Where the scan, its ground truth, the overlay and the result go.
    seed : int
        Seed of the simulated pile.
    step_deg : float
        Angular step of the database (5: the thesis's 2600 templates).
    progress : callable, optional
        Progress callback of the database build, ``progress(done, total)``.
    """
    out = Path(out_dir)
    bolt = bundled_bolt()
    config = SceneConfig()
    scene = next(simulate_piles(1, seed, config, bolt, prefix="demo"))
    scan_path = scene.write(out)

    started = time.perf_counter()
    database, reused = cached_database(bolt.mesh, config.calibration,
                                       DatabaseConfig(step_deg=step_deg, symmetry=bolt.symmetry), bolt.name,
                                       progress=progress)
    database_s = time.perf_counter() - started
    locator = Locator(database)
    result = locator.locate(scene.scan)
    overlay = save_overlay(scene.scan, result, locator, out / "demo.overlay.png", title=scan_path.name)
    results = out / "demo.results.json"
    pick = result.picks[0].to_dict() if result.picks else None
    write_text_atomic(results, json.dumps({"scan": str(scan_path), "picks": [p.to_dict() for p in result.picks],
                                           "timing_ms": result.timing_ms}, indent=1) + "\n")
    errors = instance = pickable = None
    if result.picks:
        match = match_pick(result.picks[0].pose, result.picks[0].rough_pose, scene.truth, database.mesh_vertices,
                           database.symmetry)
        errors, instance, pickable = match.errors, match.instance, match.pickable
    return DemoReport(scan_path, overlay, results, reused, database_s, result.timing_ms, pick, errors, instance,
                      pickable)


__all__ = ["DemoReport", "run_demo", "np"]
