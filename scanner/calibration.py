"""The IVC-3D calibration: encoder pulses, profile distance and height scale.

The keys are those of the calibration JSON in DESIGN.md. The defaults are the
thesis's settings (Skalski & Zaborowski 2012, §3.1): 86.916 encoder pulses per mm,
0.5 mm between profiles (so 43.458 pulses per profile and 2 px per mm), 200
profiles of 200 points at 0.5 mm.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Relative disagreement tolerated between pulses_per_profile and
# pulses_per_mm * profile_distance_mm (the scanner software rounds to 3 decimals).
PULSES_PER_PROFILE_RTOL = 1e-3
# The most pixels a range image may have: 8192 x 8192 (a 512 MiB height map in float64, and the
# pipeline holds several), far above the IVC-3D's 1536 points a profile. Readers refuse larger
# images from their headers, before anything is allocated.
MAX_PIXELS = 8192 * 8192


def _is_number(value: object) -> bool:
    """A real number (numpy scalars included) that fits a float; not a bool."""
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        return False
    try:
        float(value)
    except OverflowError:
        return False
    return True


class CalibrationError(ValueError):
    """A calibration that is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class Calibration:
    """Scanner calibration, in the units of the calibration JSON.

    Attributes
    ----------
    pulses_per_mm : float
        Encoder pulses per millimetre of scanner travel.
    profile_distance_mm : float
        Distance between two profiles (image rows) set in the scanner software.
    pulses_per_profile : float
        Encoder pulses between two profiles; derived from the two above when not given.
    number_of_profiles : int
        Rows of the range image.
    x_resolution_mm : float
        Spacing of the points along the laser line (image columns).
    width_px : int
        Columns of the range image.
    z_scale_mm : float
        Height of one raw range unit.
    z_offset_mm : float
        Height of raw value 0 (which itself always means missing data).
    """

    pulses_per_mm: float = 86.916
    profile_distance_mm: float = 0.5
    pulses_per_profile: float = field(default=math.nan)
    number_of_profiles: int = 200
    x_resolution_mm: float = 0.5
    width_px: int = 200
    z_scale_mm: float = 0.01
    z_offset_mm: float = 0.0

    def __post_init__(self) -> None:
        self.validate()

    def _derived_pulses_per_profile(self) -> float:
        return self.pulses_per_mm * self.profile_distance_mm

    # -- derived quantities -------------------------------------------------
    @property
    def y_pitch_mm(self) -> float:
        """Distance between two rows: pulses per profile over pulses per mm."""
        return self.pulses_per_profile / self.pulses_per_mm

    @property
    def x_pitch_mm(self) -> float:
        """Distance between two columns."""
        return self.x_resolution_mm

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (rows, columns) this calibration describes."""
        return (self.number_of_profiles, self.width_px)

    @property
    def extent_mm(self) -> tuple[float, float]:
        """Field of view (x, y) in mm covered by the image."""
        return (self.width_px * self.x_pitch_mm, self.number_of_profiles * self.y_pitch_mm)

    @property
    def z_max_mm(self) -> float:
        """Highest height the 16-bit range can hold."""
        return 65535 * self.z_scale_mm + self.z_offset_mm

    # -- checks --------------------------------------------------------------
    def validate(self, source: str = "calibration") -> None:
        """Raise `CalibrationError` naming the first bad key and its value.

        Fills in `pulses_per_profile` when it was left out (NaN).
        """
        for key in ("pulses_per_mm", "profile_distance_mm", "pulses_per_profile",
                    "x_resolution_mm", "z_scale_mm"):
            value = getattr(self, key)
            if key == "pulses_per_profile" and isinstance(value, float) and math.isnan(value):
                object.__setattr__(self, key, self._derived_pulses_per_profile())
                continue
            if not _is_number(value) or not math.isfinite(value) or value <= 0:
                raise CalibrationError(f"{source}: {key} must be a positive number, got {value!r}")
            object.__setattr__(self, key, float(value))
        for key in ("number_of_profiles", "width_px"):
            value = getattr(self, key)
            if not (_is_number(value) and math.isfinite(value) and float(value).is_integer() and value > 0):
                raise CalibrationError(f"{source}: {key} must be a positive integer, got {value!r}")
            object.__setattr__(self, key, int(value))
        if self.number_of_profiles * self.width_px > MAX_PIXELS:
            raise CalibrationError(f"{source}: {self.number_of_profiles} profiles of {self.width_px} px is more than "
                                   f"the {MAX_PIXELS} pixels binpick reads (scanner.calibration.MAX_PIXELS)")
        if not _is_number(self.z_offset_mm) or not math.isfinite(self.z_offset_mm):
            raise CalibrationError(f"{source}: z_offset_mm must be a finite number, got {self.z_offset_mm!r}")
        object.__setattr__(self, "z_offset_mm", float(self.z_offset_mm))
        product = self._derived_pulses_per_profile()
        if not math.isclose(self.pulses_per_profile, product, rel_tol=PULSES_PER_PROFILE_RTOL):
            raise CalibrationError(
                f"{source}: pulses_per_profile {self.pulses_per_profile} disagrees with "
                f"pulses_per_mm * profile_distance_mm = {product:.6g}")

    def check_image(self, shape: tuple[int, ...], source: str = "image") -> None:
        """Raise `CalibrationError` if an image of `shape` does not fit this calibration."""
        if len(shape) != 2:
            raise CalibrationError(f"{source}: a range image has 2 dimensions, got shape {tuple(shape)}")
        rows, cols = shape
        if cols != self.width_px:
            raise CalibrationError(f"{source}: image width {cols} px disagrees with calibration width_px {self.width_px}")
        if rows != self.number_of_profiles:
            raise CalibrationError(
                f"{source}: image has {rows} rows but the calibration has number_of_profiles {self.number_of_profiles}")

    def with_shape(self, shape: tuple[int, int]) -> "Calibration":
        """The same calibration for an image of another (rows, columns) shape."""
        return dataclasses.replace(self, number_of_profiles=int(shape[0]), width_px=int(shape[1]))

    # -- JSON ------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "calibration") -> "Calibration":
        """Build from a dict with the JSON keys; every key but pulses_per_profile is required."""
        if not isinstance(data, dict):
            raise CalibrationError(f"{source}: expected a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise CalibrationError(f"{source}: unknown key {unknown[0]!r}")
        missing = [n for n in names if n not in data and n != "pulses_per_profile"]
        if missing:
            raise CalibrationError(f"{source}: missing key {sorted(missing)[0]!r}")
        kwargs = dict(data)
        calibration = object.__new__(cls)
        for name, value in kwargs.items():
            object.__setattr__(calibration, name, value)
        if "pulses_per_profile" not in kwargs:
            object.__setattr__(calibration, "pulses_per_profile", math.nan)
        calibration.validate(source)
        return calibration

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """Read a calibration JSON file."""
        from .files import require_regular_file

        path = Path(path)
        if path.is_dir():
            raise CalibrationError(f"{path}: is a folder, not a calibration JSON file")
        try:
            require_regular_file(path, "calibration file")  # a FIFO would block the read for ever
            text = path.read_text()
        except FileNotFoundError:
            raise CalibrationError(f"{path}: calibration file not found") from None
        except UnicodeDecodeError as exc:
            raise CalibrationError(f"{path}: not valid JSON ({exc})") from None
        except ValueError as exc:  # not a regular file
            raise CalibrationError(str(exc)) from None
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read the calibration ({exc.strerror or exc})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: not valid JSON ({exc})") from None
        return cls.from_dict(data, source=str(path))

    def save(self, path: str | Path) -> Path:
        """Write this calibration as JSON."""
        from .files import write_text_atomic

        return write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")
