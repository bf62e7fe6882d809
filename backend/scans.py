"""Where a frame's stationary scan comes from: the DSP front-end, the log's points, or the
simulator's labelled scatterers (the ``oracle`` ablation).

Every source returns a :class:`FrameScan`: POINT_DTYPE points in the radar frame (all points,
``stationary`` marking those consistent with the static world) and the radar's ego-velocity.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from radarslam.backend.config import FrontendSection
from radarslam.errors import RadarSlamError
from radarslam.types import LABEL_GHOST, LABEL_MOVER, LABEL_OBJECT, LABEL_STATIC, Frame, empty_points

log = logging.getLogger(__name__)


@dataclass
class FrameScan:
    points: np.ndarray  # POINT_DTYPE, radar frame
    ego_velocity: np.ndarray | None = None  # (2,) m/s, radar frame
    ego_velocity_cov: np.ndarray | None = None  # (2, 2)


class OracleScans:
    """Scans from the simulator's scatterers: one detection per resolution cell (the strongest),
    range and azimuth noise of the radar's resolution, movers marked non-stationary,
    ego-velocity from the true motion plus noise. An ablation without DSP."""

    def __init__(self, config: FrontendSection, radar_config, radar_mount):
        self.cfg = config.oracle
        self.radar_config = radar_config
        self.mount = np.asarray(radar_mount, dtype=float)
        self.rng = np.random.default_rng(self.cfg.seed)
        self._prev: tuple[float, np.ndarray] | None = None

    def _mode(self, name: str):
        return getattr(self.radar_config, name, None) if self.radar_config is not None else None

    def __call__(self, frame: Frame) -> FrameScan:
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
            # one detection per (range, azimuth) resolution cell: the strongest scatterer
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
            pts["mode"] = str(mode)
            pts["stationary"] = s["label"] != LABEL_MOVER
            parts.append(pts)
        points = np.concatenate(parts) if parts else empty_points(0)
        v, cov = self._ego_velocity(frame)
        return FrameScan(points, v, cov)

    def _ego_velocity(self, frame: Frame):
        T = frame.T_world_robot_true
        if T is None:
            return None, None
        T = np.asarray(T, dtype=float)
        prev, self._prev = self._prev, (float(frame.t), T)
        if prev is None or frame.t <= prev[0]:
            return None, None
        dt = frame.t - prev[0]
        dyaw = math.atan2(math.sin(T[2] - prev[1][2]), math.cos(T[2] - prev[1][2]))
        mid = prev[1][2] + 0.5 * dyaw
        c, s = math.cos(mid), math.sin(mid)
        d = (T[:2] - prev[1][:2]) / dt
        v_robot = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        w = dyaw / dt
        lx, ly, myaw = self.mount
        v_lever = v_robot + w * np.array([-ly, lx])
        cm, sm = math.cos(myaw), math.sin(myaw)
        v_radar = np.array([cm * v_lever[0] + sm * v_lever[1], -sm * v_lever[0] + cm * v_lever[1]])
        sig = self.cfg.velocity_sigma_mps
        return v_radar + self.rng.normal(0.0, sig, 2), np.eye(2) * sig**2


class FrontendScans:
    """The DSP front-end on the frame's cubes."""

    def __init__(self, config: FrontendSection, radar_config):
        from radarslam.frontend import DualModeFrontend  # imported here: heavy, and optional

        self.fe = DualModeFrontend(radar_config, config.dsp)
        self._hint: np.ndarray | None = None

    def set_hint(self, v_radar: np.ndarray | None) -> None:
        self._hint = v_radar

    def __call__(self, frame: Frame) -> FrameScan:
        if frame.cubes is None:
            raise RadarSlamError(f"frame {frame.index}: frontend.source 'cubes' but the frame has no cubes")
        # the frame time lets the front-end's mover memory carry labels across frames
        scan = self.fe.process(frame.cubes, hint_velocity_radar_mps=self._hint, t_s=float(frame.t))
        return FrameScan(scan.points, scan.ego_velocity, scan.ego_velocity_cov)


