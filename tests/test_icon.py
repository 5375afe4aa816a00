"""SICK iCon frames: the round trip through the virtual scanner, both layouts, the mark data,
dropped profiles, a frame written by hand in the style of SICK's public samples, and every
malformed file with its named error."""

from __future__ import annotations

import dataclasses
import json
import logging
import re

import numpy as np
import pytest
from click.testing import CliRunner

from database.build import DatabaseConfig, build_database
from registration import locate
from registration.batch import scan_paths
from registration.cli import main
from registration.match import match_pick
from scanner.calibration import Calibration
from scanner.icon import (IconConfig, encoder_steps, frame_to_scan, read_icon_frame, scan_to_frame,
                          write_icon_frame)
from scanner.io import read_scan, write_scan
from scanner.pile import Bin
from scanner.scan import Scan, ScanError
from scanner.scene import SceneConfig, load_ground_truth, simulate_piles

SMALL = SceneConfig(parts=6, bin=Bin((50.0, 50.0), (60.0, 60.0)))
MAX_TRANSLATION_MM = 0.5
MAX_AXIS_DEG = 2.0


def path_re(path) -> str:
    return re.escape(str(path))


@pytest.fixture(scope="module")
def scene(bolt):
    return next(simulate_piles(1, seed=11, config=SMALL, part=bolt))


@pytest.fixture(scope="module")
def written(scene, tmp_path_factory):
    """The scene written both ways: (PNG path, iCon XML path)."""
    folder = tmp_path_factory.mktemp("icon")
    return scene.write(folder, format="png"), scene.write(folder, format="icon")


@pytest.fixture(scope="module")
def database(bolt):
    return build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry),
                          part_name=bolt.name)


@pytest.fixture
def small_scan():
    """A 12 x 9 scan with missing pixels, an intensity image and the thesis's encoder."""
    rng = np.random.default_rng(3)
    cal = Calibration().with_shape((12, 9))
    heights = np.round(rng.uniform(1.0, 30.0, cal.shape), 2)
    heights[rng.random(cal.shape) < 0.2] = np.nan
    intensity = rng.integers(0, 256, cal.shape).astype(np.uint8)
    return Scan(heights, cal, "small", intensity=intensity)


# ------------------------------------------------------------------------------- round trip
def test_simulated_icon_frame_reads_as_the_png_does(written):
    png, xml = written
    assert xml.suffix == ".xml" and xml.with_suffix(".dat").is_file()
    from_png, from_icon = read_scan(png), read_scan(xml)
    assert np.array_equal(from_png.valid, from_icon.valid)
    step = from_png.calibration.z_scale_mm
    assert np.nanmax(np.abs(from_png.heights - from_icon.heights)) <= step / 2
    a, b = from_png.calibration, from_icon.calibration
    assert (b.width_px, b.number_of_profiles) == (a.width_px, a.number_of_profiles)
    for key in ("x_resolution_mm", "profile_distance_mm", "z_scale_mm"):
        assert getattr(b, key) == pytest.approx(getattr(a, key), rel=1e-12)
    assert b.z_offset_mm == pytest.approx(a.z_offset_mm, abs=1e-12)
    # the pulses come back from the integer encoder values of the mark data
    assert b.pulses_per_mm == pytest.approx(a.pulses_per_mm, rel=1e-5)
    assert b.pulses_per_profile == pytest.approx(a.pulses_per_profile, rel=1e-5)
    assert b.y_pitch_mm == pytest.approx(a.y_pitch_mm, rel=1e-12)
    assert from_icon.profile_gaps == [] and from_icon.intensity is None
    assert read_scan(xml.with_suffix(".dat")).heights.tobytes() == from_icon.heights.tobytes()


def test_locate_on_the_icon_frame_finds_the_ground_truth(written, database):
    png, xml = written
    scan, truth = read_scan(xml), load_ground_truth(xml)
    picks = locate(scan, database)
    assert picks
    match = match_pick(picks[0].pose, picks[0].rough_pose, truth, database.mesh_vertices, database.symmetry)
    assert match.errors["translation_mm"] < MAX_TRANSLATION_MM and match.errors["axis_deg"] < MAX_AXIS_DEG
    same = locate(read_scan(png), database)
    np.testing.assert_allclose(picks[0].pose, same[0].pose, atol=1e-6)


