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

    Where the filesystem allows it (Linux ``O_TMPFILE``: ext4, xfs, tmpfs, btrfs) the temporary
    file has no name until the commit links it in, so even SIGKILL or a power cut mid-write
    leaves nothing behind; elsewhere it is a hidden ``.{name}.tmp-*`` file that :meth:`abort`
    (and :func:`remove_stale_temps` after a kill) removes. Writers open ``tmp`` by path. As a
    context manager it commits when the block succeeds and aborts when it raises.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = _anonymous_file(self.path.parent)
            if self._fd is not None:
                self.tmp = Path(f"/proc/self/fd/{self._fd}")
                return
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.name}{TEMP_MARK}", suffix=self.path.suffix, dir=self.path.parent
            )
        except OSError as exc:
            raise OutputError(self.path, exc) from None
        os.close(fd)
        self.tmp = Path(tmp)

    def commit(self) -> Path:
        try:
            if self._fd is not None:
                self._link_in()
            else:
                os.chmod(self.tmp, output_mode())
                os.replace(self.tmp, self.path)
        except OSError as exc:
            self.abort()
            raise OutputError(self.path, exc) from None
        self._close()
        return self.path

    def _link_in(self) -> None:
        """Give the anonymous file a (hidden) name, then move that over ``path``."""
        os.fchmod(self._fd, output_mode())
        name = f".{self.path.name}{TEMP_MARK}{os.getpid()}-{self._fd}"
        dir_fd = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.link(f"/proc/self/fd/{self._fd}", name, dst_dir_fd=dir_fd, follow_symlinks=True)
            try:
                os.replace(name, self.path.name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
            except OSError:
                os.unlink(name, dir_fd=dir_fd)
                raise
        finally:
            os.close(dir_fd)

    def _close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def abort(self) -> None:
        if self._fd is not None:
            self._close()  # an anonymous file vanishes with its last descriptor
        else:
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


def _anonymous_file(folder: Path) -> int | None:
    """A descriptor of a new unnamed file in ``folder`` (``O_TMPFILE``), or None where the OS
    or the filesystem has none."""
    flag = getattr(os, "O_TMPFILE", None)
    if flag is None or not Path("/proc/self/fd").is_dir():
        return None
    try:
        return os.open(folder, flag | os.O_RDWR, 0o600)
    except OSError as exc:
        if exc.errno in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL, errno.ENOENT):
            return None
        raise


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
