"""The prefetched scenario stream (frames synthesised ahead in a worker process) is the serial
stream bit for bit, and the worker goes away with the iteration (end, break, error, death)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from radarslam.datasets.scenario import load_scenario
from radarslam.datasets.simulator import Simulator
from radarslam.errors import RadarSlamError

SMOKE = Path(__file__).resolve().parents[1] / "scenarios" / "smoke.yaml"


def _workers() -> list[int]:
    """PIDs of this process's live prefetch workers (children running the worker entry point)."""
    me, out = os.getpid(), []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == me and fields[0] != "Z" and b"_prefetch_worker_main" in cmd:
            out.append(int(d.name))
    return out


def _same_array(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SMOKE)


@pytest.fixture(scope="module")
def serial(scenario):
    return list(Simulator(scenario))


@pytest.mark.parametrize("workers", [1, 2])
def test_prefetched_stream_equals_serial_bit_for_bit(scenario, serial, workers):
    sim = Simulator(scenario, prefetch=True, prefetch_workers=workers)
    got = list(sim)
    assert len(got) == len(serial) == len(sim) > 50
    for a, b in zip(serial, got):
        assert (a.index, a.t) == (b.index, b.t)
        assert a.cubes.keys() == b.cubes.keys()
        for mode in a.cubes:
            assert _same_array(a.cubes[mode], b.cubes[mode]), f"frame {a.index} {mode} cube differs"
        assert _same_array(a.scatterers, b.scatterers)
        assert _same_array(a.T_world_robot_true, b.T_world_robot_true)
        for field in ("t", "v_mps", "w_radps"):
            assert _same_array(getattr(a.odometry, field), getattr(b.odometry, field))
        assert (a.imu is None) == (b.imu is None)
        assert a.points is None and b.points is None
    assert not _workers()


def test_break_stops_the_worker(scenario, serial):
    it = iter(Simulator(scenario, prefetch=2, prefetch_workers=2))
    first = [next(it) for _ in range(3)]
    assert len(_workers()) == 2, "iteration should run in two workers"
    it.close()  # what a `for ... break` does once the generator is dropped
    assert not _workers()
    assert all(_same_array(a.cubes["long"], b.cubes["long"]) for a, b in zip(serial, first))


def test_an_error_in_a_frame_reaches_the_consumer_at_that_frame(scenario):
    # a log claiming more frames than it has times: frame n_true fails with IndexError, serially
    # and prefetched alike, after the good frames
    def broken(prefetch):
        sim = Simulator(scenario, with_cubes=False, prefetch=prefetch, prefetch_workers=2)
        n_true = sim.n_frames
        sim.n_frames = n_true + 5
        return sim, n_true

    for prefetch in (False, True):  # with two workers: the failing frame is the second one's
        sim, n_true = broken(prefetch)
        seen = []
        with pytest.raises(IndexError):
            for f in sim:
                seen.append(f.index)
        assert seen == list(range(n_true))
    assert not _workers()


def test_a_dead_worker_is_a_clear_error_naming_the_frame(scenario):
    it = iter(Simulator(scenario, prefetch=1, prefetch_workers=1))
    next(it)
    (pid,) = _workers()
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(RadarSlamError, match=r"smoke\.yaml, frame \d+: .*prefetch worker process died"):
        for _ in it:
            pass
    assert not _workers()


def test_bad_prefetch_option(scenario):
    with pytest.raises(ValueError, match="prefetch"):
        Simulator(scenario, prefetch="always")
    with pytest.raises(ValueError, match="prefetch"):
        Simulator(scenario, prefetch=-1)
    with pytest.raises(ValueError, match="prefetch_workers"):
        Simulator(scenario, prefetch=True, prefetch_workers=0)
