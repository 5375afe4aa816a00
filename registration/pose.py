"""The pick the registration returns, and its robot-facing forms."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation


def quaternion_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0."""
    x, y, z, w = Rotation.from_matrix(np.asarray(rotation)[:3, :3]).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


def kuka_abc_deg(rotation: np.ndarray) -> np.ndarray:
    """KUKA A, B, C in degrees: intrinsic Z-Y'-X'' Euler angles, R = Rz(A) Ry(B) Rx(C)."""
    return Rotation.from_matrix(np.asarray(rotation)[:3, :3]).as_euler("ZYX", degrees=True)


def pose_from_kuka(xyz_mm, abc_deg) -> np.ndarray:
    """The 4 x 4 pose of a KUKA frame X Y Z A B C."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("ZYX", abc_deg, degrees=True).as_matrix()
    pose[:3, 3] = xyz_mm
    return pose


@dataclass
class PoseEstimate:
    """A located part, ready to pick.

    Attributes
    ----------
    pose : (4, 4) ndarray
        Refined pose, model -> scanner, mm.
    rough_pose : (4, 4) ndarray
        The NCC pose it was refined from.
    ncc : float
        Masked NCC of the rough pose's template at its peak (the thesis's "best match").
    fitness : float
        ICP fitness: fraction of the part's scan points with a model point close by.
    rmse_mm : float
        ICP RMS residual.
    confidence : float
        Fraction of the posed model's footprint where the scan agrees with it.
    template : int
        Index of the rough pose's template in the database.
    covered : float
        Fraction of the footprint something lies on.
    segmentation : int
        Which of the thesis's segmentation algorithms found the part (1 or 2).
    unobserved_dof : int
        Degrees of freedom the visible surface left to the rough pose.
    shadowed : float
        Fraction of the footprint hidden in the shadow of something higher close by,
        which may lie on the part unseen.
    overhung : float
        Fraction of the footprint, on its outline, where a higher neighbour reaches over
        the part in the scan: it may lie on the part's edge.
    candidate_mask : ndarray or None
        The segmented pixels, for pictures.
    ambiguous : bool
        Another pose, turned over about one of the part's own axes, explains the scan as
        well (a U-channel on its side shows the same flat wall whichever way it opens):
        the part's position is known, its pose is not.
    grasp : registration.grasp.Grasp or None
        How the gripper picks it, where `LocateConfig.gripper` is given.
    no_grasp : str or None
        Why the gripper cannot pick it (a rejected part).
    explanation : float or None
        How well the pose explains the pixels segmented for it (`registration.locate.explanation_score`);
        None for a pose not found from a segment.
    """

    pose: np.ndarray
    rough_pose: np.ndarray
    ncc: float
    fitness: float
    rmse_mm: float
    confidence: float
    template: int
    covered: float = 0.0
    segmentation: int = 1
    unobserved_dof: int = 0
    shadowed: float = 0.0
    candidate_mask: np.ndarray | None = field(default=None, repr=False)
    footprint: np.ndarray | None = field(default=None, repr=False)
    ambiguous: bool = False
    grasp: object | None = None
    no_grasp: str | None = None
    overhung: float = 0.0
    explanation: float | None = None

    @property
    def pick_point_mm(self) -> np.ndarray:
        """Where to grip: the model origin (the bolt's centre of mass on its axis)."""
        return self.pose[:3, 3].copy()

    @property
    def quaternion_wxyz(self) -> np.ndarray:
        return quaternion_wxyz(self.pose)

    @property
    def kuka_abc_deg(self) -> np.ndarray:
        return kuka_abc_deg(self.pose)

    def to_dict(self) -> dict:
        """The pick as DESIGN.md's results schema writes it."""
        return {
            "pose": np.round(self.pose, 6).tolist(),
            "rough_pose": np.round(self.rough_pose, 6).tolist(),
            "ncc": round(float(self.ncc), 4),
            "fitness": round(float(self.fitness), 4),
            "rmse_mm": round(float(self.rmse_mm), 4),
            "confidence": round(float(self.confidence), 4),
            "template": int(self.template),
            "xyz_mm": np.round(self.pick_point_mm, 4).tolist(),
            "quaternion_wxyz": np.round(self.quaternion_wxyz, 6).tolist(),
            "kuka_abc_deg": np.round(self.kuka_abc_deg, 4).tolist(),
            "covered": round(float(self.covered), 4),
            "shadowed": round(float(self.shadowed), 4),
            "overhung": round(float(self.overhung), 4),
            "segmentation": int(self.segmentation),
            "ambiguous": bool(self.ambiguous),
            "grasp": self.grasp.to_dict() if self.grasp is not None else None,
        }
