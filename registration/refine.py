"""Refinement of a rough pose by ICP between the part's mesh and the scan (Park et al. 2010).

Point-to-plane ICP with a robust (Tukey) kernel (`registration.icp`, Open3D's
algorithm compiled) aligns the scan points near the posed model to points sampled on
the mesh that face the scanner, in a few rounds of shrinking correspondence distance;
each round recomputes which model points face the scanner.

A part seen from one side may not pin down all six degrees of freedom: the flat top
of a bolt standing on its head lets ICP slide sideways by centimetres. After ICP the
normals of the final correspondences show along which directions the visible
surface observes a translation; the origin moves only along those, keeps the rough
pose's position along the others, and may not move or turn beyond a bound at all.

ICP sums its normal equations in one order on one thread: Open3D's own ICP, on several
threads, summed in an order that changed from call to call, and on a surface that
observes a direction only weakly (a standing bolt's flat top) those last-bit
differences grew to millimetres and flipped picks between runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh
from numba import njit
from scipy.spatial.transform import Rotation

from .icp import PointGrid, point_to_plane_icp

# Scan points the spin search compares at most.
SPIN_POINTS = 300
# A model surface gets at least this many points, however coarse the spacing.
MIN_SURFACE_POINTS = 100
# Outline alignment: a weak direction needs this much horizontal component, the outline this
# many visible pixels; distances count up to this many pixels; the fine search steps a pitch / this.
OUTLINE_MIN_COMPONENT = 0.3
OUTLINE_MIN_PIXELS = 12
OUTLINE_CAP_PX = 4
OUTLINE_REFINE = 5
# ...and a shift is taken only if it brings the outline this much closer (a fraction of the distance before).
OUTLINE_GAIN = 0.8
# Turns of a flat face's outline are tried this far apart, first every this many steps over the whole range
# (and at the coarse shifts), then every step about the best of those.
OUTLINE_TURN_STEP_DEG = 0.5
OUTLINE_COARSE_TURN_STEPS = 4
# `slide_in_plane`'s grid over its whole reach counts this many footprint pixels or so (every k-th).
SLIDE_COARSE_PIXELS = 400


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the ICP refinement.

    Attributes
    ----------
    correspondence_mm : tuple of float
        Maximum correspondence distance of each ICP round (coarse to fine).
    iterations : int
        ICP iterations per round at most...
    converged : float
        ...and a round ends once fitness and RMSE change by less than this (relative).
    kernel_mm : float
        Scale of the Tukey kernel: residuals well beyond it stop counting.
    facing_deg : float
        Model points whose normals are within this of the scanner's direction (+z) are used.
    observed_ratio : float
        A translation direction counts as observed when its information is at least
        this fraction of the best-observed direction's.
    max_shift_mm : float
        Refinement may move the model origin at most this far from the rough pose...
    max_turn_deg : float
        ...and turn it at most this much.
    spin_step_deg : float
        Step of the search over turns about the part's axis that the database's
        sampling left out (see `best_spin`): twice this before ICP, this after it.
    slide_min_gain : float
        `slide_to_agree` moves a pose along the axis ICP could not observe only where that
        makes at least this fraction of its footprint more agree with the scan.
    """

    correspondence_mm: tuple[float, ...] = (2.0, 1.0, 0.5)
    iterations: int = 30
    converged: float = 1e-4
    kernel_mm: float = 0.5
    facing_deg: float = 80.0
    observed_ratio: float = 0.02
    max_shift_mm: float = 4.0
    max_turn_deg: float = 15.0
    spin_step_deg: float = 5.0
    slide_min_gain: float = 0.03


@dataclass
class Refinement:
    """The result of refining one rough pose.

    Attributes
    ----------
    pose : (4, 4) ndarray
        Refined model -> scanner pose, mm.
    fitness : float
        Fraction of scan points with a model point within the last correspondence distance.
    rmse_mm : float
        RMS distance of those correspondences.
    unobserved : int
        Translation directions the visible surface did not pin down (kept from the rough pose).
    clamped : bool
        Whether the bound on the motion from the rough pose was hit.
    weak : (3, n) ndarray
        Those directions, as unit columns (scanner frame).
    least : (3, 1) ndarray
        The translation direction the visible surface observes least, observed or not (a
        channel's length, pinned only by its ends), as a unit column; (3, 0) where ICP kept
        too few correspondences to tell.
    """

    pose: np.ndarray
    fitness: float
    rmse_mm: float
    unobserved: int
    clamped: bool
    weak: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    least: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))


