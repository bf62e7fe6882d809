"""Native log format: bit-exact round trips, int16 quantisation against the noise, streaming
writes that never leave half-written files, clear errors for damaged logs, TUM files that evo reads."""

from __future__ import annotations

import dataclasses
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from radarslam.datasets import open_log
from radarslam.datasets.native import (
    NativeLog,
    decode_cube_int16,
    encode_cube_int16,
    write_native_log,
)
from radarslam.datasets.tum import read_tum, write_tum
from radarslam.errors import LogFormatError
from radarslam.radar import RadarConfig, amplitude_from_radar_equation, synthesize_cube
from radarslam.types import (
    SCATTERER_DTYPE,
    FloorPlan,
    Frame,
    ImuSamples,
    OdometrySamples,
    Trajectory2D,
    Wall,
    points_from_xy,
)

# small cubes keep the tests fast; the format does not care about the size
SMALL = RadarConfig.default().with_overrides(
    {"long": {"n_samples": 32, "n_chirps_per_tx": 8}, "short": {"n_samples": 32, "n_chirps_per_tx": 16}}
)


class SourceLog:
    """A Log built from the shared signal model: a few scatterers per frame, unit noise."""

    def __init__(self, n_frames=7, cfg=SMALL, seed=0, imu=True, wheels=True, fail_at=None, t=None):
        self.path = "synthetic"
        self.radar_config = cfg
        self.radar_mount = (0.15, 0.0, 0.0)
        self.has_wheel_odometry = wheels
        self.has_imu = imu
        self.scenario_name = "unit"
        self.scenario_yaml = None
        self.sensor = "radar"
        self.n = n_frames
        self.seed = seed
        self.fail_at = fail_at
        self.t = np.arange(n_frames) * cfg.frame_period_s + 1.0 if t is None else np.asarray(t, float)
        rng = np.random.default_rng(seed)
        self.ground_truth = Trajectory2D(
            t=self.t.copy(),
            x=rng.normal(size=n_frames),
            y=rng.normal(size=n_frames),
            yaw=rng.uniform(-np.pi, np.pi, n_frames),
        )
        self.floorplan = FloorPlan(
            walls=[Wall((0.0, -1.5), (30.0, -1.5), "concrete"), Wall((0.0, 1.5), (30.0, 1.5), "glass")],
            objects=[("chair", (6.0, 0.8), (0.5, 0.5), 0.1)],
        )
        self.generated = 0

    def __len__(self):
        return self.n

    def frames(self):
        rng = np.random.default_rng(self.seed + 1)
        t_prev = self.t[0] - 0.05
        for k in range(self.n):
            if self.fail_at is not None and k == self.fail_at:
                raise RuntimeError("source died")
            self.generated += 1
            cubes = {}
            for name, mode in self.radar_config.modes.items():
                K = 5
                r = rng.uniform(1.0, mode.max_range_m * 0.8, K)
                az = rng.uniform(-0.3, 0.3, K)
                amp = amplitude_from_radar_equation(mode, r, az, np.full(K, 5.0))
                cubes[name] = synthesize_cube(mode, r, rng.normal(0, 1, K), az, amp, rng=rng)
            n_odo = 0 if k == 2 or self.t[k] <= t_prev else 3  # one frame without odometry samples
            t_odo = np.sort(rng.uniform(t_prev, max(self.t[k], t_prev), n_odo))
            t_odo[-1:] = self.t[k]  # a sample exactly at the frame time belongs to this frame
            n_pts = int(rng.integers(0, 6))
            pts = points_from_xy(
                rng.normal(size=n_pts),
                rng.normal(size=n_pts),
                mode="short",
                radial_velocity=rng.normal(size=n_pts),
                snr_db=rng.normal(20, 3, n_pts),
            )
            scat = None
            if k != 4:
                scat = np.zeros(int(rng.integers(1, 5)), dtype=SCATTERER_DTYPE)
                scat["x"], scat["amplitude"] = rng.normal(size=scat.size), rng.uniform(size=scat.size)
                scat["label"], scat["mode"] = rng.integers(0, 4, scat.size), "long"
            frame = Frame(
                index=k,
                t=float(self.t[k]),
                cubes=cubes,
                points=pts,
                odometry=OdometrySamples(
                    t=t_odo, v_mps=rng.normal(0.4, 0.01, n_odo), w_radps=rng.normal(0, 0.01, n_odo)
                )
                if self.has_wheel_odometry
                else OdometrySamples(),
                imu=ImuSamples(t=t_odo.copy(), yaw_rate_radps=rng.normal(0, 0.01, n_odo)) if self.has_imu else None,
                scatterers=scat,
                T_world_robot_true=None if k == 5 else rng.normal(size=3),
            )
            t_prev = self.t[k]
            yield frame

    def __iter__(self):
        return self.frames()


