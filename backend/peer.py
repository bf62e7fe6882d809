"""The kiss-icp peer: kiss-icp's own ``KissICP`` pipeline (its preprocessing, double
voxelisation and constant-velocity guess) on the run's keyframe scans, the comparison the
tables print as ``kiss-icp (<sensor>)``.

Nothing in the run depends on the peer, so it can run beside the run: :class:`PeerWorker` feeds
the keyframe scans through a pipe to a worker process (:mod:`radarslam.workers`: a plain
``python -c`` subprocess, no fork once gtsam's threads run) that holds the ``KissICP`` and sends
its poses back at the end. On a machine with a free core the peer then costs the run no time;
on a busy one it costs the worker's own start-up (numpy and kiss-icp imports) on top.
:class:`KissIcpPeer` is the same pipeline in this process (``kiss_icp_peer_worker: false``, or
when the worker cannot start); both give the same poses bit for bit (the same library and
inputs; kiss-icp runs single-threaded here).

This module imports numpy only, so that the worker starts quickly.
"""

from __future__ import annotations

import logging
import os
import pickle
import time
from dataclasses import dataclass

import numpy as np

from radarslam.workers import worker_code

log = logging.getLogger(__name__)

_WORKER_CODE = worker_code("radarslam.backend.peer")


@dataclass(frozen=True)
class PeerSettings:
    """What the peer's ``KissICP`` is built from (plain values: sent to the worker as they are)."""

    max_range_m: float
    voxel_size_m: float
    max_points_per_voxel: int
    initial_threshold_m: float
    min_motion_m: float
    start_pose: tuple[float, float, float]

    @classmethod
    def of(cls, config, start_pose: np.ndarray) -> "PeerSettings":
        r = config.registration
        return cls(
            float(r.max_range_m),
            float(r.voxel_size_m),
            int(r.max_points_per_voxel),
            float(r.initial_threshold_m),
            float(r.min_motion_m),
            tuple(float(v) for v in np.asarray(start_pose, float)),
        )


class KissIcpPeer:
    """kiss-icp's own pipeline in this process; ``add`` one keyframe scan (robot frame, (N, 2))
    at a time, ``finish`` the (3,) T_world_robot of each."""

    in_worker = False

    def __init__(self, settings: PeerSettings):
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        s = settings
        kcfg = KISSConfig(
            data={"max_range": s.max_range_m, "min_range": 0.0, "deskew": False},
            mapping={"voxel_size": s.voxel_size_m, "max_points_per_voxel": s.max_points_per_voxel},
            registration={"max_num_threads": 1},
            adaptive_threshold={"initial_threshold": s.initial_threshold_m, "min_motion_th": s.min_motion_m},
        )
        self.icp = KissICP(kcfg)
        self.start = np.asarray(s.start_pose, float)
        self.poses: list[np.ndarray] = []
        #: CPU seconds spent in ``add`` (the worker reports them; inline the run's timer counts)
        self.seconds = 0.0

    def add(self, xy: np.ndarray) -> None:
        from radarslam.geometry import compose, matrix4_to_se2

        t0 = time.process_time()
        pts = np.zeros((len(xy), 3))
        pts[:, :2] = xy
        if len(pts):
            self.icp.register_frame(pts, np.zeros(len(pts)))
        self.poses.append(compose(self.start, matrix4_to_se2(self.icp.last_pose)))
        self.seconds += time.process_time() - t0

    def finish(self) -> list[np.ndarray]:
        return self.poses

    def close(self) -> None:
        pass


#: keyframe scans sent to the peer's worker in one message: each write wakes the worker, and on a
#: loaded machine the run then waits for a core again (docs/tuning.md "Branch speed7"); the
#: worker lags by a batch at most
PEER_BATCH_SCANS = 32


class PeerWorker:
    """:class:`KissIcpPeer` in a worker process: ``add`` queues the scan and sends a batch of
    ``PEER_BATCH_SCANS`` (it returns at once), ``finish`` sends the rest, closes the worker's
    input and returns its poses. A worker that fails (it died, kiss-icp raised) leaves the run
    without a peer trajectory (``finish`` returns []), logged."""

    in_worker = True

    def __init__(self, settings: PeerSettings):
        from radarslam.workers import start_worker

        self.proc, self.rfile = start_worker(_WORKER_CODE)
        self.seconds = 0.0
        self._queued: list[np.ndarray] = []
        self._send(settings)

    def _send(self, msg) -> None:
        try:
            pickle.dump(msg, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()  # the worker registers it while the run goes on
        except OSError:
            pass  # the worker is gone: finish says so

    def add(self, xy: np.ndarray) -> None:
        self._queued.append(np.ascontiguousarray(xy, dtype=float))
        if len(self._queued) >= PEER_BATCH_SCANS:
            self._send_queued()

    def _send_queued(self) -> None:
        if self._queued:
            self._send(self._queued)
            self._queued = []

    def finish(self) -> list[np.ndarray]:
        from radarslam.workers import exit_code, stop_workers

        self._send_queued()
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            reply = pickle.load(self.rfile)
        except (EOFError, OSError, pickle.UnpicklingError):
            reply = None
        stop_workers([(self.proc, self.rfile)])
        if not isinstance(reply, _PeerDone):
            problem = reply.message if isinstance(reply, _PeerFailed) else f"exit code {exit_code(self.proc)}"
            log.warning("the kiss-icp peer's worker failed (%s): no kiss_icp.tum", problem)
            return []
        self.seconds = reply.seconds
        return reply.poses

    def close(self) -> None:
        """Stop the worker at once (a run that ended early does not wait for its poses); a
        worker that ``finish`` reaped is left as it is."""
        from radarslam.workers import kill_worker

        kill_worker(self.proc, self.rfile)


def start_peer(settings: PeerSettings, worker: bool) -> KissIcpPeer | PeerWorker:
    """The peer, in a worker process when ``worker`` (in this process if it cannot start)."""
    if worker:
        try:
            return PeerWorker(settings)
        except OSError as exc:
            log.warning("kiss-icp peer worker could not start (%s): the peer runs in this process", exc)
    return KissIcpPeer(settings)


@dataclass
class _PeerDone:
    poses: list[np.ndarray]
    seconds: float


@dataclass
class _PeerFailed:
    message: str


def worker_main(data_fd: int) -> None:
    """Entry point of the peer's worker: :class:`PeerSettings`, then lists of (N, 2) arrays, one
    per keyframe, pickled on stdin; at the end of stdin a :class:`_PeerDone` (or :class:`_PeerFailed`) pickled
    to ``data_fd``."""
    import sys

    from radarslam.workers import die_with_parent

    die_with_parent()
    inp = sys.stdin.buffer
    with os.fdopen(data_fd, "wb") as out:
        try:
            peer = KissIcpPeer(pickle.load(inp))
            while True:
                try:
                    batch = pickle.load(inp)
                except EOFError:
                    break
                for xy in batch:
                    peer.add(xy)
            reply = _PeerDone(peer.poses, peer.seconds)
        except (OSError, ValueError, RuntimeError, TypeError, pickle.UnpicklingError) as exc:
            reply = _PeerFailed(f"{type(exc).__name__}: {exc}")
        try:
            pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
        except OSError:
            pass  # the run closed the pipe (it stopped)
