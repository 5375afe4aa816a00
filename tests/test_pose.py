"""Robot-facing forms of a pick: quaternion (w, x, y, z), KUKA A B C, and the results-schema dict."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from registration.pose import PoseEstimate, kuka_abc_deg, pose_from_kuka, quaternion_wxyz

# DESIGN.md, "Results on disk": the keys of one pick.
SCHEMA_KEYS = {"pose", "rough_pose", "ncc", "fitness", "rmse_mm", "confidence", "template", "xyz_mm",
               "quaternion_wxyz", "kuka_abc_deg"}


def _rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def _ry(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1.0, 0], [-math.sin(a), 0, math.cos(a)]])


def _rx(deg):
    a = math.radians(deg)
    return np.array([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _matrix_of_wxyz(q):
    """Rotation matrix of a unit quaternion (w, x, y, z), written out by hand."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_quaternion_of_90_degrees_about_z():
    q = quaternion_wxyz(_rz(90.0))
    c = math.cos(math.radians(45.0))
    np.testing.assert_allclose(q, [c, 0.0, 0.0, c], atol=1e-12)


def test_quaternion_takes_the_rotation_part_of_a_4x4_pose():
    pose = np.eye(4)
    pose[:3, :3] = _rx(60.0)
    pose[:3, 3] = (10.0, -20.0, 30.0)
    half = math.radians(30.0)
    np.testing.assert_allclose(quaternion_wxyz(pose), [math.cos(half), math.sin(half), 0.0, 0.0], atol=1e-12)


def test_quaternion_has_w_nonnegative_and_stands_for_the_rotation():
    rng = np.random.default_rng(11)
    rotations = Rotation.random(200, random_state=rng).as_matrix()
    # angles close to 180 degrees, where w is close to 0 and its sign easily flips
    near_half_turn = Rotation.from_rotvec(np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
                                          * math.radians(179.9)).as_matrix()
    for rotation in np.concatenate([rotations, near_half_turn]):
        q = quaternion_wxyz(rotation)
        assert q[0] >= 0.0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(_matrix_of_wxyz(q), rotation, atol=1e-9)


def test_kuka_abc_of_rz_ry_rx():
    rotation = _rz(30.0) @ _ry(20.0) @ _rx(10.0)
    np.testing.assert_allclose(kuka_abc_deg(rotation), [30.0, 20.0, 10.0], atol=1e-9)


def test_kuka_abc_is_not_the_extrinsic_order():
    # Rx(10) Ry(20) Rz(30) is a different rotation: its A B C are not (30, 20, 10)
    rotation = _rx(10.0) @ _ry(20.0) @ _rz(30.0)
    assert not np.allclose(kuka_abc_deg(rotation), [30.0, 20.0, 10.0], atol=0.1)


def test_pose_from_kuka_builds_rz_ry_rx_and_the_translation():
    pose = pose_from_kuka([1.0, 2.0, 3.0], [30.0, 20.0, 10.0])
    np.testing.assert_allclose(pose[:3, :3], _rz(30.0) @ _ry(20.0) @ _rx(10.0), atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(pose[3], [0.0, 0.0, 0.0, 1.0])


def test_kuka_abc_round_trips_through_pose_from_kuka():
    rng = np.random.default_rng(5)
    for rotation in Rotation.random(100, random_state=rng).as_matrix():
        xyz = rng.uniform(-100.0, 100.0, 3)
        abc = kuka_abc_deg(rotation)
        assert np.all(np.abs(abc) <= 180.0 + 1e-9)
        pose = pose_from_kuka(xyz, abc)
        np.testing.assert_allclose(pose[:3, :3], rotation, atol=1e-9)
        np.testing.assert_allclose(pose[:3, 3], xyz)


def _estimate() -> PoseEstimate:
    pose = pose_from_kuka([41.25, 52.5, 17.125], [30.0, 20.0, 10.0])
    rough = pose_from_kuka([41.0, 52.0, 17.0], [28.0, 21.0, 12.0])
    return PoseEstimate(pose=pose, rough_pose=rough, ncc=np.float32(0.8412), fitness=np.float64(0.97),
                        rmse_mm=np.float64(0.061), confidence=np.float64(0.953), template=np.int64(1234),
                        covered=np.float64(0.0), segmentation=np.int64(2), shadowed=np.float32(0.01),
                        candidate_mask=np.ones((4, 4), bool), footprint=np.ones((4, 4), bool))


def _plain(value) -> bool:
    """Whether a value is made only of plain Python JSON types (no numpy scalars or arrays)."""
    if value is None or type(value) in (bool, int, float, str):
        return True
    if type(value) is list:
        return all(_plain(v) for v in value)
    if type(value) is dict:
        return all(type(k) is str and _plain(v) for k, v in value.items())
    return False


def test_to_dict_has_the_keys_of_the_results_schema():
    record = _estimate().to_dict()
    assert SCHEMA_KEYS <= set(record)
    assert "candidate_mask" not in record and "footprint" not in record


def test_to_dict_values_are_plain_json_types():
    record = _estimate().to_dict()
    for key, value in record.items():
        assert _plain(value), f"{key}: {type(value).__name__} is not a plain JSON type"
    assert json.loads(json.dumps(record)) == record


def test_to_dict_values_agree_with_the_estimate():
    estimate = _estimate()
    record = estimate.to_dict()
    np.testing.assert_allclose(record["pose"], estimate.pose, atol=1e-6)
    np.testing.assert_allclose(record["rough_pose"], estimate.rough_pose, atol=1e-6)
    assert np.array(record["pose"]).shape == (4, 4)
    np.testing.assert_allclose(record["xyz_mm"], [41.25, 52.5, 17.125], atol=1e-4)
    np.testing.assert_allclose(record["kuka_abc_deg"], [30.0, 20.0, 10.0], atol=1e-4)
    np.testing.assert_allclose(record["quaternion_wxyz"], quaternion_wxyz(estimate.pose), atol=1e-6)
    assert record["template"] == 1234
    assert record["ncc"] == pytest.approx(0.8412, abs=1e-4)
    assert record["confidence"] == pytest.approx(0.953, abs=1e-4)
    assert record["segmentation"] == 2
