"""Pictures a person reads: the overlay of `locate`/`demo` and the picture of `show`, in `scanner.style`'s look.

A synthetic scan of one bolt lying on the floor, a block of missing data beside it, and a pick
at the true pose (its rough pose a few degrees off) stands in for `locate`'s result.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image
from scipy.spatial.transform import Rotation

from registration.locate import LocateResult
from registration.overlay import LABEL_REFINED, LABEL_ROUGH, overlay_figure, scan_name
from registration.pose import PoseEstimate
from registration.verify import PosedModel
from scanner import style
from scanner.calibration import Calibration
from scanner.scan import Scan
from scanner.show import Outline, save_figure, save_height_picture

FLOOR_MM = 10.0
MAGENTA = np.array([0.85, 0.0, 0.85])


def pose(rotation, xyz):
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, xyz
    return matrix


@pytest.fixture(scope="module")
def model(bolt):
    return PosedModel(bolt.mesh)


@pytest.fixture(scope="module")
def picked(model):
    """(scan, result): one lying bolt, picked with confidence 0.93, a 20 x 20 px hole of missing data."""
    calibration = Calibration(number_of_profiles=100, width_px=100)
    true_pose = pose(Rotation.from_euler("x", 90, degrees=True).as_matrix(), [25.0, 25.0, FLOOR_MM + 4.0])
    rough = pose(Rotation.from_euler("xz", [90, 6], degrees=True).as_matrix(), [25.5, 25.0, FLOOR_MM + 4.0])
    part = model.heights(true_pose, calibration)
    heights = np.where(np.isfinite(part), np.fmax(part, FLOOR_MM), FLOOR_MM)
    heights[70:90, 70:90] = np.nan
    scan = Scan(heights, calibration, "/some/where/deep/pile0042.png")
    pick = PoseEstimate(true_pose, rough, ncc=0.9, fitness=0.98, rmse_mm=0.05, confidence=0.93, template=7,
                        footprint=np.isfinite(part))
    return scan, LocateResult(picks=[pick])


def rendered(fig) -> np.ndarray:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    matplotlib.pyplot.close(fig)
    return np.asarray(Image.open(buffer).convert("RGB")) / 255.0


def scene_box(fig, ax):
    fig.canvas.draw()
    return ax.get_window_extent()


def overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_title_is_the_file_name_and_says_how_sure(picked, model):
    scan, result = picked
    assert scan_name(scan) == "pile0042.png"
    fig = overlay_figure(scan, result, model)
    title = fig.axes[0].get_title(loc="left")
    assert title.splitlines() == ["pile0042.png", "best pick at (25.0, 25.0, 14.0) mm, confidence 93% (sure)"]
    matplotlib.pyplot.close(fig)


def test_legend_and_colour_bar_lie_outside_the_scene(picked, model):
    scan, result = picked
    fig = overlay_figure(scan, result, model)
    ax = fig.axes[0]
    box = scene_box(fig, ax)
    legend = fig.legends[0]
    assert not overlaps(legend.get_window_extent(), box)
    colour_bar = [a for a in fig.axes if a is not ax]
    assert colour_bar and not overlaps(colour_bar[0].get_window_extent(), box)
    labels = [t.get_text() for t in legend.get_texts()]
    assert LABEL_REFINED in labels and LABEL_ROUGH in labels and "no data (4%)" in labels
    matplotlib.pyplot.close(fig)


def test_refined_outline_bold_rough_thin(picked, model):
    scan, result = picked
    fig = overlay_figure(scan, result, model)
    widths = sorted({float(w) for c in fig.axes[0].collections if hasattr(c, "get_linewidth")
                     for w in np.atleast_1d(c.get_linewidth()) if c.get_edgecolor().size})
    assert style.REFINED.width in widths and style.ROUGH.width in widths
    assert style.REFINED.width >= 2 * style.ROUGH.width
    matplotlib.pyplot.close(fig)


def test_confidence_tag_is_coloured_by_its_level(picked, model):
    scan, result = picked
    fig = overlay_figure(scan, result, model)
    tags = [t for t in fig.axes[0].texts if t.get_text().startswith("#1")]
    assert [t.get_text() for t in tags] == ["#1  93% sure"]
    assert to_rgb(tags[0].get_bbox_patch().get_facecolor()) == pytest.approx(to_rgb(style.CONFIDENCE_LEVELS[0].color))
    matplotlib.pyplot.close(fig)
    assert style.confidence_level(0.6).word == "unsure" and style.confidence_level(0.1).word == "doubtful"


def test_missing_data_is_quiet_grey_not_magenta(picked, model):
    scan, result = picked
    fig = overlay_figure(scan, result, model)
    ax = fig.axes[0]
    box = scene_box(fig, ax)
    image = rendered(fig)
    height = image.shape[0]
    # the centre of the missing block (pixels 70..90) in the PNG: grey, as light as the missing face or its hatch
    x = box.x0 + (80 / 100) * box.width
    y = height - (box.y0 + (1 - 80 / 100) * box.height)
    patch = image[int(y) - 6:int(y) + 6, int(x) - 6:int(x) + 6].reshape(-1, 3)
    assert np.ptp(patch, axis=1).max() < 0.05  # grey: r = g = b
    assert patch.mean() == pytest.approx(np.mean(style.MISSING_FACE), abs=0.08)
    assert not (np.abs(image - MAGENTA).max(axis=2) < 0.1).any()


def test_a_tilted_approach_is_an_arrow(picked, model):
    scan, result = picked
    result.picks[0].grasp = {"approach": Rotation.from_euler("y", 30, degrees=True).apply([0, 0, -1.0]).tolist()}
    try:
        fig = overlay_figure(scan, result, model)
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        assert "pick point, approach tilted 30° (arrow)" in labels
        arrows = [t for t in fig.axes[0].texts if getattr(t, "arrow_patch", None) is not None and t.get_text() == ""]
        assert len(arrows) == 1
        matplotlib.pyplot.close(fig)
    finally:
        del result.picks[0].grasp
    fig = overlay_figure(scan, result, model)
    assert "pick point, approach straight down (⊗)" in [t.get_text() for t in fig.legends[0].get_texts()]
    matplotlib.pyplot.close(fig)


def test_pictures_are_written_whole(picked, model, tmp_path):
    scan, result = picked
    out = save_figure(overlay_figure(scan, result, model), tmp_path / "o" / "pile0042.overlay.png")
    assert Image.open(out).size[0] == pytest.approx(style.FIGURE_WIDTH_IN * style.FIGURE_DPI, abs=2)
    shown = save_height_picture(scan.heights, scan.calibration, tmp_path / "show.png",
                                [Outline(result.picks[0].footprint, style.TRUTH_TOPMOST, "topmost")], "pile0042.png")
    assert Image.open(shown).format == "PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o", "show.png"]  # no temporary file left