class ModelSurface:
    """Points and normals sampled on a part's mesh, in its model frame, for ICP.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    spacing_mm : float
        About one point per `spacing_mm` x `spacing_mm` of surface.
    seed : int
    """

    def __init__(self, mesh, spacing_mm: float, seed: int = 0):
        count = max(MIN_SURFACE_POINTS, int(math.ceil(mesh.area / spacing_mm**2)))
        points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
        self.points = np.asarray(points, float)      # plain arrays: trimesh's tracked ones cost a call per slice
        self.normals = np.asarray(mesh.face_normals, float)[faces]
        self.radius_mm = float(np.linalg.norm(mesh.vertices, axis=1).max())
        self._grids: dict[float, PointGrid] = {}

    def grid(self, radius_mm: float) -> PointGrid:
        """The points' grid for nearest points within `radius_mm` (built once per radius)."""
        if radius_mm not in self._grids:
            self._grids[radius_mm] = PointGrid(self.points, radius_mm)
        return self._grids[radius_mm]

    def facing(self, rotation: np.ndarray, facing_deg: float) -> np.ndarray:
        """Indices of the points whose normal, turned by `rotation`, faces the scanner (+z)."""
        return np.nonzero(self.normals @ rotation[2] > math.cos(math.radians(facing_deg)))[0]


def refine_pose(scan_points: np.ndarray, rough_pose: np.ndarray, surface: ModelSurface,
                config: RefineConfig) -> Refinement:
    """Refine `rough_pose` so that the model surface fits `scan_points` (N, 3, scanner frame).

    ICP estimates the scanner -> model transform, the source being the scan and the
    target the model surface (whose normals are exact), one round per correspondence
    distance (`registration.icp.point_to_plane_icp`).
    """
    estimate = np.linalg.inv(rough_pose)
    fitness, rmse, pairs, target_index = 0.0, 0.0, np.zeros((0, 2), int), None
    for distance in config.correspondence_mm:
        rotation = np.linalg.inv(estimate)[:3, :3]
        target_index = surface.facing(rotation, config.facing_deg)
        kernel = config.kernel_mm if config.kernel_mm > 0 else distance  # 0: the round's own distance
        estimate, fitness, rmse, pairs = point_to_plane_icp(
            scan_points, surface.points[target_index], surface.normals[target_index], distance, estimate, kernel,
            config.converged, config.iterations)
    pose = np.linalg.inv(estimate)
    normals = surface.normals[target_index][pairs[:, 1]] @ pose[:3, :3].T if len(pairs) else np.zeros((0, 3))
    guarded, weak, clamped = guard_translation(rough_pose, pose, normals, config)
    return Refinement(guarded, fitness, rmse, weak.shape[1], clamped, weak, least_observed(normals))


def least_observed(normals: np.ndarray) -> np.ndarray:
    """The translation direction that correspondences with these normals (N, 3) observe least: the eigenvector
    of ``sum(n n^T)`` with the least eigenvalue (`guard_translation`), a unit (3, 1) column; (3, 0) for fewer
    than three normals."""
    information = observed_information(normals)
    return np.zeros((3, 0)) if information is None else information[1][:, :1]


