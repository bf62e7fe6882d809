"""The front half (reading, EKF, keyframe selection) in a worker process ahead of the back-end
gives the run the same keyframes, EKF increments and trajectories as the front half in the run's
own process, also when the run stops on an error mid-way."""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest

from radarslam.backend.config import PipelineConfig, for_sensor
from radarslam.backend.front_half import FrontJob, FrontWorker, _run_job, runs_ahead, start_front_worker
from radarslam.backend.pipeline import SlamPipeline
from radarslam.datasets import open_log
from radarslam.datasets.realdata import CARMEN_INTEL
from radarslam.errors import RadarSlamError

OPTS = {"odometry": "scan_poses", "corrupt": {"scale_error": 0.02, "heading_drift_deg_per_m": 0.1, "seed": 0}}
FRAMES = 90


def _config() -> PipelineConfig:
    return for_sensor(PipelineConfig(kiss_icp_peer=False, output_worker=False), "laser")


def _same(a, b) -> None:
    assert a.error == b.error
    assert a.frontend_source == b.frontend_source == "points"
    assert a.counts == b.counts
    assert a.ekf_stats == b.ekf_stats
    assert [k.frame_index for k in a.keyframes] == [k.frame_index for k in b.keyframes]
    for x, y in zip(a.keyframes, b.keyframes):
        np.testing.assert_array_equal(x.xy_robot, y.xy_robot)
        np.testing.assert_array_equal(x.T_world_robot_ekf, y.T_world_robot_ekf)
    np.testing.assert_array_equal(a.keyframe_poses, b.keyframe_poses)
    for name in ("ekf", "slam", "odometry"):
        np.testing.assert_array_equal(getattr(a, name).xyyaw, getattr(b, name).xyyaw)
        np.testing.assert_array_equal(getattr(a, name).t, getattr(b, name).t)


def test_worker_front_half_gives_the_inline_run(real, monkeypatch):
    path = real(CARMEN_INTEL)
    cfg = _config()
    inline = SlamPipeline(cfg).run(open_log(path, **OPTS), progress=False, max_frames=FRAMES)
    log_obj = open_log(path, **OPTS)
    assert runs_ahead(cfg, log_obj)
    taken = []
    steps = FrontWorker.steps

    def counting(self):
        for step in steps(self):
            taken.append(len(step.frame_t))
            yield step

    monkeypatch.setattr(FrontWorker, "steps", counting)
    worker = start_front_worker()
    assert worker.submit(FrontJob(str(path), OPTS, cfg, FRAMES))
    try:
        ahead = SlamPipeline(cfg).run(log_obj, progress=False, max_frames=FRAMES, front_worker=worker)
    finally:
        worker.close()
    assert sum(taken) == FRAMES  # every frame came from the worker
    assert len(taken) == len(ahead.keyframes) + 1  # a step per keyframe, and the final one
    _same(inline, ahead)
    assert inline.error is None and len(inline.keyframes) > 20


def test_a_worker_that_dies_stops_the_run_with_what_it_sent(real):
    """The worker killed mid-way: the run stops with one line naming the last frame it had, and
    keeps the keyframes it got."""
    path = real(CARMEN_INTEL)
    cfg = _config()
    worker = start_front_worker()
    assert worker.submit(FrontJob(str(path), OPTS, cfg, FRAMES))
    steps = worker.steps

    def dying():
        for n, step in enumerate(steps()):
            yield step
            if n == 10:
                worker.proc.kill()
                worker.proc.wait()
                worker.rfile = io.BytesIO()  # what it had sent, read; nothing more comes

    worker.steps = dying
    try:
        res = SlamPipeline(cfg).run(open_log(path, **OPTS), progress=False, max_frames=FRAMES, front_worker=worker)
    finally:
        worker.close()
    assert res.error is not None and "front-half worker died after frame" in res.error
    assert len(res.keyframes) == 11
    assert res.slam is not None and len(res.slam) == res.counts["frames"]


class _Replayed(FrontWorker):
    """The worker's messages, made in this process by the worker's own loop (so that a fault can
    be injected into its EKF), read back as the run reads the pipe."""

    def __init__(self, job: FrontJob):
        buf = io.BytesIO()
        _run_job(job, buf)
        self.rfile = io.BytesIO(buf.getvalue())
        self._submitted = True

    def close(self) -> None:
        pass


@pytest.mark.parametrize("where", ["front", "back"])
def test_a_fault_mid_run_stops_both_the_same_way(real, monkeypatch, where):
    """A fault in the EKF (the worker's half) or in the back-end (the run's) at the same frame:
    the same error, the same keyframes (the pending frames closed into one) and trajectories."""
    from radarslam.backend.ekf import OdometryStage
    from radarslam.backend.keyframe_backend import KeyframeBackend

    path = real(CARMEN_INTEL)
    cfg = _config()
    if where == "front":
        update = OdometryStage.update

        def failing(self, frame, v, cov):
            if frame.index == 40:
                raise RadarSlamError(f"frame {frame.index}: injected")
            return update(self, frame, v, cov)

        monkeypatch.setattr(OdometryStage, "update", failing)
    else:
        add = KeyframeBackend.add_keyframe

        def failing(self, kf, increment):
            if kf.index == 25:
                raise RadarSlamError(f"keyframe {kf.index}: injected")
            return add(self, kf, increment)

        monkeypatch.setattr(KeyframeBackend, "add_keyframe", failing)
    inline = SlamPipeline(cfg).run(open_log(path, **OPTS), progress=False, max_frames=FRAMES)
    replayed = _Replayed(FrontJob(str(path), OPTS, cfg, FRAMES))
    ahead = SlamPipeline(cfg).run(open_log(path, **OPTS), progress=False, max_frames=FRAMES, front_worker=replayed)
    assert inline.error is not None and "injected" in inline.error
    _same(inline, ahead)
    assert pickle.loads(pickle.dumps(ahead.counts)) == inline.counts


def test_a_refused_argument_stops_the_worker_it_was_given(tmp_path):
    """``run_log`` refuses ``max_frames`` 0 before it opens the log; the worker the caller
    started is stopped there too, not left waiting for a job until the caller exits."""
    from radarslam.backend.runner import run_log

    worker = start_front_worker()
    with pytest.raises(RadarSlamError, match="must be at least 1"):
        run_log("scenarios/corridor.yaml", tmp_path / "out", _config(), max_frames=0, front_worker=worker)
    assert worker.proc.wait(timeout=30) is not None
