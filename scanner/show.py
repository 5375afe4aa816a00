"""Pictures of scans a person would rather look at than read: false-colour heights.

Missing data is drawn in a flat colour of its own, heights in a perceptual colour map
with a scale bar in mm, axes in mm of the scanner frame. Outlines (ground-truth
instances, a segmented candidate, a posed model) are drawn on top.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .calibration import Calibration
from .files import atomic_output
from .spikes import lower_virtual_plane

MISSING_RGB = (0.85, 0.0, 0.85)  # magenta: no data
COLORMAP = "viridis"


@dataclass
class Outline:
    """A region to outline on a height picture.

    Attributes
    ----------
    mask : (H, W) bool ndarray
    color : str
        Any matplotlib colour.
    label : str or None
        Legend entry; outlines with the same label share one entry.
    text : str or None
        Written at the region's centre.
    """

    mask: np.ndarray
    color: str = "white"
    label: str | None = None
    text: str | None = None


def save_height_picture(heights: np.ndarray, calibration: Calibration, path: str | Path,
                        outlines: list[Outline] = (), title: str | None = None,
                        points_px: list[tuple[float, float, str, str]] = ()) -> Path:
    """Write a false-colour PNG of a height map.

    Parameters
    ----------
    heights : (H, W) ndarray
        Heights in mm, NaN for missing.
    calibration : Calibration
        For the axes in mm.
    path : str or Path
    outlines : list of Outline
    title : str, optional
    points_px : list of (row, col, marker colour, label)
        Points to mark, such as a pick point.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from skimage.segmentation import find_boundaries

    rows, cols = heights.shape
    px, py = calibration.x_pitch_mm, calibration.y_pitch_mm
    extent = (-px / 2, (cols - 0.5) * px, (rows - 0.5) * py, -py / 2)
    valid = np.isfinite(heights)
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * rows * py / (cols * px) + 0.6), dpi=110)
    background = np.zeros((rows, cols, 4))
    background[~valid] = (*MISSING_RGB, 1.0)
    # Colours span the floor to the true top (the thesis's virtual plane), so spikes saturate
    # instead of squeezing the scene into a few colours.
    vmin, vmax = (np.nanmin(heights), lower_virtual_plane(heights)) if valid.any() else (0.0, 1.0)
    image = ax.imshow(np.where(valid, heights, np.nan), cmap=COLORMAP, extent=extent, interpolation="nearest",
                      vmin=vmin, vmax=max(vmax, vmin + 1e-3))
    ax.imshow(background, extent=extent, interpolation="nearest")
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02, label="height z [mm]")
    handles = {}
    for outline in outlines:
        if not outline.mask.any():
            continue
        edge = find_boundaries(outline.mask, mode="inner")
        r, c = np.nonzero(edge)
        handle = ax.scatter(c * px, r * py, s=1.2, c=outline.color, marker="s", linewidths=0)
        if outline.label and outline.label not in handles:
            handles[outline.label] = handle
        if outline.text:
            rr, cc = np.nonzero(outline.mask)
            ax.text(cc.mean() * px, rr.mean() * py, outline.text, color=outline.color, fontsize=7,
                    ha="center", va="center", fontweight="bold")
    for r, c, color, label in points_px:
        handles[label] = ax.scatter([c * px], [r * py], s=60, c=color, marker="+", linewidths=2)
    missing = ax.scatter([], [], s=30, c=[MISSING_RGB], marker="s")
    handles.setdefault(f"no data ({(~valid).mean():.0%})", missing)
    ax.legend(list(handles.values()), list(handles.keys()), loc="upper right", fontsize=7, markerscale=4,
              framealpha=0.8)
    ax.set_xlabel("x [mm] (laser line)")
    ax.set_ylabel("y [mm] (scan direction)")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_output(path, "wb") as handle:  # a temporary renamed into place (scanner.files)
            fig.savefig(handle, format="png")
    finally:
        plt.close(fig)
    return path
