"""The click types every ``binpick`` subcommand parses its options with, so that one rule holds everywhere.

A number is checked where it is parsed: finite (``nan`` and ``inf`` are refused; click's
own `FloatRange` lets NaN through, since every comparison with NaN is false) and in its
range. The triangulation angle follows the virtual scanner's rule
(`scanner.ivc3d.IVC3DConfig`: strictly between 0 and 90 degrees) in ``simulate``,
``build-db --angle`` and ``locate --camera-angle`` alike. Input files that exist must
be regular files (`InputFile`): a FIFO would block the read for ever.
"""

from __future__ import annotations

import math

import click

from scanner.files import require_regular_file

from .threads import MAX_WORKERS_PER_CORE, max_workers


class FiniteFloat(click.FloatRange):
    """A finite float, optionally within a range (the bounds as `click.FloatRange` takes them)."""

    name = "finite float"

    def convert(self, value, param, ctx):
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return super().convert(number, param, ctx)


class NumberList(click.ParamType):
    """``count`` finite numbers separated by commas, as a tuple of floats; `check` refuses a bad combination.

    Parameters
    ----------
    count : int
    example : str
        Shown in the message, e.g. ``0,0,1``.
    check : callable, optional
        ``check(values) -> str | None``: a reason to refuse them.
    """

    name = "numbers"

    def __init__(self, count: int, example: str, check=None):
        self.count, self.example, self.check = count, example, check

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            values = tuple(float(v) for v in str(value).split(","))
        except ValueError:
            values = ()
        if len(values) != self.count or not all(math.isfinite(v) for v in values):
            self.fail(f"must be {self.count} finite numbers like {self.example}, got {value!r}", param, ctx)
        reason = self.check(values) if self.check else None
        if reason:
            self.fail(f"{reason}, got {value!r}", param, ctx)
        return values


class InputFile(click.Path):
    """A file to read: where it exists it must be a regular file (not a FIFO, a device or a folder).

    A path that does not exist is passed on, for the loader to say which file it
    expected (``nowhere.npz: database file not found``).
    """

    def __init__(self, what: str = "file"):
        super().__init__(dir_okay=False)
        self.what = what

    def convert(self, value, param, ctx):
        path = super().convert(value, param, ctx)
        try:
            require_regular_file(path, self.what)
        except FileNotFoundError:
            return path
        except ValueError as exc:
            self.fail(str(exc), param, ctx)
        return path


class CoreCount(click.IntRange):
    """A whole number from 1 to `registration.threads.max_workers()` (a few per core): worker processes, threads.

    Parameters
    ----------
    what : str
        What is counted, for the message (``worker processes``).
    """

    name = "count"

    def __init__(self, what: str):
        super().__init__(min=1, max=max_workers())
        self.what = what

    def convert(self, value, param, ctx):
        number = click.INT.convert(value, param, ctx)
        if not self.min <= number <= self.max:
            self.fail(f"{number} {self.what}: must be from 1 to {self.max} ({MAX_WORKERS_PER_CORE} per core of the "
                      f"{self.max // MAX_WORKERS_PER_CORE} this process may use)", param, ctx)
        return number


def _roi_order(values) -> str | None:
    x0, y0, x1, y1 = values
    return None if x0 < x1 and y0 < y1 else "needs x0 < x1 and y0 < y1"


def _not_zero(values) -> str | None:
    return None if any(v != 0 for v in values) else "must not be all zero"


# Triangulation angle in degrees: the virtual scanner's rule, strictly between 0 and 90.
ANGLE_DEG = FiniteFloat(0, 90, min_open=True, max_open=True)
# Angular step of a database in degrees.
STEP_DEG = FiniteFloat(0, 90, min_open=True)
POSITIVE = FiniteFloat(min=0, min_open=True)
NON_NEGATIVE = FiniteFloat(min=0)
FRACTION = FiniteFloat(0, 1)
# numpy's generators take seeds >= 0.
SEED = click.IntRange(min=0)
# Region of interest x0,y0,x1,y1 in mm.
ROI_MM = NumberList(4, "x0,y0,x1,y1 in mm", _roi_order)
# A direction in the model frame.
AXIS = NumberList(3, "0,0,1", _not_zero)
# Scans located at once, in their own processes; threads of each scan's pools.
WORKERS = CoreCount("worker processes")
THREADS = CoreCount("threads per scan")

__all__ = ["ANGLE_DEG", "AXIS", "CoreCount", "FRACTION", "FiniteFloat", "InputFile", "NON_NEGATIVE", "NumberList",
           "POSITIVE", "ROI_MM", "SEED", "STEP_DEG", "THREADS", "WORKERS"]
