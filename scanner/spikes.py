"""Spike ("illumination") removal, after the thesis §3.1 and §3.4.

Specular reflections make the IVC-3D report small groups of pixels far above the
real surface (thesis Fig. 20). The thesis finds the true top of the heap by lowering
a virtual plane from the highest value until more than N pixels (100 in the thesis)
lie above it: what stays above the final plane is a spike, and the plane's height is
the true top.

A real surface also pokes a few pixels through the final plane (the top of the
topmost part); those are told apart from spikes by continuity: a spike is a patch of
at most N pixels, wholly above the plane, cut off from its surroundings by a height
jump. The top of a part continues below the plane, so it stays.

A reflection may also stand lower than the parts: it is the top only once the parts
above it are dealt with, and `spikes_at_top` finds it then, by the same test, on the
patches of the whole scan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .compiled import in_labels, label_continuous


@dataclass(frozen=True)
class SpikeConfig:
    """Settings of the spike and small-blob removal.

    Attributes
    ----------
    max_spike_px : int
        The thesis's N: spikes never cover more pixels than this (thesis: 100).
    step_mm : float or None
        How far the virtual plane is lowered per iteration; None means one raw
        height unit (the calibration's z_scale_mm), as the thesis's "decreased by one".
    min_jump_mm : float
        How far above its surroundings a group of pixels must stand to be a spike
        rather than the top of a real surface.
    min_blob_px : int
        Surface patches with fewer pixels than this, cut off from the rest by
        missing data or height jumps, are removed as noise.
    max_rounds : int
        Rounds of lowering the plane and removing the spikes above it.
    """

    max_spike_px: int = 100
    step_mm: float | None = None
    min_jump_mm: float = 3.0
    min_blob_px: int = 20
    max_rounds: int = 10


@dataclass(frozen=True)
class SpikeResult:
    """What `remove_spikes` found.

    Attributes
    ----------
    heights : ndarray
        The heights with spikes (and small blobs) set to NaN.
    spikes : ndarray of bool
        Pixels removed as spikes.
    blobs : ndarray of bool
        Pixels removed as small isolated blobs.
    top_mm : float
        Height of the final virtual plane: the true top of the scene.
    """

    heights: np.ndarray
    spikes: np.ndarray
    blobs: np.ndarray
    top_mm: float


def lower_virtual_plane(heights: np.ndarray, max_spike_px: int = 100, step_mm: float = 0.01) -> float:
    """Height of the virtual plane lowered from the top until more than `max_spike_px` pixels lie above it.

    Parameters
    ----------
    heights : (H, W) ndarray
        Heights in mm, NaN for missing.
    max_spike_px : int
        The thesis's N.
    step_mm : float
        The plane is lowered by this much per iteration.

    Returns
    -------
    float
        The plane's final height; the lowest valid height if fewer than N+1 pixels are valid.
    """
    values = heights[np.isfinite(heights)]
    if values.size == 0:
        raise ValueError("no valid pixels: the virtual plane has nothing to rest on")
    if values.size <= max_spike_px:
        return float(values.min())
    # The count above the plane first exceeds N when the plane passes below the
    # (N+1)-th highest value; walk there in whole steps from the maximum.
    support = np.partition(values, values.size - 1 - max_spike_px)[values.size - 1 - max_spike_px]
    top = values.max()
    steps = np.floor((top - support) / step_mm) + 1
    return float(top - steps * step_mm)


def find_spikes(heights: np.ndarray, plane_mm: float, min_jump_mm: float, max_spike_px: int = 100,
                labels: tuple[np.ndarray, int] | None = None) -> np.ndarray:
    """Spike pixels: surface patches that lie above the virtual plane (most of their pixels:
    a reflection is rough and may dip below it), are no larger than `max_spike_px` and
    stand apart from everything around them by a jump of more than `min_jump_mm` (see
    `continuous_components`, whose result may be passed as `labels`).

    Returns
    -------
    (H, W) ndarray of bool
    """
    labels, n = labels if labels is not None else continuous_components(heights, min_jump_mm)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    small = np.flatnonzero(sizes <= max_spike_px)
    small = small[small > 0]
    is_spike = np.zeros(n + 1, bool)
    if small.size:  # only patches small enough to be spikes need their median
        in_small = in_labels(labels, small, n)
        highest = np.full(n + 1, -np.inf)
        np.fmax.at(highest, labels[in_small], heights[in_small])  # fmax: removed spikes are NaN by now
        maybe = small[highest[small] > plane_mm]
        if maybe.size:  # a few patches: their pixels, gathered once
            chosen = in_labels(labels, maybe, n)
            values, owners = heights[chosen], labels[chosen]
            for label in maybe:
                is_spike[label] = np.nanmedian(values[owners == label]) > plane_mm
    return is_spike[labels]


def continuous_components(heights: np.ndarray, max_jump_mm: float) -> tuple[np.ndarray, int]:
    """Label surface patches: valid pixels joined where 8-neighbours differ by at most `max_jump_mm`
    (`scanner.compiled.label_continuous`).

    Returns
    -------
    labels : (H, W) ndarray of int
        0 for missing pixels, 1..n for the patches, numbered in raster order of their first pixel.
    n : int
    """
    return label_continuous(heights, max_jump_mm)


def find_small_blobs(heights: np.ndarray, min_blob_px: int, max_jump_mm: float,
                     labels: tuple[np.ndarray, int] | None = None) -> np.ndarray:
    """Pixels of surface patches smaller than `min_blob_px` (see `continuous_components`)."""
    labels, n = labels if labels is not None else continuous_components(heights, max_jump_mm)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    small = sizes < min_blob_px
    small[0] = False
    return small[labels]


def remove_spikes(heights: np.ndarray, z_scale_mm: float = 0.01, config: SpikeConfig | None = None) -> SpikeResult:
    """The thesis's spike removal, followed by removal of small isolated blobs.

    Several spikes together may hold more than N pixels, so that the plane first
    comes to rest on one of them: the spikes found above it are removed and the plane
    is lowered again, until no spike stands above it.

    Parameters
    ----------
    heights : (H, W) ndarray
        Heights in mm, NaN for missing.
    z_scale_mm : float
        Height of one raw unit: the plane's default step.
    config : SpikeConfig, optional

    Returns
    -------
    SpikeResult
    """
    config = config or SpikeConfig()
    # One labelling serves every round: spikes are patches of their own, so removing some leaves the others as they are.
    labels = continuous_components(heights, config.min_jump_mm)
    spikes, plane = spikes_at_top(heights, labels, config, z_scale_mm)
    cleaned = np.where(spikes, np.nan, heights)
    blobs = find_small_blobs(cleaned, config.min_blob_px, config.min_jump_mm, labels) & ~spikes
    cleaned[blobs] = np.nan
    return SpikeResult(cleaned, spikes, blobs, plane)


def spikes_at_top(heights: np.ndarray, labels: tuple[np.ndarray, int], config: SpikeConfig,
                  z_scale_mm: float = 0.01) -> tuple[np.ndarray, float]:
    """The spikes that hold the virtual plane above the true top of `heights`, and the true top.

    The plane is lowered (`lower_virtual_plane`); the spikes above it (`find_spikes`) are
    taken out and it is lowered again, until none stands above it. `labels` is
    `continuous_components` of the scan: a patch is judged by its size and outline there,
    so that pixels left out of `heights` since (NaN: a part already dealt with) neither
    shrink nor cut off a patch.

    Returns
    -------
    spikes : (H, W) ndarray of bool
    top_mm : float
        The plane's final height.
    """
    step = config.step_mm or z_scale_mm
    cleaned = heights.copy()
    spikes = np.zeros(heights.shape, bool)
    plane = lower_virtual_plane(cleaned, config.max_spike_px, step)
    for _ in range(config.max_rounds):
        found = find_spikes(cleaned, plane, config.min_jump_mm, config.max_spike_px, labels) & ~spikes
        if not found.any():
            break
        spikes |= found
        cleaned[found] = np.nan
        if not np.isfinite(cleaned).any():
            break
        plane = lower_virtual_plane(cleaned, config.max_spike_px, step)
    return spikes, plane
