"""The bin's walls and rim: never a part.

A bin's rim is the top of four walls: a thin frame around the scene. Seen through the
segmentation it is a long band wider than any part (`segment.oversized_tops` sets
it aside), but shadows and dropouts cut it into pieces, and a piece of it, a corner
above all, can have a part's size and shape: an angle bracket is an L in depth, and so
is the corner of a rim. So the search is kept inside the bin:

- given a bin (``--bin``, `scanner.pile.Bin`, in the scanner frame), every pixel
  outside its inner rectangle is set aside (`outside_bin`);
- otherwise, where the wide tops the segmentation set aside form a frame around the
  scene (`estimate_inner_box`: the smallest rotated rectangle round them is much larger
  than the band itself, and the band is thin), the inside of that frame, less the
  wall's thickness measured on the band, is the bin, and what lies outside it is set aside;
- where parts lie heaped above the rim, the top-down search stops at them and sets
  nothing aside: once a part fails there, the wide surfaces at every height are looked
  at, layer by layer (`frame_in_layers`), and no part is segmented outside the frame
  found (`registration.locate.Locator.look_for_rim`);
- inside the bin, above its floor, nothing is the bin's: what the segmentation set aside
  there as wider than any part's top is parts touching at one height, and is given back
  (`above_the_floor_inside`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scanner.calibration import Calibration
from scanner.pile import Bin
from scanner.scan import pixel_coordinates


@dataclass(frozen=True)
class RimConfig:
    """When wide tops are a bin's rim.

    Attributes
    ----------
    min_span : float
        The frame's rectangle spans at least this fraction of the scene along each side.
    max_fill : float
        The band fills at most this fraction of its rectangle (a frame, not a floor).
    min_sides : int
        The band runs along at least this many of the rectangle's four sides...
    side_share : float
        ...each side counting when band pixels lie along this fraction of its length.
    max_wall_mm : float
        The band is at most this thick (a wall, not a floor): set from the part's size.
    thickness_bins : int
        Each side is looked at in this many places: how thick the wall is there
        (`wall_thickness_mm`), and whether the band runs along it (`side_share`).
    margin_mm : float
        Extra width set aside inside the walls (the rim's rounded inner edge, a pixel of blur).
    layer_mm : float
        The rim is the set-aside surface within this of the highest set-aside pixels.
    """

    max_wall_mm: float
    margin_mm: float
    layer_mm: float = 3.0
    min_span: float = 0.6
    max_fill: float = 0.5
    min_sides: int = 3
    side_share: float = 0.3
    thickness_bins: int = 50

    @classmethod
    def for_part(cls, diameter_mm: float, calibration: Calibration) -> "RimConfig":
        """A wall is thinner than half the part; the margin is a pixel."""
        return cls(max_wall_mm=diameter_mm / 2, margin_mm=max(calibration.x_pitch_mm, calibration.y_pitch_mm))


@dataclass(frozen=True)
class InnerBox:
    """The inside of a bin as a rotated rectangle in the scanner frame (mm).

    Attributes
    ----------
    centre_mm : (float, float)
    size_mm : (float, float)
        Width along the rectangle's first axis and along its second.
    angle_deg : float
        Turn of the first axis from the scanner's x axis.
    """

    centre_mm: tuple[float, float]
    size_mm: tuple[float, float]
    angle_deg: float = 0.0

    @classmethod
    def of_bin(cls, bin: Bin) -> "InnerBox":
        return cls(tuple(bin.centre_mm), tuple(bin.inner_size_mm), 0.0)

    def outside(self, shape: tuple[int, int], calibration: Calibration, margin_mm: float = 0.0) -> np.ndarray:
        """(H, W) bool: pixels outside the box shrunk by `margin_mm` on every side."""
        x, y = pixel_coordinates(shape, calibration)
        u, v = self._local(x, y)
        half_u, half_v = self.size_mm[0] / 2 - margin_mm, self.size_mm[1] / 2 - margin_mm
        return (np.abs(u) > half_u) | (np.abs(v) > half_v)

    def _local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        angle = np.radians(self.angle_deg)
        dx, dy = x - self.centre_mm[0], y - self.centre_mm[1]
        return dx * np.cos(angle) + dy * np.sin(angle), -dx * np.sin(angle) + dy * np.cos(angle)


def outside_bin(shape: tuple[int, int], calibration: Calibration, bin: Bin, margin_mm: float = 0.0) -> np.ndarray:
    """(H, W) bool: pixels outside a given bin's inner rectangle (its walls, its rim, beyond)."""
    return InnerBox.of_bin(bin).outside(shape, calibration, margin_mm)


def estimate_inner_box(band: np.ndarray, calibration: Calibration, config: RimConfig) -> InnerBox | None:
    """The bin whose rim `band` is, or None if the band is no frame round the scene.

    Parameters
    ----------
    band : (H, W) bool ndarray
        Wide tops set aside by the segmentation (`segment.oversized_tops`).
    calibration : Calibration
    config : RimConfig

    Returns
    -------
    InnerBox or None
        The rectangle inside the band's walls.
    """
    import cv2

    if band.sum() < 3:
        return None
    rows, cols = np.nonzero(band)
    points = np.column_stack([cols * calibration.x_pitch_mm, rows * calibration.y_pitch_mm]).astype(np.float32)
    (cx, cy), (w, h), angle = cv2.minAreaRect(points)
    extent = calibration.extent_mm
    spans = sorted([w, h])
    if spans[0] < config.min_span * min(extent) or spans[1] < config.min_span * max(extent):
        return None
    pixel_area = calibration.x_pitch_mm * calibration.y_pitch_mm
    if band.sum() * pixel_area > config.max_fill * w * h:
        return None
    outer = InnerBox((float(cx), float(cy)), (float(w), float(h)), float(angle))
    u, v = outer._local(points[:, 0].astype(float), points[:, 1].astype(float))
    depth_u, depth_v = w / 2 - np.abs(u), h / 2 - np.abs(v)
    sides_of_band = _sides(u, v, depth_u, depth_v, w, h)
    thickness = wall_thickness_mm(sides_of_band, config.thickness_bins)
    if thickness > config.max_wall_mm:
        return None
    sides = sum(_side_share(along, depth_side, length, thickness, config.thickness_bins) >= config.side_share
                for along, depth_side, length in sides_of_band)
    if sides < config.min_sides:
        return None
    inner = (float(w) - 2 * thickness, float(h) - 2 * thickness)
    return InnerBox((float(cx), float(cy)), inner, float(angle))


def _sides(u, v, depth_u, depth_v, w: float, h: float) -> list:
    """The band's pixels by the side of the rectangle they are nearest: (position along it, depth in from it,
    its length) for each of the four."""
    nearer_u = depth_u <= depth_v
    return [(v[on], depth_u[on], h) for on in (nearer_u & (u > 0), nearer_u & (u <= 0))] + \
           [(u[on], depth_v[on], w) for on in (~nearer_u & (v > 0), ~nearer_u & (v <= 0))]


def wall_thickness_mm(sides: list, bins: int) -> float:
    """The wall's thickness: at each of `bins` places along a side, how deep the band reaches in from it; the
    median over the places where it is, the largest of the four sides'.

    A part lying against the wall at the rim's height joins the band there (development
    bracket sequences of seeds 170000: a bracket standing by the wall): a percentile of
    the depths of all the band's pixels read the 4 mm wall as 12 mm, and the bin as 16 mm
    too small. It reaches deeper at a few places only. The wall's inner edge is lost on
    some sides (2.5 mm of a 4 mm wall seen, 3.5 mm on the other side of the same bin): the
    largest side counts.
    """
    thickness = 0.0
    for along, depth, length in sides:
        if len(along) == 0:
            continue
        place = np.clip(((along + length / 2) / length * bins).astype(int), 0, bins - 1)
        reach = np.zeros(bins)
        np.maximum.at(reach, place, depth)
        thickness = max(thickness, float(np.median(reach[np.bincount(place, minlength=bins) > 0])))
    return thickness


def _side_share(along: np.ndarray, depth: np.ndarray, length: float, thickness: float, bins: int = 50) -> float:
    """Fraction of a side's length along which band pixels lie within the wall's thickness of it."""
    on_side = along[depth <= thickness]
    if len(on_side) == 0:
        return 0.0
    counts, _ = np.histogram(on_side, bins=bins, range=(-length / 2, length / 2))
    return float((counts > 0).mean())


def top_layer(heights: np.ndarray, aside: np.ndarray, depth_mm: float, percentile: float = 99.0) -> np.ndarray:
    """The set-aside pixels within `depth_mm` of the highest of them (a rim above an empty floor)."""
    if not aside.any():
        return aside
    top = float(np.percentile(heights[aside & np.isfinite(heights)], percentile)) if np.isfinite(heights[aside]).any() \
        else np.inf
    with np.errstate(invalid="ignore"):
        return aside & (heights > top - depth_mm)


def frame_in_layers(heights: np.ndarray, wide: np.ndarray, calibration: Calibration, config: RimConfig,
                    floor_mm: float) -> InnerBox | None:
    """The bin whose rim is one layer of the wide surfaces `wide` (`segment.wide_surfaces`), or None.

    Layer by layer from the top down (each `layer_mm` deep, as `top_layer` takes them), the
    first whose pixels make a frame round the scene (`estimate_inner_box`) is the rim. The
    floor (within `layer_mm` of `floor_mm`) is never one: seen round a heap in the middle of
    the bin, it can make a frame too.
    """
    with np.errstate(invalid="ignore"):
        remaining = wide & (heights > floor_mm + config.layer_mm)
    while remaining.any():
        layer = top_layer(heights, remaining, config.layer_mm)
        box = estimate_inner_box(layer, calibration, config)
        if box is not None:
            return box
        remaining &= ~layer
    return None


def rim_exclusion(heights: np.ndarray, aside: np.ndarray, calibration: Calibration, config: RimConfig,
                  floor_mm: float, bin: Bin | None = None) -> tuple[np.ndarray, InnerBox | None]:
    """Pixels no part is looked for in because they are the bin's: outside a given bin, or outside the
    frame that the wide tops set aside (`aside`) make: the highest layer of them above the floor
    (`floor_mm`) that makes one (`frame_in_layers`).

    Layer by layer, a rim is found below parts that stand wider than any part's top where they
    touch at one height, which the segmentation set aside above it (two brackets standing on
    their edges, leaning on each other, the last two of a sequence: development bracket
    seq01-0006 of seeds 2500000).

    Returns
    -------
    exclude : (H, W) bool ndarray
    box : InnerBox or None
        The bin's inside, if a bin was given or found.
    """
    box = InnerBox.of_bin(bin) if bin is not None else frame_in_layers(heights, aside, calibration, config, floor_mm)
    if box is None:
        return np.zeros(heights.shape, bool), None
    return box.outside(heights.shape, calibration, config.margin_mm), box


def above_the_floor_inside(heights: np.ndarray, outside: np.ndarray, floor_mm: float,
                           clearance_mm: float) -> np.ndarray:
    """(H, W) bool: pixels inside the bin (not `outside`, as `rim_exclusion` gives it) more than `clearance_mm`
    above the floor: nothing but parts lies there.

    A top wider than any part's is set aside by the segmentation as the bin's
    (`segment.oversized_tops`); inside the bin, above its floor, it is parts that touch at
    one height: two dowels lying in a V, two brackets standing on their edges leaning on
    each other (development seeds 2500000: dowel rim-0008 and seq04-0000, -0001, -0003, -0004, washer
    rim-0000, -0002 and -0005, nut seq00-0002; the last two brackets of bracket seq01-0006,
    no pick, as the floor was set aside after them and nothing was left).
    """
    with np.errstate(invalid="ignore"):
        return ~outside & (heights > floor_mm + clearance_mm)
