"""The compiled point-to-plane ICP (`registration.icp`) against Open3D's, on surfaces that do and do not pin a pose."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from registration.icp import PointGrid, point_to_plane_icp


def motion(rotvec_deg, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    m[:3, 3] = translation
    return m


def sampled(mesh: trimesh.Trimesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, float), np.asarray(mesh.face_normals, float)[faces]


def open3d_icp(source, target, normals, distance, init, kernel, converged, iterations):
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    tgt.normals = o3d.utility.Vector3dVector(normals)
    limit = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        result = reg.registration_icp(src, tgt, distance, init,
                                      reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel)),
                                      reg.ICPConvergenceCriteria(relative_fitness=converged, relative_rmse=converged,
                                                                 max_iteration=iterations))
    finally:
        o3d.utility.set_max_threads(limit)
    return np.asarray(result.transformation), result.fitness, result.inlier_rmse, np.asarray(result.correspondence_set)


@pytest.fixture(scope="module")
def box_corner():
    """Three faces of a box, as a scanner sees a part's top and two sides: every motion is observed."""
    box = trimesh.creation.box((20.0, 14.0, 8.0))
    facing = box.face_normals @ np.array([0.3, 0.4, 0.87]) > 0.0
    return sampled(box.submesh([np.nonzero(facing)[0]], append=True), 3000, seed=3)


@pytest.mark.parametrize("distance", [2.0, 1.0, 0.5])
def test_the_compiled_icp_is_open3ds_where_the_surface_pins_the_pose(box_corner, distance):
    target, normals = box_corner
    rng = np.random.default_rng(11)
    truth = motion([1.5, -1.0, 2.0], [0.3, -0.2, 0.15])            # target -> source
    source = target[rng.choice(len(target), 600, replace=False)] @ truth[:3, :3].T + truth[:3, 3]
    source += rng.normal(0.0, 0.03, source.shape)
    init = np.eye(4)
    ours = point_to_plane_icp(source, target, normals, 2.0, init, 0.5, 1e-6, 30)
    theirs = open3d_icp(source, target, normals, 2.0, init, 0.5, 1e-6, 30)
    np.testing.assert_allclose(ours[0], theirs[0], atol=1e-9)
    assert ours[1] == pytest.approx(theirs[1], abs=1e-12) and ours[2] == pytest.approx(theirs[2], abs=1e-9)
    np.testing.assert_array_equal(ours[3], theirs[3])
    # and a round at each distance from there, as `refine_pose` runs them
    ours = point_to_plane_icp(source, target, normals, distance, ours[0], 0.5, 1e-4, 30)
    theirs = open3d_icp(source, target, normals, distance, theirs[0], 0.5, 1e-4, 30)
    np.testing.assert_allclose(ours[0], theirs[0], atol=1e-9)
    # the motion found undoes the one applied, to the noise
    recovered = ours[0] @ truth
    assert np.abs(recovered[:3, 3]).max() < 0.02
    assert np.degrees(Rotation.from_matrix(recovered[:3, :3]).magnitude()) < 0.1


def test_a_flat_face_moves_the_part_only_across_itself():
    # a plate's top alone observes its height and its tilt, not where it lies in its own plane nor its turn about
    # the normal: those motions are the least-norm solution's null space, and the pose keeps them as given
    plate = trimesh.creation.box((30.0, 20.0, 2.0))
    top = plate.submesh([np.nonzero(plate.face_normals[:, 2] > 0.9)[0]], append=True)
    target, normals = sampled(top, 2000, seed=5)
    rng = np.random.default_rng(2)
    source = target[rng.choice(len(target), 400, replace=False)] + [0.0, 0.0, 0.4]   # lifted 0.4 mm
    init = motion([0.0, 0.0, 3.0], [1.2, -0.7, 0.0])        # slid and turned in the plane: the scan cannot tell
    transformation, fitness, rmse, pairs = point_to_plane_icp(source, target, normals, 2.0, init, 1.0, 1e-6, 30)
    np.testing.assert_allclose(transformation[:2, 3], init[:2, 3], atol=1e-9)      # no slide
    np.testing.assert_allclose(transformation[:3, :3], init[:3, :3], atol=1e-9)    # no turn
    assert transformation[2, 3] == pytest.approx(-0.4, abs=1e-6)                   # the lift undone
    assert fitness == 1.0 and rmse < 0.5 and len(pairs) == len(source)


def test_the_same_points_give_the_same_pose(box_corner):
    target, normals = box_corner
    source = target[::5] @ motion([0.5, 0.5, 0.5], [0.1, 0.1, 0.1])[:3, :3].T
    first = point_to_plane_icp(source, target, normals, 1.0, np.eye(4), 0.5, 1e-4, 30)
    again = point_to_plane_icp(source.copy(), target.copy(), normals.copy(), 1.0, np.eye(4), 0.5, 1e-4, 30)
    assert first[0].tobytes() == again[0].tobytes() and np.array_equal(first[3], again[3])


def test_points_out_of_reach_pair_with_nothing(box_corner):
    target, normals = box_corner
    far = target[:50] + [0.0, 0.0, 100.0]
    transformation, fitness, rmse, pairs = point_to_plane_icp(far, target, normals, 2.0, np.eye(4), 0.5, 1e-4, 30)
    assert fitness == 0.0 and rmse == 0.0 and len(pairs) == 0
    np.testing.assert_array_equal(transformation, np.eye(4))


def test_an_empty_side_pairs_nothing_and_gives_the_start_back_as_open3d_does(box_corner):
    # `refine_pose` may be handed no scan points (a pose whose footprint the scan does not reach)
    target, normals = box_corner
    init = motion([1.0, 2.0, 3.0], [0.5, 0.0, -0.5])
    for source, points, point_normals in ((np.zeros((0, 3)), target, normals),
                                          (target[:10], np.zeros((0, 3)), np.zeros((0, 3)))):
        transformation, fitness, rmse, pairs = point_to_plane_icp(source, points, point_normals, 1.0, init, 0.5,
                                                                  1e-4, 30)
        np.testing.assert_array_equal(transformation, init)
        assert fitness == 0.0 and rmse == 0.0 and pairs.shape == (0, 2)
    theirs = open3d_icp(np.zeros((0, 3)), target, normals, 1.0, init, 0.5, 1e-4, 30)
    np.testing.assert_allclose(theirs[0], init)
    assert theirs[1] == 0.0


@pytest.mark.parametrize("radius", [0.3, 1.0, 2.0])
def test_a_point_grid_gives_the_kd_trees_distances_within_its_radius(box_corner, radius):
    from scipy.spatial import cKDTree

    target = box_corner[0]
    grid = PointGrid(target, 2.0)
    rng = np.random.default_rng(5)
    queries = target[rng.choice(len(target), 2000)] + rng.normal(0.0, 1.0, (2000, 3))     # near it and far
    expected, _ = cKDTree(target).query(queries, distance_upper_bound=radius)
    found = grid.distances(queries, radius)
    np.testing.assert_array_equal(np.isinf(found), np.isinf(expected))
    assert np.isfinite(found).sum() > 100
    np.testing.assert_allclose(found[np.isfinite(found)], expected[np.isfinite(expected)], rtol=0, atol=1e-12)


def test_a_point_grid_refuses_a_radius_past_its_cell_and_an_empty_set(box_corner):
    grid = PointGrid(box_corner[0], 1.0)
    with pytest.raises(ValueError, match="larger than the grid's cell"):
        grid.distances(np.zeros((1, 3)), grid.cell_mm + 0.5)
    with pytest.raises(ValueError, match="at least one point"):
        PointGrid(np.zeros((0, 3)), 1.0)
