"""Scoring a results file against the ground truth of simulated scenes (``binpick evaluate``).

Every results record (DESIGN.md, "Results on disk") is judged by the first pick it
ranks, the one a robot would take:

- ``ok``: the pick is matched to a ground-truth instance (`registration.match.match_pick`)
  and is **correct** at a threshold when its errors pass the threshold *and* the
  instance is pickable -- "a real instance, and a pickable one: topmost or unoccluded
  above". The stricter **free** success also asks that nothing lies on the instance;
- ``no_candidate``: correct only when the scene has no pickable instance, else a miss;
- ``error``: counted as an error, neither a success nor a false pick.

A **false pick** is a pick the system was confident in (confidence at or above
`CONFIDENT`) that is not correct at the loosest threshold (the first one: ADD-S below
10 % of the part's diameter) -- the failure a robot cannot recover from.

A results record and a ground truth are matched by the scan's file name, and then by
the scan's bytes: where both record them (``scan_sha256``, written by ``binpick locate``
and by the simulator since they have it), a record made from another scan than the
ground truth's scene (another scene of the same name) is refused, never scored.
Files without the field (older ones) are still read, without that check.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from scanner.files import write_text_atomic
from scanner.parts import Symmetry, part_from_name
from scanner.scene import GROUND_TRUTH_SUFFIX, load_ground_truth

from .batch import read_results
from .match import Match, match_pick
from .metrics import DEFAULT_THRESHOLDS, PoseErrors, Threshold

STATUS_OK = "ok"
STATUS_NO_CANDIDATE = "no_candidate"
STATUS_ERROR = "error"
STATUSES = (STATUS_OK, STATUS_NO_CANDIDATE, STATUS_ERROR)

# Confidence at and above which a wrong pick counts as a false pick.
CONFIDENT = 0.8
# The tail the summary reports besides the median.
TAIL_PERCENTILE = 95.0
# Errors of the refined and the rough pose that the summary describes.
SUMMARY_ERRORS = ("translation_mm", "axis_deg", "add_s_mm")
# Prefix of the rough pose's errors in `Match.errors`.
ROUGH_PREFIX = "rough_"
# The key of the whole scan's time in a record's ``timing_ms``.
TOTAL_STAGE = "total"
# Results files round rotations to 1e-6; a matrix further than this from a rotation is refused.
ROTATION_TOLERANCE = 1e-4

# Decimals in the Markdown tables.
DECIMALS_MM = 2
DECIMALS_DEG = 2
DECIMALS_CONFIDENCE = 2
DECIMALS_MS = 1
DECIMALS_PERCENT = 1
MISSING_CELL = "-"


@dataclass
class ScanEvaluation:
    """How one scan's first pick fares against its ground truth.

    Attributes
    ----------
    scan : str
        The scan as the results record names it.
    status : str
        ``ok``, ``no_candidate`` or ``error``.
    instance : int or None
        Ground-truth id of the instance the pick was matched to.
    free, topmost : bool or None
        Whether nothing lies on that instance, whether it is the scene's topmost.
    errors : dict or None
        Errors of the refined pose (``rotation_deg``, ``axis_deg``, ``translation_mm``,
        ``add_mm``, ``add_s_mm``, ``mssd_mm``).
    rough_errors : dict or None
        Errors of the rough pose (``translation_mm``, ``axis_deg``, ``rotation_deg``, ``add_s_mm``).
    confidence : float or None
        The pick's confidence.
    correct : dict
        Threshold name -> the scan counts as a success (pickable instance).
    correct_free : dict
        Threshold name -> a success on an instance nothing lies on.
    false_pick : bool
        Confident, and not correct at the loosest threshold.
    timing_ms : dict
        The record's ``timing_ms``.
    message : str or None
        The error message of an ``error`` record.
    """

    scan: str
    status: str
    instance: int | None = None
    free: bool | None = None
    topmost: bool | None = None
    errors: dict | None = None
    rough_errors: dict | None = None
    confidence: float | None = None
    correct: dict = field(default_factory=dict)
    correct_free: dict = field(default_factory=dict)
    false_pick: bool = False
    timing_ms: dict = field(default_factory=dict)
    message: str | None = None

    @property
    def matched(self) -> bool:
        """The scan has a pick matched to a ground-truth instance."""
        return self.errors is not None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class EvaluationReport:
    """Per-scan evaluations of a results file and what they add up to.

    Attributes
    ----------
    rows : list of ScanEvaluation
        One per results record, in the file's order.
    thresholds : tuple of Threshold
        The first is the loose one that decides false picks.
    confident : float
        Confidence from which a wrong pick is a false pick.
    """

    rows: list[ScanEvaluation]
    thresholds: tuple[Threshold, ...] = DEFAULT_THRESHOLDS
    confident: float = CONFIDENT

    def summary(self) -> dict:
        """What the rows add up to.

        Returns
        -------
        dict
            ``scans``, ``ok``, ``no_candidate``, ``error`` (counts); ``success_rate`` and
            ``free_success_rate`` (threshold name -> fraction of all scans);
            ``false_pick_rate`` (fraction of all scans); ``matched`` (picks matched to an
            instance); ``refined`` and ``rough`` (error name -> ``{"median", "p95"}`` over
            the matched picks); ``refined_better_fraction`` (of the matched picks, those
            whose refined ADD-S is below the rough one's); ``time_ms`` (``median`` and
            ``p95`` of ``timing_ms.total`` per scan, ``stages``: stage -> median).
            Rates and statistics of nothing are None.
        """
        scans = len(self.rows)
        matched = [row for row in self.rows if row.matched]
        return {
            "scans": scans,
            **{status: sum(row.status == status for row in self.rows) for status in STATUSES},
            "success_rate": {t.name: _rate(sum(row.correct[t.name] for row in self.rows), scans)
                             for t in self.thresholds},
            "free_success_rate": {t.name: _rate(sum(row.correct_free[t.name] for row in self.rows), scans)
                                  for t in self.thresholds},
            "false_pick_rate": _rate(sum(row.false_pick for row in self.rows), scans),
            "matched": len(matched),
            "refined": {name: _statistics([row.errors[name] for row in matched]) for name in SUMMARY_ERRORS},
            "rough": {name: _statistics([row.rough_errors[name] for row in matched]) for name in SUMMARY_ERRORS},
            "refined_better_fraction": _rate(
                sum(row.errors["add_s_mm"] < row.rough_errors["add_s_mm"] for row in matched), len(matched)),
            "time_ms": _timing_summary(self.rows),
        }

    def to_dict(self) -> dict:
        """The summary, the settings it was made with, and every row (JSON-ready)."""
        return {
            "summary": self.summary(),
            "thresholds": [dataclasses.asdict(t) for t in self.thresholds],
            "confident": self.confident,
            "rows": [row.to_dict() for row in self.rows],
        }


def evaluate(results: list[dict] | str | Path, gt_dir: str | Path,
             thresholds: Sequence[Threshold] = DEFAULT_THRESHOLDS, model_points: np.ndarray | None = None,
             symmetry: Symmetry | None = None, confident: float = CONFIDENT) -> EvaluationReport:
    """Score each scan's first pick against the ground truth of its scene.

    A pick is correct at a threshold when its errors pass the threshold and the
    instance it is matched to is pickable (`Match.pickable`): the issue's definition,
    "a real instance, and a pickable one: topmost or unoccluded above". The report
    also gives the stricter rate where the instance must be free (nothing lies on it).
    A ``no_candidate`` scan is correct (at every threshold, in both rates) when its
    scene has no pickable instance, and a miss otherwise. An ``error`` scan is neither
    a success nor a false pick, and needs no ground truth (the file may be no scene at all). A false pick is a pick with confidence >= `confident`
    that is not correct at the first (loosest) threshold.

    Parameters
    ----------
    results : list of dict, or str or Path
        Results records, or the ``.jsonl`` file of ``binpick locate``.
    gt_dir : str or Path
        Folder of the ground truth: scan ``.../NAME.png`` is judged by ``gt_dir/NAME.gt.json``.
    thresholds : sequence of Threshold
        When a pick counts as correct; the first is the loose one that decides false picks.
    model_points : (N, 3) ndarray, optional
        Model points for ADD-S; by default the vertices of the generated part the
        ground truth names (``"part"``, e.g. ``M8x16``).
    symmetry : Symmetry, optional
        The part's symmetry; by default the ground truth's ``"symmetry"``.
    confident : float
        Confidence from which a wrong pick is a false pick.

    Returns
    -------
    EvaluationReport

    Raises
    ------
    ValueError
        A scan has no ground truth file, a record is malformed, or no threshold is given.
    """
    thresholds = tuple(thresholds)
    if not thresholds:
        raise ValueError("evaluate needs at least one threshold (the first decides false picks)")
    records = read_results(results) if isinstance(results, (str, Path)) else list(results)
    parts: dict[str, np.ndarray] = {}
    rows = []
    for index, record in enumerate(records):
        scan = _scan_name(record, index)
        if record.get("status") == STATUS_ERROR:  # a file that could not be read may have no scene behind it
            rows.append(_evaluate_record(record, scan, {}, np.zeros((0, 3)), Symmetry(), thresholds, confident))
            continue
        truth = _ground_truth(gt_dir, scan)
        _check_same_scan(record, truth, scan, gt_dir)
        points = model_points if model_points is not None else _part_points(truth, scan, parts)
        rows.append(_evaluate_record(record, scan, truth, points, symmetry or _symmetry(truth), thresholds,
                                     confident))
    return EvaluationReport(rows, thresholds, confident)


# --------------------------------------------------------------------------- one record
def _evaluate_record(record: dict, scan: str, truth: dict, points: np.ndarray, symmetry: Symmetry,
                     thresholds: tuple[Threshold, ...], confident: float) -> ScanEvaluation:
    status = record.get("status")
    timing = dict(record.get("timing_ms") or {})
    if status == STATUS_OK:
        return _evaluate_pick(_first_pick(record, scan), scan, truth, points, symmetry, thresholds, confident,
                              timing)
    if status == STATUS_NO_CANDIDATE:
        right = not _has_pickable(truth)
        verdict = {t.name: right for t in thresholds}
        return ScanEvaluation(scan, status, correct=verdict, correct_free=dict(verdict), timing_ms=timing)
    if status == STATUS_ERROR:
        wrong = {t.name: False for t in thresholds}
        return ScanEvaluation(scan, status, correct=wrong, correct_free=dict(wrong), timing_ms=timing,
                              message=record.get("error"))
    raise ValueError(f"{scan}: unknown status {status!r} (expected one of {', '.join(STATUSES)})")


def _evaluate_pick(pick: dict, scan: str, truth: dict, points: np.ndarray, symmetry: Symmetry,
                   thresholds: tuple[Threshold, ...], confident: float, timing: dict) -> ScanEvaluation:
    pose, rough_pose = _rigid(pick["pose"], scan), _rigid(pick["rough_pose"], scan)
    confidence = float(pick["confidence"])
    match = match_pick(pose, rough_pose, _rigid_truth(truth, scan), points, symmetry)
    if match is None:  # a pick in a scene without parts: wrong at every threshold
        wrong = {t.name: False for t in thresholds}
        return ScanEvaluation(scan, STATUS_OK, confidence=confidence, correct=wrong, correct_free=dict(wrong),
                              false_pick=confidence >= confident, timing_ms=timing)
    passed = _passes(match, thresholds, _diameter(truth, points))
    correct = {name: ok and match.pickable for name, ok in passed.items()}
    refined, rough = _split_errors(match.errors)
    return ScanEvaluation(
        scan, STATUS_OK, instance=match.instance, free=match.free, topmost=match.topmost,
        errors=refined, rough_errors=rough, confidence=confidence, correct=correct,
        correct_free={name: ok and match.free for name, ok in passed.items()},
        false_pick=confidence >= confident and not correct[thresholds[0].name], timing_ms=timing)


def _passes(match: Match, thresholds: tuple[Threshold, ...], diameter_mm: float) -> dict[str, bool]:
    """Threshold name -> the matched pick's refined errors pass it (pickability aside)."""
    errors = PoseErrors(**{f.name: match.errors[f.name] for f in dataclasses.fields(PoseErrors)})
    return {t.name: t.passes(errors, diameter_mm) for t in thresholds}


