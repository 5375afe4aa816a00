"""Rough pose by comparing the candidate with every template of the database (thesis §3.3).

The thesis slid every template over the image with Matlab's ``normxcorr2`` and took
the highest peak; background pixels, zero in its templates, swamped the score when
parts touched (its Fig. 43). Here the comparison is masked: it runs only over the
pixels where the template shows the part and the scan has data, so neither the
template's background nor the scan's shadows count. It ranks placements by depth
error rather than by NCC: NCC is blind to the scale of the heights, so a flat template
(a bolt on its head) correlates with any flat patch, while the depth error, the RMS
height difference once the best offset is taken out (Park et al.), does not. The
error is divided by how well template and candidate overlap, so that the outline
counts too. The masked sums behind NCC give the depth error as well.

The search is coarse to fine, and only where the candidate can be:

1. `coarse_search`: every template, pooled by `coarse_factor`, at every shift that
   keeps its centre within `search_mm` of the candidate's centre, in one compiled pass
   over each template's own pixels (`SparseTemplates`) and every shift at once, a block
   of templates at a time; a template's numbers are the same whatever block it is
   scored in. Or, as an option (``search="tree"``, not the
   default: see `RoughConfig`), `tree_search` descends the database's tree of views
   (`database.tree`, after Ulrich, Wiedemann & Steger 2012): the nodes of its first wide
   level, each shown by one template, at every other shift; the best branches, and those
   close to the best, opened, their children scored around their parent's best shift,
   and so on down to the templates, at a cost that grows with the log of their number;
2. `fine_search`: the best `refine_count` templates at full resolution around their
   coarse placement, each residual truncated at `robust_mm` (`truncated_depth_error`),
   with a sub-pixel peak;
3. `distinct`: the best `top_k` placements of different orientations;
4. `placement_hypothesis`: each placement as a 6-DoF pose (the template's rotation; the
   model origin on the peak pixel, ``origin_z`` above the template's base plane, which
   lies at the median height difference between scan and template), with the masked
   NCC of OpenCV's ``matchTemplate`` (``TM_CCOEFF_NORMED``, the thesis's ``normxcorr2``)
   as its reported score, the thesis's "best match".
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit
from scipy import ndimage

from database.store import (SEARCH_BLOCK_BYTES_MAX, CompactTemplates, DatabaseError, TemplateDatabase, format_bytes,
                            machine_memory_bytes)
from scanner.calibration import Calibration
from scanner.compiled import pack_bits, popcount

# Share of a pooled template block that must lie inside the template's inner mask, or outline.
INNER_BLOCK_SHARE = 0.75
OUTLINE_BLOCK_SHARE = 0.5
# A template whose inner blocks are more than this share on depth edges is compared on them (`coarse_templates`).
EDGE_BLOCKS_MAX_SHARE = 0.3
# Axis directions closer than this (as unit-vector components) are one view.
VIEW_TOLERANCE = 1e-6
# Clipped means that pull the offset of the robust depth error toward the bulk of the pixels.
TRUNCATION_ROUNDS = 2
# numpy sums a contiguous run of more values than this as two halves (its pairwise summation's block).
PAIRWISE_BLOCK = 128
# Runs pending in `pairwise_sum`: three per halving, 40 halvings are more than any array has.
PAIRWISE_STACK = 128
# Masked NCC is undefined over fewer pixels than this, or on a flat patch.
MIN_OVERLAP_PX = 8
MIN_VARIANCE = 1e-9
# Memory of the coarse search: one block of templates at a time, at most this share of the machine's
# memory (and SEARCH_BLOCK_BYTES_MAX), at least SEARCH_BLOCK_BYTES_MIN.
SEARCH_BLOCK_SHARE = 1 / 64
SEARCH_BLOCK_BYTES_MIN = 16 * 2**20
# Working bytes per score (template x placement) in `placement_error` over shared placements: the float64
# error (`sparse_placement_error`), with a margin for the argmin over it.
BYTES_PER_SCORE = 16
# The search's index and one block may take at most this share of the machine's memory.
SEARCH_MEMORY_SHARE = 0.5
# np.nanmedian takes the mean of the two middle values below this axis length (numpy's _nanmedian_small).
NANMEDIAN_SHORT_AXIS = 600
# Dense templates expanded at once while the index is built.
INDEX_CHUNK_BYTES = 32 * 2**20
# BLAS sums a small matrix product in another order than a large one: every product of `masked_sums`
# (masked_ncc, and numpy_placement_error, the coarse search's reference) is padded to at least this many
# multiply-adds, so that a template's sums do not depend on how many templates are scored with it.
EXACT_PRODUCT_MIN_WORK = 8_000_000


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
    robust_mm : float
        At full resolution a pixel's height residual counts at most this much.
    min_iou : float
        A placement must overlap the candidate at least this much (intersection over union).
    search : "exhaustive" or "tree"
        Step 1 over every template (`coarse_search`), or by descending the view tree
        (`tree_search`; not the default: on the zoo's parts it misses the best template in
        most searches, see benchmarks/results/locate_speed.md).
    tree_start_nodes : int
        The tree search starts from its first level with at least this many nodes...
    tree_start_stride : int
        ...scored at every this-many-th shift of the coarse grid (their children look around it);
    tree_beam : int
        ...and opens the best this many branches of each level...
    tree_margin : float
        ...and those whose depth error is within this share of the best's,
    tree_beam_max : int
        ...up to this many.
    tree_reach_steps : int
        A child is scored at shifts up to this many coarse steps from its parent's best.
    block_templates : int or None
        Templates the coarse search scores at once; None: as many as fit in
        `search_block_bytes` (the answer is the same whatever the block).
    memory_limit_bytes : int or None
        Memory the search's index and one block may take; None: half the machine's. A
        database that needs more is refused when the index is built.
    edge_slope_deg : float
        A pooled template block whose heights span more than a surface this steep does
        across the block holds a depth edge inside the template (a bracket's standing leg
        beside the leg it stands on), and is left out of the coarse comparison, as the
        outline is (`coarse_templates`).
    """

    coarse_factor: int = 4
    search_mm: float = 8.0
    refine_count: int = 24
    top_k: int = 6
    min_coverage: float = 0.4
    distinct_deg: float = 10.0
    robust_mm: float = 2.0
    min_iou: float = 0.25
    search: str = "exhaustive"
    tree_start_nodes: int = 64
    tree_start_stride: int = 2
    tree_beam: int = 12
    tree_margin: float = 0.25
    tree_beam_max: int = 32
    tree_reach_steps: int = 1
    block_templates: int | None = None
    memory_limit_bytes: int | None = None
    edge_slope_deg: float = 65.0

    def edge_span_mm(self, calibration: Calibration) -> float:
        """The most a pooled block's heights span on one surface: `edge_slope_deg` across `coarse_factor`
        pixels of the finer pitch."""
        pitch = min(calibration.x_pitch_mm, calibration.y_pitch_mm)
        return self.coarse_factor * pitch * math.tan(math.radians(self.edge_slope_deg))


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
    """Templates flattened and stacked for `masked_ncc` and `placement_error`.

    Heights are compared over each template's inner mask, its outline eroded by a
    pixel or so: at a part's outline the height drops by centimetres from one pixel to
    the next, so that a template off by a fraction of a pixel (or one of the turns the
    sampling skipped) would be judged by a few outline pixels alone. The outline
    itself counts in the overlap with the candidate, over the full mask.

    Attributes
    ----------
    weights : (3, K, P) float32 ndarray
        [inner mask; depth; depth^2], the depth zero off the inner mask.
    values : (2, K, P) float32 ndarray
        [inner mask; depth].
    outline : (K, P) float32 ndarray
        The full masks.
    area : (K,) ndarray
        Pixels of each full mask.
    sparse : SparseTemplates
        The same templates as lists of their pixels (made once, when first asked for), which
        `placement_error` scores over shared placements.
    """

    weights: np.ndarray
    values: np.ndarray
    outline: np.ndarray
    area: np.ndarray
    order: np.ndarray | None = None

    @cached_property
    def sparse(self) -> "SparseTemplates":
        return SparseTemplates.of(self)

    @classmethod
    def of(cls, depth: np.ndarray, mask: np.ndarray, inner: np.ndarray | None = None,
           with_order: bool = True) -> "TemplateStack":
        """Stack (K, ...) templates, their masks and (optionally) their inner masks.

        `values` is a view of `weights`; `order` (for `truncated_depth_error`) is left
        out without `with_order`.
        """
        k = len(depth)
        inner = mask if inner is None else inner
        m = inner.reshape(k, -1).astype(np.float32)
        t = np.where(inner, depth, 0.0).reshape(k, -1).astype(np.float32)
        outline = mask.reshape(k, -1).astype(np.float32)
        weights = np.stack([m, t, t * t])
        order = inner_order(weights[0] > 0) if with_order else None
        return cls(weights, weights[:2], outline, outline.sum(axis=1), order)

    @classmethod
    def eroded(cls, depth: np.ndarray, mask: np.ndarray, edge_px: int) -> "TemplateStack":
        """Stack templates whose heights count only `edge_px` or more pixels inside their outline."""
        if edge_px <= 0:
            return cls.of(depth, mask)
        return cls.of(depth, mask, inner_masks(mask, edge_px))

    def __len__(self) -> int:
        return self.weights.shape[1]

    def subset(self, index: np.ndarray | slice) -> "TemplateStack":
        """The stack of templates `index` only."""
        weights = self.weights[:, index]
        return TemplateStack(weights, weights[:2], self.outline[index], self.area[index],
                             None if self.order is None else self.order[index])


