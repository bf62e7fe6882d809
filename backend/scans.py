"""Where a frame's scan comes from: the DSP front-end, the log's points, or the simulator's
labelled scatterers (the ``oracle`` ablation).

Every source is a :class:`ScanSource`: it streams the log's frames (:meth:`ScanSource.stream`,
where the DSP front-end may compute ahead in worker processes, :mod:`radarslam.frontend.workers`)
and turns each into a :class:`radarslam.frontend.Scan`: POINT_DTYPE points in the radar frame
(all points, ``stationary`` marking those consistent with the static world), the radar's
ego-velocity and the source's ``stats``.
"""

from __future__ import annotations

import itertools
import math
import os
from typing import Generator, Iterator, Protocol, runtime_checkable

import numpy as np

from radarslam.backend.config import FrontendSection
from radarslam.errors import RadarSlamError
from radarslam.frontend import Scan
from radarslam.geometry import radar_velocity, wrap_angle
from radarslam.types import (
    LABEL_GHOST,
    LABEL_MOVER,
    LABEL_OBJECT,
    LABEL_STATIC,
    CubeStorage,
    Frame,
    Log,
    cube_storage_of,
    empty_points,
)

#: floor of the standard deviation of a point scan's ego-velocity (m/s, per axis): quantised
#: Doppler can fit exactly (a TI radar at standstill: every point at 0 m/s), giving a zero
#: covariance the EKF rejects
EGO_VELOCITY_SIGMA_FLOOR_MPS = 0.02


def speed_points(points: np.ndarray, modes: list[str], fov_deg: float, same_range_m: float) -> np.ndarray:
    """(N,) the points whose Doppler gives the forward speed: those of ``modes`` within
    ``fov_deg`` of boresight, except where another point of the scan lies beyond ``fov_deg`` within
    ``same_range_m`` of their range (0: no exclusion); every point when ``modes`` is empty or
    every point is of ``modes``.

    Why the exclusion: a reflector beyond the FOV in the same range cell leaks into the beam of a
    point inside it, and its |v_r| is always the smaller (|v| cos theta), so it pulls the point's
    Doppler low. Such reflectors are seen by the wider short mode; on the train scenes the long
    points beside one read |v_r| 0.2-1.0 % low, the others 0.0-0.2 % (docs/tuning.md, branch ego6).
    """
    sel = np.isin(points["mode"], modes)
    # no choice made, or a single-mode scan (a TI radar's points are all "long"): nothing to choose
    if not modes or sel.all():
        return sel
    az_deg = np.degrees(np.abs(np.arctan2(points["y"], points["x"])))
    sel &= az_deg <= fov_deg
    beyond = points["range"][az_deg > fov_deg]
    if same_range_m > 0 and beyond.size and sel.any():
        r = points["range"][sel]
        near = np.abs(r[:, None] - beyond[None, :]).min(axis=1) <= same_range_m
        sel[np.nonzero(sel)[0][near]] = False
    return sel


def speed_from_modes(
    points: np.ndarray,
    velocity_mps: np.ndarray,
    cov: np.ndarray,
    sel: np.ndarray,
    fit,
) -> tuple[np.ndarray, np.ndarray]:
    """The scan's ego-velocity with its v_x from the points ``sel`` alone (radar frame).

    ``velocity_mps`` / ``cov`` (2,) / (2, 2): the fit on the whole scan; ``sel`` (N,) bool, e.g.
    :func:`speed_points`; ``fit(points)`` the estimator on a subset
    (:func:`radarslam.frontend.estimate_ego_velocity` with the source's settings). The subset's
    v_x replaces the whole scan's, and v_y is the whole scan's fit conditioned on it,
    v_y + C_yx / C_xx (v_x,sel - v_x), its covariance propagated with the subset's v_x variance
    (the two fits share points; the conditional keeps the shape of the whole scan's covariance).
    Why: the short mode's 4-element beam passes the Doppler of stronger reflectors at other
    azimuths in the same range cell, and those beyond its FOV always have the smaller |v_r|, so
    its v_x reads low; its wide aperture still carries v_y. Unchanged when ``sel`` selects no
    point or every point, or the subset's fit is rejected (v_x, v_y of a 3D fit).
    """
    v, c = np.asarray(velocity_mps, float)[:2], np.asarray(cov, float)[:2, :2]
    if sel.all() or not sel.any():
        return v, c
    res = fit(points[sel])
    if not res.accepted or not np.all(np.isfinite(res.velocity_mps[:2])) or not np.all(np.isfinite(res.cov)):
        return v, c
    vx, var_x = float(res.velocity_mps[0]), float(res.cov[0, 0])
    g = c[1, 0] / c[0, 0] if c[0, 0] > 0 else 0.0
    vy = v[1] + g * (vx - v[0])
    var_y = max(c[1, 1] - g * g * c[0, 0], 0.0) + g * g * var_x
    return np.array([vx, vy]), np.array([[var_x, g * var_x], [g * var_x, var_y]])


