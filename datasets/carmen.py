"""CARMEN laser logs (``.log`` / ``.log.gz``): FLASER/RLASER scans as point frames, ODOM as odometry.

What is read:

- ``FLASER n r_0 .. r_{n-1} x y theta odom_x odom_y odom_theta ipc_timestamp [host logger_timestamp]``
  (RLASER alike, with ``laser="rear"``): one :class:`~radarslam.types.Frame` per line. The beams span
  ``laser_fov_deg`` (default 180) counter-clockwise from -fov/2; the step is fov/n for even n
  (180 -> 1 deg, 360 -> 0.5 deg) and fov/(n-1) for odd n (181 -> 1 deg), as GMapping reads them.
  Readings that are not finite, <= ``laser_min_range_m`` or >= ``laser_max_range_m`` (no return:
  SICK reports ~81.9 m) are dropped. Points are in the laser frame with ``radial_velocity`` NaN.
- The laser pose ``x y theta`` of each FLASER line, moved from the laser to the robot centre by
  ``PARAM robot_frontlaser_offset``, is the reference trajectory (``log.ground_truth``).
- Odometry (``odometry=``), one :class:`~radarslam.types.OdometrySamples` per frame, frame 0 none:
  ``"odom_lines"`` (default): the ODOM poses between scan i-1 and scan i in *file order*, chained
  and differentiated (see :func:`differentiate_poses`). Corrected logs (the Radish "-corrected"
  ones) re-anchor the odometry after every scan: an ODOM line right after a scan, equal to that
  scan's pose, restarts the chain there and its jump is not a motion. What is left is the robot's
  recorded odometry between scans, with its real error (on intel about 3.5 deg rms per scan
  interval; the ODOM lines are *not* the corrected trajectory).
  ``"scan_poses"``: the ``odom_*`` pose recorded in each scan line, differentiated between
  consecutive scans. In corrected logs these are the corrected poses, i.e. odometry without error:
  the base for :func:`radarslam.datasets.corrupt.corrupt_odometry`. They are moved from the laser
  to the robot centre like the reference, so they integrate to the reference trajectory.
  Either way the samples follow the back-end's convention, (v, w) held from a sample's time to the
  next one's; a frame's first sample starts 1 ns (or 4 ulp) after the previous frame (samples of
  frame i have t in (t_{i-1}, t_i]). A step between two poses is one arc or, when its chord
  leaves the arc sideways, an S-curve of two arcs with |w| <= ``max_yaw_rate_radps`` (default
  2 rad/s); a step no such S-curve explains (scan-matcher jitter of a standing robot, a re-timed
  scan) stays one arc and loses its sideways part. ``rotate_translate_rotate=True`` uses the
  odometry motion model's rotate / translate / rotate there instead (exact, but its speed jumps
  make the back-end EKF's wheel-scale state run away). With ``max_yaw_rate_radps=inf`` and
  ``rotate_translate_rotate=True`` integration reproduces the poses exactly (intel: within 1 cm
  over 500 m); with the defaults, intel's scan_poses odometry dead-reckons to 0.63 m RMS, 1.3 m max
  of the reference (freiburg-079: 0.32 m, 0.49 m), with yaw rates a robot can follow.
  Each held sample is then repeated at ``odometry_rate_hz`` (default 10 Hz; None: not) until the
  next one: the same motion as a steady stream, as a wheel encoder would report it (CARMEN logs
  hold one scan every few seconds).

Broken clocks (rule, applied in file order, never reordering):
  Scan timestamps must increase strictly. A scan whose timestamp is not after the largest one
  seen so far, or after it by less than ``min_step_fraction`` (default 1 %) of the median step
  (intel has two scans 10 ms after the previous one, 0.6 rad of turn apart), is re-timed: a run of k such scans
  between two good scans at t_a < t_b is spread
  evenly on (t_a, t_b); a run that reaches the end of the log continues from the last good scan
  with the median positive step between good scans (``nominal_step_s`` if there is none, e.g. a
  log printed with too few digits where every timestamp is equal). One warning gives the count.
  Odometry lines inside a frame interval follow the same rule between the two scan times.
  When more than ``broken_clock_fraction`` (default 1/2) of the scans would need re-timing, the
  clock is broken (every timestamp 0, or printed with ``%g``: 10,000 s resolution): every scan and
  ODOM line is timed by its order in the file, ``line_step_s`` apart (default 0.2 s, CARMEN's
  odometry rate), so no odometry is lost and no interval spans hours. One warning says so.

Errors are :class:`~radarslam.errors.LogFormatError` naming the file and line: too few fields,
a number that does not parse, a non-finite pose or time, a gzip file that is truncated, a log
without scans, and (at open) odometry that does not cover the scans: the rules of
:mod:`radarslam.datasets.odometry_check`, applied to the ODOM lines placed by their order among
the scans (the order the frames take them in, whatever the clock), or with
``odometry="scan_poses"`` to the scans' odometry poses.
"""

