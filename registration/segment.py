"""Segmentation of the topmost part (thesis §3.4, both of its algorithms).

    spikes removed ──▶ oversized tops (bin rim, an empty floor) set aside ──▶ true top
    ──▶ cut below the top ──▶ crop window around the highest point (where that had a
    window already and is an edge or a fragment: of a surface) ──▶ depth edges,
    dilated and bridged ──▶ labels ──▶ algorithm 1: one label of a part's size
                                    └▶ algorithm 2: finer edges; labels running past the
                                       window left out; master label (highest mean),
                                       drop low labels, join labels whose centres
                                       are closer than half the part
    ──▶ the grouping's pieces where it narrows to a neck (two parts touching at one
        height), to be tried if it fails

Every threshold comes from the part (its diameter and the pixel areas of its
templates) and the calibration (pixel pitch), through `SegmentConfig.for_part`; the
thesis's pixel counts (400-800 px, 30 px, 50 px) were these values for one bolt at
2 px/mm.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import ndimage

from scanner import compiled
from scanner.compiled import in_labels
from scanner.calibration import Calibration
from scanner.spikes import continuous_components, lower_virtual_plane


@dataclass(frozen=True)
class SegmentConfig:
    """Thresholds of the segmentation, in mm and pixels of the scan.

    Attributes
    ----------
    cut_depth_mm : float
        What lies deeper than this below the top is cut away. The part's diameter:
        the whole topmost part stays, however it is tilted.
    window_half_mm : float
        Half the side of the crop window around the highest point (thesis: 25 mm for
        a 24 mm bolt; `surface_peak`): the part's diameter.
    edge_jump_mm : float
        A height step between neighbouring pixels that makes an edge (algorithm 1).
    fine_edge_jump_mm : float
        The finer step of algorithm 2, half the first (as in the thesis), which splits
        a part into its features (bolt: head and shank).
    min_area_px, max_area_px : int
        A label of a whole part covers this many pixels (thesis: 400-800 px).
    fragment_area_px : int
        Smallest label algorithm 2 keeps (thesis: 100 px).
    join_distance_mm : float
        Algorithm 2 joins labels whose centres are closer than this (thesis: 15 mm):
        half the part's diameter.
    master_fraction : float
        Algorithm 2 drops labels whose mean height above the cut is below this
        fraction of the master label's (thesis: 20 %).
    neck_fraction : float
        A grouping narrower somewhere than this fraction of its widest is split there into
        pieces (`split_at_necks`), each tried if the grouping fails: two parts touching at
        one height, which no depth edge parts.
    top_band_mm : float
        Depth of the band below a structure's top that `oversized_tops` measures.
    max_top_extent_mm : float
        A band wider than this cannot be the top of one part (a bin rim, an empty floor).
    regroup_band_mm : float or None
        Faces the depth edges ate are the grouping's own (`regroup`) down to this far below
        its median height: a face at its own height, level, is above and below the median
        by the scan's noise alone (development bracket seq00-0007 of seeds 1700000 and
        1900000: the last bracket, standing on its legs' edges, seen as a V of 4-px strips
        the edges cut to 12-px fragments; of its 385 px, 126 regrouped). None: half the
        `fine_edge_jump_mm`, a step no face makes between two pixels.
    """

    cut_depth_mm: float
    window_half_mm: float
    edge_jump_mm: float
    fine_edge_jump_mm: float
    min_area_px: int
    max_area_px: int
    fragment_area_px: int
    join_distance_mm: float
    master_fraction: float = 0.2
    neck_fraction: float = 0.5
    top_band_mm: float = 3.0
    max_top_extent_mm: float = 30.0
    regroup_band_mm: float | None = None

    def regroup_band(self) -> float:
        """`regroup_band_mm`, or half the `fine_edge_jump_mm` where it is None."""
        return self.fine_edge_jump_mm / 2 if self.regroup_band_mm is None else self.regroup_band_mm

    @classmethod
    def for_part(cls, diameter_mm: float, template_areas_px: np.ndarray, calibration: Calibration,
                 edge_angle_deg: float = 75.0, thickness_mm: float | None = None) -> "SegmentConfig":
        """Thresholds for a part of `diameter_mm` whose templates cover `template_areas_px` pixels.

        Parameters
        ----------
        diameter_mm : float
            Twice the largest distance of the part's surface from its origin.
        template_areas_px : ndarray
            Pixels of every template's mask (what a part alone shows in each orientation).
        calibration : Calibration
        edge_angle_deg : float
            A surface steeper than this between two pixels counts as an edge...
        thickness_mm : float, optional
            ...and so does a step of half the part's thinnest extent: a washer 1.6 mm
            thick lying on the floor stands out by less than a 75 degree slope makes
            between two 0.5 mm pixels.
        """
        pitch = max(calibration.x_pitch_mm, calibration.y_pitch_mm)
        jump = pitch * math.tan(math.radians(edge_angle_deg))
        if thickness_mm is not None:
            jump = min(jump, thickness_mm / 2)
        areas = np.asarray(template_areas_px)
        return cls(
            cut_depth_mm=diameter_mm,
            window_half_mm=diameter_mm,
            edge_jump_mm=jump,
            fine_edge_jump_mm=jump / 2,
            # Shadows and neighbours hide up to half of a part; edges eat its outline.
            min_area_px=int(0.4 * areas.min()),
            max_area_px=int(1.1 * areas.max()),
            fragment_area_px=int(0.1 * areas.min()),
            join_distance_mm=diameter_mm / 2,
            max_top_extent_mm=1.1 * diameter_mm,
        )


@dataclass
class Candidate:
    """A segmented part: the pixels that registration matches against the database.

    Attributes
    ----------
    mask : (H, W) bool ndarray
        The part's pixels in the whole scan.
    algorithm : int
        1 if a single label was a whole part, 2 if labels had to be joined (thesis §3.4),
        0 if neither made a part of the top (what lies at the top is handed on as it is).
    top_mm : float
        Height of the true top the segmentation started from.
    window : tuple of slice
        The crop window, in scan pixels.
    peak : (int, int)
        The pixel (row, col) the window is centred on.
    alternative : (H, W) bool ndarray or None
        Another grouping, to be tried if the first fails: where algorithm 1 found a
        label of a part's size and algorithm 2 would join more fragments to it, that
        larger grouping; where algorithm 2 joined fragments, its master label alone
        (the join may have taken in a neighbour's fragment).
    regrouped : (H, W) bool ndarray or None
        The grouping with the thin faces above it that its own depth edges ate
        (`regroup`): a U-channel's two walls beside its web, a bracket's leg standing up
        from the leg that lies flat. None where edges ate nothing above the grouping.
    split : callable, optional
        Makes `pieces`, the first time they are asked for.
    """

    mask: np.ndarray
    algorithm: int
    top_mm: float
    window: tuple[slice, slice]
    peak: tuple[int, int] | None = None
    alternative: np.ndarray | None = None
    regrouped: np.ndarray | None = None
    split: Callable[[], tuple[np.ndarray, ...]] | None = field(default=None, repr=False, compare=False)

    @cached_property
    def pieces(self) -> tuple[np.ndarray, ...]:
        """(H, W) bool ndarrays: the pieces `mask` falls into at its necks (`split_at_necks`), highest first; two
        parts that touch at one height make one label, and neither matches it whole. Empty where it has no neck.
        Made when first asked for: most candidates never need them."""
        return () if self.split is None else self.split()

    @property
    def groupings(self) -> Iterator[np.ndarray]:
        """The groupings to try, in order, each only if the one before failed: `mask`, `alternative`,
        `regrouped`, and the `pieces`."""
        yield from (g for g in (self.mask, self.alternative, self.regrouped) if g is not None)
        yield from self.pieces

    def name_of(self, grouping: np.ndarray) -> str:
        """Which of the `groupings` `grouping` is: "mask", "alternative", "regrouped" or "piece K"."""
        for name in ("mask", "alternative", "regrouped"):
            if grouping is getattr(self, name):
                return name
        return next((f"piece {k}" for k, piece in enumerate(self.pieces) if piece is grouping), "other")

    def guessed(self, grouping: np.ndarray) -> bool:
        """Whether `grouping` is a guess at the part's extent that neither algorithm made (`regrouped`, a piece,
        or whatever lies at the peak where neither algorithm made a part: `algorithm` 0): a pose found from it is
        taken only where the scan agrees with it surely. A piece may be part of a part only, and a pose that fits
        it can be far off the part (development bracket pile-0002 of seeds 600000: a piece of 1 095 of a
        bracket's 1 467 px fitted 46 mm off, accepted at 0.84); so can a pose of the label at the peak (bracket
        crowded-0002 of seeds 1300000: one leg of a covered bracket fitted, the other laid over a shadow, 32 mm
        off, accepted at 0.87)."""
        return self.algorithm == 0 or not self.made(grouping)

    def is_piece(self, grouping: np.ndarray) -> bool:
        """Whether `grouping`, one of the `groupings`, is one of the `pieces`: none of the others (asking so splits
        no mask)."""
        return not any(grouping is other for other in (self.mask, self.alternative, self.regrouped))

    def made(self, grouping: np.ndarray) -> bool:
        """Whether `grouping` is one the algorithms made: `mask` or `alternative`."""
        return grouping is self.mask or grouping is self.alternative

    def judged(self, grouping: np.ndarray) -> np.ndarray:
        """The pixels a pose found from `grouping` must explain: it, and the thin faces its edges ate
        (`regrouped`), which a bracket's leg turned down into the pile leaves unexplained where the scan shows
        it standing up; a piece (`pieces`) only itself, the rest of the grouping being another part."""
        if self.regrouped is None or not self.made(grouping):
            return grouping
        return grouping | self.regrouped

    @property
    def area_px(self) -> int:
        return int(self.mask.sum())


class Regions:
    """The labels of a label image, with what the algorithms ask of each: area, bounding box, pixels.

    A label image's pixels, sorted once by label when first asked for (stably, so each
    label's pixels stay in raster order, as ``skimage.measure.regionprops``'s ``coords``),
    serve every label's statistics; labels without pixels are left out.

    Parameters
    ----------
    labels : (H, W) int ndarray
        0 for the background.
    """

    def __init__(self, labels: np.ndarray):
        self.labels = labels
        self.areas = np.bincount(labels.ravel(), minlength=1)
        self.present = np.flatnonzero(self.areas[1:]) + 1
        self._slices = ndimage.find_objects(labels)
        self._order = None

    def __iter__(self):
        return iter(self.present.tolist())

    def area(self, label: int) -> int:
        return int(self.areas[label])

    def bbox(self, label: int) -> tuple[int, int, int, int]:
        """(min_row, min_col, max_row + 1, max_col + 1), as skimage's ``bbox``."""
        rows, cols = self._slices[label - 1]
        return rows.start, cols.start, rows.stop, cols.stop

    def pixels(self, label: int) -> np.ndarray:
        """Flat indices of the label's pixels, in raster order."""
        if self._order is None:
            self._order = np.argsort(self.labels.ravel(), kind="stable")
            self._starts = np.concatenate([[0], np.cumsum(self.areas)])
        return self._order[self._starts[label]:self._starts[label + 1]]

    def coords(self, label: int) -> np.ndarray:
        """(N, 2) row and column of the label's pixels, in raster order."""
        return np.stack(np.unravel_index(self.pixels(label), self.labels.shape), axis=1)

    def values(self, image: np.ndarray, label: int) -> np.ndarray:
        """`image` at the label's pixels, in raster order."""
        return image.ravel()[self.pixels(label)]

    def highest(self, image: np.ndarray) -> np.ndarray:
        """(n + 1,) the largest value of `image` on each label (NaN left out; -inf where it has none)."""
        top = np.full(self.areas.size, -np.inf)
        np.fmax.at(top, self.labels.ravel(), image.ravel())
        return top

    def wider_than(self, label: int, calibration: Calibration, limit_mm: float) -> bool:
        """Whether the label's largest extent (its Feret diameter) exceeds `limit_mm` (see `_wider_than`)."""
        return _wider_than(self.bbox(label), lambda: self.coords(label), calibration, limit_mm)