def test_intensity_and_missing_pixels_round_trip(tmp_path, small_scan):
    xml = write_scan(small_scan, tmp_path / "small.xml")
    back = read_scan(xml)
    assert np.array_equal(back.valid, small_scan.valid)
    np.testing.assert_allclose(back.heights[back.valid], small_scan.heights[small_scan.valid], atol=0.005)
    assert back.intensity.dtype == np.uint8 and np.array_equal(back.intensity, small_scan.intensity)
    assert not (tmp_path / "small.json").exists()  # the calibration is in the frame


# ------------------------------------------------------------------------------- layouts and marks
def test_both_layouts_read_the_same_data(tmp_path, small_scan):
    sub = write_scan(small_scan, tmp_path / "sub.xml")
    scan_xml = write_icon_frame(scan_to_frame(small_scan), tmp_path / "scan.xml", IconConfig(layout="SCAN"))
    assert '<parameter name="layout">SCAN</parameter>' in scan_xml.read_text()
    a, b = read_icon_frame(sub), read_icon_frame(scan_xml)
    for name in ("range", "intensity", "marks"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # the files differ as the layouts say: SUBCOMPONENT block after block, SCAN line after line
    raw, intensity, marks = small_scan.to_raw().astype("<u2"), small_scan.intensity, a.marks.astype("<i4")
    dat_sub, dat_scan = sub.with_suffix(".dat").read_bytes(), scan_xml.with_suffix(".dat").read_bytes()
    assert dat_sub == raw.tobytes() + intensity.tobytes() + marks.tobytes()
    assert dat_scan == b"".join(raw[r].tobytes() + intensity[r].tobytes() + marks[r].tobytes()
                                for r in range(raw.shape[0]))


@pytest.mark.parametrize("form, width", [("extended", 5), ("standard", 2)])
def test_mark_data_forms(tmp_path, small_scan, form, width):
    xml = write_icon_frame(scan_to_frame(small_scan, IconConfig(mark=form)), tmp_path / f"{form}.xml")
    text = xml.read_text()
    assert re.search(rf'<subcomponent name="Mark" valuetype="INT">\s*<parameter name="size">{4 * width}</parameter>'
                     rf'\s*<parameter name="width">{width}</parameter>', text)
    frame = read_icon_frame(xml)
    assert frame.marks.shape == (12, width) and frame.marks.dtype == np.int32
    assert np.all(frame.marks[:, 1] == 1 << 30)  # enable (frame trigger) high, no overtrig
    if width == 5:
        assert np.array_equal(frame.marks[:, 2], np.arange(12) * IconConfig().line_period_us)
    cal = read_scan(xml).calibration
    assert cal.pulses_per_profile == pytest.approx(small_scan.calibration.pulses_per_profile, rel=1e-3)


def test_a_frame_without_marks_gets_a_nominal_encoder_or_the_one_given(tmp_path, small_scan):
    xml = write_icon_frame(scan_to_frame(small_scan, IconConfig(mark=None)), tmp_path / "nomark.xml")
    assert "Mark" not in xml.read_text()
    nominal = read_scan(xml).calibration
    assert nominal.pulses_per_profile == 1.0 and nominal.y_pitch_mm == pytest.approx(0.5)
    given = read_scan(xml, Calibration(pulses_per_mm=200.0, profile_distance_mm=0.25)).calibration
    assert given.pulses_per_mm == 200.0 and given.profile_distance_mm == 0.5  # the frame's b axis rules


@pytest.mark.parametrize("start, direction", [(2 ** 31 - 200, 1), (1000, -1), (-50, 1)])
def test_encoder_counts_through_wrap_around_and_backwards(start, direction):
    ideal = start + direction * np.rint(np.arange(40) * 43.458).astype(np.int64)
    wrapped = ((ideal + 2 ** 31) % 2 ** 32 - 2 ** 31).astype(np.int32)
    pulses, missing = encoder_steps(wrapped)
    assert pulses == pytest.approx(43.458, rel=1e-4) and not missing.any()


# ------------------------------------------------------------------------------- dropped profiles
def test_dropped_profiles_are_reported_and_filled_with_missing_rows(tmp_path, scene, caplog):
    frame = scan_to_frame(scene.scan)
    dropped = np.r_[50:53, 120:121]  # three profiles, then one
    kept = np.setdiff1d(np.arange(frame.shape[0]), dropped)
    gappy = dataclasses.replace(frame, range=frame.range[kept], marks=frame.marks[kept])
    xml = write_icon_frame(gappy, tmp_path / "gappy.xml")
    with caplog.at_level(logging.WARNING, logger="scanner.icon"):
        scan = read_scan(xml)
    assert scan.profile_gaps == [(50, 3), (120, 1)]
    assert "dropped 4 profile(s) in 2 gap(s)" in caplog.text and "gappy.xml" in caplog.text
    # filled: the rows stay at y = row * profile distance, the dropped ones are missing data
    assert scan.shape == scene.scan.shape
    assert not scan.valid[dropped].any()
    assert np.array_equal(scan.valid[kept], scene.scan.valid[kept])
    np.testing.assert_allclose(scan.heights[kept], scene.scan.heights[kept], atol=0.005, equal_nan=True)
    assert scan.calibration.pulses_per_profile == pytest.approx(43.458, rel=1e-4)
    # as delivered: the rows after a gap are named
    raw = frame_to_scan(read_icon_frame(xml), config=IconConfig(fill_gaps=False))
    assert raw.shape[0] == len(kept) and raw.profile_gaps == [(50, 3), (117, 1)]
    # writing the filled scan again writes the same gaps
    again = read_icon_frame(write_scan(scan, tmp_path / "again.xml"))
    assert again.shape == gappy.shape
    assert np.abs(again.marks[:, 0].astype(int) - gappy.marks[:, 0]).max() <= 1


def test_overtrig_reports_dropped_profiles_where_the_encoder_stands_still(tmp_path, small_scan, caplog):
    frame = scan_to_frame(small_scan)
    marks = frame.marks.copy()
    marks[:, 0] = 7  # a time-triggered scan: the encoder does not move
    marks[4, 1] |= 2 << 16  # two triggers discarded before line 4
    xml = write_icon_frame(dataclasses.replace(frame, marks=marks), tmp_path / "overtrig.xml")
    with caplog.at_level(logging.WARNING, logger="scanner.icon"):
        scan = read_scan(xml)
    assert scan.profile_gaps == [(4, 2)] and scan.shape == (14, 9)
    assert not scan.valid[4:6].any() and "dropped 2 profile(s)" in caplog.text


# ------------------------------------------------------------------------------- SICK's own style
SICK_STYLE_XML = """<icon_data_format name="" valuetype="">
    <parameter name="size">{line}</parameter>
    <parameter name="version">1</parameter>
    <parameter name="layout">SUBCOMPONENT</parameter>
    <component name="Ranger3Range" valuetype="Hi3D">
        <parameter name="size">{line}</parameter>
        <parameter name="height">1</parameter>
        <worldrangetraits>
            <parameter name="lower bound x">216.95747375488281</parameter>
            <parameter name="upper bound x">217.13502208329737</parameter>
            <parameter name="lower bound r">136.15886784813483</parameter>
            <parameter name="upper bound r">156.72153567054193</parameter>
            <parameter name="coordinate unit"></parameter>
        </worldrangetraits>
        <genistreamtraits>
            <parameter name="region id">scan 3d extraction 1</parameter>
            <parameter name="extraction method">hi 3d</parameter>
            <parameter name="output mode">rectified c</parameter>
            <parameter name="width">512</parameter>
            <parameter name="height">128</parameter>
            <parameter name="offset X">1216</parameter>
            <parameter name="offset Y">292</parameter>
            <parameter name="a axis range scale">0.025364046916365623</parameter>
            <parameter name="a axis range offset">216.95747375488281</parameter>
            <parameter name="a axis range min">0</parameter>
            <parameter name="a axis range max">7</parameter>
            <parameter name="a axis range missing">false</parameter>
            <parameter name="a axis range missing value">0</parameter>
            <parameter name="b axis range scale">0.079999998211860657</parameter>
            <parameter name="b axis range offset">0</parameter>
            <parameter name="b axis range min">-inf</parameter>
            <parameter name="b axis range max">inf</parameter>
            <parameter name="b axis range missing">false</parameter>
            <parameter name="b axis range missing value">0</parameter>
            <parameter name="c axis range scale">0.00031377098639495671</parameter>
            <parameter name="c axis range offset">136.15855407714844</parameter>
            <parameter name="c axis range min">1</parameter>
            <parameter name="c axis range max">65535</parameter>
            <parameter name="c axis range missing">true</parameter>
            <parameter name="c axis range missing value">0</parameter>
            <parameter name="unit">millimeter</parameter>
        </genistreamtraits>
        <subcomponent name="Range" valuetype="WORD">
            <parameter name="size">16</parameter>
            <parameter name="width">8</parameter>
        </subcomponent>
        <subcomponent name="Intensity" valuetype="BYTE">
            <parameter name="size">8</parameter>
            <parameter name="width">8</parameter>
        </subcomponent>
        <subcomponent name="Scatter" valuetype="BYTE">
            <parameter name="size">8</parameter>
            <parameter name="width">8</parameter>
        </subcomponent>
        <subcomponent name="Mark" valuetype="INT">
            <parameter name="size">20</parameter>
            <parameter name="width">5</parameter>
        </subcomponent>
    </component>
    <genistream>
        <parameters format="Ranger3ParameterCSV">#Version,1</parameters>
    </genistream>
    <additionalinfo>
    </additionalinfo>
</icon_data_format>
"""
SICK_LINES, SICK_WIDTH = 4, 8


def sick_style_frame(folder, xml_text=SICK_STYLE_XML, name="sick"):
    """A frame written as SICK's tools write one: the XML above, the .dat block after block."""
    rng = np.random.default_rng(7)
    values = rng.integers(1, 65536, (SICK_LINES, SICK_WIDTH)).astype("<u2")
    values[1, 2] = values[3, 7] = 0  # no laser line found
    intensity = rng.integers(0, 256, (SICK_LINES, SICK_WIDTH)).astype(np.uint8)
    scatter = rng.integers(0, 256, (SICK_LINES, SICK_WIDTH)).astype(np.uint8)
    marks = np.zeros((SICK_LINES, 5), dtype="<i4")
    marks[:, 0] = 5000 + 12 * np.arange(SICK_LINES)  # 12 encoder pulses a profile
    marks[:, 1] = 1 << 30
    marks[:, 2] = 1000 * np.arange(SICK_LINES)
    line = 2 * SICK_WIDTH + SICK_WIDTH + SICK_WIDTH + 20
    (folder / f"{name}.xml").write_text(xml_text.format(line=line))
    (folder / f"{name}.dat").write_bytes(values.tobytes() + intensity.tobytes() + scatter.tobytes() + marks.tobytes())
    return folder / f"{name}.xml", values, intensity, scatter


def test_a_frame_in_the_style_of_sicks_samples_is_read(tmp_path):
    xml, values, intensity, scatter = sick_style_frame(tmp_path)
    scan = read_scan(xml)
    expected = values * 0.00031377098639495671 + 136.15855407714844
    assert np.array_equal(scan.valid, values != 0)
    np.testing.assert_allclose(scan.heights[scan.valid], expected[values != 0], rtol=1e-12)
    cal = scan.calibration
    assert cal.shape == (SICK_LINES, SICK_WIDTH)
    assert cal.x_resolution_mm == pytest.approx(0.025364046916365623)
    assert cal.profile_distance_mm == pytest.approx(0.079999998211860657)
    assert cal.pulses_per_profile == pytest.approx(12.0) and cal.pulses_per_mm == pytest.approx(12 / 0.08)
    assert cal.z_scale_mm == pytest.approx(0.00031377098639495671)
    assert cal.z_offset_mm == pytest.approx(136.15855407714844)
    assert np.array_equal(scan.intensity, intensity)
    frame = read_icon_frame(xml)
    assert np.array_equal(frame.scatter, scatter) and frame.component == "Ranger3Range"
    assert frame.origin_mm == pytest.approx((216.95747375488281, 0.0))
    # the traits agree with each other as in SICK's sample: value 1 is the lower bound r
    assert cal.z_offset_mm + cal.z_scale_mm == pytest.approx(136.15886784813483, abs=1e-9)


def test_a_frame_without_genistreamtraits_follows_sicks_formulas(tmp_path):
    text = re.sub(r"\s*<genistreamtraits>.*</genistreamtraits>", "", SICK_STYLE_XML, flags=re.S)
    xml, values, _, _ = sick_style_frame(tmp_path, text, "old")
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: the frame does not give the distance between profiles"):
        read_scan(xml)
    scan = read_scan(xml, Calibration(profile_distance_mm=0.1))
    lower, upper = 136.15886784813483, 156.72153567054193
    expected = (values - 1.0) / 65534 * (upper - lower) + lower
    np.testing.assert_allclose(scan.heights[values != 0], expected[values != 0], rtol=1e-12)
    assert scan.calibration.x_resolution_mm == pytest.approx((217.13502208329737 - 216.95747375488281) / SICK_WIDTH)
    assert scan.calibration.profile_distance_mm == pytest.approx(0.1, rel=1e-12)


def test_an_uncalibrated_frame_is_read_raw_and_refused_as_a_scan(tmp_path):
    sensor = """<sensorrangetraits>
            <parameter name="fov x0">0</parameter>
            <parameter name="fov x1">7</parameter>
            <parameter name="fov x2">0</parameter>
            <parameter name="fov x3">7</parameter>
            <parameter name="fov z0">1</parameter>
            <parameter name="fov z1">1</parameter>
            <parameter name="fov z2">13311</parameter>
            <parameter name="fov z3">13311</parameter>
            <parameter name="origin x">0</parameter>
            <parameter name="scale x">1</parameter>
            <parameter name="origin z">0</parameter>
            <parameter name="scale z">0.0625</parameter>
        </sensorrangetraits>"""
    text = re.sub(r"<worldrangetraits>.*</genistreamtraits>", sensor, SICK_STYLE_XML, flags=re.S)
    xml, values, _, _ = sick_style_frame(tmp_path, text, "sensor")
    frame = read_icon_frame(xml)
    assert not frame.calibrated and frame.sensor_traits["scale z"] == "0.0625"
    assert np.array_equal(frame.range, values)
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: uncalibrated iCon frame \(sensorrangetraits\).*not "
                                        r"heights in mm"):
        read_scan(xml)


