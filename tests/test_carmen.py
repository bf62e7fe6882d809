"""CARMEN reader and odometry corruption: real logs against their reference poses, synthetic logs
against known motion, bad input, and a fuzzed parser."""

from __future__ import annotations

import gzip
import logging
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from radarslam.datasets import open_log
from radarslam.datasets.carmen import CarmenLog, make_strictly_increasing
from radarslam.datasets.corrupt import corrupt_odometry
from radarslam.datasets.realdata import CARMEN_FREIBURG_079, CARMEN_INTEL, missing_message, real_file
from radarslam.errors import LogFormatError


def _step(pose, v, w, dt):
    return pose.compose(gtsam.Pose2.Expmap(np.array([v * dt, 0.0, w * dt])))


def integrate(start_xyyaw, frames) -> np.ndarray:
    """Dead-reckon (x, y, yaw) at every frame time with gtsam's Pose2 exponential map, each
    sample's (v, w) held from its time to the next sample's (the back-end's convention)."""
    pose = gtsam.Pose2(*start_xyyaw)
    out, t_cur, vw = [], None, (0.0, 0.0)
    for fr in frames:
        for t, v, w in zip(fr.odometry.t, fr.odometry.v_mps, fr.odometry.w_radps):
            assert t <= fr.t
            if t_cur is not None:
                pose = _step(pose, *vw, t - t_cur)
            t_cur, vw = t, (v, w)
        at = _step(pose, *vw, fr.t - t_cur) if t_cur is not None else pose
        out.append([at.x(), at.y(), at.theta()])
    return np.array(out)


def to_world(fr, pose):
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return np.column_stack([x + c * fr.points["x"] - s * fr.points["y"], y + s * fr.points["x"] + c * fr.points["y"]])


# ---- real logs ----------------------------------------------------------------------------------


def real(name):
    p = real_file(name)
    if p is None:
        pytest.skip(missing_message(name))
    return p


def test_intel_scans_clock_and_reference(caplog):
    path = real(CARMEN_INTEL)
    with caplog.at_level(logging.WARNING):
        log = open_log(path, odometry="scan_poses", max_yaw_rate_radps=math.inf, rotate_translate_rotate=True)
    # the README: 910 scans, 499.5 m; the issue: 4 scans with a timestamp not after the one before
    assert len(log) == 910
    assert log.times_not_after == 4
    # plus the scans less than 1 % of the median step after the previous good one (10 ms apart
    # in a 0.6 rad turn): counted independently here
    raw = np.array([s.t_raw for s in log._scans])
    gap = 0.01 * np.median(np.diff(raw)[np.diff(raw) > 0])
    running, bad = -np.inf, 0
    for t in raw:
        if t > running + gap:
            running = t
        else:
            bad += 1
    assert log.times_retimed == bad > 4
    msg = f"{bad} of 910 scans have a broken timestamp (4 not after the one before"
    assert sum(msg in r.getMessage() for r in caplog.records) == 1
    gt = log.ground_truth.xyyaw
    assert np.sum(np.hypot(*np.diff(gt[:, :2], axis=0).T)) == pytest.approx(499.5, abs=0.5)
    frames = list(log)
    t = np.array([f.t for f in frames])
    assert np.all(np.diff(t) > 0) and np.array_equal(t, log.ground_truth.t)
    assert all(np.isnan(f.points["radial_velocity"]).all() for f in frames)
    assert max(len(f.points) for f in frames) <= 180
    # error-free odometry: integrated with gtsam it reproduces the reference poses
    dr = integrate(gt[0], frames)
    assert np.abs(dr[:, :2] - gt[:, :2]).max() < 0.01
    # the default keeps yaw rates a robot can follow, at the price of the sideways jitter
    plain = list(open_log(path, odometry="scan_poses"))
    w = np.concatenate([f.odometry.w_radps for f in plain])
    assert np.percentile(np.abs(w), 99) <= 2.0 + 1e-9
    err = np.hypot(*(integrate(gt[0], plain)[:, :2] - gt[:, :2]).T)
    assert 0.0 < np.sqrt(np.mean(err**2)) < 1.0


