"""Templates are faithful to scans: at the ground-truth pose a template correlates with the
simulated scan of that bolt better than templates whose axis is 20 degrees off, and it
correlates best where the ground-truth origin projects."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from database.render import TemplateGrid, render_templates
from scanner.calibration import Calibration
from scanner.pile import Bin
from scanner.scene import SceneConfig, simulate_piles

CONFIG = SceneConfig(parts=6, bin=Bin((50.0, 50.0), (60.0, 60.0)))
BACKGROUND_DROP_MM = 3.0  # flat background this far below the lowest height of the part
TILT_DEG = 20.0
AWAY = 8  # rotations with the bolt axis 20 degrees from the ground truth's


def _best_instance(scene) -> dict:
    pickable = [r for r in scene.truth["instances"] if r["pickable"]]
    assert pickable, "the pile has no pickable bolt"
    return max(pickable, key=lambda r: r["visible_px"])


def _crop(scene, k: int, template_shape) -> tuple[np.ndarray, int, int]:
    """The scan's heights of instance k (NaN elsewhere, then a flat background), with a margin of a template."""
    heights = scene.scan.heights
    mine = (scene.virtual.hit_id == k) & np.isfinite(heights)
    rows, cols = np.nonzero(mine)
    th, tw = template_shape
    r0, c0 = max(rows.min() - th, 0), max(cols.min() - tw, 0)
    r1, c1 = min(rows.max() + th + 1, heights.shape[0]), min(cols.max() + tw + 1, heights.shape[1])
    crop = np.where(mine, heights, np.nan)[r0:r1, c0:c1]
    crop = np.where(np.isnan(crop), np.nanmin(crop) - BACKGROUND_DROP_MM, crop)
    return crop.astype(np.float32), r0, c0


def _tilted(rotation: np.ndarray) -> list[np.ndarray]:
    """Rotations whose bolt axis lies TILT_DEG from rotation's: turned about axes u perpendicular to it."""
    axis = rotation[:, 2]
    u0 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u0 /= np.linalg.norm(u0)
    u1 = np.cross(axis, u0)
    out = []
    for j in range(AWAY):
        phi = 2 * math.pi * j / AWAY
        u = math.cos(phi) * u0 + math.sin(phi) * u1
        out.append(Rotation.from_rotvec(u * math.radians(TILT_DEG)).as_matrix() @ rotation)
    return out


def _peak(crop: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> tuple[float, tuple[int, int]]:
    template = np.where(mask, depth, depth[mask].min() - BACKGROUND_DROP_MM).astype(np.float32)
    ncc = cv2.matchTemplate(crop, template, cv2.TM_CCOEFF_NORMED)
    _, best, _, (col, row) = cv2.minMaxLoc(ncc)
    return float(best), (row, col)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ground_truth_template_beats_templates_20_degrees_away(bolt, seed):  # bolt: conftest, the bundled M8x16
    calibration = Calibration()
    scene = next(simulate_piles(1, seed=seed, config=CONFIG, part=bolt))
    record = _best_instance(scene)
    k, pose = record["id"], np.asarray(record["pose"])
    assert record["visible_px"] > 300
    R_gt = pose[:3, :3]  # rounded to 6 decimals in the ground truth: orthonormal to ~1e-6

    grid = TemplateGrid.for_part(float(np.linalg.norm(bolt.mesh.vertices, axis=1).max()), calibration)
    rotations = [R_gt] + _tilted(R_gt)
    # the tilted ones really are 20 degrees off in axis (the symmetry axis of the bolt)
    for R in rotations[1:]:
        assert math.degrees(math.acos(np.clip(R[:, 2] @ R_gt[:, 2], -1, 1))) == pytest.approx(TILT_DEG, abs=1e-3)
    templates = render_templates(bolt.mesh, np.array(rotations), grid)

    crop, r0, c0 = _crop(scene, k, grid.shape)
    peaks, places = zip(*(_peak(crop, templates.depth[i], templates.mask[i]) for i in range(len(rotations))))
    gt_peak, others = peaks[0], peaks[1:]
    assert gt_peak > 0.85, peaks
    assert gt_peak > max(others), f"seed {seed}: ground truth {gt_peak:.4f}, 20 deg away {np.round(others, 4)}"

    # where the template's centre (the model origin) lands in the scan vs where the true origin projects
    row, col = places[0]
    centre_row = r0 + row + grid.centre_px[0]
    centre_col = c0 + col + grid.centre_px[1]
    true_col = pose[0, 3] / calibration.x_pitch_mm
    true_row = pose[1, 3] / calibration.y_pitch_mm
    assert abs(centre_row - true_row) <= 2 and abs(centre_col - true_col) <= 2, \
        ((centre_row, centre_col), (true_row, true_col))
