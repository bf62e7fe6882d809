"""``SlamPipeline(config).run(log)``: front-end -> EKF -> keyframes -> kiss-icp registration ->
GTSAM graph (iSAM2 while streaming, final LM) -> loop closure -> map.

The pipeline holds the stage objects; :meth:`SlamPipeline.run` is the loop. It never loses what
it computed: an error mid-way stops the loop, is recorded in :attr:`SlamResult.error`, and the
result holds everything up to that frame. File output is in :mod:`radarslam.backend.runner`.
"""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from radarslam.backend.config import PipelineConfig
from radarslam.backend.graph import KeyframeGraph
from radarslam.backend.keyframes import Keyframe, KeyframeSelector, between, compose, transform_xy
from radarslam.backend.loop_closure import LoopCloser, LoopClosure, select_closures
from radarslam.backend.mapping import MapPoints, build_map
from radarslam.backend.odometry import wrap_angle
from radarslam.backend.registration import ScanToMapRegistration
from radarslam.backend.scans import make_scan_source
from radarslam.backend.yaw_bias import YawRateBiasFilter
from radarslam.errors import RadarSlamError
from radarslam.progress import progress as progress_bar
from radarslam.types import OdometrySamples, Trajectory2D

log = logging.getLogger(__name__)


@dataclass
class SlamResult:
    """Everything a run computed. Trajectories are T_world_robot at frame (or keyframe) times."""

    source: str
    frontend_source: str
    frame_t: np.ndarray
    ekf: Trajectory2D | None
    slam: Trajectory2D | None
    odometry: Trajectory2D | None
    kiss_icp: Trajectory2D | None
    keyframes: list[Keyframe]
    keyframe_poses: np.ndarray  # (K, 3) optimised
    graph: KeyframeGraph | None
    loops: list[LoopClosure]
    map: MapPoints | None
    counts: dict[str, int]
    stage_seconds: dict[str, float]
    graph_info: dict = field(default_factory=dict)
    ekf_stats: dict = field(default_factory=dict)
    ground_truth: Trajectory2D | None = None
    floorplan: object = None
    error: str | None = None


class KissIcpPeer:
    """kiss-icp's own KissICP pipeline (its preprocessing, double voxelisation and
    constant-velocity guess) on the same keyframe scans: the radar-only peer."""

    def __init__(self, config: PipelineConfig, start_pose: np.ndarray):
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        r = config.registration
        kcfg = KISSConfig(
            data={"max_range": r.max_range_m, "min_range": 0.0, "deskew": False},
            mapping={"voxel_size": r.voxel_size_m, "max_points_per_voxel": r.max_points_per_voxel},
            registration={"max_num_threads": 1},
            adaptive_threshold={"initial_threshold": r.initial_threshold_m, "min_motion_th": r.min_motion_m},
        )
        self.icp = KissICP(kcfg)
        self.start = np.asarray(start_pose, float)
        self.poses: list[np.ndarray] = []

    def add(self, xy: np.ndarray) -> None:
        pts = np.zeros((len(xy), 3))
        pts[:, :2] = xy
        if len(pts):
            self.icp.register_frame(pts, np.zeros(len(pts)))
        T = self.icp.last_pose
        self.poses.append(compose(self.start, np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])))