def assert_frames_equal(a: Frame, b: Frame, cubes=True):
    assert a.index == b.index and a.t == b.t
    if cubes:
        assert set(a.cubes) == set(b.cubes)
        for m in a.cubes:
            assert a.cubes[m].dtype == b.cubes[m].dtype == np.complex64
            assert np.array_equal(a.cubes[m].view(np.uint32), b.cubes[m].view(np.uint32)), m  # bitwise
    for name in ("points", "scatterers", "T_world_robot_true"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    for s in ("odometry", "imu"):
        x, y = getattr(a, s), getattr(b, s)
        assert (x is None) == (y is None), s
        if x is not None:
            for f in dataclasses.fields(x):
                assert (
                    np.asarray(getattr(x, f.name), float).tobytes() == np.asarray(getattr(y, f.name), float).tobytes()
                ), (s, f.name)


def assert_logs_equal(src, back, cubes=True):
    assert back.radar_config == src.radar_config
    assert back.radar_mount == src.radar_mount
    assert back.has_wheel_odometry == src.has_wheel_odometry and back.has_imu == src.has_imu
    assert back.floorplan == src.floorplan
    for f in ("t", "x", "y", "yaw"):
        assert getattr(back.ground_truth, f).tobytes() == getattr(src.ground_truth, f).tobytes(), f
    assert len(back) == len(src)
    n = 0
    for a, b in zip(src, back, strict=True):
        assert_frames_equal(a, b, cubes=cubes)
        n += 1
    assert n == len(src)


def test_complex64_round_trip_is_bit_identical(tmp_path):
    src = SourceLog(n_frames=7)
    out = write_native_log(src, tmp_path / "log", points=True, cube_format="complex64", chunk_frames=3, progress=False)
    back = open_log(out)
    assert isinstance(back, NativeLog)
    assert back.scenario_name == "unit"
    assert sorted(p.name for p in (out / "frames").iterdir()) == [
        "chunk_000000.npz",
        "chunk_000003.npz",
        "chunk_000006.npz",
    ]
    assert_logs_equal(src, back)


def test_reading_without_cubes_keeps_everything_else(good_log):
    full = list(NativeLog(good_log))
    light = list(open_log(good_log, with_cubes=False, max_frames=4))
    assert len(light) == 4
    for a, b in zip(full, light):
        assert b.cubes is None
        assert_frames_equal(a, b, cubes=False)


def test_round_trip_without_wheels_or_imu_or_cubes(tmp_path):
    src = SourceLog(n_frames=4, imu=False, wheels=False)
    out = write_native_log(src, tmp_path / "log", cubes=False, points=True, progress=False)
    assert not (out / "odometry.csv").exists() and not (out / "imu.csv").exists()
    back = NativeLog(out)
    assert back.manifest["data"]["cubes"] is None
    for f in back:
        assert f.cubes is None and f.imu is None and len(f.odometry) == 0
    assert_logs_equal(src, back, cubes=False)


def test_int16_requantisation_is_exact_and_error_is_far_below_noise(tmp_path):
    cfg = RadarConfig.default()  # full-size cubes: the quantisation error is a property of real data
    src = SourceLog(n_frames=2, cfg=cfg)
    once = NativeLog(write_native_log(src, tmp_path / "a", chunk_frames=1, progress=False))
    twice = NativeLog(write_native_log(once, tmp_path / "b", chunk_frames=2, progress=False))
    assert_logs_equal(once, twice)
    for a, b in zip(src, once, strict=True):
        for m, cube in a.cubes.items():
            err = np.mean(np.abs(b.cubes[m] - cube) ** 2)
            # the noise has unit power per complex sample: the quantisation error is > 40 dB below
            assert 10 * np.log10(err) < -40.0, (m, err)
            # the strongest range-Doppler cell does not move and keeps its power to 0.01 dB
            rd_a = np.abs(np.fft.fft2(cube[0])) ** 2
            rd_b = np.abs(np.fft.fft2(b.cubes[m][0])) ** 2
            peak = np.unravel_index(np.argmax(rd_a), rd_a.shape)
            assert np.unravel_index(np.argmax(rd_b), rd_b.shape) == peak
            assert abs(10 * np.log10(rd_b[peak] / rd_a[peak])) < 0.01


@settings(max_examples=60, deadline=None)
@given(
    log2_peak=st.floats(min_value=-30, max_value=40),
    seed=st.integers(0, 2**31),
)
def test_int16_encoding_bounds_and_idempotence(log2_peak, seed):
    rng = np.random.default_rng(seed)
    cube = (rng.normal(size=(3, 4, 5)) + 1j * rng.normal(size=(3, 4, 5))).astype(np.complex64)
    cube *= np.float32(2.0**log2_peak / np.max(np.abs(cube.view(np.float32))))
    iq, scale = encode_cube_int16(cube)
    assert np.log2(scale) == np.round(np.log2(scale))  # a power of two
    assert np.abs(iq).max() <= 32767 and np.abs(iq).max() > 16383  # uses the top bit: no wasted range
    dec = decode_cube_int16(iq, scale)
    assert np.max(np.abs(dec.real - cube.real)) <= scale / 2 and np.max(np.abs(dec.imag - cube.imag)) <= scale / 2
    iq2, scale2 = encode_cube_int16(dec)
    assert scale2 == scale and np.array_equal(iq2, iq)


def test_encoding_rejects_non_finite():
    with pytest.raises(ValueError, match="NaN or inf"):
        encode_cube_int16(np.array([1 + 1j, np.nan], dtype=np.complex64))


def test_interrupted_write_leaves_no_half_written_file_and_no_valid_log(tmp_path):
    out = tmp_path / "log"
    write_native_log(SourceLog(n_frames=7), out, chunk_frames=2, progress=False)  # a complete old log
    src = SourceLog(n_frames=7, seed=3, fail_at=5)
    with pytest.raises(RuntimeError, match="source died"):
        write_native_log(src, out, chunk_frames=2, progress=False)
    assert src.generated == 5  # streamed: the source was never read ahead
    leftovers = [p.name for p in out.rglob("*") if ".tmp-" in p.name]
    assert leftovers == []
    for p in (out / "frames").iterdir():  # every chunk file that exists is a complete zip
        with zipfile.ZipFile(p) as zf:
            assert zf.testzip() is None
    with pytest.raises(LogFormatError, match=r"manifest\.json: missing"):
        open_log(out)
    # a re-run completes it, and a shorter log replaces a longer one without stale chunks
    write_native_log(SourceLog(n_frames=3, seed=3), out, chunk_frames=2, progress=False)
    back = NativeLog(out)
    assert len(back) == 3 and len(list(back)) == 3
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["chunk_000000.npz", "chunk_000002.npz"]


def test_refuses_to_rewrite_a_log_into_its_own_folder(good_log):
    with pytest.raises(LogFormatError, match="into its own folder"):
        write_native_log(NativeLog(good_log), good_log, progress=False)
    assert len(list(NativeLog(good_log))) == 6  # untouched


def test_refuses_to_write_into_a_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(LogFormatError, match="not a native log"):
        write_native_log(SourceLog(n_frames=1), tmp_path, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_max_frames_does_not_read_the_source_ahead(tmp_path):
    src = SourceLog(n_frames=7)
    back = NativeLog(write_native_log(src, tmp_path / "x", max_frames=4, progress=False))
    assert len(back) == 4 and src.generated == 4


def test_writer_rejects_odometry_outside_its_frame_or_ragged(tmp_path):
    class Shifted(SourceLog):
        def __iter__(self):
            for f in self.frames():
                if f.index == 3:
                    f.odometry.t = f.odometry.t + 0.05  # now past the frame time
                yield f

    class Ragged(SourceLog):
        def __iter__(self):
            for f in self.frames():
                if f.index == 1:
                    f.odometry.v_mps = f.odometry.v_mps[:-1]
                yield f

    with pytest.raises(LogFormatError, match=r"synthetic, frame 3: odometry samples at .* outside the frame interval"):
        write_native_log(Shifted(n_frames=5), tmp_path / "x", progress=False)
    with pytest.raises(LogFormatError, match=r"synthetic, frame 1: odometry arrays have different shapes"):
        write_native_log(Ragged(n_frames=5), tmp_path / "y", progress=False)


def test_writer_rejects_non_monotonic_and_duplicate_frame_times(tmp_path):
    for t, k in (([1.0, 1.05, 1.02, 1.1], 2), ([1.0, 1.05, 1.05], 2)):
        with pytest.raises(LogFormatError, match=rf"synthetic, frame {k}: frame time"):
            write_native_log(SourceLog(n_frames=len(t), t=t), tmp_path / "x", progress=False)


# ---- damaged logs ---------------------------------------------------------------------------


@pytest.fixture
def good_log(tmp_path):
    return write_native_log(SourceLog(n_frames=6), tmp_path / "log", chunk_frames=3, progress=False)


def _rewrite_chunk(log_dir: Path, chunk: str, member: str, arr: np.ndarray) -> None:
    """Replace one member of a chunk and fix the recorded size, as a buggy writer might."""
    p = log_dir / "frames" / chunk
    members = {}
    with zipfile.ZipFile(p) as zf:
        for name in zf.namelist():
            members[name] = zf.read(name)
    with zipfile.ZipFile(p, "w") as zf:
        for name, data in members.items():
            if name == member:
                with zf.open(name, "w") as f:
                    np.lib.format.write_array(f, arr)
            else:
                zf.writestr(name, data)
    m = json.loads((log_dir / "manifest.json").read_text())
    for c in m["chunks"]:
        if c["file"].endswith(chunk):
            c["bytes"] = p.stat().st_size
    (log_dir / "manifest.json").write_text(json.dumps(m))


def test_truncated_chunk(good_log):
    p = good_log / "frames" / "chunk_000003.npz"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(LogFormatError, match=r"chunk_000003\.npz, frame 3: chunk truncated"):
        open_log(good_log)


def test_truncated_chunk_with_a_manifest_that_agrees(good_log):
    p = good_log / "frames" / "chunk_000003.npz"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    m = json.loads((good_log / "manifest.json").read_text())
    m["chunks"][1]["bytes"] = p.stat().st_size
    (good_log / "manifest.json").write_text(json.dumps(m))
    log = open_log(good_log)
    with pytest.raises(LogFormatError, match=r"chunk_000003\.npz, frame 3: damaged chunk"):
        list(log)


def test_corrupted_chunk_names_the_frame(good_log):
    p = good_log / "frames" / "chunk_000003.npz"
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("000004/cube_short.npy")
    data = bytearray(p.read_bytes())
    pos = info.header_offset + 200 + info.file_size // 2  # inside frame 4's short cube
    data[pos : pos + 4] = bytes(b ^ 0x5A for b in data[pos : pos + 4])
    p.write_bytes(bytes(data))
    frames = []
    with pytest.raises(
        LogFormatError, match=r"chunk_000003\.npz, frame 4: damaged chunk: 000004/cube_short\.npy: .*Bad CRC-32"
    ):
        for f in open_log(good_log):
            frames.append(f.index)
    assert frames == [0, 1, 2, 3]  # everything before the damage streams out intact


@pytest.mark.parametrize(
    "name",
    ["manifest.json", "frames/chunk_000003.npz", "odometry.csv", "imu.csv", "floorplan.json", "ground_truth.tum"],
)
def test_missing_file(good_log, name):
    (good_log / name).unlink()
    with pytest.raises(LogFormatError, match=re.escape(name) + r"(, frame 3)?: .*missing"):
        NativeLog(good_log)


def test_newer_format_version(good_log):
    m = json.loads((good_log / "manifest.json").read_text())
    m["format_version"] = 2
    (good_log / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(
        LogFormatError, match=r"manifest\.json: format_version 2 is newer than this radarslam reads \(1\)"
    ):
        open_log(good_log)


def test_malformed_manifest(good_log):
    (good_log / "manifest.json").write_text('{"format_version": 1,\n "n_frames": }')
    with pytest.raises(LogFormatError, match=r"manifest\.json, line 2: not valid JSON"):
        open_log(good_log)


@pytest.mark.parametrize(
    "bad_t, frame, what", [([1.0, 1.05, 1.02], 2, "non-monotonic"), ([1.15, 1.2, 1.25], 3, "duplicate")]
)
def test_non_monotonic_or_duplicate_frame_times_on_read(good_log, bad_t, frame, what):
    # chunk 0 ends at t = 1.10 (frames 0..2); chunk 3 restarts at or before it
    if frame == 2:
        _rewrite_chunk(good_log, "chunk_000000.npz", "t.npy", np.array(bad_t))
    else:
        _rewrite_chunk(good_log, "chunk_000000.npz", "t.npy", np.array([1.0, 1.05, 1.15]))
    with pytest.raises(LogFormatError, match=rf"chunk_0000\d\d\.npz, frame {frame}: {what} frame time"):
        list(open_log(good_log))


@pytest.mark.parametrize("name", ["odometry.csv", "imu.csv"])
def test_duplicate_and_decreasing_sample_times(good_log, name):
    p = good_log / name
    esc = re.escape(name)
    lines = p.read_text().splitlines()
    lines[3] = lines[2]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=rf"{esc}, line 4: duplicate timestamp"):
        list(open_log(good_log))
    lines[3] = "0.5," + lines[3].split(",", 1)[1]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=rf"{esc}, line 4: decreasing timestamp"):
        list(open_log(good_log))


def test_garbage_in_odometry_csv(good_log):
    p = good_log / "odometry.csv"
    lines = p.read_text().splitlines()
    lines[5] = "1.2,abc,0"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=r"odometry\.csv, line 6: not a number"):
        list(open_log(good_log))


