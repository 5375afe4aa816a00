"""Building the pose reference database from a part's mesh (thesis §3.2, Fig. 27).

    mesh ──▶ orientations (grid or SO(3), reduced by symmetry) ──▶ raycast templates ──▶ database
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from scanner.calibration import Calibration
from scanner.parts import Symmetry

from .mesh import mesh_sha256
from scanner.shadows import Camera

from .budget import (AUTO_STEP_INCREMENT_DEG as AUTO_STEP_FIX_DEG, MAX_AUTO_STEP_DEG, SAMPLE_STEP_DEG, DatabaseBudget, DatabasePlan, TemplateCost, choose_step, count_orientations,
                     plan_database, render_compact)
from .render import TemplateGrid
from .revolve import surface_of_revolution
from .sampling import detect_symmetry, grid_rotations, so3_rotations
from .store import TemplateDatabase

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DatabaseConfig:
    """How to build a database.

    Attributes
    ----------
    step_deg : float or "auto"
        Angular step of the orientation sampling (thesis: 10 or 5 degrees); "auto" chooses
        it from the part's size, the pixel pitch and `budget` (`database.budget.choose_step`).
    sampling : "grid", "so3" or "auto"
        The thesis's two-angle grid (parts symmetric about their z axis), a general
        near-uniform SO(3) sampling, or: the grid for a continuously symmetric part,
        SO(3) otherwise.
    symmetry : Symmetry or None
        The part's symmetry; None detects it from the mesh.
    symmetry_tolerance_mm : float
        How far a symmetry may move the surface, when detected.
    occlusion : Camera or None
        The scanner's camera: render what it sees (its shadows) rather than the full top view.
    margin_px : int
        Empty pixels around the part's circumscribed disc in every template.
    budget : DatabaseBudget
        What the database may cost (file, memory); "auto" keeps to it.
    nearly_axial_mean_px, nearly_axial_high_px : float
        A part whose surface lies on average within the first, and 90 % of it within
        the second, pixels of its surface of revolution is sampled as round (when its
        symmetry is detected). The bundled bolt: 0.13 and 0.57 px at 0.5 mm; a hex nut: 2 and 4 px.
    """

    step_deg: float | Literal["auto"] = "auto"
    sampling: Literal["grid", "so3", "auto"] = "auto"
    symmetry: Symmetry | None = None
    symmetry_tolerance_mm: float = 0.05
    occlusion: Camera | None = None
    margin_px: int = 2
    budget: DatabaseBudget = field(default_factory=DatabaseBudget)
    nearly_axial_mean_px: float = 0.25
    nearly_axial_high_px: float = 1.0


def build_database(mesh, calibration: Calibration | None = None, config: DatabaseConfig | None = None,
                   part_name: str = "part", progress=None, check=None) -> TemplateDatabase:
    """Render the depth templates of `mesh` over a set of orientations.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The part, in mm, in its model frame (poses found later refer to this frame).
    calibration : Calibration, optional
        The scanner's; sets the templates' pixel pitch. Default: the thesis's.
    config : DatabaseConfig, optional
    part_name : str
    progress : callable, optional
        Called as ``progress(done, total)`` after each batch of templates.
    check : callable, optional
        Called as ``check(plan)`` with the `database.budget.DatabasePlan` before anything
        is rendered; it may raise to refuse the build. Default: log a warning if the
        plan has problems.

    Returns
    -------
    TemplateDatabase
    """
    calibration = calibration or Calibration()
    config = config or DatabaseConfig()
    mesh_symmetry = detect_symmetry(mesh, config.symmetry_tolerance_mm)
    symmetry, symmetry_reason = choose_symmetry(mesh, mesh_symmetry, calibration, config)
    log.info("symmetry %s: %s", symmetry.describe(), symmetry_reason)
    sampling = choose_sampling(config.sampling, symmetry)
    grid = TemplateGrid.for_part(float(np.linalg.norm(mesh.vertices, axis=1).max()), calibration, config.margin_px)
    shape, template_mesh = template_surface(mesh, symmetry, mesh_symmetry)
    plan, rotations = plan_build(shape, sampling, symmetry, grid, calibration, config)
    if check is not None:
        check(plan)
    elif plan.problems():
        log.warning("building anyway: %s", "; ".join(plan.problems()))
    if rotations is None:
        rotations = sample_orientations(sampling, plan.step.step_deg, symmetry)
    log.info("rendering %d templates of %s (%s, %s) on a %d x %d grid", len(rotations), part_name, sampling,
             plan.step.reason, *grid.shape)
    templates, origin_z = render_compact(shape, rotations, grid, calibration.z_scale_mm, config.occlusion, progress)
    header = {
        "part": part_name,
        "mesh_sha256": mesh_sha256(mesh),
        "sampling": {"kind": sampling, "step_deg": plan.step.step_deg},
        "step_choice": plan.step.reason,
        "symmetry": symmetry.to_dict(),
        "symmetry_reason": symmetry_reason,
        # The mesh's exact symmetry, which may be less than the one sampled (the bolt's hex head).
        "mesh_symmetry": mesh_symmetry.to_dict(),
        "occlusion": None if config.occlusion is None else {
            "triangulation_angle_deg": config.occlusion.triangulation_angle_deg,
            "camera_side": config.occlusion.side},
        "margin_px": config.margin_px,
        "template_mesh": template_mesh,
    }
    origin_px = np.tile(np.array(grid.centre_px, dtype=float), (len(rotations), 1))
    return TemplateDatabase(rotations, templates, origin_px, origin_z,
                            np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64),
                            calibration, header)


def choose_symmetry(mesh, mesh_symmetry: Symmetry, calibration: Calibration,
                    config: DatabaseConfig) -> tuple[Symmetry, str]:
    """The symmetry the sampling may assume, and why.

    The one given in `config`, if any; otherwise the mesh's own, except that a part within
    about a pixel of its surface of revolution (a hex bolt from any CAD source: only its
    head is not round) is sampled as round, as the thesis did, and the turn the sampling
    skips is searched against the real mesh later.
    """
    if config.symmetry is not None:
        return config.symmetry, "given"
    if mesh_symmetry.continuous:
        return mesh_symmetry, f"the mesh is {mesh_symmetry.describe()} (within {config.symmetry_tolerance_mm:g} mm)"
    pitch = min(calibration.x_pitch_mm, calibration.y_pitch_mm)
    for axis in candidate_axes(mesh, mesh_symmetry):
        mean, high = revolution_deviation(mesh, axis)
        if mean <= config.nearly_axial_mean_px * pitch and high <= config.nearly_axial_high_px * pitch:
            symmetry = Symmetry(axis, 0, mesh_symmetry.flip_axis if mesh_symmetry.order > 1 else None)
            return symmetry, (f"nearly axial: the mesh lies {mean:.3f} mm from its surface of revolution on average "
                              f"(90 % within {high:.3f} mm) at a {pitch:g} mm pixel; its exact symmetry is "
                              f"{mesh_symmetry.describe()}")
    return mesh_symmetry, (f"the mesh is {mesh_symmetry.describe()} (within {config.symmetry_tolerance_mm:g} mm) "
                           "and not round to within a pixel")


def candidate_axes(mesh, mesh_symmetry: Symmetry) -> list[np.ndarray]:
    """Axes a part may be nearly round about: its symmetry axis if it has one, else its principal axes of inertia."""
    if mesh_symmetry.order > 1:
        return [np.asarray(mesh_symmetry.axis, float)]
    return [np.asarray(a, float) / np.linalg.norm(a) for a in mesh.principal_inertia_vectors]


def revolution_deviation(mesh, axis: np.ndarray, samples: int = 4000, seed: int = 0) -> tuple[float, float]:
    """Mean and 90th-percentile distance (mm) of points on the mesh from its surface of revolution about `axis`."""
    import open3d as o3d
    import trimesh

    solid = surface_of_revolution(mesh, axis)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(solid.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(solid.faces, np.uint32)))
    points = trimesh.sample.sample_surface(mesh, samples, seed=seed)[0]
    distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    return float(distance.mean()), float(np.percentile(distance, 90))


def template_surface(mesh, symmetry: Symmetry, mesh_symmetry: Symmetry):
    """The surface templates are rendered from, and its name.

    A sampling that takes the part as round about an axis it is not quite round about
    renders the part's surface of revolution (`database.revolve`): every template then
    holds for every turn about the axis, as the sampling assumes. Otherwise the part itself.
    """
    if symmetry.continuous and not mesh_symmetry.continuous:
        return surface_of_revolution(mesh, symmetry.axis), "surface of revolution"
    return mesh, "part"


def choose_sampling(sampling: str, symmetry: Symmetry) -> str:
    """Resolve "auto": the thesis's grid covers every view only of a part symmetric about its z axis."""
    if sampling == "auto":
        return "grid" if symmetry.continuous and np.allclose(np.abs(symmetry.axis), [0, 0, 1]) else "so3"
    if sampling not in ("grid", "so3"):
        raise ValueError(f"sampling must be 'grid', 'so3' or 'auto', got {sampling!r}")
    if sampling == "grid" and not (symmetry.continuous and np.allclose(np.abs(symmetry.axis), [0, 0, 1])):
        log.warning("the thesis's grid leaves out turns about the part's z axis, but this part is not symmetric "
                    "about it (symmetry %s): some views will be missing", symmetry.to_dict())
    return sampling


