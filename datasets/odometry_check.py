"""Odometry that does not cover the scans is an error at open, not a run on a fraction of it.

Every reader (CARMEN, native, ROS bag) hands this module its odometry samples as it will deliver
them (times after any re-timing, in the order the frames use) and the span of its frames, and gets
back an :class:`OdometryCoverage` or a :class:`~radarslam.errors.LogFormatError` that names the
file, the line or sample and the problem:

- fewer than :data:`MIN_USED_FRACTION` of the samples reaching a frame (samples after the last
  frame, or before the first one where the reader drops those, are never used);
- an odometry span that covers less than :data:`MIN_SPAN_COVERED_FRACTION` of the frames' span
  (odometry that stops half way, or starts late, or lives on another clock);
- more than :data:`MAX_DUPLICATE_FRACTION` of the samples repeating the one before (same raw
  time and same values: a log written twice, merged or replayed into itself);
- a sample no wheel odometry can report (see :data:`MAX_SPEED_MPS`, :data:`MAX_YAW_RATE_RADPS`,
  :data:`MAX_POSE_STEP_M`).

Times that do not increase strictly after the reader's own re-timing are each reader's error,
named where it finds them: a native log's CSV line at open, a CARMEN frame interval whose ODOM
lines the clock's precision cannot order (a bag moves a repeated stamp 1 us on and warns).

Times may be seconds or, for a reader that takes odometry by file order (CARMEN), positions
counted in scans: the rules only compare times with times.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from radarslam.errors import LogFormatError

#: at least this share of a log's odometry samples must reach a frame (a recorder that starts
#: the odometry before the laser loses a few; the shared logs' shares: docs/clocks.md)
MIN_USED_FRACTION = 0.9
#: the odometry span, widened either side by one median sample step or one mean frame step,
#: whichever is longer (a held sample lasts until the next one; one frame interval without a
#: sample at either end is no loss), must cover at least this share of the frames' span
MIN_SPAN_COVERED_FRACTION = 0.9
#: at most this share of samples may repeat the one before exactly (real logs repeat a line now
#: and then: docs/clocks.md)
MAX_DUPLICATE_FRACTION = 0.05
#: a wheel speed beyond this (m/s) is a corrupted sample, not a ground robot (the radar's
#: unambiguous velocity in long mode is 20.2 m/s)
MAX_SPEED_MPS = 50.0
#: a yaw rate beyond this (rad/s) is a corrupted sample (about 10 turns a second)
MAX_YAW_RATE_RADPS = 60.0
#: two consecutive odometry poses further apart than this (m) are a corrupted line (about 30
#: times the shared CARMEN logs' largest step: docs/clocks.md)
MAX_POSE_STEP_M = 10.0


@dataclass(frozen=True)
class OdometryCoverage:
    """How a log's odometry samples cover its frames (counts over the whole log)."""

    present: int  #: samples in the file
    used: int  #: samples that reach a frame
    span_covered: float  #: share of the frames' span inside the odometry's span, in [0, 1]

    @property
    def used_fraction(self) -> float:
        return self.used / self.present if self.present else 1.0


Locate = Callable[[int], dict]
"""Maps a sample index to LogFormatError keywords (``{"line": n}``, ``{"frame": k}`` or ``{}``)."""


def _no_location(i: int) -> dict:
    return {}


def _median_step(t: np.ndarray) -> float:
    d = np.diff(t)
    return float(np.median(d)) if d.size else 0.0