# ---- TUM files against evo ------------------------------------------------------------------


def test_ground_truth_tum_reads_unchanged_in_evo(good_log):
    from evo.tools import file_interface

    back = NativeLog(good_log)
    traj = file_interface.read_tum_trajectory_file(str(good_log / "ground_truth.tum"))
    gt = back.ground_truth
    assert np.array_equal(traj.timestamps, gt.t)
    assert np.array_equal(traj.positions_xyz[:, 0], gt.x) and np.array_equal(traj.positions_xyz[:, 1], gt.y)
    yaw_evo = np.array([np.arctan2(T[1, 0], T[0, 0]) for T in traj.poses_se3])
    assert np.allclose(np.angle(np.exp(1j * (yaw_evo - gt.yaw))), 0.0, atol=1e-12)
    assert (good_log / "ground_truth.tum").read_text().startswith("# T_world_robot")


def test_read_tum_of_an_evo_written_file(tmp_path):
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    rng = np.random.default_rng(5)
    yaw = rng.uniform(-np.pi, np.pi, 20)
    xyz = np.column_stack([rng.normal(size=20), rng.normal(size=20), np.zeros(20)])
    quat_wxyz = np.column_stack([np.cos(yaw / 2), np.zeros(20), np.zeros(20), np.sin(yaw / 2)])
    traj = PoseTrajectory3D(xyz, quat_wxyz, np.arange(20) * 0.1 + 100.0)
    file_interface.write_tum_trajectory_file(str(tmp_path / "evo.tum"), traj)
    back = read_tum(tmp_path / "evo.tum")
    assert np.allclose(back.x, xyz[:, 0], atol=1e-9) and np.allclose(back.t, traj.timestamps)
    assert np.allclose(np.angle(np.exp(1j * (back.yaw - yaw))), 0.0, atol=1e-6)
    # and our writer: t, x, y exact, yaw within a few ulp
    write_tum(tmp_path / "ours.tum", back, "T_world_robot, world frame")
    again = read_tum(tmp_path / "ours.tum")
    assert again.t.tobytes() == back.t.tobytes() and again.x.tobytes() == back.x.tobytes()
    assert np.max(np.abs(np.angle(np.exp(1j * (again.yaw - back.yaw))))) < 1e-14


