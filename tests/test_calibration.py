"""Tests for scanner.calibration: thesis defaults, JSON round-trip and validation."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from scanner.calibration import Calibration, CalibrationError

THESIS = {
    "pulses_per_mm": 86.916,
    "profile_distance_mm": 0.5,
    "pulses_per_profile": 43.458,
    "number_of_profiles": 200,
    "x_resolution_mm": 0.5,
    "width_px": 200,
    "z_scale_mm": 0.01,
    "z_offset_mm": 0.0,
}

POSITIVE_KEYS = ("pulses_per_mm", "profile_distance_mm", "pulses_per_profile",
                 "number_of_profiles", "x_resolution_mm", "width_px", "z_scale_mm")


def write_json(path, data):
    path.write_text(json.dumps(data))
    return path


# -- thesis defaults -----------------------------------------------------------------

def test_defaults_are_the_thesis_settings():
    cal = Calibration()
    assert cal.pulses_per_mm == 86.916
    assert cal.profile_distance_mm == 0.5
    assert cal.pulses_per_profile == pytest.approx(43.458, rel=1e-12)
    assert cal.number_of_profiles == 200
    assert cal.width_px == 200
    assert cal.x_resolution_mm == 0.5
    assert cal.z_scale_mm == 0.01
    assert cal.z_offset_mm == 0.0


def test_defaults_give_half_millimetre_pitch_and_100_mm_scan():
    cal = Calibration()
    assert cal.y_pitch_mm == pytest.approx(0.5, rel=1e-12)
    assert cal.x_pitch_mm == 0.5
    assert 1 / cal.y_pitch_mm == pytest.approx(2.0)  # 2 px per mm
    assert cal.shape == (200, 200)
    assert cal.extent_mm == pytest.approx((100.0, 100.0))
    assert cal.z_max_mm == pytest.approx(655.35)


def test_y_pitch_is_pulses_per_profile_over_pulses_per_mm():
    # 25.02 agrees with 100 * 0.25 = 25 within the rounding tolerance; the pitch
    # must follow the encoder values, not profile_distance_mm.
    cal = Calibration(pulses_per_mm=100.0, profile_distance_mm=0.25, pulses_per_profile=25.02)
    assert cal.y_pitch_mm == pytest.approx(0.2502, rel=1e-12)


def test_thesis_dict_builds_the_default_calibration():
    assert Calibration.from_dict(THESIS) == Calibration()


# -- JSON round trip ---------------------------------------------------------------

def test_save_load_round_trip(tmp_path):
    cal = Calibration(pulses_per_mm=100.0, profile_distance_mm=0.25, number_of_profiles=37,
                      x_resolution_mm=0.4, width_px=53, z_scale_mm=0.02, z_offset_mm=-3.5)
    path = cal.save(tmp_path / "cal.json")
    assert path == tmp_path / "cal.json"
    data = json.loads(path.read_text())
    assert set(data) == set(THESIS)
    assert data["pulses_per_profile"] == pytest.approx(25.0)
    loaded = Calibration.load(path)
    assert loaded == cal
    assert loaded.y_pitch_mm == pytest.approx(0.25)
    assert loaded.shape == (37, 53)


def test_load_accepts_a_path_string(tmp_path):
    path = Calibration().save(tmp_path / "cal.json")
    assert Calibration.load(str(path)) == Calibration()


def test_pulses_per_profile_omitted_is_derived(tmp_path):
    data = dict(THESIS, pulses_per_mm=120.0, profile_distance_mm=0.3)
    del data["pulses_per_profile"]
    cal = Calibration.load(write_json(tmp_path / "cal.json", data))
    assert cal.pulses_per_profile == pytest.approx(36.0, rel=1e-12)
    assert cal.y_pitch_mm == pytest.approx(0.3, rel=1e-12)


def test_pulses_per_profile_omitted_in_constructor_is_derived():
    cal = Calibration(pulses_per_mm=200.0, profile_distance_mm=0.1)
    assert cal.pulses_per_profile == pytest.approx(20.0, rel=1e-12)


def test_integer_valued_counts_become_int():
    cal = Calibration.from_dict(dict(THESIS, number_of_profiles=150.0, width_px=120.0))
    assert cal.shape == (150, 120)
    assert isinstance(cal.number_of_profiles, int) and isinstance(cal.width_px, int)


def test_with_shape_keeps_the_rest():
    cal = Calibration(x_resolution_mm=0.4, z_scale_mm=0.02).with_shape((12, 34))
    assert cal.shape == (12, 34)
    assert cal.x_resolution_mm == 0.4 and cal.z_scale_mm == 0.02
    assert cal.y_pitch_mm == pytest.approx(0.5)


# -- validation ----------------------------------------------------------------------

@pytest.mark.parametrize("key", POSITIVE_KEYS)
@pytest.mark.parametrize("value", [0, -2])
def test_non_positive_value_is_rejected_naming_key_and_value(tmp_path, key, value):
    data = dict(THESIS, **{key: value})
    path = write_json(tmp_path / "cal.json", data)
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: {key} must be a positive .*got {value}$"):
        Calibration.load(path)


@pytest.mark.parametrize("key", POSITIVE_KEYS)
def test_non_positive_value_in_constructor_is_rejected(key):
    with pytest.raises(CalibrationError, match=rf"{key} must be a positive .*got -1"):
        Calibration(**{key: -1})


def test_pulses_per_profile_disagreeing_with_product(tmp_path):
    path = write_json(tmp_path / "cal.json", dict(THESIS, pulses_per_profile=50.0))
    with pytest.raises(CalibrationError,
                       match=rf"{re.escape(str(path))}: pulses_per_profile 50\.0 disagrees with "
                             r"pulses_per_mm \* profile_distance_mm = 43\.458"):
        Calibration.load(path)


def test_pulses_per_profile_rounded_to_three_decimals_is_accepted():
    cal = Calibration.from_dict(dict(THESIS, pulses_per_mm=86.9163, pulses_per_profile=43.458))
    assert cal.pulses_per_profile == 43.458


def test_missing_key(tmp_path):
    data = dict(THESIS)
    del data["z_scale_mm"]
    path = write_json(tmp_path / "cal.json", data)
    with pytest.raises(CalibrationError, match=rf"{re.escape(str(path))}: missing key 'z_scale_mm'"):
        Calibration.load(path)


def test_unknown_key(tmp_path):
    path = write_json(tmp_path / "cal.json", dict(THESIS, exposure_us=400))
    with pytest.raises(CalibrationError, match=rf"{re.escape(str(path))}: unknown key 'exposure_us'"):
        Calibration.load(path)


@pytest.mark.parametrize("key, value", [
    ("pulses_per_mm", "86.916"),
    ("x_resolution_mm", None),
    ("number_of_profiles", "200"),
    ("width_px", True),
    ("width_px", 200.5),
    ("z_offset_mm", "zero"),
    ("z_scale_mm", [0.01]),
])
def test_non_number_is_rejected_naming_key_and_value(key, value):
    with pytest.raises(CalibrationError, match=rf"^cal\.json: {key} must be a .*got {re.escape(repr(value))}$"):
        Calibration.from_dict(dict(THESIS, **{key: value}), source="cal.json")


def test_numpy_scalars_are_numbers():
    cal = Calibration(number_of_profiles=np.int32(80), width_px=np.int64(120), z_scale_mm=np.float32(0.02))
    assert cal.shape == (80, 120)
    assert cal.z_scale_mm == pytest.approx(0.02)


@pytest.mark.parametrize("key", ["pulses_per_mm", "number_of_profiles"])
def test_integer_too_large_for_a_float_is_a_calibration_error(tmp_path, key):
    text = json.dumps(dict(THESIS, **{key: 12345})).replace("12345", "1" + "0" * 400)
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: {key} "):
        Calibration.load(path)


def test_json_that_is_not_an_object(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text("[1, 2, 3]")
    with pytest.raises(CalibrationError, match=rf"{re.escape(str(path))}: expected a JSON object, got list"):
        Calibration.load(path)


def test_file_that_is_not_json(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text("pulses_per_mm = 86.916\n")
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: not valid JSON"):
        Calibration.load(path)


def test_binary_file_is_not_json(tmp_path):
    path = tmp_path / "cal.json"
    path.write_bytes(bytes([0xFF, 0xFE, 0x00, 0x81, 0x9C]) * 10)
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: not valid JSON"):
        Calibration.load(path)


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nowhere" / "cal.json"
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: calibration file not found$"):
        Calibration.load(path)


# -- check_image ---------------------------------------------------------------------

def test_check_image_accepts_matching_shape():
    Calibration().check_image((200, 200), "scan.png")
    Calibration().with_shape((10, 20)).check_image((10, 20))


def test_check_image_width_disagrees():
    with pytest.raises(CalibrationError,
                       match=r"^scan\.png: image width 180 px disagrees with calibration width_px 200$"):
        Calibration().check_image((200, 180), "scan.png")


def test_check_image_rows_disagree():
    with pytest.raises(CalibrationError,
                       match=r"^scan\.png: image has 150 rows but the calibration has number_of_profiles 200$"):
        Calibration().check_image((150, 200), "scan.png")


def test_check_image_needs_two_dimensions():
    with pytest.raises(CalibrationError, match=r"scan\.png: a range image has 2 dimensions, got shape \(200, 200, 3\)"):
        Calibration().check_image((200, 200, 3), "scan.png")


def test_a_folder_is_not_a_calibration(tmp_path):
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(tmp_path))}: is a folder"):
        Calibration.load(tmp_path)