@pytest.mark.parametrize("name,beams", [(CARMEN_INTEL, 180), (CARMEN_FREIBURG_079, 360)])
def test_consecutive_scans_overlap_under_reference_poses(name, beams):
    """Beam angles, laser frame and reference poses are right if consecutive scans projected with
    the reference poses land on each other (a mirrored or shifted beam fan would not)."""
    log = CarmenLog(real(name))
    gt = log.ground_truth.xyyaw
    medians = []
    prev = None
    for fr in log:
        if fr.index >= 60:
            break
        pts = to_world(fr, gt[fr.index])
        if prev is not None and len(pts) > 20:
            d, _ = cKDTree(prev).query(pts)
            medians.append(np.median(d))
        prev = pts
    assert np.median(medians) < 0.05
    # the beam fan spans 180 deg counter-clockwise from the right
    fr = next(iter(log))
    az = np.degrees(fr.points["azimuth"])
    assert az.min() >= -90.0 - 1e-9 and az.max() <= 90.0
    grid = (az + 90.0) / (180.0 / beams)
    assert np.allclose(grid, np.round(grid), atol=1e-6)


def test_intel_odom_lines_are_real_odometry():
    """The ODOM chain, re-anchored after each scan, is the robot's own odometry: it drifts from the
    reference by metres over 500 m (far more than the scan_poses odometry), yet each interval's
    motion is close to the reference one."""
    log = CarmenLog(real(CARMEN_INTEL))
    gt = log.ground_truth.xyyaw
    frames = list(log)
    dr = integrate(gt[0], frames)
    err = np.hypot(*(dr[:, :2] - gt[:, :2]).T)
    assert err.max() > 5.0
    # per-interval: compose from the reference pose at k-1 with frame k's odometry
    steps = []
    for k in range(1, len(frames)):
        one = integrate(gt[k - 1], frames[k : k + 1])[-1]
        steps.append(np.hypot(*(one[:2] - gt[k, :2])))
    step_len = np.hypot(*np.diff(gt[:, :2], axis=0).T)
    assert np.median(steps) < 0.2 * np.median(step_len)


# ---- synthetic logs -----------------------------------------------------------------------------


def flaser(ranges, pose, odom, t):
    return "FLASER %d %s %r %r %r %r %r %r %r host %r\n" % (
        len(ranges),
        " ".join(map(repr, ranges)),
        *pose,
        *odom,
        t,
        t,
    )


def write(tmp_path: Path, text: str, name="x.log") -> Path:
    p = tmp_path / name
    if name.endswith(".gz"):
        with gzip.open(p, "wt") as fh:
            fh.write(text)
    else:
        p.write_text(text)
    return p


def arc_log(n_scans=12, odom_per_scan=5, v=0.4, w=0.2, dt=0.1, equal_clock=False):
    """A robot on a circle (constant twist), odometry every dt, a scan every odom_per_scan."""
    lines = ["# synthetic\n", "PARAM robot_frontlaser_offset 0.0 host 0\n"]
    poses, times = [], []
    k = 0
    for i in range(n_scans * odom_per_scan + 1):
        t = i * dt
        p = gtsam.Pose2(0, 0, 0).compose(gtsam.Pose2.Expmap(np.array([v * t, 0, w * t])))
        pose = (p.x(), p.y(), p.theta())
        tt = 5.0 if equal_clock else t
        lines.append("ODOM %r %r %r %r %r 0 %r host %r\n" % (*pose, v, w, tt, tt))
        if i % odom_per_scan == 0:
            lines.append(flaser([1.0 + 0.01 * j for j in range(180)], pose, pose, tt))
            poses.append(pose)
            times.append(t)
            k += 1
    return "".join(lines), np.array(poses), np.array(times)