from __future__ import annotations

import gzip
import logging
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from radarslam.datasets import odometry_check as oc
from radarslam.datasets.registry import Reader, register_reader
from radarslam.errors import LogFormatError
from radarslam.geometry import wrap_angle
from radarslam.types import Frame, OdometrySamples, Trajectory2D, points_from_xy

log = logging.getLogger(__name__)

#: ``mode`` label of laser points in POINT_DTYPE (they come from neither radar mode)
LASER_MODE = "laser"

_SCAN_TAGS = {"front": "FLASER", "rear": "RLASER"}

#: the clock is broken when more than this fraction of the scans needs re-timing (every
#: timestamp 0, or printed with ``%g`` so that thousands of seconds share one value)
BROKEN_CLOCK_FRACTION = 0.5
#: on a broken clock, the time between two consecutive timed lines (scans and ODOM), s: CARMEN
#: logs odometry at about 5 Hz (intel's ODOM lines are 0.2 s apart)
NOMINAL_LINE_STEP_S = 0.2


def _claims(path: Path) -> bool:
    name = path.name.lower()
    return path.is_file() and (
        name.endswith(".log") or name.endswith(".log.gz") or name.endswith(".clf") or name.endswith(".clf.gz")
    )


def make_strictly_increasing(
    t: np.ndarray, nominal_step_s: float = 0.2, min_step_fraction: float = 0.0
) -> tuple[np.ndarray, int]:
    """Re-time, in file order, the entries of ``t`` (s) that are not after the running maximum
    (with ``min_step_fraction`` > 0: not after it by that fraction of the median positive step).

    Runs between two good entries are spread evenly between them; a trailing run continues at the
    median positive step of the good entries (``nominal_step_s`` when there is none).

    Returns:
        (corrected times, shape (N,); number of entries re-timed).
    """
    t = np.asarray(t, dtype=float)
    n = t.size
    out = t.copy()
    if n == 0:
        return out, 0
    d = np.diff(t)
    d = d[d > 0]
    min_gap = min_step_fraction * float(np.median(d)) if d.size and min_step_fraction > 0 else 0.0
    good = np.zeros(n, dtype=bool)
    running = -np.inf
    for i in range(n):
        if t[i] > running + min_gap:
            good[i] = True
            running = t[i]
    n_bad = int(n - good.sum())
    if n_bad == 0:
        return out, 0
    gidx = np.flatnonzero(good)
    steps = np.diff(t[gidx])
    step = float(np.median(steps)) if steps.size else float(nominal_step_s)
    # index 0 is always good, so no run needs a left neighbour before the first entry
    out = _spread_bad_runs(t, good, float(t[0]), lambda left, k: left + step * np.arange(1, k + 1))
    return out, n_bad


def _spread_bad_runs(t: np.ndarray, good: np.ndarray, first_left: float, trailing) -> np.ndarray:
    """Replace each run of entries not marked ``good`` by values spread evenly between its good
    neighbours. A run at the start takes ``first_left`` as its left neighbour; a run at the end
    gets ``trailing(left, k)`` (k values after ``left``)."""
    out = np.asarray(t, dtype=float).copy()
    n = out.size
    i = 0
    while i < n:
        if good[i]:
            i += 1
            continue
        j = i
        while j < n and not good[j]:
            j += 1
        left = out[i - 1] if i > 0 else first_left
        k = j - i
        if j < n:
            out[i:j] = left + (out[j] - left) * np.arange(1, k + 1) / (k + 1)
        else:
            out[i:j] = trailing(left, k)
        i = j
    return out


def _arc(v: float, w: float, h: float) -> tuple[float, float]:
    """End point (x, y) of a constant-twist arc of duration h from the origin, heading +x."""
    a = w * h
    if abs(a) > 1e-9:  # numpy trig: an overflowed angle gives NaN (then no S-curve), not an error
        return v / w * float(np.sin(a)), v / w * (1.0 - float(np.cos(a)))
    return v * h, v * h * a / 2


