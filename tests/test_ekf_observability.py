"""What the EKF may and may not learn about the yaw-rate biases (issue 16 item 4).

The radar observes the yaw rate only through its lateral velocity ``v_y = l_x w`` (a 0.15 m lever
arm), and the front-end's v_y carries an offset of the order of a mm/s: that is a yaw-rate error
of tenths of a deg/s, the size of the wheel bias. Against ground truth: such an offset must not
move the wheel bias (unobservable: it stays at its prior) nor turn the heading away from the
wheels'; co-timed wheel and gyro samples observe the difference of their biases.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_ekf import corridor_segments, make_log

from radarslam.backend.ekf import EkfConfig, EkfRun, run_ekf
from radarslam.backend.odometry import integrate_wheel_odometry
from radarslam.geometry import wrap_angle

DEG = math.pi / 180.0
RADAR_SIGMA = 0.006
VY_OFFSET_MPS = 0.0015  # a front-end offset: 0.57 deg/s through the 0.15 m arm


def _run(log, config: EkfConfig, vy_offset_mps: float) -> EkfRun:
    ego = [(z + np.array([0.0, vy_offset_mps]), cov) for z, cov in log.ego]
    hist = EkfRun(log.truth, np.zeros((0, 3, 3)), {})
    run_ekf(log.frames, ego, config, log.mount, log.truth.xyyaw[0], history=hist)
    return hist


def _heading_rmse_deg(est, truth) -> float:
    return float(np.sqrt(np.mean(wrap_angle(np.asarray(est.yaw) - truth.yaw) ** 2)) / DEG)


def test_a_radar_v_y_offset_leaves_the_unobservable_wheel_bias_at_its_prior():
    """Wheels with a 0.1 deg/s yaw-rate bias, no gyro, the radar's v_y 1.5 mm/s off: only the
    radar could observe the bias, and its offset says 0.57 deg/s. The estimate stays within a
    tenth of its prior sigma of the prior, and the heading is no worse than the wheels'."""
    log = make_log(corridor_segments(2), seed=3, bias_degps=0.1, radar_sigma=RADAR_SIGMA)
    cfg = EkfConfig()
    run = _run(log, cfg, VY_OFFSET_MPS)
    prior = cfg.init_yaw_rate_bias_sigma_degps
    assert abs(run.yaw_rate_bias_radps[-1] / DEG) <= 0.1 * prior, run.yaw_rate_bias_radps[-1] / DEG
    assert run.yaw_rate_bias_sigma_radps[-1] / DEG >= 0.9 * prior  # and it knows it learnt nothing
    wheel = integrate_wheel_odometry(log.odometry, log.truth.xyyaw[0], log.truth.t)
    ekf_deg, wheel_deg = _heading_rmse_deg(run.trajectory, log.truth), _heading_rmse_deg(wheel, log.truth)
    assert ekf_deg <= wheel_deg * 1.05, (ekf_deg, wheel_deg)


def test_without_the_offset_model_the_same_offset_turns_the_heading():
    """The failure mode the consider parameter removes: with an exact radar v_y model the offset
    drags the bias estimate towards -0.57 deg/s and the heading error beyond the wheels'."""
    log = make_log(corridor_segments(2), seed=3, bias_degps=0.1, radar_sigma=RADAR_SIGMA)
    exact = EkfConfig(radar_vy_bias_sigma_mps=0.0, radar_vy_scale_sigma=0.0, radar_updates_yaw_rate_biases=True)
    run = _run(log, exact, VY_OFFSET_MPS)
    wheel = integrate_wheel_odometry(log.odometry, log.truth.xyyaw[0], log.truth.t)
    assert run.yaw_rate_bias_radps[-1] / DEG < -0.1
    assert _heading_rmse_deg(run.trajectory, log.truth) > _heading_rmse_deg(wheel, log.truth)


def test_co_timed_wheels_and_gyro_observe_the_difference_of_their_biases():
    """Wheel bias 0.15 deg/s, gyro bias 0.05 deg/s, the gyro clock 5 ms off the wheels' (merged
    with ``yaw_rate_same_instant_s``, turns in place starting between the samples): the estimated
    difference converges to the true 0.10 deg/s within 3 of its sigmas and 0.02 deg/s."""
    log = make_log(corridor_segments(2), seed=5, bias_degps=0.15, gyro=(100.0, 0.05, 0.2), radar_sigma=RADAR_SIGMA)
    cfg = EkfConfig(yaw_rate_same_instant_s=0.006)
    from radarslam.backend.ekf import IBIAS, IGBIAS, OdometryStage

    stage = OdometryStage(cfg, log.mount, log.truth.xyyaw[0])
    for frame, ev in zip(log.frames, log.ego):
        stage.predict(frame)
        stage.update(frame, *ev)
    x, P = stage.ekf.state, stage.ekf.state_cov
    diff = (x[IBIAS] - x[IGBIAS]) / DEG
    sigma = math.sqrt(P[IBIAS, IBIAS] + P[IGBIAS, IGBIAS] - 2 * P[IBIAS, IGBIAS]) / DEG
    assert abs(diff - 0.10) <= max(3 * sigma, 0.0) and abs(diff - 0.10) <= 0.02, (diff, sigma)


def test_the_reported_bias_difference_is_observed_and_their_mean_keeps_its_prior():
    """Co-timed wheels and gyro (wheel bias 0.15, gyro 0.05 deg/s): the filter's own report says
    what it could learn. The difference's sigma falls far below its prior sqrt(0.1^2 + 0.1^2) and
    the estimate is the true 0.10 deg/s within 3 sigma; the mean of the two, which nothing
    observes, keeps its prior sigma 0.5 sqrt(0.1^2 + 0.1^2) and its estimate stays at the prior mean 0."""
    log = make_log(corridor_segments(2), seed=5, bias_degps=0.15, gyro=(100.0, 0.05, 0.2), radar_sigma=RADAR_SIGMA)
    cfg = EkfConfig(yaw_rate_same_instant_s=0.006)
    hist = EkfRun(log.truth, np.zeros((0, 3, 3)), {})
    _, _, stats = run_ekf(log.frames, log.ego, cfg, log.mount, log.truth.xyyaw[0], history=hist)
    prior_diff = math.hypot(cfg.init_yaw_rate_bias_sigma_degps, cfg.init_gyro_bias_sigma_degps)
    assert stats["bias_difference_sigma_degps"] < 0.2 * prior_diff
    assert abs(stats["bias_difference_degps"] - 0.10) <= 3 * stats["bias_difference_sigma_degps"]
    assert stats["bias_mean_sigma_degps"] == pytest.approx(0.5 * prior_diff, rel=0.02)
    mean = 0.5 * (stats["yaw_rate_bias_degps"] + stats["gyro_bias_degps"])
    assert abs(mean) <= 0.05 * stats["bias_mean_sigma_degps"]
