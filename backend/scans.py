"""Where a frame's stationary scan comes from: the DSP front-end, the log's points, or the
simulator's labelled scatterers (the ``oracle`` ablation).

Every source returns a :class:`FrameScan`: POINT_DTYPE points in the radar frame (all points,
``stationary`` marking those consistent with the static world) and the radar's ego-velocity.
"""

from __future__ import annotations

import copy
import itertools
import logging
import math
import os
import pickle
import time
from collections import deque
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from radarslam.backend.config import FrontendSection
from radarslam.errors import RadarSlamError
from radarslam.types import LABEL_GHOST, LABEL_MOVER, LABEL_OBJECT, LABEL_STATIC, Frame, empty_points
from radarslam.workers import exit_code, start_worker, stop_workers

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
    """The DSP front-end on the frame's cubes.

    With workers (``frontend.workers``, see :meth:`n_workers`) and the frames taken through
    :meth:`frames`, the front-end's state-free half
    (:meth:`DualModeFrontend.detect`: decoding, range-Doppler, CFAR, angles, fusion) runs in
    worker processes up to ``frontend.prefetch_frames`` frames ahead of the loop, and the
    stateful half (:meth:`DualModeFrontend.classify`: ego-velocity with the EKF's hint, mover
    memory) here, in frame order, with the hint of that frame: the scans are those of the
    inline path bit for bit. A native log is streamed here without cubes; this process reads
    each frame's cubes as stored (``NativeLog.read_stored_cubes``: int16, the CRC checked) into
    memory shared with the workers (an anonymous memfd, one slot per frame in flight), and a
    worker decodes them; where that memory is not available (not Linux, complex64 logs) the
    workers read the cubes themselves (``NativeLog.read_cubes``). Other logs' cubes are sent
    through the pipe.

    Timers (added to the ``timers`` dict given to :meth:`frames`, seconds):
    ``frontend_wait`` this process waiting for the workers' results (part of the loop's
    ``frontend``), ``frontend_workers_cpu`` the workers' CPU time on the state-free half
    (cube reading and decoding included), ``frontend_workers_read_cpu`` their reading and
    decoding alone, ``frontend_loop_read`` the loop reading cubes for the workers.
    """

    def __init__(self, config: FrontendSection, radar_config):
        self.config = config
        self.radar_config = radar_config
        self._fe = None
        self._hint: np.ndarray | None = None
        self._pool: _FrontendWorkers | None = None
        self._handed: tuple[int, Frame, BaseException | None] | None = None  # the frame last yielded
        self._timers: dict[str, float] = {}

    @property
    def fe(self):
        if self._fe is None:
            from radarslam.frontend import DualModeFrontend  # imported here: heavy, and optional

            self._fe = DualModeFrontend(self.radar_config, self.config.dsp)
        return self._fe

    def set_hint(self, v_radar: np.ndarray | None) -> None:
        self._hint = v_radar

    def n_workers(self, log_obj) -> int:
        """Worker processes for this log: ``frontend.workers``; "auto" is 1 on a multi-core
        machine for a log whose workers read the cubes themselves (a native cube log), else 0
        (a simulated log's cubes come from its own prefetch workers: piping them on to another
        process costs more CPU than it frees)."""
        w = self.config.workers
        if w == "auto":
            return 1 if (os.cpu_count() or 1) > 1 and _random_access_cubes(log_obj) else 0
        return int(w)

    def frames(self, log_obj, limit: int | None = None, timers: dict | None = None) -> Iterator[Frame]:
        """The log's frames for the loop (at most ``limit``); each is then passed to ``self``.
        With workers, their front-end half is computed ahead; close the iterator (or exhaust
        it) to stop the workers."""
        n = self.n_workers(log_obj)
        if n <= 0:
            return iter(log_obj) if limit is None else itertools.islice(log_obj, limit)
        return self._prefetched(log_obj, n, limit, timers if timers is not None else {})

    def __call__(self, frame: Frame) -> FrameScan:
        if self._handed is not None and frame is self._handed[1]:
            det = self._result(*self._handed)
            scan = self.fe.classify(det, hint_velocity_radar_mps=self._hint, t_s=float(frame.t))
            return FrameScan(scan.points, scan.ego_velocity, scan.ego_velocity_cov)
        if frame.cubes is None:
            raise RadarSlamError(f"frame {frame.index}: frontend.source 'cubes' but the frame has no cubes")
        # the frame time lets the front-end's mover memory carry labels across frames
        scan = self.fe.process(frame.cubes, hint_velocity_radar_mps=self._hint, t_s=float(frame.t))
        return FrameScan(scan.points, scan.ego_velocity, scan.ego_velocity_cov)

    def close(self) -> None:
        """Stop the worker processes (idempotent)."""
        self._handed = None
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.close()

    # ---- prefetching ---------------------------------------------------------------------
    def _prefetched(self, log_obj, n_workers: int, limit: int | None, timers: dict) -> Iterator[Frame]:
        self._timers = timers
        for key in ("frontend_wait", "frontend_workers_cpu", "frontend_workers_read_cpu", "frontend_loop_read"):
            timers.setdefault(key, 0.0)
        name = str(getattr(log_obj, "path", "") or "log")
        # a native log's workers read the cubes themselves: 2 MB of int16 a frame need not be
        # read, decoded and pickled through a pipe here
        native = _random_access_cubes(log_obj)
        source = log_obj
        if native:
            source = copy.copy(log_obj)
            source.with_cubes = False
        t0 = time.perf_counter()
        # frames in flight, read by the loop: one slot each (a slot is written again only after
        # its frame's result came back)
        layout = _SlotLayout.of(log_obj, self.config.prefetch_frames + 2) if native and _SHARE_CUBES else None
        pool = self._pool = _FrontendWorkers(n_workers, name, layout.total_bytes if layout is not None else 0)
        slots = layout.bind(pool.shared) if layout is not None and pool.shared is not None else None
        try:
            pool.send_all(("frontend", self.fe))  # built while the workers import
            pool.send_all(("log", log_obj.path if native else None))
            if slots is not None:
                pool.send_all(("layout", layout))
            log.debug(
                "%s: front-end in %d worker process(es), %d frames ahead (%s; started in %.2f s)",
                name,
                pool.n,
                self.config.prefetch_frames,
                "they read the cubes" if native else "cubes sent",
                time.perf_counter() - t0,
            )
            ahead: deque = deque()
            read_error: BaseException | None = None
            it = iter(source)
            q = 0
            while limit is None or q < limit:
                try:
                    frame = next(it)
                except StopIteration:
                    break
                except _LOOP_ERRORS as exc:  # the frames before it are still handed out first
                    read_error = exc
                    break
                problem = None
                if slots is not None:
                    # the loop reads the frame's cubes as stored (int16, the CRC checked) into the
                    # memory it shares with the workers, which only decode them: 1.6 ms a frame
                    # here instead of 2-4 ms there, and no 2 MB through a pipe
                    t_read = time.perf_counter()
                    try:
                        stored = log_obj.read_stored_cubes(q, into=slots.views(q))
                        pool.submit(q, frame.index, ("shared", q % slots.n, {m: sc for m, (_, sc) in stored.items()}))
                    except _LOOP_ERRORS as exc:  # raised at this frame's turn, like a worker's
                        problem = exc
                    timers["frontend_loop_read"] += time.perf_counter() - t_read
                elif native:
                    pool.submit(q, frame.index, None)
                elif frame.cubes is None:
                    problem = RadarSlamError(f"frame {frame.index}: frontend.source 'cubes' but the frame has no cubes")
                else:
                    pool.submit(q, frame.index, frame.cubes)
                ahead.append((q, frame, problem))
                q += 1
                if len(ahead) > self.config.prefetch_frames:
                    self._handed = ahead.popleft()
                    yield self._handed[1]
            while ahead:
                self._handed = ahead.popleft()
                yield self._handed[1]
            if read_error is not None:
                raise read_error
        finally:
            self.close()

    def _result(self, q: int, frame: Frame, problem: BaseException | None):
        if problem is not None:
            raise problem
        t0 = time.perf_counter()
        det, cpu_s, read_s = self._pool.result(q, frame.index)
        self._timers["frontend_wait"] += time.perf_counter() - t0
        if q == 0:
            log.debug(
                "first front-end result %.2f s after the workers' start", time.perf_counter() - self._pool.t_start
            )
        self._timers["frontend_workers_cpu"] += cpu_s
        self._timers["frontend_workers_read_cpu"] += read_s
        return det


