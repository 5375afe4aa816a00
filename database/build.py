"""Building the pose reference database from a part's mesh (thesis §3.2, Fig. 27).

    mesh ──▶ orientations (grid or SO(3), reduced by symmetry) ──▶ raycast templates ──▶ database
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from scanner.calibration import Calibration
from scanner.parts import Symmetry

from .mesh import mesh_sha256
from scanner.shadows import Camera

from .render import TemplateGrid, render_templates
from .revolve import surface_of_revolution
from .sampling import detect_symmetry, grid_rotations, so3_rotations
from .store import TemplateDatabase

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DatabaseConfig:
    """How to build a database.

    Attributes
    ----------
    step_deg : float
        Angular step of the orientation sampling (thesis: 10 or 5 degrees).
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
    """

    step_deg: float = 5.0
    sampling: Literal["grid", "so3", "auto"] = "auto"
    symmetry: Symmetry | None = None
    symmetry_tolerance_mm: float = 0.05
    occlusion: Camera | None = None
    margin_px: int = 2


def build_database(mesh, calibration: Calibration | None = None, config: DatabaseConfig | None = None,
                   part_name: str = "part", progress=None) -> TemplateDatabase:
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

    Returns
    -------
    TemplateDatabase
    """
    calibration = calibration or Calibration()
    config = config or DatabaseConfig()
    mesh_symmetry = detect_symmetry(mesh, config.symmetry_tolerance_mm)
    symmetry = config.symmetry or mesh_symmetry
    sampling = choose_sampling(config.sampling, symmetry)
    rotations = sample_orientations(sampling, config.step_deg, symmetry)
    grid = TemplateGrid.for_part(float(np.linalg.norm(mesh.vertices, axis=1).max()), calibration, config.margin_px)
    log.info("rendering %d templates of %s (%s, %g deg) on a %d x %d grid", len(rotations), part_name, sampling,
             config.step_deg, *grid.shape)
    shape, template_mesh = template_surface(mesh, symmetry, mesh_symmetry)
    templates = render_templates(shape, rotations, grid, config.occlusion, progress)
    header = {
        "part": part_name,
        "mesh_sha256": mesh_sha256(mesh),
        "sampling": {"kind": sampling, "step_deg": config.step_deg},
        "symmetry": symmetry.to_dict(),
        # The mesh's exact symmetry, which may be less than the one sampled (the bolt's hex head).
        "mesh_symmetry": mesh_symmetry.to_dict(),
        "occlusion": None if config.occlusion is None else {
            "triangulation_angle_deg": config.occlusion.triangulation_angle_deg,
            "camera_side": config.occlusion.side},
        "margin_px": config.margin_px,
        "template_mesh": template_mesh,
    }
    origin_px = np.tile(np.array(grid.centre_px, dtype=float), (len(rotations), 1))
    return TemplateDatabase(rotations, templates.depth, templates.mask, origin_px, templates.origin_z,
                            np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64),
                            calibration, header)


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
        return grid_rotations(step_deg)
    return so3_rotations(step_deg, symmetry)
