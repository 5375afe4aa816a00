"""binpick against its peers, on the same simulated scans, in the same run.

    .venv/bin/python benchmarks/peers.py [--scenes 20] [--seed 0] [--quick] [--no-ppf]
                                         [--out benchmarks/results/peers.md]

Every scene is a settled pile of bundled M8x16 bolts scanned by the virtual IVC-3D,
with simulator settings varied from scene to scene (bolt count, standing bolts, bin
walls in view or not, camera side, triangulation angle). Each method gets the scan and
returns its first (best) pose estimate, model -> scanner; the estimate is matched to
the ground truth with `registration.match.match_pick`. The methods (DESIGN.md, "What we
are up against"):

- ``binpick``: `registration.locate.Locator`, the baseline;
- ``fpfh``: Open3D FPFH features + RANSAC, then point-to-plane ICP, on the scan cropped
  to one part diameter around its highest point (after spike removal), as a Python user
  would; ``fpfh-full`` does the same on the whole scan;
- ``ppf``: OpenCV's PPF3DDetector (Drost et al. 2010) + its ICP, on the same crop. It
  lives in opencv-contrib-python-headless, which conflicts with the project's
  opencv-python-headless, so it runs in `peer_ppf.py` under ``benchmarks/.peer-venv``
  (created here when missing), one process for all scans: trained once, matched per scan.

Every peer setting derives from the part's diameter and the scan's pixel pitch
(`PeerSettings.for_part`). The Markdown report, with the machine, the date, the
settings and the command line, is generated here; never edit it by hand.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.report import cpu_model, in_checkout  # noqa: E402
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cached_database  # noqa: E402
from registration.locate import Locator  # noqa: E402
from registration.match import match_pick  # noqa: E402
from scanner.ivc3d import IVC3DConfig  # noqa: E402
from scanner.parts import Part, bundled_bolt  # noqa: E402
from scanner.scan import Scan  # noqa: E402
from scanner.scene import Scene, SceneConfig, simulate_piles  # noqa: E402
from scanner.spikes import remove_spikes  # noqa: E402

HERE = Path(__file__).resolve().parent
PEER_VENV = HERE / ".peer-venv"
PEER_PPF = HERE / "peer_ppf.py"
DEFAULT_OUT = HERE / "results" / "peers.md"
REG = o3d.pipelines.registration

# Correctness (the brief's levels) and the peers' own acceptance thresholds.
STRICT_TRANSLATION_MM = 0.5
STRICT_AXIS_DEG = 2.0
LOOSE_ADD_S_FRACTION = 0.10


# -- settings -------------------------------------------------------------------------------
@dataclass(frozen=True)
class FpfhSettings:
    """Open3D global registration, tuned from the part size (the Open3D tutorial's recipe, in mm).

    Attributes
    ----------
    voxel_mm : float
        Downsampling voxel: part diameter / 25.
    normal_radius_mm, normal_max_nn
        Normal estimation of the downsampled scan: 2 voxels.
    feature_radius_mm, feature_max_nn
        FPFH support: 5 voxels.
    ransac_distance_mm : float
        RANSAC inlier distance and distance checker: 1.5 voxels.
    edge_length_ratio : float
        Edge-length checker of the RANSAC's 3-point samples.
    ransac_iterations, ransac_confidence
        RANSAC convergence criteria.
    icp_distances_mm : tuple of float
        Coarse-to-fine point-to-plane ICP correspondence distances (2, 1, 0.5 voxels), on
        the full-resolution crop and a dense model cloud.
    icp_iterations : int
        Per ICP level.
    fitness_distance_mm : float
        The confidence is the ICP result's fitness (fraction of model points with a scan
        point this close) at the coarsest ICP distance: at most about half of the model's
        surface faces the sensor, so at a tighter distance a right pose's fitness stays
        under the brief's 0.5.
    accept_fitness : float
        Estimates with at least this fitness count as the method being sure (the brief's 0.5).
    pilot_fitness : float
        The same threshold fixed the way PPF's is (just below the weakest right estimate of a
        pilot run on other seeds), reported beside it.
    crop_radius_mm : float or None
        The scan is cropped to a sphere of this radius (one part diameter) around its
        highest point after spike removal; None: the whole scan.
    model_spacing_mm : float
        Spacing of the dense model cloud sampled on the mesh (the scan's pixel pitch).
    seed : int
        Seed of Open3D's RANSAC (re-seeded per scan).
    """

    voxel_mm: float
    normal_radius_mm: float
    normal_max_nn: int
    feature_radius_mm: float
    feature_max_nn: int
    ransac_distance_mm: float
    edge_length_ratio: float
    ransac_iterations: int
    ransac_confidence: float
    icp_distances_mm: tuple[float, ...]
    icp_iterations: int
    fitness_distance_mm: float
    accept_fitness: float
    pilot_fitness: float
    crop_radius_mm: float | None
    model_spacing_mm: float
    seed: int = 0


@dataclass(frozen=True)
class PpfSettings:
    """OpenCV PPF3DDetector + ICP (arguments of `peer_ppf.py`).

    OpenCV quantizes both clouds on a grid of `relative_*` times the extent of their own
    bounding box along each axis (the model's ~13 x 15 x 21 mm, the crop's ~55 x 55 x 20
    mm), so the scene step is given relative to the crop such that both grids come out
    about equally fine.

    Attributes
    ----------
    relative_sampling_step, relative_distance_step, num_angles
        Training: model sampling step, feature distance quantization (relative to the
        model's diameter) and angle quantization (OpenCV's default 30).
    scene_sample_step : float
        Fraction of the sampled scene points taken as reference points.
    scene_distance : float
        Scene sampling step relative to the scene's extent.
    icp_top, icp_iterations, icp_tolerance, icp_rejection_scale, icp_levels
        The top results refined by ICP, and the ICP's settings (OpenCV's sample).
    accept_votes : int
        The top result counts as the detector being sure from this many votes on: just below
        the weakest right top result (874 votes) of a pilot run on other seeds (``--seed 1``).
    model_spacing_mm : float
        Spacing of the model cloud sampled on the mesh, before OpenCV's own sampling.
    max_scans : int or None
        Run PPF on the first this many scans only (it is slow).
    """

    relative_sampling_step: float
    relative_distance_step: float
    num_angles: int
    scene_sample_step: float
    scene_distance: float
    icp_top: int
    icp_iterations: int
    icp_tolerance: float
    icp_rejection_scale: float
    icp_levels: int
    accept_votes: int
    model_spacing_mm: float
    max_scans: int | None = None

    def arguments(self) -> list[str]:
        names = ("relative_sampling_step", "relative_distance_step", "num_angles", "scene_sample_step",
                 "scene_distance", "icp_top", "icp_iterations", "icp_tolerance", "icp_rejection_scale",
                 "icp_levels")
        return [a for name in names for a in (f"--{name.replace('_', '-')}", str(getattr(self, name)))]


@dataclass(frozen=True)
class PeerSettings:
    fpfh: FpfhSettings
    ppf: PpfSettings

    @classmethod
    def for_part(cls, diameter_mm: float, pitch_mm: float, ppf_max_scans: int | None = None,
                 ppf_sampling_step: float = 0.05) -> "PeerSettings":
        """Every peer setting from the part's diameter and the scan's pixel pitch."""
        voxel = diameter_mm / 25
        fpfh = FpfhSettings(
            voxel_mm=voxel, normal_radius_mm=2 * voxel, normal_max_nn=30,
            feature_radius_mm=5 * voxel, feature_max_nn=100,
            ransac_distance_mm=1.5 * voxel, edge_length_ratio=0.9, ransac_iterations=100_000, ransac_confidence=0.999,
            icp_distances_mm=(2 * voxel, voxel, 0.5 * voxel), icp_iterations=30,
            fitness_distance_mm=2 * voxel, accept_fitness=0.5, pilot_fitness=0.32,
            crop_radius_mm=diameter_mm, model_spacing_mm=pitch_mm)
        ppf = PpfSettings(
            relative_sampling_step=ppf_sampling_step, relative_distance_step=0.05, num_angles=30,
            scene_sample_step=0.2, scene_distance=0.025,
            icp_top=3, icp_iterations=100, icp_tolerance=0.005, icp_rejection_scale=2.5, icp_levels=4,
            accept_votes=850, model_spacing_mm=pitch_mm, max_scans=ppf_max_scans)
        return cls(fpfh, ppf)


# -- scenes ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneSpec:
    """One scene of the benchmark: its seed and simulator settings."""

    name: str
    seed: int
    parts: int
    standing: int
    bin_walls: bool
    camera_side: int
    angle_deg: float

    def config(self) -> SceneConfig:
        sensor = IVC3DConfig(triangulation_angle_deg=self.angle_deg, camera_side=self.camera_side)
        return SceneConfig(parts=self.parts, standing=self.standing, bin_walls=self.bin_walls, sensor=sensor)

    def describe(self) -> str:
        return (f"{self.parts} bolts, {self.standing} standing, {'walls' if self.bin_walls else 'no walls'}, "
                f"camera {'+y' if self.camera_side > 0 else '-y'}, {self.angle_deg:.1f} deg")


def scene_specs(count: int, seed: int) -> list[SceneSpec]:
    """`count` scenes with varied settings: 5-20 bolts, camera on +y and -y, 25-35 degrees, with and without
    bin walls (both alternate), a few standing bolts in every third scene; all from `seed`."""
    rng = np.random.default_rng(seed)
    specs = []
    for i in range(count):
        parts = int(rng.integers(5, 21))
        standing = int(rng.integers(1, 4)) if i % 3 == 2 else 0
        specs.append(SceneSpec(name=f"peers{i:03d}", seed=seed * 1000 + i, parts=parts, standing=min(standing, parts),
                               bin_walls=bool((i // 2) % 2), camera_side=1 if i % 2 == 0 else -1,
                               angle_deg=round(float(rng.uniform(25.0, 35.0)), 1)))
    return specs


def simulate(spec: SceneSpec, part: Part) -> Scene:
    scene = next(simulate_piles(1, spec.seed, spec.config(), part, prefix=spec.name))
    scene.name = spec.name
    return scene


# -- estimates and their scores -------------------------------------------------------------------------
@dataclass
class Estimate:
    """A method's first estimate on one scan."""

    method: str
    scene: str
    pose: np.ndarray | None
    rough_pose: np.ndarray | None
    confidence: float | None
    accepted: bool
    ms: float
    extra: dict = field(default_factory=dict)


