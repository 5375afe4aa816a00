"""One discipline for every file binpick writes (DESIGN.md, "Writing files").

- An output that is one of the inputs is refused before anything is opened
  (`refuse_inputs_as_outputs`, by `os.path.samefile`, so links and other spellings
  of a path count).
- A file is written to a temporary file in its own folder and renamed into place
  only once it is whole (`atomic_output`): a crash, a kill or a full disk leaves the
  old file as it was, never half a new one.
- A device or a pipe (``/dev/stdout``) is written to directly: it cannot be replaced.
- An operating-system error becomes an `OutputError` that names the path and the cause.
- A library that writes only by file name (Open3D, matplotlib) writes to a temporary
  name beside the target with the same suffix (`atomic_path`), renamed the same way.
- JSON Lines results (`JsonLinesWriter`) are the one exception to the temporary file:
  they are appended to the target a whole line per write, so that a batch's finished
  scans are on disk as it goes (``tail -f``) and after a kill. A write that fails half
  way (a full disk) is cut back to the last whole line; a run holds an exclusive lock
  on the file, so a second run writing the same file is refused instead of mixing its
  lines in. Readers skip, and report, a last line without its newline
  (`read_json_lines`), which only a power cut can leave.
- Inputs are opened only when they are regular files (`require_regular_file`): a FIFO
  or a device named as a calibration or a scan would block a read for ever.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator


class OutputError(OSError):
    """A file could not be written; the message names the path and the cause."""


def refuse_inputs_as_outputs(outputs: Iterable[str | os.PathLike | None],
                             inputs: Iterable[str | os.PathLike | None]) -> None:
    """Raise `ValueError` if an output path names the same file as an input path.

    Paths that do not exist yet cannot be inputs; None entries are skipped.
    """
    existing_inputs = [Path(p) for p in inputs if p is not None and _exists(p)]
    for output in outputs:
        if output is None or not _exists(output):
            continue
        for given in existing_inputs:
            if _same_file(output, given):
                raise ValueError(f"{output}: the output is also an input ({given}); "
                                 "choose another output path")


def _exists(path: str | os.PathLike) -> bool:
    """Whether `path` names something; a name that cannot even be looked at (too long, a loop) does not."""
    try:
        os.stat(path)
    except (OSError, ValueError):
        return False
    return True


def _same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _make_parent(path: Path) -> None:
    """Create the folder of `path`; a parent that is a file is named."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in path.parents if p.exists() and not p.is_dir()), path.parent)
        raise OutputError(f"{path}: cannot write ({blocker} is a file, not a folder)") from None


