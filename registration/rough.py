"""Rough pose by normalized cross-correlation against the database (thesis §3.3).

The thesis slid every template over the image with Matlab's ``normxcorr2`` and took
the highest peak; background pixels, zero in its templates, swamped the score when
parts touched (its Fig. 43). Here the correlation is masked: it runs only over the
pixels where the template shows the part and the scan has data, so neither the
template's background nor the scan's shadows count.

The search is coarse to fine, and only where the candidate can be:

1. every template, at a coarse scale (pixels pooled by `coarse_factor`), at every
   shift that keeps the template's centre near the candidate's centre, scored by
   masked NCC computed for all templates and shifts at once as matrix products;
2. the best templates at full resolution, by OpenCV's ``matchTemplate``
   (``TM_CCOEFF_NORMED`` with the template's mask: the thesis's ``normxcorr2``),
   with a sub-pixel peak;
3. the peak converts into a 6-DoF pose: the template's rotation, and the model
   origin at the peak pixel, at the template's base plane plus ``origin_z``, the
   base plane set by the median height difference between scan and template.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from database.store import TemplateDatabase
from scanner.calibration import Calibration

# A pooled block is valid when at least 1/MIN_BLOCK_SHARE of its pixels are.
MIN_BLOCK_SHARE = 4
# Masked NCC is undefined over fewer pixels than this, or on a flat patch.
MIN_OVERLAP_PX = 8
MIN_VARIANCE = 1e-9


@dataclass(frozen=True)
class RoughConfig:
    """Settings of the NCC search.

    Attributes
    ----------
    coarse_factor : int
        Pixels pooled per side in the coarse search over all templates.
    search_mm : float
        How far the template's centre may lie from the candidate's centre.
    refine_count : int
        Templates re-scored at full resolution.
    top_k : int
        Hypotheses handed to refinement.
    min_coverage : float
        Fraction of a template's footprint the scan must show for a score to count.
    distinct_deg : float
        Hypotheses whose rotations lie closer than this (up to symmetry) are one.
    """

    coarse_factor: int = 4
    search_mm: float = 8.0
    refine_count: int = 24
    top_k: int = 6
    min_coverage: float = 0.4
    distinct_deg: float = 10.0


@dataclass
class Hypothesis:
    """A rough pose: a template placed on the scan.

    Attributes
    ----------
    template : int
    score : float
        Masked NCC at the peak, in [-1, 1].
    pose : (4, 4) ndarray
        Model -> scanner, mm.
    peak_px : (float, float)
        Sub-pixel (row, col) in the scan where the template's centre lies.
    """

    template: int
    score: float
    pose: np.ndarray
    peak_px: tuple[float, float]


@dataclass(frozen=True)
class TemplateStack:
    """Templates flattened and stacked for `masked_ncc`: [mask; depth; depth^2] and [mask; depth].

    Attributes
    ----------
    weights : (3, K, P) float32 ndarray
    values : (2, K, P) float32 ndarray
    area : (K,) ndarray
        Pixels of each template's mask.
    """

    weights: np.ndarray
    values: np.ndarray
    area: np.ndarray

    @classmethod
    def of(cls, depth: np.ndarray, mask: np.ndarray) -> "TemplateStack":
        """Stack (K, ...) templates and masks."""
        k = len(depth)
        m = mask.reshape(k, -1).astype(np.float32)
        t = np.where(mask, depth, 0.0).reshape(k, -1).astype(np.float32)
        return cls(np.stack([m, t, t * t]), np.stack([m, t]), m.sum(axis=1))

    def __len__(self) -> int:
        return self.weights.shape[1]


def masked_ncc(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, extra: np.ndarray | None = None,
               min_overlap: int = MIN_OVERLAP_PX):
    """NCC of every template against scan patches, over the pixels both show.

    Parameters
    ----------
    stack : TemplateStack
        K templates of P pixels.
    patches : (S, P) or (K, S, P) ndarray
        Scan patches, flattened: S placements shared by all templates, or S of each
        template's own. Values where `valid` is False are ignored.
    valid : bool ndarray, the shape of `patches`
        Where the scan has data.
    extra : bool ndarray, the shape of `patches`, optional
        Another pixel set; its overlap with each template's mask is returned too.
    min_overlap : int

    Returns
    -------
    ncc : (K, S) ndarray
        -1 where the overlap is too small or either side is flat.
    overlap : (K, S) ndarray
        Pixels compared.
    rms : (K, S) ndarray
        Root-mean-square height difference between scan and template once the best
        constant offset is taken out (the depth error of Park et al.), in mm.
    extra_overlap : (K, S) ndarray
        Only if `extra` is given: template mask pixels in `extra`.
    """
    k, n_s = len(stack), patches.shape[-2]
    # Centre the scan first: the sums below then stay small, and float32 keeps its digits.
    level = patches[valid].mean() if valid.any() else 0.0
    s = np.where(valid, patches - level, 0.0).astype(np.float32)
    sets = [valid] + ([extra] if extra is not None else [])
    pixel_sets = np.concatenate([x.astype(np.float32) for x in sets], axis=-2)
    scan_sets = np.concatenate([s, s * s], axis=-2)
    if patches.ndim == 2:  # shared placements: two large matrix products
        counts = (stack.weights.reshape(3 * k, -1) @ pixel_sets.T).reshape(3, k, -1)
        sums = (stack.values.reshape(2 * k, -1) @ scan_sets.T).reshape(2, k, -1)
    else:                  # each template's own placements
        counts = np.einsum("gkp,ksp->gks", stack.weights, pixel_sets)
        sums = np.einsum("gkp,ksp->gks", stack.values, scan_sets)
    n, sum_t, sum_t2 = (c[:, :n_s] for c in counts)
    sum_s, sum_s2, sum_ts = sums[0, :, :n_s], sums[0, :, n_s:], sums[1, :, :n_s]
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sum_ts - sum_t * sum_s / n
        var_t = sum_t2 - sum_t**2 / n
        var_s = sum_s2 - sum_s**2 / n
        ncc = cov / np.sqrt(var_t * var_s)
        rms = np.sqrt(np.maximum(var_t + var_s - 2 * cov, 0.0) / n)
    bad = (n < min_overlap) | (var_t <= MIN_VARIANCE * n) | (var_s <= MIN_VARIANCE * n) | ~np.isfinite(ncc)
    result = (np.where(bad, -1.0, ncc), n, np.where(bad, np.inf, rms))
    return result + (counts[0][:, n_s:],) if extra is not None else result


def shifted_patches(image: np.ndarray, valid: np.ndarray, shape: tuple[int, int],
                    corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Patches of `shape` whose top-left pixels are `corners` (n, 2), flattened, with their validity."""
    windows = np.lib.stride_tricks.sliding_window_view(np.where(valid, image, 0.0), shape)
    valid_windows = np.lib.stride_tricks.sliding_window_view(valid, shape)
    rows, cols = corners[:, 0], corners[:, 1]
    return windows[rows, cols].reshape(len(corners), -1), valid_windows[rows, cols].reshape(len(corners), -1)