def _split_errors(errors: dict) -> tuple[dict, dict]:
    """`Match.errors` as the refined pose's errors and the rough pose's (without the prefix)."""
    refined = {k: float(v) for k, v in errors.items() if not k.startswith(ROUGH_PREFIX)}
    rough = {k[len(ROUGH_PREFIX):]: float(v) for k, v in errors.items() if k.startswith(ROUGH_PREFIX)}
    return refined, rough


def _has_pickable(truth: dict) -> bool:
    """The scene has an instance the evaluation counts as pickable: a free one, or a topmost one."""
    return truth.get("topmost") is not None or any(r["pickable"] for r in truth["instances"])


def _first_pick(record: dict, scan: str) -> dict:
    picks = record.get("picks") or []
    if not picks:
        raise ValueError(f"{scan}: status is ok but the record has no picks")
    missing = [key for key in ("pose", "rough_pose", "confidence") if key not in picks[0]]
    if missing:
        raise ValueError(f"{scan}: the first pick has no {', '.join(missing)}")
    return picks[0]


# --------------------------------------------------------------------------- inputs
def _scan_name(record: dict, index: int) -> str:
    if "scan" not in record:
        raise ValueError(f"results record {index + 1} names no scan")
    return str(record["scan"])


def _ground_truth(gt_dir: str | Path, scan: str) -> dict:
    """The ground truth of `scan`: ``gt_dir/STEM.gt.json``, STEM the scan's file name without suffix."""
    path = Path(gt_dir) / f"{Path(scan).stem}{GROUND_TRUTH_SUFFIX}"
    if not path.is_file():
        raise ValueError(f"no ground truth for scan {scan}: {path} does not exist")
    return load_ground_truth(path)