@dataclass(frozen=True)
class SparseTemplates:
    """A `TemplateStack`'s templates as lists of the pixels they show (compressed sparse rows).

    A pooled view of a bracket fills a fifth of the square all views share: the matrix
    products over the whole square added zeros four times in five. Template k's inner
    pixels are ``inner_pixels[inner_start[k]:inner_start[k + 1]]``, in increasing order,
    with their depths and squared depths; its outline and inner masks are also packed 64
    pixels to a word (``outline_bits[k]``, ``inner_bits[k]``: `scanner.compiled.pack_bits`),
    for the pixel counts. The depths are taken about each template's mean (the
    depth error does not depend on a template's level): summed in float32 as they are, the
    variance of depths tens of millimetres up, a difference of two sums a thousand times
    larger than it, kept only three or four digits.
    """

    inner_start: np.ndarray
    inner_pixels: np.ndarray
    inner_depth: np.ndarray
    inner_depth2: np.ndarray
    outline_bits: np.ndarray
    inner_bits: np.ndarray

    @classmethod
    def of(cls, stack: "TemplateStack") -> "SparseTemplates":
        outline, inner = stack.outline > 0, stack.weights[0] > 0
        rows, inner_pixels = np.nonzero(inner)                    # row-major: each template's pixels in turn
        counts = np.bincount(rows, minlength=len(stack))
        depth = stack.weights[1][rows, inner_pixels].astype(np.float64)
        depth -= (np.bincount(rows, weights=depth, minlength=len(stack)) / np.maximum(counts, 1))[rows]
        return cls(np.concatenate([[0], np.cumsum(counts)]), inner_pixels.astype(np.int32), depth.astype(np.float32),
                   (depth * depth).astype(np.float32), pack_bits(outline), pack_bits(inner))


def inner_masks(mask: np.ndarray, edge_px: int) -> np.ndarray:
    """Each (K, h, w) template's mask eroded by `edge_px` pixels, each template on its own."""
    if edge_px <= 0:
        return mask
    structure = np.zeros((3, 3, 3), bool)
    structure[1] = ndimage.generate_binary_structure(2, 1)
    return ndimage.binary_erosion(mask, structure=structure, iterations=edge_px)


def inner_order(inner: np.ndarray) -> np.ndarray:
    """(K, L) pixel indices of each flattened template, its `inner` pixels first, L the most of any."""
    longest = max(int(inner.sum(axis=1).max(initial=0)), 1)
    return np.argsort(~inner, axis=1, kind="stable")[:, :longest]


