"""Pictures of scans a person would rather look at than read: false-colour heights.

Heights in a perceptual colour map with its scale bar beside the scene, missing data in a quiet
hatched grey, axes in mm of the scanner frame, outlines (ground-truth instances, a segmented
candidate, a posed model) and pick marks on top, the legend below. The look is `scanner.style`'s,
shared by `binpick show`, the overlays of `locate` and `demo`, `show-db` and the notebook.

The drawing functions take a matplotlib ``Axes`` and arrays, so a picture is composed from them:

    fig, ax = scan_figure(heights.shape, calibration)
    image = draw_heights(ax, heights, calibration)
    handles = {"refined pose": draw_outline(ax, mask, calibration, style.REFINED)}
    finish_picture(fig, ax, image, handles, title="pile0000.png")
    save_figure(fig, "pile0000.view.png")
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import style
from .calibration import Calibration
from .files import atomic_output
from .spikes import lower_virtual_plane


@dataclass
class Outline:
    """A region to outline on a height picture.

    Attributes
    ----------
    mask : (H, W) bool ndarray
    line : LineStyle or str
        How to draw it (`scanner.style`), or a matplotlib colour for a thin solid line.
    label : str or None
        Legend entry; outlines with the same label share one entry.
    text : str or None
        Written at the region's centre.
    """

    mask: np.ndarray
    line: style.LineStyle | str = field(default_factory=style.LineStyle)
    label: str | None = None
    text: str | None = None

    @property
    def line_style(self) -> style.LineStyle:
        return self.line if isinstance(self.line, style.LineStyle) else style.LineStyle(self.line)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def pixel_extent(shape: tuple[int, int], calibration: Calibration) -> tuple[float, float, float, float]:
    """``imshow``'s extent (left, right, bottom, top) in mm for an image of `shape`: row 0 at the top."""
    rows, cols = shape
    px, py = calibration.x_pitch_mm, calibration.y_pitch_mm
    return (-px / 2, (cols - 0.5) * px, (rows - 0.5) * py, -py / 2)


def scan_figure(shape: tuple[int, int], calibration: Calibration, width_in: float = style.FIGURE_WIDTH_IN):
    """A figure with one axes sized to the scan's aspect, with room for the colour bar and the legend."""
    plt = _pyplot()
    rows, cols = shape
    aspect = rows * calibration.y_pitch_mm / max(cols * calibration.x_pitch_mm, 1e-9)
    fig, ax = plt.subplots(figsize=(width_in, width_in * 0.86 * aspect + 1.1), dpi=style.FIGURE_DPI,
                           layout="constrained")
    return fig, ax


def height_range(heights: np.ndarray) -> tuple[float, float]:
    """Colour range: the floor to the true top (the thesis's virtual plane), so spikes saturate
    instead of squeezing the scene into a few colours."""
    valid = np.isfinite(heights)
    if not valid.any():
        return 0.0, 1.0
    low, high = float(np.nanmin(heights)), float(lower_virtual_plane(heights))
    return low, max(high, low + 1e-3)


def draw_heights(ax, heights: np.ndarray, calibration: Calibration, vmin: float | None = None,
                 vmax: float | None = None):
    """Heights in the shared colour map, missing data in hatched grey; returns the image (for a colour bar)."""
    extent = pixel_extent(heights.shape, calibration)
    low, high = height_range(heights)
    image = ax.imshow(heights, cmap=style.HEIGHT_COLORMAP, extent=extent, interpolation="nearest",
                      vmin=low if vmin is None else vmin, vmax=high if vmax is None else vmax)
    draw_missing(ax, ~np.isfinite(heights), calibration)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("x [mm] (laser line)", fontsize=style.FONT_SIZE)
    ax.set_ylabel("y [mm] (scan direction)", fontsize=style.FONT_SIZE)
    ax.tick_params(labelsize=style.FONT_SIZE)
    return image


def draw_missing(ax, missing: np.ndarray, calibration: Calibration) -> None:
    """Missing pixels in the quiet grey, exactly, and a fine hatch over them."""
    if not missing.any():
        return
    extent = pixel_extent(missing.shape, calibration)
    grey = np.zeros((*missing.shape, 4))
    grey[missing] = (*style.MISSING_FACE, 1.0)
    ax.imshow(grey, extent=extent, interpolation="nearest")
    plt = _pyplot()
    rows, cols = np.mgrid[:missing.shape[0], :missing.shape[1]]
    with plt.rc_context({"hatch.color": style.MISSING_HATCH_COLOR, "hatch.linewidth": style.MISSING_HATCH_WIDTH}):
        ax.contourf(cols * calibration.x_pitch_mm, rows * calibration.y_pitch_mm, missing.astype(float),
                    levels=[0.5, 1.5], colors="none", hatches=[style.MISSING_HATCH])