@runtime_checkable
class ScanSource(Protocol):
    """A frame -> :class:`Scan` source. The loop takes the frames through :meth:`stream`, gives
    each frame's hint (:meth:`set_hint`) before calling the source on it, and closes the source
    at the end (also on an error or Ctrl-C)."""

    @property
    def name(self) -> str:
        """ "cubes", "points" or "oracle" (``auto``: "auto" until it has chosen)."""
        ...

    def stream(self, log_obj: Log, limit: int | None, timers: dict[str, float]) -> Generator[Frame, None, None]:
        """The log's frames (at most ``limit``) for the loop; stage timers added to ``timers``.
        Closing the generator stops what it started (worker processes)."""
        ...

    def set_hint(self, v_radar_mps: np.ndarray | None) -> None:
        """The predicted radar velocity (radar frame, m/s) for the next frame, or None."""
        ...

    def __call__(self, frame: Frame) -> Scan: ...

    def close(self) -> None:
        """Stop whatever :meth:`stream` started (idempotent)."""
        ...


def _limited(log_obj: Log, limit: int | None) -> Generator[Frame, None, None]:
    """The log's frames, at most ``limit``; closing this generator lets go of the log's own
    iteration (a simulator's prefetch workers stop)."""
    frames = iter(log_obj)
    yield from (frames if limit is None else itertools.islice(frames, limit))


