"""Depth-consistency check of a posed model against the scan (the depth and cover errors of Park et al.).

The model is raycast at its pose onto the scan's pixel grid. On each pixel of its
footprint the scan either

- agrees: within `agree_mm` of the model's surface;
- lies above it: something lies on the part there (it is covered, not free to pick);
- lies below it: the scanner saw through where the model claims to be, so the
  pose is wrong there (free-space violation);
- is missing where the scanner could not have seen the model anyway (the camera's
  line of sight passes under the model itself or the scanned surface, or the face
  is too steep to return light): that says nothing;
- is missing where the scanner should have seen the model: evidence against it.

Around the footprint, a scan that carries on at the model's own height means the
outline is not a part's edge (a flat template laid on the floor or on a rim).

The confidence of a pick is the fraction of the judged pixels that agree; a
hypothesis below `min_confidence`, covered by more than `max_covered`, seen through
over more than `max_violated`, reaching below the floor, or whose outline the scan
carries on over more than `max_continued`, is not returned as a pick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from scanner import compiled
from scanner.calibration import Calibration
from scanner.scan import grid_normals
from scanner.shadows import Camera

# Rays start this far above the posed model.
RAY_MARGIN_MM = 5.0


@dataclass(frozen=True)
class VerifyConfig:
    """Settings of the depth-consistency check.

    Attributes
    ----------
    agree_mm : float
        Scan and model agree within this.
    min_confidence : float
        Least fraction of agreeing pixels for a pick.
    max_covered : float
        Most fraction of the footprint something may lie on for a pick.
    max_doubt : float
        A pick covered, or shadowed by something higher close by, over more than this
        fraction is doubtful: kept, but after picks that are not. On the 400 development
        piles every pick of a bolt something lay on was over 1.5 %, and so was a fifth
        of the picks of free bolts: doubt costs a look further down, not a pick.
    min_measured : float
        Least fraction of the footprint the scan must show, for any verdict.
    edge_px : int
        Footprint pixels this close to its outline are not judged (sub-pixel misplacement).
    sure_confidence : float
        A pick this confident ends the search among hypotheses.
    steep_deg : float
        Model faces steeper than this may drop out of the scan; missing data there says nothing.
    ring_px : int
        Width of the ring around the footprint where the outline is checked...
    ring_gap_px : int
        ...this far out from the footprint: closer in, an outline a pixel or two off
        (the bolt's head turned a few degrees) would look carried on.
    max_continued : float
        Most fraction of the measured ring that may carry on at the model's height (of
        the whole ring, measured or not, for a pose agreed with at `sure_confidence`)...
    min_ring_measured : float
        ...once at least this fraction of the ring is measured (around a standing part
        the scanner sees little but shadow, and a few pixels say nothing).
    overhang_px : int
        A surface higher than the part just outside its outline may reach this far in
        over it unseen: missing footprint pixels there count as shadowed.
    max_violated : float
        Most fraction of the judged pixels where the scan may lie below the model (the
        scanner saw through where the model claims to be). On the 175 development piles
        of the bolt every right pick was below 1.7 %; a channel turned upside down, its
        walls where the scan shows its floor, was 12.6 %.
    floor_tolerance_mm : float
        No part reaches deeper than this below the floor (the lowest surface the scan
        shows, or the bin's floor): a pose that does (a bracket's leg put pointing down
        where the scan cannot see it) is refused.
    differ_mm : float
        Two poses differ at a pixel where their heights do by more than this, or only one
        of them is there (`compare_poses`): a pose a pixel off another differs from it by
        less on most of its faces, and the scan cannot agree with both where they differ.
    """

    agree_mm: float = 0.5
    min_confidence: float = 0.8
    sure_confidence: float = 0.97
    max_covered: float = 0.03
    max_doubt: float = 0.01
    min_measured: float = 0.3
    edge_px: int = 1
    steep_deg: float = 65.0
    ring_px: int = 2
    ring_gap_px: int = 2
    max_continued: float = 0.25
    min_ring_measured: float = 0.2
    overhang_px: int = 4
    floor_tolerance_mm: float = 1.0
    max_violated: float = 0.05
    differ_mm: float = 2.0


@dataclass
class Verdict:
    """How a posed model agrees with the scan.

    Attributes
    ----------
    confidence : float
        Agreeing pixels over judged pixels (measured, or missing where they should not be).
    covered : float
        Pixels where something lies above the part, over judged pixels.
    violated : float
        Pixels where the scan lies below the part, over judged pixels.
    unexplained : float
        Pixels missing where the scanner should have seen the part, over judged pixels.
    continued : float
        Measured ring pixels around the footprint at the model's height, over measured ring pixels.
    measured : float
        Measured footprint pixels over all footprint pixels.
    footprint : (H, W) bool ndarray
        Where the posed model is seen from above.
    model_heights : (H, W) ndarray
        The model's heights there (NaN elsewhere).
    accepted : bool
    shadowed : float
        Footprint pixels missing in the shadow of other surfaces (something higher
        close by, perhaps lying on the part), over all judged pixels.
    sunk_mm : float
        How far the posed model reaches below the floor (0 if it does not, or no floor was given).
    agree : (H, W) bool ndarray
        The judged pixels where scan and model agree.
    overhung : float
        Outline pixels (those `edge_px` leaves unjudged) where a higher surface beside the
        part reaches over it in the scan (`overhung_outline`), over all judged pixels: it
        may lie on the part's edge.
    """

    confidence: float
    covered: float
    violated: float
    unexplained: float
    continued: float
    measured: float
    footprint: np.ndarray
    model_heights: np.ndarray
    accepted: bool
    shadowed: float = 0.0
    sunk_mm: float = 0.0
    agree: np.ndarray | None = None
    overhung: float = 0.0


class PosedModel:
    """Raycasts a part's mesh at any pose onto a scan's pixel grid.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The part in its model frame.
    """

    def __init__(self, mesh):
        from scanner.ivc3d import raycasting_scene

        self.scene = raycasting_scene([mesh])
        self.vertices = np.asarray(mesh.vertices, dtype=float)
        self.radius_mm = float(np.linalg.norm(mesh.vertices, axis=1).max())

    def lowest_mm(self, pose: np.ndarray) -> float:
        """Height of the model's lowest point at `pose`."""
        return float((self.vertices @ pose[2, :3] + pose[2, 3]).min())

    def heights(self, pose: np.ndarray, calibration: Calibration) -> np.ndarray:
        """(H, W) heights of the model at `pose` seen from straight above; NaN off the model."""
        import open3d as o3d

        heights = np.full(calibration.shape, np.nan)
        window = self.hit_window(pose, calibration)
        rows, cols = window
        # the window's pixel coordinates only (as `scanner.scan.pixel_coordinates` gives them for the whole image)
        x, y = np.meshgrid(np.arange(cols.start, cols.stop) * calibration.x_pitch_mm,
                           np.arange(rows.start, rows.stop) * calibration.y_pitch_mm)
        if x.size == 0:
            return heights
        start = pose[2, 3] + self.radius_mm + RAY_MARGIN_MM
        inverse = np.linalg.inv(pose)
        origins = np.stack([x.ravel(), y.ravel(), np.full(x.size, start)], axis=1) @ inverse[:3, :3].T + inverse[:3, 3]
        directions = np.broadcast_to(-inverse[:3, 2], origins.shape)
        rays = np.hstack([origins, directions]).astype(np.float32)
        t_hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(x.shape)
        heights[window] = np.where(np.isfinite(t_hit), start - t_hit, np.nan)
        return heights

    def hit_window(self, pose: np.ndarray, calibration: Calibration) -> tuple[slice, slice]:
        """The pixels a vertical ray may meet the model on at `pose`: those over its vertices' extent (the mesh
        lies within their hull), within `window`; a part lying long and thin fills a fraction of its circle's."""
        def narrowed(limits: slice, coordinates_mm: np.ndarray, pitch_mm: float) -> slice:
            low, high = coordinates_mm.min() / pitch_mm, coordinates_mm.max() / pitch_mm
            return slice(max(limits.start, int(np.floor(low))),
                         max(limits.start, min(limits.stop, int(np.ceil(high)) + 1)))

        rows, cols = self.window(pose, calibration)
        return (narrowed(rows, self.vertices @ pose[1, :3] + pose[1, 3], calibration.y_pitch_mm),
                narrowed(cols, self.vertices @ pose[0, :3] + pose[0, 3], calibration.x_pitch_mm))

    def window(self, pose: np.ndarray, calibration: Calibration) -> tuple[slice, slice]:
        """The pixels the model can cover at `pose`: its bounding circle, clipped to the image."""
        cx, cy = pose[0, 3] / calibration.x_pitch_mm, pose[1, 3] / calibration.y_pitch_mm
        rx, ry = self.radius_mm / calibration.x_pitch_mm + 1, self.radius_mm / calibration.y_pitch_mm + 1
        rows, cols = calibration.shape
        return (slice(int(max(0, np.floor(cy - ry))), int(min(rows, np.ceil(cy + ry) + 1))),
                slice(int(max(0, np.floor(cx - rx))), int(min(cols, np.ceil(cx + rx) + 1))))