@pytest.mark.parametrize(
    "line, problem",
    [
        ("1.0 2 3 0 0 0 0", "expected 8 numbers"),
        ("1.0 2 x 0 0 0 0 1", "not a number"),
        ("0.5 0 0 0 0 0 0 1", "decreasing"),
        ("2.0 0 0 0 0 0 0.5 0.5", "quaternion norm"),
    ],
)
def test_read_tum_malformed_line(tmp_path, line, problem):
    p = tmp_path / "t.tum"
    p.write_text("# header\n1.0 0 0 0 0 0 0 1\n" + line + "\n")
    with pytest.raises(LogFormatError, match=rf"t\.tum, line 3: .*{problem}"):
        read_tum(p)


# ---- the simulator through the seam ---------------------------------------------------------


def test_simulated_log_round_trips_bit_identically_through_simulate(tmp_path):
    from radarslam.datasets import simulate
    from radarslam.datasets.scenario import builtin_scenario

    scenario = builtin_scenario("smoke_gyro")  # a gyro, no wheel odometry
    lazy = simulate(scenario)
    back = simulate(scenario, tmp_path / "log", max_frames=3, cube_format="complex64", chunk_frames=2, progress=False)
    assert isinstance(back, NativeLog) and back.has_imu and not back.has_wheel_odometry
    assert (back.has_imu, back.has_wheel_odometry) == (lazy.has_imu, lazy.has_wheel_odometry)
    assert back.scenario_name == lazy.scenario.name
    assert back.radar_config == lazy.radar_config and back.radar_mount == lazy.radar_mount
    assert back.floorplan == lazy.floorplan
    for f in ("t", "x", "y", "yaw"):
        assert getattr(back.ground_truth, f).tobytes() == getattr(lazy.ground_truth, f).tobytes()
    n = 0
    for a, b in zip((lazy.frame(i) for i in range(3)), back, strict=True):
        assert_frames_equal(a, b)
        assert len(b.imu) > 0 and len(b.odometry) == 0
        n += 1
    assert n == 3


