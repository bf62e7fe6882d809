"""Atomic outputs: every file radarslam writes appears under its final name complete, or not at all.

One home for the rule, used by every writer (text, bytes, numpy archives, PNG, open3d's PLY and
the native log's streamed chunks): the data goes to a temporary file in the destination folder,
which gets the mode an ordinary ``open()`` would give it (0666 less the umask; ``mkstemp``'s 0600
would hide results from colleagues and web servers), and is moved in place with ``os.replace``.
A failure removes the temporary file, leaves any older file of that name untouched and raises
:class:`OutputError`, one line naming the file (a full disk is ``...: no space left on device``).
"""

from __future__ import annotations

import errno
import os
import tempfile
import threading
from pathlib import Path
from types import TracebackType

from radarslam.errors import RadarSlamError

__all__ = ["AtomicOutput", "OutputError", "TEMP_MARK", "output_mode", "remove_stale_temps", "write_bytes", "write_text"]

#: temporary files are named ``.{final name}.tmp-{random}{final suffix}``
TEMP_MARK = ".tmp-"
_UMASK_LOCK = threading.Lock()


class OutputError(RadarSlamError, OSError):
    """An output could not be written: names the file and the reason, in one line."""

    def __init__(self, path: object, exc: BaseException):
        reason = exc.strerror.lower() if isinstance(exc, OSError) and exc.strerror else str(exc)
        super().__init__(f"{path}: could not write: {reason}")
        self.path = str(path)
        self.errno = exc.errno if isinstance(exc, OSError) else None

    @property
    def disk_full(self) -> bool:
        return self.errno == errno.ENOSPC


def output_mode() -> int:
    """The mode ``open(path, "w")`` would give a new file: 0666 less the process umask."""
    with _UMASK_LOCK:  # reading the umask means setting it: keep other threads out meanwhile
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


class AtomicOutput:
    """A temporary file beside ``path`` that becomes ``path`` on :meth:`commit`.

    ``tmp`` keeps the final suffix (open3d and matplotlib choose the format by it). As a context
    manager it commits when the block succeeds and aborts when it raises.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.name}{TEMP_MARK}", suffix=self.path.suffix, dir=self.path.parent
            )
        except OSError as exc:
            raise OutputError(self.path, exc) from None
        os.close(fd)
        self.tmp = Path(tmp)

    def commit(self) -> Path:
        try:
            os.chmod(self.tmp, output_mode())
            os.replace(self.tmp, self.path)
        except OSError as exc:
            self.abort()
            raise OutputError(self.path, exc) from None
        return self.path

    def abort(self) -> None:
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> AtomicOutput:
        return self

    def __exit__(self, et: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc is None:
            self.commit()
            return
        self.abort()
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise OutputError(self.path, exc) from None


def remove_stale_temps(folder: str | os.PathLike) -> int:
    """Remove the temporary files an interrupted writer left in ``folder``; returns how many."""
    n = 0
    for p in Path(folder).iterdir():
        if p.name.startswith(".") and TEMP_MARK in p.name and p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (fsynced before the rename)."""
    with AtomicOutput(path) as out, open(out.tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    return out.path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"))
