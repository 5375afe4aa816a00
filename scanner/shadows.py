"""Where the IVC-3D's camera sits, read off the shadows in a scan.

A laser-triangulation camera looks at the laser line from one side, under the
triangulation angle: tall parts hide the line behind them, which leaves runs of
missing data on the side of each part away from the camera, as long as the part's
height times the tangent of the angle. Along image columns (y, the motion), every
run of missing pixels between two measured ones is such a shadow when its far end is
clearly higher than its near end; the side of the higher end tells the camera's side,
and run length over height step the angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .calibration import Calibration
from .compiled import blocked_along_columns

# Which run length, among the shadows on the camera's side, stands for the angle (see `estimate_camera`).
SHADOW_PERCENTILE = 50
# Fewer shadows than this say too little about the camera.
MIN_SHADOWS = 10


@dataclass(frozen=True)
class Camera:
    """The triangulation geometry: angle between laser and line of sight, and the camera's side.

    Attributes
    ----------
    triangulation_angle_deg : float
    side : int
        +1: the camera sits toward +y of the laser sheet; -1: toward -y.
    """

    triangulation_angle_deg: float = 30.0
    side: int = 1

    @property
    def direction(self) -> np.ndarray:
        """Unit vector from a surface point toward the camera (orthographic)."""
        a = math.radians(self.triangulation_angle_deg)
        return np.array([0.0, self.side * math.sin(a), math.cos(a)])

    def hidden(self, heights: np.ndarray, occluders: np.ndarray, calibration: Calibration,
               margin_mm: float = 0.0) -> np.ndarray:
        """Pixels of `heights` whose line of sight to the camera passes under the `occluders` height field.

        Parameters
        ----------
        heights : (H, W) ndarray
            Surface to test (NaN: nothing to test).
        occluders : (H, W) ndarray
            Surface that can block the view (NaN: nothing there).
        calibration : Calibration
        margin_mm : float
            An occluder must stand this much above the line of sight to block it.

        Returns
        -------
        (H, W) bool ndarray
        """
        hidden = np.zeros(heights.shape, bool)
        tested = np.isfinite(heights)
        rows, cols = np.flatnonzero(tested.any(axis=1)), np.flatnonzero(tested.any(axis=0))
        if rows.size == 0:
            return hidden
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        rise = calibration.y_pitch_mm / math.tan(math.radians(self.triangulation_angle_deg))  # mm per row
        highest = np.fmax.reduce(occluders, axis=None)  # NaN only if nothing can block
        reach = float(highest) - float(np.nanmin(heights[r0:r1, c0:c1])) if not np.isnan(highest) else 0
        steps = int(min(heights.shape[0], max(0, math.ceil(reach / rise))))
        # only the rows of the tested surface and those between it and the camera matter
        lo, hi = (r0, min(heights.shape[0], r1 + steps)) if self.side > 0 else (max(0, r0 - steps), r1)
        field = np.where(np.isfinite(occluders[lo:hi, c0:c1]), occluders[lo:hi, c0:c1], -np.inf)
        z = np.where(tested[lo:hi, c0:c1], heights[lo:hi, c0:c1], np.inf)
        # the camera toward +y looks over the rows below (larger r)
        hidden[lo:hi, c0:c1] = blocked_along_columns(field, z, rise, margin_mm, steps, self.side > 0) \
            & tested[lo:hi, c0:c1]
        return hidden


def estimate_camera(heights: np.ndarray, calibration: Calibration, min_step_mm: float = 3.0,
                    min_run_px: int = 2) -> Camera | None:
    """The camera geometry that best explains the shadows of a scan, or None if it shows too few.

    Parameters
    ----------
    heights : (H, W) ndarray
        Heights in mm, NaN for missing.
    calibration : Calibration
    min_step_mm : float
        Runs whose two ends differ by less than this are not shadows of a part.
    min_run_px : int
        Shorter runs are dropouts, not shadows.
    """
    valid = np.isfinite(heights)
    # runs of missing pixels along each column, bounded by measured pixels at both ends
    step = np.diff(valid.astype(np.int8), axis=0).T  # columns first: the keys below come out sorted
    starts_c, starts_r = np.nonzero(step == -1)      # row r valid, row r + 1 missing
    stops_c, stops_r = np.nonzero(step == 1)         # row r missing, row r + 1 valid
    start_key = starts_c * heights.shape[0] + starts_r
    stop_key = stops_c * heights.shape[0] + stops_r
    # each run ends at the first stop after its start, in the same column
    ends = np.searchsorted(stop_key, start_key)
    inside = ends < len(stop_key)
    start_key, ends = start_key[inside], ends[inside]
    end_key = stop_key[ends]
    same_column = end_key // heights.shape[0] == start_key // heights.shape[0]
    start_key, end_key = start_key[same_column], end_key[same_column]
    column, start_row, stop_row = start_key // heights.shape[0], start_key % heights.shape[0], end_key % heights.shape[0]
    length = stop_row - start_row
    step_mm = heights[stop_row + 1, column] - heights[start_row, column]
    shadow = (length >= min_run_px) & (np.abs(step_mm) >= min_step_mm)
    sides = np.where(step_mm[shadow] > 0, 1, -1)
    rises = length[shadow] * calibration.y_pitch_mm / np.abs(step_mm[shadow])
    if len(sides) < MIN_SHADOWS:
        return None
    side = 1 if (sides > 0).sum() >= (sides < 0).sum() else -1
    # A run can end on a lower part (shorter) or take in the part's own steep wall (longer):
    # the median of the runs on the camera's side stands for the angle.
    tangent = float(np.percentile(rises[sides == side], SHADOW_PERCENTILE))
    return Camera(math.degrees(math.atan(tangent)), side)
