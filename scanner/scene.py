"""Simulated bin scenes with ground truth: a settled pile, scanned by the virtual IVC-3D.

Two modes follow the thesis's two tests (§4):

- `simulate_piles`: independent random piles (Test 2);
- `simulate_sequence`: one pile; after every scan the topmost pickable part is
  taken out, the rest settles again and is rescanned, until the bin is empty (Test 1).

Each scene is written as ``NAME.png`` (the range image), ``NAME.json`` (its
calibration) and ``NAME.gt.json`` (the ground truth, see `ground_truth`); or, in
SICK's iCon format, as ``NAME.xml`` + ``NAME.dat`` (the frame, its calibration in its
traits and encoder marks) and ``NAME.gt.json``. Each file goes through a temporary
renamed into place; the ground truth records the SHA-256 and size of the scan file it
belongs to (``scan_sha256``, ``scan_bytes``), which evaluation compares with the results' own.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import trimesh

from .calibration import Calibration
from .files import require_regular_file, write_text_atomic
from .io import write_scan
from .ivc3d import IVC3DConfig, VirtualIVC3D, VirtualScan, cast_down, raycasting_scene
from .parts import Part, bundled_bolt
from .pile import Bin, Pile, PileConfig
from .scan import pixel_coordinates

GROUND_TRUTH_SUFFIX = ".gt.json"
GROUND_TRUTH_VERSION = 1
# Scene.write's formats: the suffix of the scan file each writes.
SCENE_FORMATS = {"png": ".png", "icon": ".xml"}
# Keys a ground-truth file must have, and each instance record.
GROUND_TRUTH_KEYS = ("part", "instances")
INSTANCE_KEYS = ("id", "pose", "pickable")


class GroundTruthError(ValueError):
    """A ground-truth file that cannot be read or lacks what it must hold; the message names the file."""


@dataclass(frozen=True)
class SceneConfig:
    """Everything that makes a simulated scene, but the seed.

    Attributes
    ----------
    parts : int
        Parts dropped into the bin.
    standing : int
        Of those, parts first stood upright on the floor.
    bin_walls : bool
        Whether the scan shows the bin's walls (a rim higher than the parts);
        without, the walls only hold the pile and lie outside the scanned scene.
    bin : Bin or None
        The bin; by default the largest that the field of view shows whole.
    calibration : Calibration
    sensor : IVC3DConfig
    pile : PileConfig
    covered_tolerance : float
        Fraction of its top-down footprint that may be covered by other parts (a
        touching edge) for a part still to count as having nothing on it.
    """

    parts: int = 15
    standing: int = 0
    bin_walls: bool = False
    bin: Bin | None = None
    calibration: Calibration = field(default_factory=Calibration)
    sensor: IVC3DConfig = field(default_factory=IVC3DConfig)
    pile: PileConfig = field(default_factory=PileConfig)
    covered_tolerance: float = 0.02

    def resolved_bin(self) -> Bin:
        return self.bin or Bin.for_field_of_view(self.calibration.extent_mm)


@dataclass
class Scene:
    """A scanned scene: the virtual scan, the poses that made it and its ground truth."""

    name: str
    poses: np.ndarray
    virtual: VirtualScan
    truth: dict

    @property
    def scan(self):
        return self.virtual.scan

    def write(self, folder: str | Path, format: str = "png") -> Path:
        """Write the scan and ``NAME.gt.json`` into `folder`; return the scan's path.

        `format` "png" writes ``NAME.png`` + ``NAME.json`` (calibration), "icon" SICK's
        ``NAME.xml`` + ``NAME.dat``.
        """
        if format not in SCENE_FORMATS:
            raise ValueError(f"unknown scene format {format!r}; expected one of {', '.join(SCENE_FORMATS)}")
        folder = Path(folder)
        path = write_scan(self.scan, folder / f"{self.name}{SCENE_FORMATS[format]}")
        data = path.read_bytes()
        truth = {**self.truth, "scan_sha256": hashlib.sha256(data).hexdigest(), "scan_bytes": len(data)}
        write_text_atomic(folder / f"{self.name}{GROUND_TRUTH_SUFFIX}", json.dumps(truth, indent=1) + "\n")
        return path


def scan_pile(part: Part, poses: np.ndarray, config: SceneConfig, rng, name: str = "scene",
              seed: int | None = None) -> Scene:
    """Scan parts at `poses` (model -> scanner, mm) in the bin and work out the ground truth."""
    bin = config.resolved_bin()
    instances = [part.mesh.copy().apply_transform(pose) for pose in poses]
    statics = [bin.floor_mesh()] + (bin.wall_meshes() if config.bin_walls else [])
    sensor = VirtualIVC3D(config.calibration, config.sensor)
    virtual = sensor.scan(instances + statics, rng=rng, source=name)
    truth = ground_truth(part, poses, instances, virtual, config)
    truth.update(scene=name, seed=seed, bin=bin.to_dict(), bin_walls=config.bin_walls)
    return Scene(name, np.asarray(poses), virtual, truth)


def simulate_piles(count: int, seed: int = 0, config: SceneConfig | None = None, part: Part | None = None,
                   prefix: str = "pile") -> Iterator[Scene]:
    """Independent random piles (thesis Test 2), each from its own seed ``seed + i``."""
    config = config or SceneConfig()
    part = part or bundled_bolt()
    for i in range(count):
        rng = np.random.default_rng(seed + i)
        pile = Pile(part, config.resolved_bin(), config.pile)
        poses = pile.drop(config.parts, rng, standing=config.standing)
        yield scan_pile(part, poses, config, rng, f"{prefix}{i:04d}", seed + i)


def simulate_sequence(seed: int = 0, config: SceneConfig | None = None, part: Part | None = None,
                      prefix: str = "seq") -> Iterator[Scene]:
    """One pile, emptied part by part (thesis Test 1): scan, remove the topmost pickable part, settle, repeat."""
    config = config or SceneConfig()
    part = part or bundled_bolt()
    rng = np.random.default_rng(seed)
    pile = Pile(part, config.resolved_bin(), config.pile)
    poses = pile.drop(config.parts, rng, standing=config.standing)
    step = 0
    while len(poses):
        scene = scan_pile(part, poses, config, rng, f"{prefix}{step:04d}", seed)
        scene.truth["sequence_step"] = step
        yield scene
        poses = pile.remove(_next_to_remove(scene.truth, poses))
        step += 1


def ground_truth(part: Part, poses: np.ndarray, instances: list[trimesh.Trimesh], virtual, config: SceneConfig) -> dict:
    """What a perfect vision system would know about a scan.

    For every instance: its pose (model -> scanner, mm), the pixels where the scan
    shows it (``visible_px``), that count over what the sensor would show of it alone
    in the bin (``visible_fraction``), the fraction of its top-down footprint that
    other parts lie on (``covered_fraction``), its highest point, and whether it is
    ``pickable`` (nothing lies on it). ``topmost`` is the instance with the highest
    visible point; ``pick_order`` lists the pickable instances from the highest down.
    """
    calibration = config.calibration
    x, y = pixel_coordinates(calibration.shape, calibration)
    top_of_scene = max(float(m.vertices[:, 2].max()) for m in instances) if instances else 0.0
    measured = virtual.measured & ~virtual.spikes
    records = []
    for k, (pose, mesh) in enumerate(zip(poses, instances)):
        visible = measured & (virtual.hit_id == k)
        alone = _alone(mesh, config)
        footprint = _footprint(mesh, x, y, top_of_scene)
        covered = footprint & (virtual.hit_id != k)
        records.append({
            "id": k,
            "pose": np.round(pose, 6).tolist(),
            "visible_px": int(visible.sum()),
            "visible_fraction": round(float(visible.sum() / max(alone.sum(), 1)), 4),
            "covered_fraction": round(float(covered.sum() / max(footprint.sum(), 1)), 4),
            "top_z_mm": round(float(virtual.surface[visible].max()), 4) if visible.any() else None,
        })
        records[-1]["pickable"] = bool(records[-1]["covered_fraction"] <= config.covered_tolerance
                                       and records[-1]["visible_px"] > 0)
    visible_tops = [(r["top_z_mm"], r["id"]) for r in records if r["top_z_mm"] is not None]
    order = sorted(((r["top_z_mm"], r["id"]) for r in records if r["pickable"]), reverse=True)
    return {
        "version": GROUND_TRUTH_VERSION,
        "part": part.name,
        "symmetry": part.symmetry.to_dict(),
        "diameter_mm": round(part.diameter_mm, 4),
        "calibration": calibration.to_dict(),
        "sensor": _sensor_dict(config.sensor),
        "topmost": max(visible_tops)[1] if visible_tops else None,
        "pick_order": [i for _, i in order],
        "instances": records,
    }


def instance_labels(part: Part, poses: np.ndarray, calibration: Calibration) -> np.ndarray:
    """(H, W) int: which instance each pixel sees from straight above; -1 for none."""
    if len(poses) == 0:
        return np.full(calibration.shape, -1)
    instances = [part.mesh.copy().apply_transform(pose) for pose in poses]
    x, y = pixel_coordinates(calibration.shape, calibration)
    top = max(float(m.vertices[:, 2].max()) for m in instances) + 1.0
    _, ids, _ = cast_down(raycasting_scene(instances), x, y, top)
    return ids


def load_ground_truth(path: str | Path) -> dict:
    """Read a ``NAME.gt.json`` (or the ground truth beside ``NAME.png``).

    Raises
    ------
    GroundTruthError
        For a file that is missing, not a regular file, not JSON, or lacks a key it
        must have (``part``, ``instances``, and each instance's ``id``, ``pose``,
        ``pickable``), or whose poses are not 4 x 4 matrices of finite numbers.
    """
    path = Path(path)
    if not path.name.endswith(GROUND_TRUTH_SUFFIX):
        path = path.with_suffix("").with_suffix(GROUND_TRUTH_SUFFIX) if path.suffix else path
    try:
        require_regular_file(path, "ground-truth file")
        truth = json.loads(path.read_text())
    except FileNotFoundError:
        raise GroundTruthError(f"{path}: ground-truth file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise GroundTruthError(f"{path}: not valid JSON ({exc})") from None
    except ValueError as exc:
        raise GroundTruthError(str(exc)) from None
    except OSError as exc:
        raise GroundTruthError(f"{path}: cannot read the ground truth ({exc.strerror or exc})") from None
    if not isinstance(truth, dict):
        raise GroundTruthError(f"{path}: a ground truth is a JSON object, got {type(truth).__name__}")
    missing = [key for key in GROUND_TRUTH_KEYS if key not in truth]
    if missing:
        raise GroundTruthError(f"{path}: not a ground truth: missing key {missing[0]!r}")
    if not isinstance(truth["instances"], list):
        raise GroundTruthError(f"{path}: 'instances' must be a list, got {type(truth['instances']).__name__}")
    truth.setdefault("topmost", None)
    truth.setdefault("pick_order", [])
    for number, record in enumerate(truth["instances"]):
        absent = [key for key in INSTANCE_KEYS if not isinstance(record, dict) or key not in record]
        if absent:
            raise GroundTruthError(f"{path}: instance {number} has no {absent[0]!r}")
        try:
            pose = np.asarray(record["pose"], dtype=float)
        except (TypeError, ValueError):
            pose = np.zeros(0)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise GroundTruthError(f"{path}: instance {number}'s pose is not a 4 x 4 matrix of finite numbers")
        record["pose"] = pose
    return truth


def _next_to_remove(truth: dict, poses: np.ndarray) -> int:
    """The part a picker takes next: the highest pickable one, else the highest visible, else the highest."""
    if truth["pick_order"]:
        return truth["pick_order"][0]
    if truth["topmost"] is not None:
        return truth["topmost"]
    return int(np.argmax(poses[:, 2, 3]))


def _alone(mesh: trimesh.Trimesh, config: SceneConfig) -> np.ndarray:
    """Pixels where an ideal sensor sees `mesh` when it lies alone on the bin floor."""
    ideal = VirtualIVC3D(config.calibration, config.sensor.noise_free())
    virtual = ideal.scan([mesh, config.resolved_bin().floor_mesh()], rng=0)
    return virtual.measured & (virtual.hit_id == 0)


def _footprint(mesh: trimesh.Trimesh, x: np.ndarray, y: np.ndarray, top: float) -> np.ndarray:
    """Pixels whose vertical line meets `mesh`: its top-down footprint."""
    _, ids, _ = cast_down(raycasting_scene([mesh]), x, y, top + 1.0)
    return ids == 0


def _sensor_dict(sensor: IVC3DConfig) -> dict:
    from dataclasses import asdict

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(sensor).items()}