def _check_same_scan(record: dict, truth: dict, scan: str, gt_dir: str | Path) -> None:
    """Refuse a record made from other bytes than the scan of its ground truth's scene (where both say)."""
    made_from, truth_of = record.get("scan_sha256"), truth.get("scan_sha256")
    if made_from and truth_of and made_from != truth_of:
        raise ValueError(f"{scan}: the results were made from a scan (SHA-256 {made_from[:12]}..., "
                         f"{record.get('scan_bytes')} bytes) other than the one of the scene in {gt_dir} "
                         f"(SHA-256 {truth_of[:12]}..., {truth.get('scan_bytes')} bytes): the ground truth of "
                         "another scene with the same name? Give the folder the scans were simulated into")


def _part_points(truth: dict, scan: str, cache: dict[str, np.ndarray]) -> np.ndarray:
    """Vertices of the generated part the ground truth names, built once per name."""
    name = truth.get("part")
    if name not in cache:
        try:
            cache[name] = np.asarray(part_from_name(str(name)).mesh.vertices, dtype=float)
        except ValueError as exc:
            raise ValueError(f"{scan}: {exc} (pass model_points)") from None
    return cache[name]


def _symmetry(truth: dict) -> Symmetry:
    return Symmetry.from_dict(truth["symmetry"]) if truth.get("symmetry") else Symmetry()


