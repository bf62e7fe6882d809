"""Odometry EKF and wheel dead reckoning, against physics, ground truth, gtsam and evo.

The measurement streams are built here from exact piecewise-constant (v, w) truth, with the
error model of the simulator's scenarios (wheel scale error, yaw-rate bias, white noise) and a
radar ego-velocity of the front-end's noise level (0.03 m/s per axis) through the mount.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from radarslam.backend.ekf import EkfConfig, EkfRun, OdometryEKF, run_ekf
from radarslam.backend.odometry import TimestampError, integrate_wheel_odometry
from radarslam.errors import LogFormatError, RadarSlamError
from radarslam.geometry import wrap_angle
from radarslam.types import Frame, ImuSamples, OdometrySamples, Trajectory2D

DEG = math.pi / 180.0


# ---- synthetic logs ---------------------------------------------------------------------------
@dataclass
class SynthLog:
    frames: list[Frame]
    ego: list[tuple[np.ndarray, np.ndarray] | None]
    truth: Trajectory2D  # at the frame times
    odometry: OdometrySamples  # all wheel samples
    mount: tuple[float, float, float]
    v_true: np.ndarray  # (N,) at frame times
    w_true: np.ndarray


def truth_at(segments, times, start=(0.0, 0.0, 0.0)):
    """Exact pose and (v, w) for piecewise-constant segments [(duration_s, v_mps, w_radps)]."""
    t_edges = np.concatenate([[0.0], np.cumsum([s[0] for s in segments])])
    starts = [np.array(start, float)]
    for d, v, w in segments:
        x, y, yaw = starts[-1]
        dyaw = w * d
        chord = v * d * np.sinc(dyaw / (2 * np.pi))
        starts.append(
            np.array([x + chord * math.cos(yaw + dyaw / 2), y + chord * math.sin(yaw + dyaw / 2), yaw + dyaw])
        )
    times = np.asarray(times, float)
    k = np.clip(np.searchsorted(t_edges, times, side="right") - 1, 0, len(segments) - 1)
    seg = np.array(segments, float)
    v, w = seg[k, 1], seg[k, 2]
    tau = times - t_edges[k]
    s0 = np.array(starts)[k]
    dyaw = w * tau
    chord = v * tau * np.sinc(dyaw / (2 * np.pi))
    h = s0[:, 2] + dyaw / 2
    pose = np.column_stack([s0[:, 0] + chord * np.cos(h), s0[:, 1] + chord * np.sin(h), s0[:, 2] + dyaw])
    return pose, v, w


def make_log(
    segments,
    *,
    seed=0,
    scale=0.02,
    bias_degps=0.1,
    speed_sigma=0.01,
    yaw_rate_sigma_degps=0.5,
    radar_sigma=0.03,
    mount=(0.15, 0.0, 0.0),
    odo_rate=50.0,
    frame_rate=20.0,
    wheels=True,
    gyro=None,  # (rate_hz, bias_degps, sigma_degps)
    radar_dropout=0.0,
) -> SynthLog:
    rng = np.random.default_rng(seed)
    duration = sum(s[0] for s in segments)
    t_frames = np.arange(0.0, duration + 1e-9, 1.0 / frame_rate)
    pose_f, v_f, w_f = truth_at(segments, t_frames)
    t_odo = np.arange(0.0, duration + 1e-9, 1.0 / odo_rate)
    _, v_o, w_o = truth_at(segments, t_odo)
    odo = OdometrySamples(
        t_odo,
        (1 + scale) * v_o + rng.normal(0, speed_sigma, t_odo.size),
        w_o + bias_degps * DEG + rng.normal(0, yaw_rate_sigma_degps * DEG, t_odo.size),
    )
    imu_all = None
    if gyro is not None:
        rate, gb, gs = gyro
        t_imu = np.arange(0.0, duration + 1e-9, 1.0 / rate) + 0.5 / rate  # offset from the wheel clock
        t_imu = t_imu[t_imu <= duration]
        _, _, w_i = truth_at(segments, t_imu)
        imu_all = ImuSamples(t_imu, w_i + gb * DEG + rng.normal(0, gs * DEG, t_imu.size))
    lx, ly, myaw = mount
    c, s = math.cos(myaw), math.sin(myaw)
    frames, ego = [], []
    t_prev = -np.inf
    for j, tf in enumerate(t_frames):
        sel = (t_odo > t_prev) & (t_odo <= tf + 1e-12)
        fo = OdometrySamples(odo.t[sel], odo.v_mps[sel], odo.w_radps[sel]) if wheels else OdometrySamples()
        fi = None
        if imu_all is not None:
            si = (imu_all.t > t_prev) & (imu_all.t <= tf + 1e-12)
            fi = ImuSamples(imu_all.t[si], imu_all.yaw_rate_radps[si])
        frames.append(Frame(index=j, t=float(tf), odometry=fo, imu=fi, T_world_robot_true=pose_f[j]))
        vr = np.array([v_f[j] - w_f[j] * ly, w_f[j] * lx])
        vr = np.array([[c, s], [-s, c]]) @ vr + rng.normal(0, radar_sigma, 2)
        ego.append(None if rng.random() < radar_dropout else (vr, np.eye(2) * radar_sigma**2))
        t_prev = tf
    truth = Trajectory2D(t_frames, pose_f[:, 0], pose_f[:, 1], wrap_angle(pose_f[:, 2]))
    return SynthLog(frames, ego, truth, odo if wheels else OdometrySamples(), mount, v_f, w_f)


def corridor_segments(n_laps=1):
    """Straight 10 m at 0.4 m/s, turn 180 deg at 30 deg/s, back, turn: like scenarios/corridor."""
    lap = [(25.0, 0.4, 0.0), (6.0, 0.0, 30 * DEG), (25.0, 0.4, 0.0), (6.0, 0.0, 30 * DEG)]
    return [(2.0, 0.0, 0.0)] + lap * n_laps


def loop_segments():
    """A rectangle with arcs at the corners."""
    side = [(20.0, 0.4, 0.0), (math.pi / 2 * 1.0 / 0.3, 0.3, 0.3)]  # 8 m, quarter arc r = 1 m
    return [(2.0, 0.0, 0.0)] + side * 4


# ---- evo helpers ---------------------------------------------------------------------------------
def to_evo(traj: Trajectory2D):
    from evo.core.trajectory import PoseTrajectory3D

    z = np.zeros_like(traj.x)
    q = np.column_stack([np.cos(traj.yaw / 2), z, z, np.sin(traj.yaw / 2)])
    return PoseTrajectory3D(
        positions_xyz=np.column_stack([traj.x, traj.y, z]), orientations_quat_wxyz=q, timestamps=traj.t
    )


def evo_rpe_1m(ref: Trajectory2D, est: Trajectory2D) -> float:
    from evo.core import metrics, sync

    r, e = sync.associate_trajectories(to_evo(ref), to_evo(est), max_diff=1e-3)
    m = metrics.RPE(metrics.PoseRelation.translation_part, delta=1.0, delta_unit=metrics.Unit.meters, all_pairs=True)
    m.process_data((r, e))
    return float(m.get_statistic(metrics.StatisticsType.rmse))


# ---- dead reckoning ------------------------------------------------------------------------------
def test_dead_reckoning_matches_gtsam_exponential_map():
    """Noise-free constant-twist intervals composed with gtsam Pose2.Expmap (the exact arc)."""
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.03, 200))
    v = rng.uniform(-0.5, 1.0, t.size)
    w = rng.uniform(-1.0, 1.0, t.size)
    start = (1.0, -2.0, 0.3)
    query = np.sort(rng.uniform(t[0] - 0.1, t[-1] + 0.05, 50))
    traj = integrate_wheel_odometry(OdometrySamples(t, v, w), start, query)
    for k, tq in enumerate(query):
        pose = gtsam.Pose2(*start)
        for i in range(t.size):
            if t[i] >= tq:
                break
            dt = min(t[i + 1], tq) - t[i] if i + 1 < t.size else tq - t[i]
            pose = pose.compose(gtsam.Pose2.Expmap(np.array([v[i] * dt, 0.0, w[i] * dt])))
        assert traj.x[k] == pytest.approx(pose.x(), abs=1e-9)
        assert traj.y[k] == pytest.approx(pose.y(), abs=1e-9)
        assert wrap_angle(traj.yaw[k] - pose.theta()) == pytest.approx(0.0, abs=1e-9)


def test_dead_reckoning_drifts_by_the_scale_error():
    log = make_log([(20.0, 0.5, 0.0)], speed_sigma=0.0, yaw_rate_sigma_degps=0.0, bias_degps=0.0, scale=0.02)
    traj = integrate_wheel_odometry(log.odometry, (0, 0, 0), log.truth.t)
    assert traj.x[-1] == pytest.approx(1.02 * log.truth.x[-1], rel=1e-9)


@pytest.mark.parametrize("bad", ["duplicate", "reversed"])
def test_bad_timestamps_raise_clear_errors(bad):
    t = np.array([0.0, 0.01, 0.02, 0.03])
    t[2] = t[1] if bad == "duplicate" else 0.005
    samples = OdometrySamples(t, np.zeros(4), np.zeros(4))
    with pytest.raises(TimestampError, match=r"odometry stream: timestamp .* not after"):
        integrate_wheel_odometry(samples)
    ekf = OdometryEKF(EkfConfig())
    with pytest.raises(ValueError, match="odometry stream"):
        ekf.process_odometry(samples)
    # across calls: a radar time repeated, an IMU sample older than the filter time
    ekf = OdometryEKF(EkfConfig())
    ekf.update_radar_velocity(1.0, None)
    with pytest.raises(RadarSlamError, match=r"radar stream: timestamp 1.0 s .*duplicate"):
        ekf.update_radar_velocity(1.0, None)
    with pytest.raises(RadarSlamError, match="imu stream"):
        ekf.process_imu(ImuSamples(np.array([0.5]), np.array([0.0])))
    # the runner names the log and the frame
    log = make_log([(2.0, 0.4, 0.0)])
    f = log.frames[5]
    f.odometry = OdometrySamples(f.odometry.t[::-1].copy(), f.odometry.v_mps, f.odometry.w_radps)
    with pytest.raises(LogFormatError, match=r"corridor.log, frame 5: odometry stream"):
        run_ekf(log.frames, log.ego, source="corridor.log")


# ---- radar measurement model -----------------------------------------------------------------------
def test_lever_arm_residuals_zero_mean_with_it_and_biased_by_w_l_without():
    """Rotation in place at 30 deg/s, radar 0.15 m ahead: lateral radar velocity = w l_x = 0.079 m/s."""
    w = 30 * DEG
    log = make_log([(1.0, 0.0, 0.0), (12.0, 0.0, w), (1.0, 0.0, 0.0), (12.0, 0.0, -w)], seed=1)
    rotating = np.abs(log.w_true) > 0
    res = {}
    for name, mount in (("with", log.mount), ("without", (0.0, 0.0, 0.0))):
        ekf = OdometryEKF(EkfConfig(), radar_mount=mount)
        y = []
        for frame, ev, wt in zip(log.frames, log.ego, log.w_true):
            ekf.process_frame_inputs(frame.odometry, frame.imu)
            ekf.update_radar_velocity(frame.t, *ev)
            y.append(ekf.last_radar_innovation[0] * np.sign(wt) if wt else np.zeros(2))
        res[name] = np.array(y)[rotating]
    n = int(rotating.sum())
    tol = 4 * 0.03 / math.sqrt(n)  # 4 sigma of the mean of n frames of white 0.03 m/s noise
    assert np.abs(res["with"].mean(axis=0)).max() < tol
    # without the lever arm the lateral residual carries w l_x (sign folded with the turn direction)
    assert res["without"][:, 1].mean() == pytest.approx(w * 0.15, abs=tol)
    assert abs(res["without"][:, 0].mean()) < tol


def test_radar_velocity_through_a_rotated_offset_mount():
    """A mount with yaw and lateral offset: the filter's speed estimate follows the radar, not the wheels."""
    mount = (0.2, -0.1, 40 * DEG)
    log = make_log([(2.0, 0.0, 0.0), (20.0, 0.5, 0.1), (10.0, 0.3, -0.2)], mount=mount, scale=0.05, seed=2)
    ekf = OdometryEKF(EkfConfig(), radar_mount=mount)
    for frame, ev in zip(log.frames, log.ego):
        ekf.process_frame_inputs(frame.odometry, frame.imu)
        assert ekf.update_radar_velocity(frame.t, *ev) or ekf.stats["radar_rejected"] < 5
    assert ekf.scale == pytest.approx(0.05, abs=0.005)
    assert ekf.stats["radar_rejected"] <= 0.01 * len(log.frames)