def exact_product(rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """``rows @ columns.T`` with every row's sums independent of how many rows there are.

    BLAS picks its kernel, and so the order of a row's sums, by the size of the product;
    padding `rows` with zero rows up to `EXACT_PRODUCT_MIN_WORK` multiply-adds keeps it
    on the kernel of large products, whose rows do not depend on one another.
    """
    m, p = rows.shape
    least = math.ceil(EXACT_PRODUCT_MIN_WORK / max(p * len(columns), 1))
    if m < least:
        rows = np.concatenate([rows, np.zeros((least - m, p), rows.dtype)])
    return (rows @ columns.T)[:m]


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
    # the sums are `masked_sums`'s, which the compiled `placement_error` takes too: the same matrix products, so the
    # same bits whatever order of sums the BLAS kernel picks for a product's shape
    n, sum_t, sum_t2, sum_s, sum_s2, sum_ts = masked_sums(stack, patches, valid)
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sum_ts - sum_t * sum_s / n
        var_t = sum_t2 - sum_t**2 / n
        var_s = sum_s2 - sum_s**2 / n
        ncc = cov / np.sqrt(var_t * var_s)
        rms = np.sqrt(np.maximum(var_t + var_s - 2 * cov, 0.0) / n)
    bad = (n < min_overlap) | (var_t <= MIN_VARIANCE * n) | (var_s <= MIN_VARIANCE * n) | ~np.isfinite(ncc)
    result = (np.where(bad, -1.0, ncc), n, np.where(bad, np.inf, rms))
    if extra is None:
        return result
    extra = extra.astype(np.float32)
    mask = stack.weights[0]
    return result + (exact_product(mask, extra) if patches.ndim == 2 else np.einsum("kp,ksp->ks", mask, extra),)


def shifted_patches(image: np.ndarray, valid: np.ndarray, shape: tuple[int, int],
                    corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Patches of `shape` whose top-left pixels are `corners` (n, 2), flattened, with their validity."""
    windows = np.lib.stride_tricks.sliding_window_view(np.where(valid, image, 0.0), shape)
    valid_windows = np.lib.stride_tricks.sliding_window_view(valid, shape)
    rows, cols = corners[:, 0], corners[:, 1]
    return windows[rows, cols].reshape(len(corners), -1), valid_windows[rows, cols].reshape(len(corners), -1)


def pool(stack: np.ndarray, mask: np.ndarray, factor: int, share: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Pool `factor` x `factor` blocks of valid pixels into their median.

    Works on the last two axes; rows and columns beyond a whole block are dropped.
    The median keeps a block on the surface that most of it shows where a mean would
    float between a part's top and the floor under its outline. A block is valid if at
    least `share` of it is: a quarter for a scan, so that a strip two pixels wide still
    shows at a pooling of four; most of it for a template's inner mask, which must not
    grow over its outline.
    """
    if factor == 1:
        return stack, mask
    return pooled_median(pixel_blocks(stack, mask, factor), share)


def pixel_blocks(stack: np.ndarray, mask: np.ndarray, factor: int) -> np.ndarray:
    """The `factor` x `factor` blocks of the last two axes, each flattened: (..., h // factor, w // factor,
    factor ** 2), NaN off `mask`; rows and columns beyond a whole block are dropped."""
    *lead, h, w = stack.shape
    hh, ww = h // factor * factor, w // factor * factor
    blocks = np.where(mask, stack, np.nan)[..., :hh, :ww].reshape(*lead, hh // factor, factor, ww // factor, factor)
    return np.moveaxis(blocks, -3, -2).reshape(*lead, hh // factor, ww // factor, factor * factor)


def pooled_median(blocks: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray]:
    """`pool` of `pixel_blocks`: each block's median (0 where not valid), and whether `share` of it is valid."""
    count = np.isfinite(blocks).sum(axis=-1)
    median = nan_median(blocks)
    valid = count >= share * blocks.shape[-1]
    return np.where(valid, median, 0.0), valid


def nan_median(values: np.ndarray) -> np.ndarray:
    """``np.nanmedian`` over the last axis, the same numbers without its cost on many short slices.

    For a short axis numpy takes the mean of the two middle values (one value twice for
    an odd count) in the array's dtype, as here; but it warns once per all-NaN slice,
    which took most of the time of pooling a large database's templates. NaN where a
    slice has no value.
    """
    if values.shape[-1] >= NANMEDIAN_SHORT_AXIS:
        with warnings.catch_warnings():  # all-NaN slices: NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(values, axis=-1)
    ordered = np.sort(values, axis=-1)                      # NaN last
    count = (~np.isnan(values)).sum(axis=-1, keepdims=True)
    high = count // 2
    low = np.where(count % 2 == 1, high, high - 1)
    last = values.shape[-1] - 1
    pair = np.take_along_axis(ordered, np.clip(np.concatenate([low, high], axis=-1), 0, last), axis=-1)
    median = (pair[..., 0] + pair[..., 1]) / 2
    return np.where(count[..., 0] > 0, median, np.nan).astype(median.dtype, copy=False)


@dataclass(frozen=True)
class TemplatePixels:
    """Each template's footprint as a list of pixels, for scoring at its own few placements.

    Attributes
    ----------
    rows, cols : (K, L) int ndarray
        Footprint pixels of each template, padded to the longest.
    used : (K, L) bool ndarray
        False for the padding.
    inner : (K, L) bool ndarray
        Pixels of the inner mask (heights are compared there).
    depth : (K, L) float32 ndarray
    """

    rows: np.ndarray
    cols: np.ndarray
    used: np.ndarray
    inner: np.ndarray
    depth: np.ndarray

    @classmethod
    def of(cls, depth: np.ndarray, mask: np.ndarray, edge_px: int, longest: int | None = None) -> "TemplatePixels":
        """The footprints of (K, h, w) templates, padded to `longest` pixels (default: the most of any)."""
        inner = inner_masks(mask, edge_px)
        k, w = len(mask), mask.shape[2]
        flat = mask.reshape(k, -1)
        longest = max(int(flat.sum(axis=1).max()), 1) if longest is None else longest
        order = np.argsort(~flat, axis=1, kind="stable")[:, :longest]
        used = np.take_along_axis(flat, order, axis=1)
        return cls(order // w, order % w, used, np.take_along_axis(inner.reshape(k, -1), order, axis=1) & used,
                   np.take_along_axis(depth.reshape(k, -1), order, axis=1).astype(np.float32))

    def subset(self, index: np.ndarray) -> "TemplatePixels":
        return TemplatePixels(self.rows[index], self.cols[index], self.used[index], self.inner[index],
                              self.depth[index])


@dataclass(frozen=True)
class StoredFootprints:
    """`TemplatePixels` read from the compact store on demand, for the few templates the fine search takes.

    Padded to the longest footprint of the whole database, so that a template's sums are
    those of a `TemplatePixels` of all templates.
    """

    templates: CompactTemplates
    edge_px: int

    @property
    def longest(self) -> int:
        return max(int(self.templates.areas.max(initial=0)), 1)

    def subset(self, index: np.ndarray) -> TemplatePixels:
        depth, mask = self.templates.dense(np.asarray(index, dtype=int))
        return TemplatePixels.of(depth, mask, self.edge_px, self.longest)


@dataclass
class TemplateIndex:
    """A database's templates flattened for the search, at coarse resolution.

    Built once per database (`TemplateIndex.build`): the coarse templates are the full
    ones pooled by `factor`, built a chunk at a time from the compact store; the fine
    search reads each template's own pixels from the store (`StoredFootprints`).
    """

    database: TemplateDatabase
    factor: int
    coarse: TemplateStack
    coarse_shape: tuple[int, int]
    edge_px: int = 1
    view: np.ndarray | None = None
    pixels: TemplatePixels | StoredFootprints | None = None
    tree: "SearchTree | None" = None

    @classmethod
    def build(cls, database: TemplateDatabase, config: RoughConfig | None = None,
              edge_px: int = 1) -> "TemplateIndex":
        """Pool and flatten every template as the search with `config` (default `RoughConfig()`) compares them.

        Pooled by `config.coarse_factor`; blocks on a depth edge inside a template left out
        (`coarse_templates`, at `RoughConfig.edge_span_mm` of the database's calibration);
        the view tree made ready where `config.search` is ``"tree"`` (built if the database
        has none stored). A database whose index would not fit in
        `config.memory_limit_bytes` is refused (`DatabaseError`).
        """
        config = config or RoughConfig()
        factor, memory_limit_bytes = config.coarse_factor, config.memory_limit_bytes
        edge_span_mm = config.edge_span_mm(database.calibration)
        start_nodes = config.tree_start_nodes if config.search == "tree" else None
        check_search_memory(database, factor, memory_limit_bytes)
        h, w = database.template_shape
        coarse_shape = (h // factor, w // factor)
        k, p = len(database), coarse_shape[0] * coarse_shape[1]
        weights = np.empty((3, k, p), np.float32)
        outline = np.empty((k, p), np.float32)
        for first, depth, mask in database.templates.chunks(max(1, INDEX_CHUNK_BYTES // (8 * h * w))):
            chunk = coarse_templates(depth, mask, factor, edge_px, edge_span_mm)
            weights[:, first:first + len(depth)] = chunk.weights
            outline[first:first + len(depth)] = chunk.outline
            database.templates.release()  # read once: the fine search pages in the few templates it needs
        coarse = TemplateStack(weights, weights[:2], outline, outline.sum(axis=1))
        coarse.sparse  # the pixel lists the coarse search scores, made with the index rather than by the first search
        tree = None if start_nodes is None else SearchTree.of(database.view_tree(), coarse, start_nodes)
        return cls(database, factor, coarse, coarse_shape, edge_px, view_ids(database),
                   StoredFootprints(database.templates, edge_px), tree)


@dataclass(frozen=True)
class SearchTree:
    """The database's view tree (`database.tree.ViewTree`) as `tree_search` descends it.

    Attributes
    ----------
    templates : int
        K: nodes below K are templates.
    order, start : ndarray
        Every node's children (`ViewTree.children`).
    shown : (K + N,) ndarray
        The template that shows each node.
    first : ndarray
        The nodes of the first level with at least `start_nodes` nodes (or every template).
    first_stack : TemplateStack
        Their coarse templates.
    """

    templates: int
    order: np.ndarray
    start: np.ndarray
    shown: np.ndarray
    first: np.ndarray
    first_stack: TemplateStack

    @classmethod
    def of(cls, tree, coarse: TemplateStack, start_nodes: int) -> "SearchTree":
        order, start = tree.children()
        k = tree.templates
        shown = tree.shown_by(np.arange(len(tree)))
        first = order[start[0]:start[1]]
        while len(first) < start_nodes and np.any(first >= k):
            inner = first >= k
            first = np.concatenate([first[~inner], children_of(order, start, first[inner])[0]])
        first = np.sort(first)
        return cls(k, order, start, shown, first, coarse.subset(shown[first]))

    def children(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The children of inner `nodes`, and for each the position of its parent in `nodes`."""
        return children_of(self.order, self.start, nodes)


def children_of(order: np.ndarray, start: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The children of `nodes` in a tree's CSR arrays (`ViewTree.children`), and for each its parent's position."""
    low, high = start[nodes + 1], start[nodes + 2]
    counts = high - low
    owner = np.repeat(np.arange(len(nodes)), counts)
    within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return order[np.repeat(low, counts) + within], owner


def coarse_templates(depth: np.ndarray, mask: np.ndarray, factor: int, edge_px: int,
                     edge_span_mm: float = np.inf) -> TemplateStack:
    """(K, h, w) templates pooled by `factor`: heights over their inner masks, and their outlines.

    A block on a depth edge inside the template (its heights span more than `edge_span_mm`)
    is left out of the inner mask, as the outline is: the coarse grid places a template up
    to half a block off, and there a block of a bracket's standing leg, 18 mm above the leg
    it stands on, is compared with the other surface. A few such blocks outweighed the
    whole rest of the part: the template of a free bracket's true pose ranked 611th of
    15 120, 8 times the best's error (development bracket pile-0008 of seeds 1400000).
    Not where they are more than `EDGE_BLOCKS_MAX_SHARE` of a template's: compared over
    the rest only, a template mostly of edges (a plate on its edge, a channel standing on
    end) is judged by its few flat blocks, and they fit anything flat: on a plate's pile
    scans templates 73-81 % edges ranked first and the plate's own 67th (development
    plate pile scans of seeds 90000: twice the groupings searched); left with none, a
    channel standing on end had no coarse score for its true template (development
    channel pile-0007 of seeds 1400000: picked 1.0 mm off instead of 0.5). A bracket's
    true template with its leg standing up is 11-25 % edges.
    """
    inner = inner_masks(mask, edge_px)
    blocks = pixel_blocks(depth, inner, factor)
    pooled, inner_mask = pooled_median(blocks, INNER_BLOCK_SHARE)
    if np.isfinite(edge_span_mm):
        span = np.fmax.reduce(blocks, axis=-1) - np.fmin.reduce(blocks, axis=-1)   # (skipping NaN; NaN if all are)
        with np.errstate(invalid="ignore"):
            edge = inner_mask & (span > edge_span_mm)
        mostly = edge.sum(axis=(-2, -1)) > EDGE_BLOCKS_MAX_SHARE * inner_mask.sum(axis=(-2, -1))
        inner_mask = inner_mask & ~(edge & ~mostly[..., None, None])
    _, outline = pool(depth, mask, factor, OUTLINE_BLOCK_SHARE)
    return TemplateStack.of(pooled, outline, inner_mask & outline, with_order=False)


def search_block_bytes() -> int:
    """Working memory of one block of the coarse search: a share of the machine's memory, within bounds."""
    return int(min(SEARCH_BLOCK_BYTES_MAX, max(SEARCH_BLOCK_BYTES_MIN, SEARCH_BLOCK_SHARE * machine_memory_bytes())))


def check_search_memory(database: TemplateDatabase, factor: int, limit_bytes: int | None = None) -> None:
    """Refuse a database whose search index (and one block of the coarse search) would not fit in memory."""
    total = machine_memory_bytes()
    limit = int(SEARCH_MEMORY_SHARE * total) if limit_bytes is None else int(limit_bytes)
    need = database.search_bytes(factor) + search_block_bytes()
    if need > limit:
        h, w = database.template_shape
        where = (f"half of this machine's {format_bytes(total)}" if limit_bytes is None
                 else "the limit set")
        raise DatabaseError(
            f"{database.source}: {len(database)} templates of {h} x {w} px need about {format_bytes(need)} "
            f"of memory for the search, more than {format_bytes(limit)} ({where}); rebuild the database "
            "with a coarser step (binpick build-db --step auto chooses one that fits), or use a larger machine")


def view_ids(database: TemplateDatabase) -> np.ndarray:
    """An id per template; templates with the same id show the same view.

    For a part taken as round about its axis a template depends only on where the axis
    points: the thesis's grid has 36 copies of the view straight along it.
    """
    symmetry = database.symmetry
    if not symmetry.continuous:
        return np.arange(len(database))
    axis = np.asarray(symmetry.axis, float) / np.linalg.norm(symmetry.axis)
    directions = database.rotations @ axis
    if symmetry.dihedral:  # seen along +d or -d, a part that looks the same flipped shows one view
        directions = directions * np.where(_first_nonzero(directions) < 0, -1.0, 1.0)[:, None]
    pointing = np.round(directions / VIEW_TOLERANCE).astype(np.int64)
    _, ids = np.unique(pointing, axis=0, return_inverse=True)
    return ids.reshape(-1)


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
        _, candidate = pool(self.candidate.astype(float), self.candidate, factor, OUTLINE_BLOCK_SHARE)
        values, valid_patches = shifted_patches(heights, valid, shape, corners)
        _, candidate_patches = shifted_patches(heights, candidate, shape, corners)
        return values, valid_patches, candidate_patches


def rough_poses(heights: np.ndarray, valid: np.ndarray, candidate: np.ndarray, index: TemplateIndex,
                calibration: Calibration, config: RoughConfig, distance=None,
                ranking: tuple[np.ndarray, np.ndarray] | None = None) -> list[Hypothesis]:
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
        ``distance(R, others) -> degrees`` from a rotation to each of others (C, 3, 3),
        up to the part's symmetry (`metrics.rotation_distances_deg`), to keep only
        distinct hypotheses.
    ranking : (ranked, corners), optional
        Step 1's answer for these very inputs (`coarse_ranking`), made already for at
        least `config.refine_count` templates: its first `refine_count` are re-scored.

    Returns
    -------
    list of Hypothesis
        At most `config.top_k`.
    """
    db, f = index.database, index.factor
    window, reach = search_window(heights, valid, candidate, index, calibration, config)
    if ranking is None:
        search = tree_search if config.search == "tree" and index.tree is not None else coarse_search
        ranked, corners = search(index, window, reach, config)
    else:
        ranked, corners = ranking[0][:config.refine_count], ranking[1][:config.refine_count]
    placements = fine_search(db, window, ranked, corners, (f + 1) // 2, config.min_coverage, index.edge_px,
                             config.robust_mm, config.min_iou, index.pixels)
    chosen = distinct(placements, db.rotations, distance, config)
    return [placement_hypothesis(db, window, k, corner, calibration) for k, corner in chosen]


def coarse_ranking(heights: np.ndarray, valid: np.ndarray, candidate: np.ndarray, index: TemplateIndex,
                   calibration: Calibration, config: RoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of `rough_poses` alone, over every template (`coarse_search`): the `config.refine_count` best
    templates, best first, and each one's placement.

    The best `n` of it are the best `n` of a ranking made for fewer (the templates are
    sorted once and cut), so one ranking serves a search and, where that accepts
    nothing, a wider one (`Locator.search`).
    """
    window, reach = search_window(heights, valid, candidate, index, calibration, config)
    return coarse_search(index, window, reach, config)


def search_window(heights: np.ndarray, valid: np.ndarray, candidate: np.ndarray, index: TemplateIndex,
                  calibration: Calibration, config: RoughConfig) -> tuple["SearchWindow", tuple[int, int]]:
    """The part of the scan the search places templates in (`SearchWindow.around` the candidate), and its reach
    (`search_reach`)."""
    reach = search_reach(config, calibration, index.factor)
    return SearchWindow.around(heights, valid, candidate, index.database.template_shape, reach), reach


def search_reach(config: RoughConfig, calibration: Calibration, factor: int) -> tuple[int, int]:
    """How far (rows, columns of full-resolution pixels, a whole number of coarse steps) a template's centre may
    lie from the candidate's: `RoughConfig.search_mm`."""
    return (int(math.ceil(config.search_mm / calibration.y_pitch_mm / factor)) * factor,
            int(math.ceil(config.search_mm / calibration.x_pitch_mm / factor)) * factor)


def coarse_grid(reach: tuple[int, int], factor: int) -> tuple[tuple[int, int], np.ndarray]:
    """The coarse search's shifts within `reach`: the grid's (rows, columns) and every (row, column) step, row-major."""
    steps = (2 * reach[0] // factor + 1, 2 * reach[1] // factor + 1)
    return steps, np.array([(i, j) for i in range(steps[0]) for j in range(steps[1])])


def coarse_search(index: TemplateIndex, window: SearchWindow, reach: tuple[int, int],
                  config: RoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: every template at every shift on the pooled grid, a block of templates at a time.

    Returns
    -------
    ranked : ndarray of int
        The `refine_count` best templates, best first.
    corners : (n, 2) ndarray
        Each one's best placement: its top-left in full-resolution window pixels.
    """
    f = index.factor
    steps, grid = coarse_grid(reach, f)
    values, valid, candidate = window.patches(index.coarse_shape, grid, f)
    k = len(index.coarse)
    best = np.zeros(k, np.int64)
    best_error = np.full(k, np.inf)
    per_block = templates_per_block(len(grid), config.block_templates)
    for first in range(0, k, per_block):
        block = slice(first, min(first + per_block, k))
        stack = index.coarse if per_block >= k else index.coarse.subset(block)   # a block is copied, all is not
        error = placement_error(stack, values, valid, candidate, config.min_coverage, min_iou=config.min_iou)
        best[block] = np.argmin(error, axis=1)
        best_error[block] = error[np.arange(len(error)), best[block]]
    ranked = best_templates(best_error, index.view, config.refine_count)
    return ranked, grid[best[ranked]] * f


def best_templates(errors: np.ndarray, view: np.ndarray | None, count: int) -> np.ndarray:
    """The `count` templates of least (finite) error, best first, one per view (`view_ids`)."""
    order = np.argsort(errors)
    order = order[np.isfinite(errors[order])]
    if view is not None:  # the same view twice (a round part seen along its axis) wastes a place
        _, first = np.unique(view[order], return_index=True)
        order = order[np.sort(first)]
    return order[:count].astype(int)


def tree_search(index: TemplateIndex, window: SearchWindow, reach: tuple[int, int],
                config: RoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 by descending the view tree: what `coarse_search` returns, for a few templates' work per level.

    1. the nodes of the tree's first wide level (`SearchTree.first`), each shown by one
       template, at every `tree_start_stride`-th shift of the coarse grid;
    2. of the inner nodes scored, the `tree_beam` best, and those within `tree_margin` of
       the best (at most `tree_beam_max`), are opened (`open_branches`): their children are
       scored at the shifts within `tree_reach_steps` of their parent's best (`local_best`);
    3. again, down to the templates; every template scored is ranked as `coarse_search`
       ranks them (a template met on the first level is scored around its best there too).

    Returns
    -------
    ranked : ndarray of int
        The `refine_count` best templates found, best first.
    corners : (n, 2) ndarray
        Each one's best placement: its top-left in full-resolution window pixels.
    """
    f, tree = index.factor, index.tree
    steps, grid = coarse_grid(reach, f)
    patches = window.patches(index.coarse_shape, grid, f)
    centre = np.array(steps) // 2
    stride = max(1, config.tree_start_stride)
    sparse = np.flatnonzero(np.all((grid - centre) % stride == 0, axis=1))
    error = placement_error(tree.first_stack, *(p[sparse] for p in patches), config.min_coverage,
                            min_iou=config.min_iou)
    nodes, at = tree.first, sparse[np.argmin(error, axis=1)]
    best = error[np.arange(len(nodes)), np.argmin(error, axis=1)]
    leaf = nodes < tree.templates
    if stride > 1 and leaf.any():   # a template of the first level: around its best shift, as its siblings below
        best[leaf], at[leaf] = local_best(index, nodes[leaf], at[leaf], patches, steps, config)
    k = tree.templates
    leaf_error, leaf_at = np.full(k, np.inf), np.zeros(k, np.int64)
    while len(nodes):
        leaf = nodes < k
        leaf_error[nodes[leaf]], leaf_at[nodes[leaf]] = best[leaf], at[leaf]
        inner = np.flatnonzero(~leaf & np.isfinite(best))
        opened = inner[open_branches(best[inner], config)]
        if len(opened) == 0:
            break
        nodes, owner = tree.children(nodes[opened])
        best, at = local_best(index, nodes, at[opened][owner], patches, steps, config)
    ranked = best_templates(leaf_error, index.view, config.refine_count)
    return ranked, grid[leaf_at[ranked]] * f


def open_branches(errors: np.ndarray, config: RoughConfig) -> np.ndarray:
    """Positions of the branches to open: the `tree_beam` best errors, and those within `tree_margin` of the
    best, `tree_beam_max` at most."""
    if len(errors) == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(errors, kind="stable")
    close = int(np.searchsorted(errors[order], errors[order[0]] * (1 + config.tree_margin), side="right"))
    return np.sort(order[:min(max(config.tree_beam, close), config.tree_beam_max)])


def local_best(index: TemplateIndex, nodes: np.ndarray, around: np.ndarray, patches, steps: tuple[int, int],
               config: RoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each node's template scored at the coarse shifts within `tree_reach_steps` of its shift `around`
    (indices into the coarse grid of `steps`): its least error and where."""
    r = config.tree_reach_steps
    offsets = np.array([(i, j) for i in range(-r, r + 1) for j in range(-r, r + 1)])
    row, col = np.divmod(around, steps[1])
    rows = np.clip(row[:, None] + offsets[None, :, 0], 0, steps[0] - 1)
    cols = np.clip(col[:, None] + offsets[None, :, 1], 0, steps[1] - 1)
    shifts = rows * steps[1] + cols                                            # (n, s)
    stack = index.coarse.subset(index.tree.shown[nodes])
    error = placement_error(stack, *(p[shifts] for p in patches), config.min_coverage, min_iou=config.min_iou)
    j = np.argmin(error, axis=1)
    return error[np.arange(len(nodes)), j], shifts[np.arange(len(nodes)), j]


def templates_per_block(placements: int, requested: int | None = None) -> int:
    """Templates the coarse search scores at once: `requested`, or as many as fit in `search_block_bytes`."""
    if requested is not None:
        return max(1, int(requested))
    return max(1, search_block_bytes() // (BYTES_PER_SCORE * max(placements, 1)))


def fine_search(db: TemplateDatabase, window: SearchWindow, ranked: np.ndarray, corners: np.ndarray, reach: int,
                min_coverage: float, edge_px: int = 1, robust_mm: float | None = None,
                min_iou: float = 0.0, pixels: TemplatePixels | None = None) -> list[tuple[int, np.ndarray]]:
    """Step 2: the best templates at full resolution, each within `reach` px of its coarse placement,
    scored like `placement_error` with the robust depth error (`truncated_depth_error`) where
    `robust_mm` is given; only each template's own footprint pixels are read.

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
    chosen = pixels.subset(ranked) if pixels is not None \
        else TemplatePixels.of(db.depth[ranked], db.mask[ranked], edge_px)
    error = footprint_error(chosen, window, placed, (h, w), min_coverage, robust_mm, min_iou)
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


def footprint_error(pixels: TemplatePixels, window: SearchWindow, placed: np.ndarray, shape: tuple[int, int],
                    min_coverage: float, robust_mm: float | None, min_iou: float) -> np.ndarray:
    """`placement_error` of each template (n) at its own placements `placed` (n, S, 2), from its pixel list.

    The depth error is a robust mean: the offset between scan and template starts at the
    mean residual over the inner pixels the scan shows and is pulled `TRUNCATION_ROUNDS`
    times toward the bulk by clipped means, each residual counting at most `robust_mm`.
    One compiled pass per placement reads its pixels and makes the error of them
    (`placement_errors`), in numpy's order and precision: every number is the one the
    numpy version made, to the bit (tests/test_rough.py).

    Returns
    -------
    (n, S) ndarray, mm
    """
    # candidate pixels anywhere under the template's box, for the union
    table = np.pad(window.candidate.astype(np.int64), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    r, c = placed[..., 0], placed[..., 1]
    h, w = shape
    in_box = table[r + h, c + w] - table[r, c + w] - table[r + h, c] + table[r, c]
    return placement_errors(
        pixels.rows, pixels.cols, pixels.used, pixels.inner, pixels.depth, np.ascontiguousarray(placed, np.int64),
        window.heights.ravel(), window.valid.ravel(), window.candidate.ravel(), window.heights.shape[1], in_box,
        pixels.used.sum(axis=1), np.float32(-1.0 if robust_mm is None else robust_mm), robust_mm is not None,
        TRUNCATION_ROUNDS, float(min_coverage), float(min_iou), MIN_OVERLAP_PX)


@njit(cache=True, nogil=True, error_model="numpy")
def placement_errors(rows, cols, used, inner, depth, placed, heights, valid, candidate, width, in_box, footprint,
                     limit, truncate, rounds, min_coverage, min_iou, min_overlap):  # pragma: no cover - compiled
    """``rms / IoU`` of template i at placement (i, s) (see `footprint_error`). Its footprint pixels are read
    once into the placement's own buffers: the float32 residuals (scan less template) and weights (1 on the inner
    pixels the scan shows), the pixels compared, the footprint pixels the scan shows and those of the candidate;
    then the offset (numpy's float32 sum of the weighted residuals, over the count), the truncation rounds and
    the rms in float64, each sum numpy's (`pairwise_sum`)."""
    n, m, length = placed.shape[0], placed.shape[1], rows.shape[1]
    error = np.empty((n, m), np.float64)
    residual = np.empty(length, np.float32)
    weight = np.empty(length, np.float32)
    weighted = np.empty(length, np.float32)
    terms = np.empty(length, np.float64)
    low, high, squared_limit = np.float64(-limit), np.float64(limit), np.float64(limit * limit)
    for i in range(n):
        covered = footprint[i] if footprint[i] > 1 else 1
        for j in range(m):
            top, left = placed[i, j, 0], placed[i, j, 1]
            compared, overlap, shared = 0, 0, 0
            for p in range(length):
                k = (top + rows[i, p]) * width + left + cols[i, p]
                residual[p] = np.float32(heights[k] - np.float64(depth[i, p]))
                weight[p] = 0.0
                if used[i, p]:
                    if candidate[k]:
                        shared += 1
                    if valid[k]:
                        overlap += 1
                        if inner[i, p]:
                            weight[p] = 1.0
                            compared += 1
                weighted[p] = weight[p] * residual[p]
            count = compared if compared > 1 else 1
            mean = np.float64(pairwise_sum(weighted, 0, length)) / count
            if truncate:
                for _ in range(rounds):
                    for p in range(length):
                        d = np.float64(residual[p]) - mean
                        terms[p] = np.float64(weight[p]) * min(max(d, low), high)
                    mean += pairwise_sum(terms, 0, length) / count
            for p in range(length):
                d = np.float64(residual[p]) - mean
                square = d * d
                if truncate:
                    square = min(square, squared_limit)
                terms[p] = np.float64(weight[p]) * square
            rms = np.sqrt(pairwise_sum(terms, 0, length) / count)
            union = overlap + in_box[i, j] - shared
            iou = shared / (union if union > 1 else 1)
            coverage = overlap / covered
            if coverage >= min_coverage and iou > min_iou and compared >= min_overlap:
                error[i, j] = rms / (iou if iou > 1e-6 else 1e-6)
            else:
                error[i, j] = np.inf
    return error


@njit(cache=True, nogil=True)
def block_sum(values, first, count):  # pragma: no cover - compiled
    """numpy's sum of at most `PAIRWISE_BLOCK` values (float32 or float64, summed in their own precision): one by
    one below eight, else eight accumulators."""
    if count < 8:
        total = values.dtype.type(0)
        for i in range(count):
            total += values[first + i]
        return total
    r = values[first:first + 8].copy()
    i = 8
    while i < count - count % 8:
        for k in range(8):
            r[k] += values[first + i + k]
        i += 8
    total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < count:
        total += values[first + i]
        i += 1
    return total


@njit(cache=True, nogil=True)
def pairwise_sum(values, first, count):  # pragma: no cover - compiled
    """``values[first:first + count].sum()`` of a float32 or float64 array, summed as numpy sums it (in the
    array's precision), so that the total is numpy's to the bit: a run longer than `PAIRWISE_BLOCK` is the sum
    of its two halves (the first a multiple of eight long), each summed so. numba does not cache recursive
    functions safely: the halving is a loop over a stack of runs, and the halves' sums are added as the
    recursion would add them."""
    starts = np.empty(PAIRWISE_STACK, np.int64)
    lengths = np.empty(PAIRWISE_STACK, np.int64)
    joins = np.empty(PAIRWISE_STACK, np.bool_)
    sums = np.empty(PAIRWISE_STACK, values.dtype)
    starts[0], lengths[0], joins[0] = first, count, False
    top, done = 1, 0
    while top > 0:
        top -= 1
        start, length, join = starts[top], lengths[top], joins[top]
        if join:                                   # both halves summed: add them, first + second
            done -= 1
            sums[done - 1] = sums[done - 1] + sums[done]
        elif length <= PAIRWISE_BLOCK:
            sums[done] = block_sum(values, start, length)
            done += 1
        else:
            half = length // 2
            half -= half % 8
            starts[top], lengths[top], joins[top] = start, length, True
            starts[top + 1], lengths[top + 1], joins[top + 1] = start + half, length - half, False
            starts[top + 2], lengths[top + 2], joins[top + 2] = start, half, False
            top += 3
    return sums[0]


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
        if distance is not None and chosen and bool(
                np.any(distance(rotations[k], rotations[[other for other, _ in chosen]]) < config.distinct_deg)):
            continue
        chosen.append((k, corner))
        if len(chosen) == config.top_k:
            break
    return chosen


def truncated_depth_error(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, limit_mm: float,
                          rounds: int = 2) -> np.ndarray:
    """Robust depth error of each template (K, P) at its own placements (K, S, P).

    Like the rms of `masked_ncc`, but each pixel's residual counts at most `limit_mm`:
    one pixel of floor under a template's corner no longer outweighs the shape of the
    whole part. The offset between scan and template starts at the mean difference and
    is pulled toward the bulk of the pixels by `rounds` clipped means. Only the
    templates' inner pixels are gathered, so the work is a fraction of (K, S, P).

    Returns
    -------
    (K, S) ndarray, mm
    """
    inner = stack.weights[0] > 0
    order = inner_order(inner) if stack.order is None else stack.order
    longest = max(int(inner.sum(axis=1).max()), 1)
    order = order[:, :longest]                                               # inner pixels first
    used = np.take_along_axis(inner, order, axis=1)                          # (K, L): padding is False
    template = np.take_along_axis(stack.values[1], order, axis=1)            # (K, L)
    gathered = np.take_along_axis(patches, order[:, None, :], axis=2).astype(np.float32)
    weight = (np.take_along_axis(valid, order[:, None, :], axis=2) & used[:, None, :]).astype(np.float32)
    count = np.maximum(weight.sum(axis=-1), 1.0)
    residual = gathered - template[:, None, :]
    offset = (weight * residual).sum(axis=-1) / count
    limit = np.float32(limit_mm)
    for _ in range(rounds):
        clipped = np.clip(residual - offset[..., None], -limit, limit)
        offset += (weight * clipped).sum(axis=-1) / count
    squared = np.minimum(np.square(residual - offset[..., None]), limit * limit)
    return np.sqrt((weight * squared).sum(axis=-1) / count)


def placement_error(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, candidate: np.ndarray,
                    min_coverage: float, robust_mm: float | None = None, min_iou: float = 0.0) -> np.ndarray:
    """Depth error over outline overlap of every template at every placement.

    ``rms / IoU``: rms is the depth error over the pixels both show inside the
    template's inner mask; IoU is the overlap of the template's full footprint (where
    the scan has data) with the candidate. Infinite where less than `min_coverage` of
    the footprint has scan data. `patches`, `valid` and `candidate` are (S, P) for
    shared placements or (K, S, P). With `robust_mm` (placements of each template's
    own only), the depth error is `truncated_depth_error`.

    Over shared placements (the coarse search), one compiled pass (`sparse_placement_error`)
    sums over each template's own pixels (`TemplateStack.sparse`), the outline first and
    the depth error only where the outline allows a placement. Over each template's own
    placements, the masked sums are matrix products, and what is made of them one
    compiled pass (`combined_error`). Both do the arithmetic of `masked_ncc`
    (`numpy_placement_error` is the reference), the first without its guard against a
    flat template or patch, whose depth error is defined though its NCC is not.

    Returns
    -------
    (K, S) ndarray, mm
    """
    if patches.ndim == 2:
        return shared_placement_error(stack, patches, valid, candidate, min_coverage, min_iou)
    counts = np.einsum("kp,ksp->ks", stack.outline,
                       np.concatenate([valid.astype(np.float32), candidate.astype(np.float32)], axis=-2))
    n_s = patches.shape[-2]
    overlap, shared = counts[:, :n_s], counts[:, n_s:]
    candidate_px = candidate.sum(axis=-1).astype(np.float64)      # (K, S)
    if robust_mm is not None:
        rms = truncated_depth_error(stack, patches, valid, robust_mm)
        union = overlap + candidate_px - shared
        iou = shared / np.maximum(union, 1.0)
        coverage = overlap / np.maximum(stack.area[:, None], 1)
        ok = (coverage >= min_coverage) & (iou > min_iou)
        return np.where(ok, rms / np.maximum(iou, 1e-6), np.inf)
    return depth_over_overlap(stack, patches, valid, overlap, shared, candidate_px, min_coverage, min_iou)


def shared_placement_error(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, candidate: np.ndarray,
                           min_coverage: float, min_iou: float) -> np.ndarray:
    """`placement_error` of every template at the same S placements (`patches` etc. (S, P)), by
    `sparse_placement_error`: the scan centred on its mean as `masked_sums` has it, each set (P, S)."""
    level = patches[valid].mean() if valid.any() else 0.0
    s = np.where(valid, patches - level, 0.0).astype(np.float32)
    sparse = stack.sparse
    return sparse_placement_error(
        sparse.inner_start, sparse.inner_pixels, sparse.inner_depth, sparse.inner_depth2, sparse.outline_bits,
        sparse.inner_bits, stack.area.astype(np.float32), pack_bits(valid), pack_bits(candidate),
        np.ascontiguousarray(valid.T, np.float32), np.ascontiguousarray(s.T), np.ascontiguousarray((s * s).T),
        candidate.sum(axis=-1).astype(np.float64), np.float32(min_coverage), float(min_iou), float(MIN_OVERLAP_PX))


@njit(cache=True, inline="always")
def masked_moments(count, sum_t, sum_t2, sum_s, sum_s2, sum_ts):  # pragma: no cover - compiled
    """From the masked sums over `count` pixels (float32): the covariance of template and scan, their variances,
    and the depth error (rms of their difference once the best offset is taken out), as `masked_ncc` makes them."""
    cov = sum_ts - sum_t * sum_s / count
    var_t = sum_t2 - sum_t * sum_t / count
    var_s = sum_s2 - sum_s * sum_s / count
    spread = var_t + var_s - np.float32(2) * cov
    rms = np.sqrt((spread if spread > np.float32(0) else np.float32(0)) / count)
    return cov, var_t, var_s, rms


@njit(cache=True, inline="always")
def overlap_iou(overlap, candidate_px, shared):  # pragma: no cover - compiled
    """Intersection over union of a template's footprint where the scan has data (`overlap` pixels) and the
    candidate (`candidate_px`), `shared` of them in both; float64, as `placement_error` has it with numpy."""
    union = (np.float64(overlap) + candidate_px) - np.float64(shared)
    return np.float64(shared) / (union if union > 1.0 else 1.0)


@njit(cache=True, inline="always")
def shared_bits(first, second):  # pragma: no cover - compiled
    """The pixels two masks packed alike (`scanner.compiled.pack_bits`, one row of words each) both hold."""
    count = 0
    for w in range(first.shape[0]):
        count += popcount(first[w] & second[w])
    return count


@njit(cache=True, nogil=True, error_model="numpy")  # numpy's division: x / 0 is inf or nan, not an error
def sparse_placement_error(inner_start, inner_pixels, inner_depth, inner_depth2, outline_bits, inner_bits, area,
                           valid_bits, candidate_bits, valid, scan, scan2, candidate_px, min_coverage, min_iou,
                           min_overlap):  # pragma: no cover - compiled
    """``rms / IoU`` of every template (`SparseTemplates`) at every shared placement: (K, S). The placements'
    masks packed (`valid_bits`, `candidate_bits`: (S, words)), and their sets `valid`, `scan`, `scan2` (P, S), a
    pixel's placements contiguous.

    Template by template, the outline's counts first (overlap, shared: the bits its outline
    and the placement's pixels share); where they allow no placement the row stays
    infinite, else the masked sums over its inner pixels, and from them the error, with the
    arithmetic and precision of `combined_error` (a count is exact in float32 however it is
    made). A template's sums run over its own pixels in their order: the same numbers
    whatever other templates are scored with it.

    Unlike `masked_ncc`, a flat template or patch is scored: its depth error is defined
    (the spread of the other side) though its NCC is not, and the fine search scores it
    so (`placement_errors`). Guarded as NCC is, a view whose top is level (a bolt standing
    upright, a washer lying flat) passed only where float32 rounding left its variance
    above zero: with the depths about their mean it never did, and a standing bolt was
    picked from the view 5 deg off, 0.63 mm off, not from its own (development
    M8x16 standing-0002 of seeds 1700000).
    """
    k_count, m = len(area), valid.shape[1]
    error = np.full((k_count, m), np.inf)
    iou, ok = np.empty(m, np.float64), np.empty(m, np.bool_)
    sum_t, sum_t2 = np.empty(m, np.float32), np.empty(m, np.float32)
    sum_s, sum_s2, sum_ts = np.empty(m, np.float32), np.empty(m, np.float32), np.empty(m, np.float32)
    for i in range(k_count):
        floor = area[i] if area[i] > np.float32(1) else np.float32(1)
        placeable = False
        for s in range(m):
            overlap = shared_bits(outline_bits[i], valid_bits[s])
            shared = shared_bits(outline_bits[i], candidate_bits[s])
            iou[s] = overlap_iou(overlap, candidate_px[s], shared)
            ok[s] = np.float32(overlap) / floor >= min_coverage and iou[s] > min_iou
            placeable = placeable or ok[s]
        if not placeable:
            continue
        sum_t[:] = 0
        sum_t2[:] = 0
        sum_s[:] = 0
        sum_s2[:] = 0
        sum_ts[:] = 0
        for j in range(inner_start[i], inner_start[i + 1]):
            p, t, t2 = inner_pixels[j], inner_depth[j], inner_depth2[j]
            for s in range(m):
                seen, x = valid[p, s], scan[p, s]
                sum_t[s] += t * seen
                sum_t2[s] += t2 * seen
                sum_s[s] += x
                sum_s2[s] += scan2[p, s]
                sum_ts[s] += t * x
        for s in range(m):
            if not ok[s]:
                continue
            count = np.float32(shared_bits(inner_bits[i], valid_bits[s]))
            if count < min_overlap:
                continue
            rms = masked_moments(count, sum_t[s], sum_t2[s], sum_s[s], sum_s2[s], sum_ts[s])[3]
            error[i, s] = np.float64(rms) / (iou[s] if iou[s] > 1e-6 else 1e-6)
    return error


def depth_over_overlap(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, overlap: np.ndarray,
                       shared: np.ndarray, candidate_px: np.ndarray, min_coverage: float,
                       min_iou: float) -> np.ndarray:
    """`placement_error` from the outline's counts (`overlap`, `shared`: (K, S)): the masked sums
    (`masked_sums`), then `combined_error`."""
    n, sum_t, sum_t2, sum_s, sum_s2, sum_ts = masked_sums(stack, patches, valid)
    return combined_error(n, sum_t, sum_t2, sum_s, sum_s2, sum_ts, overlap, shared, candidate_px,
                          stack.area.astype(np.float32), np.float32(min_coverage), float(min_iou),
                          float(MIN_OVERLAP_PX), np.float32(MIN_VARIANCE))


def numpy_placement_error(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray, candidate: np.ndarray,
                          min_coverage: float, robust_mm: float | None = None, min_iou: float = 0.0) -> np.ndarray:
    """`placement_error` written with numpy alone, as binpick computed it before its pass was compiled.

    The reference the compiled pass is tested against (it must give these numbers to the
    bit) and timed against (benchmarks/locate_speed.py).
    """
    if robust_mm is not None and patches.ndim == 3:
        rms = truncated_depth_error(stack, patches, valid, robust_mm)
    else:
        _, _, rms = masked_ncc(stack, patches, valid)
    sets = np.concatenate([valid.astype(np.float32), candidate.astype(np.float32)], axis=-2)
    counts = stack.outline @ sets.T if sets.ndim == 2 else np.einsum("kp,ksp->ks", stack.outline, sets)
    n_s = patches.shape[-2]
    overlap, shared = counts[:, :n_s], counts[:, n_s:]
    union = overlap + candidate.sum(axis=-1) - shared
    iou = shared / np.maximum(union, 1.0)
    coverage = overlap / np.maximum(stack.area[:, None], 1)
    ok = (coverage >= min_coverage) & (iou > min_iou)
    return np.where(ok, rms / np.maximum(iou, 1e-6), np.inf)


def masked_sums(stack: TemplateStack, patches: np.ndarray, valid: np.ndarray):
    """The masked sums behind `masked_ncc`: pixels compared, and the sums of t, t^2, s, s^2, t s over them,
    each (K, S) float32, the scan centred on its mean."""
    n_s = patches.shape[-2]
    level = patches[valid].mean() if valid.any() else 0.0
    s = np.where(valid, patches - level, 0.0).astype(np.float32)
    pixels = valid.astype(np.float32)
    scan_sets = np.concatenate([s, s * s], axis=-2)
    if patches.ndim == 2:  # six products of (K, P) by (P, S), none more: the mask by s and s^2, the depth by s
        k = len(stack)
        counts = exact_product(stack.weights.reshape(3 * k, -1), pixels).reshape(3, k, -1)
        scan_sums = exact_product(stack.weights[0], scan_sets)
        sum_ts = exact_product(stack.weights[1], s)
        return counts[0], counts[1], counts[2], scan_sums[:, :n_s], scan_sums[:, n_s:], sum_ts
    counts = np.einsum("gkp,ksp->gks", stack.weights, pixels)
    sums = np.einsum("gkp,ksp->gks", stack.values, scan_sets)
    return counts[0], counts[1], counts[2], sums[0, :, :n_s], sums[0, :, n_s:], sums[1, :, :n_s]


@njit(cache=True, nogil=True, error_model="numpy")  # numpy's division: x / 0 is inf or nan, not an error
def combined_error(n, sum_t, sum_t2, sum_s, sum_s2, sum_ts, overlap, shared, candidate_px, area, min_coverage,
                   min_iou, min_overlap, min_variance):  # pragma: no cover - compiled
    """``rms / IoU`` of every (template, placement) from the masked sums, in one pass (see `placement_error`).

    The arithmetic is that of `masked_ncc` and `placement_error` written with numpy, in
    the same order and precision (float32 for the depth error, float64 for the IoU), so
    that the numbers are the same to the bit (tests/test_rough.py checks it).
    """
    k, m = n.shape
    error = np.empty((k, m), np.float64)
    for i in range(k):
        floor = area[i] if area[i] > np.float32(1) else np.float32(1)
        for j in range(m):
            count = n[i, j]
            cov, var_t, var_s, rms = masked_moments(count, sum_t[i, j], sum_t2[i, j], sum_s[i, j], sum_s2[i, j],
                                                    sum_ts[i, j])
            ncc = cov / np.sqrt(var_t * var_s)
            bad = (count < min_overlap or var_t <= min_variance * count or var_s <= min_variance * count
                   or not np.isfinite(ncc))
            iou = overlap_iou(overlap[i, j], candidate_px[i, j], shared[i, j])
            coverage = overlap[i, j] / floor
            if bad or not (coverage >= min_coverage and iou > min_iou):
                error[i, j] = np.inf
            else:
                error[i, j] = np.float64(rms) / (iou if iou > 1e-6 else 1e-6)
    return error


def template_pose(db: TemplateDatabase, k: int, peak_px: tuple[float, float], base_mm: float,
                  calibration: Calibration) -> np.ndarray:
    """The pose a template placed with its centre on scan pixel `peak_px` and its base plane at `base_mm` stands for."""
    pose = np.eye(4)
    pose[:3, :3] = db.rotations[k]
    pose[:3, 3] = (peak_px[1] * calibration.x_pitch_mm, peak_px[0] * calibration.y_pitch_mm,
                   base_mm + db.origin_z[k])
    return pose


def _first_nonzero(vectors: np.ndarray) -> np.ndarray:
    """Each row's first component that is not zero (to the view tolerance); 0 for a zero row."""
    significant = np.abs(vectors) > VIEW_TOLERANCE
    first = np.argmax(significant, axis=1)
    return np.where(significant.any(axis=1), vectors[np.arange(len(vectors)), first], 0.0)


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


__all__ = ["Hypothesis", "RoughConfig", "SearchWindow", "TemplateIndex", "TemplateStack", "coarse_ranking",
           "coarse_search", "distinct", "fine_search", "masked_ncc", "placement_error", "placement_hypothesis",
           "pool", "rough_poses", "search_reach", "search_window", "shifted_patches", "template_pose", "tree_search"]
