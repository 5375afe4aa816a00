"""SICK's iCon frames: the ``.xml`` + ``.dat`` pair that Ranger3, Ruler3000 and RangerE write.

The format, as SICK's public material describes it (the "Icon format" note that ships
with SICK's Python iConReader, SICK's GenIRanger sources ``DatAndXmlFiles`` and
``SaveBuffer``, and the iConReader itself); our code is written from these facts:

- A frame is two files: ``NAME.dat`` holds the buffer, ``NAME.xml`` describes it.
  The root element ``<icon_data_format name="" valuetype="">`` has the parameters
  ``size`` (bytes of one line, every component together), ``version`` (1) and
  ``layout``.
- ``layout`` SUBCOMPONENT: the subcomponents' blocks follow one another in the
  order of the XML, each block all lines of one subcomponent. ``layout`` SCAN: the
  file is written line by line, each line holding every subcomponent's values in
  turn.
- A range ``<component name="Ranger3Range" valuetype="Hi3D">`` (or
  ``Scan3dExtraction1``, ...) has ``size`` (its bytes per line) and ``height``
  (SICK writes 1: the number of lines is the ``.dat``'s size over the line size),
  then its traits and its ``<subcomponent name=... valuetype=...>`` elements, each
  with ``size`` (bytes per line) and ``width`` (values per line). Value types:
  BYTE = uint8, WORD = uint16, INT = int32, FLOAT = float32, little-endian.
- ``<worldrangetraits>`` (``lower/upper bound x``, ``lower/upper bound r``,
  ``coordinate unit``) marks a calibrated (rectified) frame; ``<sensorrangetraits>``
  (``fov x0..x3``, ``fov z0..z3``, ``origin x/z``, ``scale x/z``) an uncalibrated one,
  whose range values are laser positions on the sensor (``scale z`` 1/16 px).
- ``<genistreamtraits>`` (firmware 3.0 and later) gives, for each of the ``a``, ``b``
  and ``c`` axes, ``range scale``, ``range offset``, ``range min``, ``range max``,
  ``range missing`` and ``range missing value``, and the ``unit``: a is x along the
  laser line, b is y (the distance between profiles), c is the range, so that
  ``z = value * c scale + c offset`` and, where ``c axis range missing`` is true, the
  missing value (0) means no data. Its ``width``/``height``/``offset X``/``offset Y``
  describe the region on the sensor (SICK's own sample has width 512 for a 1504 px
  range), so they are not compared with the buffer.
  Without genistreamtraits, SICK's formulas apply: x resolution = (upper bound x -
  lower bound x) / width, z = (value - 1) / 65534 * (upper - lower bound r) + lower.
- Subcomponents ``Range`` (WORD), ``Intensity``/``Reflectance`` and ``Scatter`` (BYTE,
  or WORD), ``Mark`` (INT): per line the mark data is the encoder value and the I/O
  status word (8 bytes, standard), followed by the sample time stamp, the encoder
  pulse time stamp and the camera scan ID (20 bytes, extended; GenIRanger writes
  this form, zeros after the encoder value). Status bits: 16-23 overtrig (triggers
  discarded between this line and the previous), 24 encoder reset, 25 line trigger,
  27 encoder B, 28 encoder A, 30 enable (frame trigger).

How binpick maps a frame onto DESIGN.md's calibration (`frame_to_scan`):

- heights in mm: ``value * c scale + c offset`` (NaN where the value is the missing
  value, or outside ``c axis range min..max``); ``z_scale_mm``, ``z_offset_mm`` are c's
  scale and offset;
- ``x_resolution_mm`` is a's scale; ``profile_distance_mm`` is b's scale; the scanner
  frame's origin stays pixel (0, 0) as DESIGN.md fixes it, and the frame's own origin
  (a's and b's offsets) is kept on the `IconFrame` (``origin_mm``);
- ``pulses_per_profile`` comes from the encoder values of the mark data (the median
  of their differences finds one profile's step; a line fit of the travel over the
  profile number refines it),
  and ``pulses_per_mm`` = pulses per profile / profile distance;
- profiles the camera dropped (an encoder step of k profiles, or the overtrig count
  where the encoder does not move) are reported: a warning in the log and
  ``Scan.profile_gaps``, a list of (row, missing profiles). By default the missing
  profiles are inserted as rows of missing data, so that ``y = row * profile
  distance`` stays true after a gap; ``IconConfig(fill_gaps=False)`` keeps the rows as
  the camera delivered them;
- an uncalibrated frame (sensorrangetraits) is refused by `frame_to_scan`: its values
  are sensor rows and columns, which no trait turns into millimetres, and binpick
  measures in millimetres everywhere. `read_icon_frame` reads it all the same.

Every failure raises `ScanError` naming the file and the problem.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .calibration import Calibration, CalibrationError
from .files import write_bytes_atomic, write_text_atomic
from .scan import RAW_MAX, Scan, ScanError

log = logging.getLogger(__name__)

ICON_SUFFIXES = (".xml", ".dat")
LAYOUTS = ("SUBCOMPONENT", "SCAN")
# iCon value types and their numpy types (the files are little-endian).
VALUE_TYPES = {"BYTE": np.dtype("<u1"), "WORD": np.dtype("<u2"), "INT": np.dtype("<i4"), "FLOAT": np.dtype("<f4")}
RANGE_NAMES = ("range", "range r")
INTENSITY_NAMES = ("intensity", "reflectance")
SCATTER_NAMES = ("scatter",)
MARK_NAMES = ("mark",)
# Mark data per line: 2 values (8 bytes, standard) or 5 values (20 bytes, extended).
MARK_WIDTHS = {2: "standard", 5: "extended"}
MARK_ENCODER, MARK_STATUS, MARK_TIMESTAMP = 0, 1, 2
STATUS_OVERTRIG_SHIFT, STATUS_OVERTRIG_MASK = 16, 0xFF
STATUS_ENABLE = 1 << 30
# Lengths in the unit of the traits, in mm.
UNITS_MM = {"millimeter": 1.0, "millimetre": 1.0, "mm": 1.0, "": 1.0, "micrometer": 1e-3, "micrometre": 1e-3,
            "um": 1e-3, "meter": 1000.0, "metre": 1000.0, "m": 1000.0}
# The parameter our writer adds under <additionalinfo>, so that a .dat short by whole lines is caught.
LINES_PARAMETER = "lines"
WORD_RANGE_STEPS = RAW_MAX - 1  # worldrangetraits: values 1..65535 span lower..upper bound r


@dataclass(frozen=True)
class IconConfig:
    """How a frame becomes a `Scan`, and how a scan is written as a frame.

    Attributes
    ----------
    fill_gaps : bool
        Insert the profiles the camera dropped as rows of missing data (so that
        ``y = row * profile distance`` holds); False keeps the rows as delivered.
    layout : "SUBCOMPONENT" or "SCAN"
        The layout `write_icon` writes (SICK's tools write SUBCOMPONENT).
    mark : "extended", "standard" or None
        The mark data `write_icon` writes: 5 values (20 bytes) a line, 2 (8 bytes), or none.
    line_period_us : int
        Time between two profiles, for the sample time stamps `write_icon` writes.
    component : str
        Name of the range component `write_icon` writes.
    """

    fill_gaps: bool = True
    layout: str = "SUBCOMPONENT"
    mark: str | None = "extended"
    line_period_us: int = 500
    component: str = "Ranger3Range"


@dataclass(frozen=True)
class AxisTraits:
    """One axis of ``<genistreamtraits>``: value * scale + offset, valid within min..max."""

    scale: float
    offset: float
    min: float = -math.inf
    max: float = math.inf
    missing: bool = False
    missing_value: float = 0.0

    def to_parameters(self, axis: str) -> dict[str, str]:
        return {f"{axis} axis range scale": _number_text(self.scale),
                f"{axis} axis range offset": _number_text(self.offset),
                f"{axis} axis range min": _number_text(self.min),
                f"{axis} axis range max": _number_text(self.max),
                f"{axis} axis range missing": "true" if self.missing else "false",
                f"{axis} axis range missing value": _number_text(self.missing_value)}


@dataclass
class IconFrame:
    """The content of an iCon frame: its range component's data and traits.

    Attributes
    ----------
    range : (H, W) uint16 ndarray
        Raw range values.
    world_traits, sensor_traits, genistream_traits : dict or None
        The parameters of ``<worldrangetraits>``, ``<sensorrangetraits>`` and
        ``<genistreamtraits>`` (name -> text, in file order), None where absent.
    intensity, scatter : (H, W) ndarray or None
        The Intensity (Reflectance) and Scatter subcomponents.
    marks : (H, 2) or (H, 5) int32 ndarray or None
        The mark data per line (encoder value, status, and in the extended form
        sample time stamp, encoder pulse time stamp, scan ID).
    component : str
        Name of the range component.
    source : str
        The XML file, for messages.
    """

    range: np.ndarray
    world_traits: dict | None = None
    sensor_traits: dict | None = None
    genistream_traits: dict | None = None
    intensity: np.ndarray | None = None
    scatter: np.ndarray | None = None
    marks: np.ndarray | None = None
    component: str = "Ranger3Range"
    source: str = "<frame>"

    @property
    def shape(self) -> tuple[int, int]:
        return self.range.shape

    @property
    def calibrated(self) -> bool:
        """True for a rectified frame in world units (worldrangetraits)."""
        return self.world_traits is not None

    def axes(self) -> tuple[AxisTraits, AxisTraits | None, AxisTraits]:
        """The a (x), b (y) and c (range) axes; b is None where the frame does not give it."""
        return _axes(self)

    @property
    def unit_mm(self) -> float:
        """Millimetres per unit of the traits."""
        unit = _parameter(self.genistream_traits, "unit", self.source, default="millimeter")
        if unit.strip().lower() not in UNITS_MM:
            raise ScanError(f"{self.source}: unsupported unit {unit!r}; expected one of millimeter, micrometer, meter")
        return UNITS_MM[unit.strip().lower()]

    @property
    def origin_mm(self) -> tuple[float, float]:
        """(x, y) of pixel (0, 0) in the camera's world frame: the a and b axis offsets, in mm."""
        a, b, _ = self.axes()
        return a.offset * self.unit_mm, (b.offset if b is not None else 0.0) * self.unit_mm


# ----------------------------------------------------------------------------------- reading
def icon_paths(path: str | Path) -> tuple[Path, Path]:
    """The ``.xml`` and ``.dat`` of the frame `path` names (either of the two)."""
    path = Path(path)
    return path.with_suffix(".xml"), path.with_suffix(".dat")


def read_icon(path: str | Path, calibration: Calibration | str | Path | None = None,
              config: IconConfig | None = None) -> Scan:
    """Read an iCon frame (``NAME.xml`` or ``NAME.dat``) as a `Scan` with heights in mm.

    Parameters
    ----------
    path : str or Path
        The frame's ``.xml`` or ``.dat``; the other file must lie beside it.
    calibration : Calibration, path or None
        Only fills in what the frame does not say: the profile distance where it has
        no b axis, the pulses per mm where it has no moving encoder. The frame's
        traits rule everything else.
    config : IconConfig, optional

    Returns
    -------
    Scan
        With ``intensity`` (the Intensity subcomponent, else Scatter, else None) and
        ``profile_gaps``.
    """
    if calibration is not None and not isinstance(calibration, Calibration):
        calibration = Calibration.load(calibration)
    return frame_to_scan(read_icon_frame(path), calibration, config)


def read_icon_frame(path: str | Path) -> IconFrame:
    """Read the range component of an iCon frame: raw arrays and traits, nothing converted.

    Uncalibrated frames (sensorrangetraits) are read too.

    Raises
    ------
    ScanError
        Malformed XML, an unsupported layout or value type, sizes that disagree with
        each other, a missing ``.dat`` or one shorter or longer than the XML says.
    """
    xml_path, dat_path = icon_paths(path)
    root = _parse_xml(xml_path)
    layout = _layout(root, xml_path)
    components = [_component(element, xml_path) for element in root.findall("component")]
    if not components:
        raise ScanError(f"{xml_path}: no <component> element: not an iCon frame description")
    chosen = next((c for c in components if _find(c["subcomponents"], RANGE_NAMES)), None)
    if chosen is None:
        kinds = ", ".join(f"{c['name']} ({c['valuetype'] or 'no valuetype'})" for c in components)
        raise ScanError(f"{xml_path}: no Range subcomponent in any component ({kinds}): not a range frame "
                        "(a 2-D sensor image has no heights)")
    if len([c for c in components if _find(c["subcomponents"], RANGE_NAMES)]) > 1:
        log.info("%s: several range components; reading %s", xml_path, chosen["name"])
    line_bytes = _line_bytes(root, components, xml_path)
    lines = _count_lines(root, dat_path, xml_path, line_bytes)
    data = _read_blocks(dat_path, components, layout, lines)
    return _frame(chosen, components, data, str(xml_path))


def frame_to_scan(frame: IconFrame, calibration: Calibration | None = None, config: IconConfig | None = None) -> Scan:
    """The `Scan` of a calibrated frame, its calibration built from the traits and the marks.

    See the module docstring for the mapping. `calibration` only fills in what the
    frame lacks (the profile distance, the pulses per mm).
    """
    config = config or IconConfig()
    source = frame.source
    _check_convertible(frame)
    unit = frame.unit_mm
    a, b, c = frame.axes()
    _check_axes(a, c, source)
    heights = range_to_heights(frame.range, c) * unit
    profile_distance = _profile_distance(b, unit, calibration, source)
    pulses_per_profile, missing = mark_profiles(frame.marks, source)
    pulses_per_mm, pulses_per_profile = _pulses(pulses_per_profile, profile_distance, calibration, source)
    intensity = frame.intensity if frame.intensity is not None else frame.scatter
    gaps = profile_gaps(missing, filled=config.fill_gaps)
    if gaps:
        log.warning("%s: the camera dropped %d profile(s) in %d gap(s) (row, missing profiles): %s%s", source,
                    int(missing.sum()), len(gaps), gaps[:10], " ..." if len(gaps) > 10 else "")
        if config.fill_gaps:
            heights = insert_missing_rows(heights, missing, np.nan)
            intensity = None if intensity is None else insert_missing_rows(intensity, missing, 0)
    try:
        cal = Calibration(pulses_per_mm=pulses_per_mm, profile_distance_mm=profile_distance,
                          pulses_per_profile=pulses_per_profile, number_of_profiles=heights.shape[0],
                          x_resolution_mm=a.scale * unit, width_px=heights.shape[1],
                          z_scale_mm=c.scale * unit, z_offset_mm=c.offset * unit)
    except CalibrationError as exc:
        raise ScanError(f"{source}: the traits make no valid calibration: {exc}") from None
    return Scan(heights, cal, source, intensity=intensity, profile_gaps=gaps)


def mark_profiles(marks: np.ndarray | None, source: str = "<frame>") -> tuple[float | None, np.ndarray | None]:
    """Pulses per profile and the profiles dropped before each row, from the mark data.

    The encoder values say both where the encoder moves (`encoder_steps`); where it
    stands still (time triggering) the overtrig counts of the status word say how
    many profiles were dropped. No mark data: (None, None).
    """
    if marks is None:
        return None, None
    pulses_per_profile, missing = encoder_steps(marks[:, MARK_ENCODER])
    status = marks[:, MARK_STATUS].astype(np.int64) & 0xFFFFFFFF
    overtrig = (status >> STATUS_OVERTRIG_SHIFT) & STATUS_OVERTRIG_MASK
    overtrig[0] = 0  # triggers discarded before the first profile lie outside the frame
    if pulses_per_profile is None:
        return None, overtrig
    disagree = np.flatnonzero((overtrig > 0) & (missing == 0))
    if disagree.size:
        log.warning("%s: overtrig counts at %d row(s) (first %s) where the encoder shows no dropped profile",
                    source, disagree.size, disagree[:5].tolist())
    return pulses_per_profile, missing


def range_to_heights(values: np.ndarray, c: AxisTraits) -> np.ndarray:
    """Heights (in the traits' unit) of raw range values; NaN where missing or outside c's min..max."""
    heights = values.astype(np.float64) * c.scale + c.offset
    invalid = (values < c.min) | (values > c.max)
    if c.missing:
        invalid |= values == c.missing_value
    heights[invalid] = np.nan
    return heights


def encoder_steps(encoder: np.ndarray) -> tuple[float | None, np.ndarray]:
    """Pulses per profile from the encoder value of every profile, and the profiles missing before each.

    The differences of the 32-bit counter (wrapping) in the direction of travel are
    divided by their median (one profile's step) and rounded: a step of k profiles
    means k - 1 dropped. The pulses per profile are the slope of the travel over the
    profile number (a least-squares line, which averages out the counter's rounding).
    A stalled encoder gives None and no gaps.

    Returns
    -------
    pulses_per_profile : float or None
    missing : (H,) int ndarray
        ``missing[r]``: profiles dropped between row r - 1 and row r (``missing[0] = 0``).
    """
    encoder = np.asarray(encoder, dtype=np.int64)
    missing = np.zeros(len(encoder), dtype=np.int64)
    steps = (np.diff(encoder) + 2 ** 31) % 2 ** 32 - 2 ** 31  # the counter wraps at 32 bits
    moving = steps[steps != 0]
    if moving.size == 0:
        return None, missing
    steps = steps * np.sign(np.median(moving))  # travel in the direction of motion
    forward = steps[steps > 0]
    if forward.size < steps.size / 2:  # the encoder is slower than the profile rate: steps of 0 and 1
        return float(forward.sum() / steps.size), missing
    profiles = np.maximum(np.rint(steps / np.median(forward)), 0).astype(np.int64)
    missing[1:] = np.maximum(profiles - 1, 0)
    # the slope of travel over profile number: the integer counter's rounding averages out
    travel = np.concatenate([[0], np.cumsum(steps)])
    number = np.concatenate([[0], np.cumsum(profiles)])
    return float(np.polyfit(number, travel, 1)[0]), missing


def profile_gaps(missing: np.ndarray | None, filled: bool = True) -> list[tuple[int, int]]:
    """(row, missing profiles) for every gap; row is the first inserted row when `filled`,
    else the row after the gap."""
    if missing is None:
        return []
    rows = np.flatnonzero(missing)
    if filled:
        before = np.concatenate([[0], np.cumsum(missing)[:-1]])
        return [(int(r + before[r]), int(missing[r])) for r in rows]
    return [(int(r), int(missing[r])) for r in rows]


def insert_missing_rows(image: np.ndarray, missing: np.ndarray, fill) -> np.ndarray:
    """`image` with ``missing[r]`` rows of `fill` inserted before each row r."""
    positions = np.arange(len(image)) + np.cumsum(missing)
    out = np.full((len(image) + int(missing.sum()),) + image.shape[1:], fill, dtype=image.dtype)
    out[positions] = image
    return out


# ----------------------------------------------------------------------------------- writing
def write_icon(scan: Scan, path: str | Path, config: IconConfig | None = None) -> Path:
    """Write `scan` as an iCon frame, ``NAME.xml`` + ``NAME.dat``; return the XML's path.

    The range is written through the calibration (``c`` scale and offset), x and y
    resolutions as the ``a`` and ``b`` axes, and, per `config.mark`, mark data whose
    encoder values advance by the calibration's pulses per profile (skipping the
    profiles of `scan.profile_gaps` that are rows of missing data, so that a frame
    read with its gaps filled is written with the same gaps; a scan read with
    ``fill_gaps=False`` is written as evenly spaced rows).
    """
    return write_icon_frame(scan_to_frame(scan, config), path, config)


def scan_to_frame(scan: Scan, config: IconConfig | None = None) -> IconFrame:
    """The `IconFrame` of a scan, as `write_icon` writes it."""
    config = config or IconConfig()
    if config.mark is not None and config.mark not in MARK_WIDTHS.values():
        raise ValueError(f"mark must be one of {', '.join(MARK_WIDTHS.values())} or None, got {config.mark!r}")
    cal = scan.calibration
    raw = scan.to_raw()
    rows = np.arange(raw.shape[0])
    kept = _rows_delivered(scan)
    intensity = None if scan.intensity is None else np.asarray(scan.intensity)
    if intensity is not None and intensity.dtype not in (VALUE_TYPES["BYTE"], VALUE_TYPES["WORD"]):
        intensity = np.clip(np.rint(intensity), 0, 255).astype(np.uint8)
    marks = None
    if config.mark is not None:
        width = next(w for w, name in MARK_WIDTHS.items() if name == config.mark)
        marks = np.zeros((raw.shape[0], width), dtype=np.int64)
        marks[:, MARK_ENCODER] = np.rint(rows * cal.pulses_per_profile)
        marks[:, MARK_STATUS] = STATUS_ENABLE
        if width > MARK_TIMESTAMP:
            marks[:, MARK_TIMESTAMP] = rows * config.line_period_us
        marks = ((marks + 2 ** 31) % 2 ** 32 - 2 ** 31).astype(np.int32)[kept]
    c = AxisTraits(cal.z_scale_mm, cal.z_offset_mm, 1, RAW_MAX, True, 0)
    a = AxisTraits(cal.x_pitch_mm, 0.0, 0, cal.width_px - 1, False, 0)
    b = AxisTraits(cal.y_pitch_mm, 0.0, -math.inf, math.inf, False, 0)
    world = {"lower bound x": _number_text(a.offset),
             "upper bound x": _number_text(a.offset + a.scale * (cal.width_px - 1)),
             "lower bound r": _number_text(c.offset + c.scale * 1),
             "upper bound r": _number_text(c.offset + c.scale * RAW_MAX),
             "coordinate unit": ""}
    genistream = {"region id": "scan 3d extraction 1", "extraction method": "hi 3d", "output mode": "rectified c",
                  "width": str(cal.width_px), "height": str(int(kept.sum())), "offset X": "0", "offset Y": "0",
                  **a.to_parameters("a"), **b.to_parameters("b"), **c.to_parameters("c"), "unit": "millimeter"}
    return IconFrame(raw[kept], world, None, genistream, intensity=None if intensity is None else intensity[kept],
                     marks=marks, component=config.component, source=scan.source)


def write_icon_frame(frame: IconFrame, path: str | Path, config: IconConfig | None = None) -> Path:
    """Write `frame` as ``NAME.xml`` + ``NAME.dat`` (each atomically); return the XML's path."""
    config = config or IconConfig()
    layout = config.layout.upper()
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {config.layout!r}")
    xml_path, dat_path = icon_paths(path)
    blocks = [("Range", "WORD", frame.range.astype(VALUE_TYPES["WORD"]))]
    for name, image in (("Intensity", frame.intensity), ("Scatter", frame.scatter)):
        if image is not None:
            blocks.append((name, _type_name(image.dtype), image.astype(image.dtype.newbyteorder("<"))))
    if frame.marks is not None:
        blocks.append(("Mark", "INT", frame.marks.astype(VALUE_TYPES["INT"])))
    for name, _, values in blocks:
        if values.shape[0] != frame.range.shape[0] or values.ndim != 2:
            raise ValueError(f"{name}: {values.shape[0]} lines, the range has {frame.range.shape[0]}")
    write_bytes_atomic(dat_path, _dat_bytes(blocks, layout))
    write_text_atomic(xml_path, _xml_text(frame, blocks, layout))
    return xml_path


# ----------------------------------------------------------------------------------- XML in
def _parse_xml(xml_path: Path) -> ET.Element:
    if not xml_path.is_file():
        raise ScanError(f"{xml_path}: file not found (the description of an iCon frame)")
    try:
        root = ET.parse(xml_path).getroot()
    except ET.ParseError as exc:
        raise ScanError(f"{xml_path}: malformed XML ({exc})") from None
    if root.tag != "icon_data_format":
        raise ScanError(f"{xml_path}: not an iCon frame: the root element is <{root.tag}>, not <icon_data_format>")
    return root


def _parameters(element: ET.Element | None) -> dict[str, str] | None:
    """The ``<parameter name=...>`` children of `element` (name -> text), in file order."""
    if element is None:
        return None
    return {p.get("name", ""): (p.text or "").strip() for p in element.findall("parameter")}


def _parameter(parameters: dict | None, name: str, source: str, where: str = "", default: str | None = None) -> str:
    """The value of a parameter, its name matched without regard to case."""
    for key, value in (parameters or {}).items():
        if key.strip().lower() == name.lower():
            return value
    if default is not None:
        return default
    raise ScanError(f"{source}: {where or 'the XML'} has no parameter {name!r}")


def _integer(parameters: dict | None, name: str, source: str, where: str) -> int:
    text = _parameter(parameters, name, source, where)
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value <= 0:
        raise ScanError(f"{source}: {where}: {name} must be a positive integer, got {text!r}")
    return value


def _number(parameters: dict | None, name: str, source: str, where: str, default: float | None = None) -> float:
    text = _parameter(parameters, name, source, where, default=None if default is None else repr(default))
    try:
        return float(text)
    except ValueError:
        raise ScanError(f"{source}: {where}: {name} must be a number, got {text!r}") from None


def _flag(parameters: dict | None, name: str, source: str, where: str, default: bool) -> bool:
    text = _parameter(parameters, name, source, where, default="true" if default else "false").lower()
    if text not in ("true", "false", "1", "0"):
        raise ScanError(f"{source}: {where}: {name} must be true or false, got {text!r}")
    return text in ("true", "1")


def _layout(root: ET.Element, source: Path) -> str:
    layout = _parameter(_parameters(root), "layout", str(source), "<icon_data_format>").upper()
    if layout not in LAYOUTS:
        raise ScanError(f"{source}: unsupported layout {layout!r}; an iCon frame is laid out as "
                        f"{' or '.join(LAYOUTS)}")
    return layout


def _component(element: ET.Element, source: Path) -> dict:
    name = element.get("name", "")
    where = f"component {name!r}"
    subcomponents = []
    for sub in element.findall("subcomponent"):
        sub_name = sub.get("name", "")
        sub_where = f"{where}, subcomponent {sub_name!r}"
        valuetype = (sub.get("valuetype") or "").upper()
        if valuetype not in VALUE_TYPES:
            raise ScanError(f"{source}: {sub_where}: unsupported value type {sub.get('valuetype')!r}; "
                            f"expected one of {', '.join(VALUE_TYPES)}")
        params = _parameters(sub)
        size = _integer(params, "size", str(source), sub_where)
        width = _integer(params, "width", str(source), sub_where)
        dtype = VALUE_TYPES[valuetype]
        if size != width * dtype.itemsize:
            raise ScanError(f"{source}: {sub_where}: size {size} bytes disagrees with width {width} x "
                            f"{dtype.itemsize} byte(s) ({valuetype})")
        subcomponents.append({"name": sub_name, "valuetype": valuetype, "dtype": dtype, "size": size,
                              "width": width})
    params = _parameters(element)
    size = _integer(params, "size", str(source), where)
    total = sum(s["size"] for s in subcomponents)
    if size != total:
        raise ScanError(f"{source}: {where}: size {size} bytes per line disagrees with its subcomponents' "
                        f"{total} bytes")
    traits = {tag: _parameters(element.find(tag)) for tag in ("worldrangetraits", "sensorrangetraits",
                                                               "genistreamtraits")}
    return {"name": name, "valuetype": element.get("valuetype", ""), "size": size,
            "subcomponents": subcomponents, **traits}


def _find(subcomponents: list[dict], names: tuple[str, ...]) -> dict | None:
    return next((s for s in subcomponents if s["name"].strip().lower() in names), None)


def _line_bytes(root: ET.Element, components: list[dict], source: Path) -> int:
    size = _integer(_parameters(root), "size", str(source), "<icon_data_format>")
    total = sum(c["size"] for c in components)
    if size != total:
        raise ScanError(f"{source}: <icon_data_format> size {size} bytes per line disagrees with its components' "
                        f"{total} bytes")
    return size


def _count_lines(root: ET.Element, dat_path: Path, source: Path, line_bytes: int) -> int:
    if not dat_path.is_file():
        raise ScanError(f"{dat_path}: file not found (the data of {source.name})")
    dat_bytes = dat_path.stat().st_size
    lines, left = divmod(dat_bytes, line_bytes)
    stated = _parameter(_parameters(root.find("additionalinfo")), LINES_PARAMETER, str(source), default="")
    if stated:
        try:
            stated_lines = int(stated)
        except ValueError:
            raise ScanError(f"{source}: <additionalinfo> {LINES_PARAMETER} must be an integer, "
                            f"got {stated!r}") from None
        expected = stated_lines * line_bytes
        if dat_bytes != expected:
            word = "shorter" if dat_bytes < expected else "longer"
            raise ScanError(f"{dat_path}: {word} than {source.name} says: {dat_bytes} bytes, expected "
                            f"{stated_lines} lines x {line_bytes} bytes = {expected}")
    if left:
        raise ScanError(f"{dat_path}: {dat_bytes} bytes are not whole lines of {line_bytes} bytes as {source.name} "
                        f"says ({lines} lines and {left} bytes over): the file is truncated or has extra data")
    if lines == 0:
        raise ScanError(f"{dat_path}: holds no complete line ({dat_bytes} bytes, a line is {line_bytes})")
    return lines


def _read_blocks(dat_path: Path, components: list[dict], layout: str, lines: int) -> dict[tuple[int, int], np.ndarray]:
    """Every subcomponent's (lines, width) array, keyed by (component, subcomponent) index."""
    buffer = dat_path.read_bytes()
    keys = [(ci, si) for ci, c in enumerate(components) for si in range(len(c["subcomponents"]))]
    subs = {(ci, si): components[ci]["subcomponents"][si] for ci, si in keys}
    if layout == "SCAN":
        line = np.dtype([(f"{ci}.{si}", subs[ci, si]["dtype"], (subs[ci, si]["width"],)) for ci, si in keys])
        table = np.frombuffer(buffer, dtype=line, count=lines)
        return {key: np.array(table[f"{key[0]}.{key[1]}"]).reshape(lines, subs[key]["width"]) for key in keys}
    data, offset = {}, 0
    for key in keys:
        sub = subs[key]
        data[key] = np.frombuffer(buffer, dtype=sub["dtype"], count=lines * sub["width"],
                                  offset=offset).reshape(lines, sub["width"]).copy()
        offset += lines * sub["size"]
    return data


def _frame(chosen: dict, components: list[dict], data: dict, source: str) -> IconFrame:
    index = components.index(chosen)

    def block(names, component_index=index):
        sub = _find(components[component_index]["subcomponents"], names)
        if sub is None:
            return None, None
        return sub, data[component_index, components[component_index]["subcomponents"].index(sub)]

    range_sub, range_values = block(RANGE_NAMES)
    images = {}
    for label, names in (("intensity", INTENSITY_NAMES), ("scatter", SCATTER_NAMES)):
        sub, values = block(names)
        if sub is not None and sub["width"] != range_sub["width"]:
            raise ScanError(f"{source}: component {chosen['name']!r}: {sub['name']} is {sub['width']} wide, "
                            f"the Range {range_sub['width']}: inconsistent widths")
        images[label] = values
    mark_sub, marks = block(MARK_NAMES)
    if mark_sub is None:  # dual exposure frames carry the marks in the first component only
        for other in range(len(components)):
            mark_sub, marks = block(MARK_NAMES, other)
            if mark_sub is not None:
                break
    if mark_sub is not None:
        if mark_sub["valuetype"] != "INT":
            raise ScanError(f"{source}: unsupported value type {mark_sub['valuetype']} for Mark data; "
                            "mark data is INT")
        if mark_sub["width"] not in MARK_WIDTHS:
            raise ScanError(f"{source}: Mark data of width {mark_sub['width']} ({mark_sub['size']} bytes a line) "
                            "is unsupported; mark data is 2 values (8 bytes, standard) or 5 (20 bytes, extended)")
    return IconFrame(range_values, chosen["worldrangetraits"], chosen["sensorrangetraits"],
                     chosen["genistreamtraits"], intensity=images["intensity"], scatter=images["scatter"],
                     marks=marks, component=chosen["name"], source=source)


def _axes(frame: IconFrame) -> tuple[AxisTraits, AxisTraits | None, AxisTraits]:
    source, traits = frame.source, frame.genistream_traits
    if traits is not None:
        axes = []
        for axis in "abc":
            where = "<genistreamtraits>"
            if axis == "b" and not any(k.lower().startswith("b axis") for k in traits):
                axes.append(None)
                continue
            axes.append(AxisTraits(
                scale=_number(traits, f"{axis} axis range scale", source, where),
                offset=_number(traits, f"{axis} axis range offset", source, where),
                min=_number(traits, f"{axis} axis range min", source, where, default=-math.inf),
                max=_number(traits, f"{axis} axis range max", source, where, default=math.inf),
                missing=_flag(traits, f"{axis} axis range missing", source, where, default=axis == "c"),
                missing_value=_number(traits, f"{axis} axis range missing value", source, where, default=0.0)))
        return tuple(axes)
    world, where = frame.world_traits, "<worldrangetraits>"
    lower_x, upper_x = _number(world, "lower bound x", source, where), _number(world, "upper bound x", source, where)
    lower_r, upper_r = _number(world, "lower bound r", source, where), _number(world, "upper bound r", source, where)
    z_scale = (upper_r - lower_r) / WORD_RANGE_STEPS
    a = AxisTraits((upper_x - lower_x) / frame.range.shape[1], lower_x, 0, frame.range.shape[1] - 1)
    return a, None, AxisTraits(z_scale, lower_r - z_scale, 1, RAW_MAX, True, 0)


def _profile_distance(b: AxisTraits | None, unit: float, calibration: Calibration | None, source: str) -> float:
    if b is not None:
        if not b.scale > 0:
            raise ScanError(f"{source}: b axis range scale {b.scale} is not positive (the distance between profiles)")
        return b.scale * unit
    if calibration is not None:
        log.info("%s: no b axis in the traits; profile distance %.6g mm from the calibration given", source,
                 calibration.y_pitch_mm)
        return calibration.y_pitch_mm
    raise ScanError(f"{source}: the frame does not give the distance between profiles (no genistreamtraits b axis); "
                    "give a calibration with profile_distance_mm")


def _check_convertible(frame: IconFrame) -> None:
    """Refuse a frame whose range is not 16-bit heights in world units."""
    if not frame.calibrated:
        if frame.sensor_traits is not None:
            raise ScanError(
                f"{frame.source}: uncalibrated iCon frame (sensorrangetraits): its range values are laser positions "
                "on the sensor (sensor rows, 1/16 px), not heights in mm, and no trait turns them into mm; save "
                "calibrated (rectified) frames from the camera, with worldrangetraits")
        raise ScanError(f"{frame.source}: the range component has neither worldrangetraits nor sensorrangetraits")
    if frame.range.dtype != VALUE_TYPES["WORD"]:
        raise ScanError(f"{frame.source}: Range of value type {_type_name(frame.range.dtype)} is not supported; "
                        "binpick reads 16-bit (WORD) range values")


def _check_axes(a: AxisTraits, c: AxisTraits, source: str) -> None:
    if not c.scale > 0:
        raise ScanError(f"{source}: c axis range scale {c.scale} is not positive: heights would fall as the range "
                        "value grows, binpick expects z up")
    if not a.scale > 0:
        raise ScanError(f"{source}: a axis range scale {a.scale} is not positive (the x resolution)")


def _pulses(pulses_per_profile: float | None, profile_distance: float, calibration: Calibration | None,
            source: str) -> tuple[float, float]:
    """(pulses_per_mm, pulses_per_profile) from the encoder, else from the calibration given, else nominal."""
    if pulses_per_profile is not None:
        return pulses_per_profile / profile_distance, pulses_per_profile
    if calibration is not None:
        return calibration.pulses_per_mm, calibration.pulses_per_mm * profile_distance
    log.info("%s: no moving encoder in the mark data; pulses per profile set to a nominal 1", source)
    return 1.0 / profile_distance, 1.0


def _type_name(dtype: np.dtype) -> str:
    return next((name for name, t in VALUE_TYPES.items() if t == np.dtype(dtype).newbyteorder("<")), str(dtype))


# ----------------------------------------------------------------------------------- files out
def _rows_delivered(scan: Scan) -> np.ndarray:
    """Rows to write: all but the rows of missing data inserted for `scan.profile_gaps`."""
    kept = np.ones(scan.shape[0], dtype=bool)
    for row, count in scan.profile_gaps:
        rows = slice(row, row + count)
        if not scan.valid[rows].any():
            kept[rows] = False
    return kept


def _dat_bytes(blocks: list[tuple[str, str, np.ndarray]], layout: str) -> bytes:
    if layout == "SUBCOMPONENT":
        return b"".join(np.ascontiguousarray(values).tobytes() for _, _, values in blocks)
    lines = blocks[0][2].shape[0]
    line = np.dtype([(name, values.dtype, (values.shape[1],)) for name, _, values in blocks])
    table = np.zeros(lines, dtype=line)
    for name, _, values in blocks:
        table[name] = values
    return table.tobytes()


def _xml_text(frame: IconFrame, blocks: list[tuple[str, str, np.ndarray]], layout: str) -> str:
    """The description in the style of SICK's samples (element and parameter names, their order)."""
    line_bytes = sum(values.shape[1] * values.dtype.itemsize for _, _, values in blocks)
    root = ET.Element("icon_data_format", {"name": "", "valuetype": ""})
    _add_parameters(root, {"size": str(line_bytes), "version": "1", "layout": layout})
    component = ET.SubElement(root, "component", {"name": frame.component, "valuetype": "Hi3D"})
    _add_parameters(component, {"size": str(line_bytes), "height": "1"})
    for tag, traits in (("worldrangetraits", frame.world_traits), ("sensorrangetraits", frame.sensor_traits),
                        ("genistreamtraits", frame.genistream_traits)):
        if traits is not None:
            _add_parameters(ET.SubElement(component, tag), traits)
    for name, valuetype, values in blocks:
        sub = ET.SubElement(component, "subcomponent", {"name": name, "valuetype": valuetype})
        _add_parameters(sub, {"size": str(values.shape[1] * values.dtype.itemsize), "width": str(values.shape[1])})
    _add_parameters(ET.SubElement(root, "additionalinfo"), {"writer": "binpick",
                                                            LINES_PARAMETER: str(frame.range.shape[0])})
    ET.indent(root, space="    ")
    return ET.tostring(root, encoding="unicode", short_empty_elements=False) + "\n"


def _add_parameters(element: ET.Element, parameters: dict[str, str]) -> None:
    for name, value in parameters.items():
        ET.SubElement(element, "parameter", {"name": name}).text = value


def _number_text(value: float) -> str:
    """A number as SICK's files write it: integers bare, floats to full precision, -inf/inf."""
    value = float(value)
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return str(int(value)) if value.is_integer() and abs(value) < 2 ** 53 else repr(value)