@dataclass
class Score:
    """An estimate against the ground truth."""

    estimate: Estimate
    strict: bool = False
    loose: bool = False
    confidently_wrong: bool = False
    instance: int | None = None
    pickable: bool | None = None
    errors: dict | None = None


def score(estimate: Estimate, scene: Scene, part: Part) -> Score:
    """Strict: origin within 0.5 mm and axis within 2 deg of a pickable instance; loose: ADD-S under 10 % of
    the diameter of a pickable instance; confidently wrong: the method is sure of it, and it is not loosely right."""
    result = Score(estimate)
    if estimate.pose is not None:
        match = match_pick(estimate.pose, estimate.rough_pose, scene.truth, part.mesh.vertices, part.symmetry)
        if match is not None:
            e = match.errors
            result.instance, result.pickable, result.errors = match.instance, match.pickable, e
            result.strict = bool(match.pickable and e["translation_mm"] < STRICT_TRANSLATION_MM
                                 and e["axis_deg"] < STRICT_AXIS_DEG)
            result.loose = bool(match.pickable and e["add_s_mm"] < LOOSE_ADD_S_FRACTION * part.diameter_mm)
    result.confidently_wrong = bool(estimate.accepted and not result.loose)
    return result


# -- the methods ----------------------------------------------------------------------------------
class Binpick:
    """The baseline: `Locator.locate`; sure when it returns a pick."""

    name = "binpick"

    def __init__(self, part: Part, calibration, step_deg: float = 5.0):
        began = time.perf_counter()
        config = DatabaseConfig(step_deg=step_deg, symmetry=part.symmetry)
        self.database, self.reused = cached_database(part.mesh, calibration, config, part.name)
        self.database_s = time.perf_counter() - began
        began = time.perf_counter()
        self.locator = Locator(self.database)
        self.locator_s = time.perf_counter() - began
        self.setup_s = self.database_s + self.locator_s

    def setup_note(self) -> str:
        return (f"database of {len(self.database)} templates {'read from the cache' if self.reused else 'built'} in "
                f"{self.database_s:.1f} s; Locator set up in {self.locator_s:.2f} s")

    def run(self, scene: Scene) -> Estimate:
        began = time.perf_counter()
        result = self.locator.locate(scene.scan)
        ms = (time.perf_counter() - began) * 1e3
        if not result.picks:
            return Estimate(self.name, scene.name, None, None, None, False, ms,
                            {"locate_ms": result.timing_ms.get("total")})
        pick = result.picks[0]
        return Estimate(self.name, scene.name, pick.pose, pick.rough_pose, float(pick.confidence), True, ms,
                        {"locate_ms": result.timing_ms.get("total")})


