"""Batches of scans: one JSON line per scan, written as each finishes (DESIGN.md, "Results on disk").

A scan that cannot be read or used gets a line with ``status: error`` and a message
naming the file and the cause; the batch goes on. That holds for every failure of one
scan: a file that cannot even be looked at (a name too long, a folder that cannot be
listed), a reader's refusal, running out of memory, an operating-system error, or a
library's own exception (wrapped with the file's name). A side output that fails (an
overlay) adds a ``warnings`` list to the scan's record and never replaces it.

How the results file is written (`scanner.files.JsonLinesWriter`): lines are appended
to the file itself, each record in one write, in input order, so that the finished
scans are on disk while the batch runs and after it is killed. A write that fails
(disk full, an I/O error) is cut back to the last whole line and ends the batch with
an `OutputError` naming the file: every record before it is intact. The run holds an
exclusive lock on the file; a second run writing the same file is refused before it
empties it. `read_results` skips, and reports, a last line without its newline.

Each record names the bytes it was made from (``scan_sha256``, ``scan_bytes``), so that
an evaluation against the ground truth of another scene of the same name is refused.

Scans in parallel (``workers`` > 1, ``binpick locate --workers N``): N worker processes,
each loading the database once from its file (memory-mapped: the templates' pages are
shared through the page cache) and building its own `Locator` with the same config,
each pinned to ``threads`` threads (`registration.threads`). The processes are forked
from a fork server, a clean process that imported binpick once (``forkserver``, with
this module preloaded; ``spawn`` where there is none), never from this process
(``fork``): a child forked from a process that has located holds copies of Open3D's TBB
and OpenCV's thread pools without their threads, and can hang in them. As with any
`multiprocessing` start but ``fork``, a script that runs a batch with several workers
keeps its own work under ``if __name__ == "__main__":``. Records come back to this process,
which alone holds the results file and writes them in input order, a whole line at a
time, as with one worker: the same scans give the same lines. A scan that kills its
worker process (a crash inside a library, the kernel's out-of-memory killer) is located
once more alone in a fresh process; if that dies too, the scan gets an error record,
and the batch goes on with a fresh pool.
"""

from __future__ import annotations

import hashlib
import logging
import multiprocessing
import os
import warnings
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from database.store import DatabaseError
from scanner.calibration import Calibration, CalibrationError
from scanner.files import JsonLinesWriter, read_json_lines, refuse_inputs_as_outputs
from scanner.io import IMAGE_SUFFIXES, SCAN_SUFFIXES, calibration_path, read_scan
from scanner.scan import ScanError

from .locate import LocateConfig, LocateResult, Locator
from .threads import DEFAULT_THREADS, MAX_WORKERS_PER_CORE, check_threads, max_workers, pin_threads

log = logging.getLogger(__name__)

# Files in a scan folder that are not scans: pictures binpick writes, ground truth, calibrations.
NOT_SCANS = (".view.png", ".overlay.png", ".montage.png")
# binpick's own errors, whose messages name the file with the problem already.
NAMED_ERRORS = (ScanError, CalibrationError, DatabaseError)
# Read a scan file this many bytes at a time for its digest.
DIGEST_CHUNK = 1 << 20
# Scans handed out per worker process ahead of the first not yet written: the others go on while one
# takes long (a slow scan takes ten times the median), and the records held back for input order stay few.
SCANS_AHEAD_PER_WORKER = 8
# How worker processes are started, the first that is available (see the module's description).
WORKER_START_METHODS = ("forkserver", "spawn")
# What the fork server imports before it forks the first worker: all a worker needs (importing starts no
# thread pool; the first parallel call does).
WORKER_PRELOAD = ["registration.batch", "cv2", "open3d", "scipy.linalg"]


@dataclass
class BatchSummary:
    """Counts of a batch: scans ``ok`` (with a pick), ``no_candidate`` and ``error``; records with warnings."""

    ok: int = 0
    no_candidate: int = 0
    error: int = 0
    warned: int = 0

    @property
    def total(self) -> int:
        return self.ok + self.no_candidate + self.error