def oversized_tops(heights: np.ndarray, calibration: Calibration, config: SegmentConfig,
                   max_spike_px: int = 100, step_mm: float = 0.01) -> np.ndarray:
    """Structures whose top is wider than any part's: a bin rim higher than the parts, an empty floor.

    From the true top down: the band `top_band_mm` deep below the top is split at depth
    edges and labelled; a label wider than `max_top_extent_mm` is set aside with the
    outline the edges took from it (`reclaim_edges`), and the search goes on with what
    is left, until the top is narrow enough to be a part's.

    Returns
    -------
    (H, W) bool ndarray
        The pixels set aside.
    """
    aside = np.zeros(heights.shape, bool)
    rest = heights.copy()
    while np.isfinite(rest).sum() > max_spike_px:
        top = lower_virtual_plane(rest, max_spike_px, step_mm)
        band = np.isfinite(rest) & (rest > top - config.top_band_mm)
        wide = wide_surfaces(rest, calibration, config, band)
        if not wide.any():
            break
        # the outline that edge dilation took from it goes too: a ring of floor left round a part makes edges
        found = reclaim_edges(wide, rest, config.edge_jump_mm)
        aside |= found
        rest[found] = np.nan
    return aside


def wide_surfaces(heights: np.ndarray, calibration: Calibration, config: SegmentConfig,
                  within: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: every surface of the scan (split at depth edges), of the pixels `within` (default: every
    valid pixel), wider than any part's top (`max_top_extent_mm`).

    `oversized_tops` looks at the band below the top, from the top down, and stops at the
    first top narrow enough to be a part's; where parts lie heaped above a bin's rim, the
    rim lies below that top and is found among the surfaces of every height
    (`rim.frame_in_layers`).
    """
    labels = label_regions(heights, np.isfinite(heights) if within is None else within, config.edge_jump_mm)
    regions = Regions(labels)
    return in_labels(labels, [label for label in regions
                              if regions.wider_than(label, calibration, config.max_top_extent_mm)])


def cut_below(heights: np.ndarray, top_mm: float, depth_mm: float) -> np.ndarray:
    """(H, W) bool: valid pixels within `depth_mm` of the top."""
    return np.isfinite(heights) & (heights > top_mm - depth_mm)


def crop_window(shape: tuple[int, int], centre_px: tuple[int, int], half_mm: float,
                calibration: Calibration) -> tuple[slice, slice]:
    """The window of `half_mm` on every side of `centre_px` (row, col), clipped to the image."""
    half_r = math.ceil(half_mm / calibration.y_pitch_mm)
    half_c = math.ceil(half_mm / calibration.x_pitch_mm)
    r, c = centre_px
    return (slice(max(0, r - half_r), min(shape[0], r + half_r + 1)),
            slice(max(0, c - half_c), min(shape[1], c + half_c + 1)))


def depth_edges(heights: np.ndarray, jump_mm: float) -> np.ndarray:
    """(H, W) bool: valid pixels with a valid 8-neighbour more than `jump_mm` higher or lower.

    Missing data makes no edge: labels are taken over valid pixels only, so it
    separates them already, and an edge there would only eat into the part.
    """
    valid = np.isfinite(heights)
    # the highest and the lowest valid 8-neighbour (the pixel itself included: it differs from itself by 0)
    highest = compiled.max_filter(np.where(valid, heights, -np.inf))
    lowest = compiled.min_filter(np.where(valid, heights, np.inf))
    with np.errstate(invalid="ignore"):
        return ((highest - heights > jump_mm) | (heights - lowest > jump_mm)) & valid


def _bridges(x: tuple[bool, ...]) -> bool:
    """Whether ``bwmorph(..., 'bridge')`` sets a 0-pixel with ring neighbours `x`.

    Pratt's rules ("Digital Image Processing"), which Matlab's and Octave's lookup
    tables encode; `x` runs counter-clockwise from east: E, NE, N, NW, W, SW, S, SE.
    """
    def only(*on: int) -> bool:
        return all(x[i] == (i in on) for i in range(8))

    corners_only = only(1, 3) or only(3, 5) or only(5, 7) or only(1, 7)  # two diagonal corners on one side
    return bool(
        (not x[2] and not x[6] and (x[3] or x[4] or x[5]) and (x[0] or x[1] or x[7]) and not corners_only)
        or (not x[0] and not x[4] and (x[1] or x[2] or x[3]) and (x[5] or x[6] or x[7]) and not corners_only)
        or (not x[0] and not x[6] and x[7] and (x[2] or x[3] or x[4]))
        or (not x[0] and not x[2] and x[1] and (x[4] or x[5] or x[6]))
        or (not x[2] and not x[4] and x[3] and (x[0] or x[6] or x[7]))
        or (not x[4] and not x[6] and x[5] and (x[0] or x[1] or x[2])))


# Ring offsets (row, col) in the order of `_bridges`, and the table over all 256 rings.
_RING = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))
_BRIDGE_TABLE = np.array([_bridges(tuple(bool(code >> i & 1) for i in range(8))) for code in range(256)])
_RING_WEIGHTS = np.zeros((3, 3), np.int32)
for _bit, (_dr, _dc) in enumerate(_RING):
    _RING_WEIGHTS[1 + _dr, 1 + _dc] = 1 << _bit


def bridge(mask: np.ndarray) -> np.ndarray:
    """Matlab's ``bwmorph(mask, 'bridge')``: set 0-pixels whose set neighbours are not connected to each other.

    Each 0-pixel's ring of 8 neighbours is read as a byte and looked up in the table of
    Pratt's rules (`_bridges`), as Matlab does.
    """
    # the weighted sum over the neighbourhood: the ring's byte at every pixel
    code = compiled.correlate_ring(mask, _RING_WEIGHTS)
    return mask | (~mask & _BRIDGE_TABLE[code])


def label_regions(heights: np.ndarray, keep: np.ndarray, jump_mm: float) -> np.ndarray:
    """Label the kept pixels once depth edges (dilated by a pixel, then bridged) have split them.

    Only the kept pixels' bounding box and two pixels round it are looked at: an edge is
    a kept pixel, its dilation reaches one pixel out, and the bridge reads one more.
    """
    labels = np.zeros(keep.shape, np.int32)
    if not keep.any():
        return labels
    crop = compiled.bounding_window(keep, 2)
    heights, keep = heights[crop], keep[crop]
    edges = bridge(compiled.dilate(depth_edges(np.where(keep, heights, np.nan), jump_mm), shape="square"))
    labels[crop] = compiled.label(keep & ~edges, connectivity=4)[0]
    return labels


def algorithm_one(labels: np.ndarray, heights: np.ndarray, config: SegmentConfig) -> int | None:
    """The label of the topmost part if it is whole: the highest label whose area is a part's; else None."""
    regions = Regions(labels)
    if regions.present.size == 0:
        return None
    tops = regions.highest(heights)[regions.present]
    best = int(regions.present[np.argmax(tops)])  # the first of equal tops, in label order
    if tops.max() > -np.inf and config.min_area_px <= regions.area(best) <= config.max_area_px:
        return best
    return None


def algorithm_two(labels: np.ndarray, heights: np.ndarray, cut_mm: float, calibration: Calibration,
                  config: SegmentConfig, near: tuple[slice, slice] | None = None) -> list[int]:
    """Labels that make up the topmost part when edges split it (thesis §3.4, second algorithm).

    Labels smaller than a fragment, or larger than a whole part, are dropped; the master label is the one with the
    highest mean height (of those with a pixel in the window `near`, if given: none there, no part); labels whose
    mean height above the cut is under `master_fraction` of the master's are dropped; the rest join the master if
    their centres (middle of their bounding box, as in the thesis) lie closer to the master's than
    `join_distance_mm`.
    """
    # A fragment is neither smaller than the smallest feature nor larger than a whole part (the floor).
    all_regions = Regions(labels)
    regions = [label for label in all_regions
               if config.fragment_area_px <= all_regions.area(label) <= config.max_area_px
               and not all_regions.wider_than(label, calibration, config.max_top_extent_mm)]
    if not regions:
        return []
    means = {label: float(np.nanmean(all_regions.values(heights, label))) - cut_mm for label in regions}
    masters = regions if near is None else [label for label in np.unique(labels[near]) if label in means]
    if not masters:
        return []
    master = max(masters, key=lambda label: means[label])
    pitch = np.array([calibration.y_pitch_mm, calibration.x_pitch_mm])

    def centre_mm(label: int) -> np.ndarray:
        r0, c0, r1, c1 = all_regions.bbox(label)
        return np.array([(r0 + r1 - 1) / 2, (c0 + c1 - 1) / 2]) * pitch

    joined = [master]
    for label in regions:
        if label == master or means[label] < config.master_fraction * means[master]:
            continue
        if np.linalg.norm(centre_mm(label) - centre_mm(master)) < config.join_distance_mm:
            joined.append(label)
    return joined


def top_at(heights: np.ndarray, peak: tuple[int, int], band_mm: float) -> np.ndarray:
    """(H, W) bool: the pixels joined to `peak` (8-connected) through pixels no lower than it less `band_mm`.

    What a peak belongs to where its depth edges left it no label: the top of a 2 mm wall (a
    bracket standing on its legs' edges shows an L four pixels wide, which the dilated edges
    eat whole; development bracket sequences of seeds 1500000 and 1600000 ended so, their
    last bracket never picked). Before, the whole window was handed on (the floor round the
    part), and refused.
    """
    with np.errstate(invalid="ignore"):
        high = heights >= heights[peak] - band_mm
    components, _ = compiled.label(high, connectivity=8)
    return components == components[peak]


def regroup(chosen: np.ndarray, labels: np.ndarray, heights: np.ndarray, min_label_px: int,
            band_mm: float = 0.0) -> np.ndarray | None:
    """`chosen` with the faces above it that depth edges ate, where there are any.

    Edges are dilated before labelling, so a face narrower than a few pixels (the top of
    a 2 mm wall: 4 pixels at 0.5 mm) is eaten whole and belongs to no label, or only to
    a fragment too small to count. Such pixels, higher than the grouping's median
    height less `band_mm` and connected to it through each other, are the part's own
    faces that its edges cut off: a U-channel lying open side up shows its web as a
    label and its walls as edges only. What lies lower (the floor round the part, a
    part beneath) stays out.

    Parameters
    ----------
    chosen : (H, W) bool ndarray
        The grouping the algorithms made.
    labels : (H, W) int ndarray
        The labels it was made of (0: edges).
    heights : (H, W) ndarray
        Heights in mm, NaN where there is nothing to group.
    min_label_px : int
        Labels smaller than this count as eaten too.
    band_mm : float
        Eaten pixels down to this far below the grouping's median height count as above it.

    Returns
    -------
    (H, W) bool ndarray or None
        The grown grouping, or None where it would add fewer than `min_label_px` pixels.
    """
    if not chosen.any():
        return None
    areas = np.bincount(labels.ravel())
    labelled = (areas[labels] >= min_label_px) & (labels > 0)
    level = float(np.nanmedian(heights[chosen]))
    with np.errstate(invalid="ignore"):
        eaten = np.isfinite(heights) & ~labelled & (heights > level - band_mm)
    pieces, _ = compiled.label(eaten | chosen, connectivity=8)
    touching = np.unique(pieces[chosen])
    grown = in_labels(pieces, touching[touching > 0]) | chosen
    return grown if (grown & ~chosen).sum() >= min_label_px else None


def split_at_necks(mask: np.ndarray, neck_fraction: float, min_piece_px: int,
                   max_piece_px: int | None = None) -> list[np.ndarray]:
    """The pieces `mask` falls into where it narrows to less than `neck_fraction` of its widest.

    Watershed of the distance to the mask's outline, from the cores where that distance exceeds `neck_fraction`
    of its largest (scikit-image's way of parting touching objects): each core grows back over the mask until
    it meets another's, so a neck is cut where it is narrowest. A part's own outline seldom narrows so (a
    bracket's leg, a plate, a channel's web); two parts that touch at one height along a short stretch do.

    Parameters
    ----------
    mask : (H, W) bool ndarray
    neck_fraction : float
        In (0, 1).
    min_piece_px : int
        Pieces smaller than this are left out (the mask's corners, a neighbour's sliver)...
    max_piece_px : int, optional
        ...and so are pieces larger than this (no part covers as much).

    Returns
    -------
    list of (H, W) bool ndarray
        The pieces, in the order of their cores (raster order); empty where the mask falls into fewer than two
        pieces as large as `min_piece_px`.
    """
    from skimage.segmentation import watershed

    if not mask.any():
        return []
    window = compiled.bounding_window(mask, 1)
    local = mask[window]
    distance = ndimage.distance_transform_edt(local)
    cores, count = compiled.label(distance > neck_fraction * distance.max(), connectivity=8)
    if count < 2:
        return []
    parted = watershed(-distance, cores, mask=local)
    areas = np.bincount(parted.ravel(), minlength=count + 1)
    large = areas >= min_piece_px
    large[0] = False                                    # the window round the mask
    if large.sum() < 2:
        return []
    kept = large if max_piece_px is None else large & (areas <= max_piece_px)
    pieces = []
    for label in np.flatnonzero(kept):
        piece = np.zeros(mask.shape, bool)
        piece[window] = parted == label
        pieces.append(piece)
    return pieces


def beyond_window(labels: np.ndarray, window: tuple[slice, slice], shape: tuple[int, int]) -> np.ndarray:
    """Labels of the crop window that run on beyond it (they touch a side of the window inside the scan).

    The window reaches a part's diameter from the highest point on every side, so the
    topmost part lies wholly inside it: a label that runs on past the window belongs to
    something larger, such as the floor between the parts of a sparse pile.
    """
    rows, cols = window
    sides = []
    if rows.start > 0:
        sides.append(labels[0])
    if rows.stop < shape[0]:
        sides.append(labels[-1])
    if cols.start > 0:
        sides.append(labels[:, 0])
    if cols.stop < shape[1]:
        sides.append(labels[:, -1])
    touching = np.unique(np.concatenate(sides)) if sides else np.zeros(0, labels.dtype)
    return touching[touching > 0]


def floor_labels(labels: np.ndarray, heights: np.ndarray, floor_mm: float) -> np.ndarray:
    """Labels whose mean height lies below `floor_mm` (the floor and its clearance): floor, no part's.

    Parts that wall a patch of the floor in make it a label of a part's size, cut off from
    the rest of the floor; a bracket standing on its legs' edges by the bin's wall is such
    a wall, 2 mm thick, and its edges, dilated, leave it in fragments: algorithm 2 took the
    floor for the master and grouped them to it, a segment 90 % floor that no pose explained
    (development bracket seq03-0007 of seeds 2300000, fresh seq00-0007 of 2800000: the last
    bracket of a sequence, no pick).
    """
    measured = np.isfinite(heights)
    sums = np.bincount(labels.ravel(), weights=np.where(measured, heights, 0.0).ravel())
    counts = np.bincount(labels.ravel(), weights=measured.ravel())
    with np.errstate(invalid="ignore", divide="ignore"):   # (a label absent, or of missing pixels only: NaN)
        low = np.flatnonzero(sums / counts < floor_mm)
    return low[low > 0]


# How far `reclaim_edges` grows a mask back over its outline: the pixel an edge is, and the one its dilation takes.
RECLAIM_PX = 2


def reclaim_edges(mask: np.ndarray, heights: np.ndarray, jump_mm: float, pixels: int = RECLAIM_PX) -> np.ndarray:
    """Grow `mask` back over the pixels that edge dilation took from it.

    A pixel joins when it is valid and within `jump_mm` of a neighbour already in the
    mask, for `pixels` rounds: the part's outline comes back, neighbours beyond a real
    edge stay out.
    """
    grown = mask.copy()
    rows_n, cols_n = heights.shape
    for _ in range(pixels):
        front = compiled.dilate(grown, shape="square") & ~grown & np.isfinite(heights)
        rows, cols = np.nonzero(front)
        if rows.size == 0:
            break
        # each front pixel's 8 neighbours as np.roll reaches them: across the image's sides, round to the other side
        r = (rows[None] - _NEIGHBOURS[:, :1]) % rows_n
        c = (cols[None] - _NEIGHBOURS[:, 1:]) % cols_n
        with np.errstate(invalid="ignore"):
            close = (grown[r, c] & (np.abs(heights[rows, cols][None] - heights[r, c]) <= jump_mm)).any(axis=0)
        grown[rows[close], cols[close]] = True
    return grown


# (row, col) offsets of the 8 neighbours
_NEIGHBOURS = np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)])