def despiked_cloud(scan: Scan) -> o3d.geometry.PointCloud:
    """The scan's points with grid normals (toward the sensor), spikes and small blobs removed."""
    heights = remove_spikes(scan.heights, scan.calibration.z_scale_mm).heights
    return Scan(heights, scan.calibration, scan.source).to_pointcloud()


def crop_top(cloud: o3d.geometry.PointCloud, radius_mm: float | None) -> o3d.geometry.PointCloud:
    """The points within `radius_mm` of the highest point (all of them for None)."""
    if radius_mm is None or cloud.is_empty():
        return cloud
    points = np.asarray(cloud.points)
    top = points[np.argmax(points[:, 2])]
    return cloud.select_by_index(np.flatnonzero(np.linalg.norm(points - top, axis=1) <= radius_mm))


def model_cloud(part: Part, spacing_mm: float, seed: int = 0) -> o3d.geometry.PointCloud:
    """Points on the part's surface about `spacing_mm` apart, with the faces' outward normals."""
    count = int(np.ceil(4 * part.mesh.area / spacing_mm ** 2))
    points, faces = trimesh.sample.sample_surface(part.mesh, count, seed=seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(part.mesh.face_normals[faces])
    return cloud.voxel_down_sample(spacing_mm)


class Fpfh:
    """Open3D: FPFH + RANSAC on voxel-downsampled clouds, then coarse-to-fine point-to-plane ICP."""

    def __init__(self, part: Part, settings: FpfhSettings, name: str = "fpfh"):
        self.name, self.s = name, settings
        began = time.perf_counter()
        self.model = model_cloud(part, settings.model_spacing_mm, settings.seed)
        self.model_down = self.model.voxel_down_sample(settings.voxel_mm)  # keeps the mesh's outward normals
        self.model_features = self.features(self.model_down)
        self.setup_s = time.perf_counter() - began

    def setup_note(self) -> str:
        return (f"model cloud {len(self.model.points)} points, {len(self.model_down.points)} after the voxel grid; "
                f"features in {self.setup_s * 1e3:.0f} ms")

    def features(self, cloud):
        return REG.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(
            radius=self.s.feature_radius_mm, max_nn=self.s.feature_max_nn))

    def run(self, scene: Scene) -> Estimate:
        s = self.s
        began = time.perf_counter()
        crop = crop_top(despiked_cloud(scene.scan), s.crop_radius_mm)
        down = crop.voxel_down_sample(s.voxel_mm)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=s.normal_radius_mm, max_nn=s.normal_max_nn))
        down.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
        o3d.utility.random.seed(s.seed)
        ransac = REG.registration_ransac_based_on_feature_matching(
            self.model_down, down, self.model_features, self.features(down), True, s.ransac_distance_mm,
            REG.TransformationEstimationPointToPoint(False), 3,
            [REG.CorrespondenceCheckerBasedOnEdgeLength(s.edge_length_ratio),
             REG.CorrespondenceCheckerBasedOnDistance(s.ransac_distance_mm)],
            REG.RANSACConvergenceCriteria(s.ransac_iterations, s.ransac_confidence))
        pose = ransac.transformation
        for distance in s.icp_distances_mm:
            pose = REG.registration_icp(self.model, crop, distance, pose, REG.TransformationEstimationPointToPlane(),
                                        REG.ICPConvergenceCriteria(max_iteration=s.icp_iterations)).transformation
        fitness = REG.evaluate_registration(self.model, crop, s.fitness_distance_mm, pose).fitness
        ms = (time.perf_counter() - began) * 1e3
        extra = {"ransac_fitness": round(ransac.fitness, 4), "crop_points": len(crop.points),
                 "down_points": len(down.points)}
        if ransac.fitness == 0:  # RANSAC found nothing
            return Estimate(self.name, scene.name, None, None, None, False, ms, extra)
        pose = np.asarray(pose).copy()
        return Estimate(self.name, scene.name, pose, pose, float(fitness), fitness >= s.accept_fitness, ms, extra)