class OracleScans:
    """Scans from the simulator's scatterers: one detection per resolution cell (the strongest),
    range and azimuth noise of the radar's resolution, movers marked non-stationary,
    ego-velocity from the true motion plus noise. An ablation without DSP; it takes no hint."""

    name = "oracle"

    def __init__(self, config: FrontendSection, radar_config, radar_mount):
        self.cfg = config.oracle
        self.radar_config = radar_config
        self.mount = np.asarray(radar_mount, dtype=float)
        self.rng = np.random.default_rng(self.cfg.seed)
        self._prev: tuple[float, np.ndarray] | None = None

    def stream(self, log_obj: Log, limit: int | None, timers: dict[str, float]) -> Generator[Frame, None, None]:
        return _limited(log_obj, limit)

    def set_hint(self, v_radar_mps: np.ndarray | None) -> None:
        pass

    def close(self) -> None:
        pass

    def _mode(self, name: str):
        return self.radar_config.mode(name) if self.radar_config is not None else None

    def __call__(self, frame: Frame) -> Scan:
        sc = frame.scatterers
        if sc is None:
            raise RadarSlamError(f"frame {frame.index}: the oracle front-end needs simulator scatterers (log has none)")
        keep_labels = [LABEL_STATIC, LABEL_OBJECT, LABEL_MOVER] + ([LABEL_GHOST] if self.cfg.include_ghosts else [])
        parts = []
        for mode in np.unique(sc["mode"]):
            s = sc[(sc["mode"] == mode) & np.isin(sc["label"], keep_labels)]
            mc = self._mode(str(mode))
            res_m = mc.range_resolution_m if mc is not None else 0.1
            if mc is not None:
                s = s[(s["range"] <= mc.max_range_m) & (np.abs(np.degrees(s["azimuth"])) <= mc.fov_deg)]
            if s.size == 0:
                continue
            parts.append(self._detections(s, str(mode), res_m))
        points = np.concatenate(parts) if parts else empty_points(0)
        v, cov = self._ego_velocity(frame)
        return Scan(points, v, cov)

    def _detections(self, s: np.ndarray, mode: str, res_m: float) -> np.ndarray:
        """One mode's scatterers -> points: the strongest per (range, azimuth) cell, with noise."""
        cell = np.floor(s["range"] / res_m).astype(np.int64) * 100000 + np.floor(
            np.degrees(s["azimuth"]) / self.cfg.azimuth_cell_deg
        ).astype(np.int64)
        order = np.lexsort((-s["amplitude"], cell))
        _, first = np.unique(cell[order], return_index=True)
        s = s[order[first]]
        if s.size > self.cfg.max_points_per_mode:
            s = s[np.argsort(-s["amplitude"])[: self.cfg.max_points_per_mode]]
        r = s["range"] + self.rng.normal(0.0, self.cfg.range_sigma_res * res_m, s.size)
        a = s["azimuth"] + self.rng.normal(0.0, math.radians(self.cfg.azimuth_sigma_deg), s.size)
        pts = empty_points(s.size)
        pts["x"], pts["y"] = r * np.cos(a), r * np.sin(a)
        pts["range"], pts["azimuth"] = r, a
        pts["radial_velocity"] = s["radial_velocity"]
        pts["mode"] = mode
        pts["stationary"] = s["label"] != LABEL_MOVER
        return pts

    def _ego_velocity(self, frame: Frame):
        T = frame.T_world_robot_true
        if T is None:
            return None, None
        T = np.asarray(T, dtype=float)
        prev, self._prev = self._prev, (float(frame.t), T)
        if prev is None or frame.t <= prev[0]:
            return None, None
        dt = frame.t - prev[0]
        dyaw = float(wrap_angle(T[2] - prev[1][2]))
        mid = prev[1][2] + 0.5 * dyaw
        c, s = math.cos(mid), math.sin(mid)
        d = (T[:2] - prev[1][:2]) / dt
        v_robot = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        v_radar = radar_velocity(v_robot, dyaw / dt, self.mount)
        sig = self.cfg.velocity_sigma_mps
        return v_radar + self.rng.normal(0.0, sig, 2), np.eye(2) * sig**2


class FrontendScans:
    """The DSP front-end on the frame's cubes.

    With workers (``frontend.workers``, see :meth:`n_workers`) and the frames taken through
    :meth:`stream`, the front-end's state-free half (:meth:`DualModeFrontend.detect`) runs in
    worker processes up to ``frontend.prefetch_frames`` frames ahead of the loop
    (:class:`radarslam.frontend.workers.PrefetchedDetections`, which also names the timers), and
    the stateful half (:meth:`DualModeFrontend.classify`: ego-velocity with the EKF's hint, mover
    memory) here, in frame order, with the hint of that frame: the scans are those of the inline
    path bit for bit.
    """

    name = "cubes"

    def __init__(self, config: FrontendSection, radar_config):
        self.config = config
        self.radar_config = radar_config
        self._fe = None
        self._hint: np.ndarray | None = None
        self._prefetch = None

    @property
    def fe(self):
        if self._fe is None:
            from radarslam.frontend import DualModeFrontend

            self._fe = DualModeFrontend(self.radar_config, self.config.dsp)
        return self._fe

    def set_hint(self, v_radar_mps: np.ndarray | None) -> None:
        self._hint = v_radar_mps

    def n_workers(self, log_obj: Log) -> int:
        """Worker processes for this log: ``frontend.workers``; "auto" is 1 on a multi-core
        machine for a log whose cubes are stored (the loop or the workers read them from the
        store, :meth:`radarslam.types.Log.cube_storage`), else 0 (a simulated log's cubes come
        from its own prefetch workers: piping them on to another process costs more CPU than it
        frees)."""
        w = self.config.workers
        if w == "auto":
            storage = cube_storage_of(log_obj)
            return 1 if (os.cpu_count() or 1) > 1 and storage is not None and storage.store is not None else 0
        return int(w)

    def stream(self, log_obj: Log, limit: int | None, timers: dict[str, float]) -> Generator[Frame, None, None]:
        """The log's frames for the loop; with workers, their front-end half computed ahead.
        :meth:`close` (or exhausting the iterator) stops the workers."""
        n = self.n_workers(log_obj)
        if n <= 0:
            return _limited(log_obj, limit)
        from radarslam.frontend.workers import PrefetchedDetections

        self.close()
        self._prefetch = PrefetchedDetections(self.fe, n, self.config.prefetch_frames, timers)
        return self._prefetch.frames(log_obj, limit)

    def __call__(self, frame: Frame) -> Scan:
        det = self._prefetch.detections(frame) if self._prefetch is not None else None
        if det is not None:
            scan = self.fe.classify(det, hint_velocity_radar_mps=self._hint, t_s=float(frame.t))
        elif frame.cubes is None:
            raise RadarSlamError(f"frame {frame.index}: frontend.source 'cubes' but the frame has no cubes")
        else:
            # the frame time lets the front-end's mover memory carry labels across frames
            scan = self.fe.process(frame.cubes, hint_velocity_radar_mps=self._hint, t_s=float(frame.t))
        if scan.ego_velocity is not None and self.config.speed_modes:
            fov_deg = self.fe.radar_config.long.fov_deg
            sel = speed_points(scan.points, self.config.speed_modes, fov_deg, self.config.speed_same_range_m)
            scan.ego_velocity, scan.ego_velocity_cov = speed_from_modes(
                scan.points,
                scan.ego_velocity,
                scan.ego_velocity_cov,
                sel,
                lambda p: self.fe.ego_velocity(p, self._hint),
            )
        return scan

    def close(self) -> None:
        """Stop the worker processes (idempotent)."""
        prefetch, self._prefetch = self._prefetch, None
        if prefetch is not None:
            prefetch.close()


