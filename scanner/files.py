"""One discipline for every file binpick writes (DESIGN.md, "Writing files").

- An output that is one of the inputs is refused before anything is opened
  (`refuse_inputs_as_outputs`, by `os.path.samefile`, so links and other spellings
  of a path count).
- A file is written to a temporary file in its own folder and renamed into place
  only once it is whole (`atomic_output`): a crash, a kill or a full disk leaves the
  old file as it was, never half a new one.
- A device or a pipe (``/dev/stdout``) is written to directly: it cannot be replaced.
- An operating-system error becomes an `OutputError` that names the path and the cause.
"""

from __future__ import annotations

import os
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
    existing_inputs = [Path(p) for p in inputs if p is not None and Path(p).exists()]
    for output in outputs:
        if output is None or not Path(output).exists():
            continue
        for given in existing_inputs:
            if os.path.samefile(output, given):
                raise ValueError(f"{output}: the output is also an input ({given}); "
                                 "choose another output path")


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
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
        os.chmod(temporary, _FILE_MODE & ~_umask())  # mkstemp makes it private; a written file is as any other
        handle = os.fdopen(descriptor, mode, **({"encoding": "utf-8"} if mode == "w" else {}))
        yield handle
        handle.flush()
        os.fsync(handle.fileno())
        handle.close()
        os.replace(temporary, path)
        temporary = None
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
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
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None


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