def check_coverage(
    path,
    t: np.ndarray,
    frame_span: tuple[float, float],
    n_frames: int,
    *,
    first_frame_takes_earlier: bool,
    where: Locate = _no_location,
    unit: str = "s",
) -> OdometryCoverage:
    """The share of samples that reach a frame and of the frames' span the odometry covers.

    Args:
        t: (N,) sample times after re-timing, strictly increasing.
        frame_span: (first, last) frame time, same clock as ``t``.
        n_frames: frames in that span (their mean step widens the odometry span).
        first_frame_takes_earlier: the reader hands samples before the first frame to it (native
            logs and bags); else they are dropped (CARMEN: only the last one seeds the chain).
        unit: of the times, for the message ("s", or "scan" for times counted in scans).
    """
    t = np.asarray(t, dtype=float)
    n = int(t.size)
    if n == 0:
        return OdometryCoverage(0, 0, 0.0)
    f0, f1 = (float(frame_span[0]), float(frame_span[1]))
    reach = t <= f1 if first_frame_takes_earlier else (t > f0) & (t <= f1)
    used = int(reach.sum())
    frame_step = (f1 - f0) / (n_frames - 1) if n_frames > 1 else 0.0
    cov = OdometryCoverage(n, used, _span_covered(t, f0, f1, frame_step))
    if cov.used_fraction < MIN_USED_FRACTION:
        i = int(np.flatnonzero(~reach)[0])
        raise LogFormatError(
            path,
            f"only {used} of {n} odometry samples ({100 * cov.used_fraction:.0f} %) reach a frame "
            f"(frames {_span(f0, f1, unit)}, odometry {_span(t[0], t[-1], unit)}; first unused: "
            f"sample {i}); at least {100 * MIN_USED_FRACTION:.0f} % must",
            **where(i),
        )
    if cov.span_covered < MIN_SPAN_COVERED_FRACTION:
        i = n - 1 if t[-1] < f1 else 0
        raise LogFormatError(
            path,
            f"the odometry ({_span(t[0], t[-1], unit)}) covers {100 * cov.span_covered:.0f} % of the frames' "
            f"span ({_span(f0, f1, unit)}); at least {100 * MIN_SPAN_COVERED_FRACTION:.0f} % must "
            f"(odometry lost, or on another clock)",
            **where(i),
        )
    return cov


def _span(a: float, b: float, unit: str) -> str:
    return f"scans {a:g}..{b:g}" if unit == "scan" else f"{a:g}..{b:g} {unit}"


def _span_covered(t: np.ndarray, f0: float, f1: float, frame_step: float) -> float:
    step = max(_median_step(t), frame_step)
    lo, hi = t[0] - step, t[-1] + step
    if not f1 > f0:
        return 1.0 if lo <= f0 <= hi else 0.0
    return float(max(0.0, min(hi, f1) - max(lo, f0)) / (f1 - f0))


def check_duplicates(path, t_raw: np.ndarray, values: np.ndarray, where: Locate = _no_location) -> int:
    """Count samples equal to the one before in raw time and every value; too many is an error
    naming the first. Returns the count."""
    t_raw = np.asarray(t_raw, dtype=float)
    values = np.asarray(values, dtype=float).reshape(len(t_raw), -1)
    if t_raw.size < 2:
        return 0
    same = (t_raw[1:] == t_raw[:-1]) & np.all(values[1:] == values[:-1], axis=1)
    n_dup = int(same.sum())
    if n_dup > MAX_DUPLICATE_FRACTION * t_raw.size:
        i = int(np.flatnonzero(same)[0]) + 1
        raise LogFormatError(
            path,
            f"{n_dup} of {t_raw.size} odometry samples repeat the one before exactly (first: sample {i}); "
            f"at most {100 * MAX_DUPLICATE_FRACTION:.0f} % may (a log written twice or merged into itself?)",
            **where(i),
        )
    return n_dup


def check_twists(path, v_mps: np.ndarray, w_radps: np.ndarray, where: Locate = _no_location) -> None:
    """Wheel speeds and yaw rates a ground robot can report; else an error naming the first."""
    v, w = np.asarray(v_mps, dtype=float), np.asarray(w_radps, dtype=float)
    bad = np.flatnonzero(~((np.abs(v) <= MAX_SPEED_MPS) & (np.abs(w) <= MAX_YAW_RATE_RADPS)))
    if bad.size:
        i = int(bad[0])
        raise LogFormatError(
            path,
            f"odometry sample {i} is inconsistent: v {v[i]:g} m/s, w {w[i]:g} rad/s "
            f"(beyond +-{MAX_SPEED_MPS:g} m/s or +-{MAX_YAW_RATE_RADPS:g} rad/s)",
            **where(i),
        )


def check_pose_steps(path, xy_m: np.ndarray, restart: np.ndarray | None = None, where: Locate = _no_location) -> None:
    """Consecutive odometry poses (N, 2) at most :data:`MAX_POSE_STEP_M` apart, except where
    ``restart`` (N,) marks a pose that restarts the chain (a re-anchoring: no motion)."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    if len(xy) < 2:
        return
    step = np.hypot(*(xy[1:] - xy[:-1]).T)
    if restart is not None:
        step = np.where(np.asarray(restart, bool)[1:], 0.0, step)
    bad = np.flatnonzero(step > MAX_POSE_STEP_M)
    if bad.size:
        i = int(bad[0]) + 1
        raise LogFormatError(
            path,
            f"odometry pose jumps {step[i - 1]:.3g} m from the one before (sample {i}; at most "
            f"{MAX_POSE_STEP_M:g} m between consecutive samples)",
            **where(i),
        )