def test_gate_rejects_outliers_and_missing_ego_velocity_is_no_update():
    log = make_log(corridor_segments()[:2], seed=4)
    ekf = OdometryEKF(EkfConfig(), radar_mount=log.mount)
    for frame, ev in zip(log.frames[:-1], log.ego[:-1]):
        ekf.process_frame_inputs(frame.odometry, frame.imu)
        ekf.update_radar_velocity(frame.t, *ev)
    before = ekf.stats
    last = log.frames[-1]
    ekf.process_frame_inputs(last.odometry, last.imu)
    x0, P0 = ekf.state, ekf.state_cov
    # a 1 m/s error (a moving object taken for the static scene) is far outside the gate
    accepted = ekf.update_radar_velocity(last.t, log.ego[-1][0] + np.array([1.0, 0.0]), log.ego[-1][1])
    assert not accepted
    assert ekf.stats["radar_rejected"] == before["radar_rejected"] + 1
    np.testing.assert_array_equal(ekf.state, x0)
    np.testing.assert_array_equal(ekf.state_cov, P0)
    # no ego-velocity: prediction only, counted as missing
    ekf.update_radar_velocity(last.t + 0.05, None)
    assert ekf.stats["radar_missing"] == before["radar_missing"] + 1
    assert ekf.stats["radar_accepted"] == before["radar_accepted"]
    assert before["radar_rejected"] <= 0.01 * before["radar_accepted"]
    # a degenerate front-end fit (NaN covariance) is skipped and counted, a zero one is floored
    assert not ekf.update_radar_velocity(last.t + 0.10, log.ego[-1][0], np.full((2, 2), np.nan))
    assert ekf.stats["radar_invalid"] == 1
    v_true = np.array([log.v_true[-1], 0.15 * log.w_true[-1]])
    assert ekf.update_radar_velocity(last.t + 0.15, v_true, np.zeros((2, 2)))
    with pytest.raises(RadarSlamError, match="without a covariance"):
        ekf.update_radar_velocity(last.t + 0.2, log.ego[-1][0], None)


