"""The front-end's worker processes (frontend.workers): the same scans and SLAM result as the
inline front-end, bit for bit; a worker's failure is one error naming the frame; no process is
left behind (error, Ctrl-C); sources without cubes start no worker."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from radarslam.backend.config import load_config
from radarslam.backend.pipeline import SlamPipeline
from radarslam.backend.scans import make_scan_source
from radarslam.datasets import open_log, simulate
from radarslam.errors import RadarSlamError

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke.yaml"
N_FRAMES = 40


@pytest.fixture(scope="module")
def cube_log(tmp_path_factory) -> Path:
    """The smoke scenario's first frames as a native int16 cube log, chunks of 16 frames (so
    that a worker's random access crosses chunks)."""
    out = tmp_path_factory.mktemp("prefetch") / "smoke_cubes"
    simulate(SMOKE, out, max_frames=N_FRAMES, chunk_frames=16, progress=False)
    return out


def _children() -> set[int]:
    """Live child processes of this process (Linux /proc)."""
    pids: set[int] = set()
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            pids.update(int(p) for p in (task / "children").read_text().split())
        except OSError:
            continue
    return {p for p in pids if Path(f"/proc/{p}").exists() and "Z" not in _state(p)}


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def _scans(log_obj, workers: int, limit: int | None = None):
    """Drive a scan source as the pipeline does; the hint of each frame is the previous frame's
    ego-velocity (the stateful half sees a hint that depends on the earlier frames)."""
    cfg = load_config(overrides={"frontend": {"workers": workers, "prefetch_frames": 3}}).frontend
    _, src = make_scan_source(cfg, log_obj)
    timers: dict[str, float] = {}
    out, hint = [], None
    it = src.stream(log_obj, limit, timers)
    try:
        for frame in it:
            src.set_hint(hint)
            fs = src(frame)
            out.append((frame.index, fs))
            hint = fs.ego_velocity
    finally:
        it.close()
    return out, timers, src


def _assert_same_scans(a, b) -> None:
    assert [i for i, _ in a] == [i for i, _ in b]
    for (i, x), (_, y) in zip(a, b):
        assert x.points.dtype == y.points.dtype
        assert x.points.tobytes() == y.points.tobytes(), f"frame {i}: points differ"
        assert (x.ego_velocity is None) == (y.ego_velocity is None), f"frame {i}"
        if x.ego_velocity is not None:
            assert x.ego_velocity.tobytes() == y.ego_velocity.tobytes(), f"frame {i}: ego-velocity differs"
            assert x.ego_velocity_cov.tobytes() == y.ego_velocity_cov.tobytes(), f"frame {i}"


@pytest.mark.parametrize("who_reads", ["workers", "loop"])
def test_workers_give_the_inline_scans_bit_for_bit(cube_log, who_reads, monkeypatch):
    log_obj = open_log(cube_log)
    inline, t0, _ = _scans(log_obj, 0)
    assert len(inline) == N_FRAMES
    # the comparison means something: points, accepted ego-velocities, marked movers
    assert sum(len(fs.points) for _, fs in inline) > 20 * N_FRAMES
    assert sum(fs.ego_velocity is not None for _, fs in inline) > N_FRAMES // 2
    assert sum(int((~fs.points["stationary"]).sum()) for _, fs in inline) > 0
    assert "frontend_workers_cpu" not in t0
    # who reads a frame's cubes: the workers, or the loop (as stored, into memory shared with
    # the workers, which decode them)
    import radarslam.frontend.workers as workers_mod

    monkeypatch.setattr(workers_mod, "SHARE_CUBES", who_reads == "loop")
    for workers in (1, 2):
        before = _children()
        got, timers, _ = _scans(open_log(cube_log), workers)
        _assert_same_scans(inline, got)
        assert (
            timers["frontend_workers_read_cpu"] > 0
            and timers["frontend_workers_cpu"] > timers["frontend_workers_read_cpu"]
        )
        if who_reads == "workers":
            assert timers["frontend_loop_read"] == 0.0
        if who_reads == "loop":
            assert timers["frontend_loop_read"] > 0
        assert _children() <= before  # all workers reaped


def test_workers_on_a_log_without_random_access(cube_log):
    """A simulated log (cubes synthesised on iteration) sends its cubes to the workers; a
    frame limit stops the read-ahead there."""
    inline, _, _ = _scans(open_log(SMOKE, with_cubes=True), 0, limit=12)
    got, timers, src = _scans(open_log(SMOKE, with_cubes=True), 1, limit=12)
    assert len(inline) == 12
    _assert_same_scans(inline, got)
    assert timers["frontend_workers_read_cpu"] == 0.0 and timers["frontend_workers_cpu"] > 0
    assert src.chosen == "cubes"
    # a native log behind a wrapper (no random access): its cubes go through the pipe
    native, _, _ = _scans(open_log(cube_log), 2, limit=12)
    piped, timers, _ = _scans(_NaNCubeLog(open_log(cube_log), at=-1), 2, limit=12)
    _assert_same_scans(native, piped)
    assert timers["frontend_workers_read_cpu"] == 0.0