class PointScans:
    """The log's own point scans (real radars, lasers); ego-velocity by the front-end's
    estimator when the points carry Doppler (3D directions when they have elevation). 3D points
    are then cut to a height band for the planar back-end."""

    def __init__(self, config: FrontendSection, radar_config=None):
        from radarslam.frontend import estimate_ego_velocity

        self.cfg = config
        self._estimate = estimate_ego_velocity
        mode = getattr(radar_config, "long", None) if radar_config is not None else None
        self._v_res = float(getattr(mode, "velocity_resolution_mps", 0.315) or 0.315)
        self._hint: np.ndarray | None = None
        self.use_hint = True

    def set_hint(self, v_radar: np.ndarray | None) -> None:
        self._hint = v_radar

    def __call__(self, frame: Frame) -> FrameScan:
        pts = frame.points
        if pts is None:
            raise RadarSlamError(f"frame {frame.index}: the frame holds neither points nor cubes")
        pts = pts[np.isfinite(pts["x"]) & np.isfinite(pts["y"])]
        v = cov = None
        if pts.size and np.any(np.isfinite(pts["radial_velocity"])):
            use_z = bool(np.any(np.abs(pts["z"]) > 1e-6))
            hint = None
            # without wheels the EKF's prediction is the radar's own past estimate: as a hint it
            # would lock the fit onto it (a hand-held TI radar stayed at 0 m/s), so it is not used
            if self._hint is not None and self.use_hint:
                hint = np.r_[self._hint, 0.0] if use_z else self._hint
            res = self._estimate(pts, velocity_resolution_mps=self._v_res, hint=hint, use_z=use_z)
            pts = pts.copy()
            pts["stationary"] = res.inliers
            if res.accepted:
                v = np.asarray(res.velocity_mps, float)[:2]
                cov = np.asarray(res.cov, float)[:2, :2]
                # quantised Doppler can fit exactly (a TI radar at standstill: every point at
                # 0 m/s), giving a zero covariance the EKF rejects: floor it at 2 cm/s
                cov = 0.5 * (cov + cov.T) + np.eye(2) * 0.02**2
        band = (pts["z"] >= self.cfg.z_min_m) & (pts["z"] <= self.cfg.z_max_m)
        return FrameScan(pts[band], v, cov)


class AutoScans:
    """``auto``: the DSP front-end when a frame holds cubes, the log's points otherwise,
    decided at the first frame (a native log written with --no-cubes or --points has none)."""

    def __init__(self, config: FrontendSection, log_obj):
        self.config, self.log_obj = config, log_obj
        self.chosen: str | None = None
        self._impl = None
        self._hint = None

    def set_hint(self, v_radar: np.ndarray | None) -> None:
        self._hint = v_radar
        if self._impl is not None:
            self._impl.set_hint(v_radar)

    def __call__(self, frame: Frame) -> FrameScan:
        if self._impl is None:
            if frame.cubes is not None:
                self.chosen, self._impl = "cubes", FrontendScans(self.config, self.log_obj.radar_config)
            else:
                self.chosen, self._impl = "points", _point_scans(self.config, self.log_obj)
            self._impl.set_hint(self._hint)
        return self._impl(frame)


def make_scan_source(config: FrontendSection, log_obj):
    if config.source == "auto":
        return "auto", AutoScans(config, log_obj)
    source = config.source
    if source == "oracle":
        return source, OracleScans(config, log_obj.radar_config, log_obj.radar_mount)
    if source == "cubes":
        return source, FrontendScans(config, log_obj.radar_config)
    return source, _point_scans(config, log_obj)


def _point_scans(config: FrontendSection, log_obj) -> "PointScans":
    """Point scans of a log; the EKF's velocity is a hint only when the log has wheels (else it
    is the radar's own past estimate, which would lock the fit)."""
    scans = PointScans(config, log_obj.radar_config)
    scans.use_hint = bool(log_obj.has_wheel_odometry)
    return scans