@pytest.fixture(scope="module")
def small_log_bytes(tmp_path_factory):
    src = SourceLog(n_frames=3)
    out = write_native_log(src, tmp_path_factory.mktemp("fuzz") / "log", points=True, chunk_frames=3, progress=False)
    frames = list(NativeLog(out))
    return out, (out / "frames" / "chunk_000000.npz").read_bytes(), frames


@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_any_damage_to_a_chunk_is_caught_or_harmless(small_log_bytes, data):
    """Flip or cut bytes anywhere in a chunk: reading gives the same frames or a LogFormatError."""
    out, blob, want = small_log_bytes
    damaged = bytearray(blob)
    if data.draw(st.booleans(), label="truncate"):
        damaged = damaged[: data.draw(st.integers(0, len(blob) - 1), label="cut")]
    else:
        for _ in range(data.draw(st.integers(1, 4), label="n_flips")):
            pos = data.draw(st.integers(0, len(blob) - 1), label="pos")
            damaged[pos] ^= data.draw(st.integers(1, 255), label="mask")
    chunk = out / "frames" / "chunk_000000.npz"
    chunk.write_bytes(bytes(damaged))
    m = json.loads((out / "manifest.json").read_text())
    saved = m["chunks"][0]["bytes"]
    m["chunks"][0]["bytes"] = len(damaged)  # a manifest that agrees, so the damage reaches the reader
    (out / "manifest.json").write_text(json.dumps(m))
    try:
        got = list(NativeLog(out))
    except LogFormatError as exc:
        assert "chunk_000000.npz" in str(exc) and ", frame " in str(exc)
    else:  # bytes the reader never uses (zip local headers): the data must be intact
        assert len(got) == len(want)
        for a, b in zip(want, got):
            assert_frames_equal(a, b)
    finally:
        chunk.write_bytes(blob)
        m["chunks"][0]["bytes"] = saved
        (out / "manifest.json").write_text(json.dumps(m))