def _diameter(truth: dict, points: np.ndarray) -> float:
    """The part's diameter: as the ground truth records it, else twice the farthest model point."""
    if truth.get("diameter_mm"):
        return float(truth["diameter_mm"])
    return 2.0 * float(np.linalg.norm(points, axis=1).max())


def _rigid(pose, scan: str) -> np.ndarray:
    """A 4 x 4 pose with its rotation made exactly orthonormal.

    Poses on disk are rounded to 1e-6, and the arc cosines of the metrics turn that
    rounding into errors of up to a tenth of a degree between identical poses.
    """
    pose = np.array(pose, dtype=float)
    if pose.shape != (4, 4):
        raise ValueError(f"{scan}: a pose must be 4 x 4, got shape {pose.shape}")
    u, _, vt = np.linalg.svd(pose[:3, :3])
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    if np.abs(rotation - pose[:3, :3]).max() > ROTATION_TOLERANCE:
        raise ValueError(f"{scan}: a pose's rotation part is not a rotation")
    pose[:3, :3] = rotation
    return pose


def _rigid_truth(truth: dict, scan: str) -> dict:
    """The ground truth with every instance pose made rigid (see `_rigid`)."""
    instances = [{**record, "pose": _rigid(record["pose"], scan)} for record in truth["instances"]]
    return {**truth, "instances": instances}


# --------------------------------------------------------------------------- summary
def _rate(count: int, total: int) -> float | None:
    return count / total if total else None


def _statistics(values: list[float]) -> dict:
    """Median and tail percentile of `values` (None of none)."""
    if not values:
        return {"median": None, "p95": None}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, TAIL_PERCENTILE))}


