"""How large a database may grow: the angular step chosen for a part, and what a build will cost.

The step of the orientation sampling sets the template count: it grows as the step
to the power -3 for a part without symmetry (SO(3)), -2 for one round about an axis.
An angle bracket sampled at 5 degrees has 137 160 templates: a gigabyte on disk and
more than the machine for `locate`. So the default step, ``"auto"``, is chosen from the
part and the budget (`choose_step`):

- never finer than a pixel at the part's rim, ``atan(pitch / radius)``: finer templates
  differ by less than the scanner can see (2.1 deg for the bundled bolt at 0.5 mm);
- never finer than the thesis's 5 deg: its benchmark shows ICP carries a rough pose from
  a 5-degree grid to the truth, so a finer grid only costs time (the bolt keeps its
  thesis grid of 2592 templates);
- otherwise the finest step, in 0.5-degree steps, whose database fits the budget
  (`DatabaseBudget`: the file, the memory `locate` needs, the rays to render), up to
  `MAX_AUTO_STEP_DEG`.

`plan_database` says before anything is rendered what a build will cost (templates,
file size, memory for `locate` and for the build) and which limit it exceeds;
``binpick build-db`` prints it and refuses, unless ``--force``, a build over a limit or
at a step finer than a pixel at the rim. `render_compact` renders in bounded chunks and
stores each one compactly, so that the build's memory does not grow with the dense
templates either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .render import TemplateGrid, render_templates
from .sampling import HEX_CELL
from .store import (BYTES_PER_TEMPLATE, SEARCH_BLOCK_BYTES_MAX, CompactTemplates, format_bytes,
                    machine_memory_bytes, search_index_bytes)

# The thesis's step, the finest the default goes (its accuracy benchmark holds there).
THESIS_STEP_DEG = 5.0
# The coarsest step the default goes: a rough pose half a step off is still in ICP's reach.
MAX_AUTO_STEP_DEG = 30.0
# Steps tried by "auto", from the finest allowed up.
AUTO_STEP_INCREMENT_DEG = 0.5
# Limits of a default build (see DatabaseBudget).
FILE_LIMIT_BYTES = 200 * 10**6
LOCATE_LIMIT_BYTES = 2 * 2**30
LOCATE_MEMORY_SHARE = 0.5
BUILD_MEMORY_SHARE = 0.5
BUILD_RAYS_LIMIT = 150 * 10**6
# Resident memory of a process with binpick's libraries loaded (numpy, SciPy, Open3D, OpenCV), measured.
PROCESS_BASE_BYTES = 400 * 10**6
# Templates rendered to estimate the bytes of a footprint, from the sampling at a coarse step.
SAMPLE_STEP_DEG = 20.0
SAMPLE_TEMPLATES = 48
# Dense templates (heights and masks) rendered at once by `render_compact`.
RENDER_CHUNK_BYTES = 64 * 2**20
# Memory of one batch of rays in `database.render.render_templates` (2 M rays: their origins and
# directions, Open3D's hits and normals, and numpy's copies of them), measured.
RAY_BATCH_BYTES = 150 * 10**6

@dataclass(frozen=True)
class DatabaseBudget:
    """What a default database may cost.

    Attributes
    ----------
    file_bytes : int
        The database file (default 200 MB).
    locate_bytes : int or None
        Resident memory of `locate` with the database (None: 2 GiB, or half the machine's
        memory if that is less).
    build_bytes : int or None
        Resident memory of the build (None: half the machine's memory).
    build_rays : int
        Rays cast to render the templates (150 million: about 25 s on two cores); only
        the automatic step keeps to it, a given step is not refused for time.
    """

    file_bytes: int = FILE_LIMIT_BYTES
    locate_bytes: int | None = None
    build_bytes: int | None = None
    build_rays: int = BUILD_RAYS_LIMIT

    def locate_limit(self) -> int:
        if self.locate_bytes is not None:
            return int(self.locate_bytes)
        return int(min(LOCATE_LIMIT_BYTES, LOCATE_MEMORY_SHARE * machine_memory_bytes()))

    def build_limit(self) -> int:
        if self.build_bytes is not None:
            return int(self.build_bytes)
        return int(BUILD_MEMORY_SHARE * machine_memory_bytes())


@dataclass(frozen=True)
class TemplateCost:
    """What one template costs, measured on a sample of the part's templates.

    Attributes
    ----------
    file_bytes : float
        Mean bytes in the file: footprint bits, heights and the per-template arrays.
    search_bytes : float
        Bytes in the rough search's index (`database.store.search_index_bytes`).
    rays : int
        Rays cast to render it (the grid's pixels).
    """

    file_bytes: float
    search_bytes: float
    rays: int

    @classmethod
    def measure(cls, shape, rotations: np.ndarray, grid: TemplateGrid, z_step_mm: float) -> "TemplateCost":
        """Render up to `SAMPLE_TEMPLATES` of `rotations` (spread evenly) and measure their compact size."""
        pick = np.unique(np.linspace(0, len(rotations) - 1, min(SAMPLE_TEMPLATES, len(rotations))).astype(int))
        rendered = render_templates(shape, rotations[pick], grid)
        compact = CompactTemplates.from_dense(rendered.depth, rendered.mask, z_step_mm)
        pixels = compact.nbytes / len(compact)
        return cls(pixels + BYTES_PER_TEMPLATE, search_index_bytes(1, grid.shape), grid.shape[0] * grid.shape[1])


@dataclass(frozen=True)
class StepChoice:
    """The sampling step and why.

    Attributes
    ----------
    step_deg : float
    reason : str
    pixel_step_deg : float
        The step at which neighbouring templates differ by a pixel at the part's rim.
    automatic : bool
    """

    step_deg: float
    reason: str
    pixel_step_deg: float
    automatic: bool


@dataclass(frozen=True)
class DatabasePlan:
    """What a build will cost, before it starts.

    Attributes
    ----------
    step : StepChoice
    templates : int
    template_shape : (int, int)
    file_bytes, locate_bytes, build_bytes : int
        Estimates: the file, `locate`'s resident memory, the build's.
    rays : int
    budget : DatabaseBudget
    """

    step: StepChoice
    templates: int
    template_shape: tuple[int, int]
    file_bytes: int
    locate_bytes: int
    build_bytes: int
    rays: int
    budget: DatabaseBudget = field(default_factory=DatabaseBudget)

    def problems(self) -> list[str]:
        """Why the build should not go ahead without ``--force`` (empty: it may)."""
        found = []
        if self.step.step_deg < self.step.pixel_step_deg * (1 - 1e-9):
            found.append(f"a step of {self.step.step_deg:g} deg is finer than a pixel at the part's rim "
                         f"({self.step.pixel_step_deg:.2g} deg): its neighbouring templates look the same")
        if self.file_bytes > self.budget.file_bytes:
            found.append(f"the file would be about {format_bytes(self.file_bytes)}, over the "
                         f"{format_bytes(self.budget.file_bytes)} limit")
        if self.locate_bytes > self.budget.locate_limit():
            found.append(f"locate would need about {format_bytes(self.locate_bytes)}, over the "
                         f"{format_bytes(self.budget.locate_limit())} limit")
        if self.build_bytes > self.budget.build_limit():
            found.append(f"the build would need about {format_bytes(self.build_bytes)}, over the "
                         f"{format_bytes(self.budget.build_limit())} limit (half the machine's memory)")
        return found

    def summary(self) -> str:
        """One line: templates, grid, file size and memory."""
        h, w = self.template_shape
        return (f"{self.templates} templates of {h} x {w} px: file about {format_bytes(self.file_bytes)}, "
                f"locate about {format_bytes(self.locate_bytes)}, build about {format_bytes(self.build_bytes)} "
                f"and {self.rays / 1e6:.0f} M rays")


def pixel_step_deg(radius_mm: float, pitch_mm: float) -> float:
    """The rotation that moves the part's rim by one pixel: ``atan(pitch / radius)``, in degrees."""
    return math.degrees(math.atan2(pitch_mm, max(radius_mm, 1e-9)))


def count_orientations(sampling: str, step_deg: float, symmetry) -> int:
    """Templates of a sampling at `step_deg`, counted without sampling them (`database.sampling`'s rules)."""
    flip = bool(getattr(symmetry, "dihedral", False))   # a part that looks the same upside down: half the axes
    if sampling == "grid":
        return len(np.arange(0.0, (180.0 if flip else 360.0) - 1e-9, step_deg)) * len(
            np.arange(0.0, 180.0 - 1e-9, step_deg))
    spacing = math.radians(step_deg)
    directions = max(2, int(round(4 * math.pi / (HEX_CELL * spacing**2))))
    if flip:  # the Fibonacci lattice's points with z >= 0: z_i = 1 - (2i + 1) / n
        directions = (directions - 1) // 2 + 1
    if symmetry.continuous:
        return directions
    return directions * len(np.arange(0.0, 360.0 / max(symmetry.order, 1) - 1e-9, step_deg))


def estimate(count: int, cost: TemplateCost, shape: tuple[int, int]) -> tuple[int, int, int]:
    """File, `locate` and build bytes of a database of `count` templates."""
    file_bytes = count * cost.file_bytes
    locate = PROCESS_BASE_BYTES + count * cost.search_bytes + SEARCH_BLOCK_BYTES_MAX + file_bytes
    # the build holds the compact templates twice while it joins the chunks, one dense chunk and one batch of rays
    build = PROCESS_BASE_BYTES + 2 * file_bytes + RENDER_CHUNK_BYTES + RAY_BATCH_BYTES
    return int(file_bytes), int(locate), int(build)


def choose_step(requested, radius_mm: float, pitch_mm: float, count_at, cost: TemplateCost, shape,
                budget: DatabaseBudget) -> StepChoice:
    """The sampling step: `requested`, or for ``"auto"`` the rule of the module's description.

    Parameters
    ----------
    requested : float or "auto"
    radius_mm : float
        The part's radius about its origin.
    pitch_mm : float
        The coarser of the scanner's two pixel pitches.
    count_at : callable
        ``count_at(step_deg) -> int``, the template count of the sampling.
    cost : TemplateCost
    shape : (int, int)
        The template grid.
    budget : DatabaseBudget
    """
    pixel = pixel_step_deg(radius_mm, pitch_mm)
    if requested != "auto":
        step = float(requested)
        if not (math.isfinite(step) and 0 < step <= 90):
            raise ValueError(f"the angular step must lie in (0, 90] degrees, got {requested}")
        return StepChoice(step, f"{step:g} deg as given", pixel, False)
    finest = math.ceil(max(THESIS_STEP_DEG, pixel) * 10) / 10
    coarser = np.arange(math.floor(finest / AUTO_STEP_INCREMENT_DEG + 1) * AUTO_STEP_INCREMENT_DEG,
                        MAX_AUTO_STEP_DEG + 1e-9, AUTO_STEP_INCREMENT_DEG)
    steps = [finest, *(float(s) for s in coarser)]
    limits = (budget.file_bytes, budget.locate_limit(), budget.build_limit())
    rim = f"a pixel at the {radius_mm:.1f} mm rim is {pixel:.2g} deg"
    if pixel > THESIS_STEP_DEG:
        first = f"auto: {finest:g} deg, a pixel at the {radius_mm:.1f} mm rim (finer templates would look the same)"
    else:
        first = f"auto: {finest:g} deg, the thesis's step, the finest the default goes ({rim})"
    for step in steps:
        count = count_at(step)
        fits = all(b <= limit for b, limit in zip(estimate(count, cost, shape), limits)) \
            and count * cost.rays <= budget.build_rays
        if fits and step == finest:
            return StepChoice(step, first, pixel, True)
        if fits:
            return StepChoice(step, f"auto: {step:g} deg, the finest step from {finest:g} deg whose database fits "
                                    f"the budget ({_budget_text(budget)}); {rim}", pixel, True)
    return StepChoice(MAX_AUTO_STEP_DEG, f"auto: {MAX_AUTO_STEP_DEG:g} deg, the coarsest allowed, and still over the "
                                         f"budget ({_budget_text(budget)})", pixel, True)


def _budget_text(budget: DatabaseBudget) -> str:
    return (f"file {format_bytes(budget.file_bytes)}, locate {format_bytes(budget.locate_limit())}, "
            f"{budget.build_rays / 1e6:.0f} M rays to render")


def plan_database(step: StepChoice, count: int, cost: TemplateCost, shape: tuple[int, int],
                  budget: DatabaseBudget) -> DatabasePlan:
    """The plan of a build of `count` templates at `step`."""
    file_bytes, locate, build = estimate(count, cost, shape)
    return DatabasePlan(step, count, tuple(shape), file_bytes, locate, build, count * cost.rays, budget)


def render_compact(mesh, rotations: np.ndarray, grid: TemplateGrid, z_step_mm: float, occlusion=None,
                   progress=None) -> tuple[CompactTemplates, np.ndarray]:
    """`database.render.render_templates` in chunks of `RENDER_CHUNK_BYTES`, each stored compactly.

    Returns
    -------
    templates : CompactTemplates
    origin_z : (K,) ndarray
    """
    per_chunk = max(1, RENDER_CHUNK_BYTES // (5 * grid.shape[0] * grid.shape[1]))
    total = len(rotations)
    report = None if progress is None else (lambda done, _: progress(done, total))
    parts, origin_z = [], []
    for first in range(0, total, per_chunk):
        rendered = render_templates(mesh, rotations[first:first + per_chunk], grid, occlusion, report)
        parts.append(CompactTemplates.from_dense(rendered.depth, rendered.mask, z_step_mm))
        origin_z.append(rendered.origin_z)
        del rendered
    return CompactTemplates.concatenate(parts), np.concatenate(origin_z)