# ---- accuracy and consistency against ground truth ------------------------------------------------
def pose_errors(traj: Trajectory2D, truth: Trajectory2D) -> np.ndarray:
    """(N, 3) xi = Logmap(T_est^-1 T_true) through gtsam: the convention of the EKF's pose covariance."""
    return np.array(
        [gtsam.Pose2.Logmap(gtsam.Pose2(*e).between(gtsam.Pose2(*t))) for e, t in zip(traj.xyyaw, truth.xyyaw)]
    ).reshape(-1, 3)


def nees_pose(traj: Trajectory2D, covs: np.ndarray, truth: Trajectory2D) -> np.ndarray:
    e = pose_errors(traj, truth)
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(covs), e)


def test_covariance_stays_symmetric_positive_definite():
    log = make_log(corridor_segments()[:3], seed=6, radar_dropout=0.2)
    ekf = OdometryEKF(EkfConfig(), radar_mount=log.mount)
    for k, (frame, ev) in enumerate(zip(log.frames, log.ego)):
        ekf.process_frame_inputs(frame.odometry, frame.imu)
        ekf.update_radar_velocity(frame.t, *(ev or (None,)))
        P = ekf.state_cov
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P[:8, :8]).min() > 0
        assert np.linalg.eigvalsh(P).min() > -1e-12 * np.abs(P).max()  # the clone makes P singular at a keyframe
        if k > 0:
            assert np.linalg.eigvalsh(ekf.increment_since_keyframe()[1]).min() > 0
        if k % 40 == 0:
            ekf.mark_keyframe()
            np.testing.assert_array_equal(ekf.increment_since_keyframe()[0], np.zeros(3))
    assert ekf.stats["radar_missing"] > 0