def _biarc(rel: tuple[float, float, float], dt: float) -> tuple[float, float, float] | None:
    """Two constant-twist arcs of dt/2 each, with one speed, joining the origin to ``rel``.

    Yaw rates w_bar +- delta keep the heading change; Newton on (v, delta) for the end point.
    Returns (v, w1, w2) or None when it does not converge to a moderate S-curve.
    """
    dxr, dyr, dth = rel
    h = dt / 2
    wb = dth / dt

    def end(v, d) -> tuple[float, float]:
        x1, y1 = _arc(v, wb + d, h)
        x2, y2 = _arc(v, wb - d, h)
        a1 = (wb + d) * h
        c, s = float(np.cos(a1)), float(np.sin(a1))
        return x1 + c * x2 - s * y2 - dxr, y1 + s * x2 + c * y2 - dyr

    # scalar arithmetic, one 2x2 array for the solve: the same floating-point operations as on
    # 2-vectors, without an array per evaluation (freiburg-079 fits ~4800 of these)
    v, d = math.hypot(dxr, dyr) / dt * (1.0 if dxr >= 0 else -1.0), 0.0
    for _ in range(30):
        r0, r1 = end(v, d)
        if abs(r0) < 1e-10 and abs(r1) < 1e-10:  # (False for NaN, as np.max would be)
            return (v, wb + d, wb - d) if abs(d * h) < np.pi / 2 else None
        ev, ed = 1e-7 * max(1.0, abs(v)), 1e-7 * max(1.0, abs(d))
        (xa, ya), (xb, yb) = end(v + ev, d), end(v, d + ed)
        J = np.array([[(xa - r0) / ev, (xb - r0) / ed], [(ya - r1) / ev, (yb - r1) / ed]])
        try:
            step = np.linalg.solve(J, np.array([-r0, -r1]))
        except np.linalg.LinAlgError:
            return None
        if not (math.isfinite(step[0]) and math.isfinite(step[1])):
            return None
        v, d = v + step[0], d + step[1]
    return None


def differentiate_poses(
    t: np.ndarray,
    poses: np.ndarray,
    lateral_tol_m: float = 1e-4,
    max_yaw_rate_radps: float = 2.0,
    rotate_translate_rotate: bool = True,
) -> OdometrySamples:
    """Odometry samples that carry a robot exactly through consecutive planar poses.

    Args:
        t: (N,) strictly increasing times (s).
        poses: (N, 3) x, y (m), yaw (rad), in any fixed odometry frame.
        lateral_tol_m: a step whose chord leaves the single arc by at most this much is one
            constant-twist arc sample. A larger sideways offset (a path that is no single arc
            between two scans seconds apart) becomes two arcs of half the step each, one speed,
            yaw rates w_bar +- delta (an S-curve); where that has no moderate solution, the
            odometry motion model's rotate / translate / rotate (Thrun et al., Probabilistic
            Robotics, 5.4) over thirds of the step.

    Returns:
        OdometrySamples in the back-end's convention (``radarslam.backend.odometry``): a sample's
        (v_mps, w_radps) holds from its own time until the next sample (zero-order hold
        forward), so each step's samples start at t[k-1]; integrating them with a
        constant-twist model reproduces ``poses``.
    """
    ts: list[float] = []
    vs: list[float] = []
    ws: list[float] = []
    with np.errstate(all="ignore"):
        for k in range(1, len(t)):
            t0, t1 = float(t[k - 1]), float(t[k])
            dt = t1 - t0
            (x0, y0, th0), (x1, y1, th1) = poses[k - 1], poses[k]
            dx, dy = x1 - x0, y1 - y0
            dth = float(wrap_angle(th1 - th0))
            mid = th0 + dth / 2
            fwd = dx * np.cos(mid) + dy * np.sin(mid)
            lat = -dx * np.sin(mid) + dy * np.cos(mid)
            if not abs(lat) > lateral_tol_m:  # also NaN-safe: NaN poses fall through to an arc
                half = dth / 2
                ratio = half / np.sin(half) if abs(half) > 1e-9 else 1.0
                ts.append(t0), vs.append(fwd * ratio / dt), ws.append(dth / dt)
                continue
            if not (t0 < t0 + dt / 3 < t0 + 2 * dt / 3 < t1):  # split times lost to clock precision
                half = dth / 2
                ratio = half / np.sin(half) if abs(half) > 1e-9 else 1.0
                ts.append(t0), vs.append(fwd * ratio / dt), ws.append(dth / dt)
                continue
            c0, s0 = float(np.cos(th0)), float(np.sin(th0))
            bi = _biarc((c0 * dx + s0 * dy, -s0 * dx + c0 * dy, dth), dt)
            if bi is not None and max(abs(bi[1]), abs(bi[2])) <= max(max_yaw_rate_radps, abs(dth / dt)):
                v, w1, w2 = bi
                ts += [t0, t0 + dt / 2]
                vs += [v, v]
                ws += [w1, w2]
                continue
            if not rotate_translate_rotate:
                # no S-curve within the yaw-rate cap: one arc, dropping the sideways part
                half = dth / 2
                ratio = half / np.sin(half) if abs(half) > 1e-9 else 1.0
                ts.append(t0), vs.append(fwd * ratio / dt), ws.append(dth / dt)
                continue
            chord = float(np.hypot(dx, dy))
            heading = float(np.arctan2(dy, dx))
            sign = 1.0
            rot1 = float(wrap_angle(heading - th0))
            if abs(rot1) > np.pi / 2:  # moving backwards: the shorter turn
                heading, sign = heading + np.pi, -1.0
                rot1 = float(wrap_angle(heading - th0))
            rot2 = float(wrap_angle(th1 - heading))
            h = dt / 3
            if max(abs(rot1), abs(rot2)) / h > max(max_yaw_rate_radps, abs(dth / dt)):
                # no plausible motion makes this sideways step (pose jitter of a scan matcher, a
                # re-timed scan): one arc, dropping the sideways part
                half = dth / 2
                ratio = half / np.sin(half) if abs(half) > 1e-9 else 1.0
                ts.append(t0), vs.append(fwd * ratio / dt), ws.append(dth / dt)
                continue
            ts += [t0, t0 + h, t0 + 2 * h]
            vs += [0.0, sign * chord / h, 0.0]
            ws += [rot1 / h, 0.0, rot2 / h]
    return OdometrySamples(
        t=np.array(ts, dtype=float), v_mps=np.array(vs, dtype=float), w_radps=np.array(ws, dtype=float)
    )