def observed_information(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The eigenvalues (ascending) and unit eigenvectors (columns) of ``sum(n n^T)`` over correspondences' normals
    (N, 3): how much they observe a translation along each direction; None for fewer than three normals."""
    if len(normals) < 3:
        return None
    return np.linalg.eigh(normals.T @ normals)


def guard_translation(rough_pose: np.ndarray, pose: np.ndarray, normals: np.ndarray,
                      config: RefineConfig) -> tuple[np.ndarray, np.ndarray, bool]:
    """Keep ICP's motion of the origin only along directions the visible surface observes, within bounds.

    Point-to-plane ICP learns about a translation along direction v only from
    correspondences whose normals have a component along v: the information is
    ``sum(n n^T)`` over the final correspondences' normals (scanner frame). Along its
    weak eigenvectors (a flat top's in-plane directions, a cylinder's axis) the origin
    stays where the rough pose put it. A motion longer than `max_shift_mm`, or a turn
    larger than `max_turn_deg`, is scaled back to the bound.

    Returns
    -------
    pose : (4, 4) ndarray
    weak : (3, n) ndarray
        The n translation directions left to the rough pose (0 to 3), unit columns.
    clamped : bool
    """
    guarded = pose.copy()
    shift = pose[:3, 3] - rough_pose[:3, 3]
    weak_directions = np.eye(3)
    information = observed_information(normals)
    if information is not None:
        values, vectors = information
        weak_directions = vectors[:, values < config.observed_ratio * values.max()]
    shift -= weak_directions @ (weak_directions.T @ shift)
    clamped = False
    length = float(np.linalg.norm(shift))
    if length > config.max_shift_mm:
        shift *= config.max_shift_mm / length
        clamped = True
    relative = pose[:3, :3] @ rough_pose[:3, :3].T
    angle = math.degrees(math.acos(min(1.0, max(-1.0, (float(np.trace(relative)) - 1.0) / 2.0))))
    if angle > config.max_turn_deg:
        turn = Rotation.from_matrix(relative)
        turn = Rotation.from_rotvec(turn.as_rotvec() * config.max_turn_deg / math.degrees(turn.magnitude()))
        guarded[:3, :3] = turn.as_matrix() @ rough_pose[:3, :3]
        clamped = True
    guarded[:3, 3] = rough_pose[:3, 3] + shift
    return guarded, weak_directions, clamped


def best_spin(scan_points: np.ndarray, pose: np.ndarray, surface: ModelSurface, axis: np.ndarray,
              angles_deg: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """The pose turned about the part's own `axis` (model frame, through the origin) that fits the scan best.

    The database's orientation sampling may leave out a turn about an axis the part is
    only nearly symmetric about (the bolt's hex head); this tries the turns
    `angles_deg` and keeps the one whose model surface lies closest to the scan points
    (distances truncated at `tolerance_mm`). All turns are tried in one nearest-point query (`icp.PointGrid`).
    """
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    if len(scan_points) > SPIN_POINTS:  # an even subset says as much about the turn
        scan_points = scan_points[np.linspace(0, len(scan_points) - 1, SPIN_POINTS).astype(int)]
    turns = Rotation.from_rotvec(np.outer(np.radians(angles_deg), axis)).as_matrix()    # (T, 3, 3)
    inverse = np.linalg.inv(pose)
    local = scan_points @ inverse[:3, :3].T + inverse[:3, 3]                             # model frame
    # turning the model by S is turning the scan points by S^T in the model frame
    # a point's turns one after the other: each lies near the one before (`PointGrid.distances`)
    turned = np.einsum("tji,nj->nti", turns, local)
    distance = surface.grid(tolerance_mm).distances(turned.reshape(-1, 3), tolerance_mm)
    # each turn's costs contiguous: their mean is summed as it was with the turns first (the same numbers)
    cost = np.ascontiguousarray(np.minimum(distance, tolerance_mm).reshape(-1, len(turns)).T) ** 2
    best = turns[int(np.argmin(cost.mean(axis=1)))]
    result = pose.copy()
    result[:3, :3] = pose[:3, :3] @ best
    return result


def shown_directions(weak: np.ndarray) -> np.ndarray:
    """The directions of `weak` (3, n) whose horizontal part the scan can show (`OUTLINE_MIN_COMPONENT`)."""
    return weak[:, np.linalg.norm(weak[:2], axis=0) > OUTLINE_MIN_COMPONENT]


def align_outline(pose: np.ndarray, weak: np.ndarray, heights: np.ndarray, model_heights: np.ndarray,
                  calibration, config: RefineConfig, edge_jump_mm: float, agree_mm: float,
                  turn_deg: float = 0.0) -> np.ndarray:
    """Slide the pose along the directions ICP could not observe until its outline lies on the scan's edges.

    A standing bolt's flat top tells ICP nothing about where it lies sideways, but its
    outline does: the model's visible outline pixels (footprint pixels on its border
    where the scan agrees with it) should fall on the scan's edges (height jumps and the
    border of missing data). The shift along the weak directions' horizontal parts that
    brings them there (mean distance, by a distance transform of the edges, coarse to
    fine within `max_shift_mm`) is applied to the pose along the weak directions
    themselves: a tilted face (a bracket's leg on a slope) slides in its own plane, not
    off it.

    Parameters
    ----------
    pose : (4, 4) ndarray
    weak : (3, n) ndarray
        Directions left unobserved (`Refinement.weak`).
    heights, model_heights : (H, W) ndarray
        The scan, and the model raycast at `pose` (NaN off the model).
    calibration : Calibration
    config : RefineConfig
    edge_jump_mm, agree_mm : float
        A height step that makes an edge; how close scan and model count as agreeing.
    turn_deg : float
        Where both horizontal directions are unobserved (a flat face up: a plate, a
        bracket's leg), ICP cannot observe the turn about the vertical either; the
        outline is then also turned, about its centre, within this (0: not turned):
        every `OUTLINE_COARSE_TURN_STEPS` turn steps with every shift, then every
        `OUTLINE_TURN_STEP_DEG` about the best of those.
    """
    from scipy import ndimage

    from .segment import depth_edges

    directions = shown_directions(weak)
    plane = directions[:2]                               # their horizontal parts, what the outline shows
    footprint = np.isfinite(model_heights)
    if plane.shape[1] == 0 or not footprint.any():
        return pose
    rows, cols = np.nonzero(footprint)
    pad = int(math.ceil(config.max_shift_mm / min(calibration.x_pitch_mm, calibration.y_pitch_mm))) + 2
    window = (slice(max(0, rows.min() - pad), rows.max() + pad + 1), slice(max(0, cols.min() - pad), cols.max() + pad + 1))
    scan, model, inside = heights[window], model_heights[window], footprint[window]
    seen = np.isfinite(scan)
    edges = depth_edges(scan, edge_jump_mm) | (seen & ndimage.binary_dilation(~seen, np.ones((3, 3), bool)))
    border = inside & ~ndimage.binary_erosion(inside) & seen & (np.abs(scan - model) <= agree_mm)
    if border.sum() < OUTLINE_MIN_PIXELS or not edges.any():
        return pose
    distance = ndimage.distance_transform_edt(~edges, sampling=(calibration.y_pitch_mm, calibration.x_pitch_mm))
    r, c = np.nonzero(border)
    basis, _ = np.linalg.qr(plane)                       # orthonormal horizontal directions (2, m)
    pitch = max(calibration.x_pitch_mm, calibration.y_pitch_mm)
    x, y = c * calibration.x_pitch_mm, r * calibration.y_pitch_mm   # window mm
    centre = np.array([x.mean(), y.mean()])
    pixel = np.array([calibration.x_pitch_mm, calibration.y_pitch_mm])
    outline, field = np.stack([x, y], axis=1), distance.astype(np.float32)

    def scorer(angles: np.ndarray) -> OutlineCost:
        return OutlineCost(field, turn_about(outline, centre, angles) / pixel, basis / pixel[:, None],
                           OUTLINE_CAP_PX * pitch)

    stages = ((config.max_shift_mm, pitch), (pitch, pitch / OUTLINE_REFINE))
    angles = np.zeros(1)
    if turn_deg > 0 and basis.shape[1] == 2:  # a grid through 0: no turn is the first candidate
        # every few steps over the whole range with every shift, then every step about the best turn
        steps = int(turn_deg // OUTLINE_TURN_STEP_DEG)
        coarse = np.arange(-(steps // OUTLINE_COARSE_TURN_STEPS), steps // OUTLINE_COARSE_TURN_STEPS + 1)
        coarse_angles = coarse * OUTLINE_COARSE_TURN_STEPS * OUTLINE_TURN_STEP_DEG
        shifts, values = best_shifts(scorer(coarse_angles), np.zeros((len(coarse), basis.shape[1])), stages)
        k = int(np.lexsort((np.abs(coarse_angles), values))[0])
        around = coarse[k] * OUTLINE_COARSE_TURN_STEPS + np.arange(1 - OUTLINE_COARSE_TURN_STEPS,
                                                                  OUTLINE_COARSE_TURN_STEPS)
        angles = around[np.abs(around) <= steps] * OUTLINE_TURN_STEP_DEG
        start = np.tile(shifts[k], (len(angles), 1))
        stages = stages[1:]
    else:
        start = np.zeros((1, basis.shape[1]))
    best, values = best_shifts(scorer(angles), start, stages)
    # the least cost, and of equal costs the smallest turn
    k = int(np.lexsort((np.abs(angles), values))[0])
    before = float(scorer(np.zeros(1))(np.zeros((1, 1, basis.shape[1])))[0, 0])
    if values[k] > OUTLINE_GAIN * before:
        return pose  # not clearly better than where it was: noise, not an outline
    best, angle = best[k], float(angles[k])
    moved = pose.copy()
    if angle:
        turn = Rotation.from_euler("z", angle, degrees=True).as_matrix()
        pivot = np.array([window[1].start * calibration.x_pitch_mm + centre[0],
                          window[0].start * calibration.y_pitch_mm + centre[1], pose[2, 3]])
        moved[:3, :3] = turn @ pose[:3, :3]
        moved[:3, 3] = pivot + turn @ (pose[:3, 3] - pivot)
    # the shift seen from above, made along the weak directions themselves: a tilted face slides in its own plane
    moved[:3, 3] += directions @ np.linalg.lstsq(plane, basis @ best, rcond=None)[0]
    return moved


def slide_to_agree(pose: np.ndarray, weak: np.ndarray, heights: np.ndarray, model_heights: np.ndarray,
                   calibration, config: RefineConfig, agree_mm: float) -> np.ndarray:
    """Slide the pose along the one direction ICP could not observe to where most of its footprint agrees with
    the scan.

    A lying dowel's side tells ICP nothing about where the dowel lies along its axis, and
    its outline tells `align_outline` only where the outline agrees with the scan: with
    one end laid on the shadow beyond the part and the other inside the part's scan,
    neither end does, and a dowel 1.9 mm off along its axis was picked at 0.93 (the truth:
    0.996; dowel seq00-0002 of seeds 600000). Moved by t along the weak direction d, the
    model's height at pixel p + t d_xy is its height at p plus t d_z: the footprint
    pixels whose scan there agrees within `agree_mm` are counted (`agreeing_pixels`) at
    every shift within `config.max_shift_mm`, a pixel pitch / 2 apart, and the pose is
    moved to the middle of the run of shifts with the most, the one nearest where it is,
    where that gains at least `config.slide_min_gain` of the footprint.

    Parameters
    ----------
    pose : (4, 4) ndarray
    weak : (3, n) ndarray
        Directions left unobserved (`Refinement.weak`); nothing is done unless exactly one
        of them has a horizontal part the scan can show.
    heights, model_heights : (H, W) ndarray
        The scan, and the model raycast at `pose` (NaN off the model).
    calibration : Calibration
    config : RefineConfig
    agree_mm : float
    """
    directions = shown_directions(weak)
    rows, cols = np.nonzero(np.isfinite(model_heights))
    if directions.shape[1] != 1 or len(rows) < OUTLINE_MIN_PIXELS:
        return pose
    direction = directions[:, 0]
    pitch = max(calibration.x_pitch_mm, calibration.y_pitch_mm)
    shifts = np.arange(-config.max_shift_mm, config.max_shift_mm + pitch / 4, pitch / 2)
    agree = agreeing_pixels(heights, rows, cols, model_heights[rows, cols],
                            shifts * (direction[1] / calibration.y_pitch_mm),
                            shifts * (direction[0] / calibration.x_pitch_mm), shifts * direction[2], agree_mm)
    here = int(np.argmin(np.abs(shifts)))
    if agree.max() - agree[here] < config.slide_min_gain * len(rows):
        return pose
    best = np.flatnonzero(agree == agree.max())
    nearest = int(best[np.argmin(np.abs(shifts[best]))])
    run = [nearest]   # the run of equally good shifts around the nearest: its middle
    while run[-1] + 1 in best:
        run.append(run[-1] + 1)
    while run[0] - 1 in best:
        run.insert(0, run[0] - 1)
    moved = pose.copy()
    moved[:3, 3] += float(np.mean(shifts[run])) * direction
    return moved


def slide_in_plane(pose: np.ndarray, weak: np.ndarray, heights: np.ndarray, model_heights: np.ndarray,
                   calibration, reach_mm: float, agree_mm: float, min_gain: float) -> np.ndarray:
    """Slide the pose within the directions ICP could not observe, as far as a rough pose may be off, to where
    most of its footprint agrees with the scan.

    A channel's web or a plate's face, flat and facing the scanner, tells ICP nothing
    about where the part lies across it, and `align_outline` looks for its outline only
    within `RefineConfig.max_shift_mm`. The rough pose is off by more where a view a few degrees
    off fits a prismatic part better slid along its length: the last channel of a
    sequence, open side up, its far end in the bin wall's band of missing data, was placed
    by a view 4 deg off 7.8 mm along its length into the band, where nothing contradicts
    it, and refused (0.76; the truth 0.98; development channel seq03-0007 of seeds
    2300000). The footprint pixels that agree with the scan within `agree_mm`
    (`agreeing_pixels`) are counted at the shifts along the shown weak directions within
    `reach_mm`, a pixel pitch apart (a channel's walls are four pixels wide: a
    coarser grid stepped over the ridge of shifts that lays them on their scan; counted over
    an even subset of `SLIDE_COARSE_PIXELS` pixels or so), then every half pitch within a
    pitch of the best, over every pixel (of equals, the nearest where it is); the pose
    moves to the middle of the shifts with the most, where that gains at least `min_gain`
    of the footprint, and a pixel.

    Parameters
    ----------
    pose : (4, 4) ndarray
    weak : (3, n) ndarray
        Directions left unobserved (`Refinement.weak`); those the scan can show
        (`shown_directions`: one or two) are slid along.
    heights, model_heights : (H, W) ndarray
        The scan, and the model raycast at `pose` (NaN off the model).
    calibration : Calibration
    reach_mm : float
        How far the pose may be slid along each direction.
    agree_mm : float
    min_gain : float

    Returns
    -------
    (4, 4) ndarray
        The moved pose, or `pose` itself where no shift gains enough.
    """
    directions = shown_directions(weak)
    rows, cols = np.nonzero(np.isfinite(model_heights))
    if directions.shape[1] == 0 or len(rows) < OUTLINE_MIN_PIXELS:
        return pose
    model = model_heights[rows, cols]
    pitch = max(calibration.x_pitch_mm, calibration.y_pitch_mm)
    per_mm = np.array([1.0 / calibration.x_pitch_mm, 1.0 / calibration.y_pitch_mm, 1.0])

    def agreement(shifts: np.ndarray, every: int = 1) -> np.ndarray:   # (S, m) shifts -> (S,) pixels agreeing
        moved = (shifts @ directions.T) * per_mm          # (S, 3): columns, rows, mm up
        return agreeing_pixels(heights, rows[::every], cols[::every], model[::every], moved[:, 1], moved[:, 0],
                               moved[:, 2], agree_mm)

    start = np.zeros((1, directions.shape[1]))
    shifts = shift_grid(reach_mm, pitch, directions.shape[1])
    agree = agreement(shifts, max(1, len(rows) // SLIDE_COARSE_PIXELS))
    most = np.flatnonzero(agree == agree.max())
    nearest = shifts[most[np.argmin(np.linalg.norm(shifts[most], axis=1))]]
    shifts = nearest + shift_grid(pitch, pitch / 2, directions.shape[1])
    agree = agreement(shifts)
    if agree.max() - agreement(start)[0] < max(min_gain * len(rows), 1):
        return pose
    best = shifts[agree == agree.max()].mean(axis=0)   # the middle of the plateau of equally good shifts
    moved = pose.copy()
    moved[:3, 3] += directions @ best
    return moved


def agreeing_pixels(heights: np.ndarray, rows: np.ndarray, cols: np.ndarray, model: np.ndarray,
                    row_shifts: np.ndarray, col_shifts: np.ndarray, rises_mm: np.ndarray,
                    agree_mm: float) -> np.ndarray:
    """(S,): for each of S shifts, the footprint pixels (`rows`, `cols`, model heights `model`) whose scan, at the
    pixel moved by (`row_shifts`, `col_shifts`) pixels (rounded to the nearest, half to even), lies within
    `agree_mm` of the model raised by `rises_mm`; off the scan, or where it has no data, a pixel does not agree.

    One compiled pass (`count_agreeing`): a slide in a plane tries a thousand shifts of two
    thousand pixels, as numpy a pass over arrays of two million per step.
    """
    return count_agreeing(np.ascontiguousarray(heights, np.float64), np.asarray(rows, np.int64),
                          np.asarray(cols, np.int64), np.asarray(model, np.float64),
                          np.asarray(row_shifts, np.float64), np.asarray(col_shifts, np.float64),
                          np.asarray(rises_mm, np.float64), float(agree_mm))


@njit(cache=True, nogil=True)
def count_agreeing(heights, rows, cols, model, row_shifts, col_shifts, rises, agree_mm):  # pragma: no cover - compiled
    """`agreeing_pixels`' count, shift by shift, with numpy's arithmetic: (scan - model) - rise, NaN agreeing not."""
    h, w = heights.shape
    counts = np.zeros(len(row_shifts), np.int64)
    for s in range(len(row_shifts)):
        count = 0
        for i in range(len(rows)):
            r = int(np.rint(rows[i] + row_shifts[s]))
            c = int(np.rint(cols[i] + col_shifts[s]))
            if 0 <= r < h and 0 <= c < w and abs(heights[r, c] - model[i] - rises[s]) <= agree_mm:
                count += 1
        counts[s] = count
    return counts


def best_shifts(cost: "OutlineCost", start: np.ndarray, stages) -> tuple[np.ndarray, np.ndarray]:
    """Coarse to fine, every turn of `cost` at once: the grid of shifts (`shift_grid`) of each (reach, step) of
    `stages` about each turn's best so far, from `start` (A, m). Returns each turn's best shift (A, m) and its cost
    (A,)."""
    best, values = start, None
    for reach, step in stages:
        grid = shift_grid(reach, step, start.shape[1])                       # (S, m)
        costs = cost(best[:, None, :] + grid[None])                          # (A, S)
        chosen = np.argmin(costs, axis=1)
        best, values = best + grid[chosen], costs[np.arange(len(best)), chosen]
    return best, values


def turn_about(points: np.ndarray, centre: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
    """(A, N, 2): the 2-D `points` (N, 2) turned about `centre` by each of `angles_deg` (counter-clockwise)."""
    radians = np.radians(angles_deg)
    cos, sin = np.cos(radians)[:, None, None], np.sin(radians)[:, None, None]
    offset = points - centre
    return centre + np.concatenate([cos * offset[None, :, :1] - sin * offset[None, :, 1:],
                                    sin * offset[None, :, :1] + cos * offset[None, :, 1:]], axis=2)


def shift_grid(reach: float, step: float, dimensions: int) -> np.ndarray:
    """(S, dimensions): the grid of steps `step` from -`reach` to `reach` along each dimension."""
    axis = np.arange(-reach, reach + 1e-9, step)
    return np.stack(np.meshgrid(*[axis] * dimensions, indexing="ij"), axis=-1).reshape(-1, dimensions)


class OutlineCost:
    """Mean distance from an outline, turned and shifted, to the nearest edge, for many turns and shifts at once.

    Parameters
    ----------
    distance : (H, W) float32 ndarray
        Distance transform of the edges (mm), sampled bilinearly, the border value beyond it.
    turned : (A, N, 2) ndarray
        The outline's pixels under each of A turns, as (column, row) in pixels.
    basis : (2, m) ndarray
        The directions a shift runs along, in pixels per unit of shift (column, row).
    cap : float
        Distances count up to this (mm).
    """

    def __init__(self, distance: np.ndarray, turned: np.ndarray, basis: np.ndarray, cap: float):
        self.distance, self.turned, self.basis, self.cap = distance, turned.astype(np.float32), basis, cap

    def __call__(self, shifts: np.ndarray) -> np.ndarray:
        """(A, S) costs of the shifts (A, S, m), one set of S per turn."""
        offsets = (shifts @ self.basis.T).astype(np.float32)                         # (A, S, 2) pixels
        cols = self.turned[:, None, :, 0] + offsets[:, :, None, 0]                     # (A, S, N)
        rows = self.turned[:, None, :, 1] + offsets[:, :, None, 1]
        return np.minimum(sample_bilinear(self.distance, cols, rows), self.cap).mean(axis=-1)


# cv2.remap takes maps of fewer than 32767 rows and columns.
REMAP_LIMIT = 32000


def sample_bilinear(image: np.ndarray, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """`image` (float32) interpolated bilinearly at (`cols`, `rows`) of any shape, the nearest border value outside.

    `cv2.remap` over all positions at once: what scipy's ``map_coordinates(order=1, mode="nearest")`` gives,
    five times faster.
    """
    import cv2

    width = cols.shape[-1] if cols.ndim and 0 < cols.shape[-1] < REMAP_LIMIT else 1
    map_x = np.ascontiguousarray(cols, np.float32).reshape(-1, width)
    map_y = np.ascontiguousarray(rows, np.float32).reshape(-1, width)
    values = [cv2.remap(image, map_x[k:k + REMAP_LIMIT], map_y[k:k + REMAP_LIMIT], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE) for k in range(0, len(map_x), REMAP_LIMIT)]
    return (values[0] if len(values) == 1 else np.concatenate(values)).reshape(cols.shape)