# ------------------------------------------------------------------------------- malformed files
def edited(folder, old, new, count=1):
    xml, *_ = sick_style_frame(folder)
    text = xml.read_text()
    assert old in text
    xml.write_text(text.replace(old, new, count))
    return xml


@pytest.mark.parametrize("old, new, message", [
    ("</icon_data_format>", "", r"malformed XML \("),
    ('<icon_data_format name="" valuetype="">', '<icon_data_fmt name="" valuetype="">',
     r"malformed XML"),
    ("SUBCOMPONENT", "PLANAR", r"unsupported layout 'PLANAR'; an iCon frame is laid out as SUBCOMPONENT or SCAN"),
    ('name="Range" valuetype="WORD"', 'name="Range" valuetype="DWORD"',
     r"subcomponent 'Range': unsupported value type 'DWORD'"),
    ('<parameter name="size">8</parameter>\n            <parameter name="width">8</parameter>',
     '<parameter name="size">8</parameter>\n            <parameter name="width">6</parameter>',
     r"subcomponent 'Intensity': size 8 bytes disagrees with width 6 x 1 byte\(s\) \(BYTE\)"),
    ('<parameter name="size">16</parameter>\n            <parameter name="width">8</parameter>',
     '<parameter name="size">12</parameter>\n            <parameter name="width">6</parameter>',
     r"component 'Ranger3Range': size 52 bytes per line disagrees with its subcomponents' 48 bytes"),
    ('<parameter name="size">20</parameter>\n            <parameter name="width">5</parameter>',
     '<parameter name="size">12</parameter>\n            <parameter name="width">3</parameter>',
     r"component 'Ranger3Range': size 52 bytes per line disagrees"),
    ('<parameter name="size">52</parameter>', '<parameter name="size">50</parameter>',
     r"<icon_data_format> size 50 bytes per line disagrees with its components' 52 bytes"),
    ('<parameter name="size">52</parameter>', '<parameter name="size">many</parameter>',
     r"<icon_data_format>: size must be a positive integer, got 'many'"),
    ('<parameter name="layout">SUBCOMPONENT</parameter>', "", r"<icon_data_format> has no parameter 'layout'"),
    ('name="Range"', 'name="Picture"', r"no Range subcomponent in any component \(Ranger3Range \(Hi3D\)\)"),
    ("<worldrangetraits>", "<worldrangetraitz>", r"malformed XML"),
    ('<parameter name="unit">millimeter</parameter>', '<parameter name="unit">inch</parameter>',
     r"unsupported unit 'inch'"),
    ('<parameter name="c axis range scale">0.00031377098639495671</parameter>',
     '<parameter name="c axis range scale">-0.0003</parameter>', r"c axis range scale -0.0003 is not positive"),
    ('<parameter name="b axis range scale">0.079999998211860657</parameter>',
     '<parameter name="b axis range scale">fast</parameter>', r"b axis range scale must be a number, got 'fast'"),
])
def test_malformed_xml_is_a_named_error(tmp_path, old, new, message):
    xml = edited(tmp_path, old, new)
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: .*{message}"):
        read_scan(xml)


