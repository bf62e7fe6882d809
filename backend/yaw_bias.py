"""The yaw-rate bias that the EKF's own estimate leaves in its increments, learnt from
registration.

Registration pins the heading only weakly per keyframe (a rotation about a point a few metres
ahead trades against a lateral shift), so the odometry factor's heading, which carries the
wheel yaw-rate bias the EKF can barely observe, wins in the graph and the map bends. Over many
keyframes the registrations do observe that bias: each accepted one gives
``z = (dyaw_odometry - dyaw_registration) / dt`` (rad/s) with variance
``(var_odometry + var_registration) / dt^2``. A scalar random-walk Kalman filter (filterpy)
averages them; the pipeline subtracts ``b dt`` from each new odometry increment's heading and
adds ``P dt^2`` to its variance, so the graph keeps plain gtsam factors. (A bias variable in
the graph itself needs a Python ``gtsam.CustomFactor``, whose every call from gtsam's C++
optimisers copies the whole Values: the final batch grew quadratically with the log.)

Causal: an increment is corrected with the registrations before it only.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from radarslam.geometry import wrap_angle


class YawRateBiasFilter:
    """Scalar random walk b (rad/s). Holds only the filter state."""

    def __init__(self, prior_sigma_radps: float, random_walk_radps_per_sqrt_s: float, gate_sigmas: float = 4.0):
        self.kf = KalmanFilter(dim_x=1, dim_z=1)
        self.kf.x = np.zeros((1, 1))
        self.kf.P = np.array([[prior_sigma_radps**2]])
        self.kf.H = np.array([[1.0]])
        self.kf.F = np.array([[1.0]])
        self.random_walk = float(random_walk_radps_per_sqrt_s)
        self.gate_sigmas = float(gate_sigmas)
        self.n_updates = 0
        self.n_gated = 0

    @property
    def bias_radps(self) -> float:
        return float(self.kf.x[0, 0])

    @property
    def sigma_radps(self) -> float:
        return math.sqrt(float(self.kf.P[0, 0]))

    def correct(self, delta: np.ndarray, cov: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Odometry increment (3,) and its covariance (3, 3) over ``dt_s`` with the bias removed:
        heading minus ``b dt``, heading variance plus ``P dt^2``."""
        self.kf.predict(Q=np.array([[self.random_walk**2 * max(dt_s, 0.0)]]))
        out = np.asarray(delta, dtype=float).copy()
        out[2] -= self.bias_radps * dt_s
        cov = np.asarray(cov, dtype=float).copy()
        cov[2, 2] += float(self.kf.P[0, 0]) * dt_s**2
        return out, cov

    def update(self, dyaw_odometry_rad: float, dyaw_registration_rad: float, var_rad2: float, dt_s: float) -> bool:
        """One registration against the raw (uncorrected) odometry increment of the same
        keyframe interval. Returns False when gated out (a registration far from the bias
        model is more likely a bad alignment than a bias change)."""
        if dt_s <= 0 or not np.isfinite(var_rad2) or var_rad2 <= 0:
            return False
        r = float(wrap_angle(dyaw_odometry_rad - dyaw_registration_rad))
        z = r / dt_s
        R = var_rad2 / dt_s**2
        s2 = float(self.kf.P[0, 0]) + R
        if (z - self.bias_radps) ** 2 > self.gate_sigmas**2 * s2:
            self.n_gated += 1
            return False
        self.kf.update(np.array([[z]]), R=np.array([[R]]))
        self.n_updates += 1
        return True