@pytest.mark.parametrize("mode", ["odom_lines", "scan_poses"])
def test_synthetic_arc_odometry_is_the_twist(tmp_path, mode):
    text, poses, times = arc_log()
    log = open_log(write(tmp_path, text, "arc.log.gz"), odometry=mode)
    frames = list(log)
    assert len(frames) == len(poses)
    assert np.allclose([f.t for f in frames], times)
    for f in frames[1:]:
        assert np.allclose(f.odometry.v_mps, 0.4, atol=1e-9) and np.allclose(f.odometry.w_radps, 0.2, atol=1e-9)
        assert np.all(f.odometry.t > f.t - 0.5 - 1e-9) and np.all(f.odometry.t <= f.t)
    assert np.allclose(integrate(poses[0], frames), poses, atol=1e-9)


def test_equal_clock_kept_in_file_order_and_made_increasing(tmp_path, caplog):
    text, poses, _ = arc_log(equal_clock=True)
    with caplog.at_level(logging.WARNING):
        log = open_log(write(tmp_path, text))
    frames = list(log)
    t = np.array([f.t for f in frames])
    assert np.all(np.diff(t) > 0)
    assert log.times_retimed == len(poses) - 1
    assert np.allclose(log.ground_truth.xyyaw, poses)  # file order, no reordering
    assert [r.levelno for r in caplog.records].count(logging.WARNING) == 1
    # odometry samples still integrate to the logged poses even though the clock was rebuilt
    assert np.allclose(integrate(poses[0], frames), poses, atol=1e-9)


def test_make_strictly_increasing_rule():
    t, n = make_strictly_increasing(np.array([0.0, 1.0, 0.5, 0.7, 2.0, 2.0]))
    assert n == 3
    assert np.allclose(t, [0.0, 1.0, 4 / 3, 5 / 3, 2.0, 3.0])  # spread, then median step 1.0


def test_sideways_step_is_reproduced(tmp_path):
    """Corrected logs hold sideways steps no unicycle makes; the samples still reach each pose."""
    poses = [(0.0, 0.0, 0.0), (0.5, 0.2, 0.1), (0.4, 0.6, 2.0), (0.0, 0.0, -3.0)]
    text = "".join(flaser([1.0] * 4, p, p, float(i)) for i, p in enumerate(poses))
    frames = list(
        open_log(
            write(tmp_path, text), odometry="scan_poses", max_yaw_rate_radps=math.inf, rotate_translate_rotate=True
        )
    )
    assert np.allclose(integrate(poses[0], frames)[:, :2], np.array(poses)[:, :2], atol=1e-5)


# ---- bad input ----------------------------------------------------------------------------------


def test_too_few_fields_names_file_and_line(tmp_path):
    text, _, _ = arc_log(n_scans=2)
    lines = text.splitlines(keepends=True)
    i = next(k for k, ln in enumerate(lines) if ln.startswith("FLASER"))
    lines[i] = " ".join(lines[i].split()[:150]) + "\n"
    p = write(tmp_path, "".join(lines))
    with pytest.raises(LogFormatError) as e:
        open_log(p)
    assert str(p) in str(e.value) and f"line {i + 1}" in str(e.value) and "too few fields" in str(e.value)
    p2 = write(tmp_path, "ODOM 1 2 3\n", "odom.log")
    with pytest.raises(LogFormatError, match=r"odom\.log, line 1: ODOM line has too few fields"):
        open_log(p2)


def test_empty_and_damaged(tmp_path):
    with pytest.raises(LogFormatError, match="empty log"):
        open_log(write(tmp_path, "# nothing\nPARAM a b\n"))
    text, _, _ = arc_log()
    p = write(tmp_path, text, "t.log.gz")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogFormatError, match="truncated or corrupt gzip"):
        list(open_log(p))
    with pytest.raises(LogFormatError, match="not a number"):
        open_log(write(tmp_path, flaser([1.0], (0, 0, 0), (0, 0, 0), 1.0).replace(" 1.0 host", " x1 host")))
    with pytest.raises(LogFormatError, match="unknown CARMEN reader option"):
        open_log(write(tmp_path, text), lasr="front")


