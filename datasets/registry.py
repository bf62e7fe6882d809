"""One registry of log readers; ``open_log`` picks the reader that claims a path.

A reader registers a name, a predicate ``claims(path) -> bool`` (cheap: suffix or a directory
marker, never content sniffing with side effects) and an opener ``open(path, **options) -> Log``.
Readers are tried in registration order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from radarslam.errors import LogFormatError
from radarslam.types import Log


@dataclass(frozen=True)
class Reader:
    name: str
    claims: Callable[[Path], bool]
    open: Callable[..., Log]
    description: str = ""


_READERS: list[Reader] = []


def register_reader(reader: Reader) -> Reader:
    """Add a reader (idempotent by name: re-registering replaces it)."""
    for i, r in enumerate(_READERS):
        if r.name == reader.name:
            _READERS[i] = reader
            return reader
    _READERS.append(reader)
    return reader


def readers() -> list[Reader]:
    _load_builtin_readers()
    return list(_READERS)


#: file signatures of the bag formats: (leading bytes, what it is, the suffix its reader wants)
_BAG_MAGIC = (
    (b"\x89MCAP", "an MCAP (ROS 2) bag", ".mcap"),
    (b"#ROSBAG", "a ROS 1 bag", ".bag"),
    (b"SQLite format 3\x00", "an SQLite (ROS 2) bag", ".db3"),
)


def _check_content(reader: Reader, path: Path) -> None:
    """A bag renamed to a text log's suffix is named as what it is, not read as an empty log."""
    if not path.is_file() or reader.name == "rosbag":
        return
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return  # the reader reports an unreadable file itself
    for magic, what, suffix in _BAG_MAGIC:
        if head.startswith(magic):
            raise LogFormatError(
                path, f"is {what} by its content, not a {reader.name} log; give it the suffix {suffix}"
            )


def _check_options(reader: Reader, path: Path, options: dict) -> None:
    """An option the reader does not take is one error naming it, not a TypeError traceback."""
    import inspect

    try:
        inspect.signature(reader.open).bind(path, **options)
    except TypeError:
        params = inspect.signature(reader.open).parameters
        known = [n for n, q in params.items() if q.kind is q.KEYWORD_ONLY or (q.default is not q.empty)]
        bad = sorted(set(options) - set(known))
        listed = ", ".join(known + ["corrupt"])
        raise LogFormatError(
            path, f"the {reader.name} reader has no option {', '.join(map(repr, bad))} (options: {listed})"
        ) from None


def open_log(path: str | Path, **options: Any) -> Log:
    """Open any supported log: native log dir, scenario .yaml (simulated lazily), ROS 1 .bag,
    ROS 2 folder / .mcap / .db3, CARMEN .log / .log.gz.

    ``corrupt={...}`` (any reader) corrupts the odometry with the scenario error model, see
    ``radarslam.datasets.corrupt``.

    Raises:
        LogFormatError: the path does not exist or no reader claims it.
    """
    p = Path(path)
    if not p.exists():
        raise LogFormatError(p, "no such file or directory")
    # generic option for every reader: corrupt={...} wraps the log's odometry (datasets/corrupt.py)
    corrupt = options.pop("corrupt", None)
    for reader in readers():
        if reader.claims(p):
            _check_content(reader, p)
            _check_options(reader, p, options)
            log = reader.open(p, **options)
            if corrupt is not None and corrupt is not False:
                from radarslam.datasets.corrupt import corrupt_from_options

                log = corrupt_from_options(log, corrupt)
            return log
    names = ", ".join(r.name for r in _READERS) or "none"
    raise LogFormatError(p, f"no reader recognises this path (readers: {names})")


_BUILTINS = (
    "radarslam.datasets.native",
    "radarslam.datasets.simulator",
    "radarslam.datasets.carmen",
    "radarslam.datasets.rosbag",
)
_loaded = False


def _load_builtin_readers() -> None:
    """Import the built-in reader modules; each registers itself on import."""
    global _loaded
    if _loaded:
        return
    import importlib

    for mod in _BUILTINS:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            # a reader module not written yet; any other import error is a real bug and propagates
            if exc.name != mod:
                raise
    _loaded = True