def _timing_summary(rows: list[ScanEvaluation]) -> dict:
    """Median and tail of the time per scan, and the median of each stage (over the scans that timed it)."""
    totals = [row.timing_ms[TOTAL_STAGE] for row in rows if TOTAL_STAGE in row.timing_ms]
    stages = list(dict.fromkeys(k for row in rows for k in row.timing_ms if k != TOTAL_STAGE))
    return {
        **_statistics(totals),
        "stages": {stage: float(np.median([row.timing_ms[stage] for row in rows if stage in row.timing_ms]))
                   for stage in stages},
    }


# --------------------------------------------------------------------------- output
def format_table(report: EvaluationReport) -> str:
    """The report as Markdown: a table of the scans, then a table of the summary."""
    return _scan_table(report) + "\n\n" + _summary_table(report.summary(), report.thresholds) + "\n"


def write_summary(report: EvaluationReport, path: str | Path) -> Path:
    """Write the summary, the settings and the rows as JSON to `path`; return the path."""
    return write_text_atomic(path, json.dumps(report.to_dict(), indent=1) + "\n")


def _scan_table(report: EvaluationReport) -> str:
    strict = report.thresholds[-1].name
    header = ["scan", "status", "instance", "translation mm", "axis deg", "rough translation mm",
              "rough axis deg", "confidence", f"correct ({strict})", "time ms"]
    lines = [_markdown_row(header), _markdown_row(["---"] * len(header))]
    for row in report.rows:
        refined, rough = row.errors or {}, row.rough_errors or {}
        lines.append(_markdown_row([
            Path(row.scan).name, row.status, _cell(row.instance),
            _cell(refined.get("translation_mm"), DECIMALS_MM), _cell(refined.get("axis_deg"), DECIMALS_DEG),
            _cell(rough.get("translation_mm"), DECIMALS_MM), _cell(rough.get("axis_deg"), DECIMALS_DEG),
            _cell(row.confidence, DECIMALS_CONFIDENCE), _cell(row.correct[strict]),
            _cell(row.timing_ms.get(TOTAL_STAGE), DECIMALS_MS)]))
    return "\n".join(lines)


def _summary_table(summary: dict, thresholds: tuple[Threshold, ...]) -> str:
    rows = [("scans", str(summary["scans"])),
            ("ok / no candidate / error", f"{summary['ok']} / {summary['no_candidate']} / {summary['error']}")]
    rows += [(f"success ({t.name})", _percent(summary["success_rate"][t.name])) for t in thresholds]
    rows += [(f"free success ({t.name})", _percent(summary["free_success_rate"][t.name])) for t in thresholds]
    rows += [("false picks", _percent(summary["false_pick_rate"])), ("matched picks", str(summary["matched"]))]
    for pose in ("refined", "rough"):
        for name in SUMMARY_ERRORS:
            stats = summary[pose][name]
            decimals = DECIMALS_DEG if name.endswith("_deg") else DECIMALS_MM
            rows.append((f"{pose} {_label(name)} (median / p95)",
                         f"{_cell(stats['median'], decimals)} / {_cell(stats['p95'], decimals)}"))
    rows.append(("refined ADD-S below rough", _percent(summary["refined_better_fraction"])))
    time = summary["time_ms"]
    rows.append(("time per scan ms (median / p95)",
                 f"{_cell(time['median'], DECIMALS_MS)} / {_cell(time['p95'], DECIMALS_MS)}"))
    rows += [(f"{stage} ms (median)", _cell(value, DECIMALS_MS)) for stage, value in time["stages"].items()]
    lines = [_markdown_row(["metric", "value"]), _markdown_row(["---", "---"])]
    return "\n".join(lines + [_markdown_row(list(row)) for row in rows])


def _label(name: str) -> str:
    """``translation_mm`` -> ``translation mm``; ``add_s_mm`` -> ``ADD-S mm``."""
    return name.replace("add_s", "ADD-S").replace("_", " ")


def _cell(value, decimals: int | None = None) -> str:
    if value is None:
        return MISSING_CELL
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if decimals is None:
        return str(value)
    return f"{value:.{decimals}f}"


def _percent(rate: float | None) -> str:
    return MISSING_CELL if rate is None else f"{100.0 * rate:.{DECIMALS_PERCENT}f} %"


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


__all__ = ["CONFIDENT", "EvaluationReport", "ScanEvaluation", "evaluate", "format_table", "write_summary"]