def segment_topmost(heights: np.ndarray, calibration: Calibration, config: SegmentConfig,
                    exclude: np.ndarray | None = None, max_spike_px: int = 100,
                    centred: Collection[tuple[int, int]] = (), floor_mm: float | None = None) -> Candidate | None:
    """The topmost part's pixels, following the thesis's two algorithms.

    Parameters
    ----------
    heights : (H, W) ndarray
        Heights in mm with spikes removed (NaN for missing).
    calibration : Calibration
    config : SegmentConfig
    exclude : (H, W) bool ndarray, optional
        Pixels not to consider (outside the region of interest, the bin rim, parts already found).
    max_spike_px : int
        The virtual plane's N, for the true top.
    centred : collection of (int, int)
        The pixels earlier windows were centred on (`Candidate.peak`): a highest pixel that
        is no surface's gets one window; after that, the window is centred on the highest
        point of a surface (`surface_peak`).
    floor_mm : float, optional
        What lies lower is the floor (its height and a clearance): algorithm 2 takes no label
        of it (`floor_labels`), and where neither algorithm makes a part of the top, what lies
        at the peak is handed on without it. A part whose face slopes down to the floor
        without a jump is of one surface with it: the last bracket of a sequence, lying by
        the bin's wall, its leg running down to the floor, was handed on with the floor round
        it (17 344 px, three quarters of them within the floor's clearance), matched by no
        template and refused; nothing else was left (development bracket seq04-0007 of
        seeds 2700000: no pick).

    Returns
    -------
    Candidate or None
        None if nothing is left to segment.
    """
    usable = np.where(exclude, np.nan, heights) if exclude is not None else heights
    if np.isfinite(usable).sum() <= max_spike_px:
        return None
    top = lower_virtual_plane(usable, max_spike_px, calibration.z_scale_mm)
    keep = cut_below(usable, top, config.cut_depth_mm)
    peak = np.unravel_index(np.nanargmax(np.where(keep, usable, -np.inf)), usable.shape)
    window, local, labels, fine = _window_at(peak, usable, keep, config, calibration)
    if peak in centred and not _on_surface(peak, window, local, labels, fine, config):
        # an edge or a fragment whose window gave a candidate already: centre on a surface
        peak = surface_peak(usable, keep, config)
        window, local, labels, fine = _window_at(peak, usable, keep, config, calibration)
    # a peak whose window gave a candidate already, of another part across the window: its own part now, or none
    near = _near_peak(peak, window) if peak in centred else None
    cut = top - config.cut_depth_mm

    one = algorithm_one(labels, local, config)
    fine_all = fine.copy()
    fine[in_labels(fine, beyond_window(fine, window, usable.shape))] = 0
    if floor_mm is not None:
        fine[in_labels(fine, floor_labels(fine, local, floor_mm))] = 0
    used = algorithm_two(fine, local, cut, calibration, config, near)
    joined = in_labels(fine, used) if used else None
    if one is not None:
        chosen, algorithm = labels == one, 1
        # Algorithm 1 may have taken one feature of a part (a head) for all of it: algorithm 2's
        # grouping around it is kept as an alternative when it adds to it.
        alternative = chosen | joined if joined is not None and (joined & ~chosen).sum() > config.fragment_area_px \
            and (joined & chosen).any() else None
    elif joined is not None:
        chosen, algorithm = joined, 2
        alternative = fine == used[0] if len(used) > 1 else None
    else:  # neither algorithm made a part of the top: hand on what lies there, to be judged or set aside
        local_peak = (peak[0] - window[0].start, peak[1] - window[1].start)
        at_peak = labels[local_peak]
        chosen = labels == at_peak if at_peak else top_at(local, local_peak, config.edge_jump_mm)
        if floor_mm is not None:
            with np.errstate(invalid="ignore"):
                above = chosen & ~(heights[window] < floor_mm)
            if above.any():   # (all of it floor: handed on as it is)
                chosen = above
        algorithm, alternative = 0, None
    regrouped = regroup(chosen, fine_all, local, config.fragment_area_px, config.regroup_band())
    mask = _in_scan(chosen, local, window, usable.shape, config)

    def split() -> tuple[np.ndarray, ...]:
        pieces = split_at_necks(mask, config.neck_fraction, config.min_area_px, config.max_area_px)
        return tuple(sorted(pieces, key=lambda piece: -np.nanmax(np.where(piece, usable, -np.inf))))  # highest first

    return Candidate(mask, algorithm, float(top), window, (int(peak[0]), int(peak[1])),
                     alternative=None if alternative is None
                     else _in_scan(alternative, local, window, usable.shape, config),
                     regrouped=None if regrouped is None else _in_scan(regrouped, local, window, usable.shape, config),
                     split=split)


