"""Odometry EKF: wheel odometry + radar ego-velocity (+ an optional gyro), filterpy's algebra.

The prediction's covariance algebra (``P = F P F^T + Q``) is filterpy's ``ExtendedKalmanFilter``'s,
written out (:class:`_FilterState`; tests/test_ekf_mechanics.py checks it against filterpy bit for
bit); this module supplies the nonlinear unicycle prediction, the Jacobians, the measurement models and
the Joseph form update with a gain on the estimated rows only (:meth:`OdometryEKF._update`).
:class:`OdometryEKF` holds only filter state; :func:`run_ekf` is the loop.

State ``x`` (12,), units SI, frames as in DESIGN.md:

====  ===========================  ===============================================
 0-2  x_m, y_m, yaw_rad            T_world_robot at the filter time
  3   v_mps                        forward speed of the rotation centre (robot x), on the scale of the
                                   radar's ego-velocity when there is one (the speed reference)
  4   w_radps                      yaw rate
  5   scale                        wheel-speed scale error, v_wheel = (1 + scale) v
  6   wheel yaw-rate bias (rad/s)  w_wheel = w + bias
  7   gyro bias (rad/s)            w_gyro = w + bias_gyro
  8   radar scale e                the speed reference's own scale error: true speed = (1 - e) v;
                                   never measured (a consider parameter), see below
 9-11 keyframe clone               T_world_robot at the last ``mark_keyframe()``
  12  radar v_y offset b (m/s)     the front-end's lateral ego-velocity bias (consider parameter)
  13  radar v_y scale k            its lateral scale error in turns (consider parameter)
====  ===========================  ===============================================

The clone (stochastic cloning) is constant in the prediction and shares the covariance
algebra, so the increment keyframe -> now and its covariance follow from the joint covariance.

Pose error (the covariance rows 0-2 and 9-11): the SE(2) tangent of the world-frame
("right-invariant") error, ``T_true = Exp(xi) T_est`` with ``xi = (rho_x, rho_y, theta)`` in
gtsam's Pose2 order, not the Cartesian difference of (x, y, yaw). A heading error that the data
cannot observe (the 0.1 deg/s wheel yaw-rate bias grows to 15-20 deg over the loop) displaces
the true trajectory along an arc, which a Gaussian in Cartesian coordinates cannot hold (the
pose NEES of the Cartesian filter left its 95 % bounds on 28 % of the frames of a loop seed) but
a Gaussian in the tangent can: ``Exp`` of a heading error is a rotation about a point. With that
error the pose rows of F are the identity and the twist enters through ``Ad(T)`` (the error of a
body-frame twist at T, seen from the world frame). :attr:`OdometryEKF.pose_cov` converts it to
gtsam's right perturbation ``T_true = T_est Exp(xi_body)`` (what gtsam's marginals report).

Update (``EkfConfig.correct_pose``): every measurement sees only the velocity / calibration
block (3-7) and the radar's consider parameters (12-13). By default the poses take zero gain
(Schmidt "consider" update): the pose is the integral of the filtered twist and is never
corrected backwards through its correlation with the weakly observed yaw-rate bias or an early
scale estimate. That keeps the odometry locally accurate (RPE over 1 m in bench_ekf: about 4 mm,
against about 50-90 mm with the full update), which is what the graph's odometry factors need;
the covariance stays exact for that gain.
The velocity / calibration estimates are the same in both modes.

Radar scale e: wheels and radar observe only the ratio of their speed scales, so a scale error
of the front-end's ego-velocity (its estimator's bias: 0.2-0.4 % on the simulated logs, bounded
at 0.5 % by tests/test_frontend_ego_bias.py) passes unseen into the wheel scale and the distance
travelled. The filter's speed v is therefore the radar's speed (the wheel scale is estimated
against it, the observable ratio), and the poses integrate the true speed (1 - e) v with e a
constant of mean ``EkfConfig.radar_scale_mean`` (a known bias of the front-end; 0 by default,
docs/tuning.md) and 1-sigma ``EkfConfig.radar_scale_sigma``.
e enters the prediction only and no measurement, so it is never updated (a Schmidt consider parameter without the
spurious information an estimated unobservable state picks up from Jacobians evaluated at moving
estimates) while its variance reaches the pose covariance. Its mean and variance are switched on at the
first radar update (logs without radar keep the wheels as the speed reference); the wheel
scale's error against the true speed then has the variance P_scale + P_e (:attr:`OdometryEKF.wheel_scale_sigma`).

Radar lateral bias b, k: the lever arm makes the radar's lateral velocity ``v_y = l_x w`` a yaw-rate
measurement, and averaged over minutes of driving it would pin the yaw-rate biases far below
their priors. But the front-end's v_y carries systematic errors of that same size: an offset of a
few tenths of a mm/s while driving straight (0.4 mm/s is 0.15 deg/s through a 0.15 m arm, the size
of the wheel bias itself) and a scale error of a few percent in turns (docs/tuning.md). An
estimate of the wheel (or gyro) bias fed by it turned a whole office loop by 30 deg. The radar
measurement therefore carries a constant offset b and scale error k of its v_y, zero-mean with
1-sigma ``EkfConfig.radar_vy_bias_sigma_mps`` / ``radar_vy_scale_sigma``, as Schmidt consider
parameters: never updated (no measurement separates b from l_x times the yaw-rate bias), but their
variance enters every radar innovation and its correlation with the estimated states is carried,
so the radar informs a yaw-rate bias only to the level b and k allow and the bias stays near its
prior where the lever arm cannot observe it.

Measurements: wheels ``z = ((1 + scale) v, w + bias)``; gyro ``z = w + bias_gyro``; radar
ego-velocity of the radar frame, in the radar frame, ``z = u + (0, k u_y + b)`` with
``u = R_mount^T (v_robot + w x l)``, ``v_robot = (v, 0)``, ``w x l = (-w l_y, w l_x)`` and ``u_y``
here the part of u's v_y that the rotation makes (``R_mount^T (w x l)``).
No measurement is an angle, so the residual is the plain difference; yaw (state and increments)
is wrapped after every step.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from radarslam.backend.chi2 import chi2_quantile
from radarslam.backend.odometry import TimestampError, check_increasing, sample_effect_times
from radarslam.errors import LogFormatError, RadarSlamError
from radarslam.geometry import relative_pose, wrap_angle
from radarslam.types import Frame, ImuSamples, OdometrySamples, Trajectory2D

logger = logging.getLogger(__name__)

IX, IY, IYAW, IV, IW, ISCALE, IBIAS, IGBIAS, IRSCALE = range(9)
ICLONE = slice(9, 12)
IRVY, IRKY = 12, 13
DIM_X = 14
_IA = slice(IV, IGBIAS + 1)  # the velocity / calibration block, the only one the updates estimate
_RADAR_CONSIDER = [IRVY, IRKY]  # enter the radar measurement, never estimated
_DEG = math.pi / 180.0
#: at most this many prediction sub-steps per call: a run costs what its samples cost, never what
#: its time span costs (beyond 10 s at the default 20 ms steps, the steps grow instead)
MAX_PREDICTION_STEPS = 500


class EkfConfig(BaseModel):
    """The ``ekf:`` section of the back-end config. Angles in degrees (the file is for people).

    Process noise is given as the standard deviation of a white-noise density (unit / sqrt(s)):
    over dt the variance grows by sigma^2 dt.
    """

    model_config = ConfigDict(extra="forbid")

    use_wheels: bool = True
    use_gyro: bool = True  # used only when the log has a gyro
    use_radar: bool = True
    #: the wheel-speed scale is observable only through a velocity aid (radar Doppler; a gyro
    #: helps through the heading): when a log has neither (laser logs such as CARMEN), the
    #: pipeline pins the scale at 1 instead of letting the filter random-walk it
    pin_scale_without_aiding: bool = True
    #: False (default): measurements correct the velocity block only and the pose is its integral
    #: (Schmidt update: smooth, locally accurate odometry, covariance exact for that gain).
    #: True: the full EKF update also corrects the pose through its correlations.
    correct_pose: bool = False
    # measurement noise
    wheel_speed_sigma_mps: float = Field(0.01, gt=0)
    wheel_yaw_rate_sigma_degps: float = Field(0.5, gt=0)
    gyro_yaw_rate_sigma_degps: float = Field(0.2, gt=0)
    # process noise densities
    # The twist (v, w) is held between the samples that measure it (as the dead reckoning does):
    # it may step at each sample (step sigmas), and drifts slowly in between (acceleration
    # densities). Without wheels, the radar frames (v) and gyro samples (w) take that role.
    speed_step_sigma_mps: float = Field(0.3, gt=0, description="speed change allowed at a sample")
    yaw_rate_step_sigma_degps: float = Field(30.0, gt=0, description="yaw-rate change allowed at a sample")
    accel_sigma_mps2: float = Field(0.05, gt=0, description="forward acceleration between samples, m/s^2/sqrt(Hz)")
    yaw_accel_sigma_degps2: float = Field(3.0, gt=0, description="yaw acceleration between samples, deg/s^2/sqrt(Hz)")
    hold_timeout_s: float = Field(0.25, gt=0, description="a stream older than this no longer holds the twist")
    yaw_rate_same_instant_s: float = Field(
        0.001,
        ge=0,
        description="a yaw-rate sample within this time of the last yaw-rate step sees the same yaw rate "
        "(no new step): co-timed wheel and gyro samples then observe the difference of their biases",
    )
    yaw_rate_step_gate_probability: float = Field(
        0.999,
        gt=0,
        lt=1,
        description="chi-square gate (1 dof) on such a sample's yaw-rate innovation: beyond it the yaw rate steps",
    )
    scale_rw_sigma: float = Field(1e-5, ge=0, description="scale random walk, 1/sqrt(s)")
    yaw_rate_bias_rw_sigma_degps: float = Field(1e-4, ge=0, description="bias random walk, deg/s/sqrt(s)")
    gyro_bias_rw_sigma_degps: float = Field(1e-4, ge=0, description="gyro bias random walk, deg/s/sqrt(s)")
    slip_sigma_m: float = Field(1e-4, gt=0, description="position slip, m/sqrt(s); keeps P positive definite")
    slip_sigma_deg: float = Field(1e-3, gt=0, description="heading slip, deg/sqrt(s)")
    # initial standard deviations
    init_xy_sigma_m: float = Field(1e-4, gt=0)
    init_yaw_sigma_deg: float = Field(1e-3, gt=0)
    init_speed_sigma_mps: float = Field(0.5, gt=0)
    init_yaw_rate_sigma_degps: float = Field(10.0, gt=0)
    init_scale_sigma: float = Field(0.05, gt=0)
    init_yaw_rate_bias_sigma_degps: float = Field(0.1, gt=0, description="calibration accuracy of the wheel yaw rate")
    init_gyro_bias_sigma_degps: float = Field(0.1, gt=0)
    # robustness
    gate_probability: float = Field(0.997, gt=0, lt=1, description="chi-square gate on radar updates, 2 dof")
    radar_scale_sigma: float = Field(
        0.0025,
        ge=0,
        description="1-sigma scale error of the radar ego-velocity, the speed reference (consider "
        "parameter): the front-end's bias bound 0.5 % (tests/test_frontend_ego_bias.py) as 2 sigma; 0: exact",
    )
    radar_scale_mean: float = Field(
        0.0,
        gt=-0.05,
        lt=0.05,
        description="mean of the radar ego-velocity's scale error e (the consider parameter: true speed = "
        "(1 - e) v), a known systematic speed bias of the front-end. 0 (default): the DSP front-end's v_x "
        "comes out -0.10..-0.45 % low on the stored train scenes, but -0.0024 helped the EKF at 30 s and "
        "hurt it at 15 s (docs/tuning.md)",
    )
    radar_cov_scale: float = Field(
        1.0,
        gt=0,
        description=(
            "multiplies the front-end's ego-velocity covariance (its calibration against the filter's innovations)"
        ),
    )
    radar_sigma_floor_mps: float = Field(
        0.005,
        ge=0,
        description="added in quadrature to the front-end's ego-velocity sigma (Doppler quantisation, model error)",
    )
    radar_vy_bias_sigma_mps: float = Field(
        0.05,
        ge=0,
        description="1-sigma constant offset of the radar's lateral ego-velocity (consider parameter, see the "
        "module docstring): the front-end's v_y errors (docs/tuning.md) exceed the 0.26 mm/s that a 0.1 deg/s "
        "bias makes through a 0.15 m arm, so the lever arm must not inform the yaw-rate biases; 0: exact",
    )
    radar_vy_scale_sigma: float = Field(
        0.1,
        ge=0,
        description="1-sigma scale error of the rotation's part of the radar's lateral ego-velocity (consider "
        "parameter): the front-end's turns measured -7.5 and -12 % (docs/tuning.md); 0: exact",
    )
    radar_updates_yaw_rate_biases: bool = Field(
        False,
        description="False: radar updates give the wheel and gyro yaw-rate biases zero gain (Schmidt, the "
        "covariance stays exact), so a bias nothing else observes stays at its prior: the front-end's v_y "
        "offset (-0.5..+1.0 mm/s on train scenes, docs/tuning.md) exceeds the 0.26 mm/s a 0.1 deg/s bias "
        "makes through a 0.15 m lever arm. True: the lever arm informs them (exact only for an unbiased v_y)",
    )
    max_step_s: float = Field(0.02, gt=0, description="longest single prediction step (nonlinearity)")
    sample_lead_fraction: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="a wheel or gyro sample takes effect this fraction of the interval since its stream's "
        "previous sample before its own time (none after a gap beyond hold_timeout_s, never before the "
        "filter time); the wheels' dead reckoning follows it. 0 (default): each sample's twist holds forward "
        "from its time, exact for samples that average the interval after them (CARMEN's poses as forward "
        "holds). 0.5 centres the hold on the sample, for instantaneous samples of a twist that may step "
        "between two of them (a simulated log, an /odom twist): a step is seen on time on average, not half "
        "an interval late; it lowers the EKF's RPE but moved SLAM on the built-in scenes the wrong way, so "
        "it is not the default (docs/tuning.md 'Branch rpe10')",
    )


@dataclass
class EkfStats:
    """Counts of what the filter did."""

    odometry_updates: int = 0
    gyro_updates: int = 0
    radar_accepted: int = 0
    radar_rejected: int = 0
    radar_missing: int = 0  # front-end returned no ego-velocity
    radar_invalid: int = 0  # ego-velocity or covariance not finite / not PSD: skipped
    predictions: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _FilterState:
    """The filter's state ``x`` (DIM_X,), covariance ``P`` and the last prediction's Jacobian
    ``F``: what filterpy's ``ExtendedKalmanFilter`` held for this filter. The prediction and
    the updates are :class:`OdometryEKF`'s own; filterpy's general-purpose predict (a method
    call per step, ``Q`` as a full matrix, copies of the prior) cost more than the 14-state
    algebra itself on the dense logs' wheel samples, and importing filterpy imports
    scipy.stats (docs/tuning.md "Branch speed7"). tests/test_ekf_mechanics.py checks every
    step against filterpy's filter, bit for bit."""

    __slots__ = ("x", "P", "F")

    def __init__(self, x: np.ndarray, P: np.ndarray):
        self.x, self.P, self.F = x, P, np.eye(DIM_X)


