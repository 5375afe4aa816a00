"""Pose-error metrics, with the part's symmetries.

Poses are 4 x 4 model -> scanner matrices in mm. For a part with a rotational
symmetry, poses that differ by a symmetry rotation are the same physical pose, and
errors are taken to the nearest equivalent.

- `rotation_error_deg`: geodesic angle between two rotations (up to symmetry);
  `rotation_distances_deg` from one to many, for the search;
- `axis_error_deg`: angle between the symmetry axes, for axially symmetric parts
  (the thesis's bolt: all a gripper needs);
- `translation_error_mm`: distance between the model origins;
- `add`, `add_s`: average distance of model points (Hinterstoisser et al. 2012),
  without and with symmetry (closest-point);
- `mssd`: maximum symmetry-aware surface distance (BOP benchmark, Hodan et al. 2020).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.spatial import cKDTree

from scanner.parts import Symmetry

# Equivalent rotations taken for a continuous symmetry (one every 360/n degrees).
CONTINUOUS_SAMPLES = 360
IDENTITY_GROUP = np.eye(3)[None]
IDENTITY_GROUP.setflags(write=False)


def symmetry_rotations(symmetry: Symmetry | None) -> np.ndarray:
    """The rotations S of the symmetry group (sampled every degree if continuous), (n, 3, 3), read-only.

    Made once per symmetry: the search measures many pairs of rotations up to it.
    """
    if symmetry is None:
        return IDENTITY_GROUP
    flip = None if symmetry.flip_axis is None else tuple(float(a) for a in symmetry.flip_axis)
    return _group(tuple(float(a) for a in symmetry.axis), int(symmetry.order), flip)


@functools.lru_cache(maxsize=32)
def _group(axis: tuple, order: int, flip: tuple | None) -> np.ndarray:
    symmetry = Symmetry(axis=np.array(axis), order=order)
    symmetry.flip_axis = None if flip is None else np.array(flip)  # as it was: not normalized a second time
    group = symmetry.rotations(CONTINUOUS_SAMPLES)
    group.setflags(write=False)
    return group


def rotation_error_deg(estimate: np.ndarray, truth: np.ndarray, symmetry: Symmetry | None = None) -> float:
    """Geodesic angle between two rotations (3 x 3, or the rotation part of 4 x 4 poses), up to symmetry.

    For a continuous symmetry this equals `axis_error_deg`.
    """
    r_est, r_true = np.asarray(estimate)[:3, :3], np.asarray(truth)[:3, :3]
    if symmetry is not None and symmetry.continuous:
        return axis_error_deg(r_est, r_true, symmetry)
    # every symmetry at once (one scipy call, the same numbers as one by one)
    turns = Rotation.from_matrix(r_est.T @ r_true @ symmetry_rotations(symmetry))
    return float(np.degrees(turns.magnitude()).min())


def axis_error_deg(estimate: np.ndarray, truth: np.ndarray, symmetry: Symmetry | None = None) -> float:
    """Angle between where the two poses point the part's symmetry axis (model z by default).

    Written with few numpy calls (the search compares many pairs): the numbers are those of
    ``np.linalg.norm`` (the square root of a vector's dot product with itself) and ``np.cross``.
    """
    axis = np.array([0.0, 0.0, 1.0]) if symmetry is None else np.asarray(symmetry.axis, float)
    axis = axis / math.sqrt(axis.dot(axis))
    a, b = np.asarray(estimate)[:3, :3] @ axis, np.asarray(truth)[:3, :3] @ axis
    a, b = a / math.sqrt(a.dot(a)), b / math.sqrt(b.dot(b))  # stored poses are rounded
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    cross = np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    # atan2 of sine and cosine keeps its precision near 0 and 180 degrees, where acos loses it
    angle = math.degrees(math.atan2(math.sqrt(cross.dot(cross)), float(a.dot(b))))
    if symmetry is not None and symmetry.dihedral:  # upside down is the same part
        angle = min(angle, 180.0 - angle)
    return angle


def rotation_distances_deg(rotation: np.ndarray, others: np.ndarray, symmetry: Symmetry | None = None) -> np.ndarray:
    """(C,) angles from `rotation` (3 x 3, or a 4 x 4 pose) to each of `others` (C, 3, 3) up to symmetry, as
    `rotation_error_deg` has them (`axis_error_deg` for a continuous symmetry), many at once, for the search's
    thresholds.

    The angle comes from the trace of the relative rotation (``arccos((tr - 1) / 2)``), which
    loses precision near 0 and 180 degrees: within 1e-9 deg of `rotation_error_deg` from a
    hundredth of a degree to 179.99, within a few millionths of a degree nearer 0 and 180,
    where no threshold lies. Reported errors are `rotation_error_deg`'s.
    """
    r = np.asarray(rotation, float)[:3, :3]
    others = np.asarray(others, float).reshape(-1, *np.shape(others)[-2:])[:, :3, :3]
    if symmetry is not None and symmetry.continuous:
        axis = np.asarray(symmetry.axis, float)
        a = r @ axis
        b = others @ axis
        cosine = (b @ a) / (np.linalg.norm(b, axis=1) * np.linalg.norm(a))
        angle = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        return np.minimum(angle, 180.0 - angle) if symmetry.dihedral else angle
    # trace(R^T O S) for every symmetry S: the largest is the nearest equivalent
    traces = np.einsum("cik,gki->cg", r.T @ others, symmetry_rotations(symmetry))
    return np.degrees(np.arccos(np.clip((traces.max(axis=1) - 1.0) / 2.0, -1.0, 1.0)))


def translation_error_mm(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Distance between the model origins of two poses."""
    return float(np.linalg.norm(np.asarray(estimate)[:3, 3] - np.asarray(truth)[:3, 3]))


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def add(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray) -> float:
    """Average distance between model points moved by the two poses (ADD)."""
    return float(np.linalg.norm(transform(points, estimate) - transform(points, truth), axis=1).mean())


def add_s(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray) -> float:
    """ADD-S: average distance from each point moved by `estimate` to the closest point moved by `truth`."""
    tree = cKDTree(transform(points, truth))
    distance, _ = tree.query(transform(points, estimate))
    return float(distance.mean())


def mssd(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray, symmetry: Symmetry | None = None) -> float:
    """Maximum symmetry-aware surface distance (BOP): min over symmetries S of max_x |P_est x - P_true S x|."""
    moved = transform(points, estimate)
    truth = np.asarray(truth, dtype=float)
    best = np.inf
    for s in symmetry_rotations(symmetry):
        equivalent = truth.copy()
        equivalent[:3, :3] = truth[:3, :3] @ s
        best = min(best, float(np.linalg.norm(moved - transform(points, equivalent), axis=1).max()))
    return best


@dataclass(frozen=True)
class PoseErrors:
    """All errors of one estimate against one ground-truth pose."""

    rotation_deg: float
    axis_deg: float
    translation_mm: float
    add_mm: float
    add_s_mm: float
    mssd_mm: float

    def to_dict(self) -> dict:
        return {k: round(float(v), 4) for k, v in self.__dict__.items()}


def pose_errors(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray,
                symmetry: Symmetry | None = None) -> PoseErrors:
    """Every metric of this module for one estimate; `points` are model points (vertices or surface samples)."""
    return PoseErrors(
        rotation_deg=rotation_error_deg(estimate, truth, symmetry),
        axis_deg=axis_error_deg(estimate, truth, symmetry),
        translation_mm=translation_error_mm(estimate, truth),
        add_mm=add(estimate, truth, points),
        add_s_mm=add_s(estimate, truth, points),
        mssd_mm=mssd(estimate, truth, points, symmetry),
    )


@dataclass(frozen=True)
class Threshold:
    """When a pick counts as correct.

    Attributes
    ----------
    name : str
    add_s_fraction : float or None
        ADD-S below this fraction of the part's diameter (the usual 10 %).
    translation_mm, axis_deg : float or None
        Origin and axis errors below these (the strict level: 0.5 mm, 2 deg).
    """

    name: str
    add_s_fraction: float | None = None
    translation_mm: float | None = None
    axis_deg: float | None = None

    def passes(self, errors: PoseErrors, diameter_mm: float) -> bool:
        if self.add_s_fraction is not None and errors.add_s_mm >= self.add_s_fraction * diameter_mm:
            return False
        if self.translation_mm is not None and errors.translation_mm >= self.translation_mm:
            return False
        if self.axis_deg is not None and errors.axis_deg >= self.axis_deg:
            return False
        return True


DEFAULT_THRESHOLDS = (
    Threshold("add-s<10%", add_s_fraction=0.10),
    Threshold("strict 0.5mm/2deg", translation_mm=0.5, axis_deg=2.0),
)
