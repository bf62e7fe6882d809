"""The front half of a run: the log's frames -> EKF -> the scan's points -> keyframes, which
depend on nothing the back-end computes (the EKF never reads the graph).

:class:`FrontHalf` is that half's state and steps; :class:`~radarslam.backend.pipeline.SlamPipeline`
runs it in its own process (inline) or takes its output from a :class:`FrontWorker`, a worker
process (:mod:`radarslam.workers`) that opens the same log, runs the same steps ahead of the
back-end on the second core and sends a :class:`FrontStep` at each keyframe. Either way the
back-end gets the same keyframes and EKF increments, and the run the same per-frame records.
The worker runs on laser logs only (``front_worker``, :func:`runs_ahead`): there the EKF,
reading and keyframe selection are ~10 % of a run's CPU; a radar log's front-end has workers
of its own and feeds the EKF a hint from each frame.

The worker is started before the run imports its back-end (:func:`start_front_worker`, by the
CLI), imports its own modules meanwhile, and waits for its :class:`FrontJob`.
"""

from __future__ import annotations

import logging
import os
import pickle
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from radarslam.errors import RadarSlamError
from radarslam.workers import worker_code

log = logging.getLogger(__name__)

#: errors that stop a run but keep what it computed (the runner writes it with the error)
STOPPING = (RadarSlamError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError)

_WORKER_CODE = worker_code("radarslam.backend.front_half")


@dataclass
class FrontStep:
    """What the front half made since the previous step: per frame (time, EKF pose
    T_world_robot, the keyframe that holds it), the frames' wheel samples (t, v, w), count and
    timer increments, the last frame that went through, and the keyframe it closed (with the
    EKF increment since the previous one), if any."""

    frame_t: list[float] = field(default_factory=list)
    ekf_poses: list = field(default_factory=list)
    frame_kf: list[int] = field(default_factory=list)
    wheel: list[tuple] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    timers: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    last_good: tuple[int, float] = (0, 0.0)
    keyframe: object = None  # Keyframe
    increment: tuple | None = None
    #: the worker's end: the error that stopped the front half ("Type: message"), the EKF's stats
    error: str | None = None
    ekf_stats: dict | None = None
    source_name: str | None = None  # the scan source's name ("points")
    final: bool = False
    #: (level, logger name, message) of what the worker logged since the previous step
    records: list[tuple[int, str, str]] = field(default_factory=list)


def runs_ahead(cfg, log_obj) -> bool:
    """Whether this run's front half runs in a worker (``front_worker``): a laser log's own
    points, no DSP front-end."""
    return bool(cfg.front_worker) and log_obj.sensor == "laser" and cfg.frontend.source in ("auto", "points")