def _pose2(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


class OdometryEKF:
    """Planar odometry EKF (see the module docstring for the state).

    Feed it in time order: :meth:`process_frame_inputs` (wheels and gyro of one frame, merged in
    time) or :meth:`process_odometry` / :meth:`process_imu`, then
    :meth:`update_radar_velocity` at the frame time. Read :attr:`pose` / :attr:`pose_cov`.

    Args:
        config: filter settings.
        radar_mount: (l_x_m, l_y_m, yaw_rad) of the radar in the robot frame.
        start_pose: (x_m, y_m, yaw_rad) T_world_robot at the first measurement time.
        start_time_s: time of ``start_pose``; default the first measurement's time.
    """

    def __init__(
        self,
        config: EkfConfig | None = None,
        radar_mount: Sequence[float] = (0.15, 0.0, 0.0),
        start_pose: Sequence[float] = (0.0, 0.0, 0.0),
        start_time_s: float | None = None,
    ):
        self.config = cfg = config or EkfConfig()
        lx, ly, myaw = (float(a) for a in radar_mount)
        c, s = math.cos(myaw), math.sin(myaw)
        Rt = np.array([[c, s], [-s, c]])  # R_mount^T
        # radar measurement is linear in (v, w): z = H_radar[:, [v, w]] @ (v, w)
        self._H_radar = np.zeros((2, DIM_X))
        self._H_radar[:, IV] = Rt @ np.array([1.0, 0.0])
        self._H_radar[:, IW] = Rt @ np.array([-ly, lx])
        self._H_radar[1, IRVY] = 1.0
        self._gate_d2 = chi2_quantile(cfg.gate_probability, 2)
        self._w_gate_d2 = chi2_quantile(cfg.yaw_rate_step_gate_probability, 1)
        self._R_wheel = np.diag([cfg.wheel_speed_sigma_mps**2, (cfg.wheel_yaw_rate_sigma_degps * _DEG) ** 2])
        self._R_radar_floor = np.eye(2) * cfg.radar_sigma_floor_mps**2
        self._R_gyro = np.array([[(cfg.gyro_yaw_rate_sigma_degps * _DEG) ** 2]])
        self._var_v_step = cfg.speed_step_sigma_mps**2
        self._var_w_step = (cfg.yaw_rate_step_sigma_degps * _DEG) ** 2
        self._q_density = np.zeros(DIM_X)
        self._q_slip = np.array([cfg.slip_sigma_m**2, cfg.slip_sigma_m**2, (cfg.slip_sigma_deg * _DEG) ** 2])
        self._q_density[IV] = cfg.accel_sigma_mps2**2
        self._q_density[IW] = (cfg.yaw_accel_sigma_degps2 * _DEG) ** 2
        self._q_density[ISCALE] = cfg.scale_rw_sigma**2
        self._q_density[IBIAS] = (cfg.yaw_rate_bias_rw_sigma_degps * _DEG) ** 2
        self._q_density[IGBIAS] = (cfg.gyro_bias_rw_sigma_degps * _DEG) ** 2

        x = np.zeros(DIM_X)
        x[0:3] = [float(a) for a in start_pose]
        x[IYAW] = float(wrap_angle(x[IYAW]))
        x[ICLONE] = x[0:3]
        sig = np.zeros(DIM_X)
        sig[[IX, IY]] = cfg.init_xy_sigma_m
        sig[IYAW] = cfg.init_yaw_sigma_deg * _DEG
        sig[IV] = cfg.init_speed_sigma_mps
        sig[IW] = cfg.init_yaw_rate_sigma_degps * _DEG
        sig[ISCALE] = cfg.init_scale_sigma
        sig[IBIAS] = cfg.init_yaw_rate_bias_sigma_degps * _DEG
        sig[IGBIAS] = cfg.init_gyro_bias_sigma_degps * _DEG
        sig[IRVY] = cfg.radar_vy_bias_sigma_mps
        sig[IRKY] = cfg.radar_vy_scale_sigma
        P = np.diag(sig**2)
        # the start pose uncertainty is given in the robot frame; the filter's error is world-frame
        A0 = _pose2(x[0:3]).AdjointMap()
        P[0:3, 0:3] = A0 @ P[0:3, 0:3] @ A0.T
        P[ICLONE, ICLONE] = P[0:3, 0:3]
        P[ICLONE, 0:3] = P[0:3, 0:3]
        P[0:3, ICLONE] = P[0:3, 0:3]
        self._kf = _FilterState(x, P)
        # rows that take a gain: the velocity block, and the poses when correct_pose
        self._gain_rows = np.zeros(DIM_X, dtype=bool)
        self._gain_rows[_IA] = True
        if cfg.correct_pose:
            self._gain_rows[0:3] = self._gain_rows[ICLONE] = self._gain_rows[IRSCALE] = True
        # the radar's rows: without the yaw-rate biases unless radar_updates_yaw_rate_biases
        self._radar_gain_rows = self._gain_rows.copy()
        if not cfg.radar_updates_yaw_rate_biases:
            self._radar_gain_rows[[IBIAS, IGBIAS]] = False
        # the rows without gain as indices (zeroing by index costs a third of a boolean mask)
        self._no_gain_rows = np.flatnonzero(~self._gain_rows)
        self._radar_no_gain_rows = np.flatnonzero(~self._radar_gain_rows)
        # the wheels' Jacobian: constant but for the speed row's scale terms (set per sample)
        self._H_wheel = np.zeros((2, DIM_X))
        self._H_wheel[1, IW] = self._H_wheel[1, IBIAS] = 1.0
        self._I = np.eye(DIM_X)
        self._F = np.eye(DIM_X)
        # the flat indices of the diagonal of P beyond the pose (the pose block's noise is the slip)
        self._q_flat = np.arange(3, DIM_X) * (DIM_X + 1)
        self._q_twist = self._q_density[3:].copy()
        self._t: float | None = None if start_time_s is None else float(start_time_s)
        self._last_t = {"odometry": -math.inf, "imu": -math.inf, "radar": -math.inf}
        self._stats = EkfStats()
        self._radar_is_reference = False
        #: the sample time (not the filter time: see sample_lead_fraction) of the last yaw-rate step
        self._last_w_step_t = -math.inf
        #: (innovation (2,), innovation covariance (2,2)) of the last radar measurement, gated or not
        self.last_radar_innovation: tuple[np.ndarray, np.ndarray] | None = None

    # ---- read-out ------------------------------------------------------------------------
    @property
    def t(self) -> float | None:
        """Filter time (s), None before the first measurement."""
        return self._t

    @property
    def pose(self) -> np.ndarray:
        """(3,) x_m, y_m, yaw_rad of T_world_robot."""
        return self._kf.x[0:3].copy()

    @property
    def pose_cov(self) -> np.ndarray:
        """(3, 3) covariance of :attr:`pose` in gtsam's Pose2 tangent (right perturbation,
        ``T_true = T_est Exp(xi)``, xi = (x_m, y_m, theta_rad) in the robot frame; m^2, m rad, rad^2).
        To first order its position block is the position covariance in the robot frame."""
        A = _pose2(self._kf.x[0:3]).inverse().AdjointMap()
        C = A @ self._kf.P[0:3, 0:3] @ A.T
        return 0.5 * (C + C.T)

    @property
    def pose_cov_world(self) -> np.ndarray:
        """(3, 3) covariance of the world-frame pose error ``T_true = Exp(xi) T_est`` (the filter's own)."""
        return self._kf.P[0:3, 0:3].copy()

    @property
    def state(self) -> np.ndarray:
        """(12,) full state (see the module docstring)."""
        return self._kf.x.copy()

    @property
    def state_cov(self) -> np.ndarray:
        """(12, 12) full covariance; the pose blocks are in the world-frame tangent (module docstring)."""
        return self._kf.P.copy()

    @property
    def speed_mps(self) -> float:
        return float(self._kf.x[IV])

    @property
    def yaw_rate_radps(self) -> float:
        return float(self._kf.x[IW])

    @property
    def scale(self) -> float:
        """Wheel-speed scale error: v_wheel = (1 + scale) v_true."""
        return float(self._kf.x[ISCALE])

    @property
    def wheel_scale_sigma(self) -> float:
        """1-sigma of the wheel scale against the true speed: the estimated ratio to the speed
        reference and the reference's own scale error (radar_scale_sigma once the radar is used)."""
        P = self._kf.P
        return math.sqrt(P[ISCALE, ISCALE] + P[IRSCALE, IRSCALE])

    @property
    def yaw_rate_bias_radps(self) -> float:
        """Wheel yaw-rate bias: w_wheel = w_true + bias."""
        return float(self._kf.x[IBIAS])

    @property
    def gyro_bias_radps(self) -> float:
        return float(self._kf.x[IGBIAS])

    @property
    def stats(self) -> dict[str, float]:
        """The counts of :class:`EkfStats` and the current calibration estimates with their
        1-sigma (wheel scale, wheel and gyro yaw-rate bias in deg/s), to set against the truth.

        With wheels and a gyro, also the two combinations of their biases that observability
        separates: the difference ``bias_difference`` (what co-timed samples observe) and the
        1-sigma of their mean ``bias_mean_sigma_degps`` (what nothing observes: it keeps its
        prior, and the heading drifts with its error)."""
        P = self._kf.P
        x = self._kf.x
        out: dict[str, float] = self._stats.as_dict()
        out["scale"], out["scale_sigma"] = float(x[ISCALE]), self.wheel_scale_sigma
        for key, i in (("yaw_rate_bias", IBIAS), ("gyro_bias", IGBIAS)):
            out[f"{key}_degps"] = math.degrees(float(x[i]))
            out[f"{key}_sigma_degps"] = math.degrees(math.sqrt(P[i, i]))
        var_diff = P[IBIAS, IBIAS] + P[IGBIAS, IGBIAS] - 2.0 * P[IBIAS, IGBIAS]
        var_mean = 0.25 * (P[IBIAS, IBIAS] + P[IGBIAS, IGBIAS] + 2.0 * P[IBIAS, IGBIAS])
        out["bias_difference_degps"] = math.degrees(float(x[IBIAS] - x[IGBIAS]))
        out["bias_difference_sigma_degps"] = math.degrees(math.sqrt(max(var_diff, 0.0)))
        out["bias_mean_sigma_degps"] = math.degrees(math.sqrt(max(var_mean, 0.0)))
        return out

    # ---- keyframe increments ---------------------------------------------------------------
    def mark_keyframe(self) -> None:
        """Clone the current pose: later increments are relative to it."""
        x, P = self._kf.x, self._kf.P
        x[ICLONE] = x[0:3]
        P[ICLONE, :] = P[0:3, :]
        P[:, ICLONE] = P[:, 0:3]
        P[ICLONE, ICLONE] = P[0:3, 0:3]

    def increment_since_keyframe(self) -> tuple[np.ndarray, np.ndarray]:
        """Relative motion keyframe -> now, for a ``gtsam.BetweenFactorPose2``.

        Returns:
            delta (3,): Pose2 between(T_keyframe, T_now) as (dx_m, dy_m, dyaw_rad), translation
                in the keyframe's frame.
            cov (3, 3): its covariance in gtsam's Pose2 tangent convention (right perturbation,
                delta_true = delta * Exp(xi), order x, y, theta), propagated from the joint
                covariance of the clone and the current pose.
        """
        x, P = self._kf.x, self._kf.P
        a, b = x[ICLONE], x[0:3]
        delta = relative_pose(a, b)
        # world-frame errors xi_a, xi_b: T_a^-1 Exp(-xi_a) Exp(xi_b) T_b = delta Exp(Ad(T_b^-1) (xi_b - xi_a))
        # to first order; xi_b - xi_a is the twist error integrated between the two, small even
        # when both carry a large common heading drift
        P_diff = P[0:3, 0:3] - P[0:3, ICLONE] - P[ICLONE, 0:3] + P[ICLONE, ICLONE]
        A = _pose2(b).inverse().AdjointMap()
        cov = A @ P_diff @ A.T
        return delta, 0.5 * (cov + cov.T)

    # ---- prediction --------------------------------------------------------------------------
    def predict_to(self, t: float) -> None:
        """Propagate the state to time ``t`` (s) with the motion model, in steps <= max_step_s."""
        t = float(t)
        if self._t is None:
            self._t = t
            return
        if t < self._t:
            raise TimestampError(
                f"prediction to t={t!r} s is before the filter time {self._t!r} s "
                "(streams must be fed in time order; merge them with process_frame_inputs)"
            )
        remaining = t - self._t
        if remaining > 0.0:
            # a long gap (a paused recording, a broken clock) costs at most MAX_PREDICTION_STEPS
            n = min(max(1, math.ceil(remaining / self.config.max_step_s - 1e-9)), MAX_PREDICTION_STEPS)
            dt = remaining / n
            for _ in range(n):
                self._predict_step(dt)
        self._t = t

    def _predict_step(self, dt: float) -> None:
        kf = self._kf
        x = kf.x
        px, py, yaw, v, w, e = x[IX], x[IY], x[IYAW], x[IV], x[IW], x[IRSCALE]
        yaw_mid = yaw + 0.5 * w * dt
        cm, sm = math.cos(yaw_mid), math.sin(yaw_mid)
        k_true = 1.0 - e
        x_mid = px + 0.5 * k_true * v * dt * cm
        y_mid = py + 0.5 * k_true * v * dt * sm
        # world-frame pose error: xi_{k+1} = xi_k + Ad(T_mid) (dv dt, 0, dw dt), where
        # Ad(T) = [[R, (y, -x)^T], [0, 1]] (gtsam Pose2.AdjointMap); the midpoint pose stands for
        # T_k J_l(u dt) of the step. F is the identity except these columns of the pose rows.
        F = self._F
        F[IX, IV] = k_true * dt * cm
        F[IY, IV] = k_true * dt * sm
        F[IX, IW] = dt * y_mid
        F[IY, IW] = -dt * x_mid
        F[IYAW, IW] = dt
        # the true speed is (1 - e) v: a radar scale error e moves the pose by Ad(T) (-v dt, 0, 0)
        F[IX, IRSCALE] = -v * dt * cm
        F[IY, IRSCALE] = -v * dt * sm
        kf.F = F
        # the nonlinear state prediction: midpoint heading, the true speed (1 - e) v (e is 0
        # until the radar is the speed reference)
        v_true = k_true * v
        x[IX] = px + v_true * dt * cm
        x[IY] = py + v_true * dt * sm
        x[IYAW] = wrap_angle(yaw + w * dt)
        # P = F P F^T + Q with Q diagonal (the twist and calibration random walks) except the
        # pose block: the slip is white noise on the body twist, in the world tangent
        # Ad(T) S Ad(T)^T
        P = np.dot(F, kf.P).dot(F.T)
        P.flat[self._q_flat] += self._q_twist * dt
        Ad = np.array([[cm, -sm, y_mid], [sm, cm, -x_mid], [0.0, 0.0, 1.0]])
        P[0:3, 0:3] += (Ad * (self._q_slip * dt)) @ Ad.T
        kf.P = 0.5 * (P + P.T)
        self._stats.predictions += 1

    # ---- measurements ------------------------------------------------------------------------
    def _advance(self, stream: str, t: float, t_effect: float | None = None) -> None:
        """Predict to a sample of ``stream`` taken at ``t``, which takes effect at ``t_effect``
        (default ``t``; :meth:`_effect_times`); ``_last_t`` keeps the sample times."""
        if not math.isfinite(t):
            raise TimestampError(f"{stream} stream: non-finite timestamp {t!r}")
        last = self._last_t[stream]
        if t <= last:
            kind = "duplicate" if t == last else "out of order"
            raise TimestampError(f"{stream} stream: timestamp {t!r} s is not after the previous {last!r} s ({kind})")
        if self._t is not None and t < self._t:
            raise TimestampError(
                f"{stream} stream: sample at t={t!r} s is older than the filter time {self._t!r} s "
                "(merge the streams with process_frame_inputs)"
            )
        self.predict_to(t if t_effect is None else t_effect)
        self._last_t[stream] = t

    def _effect_times(self, t: np.ndarray, stream: str) -> np.ndarray:
        """When each sample of ``stream`` (times ``t``, increasing) takes effect: ``sample_lead_fraction``
        of the interval since the stream's previous sample before ``t``, none after a gap beyond
        ``hold_timeout_s`` (the first sample: no interval), never before the filter time nor after ``t``."""
        f = self.config.sample_lead_fraction
        if f == 0.0 or t.size == 0:
            return t
        led = sample_effect_times(t, f, self.config.hold_timeout_s, self._last_t[stream])
        floor = -math.inf if self._t is None else self._t
        return np.minimum(t, np.maximum(led, floor))

    def _update(
        self, z: np.ndarray, H: np.ndarray, hx: np.ndarray, R: np.ndarray, no_gain_rows: np.ndarray | None = None
    ) -> None:
        """Fuse one measurement: the optimal gain on the rows that take one, zero on the others
        (``no_gain_rows``, indices; default those of the wheels and gyro).

        Schmidt ("consider") update: rows without gain (the poses by default, the radar's v_y
        bias and scale always) keep their estimate, and the Joseph form
        ``P = (I - K H) P (I - K H)^T + K R K^T`` keeps the covariance exact for that gain, so
        their variance and correlations still reach the estimated rows. With zero gain on the
        poses they are the integral of the filtered velocities: weak, noisy evidence on the
        yaw-rate bias does not make them jump.
        """
        kf = self._kf
        P = kf.P
        PHt = P @ H.T
        K = np.linalg.solve(H @ PHt + R, PHt.T).T
        K[self._no_gain_rows if no_gain_rows is None else no_gain_rows] = 0.0
        before = kf.x
        kf.x = before + K @ (z - hx)
        IKH = self._I - K @ H
        P = IKH @ P @ IKH.T + K @ R @ K.T
        kf.P = 0.5 * (P + P.T)
        if self.config.correct_pose:
            # the pose rows of K y are world-frame tangent corrections: retract T <- Exp(d) T
            for ip in (slice(0, 3), ICLONE):
                d = kf.x[ip] - before[ip]
                T = gtsam.Pose2.Expmap(d).compose(_pose2(before[ip]))
                kf.x[ip] = (T.x(), T.y(), T.theta())

    def _step_twist(self, speed: bool, yaw_rate: bool, t_sample: float | None = None) -> None:
        """Allow the held twist to change at a sample (taken at ``t_sample``, default the filter
        time): variance added to v and/or w."""
        P = self._kf.P
        if speed:
            P[IV, IV] += self._var_v_step
        if yaw_rate:
            P[IW, IW] += self._var_w_step
            self._last_w_step_t = self._t if t_sample is None else t_sample

    def _step_yaw_rate(self, y_radps: float, H_row: np.ndarray, var_meas: float, t_sample: float) -> None:
        """Let the yaw rate step at a wheel or gyro sample (taken at ``t_sample``), at most once per instant.

        If the wheels and the gyro both stepped it at one instant, each would see a fresh yaw
        rate and nothing would compare them: the difference of their biases would be left to
        the radar's lever arm alone. A sample within ``yaw_rate_same_instant_s`` of the last step
        sees the same yaw rate, unless its innovation fails the chi-square gate
        ``yaw_rate_step_gate_probability`` (the yaw rate changed in between: step after all).
        "Within" compares the sample times, not the filter times: with ``sample_lead_fraction`` a
        50 Hz wheel sample and a 100 Hz gyro sample of one instant take effect at different times.
        """
        P = self._kf.P
        recent = t_sample - self._last_w_step_t <= self.config.yaw_rate_same_instant_s
        if recent and y_radps**2 <= self._w_gate_d2 * (H_row @ P @ H_row + var_meas):
            return
        self._step_twist(False, True, t_sample)

    def _recent(self, stream: str) -> bool:
        return self._t is not None and self._t - self._last_t[stream] <= self.config.hold_timeout_s

    def _wheel_update(self, v_meas: float, w_meas: float, t_sample: float) -> None:
        self._step_twist(True, False)
        x = self._kf.x
        H = self._H_wheel
        H[0, IV] = 1.0 + x[ISCALE]
        H[0, ISCALE] = x[IV]
        hx = np.array([(1.0 + x[ISCALE]) * x[IV], x[IW] + x[IBIAS]])
        self._step_yaw_rate(w_meas - hx[1], H[1], self._R_wheel[1, 1], t_sample)
        self._update(np.array([v_meas, w_meas]), H, hx, self._R_wheel)
        self._stats.odometry_updates += 1

    def _gyro_update(self, w_meas: float, t_sample: float) -> None:
        x = self._kf.x
        H = np.zeros((1, DIM_X))
        H[0, IW] = 1.0
        H[0, IGBIAS] = 1.0
        self._step_yaw_rate(w_meas - x[IW] - x[IGBIAS], H[0], self._R_gyro[0, 0], t_sample)
        self._update(np.array([w_meas]), H, np.array([x[IW] + x[IGBIAS]]), self._R_gyro)
        self._stats.gyro_updates += 1

    @staticmethod
    def _arrays(samples, names: tuple[str, ...], stream: str) -> list[np.ndarray]:
        arrs = [np.asarray(getattr(samples, n), dtype=float).ravel() for n in names]
        if len({a.size for a in arrs}) != 1:
            raise RadarSlamError(f"{stream} stream: fields {names} have different lengths {[a.size for a in arrs]}")
        check_increasing(arrs[0], stream)
        for a, n in zip(arrs[1:], names[1:]):
            if not np.all(np.isfinite(a)):
                i = int(np.flatnonzero(~np.isfinite(a))[0])
                raise RadarSlamError(f"{stream} stream: {n} of the sample at t={arrs[0][i]!r} s is not finite")
        return arrs

    def process_odometry(self, samples: OdometrySamples) -> None:
        """Predict to each wheel sample and update with it (ignored when use_wheels is False)."""
        t, v, w = self._arrays(samples, ("t", "v_mps", "w_radps"), "odometry")
        te = self._effect_times(t, "odometry")
        for i in range(t.size):
            self._advance("odometry", float(t[i]), float(te[i]))
            if self.config.use_wheels:
                self._wheel_update(float(v[i]), float(w[i]), float(t[i]))
        if t.size:
            self.predict_to(float(t[-1]))  # led samples leave the filter before the last sample time

    def process_imu(self, samples: ImuSamples | None) -> None:
        """Predict to each gyro sample and update with it (ignored when use_gyro is False)."""
        if samples is None:
            return
        t, g = self._arrays(samples, ("t", "yaw_rate_radps"), "imu")
        te = self._effect_times(t, "imu")
        for i in range(t.size):
            self._advance("imu", float(t[i]), float(te[i]))
            if self.config.use_gyro:
                self._gyro_update(float(g[i]), float(t[i]))
        if t.size:
            self.predict_to(float(t[-1]))

    def _with_gyro_instants(self, events: list, t_gyro: np.ndarray, te_gyro: np.ndarray) -> list:
        """The wheel events of a sample time that a gyro sample shares (within
        ``yaw_rate_same_instant_s``) take effect with that gyro sample, at the later of the two
        effect times: a 50 Hz wheel sample led by half its interval would otherwise hold the yaw rate
        alone for a quarter of it before the 100 Hz gyro sample of its instant, its coarser
        sampling reaching the heading."""
        tol = self.config.yaw_rate_same_instant_s
        out = []
        for ev in events:
            if ev[1] == 0:
                j = int(np.searchsorted(t_gyro, ev[2] - tol))
                if j < t_gyro.size and t_gyro[j] <= ev[2] + tol:
                    ev = (max(ev[0], float(te_gyro[j])), *ev[1:])
            out.append(ev)
        return out

    def process_frame_inputs(
        self, odometry: OdometrySamples | None, imu: ImuSamples | None, t_frame: float | None = None
    ) -> None:
        """Process one frame's wheel and gyro samples merged in time order (of when each takes
        effect, :meth:`_effect_times`), then predict to t_frame (default: the last sample's time)."""
        events: list[tuple[float, int, float, float, float]] = []
        if odometry is not None and len(odometry):
            t, v, w = self._arrays(odometry, ("t", "v_mps", "w_radps"), "odometry")
            te = self._effect_times(t, "odometry")
            events += [(float(te[i]), 0, float(t[i]), float(v[i]), float(w[i])) for i in range(t.size)]
        if imu is not None and len(imu):
            t, g = self._arrays(imu, ("t", "yaw_rate_radps"), "imu")
            te = self._effect_times(t, "imu")
            events += [(float(te[i]), 1, float(t[i]), float(g[i]), 0.0) for i in range(t.size)]
            # the wheel events come first: a wheel event at the head means the frame has wheels
            if events[0][1] == 0 and self.config.sample_lead_fraction > 0.0:
                events = self._with_gyro_instants(events, t, te)
        events.sort(key=lambda e: (e[0], e[1], e[2]))
        for te, kind, ts, a, b in events:
            if kind == 0:
                self._advance("odometry", ts, te)
                if self.config.use_wheels:
                    self._wheel_update(a, b, ts)
            else:
                self._advance("imu", ts, te)
                if self.config.use_gyro:
                    self._gyro_update(a, ts)
        if t_frame is None and events:
            t_frame = max(e[2] for e in events)
        if t_frame is not None:
            self.predict_to(float(t_frame))

    def update_radar_velocity(
        self, t: float, velocity_radar_mps: np.ndarray | None, cov: np.ndarray | None = None
    ) -> bool:
        """Predict to ``t`` and fuse the radar ego-velocity, behind a chi-square gate.

        Args:
            t: measurement time (s).
            velocity_radar_mps: (2,) (v_x, v_y) of the radar frame in the radar frame, or None
                when the front-end found none (then only the prediction happens).
            cov: (2, 2) its covariance (m^2/s^2).

        Returns:
            True when the update was applied, False when gated out, missing or radar disabled.
        """
        self._advance("radar", float(t))
        if velocity_radar_mps is None or not self.config.use_radar:
            self._stats.radar_missing += velocity_radar_mps is None
            return False
        z = np.asarray(velocity_radar_mps, dtype=float).reshape(-1)
        if cov is None:
            raise RadarSlamError(f"radar stream: ego-velocity at t={t!r} s comes without a covariance")
        R = np.asarray(cov, dtype=float)
        if z.shape != (2,) or R.shape != (2, 2):
            raise RadarSlamError(
                f"radar stream: ego-velocity at t={t!r} s must be (2,) with a (2, 2) covariance, "
                f"got shapes {z.shape} and {R.shape}"
            )
        R = 0.5 * (R + R.T)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))) or np.linalg.eigvalsh(R)[0] < -1e-12:
            # a degenerate fit of the front-end: not a measurement, and not the user's fault
            self._stats.radar_invalid += 1
            if self._stats.radar_invalid == 1:
                logger.warning("radar ego-velocity at t=%.3f s is not finite / PSD; skipped (counted in stats)", t)
            return False
        R = self.config.radar_cov_scale * R + self._R_radar_floor
        # without recent wheel (or gyro) samples the radar frames hold the twist themselves
        wheels = self.config.use_wheels and self._recent("odometry")
        gyro = self.config.use_gyro and self._recent("imu")
        self._step_twist(not wheels, not (wheels or gyro))
        kf, H = self._kf, self._H_radar.copy()
        u = H[:, _IA] @ kf.x[_IA]  # the radar-frame velocity of the twist
        u_rot = H[1, IW] * kf.x[IW]  # the part of its v_y the rotation makes
        H[1, IRKY] = u_rot
        hx = u + np.array([0.0, kf.x[IRKY] * u_rot + kf.x[IRVY]])
        y = z - hx
        S = H @ kf.P @ H.T + R
        self.last_radar_innovation = (y, S)
        d2 = float(y @ np.linalg.solve(S, y))
        if d2 > self._gate_d2:
            self._stats.radar_rejected += 1
            logger.debug("radar ego-velocity at t=%.3f s gated out (d2=%.1f > %.1f)", t, d2, self._gate_d2)
            return False
        self._update(z, H, hx, R, self._radar_no_gain_rows)
        self._stats.radar_accepted += 1
        if not self._radar_is_reference:
            # from now on the speed is on the radar's scale: its scale error reaches the poses
            # (e is uncorrelated with everything so far: setting its variance now is consistent)
            self._radar_is_reference = True
            kf.x[IRSCALE] = self.config.radar_scale_mean
            kf.P[IRSCALE, IRSCALE] = self.config.radar_scale_sigma**2
        return True