class _SlotLayout:
    """Where frame slot k's stored int16 cubes lie in the memory shared with the workers."""

    def __init__(self, n: int, shapes: dict[str, tuple], shared=None):
        self.n, self.shapes = n, shapes
        self.offsets, off = {}, 0
        for m, shape in shapes.items():
            self.offsets[m] = off
            off += int(np.prod(shape)) * 2
        self.slot_bytes = off
        self.total_bytes = n * off
        self.shared = shared

    @classmethod
    def of(cls, log_obj, n: int) -> "_SlotLayout | None":
        info = log_obj.cube_info
        if info is None or info.get("format") != "int16":
            return None
        return cls(n, {m: tuple(info["shapes"][m]) + (2,) for m in info["modes"]})

    def bind(self, shared) -> "_SlotLayout":
        return _SlotLayout(self.n, self.shapes, shared)

    def views(self, q: int) -> dict[str, np.ndarray]:
        """{mode: int16 array in the slot of frame position q}."""
        base = (q % self.n) * self.slot_bytes
        return {
            m: np.frombuffer(
                self.shared, dtype=np.int16, count=int(np.prod(shape)), offset=base + self.offsets[m]
            ).reshape(shape)
            for m, shape in self.shapes.items()
        }


def _random_access_cubes(log_obj) -> bool:
    """A native log with cubes: a worker reads a frame's cubes by position (``read_cubes``)."""
    from radarslam.datasets.native import NativeLog

    return isinstance(log_obj, NativeLog) and log_obj.cube_info is not None and log_obj.with_cubes