def _window_at(peak: tuple[int, int], usable: np.ndarray, keep: np.ndarray, config: SegmentConfig,
               calibration: Calibration) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray, np.ndarray]:
    """The crop window round `peak`, its kept heights, and its labels at algorithm 1's and algorithm 2's edges."""
    window = crop_window(usable.shape, peak, config.window_half_mm, calibration)
    local = np.where(keep[window], usable[window], np.nan)
    return (window, local, label_regions(local, np.isfinite(local), config.edge_jump_mm),
            label_regions(local, np.isfinite(local), config.fine_edge_jump_mm))


def surface_labels(labels: np.ndarray, fine: np.ndarray, config: SegmentConfig) -> np.ndarray:
    """(H, W) bool: the pixels of labels either algorithm can take: of algorithm 1 (`labels`) of at least
    `min_area_px`, or of algorithm 2 (`fine`) of at least `fragment_area_px`."""
    coarse_area, fine_area = np.bincount(labels.ravel()), np.bincount(fine.ravel())
    coarse_area[0] = fine_area[0] = 0  # edges belong to no label
    return (coarse_area[labels] >= config.min_area_px) | (fine_area[fine] >= config.fragment_area_px)


def _near_peak(peak: tuple[int, int], window: tuple[slice, slice]) -> tuple[slice, slice]:
    """The window's pixels within `RECLAIM_PX` of `peak` (a scan pixel), as slices of the window."""
    r, c = peak[0] - window[0].start, peak[1] - window[1].start
    return slice(max(0, r - RECLAIM_PX), r + RECLAIM_PX + 1), slice(max(0, c - RECLAIM_PX), c + RECLAIM_PX + 1)