def test_keyframe_increment_covariance_matches_monte_carlo_errors_in_gtsam_tangent():
    """Over independent runs, xi = Logmap(delta_est^-1 delta_true) has the reported covariance."""
    segments = [(1.0, 0.0, 0.0), (6.0, 0.4, 0.0), (3.0, 0.0, 30 * DEG), (6.0, 0.4, 0.1)]
    k0, k1 = 60, 300  # keyframes at 3 s and 15 s
    nees = []
    for seed in range(40):
        log = make_log(segments, seed=100 + seed)
        ekf = OdometryEKF(EkfConfig(), radar_mount=log.mount)
        for k, (frame, ev) in enumerate(zip(log.frames[: k1 + 1], log.ego)):
            ekf.process_frame_inputs(frame.odometry, frame.imu)
            ekf.update_radar_velocity(frame.t, *ev)
            if k == k0:
                ekf.mark_keyframe()
        delta, cov = ekf.increment_since_keyframe()
        tr = log.truth.xyyaw
        true_between = gtsam.Pose2(*tr[k0]).between(gtsam.Pose2(*tr[k1]))
        xi = gtsam.Pose2.Logmap(gtsam.Pose2(*delta).between(true_between))
        nees.append(xi @ np.linalg.solve(cov, xi))
    total = float(np.sum(nees))
    lo, hi = chi2.ppf([0.005, 0.995], df=3 * len(nees))
    assert lo <= total <= hi, f"mean increment NEES {total / len(nees):.2f} (expected 3)"