def verify_pose(heights: np.ndarray, model: PosedModel, pose: np.ndarray, calibration: Calibration,
                config: VerifyConfig, camera: Camera | None = None, floor_mm: float | None = None) -> Verdict:
    """Compare the scan with the model raycast at `pose` (see the module's description).

    Parameters
    ----------
    heights : (H, W) ndarray
        Scan heights in mm (NaN: missing).
    model : PosedModel
    pose : (4, 4) ndarray
    calibration : Calibration
    config : VerifyConfig
    camera : Camera, optional
        The scanner's triangulation geometry, to tell shadows from missing surface;
        without it every missing pixel is taken for a shadow.
    floor_mm : float, optional
        The floor the parts lie on; a model reaching below it is refused.
    """
    model_heights = model.heights(pose, calibration)
    footprint_all = np.isfinite(model_heights)
    # Every test below looks no farther from the footprint than `judged_margin_px`: it runs on that crop
    # (the lines of sight to the camera, which reach farther, are followed on the whole scan).
    crop = grown_window(model.window(pose, calibration), judged_margin_px(config), heights.shape)
    scan, model_local, footprint = heights[crop], model_heights[crop], footprint_all[crop]
    judged = compiled.erode(footprint, config.edge_px) if config.edge_px else footprint
    scanned = np.isfinite(scan)
    measured = judged & scanned
    difference = scan[measured] - model_local[measured]
    agreeing = np.zeros(heights.shape, bool)
    agreeing[crop][measured] = np.abs(difference) <= config.agree_mm
    agree = int(agreeing.sum())
    above = int((difference > config.agree_mm).sum())
    below = int((difference < -config.agree_mm).sum())
    edge = edge_heights(model_local) if footprint.any() else None
    beside = beside_higher(scan, model_local, footprint, config, edge)
    overhung = int(overhung_outline(scan, model_local, footprint, judged, beside, config).sum())
    unexplained = shadowed = 0
    if camera is not None:
        unseen = expected_missing(heights, model_heights, calibration, config, camera)[crop]
        unexplained = int((judged & ~scanned & ~unseen).sum())
        # missing because something else, higher, stands in the camera's way or beside the outline:
        # it may lie on the part
        others = np.where(footprint_all, np.nan, heights)
        by_others = camera.hidden(model_heights, others, calibration, margin_mm=config.agree_mm)[crop]
        shadowed = int((judged & ~scanned & (by_others | beside)).sum())
    n = max(agree + above + below + unexplained, 1)
    continued = outline_continued(scan, model_local, footprint, config, edge)
    measured_fraction = float(measured.sum()) / max(int(judged.sum()), 1)
    confidence, covered = agree / n, above / n
    sunk = max(0.0, floor_mm - model.lowest_mm(pose)) if floor_mm is not None else 0.0
    # a ring mostly missing is the shadow and dropouts of an edge: for a pose the scan agrees with surely, the share
    # carried on is of the whole ring, measured or not (`measured_ring_share`)
    carried_on = continued > config.max_continued and not (
        confidence >= config.sure_confidence
        and continued * measured_ring_share(scan, footprint, config) <= config.max_continued)
    accepted = (confidence >= config.min_confidence and covered <= config.max_covered
                and measured_fraction >= config.min_measured and not carried_on
                and below / n <= config.max_violated and sunk <= config.floor_tolerance_mm)
    judged_px = max(int(judged.sum()), 1)
    return Verdict(confidence, covered, below / n, unexplained / n, continued, measured_fraction, footprint_all,
                   model_heights, accepted, shadowed / judged_px, sunk, agreeing, overhung / judged_px)