def scan_paths(inputs: Iterable[str | Path]) -> list[Path]:
    """The scan files named, and those inside the folders named (sorted); pictures binpick wrote are skipped.

    Never raises: a name that cannot be looked at, or a folder that cannot be listed,
    is returned as it is, and reading it becomes that scan's error record.
    """
    paths: list[Path] = []
    for item in map(Path, inputs):
        try:
            if not item.is_dir():
                paths.append(item)
                continue
            paths.extend(sorted(p for p in item.iterdir() if _is_scan(p)))
        except OSError:
            paths.append(item)
    return paths


def _is_folder(path: Path) -> bool:
    """Whether `path` is a folder; a name that cannot even be looked at (too long) is none."""
    try:
        return path.is_dir()
    except OSError:
        return False


def _is_scan(path: Path) -> bool:
    name = path.name.lower()
    if any(name.endswith(suffix) for suffix in NOT_SCANS):
        return False
    if path.suffix.lower() == ".dat":  # an iCon frame's data: the frame is found by its .xml
        return False
    # a folder of scans holds their calibration JSONs too; .json is not a scan suffix anyway
    return path.suffix.lower() in SCAN_SUFFIXES


def scan_inputs(paths: Iterable[Path]) -> list[Path]:
    """Every file a batch reads for `paths`: the scans and the calibrations beside them."""
    files = []
    for path in paths:
        files += [path, calibration_path(path)]
    return files


def scan_identity(path: str | Path) -> dict:
    """``scan_sha256`` and ``scan_bytes`` of a scan file: what evaluation compares with the ground truth's."""
    digest, size = hashlib.sha256(), 0
    with open(path, "rb") as handle:
        while chunk := handle.read(DIGEST_CHUNK):
            digest.update(chunk)
            size += len(chunk)
    return {"scan_sha256": digest.hexdigest(), "scan_bytes": size}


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


def failure_message(path: str | Path, exc: BaseException) -> str:
    """One line naming the scan and the cause, whatever raised it.

    Messages of binpick's readers already name the file with the problem (the scan,
    or its calibration); a library's own (``Eigenvalues did not converge``) gets the
    file and the exception's kind.
    """
    text = " ".join(str(exc).split())
    if isinstance(exc, MemoryError):
        return f"{path}: out of memory while locating ({text or 'MemoryError'})"
    if isinstance(exc, OSError) and exc.strerror:
        what = "list the folder" if _is_folder(Path(path)) else "read"
        target = f" {exc.filename}" if exc.filename and str(exc.filename) != str(path) else ""
        return f"{path}: cannot {what}{target} ({exc.strerror})"
    if str(path) in text or isinstance(exc, NAMED_ERRORS):
        return text
    return f"{path}: locating failed: {text or type(exc).__name__} ({type(exc).__name__})"


def locate_one(path: Path, locator: Locator, calibration: Calibration | None = None,
               overlay_dir: str | Path | None = None) -> dict:
    """The record of one scan; never raises for anything wrong with the scan (see the module's description)."""
    from .overlay import save_overlay

    identity = {}
    try:
        if _is_folder(path):  # a folder named in the batch that could not be listed (see `scan_paths`)
            list(path.iterdir())
            raise ScanError(f"{path}: is a folder, not a scan")
        scan = read_scan(path, calibration)
        identity = scan_identity(path)
        result = locator.locate(scan)
    except Exception as exc:  # noqa: BLE001 -- one bad scan never stops a batch; MemoryError is an Exception
        log.debug("%s failed", path, exc_info=True)
        return {**result_record(str(path), None, failure_message(path, exc)), **identity}
    record = {**result_record(str(path), result), **identity}
    if overlay_dir is not None:
        picture = Path(overlay_dir) / f"{path.stem}.overlay.png"
        try:
            refuse_inputs_as_outputs([picture], [path, calibration_path(path)])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                save_overlay(scan, result, locator, picture)
        except Exception as exc:  # noqa: BLE001 -- a side output never changes the record
            record["warnings"] = [f"overlay not written: {' '.join(str(exc).split()) or type(exc).__name__}"]
    return record


