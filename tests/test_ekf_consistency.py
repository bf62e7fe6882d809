"""Pose consistency of the odometry EKF when the heading drifts far (unobservable yaw-rate bias).

The wheel yaw-rate bias is barely observable (radar lateral velocity w l_x), so the heading error
grows to tens of degrees and the true trajectory lies on an arc around the estimate. The filter
keeps the pose error in the SE(2) tangent (``T_true = Exp(xi) T_est``), where that arc is a
Gaussian; these tests check it against ground truth and gtsam's Lie-group maps.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2
from test_ekf import loop_segments, make_log, nees_pose, pose_errors, sim_run

from radarslam.backend.ekf import EkfConfig, OdometryEKF

DEG = math.pi / 180.0


@pytest.mark.parametrize("name", ["corridor", "loop"])
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_seeds_pose_nees_within_95_percent_bounds(name, seed):
    """The shipped scenarios on five more seeds (the loop: 4 turns in place, heading drift 15-20 deg)."""
    run, truth, _, _ = sim_run(name, seed=seed)
    nees = nees_pose(run.trajectory, run.covariances, truth)[1:]
    lo, hi = chi2.ppf([0.025, 0.975], df=3)
    inside = float(np.mean((nees >= lo) & (nees <= hi)))
    final_yaw_err = abs(pose_errors(run.trajectory, truth)[-1, 2]) / DEG
    assert inside >= 0.90, (
        f"{name} seed {seed}: NEES inside 95 % bounds for {inside:.1%} (final heading error {final_yaw_err:.1f} deg)"
    )


def test_monte_carlo_nees_with_a_large_bias_drawn_from_the_prior():
    """Bias drawn from a 0.5 deg/s prior (heading errors up to ~50 deg over 100 s): the sum of the
    final pose NEES over the runs lies in its chi-square(3 n) 99 % interval."""
    # the synthetic radar's v_y is exact (no front-end offset), and the filter is told so: the
    # lever arm then observes the bias, whose prior is 5x the default here
    cfg = EkfConfig(
        init_yaw_rate_bias_sigma_degps=0.5,
        radar_vy_bias_sigma_mps=0.0,
        radar_vy_scale_sigma=0.0,
        radar_updates_yaw_rate_biases=True,
    )
    rng = np.random.default_rng(7)
    nees, yaw_errs = [], []
    for k in range(16):
        bias = float(rng.normal(0.0, 0.5))
        log = make_log(loop_segments(), seed=200 + k, bias_degps=bias)
        ekf = OdometryEKF(cfg, radar_mount=log.mount)
        for frame, ev in zip(log.frames, log.ego):
            ekf.process_frame_inputs(frame.odometry, frame.imu)
            ekf.update_radar_velocity(frame.t, *ev)
        true_pose = gtsam.Pose2(*log.truth.xyyaw[-1])
        xi = gtsam.Pose2.Logmap(gtsam.Pose2(*ekf.pose).between(true_pose))
        nees.append(float(xi @ np.linalg.solve(ekf.pose_cov, xi)))
        yaw_errs.append(abs(xi[2]) / DEG)
    lo, hi = chi2.ppf([0.005, 0.995], df=3 * len(nees))
    assert max(yaw_errs) > 30.0  # the regime this test is about: far from linear in Cartesian terms
    assert lo <= sum(nees) <= hi, (
        f"mean final NEES {np.mean(nees):.2f} (expected 3), heading errors {np.round(yaw_errs, 1)}"
    )


def test_prediction_moves_the_world_error_by_the_adjoint_of_the_twist_error():
    """A twist error (dv, dw) over a step shifts T by Exp(Ad(T) (dv dt, 0, dw dt)) T (gtsam), which
    is what the filter's F says: compare the state prediction of two filters one twist apart."""
    dv, dw, dt = 1e-4, 1e-4, 0.02
    a = OdometryEKF(EkfConfig(), start_pose=(3.0, -2.0, 0.7), start_time_s=0.0)
    b = OdometryEKF(EkfConfig(), start_pose=(3.0, -2.0, 0.7), start_time_s=0.0)
    for f, (v, w) in ((a, (0.5, 0.3)), (b, (0.5 + dv, 0.3 + dw))):
        f._kf.x[3], f._kf.x[4] = v, w
        f.predict_to(dt)
    eta = gtsam.Pose2(*b.pose).compose(gtsam.Pose2(*a.pose).inverse())
    xi = gtsam.Pose2.Logmap(eta)
    F = a._kf.F
    np.testing.assert_allclose(xi, F[0:3, 3:5] @ np.array([dv, dw]), rtol=2e-3, atol=1e-10)
    T_mid = gtsam.Pose2(
        3.0 + 0.25 * dt * math.cos(0.7 + 0.15 * dt), -2.0 + 0.25 * dt * math.sin(0.7 + 0.15 * dt), 0.7 + 0.15 * dt
    )
    np.testing.assert_allclose(F[0:3, 3:5] / dt, T_mid.AdjointMap()[:, [0, 2]], atol=1e-12)


