"""Seeded sets of simulated scenes that vary the simulator's settings, cached on disk.

Every benchmark draws its scenes from here, so that they all measure the same
piles. A set is written once to ``benchmarks/cache/<name>-<seed>-<count>/`` (scan
PNG, calibration JSON, ground truth) and read back on later runs.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scanner.calibration import Calibration  # noqa: E402
from scanner.io import read_scan  # noqa: E402
from scanner.ivc3d import IVC3DConfig  # noqa: E402
from scanner.pile import Bin  # noqa: E402
from scanner.scene import SceneConfig, load_ground_truth, simulate_piles  # noqa: E402

CACHE = Path(__file__).resolve().parent / "cache"

# A finer scanner than the thesis's: 0.4 mm in x and y (100 pulses/mm, 0.4 mm per profile).
FINE = Calibration(pulses_per_mm=100.0, profile_distance_mm=0.4, number_of_profiles=250, x_resolution_mm=0.4,
                   width_px=250, z_scale_mm=0.01, z_offset_mm=0.0)

SCENE_SETS = {
    "thesis": SceneConfig(),
    "rim": SceneConfig(bin_walls=True),
    "camera-y25": SceneConfig(sensor=IVC3DConfig(camera_side=-1, triangulation_angle_deg=25.0)),
    "camera40-noisy": SceneConfig(sensor=IVC3DConfig(triangulation_angle_deg=40.0, noise_sigma_mm=0.08)),
    "standing": SceneConfig(standing=3),
    "crowded": SceneConfig(parts=20, bin=Bin((50.0, 50.0), (60.0, 60.0))),
    "sparse": SceneConfig(parts=5),
    "fine-rim": SceneConfig(calibration=FINE, bin_walls=True, bin=Bin.for_field_of_view(FINE.extent_mm),
                            sensor=IVC3DConfig(camera_side=-1, triangulation_angle_deg=35.0)),
}


@dataclass
class CachedScene:
    name: str
    set: str
    scan: object
    truth: dict
    path: Path


def scene_set(name: str, count: int, seed: int) -> list[CachedScene]:
    """`count` scenes of set `name` from `seed` on, simulated once and cached."""
    config = SCENE_SETS[name]
    folder = CACHE / f"{name}-{seed}-{count}"
    pngs = sorted(folder.glob("*.png")) if folder.exists() else []
    if len(pngs) < count:
        folder.mkdir(parents=True, exist_ok=True)
        for scene in simulate_piles(count, seed, config, prefix=f"{name}-"):
            scene.write(folder)
        pngs = sorted(folder.glob("*.png"))
    return [CachedScene(p.stem, name, read_scan(p), load_ground_truth(p), p) for p in pngs[:count]]