@dataclass(frozen=True)
class Comparison:
    """What the scan says between two poses of a part, where they differ (`compare_poses`).

    Attributes
    ----------
    pixels : int
        Scanned pixels where the two poses differ.
    first, second : int
        Of those, the pixels that agree with each pose, less those where the scan lies below it.
    """

    pixels: int
    first: int
    second: int


def compare_poses(heights: np.ndarray, first: np.ndarray, second: np.ndarray, config: VerifyConfig) -> Comparison:
    """Weigh two posed models against the scan on the pixels where they differ only.

    A pick and its turnover (a plate upside down, a bracket's long leg at one edge of
    its short leg or the other) mostly share what the scanner sees; judged on the whole
    footprint, a pose a pixel off scores a few percent less than its rival for that
    alone. Here only pixels where the two models lie more than `differ_mm` apart, or
    where one of them is and the other is not, count: each pose gains the pixels that
    agree with it and loses those where the scan lies below it (seen through it). A scan
    above a pose (something may lie on it) or missing counts for neither. Pixels within
    `edge_px` of either outline are left out, as in `verify_pose`.

    Parameters
    ----------
    heights : (H, W) ndarray
        Scan heights in mm (NaN: missing).
    first, second : (H, W) ndarray
        The two models' heights (`PosedModel.heights`, NaN off the model).
    config : VerifyConfig
    """
    either = np.isfinite(first) | np.isfinite(second)
    if not either.any():
        return Comparison(0, 0, 0)
    # only the two footprints count: their bounding box is cropped to (what lies outside it is background for the
    # erosion too)
    crop = compiled.bounding_window(either)
    heights, first, second = heights[crop], first[crop], second[crop]
    present = np.isfinite(first), np.isfinite(second)
    if config.edge_px:
        band = [footprint & ~compiled.erode(footprint, config.edge_px) for footprint in present]
    else:
        band = [np.zeros_like(footprint) for footprint in present]
    with np.errstate(invalid="ignore"):
        same = present[0] & present[1] & (np.abs(first - second) <= config.differ_mm)
        differ = (present[0] | present[1]) & np.isfinite(heights) & ~same & ~band[0] & ~band[1]

        def support(model: np.ndarray) -> int:
            agree = int((differ & (np.abs(heights - model) <= config.agree_mm)).sum())
            return agree - int((differ & (heights < model - config.agree_mm)).sum())

        return Comparison(int(differ.sum()), support(first), support(second))