def missing_handle(fraction: float | None = None):
    """The legend entry of missing data, with its share of the scan."""
    from matplotlib.patches import Patch

    label = "no data" if fraction is None else f"no data ({fraction:.0%})"
    return label, Patch(facecolor=style.MISSING_FACE, hatch=style.MISSING_HATCH, edgecolor=style.MISSING_HATCH_COLOR,
                        linewidth=0.5)


def _halo(line: style.LineStyle) -> list:
    from matplotlib import patheffects

    if line.halo <= 0:
        return []
    return [patheffects.Stroke(linewidth=line.halo, foreground=style.HALO_COLOR), patheffects.Normal()]


def line_handle(line: style.LineStyle):
    """A legend entry drawn as the outline is."""
    from matplotlib.lines import Line2D

    return Line2D([], [], color=line.color, lw=line.width, ls=line.dash, path_effects=_halo(line))


def draw_outline(ax, mask: np.ndarray, calibration: Calibration, line: style.LineStyle | str,
                 text: str | None = None):
    """Outline a region (a contour on the pixel boundary); returns a legend handle, or None for an empty mask."""
    line = line if isinstance(line, style.LineStyle) else style.LineStyle(line)
    if not mask.any():
        return None
    padded = np.pad(mask.astype(float), 1)  # closes outlines that touch the border
    rows, cols = np.mgrid[-1:mask.shape[0] + 1, -1:mask.shape[1] + 1]
    contours = ax.contour(cols * calibration.x_pitch_mm, rows * calibration.y_pitch_mm, padded, levels=[0.5],
                          colors=[line.color], linewidths=[line.width], linestyles=[line.dash])
    contours.set_path_effects(_halo(line))
    if text:
        rr, cc = np.nonzero(mask)
        label = ax.text(cc.mean() * calibration.x_pitch_mm, rr.mean() * calibration.y_pitch_mm, text,
                        color=line.color, fontsize=style.FONT_SIZE, ha="center", va="center", fontweight="bold")
        label.set_path_effects(_halo(style.LineStyle(line.color, 1.0, halo=2.0)))
    return line_handle(line)


def draw_pick_mark(ax, xy_mm: tuple[float, float], approach=None):
    """The pick point as a target mark and the approach toward it.

    Parameters
    ----------
    ax : matplotlib Axes
    xy_mm : (x, y)
        The pick point in the scanner frame.
    approach : (3,) array-like, optional
        Direction the tool moves in to pick, in the scanner frame (default: straight down, -z).
        Within `style.APPROACH_VERTICAL_DEG` of straight down it is drawn as ⊗ (into the page);
        otherwise as an arrow whose length in the picture shows its tilt.

    Returns
    -------
    label, handle
        The legend entry.
    """
    from matplotlib.lines import Line2D

    a = np.array([0.0, 0.0, -1.0] if approach is None else approach, dtype=float)
    a /= np.linalg.norm(a)
    tilt = float(np.degrees(np.arccos(np.clip(-a[2], -1.0, 1.0))))
    x, y = xy_mm
    if tilt > style.APPROACH_VERTICAL_DEG:
        tail = (x - a[0] * style.APPROACH_LENGTH_MM, y - a[1] * style.APPROACH_LENGTH_MM)
        ax.annotate("", xy=(x, y), xytext=tail, zorder=5,
                    arrowprops=dict(arrowstyle="-|>,head_length=0.7,head_width=0.35", color=style.APPROACH_COLOR,
                                    lw=style.APPROACH_WIDTH, shrinkA=0, shrinkB=style.PICK_MARKER_SIZE / 2,
                                    path_effects=_halo(style.LineStyle(style.APPROACH_COLOR, halo=4.0))))
    ax.plot([x], [y], marker="o", ms=style.PICK_MARKER_SIZE, mfc=style.PICK_FACE, mec=style.PICK_EDGE, mew=1.6,
            zorder=6)
    ax.plot([x], [y], marker="x", ms=style.PICK_MARKER_SIZE * 0.55, mec=style.PICK_EDGE, mew=1.6, zorder=7)
    handle = (Line2D([], [], marker="o", ms=style.PICK_MARKER_SIZE * 0.8, mfc=style.PICK_FACE, mec=style.PICK_EDGE,
                     ls="none"),
              Line2D([], [], marker="x", ms=style.PICK_MARKER_SIZE * 0.45, mec=style.PICK_EDGE, mew=1.4, ls="none"))
    label = "pick point, approach " + ("straight down (⊗)" if tilt <= style.APPROACH_VERTICAL_DEG
                                       else f"tilted {tilt:.0f}° (arrow)")
    return label, handle