def sample_orientations(sampling: str, step_deg: float, symmetry: Symmetry) -> np.ndarray:
    """The rotations of the chosen sampling at `step_deg`."""
    if sampling == "grid":
        # the grid's x turns carry the axis round a full circle: half of it, for a part that looks the same flipped
        return grid_rotations(step_deg, x_range_deg=180.0 if symmetry.dihedral else 360.0)
    return so3_rotations(step_deg, symmetry)


# Beyond this many templates (estimated) the rotations are not sampled before the build is allowed:
# sampling SO(3) itself would take minutes.
SAMPLE_BEFORE_CHECK_MAX = 500_000


def plan_build(mesh, sampling: str, symmetry: Symmetry, grid: TemplateGrid, calibration: Calibration,
               config: DatabaseConfig) -> tuple[DatabasePlan, np.ndarray | None]:
    """The step (given, or chosen by `database.budget.choose_step`) and what the build will cost.

    The cost of a template is measured on a few rendered ones; the count is that of the
    sampling itself, sampled here unless it is too large to sample quickly.

    Returns
    -------
    plan : DatabasePlan
    rotations : (K, 3, 3) ndarray or None
        The sampled rotations, or None if there were too many to sample before the check.
    """
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    pitch = max(calibration.x_pitch_mm, calibration.y_pitch_mm)
    cost = TemplateCost.measure(mesh, sample_orientations(sampling, SAMPLE_STEP_DEG, symmetry), grid,
                                calibration.z_scale_mm)

    def count_at(step_deg: float) -> int:
        return count_orientations(sampling, step_deg, symmetry)

    step = choose_step(config.step_deg, radius, pitch, count_at, cost, grid.shape, config.budget)
    while True:
        count, rotations = count_at(step.step_deg), None
        if count <= SAMPLE_BEFORE_CHECK_MAX:
            rotations = sample_orientations(sampling, step.step_deg, symmetry)
            count = len(rotations)
        plan = plan_database(step, count, cost, grid.shape, config.budget)
        # the count rule may lag behind the sampling: where the real count is over the budget, go coarser
        if not (step.automatic and plan.problems() and step.step_deg + AUTO_STEP_FIX_DEG <= MAX_AUTO_STEP_DEG):
            return plan, rotations
        step = replace(step, step_deg=step.step_deg + AUTO_STEP_FIX_DEG,
                       reason=f"{step.reason}; {step.step_deg + AUTO_STEP_FIX_DEG:g} deg for the real count")