class FrontHalf:
    """The EKF, the scan source and the keyframe selector of one run; :meth:`add_frame` returns
    a :class:`FrontStep` when the frame closed a keyframe (None otherwise)."""

    def __init__(self, cfg, log_obj, scan_source, start_pose):
        from radarslam.backend.ekf import OdometryStage
        from radarslam.backend.keyframes import KeyframeSelector

        self.cfg, self.log_obj, self.scan_source = cfg, log_obj, scan_source
        self.mount = np.asarray(log_obj.radar_mount, dtype=float)
        self.odometry = OdometryStage(
            lambda first: ekf_config_for(cfg.ekf, first, log_obj), tuple(self.mount), start_pose
        )
        self.selector = KeyframeSelector(cfg.keyframes)
        self.n_keyframes = 0
        self.step = FrontStep()
        self.last_pose: np.ndarray | None = None  # the EKF pose of the last frame that went through

    def add_frame(self, frame) -> FrontStep | None:
        """EKF prediction, the scan (hinted by the EKF), the radar update, the frame's points
        into the keyframe buffer; the step when a keyframe is due."""
        from radarslam.geometry import radar_velocity

        timers = self.step.timers
        t0 = time.perf_counter()
        ekf = self.odometry.predict(frame)
        if frame.odometry is not None and len(frame.odometry):
            o = frame.odometry
            self.step.wheel.append(tuple(np.asarray(a, float) for a in (o.t, o.v_mps, o.w_radps)))
        timers["ekf"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self.scan_source.set_hint(radar_velocity((ekf.speed_mps, 0.0), ekf.yaw_rate_radps, self.mount))
        scan = self.scan_source(frame)
        timers["frontend"] += time.perf_counter() - t0
        T_ekf = self._radar_update(frame, scan)
        t0 = time.perf_counter()
        self._buffer_points(frame, scan.points, T_ekf)
        timers["keyframes"] += time.perf_counter() - t0
        if self.selector.due(float(frame.t), T_ekf):
            return self.close_keyframe(frame.index, float(frame.t), T_ekf)
        return None

    def _radar_update(self, frame, scan):
        """The scan's ego-velocity into the EKF (a non-finite one counts as none); the EKF pose."""
        t0 = time.perf_counter()
        v, vcov = scan.ego_velocity, scan.ego_velocity_cov
        if v is not None and (not np.all(np.isfinite(v)) or vcov is None or not np.all(np.isfinite(vcov))):
            self.step.counts["invalid_ego_velocity"] += 1
            v = None
        self.odometry.update(frame, v, vcov if v is not None else None)
        ekf = self.odometry.ekf
        T_ekf = ekf.pose
        self.step.timers["ekf"] += time.perf_counter() - t0
        if not np.all(np.isfinite(T_ekf)) or not np.all(np.isfinite(ekf.pose_cov)):
            raise RadarSlamError(f"{self.log_obj.path}, frame {frame.index}: EKF pose or covariance is not finite")
        return T_ekf

    def _buffer_points(self, frame, pts, T_ekf) -> None:
        """The frame's usable stationary points (robot frame) into the keyframe selector."""
        from radarslam.geometry import transform_xy

        ok = pts["stationary"] & np.isfinite(pts["x"]) & np.isfinite(pts["y"])
        ok &= pts["range"] >= self.cfg.frontend.min_range_m
        step = self.step
        step.counts["points_nonstationary"] += int((~pts["stationary"]).sum())
        pts = pts[ok]
        if len(pts) == 0:
            step.counts["empty_scans"] += 1
        xy = np.column_stack([pts["x"], pts["y"]])
        xy_robot = transform_xy(self.mount, xy) if len(pts) else np.zeros((0, 2))
        self.selector.add_frame(frame.index, T_ekf, xy_robot, pts["mode"])
        step.frame_t.append(float(frame.t))
        step.ekf_poses.append(T_ekf)
        step.frame_kf.append(self.n_keyframes)
        step.counts["frames"] += 1
        step.last_good = (frame.index, float(frame.t))
        self.last_pose = T_ekf

    def close_keyframe(self, frame_index: int, t: float, T_ekf) -> FrontStep:
        """The buffered frames become a keyframe, with the EKF increment since the last one."""
        kf = self.selector.close(self.n_keyframes, frame_index, t, T_ekf)
        self.n_keyframes += 1
        ekf = self.odometry.ekf
        increment = ekf.increment_since_keyframe()
        ekf.mark_keyframe()
        return self.take(kf, increment)

    def take(self, kf=None, increment=None) -> FrontStep:
        """The step so far (with ``kf``), a new one begun."""
        step, self.step = self.step, FrontStep(last_good=self.step.last_good)
        step.keyframe, step.increment = kf, increment
        return step

    def close_last(self, frame) -> FrontStep | None:
        """After the last frame (or the first frame past ``max_frames``), the buffered frames."""
        if self.selector.pending and self.odometry.ekf is not None:
            return self.close_keyframe(frame.index, float(frame.t), self.odometry.ekf.pose)
        return None

    def close_pending(self) -> FrontStep | None:
        """After an error: the frames accumulated so far become a keyframe at the last frame
        that went through (None: nothing pending)."""
        if self.selector.pending and self.last_pose is not None:
            index, t = self.step.last_good
            return self.close_keyframe(index, t, self.last_pose)
        return None

    def ekf_stats(self) -> dict:
        ekf = self.odometry.ekf
        return dict(ekf.stats) if ekf is not None else {}


def start_pose_of(log_obj) -> np.ndarray:
    """(3,) where a run starts, T_world_robot (x_m, y_m, yaw_rad): the ground truth's first
    pose, so that every trajectory is in the truth's frame; the origin without ground truth."""
    gt = log_obj.ground_truth
    return gt.xyyaw[0].copy() if gt is not None and len(gt) else np.zeros(3)


def ekf_config_for(ekf_cfg, first_frame, log_obj):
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


@dataclass
class FrontJob:
    """What the worker opens and runs: the source as the runner opens it, the reader options,
    the run's config (before the sensor's defaults) and the frame limit."""

    source: str
    log_options: dict
    config: object  # PipelineConfig
    max_frames: int | None


@dataclass
class FrontHello:
    """The worker's first message: the resolved config it runs (JSON) and its frame count, which
    the run checks against its own; ``error``: it could not open the log or does not run ahead."""

    config_json: str | None
    n_total: int
    error: str | None = None


class FrontWorker:
    """The front half in a worker process: :meth:`submit` sends the job, :meth:`hello` gets the
    worker's first message, :meth:`steps` yields its :class:`FrontStep` until the final one;
    :meth:`close` stops it (at once when it is still running)."""

    def __init__(self):
        from radarslam.workers import start_worker

        self.proc, self.rfile = start_worker(_WORKER_CODE)
        self._submitted = False
        self._last_frame: int | None = None  # the last frame of the steps read so far

    def submit(self, job: FrontJob) -> bool:
        try:
            pickle.dump(job, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
            self._submitted = True
        except OSError as exc:
            log.warning("the front-half worker is gone (%s): the front half runs in this process", exc)
        return self._submitted

    def _read(self):
        from radarslam.errors import RadarSlamError
        from radarslam.workers import exit_code

        try:
            return pickle.load(self.rfile)
        except (EOFError, OSError, pickle.UnpicklingError):
            after = "before the first frame" if self._last_frame is None else f"after frame {self._last_frame}"
            raise RadarSlamError(f"the front-half worker died {after} (exit code {exit_code(self.proc)})") from None

    def hello(self) -> FrontHello | None:
        """The worker's first message (None: no job was sent). A worker that died before it
        raises :class:`RadarSlamError` naming that, as :meth:`steps` does later."""
        if not self._submitted:
            return None
        return self._read()

    def steps(self):
        """The worker's steps, up to and with the final one; what it logged is logged here."""
        while True:
            step = self._read()
            if step.frame_t:
                self._last_frame = step.last_good[0]
            for level, name, message in step.records:
                logging.getLogger(name).log(level, "%s", message)
            yield step
            if step.final:
                return

    def close(self) -> None:
        from radarslam.workers import kill_worker

        kill_worker(self.proc, self.rfile)


def start_front_worker() -> FrontWorker | None:
    """A front-half worker, importing its modules while the caller imports its own (None: it
    cannot start; the front half then runs in the run's process)."""
    try:
        return FrontWorker()
    except OSError as exc:
        log.warning("front-half worker could not start (%s): the front half runs in this process", exc)
        return None


class _Records(logging.Handler):
    """The worker's log records, for the next step (the run's process logs them)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[tuple[int, str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.levelno, record.name, record.getMessage()))

    def take(self) -> list[tuple[int, str, str]]:
        out, self.records = self.records, []
        return out


def _run_job(job: FrontJob, out) -> None:
    """Open the log, run the front half over its frames as the pipeline's loop does, one step
    per keyframe into ``out``; a stopping fault ends the stream with its error in the final step."""
    from radarslam.backend.config import for_sensor
    from radarslam.backend.scans import make_scan_source
    from radarslam.datasets import open_log

    def send(step: FrontStep) -> None:
        # the EKF's stats and the scan source as of this step: a run that stops in its
        # back-end keeps those
        step.records, step.ekf_stats, step.source_name = handler.take(), front.ekf_stats(), scan_source.name
        pickle.dump(step, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    handler = _Records()
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    try:
        log_obj = open_log(job.source, **job.log_options)
        handler.take()  # what opening the log said, the run has said already (it opened it too)
        cfg = for_sensor(job.config, log_obj.sensor)
        n_total = len(log_obj) if job.max_frames is None else min(len(log_obj), job.max_frames)
    except STOPPING as exc:
        pickle.dump(FrontHello(None, 0, f"{type(exc).__name__}: {exc}"), out)
        out.flush()
        return
    if not runs_ahead(cfg, log_obj):
        pickle.dump(FrontHello(None, n_total, "not a laser log"), out)
        out.flush()
        return
    pickle.dump(FrontHello(cfg.model_dump_json(), n_total), out)
    out.flush()
    _, scan_source = make_scan_source(cfg.frontend, log_obj)
    front = FrontHalf(cfg, log_obj, scan_source, start_pose_of(log_obj))
    stream_timers: dict[str, float] = defaultdict(float)  # what the scan source's stream times
    iterator = scan_source.stream(log_obj, n_total, stream_timers)
    frame, error = None, None
    try:
        for n, frame in enumerate(iterator):
            if job.max_frames is not None and n >= job.max_frames:
                break
            step = front.add_frame(frame)
            if step is not None:
                send(step)
        step = front.close_last(frame)
        if step is not None:
            send(step)
    except STOPPING as exc:
        error = f"{type(exc).__name__}: {exc}"
        _send_pending(front, error, send)
    finally:
        iterator.close()
        scan_source.close()
    last = front.take()
    for name, seconds in stream_timers.items():
        last.timers[name] += seconds
    last.error, last.final = error, True
    send(last)


def _send_pending(front: FrontHalf, error: str, send) -> None:
    """After the fault ``error``: the pending frames' keyframe, sent with the error (the run
    records the error before it hands the keyframe to the back-end, as :meth:`_Run.stop` does)."""
    try:
        step = front.close_pending()
    except STOPPING as exc:
        log.error("could not close the last keyframe: %s", exc)
        return
    if step is not None:
        step.error = error
        send(step)


def worker_main(data_fd: int) -> None:
    """Entry point of the front-half worker: imports what the job needs at once (while the run
    imports its back-end), then one pickled :class:`FrontJob` on stdin; its steps go pickled to
    ``data_fd``. Exits quietly when stdin closes without a job or the run closes the pipe."""
    import sys

    import radarslam.backend.ekf  # noqa: F401 - imported ahead
    import radarslam.backend.keyframes  # noqa: F401
    import radarslam.backend.scans  # noqa: F401
    import radarslam.datasets  # noqa: F401
    from radarslam.workers import die_with_parent

    die_with_parent()
    try:
        job = pickle.load(sys.stdin.buffer)
    except (EOFError, OSError, pickle.UnpicklingError):
        return
    with os.fdopen(data_fd, "wb", buffering=1 << 16) as out:
        try:
            _run_job(job, out)
        except (BrokenPipeError, OSError):
            pass  # the run closed the pipe (it stopped, or has what it needs)
