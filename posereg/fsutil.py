"""Crash-safe file writes: write to a temporary file in the same folder, then rename.

A reader never sees a half-written file, and a kill during a write leaves the previous
version intact (``os.replace`` is atomic on POSIX within one filesystem). The file gets the mode
``open()`` would give it (0666 less the umask), not ``mkstemp``'s private 0600.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import os
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

_UMASK_LOCK = threading.Lock()


def umask() -> int:
    """The process's current umask, read without changing it where Linux tells it (/proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    with _UMASK_LOCK:  # elsewhere: set and restore it (other threads' os.umask calls are serialised here)
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


_ONE_SYNC = contextvars.ContextVar("posereg_one_sync", default=False)


@contextlib.contextmanager
def one_sync() -> Iterator[None]:
    """Atomic writes inside skip their own fsync; one ``os.sync()`` when the block ends without an error
    makes them all durable at once. For a folder built out of sight and moved into place when complete
    (a generated dataset): a kill still leaves no half-written file, and per-file fsyncs cost more than
    the writing."""
    token = _ONE_SYNC.set(True)
    try:
        yield
    finally:
        _ONE_SYNC.reset(token)
    os.sync()


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path`` for writing; rename it over ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    binary = "b" in mode
    try:
        os.fchmod(fd, 0o666 & ~umask())  # a new file's mode, as open() gives it (mkstemp: 0600)
        with os.fdopen(fd, mode, encoding=None if binary else encoding) as f:
            yield f
            f.flush()
            if not _ONE_SYNC.get():
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, obj: Any, indent: int | None = 2) -> None:
    """Atomically write ``obj`` as JSON (NaN/inf are refused: BOP readers reject them)."""
    with atomic_write(path) as f:
        json.dump(obj, f, indent=indent, allow_nan=False)
        f.write("\n")


def check_output(path: str | Path, what: str = "output") -> Path:
    """Refuse, before any work, an output path that cannot be written: under a regular file, a folder
    where a file goes, or a read-only folder. Nothing is created."""
    from posereg.errors import input_error

    path = Path(path)
    if path.is_dir():
        raise input_error(path, f"{what} is a folder, expected a file path")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise input_error(path, f"cannot write the {what}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise input_error(path, f"cannot write the {what}: {parent} is not writable")
    return path


def check_output_dir(path: str | Path, what: str = "output folder") -> Path:
    """Like :func:`check_output` for a folder: it may exist as a folder, never as a file."""
    from posereg.errors import input_error

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise input_error(path, f"{what} is a file, expected a folder")
    if not path.exists():
        check_output(path, what)
    elif not os.access(path, os.W_OK | os.X_OK):
        raise input_error(path, f"{what} is not writable")
    return path


@contextlib.contextmanager
def file_lock(lock_path: str | Path, what: str | Path) -> Iterator[None]:
    """Hold an advisory ``flock`` on ``lock_path`` (created if need be) while writing ``what``.

    A second posereg process writing the same output gets a one-line error instead of racing it
    (last writer wins). The lock file is left in place: deleting it would race a waiting locker."""
    import fcntl

    from posereg.errors import input_error

    lock_path = Path(lock_path)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    f = open(lock_path, "a")  # noqa: SIM115 - held open for the lock's lifetime
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise input_error(
                what,
                f"in use by another posereg process (lock {lock_path}); wait for it or pick another --out",
            ) from None
        yield
    finally:
        f.close()  # closing releases the lock


def clean_stale_temps(path: str | Path) -> list[Path]:
    """Remove the ``.NAME.*.tmp`` files a killed :func:`atomic_write` of ``path`` left; returns them.

    Call it only while holding the lock on ``path``: a live writer's temp file looks the same."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    stale = sorted(path.parent.glob(f".{path.name}.*.tmp"))
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return stale