def test_intensity_of_another_width_is_inconsistent(tmp_path):
    old = ('<subcomponent name="Intensity" valuetype="BYTE">\n            <parameter name="size">8</parameter>\n'
           '            <parameter name="width">8</parameter>')
    new = ('<subcomponent name="Intensity" valuetype="WORD">\n            <parameter name="size">8</parameter>\n'
           '            <parameter name="width">4</parameter>')
    xml = edited(tmp_path, old, new)
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: component 'Ranger3Range': Intensity is 4 wide, "
                                        r"the Range 8: inconsistent widths"):
        read_scan(xml)


def test_mark_data_of_an_unknown_form_is_refused(tmp_path):
    # 12 bytes a line: the line stays 52 bytes, as the Scatter gives up 4 of its 8
    old = ('<subcomponent name="Scatter" valuetype="BYTE">\n            <parameter name="size">8</parameter>\n'
           '            <parameter name="width">8</parameter>\n        </subcomponent>\n'
           '        <subcomponent name="Mark" valuetype="INT">\n            <parameter name="size">20</parameter>\n'
           '            <parameter name="width">5</parameter>')
    new = ('<subcomponent name="Mark" valuetype="INT">\n            <parameter name="size">28</parameter>\n'
           '            <parameter name="width">7</parameter>')
    xml = edited(tmp_path, old, new)
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: Mark data of width 7 \(28 bytes a line\) is unsupported"):
        read_scan(xml)