_tokens = st.sampled_from(
    ["FLASER", "RLASER", "ODOM", "PARAM", "#", "2", "3", "-1", "0", "1.5", "nan", "inf", "1e308", "x", "", "180"]
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.one_of(
        st.text(max_size=300),
        st.lists(st.lists(_tokens, max_size=12).map(" ".join), max_size=12).map("\n".join),
    )
)
def test_fuzz_parser_gives_a_log_or_a_log_format_error(tmp_path, text):
    p = tmp_path / "fuzz.log"
    p.write_text(text, encoding="utf-8", errors="surrogatepass" if False else "replace")
    try:
        log = CarmenLog(p)
        for fr in log:
            assert fr.points is not None
    except LogFormatError as exc:
        assert str(p) in str(exc)


_num = st.floats(allow_nan=True, allow_infinity=True).map(repr)
_flaser = st.integers(0, 4).flatmap(
    lambda n: st.lists(_num, min_size=n + 7, max_size=n + 9).map(lambda xs, n=n: f"FLASER {n} " + " ".join(xs))
)
_odom = st.lists(_num, min_size=6, max_size=9).map(lambda xs: "ODOM " + " ".join(xs))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(st.one_of(_flaser, _odom), min_size=1, max_size=8).map("\n".join),
    st.sampled_from(["odom_lines", "scan_poses"]),
)
def test_fuzz_numeric_lines_give_a_log_or_a_log_format_error(tmp_path, text, mode):
    """Well-formed lines with any floats (huge, tiny, inf, nan, equal or backward times)."""
    p = tmp_path / "numbers.log"
    p.write_text(text)
    try:
        for fr in CarmenLog(p, odometry=mode):
            assert np.all(np.diff(fr.odometry.t) > 0)
    except LogFormatError as exc:
        assert str(p) in str(exc)


# ---- odometry corruption ------------------------------------------------------------------------


def test_corruption_scale_and_heading_drift_per_metre(tmp_path):
    """On a straight 10 m run, 2 % scale and 0.1 deg/m give 10.2 m and 1 deg of heading error."""
    poses = [(0.1 * i, 0.0, 0.0) for i in range(101)]
    text = "".join(flaser([1.0] * 4, p, p, 0.5 * i) for i, p in enumerate(poses))
    base = open_log(write(tmp_path, text), odometry="scan_poses", odometry_rate_hz=None)
    bad = corrupt_odometry(base, scale_error=0.02, heading_drift_deg_per_m=0.1, speed_sigma=0.0, yaw_rate_sigma=0.0)
    frames = list(bad)
    dist = sum(float(np.sum(f.odometry.v_mps)) * 0.5 for f in frames)
    assert dist == pytest.approx(10.2, rel=1e-6)
    end = integrate((0, 0, 0), frames)[-1]
    assert math.degrees(end[2]) == pytest.approx(1.0, rel=1e-6)
    assert bad.ground_truth is base.ground_truth and len(bad) == len(base)


def test_corruption_is_seeded_and_reachable_from_open_log(tmp_path):
    text, _, _ = arc_log()
    p = write(tmp_path, text)
    a = [f.odometry.v_mps for f in open_log(p, corrupt={"seed": 3, "speed_sigma": 0.05})]
    b = [f.odometry.v_mps for f in open_log(p, corrupt={"seed": 3, "speed_sigma": 0.05})]
    c = [f.odometry.v_mps for f in open_log(p, corrupt={"seed": 4, "speed_sigma": 0.05})]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    noise = np.concatenate(a[1:]) - 1.02 * 0.4
    assert np.std(noise) == pytest.approx(0.05, rel=0.3)
    with pytest.raises(LogFormatError, match="scale_eror"):
        open_log(p, corrupt={"scale_eror": 0.02})