class Ppf:
    """OpenCV PPF3DDetector + ICP in the peer venv: scans prepared here, matched in one subprocess at the end."""

    name = "ppf"

    def __init__(self, part: Part, settings: PpfSettings, folder: Path, crop_radius_mm: float):
        self.s, self.folder, self.crop_radius_mm = settings, folder, crop_radius_mm
        self.python = ensure_peer_venv()
        model = model_cloud(part, settings.model_spacing_mm)
        self.model_points = len(model.points)
        np.save(folder / "model.npy", np.hstack([model.points, model.normals]).astype(np.float32))
        self.prepared: list[tuple[str, str, float]] = []  # (scene, file, preparation ms)
        self.train_ms = None
        self.opencv = None

    def prepare(self, scene: Scene) -> None:
        """Spike removal and crop (timed; part of the per-scan time), written for the subprocess."""
        began = time.perf_counter()
        crop = crop_top(despiked_cloud(scene.scan), self.crop_radius_mm)
        cloud = np.hstack([np.asarray(crop.points), np.asarray(crop.normals)]).astype(np.float32)
        ms = (time.perf_counter() - began) * 1e3
        file = f"{scene.name}.npy"
        np.save(self.folder / file, cloud)
        self.prepared.append((scene.name, file, ms))

    def run_all(self) -> dict[str, Estimate]:
        job = {"model": "model.npy", "scans": [file for _, file, _ in self.prepared], "out": "ppf.json"}
        (self.folder / "job.json").write_text(json.dumps(job))
        command = [str(self.python), str(PEER_PPF), str(self.folder), *self.s.arguments()]
        with subprocess.Popen(command, stdout=subprocess.PIPE, text=True) as process, \
                tqdm(total=len(self.prepared), desc="ppf (training, then matching)", unit="scan") as bar:
            for line in process.stdout:
                if line.startswith("{"):
                    bar.update(1)
                    bar.set_postfix_str(f"{json.loads(line)['ms'] / 1e3:.1f} s/scan")
        if process.returncode:
            raise RuntimeError(f"{PEER_PPF.name} failed with exit code {process.returncode}: {shlex.join(command)}")
        out = json.loads((self.folder / "ppf.json").read_text())
        self.train_ms, self.opencv = out["train_ms"], out["opencv"]
        estimates = {}
        for (scene, _, prep_ms), record in zip(self.prepared, out["scans"]):
            ms = prep_ms + record["ms"]
            extra = {k: record[k] for k in ("points", "results", "match_ms", "icp_ms")}
            extra["prepare_ms"] = round(prep_ms, 2)
            best = record["best"]
            if best is None:
                estimates[scene] = Estimate(self.name, scene, None, None, None, False, ms, extra)
                continue
            pose = np.asarray(best["pose"], dtype=float)
            extra["residual"] = best["residual"]
            estimates[scene] = Estimate(self.name, scene, pose, pose, float(best["votes"]),
                                        best["votes"] >= self.s.accept_votes, ms, extra)
        return estimates

    def setup_note(self) -> str:
        return (f"model cloud {self.model_points} points; OpenCV {self.opencv}; trained in "
                f"{(self.train_ms or 0) / 1e3:.1f} s (once, in the subprocess)")