def draw_confidence_tag(ax, xy_mm: tuple[float, float], rank: int, confidence: float,
                        offset_pt: tuple[float, float] = (26.0, -26.0)) -> None:
    """A tag beside a pick: its rank and confidence, coloured by the confidence level, with a leader line."""
    level = style.confidence_level(confidence)
    x_lo, x_hi = sorted(ax.get_xlim())
    dx, dy = offset_pt
    if xy_mm[0] > x_lo + 0.7 * (x_hi - x_lo):  # near the right edge: put the tag on the left
        dx = -dx
    y_top = min(ax.get_ylim())
    if xy_mm[1] < y_top + 0.15 * abs(np.diff(ax.get_ylim())[0]):  # near the top: put it below
        dy = -dy
    ax.annotate(f"#{rank}  {confidence:.0%} {level.word}", xy=xy_mm, xytext=(dx, dy), textcoords="offset points",
                ha="left" if dx > 0 else "right", va="center", fontsize=style.FONT_SIZE + 1, fontweight="bold",
                color="white", zorder=8,
                bbox=dict(boxstyle="round,pad=0.3", fc=level.color, ec="black", lw=0.8),
                arrowprops=dict(arrowstyle="-", color="black", lw=1.0, shrinkA=0, shrinkB=style.PICK_MARKER_SIZE / 2))


def finish_picture(fig, ax, image, handles: dict, title: str | None = None, subtitle: str | None = None) -> None:
    """Colour bar beside the scene, legend below it, title above: nothing drawn over the scan."""
    data = np.asarray(image.get_array(), dtype=float)
    above = np.isfinite(data).any() and np.nanmax(data) > image.norm.vmax  # spikes, a bin's rim: saturated
    bar = fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02, extend="max" if above else "neither",
                       extendfrac=0.035)
    bar.set_label("height z [mm]", fontsize=style.FONT_SIZE)
    bar.ax.tick_params(labelsize=style.FONT_SIZE)
    if handles:
        fig.legend(list(handles.values()), list(handles.keys()), loc="outside lower center",
                   ncol=min(style.LEGEND_COLUMNS, len(handles)), fontsize=style.FONT_SIZE, frameon=False,
                   handlelength=2.6)
    if title:
        ax.set_title(title if subtitle is None else f"{title}\n{subtitle}", fontsize=style.TITLE_SIZE,
                     loc="left")


def save_figure(fig, path: str | Path, **savefig) -> Path:
    """Write a figure as PNG through `atomic_output` and close it."""
    plt = _pyplot()
    path = Path(path)
    try:
        with atomic_output(path) as handle:
            fig.savefig(handle, format="png", **savefig)
    finally:
        plt.close(fig)
    return path


def save_height_picture(heights: np.ndarray, calibration: Calibration, path: str | Path,
                        outlines: list[Outline] = (), title: str | None = None,
                        points_px: list[tuple[float, float, str, str]] = (), subtitle: str | None = None) -> Path:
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
        Give a file name, not a path.
    points_px : list of (row, col, marker colour, label)
        Points to mark, such as a pick point.
    subtitle : str, optional
        A second title line.
    """
    fig, ax = scan_figure(heights.shape, calibration)
    image = draw_heights(ax, heights, calibration)
    handles = {}
    for outline in outlines:
        handle = draw_outline(ax, outline.mask, calibration, outline.line_style, outline.text)
        if handle is not None and outline.label:
            handles.setdefault(outline.label, handle)
    for r, c, color, label in points_px:
        handles[label] = ax.scatter([c * calibration.x_pitch_mm], [r * calibration.y_pitch_mm], s=70, c=color,
                                    marker="+", linewidths=2, zorder=6)
    missing = ~np.isfinite(heights)
    if missing.any():
        label, handle = missing_handle(missing.mean())
        handles[label] = handle
    finish_picture(fig, ax, image, handles, title, subtitle)
    return save_figure(fig, path)