# ---- the simulated logs (radarslam.datasets) --------------------------------------------------------
def sim_run(name, config=None, n=None, **update):
    """EKF and wheel dead reckoning on a shipped scenario; radar ego-velocity = truth + 0.03 m/s."""
    from radarslam.datasets.scenario import load_scenario
    from radarslam.datasets.simulator import Simulator

    sc = load_scenario(SCENARIO_DIR / f"{name}.yaml")
    sim = Simulator(sc.model_copy(update=update) if update else sc, with_cubes=False)
    n = len(sim) if n is None else min(n, len(sim))
    frames = [Frame(index=i, t=float(sim.frame_times_s[i]), odometry=sim.odometry(i), imu=sim.imu(i)) for i in range(n)]
    gt = sim.ground_truth
    truth = Trajectory2D(gt.t[:n], gt.x[:n], gt.y[:n], gt.yaw[:n])
    v, w = sim.motion.twist(truth.t)
    lx, ly, myaw = sim.radar_mount
    c, s_ = math.cos(myaw), math.sin(myaw)
    vr = np.column_stack([v - w * ly, w * lx]) @ np.array([[c, s_], [-s_, c]]).T
    vr += np.random.default_rng(1).normal(0.0, RADAR_SIGMA, vr.shape)
    ego = [(z, np.eye(2) * RADAR_SIGMA**2) for z in vr]
    hist = EkfRun(truth, np.zeros((0, 3, 3)), {})
    run_ekf(frames, ego, config=config, radar_mount=sim.radar_mount, start_pose=truth.xyyaw[0], history=hist)
    odo = [f.odometry for f in frames if len(f.odometry)]
    samples = (
        OdometrySamples(*(np.concatenate([getattr(o, k) for o in odo]) for k in ("t", "v_mps", "w_radps")))
        if odo
        else OdometrySamples()
    )
    wheel = integrate_wheel_odometry(samples, truth.xyyaw[0], truth.t)
    return hist, truth, wheel, v


SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
RADAR_SIGMA = 0.03


@pytest.fixture(scope="module", params=["corridor", "loop"])
def sim_case(request):
    return (request.param, *sim_run(request.param))


def test_sim_pose_nees_within_95_percent_bounds(sim_case):
    name, run, truth, wheel, _ = sim_case
    nees = nees_pose(run.trajectory, run.covariances, truth)[1:]
    lo, hi = chi2.ppf([0.025, 0.975], df=3)
    inside = np.mean((nees >= lo) & (nees <= hi))
    assert inside >= 0.90, f"{name}: NEES inside the 95% bounds for {inside:.1%} of frames"


def test_sim_segment_error_is_3x_below_wheel_odometry(sim_case):
    """evo RPE over 1 m: the scale error the radar removes (2 % = 20 mm per metre for the wheels)."""
    name, run, truth, wheel, _ = sim_case
    rpe_ekf, rpe_wheel = evo_rpe_1m(truth, run.trajectory), evo_rpe_1m(truth, wheel)
    assert rpe_wheel == pytest.approx(0.02, rel=0.15)  # the wheels' error is the scale error
    assert rpe_ekf * 3 <= rpe_wheel, f"{name}: RPE EKF {rpe_ekf * 1e3:.1f} mm vs wheels {rpe_wheel * 1e3:.1f} mm"