def resample_holds(odo: OdometrySamples, t_end: float, rate_hz: float) -> OdometrySamples:
    """Repeat each forward-held sample at ``rate_hz`` until the next one (the last until
    ``t_end``, exclusive): the same motion, as a steady stream that a filter does not time out."""
    if not len(odo) or not rate_hz > 0:
        return odo
    t = np.asarray(odo.t, float)
    ends = np.append(t[1:], t_end)
    ts, vs, ws = [], [], []
    for ti, te, v, w in zip(t, ends, odo.v_mps, odo.w_radps):
        gap = float(te - ti)
        # a gap of hours (a broken clock) is not worth thousands of copies: at most 1000
        ratio = min(gap * rate_hz, 1000.0) if math.isfinite(gap) and 0 < gap < 1e300 else 1.0
        n = max(1, int(math.ceil(ratio - 1e-9)))
        with np.errstate(all="ignore"):  # an overflow leaves n = 1 below
            tt = ti + gap * np.arange(n) / n
        if n > 1 and not (np.all(np.isfinite(tt)) and np.all(np.diff(tt) > 0) and tt[-1] < te):
            n, tt = 1, np.array([ti])  # the clock cannot resolve the copies
        ts.append(tt)
        vs.append(np.full(n, v))
        ws.append(np.full(n, w))
    return OdometrySamples(np.concatenate(ts), np.concatenate(vs), np.concatenate(ws))