def test_a_float_range_is_refused(tmp_path):
    xml = edited(tmp_path, '<subcomponent name="Range" valuetype="WORD">\n            <parameter name="size">16',
                 '<subcomponent name="Range" valuetype="FLOAT">\n            <parameter name="size">32')
    text = xml.read_text().replace('<parameter name="size">52</parameter>', '<parameter name="size">68</parameter>')
    xml.write_text(text)
    xml.with_suffix(".dat").write_bytes(bytes(68 * SICK_LINES))
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: Range of value type FLOAT is not supported"):
        read_scan(xml)


@pytest.mark.parametrize("change, message", [
    (lambda data: data[:-5], r"are not whole lines of 52 bytes as sick.xml says \(3 lines and 47 bytes over\)"),
    (lambda data: data + b"\0", r"are not whole lines of 52 bytes as sick.xml says \(4 lines and 1 bytes over\)"),
    (lambda data: b"", r"holds no complete line"),
])
def test_a_dat_of_the_wrong_size_is_a_named_error(tmp_path, change, message):
    xml, *_ = sick_style_frame(tmp_path)
    dat = xml.with_suffix(".dat")
    dat.write_bytes(change(dat.read_bytes()))
    with pytest.raises(ScanError, match=rf"^{path_re(dat)}: .*{message}"):
        read_scan(xml)


