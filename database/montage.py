"""A montage of database templates, as the thesis shows its database (Fig. 28)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from scanner import style
from scanner.show import save_figure

from .store import TemplateDatabase

TILE_GAP_PX = 2
MONTAGE_WIDTH_IN = 10.0


def montage_indices(count: int, size: int) -> np.ndarray:
    """`count` template indices spread evenly over a database of `size` templates."""
    if size == 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.linspace(0, size - 1, min(count, size)).round().astype(int))


def tile_templates(db: TemplateDatabase, indices: np.ndarray) -> tuple[np.ndarray, int]:
    """The templates' heights side by side in one image (NaN between and around them).

    Returns
    -------
    image : 2-D ndarray
    columns : int
        Tiles per row.
    """
    h, w = db.template_shape
    columns = max(1, math.ceil(math.sqrt(len(indices))))
    rows = math.ceil(len(indices) / columns)
    image = np.full((rows * (h + TILE_GAP_PX), columns * (w + TILE_GAP_PX)), np.nan)
    for n, k in enumerate(indices):
        r, c = divmod(n, columns)
        tile = np.where(db.mask[k], db.depth[k], np.nan)
        image[r * (h + TILE_GAP_PX):r * (h + TILE_GAP_PX) + h, c * (w + TILE_GAP_PX):c * (w + TILE_GAP_PX) + w] = tile
    return image, columns


def save_montage(db: TemplateDatabase, path: str | Path, count: int = 64) -> Path:
    """Write a PNG of `count` templates spread over the database, each labelled with its index and angles.

    Heights above the part's lowest point in the shared colour map (`scanner.style`), one scale for
    every tile and its colour bar beside the montage; pixels outside a template in the quiet grey.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    indices = montage_indices(count, len(db))
    image, columns = tile_templates(db, indices)
    h, w = db.template_shape
    aspect = image.shape[0] / max(image.shape[1], 1)
    fig, ax = plt.subplots(figsize=(MONTAGE_WIDTH_IN, MONTAGE_WIDTH_IN * 0.88 * aspect + 0.9), dpi=style.FIGURE_DPI,
                           layout="constrained")
    ax.set_facecolor(style.MISSING_FACE)
    shown = ax.imshow(image, cmap=style.HEIGHT_COLORMAP, interpolation="nearest",
                      vmin=0.0, vmax=float(np.nanmax(image)) if np.isfinite(image).any() else 1.0)
    for k in range(1, columns):  # white gaps frame the tiles
        ax.axvline(k * (w + TILE_GAP_PX) - TILE_GAP_PX / 2 - 0.5, color="white", lw=1.5)
    for k in range(1, math.ceil(len(indices) / columns)):
        ax.axhline(k * (h + TILE_GAP_PX) - TILE_GAP_PX / 2 - 0.5, color="white", lw=1.5)
    with warnings.catch_warnings():  # views straight along z are gimbal-locked: the third angle reads 0
        warnings.simplefilter("ignore", UserWarning)
        euler = Rotation.from_matrix(db.rotations[indices]).as_euler("ZXZ", degrees=True)
    for n, (k, angles) in enumerate(zip(indices, euler)):
        r, c = divmod(n, columns)
        ax.text(c * (w + TILE_GAP_PX) + 1, r * (h + TILE_GAP_PX) + 1, f"{k}", color="black",
                fontsize=style.FONT_SIZE - 1.5, va="top", fontweight="bold")
        ax.text(c * (w + TILE_GAP_PX) + 1, r * (h + TILE_GAP_PX) + h - 1,
                " ".join(f"{a:.0f}" for a in angles), color="0.25", fontsize=style.FONT_SIZE - 3, va="bottom")
    sampling = db.header.get("sampling", {})
    ax.set_title(f"{db.header.get('part', 'part')}: {len(indices)} of {len(db)} templates "
                 f"({sampling.get('kind')}, {sampling.get('step_deg')} deg), "
                 f"{h} x {w} px at {db.calibration.x_pitch_mm:g} x {db.calibration.y_pitch_mm:g} mm\n"
                 f"symmetry {db.symmetry.describe()}: {_wrapped(db.header.get('symmetry_reason', 'given'))}\n"
                 "index in bold, ZXZ Euler angles [deg] below", fontsize=style.TITLE_SIZE, loc="left")
    ax.set_xticks([])
    ax.set_yticks([])
    bar = fig.colorbar(shown, ax=ax, fraction=0.03, pad=0.01)
    bar.set_label("height above the part's lowest point [mm]", fontsize=style.FONT_SIZE)
    bar.ax.tick_params(labelsize=style.FONT_SIZE)
    return save_figure(fig, path)


def _wrapped(text: str, width: int = 110) -> str:
    """A long reason folded onto lines of `width` characters for a title."""
    import textwrap

    return "\n".join(textwrap.wrap(text, width))