def _retime_interval(t_raw: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """Times for samples inside a frame interval: strictly increasing in (t0, t1].

    A sample is good when after every earlier good one and <= t1 (== t1 only as the last one);
    others are spread evenly between their good neighbours (t1 closes a trailing run).
    """
    m = t_raw.size
    good = np.zeros(m, dtype=bool)
    running = t0
    for k in range(m):
        if t_raw[k] > running and (t_raw[k] < t1 or (t_raw[k] == t1 and k == m - 1)):
            good[k] = True
            running = t_raw[k]
    return _spread_bad_runs(t_raw, good, t0, lambda left, k: left + (t1 - left) * np.arange(1, k + 1) / k)


#: a pose coordinate beyond this (m) is a corrupted line, not a building (1e300 would turn every
#: error figure into inf)
MAX_COORDINATE_M = 1e6
#: a heading beyond this (rad) is a corrupted line (CARMEN writes theta in (-pi, pi], some tools
#: unwrapped)
MAX_ANGLE_RAD = 1e4


@dataclass
class _Scan:
    line: int
    t_raw: float
    laser_pose: tuple[float, float, float]
    odom_pose: tuple[float, float, float]
    seq: int = 0  # position among the timed lines (scans and ODOM) of the file


@dataclass
class _Odom:
    line: int
    t_raw: float
    pose: tuple[float, float, float]
    seq: int  # position among the timed lines
    reanchors: bool  # right after a scan and equal to its odometry pose: restarts the chain


@dataclass
class _Index:
    scans: list[_Scan] = field(default_factory=list)
    n_odom: int = 0
    params: dict[str, str] = field(default_factory=dict)
    odom: list[_Odom] = field(default_factory=list)


class CarmenLog:
    """A CARMEN log opened for streaming (see the module docstring for the rules).

    Attributes follow :class:`radarslam.types.Log`; ``times_retimed`` counts re-timed scans;
    ``odometry_coverage`` (:class:`~radarslam.datasets.odometry_check.OdometryCoverage`) is the
    check made at open; ``odometry_lines_delivered`` counts the ODOM lines the last iteration
    handed to a frame (0 with ``odometry="scan_poses"``, which does not read them).
    """

    odometry_lines_delivered = 0

    radar_config = None
    floorplan = None
    has_imu = False
    sensor = "laser"
    scenario_yaml = None  # a recorded log
    scenario_name = None

    def __init__(
        self,
        path: str | Path,
        *,
        laser: str = "front",
        laser_fov_deg: float = 180.0,
        laser_min_range_m: float = 0.0,
        laser_max_range_m: float = 50.0,
        nominal_step_s: float = 0.2,
        min_step_fraction: float = 0.01,
        laser_offset_m: float | None = None,
        odometry: str = "odom_lines",
        max_yaw_rate_radps: float = 2.0,
        rotate_translate_rotate: bool = False,
        odometry_rate_hz: float | None = 10.0,
        broken_clock_fraction: float = BROKEN_CLOCK_FRACTION,
        line_step_s: float = NOMINAL_LINE_STEP_S,
    ):
        self.path = str(path)
        if laser not in _SCAN_TAGS:
            raise LogFormatError(path, f"laser must be one of {sorted(_SCAN_TAGS)}, got {laser!r}")
        self._tag = _SCAN_TAGS[laser]
        if odometry not in ("odom_lines", "scan_poses"):
            raise LogFormatError(path, f"odometry must be 'odom_lines' or 'scan_poses', got {odometry!r}")
        self._odometry_mode = odometry
        self._wmax = float(max_yaw_rate_radps)
        self._rtr = bool(rotate_translate_rotate)
        self._rate_hz = float(odometry_rate_hz) if odometry_rate_hz else None
        self._fov_rad = math.radians(laser_fov_deg)
        self._min_r = float(laser_min_range_m)
        self._max_r = float(laser_max_range_m)
        index = self._index()
        if not index.scans:
            raise LogFormatError(path, f"empty log: no {self._tag} scan lines")
        if laser_offset_m is None:
            key = "robot_frontlaser_offset" if laser == "front" else "robot_rearlaser_offset"
            try:
                laser_offset_m = float(index.params.get(key, "0"))
            except ValueError:
                laser_offset_m = 0.0
            if not math.isfinite(laser_offset_m):
                laser_offset_m = 0.0
        off = float(laser_offset_m)
        mount_yaw = 0.0 if laser == "front" else math.pi
        self.radar_mount = (off if laser == "front" else -off, 0.0, mount_yaw)
        self._scans = index.scans
        self.n_odometry_lines = index.n_odom
        self.has_wheel_odometry = odometry == "scan_poses" or index.n_odom > 0
        t_raw = np.array([s.t_raw for s in index.scans])
        self._t, self.times_retimed = make_strictly_increasing(t_raw, nominal_step_s, min_step_fraction)
        _, self.times_not_after = make_strictly_increasing(t_raw, nominal_step_s)
        self._line_step_s = _line_step(path, line_step_s)
        self.clock_broken = len(t_raw) > 1 and self.times_retimed > broken_clock_fraction * (len(t_raw) - 1)
        if self.clock_broken:
            self._t = self._line_time(np.array([s.seq for s in index.scans]))
            log.warning(
                "%s: the clock is broken (%d of %d scans have a timestamp not after the one before it "
                "or too close to it); timed every scan and ODOM line by its order in the file, %g s "
                "apart (line_step_s)",
                self.path,
                self.times_retimed,
                len(index.scans),
                self._line_step_s,
            )
        if not np.all(np.isfinite(self._t)) or np.any(np.diff(self._t) <= 0):
            raise LogFormatError(path, "scan timestamps cannot be made strictly increasing (precision exhausted)")
        if self.times_retimed and not self.clock_broken:
            log.warning(
                "%s: %d of %d scans have a broken timestamp (%d not after the one before, %d less than "
                "%g of the median step after it); kept file order and re-timed them (spread evenly up "
                "to the next good timestamp)",
                self.path,
                self.times_retimed,
                len(index.scans),
                self.times_not_after,
                self.times_retimed - self.times_not_after,
                min_step_fraction,
            )
        gt = self._to_robot([s.laser_pose for s in index.scans])
        self.ground_truth = Trajectory2D(t=self._t.copy(), x=gt[:, 0], y=gt[:, 1], yaw=gt[:, 2])
        self.odometry_coverage = self._check_odometry(index)

    def _check_odometry(self, index: _Index) -> oc.OdometryCoverage:
        """The odometry this reader will use covers the scans (see radarslam.datasets.odometry_check):
        ODOM lines by file order (the order the frames take them in), or the scans' own poses."""
        if self._odometry_mode == "scan_poses":
            scans = index.scans
            oc.check_pose_steps(self.path, [s.odom_pose[:2] for s in scans], where=lambda i: {"line": scans[i].line})
            return oc.OdometryCoverage(len(scans), len(scans), 1.0)
        odom = index.odom
        if not odom:
            return oc.OdometryCoverage(0, 0, 0.0)

        def where(i: int) -> dict:
            return {"line": odom[i].line}

        oc.check_pose_steps(self.path, [o.pose[:2] for o in odom], [o.reanchors for o in odom], where)
        if not self.clock_broken:  # on a broken clock every time is equal: a standing robot repeats
            oc.check_duplicates(self.path, [o.t_raw for o in odom], [o.pose for o in odom], where)
        # times in scans: an ODOM line between scans k-1 and k is at k - 0.5, scan k at k (the
        # order the frames take them in, whatever the clock)
        scan_seq = np.array([sc.seq for sc in index.scans])
        pos = np.searchsorted(scan_seq, [o.seq for o in odom]) - 0.5
        span = (0.0, float(len(scan_seq) - 1))
        return oc.check_coverage(
            self.path, pos, span, len(scan_seq), first_frame_takes_earlier=False, where=where, unit="scan"
        )

    def _line_time(self, seq):
        """The time of the timed line number ``seq`` (0 for the first) on a broken clock."""
        return (np.asarray(seq, dtype=float) + 1.0) * self._line_step_s

    # -- parsing ---------------------------------------------------------------------------------

    def _lines(self) -> Iterator[tuple[int, list[str]]]:
        opener = gzip.open if self.path.lower().endswith(".gz") else open
        try:
            with opener(self.path, "rt", encoding="utf-8", errors="replace") as fh:
                for lineno, line in enumerate(fh, start=1):
                    tokens = line.split()
                    if tokens and not tokens[0].startswith("#"):
                        yield lineno, tokens
        except (EOFError, gzip.BadGzipFile, zlib.error) as exc:
            raise LogFormatError(self.path, f"truncated or corrupt gzip data ({exc})") from None
        except OSError as exc:
            raise LogFormatError(self.path, f"cannot read: {exc}") from None

    def _float(self, tok: str, lineno: int, what: str, finite: bool = True) -> float:
        try:
            x = float(tok)
        except ValueError:
            raise LogFormatError(self.path, f"{what} is not a number: {tok[:40]!r}", line=lineno) from None
        if finite and not math.isfinite(x):
            raise LogFormatError(self.path, f"{what} is not finite: {tok[:40]!r}", line=lineno)
        return x

    def _pose(self, tokens: list[str], i: int, lineno: int, what: str) -> tuple[float, float, float]:
        pose = tuple(self._float(tokens[i + k], lineno, f"{what} {n}") for k, n in enumerate(("x", "y", "theta")))
        for value, name, bound in zip(pose, ("x", "y", "theta"), (MAX_COORDINATE_M, MAX_COORDINATE_M, MAX_ANGLE_RAD)):
            if abs(value) > bound:
                raise LogFormatError(self.path, f"{what} {name} {value:g} is beyond +-{bound:g}", line=lineno)
        return pose

    def _scan_size(self, tokens: list[str], lineno: int) -> int:
        try:
            n = int(tokens[1])
        except (ValueError, IndexError):
            raise LogFormatError(
                self.path, f"{tokens[0]} needs an integer beam count as field 2", line=lineno
            ) from None
        if n < 0:
            raise LogFormatError(self.path, f"{tokens[0]} beam count is negative ({n})", line=lineno)
        need = 2 + n + 7
        if len(tokens) < need:
            raise LogFormatError(
                self.path, f"{tokens[0]} line has too few fields: {len(tokens)} < {need} for {n} beams", line=lineno
            )
        return n

    def _parse_scan(self, tokens: list[str], lineno: int) -> tuple[int, _Scan]:
        n = self._scan_size(tokens, lineno)
        laser_pose = self._pose(tokens, 2 + n, lineno, "laser pose")
        odom_pose = self._pose(tokens, 5 + n, lineno, "odometry pose")
        t = self._float(tokens[8 + n], lineno, "timestamp")
        return n, _Scan(lineno, t, laser_pose, odom_pose)

    def _parse_odom(self, tokens: list[str], lineno: int) -> tuple[float, tuple[float, float, float]]:
        if len(tokens) < 8:
            raise LogFormatError(self.path, f"ODOM line has too few fields: {len(tokens)} < 8", line=lineno)
        pose = self._pose(tokens, 1, lineno, "ODOM")
        return self._float(tokens[7], lineno, "timestamp"), pose

    def _index(self) -> _Index:
        idx = _Index()
        seq = 0
        for lineno, tokens in self._lines():
            tag = tokens[0]
            if tag == self._tag:
                idx.scans.append(self._parse_scan(tokens, lineno)[1])
                idx.scans[-1].seq = seq
                seq += 1
            elif tag == "ODOM":
                t, pose = self._parse_odom(tokens, lineno)
                prev = idx.scans[-1] if idx.scans and idx.scans[-1].seq == seq - 1 else None
                idx.odom.append(_Odom(lineno, t, pose, seq, prev is not None and pose == prev.odom_pose))
                idx.n_odom += 1
                seq += 1
            elif tag == "PARAM" and len(tokens) >= 3:
                idx.params[tokens[1]] = tokens[2]
        return idx

    def _to_robot(self, laser_poses) -> np.ndarray:
        """(N, 3) laser poses -> robot-centre poses (the laser sits l_x ahead along the heading)."""
        lp = np.array(laser_poses, dtype=float).reshape(-1, 3)
        lx = self.radar_mount[0]
        return np.column_stack([lp[:, 0] - lx * np.cos(lp[:, 2]), lp[:, 1] - lx * np.sin(lp[:, 2]), lp[:, 2]])

    # -- Log protocol ----------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._scans)

    def scene_truth(self) -> None:
        """None: a recorded log."""
        return None

    def cube_storage(self) -> None:
        """None: laser scans: no cubes."""
        return None

    def _points(self, tokens: list[str], n: int, lineno: int) -> np.ndarray:
        try:
            r = np.array(tokens[2 : 2 + n], dtype=float)
        except ValueError:
            bad = next(tok for tok in tokens[2 : 2 + n] if not _is_float(tok))
            raise LogFormatError(self.path, f"range reading is not a number: {bad[:40]!r}", line=lineno) from None
        if n == 0:
            return points_from_xy(np.zeros(0), np.zeros(0), mode=LASER_MODE)
        step = self._fov_rad / n if n % 2 == 0 else self._fov_rad / max(n - 1, 1)
        a = -self._fov_rad / 2 + step * np.arange(n)
        keep = np.isfinite(r) & (r > self._min_r) & (r < self._max_r)
        r, a = r[keep], a[keep]
        return points_from_xy(r * np.cos(a), r * np.sin(a), mode=LASER_MODE)

    @staticmethod
    def _into_interval(odo: OdometrySamples, t0: float) -> OdometrySamples:
        """Samples start their hold at the previous frame time t0, but a frame carries samples with
        t in (t0, t]: the first one moves to t0 + 1 ns (the previous hold runs 1 ns longer)."""
        if len(odo) and odo.t[0] <= t0:
            nxt = odo.t[1] if len(odo) > 1 else np.inf
            # as small as the clock allows: the shift moves eps of motion between two holds
            odo.t[0] = t0 + min(max(1e-9, 4 * float(np.spacing(t0))), (nxt - t0) / 2)
            if not odo.t[0] > t0:
                odo.t[0] = np.nextafter(t0, np.inf)
        return odo

    def __iter__(self) -> Iterator[Frame]:
        k = 0
        chain: list[tuple[float, float, float]] = []  # odometry poses of this frame interval
        chain_t: list[float] = []  # raw times of chain[1:]
        after_scan: _Scan | None = None
        seq = -1  # timed lines (scans and ODOM) so far
        pending = 0  # ODOM lines since the last scan, after the first one
        self.odometry_lines_delivered = 0
        for lineno, tokens in self._lines():
            tag = tokens[0]
            seq += tag in ("ODOM", self._tag)
            if tag == "ODOM":
                pending += k > 0
                if self._odometry_mode != "odom_lines":
                    continue  # the open's index parsed and checked this line; its pose is unused here
                t, pose = self._parse_odom(tokens, lineno)
                if self.clock_broken:
                    t = float(self._line_time(seq))
                if after_scan is not None and pose == after_scan.odom_pose and chain and pose != chain[-1]:
                    # re-anchoring written by the tool that corrected the log: the odometry frame
                    # restarts at the corrected pose; that jump is no motion
                    chain = [pose]
                elif chain:
                    chain.append(pose)
                    chain_t.append(t)
                else:
                    chain = [pose]
                after_scan = None
            elif tag == self._tag:
                if k >= len(self._scans):
                    raise LogFormatError(self.path, "the log changed while being read", line=lineno)
                n, scan = self._parse_scan(tokens, lineno)
                pts = self._points(tokens, n, lineno)
                t1 = float(self._t[k])
                odo = OdometrySamples()
                if self._odometry_mode == "scan_poses":
                    if k > 0:
                        odo = differentiate_poses(
                            np.array([self._t[k - 1], t1]),
                            self._to_robot([self._scans[k - 1].odom_pose, scan.odom_pose]),
                            max_yaw_rate_radps=self._wmax,
                            rotate_translate_rotate=self._rtr,
                        )
                elif k > 0 and len(chain) > 1:
                    t0 = float(self._t[k - 1])
                    ts = _retime_interval(np.array(chain_t, dtype=float), t0, t1)
                    if np.any(np.diff(np.concatenate([[t0], ts])) <= 0):
                        raise LogFormatError(
                            self.path, "odometry timestamps cannot be made strictly increasing", line=lineno
                        )
                    odo = differentiate_poses(
                        np.concatenate([[t0], ts]),
                        np.array(chain, dtype=float),
                        max_yaw_rate_radps=self._wmax,
                        rotate_translate_rotate=self._rtr,
                    )
                    if ts[-1] < t1:  # no odometry after the last ODOM line: at rest until the scan
                        odo = OdometrySamples(
                            np.append(odo.t, ts[-1]), np.append(odo.v_mps, 0.0), np.append(odo.w_radps, 0.0)
                        )
                if self._rate_hz and k > 0:
                    odo = resample_holds(odo, t1, self._rate_hz)
                odo = self._into_interval(odo, float(self._t[k - 1]) if k > 0 else t1)
                if len(odo) and not (
                    np.all(np.diff(odo.t) > 0) and odo.t[-1] <= t1 and (k == 0 or odo.t[0] > self._t[k - 1])
                ):
                    raise LogFormatError(
                        self.path,
                        "odometry times cannot be made strictly increasing at this clock's precision",
                        line=lineno,
                    )
                chain = [chain[-1]] if chain else [scan.odom_pose]
                chain_t = []
                after_scan = scan
                if self._odometry_mode == "odom_lines":
                    self.odometry_lines_delivered += pending
                pending = 0
                yield Frame(index=k, t=t1, points=pts, odometry=odo, imu=None)
                k += 1


def _line_step(path, line_step_s) -> float:
    step = float(line_step_s)
    if not (math.isfinite(step) and step > 0):
        raise LogFormatError(path, f"line_step_s must be a positive number of seconds, got {line_step_s!r}")
    return step


def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


_OPTIONS = (
    "laser",
    "laser_fov_deg",
    "laser_min_range_m",
    "laser_max_range_m",
    "nominal_step_s",
    "min_step_fraction",
    "laser_offset_m",
    "odometry",
    "max_yaw_rate_radps",
    "rotate_translate_rotate",
    "odometry_rate_hz",
    "broken_clock_fraction",
    "line_step_s",
)


def open_carmen(path: str | Path, **options) -> CarmenLog:
    """Open a CARMEN log; options are :class:`CarmenLog` keyword arguments."""
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise LogFormatError(path, f"unknown CARMEN reader option(s) {unknown}; known: {list(_OPTIONS)}")
    return CarmenLog(path, **options)


register_reader(Reader("carmen", _claims, open_carmen, "CARMEN laser log (.log, .log.gz, .clf)"))