#: a native int16 log's cubes are read by the loop into memory shared with the workers (else
#: by the workers themselves)
_SHARE_CUBES = True

#: the exceptions the pipeline records as the run's error (it keeps what it computed)
_LOOP_ERRORS = (RadarSlamError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError, OSError)

#: SIGINT ignored first: Ctrl-C goes to the loop, whose clean-up closes the worker's stdin
_WORKER_CODE = (
    "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); import sys; "
    "from radarslam.backend.scans import _frontend_worker_main; _frontend_worker_main(int(sys.argv[1]))"
)


class _FrontendWorkers:
    """Worker processes running ``DualModeFrontend.detect``; frame position q goes to worker
    q % n, each serves its frames in order.

    A worker is a plain ``python -c`` subprocess (like the simulator's prefetch workers), not a
    multiprocessing spawn / forkserver child: those re-import the caller's main script (a
    script without a ``__main__`` guard would run again in every worker), and fork is unsafe
    once gtsam's and OpenBLAS's threads run. It reads pickled messages on its stdin and writes
    pickled results to a pipe; it exits when its stdin closes, so the end of the run, an
    error, Ctrl-C or the death of this process stop it.
    """

    def __init__(self, n: int, name: str, shared_bytes: int = 0):
        """``shared_bytes`` > 0: a memory area of that size shared with the workers (an
        anonymous memfd passed to them; Linux), :attr:`shared`, else None."""
        self.n, self.name = int(n), name
        self.procs: list = []
        self.shared = None
        self.t_start = time.perf_counter()
        fd = None
        try:
            if shared_bytes > 0 and hasattr(os, "memfd_create"):
                import mmap

                fd = os.memfd_create("radarslam-frontend-cubes")
                os.ftruncate(fd, shared_bytes)
                self.shared = mmap.mmap(fd, shared_bytes)
            for _ in range(self.n):
                self.procs.append(start_worker(_WORKER_CODE, () if fd is None else (fd,)))
            if fd is not None:
                self.send_all(("shared", fd, shared_bytes))  # the same descriptor number in each worker
        except BaseException:
            self.close()
            raise
        finally:
            if fd is not None:
                os.close(fd)  # the mapping stays

    def send_all(self, msg) -> None:
        for k in range(self.n):
            self._send(k, msg)

    def submit(self, q: int, index: int, cubes: dict | None) -> None:
        self._send(q % self.n, ("task", q, index, cubes))

    def _send(self, k: int, msg) -> None:
        proc = self.procs[k][0]
        try:
            pickle.dump(msg, proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            proc.stdin.flush()
        except OSError:
            pass  # the worker is gone: reading its next result says so, naming the frame

    def result(self, q: int, index: int):
        """(FrameDetections, worker CPU s, of which reading s) of frame position q."""
        proc, rfile = self.procs[q % self.n]
        while True:
            try:
                item = pickle.load(rfile)
            except (EOFError, OSError, pickle.UnpicklingError):
                raise RadarSlamError(
                    f"{self.name}, frame {index}: the front-end worker process died (exit code {exit_code(proc)})"
                ) from None
            kind, pos = item[0], item[1]
            if kind == "error" and (pos == q or pos < 0):
                _, _, exc_type, message, tb = item
                log.debug("front-end worker traceback:\n%s", tb)
                what = "could not start" if pos < 0 else "failed"
                raise RadarSlamError(f"{self.name}, frame {index}: the front-end worker {what}: {exc_type}: {message}")
            if pos == q:
                return item[2], item[3], item[4]
            # a result of a frame the loop never asked for (it moved on): dropped

    def close(self) -> None:
        """Close every worker's pipes (each exits at EOF of its stdin), then reap them."""
        procs, self.procs = self.procs, []
        stop_workers(procs)
        shared, self.shared = self.shared, None
        if shared is not None:
            try:
                shared.close()
            except BufferError:  # a view of it still exists: the mapping goes with the last one
                pass


def _buffer(buffers: dict, key: str, shape: tuple) -> np.ndarray:
    """A float32 array of ``shape`` kept in ``buffers`` for the next frame (no fresh 4 MB a frame)."""
    buf = buffers.get(key)
    if buf is None or buf.shape != shape:
        buf = buffers[key] = np.empty(shape, dtype=np.float32)
    return buf


def _frontend_worker_main(data_fd: int) -> None:
    """Entry point of a front-end worker process: messages from stdin (``("shared", fd, bytes)``
    the memory shared with the loop, ``("frontend", fe)``, ``("log", native log path or None)``,
    ``("layout", _SlotLayout)``, ``("task", position, index, cubes)`` with cubes None (read them
    from the log), ``("shared", slot, {mode: scale})`` (int16 in that slot) or {mode: cube}),
    results ``("ok", position, FrameDetections, cpu_s, read_cpu_s)`` or ``("error", position,
    type, message, traceback)`` pickled to ``data_fd`` in task order."""
    import queue
    import sys
    import threading
    import traceback

    inp = sys.stdin.buffer
    out = os.fdopen(data_fd, "wb", buffering=1 << 20)
    inbox: queue.Queue = queue.Queue()

    def receive() -> None:
        # a thread of its own: the loop's (large) cube messages are taken while a frame computes
        try:
            while True:
                inbox.put(pickle.load(inp))
        except (EOFError, OSError, pickle.UnpicklingError):
            pass
        os._exit(0)  # stdin closed: the loop is done, interrupted or dead; nothing to clean up

    def send(item) -> None:
        try:
            pickle.dump(item, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
        except OSError:  # the loop closed the pipe
            os._exit(0)

    threading.Thread(target=receive, daemon=True).start()
    from radarslam.datasets.native import decode_cube_int16

    fe = native = shared = slots = None
    buffers: dict[str, np.ndarray] = {}
    while True:
        msg = inbox.get()
        kind = msg[0]
        try:
            if kind == "frontend":
                fe = msg[1]
                continue
            if kind == "shared":
                import mmap

                shared = mmap.mmap(msg[1], msg[2])
                os.close(msg[1])
                continue
            if kind == "layout":
                slots = msg[1].bind(shared)
                continue
            if kind == "log":
                if msg[1] is not None:
                    from radarslam.datasets.native import NativeLog

                    native = NativeLog(msg[1])
                continue
        except Exception as exc:  # noqa: BLE001 - reported to the loop, which raises it
            send(("error", -1, type(exc).__name__, str(exc), traceback.format_exc()))
            os._exit(1)
        _, q, index, cubes = msg
        c0 = time.process_time()
        read_s = 0.0
        try:
            if cubes is None:
                cubes = native.read_cubes(q, reuse_buffers=True)  # detect is done with them before the next
                read_s = time.process_time() - c0
            elif isinstance(cubes, tuple) and cubes[0] == "shared":  # int16 in a slot of the shared memory
                views = slots.views(cubes[1])
                cubes = {
                    m: decode_cube_int16(views[m], scale, out=_buffer(buffers, m, views[m].shape))
                    for m, scale in cubes[2].items()
                }
                del views
                read_s = time.process_time() - c0
            det = fe.detect(cubes)
            item = ("ok", q, det, time.process_time() - c0, read_s)
        except Exception as exc:  # noqa: BLE001 - reported to the loop, which names the frame
            item = ("error", q, type(exc).__name__, str(exc), traceback.format_exc())
        del cubes
        send(item)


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

    def _choose(self, has_cubes: bool) -> None:
        if has_cubes:
            self.chosen, self._impl = "cubes", FrontendScans(self.config, self.log_obj.radar_config)
        else:
            self.chosen, self._impl = "points", _point_scans(self.config, self.log_obj)
        self._impl.set_hint(self._hint)

    def frames(self, log_obj, limit: int | None = None, timers: dict | None = None) -> Iterator[Frame]:
        """The log's frames, with the chosen source's prefetching (see ``FrontendScans.frames``)."""
        from radarslam.datasets.native import NativeLog

        if self._impl is None and isinstance(log_obj, NativeLog):  # the manifest says, no frame read
            self._choose(log_obj.cube_info is not None and log_obj.with_cubes)
        if self._impl is not None:
            return self._impl.frames(log_obj, limit, timers) if hasattr(self._impl, "frames") else iter(log_obj)
        return self._first_frame_decides(log_obj, limit, timers)

    def _first_frame_decides(self, log_obj, limit, timers) -> Iterator[Frame]:
        it = iter(log_obj)
        first = next(it, None)
        if first is None:
            return
        self._choose(first.cubes is not None)
        if not hasattr(self._impl, "frames"):
            yield first
            yield from it
            return
        inner = self._impl.frames(_Chained(first, it, log_obj), limit, timers)
        try:
            yield from inner
        finally:
            close = getattr(inner, "close", None)
            if close is not None:
                close()

    def __call__(self, frame: Frame) -> FrameScan:
        if self._impl is None:
            self._choose(frame.cubes is not None)
        return self._impl(frame)


class _Chained:
    """A log whose iteration continues an iterator already started (its first frame read)."""

    def __init__(self, first: Frame, rest: Iterator[Frame], log_obj):
        self._first, self._rest, self._log = first, rest, log_obj

    def __getattr__(self, name: str):
        return getattr(self._log, name)

    def __iter__(self) -> Iterator[Frame]:
        yield self._first
        yield from self._rest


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
