import math

import numpy as np
import pytest
import trimesh

from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig, VirtualIVC3D

CAL = Calibration()  # 200 x 200 px at 0.5 mm
FLOOR_Z = 10.0


def floor():
    slab = trimesh.creation.box((100.0, 100.0, FLOOR_Z))
    slab.apply_translation((49.75, 49.75, FLOOR_Z / 2))
    return slab


def box(size, centre):
    b = trimesh.creation.box(size)
    b.apply_translation(centre)
    return b


# Edges half-way between pixel centres, so that every pixel is clearly on or off the box.
BOX = box((20.0, 15.0, 8.0), (50.25, 40.25, FLOOR_Z + 4.0))   # x 40.25..60.25, y 32.75..47.75


def ideal(**kw):
    return VirtualIVC3D(CAL, IVC3DConfig(**kw).noise_free())


def test_box_of_known_size_comes_back_at_its_height_and_footprint():
    vs = ideal().scan([floor(), BOX])
    on_box = vs.hit_id == 1
    rows, cols = np.nonzero(on_box)
    assert (cols.min(), cols.max()) == (81, 120)   # x 40.5 .. 60.0 mm
    assert (rows.min(), rows.max()) == (66, 95)    # y 33.0 .. 47.5 mm
    assert on_box.sum() == 40 * 30
    np.testing.assert_allclose(vs.scan.heights[on_box], FLOOR_Z + 8.0, atol=CAL.z_scale_mm / 2)


@pytest.mark.parametrize("side", [1, -1])
def test_occlusion_lies_on_the_side_away_from_the_camera(side):
    angle = 30.0
    vs = ideal(camera_side=side, triangulation_angle_deg=angle).scan([floor(), BOX])
    occluded_rows = np.unique(np.nonzero(vs.camera_occlusion)[0])
    shadow_mm = 8.0 * math.tan(math.radians(angle))  # the box hides this much floor from the camera
    if side == 1:   # camera toward +y: the floor just before the box's -y face is hidden
        expected = np.arange(66 - round(shadow_mm / CAL.y_pitch_mm), 66)
    else:
        expected = np.arange(96, 96 + round(shadow_mm / CAL.y_pitch_mm))
    np.testing.assert_array_equal(occluded_rows, expected)
    assert np.isnan(vs.scan.heights[vs.camera_occlusion]).all()
    assert not vs.laser_shadow.any()   # a parallel laser sheet casts no shadow


def test_fan_laser_casts_shadows_sideways_away_from_the_line_middle():
    tower = box((6.0, 6.0, 30.0), (20.25, 50.25, FLOOR_Z + 15.0))   # left of the middle x = 49.75
    vs = ideal(laser_standoff_mm=200.0).scan([floor(), tower])
    cols = np.unique(np.nonzero(vs.laser_shadow)[1])
    assert cols.size > 0 and cols.max() < 20.25 / 0.5 - 5   # the shadow falls toward -x, outside the tower


def test_steep_faces_drop_out_and_flat_ones_do_not():
    tilted = trimesh.creation.box((30.0, 30.0, 30.0))
    tilted.apply_transform(trimesh.transformations.rotation_matrix(np.radians(78), [0, 1, 0]))
    tilted.apply_translation((50.25, 50.25, FLOOR_Z))   # half sunk into the floor: faces at 78 and 12 degrees
    vs = VirtualIVC3D(CAL, IVC3DConfig(spike_count=(0, 0))).scan([floor(), tilted], rng=1)
    slope = np.degrees(np.arctan(np.abs(np.gradient(vs.surface, CAL.x_pitch_mm, axis=1))))
    on = (vs.hit_id == 1) & ~vs.camera_occlusion
    steep = on & (np.abs(slope - 78) < 1)
    flat = on & (np.abs(slope - 12) < 1)
    assert steep.sum() > 100 and flat.sum() > 100
    # incidence on the steep face: 78 deg to the laser, 79.6 deg to the camera: p = (79.6 - 70) / 15
    assert vs.dropout[steep].mean() == pytest.approx(0.64, abs=0.1)
    assert not vs.dropout[flat].any()


def test_noise_and_spikes_follow_the_config():
    cfg = IVC3DConfig(noise_sigma_mm=0.05, spike_count=(2, 2), spike_area_px=(30, 60), spike_height_mm=(20, 30))
    vs = VirtualIVC3D(CAL, cfg).scan([floor(), BOX], rng=3)
    ok = vs.measured & ~vs.spikes
    residual = vs.scan.heights[ok] - vs.surface[ok]
    assert residual.std() == pytest.approx(0.05, rel=0.1)
    assert abs(residual.mean()) < 0.005
    assert 2 * 20 <= vs.spikes.sum() <= 2 * 60 + 10
    assert np.nanmin(vs.scan.heights[vs.spikes] - vs.surface[vs.spikes]) > 15


def test_same_seed_same_scan_other_seed_other_noise():
    sensor = VirtualIVC3D(CAL, IVC3DConfig())
    a, b, c = (sensor.scan([floor(), BOX], rng=s).scan.heights for s in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.nan_to_num(a), np.nan_to_num(c))


def test_config_is_checked():
    with pytest.raises(ValueError, match="triangulation_angle_deg"):
        IVC3DConfig(triangulation_angle_deg=95)
    with pytest.raises(ValueError, match="camera_side"):
        IVC3DConfig(camera_side=0)