def _on_surface(peak: tuple[int, int], window: tuple[slice, slice], local: np.ndarray, labels: np.ndarray,
                fine: np.ndarray, config: SegmentConfig) -> bool:
    """Whether the window's peak is a surface's pixel or of its outline: a pixel of `surface_labels` within the
    `RECLAIM_PX` pixels `reclaim_edges` gives back, no lower than a fine edge step for each."""
    r, c = peak[0] - window[0].start, peak[1] - window[1].start
    near = _near_peak(peak, window)
    with np.errstate(invalid="ignore"):
        close = local[near] >= local[r, c] - RECLAIM_PX * config.fine_edge_jump_mm
    return bool((surface_labels(labels, fine, config)[near] & close).any())


def surface_peak(heights: np.ndarray, keep: np.ndarray, config: SegmentConfig) -> tuple[int, int]:
    """The highest kept pixel of a surface either algorithm can take (a label of algorithm 1 of at least
    `min_area_px`, or of algorithm 2 of at least `fragment_area_px`); the highest kept pixel if there is none.

    The thesis centres the window on the highest point. Where that is a depth edge or a
    fragment, the top of a part lying under others, neither algorithm takes it: algorithm
    2 makes its part of other labels in the window, and every next window is centred on
    it again (development channel rim-0003 of seeds 900000: six candidates in one window
    centred on one edge pixel, two of them patches of the floor enclosed by parts, and
    the two free channels beside it never segmented, the higher one cut by the window's
    edge). Centred on the highest surface at once, though, a window can miss a part whose
    top is steep and whose labels algorithm 2 joins round that pixel (development bracket
    crowded-0008 and channel standing-0009 of seeds 900000: right, then no pick), so
    `segment_topmost` calls this only where such a pixel had its window already, and is
    not on a surface of its window (`_on_surface`). Labelling the whole scan costs 2 ms.
    """
    kept = np.where(keep, heights, np.nan)
    surface = surface_labels(label_regions(kept, keep, config.edge_jump_mm),
                             label_regions(kept, keep, config.fine_edge_jump_mm), config)
    chosen = surface if surface.any() else keep
    return np.unravel_index(np.argmax(np.where(chosen, kept, -np.inf)), heights.shape)