def pool(stack: np.ndarray, mask: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Pool `factor` x `factor` blocks of valid pixels into their median.

    Works on the last two axes; rows and columns beyond a whole block are dropped.
    The median keeps a block on the surface that most of it shows where a mean would
    float between a part's top and the floor under its outline. A block is valid if at
    least a quarter of it is, so that a strip two pixels wide still shows at a pooling of four.
    """
    if factor == 1:
        return stack, mask
    *lead, h, w = stack.shape
    hh, ww = h // factor * factor, w // factor * factor
    shape = (*lead, hh // factor, factor, ww // factor, factor)
    blocks = np.where(mask, stack, np.nan)[..., :hh, :ww].reshape(shape)
    blocks = np.moveaxis(blocks, -3, -2).reshape(*lead, hh // factor, ww // factor, factor * factor)
    count = np.isfinite(blocks).sum(axis=-1)
    with warnings.catch_warnings():  # all-NaN blocks: invalid anyway
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(blocks, axis=-1)
    valid = count * MIN_BLOCK_SHARE >= factor * factor
    return np.where(valid, median, 0.0), valid


@dataclass
class TemplateIndex:
    """A database's templates flattened for the search, at full and at coarse resolution.

    Built once per database (`TemplateIndex.build`); the coarse templates are the
    full ones pooled by `factor`.
    """

    database: TemplateDatabase
    factor: int
    coarse: TemplateStack
    coarse_shape: tuple[int, int]

    @classmethod
    def build(cls, database: TemplateDatabase, factor: int) -> "TemplateIndex":
        depth, mask = pool(database.depth, database.mask, factor)
        return cls(database, factor, TemplateStack.of(depth, mask), depth.shape[1:])


@dataclass
class SearchWindow:
    """The part of the scan where a template may be placed: the candidate's centre plus the search reach.

    Attributes
    ----------
    heights, valid, candidate : 2-D ndarrays
        The window's scan heights (0 where invalid), validity and candidate pixels.
    top, left : int
        Scan pixel of the window's top-left corner.
    """

    heights: np.ndarray
    valid: np.ndarray
    candidate: np.ndarray
    top: int
    left: int

    @classmethod
    def around(cls, heights: np.ndarray, valid: np.ndarray, candidate: np.ndarray, template_shape: tuple[int, int],
               reach: tuple[int, int]) -> "SearchWindow":
        rows, cols = np.nonzero(candidate)
        h, w = template_shape
        top = int(round(rows.mean())) - h // 2 - reach[0]
        left = int(round(cols.mean())) - w // 2 - reach[1]
        shape = (h + 2 * reach[0], w + 2 * reach[1])
        window, window_valid = _cut_window(heights, valid, top, left, *shape)
        _, window_candidate = _cut_window(heights, candidate & valid, top, left, *shape)
        return cls(window, window_valid, window_candidate, top, left)

    def patches(self, shape: tuple[int, int], corners: np.ndarray, factor: int = 1):
        """Heights, validity and candidate pixels of the patches at `corners`, pooled by `factor`."""
        heights, valid = pool(self.heights, self.valid, factor)
        _, candidate = pool(self.candidate.astype(float), self.candidate, factor)
        values, valid_patches = shifted_patches(heights, valid, shape, corners)
        _, candidate_patches = shifted_patches(heights, candidate, shape, corners)
        return values, valid_patches, candidate_patches


def rough_poses(heights: np.ndarray, valid: np.ndarray, candidate: np.ndarray, index: TemplateIndex,
                calibration: Calibration, config: RoughConfig, distance=None) -> list[Hypothesis]:
    """Rough poses of the segmented candidate, best first.

    A placement is scored by its depth error (RMS height difference once the best
    offset is taken out) over the pixels where the template shows the part and the
    scan has data, divided by how well template and candidate overlap (their
    intersection over union): the shape must fit, and so must the outline.

    Parameters
    ----------
    heights : (H, W) ndarray
        Scan heights in mm.
    valid : (H, W) bool ndarray
        Pixels the search may compare (valid and not excluded).
    candidate : (H, W) bool ndarray
        The segmented part; template centres are searched within `config.search_mm`
        of its centre.
    index : TemplateIndex
    calibration : Calibration
    config : RoughConfig
    distance : callable, optional
        ``distance(R1, R2) -> degrees`` between two rotations up to the part's
        symmetry, to keep only distinct hypotheses.

    Returns
    -------
    list of Hypothesis
        At most `config.top_k`.
    """
    db, f = index.database, index.factor
    reach = (int(math.ceil(config.search_mm / calibration.y_pitch_mm / f)) * f,
             int(math.ceil(config.search_mm / calibration.x_pitch_mm / f)) * f)
    window = SearchWindow.around(heights, valid, candidate, db.template_shape, reach)
    ranked, corners = coarse_search(index, window, reach, config)
    placements = fine_search(db, window, ranked, corners, (f + 1) // 2, config.min_coverage)
    chosen = distinct(placements, db.rotations, distance, config)
    return [placement_hypothesis(db, window, k, corner, calibration) for k, corner in chosen]


def coarse_search(index: TemplateIndex, window: SearchWindow, reach: tuple[int, int],
                  config: RoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: every template at every shift on the pooled grid, in a few matrix products.

    Returns
    -------
    ranked : ndarray of int
        The `refine_count` best templates, best first.
    corners : (n, 2) ndarray
        Each one's best placement: its top-left in full-resolution window pixels.
    """
    f = index.factor
    steps = (2 * reach[0] // f + 1, 2 * reach[1] // f + 1)
    grid = np.array([(i, j) for i in range(steps[0]) for j in range(steps[1])])
    values, valid, candidate = window.patches(index.coarse_shape, grid, f)
    error = placement_error(index.coarse, values, valid, candidate, config.min_coverage)
    best = np.argmin(error, axis=1)
    best_error = error[np.arange(len(error)), best]
    ranked = np.array([k for k in np.argsort(best_error)[:config.refine_count] if np.isfinite(best_error[k])],
                      dtype=int)
    return ranked, grid[best[ranked]] * f


def fine_search(db: TemplateDatabase, window: SearchWindow, ranked: np.ndarray, corners: np.ndarray, reach: int,
                min_coverage: float) -> list[tuple[int, np.ndarray]]:
    """Step 2: the best templates at full resolution, each within `reach` px of its coarse placement.

    Returns
    -------
    list of (template, corner)
        Best first; corner is the sub-pixel top-left in window pixels.
    """
    if len(ranked) == 0:
        return []
    h, w = db.template_shape
    offsets = np.array([(i, j) for i in range(-reach, reach + 1) for j in range(-reach, reach + 1)])
    limit = np.array(window.heights.shape) - (h, w)
    placed = np.clip(corners[:, None, :] + offsets[None], 0, limit)          # (n, S, 2)
    flat = placed.reshape(-1, 2)
    values, valid = shifted_patches(window.heights, window.valid, (h, w), flat)
    _, candidate = shifted_patches(window.heights, window.candidate, (h, w), flat)
    n, s = placed.shape[:2]
    error = placement_error(TemplateStack.of(db.depth[ranked], db.mask[ranked]), values.reshape(n, s, -1),
                            valid.reshape(n, s, -1), candidate.reshape(n, s, -1), min_coverage)
    side = 2 * reach + 1
    found = []
    for i, k in enumerate(ranked):
        best = int(np.argmin(error[i]))
        if not np.isfinite(error[i, best]):
            continue
        grid = error[i].reshape(side, side)
        r, c = divmod(best, side)
        sub = np.array([_parabola_offset(grid, r, c, axis=0), _parabola_offset(grid, r, c, axis=1)])
        found.append((error[i, best], int(k), placed[i, best] + sub))
    found.sort(key=lambda item: item[0])
    return [(k, corner) for _, k, corner in found]


def placement_hypothesis(db: TemplateDatabase, window: SearchWindow, k: int, corner: np.ndarray,
                         calibration: Calibration) -> Hypothesis:
    """Step 4: a template's placement as a 6-DoF pose, with its masked NCC (OpenCV ``matchTemplate``).

    The base plane lies at the median height difference between scan and template
    over the pixels both show; the origin at ``origin_z`` above it, on the template's
    centre pixel.
    """
    import cv2

    h, w = db.template_shape
    r, c = np.rint(corner).astype(int)
    template, mask = db.depth[k].astype(np.float32), db.mask[k]
    inside = mask & window.valid[r:r + h, c:c + w]
    base = float(np.median(window.heights[r:r + h, c:c + w][inside] - template[inside]))
    # OpenCV's masked TM_CCOEFF_NORMED (the thesis's normxcorr2) has no per-pixel scan mask:
    # missing scan pixels take their nearest valid neighbour's height.
    patch = _fill_missing(window.heights[r:r + h, c:c + w], window.valid[r:r + h, c:c + w]).astype(np.float32)
    ncc = float(cv2.matchTemplate(patch, template, cv2.TM_CCOEFF_NORMED, mask=mask.astype(np.float32))[0, 0])
    peak = (window.top + corner[0] + h // 2, window.left + corner[1] + w // 2)
    return Hypothesis(int(k), ncc if np.isfinite(ncc) else -1.0, template_pose(db, k, peak, base, calibration),
                      (float(peak[0]), float(peak[1])))


def distinct(placements: list[tuple[int, np.ndarray]], rotations: np.ndarray, distance,
             config: RoughConfig) -> list[tuple[int, np.ndarray]]:
    """Step 3: the best `top_k` placements whose templates' orientations differ by `distinct_deg` or more."""
    chosen: list[tuple[int, np.ndarray]] = []
    for k, corner in placements:
        if distance is not None and any(
                distance(rotations[k], rotations[other]) < config.distinct_deg for other, _ in chosen):
            continue
        chosen.append((k, corner))
        if len(chosen) == config.top_k:
            break
    return chosen


def placement_error(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, candidate: np.ndarray,
                    min_coverage: float) -> np.ndarray:
    """Depth error over outline overlap of every template at every placement.

    ``rms / IoU``, where rms is the depth error over pixels both show and IoU is the
    overlap of the template's footprint (where the scan has data) with the candidate;
    infinite where less than `min_coverage` of the footprint has scan data.
    `patches`, `valid` and `candidate` are (S, P) for shared placements or (K, S, P).

    Returns
    -------
    (K, S) ndarray, mm
    """
    _, overlap, rms, shared = masked_ncc(stack, patches, valid, extra=candidate)
    union = overlap + candidate.sum(axis=-1) - shared
    iou = shared / np.maximum(union, 1.0)
    coverage = overlap / np.maximum(stack.area[:, None], 1)
    ok = (coverage >= min_coverage) & (iou > 0)
    return np.where(ok, rms / np.maximum(iou, 1e-6), np.inf)


def template_pose(db: TemplateDatabase, k: int, peak_px: tuple[float, float], base_mm: float,
                  calibration: Calibration) -> np.ndarray:
    """The pose a template placed with its centre on scan pixel `peak_px` and its base plane at `base_mm` stands for."""
    pose = np.eye(4)
    pose[:3, :3] = db.rotations[k]
    pose[:3, 3] = (peak_px[1] * calibration.x_pitch_mm, peak_px[0] * calibration.y_pitch_mm,
                   base_mm + db.origin_z[k])
    return pose


def _cut_window(heights, valid, top, left, rows, cols):
    """A window of the scan that may reach past its borders (outside is invalid)."""
    window = np.zeros((rows, cols))
    window_valid = np.zeros((rows, cols), bool)
    r_lo, c_lo = max(top, 0), max(left, 0)
    r_hi, c_hi = min(top + rows, heights.shape[0]), min(left + cols, heights.shape[1])
    if r_hi > r_lo and c_hi > c_lo:
        inner = (slice(r_lo - top, r_hi - top), slice(c_lo - left, c_hi - left))
        window[inner] = np.where(valid[r_lo:r_hi, c_lo:c_hi], heights[r_lo:r_hi, c_lo:c_hi], 0.0)
        window_valid[inner] = valid[r_lo:r_hi, c_lo:c_hi]
    return window, window_valid


def _fill_missing(image: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Missing pixels take the value of the nearest valid one (for OpenCV, which has no per-pixel scan mask)."""
    if valid.all() or not valid.any():
        return image
    _, (rows, cols) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return image[rows, cols]


def _parabola_offset(values: np.ndarray, r: int, c: int, axis: int) -> float:
    """Sub-pixel offset of a minimum from the parabola through it and its two neighbours along `axis`."""
    idx = [r, c]
    if idx[axis] == 0 or idx[axis] == values.shape[axis] - 1:
        return 0.0
    before, after = list(idx), list(idx)
    before[axis] -= 1
    after[axis] += 1
    a, b, cc = values[tuple(before)], values[r, c], values[tuple(after)]
    denominator = a - 2 * b + cc
    if not np.isfinite(denominator) or denominator <= 0:
        return 0.0
    return float(np.clip(0.5 * (a - cc) / denominator, -0.5, 0.5))


__all__ = ["Hypothesis", "RoughConfig", "SearchWindow", "TemplateIndex", "TemplateStack", "coarse_search",
           "distinct", "fine_search", "masked_ncc", "placement_error", "placement_hypothesis", "pool", "rough_poses",
           "shifted_patches", "template_pose"]