def test_damage_sweep_over_a_whole_chunk(small_log_bytes):
    """Deterministic: a flipped byte at 400 offsets spread over the chunk, and 100 truncations."""
    out, blob, want = small_log_bytes
    chunk = out / "frames" / "chunk_000000.npz"
    m0 = json.loads((out / "manifest.json").read_text())
    caught = 0
    try:
        cases = [
            bytes(blob[:i]) + bytes([blob[i] ^ 0xA5]) + bytes(blob[i + 1 :])
            for i in np.linspace(0, len(blob) - 1, 400).astype(int)
        ]
        cases += [bytes(blob[:i]) for i in np.linspace(0, len(blob) - 1, 100).astype(int)]
        for damaged in cases:
            chunk.write_bytes(damaged)
            m = json.loads(json.dumps(m0))
            m["chunks"][0]["bytes"] = len(damaged)
            (out / "manifest.json").write_text(json.dumps(m))
            try:
                got = list(NativeLog(out))
            except LogFormatError as exc:
                assert "chunk_000000.npz, frame " in str(exc)
                caught += 1
            else:
                for a, b in zip(want, got, strict=True):
                    assert_frames_equal(a, b)
    finally:
        chunk.write_bytes(blob)
        (out / "manifest.json").write_text(json.dumps(m0))
    assert caught > 450  # only flips in bytes the reader never uses (local zip headers) pass