def _in_scan(chosen: np.ndarray, local: np.ndarray, window, shape, config: SegmentConfig) -> np.ndarray:
    """A mask of the crop window as a mask of the whole scan, its outline reclaimed from the edges."""
    mask = np.zeros(shape, bool)
    mask[window] = reclaim_edges(chosen, local, config.fine_edge_jump_mm)
    return mask


def _wider_than(bbox: tuple[int, int, int, int], coords, calibration: Calibration, limit_mm: float) -> bool:
    """Whether a label's largest extent (its Feret diameter) exceeds `limit_mm`.

    The bounding box's diagonal bounds the Feret diameter from above and decides most
    labels without a convex hull (`coords`, a callable giving the label's (N, 2) pixels,
    is called only when it does not); it alone would be up to 1.4 times a compact part's
    diameter when the part is turned 45 degrees.
    """
    return _bbox_diagonal_mm(bbox, calibration) > limit_mm and _extent_mm(bbox, coords(), calibration) > limit_mm


def _extent_mm(bbox: tuple[int, int, int, int], coords: np.ndarray, calibration: Calibration) -> float:
    """A label's largest extent in mm (its Feret diameter), which no part seen from above has larger than its
    diameter."""
    diagonal = _bbox_diagonal_mm(bbox, calibration)
    points = coords * np.array([calibration.y_pitch_mm, calibration.x_pitch_mm])
    if len(points) < 3:
        return diagonal
    from scipy.spatial import ConvexHull, QhullError

    try:
        corners = points[ConvexHull(points).vertices]
    except QhullError:  # all in a line
        return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    pairwise = np.linalg.norm(corners[:, None] - corners[None], axis=-1)
    return float(pairwise.max())


def _bbox_diagonal_mm(bbox: tuple[int, int, int, int], calibration: Calibration) -> float:
    """Diagonal in mm of a (min_row, min_col, max_row, max_col) bounding box."""
    r0, c0, r1, c1 = bbox
    return math.hypot((r1 - r0) * calibration.y_pitch_mm, (c1 - c0) * calibration.x_pitch_mm)


__all__ = ["Candidate", "Regions", "SegmentConfig", "algorithm_one", "algorithm_two", "beyond_window", "bridge",
           "continuous_components", "crop_window", "cut_below", "depth_edges", "label_regions", "oversized_tops",
           "regroup", "segment_topmost", "split_at_necks", "surface_labels", "surface_peak", "top_at", "wide_surfaces"]