def judged_margin_px(config: VerifyConfig) -> int:
    """How far from the footprint the depth check looks: the surfaces beside it that may overhang it (and the
    pixels they may hide), the ring around its outline, the judged pixels' edge; one pixel more for the slopes."""
    return max(2 * config.overhang_px, config.ring_gap_px + config.ring_px, config.edge_px) + 1


def grown_window(window: tuple[slice, slice], margin_px: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """`window` grown by `margin_px` on every side, clipped to an image of `shape`."""
    rows, cols = window
    return (slice(max(0, rows.start - margin_px), min(shape[0], rows.stop + margin_px)),
            slice(max(0, cols.start - margin_px), min(shape[1], cols.stop + margin_px)))


def expected_missing(heights: np.ndarray, model_heights: np.ndarray, calibration: Calibration,
                     config: VerifyConfig, camera: Camera) -> np.ndarray:
    """Footprint pixels the scanner could not have measured: hidden from the camera, or seen too obliquely.

    A face returns too little light when it is steep to the laser (vertical) or to the
    camera (along its line of sight), whichever is worse.
    """
    occluders = np.fmax(heights, model_heights)
    hidden = camera.hidden(model_heights, occluders, calibration, margin_mm=config.agree_mm)
    footprint = np.isfinite(model_heights)
    if not footprint.any():
        return hidden
    # the slopes need the footprint and one pixel round it
    crop = compiled.bounding_window(footprint, 1)
    normals = grid_normals(model_heights[crop], calibration)
    grazing = np.minimum(normals[..., 2], normals @ camera.direction) < np.cos(np.radians(config.steep_deg))
    hidden[crop] |= grazing & footprint[crop]
    return hidden


def edge_heights(model_heights: np.ndarray) -> np.ndarray:
    """(H, W): everywhere, the model's height at the nearest pixel of its footprint (its finite pixels)."""
    _, (r, c) = ndimage.distance_transform_edt(~np.isfinite(model_heights), return_indices=True)
    return model_heights[r, c]


def beside_higher(heights: np.ndarray, model_heights: np.ndarray, footprint: np.ndarray,
                  config: VerifyConfig, edge: np.ndarray | None = None) -> np.ndarray:
    """Pixels within `overhang_px` of a surface outside the footprint, as close to it, that stands above the model's edge.

    Something higher that reaches the outline may lie over the part's edge where the
    scan is missing (a bolt leaning on the head of a standing one, in the shadow of its shank).
    `edge` is `edge_heights(model_heights)`, if already at hand.
    """
    if not footprint.any():
        return np.zeros(footprint.shape, bool)
    edge = edge_heights(model_heights) if edge is None else edge
    near = compiled.dilate(footprint, config.overhang_px) & ~footprint & np.isfinite(heights)
    higher = np.zeros(footprint.shape, bool)
    higher[near] = heights[near] > edge[near] + config.agree_mm
    return compiled.dilate(higher, config.overhang_px) if higher.any() else higher


def overhung_outline(heights: np.ndarray, model_heights: np.ndarray, footprint: np.ndarray, judged: np.ndarray,
                     beside: np.ndarray, config: VerifyConfig) -> np.ndarray:
    """Outline pixels the depth check leaves unjudged (`edge_px`) where the scan stands above the model, beside a
    higher surface (`beside`: `beside_higher`): a neighbour that reaches over the part's edge.

    A pose a fraction of a pixel off puts the scan of the floor, or of the part itself, on
    its outline, never a surface above it; only a higher neighbour next to the outline
    can, and then it may lie on the edge (a plate leaning on one that lies flat, its
    lower edge over the flat one's by a pixel: development plate pile-0006 of seeds
    700000, 2.6 % of it covered, none of that seen, picked at 1.00).
    """
    rim = footprint & ~judged & beside & np.isfinite(heights)
    rim[rim] = heights[rim] > model_heights[rim] + config.agree_mm
    return rim


def outline_ring(footprint: np.ndarray, config: VerifyConfig) -> tuple[np.ndarray, np.ndarray]:
    """The pixels `outline_continued` examines (the footprint grown by `ring_gap_px` and `ring_px`), and its ring
    (those beyond the gap)."""
    inside = compiled.dilate(footprint, config.ring_gap_px)
    examined = compiled.dilate(inside, config.ring_px)
    return examined, examined & ~inside


def measured_ring_share(heights: np.ndarray, footprint: np.ndarray, config: VerifyConfig) -> float:
    """Fraction of the ring round the footprint (`outline_ring`) the scan measures.

    `outline_continued` counts over the measured ring alone. Where most of it is missing,
    in the shadow a part's edge casts and the dropouts of its steep faces, a neighbour
    that meets the part at its edge height along one side is most of what is measured:
    a free bracket posed right at 0.98, a quarter of its ring measured and 31 % of that
    on a neighbour's top (8 % of the ring), was refused, and a bracket something lay on was picked
    (development bracket crowded-0001 of seeds 2600000: confidently wrong); and a free
    plate at 0.997 (development plate crowded-0003 of seeds 700000). A pose the scan
    agrees with surely (`VerifyConfig.sure_confidence`) is judged on the carried-on share
    of its whole ring: a flat template laid on the floor or on a rim, the ring's first
    concern, has its ring measured all round.
    """
    if not footprint.any():
        return 1.0
    around = outline_ring(footprint, config)[1]
    return float((around & np.isfinite(heights)).sum()) / max(int(around.sum()), 1)


def outline_continued(heights: np.ndarray, model_heights: np.ndarray, footprint: np.ndarray,
                      config: VerifyConfig, edge: np.ndarray | None = None) -> float:
    """Fraction of the measured ring around the footprint where the scan carries on at the model's edge height
    (`edge`: `edge_heights(model_heights)`, if already at hand).

    The scan carries the part on where a surface at that height joins the footprint through
    pixels at that height; one apart from it, across the floor or a shadow, is a neighbour
    beside it. Brackets standing on their edges, nested one in the other a millimetre or two
    apart, each had its right pose refused for its neighbours' tops (development bracket
    seq00-0005 of seeds 1500000: three free brackets at 1.00, carried on 0.28-0.72, no pick).
    """
    if not footprint.any():
        return 0.0
    examined, around = outline_ring(footprint, config)
    ring = around & np.isfinite(heights)
    if ring.sum() < config.min_ring_measured * max(int(around.sum()), 1):
        return 0.0
    edge = edge_heights(model_heights) if edge is None else edge
    at_edge = np.zeros(footprint.shape, bool)
    at_edge[examined] = np.abs(heights[examined] - edge[examined]) <= config.agree_mm   # (False where NaN)
    labels, n = compiled.label(at_edge | footprint, connectivity=8)
    joined = compiled.in_labels(labels, np.unique(labels[footprint]), n)
    return float((ring & at_edge & joined).sum()) / float(ring.sum())