# ---- the radar's own scale error (consider parameter) ------------------------------------------------
def _run(log, cfg):
    ekf = OdometryEKF(cfg, radar_mount=log.mount)
    for frame, ev in zip(log.frames, log.ego):
        ekf.process_frame_inputs(frame.odometry, frame.imu)
        ekf.update_radar_velocity(frame.t, *(ev or (None,)))
    return ekf


def _scaled(log, e):
    """The same log with the radar ego-velocity scaled by (1 + e), as a biased front-end would."""
    log.ego = [None if ev is None else ((1.0 + e) * ev[0], ev[1]) for ev in log.ego]
    return log


def test_radar_scale_error_goes_unseen_into_the_wheel_scale_and_its_sigma_covers_it():
    """Wheels and radar see only the ratio of their scales: with the radar 0.4 % slow the scale
    converges to (1 + s) / (1 - 0.004) - 1, and only the variance with the radar's scale error
    (wheel_scale_sigma) covers the error against the truth."""
    e = -0.004
    log = _scaled(make_log([(2.0, 0.0, 0.0), (60.0, 0.5, 0.0)], seed=11, radar_sigma=0.01), e)
    ekf = _run(log, EkfConfig())
    ratio = 1.02 / (1.0 + e) - 1.0
    assert ekf.scale == pytest.approx(ratio, abs=3 * math.sqrt(ekf.state_cov[5, 5]))
    assert abs(ekf.scale - 0.02) > 3 * math.sqrt(ekf.state_cov[5, 5])  # the data alone cannot see e
    assert abs(ekf.scale - 0.02) < 3 * ekf.wheel_scale_sigma
    assert ekf.wheel_scale_sigma == pytest.approx(math.hypot(math.sqrt(ekf.state_cov[5, 5]), 0.0025), rel=1e-9)


def test_monte_carlo_pose_nees_with_a_radar_scale_error_drawn_from_its_prior():
    """Radar scale errors drawn from the prior N(radar_scale_mean, 0.25 %): the final pose NEES sum is in its chi-square
    99 % interval with the consider parameter and above it without (radar_scale_sigma = 0)."""
    rng = np.random.default_rng(5)
    runs = 16
    nees = {"with": [], "without": []}
    for k in range(runs):
        log = _scaled(
            make_log([(2.0, 0.0, 0.0), (60.0, 0.5, 0.0)], seed=300 + k, radar_sigma=0.01, bias_degps=0.0),
            float(rng.normal(EkfConfig().radar_scale_mean, 0.0025)),
        )
        true_pose = gtsam.Pose2(*log.truth.xyyaw[-1])
        for name, sigma in (("with", 0.0025), ("without", 0.0)):
            ekf = _run(log, EkfConfig(radar_scale_sigma=sigma))
            xi = gtsam.Pose2.Logmap(gtsam.Pose2(*ekf.pose).between(true_pose))
            nees[name].append(float(xi @ np.linalg.solve(ekf.pose_cov, xi)))
    lo, hi = chi2.ppf([0.005, 0.995], df=3 * runs)
    assert lo <= sum(nees["with"]) <= hi, f"mean final NEES {np.mean(nees['with']):.2f} (expected 3)"
    assert sum(nees["without"]) > hi, f"without the radar scale error: mean NEES {np.mean(nees['without']):.2f}"


def test_the_radar_scale_mean_removes_a_known_front_end_speed_bias_from_the_distance():
    """A radar 0.3 % slow, straight at 0.5 m/s for 60 s: with that bias as the consider parameter's
    mean the distance is right to a fraction of the bias, with an unbiased prior it is short by it."""
    e = -0.003
    log = _scaled(make_log([(2.0, 0.0, 0.0), (60.0, 0.5, 0.0)], seed=13, radar_sigma=0.01, bias_degps=0.0), e)
    true_x = log.truth.xyyaw[-1][0]
    # the start at 2 s falls on a wheel sample, which a forward hold integrates exactly (a centred
    # hold starts 10 ms early: +5 mm, a third of the bias's effect that this test resolves)
    hold = {"sample_lead_fraction": 0.0}
    short = _run(log, EkfConfig(radar_scale_mean=0.0, **hold)).pose[0] - true_x
    known = _run(log, EkfConfig(radar_scale_mean=e, **hold)).pose[0] - true_x
    assert short == pytest.approx(e * true_x, rel=0.3)
    assert abs(known) < 0.2 * abs(short)


def test_without_radar_the_wheels_stay_the_speed_reference():
    """No radar update: the radar's scale error must not reach the poses (its variance stays off)."""
    log = make_log([(2.0, 0.0, 0.0), (20.0, 0.5, 0.1)], seed=12)
    log.ego = [None] * len(log.ego)
    a, b = _run(log, EkfConfig(radar_scale_sigma=0.0)), _run(log, EkfConfig(radar_scale_sigma=0.01))
    np.testing.assert_array_equal(a.pose_cov, b.pose_cov)
    assert b.wheel_scale_sigma == pytest.approx(math.sqrt(b.state_cov[5, 5]))
    # nor its mean: the poses are the wheels' with any radar_scale_mean
    c = _run(log, EkfConfig(radar_scale_sigma=0.01, radar_scale_mean=0.0))
    np.testing.assert_array_equal(b.pose, c.pose)
