"""Matching a pick with the ground truth of a simulated scene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanner.parts import Symmetry

from .metrics import pose_errors


@dataclass
class Match:
    """The ground-truth instance a pick stands for, and how far off it is.

    Attributes
    ----------
    instance : int
        Id of the closest instance (least ADD-S).
    free : bool
        Nothing lies on that instance (its ground-truth ``pickable``).
    topmost : bool
        It is the scene's topmost instance.
    errors : dict
        ``translation_mm``, ``axis_deg``, ``rotation_deg``, ``add_s_mm``, ``mssd_mm`` of the
        refined pose, and ``rough_translation_mm``, ``rough_axis_deg``, ``rough_add_s_mm`` of the rough one.
    """

    instance: int
    free: bool
    topmost: bool
    errors: dict

    @property
    def pickable(self) -> bool:
        """What the evaluation counts as a fair pick: nothing lies on it, or it is the topmost."""
        return self.free or self.topmost


def match_pick(pose: np.ndarray, rough_pose: np.ndarray, truth: dict, points: np.ndarray,
               symmetry: Symmetry | None) -> Match | None:
    """Match a pick to the instance it most likely is; None if the scene has no instances.

    Parameters
    ----------
    pose, rough_pose : (4, 4) ndarray
        The refined and the rough pose of the pick.
    truth : dict
        Ground truth of the scene (`scanner.scene.ground_truth`).
    points : (N, 3) ndarray
        Model points for ADD-S.
    symmetry : Symmetry
    """
    instances = truth["instances"]
    if not instances:
        return None
    poses = [np.asarray(r["pose"], dtype=float) for r in instances]
    distance = [np.linalg.norm(p[:3, 3] - pose[:3, 3]) for p in poses]
    nearest = np.argsort(distance)[:3]  # the instance is among the nearest origins; ADD-S decides
    scored = [(pose_errors(pose, poses[k], points, symmetry), k) for k in nearest]
    errors, k = min(scored, key=lambda item: item[0].add_s_mm)
    rough = pose_errors(rough_pose, poses[k], points, symmetry)
    record = instances[k]
    values = errors.to_dict()
    values.update(rough_translation_mm=round(rough.translation_mm, 4), rough_axis_deg=round(rough.axis_deg, 4),
                  rough_add_s_mm=round(rough.add_s_mm, 4), rough_rotation_deg=round(rough.rotation_deg, 4))
    return Match(int(record["id"]), bool(record["pickable"]), record["id"] == truth["topmost"], values)