# ---- broken clocks on real logs ----------------------------------------------------------------


def _break_clock(src: Path, dst: Path, kind: str) -> Path:
    """Rewrite every timestamp of a real log: ``zero`` sets them to 0; ``g`` prints them with
    ``%g`` as absolute times (10,000 s resolution), with a rounding boundary 100 s into the log."""
    with gzip.open(src, "rt") as fi, open(dst, "w") as fo:
        for line in fi:
            tok = line.split()
            if tok and tok[0] in ("FLASER", "ODOM"):
                i = 7 if tok[0] == "ODOM" else 8 + int(tok[1])
                for j in (i, i + 2):
                    tok[j] = "0" if kind == "zero" else "%g" % (float(tok[j]) + 1.134865e9 - 100.0)
                line = " ".join(tok) + "\n"
            fo.write(line)
    return dst


@pytest.mark.slow
@pytest.mark.parametrize("name", [CARMEN_INTEL, CARMEN_FREIBURG_079])
def test_broken_clock_runs_like_the_original(name, tmp_path, caplog):
    """Every timestamp 0, or printed with %g: the log is timed by line order with one warning,
    no odometry is lost (dead reckoning within 10 % of the original's ATE), the filter does no
    more work than on the original (its cost follows the samples, not the span), and SLAM on the
    scan poses with the issue's corruption (2 %, 0.1 deg/m) stays within 10 % of the original's.

    SLAM is compared on the corrupted scan poses, not on the raw ODOM lines: on intel's raw
    odometry (8 m ATE over 80 scans) SLAM does not converge on either clock, and two failures
    differ by chance."""
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.eval.trajectory import ate, to_evo

    src, n = real(name), 80
    cfg = load_config(overrides={"frontend": {"source": "points"}})
    corrupt = {"scale_error": 0.02, "heading_drift_deg_per_m": 0.1, "seed": 0}
    out = {}
    for kind in ("original", "zero", "g"):
        path = src if kind == "original" else _break_clock(src, tmp_path / f"{kind}.log", kind)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            lg = open_log(path)
        assert lg.clock_broken == (kind != "original")
        if kind != "original":
            assert [r.getMessage() for r in caplog.records if "clock is broken" in r.getMessage()] != []
            assert len([r for r in caplog.records if r.levelno >= logging.WARNING]) == 1
        gt = lg.ground_truth
        ref = to_evo(type(gt)(gt.t[:n], gt.x[:n], gt.y[:n], gt.yaw[:n]))
        res = SlamPipeline(cfg).run(lg, progress=False, max_frames=n)
        assert res.error is None and res.counts["frames"] == n
        corrupted = SlamPipeline(cfg).run(
            open_log(path, odometry="scan_poses", corrupt=corrupt), progress=False, max_frames=n
        )
        assert corrupted.error is None and corrupted.counts["frames"] == n
        out[kind] = (
            ate(ref, to_evo(res.odometry), how="se2")["rmse"],
            ate(ref, to_evo(corrupted.slam), how="se2")["rmse"],
            res.ekf_stats["predictions"],
        )
        print(f"{name} {kind} clock, first {n} scans: ATE odometry, SLAM (corrupted), EKF steps: {out[kind]}")
    odo0, slam0, cost0 = out["original"]
    for kind in ("zero", "g"):
        odo, slam, cost = out[kind]
        # the original's irregular clock (ODOM lines 1 ms apart) caps some yaw rates: evenly timed
        # odometry may be better, never more than 10 % worse
        assert odo < 1.1 * odo0
        assert slam < 1.1 * slam0
        # at most a few times the original's prediction steps (freiburg logs odometry faster than
        # the nominal 5 Hz, so its line-order span is longer), never the 10,000 s gaps
        assert cost < 3 * cost0
