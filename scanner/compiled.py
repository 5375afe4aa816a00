"""Compiled loops on the pixel grid: OpenCV's labelling and morphology, and numba where OpenCV has no call.

The segmentation, the spike removal and the depth check make many passes over small
masks (200 × 200 px or less). numpy, scipy.ndimage and scikit-image do each pass in C
but pay a Python call, an allocation and a conversion for it; OpenCV's labelling and
morphology do the same work in one call. These wrappers give them the semantics the
code was written against, so that results are the same to the pixel:

- `label` numbers the components of a mask in raster order of their first pixel, as
  `scipy.ndimage.label` and `skimage.measure.label` do (OpenCV's own order may differ).
- `dilate` and `erode` repeat a 4-connected cross (`scipy.ndimage.binary_dilation`'s
  default structure) or a 3 × 3 square (`skimage.morphology.dilation` with an 8-connected
  footprint); the image's outside is background, as in scipy's ``border_value=0``.
- `correlate_ring` sums a 3 × 3 integer kernel over a mask, zero outside (what
  `scipy.ndimage.correlate` does with ``mode="constant"``).

Where no OpenCV call fits, numba compiles the loop: labelling a height map by the
height steps between neighbours rather than a mask (`label_continuous`), and following
lines of sight up a column until something blocks them (`blocked_along_columns`).
Masks packed 64 pixels to a word (`pack_bits`) are counted with the processor's
population count (`popcount`, LLVM's ``ctpop``) in compiled loops.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit, types
from numba.extending import intrinsic

CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
SQUARE = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
_KERNELS = {"cross": CROSS, "square": SQUARE}


def _as_u8(mask: np.ndarray) -> np.ndarray:
    """A bool mask as the contiguous 0/1 bytes OpenCV reads."""
    return np.ascontiguousarray(mask, dtype=bool).view(np.uint8)


def label(mask: np.ndarray, connectivity: int = 4) -> tuple[np.ndarray, int]:
    """Label the connected components of `mask`, numbered 1..n in raster order of their first pixel.

    Parameters
    ----------
    mask : (H, W) bool ndarray
    connectivity : {4, 8}
        4: pixels sharing a side join (``skimage.measure.label(connectivity=1)``,
        scipy's default); 8: sharing a corner is enough.

    Returns
    -------
    labels : (H, W) int32 ndarray
        0 off the mask.
    n : int
        The number of components.
    """
    n, labels = cv2.connectedComponents(_as_u8(mask),
                                        connectivity=connectivity, ltype=cv2.CV_32S)
    return _raster_order(labels, n - 1), n - 1


def in_labels(labels: np.ndarray, chosen, n: int | None = None) -> np.ndarray:
    """(H, W) bool: the pixels of `labels` whose label is one of `chosen`, as ``np.isin`` but by a lookup table.

    `n`, the largest label, if known (else read off `labels`).
    """
    chosen = np.asarray(chosen, dtype=np.int64)
    n = int(labels.max(initial=0)) if n is None else n
    table = np.zeros(max(n, int(chosen.max(initial=0))) + 1, bool)
    table[chosen] = True
    return table[labels]


def bounding_window(mask: np.ndarray, margin_px: int = 0) -> tuple[slice, slice]:
    """The bounding box of a non-empty `mask`, grown by `margin_px` on every side and clipped to the image:
    the window the work on a mask's pixels and their neighbours can be cropped to."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (slice(max(0, rows[0] - margin_px), min(mask.shape[0], rows[-1] + 1 + margin_px)),
            slice(max(0, cols[0] - margin_px), min(mask.shape[1], cols[-1] + 1 + margin_px)))


def _first_pixel_order(labels: np.ndarray, n: int) -> np.ndarray | None:
    """The relabelling table that numbers OpenCV's labels by their first pixel, or None if they are so already
    (as its sequential 4-connected labelling leaves them: each new label, read in raster order, is one more
    than the largest before it)."""
    flat = labels.ravel()
    if n < 2 or np.diff(np.maximum.accumulate(flat), prepend=0).max(initial=0) <= 1:
        return None
    _, first = np.unique(flat, return_index=True)  # first pixel of labels 0..n (all present)
    rank = np.argsort(np.argsort(first[1:], kind="stable"), kind="stable")
    table = np.zeros(n + 1, np.int32)
    table[1:] = rank + 1
    return table


def _raster_order(labels: np.ndarray, n: int) -> np.ndarray:
    order = _first_pixel_order(labels, n)
    return labels if order is None else order[labels]


def dilate(mask: np.ndarray, iterations: int = 1, shape: str = "cross") -> np.ndarray:
    """(H, W) bool: `mask` dilated `iterations` times by a 3 × 3 cross or square; outside the image is background.

    No iterations leave the mask as it is (where scipy's ``iterations=0`` would repeat until nothing changes).
    """
    if iterations <= 0:
        return mask.copy()
    return cv2.dilate(_as_u8(mask), _KERNELS[shape], iterations=iterations).view(bool)


def erode(mask: np.ndarray, iterations: int = 1, shape: str = "cross") -> np.ndarray:
    """(H, W) bool: `mask` eroded `iterations` times by a 3 × 3 cross or square; outside the image is background
    (a mask touching the border is eroded there, as scipy's ``border_value=0``)."""
    if iterations <= 0:
        return mask.copy()
    return cv2.erode(_as_u8(mask), _KERNELS[shape], iterations=iterations,
                     borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)


def max_filter(values: np.ndarray) -> np.ndarray:
    """(H, W): the largest of each pixel's 3 × 3 neighbourhood, within the image."""
    # a replicated border repeats pixels already in the neighbourhood: it changes no maximum
    return cv2.dilate(values, SQUARE, borderType=cv2.BORDER_REPLICATE)


