"""Wheel odometry dead reckoning: the raw (v, w) samples integrated alone, no correction.

This is the "odometry" trajectory of a run (``odometry.tum``), the baseline the EKF is compared
with. Convention shared with :class:`radarslam.backend.ekf.OdometryEKF`: a sample's (v, w) holds
from its own time until the next sample (zero-order hold forward), or, with ``lead_fraction``
(the EKF's ``sample_lead_fraction``), from that fraction of the interval since the previous sample
before its time (0.5: a hold centred on the sample); before the first sample the robot is at rest
at ``start_pose``. Each hold interval is integrated exactly (circular arc).
"""

from __future__ import annotations

import logging

import numpy as np

from radarslam.errors import RadarSlamError
from radarslam.geometry import wrap_angle
from radarslam.types import OdometrySamples, Trajectory2D

logger = logging.getLogger(__name__)


class TimestampError(RadarSlamError, ValueError):
    """A measurement stream has out-of-order or duplicate timestamps (names stream and time)."""


def check_increasing(t: np.ndarray, stream: str) -> None:
    """Raise :class:`TimestampError` unless ``t`` is finite and strictly increasing."""
    t = np.asarray(t, dtype=float)
    if t.size and not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise TimestampError(f"{stream} stream: sample {i} has a non-finite timestamp ({t[i]!r})")
    if t.size > 1:
        bad = np.flatnonzero(np.diff(t) <= 0.0)
        if bad.size:
            i = int(bad[0]) + 1
            kind = "duplicate" if t[i] == t[i - 1] else "out of order"
            raise TimestampError(
                f"{stream} stream: timestamp {t[i]!r} s (sample {i}) is not after the previous {t[i - 1]!r} s ({kind})"
            )


def arc_step(x_m, y_m, yaw_rad, v_mps, w_radps, dt_s):
    """Exact unicycle motion for constant (v, w) over dt (arrays broadcast).

    The chord has length ``v dt sinc(w dt / 2)`` along the mid-interval heading.
    Returns (x_m, y_m, yaw_rad) at the end of the interval (yaw not wrapped).
    """
    dyaw = w_radps * dt_s
    chord = v_mps * dt_s * np.sinc(dyaw / (2.0 * np.pi))  # np.sinc(u) = sin(pi u) / (pi u)
    heading = yaw_rad + 0.5 * dyaw
    return x_m + chord * np.cos(heading), y_m + chord * np.sin(heading), yaw_rad + dyaw


def sample_effect_times(
    t: np.ndarray, lead_fraction: float, max_gap_s: float, t_before: float | None = None
) -> np.ndarray:
    """When each sample (times ``t``, increasing) takes effect: ``lead_fraction`` of the
    interval since the previous sample (``t_before`` for the first; None: the first has no
    interval) before its time, none after a gap longer than ``max_gap_s``."""
    gap = np.diff(t, prepend=t[:1] if t_before is None else t_before)
    return t - np.where(gap <= max_gap_s, lead_fraction * gap, 0.0)


def integrate_wheel_odometry(
    samples: OdometrySamples,
    start_pose: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
    times: np.ndarray | None = None,
    lead_fraction: float = 0.0,
    lead_max_gap_s: float = np.inf,
) -> Trajectory2D:
    """Dead-reckon raw wheel odometry.

    Args:
        samples: wheel samples, t (N,) s strictly increasing, v_mps (N,), w_radps (N,).
        start_pose: (x_m, y_m, yaw_rad) of T_world_robot at the first sample time (or at
            ``times[0]`` if that is earlier: the robot is at rest before the first sample).
        times: (M,) times (s) to evaluate at, e.g. frame times; default the sample times.
        lead_fraction: each sample takes effect this fraction of the interval since the previous
            sample before its time (the first at its time), as the EKF's ``sample_lead_fraction``.
        lead_max_gap_s: no lead after a gap longer than this (the EKF's ``hold_timeout_s``).

    Returns:
        Trajectory2D at ``times`` (yaw wrapped to [-pi, pi)).

    Raises:
        TimestampError: sample timestamps out of order, duplicated or not finite.
    """
    t = np.asarray(samples.t, dtype=float).ravel()
    v = np.asarray(samples.v_mps, dtype=float).ravel()
    w = np.asarray(samples.w_radps, dtype=float).ravel()
    if not (t.size == v.size == w.size):
        raise RadarSlamError(
            f"odometry stream: t, v_mps, w_radps have different lengths ({t.size}, {v.size}, {w.size})"
        )
    check_increasing(t, "odometry")
    if t.size and not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
        i = int(np.flatnonzero(~(np.isfinite(v) & np.isfinite(w)))[0])
        raise RadarSlamError(f"odometry stream: sample {i} at t={t[i]!r} s has a non-finite speed or yaw rate")
    x0, y0, yaw0 = (float(a) for a in start_pose)
    query = t if times is None else np.asarray(times, dtype=float).ravel()
    if lead_fraction:
        t = sample_effect_times(t, lead_fraction, lead_max_gap_s)
    if t.size == 0:
        n = query.size
        return Trajectory2D(query.copy(), np.full(n, x0), np.full(n, y0), np.full(n, float(wrap_angle(yaw0))))

    # poses at the sample times: interval i-1 -> i uses sample i-1 (forward hold); exact per interval
    dt = np.diff(t)
    dyaw = w[:-1] * dt
    yaw_s = yaw0 + np.concatenate([[0.0], np.cumsum(dyaw)])
    chord = v[:-1] * dt * np.sinc(dyaw / (2.0 * np.pi))
    heading = yaw_s[:-1] + 0.5 * dyaw
    x_s = x0 + np.concatenate([[0.0], np.cumsum(chord * np.cos(heading))])
    y_s = y0 + np.concatenate([[0.0], np.cumsum(chord * np.sin(heading))])

    # query times: from the last sample at or before each time, hold that sample; at rest before t[0]
    idx = np.searchsorted(t, query, side="right") - 1
    before = idx < 0
    i = np.clip(idx, 0, None)
    tau = np.where(before, 0.0, query - t[i])
    vq = np.where(before, 0.0, v[i])
    wq = np.where(before, 0.0, w[i])
    xq, yq, yawq = arc_step(x_s[i], y_s[i], yaw_s[i], vq, wq, tau)
    return Trajectory2D(query.copy(), xq, yq, wrap_angle(yawq))