def test_pipeline_result_identical_with_workers(cube_log):
    res = {}
    for workers in (0, 1):
        cfg = load_config(overrides={"frontend": {"workers": workers}})
        res[workers] = SlamPipeline(cfg).run(open_log(cube_log), progress=False)
    a, b = res[0], res[1]
    assert a.error is None and b.error is None
    assert a.frontend_source == b.frontend_source == "cubes"
    assert a.counts == b.counts
    for name in ("ekf", "slam", "odometry"):
        ta, tb = getattr(a, name), getattr(b, name)
        assert ta.xyyaw.tobytes() == tb.xyyaw.tobytes(), name
    assert a.keyframe_poses.tobytes() == b.keyframe_poses.tobytes()
    assert a.map.xy.tobytes() == b.map.xy.tobytes()
    # the summary's stage timers: the workers' CPU and this process's wait, reported apart
    st = b.stage_seconds
    assert st["frontend_workers_cpu"] > 0 and 0 <= st["frontend_wait"] <= st["frontend"]
    assert "frontend_workers_cpu" not in a.stage_seconds


class _WrappedLog:
    """A log that hands every frame to :meth:`_frame` on the way (the rest delegated)."""

    def __init__(self, log_obj, at: int):
        self._log, self.at = log_obj, at

    def __getattr__(self, name):
        return getattr(self._log, name)

    def __len__(self):
        return len(self._log)

    def __iter__(self):
        for frame in self._log:
            yield self._frame(frame) if frame.index == self.at else frame

    def _frame(self, frame):
        raise NotImplementedError


class _NaNCubeLog(_WrappedLog):
    """A log whose frame ``at`` carries a NaN sample in its long cube."""

    def _frame(self, frame):
        frame.cubes["long"] = frame.cubes["long"].copy()
        frame.cubes["long"][0, 3, 5] = np.nan
        return frame


def test_worker_error_names_the_frame_and_the_run_keeps_the_frames_before(cube_log):
    before = _children()
    with pytest.raises(
        RadarSlamError, match=r"frame 7: the front-end worker failed: ValueError: long cube: contains NaN"
    ):
        _scans(_NaNCubeLog(open_log(cube_log), 7), 1)
    assert _children() <= before
    # in the pipeline: the run stops at that frame with the error, keeping frames 0..6
    cfg = load_config(overrides={"frontend": {"workers": 2, "prefetch_frames": 4}})
    res = SlamPipeline(cfg).run(_NaNCubeLog(open_log(cube_log), 7), progress=False)
    assert res.error is not None and "frame 7" in res.error and "NaN" in res.error
    assert res.counts["frames"] == 7 and len(res.ekf) == 7
    assert _children() <= before


def test_damaged_cube_member_read_by_a_worker(cube_log, tmp_path):
    """A flipped byte in frame 20's cube (the zip CRC catches it in the worker) is one error
    naming the chunk file and the frame."""
    import shutil

    bad = tmp_path / "damaged"
    shutil.copytree(cube_log, bad)
    chunk = bad / "frames" / "chunk_000016.npz"
    with zipfile.ZipFile(chunk) as zf:
        info = zf.getinfo("000020/cube_short.npy")
    data = bytearray(chunk.read_bytes())
    pos = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + 4096
    data[pos] ^= 0x40
    chunk.write_bytes(bytes(data))
    with pytest.raises(RadarSlamError, match=r"chunk_000016\.npz, frame 20: damaged chunk"):
        _scans(open_log(bad), 1)


class _InterruptedLog(_WrappedLog):
    """A log that raises KeyboardInterrupt (Ctrl-C) while the frame ``at`` is read."""

    def _frame(self, frame):
        raise KeyboardInterrupt


def test_ctrl_c_stops_the_workers(cube_log):
    before = _children()
    cfg = load_config(overrides={"frontend": {"workers": 2}})
    with pytest.raises(KeyboardInterrupt):
        SlamPipeline(cfg).run(_InterruptedLog(open_log(SMOKE, with_cubes=True), 9), progress=False)
    assert _children() <= before


def test_sources_without_cubes_start_no_worker(cube_log):
    before = _children()
    for source in ("oracle", "auto"):
        cfg = load_config(overrides={"frontend": {"workers": 2, "source": source}})
        name, src = make_scan_source(cfg.frontend, open_log(cube_log, with_cubes=False))
        if source == "auto":
            log_obj = open_log(cube_log, with_cubes=False)
            it = src.stream(log_obj, 5, {})
            assert src.chosen == "points" and next(iter(it)).cubes is None
        else:
            assert not hasattr(src, "frames")
    res = SlamPipeline(load_config(overrides={"frontend": {"workers": 2, "source": "oracle"}})).run(
        open_log(cube_log, with_cubes=False), progress=False
    )
    assert res.error is None and res.frontend_source == "oracle"
    assert "frontend_workers_cpu" not in res.stage_seconds
    assert _children() <= before