def _cause(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


@contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temporary file beside `path` for writing; rename it to `path` when the block ends without error.

    Parameters
    ----------
    path : path-like
        The file to write. Its folder is created if missing.
    mode : "wb" or "w"

    Yields
    ------
    file object
        Write the whole content to it. On any exception the temporary file is removed
        and `path` is left as it was.

    Raises
    ------
    OutputError
        The folder or the file cannot be written (not a folder, no permission, disk full).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_output writes whole files: mode 'wb' or 'w', got {mode!r}")
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a file to write")
    if path.exists() and not path.is_file():  # a device or a pipe (/dev/stdout): written to, never replaced
        with _special_output(path, mode) as handle:
            yield handle
        return
    handle = temporary = None
    try:
        _make_parent(path)
        descriptor, temporary = _temporary_beside(path, f".{path.name}.", ".part")
        handle = os.fdopen(descriptor, mode, **({"encoding": "utf-8"} if mode == "w" else {}))
        yield handle
        handle.flush()
        os.fsync(handle.fileno())
        handle.close()
        os.replace(temporary, path)
        temporary = None
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({_cause(exc)})") from None
    finally:
        if handle is not None and not handle.closed:
            try:
                handle.close()
            except OSError:
                pass
        if temporary is not None:
            try:
                os.unlink(temporary)
            except OSError:
                pass


_FILE_MODE = 0o666


def _temporary_beside(path: Path, prefix: str, suffix: str) -> tuple[int, str]:
    """A new temporary file in `path`'s folder, with the permissions any written file gets (mkstemp's are private)."""
    descriptor, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
    os.chmod(name, _FILE_MODE & ~_umask())
    return descriptor, name


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def _special_output(path: Path, mode: str) -> Iterator:
    try:
        with path.open(mode, **({"encoding": "utf-8"} if mode == "w" else {})) as handle:
            yield handle
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({_cause(exc)})") from None


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` through `atomic_output`."""
    with atomic_output(path, "w") as handle:
        handle.write(text)
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` through `atomic_output`."""
    with atomic_output(path, "wb") as handle:
        handle.write(data)
    return Path(path)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary file name beside `path`, with its suffix, renamed to `path` when the block ends without error.

    For libraries that write only by name (``open3d.io.write_point_cloud``). The
    block writes the file at the yielded path; on any exception it is removed and
    `path` is left as it was.

    Raises
    ------
    OutputError
        The folder cannot be written, or the block wrote nothing at the yielded path.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a file to write")
    temporary = None
    try:
        _make_parent(path)
        descriptor, name = _temporary_beside(path, f".{path.stem}.", f".part{path.suffix}")
        os.close(descriptor)
        temporary = Path(name)
        yield temporary
        if not temporary.is_file() or temporary.stat().st_size == 0:
            raise OutputError(f"{path}: cannot write (nothing was written)")
        with temporary.open("rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temporary, path)
        temporary = None
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({_cause(exc)})") from None
    finally:
        if temporary is not None:
            try:
                os.unlink(temporary)
            except OSError:
                pass


def require_regular_file(path: str | os.PathLike, what: str = "file") -> Path:
    """`path` as a Path if it names a regular file (links followed); else raise `FileNotFoundError` or `ValueError`.

    Checked by `os.stat` before anything opens the file: a FIFO or a device would
    block a read for ever, a folder cannot be read as a file.
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the {what} ({_cause(exc)})") from None
    if stat.S_ISDIR(mode):
        raise ValueError(f"{path}: is a folder, not a {what}")
    if not stat.S_ISREG(mode):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
        raise ValueError(f"{path}: is {kind}, not a regular file; a {what} is read from a file")
    return path


class JsonLinesWriter:
    """Append JSON records to a ``.jsonl`` file, one whole line per write (see the module's description).

    Parameters
    ----------
    path : path-like
        Created, or emptied once the lock is held. A device or a pipe (``/dev/stdout``)
        is written to as it is.

    Raises
    ------
    OutputError
        The file cannot be created or written, or another run holds its lock.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.lines = 0
        self._descriptor: int | None = None
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a folder, not a file to write")
        _make_parent(self.path)
        try:
            descriptor = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write ({_cause(exc)})") from None
        self._regular = stat.S_ISREG(os.fstat(descriptor).st_mode)
        if self._regular:
            try:
                fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(descriptor)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise OutputError(f"{self.path}: another binpick run is writing this file; "
                                      "wait for it or choose another output") from None
                raise OutputError(f"{self.path}: cannot lock ({_cause(exc)})") from None
            os.ftruncate(descriptor, 0)
        self._descriptor = descriptor
        self._size = 0

    def write(self, record: dict) -> None:
        """Write `record` as one line; on failure cut the file back to its last whole line and raise `OutputError`."""
        if self._descriptor is None:
            raise OutputError(f"{self.path}: already closed")
        data = (json.dumps(record) + "\n").encode("utf-8")
        written = 0
        try:
            while written < len(data):
                written += os.write(self._descriptor, data[written:])
        except OSError as exc:
            self._cut_back()
            raise OutputError(f"{self.path}: cannot write ({_cause(exc)}); "
                              f"the {self.lines} record(s) before are intact") from None
        self._size += len(data)
        self.lines += 1

    def _cut_back(self) -> None:
        if self._regular:
            try:
                os.ftruncate(self._descriptor, self._size)
            except OSError:
                pass

    def close(self) -> None:
        """Flush to disk and release the lock."""
        if self._descriptor is None:
            return
        descriptor, self._descriptor = self._descriptor, None
        try:
            if self._regular:
                os.fsync(descriptor)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write ({_cause(exc)})") from None
        finally:
            os.close(descriptor)  # closing releases the lock

    def __enter__(self) -> "JsonLinesWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_json_lines(path: str | os.PathLike) -> tuple[list[dict], str | None]:
    """The records of a ``.jsonl`` file, and a warning if its last line was cut off (skipped).

    Raises
    ------
    ValueError
        A line other than an unfinished last one is not a JSON object.
    """
    path = require_regular_file(path, "results file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a JSON Lines file (binary content)") from None
    lines = text.split("\n")
    unfinished = lines.pop() if lines else ""   # text after the last newline
    records, warning = [], None
    for number, line in enumerate(lines, start=1):
        if line.strip():
            records.append(_json_object(line, path, number))
    if unfinished.strip():
        try:
            records.append(_json_object(unfinished, path, len(lines) + 1))
        except ValueError:
            warning = (f"{path}: line {len(lines) + 1} is cut off (no newline, not whole JSON): "
                       "skipped, an interrupted write")
    return records, warning


def _json_object(line: str, path: Path, number: int) -> dict:
    try:
        value = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: line {number} is not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path}: line {number} is not a JSON object, got {type(value).__name__}")
    return value
