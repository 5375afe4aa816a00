"""Tests for scanner.io: every reader round-trips with write_scan; bad input fails clearly."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from scanner.calibration import Calibration, CalibrationError
from scanner.io import SCAN_SUFFIXES, calibration_path, read_scan, write_scan
from scanner.scan import Scan, ScanError

# A calibration unlike the defaults, so that reading it back is visible in the result.
CAL = Calibration(pulses_per_mm=100.0, profile_distance_mm=0.25, number_of_profiles=20,
                  x_resolution_mm=0.4, width_px=30, z_scale_mm=0.02, z_offset_mm=-5.0)


@pytest.fixture
def scan():
    rng = np.random.default_rng(0)
    heights = rng.uniform(1.0, 50.0, CAL.shape)
    heights[rng.random(CAL.shape) < 0.15] = np.nan
    heights[0, 0] = np.nan          # a missing corner
    heights[-1, -1] = 42.0          # the last pixel is valid (fixes the point-cloud extent)
    return Scan(heights, CAL, source="fixture")


def png_bytes(raw):
    ok, buffer = cv2.imencode(".png", raw)
    assert ok
    return buffer.tobytes()


def path_re(path):
    return re.escape(str(path))


# -- round trips -----------------------------------------------------------------------

@pytest.mark.parametrize("suffix, atol", [
    (".png", CAL.z_scale_mm / 2),
    (".tif", CAL.z_scale_mm / 2),
    (".csv", 1e-4),
    (".txt", 1e-4),
    (".npy", 0.0),
    (".ply", 1e-4),
    (".pcd", 1e-4),
])
def test_round_trip(tmp_path, scan, suffix, atol):
    path = write_scan(scan, tmp_path / f"scan{suffix}")
    assert path == tmp_path / f"scan{suffix}"
    assert path.stat().st_size > 0
    back = read_scan(path)
    assert back.source == str(path)
    assert back.shape == scan.shape
    assert back.calibration == CAL
    np.testing.assert_array_equal(np.isnan(back.heights), np.isnan(scan.heights))
    error = np.nanmax(np.abs(back.heights - scan.heights))
    assert error <= atol + 1e-9
    if suffix in (".png", ".tif"):
        assert error > 0   # quantised to z_scale_mm: the tolerance is the one that matters


def test_npy_round_trip_is_exact(tmp_path, scan):
    back = read_scan(write_scan(scan, tmp_path / "scan.npy"))
    np.testing.assert_array_equal(back.heights, scan.heights)


def test_png_stores_raw_16_bit_values(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == CAL.shape
    np.testing.assert_array_equal(raw == 0, np.isnan(scan.heights))
    np.testing.assert_array_equal(raw, scan.to_raw())


@pytest.mark.parametrize("suffix", [".png", ".csv", ".npy", ".ply"])
def test_calibration_is_written_beside_and_read_back(tmp_path, scan, suffix):
    path = write_scan(scan, tmp_path / "sub" / f"0001{suffix}")
    beside = tmp_path / "sub" / "0001.json"
    assert calibration_path(path) == beside
    assert beside.is_file()
    assert Calibration.load(beside) == CAL
    assert json.loads(beside.read_text())["x_resolution_mm"] == 0.4
    assert read_scan(path).calibration == CAL


def test_write_without_calibration_then_read_with_explicit_one(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png", write_calibration=False)
    assert not calibration_path(path).exists()
    cal_file = CAL.save(tmp_path / "folder-calibration.json")
    for calibration in (CAL, cal_file, str(cal_file)):
        back = read_scan(path, calibration)
        assert back.calibration == CAL
        np.testing.assert_array_equal(np.isnan(back.heights), np.isnan(scan.heights))


def test_matlab_csv_reads_as_heights_with_missing_pixels(tmp_path):
    path = tmp_path / "matlab.csv"
    path.write_text("12.5,NaN,13.25,0\n"
                    "0,14,1.5e+01,16.125\n"
                    "17,18,NaN,19.5\n")
    scan = read_scan(path)
    expected = np.array([[12.5, np.nan, 13.25, np.nan],
                         [np.nan, 14.0, 15.0, 16.125],
                         [17.0, 18.0, np.nan, 19.5]])
    np.testing.assert_array_equal(scan.heights, expected)
    # no calibration beside: the thesis calibration with the matrix's shape
    assert scan.calibration == Calibration().with_shape((3, 4))
    assert scan.valid.sum() == 8


def test_matlab_csv_with_windows_line_endings(tmp_path):
    path = tmp_path / "matlab.csv"
    path.write_bytes(b"1,2,NaN\r\n3,0,4\r\n")
    np.testing.assert_array_equal(read_scan(path).heights, [[1, 2, np.nan], [3, np.nan, 4]])


def test_whitespace_separated_txt(tmp_path):
    path = tmp_path / "heights.txt"
    path.write_text("  1.0   2.5  NaN\n4.0 0 6.25\n\n7   8  9\n")
    scan = read_scan(path)
    np.testing.assert_array_equal(scan.heights, [[1.0, 2.5, np.nan], [4.0, np.nan, 6.25], [7.0, 8.0, 9.0]])
    assert scan.shape == (3, 3)


def test_tab_separated_txt(tmp_path):
    path = tmp_path / "heights.txt"
    path.write_text("1\t2\n3\tNaN\n")
    np.testing.assert_array_equal(read_scan(path).heights, [[1, 2], [3, np.nan]])


def test_npy_zero_means_missing(tmp_path):
    path = tmp_path / "h.npy"
    np.save(path, np.array([[0, 3], [4, 5]], dtype=np.int32))
    np.testing.assert_array_equal(read_scan(path).heights, [[np.nan, 3.0], [4.0, 5.0]])


def test_point_cloud_without_calibration_uses_thesis_pitch(tmp_path):
    import open3d as o3d

    points = np.array([[0.0, 0.0, 3.0], [1.0, 0.5, 4.0], [1.0, 0.5, 6.0], [2.0, 1.5, 5.0]])
    path = tmp_path / "other.ply"
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    scan = read_scan(path)
    assert scan.shape == (4, 5)   # y up to 1.5 mm / 0.5 -> row 3, x up to 2 mm / 0.5 -> col 4
    assert scan.heights[0, 0] == 3.0
    assert scan.heights[1, 2] == 6.0   # the highest point per pixel
    assert scan.heights[3, 4] == 5.0
    assert scan.valid.sum() == 3


# -- bad input ---------------------------------------------------------------------------

def test_wrong_bit_depth(tmp_path):
    path = tmp_path / "eight.png"
    assert cv2.imwrite(str(path), np.full(CAL.shape, 100, dtype=np.uint8))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: wrong bit depth: 8-bit .*16-bit"):
        read_scan(path, CAL)


def test_three_channel_png(tmp_path):
    path = tmp_path / "colour.png"
    assert cv2.imwrite(str(path), np.full(CAL.shape + (3,), 1000, dtype=np.uint16))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: a range image has one channel, got 3 channels"):
        read_scan(path, CAL)


@pytest.mark.parametrize("suffix", SCAN_SUFFIXES)
def test_empty_file(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    path.touch()
    CAL.save(calibration_path(path))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: file is empty$"):
        read_scan(path)


def test_all_missing_image(tmp_path):
    path = tmp_path / "zeros.png"
    assert cv2.imwrite(str(path), np.zeros(CAL.shape, dtype=np.uint16))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: the scan has no valid pixels"):
        read_scan(path, CAL)


@pytest.mark.parametrize("suffix, content", [(".csv", "0,NaN\nnan,0\n"), (".txt", "0 0\n0 0\n")])
def test_all_missing_text(tmp_path, suffix, content):
    path = tmp_path / f"missing{suffix}"
    path.write_text(content)
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: the scan has no valid pixels"):
        read_scan(path)


def test_image_width_disagrees_with_calibration(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png", write_calibration=False)
    wide = CAL.with_shape((20, 32))
    with pytest.raises(CalibrationError,
                       match=rf"^{path_re(path)}: image width 30 px disagrees with calibration width_px 32$"):
        read_scan(path, wide)


def test_image_rows_disagree_with_calibration_beside(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png", write_calibration=False)
    CAL.with_shape((25, 30)).save(calibration_path(path))
    with pytest.raises(CalibrationError,
                       match=rf"^{path_re(path)}: image has 20 rows but the calibration has number_of_profiles 25$"):
        read_scan(path)


def test_csv_shape_disagrees_with_calibration_beside(tmp_path, scan):
    path = tmp_path / "scan.csv"
    path.write_text("1,2,3\n4,5,6\n")
    CAL.save(calibration_path(path))
    with pytest.raises(CalibrationError, match=rf"^{path_re(path)}: image width 3 px disagrees"):
        read_scan(path)


def test_corrupt_png(tmp_path):
    path = tmp_path / "noise.png"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: cannot decode the image \(corrupt or truncated file\)"):
        read_scan(path, CAL)


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_truncated_image(tmp_path, scan, suffix):
    full = write_scan(scan, tmp_path / f"full{suffix}")
    data = full.read_bytes()
    path = tmp_path / f"half{suffix}"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: cannot decode the image \(corrupt or truncated"):
        read_scan(path, CAL)


def test_truncated_csv(tmp_path):
    path = tmp_path / "cut.csv"
    path.write_text("1.0,2.0,3.0\n4.0,5.0,6.0\n7.0,8.")
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: line 3 has 2 values, line 1 has 3 "
                                        r"\(truncated or ragged matrix\)"):
        read_scan(path)


def test_ragged_csv_cut_after_a_comma(tmp_path):
    path = tmp_path / "cut.csv"
    path.write_text("1.0,2.0,3.0\n4.0,5.0,")
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: line 2 is not a row of numbers: '4\.0,5\.0,'"):
        read_scan(path)


def test_csv_with_text(tmp_path):
    path = tmp_path / "header.csv"
    path.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: line 1 is not a row of numbers: 'x,y,z'"):
        read_scan(path)


def test_binary_csv(tmp_path):
    path = tmp_path / "binary.csv"
    path.write_bytes(bytes([0xFF, 0xFE, 0xFA, 0x80]) * 64)
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: not a text height matrix"):
        read_scan(path)


def test_blank_text_file(tmp_path):
    path = tmp_path / "blank.txt"
    path.write_text("\n   \n\n")
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: file holds no numbers"):
        read_scan(path)


def test_corrupt_npy(tmp_path):
    path = tmp_path / "noise.npy"
    path.write_bytes(np.random.default_rng(0).bytes(512))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: cannot read the \.npy array \(corrupt or truncated"):
        read_scan(path)


def test_truncated_npy(tmp_path, scan):
    full = write_scan(scan, tmp_path / "full.npy")
    data = full.read_bytes()
    path = tmp_path / "half.npy"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: cannot read the \.npy array \(corrupt or truncated"):
        read_scan(path)


def test_3d_npy(tmp_path):
    path = tmp_path / "cube.npy"
    np.save(path, np.ones((2, 3, 4)))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: a height matrix has 2 dimensions, got shape \(2, 3, 4\)"):
        read_scan(path)


def test_non_numeric_npy(tmp_path):
    path = tmp_path / "words.npy"
    np.save(path, np.array([["a", "b"], ["c", "d"]]))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: a height matrix holds numbers, got dtype <U1"):
        read_scan(path)


def test_empty_2d_npy_names_the_file(tmp_path):
    path = tmp_path / "nothing.npy"
    np.save(path, np.zeros((0, 5)))
    with pytest.raises((ScanError, CalibrationError), match=rf"^{path_re(path)}: "):
        read_scan(path)


def test_empty_point_cloud_ply(tmp_path):
    path = tmp_path / "empty.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 0\n"
                    "property float x\nproperty float y\nproperty float z\nend_header\n")
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: the point cloud is empty or could not be read"):
        read_scan(path)


def test_point_cloud_off_the_grid(tmp_path):
    import open3d as o3d

    path = tmp_path / "far.pcd"
    points = np.array([[-50.0, -50.0, 1.0], [-40.0, -60.0, 2.0]])
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: no point lies on the calibration's 20 x 30 pixel grid"):
        read_scan(path, CAL)


def test_calibration_with_missing_key(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png")
    beside = calibration_path(path)
    data = json.loads(beside.read_text())
    del data["width_px"]
    beside.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=rf"^{path_re(beside)}: missing key 'width_px'$"):
        read_scan(path)


def test_calibration_with_negative_value(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png")
    beside = calibration_path(path)
    beside.write_text(json.dumps(dict(json.loads(beside.read_text()), x_resolution_mm=-0.4)))
    with pytest.raises(CalibrationError,
                       match=rf"^{path_re(beside)}: x_resolution_mm must be a positive number, got -0\.4$"):
        read_scan(path)


def test_calibration_beside_is_not_json(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.csv")
    beside = calibration_path(path)
    beside.write_text("{not json")
    with pytest.raises(CalibrationError, match=rf"^{path_re(beside)}: not valid JSON"):
        read_scan(path)


def test_missing_calibration(tmp_path, scan):
    path = write_scan(scan, tmp_path / "lonely.png", write_calibration=False)
    with pytest.raises(CalibrationError,
                       match=rf"^{path_re(path)}: no calibration; expected lonely\.json beside the scan"):
        read_scan(path)


def test_explicit_calibration_file_missing(tmp_path, scan):
    path = write_scan(scan, tmp_path / "scan.png", write_calibration=False)
    missing = tmp_path / "absent.json"
    with pytest.raises(CalibrationError, match=rf"^{path_re(missing)}: calibration file not found"):
        read_scan(path, missing)


@pytest.mark.parametrize("name, shown", [("scan.bmp", "'.bmp'"), ("scan", "'(no suffix)'")])
def test_unknown_suffix(tmp_path, name, shown):
    path = tmp_path / name
    path.write_bytes(b"BM not really")
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: unknown scan format {re.escape(shown)}; "
                                        r"expected one of \.png, \.tif"):
        read_scan(path)


def test_write_unknown_suffix(tmp_path, scan):
    path = tmp_path / "scan.jpg"
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: unknown scan format '\.jpg'"):
        write_scan(scan, path)
    assert not path.exists()
    assert not calibration_path(path).exists()


@pytest.mark.parametrize("suffix", [".png", ".csv", ".npy", ".ply"])
def test_missing_file(tmp_path, suffix):
    path = tmp_path / f"absent{suffix}"
    with pytest.raises(ScanError, match=rf"^{path_re(path)}: file not found$"):
        read_scan(path, CAL)