def locate_batch(paths: list[Path], locator: "Locator | WorkerSetup", out: str | Path,
                 calibration: Calibration | None = None,
                 overlay_dir: str | Path | None = None, progress=None, workers: int = 1,
                 threads: int = DEFAULT_THREADS) -> BatchSummary:
    """Locate parts in every scan of `paths`, writing one JSON line per scan to `out` as it finishes.

    Parameters
    ----------
    paths : list of Path
    locator : Locator or WorkerSetup
        What locates; a `WorkerSetup` (the database's file and the config) spares building a
        Locator here that only the worker processes use (with one worker, it is built here).
    out : str or Path
        The ``.jsonl`` file (created or emptied; see the module's description).
    calibration : Calibration, optional
        One calibration for all scans; by default each scan's own JSON beside it.
    overlay_dir : str or Path, optional
        Where to write a picture of each scan's result (``NAME.overlay.png``).
    progress : callable, optional
        Called with each record as it is written (a progress bar's update).
    workers : int
        Scans located at once, each in its own process (1: here, by `locator` itself).
        More than one needs a `locator` whose database was loaded from a file: each
        worker loads it from there and builds a `Locator` with ``locator.config``
        (a script doing so keeps its work under ``if __name__ == "__main__":``).
    threads : int
        Threads of each worker process's pools (`registration.threads.pin_threads`); with
        one worker the caller's pools are left as they are.

    Raises
    ------
    scanner.files.OutputError
        `out` cannot be written, or another run is writing it; the records before are intact.
    ValueError
        `workers` is not a whole number from 1 to `max_workers()`, or a database without a file
        is given to more than one.
    database.store.DatabaseError
        The workers' search indexes would not fit in memory together.
    WorkerStartError
        A worker process could not build its Locator; the records before are intact.
    """
    check_workers(workers)
    check_threads(threads)
    parallel = workers > 1 and len(paths) > 1
    if parallel:
        setup = locator if isinstance(locator, WorkerSetup) else WorkerSetup(database_file(locator), locator.config,
                                                                             threads)
        check_workers_memory(setup, workers)
    elif isinstance(locator, WorkerSetup):
        locator = locator.build()
    summary = BatchSummary()
    with JsonLinesWriter(out) as writer:
        if parallel:
            records = parallel_records([Path(p) for p in paths], setup, workers, calibration, overlay_dir)
        else:
            records = (locate_one(Path(path), locator, calibration, overlay_dir) for path in paths)
        for record in records:
            writer.write(record)
            setattr(summary, record["status"], getattr(summary, record["status"]) + 1)
            summary.warned += bool(record.get("warnings"))
            if progress is not None:
                progress(record)
    return summary


# --------------------------------------------------------------------------- scans in parallel processes
def check_workers(workers: int) -> int:
    """`workers` if it is a whole number from 1 to `max_workers()`; a ValueError naming it otherwise."""
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= max_workers():
        raise ValueError(f"workers must be a whole number from 1 to {max_workers()} "
                         f"({MAX_WORKERS_PER_CORE} per core), got {workers!r}")
    return workers


def database_file(locator: Locator) -> str:
    """The file `locator`'s database was loaded from, for worker processes to load it again."""
    source = getattr(locator.database, "source", None)
    if not source or not Path(source).is_file():
        raise ValueError("scans in parallel processes need a database loaded from a file "
                         "(TemplateDatabase.load); this one has none: locate with one worker")
    return str(source)


@dataclass(frozen=True)
class WorkerSetup:
    """What a worker process builds its `Locator` from: the database's file, the config, its thread count."""

    database_path: str
    config: LocateConfig
    threads: int = DEFAULT_THREADS

    def build(self) -> Locator:
        """The Locator: the database loaded from its file (memory-mapped), with the config."""
        from database.store import TemplateDatabase

        return Locator(TemplateDatabase.load(self.database_path), self.config)


class WorkerStartError(ValueError):
    """A worker process could not build its Locator (the database's file changed, memory ran out): ends the batch."""


# The worker process's own Locator, built once by `start_worker`, or why it could not be.
_worker_locator: Locator | None = None
_worker_failure: str | None = None


def start_worker(setup: WorkerSetup) -> None:
    """Pin the worker process's pools, load the database (memory-mapped) and build its Locator.

    A failure is kept, and said by the worker's first scan (`locate_in_worker`): an
    exception here would only break the pool without its cause.
    """
    global _worker_locator, _worker_failure
    try:
        pin_threads(setup.threads)
        _worker_locator = setup.build()
    except Exception as exc:  # noqa: BLE001 -- handed back whole to the batch, which ends with it
        _worker_failure = f"a worker process could not start: {' '.join(str(exc).split()) or type(exc).__name__}"