def ensure_peer_venv() -> Path:
    """The python of ``benchmarks/.peer-venv``, with numpy and opencv-contrib-python-headless; created if missing."""
    python = PEER_VENV / "bin" / "python"
    check = [str(python), "-c", "import cv2, numpy; cv2.ppf_match_3d_PPF3DDetector"]
    if python.exists() and subprocess.run(check, capture_output=True).returncode == 0:
        return python
    tqdm.write(f"creating {PEER_VENV} (numpy, opencv-contrib-python-headless) ...")
    subprocess.run([sys.executable, "-m", "venv", str(PEER_VENV)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", "numpy", "opencv-contrib-python-headless"],
                   check=True)
    subprocess.run(check, check=True)
    return python


# -- tables ---------------------------------------------------------------------------------------------
def pct(flags: list[bool]) -> str:
    return f"{100 * np.mean(flags):.0f} % ({sum(flags)}/{len(flags)})" if flags else "–"


def median(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def fmt(value: float | None, digits: int = 2, unit: str = "") -> str:
    return "–" if value is None else f"{value:.{digits}f}{unit}"


def summary_rows(scores: dict[str, list[Score]]) -> list[list[str]]:
    base = median(s.estimate.ms for s in scores.get("binpick", []))
    rows = []
    for method, items in scores.items():
        errors = [s.errors for s in items if s.errors]
        ms = median(s.estimate.ms for s in items)
        rows.append([method, pct([s.strict for s in items]), pct([s.loose for s in items]),
                     pct([s.confidently_wrong for s in items]),
                     fmt(median(e["translation_mm"] for e in errors), 3, " mm"),
                     fmt(median(e["axis_deg"] for e in errors), 2, "°"),
                     fmt(ms, 1), "–" if base is None or ms is None else f"{ms / base:.1f}×"])
    return rows


SUMMARY_HEADER = ["method", "strict success", "loose success", "confidently wrong", "median translation err",
                  "median axis err", "median ms/scan", "time ratio vs binpick"]


def scan_row(spec: SceneSpec, s: Score) -> list[str]:
    e, est = s.errors or {}, s.estimate
    verdict = "strict" if s.strict else "loose" if s.loose else "CONFIDENTLY WRONG" if s.confidently_wrong else \
        "wrong" if est.pose is not None else "no estimate"
    return [spec.name, est.method, fmt(e.get("translation_mm"), 3), fmt(e.get("axis_deg"), 2),
            fmt(e.get("add_s_mm"), 3),
            "–" if s.instance is None else f"{s.instance}{'' if s.pickable else ' (covered)'}",
            fmt(est.confidence, 3 if est.method != "ppf" else 0), "yes" if est.accepted else "no", verdict,
            f"{est.ms:.1f}"]


SCAN_HEADER = ["scene", "method", "transl. mm", "axis °", "ADD-S mm", "instance", "confidence", "sure",
               "verdict", "ms"]


LIVE_WIDTHS = [8, 9, 10, 7, 8, 11, 10, 4, 17, 8]  # the table printed as the scans go


def text_table(header: list[str], rows: list[list[str]], widths: list[int] | None = None) -> str:
    widths = widths or [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths))
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
                      *("| " + " | ".join(map(str, r)) + " |" for r in rows)])


def breakdown_rows(specs: dict[str, SceneSpec], scores: dict[str, list[Score]]) -> list[list[str]]:
    """Strict success by scene condition."""
    conditions = [("no bin walls", lambda p: not p.bin_walls), ("bin walls in view", lambda p: p.bin_walls),
                  ("no standing bolts", lambda p: p.standing == 0), ("standing bolts", lambda p: p.standing > 0),
                  ("camera +y", lambda p: p.camera_side > 0), ("camera -y", lambda p: p.camera_side < 0)]
    rows = []
    for label, test in conditions:
        row = [label]
        for items in scores.values():
            chosen = [s for s in items if test(specs[s.estimate.scene])]
            row.append(f"{pct([s.strict for s in chosen])} / {pct([s.confidently_wrong for s in chosen])}")
        rows.append(row)
    return rows


def confidence_rows(scores: dict[str, list[Score]]) -> list[list[str]]:
    """Quartiles of each method's confidence on loosely right and on wrong estimates."""
    def quartiles(values):
        return "–" if not values else " / ".join(f"{q:.3g}" for q in np.percentile(values, [25, 50, 75]))

    rows = []
    for method, items in scores.items():
        right = [s.estimate.confidence for s in items if s.loose and s.estimate.confidence is not None]
        wrong = [s.estimate.confidence for s in items if not s.loose and s.estimate.confidence is not None]
        rows.append([method, f"{quartiles(right)} (n={len(right)})", f"{quartiles(wrong)} (n={len(wrong)})"])
    return rows


