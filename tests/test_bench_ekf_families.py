"""The truth diagnostics of bench/bench_ekf_families.py (issue 16 item 4): what the wheels' own
errors would be without their luck, and the rule that the many-seed mode tunes on train seeds only."""

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from bench_ekf_families import _information, _seed_sources, _wheel_diagnostics  # noqa: E402

from radarslam.backend.ekf import EkfConfig  # noqa: E402
from radarslam.types import OdometrySamples, Trajectory2D  # noqa: E402


def _arc_drive(scale_error: float, bias_degps: float):
    """0.4 m/s for 40 s on a circle of 0.05 rad/s, wheels at 50 Hz with a scale error and a bias,
    no noise; the truth at 20 Hz."""
    t_odo = np.arange(0.0, 40.0 + 1e-9, 0.02)
    w_true = 0.05
    odo = OdometrySamples(
        t_odo, np.full(t_odo.size, 0.4 * (1.0 + scale_error)), np.full(t_odo.size, w_true + math.radians(bias_degps))
    )
    t = np.arange(0.0, 40.0 + 1e-9, 0.05)
    r = 0.4 / w_true
    gt = Trajectory2D(t, r * np.sin(w_true * t), r * (1.0 - np.cos(w_true * t)), w_true * t)
    return odo, gt, SimpleNamespace(scale_error=scale_error, yaw_rate_bias=bias_degps)


def test_wheels_at_their_true_scale_have_no_error_and_their_heading_nothing_beyond_the_bias():
    """A 3 % scale error alone: the wheels' ATE is centimetres, with the scale made exact it is
    zero (to the forward hold's chord error); a 0.1 deg/s bias alone leaves no heading error
    beyond 0.1 deg/s x 40 s."""
    odo, gt, noise = _arc_drive(0.03, 0.0)
    ate_exact, beyond = _wheel_diagnostics(odo, (0.0, 0.0, 0.0), gt, noise)
    assert ate_exact < 1e-3 and abs(beyond) < 1e-6
    odo, gt, noise = _arc_drive(0.0, 0.1)
    _, beyond = _wheel_diagnostics(odo, (0.0, 0.0, 0.0), gt, noise)
    assert abs(beyond) < 1e-3, beyond


def test_information_is_zero_at_the_prior_and_one_when_observed():
    cfg = EkfConfig()
    stats = {
        "radar_accepted": 1,
        "scale_sigma": 0.0,
        "yaw_rate_bias_sigma_degps": cfg.init_yaw_rate_bias_sigma_degps,
        "gyro_bias_sigma_degps": cfg.init_gyro_bias_sigma_degps,
        "bias_difference_sigma_degps": 0.0,
        "bias_mean_sigma_degps": 0.5 * math.hypot(cfg.init_yaw_rate_bias_sigma_degps, cfg.init_gyro_bias_sigma_degps),
    }
    info = _information(stats, cfg, gyro=True)
    assert info["scale"] == pytest.approx(1.0) and info["diff"] == pytest.approx(1.0)
    assert info["bias"] == pytest.approx(0.0) and info["mean"] == pytest.approx(0.0)


def test_the_many_seed_mode_refuses_the_test_seeds():
    assert len(_seed_sources("3:5")) == 14
    with pytest.raises(SystemExit):
        _seed_sources("990:1001")