def locate_in_worker(path: Path, calibration: Calibration | None, overlay_dir: str | Path | None) -> dict:
    """The record of one scan, in a worker process (`locate_one` with its Locator)."""
    if _worker_failure is not None:
        raise WorkerStartError(_worker_failure)
    return locate_one(path, _worker_locator, calibration, overlay_dir)


def check_workers_memory(setup: WorkerSetup, workers: int) -> None:
    """Refuse more workers than the machine has memory for: each holds its own search index.

    The share of memory one Locator may use (`registration.rough.check_search_memory`)
    is split between the workers.
    """
    from database.store import DatabaseError, TemplateDatabase, machine_memory_bytes

    from .rough import SEARCH_MEMORY_SHARE, check_search_memory

    rough = setup.config.rough
    limit = rough.memory_limit_bytes if rough.memory_limit_bytes is not None \
        else SEARCH_MEMORY_SHARE * machine_memory_bytes()
    try:
        check_search_memory(TemplateDatabase.load(setup.database_path), rough.coarse_factor, int(limit / workers))
    except DatabaseError as exc:
        raise DatabaseError(f"{workers} worker processes, each with its own search index: {exc}; "
                            "use fewer workers") from None


def worker_context():
    """The `multiprocessing` context worker processes start in: the first of `WORKER_START_METHODS` there is."""
    method = next(m for m in WORKER_START_METHODS if m in multiprocessing.get_all_start_methods())
    context = multiprocessing.get_context(method)
    if method == "forkserver":
        context.set_forkserver_preload(WORKER_PRELOAD)  # heeded when the fork server starts, once per process
    return context


def worker_pool(setup: WorkerSetup, workers: int) -> ProcessPoolExecutor:
    """`workers` processes (started as `worker_context` says), each set up by `start_worker`."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(), initializer=start_worker,
                               initargs=(setup,))


def parallel_records(paths: list[Path], setup: WorkerSetup, workers: int, calibration: Calibration | None = None,
                     overlay_dir: str | Path | None = None, job=locate_in_worker) -> Iterator[dict]:
    """The records of `paths` in input order, located by `workers` processes at once.

    `job(path, calibration, overlay_dir)` makes a scan's record in a worker (`locate_in_worker`;
    another function only to test the recovery from a worker's death). Every failure
    of a scan is its record (see the module's description).
    """
    pool = worker_pool(setup, workers)
    pending: deque = deque()
    upcoming = iter(paths)
    try:
        while True:
            for path in upcoming:
                pending.append((path, pool.submit(job, path, calibration, overlay_dir)))
                if len(pending) >= SCANS_AHEAD_PER_WORKER * workers:
                    break
            if not pending:
                return
            path, future = pending.popleft()
            try:
                record = future.result()
            except BrokenProcessPool:
                pool.shutdown(wait=True, cancel_futures=True)
                record = located_alone(path, setup, calibration, overlay_dir, job)
                pool = worker_pool(setup, workers)
                pending = deque((p, pool.submit(job, p, calibration, overlay_dir)) for p, _ in pending)
            except WorkerStartError:
                raise
            except Exception as exc:  # noqa: BLE001 -- a record that could not come back (not picklable...)
                record = result_record(str(path), None, failure_message(path, exc))
            yield record
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def located_alone(path: Path, setup: WorkerSetup, calibration: Calibration | None, overlay_dir, job) -> dict:
    """The record of a scan whose worker process died, located again alone in a fresh one.

    Several scans were in the pool when it broke; only the one that kills a process on
    its own too gets an error record.
    """
    with worker_pool(setup, 1) as alone:
        try:
            return alone.submit(job, path, calibration, overlay_dir).result()
        except BrokenProcessPool:
            log.debug("%s: worker process died", path, exc_info=True)
            return result_record(str(path), None, f"{path}: the process locating it died (a crash inside a "
                                                  "library, or killed for lack of memory)")


def read_results(path: str | Path) -> list[dict]:
    """The records of a results ``.jsonl`` file; a cut-off last line is skipped with a logged warning."""
    records, warning = read_json_lines(path)
    if warning:
        log.warning(warning)
    return records


__all__ = ["BatchSummary", "IMAGE_SUFFIXES", "WorkerSetup", "WorkerStartError", "check_workers", "failure_message",
           "locate_batch", "locate_one", "max_workers", "parallel_records", "read_results", "result_record",
           "scan_identity", "scan_inputs", "scan_paths"]
