"""Per-call counts and seconds of the back-end's named sub-steps (registration, loop closure).

The runner's ``stage_seconds`` say which stage costs; this says which call inside it and how
often it runs, so that a cost growing with the number of keyframes shows as a growing count or
time per call. ``with profile("loop.verify"): ...`` adds one call and its wall time.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager


class CallProfile:
    """Named sub-steps: how many calls and how many seconds in all."""

    def __init__(self) -> None:
        self.calls: dict[str, int] = defaultdict(int)
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.calls[name] += 1
            self.seconds[name] += time.perf_counter() - t0

    def as_dict(self) -> dict[str, dict[str, float]]:
        """{name: {calls, seconds, ms_per_call}}, in name order (the summary's ``call_profile``)."""
        return {
            name: {
                "calls": self.calls[name],
                "seconds": self.seconds[name],
                "ms_per_call": 1e3 * self.seconds[name] / max(self.calls[name], 1),
            }
            for name in sorted(self.calls)
        }