@pytest.mark.parametrize("lines, word", [(11, "shorter"), (13, "longer")])
def test_a_dat_short_or_long_by_whole_lines_is_caught_where_the_xml_gives_the_lines(tmp_path, small_scan, lines,
                                                                                   word):
    xml = write_scan(small_scan, tmp_path / "small.xml")
    dat = xml.with_suffix(".dat")
    line = len(dat.read_bytes()) // 12
    dat.write_bytes(dat.read_bytes()[:line * lines] if lines < 12 else dat.read_bytes() + bytes(line))
    with pytest.raises(ScanError, match=rf"^{path_re(dat)}: {word} than small.xml says: {lines * line} bytes, "
                                        rf"expected 12 lines x {line} bytes"):
        read_scan(xml)


def test_a_missing_dat_or_xml_is_a_named_error(tmp_path):
    xml, *_ = sick_style_frame(tmp_path)
    dat = xml.with_suffix(".dat")
    data = dat.read_bytes()
    dat.unlink()
    with pytest.raises(ScanError, match=rf"^{path_re(dat)}: file not found \(the data of sick.xml\)"):
        read_scan(xml)
    dat.write_bytes(data)
    xml.unlink()
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: file not found \(the description of an iCon frame\)"):
        read_scan(dat)


def test_an_xml_that_is_not_an_icon_frame(tmp_path):
    xml = tmp_path / "other.xml"
    xml.write_text("<config><parameter name='size'>3</parameter></config>\n")
    with pytest.raises(ScanError, match=rf"^{path_re(xml)}: not an iCon frame: the root element is <config>"):
        read_scan(xml)