class OdometryStage:
    """The EKF's per-frame step, shared by :class:`~radarslam.backend.pipeline.SlamPipeline`
    and :func:`run_ekf`: the filter starts at the first frame (its start pose holds at the
    earliest of the frame time and the frame's first wheel or gyro sample), :meth:`predict`
    fuses a frame's wheel and gyro samples merged in time up to the frame time, and
    :meth:`update` the radar ego-velocity at the frame time.

    Args:
        config: filter settings, or a function of the first frame that returns them (the
            pipeline pins the wheel scale when the log has no velocity aid).
        radar_mount: (l_x_m, l_y_m, yaw_rad) of the radar in the robot frame.
        start_pose: (x_m, y_m, yaw_rad) T_world_robot at the start.
    """

    def __init__(
        self,
        config: EkfConfig | Callable[[Frame], EkfConfig] | None,
        radar_mount: Sequence[float] = (0.15, 0.0, 0.0),
        start_pose: Sequence[float] = (0.0, 0.0, 0.0),
    ):
        self._config = config
        self.radar_mount = radar_mount
        self.start_pose = start_pose
        self.ekf: OdometryEKF | None = None

    def predict(self, frame: Frame) -> OdometryEKF:
        """Start the filter at the first frame, then fuse the frame's wheel and gyro samples and
        predict to the frame time."""
        if self.ekf is None:
            t_start = [float(frame.t)] + [
                float(np.min(s.t)) for s in (frame.odometry, frame.imu) if s is not None and len(s)
            ]
            config = self._config(frame) if callable(self._config) else self._config
            self.ekf = OdometryEKF(config, self.radar_mount, self.start_pose, start_time_s=min(t_start))
        self.ekf.process_frame_inputs(frame.odometry, frame.imu, float(frame.t))
        return self.ekf

    def update(self, frame: Frame, velocity_radar_mps: np.ndarray | None, cov: np.ndarray | None) -> bool:
        """Fuse the frame's radar ego-velocity (None: none found), as
        :meth:`OdometryEKF.update_radar_velocity`."""
        return self.ekf.update_radar_velocity(float(frame.t), velocity_radar_mps, cov)