class PointScans:
    """The log's own point scans (real radars, lasers); ego-velocity by the front-end's
    estimator when the points carry Doppler (3D directions when they have elevation). 3D points
    are then cut to a height band for the planar back-end.

    ``use_hint``: without wheels the EKF's prediction is the radar's own past estimate: as a
    hint it would lock the fit onto it (a hand-held TI radar stayed at 0 m/s), so it is not used.
    """

    name = "points"

    def __init__(self, config: FrontendSection, radar_config=None, use_hint: bool = True):
        from radarslam.frontend import RadarConfig, estimate_ego_velocity

        self.cfg = config
        self._estimate = estimate_ego_velocity
        self._v_res = float(radar_config.long.velocity_resolution_mps) if radar_config is not None else 0.315
        # the speed points' FOV: a source without a radar config (a TI bag's points are all
        # "long") has no other mode, so the default radar's long FOV only bounds the selection
        self._speed_fov_deg = float((radar_config or RadarConfig.default()).long.fov_deg)
        self._hint: np.ndarray | None = None
        self.use_hint = bool(use_hint)

    def stream(self, log_obj: Log, limit: int | None, timers: dict[str, float]) -> Generator[Frame, None, None]:
        return _limited(log_obj, limit)

    def set_hint(self, v_radar_mps: np.ndarray | None) -> None:
        self._hint = v_radar_mps

    def close(self) -> None:
        pass

    def __call__(self, frame: Frame) -> Scan:
        pts = frame.points
        if pts is None:
            raise RadarSlamError(f"frame {frame.index}: the frame holds neither points nor cubes")
        pts = pts[np.isfinite(pts["x"]) & np.isfinite(pts["y"])]
        v = cov = None
        if pts.size and np.any(np.isfinite(pts["radial_velocity"])):
            use_z = bool(np.any(np.abs(pts["z"]) > 1e-6))
            hint = None
            if self._hint is not None and self.use_hint:
                hint = np.r_[self._hint, 0.0] if use_z else self._hint

            def fit(p: np.ndarray):
                return self._estimate(p, velocity_resolution_mps=self._v_res, hint=hint, use_z=use_z)

            res = fit(pts)
            pts = pts.copy()
            pts["stationary"] = res.inliers
            if res.accepted:
                sel = speed_points(pts, self.cfg.speed_modes, self._speed_fov_deg, self.cfg.speed_same_range_m)
                v, cov = speed_from_modes(pts, res.velocity_mps, res.cov, sel, fit)
                cov = 0.5 * (cov + cov.T) + np.eye(2) * EGO_VELOCITY_SIGMA_FLOOR_MPS**2
        band = (pts["z"] >= self.cfg.z_min_m) & (pts["z"] <= self.cfg.z_max_m)
        return Scan(pts[band], v, cov)