def _json_paths(o, pre=()):
    if isinstance(o, dict):
        for k, v in o.items():
            yield pre + (k,)
            yield from _json_paths(v, pre + (k,))
    elif isinstance(o, list):
        for i, v in enumerate(o):
            yield pre + (i,)
            yield from _json_paths(v, pre + (i,))


@pytest.fixture(scope="module")
def manifest_log(tmp_path_factory):
    out = write_native_log(
        SourceLog(n_frames=3), tmp_path_factory.mktemp("mfuzz") / "log", chunk_frames=2, progress=False
    )
    m = json.loads((out / "manifest.json").read_text())
    return out, m, sorted(_json_paths(m), key=str)


BAD_VALUES = [None, "x", -1, 0, 2.5, 1e308, "", [], {}, [1, 2], True, "../outside.npz", "/etc/passwd", "frames"]


def _read_with_changed_manifest(out, m0, path, value, delete: bool) -> bool:
    """Write the manifest ``m0`` with the key at ``path`` deleted or set to ``value`` and read the
    whole log. True when that raised a LogFormatError naming the log; any other exception
    propagates and fails the test."""
    m = json.loads(json.dumps(m0))
    parent = m
    for k in path[:-1]:
        parent = parent[k]
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    (out / "manifest.json").write_text(json.dumps(m))
    try:
        for _ in NativeLog(out):
            pass
    except LogFormatError as exc:
        assert str(out) in str(exc)
        return True
    return False


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_any_wrong_manifest_value_gives_a_log_format_error(manifest_log, data):
    """A manifest field of the wrong type, deleted, or pointing outside the folder: reading
    either works or raises LogFormatError naming manifest.json and the key; nothing else."""
    out, m0, paths = manifest_log
    path = data.draw(st.sampled_from(paths), label="key")
    value = data.draw(st.sampled_from(BAD_VALUES))
    delete = data.draw(st.booleans(), label="delete")
    try:
        _read_with_changed_manifest(out, m0, path, value, delete)
    finally:
        (out / "manifest.json").write_text(json.dumps(m0))


def test_every_manifest_key_with_every_wrong_value(manifest_log):
    """Exhaustive: each key of the manifest, deleted or set to each wrong value in turn."""
    out, m0, paths = manifest_log
    errors = 0
    try:
        for path in paths:
            for value in BAD_VALUES + ["<delete>"]:
                errors += _read_with_changed_manifest(out, m0, path, value, value == "<delete>")
    finally:
        (out / "manifest.json").write_text(json.dumps(m0))
    assert errors > len(paths)  # most changes are caught (units, comments and the like are not read)


def test_manifest_error_names_the_key(good_log):
    m = json.loads((good_log / "manifest.json").read_text())
    m["chunks"][1]["file"] = "../../elsewhere.npz"
    (good_log / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(
        LogFormatError, match=r"manifest\.json: chunks\.1\.file: .*not a file name inside the log folder"
    ):
        NativeLog(good_log)
    m["chunks"][1]["file"] = "frames/chunk_000003.npz"
    m["radar_config"]["long"]["n_samples"] = "many"
    (good_log / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(
        LogFormatError, match=r"manifest\.json: radar_config: long\.n_samples: 'many' is not a valid int"
    ):
        NativeLog(good_log)


def test_csv_header_and_encoding_are_checked(good_log):
    p = good_log / "odometry.csv"
    text = p.read_text()
    p.write_text(text.split("\n", 1)[1])  # header dropped: the first sample would be lost silently
    with pytest.raises(LogFormatError, match=r"odometry\.csv, line 1: expected the header 't,v_mps,w_radps'"):
        list(open_log(good_log))
    p.write_bytes(text.encode() + b"\xff\xfe,1,2\n")
    with pytest.raises(LogFormatError, match=r"odometry\.csv, line \d+: not UTF-8"):
        list(open_log(good_log))


def test_malformed_floorplan(good_log):
    (good_log / "floorplan.json").write_text('{"walls": [{"from": [0, "a"], "to": [1, 1]}]}')
    with pytest.raises(LogFormatError, match=r"floorplan\.json: malformed floor plan"):
        NativeLog(good_log)