def test_sim_scale_converges_at_the_cramer_rao_rate(sim_case):
    """The scale is observed only through v_x: sigma_s(t) ~ sigma_radar / (v sqrt(n_frames moving))."""
    name, run, truth, wheel, v_true = sim_case
    err = run.scale - 0.02
    after = truth.t >= 30.0
    assert np.all(np.abs(err[after]) <= 3 * run.scale_sigma[after]), f"{name}: scale error outside 3 sigma"
    k30 = int(np.searchsorted(truth.t, 30.0))
    moving = v_true[: k30 + 1] > 0
    crb = RADAR_SIGMA / math.sqrt(np.sum(v_true[: k30 + 1][moving] ** 2))
    assert 0.9 * crb <= run.scale_sigma[k30] <= 1.25 * crb, (run.scale_sigma[k30], crb)
    assert abs(err[-1]) < 0.003  # at the end of the log (75 s / 164 s)


def test_no_wheel_mode_runs_on_radar_and_gyro_and_is_consistent():
    """The corridor with the wheels off and a gyro (bias 0.05 deg/s, 0.2 deg/s white)."""
    from radarslam.datasets.scenario import ImuSpec

    imu = ImuSpec(rate=100, yaw_rate_bias=0.05, yaw_rate_sigma=0.2)
    run, truth, _, _ = sim_run("corridor", EkfConfig(use_wheels=False), n=600, wheel_odometry=False, imu=imu)
    stats = run.stats
    assert stats["odometry_updates"] == 0 and stats["gyro_updates"] >= 100 * (truth.t[-1] - 0.5)
    assert stats["radar_accepted"] >= 0.98 * len(truth)
    nees = nees_pose(run.trajectory, run.covariances, truth)[1:]
    assert np.mean(nees <= chi2.ppf(0.975, df=3)) >= 0.90
    # the along-track error is radar noise integrated: 0.03 m/s white at 20 Hz over 30 s ~ 7 mm
    assert abs(run.trajectory.x[-1] - truth.x[-1]) < 5 * RADAR_SIGMA * math.sqrt(truth.t[-1] * 0.05)


def test_smoke_gyro_log_runs_without_wheels():
    run, truth, _, _ = sim_run("smoke_gyro", EkfConfig(use_wheels=False))
    assert run.stats["odometry_updates"] == 0 and run.stats["gyro_updates"] > 0
    final_err = np.hypot(run.trajectory.x[-1] - truth.x[-1], run.trajectory.y[-1] - truth.y[-1])
    assert final_err <= 3 * math.sqrt(np.trace(run.covariances[-1][:2, :2]))


def test_schmidt_update_changes_only_the_poses():
    """Measurements see only the twist / calibration block, so its estimate is the same whether
    or not the poses are corrected; the poses differ (the full update moves them backwards)."""
    log = make_log(corridor_segments()[:3], seed=9)
    filters = [OdometryEKF(EkfConfig(correct_pose=c), radar_mount=log.mount) for c in (False, True)]
    for frame, ev in zip(log.frames, log.ego):
        for ekf in filters:
            ekf.process_frame_inputs(frame.odometry, frame.imu)
            ekf.update_radar_velocity(frame.t, *ev)
    schmidt, full = filters
    np.testing.assert_allclose(schmidt.state[3:8], full.state[3:8], rtol=0, atol=1e-9)
    np.testing.assert_allclose(schmidt.state_cov[3:8, 3:8], full.state_cov[3:8, 3:8], rtol=1e-6, atol=1e-15)
    assert np.abs(schmidt.pose - full.pose).max() > 1e-4
    # the zero-gain poses are less certain than the optimally corrected ones
    assert np.trace(schmidt.pose_cov) > np.trace(full.pose_cov)


def test_a_paused_recording_costs_no_more_than_a_short_gap(monkeypatch):
    """An hour-long gap between two samples (a paused recording, a broken clock) is predicted
    with as many steps as a short gap, and a straight drive still ends v * T ahead."""
    calls = []
    real_step = OdometryEKF._predict_step
    monkeypatch.setattr(OdometryEKF, "_predict_step", lambda self, dt: (calls.append(dt), real_step(self, dt)))
    cost = {}
    for gap_s in (10.0, 3600.0):
        calls.clear()
        ekf = OdometryEKF(EkfConfig(pin_scale_without_aiding=True))
        ekf.process_odometry(OdometrySamples(np.array([0.0]), np.array([0.5]), np.array([0.0])))
        ekf.predict_to(gap_s)
        cost[gap_s] = len(calls)
        assert ekf.pose[0] == pytest.approx(0.5 * gap_s, rel=1e-3)
        assert np.all(np.isfinite(ekf.pose_cov))
    assert cost[3600.0] <= cost[10.0]