class AutoScans:
    """``auto``: the DSP front-end when a frame holds cubes, the log's points otherwise, decided
    before the first frame when the log knows (:meth:`radarslam.types.Log.cube_storage`: a native
    log written with --no-cubes or --points has none), else at the first frame."""

    def __init__(self, config: FrontendSection, log_obj: Log):
        self.config, self.log_obj = config, log_obj
        self.chosen: str | None = None
        self._impl: FrontendScans | PointScans | None = None
        self._hint = None

    @property
    def name(self) -> str:
        return self.chosen or "auto"

    def set_hint(self, v_radar_mps: np.ndarray | None) -> None:
        self._hint = v_radar_mps
        if self._impl is not None:
            self._impl.set_hint(v_radar_mps)

    def _choose(self, has_cubes: bool) -> None:
        if has_cubes:
            self.chosen, self._impl = "cubes", FrontendScans(self.config, self.log_obj.radar_config)
        else:
            self.chosen, self._impl = "points", _point_scans(self.config, self.log_obj)
        self._impl.set_hint(self._hint)

    def stream(self, log_obj: Log, limit: int | None, timers: dict[str, float]) -> Generator[Frame, None, None]:
        """The log's frames, with the chosen source's prefetching (see ``FrontendScans.stream``)."""
        storage = cube_storage_of(log_obj)
        if self._impl is None and storage is not None:  # the log says, no frame read
            self._choose(storage.store is not None)
        if self._impl is not None:
            return self._impl.stream(log_obj, limit, timers)
        return self._first_frame_decides(log_obj, limit, timers)

    def _first_frame_decides(
        self, log_obj: Log, limit: int | None, timers: dict[str, float]
    ) -> Generator[Frame, None, None]:
        it = iter(log_obj)
        first = next(it, None)
        if first is None:
            return
        self._choose(first.cubes is not None)
        inner = self._impl.stream(_Chained(first, it, log_obj), limit, timers)
        try:
            yield from inner
        finally:
            self._impl.close()

    def __call__(self, frame: Frame) -> Scan:
        if self._impl is None:
            self._choose(frame.cubes is not None)
        return self._impl(frame)

    def close(self) -> None:
        if self._impl is not None:
            self._impl.close()


class _Chained:
    """A log whose iteration continues an iterator already started (its first frame read)."""

    def __init__(self, first: Frame, rest: Iterator[Frame], log_obj: Log):
        self._first, self._rest, self._log = first, rest, log_obj

    def __getattr__(self, name: str):
        return getattr(self._log, name)

    def __len__(self) -> int:
        return len(self._log)

    def cube_storage(self) -> CubeStorage | None:
        """None: the frames are being read already, cubes and all."""
        return None

    def __iter__(self) -> Iterator[Frame]:
        yield self._first
        yield from self._rest


def make_scan_source(config: FrontendSection, log_obj: Log) -> tuple[str, ScanSource]:
    """(``frontend.source``, the source it names for this log)."""
    source = config.source
    if source == "auto":
        return source, AutoScans(config, log_obj)
    if source == "oracle":
        return source, OracleScans(config, log_obj.radar_config, log_obj.radar_mount)
    if source == "cubes":
        return source, FrontendScans(config, log_obj.radar_config)
    return source, _point_scans(config, log_obj)


def _point_scans(config: FrontendSection, log_obj: Log) -> PointScans:
    """Point scans of a log; the EKF's velocity is a hint only when the log has wheels (else it
    is the radar's own past estimate, which would lock the fit)."""
    return PointScans(config, log_obj.radar_config, use_hint=bool(log_obj.has_wheel_odometry))