def test_native_random_access_reads_the_iterated_cubes(cube_log):
    """NativeLog.read_cubes (what a worker reads) gives the cubes iteration gives, bit for bit,
    in any order and across chunks, with and without its reused buffers."""
    log_obj = open_log(cube_log)
    iterated = {f.index: f.cubes for f in log_obj}
    other = open_log(cube_log)
    for k in (33, 0, 15, 16, 17, 39, 2):
        for reuse in (False, True):
            got = other.read_cubes(k, reuse_buffers=reuse)
            assert set(got) == set(iterated[k])
            for m, cube in got.items():
                assert cube.dtype == iterated[k][m].dtype and cube.shape == iterated[k][m].shape
                assert cube.tobytes() == iterated[k][m].tobytes(), (k, m, reuse)
    with pytest.raises(IndexError):
        other.read_cubes(N_FRAMES)
    assert open_log(cube_log, with_cubes=False).read_cubes(3) is not None  # the log has them
    other.close_cubes()


def test_auto_workers_only_where_they_read_the_cubes(cube_log):
    """workers: auto uses a worker for a native cube log (it reads its cubes itself), not for a
    simulated log (its cubes would be piped on from its own prefetch workers)."""
    from radarslam.backend.scans import FrontendScans

    src = FrontendScans(load_config().frontend, None)
    assert src.n_workers(open_log(cube_log)) == (1 if (os.cpu_count() or 1) > 1 else 0)
    assert src.n_workers(open_log(SMOKE, with_cubes=True)) == 0
    assert src.n_workers(open_log(cube_log, with_cubes=False)) == 0
    assert (
        FrontendScans(load_config(overrides={"frontend": {"workers": 2}}).frontend, None).n_workers(open_log(SMOKE))
        == 2
    )


CORRUPT = {"scale_error": 0.02, "heading_drift_deg_per_m": 0.1, "seed": 0}


def test_corrupted_native_log_keeps_the_worker_path(cube_log):
    """The corrupt wrapper (``--log-option corrupt=...``) changes the odometry only, so it
    forwards the native log's cube storage: the loop iterates its corrupted frames without
    cubes, the stored cubes reach the workers (read by the loop into shared memory), and the
    scans and the SLAM result are those of the inline front-end bit for bit."""
    from radarslam.backend.scans import FrontendScans
    from radarslam.types import cube_storage_of

    wrapped = open_log(cube_log, corrupt=CORRUPT)
    storage = cube_storage_of(wrapped)
    assert storage is not None and storage.store is not None
    # the frames the loop iterates are the wrapper's (corrupted odometry), without cubes
    corrupted_differs = False
    for lean, full, bare in zip(storage.frames_without_cubes, wrapped, open_log(cube_log, with_cubes=False)):
        assert lean.index == full.index and lean.cubes is None and full.cubes is not None
        assert lean.odometry.v_mps.tobytes() == full.odometry.v_mps.tobytes()
        assert lean.odometry.w_radps.tobytes() == full.odometry.w_radps.tobytes()
        corrupted_differs |= lean.odometry.v_mps.tobytes() != bare.odometry.v_mps.tobytes()
    assert corrupted_differs
    # a wrapper that changes the cubes but forwards attributes does not get the store
    assert cube_storage_of(_NaNCubeLog(open_log(cube_log), at=3)) is None
    # workers: auto uses one for the wrapped log as for the bare one
    auto = FrontendScans(load_config().frontend, None)
    assert auto.n_workers(wrapped) == auto.n_workers(open_log(cube_log)) == (1 if (os.cpu_count() or 1) > 1 else 0)

    inline, _, _ = _scans(open_log(cube_log, corrupt=CORRUPT), 0)
    got, timers, _ = _scans(open_log(cube_log, corrupt=CORRUPT), 1)
    _assert_same_scans(inline, got)
    assert timers["frontend_loop_read"] > 0 and timers["frontend_workers_cpu"] > 0

    res = {}
    for workers in (0, 1):
        cfg = load_config(overrides={"frontend": {"workers": workers}})
        res[workers] = SlamPipeline(cfg).run(open_log(cube_log, corrupt=CORRUPT), progress=False)
    a, b = res[0], res[1]
    assert a.error is None and b.error is None and a.counts == b.counts
    for name in ("ekf", "slam", "odometry"):
        assert getattr(a, name).xyyaw.tobytes() == getattr(b, name).xyyaw.tobytes(), name
    assert a.keyframe_poses.tobytes() == b.keyframe_poses.tobytes()
    assert a.map.xy.tobytes() == b.map.xy.tobytes()
    assert b.stage_seconds["frontend_workers_cpu"] > 0 and "frontend_workers_cpu" not in a.stage_seconds
