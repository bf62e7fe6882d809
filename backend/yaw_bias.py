"""The yaw-rate bias that the EKF's own estimate leaves in its increments, learnt from
registration.

Registration pins the heading only weakly per keyframe (a rotation about a point a few metres
ahead trades against a lateral shift), so the odometry factor's heading, which carries the
wheel yaw-rate bias the EKF can barely observe, wins in the graph and the map bends. Over many
keyframes the registrations do observe that bias: each accepted one gives
``z = (dyaw_odometry - dyaw_registration) / dt`` (rad/s) with variance
``(var_odometry + var_registration) / dt^2``. A scalar random-walk Kalman filter averages them
(filterpy's ``KalmanFilter`` algebra for one state, written out: tests/test_ekf_mechanics.py
checks it against filterpy bit for bit; importing filterpy imports scipy.stats, which a run need not pay);
the pipeline subtracts ``b dt`` from each new odometry increment's heading and adds ``P dt^2``
to its variance, so the graph keeps plain gtsam factors. (A bias variable in
the graph itself needs a Python ``gtsam.CustomFactor``, whose every call from gtsam's C++
optimisers copies the whole Values: the final batch grew quadratically with the log.)

Causal: an increment is corrected with the registrations before it only.
"""

from __future__ import annotations

import math

import numpy as np

from radarslam.geometry import wrap_angle


class YawRateBiasFilter:
    """Scalar random walk b (rad/s). Holds only the filter state."""

    def __init__(self, prior_sigma_radps: float, random_walk_radps_per_sqrt_s: float, gate_sigmas: float = 4.0):
        self.x = 0.0  # the bias estimate b (rad/s)
        self.P = float(prior_sigma_radps) ** 2  # its variance
        self.random_walk = float(random_walk_radps_per_sqrt_s)
        self.gate_sigmas = float(gate_sigmas)
        self.n_updates = 0
        self.n_gated = 0

    @property
    def bias_radps(self) -> float:
        return self.x

    @property
    def sigma_radps(self) -> float:
        return math.sqrt(self.P)

    def correct(self, delta: np.ndarray, cov: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Odometry increment (3,) and its covariance (3, 3) over ``dt_s`` with the bias removed:
        heading minus ``b dt``, heading variance plus ``P dt^2``."""
        self.P = self.P + self.random_walk**2 * max(dt_s, 0.0)  # the random walk, F = 1
        out = np.asarray(delta, dtype=float).copy()
        out[2] -= self.bias_radps * dt_s
        cov = np.asarray(cov, dtype=float).copy()
        cov[2, 2] += self.P * dt_s**2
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
        s2 = self.P + R
        if (z - self.bias_radps) ** 2 > self.gate_sigmas**2 * s2:
            self.n_gated += 1
            return False
        # H = 1; the Joseph form, as filterpy computes it
        K = self.P * (1.0 / s2)
        self.x = self.x + K * (z - self.x)
        i_kh = 1.0 - K
        self.P = i_kh * self.P * i_kh + K * R * K
        self.n_updates += 1
        return True
