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
  wall's thickness measured on the band, is the bin, and what lies outside it is set aside.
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
    thickness_percentile : float
        The wall's thickness is this percentile of the band pixels' depth into the frame.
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
    thickness_percentile: float = 95.0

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
    depth = np.minimum(depth_u, depth_v)
    thickness = float(np.percentile(depth, config.thickness_percentile))
    if thickness > config.max_wall_mm:
        return None
    sides = sum(_side_share(along, depth_side, length, thickness) >= config.side_share
                for along, depth_side, length in ((v[u > 0], depth_u[u > 0], h), (v[u < 0], depth_u[u < 0], h),
                                                  (u[v > 0], depth_v[v > 0], w), (u[v < 0], depth_v[v < 0], w)))
    if sides < config.min_sides:
        return None
    inner = (float(w) - 2 * thickness, float(h) - 2 * thickness)
    return InnerBox((float(cx), float(cy)), inner, float(angle))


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


def rim_exclusion(heights: np.ndarray, aside: np.ndarray, calibration: Calibration, config: RimConfig,
                  bin: Bin | None = None) -> tuple[np.ndarray, InnerBox | None]:
    """Pixels no part is looked for in because they are the bin's: outside a given bin, or outside the
    frame that the highest of the wide tops set aside (`aside`) make.

    Returns
    -------
    exclude : (H, W) bool ndarray
    box : InnerBox or None
        The bin's inside, if a bin was given or found.
    """
    if bin is not None:
        box = InnerBox.of_bin(bin)
    else:
        box = estimate_inner_box(top_layer(heights, aside, config.layer_mm), calibration, config)
    if box is None:
        return np.zeros(heights.shape, bool), None
    return box.outside(heights.shape, calibration, config.margin_mm), box
