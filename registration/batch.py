"""Batches of scans: one JSON line per scan, written as each finishes (DESIGN.md, "Results on disk").

A scan that cannot be read or used gets a line with ``status: error`` and a message
naming the file and the problem; the batch goes on. An interrupted batch keeps every
line it finished.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from database.store import DatabaseError
from scanner.calibration import Calibration, CalibrationError
from scanner.io import IMAGE_SUFFIXES, SCAN_SUFFIXES, read_scan
from scanner.scan import ScanError

from .locate import LocateResult, Locator

# Files in a scan folder that are not scans: pictures binpick writes, ground truth, calibrations.
NOT_SCANS = (".view.png", ".overlay.png", ".montage.png")


@dataclass
class BatchSummary:
    """Counts of a batch: scans ``ok`` (with a pick), ``no_candidate`` and ``error``."""

    ok: int = 0
    no_candidate: int = 0
    error: int = 0

    @property
    def total(self) -> int:
        return self.ok + self.no_candidate + self.error


def scan_paths(inputs: Iterable[str | Path]) -> list[Path]:
    """The scan files named, and those inside the folders named (sorted); pictures binpick wrote are skipped."""
    paths: list[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            found = sorted(p for p in item.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and _is_scan(p))
            paths.extend(found)
        else:
            paths.append(item)
    return paths


def _is_scan(path: Path) -> bool:
    name = path.name.lower()
    if any(name.endswith(suffix) for suffix in NOT_SCANS):
        return False
    if path.suffix.lower() == ".dat":  # an iCon frame's data: the frame is found by its .xml
        return False
    # a folder of scans holds their calibration JSONs too; .json is not a scan suffix anyway
    return path.suffix.lower() in SCAN_SUFFIXES


def result_record(scan_name: str, result: LocateResult | None, error: str | None = None) -> dict:
    """The JSON object of one scan in DESIGN.md's results schema."""
    if error is not None:
        return {"scan": scan_name, "status": "error", "error": error, "picks": [], "timing_ms": {}}
    record = {
        "scan": scan_name,
        "status": "ok" if result.picks else "no_candidate",
        "error": None,
        "picks": [pick.to_dict() for pick in result.picks],
        "timing_ms": result.timing_ms,
    }
    # parts found but out of the gripper's reach (issue 12), and why
    unreachable = [{"xyz_mm": [round(float(v), 4) for v in r.pick_point_mm], "confidence": round(float(r.confidence), 4),
                    "reason": r.no_grasp} for r in result.rejected if r.no_grasp]
    if unreachable:
        record["unreachable"] = unreachable
    return record


def locate_batch(paths: list[Path], locator: Locator, out: str | Path, calibration: Calibration | None = None,
                 overlay_dir: str | Path | None = None, progress=None) -> BatchSummary:
    """Locate parts in every scan of `paths`, appending one JSON line per scan to `out`.

    Parameters
    ----------
    paths : list of Path
    locator : Locator
    out : str or Path
        The ``.jsonl`` file (created or overwritten).
    calibration : Calibration, optional
        One calibration for all scans; by default each scan's own JSON beside it.
    overlay_dir : str or Path, optional
        Where to write a picture of each scan's result (``NAME.overlay.png``).
    progress : callable, optional
        Called with each finished record (a progress bar's update).
    """
    from .overlay import save_overlay

    summary = BatchSummary()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w") as handle:
        for path in paths:
            try:
                scan = read_scan(path, calibration)
                result = locator.locate(scan)
                record = result_record(str(path), result)
                if overlay_dir is not None:
                    save_overlay(scan, result, locator, Path(overlay_dir) / f"{path.stem}.overlay.png")
            except (ScanError, CalibrationError, DatabaseError, OSError, ValueError) as exc:
                record = result_record(str(path), None, " ".join(str(exc).split()))
            setattr(summary, record["status"], getattr(summary, record["status"]) + 1)
            handle.write(json.dumps(record) + "\n")
            handle.flush()
            if progress is not None:
                progress(record)
    return summary


def read_results(path: str | Path) -> list[dict]:
    """The records of a results ``.jsonl`` file."""
    records = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: line {number} is not JSON ({exc})") from None
    return records


__all__ = ["BatchSummary", "IMAGE_SUFFIXES", "locate_batch", "read_results", "result_record", "scan_paths"]
