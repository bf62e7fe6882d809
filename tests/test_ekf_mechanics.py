"""The filters' own algebra against filterpy's, bit for bit: the odometry EKF's prediction (main
used filterpy's ``ExtendedKalmanFilter`` for it), the yaw-rate bias filter (filterpy's
``KalmanFilter``) and the gates' chi-square quantiles (scipy.stats)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from scipy.stats import chi2

from radarslam.backend.chi2 import chi2_quantile
from radarslam.backend.ekf import DIM_X, IRSCALE, IV, IW, IX, IY, IYAW, EkfConfig, OdometryEKF
from radarslam.backend.yaw_bias import YawRateBiasFilter
from radarslam.geometry import wrap_angle
from radarslam.types import ImuSamples, OdometrySamples


class _UnicycleEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the unicycle state prediction (main's filter object)."""

    dt_s = 0.0

    def predict_x(self, u=0):
        x = self.x
        dt = self.dt_s
        yaw_mid = x[IYAW] + 0.5 * x[IW] * dt
        v_true = (1.0 - x[IRSCALE]) * x[IV]
        x[IX] += v_true * dt * math.cos(yaw_mid)
        x[IY] += v_true * dt * math.sin(yaw_mid)
        x[IYAW] = wrap_angle(x[IYAW] + x[IW] * dt)


class FilterpyOdometryEKF(OdometryEKF):
    """The odometry EKF with main's prediction: F and Q built as matrices, filterpy's predict."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        kf = _UnicycleEKF(dim_x=DIM_X, dim_z=2)
        kf.x, kf.P = self._kf.x, self._kf.P
        self._kf = kf

    def _predict_step(self, dt: float) -> None:
        kf = self._kf
        x = kf.x
        yaw_mid = x[IYAW] + 0.5 * x[IW] * dt
        cm, sm = math.cos(yaw_mid), math.sin(yaw_mid)
        v = x[IV]
        k_true = 1.0 - x[IRSCALE]
        x_mid = x[IX] + 0.5 * k_true * v * dt * cm
        y_mid = x[IY] + 0.5 * k_true * v * dt * sm
        F = np.eye(DIM_X)
        rows, cols = [IX, IY, IX, IY, IYAW, IX, IY], [IV, IV, IW, IW, IW, IRSCALE, IRSCALE]
        F[rows, cols] = [k_true * dt * cm, k_true * dt * sm, dt * y_mid, -dt * x_mid, dt, -v * dt * cm, -v * dt * sm]
        kf.F = F
        Q = np.diag(self._q_density * dt)
        Ad = np.array([[cm, -sm, y_mid], [sm, cm, -x_mid], [0.0, 0.0, 1.0]])
        Q[0:3, 0:3] = (Ad * (self._q_slip * dt)) @ Ad.T
        kf.Q = Q
        kf.dt_s = dt
        kf.predict()
        kf.P = 0.5 * (kf.P + kf.P.T)
        self._stats.predictions += 1


def _drive(ekf: OdometryEKF, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A minute of wheels at 50 Hz, a gyro at 100 Hz and radar at 20 Hz over turns and speed
    changes, keyframes every second; the state and covariance after every frame."""
    rng = np.random.default_rng(seed)
    out = []
    t = 0.0
    for n in range(1200):
        tw = t + np.arange(1, 3) * 0.02 - 0.001 * rng.random()
        v = 0.5 + 0.3 * math.sin(0.1 * n) + 0.01 * rng.normal(size=2)
        w = 0.4 * math.sin(0.05 * n) + 0.01 * rng.normal(size=2)
        tg = t + np.arange(1, 6) * 0.01 - 0.0005
        g = 0.4 * math.sin(0.05 * n) + 0.003 + 0.005 * rng.normal(size=5)
        t += 0.05
        ekf.process_frame_inputs(OdometrySamples(tw, v, w), ImuSamples(tg, g), t)
        vel = np.array([v[0] * 0.99, 0.15 * w[0]]) + 0.02 * rng.normal(size=2)
        ekf.update_radar_velocity(t, vel if n % 7 else None, np.diag([0.02**2, 0.03**2]))
        if n % 20 == 0:
            ekf.mark_keyframe()
            ekf.increment_since_keyframe()
        out.append((ekf.state, ekf.state_cov))
    return out


@pytest.mark.parametrize("correct_pose", [False, True])
def test_the_prediction_is_filterpys_bit_for_bit(correct_pose):
    cfg = EkfConfig(use_gyro=True, correct_pose=correct_pose)
    mine = _drive(OdometryEKF(cfg, start_pose=(1.0, -2.0, 0.3)), seed=3)
    ref = _drive(FilterpyOdometryEKF(cfg, start_pose=(1.0, -2.0, 0.3)), seed=3)
    assert len(mine) == len(ref)
    moved = np.linalg.norm(mine[-1][0][:2] - mine[0][0][:2])
    assert moved > 5.0  # the drive went somewhere
    for (x, P), (x_ref, P_ref) in zip(mine, ref):
        assert np.array_equal(x, x_ref)
        assert np.array_equal(P, P_ref)


def test_the_yaw_rate_bias_filter_is_filterpys_scalar_kalman_filter_bit_for_bit():
    rng = np.random.default_rng(5)
    mine = YawRateBiasFilter(math.radians(0.5), math.radians(0.01), gate_sigmas=4.0)
    ref = KalmanFilter(dim_x=1, dim_z=1)
    ref.x, ref.P = np.zeros((1, 1)), np.array([[math.radians(0.5) ** 2]])
    ref.H, ref.F = np.array([[1.0]]), np.array([[1.0]])
    n_gated = 0
    for _ in range(300):
        dt = 0.2 + rng.random()
        delta, cov = mine.correct(np.array([0.3, 0.0, 0.01]), np.diag([1e-4, 1e-4, 1e-5]), dt)
        ref.predict(Q=np.array([[mine.random_walk**2 * dt]]))
        assert mine.P == float(ref.P[0, 0])
        assert delta[2] == 0.01 - float(ref.x[0, 0]) * dt
        assert cov[2, 2] == 1e-5 + float(ref.P[0, 0]) * dt**2
        dyaw_reg = 0.01 - math.radians(0.1) * dt + (0.05 if rng.random() < 0.05 else 1e-4 * rng.normal())
        var = 2e-8
        if mine.update(0.01, dyaw_reg, var, dt):
            z = float(wrap_angle(0.01 - dyaw_reg)) / dt  # as the filter forms it
            ref.update(np.array([[z]]), R=np.array([[var / dt**2]]))
        else:
            n_gated += 1
        assert mine.bias_radps == float(ref.x[0, 0])
        assert mine.P == float(ref.P[0, 0])
    assert n_gated > 0 and mine.n_updates > 200
    assert abs(math.degrees(mine.bias_radps) - 0.1) < 0.02  # it learnt the 0.1 deg/s bias


@pytest.mark.parametrize("dof", [1, 2, 3])
def test_chi2_quantiles_are_scipy_stats(dof):
    for p in (0.0, 0.5, 0.9, 0.95, 0.99, 0.997, 0.9999, 1.0):
        assert chi2_quantile(p, dof) == float(chi2.ppf(p, df=dof))
    assert chi2_quantile(0.95, 2) == pytest.approx(-2.0 * math.log(0.05))  # the closed form at 2 dof