def acceptance_rows(scores: dict[str, list[Score]], settings: PeerSettings) -> list[list[str]]:
    """What each peer's acceptance threshold lets through, at the threshold used and at the alternatives."""
    f, p = settings.fpfh, settings.ppf
    thresholds = {"binpick": [("returns a pick", None)],
                  "fpfh": [(f"fitness ≥ {f.accept_fitness} (used)", f.accept_fitness),
                           (f"fitness ≥ {f.pilot_fitness} (pilot rule)", f.pilot_fitness)],
                  "ppf": [(f"votes ≥ {p.accept_votes} (used, pilot rule)", p.accept_votes),
                          ("any top result", 0)]}
    thresholds["fpfh-full"] = thresholds["fpfh"]
    rows = []
    for method, items in scores.items():
        for label, threshold in thresholds.get(method, []):
            sure = [s.estimate.accepted if threshold is None else
                    s.estimate.confidence is not None and s.estimate.confidence >= threshold for s in items]
            rows.append([method, label, pct(sure), pct([a and s.loose for a, s in zip(sure, items)]),
                         pct([a and not s.loose for a, s in zip(sure, items)])])
    return rows


def code_version() -> str:
    """The commit binpick ran at, and which of its files differed from it (others edit the tree meanwhile)."""
    def git(*args):
        run = subprocess.run(["git", "-C", str(HERE.parent), *args], capture_output=True, text=True)
        return run.stdout.rstrip("\n") if run.returncode == 0 else None

    commit = git("rev-parse", "--short", "HEAD")
    if commit is None:
        return "unknown (not a git checkout)"
    changed = [line[3:] for line in (git("status", "--porcelain", "--", "scanner", "database", "registration")
                                     or "").splitlines()]
    if not changed:
        return f"commit {commit}, clean"
    diff = hashlib.sha256((git("diff", "HEAD", "--", "scanner", "database", "registration") or "").encode())
    return f"commit {commit}, with uncommitted changes (diff sha256 {diff.hexdigest()[:10]}) to {', '.join(changed)}"


def machine() -> dict:
    return {"nproc": os.cpu_count(), "cpu": cpu_model(), "python": platform.python_version(), "open3d": o3d.__version__,
            "numpy": np.__version__, "platform": platform.platform()}


# -- the run --------------------------------------------------------------------------------------------
def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="binpick against Open3D FPFH+RANSAC+ICP and OpenCV PPF+ICP on "
                                                 "the same simulated scans")
    parser.add_argument("--scenes", type=int, default=20, help="simulated scenes (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene settings and the piles")
    parser.add_argument("--quick", action="store_true", help="4 scenes only")
    parser.add_argument("--no-ppf", action="store_true", help="skip OpenCV's PPF (slow, needs its own venv)")
    parser.add_argument("--no-full", action="store_true", help="skip FPFH on the whole, uncropped scan")
    parser.add_argument("--ppf-scans", type=int, default=None, help="run PPF on the first N scans only")
    parser.add_argument("--ppf-sampling-step", type=float, default=0.05,
                        help="PPF relativeSamplingStep (default %(default)s; 0.04 trains several times longer)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="Markdown report (default %(default)s)")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    python = os.path.relpath(sys.executable) if sys.executable.startswith(os.getcwd()) else sys.executable
    command = in_checkout(shlex.join([python, *sys.argv] if argv is None else [python, __file__, *argv]))
    count = 4 if args.quick else args.scenes
    started = datetime.now(timezone.utc)
    load_start = os.getloadavg()[0]
    version = code_version()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    part = bundled_bolt()
    specs = scene_specs(count, args.seed)
    calibration = specs[0].config().calibration
    settings = PeerSettings.for_part(part.diameter_mm, max(calibration.x_pitch_mm, calibration.y_pitch_mm),
                                     args.ppf_scans, args.ppf_sampling_step)

    tqdm.write("setting up binpick and the peers ...")
    methods = [Binpick(part, calibration), Fpfh(part, settings.fpfh, "fpfh")]
    if not args.no_full:
        methods.append(Fpfh(part, replace(settings.fpfh, crop_radius_mm=None), "fpfh-full"))
    names = [m.name for m in methods] + ([] if args.no_ppf else ["ppf"])
    scores: dict[str, list[Score]] = {name: [] for name in names}
    by_name = {spec.name: spec for spec in specs}

    with tempfile.TemporaryDirectory(prefix="binpick-peers-") as tmp:
        ppf = None if args.no_ppf else Ppf(part, settings.ppf, Path(tmp), settings.fpfh.crop_radius_mm)
        scenes: dict[str, Scene] = {}
        began = time.perf_counter()
        first = simulate(specs[0], part)
        simulate_s = time.perf_counter() - began
        for method in methods:  # one untimed run of each method, so that no first call pays for imports and caches
            method.run(first)
        tqdm.write(text_table(SCAN_HEADER, [], LIVE_WIDTHS))
        for i, spec in enumerate(tqdm(specs, desc="scenes", unit="scene")):
            began = time.perf_counter()
            scene = first if i == 0 else simulate(spec, part)
            simulate_s += time.perf_counter() - began
            scenes[spec.name] = scene
            rows = []
            for method in methods:
                s = score(method.run(scene), scene, part)
                scores[method.name].append(s)
                rows.append(scan_row(spec, s))
            if ppf is not None and (settings.ppf.max_scans is None or i < settings.ppf.max_scans):
                ppf.prepare(scene)
            tqdm.write(text_table(SCAN_HEADER, rows, LIVE_WIDTHS).split("\n", 2)[2])
        if ppf is not None and ppf.prepared:
            tqdm.write(f"OpenCV PPF on {len(ppf.prepared)} scans (one subprocess: training, then matching) ...")
            estimates = ppf.run_all()
            rows = []
            for scene_name, estimate in estimates.items():
                s = score(estimate, scenes[scene_name], part)
                scores["ppf"].append(s)
                rows.append(scan_row(by_name[scene_name], s))
            tqdm.write(text_table(SCAN_HEADER, rows, LIVE_WIDTHS))
            methods.append(ppf)

    summary = summary_rows(scores)
    print()
    print(text_table(SUMMARY_HEADER, summary))
    load = f"{load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end"
    if code_version() != version:
        version += f"; at the end: {code_version()}"
    report = render_report(args, command, started, specs, settings, methods, scores, summary, simulate_s, part, load,
                           version)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report)
    print(f"\nwrote {args.out}")
    return 0


