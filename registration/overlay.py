"""Pictures of what `locate` found: the height map, the segmented candidates, the posed models, the picks.

One look should tell which part was picked and how sure binpick is: the best pick's refined outline
is bold, its rough (NCC) pose thin and dashed, its pick point a target mark with the approach, and a
tag beside it gives its rank and confidence in the colour of its confidence level. Each pick is
drawn by `draw_pick`, so whatever a pick carries (a grasp, a gripper's footprint) is drawn with it.
The look is `scanner.style`'s, as in `binpick show`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scanner import style
from scanner.calibration import Calibration
from scanner.scan import Scan
from scanner.show import (draw_confidence_tag, draw_heights, draw_outline, draw_pick_mark, finish_picture,
                          height_range, missing_handle, save_figure, scan_figure)

from .locate import LocateResult, Locator
from .pose import PoseEstimate
from .verify import PosedModel

LABEL_REFINED = "refined pose (ICP), best pick"
LABEL_OTHER = "refined pose, further picks"
LABEL_ROUGH = "rough pose (NCC) of the best pick"
LABEL_CANDIDATE = "segmented candidate"
LABEL_REJECTED = "rejected by the depth check"
PARTS_TOP_MARGIN_MM = 1.0


def save_overlay(scan: Scan, result: LocateResult, locator: Locator, path: str | Path,
                 title: str | None = None) -> Path:
    """Write a PNG of a scan's result: heights, candidates, rejected hypotheses and every pick, best first.

    Parameters
    ----------
    scan : Scan
    result : LocateResult
        What `Locator.locate` returned for `scan`.
    locator : Locator
        For the posed model's footprint at the rough pose.
    path : str or Path
        PNG to write (through `scanner.files.atomic_output`).
    title : str, optional
        Default: the scan's file name.
    """
    return save_figure(overlay_figure(scan, result, locator.model, title), path)


def overlay_figure(scan: Scan, result: LocateResult, model: PosedModel, title: str | None = None):
    """The overlay as a matplotlib figure (see `save_overlay`)."""
    calibration = scan.calibration
    fig, ax = scan_figure(scan.heights.shape, calibration)
    image = draw_heights(ax, scan.heights, calibration, vmax=parts_top(scan, result))
    handles: dict = {}
    draw_candidates(ax, result, calibration, handles)
    draw_picks(ax, result.picks, model, calibration, handles)
    missing = ~np.isfinite(scan.heights)
    if missing.any():
        label, handle = missing_handle(missing.mean())
        handles[label] = handle
    finish_picture(fig, ax, image, handles, title or scan_name(scan), summary_line(result))
    return fig


def scan_name(scan: Scan) -> str:
    """The scan's file name, without its folder."""
    return Path(str(scan.source)).name


def parts_top(scan: Scan, result: LocateResult) -> float | None:
    """Top of the colour scale: the highest segmented part where it is below the scan's own top (a bin's
    rim above the parts then saturates, and the parts keep the whole colour map); None for the default."""
    tops = [c.top_mm for c in result.candidates] + [p.pick_point_mm[2] for p in result.picks]
    if not tops:
        return None
    low, high = height_range(scan.heights)
    top = max(tops) + PARTS_TOP_MARGIN_MM
    return top if low < top < high else None


def summary_line(result: LocateResult) -> str:
    """The subtitle: where the best pick is and how sure binpick is, or why there is none."""
    if not result.picks:
        rejected = len(result.rejected)
        return "nothing to pick" + (f" ({rejected} candidate{'s' * (rejected != 1)} rejected by the depth check)"
                                    if rejected else "")
    best = result.picks[0]
    level = style.confidence_level(best.confidence)
    more = len(result.picks) - 1
    return (f"best pick at ({', '.join(f'{v:.1f}' for v in best.pick_point_mm)}) mm, "
            f"confidence {best.confidence:.0%} ({level.word})" + (f"; {more} further pick{'s' * (more != 1)}"
                                                                  if more else ""))


def draw_candidates(ax, result: LocateResult, calibration: Calibration, handles: dict) -> None:
    """Every segmented candidate, thin and dotted, and the hypotheses the depth check rejected, dashed grey."""
    for candidate in result.candidates:
        handle = draw_outline(ax, candidate.mask, calibration, style.CANDIDATE)
        if handle is not None:
            handles.setdefault(LABEL_CANDIDATE, handle)
    for estimate in result.rejected:
        if estimate.footprint is not None:
            handle = draw_outline(ax, estimate.footprint, calibration, style.REJECTED)
            if handle is not None:
                handles.setdefault(LABEL_REJECTED, handle)


def draw_picks(ax, picks: list[PoseEstimate], model: PosedModel, calibration: Calibration, handles: dict) -> None:
    """Each pick in turn, the best last so that it lies on top."""
    for rank in range(len(picks), 0, -1):
        draw_pick(ax, picks[rank - 1], rank, model, calibration, handles)


def draw_pick(ax, pick: PoseEstimate, rank: int, model: PosedModel, calibration: Calibration,
              handles: dict) -> None:
    """One pick: its refined outline (bold for the best), the rough one (the best only), its pick point
    with the approach, and a tag with its rank and confidence.

    Whatever else a pick carries is drawn here too, per pick (a gripper's footprint:
    ``draw_grasp(ax, grasp, calibration)``).
    """
    best = rank == 1
    footprint = pick.footprint if pick.footprint is not None else np.isfinite(model.heights(pick.pose, calibration))
    handle = draw_outline(ax, footprint, calibration, style.REFINED if best else style.REFINED_OTHER)
    if handle is not None:
        handles[LABEL_REFINED if best else LABEL_OTHER] = handle
    if best:  # thin, over the bold refined outline: where they differ is what ICP moved
        rough = np.isfinite(model.heights(pick.rough_pose, calibration))
        handle = draw_outline(ax, rough, calibration, style.ROUGH)
        if handle is not None:
            handles[LABEL_ROUGH] = handle
    from .grasp import Grasp, draw_grasp

    if isinstance(getattr(pick, "grasp", None), Grasp):  # the gripper's footprint and approach at the pick
        draw_grasp(ax, pick.grasp, calibration)
    grasp = pick_grasp(pick)
    xy = grasp_point(grasp, pick)
    label, handle = draw_pick_mark(ax, xy, grasp_approach(grasp))
    if best:
        handles[label] = handle
    draw_confidence_tag(ax, xy, rank, pick.confidence)


def pick_grasp(pick) -> dict | None:
    """The pick's grasp (DESIGN.md's ``grasp``: tool_pose, approach, ...) as a dict, or None."""
    grasp = getattr(pick, "grasp", None)
    if grasp is None:
        return None
    return grasp if isinstance(grasp, dict) else getattr(grasp, "to_dict", lambda: vars(grasp))()


def grasp_point(grasp: dict | None, pick: PoseEstimate) -> tuple[float, float]:
    """Where the tool meets the part, in the scanner's x, y: the grasp's tool origin, else the pick point."""
    if grasp is not None and grasp.get("tool_pose") is not None:
        tool = np.asarray(grasp["tool_pose"], dtype=float)
        return float(tool[0, 3]), float(tool[1, 3])
    x, y, _ = pick.pick_point_mm
    return float(x), float(y)


def grasp_approach(grasp: dict | None) -> np.ndarray | None:
    """The grasp's approach vector, or None (straight down)."""
    if grasp is None or grasp.get("approach") is None:
        return None
    return np.asarray(grasp["approach"], dtype=float)
