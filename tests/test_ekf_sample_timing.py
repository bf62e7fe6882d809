"""When a wheel or gyro sample takes effect (``EkfConfig.sample_lead_fraction``), against the truth.

Instantaneous samples of a twist that steps between two of them (what the simulator and an
/odom twist give): held forward from its time, a sample sees a step up to one interval late,
half an interval on average; a hold centred on the sample sees it on time on average. Co-timed
wheel and gyro samples must still observe the difference of their biases.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from radarslam.backend.ekf import EkfConfig, run_ekf
from radarslam.types import Frame, ImuSamples, OdometrySamples

WHEEL_HZ, GYRO_HZ, FRAME_S = 50.0, 100.0, 0.05
W_TURN = 1.0  # rad/s


def _frames(t_end: float, w_of_t, wheel_bias=0.0, gyro_bias=None, rng=None):
    """Frames every 50 ms with the wheel (50 Hz) and optional gyro (100 Hz) samples in
    (t_prev, t], the robot turning in place with yaw rate ``w_of_t``."""
    frames, t_prev = [], -1.0
    for i, t in enumerate(np.arange(0.0, t_end + 1e-9, FRAME_S)):
        tw = np.arange(math.floor(t_prev * WHEEL_HZ + 1e-9) + 1, math.floor(t * WHEEL_HZ + 1e-9) + 1) / WHEEL_HZ
        tw = tw[tw >= 0.0]
        noise_w = 0.0 if rng is None else rng.normal(0.0, 0.5 * math.pi / 180, tw.size)
        odo = OdometrySamples(tw, np.zeros(tw.size), w_of_t(tw) + wheel_bias + noise_w)
        imu = None
        if gyro_bias is not None:
            tg = np.arange(math.floor(t_prev * GYRO_HZ + 1e-9) + 1, math.floor(t * GYRO_HZ + 1e-9) + 1) / GYRO_HZ
            tg = tg[tg >= 0.0]
            noise_g = 0.0 if rng is None else rng.normal(0.0, 0.2 * math.pi / 180, tg.size)
            imu = ImuSamples(tg, w_of_t(tg) + gyro_bias + noise_g)
        frames.append(Frame(index=i, t=float(t), odometry=odo, imu=imu))
        t_prev = t
    return frames


def _turn(start_s: float, duration_s: float):
    return lambda t: np.where((t >= start_s) & (t < start_s + duration_s), W_TURN, 0.0)


def _yaw_errors(lead: float, start_s: float, duration_s: float = 0.6) -> tuple[float, float]:
    """(yaw error mid-turn, yaw error after the turn), rad, of the EKF on exact wheel samples."""
    frames = _frames(start_s + duration_s + 0.5, _turn(start_s, duration_s))
    traj, _, _ = run_ekf(frames, None, EkfConfig(use_radar=False, sample_lead_fraction=lead))
    i_mid = int(round((start_s + 0.3) / FRAME_S))
    truth_mid = W_TURN * (traj.t[i_mid] - start_s)
    return traj.yaw[i_mid] - truth_mid, traj.yaw[-1] - W_TURN * duration_s


def test_centred_hold_sees_a_yaw_rate_step_on_time_and_the_forward_hold_late():
    # turn starts spread over one wheel interval (phases 0.05 .. 0.95 of 20 ms)
    starts = 0.5 + (np.arange(10) + 0.5) / 10 / WHEEL_HZ
    hold = np.array([_yaw_errors(0.0, s) for s in starts])
    centred = np.array([_yaw_errors(0.5, s) for s in starts])
    half_interval_rad = W_TURN * 0.5 / WHEEL_HZ
    # forward hold: the turn is seen late by the time to the next sample, half an interval on average
    assert np.mean(hold[:, 0]) == pytest.approx(-half_interval_rad, rel=0.1)
    assert np.all(hold[:, 0] < 0.0)
    # centred: on time on average, never off by more than half an interval
    assert abs(np.mean(centred[:, 0])) < 0.1 * half_interval_rad
    assert np.max(np.abs(centred[:, 0])) <= 1.05 * half_interval_rad
    # over the whole turn both integrate the same samples: the same yaw afterwards
    np.testing.assert_allclose(centred[:, 1], hold[:, 1], atol=1e-4)


def test_co_timed_wheel_and_gyro_samples_still_observe_their_bias_difference():
    rng = np.random.default_rng(3)
    b_wheel, b_gyro = 0.10 * math.pi / 180, -0.05 * math.pi / 180
    w_of_t = lambda t: 0.3 * np.sin(0.5 * t)  # noqa: E731
    stats = {}
    for lead in (0.0, 0.5):
        frames = _frames(30.0, w_of_t, b_wheel, b_gyro, np.random.default_rng(rng.integers(1 << 30)))
        _, _, stats[lead] = run_ekf(frames, None, EkfConfig(use_radar=False, sample_lead_fraction=lead))
    truth_degps = math.degrees(b_wheel - b_gyro)
    for lead, s in stats.items():
        assert abs(s["bias_difference_degps"] - truth_degps) < 4.0 * s["bias_difference_sigma_degps"], lead
    # the lead costs no information on the difference (each of its samples is still compared)
    assert stats[0.5]["bias_difference_sigma_degps"] < 1.1 * stats[0.0]["bias_difference_sigma_degps"]
    assert stats[0.5]["bias_difference_sigma_degps"] < 0.02