@dataclass
class EkfRun:
    """What :func:`run_ekf` returns besides the trajectory (kept small and plain)."""

    trajectory: Trajectory2D
    covariances: np.ndarray  # (N, 3, 3) pose covariance at each frame
    stats: dict[str, float]
    scale: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) scale estimate per frame
    yaw_rate_bias_radps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,)
    scale_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) 1-sigma of the scale state
    #: (N,) 1-sigma of the wheel scale against the true speed (with the radar's own scale error)
    wheel_scale_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_rate_bias_sigma_radps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,)


def run_ekf(
    log_frames: Iterable[Frame],
    ego_velocities: Iterable[tuple[np.ndarray, np.ndarray] | None] | None,
    config: EkfConfig | None = None,
    radar_mount: Sequence[float] = (0.15, 0.0, 0.0),
    start_pose: Sequence[float] = (0.0, 0.0, 0.0),
    source: str = "log",
    progress: bool = False,
    history: EkfRun | None = None,
) -> tuple[Trajectory2D, np.ndarray, dict[str, float]]:
    """Run the EKF over frames; one pose per frame, after that frame's radar update.

    Args:
        log_frames: frames in time order (``.t``, ``.odometry``, ``.imu``).
        ego_velocities: per frame ``(velocity_radar_mps (2,), cov (2, 2))`` or None; None for
            the whole argument runs without radar.
        source: the log's path, named in errors.
        history: if given, filled with per-frame scale and bias estimates.

    Returns:
        (trajectory, covariances (N, 3, 3), stats).

    Raises:
        LogFormatError: out-of-order/duplicate timestamps or bad values, naming source and frame.
    """
    from radarslam.progress import progress as progress_bar

    stage = OdometryStage(config, radar_mount, start_pose)
    vel_iter = iter(ego_velocities) if ego_velocities is not None else None
    ts, poses, covs, calib = [], [], [], []
    for frame in progress_bar(desc="EKF", unit="frame", enabled=progress, iterable=log_frames):
        ev = next(vel_iter, None) if vel_iter is not None else None
        try:
            ekf = stage.predict(frame)
            stage.update(frame, *(ev if ev is not None else (None, None)))
        except RadarSlamError as exc:
            raise LogFormatError(source, str(exc), frame=frame.index) from exc
        ts.append(float(frame.t))
        poses.append(ekf.pose)
        covs.append(ekf.pose_cov)
        P = ekf._kf.P
        calib.append(
            (
                ekf.scale,
                ekf.yaw_rate_bias_radps,
                math.sqrt(P[ISCALE, ISCALE]),
                math.sqrt(P[IBIAS, IBIAS]),
                ekf.wheel_scale_sigma,
            )
        )
    poses_a = np.array(poses).reshape(-1, 3)
    traj = Trajectory2D(np.array(ts), poses_a[:, 0], poses_a[:, 1], poses_a[:, 2])
    covs_a = np.array(covs).reshape(-1, 3, 3)
    stats = stage.ekf.stats if stage.ekf is not None else EkfStats().as_dict()
    if history is not None:
        history.trajectory, history.covariances, history.stats = traj, covs_a, stats
        c = np.array(calib).reshape(-1, 5)
        history.scale, history.yaw_rate_bias_radps = c[:, 0], c[:, 1]
        history.scale_sigma, history.yaw_rate_bias_sigma_radps = c[:, 2], c[:, 3]
        history.wheel_scale_sigma = c[:, 4]
    return traj, covs_a, stats
