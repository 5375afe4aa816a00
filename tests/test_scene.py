
import numpy as np
import pytest

from scanner.io import read_scan
from scanner.ivc3d import IVC3DConfig, cast_down, raycasting_scene
from scanner.pile import Bin, Pile
from scanner.scan import pixel_coordinates
from scanner.scene import SceneConfig, load_ground_truth, simulate_piles, simulate_sequence

SMALL = SceneConfig(parts=6, bin=Bin((50.0, 50.0), (60.0, 60.0)))


@pytest.fixture(scope="module")
def written(tmp_path_factory, bolt):
    folder = tmp_path_factory.mktemp("scenes")
    scene = next(simulate_piles(1, seed=11, config=SMALL, part=bolt))
    return scene, scene.write(folder)


def test_settled_parts_rest_inside_the_bin_on_the_floor_or_on_each_other(written, bolt):
    scene, _ = written
    bin = SMALL.resolved_bin()
    for pose in scene.poses:
        vertices = bolt.mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        assert vertices[:, 2].min() > bin.floor_z_mm - 0.5            # not sunk through the floor
        assert np.all(np.abs(vertices[:, :2] - bin.centre_mm) < np.array(bin.inner_size_mm) / 2 + 0.5)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
    # settled: at least one part lies on the floor, none floats
    lows = [(bolt.mesh.vertices @ p[:3, :3].T + p[:3, 3])[:, 2].min() for p in scene.poses]
    assert min(lows) < bin.floor_z_mm + 0.5


def test_ideal_render_at_ground_truth_poses_equals_the_noise_free_scan(tmp_path, bolt):
    config = SceneConfig(parts=6, bin=SMALL.bin, sensor=IVC3DConfig().noise_free())
    scene = next(simulate_piles(1, seed=4, config=config, part=bolt))
    png = scene.write(tmp_path)
    scan, truth = read_scan(png), load_ground_truth(png)
    instances = [bolt.mesh.copy().apply_transform(r["pose"]) for r in truth["instances"]]
    x, y = pixel_coordinates(scan.shape, scan.calibration)
    render, _, _ = cast_down(raycasting_scene(instances + [config.resolved_bin().floor_mesh()]), x, y, 200.0)
    valid = scan.valid
    inside = (np.abs(x - 50) < 30) & (np.abs(y - 50) < 30)
    assert valid[inside].mean() > 0.8
    # poses are rounded to 1e-6 in the file and heights quantized to 0.01 mm
    np.testing.assert_allclose(scan.heights[valid], render[valid], atol=scan.calibration.z_scale_mm / 2 + 1e-3)


def test_ground_truth_describes_every_instance(written):
    scene, png = written
    truth = load_ground_truth(png)
    assert truth["part"] == "M8x16" and len(truth["instances"]) == 6
    for record, pose in zip(truth["instances"], scene.poses):
        np.testing.assert_allclose(record["pose"], pose, atol=1e-6)
        assert record["visible_px"] == int(((scene.virtual.hit_id == record["id"]) & scene.virtual.measured
                                            & ~scene.virtual.spikes).sum())
        assert 0.0 <= record["visible_fraction"] <= 1.0
        assert record["pickable"] == (record["covered_fraction"] <= SMALL.covered_tolerance
                                      and record["visible_px"] > 0)
    tops = {r["id"]: r["top_z_mm"] for r in truth["instances"] if r["top_z_mm"] is not None}
    assert truth["topmost"] == max(tops, key=tops.get)
    order = truth["pick_order"]
    assert order and all(truth["instances"][i]["pickable"] for i in order)
    assert [tops[i] for i in order] == sorted((tops[i] for i in order), reverse=True)


def test_a_part_lying_on_another_covers_it():
    # two bolts crossed, one on top of the other, no physics: the lower one is covered
    from scanner.parts import bundled_bolt
    from scanner.scene import scan_pile

    bolt = bundled_bolt()
    lying = np.eye(4)
    lying[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]   # axis along x
    low, high = lying.copy(), lying.copy()
    low[:3, 3] = (50, 50, 10 + 6.5)
    high[:3, :3] = lying[:3, :3] @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]])  # turned to lie along y
    high[:3, 3] = (50, 50, 10 + 6.5 + 8.0)
    scene = scan_pile(bolt, np.array([low, high]), SMALL, rng=0)
    low_rec, high_rec = scene.truth["instances"]
    assert high_rec["pickable"] and not low_rec["pickable"]
    assert low_rec["covered_fraction"] > 0.1 and high_rec["covered_fraction"] == 0.0
    assert scene.truth["topmost"] == 1 and scene.truth["pick_order"] == [1]


def test_same_seed_writes_the_same_files(tmp_path, bolt):
    for folder in ("a", "b"):
        for scene in simulate_piles(2, seed=3, config=SceneConfig(parts=4, bin=SMALL.bin), part=bolt):
            scene.write(tmp_path / folder)
    for name in ("pile0000.png", "pile0000.gt.json", "pile0001.png", "pile0001.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "pile0000.png").read_bytes() != (tmp_path / "a" / "pile0001.png").read_bytes()


def test_sequence_empties_the_bin_one_part_per_scan(bolt):
    scenes = list(simulate_sequence(seed=2, config=SceneConfig(parts=3, bin=SMALL.bin), part=bolt))
    assert [len(s.truth["instances"]) for s in scenes] == [3, 2, 1]
    assert [s.truth["sequence_step"] for s in scenes] == [0, 1, 2]


def test_bin_walls_show_as_a_rim_above_the_parts(bolt):
    scene = next(simulate_piles(1, seed=1, config=SceneConfig(parts=4, bin=SMALL.bin, bin_walls=True), part=bolt))
    bin = SMALL.resolved_bin()
    heights = scene.scan.heights
    rim = np.abs(heights - bin.rim_z_mm) < 0.3
    assert rim.sum() > 4 * 50                              # four wall tops, several px wide
    assert np.nanmax(heights[~scene.virtual.spikes]) == pytest.approx(bin.rim_z_mm, abs=0.3)
    tops = [r["top_z_mm"] for r in scene.truth["instances"] if r["top_z_mm"]]
    assert max(tops) < bin.rim_z_mm


def test_standing_parts_stand(bolt):
    pile = Pile(bolt, SMALL.resolved_bin())
    poses = pile.drop(3, rng=5, standing=3)
    axes = poses[:, :3, 2]
    assert np.all(np.abs(axes[:, 2]) > 0.99)
    with pytest.raises(ValueError, match="standing"):
        pile.drop(1, rng=0, standing=2)