def render_report(args, command, started, specs, settings, methods, scores, summary, simulate_s, part,
                  load: str, version: str) -> str:
    m = machine()
    specs_by_name = {s.name: s for s in specs}
    f, p = settings.fpfh, settings.ppf
    ppf_scans = len(scores.get("ppf", []))
    lines = [
        "# binpick against its peers",
        "",
        f"Generated by `benchmarks/peers.py` on {started.strftime('%Y-%m-%d %H:%M UTC')}; do not edit by hand.",
        "",
        f"- command: `{command}`",
        f"- machine: {m['nproc']} CPUs (nproc), {m['cpu']}; {m['platform']}; 1-minute load average {load} "
        "(other work on the machine slows every method alike)",
        f"- binpick: {version}",
        f"- software: Python {m['python']}, numpy {m['numpy']}, Open3D {m['open3d']}"
        + (f", OpenCV (contrib, peer venv) {methods[-1].opencv}" if ppf_scans else ""),
        f"- scenes: {len(specs)} simulated piles of {part.name} bolts (diameter {part.diameter_mm:.2f} mm), seed "
        f"{args.seed}, thesis calibration (0.5 mm pixels, 200 x 200); simulation took {simulate_s:.0f} s",
        "",
        "## Summary",
        "",
        markdown_table(SUMMARY_HEADER, summary),
        "",
        "- **strict**: first estimate's origin within 0.5 mm and axis within 2° of a pickable instance (nothing "
        "lies on it, or it is the topmost), matched by `registration.match.match_pick` (model points: the mesh "
        "vertices; symmetry: continuous about the axis).",
        f"- **loose**: ADD-S under 10 % of the diameter ({LOOSE_ADD_S_FRACTION * part.diameter_mm:.2f} mm) of a "
        "pickable instance.",
        f"- **confidently wrong**: the method is sure of its first estimate and it is not loosely right. Sure: "
        f"binpick returned a pick; FPFH fitness ≥ {f.accept_fitness}; PPF top result with ≥ {p.accept_votes} votes.",
        "- A peer's first estimate is scored whether or not the peer is sure of it (no estimate: RANSAC found no "
        "consensus); binpick's success counts only its picks (a scan where it returns none is a failure, not a "
        "confident error).",
        "- Median errors are over the scans with an estimate, to the matched instance.",
        "- Time: wall clock around the method's per-scan work (binpick: `Locator.locate`; FPFH: spike removal, "
        "crop, downsampling, normals, features, RANSAC, ICP; PPF: spike removal and crop here, plus matching and "
        "ICP measured inside its subprocess), after one untimed warm-up scan; one-time setup below. Open3D's "
        "FPFH and RANSAC use all cores; OpenCV's PPF runs on one.",
    ]
    if ppf_scans and ppf_scans < len(specs):
        lines.append(f"- PPF ran on the first {ppf_scans} of the {len(specs)} scans only (`--ppf-scans`): it is slow.")
    lines += ["", "## By scene condition (strict success / confidently wrong)", "",
              markdown_table(["condition", *scores.keys()], breakdown_rows(specs_by_name, scores)), "",
              "## Confidence quartiles (25 / 50 / 75 %)", "",
              "How well each method's own confidence separates its right estimates from its wrong ones "
              "(binpick: the depth-check confidence of its pick; FPFH: fitness; PPF: votes).", "",
              markdown_table(["method", "loosely right", "wrong"], confidence_rows(scores)), "",
              "## Acceptance thresholds", "",
              "Of all scans: how often the method is sure, sure and (loosely) right, and sure but wrong "
              "(confidently wrong), at the threshold the summary uses and at the alternative.", "",
              markdown_table(["method", "sure when", "sure", "sure and right", "confidently wrong"],
                             acceptance_rows(scores, settings)), "",
              "## One-time setup (not in the per-scan time)", ""]
    lines += [f"- {method.name}: {method.setup_note()}" for method in methods]
    lines += ["", "## Settings", "",
              f"Derived from the part's diameter D = {part.diameter_mm:.2f} mm and the pixel pitch "
              f"{f.model_spacing_mm} mm (`PeerSettings.for_part`).", "",
              "**binpick**: `Locator(database)` with `LocateConfig.for_database` defaults; database "
              "`DatabaseConfig(step_deg=5, symmetry=bolt.symmetry)` from `database.cache.cached_database`.", "",
              "**fpfh** (Open3D's global-registration tutorial, in mm): scan cleaned by "
              "`scanner.spikes.remove_spikes`, cropped to a sphere of radius D around its highest point "
              "(`fpfh-full`: not cropped); model: points sampled on the mesh every pitch, with the faces' normals.", "",
              markdown_table(["setting", "value", "why"], [
                  ["voxel", f"{f.voxel_mm:.3f} mm", "D / 25"],
                  ["normal radius / max nn", f"{f.normal_radius_mm:.3f} mm / {f.normal_max_nn}", "2 voxels; "
                   "scan normals turned toward the sensor, model normals the mesh's"],
                  ["FPFH radius / max nn", f"{f.feature_radius_mm:.3f} mm / {f.feature_max_nn}", "5 voxels"],
                  ["RANSAC distance", f"{f.ransac_distance_mm:.3f} mm", "1.5 voxels (tutorial)"],
                  ["RANSAC", f"mutual filter, 3 points, edge checker {f.edge_length_ratio}, distance checker, "
                   f"{f.ransac_iterations} iterations, confidence {f.ransac_confidence}; Open3D seeded {f.seed} "
                   "before every scan", "tutorial"],
                  ["ICP", "point-to-plane, distances " + ", ".join(f"{d:.3f}" for d in f.icp_distances_mm)
                   + f" mm, {f.icp_iterations} iterations each, dense model to the full-resolution crop",
                   "coarse to fine, like binpick's own ICP (4, 2, 1 px); the last level is at the "
                   "scale of the tutorial's single 0.4-voxel pass"],
                  ["confidence", f"fitness of the ICP pose at {f.fitness_distance_mm:.3f} mm, sure ≥ "
                   f"{f.accept_fitness}", "Open3D's fitness (model points with a scan point that close) at the "
                   "coarsest ICP distance; the brief's 0.5: at most about half of the model's surface faces the "
                   "sensor, so fitness stays near or under 0.5 even for right poses (see the acceptance table, and "
                   f"its pilot rule {f.pilot_fitness}, fixed like PPF's on seed 1)"],
                  ["crop", f"sphere of {f.crop_radius_mm:.2f} mm around the top", "one part diameter: holds the "
                   "whole topmost part. With the bin walls in view the highest point is on the rim, and the crop "
                   "holds no whole bolt: that is the rule as briefed; `fpfh-full` shows the method without it"],
              ]), "",
              "**ppf** (`benchmarks/peer_ppf.py` in `benchmarks/.peer-venv`): the same crop with the scan's grid "
              "normals; model: the same dense mesh cloud. OpenCV samples both clouds on a grid of the given "
              "fraction of their own bounding box per axis.", "",
              markdown_table(["setting", "value", "why"], [
                  ["relativeSamplingStep", p.relative_sampling_step, "model grid ~0.65 x 0.75 x 1.1 mm, about "
                   "the FPFH voxel. The brief's 0.04 trained for 300 s and took 14-21 s per scan on 4 pilot scans "
                   "(`--seed 1 --quick --ppf-sampling-step 0.04`, machine shared with another job): at the ~20 s "
                   "limit, so one step coarser (pilot: 33 s training, 3-11 s per scan)"],
                  ["relativeDistanceStep", p.relative_distance_step, "OpenCV's default; ~1.5 mm of the model's "
                   "~29 mm bounding-box diameter"],
                  ["numAngles", p.num_angles, "OpenCV's default"],
                  ["relativeSceneSampleStep", p.scene_sample_step, "every 5th sampled scene point is a "
                   "reference point (OpenCV's sample takes every 40th of a whole scene; the crop is small)"],
                  ["relativeSceneDistance", p.scene_distance, "scene grid ~1.4 mm on a ~55 mm crop: about the "
                   "model's"],
                  ["ICP", f"top {p.icp_top} results, {p.icp_iterations} iterations, tolerance {p.icp_tolerance}, "
                   f"rejection scale {p.icp_rejection_scale}, {p.icp_levels} levels", "iterations, tolerance and "
                   "rejection scale of OpenCV's sample; 4 pyramid levels (sample: 8) for the small clouds; the "
                   "best is the first result after ICP (OpenCV keeps the detector's vote order)"],
                  ["sure", f"top result ≥ {p.accept_votes} votes", "just below the weakest right top result (874 votes) "
                   "of a pilot run on 8 scenes of `--seed 1` (right: 874-1335, wrong: 612-1200 votes)"],
              ]), "",
              "## Scenes", "",
              markdown_table(["scene", "seed", "settings"], [[s.name, s.seed, s.describe()] for s in specs]), "",
              "## Every scan", "",
              markdown_table(SCAN_HEADER, [scan_row(specs_by_name[s.estimate.scene], s)
                                           for items in scores.values() for s in items]), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
