"""Progress of long work: a live bar on a terminal, a few plain lines anywhere else.

tqdm redraws its bar with a carriage return per update; written into a file (CI, ``> run.log
2>&1``, batch workers) that is one line per frame. Off a terminal, :func:`progress` instead writes
a plain line at most every ``PLAIN_INTERVAL_S`` seconds (and, in a long run, at most every
``PLAIN_GROWTH`` x the time elapsed, so that an hour-long run still writes a few dozen lines),
and one at the end.
"""

from __future__ import annotations

import sys
import time
from typing import IO, Iterable, Iterator, TypeVar

__all__ = ["PLAIN_INTERVAL_S", "progress", "Progress"]

#: seconds between two plain progress lines off a terminal
PLAIN_INTERVAL_S = 10.0
#: ... or this share of the time elapsed, whichever is longer
PLAIN_GROWTH = 0.1

T = TypeVar("T")


class Progress:
    """The bar's interface: ``update(n)``, ``close()``, a context manager, iterable over ``iterable``."""

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str,
        stream: IO[str] | None,
        interval_s: float,
        iterable: Iterable | None = None,
    ):
        self.total, self.desc, self.unit, self.stream = total, desc, unit, stream
        self.interval_s = interval_s
        self.iterable = iterable
        self.n = 0
        self._t0 = self._last = time.monotonic()
        self._closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        gap = max(self.interval_s, PLAIN_GROWTH * (now - self._t0))
        if self.stream is not None and now - self._last >= gap:
            self._last = now
            self._write(now)

    def close(self) -> None:
        if not self._closed and self.stream is not None and self.n:
            self._write(time.monotonic(), final=True)
        self._closed = True

    def _write(self, now: float, final: bool = False) -> None:
        elapsed = now - self._t0
        rate = self.n / elapsed if elapsed > 0 else 0.0
        of = f"/{self.total}" if self.total else ""
        line = f"{self.desc}: {self.n}{of} {self.unit}s, {elapsed:.0f} s, {rate:.1f} {self.unit}/s"
        if self.total and not final and rate > 0:
            line += f", about {(self.total - self.n) / rate:.0f} s left"
        self.stream.write(line + ("  done" if final else "") + "\n")
        self.stream.flush()

    def __iter__(self) -> Iterator:
        for item in self.iterable or ():
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress(
    total: int | None = None,
    desc: str = "",
    unit: str = "frame",
    enabled: bool = True,
    iterable: Iterable[T] | None = None,
    stream: IO[str] | None = None,
    leave: bool = True,
):
    """A tqdm bar when ``stream`` (default stderr) is a terminal, else a :class:`Progress` that
    writes a plain line every ``PLAIN_INTERVAL_S`` s; silent when not ``enabled``."""
    stream = sys.stderr if stream is None else stream
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if enabled and stream.isatty():
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, file=stream, leave=leave)
    return Progress(total, desc, unit, stream if enabled else None, PLAIN_INTERVAL_S, iterable)