class SlamPipeline:
    """The full chain. ``run(log)`` may be called once per pipeline object."""

    def __init__(self, config: PipelineConfig | None = None):
        self.config = config or PipelineConfig()

    # -------------------------------------------------------------------------------------
    def run(self, log_obj, progress: bool = True, max_frames: int | None = None) -> SlamResult:
        from radarslam.backend.ekf import OdometryEKF

        cfg = self.config
        timers: dict[str, float] = defaultdict(float)
        counts: dict[str, int] = defaultdict(int)
        source_name, scan_source = make_scan_source(cfg.frontend, log_obj)
        mount = np.asarray(log_obj.radar_mount, dtype=float)
        gt = log_obj.ground_truth
        start_pose = gt.xyyaw[0].copy() if gt is not None and len(gt) else np.zeros(3)

        selector = KeyframeSelector(cfg.keyframes)
        registration = ScanToMapRegistration(cfg.registration)
        graph = KeyframeGraph(cfg.graph)
        closer = LoopCloser(cfg.loop_closure, cfg.registration)
        yaw_bias = (
            YawRateBiasFilter(
                math.radians(cfg.graph.yaw_bias_prior_degps),
                math.radians(cfg.graph.yaw_bias_random_walk_degps_per_sqrt_s),
                cfg.graph.yaw_bias_gate_sigmas,
            )
            if cfg.graph.yaw_bias
            else None
        )
        peer = KissIcpPeer(cfg, start_pose) if cfg.kiss_icp_peer else None

        ekf = None
        frame_t: list[float] = []
        ekf_poses: list[np.ndarray] = []
        frame_kf: list[int] = []  # keyframe index that holds each frame
        odo_t, odo_v, odo_w = [], [], []
        keyframes: list[Keyframe] = []
        scans: list[np.ndarray] = []  # down-sampled keyframe scans, robot frame
        modes: list[np.ndarray] = []
        times: list[float] = []
        est = np.zeros((0, 3))  # cached graph estimate for candidate gating
        T_reg_prev = None
        reg_accepted: dict[int, np.ndarray] = {}  # keyframe -> its accepted scan-to-map pose
        loops: list[LoopClosure] = []
        deferred: list[LoopClosure] = []
        cooldown = 0
        error: str | None = None
        last_good = (0, 0.0)
        n_total = len(log_obj) if max_frames is None else min(len(log_obj), max_frames)

        def make_keyframe(frame_index: int, t: float, T_ekf: np.ndarray) -> None:
            nonlocal est, T_reg_prev, cooldown
            k = len(keyframes)
            kf = selector.close(k, frame_index, t, T_ekf)
            keyframes.append(kf)
            src = registration.prepare(kf.xy_robot)
            # keep the mode of the first point in each voxel for the map: nearest raw point
            scans.append(src)
            modes.append(_nearest_modes(kf.xy_robot, kf.mode, src))
            times.append(t)
            if peer is not None:
                t0 = time.perf_counter()
                peer.add(kf.xy_robot)
                timers["kiss_icp_peer"] += time.perf_counter() - t0
            delta, cov = ekf.increment_since_keyframe()
            ekf.mark_keyframe()
            t0 = time.perf_counter()
            if k == 0:
                graph.add_pose(0, T_ekf, prior_sigmas=np.asarray(cfg.graph.prior_sigmas))
                guess_reg = T_ekf.copy()
                delta_reg = None
                reg_accepted[0] = T_ekf.copy()  # the map's frame starts at the first keyframe
            else:
                cov = cfg.graph.odometry_cov_scale * cov + np.diag(cfg.graph.odometry_cov_floor)
                graph.add_pose(k, compose(graph.latest(k - 1), delta))
                dt_kf = times[k] - times[k - 1]
                delta_raw, cov_raw = delta, cov
                if yaw_bias is not None:
                    delta, cov = yaw_bias.correct(delta, cov, dt_kf)
                if not graph.add_between("odometry", k - 1, k, delta, cov):
                    counts["invalid_odometry_factors"] += 1
                guess_reg = compose(T_reg_prev, delta)
                delta_reg = None
            timers["graph"] += time.perf_counter() - t0

            # ---- registration against the local map
            t0 = time.perf_counter()
            T_reg = guess_reg
            if k > 0:
                if len(src) < cfg.keyframes.min_points:
                    counts["keyframes_too_few_points"] += 1
                elif registration.empty():
                    counts["registration_empty_map"] += 1
                else:
                    res = registration.register(src, guess_reg)
                    counts["registrations"] += 1
                    reason = _reject_reason(res, cfg, delta, cov, T_reg_prev)
                    if reason is None:
                        T_reg = res.pose
                        reg_cov = cfg.graph.registration_cov_scale * res.cov
                        step = between(T_reg_prev, res.pose)
                        if yaw_bias is not None:
                            yaw_bias.update(delta_raw[2], step[2], cov_raw[2, 2] + reg_cov[2, 2], dt_kf)
                        anchor = _registration_anchor(
                            k,
                            reg_accepted,
                            cfg.graph.registration_anchor_keyframes,
                            res.pose,
                            math.radians(cfg.graph.registration_anchor_max_rotation_deg),
                        )
                        if anchor is None:
                            delta_reg = (k - 1, step, reg_cov)
                        else:
                            delta_reg = (anchor, between(reg_accepted[anchor], res.pose), reg_cov)
                        reg_accepted[k] = np.asarray(res.pose, dtype=float).copy()
                        counts["registrations_accepted"] += 1
                    else:
                        counts[f"registrations_rejected_{reason}"] += 1
                        counts["registrations_rejected"] += 1
            registration.add(src, T_reg)
            T_reg_prev = T_reg
            timers["registration"] += time.perf_counter() - t0

            t0 = time.perf_counter()
            if delta_reg is not None and not graph.add_between("registration", delta_reg[0], k, *delta_reg[1:]):
                counts["invalid_registration_factors"] += 1
            graph.update()
            timers["graph"] += time.perf_counter() - t0

            # ---- loop closure
            if cfg.loop_closure.enabled:
                t0 = time.perf_counter()
                if k % cfg.loop_closure.refresh_keyframes == 0 or len(est) < k:
                    est = graph.poses()
                else:
                    est = np.vstack([est[:k], graph.latest(k)[None]])
                closer.add_keyframe(k, scans, est)
                found = False
                if cooldown > 0:
                    cooldown -= 1
                elif len(src) >= cfg.keyframes.min_points:
                    tarr = np.asarray(times)
                    verified = []
                    for i, how, guess in closer.candidates(k, tarr, est):
                        lc = closer.verify(i, k, guess, scans, est, how, chain_cov=graph.relative_cov_bound(i, k))
                        if lc is not None:
                            verified.append(lc)
                    for lc in select_closures([v for v in verified if not v.deferred], cfg.loop_closure.select):
                        if graph.add_between("loop", lc.i, lc.j, lc.delta, lc.cov, robust=True):
                            loops.append(lc)
                            found = True
                            cooldown = cfg.loop_closure.cooldown_keyframes
                    if not found:
                        deferred.extend(select_closures([v for v in verified if v.deferred], cfg.loop_closure.select))
                timers["loop_closure"] += time.perf_counter() - t0
                if found:
                    t0 = time.perf_counter()
                    graph.update(extra_iterations=2)
                    est = graph.poses()
                    timers["graph"] += time.perf_counter() - t0

        # the scan source may compute its front-end ahead in worker processes
        iterator = scan_source.stream(log_obj, n_total, timers)
        bar = progress_bar(total=n_total, desc=f"SLAM {source_name}", unit="frame", enabled=progress)
        try:
            for n, frame in enumerate(iterator):
                if max_frames is not None and n >= max_frames:
                    break
                t0 = time.perf_counter()
                if ekf is None:
                    t_start = [float(frame.t)] + [
                        float(np.min(s.t)) for s in (frame.odometry, frame.imu) if s is not None and len(s)
                    ]
                    ekf = OdometryEKF(
                        _ekf_config_for(cfg.ekf, frame, log_obj), tuple(mount), start_pose, start_time_s=min(t_start)
                    )
                ekf.process_frame_inputs(frame.odometry, frame.imu, float(frame.t))
                if frame.odometry is not None and len(frame.odometry):
                    odo_t.append(np.asarray(frame.odometry.t, float))
                    odo_v.append(np.asarray(frame.odometry.v_mps, float))
                    odo_w.append(np.asarray(frame.odometry.w_radps, float))
                timers["ekf"] += time.perf_counter() - t0

                t0 = time.perf_counter()
                scan_source.set_hint(_radar_velocity(ekf.speed_mps, ekf.yaw_rate_radps, mount))
                fs = scan_source(frame)
                timers["frontend"] += time.perf_counter() - t0

                t0 = time.perf_counter()
                v, vcov = fs.ego_velocity, fs.ego_velocity_cov
                if v is not None and (not np.all(np.isfinite(v)) or vcov is None or not np.all(np.isfinite(vcov))):
                    counts["invalid_ego_velocity"] += 1
                    v = None
                ekf.update_radar_velocity(float(frame.t), v, vcov if v is not None else None)
                T_ekf = ekf.pose
                timers["ekf"] += time.perf_counter() - t0
                if not np.all(np.isfinite(T_ekf)) or not np.all(np.isfinite(ekf.pose_cov)):
                    raise RadarSlamError(f"{log_obj.path}, frame {frame.index}: EKF pose or covariance is not finite")

                t0 = time.perf_counter()
                pts = fs.points
                ok = (
                    pts["stationary"]
                    & np.isfinite(pts["x"])
                    & np.isfinite(pts["y"])
                    & (pts["range"] >= cfg.frontend.min_range_m)
                )
                counts["points_nonstationary"] += int((~pts["stationary"]).sum())
                pts = pts[ok]
                if len(pts) == 0:
                    counts["empty_scans"] += 1
                xy_robot = transform_xy(mount, np.column_stack([pts["x"], pts["y"]])) if len(pts) else np.zeros((0, 2))
                selector.add_frame(frame.index, T_ekf, xy_robot, pts["mode"])
                frame_t.append(float(frame.t))
                ekf_poses.append(T_ekf)
                frame_kf.append(len(keyframes))
                counts["frames"] += 1
                last_good = (frame.index, float(frame.t))
                timers["keyframes"] += time.perf_counter() - t0
                if selector.due(float(frame.t), T_ekf):
                    make_keyframe(frame.index, float(frame.t), T_ekf)
                bar.update(1)
            if selector.pending and ekf is not None:
                make_keyframe(frame.index, float(frame.t), ekf.pose)
        except (RadarSlamError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as exc:
            # keep everything computed so far; the runner writes it with the error
            error = f"{type(exc).__name__}: {exc}"
            log.error("run stopped: %s", error)
            if selector.pending and ekf_poses:
                # the frames accumulated so far still become a keyframe
                try:
                    make_keyframe(last_good[0], last_good[1], ekf_poses[-1])
                except (RadarSlamError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as exc2:
                    log.error("could not close the last keyframe: %s", exc2)
            frame_kf = [min(k, len(keyframes) - 1) for k in frame_kf]
        finally:
            bar.close()
            iterator.close()  # stops the front-end's workers, also on an error or Ctrl-C
            scan_source.close()

        # ---- final batch optimisation and map
        kf_poses = np.zeros((0, 3))
        graph_info: dict = {}
        # closures the online drift gate held back: the final batch's loop-free gate and GNC
        # judge them with the others (the online gate trusts a graph that an earlier, slightly
        # wrong closure may have made confident)
        for lc in deferred:
            if graph.add_between("loop", lc.i, lc.j, lc.delta, lc.cov, robust=True):
                loops.append(lc)
        if len(graph):
            t0 = time.perf_counter()
            try:
                kf_poses, graph_info = graph.optimize_batch()
                graph_info["isam2_restarts"] = graph.n_isam_restarts
                if yaw_bias is not None:
                    graph_info.update(
                        yaw_bias_degps=math.degrees(yaw_bias.bias_radps),
                        yaw_bias_sigma_degps=math.degrees(yaw_bias.sigma_radps),
                        yaw_bias_updates=yaw_bias.n_updates,
                        yaw_bias_gated=yaw_bias.n_gated,
                    )
            except RuntimeError as exc:  # gtsam raises RuntimeError (e.g. indeterminant system)
                error = error or f"final optimisation failed: {exc}"
                kf_poses = graph.poses()
            timers["graph"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        mp = build_map(scans, modes, kf_poses, cfg.map) if len(kf_poses) else None
        timers["map"] += time.perf_counter() - t0

        ft = np.asarray(frame_t)
        ekf_arr = np.asarray(ekf_poses).reshape(-1, 3)
        ekf_traj = Trajectory2D(ft, ekf_arr[:, 0], ekf_arr[:, 1], ekf_arr[:, 2]) if len(ft) else None
        slam_traj = None
        if len(kf_poses) and len(ft) and frame_kf and min(frame_kf) >= 0:
            out = np.zeros((len(ft), 3))
            for n, k in enumerate(frame_kf):
                k = min(k, len(kf_poses) - 1)
                out[n] = compose(kf_poses[k], between(keyframes[k].T_world_robot_ekf, ekf_arr[n]))
            out[:, 2] = wrap_angle(out[:, 2])
            slam_traj = Trajectory2D(ft, out[:, 0], out[:, 1], out[:, 2])
        odo_traj = None
        if odo_t and len(ft):
            from radarslam.backend.odometry import integrate_wheel_odometry

            samples = OdometrySamples(np.concatenate(odo_t), np.concatenate(odo_v), np.concatenate(odo_w))
            try:
                odo_traj = integrate_wheel_odometry(samples, start_pose, ft)
            except RadarSlamError as exc:
                error = error or f"wheel odometry: {exc}"
        kiss_traj = None
        if peer is not None and peer.poses:
            kp = np.asarray(peer.poses)
            kt = np.asarray(times[: len(kp)])
            kiss_traj = Trajectory2D(kt, kp[:, 0], kp[:, 1], kp[:, 2])

        counts["keyframes"] = len(keyframes)
        counts["loop_candidates"] = closer.n_candidates
        counts["loop_closures"] = len(loops)
        counts["loop_deferred"] = len(deferred)  # handed to the final batch
        counts["loop_rejected"] = closer.n_rejected
        counts["loop_ambiguous"] = closer.n_ambiguous
        counts["invalid_factors"] = graph.n_invalid
        return SlamResult(
            source=str(getattr(log_obj, "path", "")),
            frontend_source=scan_source.name,
            frame_t=ft,
            ekf=ekf_traj,
            slam=slam_traj,
            odometry=odo_traj,
            kiss_icp=kiss_traj,
            keyframes=keyframes,
            keyframe_poses=kf_poses,
            graph=graph,
            loops=loops,
            map=mp,
            counts=dict(counts),
            stage_seconds=dict(timers),
            graph_info=graph_info,
            ekf_stats=dict(ekf.stats) if ekf is not None else {},
            ground_truth=gt,
            floorplan=getattr(log_obj, "floorplan", None),
            error=error,
        )


def _registration_anchor(
    k: int, accepted: dict[int, np.ndarray], lag: int, pose: np.ndarray, max_rotation_rad: float
) -> int | None:
    """The earlier keyframe a registration factor of keyframe k starts from: the accepted
    registration ``lag`` keyframes back (or the nearest accepted one between lag and 2 lag
    back). Scan-to-map poses share the map frame, so between(T_a, T_k) holds; its error is
    the two alignments' jitter, not the sum of the lag's consecutive jitters, and consecutive
    factors' errors (jitter_k - jitter_k-1) are anti-correlated, which a graph of independent
    factors would add up as a random walk. None: the consecutive factor from the previous
    keyframe's pose (``lag`` 1, no accepted registration far enough back, or the anchor's
    heading more than ``max_rotation_rad`` away: in a turn the two views share little map)."""
    if lag <= 1:
        return None
    for a in range(k - lag, max(k - 2 * lag, -1), -1):
        if a in accepted:
            return a if abs(float(wrap_angle(accepted[a][2] - pose[2]))) <= max_rotation_rad else None
    return None


def _reject_reason(res, cfg: PipelineConfig, delta_ekf, cov_ekf, T_reg_prev) -> str | None:
    """None when the registration is accepted, else the reason (counted in the summary)."""
    c = cfg.registration
    if not res.converged or not np.all(np.isfinite(res.pose)) or not np.all(np.isfinite(res.cov)):
        return "not_converged"
    if res.n_inliers < c.min_inliers:
        return "overlap"
    if res.fitness < c.min_fitness:
        return "fitness"
    d = between(delta_ekf, between(T_reg_prev, res.pose))
    d[2] = float(wrap_angle(d[2]))
    S = cov_ekf + res.cov
    try:
        d2 = float(d @ np.linalg.solve(S, d))
    except np.linalg.LinAlgError:
        return "not_converged"
    if d2 > c.gate_chi2:
        return "ekf_gate"
    return None


def _radar_velocity(v_mps: float, w_radps: float, mount: np.ndarray) -> np.ndarray:
    lx, ly, myaw = mount
    v = np.array([v_mps - w_radps * ly, w_radps * lx])
    c, s = math.cos(myaw), math.sin(myaw)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])


def _nearest_modes(xy: np.ndarray, mode: np.ndarray, src: np.ndarray) -> np.ndarray:
    if len(src) == 0:
        return np.zeros(0, dtype="U5")
    from scipy.spatial import cKDTree

    _, idx = cKDTree(xy).query(src, k=1)
    return np.asarray(mode)[idx]


def _ekf_config_for(ekf_cfg, first_frame, log_obj):
    """The EKF config for this log: with no Doppler (no cubes and no finite radial velocity in
    the first frame's points) and no gyro, nothing observes the wheel scale, so it is pinned at 1
    (``ekf.pin_scale_without_aiding``); otherwise the config as given."""
    if not ekf_cfg.pin_scale_without_aiding or log_obj.has_imu or first_frame.cubes is not None:
        return ekf_cfg
    pts = first_frame.points
    if pts is None or (len(pts) and np.isfinite(pts["radial_velocity"]).any()):
        return ekf_cfg  # no points: the oracle scan source, which carries an ego-velocity
    log.info("no Doppler and no gyro in this log: wheel scale pinned at 1 (ekf.pin_scale_without_aiding)")
    return ekf_cfg.model_copy(update={"init_scale_sigma": 1e-6, "scale_rw_sigma": 0.0})
