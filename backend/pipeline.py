"""``SlamPipeline(config).run(log)``: front-end -> EKF -> keyframes -> kiss-icp registration ->
GTSAM graph (iSAM2 while streaming, final LM) -> loop closure -> map.

The pipeline holds the stage objects; :meth:`SlamPipeline.run` is the loop. It never loses what
it computed: an error mid-way stops the loop, is recorded in :attr:`SlamResult.error`, and the
result holds everything up to that frame. File output is in :mod:`radarslam.backend.runner`.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from radarslam.backend.config import PipelineConfig, for_sensor
from radarslam.backend.front_half import STOPPING, FrontHalf, FrontStep, FrontWorker, start_pose_of
from radarslam.backend.ghosts import GhostContext
from radarslam.backend.graph import KeyframeGraph, exc_line
from radarslam.backend.keyframe_backend import KeyframeBackend, KeyframeOutcome
from radarslam.backend.keyframes import Keyframe
from radarslam.backend.loop_closure import LoopClosure
from radarslam.backend.mapping import MapPoints, build_map
from radarslam.backend.occupancy import beam_models
from radarslam.backend.peer import PeerSettings, start_peer
from radarslam.backend.refine import refine_keyframe_poses
from radarslam.backend.scan_filter import ScanSensor
from radarslam.backend.scans import make_scan_source
from radarslam.errors import RadarSlamError
from radarslam.geometry import between, blend_poses, compose, wrap_angle
from radarslam.progress import progress as progress_bar
from radarslam.types import Frame, OdometrySamples, Trajectory2D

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
    #: the back-end's sub-steps: {name: {calls, seconds, ms_per_call}} (registration.*, loop.*)
    call_profile: dict = field(default_factory=dict)
    graph_info: dict = field(default_factory=dict)
    ekf_stats: dict = field(default_factory=dict)
    ground_truth: Trajectory2D | None = None
    floorplan: object = None
    error: str | None = None
    radar_mount: tuple[float, float, float] = (0.0, 0.0, 0.0)  # T_robot_radar of the log
    radar_config: object = None  # the log's RadarConfig, None for point-only sources
    #: what made the scans, "radar" or "laser" (the log's)
    sensor: str = "radar"
    #: what the keyframe back-end was given and decided, per keyframe
    outcomes: list[KeyframeOutcome] = field(default_factory=list)


class SlamPipeline:
    """The full chain. ``run(log)`` may be called once per pipeline object."""

    def __init__(self, config: PipelineConfig | None = None):
        self.config = config or PipelineConfig()

    def run(
        self, log_obj, progress: bool = True, max_frames: int | None = None, front_worker: FrontWorker | None = None
    ) -> SlamResult:
        """Frames -> odometry, scans, keyframes -> the keyframe back-end -> trajectories and map.

        ``front_worker``: a :class:`~radarslam.backend.front_half.FrontWorker` sent this run's
        job; when its resolved config and frame count are this run's, the front half's steps
        come from it (see :mod:`radarslam.backend.front_half`), else the run reads the log here.
        """
        run = _Run(for_sensor(self.config, log_obj.sensor), log_obj)
        n_total = len(log_obj) if max_frames is None else min(len(log_obj), max_frames)
        bar = progress_bar(total=n_total, desc=f"SLAM {run.source_name}", unit="frame", enabled=progress)
        ahead = _checked(front_worker, run.cfg, n_total)
        try:
            if ahead is not None:
                self._stream_ahead(run, ahead, bar)
            else:
                self._stream(run, run.frames(n_total), bar, max_frames)
            return run.result()
        finally:
            run.close_peer()  # at once on Ctrl-C or an error; a finished peer is already reaped

    @staticmethod
    def _stream(run: "_Run", iterator, bar, max_frames: int | None) -> None:
        """Every frame through the run's stages; a stopping fault ends the stream, the run keeps
        what it has computed."""
        frame = None
        try:
            for n, frame in enumerate(iterator):
                if max_frames is not None and n >= max_frames:
                    break
                run.add_frame(frame)
                bar.update(1)
            run.close_last_keyframe(frame)
        except STOPPING as exc:
            run.stop(exc)
        finally:
            bar.close()
            iterator.close()  # stops the front-end's workers, also on an error or Ctrl-C
            run.scan_source.close()

    @staticmethod
    def _stream_ahead(run: "_Run", worker: FrontWorker, bar) -> None:
        """The worker's front-half steps through the back-end; a stopping fault (here, or the
        one that stopped the worker) ends the stream, the run keeps what it has computed."""
        try:
            for step in worker.steps():
                if step.error is not None:
                    run.stopped_ahead(step)
                else:
                    run.take(step)
                bar.update(len(step.frame_t))
        except STOPPING as exc:
            run.stop(exc)
        finally:
            bar.close()
            worker.close()  # it has sent everything, or the run stopped
            run.scan_source.close()


def _checked(worker: FrontWorker | None, cfg: PipelineConfig, n_total: int) -> FrontWorker | None:
    """``worker`` when it runs this run's front half (its config and frame count are the run's),
    else None (and the worker stopped)."""
    if worker is None:
        return None
    hello = worker.hello()
    if hello is not None and hello.error is None and hello.n_total == n_total:
        if hello.config_json == cfg.model_dump_json():
            return worker
    reason = "no job sent" if hello is None else hello.error or "a different config or frame count"
    log.warning("front-half worker not used (%s): the front half runs in this process", reason)
    worker.close()
    return None


class _Run:
    """One run's stages and what it has computed so far (the steps of :meth:`SlamPipeline.run`)."""

    def __init__(self, cfg: PipelineConfig, log_obj):
        self.cfg, self.log_obj = cfg, log_obj
        self.timers: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)
        self.source_name, self.scan_source = make_scan_source(cfg.frontend, log_obj)
        self.mount = np.asarray(log_obj.radar_mount, dtype=float)
        self.start_pose = start_pose_of(log_obj)
        self.front = FrontHalf(cfg, log_obj, self.scan_source, self.start_pose)
        sensor = self._scan_sensor() if cfg.scan_filter.enabled else None
        self.backend = KeyframeBackend(cfg, self.counts, self.timers, sensor=sensor)
        self.peer = None
        if cfg.kiss_icp_peer:
            self.peer = start_peer(PeerSettings.of(cfg, self.start_pose), cfg.kiss_icp_peer_worker)
        self.frame_t: list[float] = []
        self.ekf_poses: list[np.ndarray] = []
        self.frame_kf: list[int] = []  # keyframe index that holds each frame
        self.wheel: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (t, v, w) of each frame
        self.keyframes: list[Keyframe] = []
        self.error: str | None = None
        self.last_good = (0, 0.0)
        # the front-half worker's EKF stats and scan source name (None: this process's)
        self.ekf_stats: dict | None = None
        self.scan_source_name: str | None = None

    def frames(self, n_total: int):
        """The frames (a generator); the scan source may compute its front-end ahead in workers."""
        return self.scan_source.stream(self.log_obj, n_total, self.timers)

    # ---- the steps of one frame ------------------------------------------------------------
    def add_frame(self, frame: Frame) -> None:
        """The frame through the front half (EKF, scan, keyframe buffer); a keyframe, when it
        closed one, to the back-end."""
        step = self.front.add_frame(frame)
        self.take(step if step is not None else self.front.take())

    def take(self, step: FrontStep) -> None:
        """The front half's records of a step into the run's, and its keyframe to the back-end."""
        self.frame_t += step.frame_t
        self.ekf_poses += step.ekf_poses
        self.frame_kf += step.frame_kf
        self.wheel += step.wheel
        for name, n in step.counts.items():
            self.counts[name] += n
        for name, s in step.timers.items():
            self.timers[name] += s
        self.last_good = step.last_good
        if step.ekf_stats is not None:
            self.ekf_stats = step.ekf_stats
        if step.source_name is not None:
            self.scan_source_name = step.source_name
        if step.keyframe is not None:
            self._add_keyframe(step.keyframe, step.increment)

    def _add_keyframe(self, kf: Keyframe, increment) -> None:
        """A keyframe and the EKF increment since the last one to the peer and the back-end."""
        self.keyframes.append(kf)
        if self.peer is not None:
            t0 = time.perf_counter()
            self.peer.add(kf.xy_robot)
            self.timers["kiss_icp_peer"] += time.perf_counter() - t0
        self.backend.add_keyframe(kf, increment)

    def close_last_keyframe(self, frame: Frame | None) -> None:
        """After the last frame (or the first frame past ``max_frames``), the buffered frames."""
        step = self.front.close_last(frame)
        if step is not None:
            self.take(step)

    def stop(self, exc: BaseException) -> None:
        """Record the error; the frames accumulated so far still become a keyframe."""
        self._record_stop(f"{type(exc).__name__}: {exc}")
        self._take_after_stop(self.front.close_pending)

    def stopped_ahead(self, step: FrontStep) -> None:
        """A step of the front-half worker after the error that stopped it (its pending frames'
        keyframe, or the final step): what :meth:`stop` does in this process."""
        if self.error is None:
            self._record_stop(step.error)
        self._take_after_stop(lambda: step)

    def _record_stop(self, error: str) -> None:
        self.error = error
        log.error("run stopped: %s", self.error)

    def _take_after_stop(self, last_step) -> None:
        """After the error: the step ``last_step()`` makes (the pending frames' keyframe; None:
        nothing pending) into the run, a fault there only logged; every frame then points at a
        keyframe that exists."""
        try:
            step = last_step()
            if step is not None:
                self.take(step)
        except STOPPING as exc2:
            log.error("could not close the last keyframe: %s", exc2)
        self.frame_kf = [min(k, len(self.keyframes) - 1) for k in self.frame_kf]

    # ---- the end ---------------------------------------------------------------------------
    def result(self) -> SlamResult:
        """The final batch, the map and the trajectories."""
        kf_poses, graph_info = self._final_poses()
        kf_poses = self._refined_poses(kf_poses, graph_info)
        t0 = time.perf_counter()
        b = self.backend
        mp = build_map(b.scans, b.modes, kf_poses, self.cfg.map, self._ghost_context()) if len(kf_poses) else None
        self.timers["map"] += time.perf_counter() - t0
        ft = np.asarray(self.frame_t)
        ekf_arr = np.asarray(self.ekf_poses).reshape(-1, 3)
        ekf_traj = Trajectory2D(ft, ekf_arr[:, 0], ekf_arr[:, 1], ekf_arr[:, 2]) if len(ft) else None
        self.counts["keyframes"] = len(self.keyframes)
        self.counts.update(b.summary_counts())
        return SlamResult(
            source=str(self.log_obj.path),
            frontend_source=self.scan_source_name or self.scan_source.name,
            frame_t=ft,
            ekf=ekf_traj,
            slam=self._slam_trajectory(ft, ekf_arr, kf_poses),
            odometry=self._wheel_trajectory(ft),
            kiss_icp=self._peer_trajectory(),
            keyframes=self.keyframes,
            keyframe_poses=kf_poses,
            graph=b.graph,
            loops=b.loops,
            map=mp,
            counts=dict(self.counts),
            stage_seconds=dict(self.timers),
            call_profile=b.call_profile(),
            graph_info=graph_info,
            ekf_stats=self.ekf_stats if self.ekf_stats is not None else self.front.ekf_stats(),
            ground_truth=self.log_obj.ground_truth,
            floorplan=self.log_obj.floorplan,
            error=self.error,
            radar_mount=tuple(float(v) for v in self.mount),
            radar_config=self.log_obj.radar_config,
            outcomes=b.outcomes,
            sensor=self.log_obj.sensor,
        )

    def _scan_sensor(self) -> ScanSensor:
        """The mount and beams that free space is carved with, by the registration's scan filter
        and the map stage's ghost removal (the log's radar config, the occupancy beam model)."""
        beams = beam_models(self.log_obj.radar_config, self.cfg.occupancy)
        return ScanSensor(tuple(float(v) for v in self.mount), beams)

    def _ghost_context(self) -> GhostContext:
        sensor = self._scan_sensor()
        return GhostContext(sensor.radar_mount, sensor.beams, self.cfg.occupancy, self.cfg.ghosts)

    def _final_poses(self) -> tuple[np.ndarray, dict]:
        try:
            return self.backend.finish()
        except RuntimeError as exc:  # gtsam raises RuntimeError (e.g. indeterminant system)
            self.error = self.error or f"final optimisation failed: {exc}"
            return self.backend.current_poses(), {}

    def _refined_poses(self, kf_poses: np.ndarray, graph_info: dict) -> np.ndarray:
        """The map refinement of the batch's keyframe poses (``refine.enabled``), its own stage
        ("refine"); its counts go to the graph info. A failed solve keeps the batch's poses."""
        if not self.cfg.refine.enabled or not len(kf_poses):
            return kf_poses
        t0 = time.perf_counter()
        b = self.backend
        odometry = [e for e in b.graph.edges if e.kind == "odometry"]
        try:
            poses, graph_info["refine"] = refine_keyframe_poses(
                kf_poses, b.scans, odometry, self.cfg.registration, self.cfg.refine, b.profile
            )
        except RuntimeError as exc:  # gtsam's indeterminant system
            graph_info["refine"] = {"error": exc_line(exc)}
            poses = kf_poses
        self.timers["refine"] += time.perf_counter() - t0
        return poses

    def _slam_trajectory(self, ft: np.ndarray, ekf_arr: np.ndarray, kf_poses: np.ndarray) -> Trajectory2D | None:
        """Every frame, interpolated along the optimised keyframes: a frame between keyframes
        k-1 and k (the one its points went to) is placed by the EKF motion from each of the
        two, and the two placements are blended by its time between them, so the trajectory
        is continuous at keyframes however sparse they are."""
        if not (len(kf_poses) and len(ft) and self.frame_kf and min(self.frame_kf) >= 0):
            return None
        out = np.zeros((len(ft), 3))
        for n, k in enumerate(self.frame_kf):
            k = min(k, len(kf_poses) - 1)
            kf = self.keyframes[k]
            after = compose(kf_poses[k], between(kf.T_world_robot_ekf, ekf_arr[n]))
            if k == 0 or ft[n] >= kf.t:
                out[n] = after
                continue
            prev = self.keyframes[k - 1]
            before = compose(kf_poses[k - 1], between(prev.T_world_robot_ekf, ekf_arr[n]))
            s = (ft[n] - prev.t) / max(kf.t - prev.t, 1e-9)
            out[n] = blend_poses(before, after, float(np.clip(s, 0.0, 1.0)))
        out[:, 2] = wrap_angle(out[:, 2])
        return Trajectory2D(ft, out[:, 0], out[:, 1], out[:, 2])

    def _wheel_trajectory(self, ft: np.ndarray) -> Trajectory2D | None:
        """The wheels alone, dead-reckoned to the frame times."""
        if not (self.wheel and len(ft)):
            return None
        from radarslam.backend.odometry import integrate_wheel_odometry

        samples = OdometrySamples(*(np.concatenate(a) for a in zip(*self.wheel)))
        try:
            ekf = self.cfg.ekf
            return integrate_wheel_odometry(
                samples, self.start_pose, ft, lead_fraction=ekf.sample_lead_fraction, lead_max_gap_s=ekf.hold_timeout_s
            )
        except RadarSlamError as exc:
            self.error = self.error or f"wheel odometry: {exc}"
            return None

    def close_peer(self) -> None:
        if self.peer is not None:
            self.peer.close()

    def _peer_trajectory(self) -> Trajectory2D | None:
        """kiss-icp's poses at the keyframe times (the peer's worker is done by now: it has
        kept up with the keyframes while the final batch and the map ran here)."""
        if self.peer is None:
            return None
        t0 = time.perf_counter()
        poses = self.peer.finish()
        self.timers["kiss_icp_peer"] += time.perf_counter() - t0
        if self.peer.in_worker:  # its CPU seconds there, beside this run's (inline: the timer's)
            self.timers["kiss_icp_peer_worker"] = self.peer.seconds
        if not poses:
            return None
        kp = np.asarray(poses)
        kt = np.asarray(self.backend.times[: len(kp)])
        return Trajectory2D(kt, kp[:, 0], kp[:, 1], kp[:, 2])
