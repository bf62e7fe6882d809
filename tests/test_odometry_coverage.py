"""Odometry lost or inconsistent is one line naming the file and the line or sample, on every log
type (issue 15, case 1); the shared real logs, their broken-clock copies and the built-in
scenarios pass the same rules."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from radarslam.cli import app
from radarslam.datasets import odometry_check as oc
from radarslam.datasets import open_log
from radarslam.datasets.realdata import CARMEN_FREIBURG_079, CARMEN_INTEL

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
#: the first lines of intel: about 260 scans and 3,000 ODOM lines
EXCERPT_LINES = 4000


def _one_line(res, *needles):
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output and res.output.count("radarslam: error:") == 1
    for n in needles:
        assert n in res.output, res.output


def _run(log: Path, tmp_path: Path, *options: str):
    return runner.invoke(app, ["run", str(log), "-o", str(tmp_path / "out"), "--no-eval", "--frames", "3", *options])


def _lines(real) -> list[list[str]]:
    with gzip.open(real(CARMEN_INTEL), "rt") as f:
        return [line.split() for _, line in zip(range(EXCERPT_LINES), f)]


def _write(path: Path, rows: list[list[str]]) -> Path:
    path.write_text("".join(" ".join(r) + "\n" for r in rows))
    return path


def _line_of(rows: list[list[str]], pred) -> int:
    return next(i for i, r in enumerate(rows) if r and pred(r)) + 1


def _tag(rows, i):
    return rows[i][0] if rows[i] else ""


# ---- what passes --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [CARMEN_INTEL, CARMEN_FREIBURG_079])
@pytest.mark.parametrize("mode", ["odom_lines", "scan_poses"])
def test_the_shared_carmen_logs_pass(real, name, mode):
    cov = open_log(real(name), odometry=mode).odometry_coverage
    assert cov.used_fraction >= oc.MIN_USED_FRACTION and cov.span_covered >= oc.MIN_SPAN_COVERED_FRACTION


@pytest.mark.parametrize("kind", ["zero", "g"])
def test_a_broken_clock_copy_delivers_every_odom_line_the_original_does(real, tmp_path, kind):
    rows = _lines(real)
    broken = []
    for r in rows:
        r = list(r)
        if r and r[0] in ("FLASER", "ODOM"):
            i = 7 if r[0] == "ODOM" else 8 + int(r[1])
            for j in (i, i + 2):
                r[j] = "0" if kind == "zero" else "%g" % (float(r[j]) + 1.134865e9)
        broken.append(r)
    counts = []
    for p in (_write(tmp_path / "orig.log", rows), _write(tmp_path / f"{kind}.log", broken)):
        lg = open_log(p)
        n_frames = sum(1 for _ in lg)
        counts.append((n_frames, lg.odometry_lines_delivered, lg.odometry_coverage.used))
    assert lg.clock_broken
    assert counts[0] == counts[1]
    # every ODOM line between the first and the last scan reaches a frame
    n_odom = sum(1 for r in rows if r and r[0] == "ODOM")
    first, last = (
        _line_of(rows, lambda r: r[0] == "FLASER"),
        len(rows) - _line_of(rows[::-1], lambda r: r[0] == "FLASER"),
    )
    between = sum(1 for i in range(first, last) if _tag(rows, i) == "ODOM")
    assert counts[0][1] == between and n_odom - between >= 170  # intel's 170 lines before its first scan


@pytest.mark.parametrize("scenario", ["smoke", "corridor", "loop"])
def test_the_built_in_scenarios_pass(tmp_path, scenario):
    res = runner.invoke(app, ["simulate", scenario, "-o", str(tmp_path / "log"), "--no-cubes", "--no-progress"])
    assert res.exit_code == 0, res.output
    cov = open_log(tmp_path / "log").odometry_coverage
    assert cov.used == cov.present and cov.span_covered == 1.0


def test_the_shared_nav2_bag_passes(real):
    from radarslam.datasets.realdata import TURTLEBOT_MCAP

    lg = open_log(real(TURTLEBOT_MCAP), radar_topic=False)
    assert lg.odometry_coverage.used == lg.odometry_coverage.present == len(lg)


def test_the_shared_ti_bag_without_odometry_opens(real):
    from radarslam.datasets.realdata import TI_BAG

    lg = open_log(real(TI_BAG))
    assert not lg.has_wheel_odometry and lg.odometry_coverage is None


# ---- CARMEN -------------------------------------------------------------------------------------


def test_carmen_odometry_that_stops_half_way_is_one_line(real, tmp_path):
    rows = _lines(real)
    cut = len(rows) // 2
    kept = [r for i, r in enumerate(rows) if i < cut or _tag(rows, i) != "ODOM"]
    last_odom = max(i for i, r in enumerate(kept) if r and r[0] == "ODOM") + 1
    res = _run(_write(tmp_path / "lost.log", kept), tmp_path)
    _one_line(res, "lost.log", f"line {last_odom}", "covers", "of the frames' span")


def test_carmen_odometry_logged_after_the_laser_stopped_is_one_line(real, tmp_path):
    rows = _lines(real)
    cut = len(rows) // 3
    kept = [r for i, r in enumerate(rows) if i < cut or _tag(rows, i) != "FLASER"]
    res = _run(_write(tmp_path / "nolaser.log", kept), tmp_path)
    _one_line(res, "nolaser.log", "odometry samples", "reach a frame", "line 5:")  # the first unused: before scan 0


def test_carmen_odometry_written_twice_is_one_line(real, tmp_path):
    rows = _lines(real)
    doubled = [x for r in rows for x in ([r, r] if r and r[0] == "ODOM" else [r])]
    res = _run(_write(tmp_path / "twice.log", doubled), tmp_path)
    _one_line(res, "twice.log", "line 6:", "repeat the one before")


def test_a_carmen_odom_line_far_off_is_one_line_naming_it(real, tmp_path):
    rows = _lines(real)
    i = [k for k, r in enumerate(rows) if r and r[0] == "ODOM"][1000]
    rows[i] = list(rows[i])
    rows[i][1] = f"{float(rows[i][1]) + 500:.6f}"
    res = _run(_write(tmp_path / "jump.log", rows), tmp_path)
    _one_line(res, "jump.log", f"line {i + 1}:", "odometry pose jumps")


def test_a_carmen_scan_pose_far_off_is_one_line_naming_it(real, tmp_path):
    rows = _lines(real)
    i = [k for k, r in enumerate(rows) if r and r[0] == "FLASER"][100]
    rows[i] = list(rows[i])
    j = 5 + int(rows[i][1])
    rows[i][j] = f"{float(rows[i][j]) + 500:.6f}"
    res = _run(_write(tmp_path / "scanjump.log", rows), tmp_path, "--log-option", "odometry=scan_poses")
    _one_line(res, "scanjump.log", f"line {i + 1}:", "odometry pose jumps")


# ---- native logs --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def native_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("cov") / "log"
    res = runner.invoke(
        app, ["simulate", "smoke", "-o", str(out), "--frames", "40", "--points", "--no-cubes", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    return out


def _edit_odometry(src: Path, dst: Path, edit) -> Path:
    """Copy the native log with its odometry.csv rows edited and the manifest's count kept true."""
    shutil.copytree(src, dst)
    lines = (dst / "odometry.csv").read_text().splitlines()
    rows = edit([[float(x) for x in line.split(",")] for line in lines[1:]])
    (dst / "odometry.csv").write_text("\n".join([lines[0]] + [",".join(repr(x) for x in r) for r in rows]) + "\n")
    m = json.loads((dst / "manifest.json").read_text())
    m["wheel_odometry"]["n_samples"] = len(rows)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def test_native_odometry_that_stops_half_way_is_one_line(native_log, tmp_path):
    log = _edit_odometry(native_log, tmp_path / "log", lambda rows: rows[: len(rows) // 2])
    res = _run(log, tmp_path)
    _one_line(res, "odometry.csv", f"line {len(open(log / 'odometry.csv').readlines())}:", "covers")


def test_native_odometry_on_another_clock_is_one_line(native_log, tmp_path):
    log = _edit_odometry(native_log, tmp_path / "log", lambda rows: [[r[0] + 3600.0, r[1], r[2]] for r in rows])
    res = _run(log, tmp_path)
    _one_line(res, "odometry.csv", "reach a frame", "line 2:")


def test_native_odometry_going_back_in_time_is_one_line_before_the_run(native_log, tmp_path):
    def edit(rows):
        rows[20], rows[21] = rows[21], rows[20]
        return rows

    res = _run(_edit_odometry(native_log, tmp_path / "log", edit), tmp_path)
    _one_line(res, "odometry.csv", "line 23:", "decreasing timestamp")
    assert not (tmp_path / "out" / "summary.json").exists()  # refused at open: no run


def test_a_native_odometry_sample_far_off_is_one_line_naming_it(native_log, tmp_path):
    def edit(rows):
        rows[10][1] = 1e4
        return rows

    res = _run(_edit_odometry(native_log, tmp_path / "log", edit), tmp_path)
    _one_line(res, "odometry.csv", "line 12:", "inconsistent", "10000 m/s")


def test_native_log_reads_its_odometry_once_and_delivers_every_sample(native_log):
    lg = open_log(native_log)
    n = json.loads((native_log / "manifest.json").read_text())["wheel_odometry"]["n_samples"]
    frames = list(lg)
    got = np.concatenate([f.odometry.t for f in frames])
    csv_t = np.loadtxt(native_log / "odometry.csv", delimiter=",", skiprows=1)[:, 0]
    assert lg.odometry_coverage.present == n == len(csv_t)
    # every sample up to the last frame, each once, in order, each frame's in (t_prev, t]
    assert np.array_equal(got, csv_t[csv_t <= frames[-1].t])
    for prev, f in zip(frames, frames[1:]):
        assert np.all((f.odometry.t > prev.t) & (f.odometry.t <= f.t))


# ---- ROS bags -----------------------------------------------------------------------------------


def _bag(path: Path, odom_until_s: float, bad_speed_at: int | None = None) -> Path:
    """A ROS 1 bag: 40 radar clouds at 10 Hz (three points ahead) and nav_msgs/Odometry at 20 Hz
    until ``odom_until_s`` (0.5 m/s straight on), one message's speed set to 1000 m/s."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    PF, PC = ts.types["sensor_msgs/msg/PointField"], ts.types["sensor_msgs/msg/PointCloud2"]
    gm = ts.types
    pts = np.array([[3.0, y, 0.0, -0.5] for y in (-1.0, 0.0, 1.0)], dtype="<f4")
    t0 = 1_000_000_000
    with Writer(path) as w:
        radar = w.add_connection("/radar/points", PC.__msgtype__, typestore=ts)
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        msgs = []
        for k in range(40):
            header = H(seq=k, stamp=T(sec=0, nanosec=0), frame_id="radar")
            fields = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("x y z velocity".split())]
            pc = PC(header, 1, 3, fields, False, 16, 48, np.frombuffer(pts.tobytes(), np.uint8), True)
            msgs.append((t0 + k * 100_000_000, radar, ts.serialize_ros1(pc, PC.__msgtype__)))
        for k in range(int(odom_until_s * 20)):
            v = 1000.0 if k == bad_speed_at else 0.5
            pose = gm["geometry_msgs/msg/PoseWithCovariance"](
                gm["geometry_msgs/msg/Pose"](
                    gm["geometry_msgs/msg/Point"](0.025 * k, 0.0, 0.0), gm["geometry_msgs/msg/Quaternion"](0, 0, 0, 1)
                ),
                np.zeros(36),
            )
            twist = gm["geometry_msgs/msg/TwistWithCovariance"](
                gm["geometry_msgs/msg/Twist"](
                    gm["geometry_msgs/msg/Vector3"](v, 0, 0), gm["geometry_msgs/msg/Vector3"](0, 0, 0)
                ),
                np.zeros(36),
            )
            msg = gm["nav_msgs/msg/Odometry"](H(seq=k, stamp=T(sec=0, nanosec=0), frame_id="odom"), "base", pose, twist)
            msgs.append((t0 + k * 50_000_000 + 1000, odom, ts.serialize_ros1(msg, "nav_msgs/msg/Odometry")))
        for t, conn, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conn, t, raw)
    return path


def test_a_bag_with_full_odometry_passes(tmp_path):
    lg = open_log(_bag(tmp_path / "ok.bag", 4.0))
    assert lg.odometry_coverage.used_fraction >= 0.95 and lg.odometry_coverage.span_covered == 1.0


def test_bag_odometry_that_stops_early_is_one_line(tmp_path):
    res = _run(_bag(tmp_path / "lost.bag", 1.0), tmp_path)
    _one_line(res, "lost.bag", "covers", "of the frames' span")


def test_a_bag_odometry_twist_far_off_is_one_line_naming_the_sample(tmp_path):
    res = _run(_bag(tmp_path / "fast.bag", 4.0, bad_speed_at=7), tmp_path)
    _one_line(res, "fast.bag", "odometry sample 7 is inconsistent", "1000 m/s")


def test_readme_states_the_odometry_promise_these_tests_check():
    section = (ROOT / "README.md").read_text().split("## What radarslam promises", 1)[1]
    assert "Odometry covers the scans, or the log is refused" in section.split("\n## ", 1)[0]
