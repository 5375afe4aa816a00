"""The thread pools a scan is located with, pinned: one thread per scan by default (issue 11).

Locating one scan touches four kinds of native thread pool, each started by a library
on its own: the OpenBLAS copies that numpy, scipy and OpenCV each bring (three on a
pip install), OpenMP where a library links it, OpenCV's own ``parallel_for_`` pool,
and Open3D's (oneAPI TBB). On a scan of 2 592 templates they gain nothing (the work
is many small arrays) and, left at one thread per core, spin on every core: as shipped
a scan used about twice its wall time in CPU (109 ms for 55 ms, against 59 ms for 59 ms
pinned, `benchmarks/throughput.py`), and on a busy machine the spinning threads made
it slower than one thread (81 ms against 61). One thread per scan leaves the other
cores to other scans (``binpick locate --workers N``) or to other work.

`threadpoolctl` sets the BLAS and OpenMP pools of every library loaded (it finds them
in the process's memory map, so the libraries locating uses are imported first),
``cv2.setNumThreads`` OpenCV's, ``open3d.utility.set_max_threads`` Open3D's.

    from registration.threads import pin_threads, pinned_threads
    pin_threads()                    # the whole process, from now on (what `binpick locate` does)
    with pinned_threads():           # or only around the calls, given back afterwards
        result = locator.locate(scan)

BLAS, OpenCV and Open3D limits hold for the whole process; an OpenMP limit holds for
the thread that set it (OpenMP keeps it per thread), so a thread that locates pins its
own (the pick server's worker does, see `registration.serve`).
"""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

# Threads per scan unless told otherwise.
DEFAULT_THREADS = 1
# More worker processes (or threads per scan) than this many per core are refused: they only queue.
MAX_WORKERS_PER_CORE = 4


@dataclass(frozen=True)
class ThreadLimits:
    """The thread counts of the pools, as `pin_threads` found or left them.

    Attributes
    ----------
    native : tuple of (str, int)
        Each BLAS or OpenMP library threadpoolctl found (its file's name) and its thread count.
    opencv : int
        ``cv2.getNumThreads()``.
    open3d : int
        ``open3d.utility.get_max_threads()``.
    """

    native: tuple[tuple[str, int], ...]
    opencv: int
    open3d: int

    def describe(self) -> str:
        """One line: ``BLAS/OpenMP 1, 1, 1; OpenCV 1; Open3D 1``."""
        counts = ", ".join(str(n) for _, n in self.native) or "none loaded"
        return f"BLAS/OpenMP {counts}; OpenCV {self.opencv}; Open3D {self.open3d}"


def _load_pool_libraries() -> None:
    """Import what locating uses, so that every pool it will run on is loaded before it is pinned."""
    import cv2  # noqa: F401 -- brings its own OpenBLAS
    import numpy  # noqa: F401
    import open3d  # noqa: F401
    import scipy.linalg  # noqa: F401 -- scipy's OpenBLAS loads with its linear algebra


_controller = None


def _native_pools():
    """threadpoolctl's controller of the loaded BLAS and OpenMP libraries (found once: 7 ms; limited in 0.06)."""
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController

        _load_pool_libraries()
        _controller = ThreadpoolController()
    return _controller


def _set_native(count) -> None:
    """Set each BLAS or OpenMP pool to ``count(file name)`` threads (None: leave it), from any Python thread.

    threadpoolctl lets only one Python thread set OpenBLAS's process-wide pool, the
    first that did (other threads' calls do nothing, silently); the setting here is
    done, so the control is given up at once for the next thread that pins (the pick
    server's worker, after the main thread).
    """
    import threadpoolctl

    for pool in _native_pools().lib_controllers:
        threads = count(os.path.basename(pool.filepath))
        if threads is not None:
            pool.set_num_threads(threads)
    release = getattr(getattr(threadpoolctl, "OpenBLASController", None), "clear_controlling_thread", None)
    if release is not None:  # threadpoolctl 3.8 on
        release()


def thread_limits() -> ThreadLimits:
    """The pools' thread counts now."""
    import cv2
    import open3d as o3d

    native = tuple((os.path.basename(info["filepath"]), int(info["num_threads"])) for info in _native_pools().info())
    return ThreadLimits(native, int(cv2.getNumThreads()), int(o3d.utility.get_max_threads()))


def usable_cores() -> int:
    """The cores this process may run on (its affinity), else the machine's."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def max_workers() -> int:
    """The most worker processes, or threads per scan, binpick runs: `MAX_WORKERS_PER_CORE` per usable core."""
    return MAX_WORKERS_PER_CORE * usable_cores()


def check_threads(threads: int) -> int:
    """`threads` if it is a whole number from 1 to `max_workers()`; a ValueError naming it otherwise."""
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= max_workers():
        raise ValueError(f"threads per scan must be a whole number from 1 to {max_workers()} "
                         f"({MAX_WORKERS_PER_CORE} per core), got {threads!r}")
    return threads


def pin_threads(threads: int = DEFAULT_THREADS) -> ThreadLimits:
    """Limit every thread pool locating runs on to `threads`, for the whole process from now on.

    Parameters
    ----------
    threads : int
        Threads per pool (1: each scan on one core).

    Returns
    -------
    ThreadLimits
        The counts before, for `restore_threads`.
    """
    check_threads(threads)
    import cv2
    import open3d as o3d

    before = thread_limits()
    _set_native(lambda name: threads)
    cv2.setNumThreads(threads)
    o3d.utility.set_max_threads(threads)
    return before


def restore_threads(limits: ThreadLimits) -> None:
    """Give the pools back the counts `limits` holds (as `pin_threads` returned them)."""
    import cv2
    import open3d as o3d

    counts = dict(limits.native)
    _set_native(counts.get)
    cv2.setNumThreads(limits.opencv)
    o3d.utility.set_max_threads(limits.open3d)


@contextmanager
def pinned_threads(threads: int = DEFAULT_THREADS) -> Iterator[ThreadLimits]:
    """Run the block with every pool limited to `threads`, then give back the counts it had.

    Python threads may enter it at once (the limits are process-wide): the first to
    enter pins, the last to leave gives back; a thread that enters while others are
    inside runs with the limit they set.
    """
    global _inside, _before
    check_threads(threads)
    with _lock:
        if _inside == 0:
            _before = pin_threads(threads)
        _inside += 1
    try:
        yield _before
    finally:
        with _lock:
            _inside -= 1
            if _inside == 0:
                restore_threads(_before)


# Python threads inside `pinned_threads`, and the limits they found.
_lock = threading.Lock()
_inside = 0
_before: ThreadLimits | None = None

__all__ = ["DEFAULT_THREADS", "MAX_WORKERS_PER_CORE", "ThreadLimits", "check_threads", "max_workers", "pin_threads", "pinned_threads", "restore_threads",
           "thread_limits", "usable_cores"]
