"""Pictures of what `locate` found: the height map, the segmented candidate, the posed models."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scanner.scan import Scan
from scanner.show import Outline, save_height_picture

from .locate import LocateResult, Locator


def save_overlay(scan: Scan, result: LocateResult, locator: Locator, path: str | Path,
                 title: str | None = None) -> Path:
    """Write a PNG: heights in false colour, each candidate outlined, the refined model of each pick
    (numbered, best first), the rough model of the best, and rejected hypotheses in grey."""
    outlines = [Outline(c.mask, "red", "segmented candidate") for c in result.candidates]
    for estimate in result.rejected:
        outlines.append(Outline(estimate.footprint, "gray", "rejected by the depth check"))
    points = []
    for rank, pick in enumerate(result.picks, start=1):
        if rank == 1:
            rough = np.isfinite(locator.model.heights(pick.rough_pose, scan.calibration))
            outlines.append(Outline(rough, "yellow", "rough pose (NCC)"))
        outlines.append(Outline(pick.footprint, "white", "refined pose (ICP)", text=str(rank)))
        if pick.grasp is not None:  # the gripper's footprint and approach at the pick (issue 12)
            from .grasp import grasp_outline
            outlines.append(grasp_outline(pick.grasp, scan.calibration))
        r = pick.pose[1, 3] / scan.calibration.y_pitch_mm
        c = pick.pose[0, 3] / scan.calibration.x_pitch_mm
        points.append((r, c, "black", "pick point"))
    if title is None:
        best = result.picks[0] if result.picks else None
        title = (f"{scan.source}: " + (f"pick at {np.round(best.pick_point_mm, 1).tolist()} mm, "
                                       f"confidence {best.confidence:.2f}" if best else "nothing to pick"))
    return save_height_picture(scan.heights, scan.calibration, path, outlines, title, points)