# ------------------------------------------------------------------------------- command line
def test_simulate_format_icon_then_locate_and_show(tmp_path, database):
    runner = CliRunner()
    scans = tmp_path / "scans"
    result = runner.invoke(main, ["simulate", "-o", str(scans), "--format", "icon", "--parts", "6", "--seed", "4"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in scans.iterdir()) == ["pile0000.dat", "pile0000.gt.json", "pile0000.xml"]
    assert scan_paths([scans]) == [scans / "pile0000.xml"]
    db = database.save(tmp_path / "db.npz")
    out = tmp_path / "results.jsonl"
    result = runner.invoke(main, ["locate", str(scans), "--db", str(db), "-o", str(out)])
    assert result.exit_code == 0, result.output
    [record] = [json.loads(line) for line in out.read_text().splitlines()]
    assert record["scan"].endswith("pile0000.xml") and record["status"] == "ok"
    truth = load_ground_truth(scans / "pile0000.xml")
    origins = np.array([np.asarray(r["pose"])[:3, 3] for r in truth["instances"]])
    assert np.min(np.linalg.norm(origins - record["picks"][0]["xyz_mm"], axis=1)) < MAX_TRANSLATION_MM
    view = tmp_path / "view.png"
    result = runner.invoke(main, ["show", str(scans / "pile0000.xml"), "-o", str(view)])
    assert result.exit_code == 0, result.output
    assert view.stat().st_size > 0