def min_filter(values: np.ndarray) -> np.ndarray:
    """(H, W): the smallest of each pixel's 3 × 3 neighbourhood, within the image."""
    return cv2.erode(values, SQUARE, borderType=cv2.BORDER_REPLICATE)


def correlate_ring(mask: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(H, W) int32: at every pixel, the sum of the 3 × 3 integer `weights` over the set pixels around it
    (zero outside the image), as ``scipy.ndimage.correlate(mask, weights, mode="constant")``."""
    summed = cv2.filter2D(_as_u8(mask), cv2.CV_32F, weights.astype(np.float32),
                          borderType=cv2.BORDER_CONSTANT)
    return summed.astype(np.int32)


@njit(cache=True, inline="always")
def _root(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@njit(cache=True, inline="always")
def _merge(parent, root, j):  # pragma: no cover - compiled
    """Join pixel `j`'s tree to the tree of `root` (or start from it, root < 0); the earlier pixel stays root."""
    j = _root(parent, j)
    if root < 0 or j == root:
        return j
    if j < root:
        parent[root] = j
        return j
    parent[j] = root
    return root


@njit(cache=True)
def _continuous_kernel(heights, max_jump):  # pragma: no cover - compiled
    # Union-find in one raster scan over the neighbours already visited (W, NW, N, NE); every tree's root is
    # its earliest pixel, so that numbering the roots in raster order numbers the patches by their first pixel.
    # A missing (NaN) neighbour never passes the test: no comparison with NaN is true.
    rows, cols = heights.shape
    z = heights.ravel()
    parent = np.arange(rows * cols, dtype=np.int32)
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            here = z[i]
            if here != here:
                continue
            root = -1
            if c > 0 and abs(here - z[i - 1]) <= max_jump:
                root = _merge(parent, root, i - 1)
            if r > 0:
                up = i - cols
                if c > 0 and abs(here - z[up - 1]) <= max_jump:
                    root = _merge(parent, root, up - 1)
                if abs(here - z[up]) <= max_jump:
                    root = _merge(parent, root, up)
                if c + 1 < cols and abs(here - z[up + 1]) <= max_jump:
                    root = _merge(parent, root, up + 1)
            if root >= 0:
                parent[i] = root
    labels = np.zeros(rows * cols, np.int64)
    n = 0
    for i in range(rows * cols):
        if z[i] != z[i]:
            continue
        if parent[i] == i:
            n += 1
            labels[i] = n
        else:  # the parent is earlier, its own parent already its root
            parent[i] = parent[parent[i]]
            labels[i] = labels[parent[i]]
    return labels.reshape(rows, cols), n


def label_continuous(heights: np.ndarray, max_jump_mm: float) -> tuple[np.ndarray, int]:
    """Label surface patches: valid (finite) pixels joined where 8-neighbours differ by at most `max_jump_mm`.

    A union-find over the grid, compiled by numba: no OpenCV call labels by the steps
    between pixels rather than by a mask.

    Returns
    -------
    labels : (H, W) int64 ndarray
        0 for missing pixels, 1..n for the patches, numbered in raster order of their first pixel.
    n : int
    """
    labels, n = _continuous_kernel(np.ascontiguousarray(heights, dtype=np.float64), float(max_jump_mm))
    return labels, int(n)


@njit(cache=True)
def _blocked_kernel(field, z, rise, margin, steps, toward_larger):  # pragma: no cover - compiled
    rows, cols = z.shape
    blocked = np.zeros((rows, cols), np.bool_)
    for r in range(rows):
        for k in range(1, steps + 1):
            other = r + k if toward_larger else r - k
            if other < 0 or other >= rows:
                break
            lift = k * rise
            for c in range(cols):  # along the row: memory order
                if field[other, c] > z[r, c] + lift + margin:
                    blocked[r, c] = True
    return blocked


def blocked_along_columns(field: np.ndarray, z: np.ndarray, rise: float, margin: float, steps: int,
                          toward_larger_rows: bool) -> np.ndarray:
    """(H, W) bool: pixels whose line of sight, rising `rise` per row along its column, passes under `field`.

    Pixel (r, c) is blocked when, for some k in 1..`steps`, the row k away (toward larger
    rows if `toward_larger_rows`, else smaller) has ``field > z + k * rise + margin``: the
    same test, in the same arithmetic, as one whole-array comparison per k, without the
    temporary arrays. +inf in `z` tests nothing; -inf in `field` blocks nothing.
    """
    return _blocked_kernel(np.ascontiguousarray(field, dtype=np.float64), np.ascontiguousarray(z, dtype=np.float64),
                           float(rise), float(margin), int(steps), bool(toward_larger_rows))


def pack_bits(masks: np.ndarray) -> np.ndarray:
    """(N, P) bool masks as (N, ceil(P / 64)) uint64 words, pixel p in bit p % 64 of word p // 64."""
    masks = np.asarray(masks, dtype=bool)
    n, p = masks.shape
    words = -(-p // 64)
    packed = np.zeros((n, 8 * words), np.uint8)
    packed[:, :-(-p // 8)] = np.packbits(masks, axis=1, bitorder="little")
    return packed.view("<u8")


@intrinsic
def popcount(typingctx, word):  # pragma: no cover - compiled
    """The bits set in a uint64 word, in compiled code (LLVM's ``ctpop``: one instruction where the processor has it)."""
    signature = types.uint64(types.uint64)

    def codegen(context, builder, sig, args):
        return builder.ctpop(args[0])

    return signature, codegen
