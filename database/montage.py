"""A montage of database templates, as the thesis shows its database (Fig. 28)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from scanner.files import atomic_output

from .store import TemplateDatabase

TILE_GAP_PX = 2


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
    """Write a PNG of `count` templates spread over the database, each labelled with its index and angles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    indices = montage_indices(count, len(db))
    image, columns = tile_templates(db, indices)
    h, w = db.template_shape
    size = 10.0
    fig, ax = plt.subplots(figsize=(size, size * image.shape[0] / max(image.shape[1], 1) + 0.8), dpi=120)
    ax.imshow(image, cmap="gray", interpolation="nearest")
    ax.set_facecolor("black")
    with warnings.catch_warnings():  # views straight along z are gimbal-locked: the third angle reads 0
        warnings.simplefilter("ignore", UserWarning)
        euler = Rotation.from_matrix(db.rotations[indices]).as_euler("ZXZ", degrees=True)
    for n, (k, angles) in enumerate(zip(indices, euler)):
        r, c = divmod(n, columns)
        ax.text(c * (w + TILE_GAP_PX) + 1, r * (h + TILE_GAP_PX) + 1, f"{k}", color="yellow", fontsize=6, va="top")
        ax.text(c * (w + TILE_GAP_PX) + 1, r * (h + TILE_GAP_PX) + h - 1,
                " ".join(f"{a:.0f}" for a in angles), color="cyan", fontsize=4.5, va="bottom")
    sampling = db.header.get("sampling", {})
    ax.set_title(f"{db.header.get('part', 'part')}: {len(indices)} of {len(db)} templates "
                 f"({sampling.get('kind')}, {sampling.get('step_deg')} deg; ZXZ Euler angles in cyan), "
                 f"{h} x {w} px at {db.calibration.x_pitch_mm:g} x {db.calibration.y_pitch_mm:g} mm",
                 fontsize=8)
    ax.axis("off")
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_output(path, "wb") as handle:  # a temporary renamed into place (scanner.files)
            fig.savefig(handle, format="png", facecolor="black")
    finally:
        plt.close(fig)
    return path
