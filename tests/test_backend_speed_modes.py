"""The EKF's forward speed from the long mode's points (``frontend.speed_modes``).

A dual-mode scan whose short-mode points read |v_r| low (the leakage of stronger reflectors
beyond the short FOV, docs/tuning.md): the fused fit's v_x comes out low, the long points' v_x
is the radar's true speed, and v_y stays the fused fit's (the short mode's wide aperture).
"""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.backend.config import FrontendSection
from radarslam.backend.scans import PointScans, speed_from_modes, speed_points
from radarslam.frontend import estimate_ego_velocity
from radarslam.types import Frame, empty_points

V_TRUE = np.array([0.45, 0.012])  # radar frame, m/s
SHORT_LOW = 0.01  # short points' |v_r| 1 % low


def _scan(seed: int = 0, noise_mps: float = 2e-4) -> np.ndarray:
    """Static points: 30 long within +-20 deg, 30 short within +-60 deg (|v_r| SHORT_LOW low)."""
    rng = np.random.default_rng(seed)
    az = np.r_[rng.uniform(-20, 20, 30), rng.uniform(-60, 60, 30)]
    rng_m = rng.uniform(1.0, 8.0, az.size)
    pts = empty_points(az.size)
    a = np.radians(az)
    pts["x"], pts["y"] = rng_m * np.cos(a), rng_m * np.sin(a)
    pts["range"], pts["azimuth"] = rng_m, a
    vr = -(V_TRUE[0] * np.cos(a) + V_TRUE[1] * np.sin(a))
    vr[30:] *= 1.0 - SHORT_LOW
    pts["radial_velocity"] = vr + rng.normal(0.0, noise_mps, az.size)
    pts["snr_db"] = 30.0
    pts["mode"] = np.r_[np.full(30, "long"), np.full(30, "short")]
    return pts


def _long(points):
    return speed_points(points, ["long", "both"], 20.0, 0.0)


def _fit(points):
    return estimate_ego_velocity(points, velocity_resolution_mps=0.315, hint=V_TRUE)


def test_forward_speed_from_the_long_points_is_the_true_speed():
    pts = _scan()
    fused = _fit(pts)
    assert fused.accepted
    # the fused fit carries the short mode's bias (what this change removes)
    assert fused.velocity_mps[0] / V_TRUE[0] - 1.0 < -0.003
    v, cov = speed_from_modes(pts, fused.velocity_mps, fused.cov, _long(pts), _fit)
    assert v[0] / V_TRUE[0] - 1.0 == pytest.approx(0.0, abs=5e-4)
    assert v[1] == pytest.approx(V_TRUE[1], abs=2e-3)
    assert np.all(np.linalg.eigvalsh(cov) >= 0.0)
    assert cov[0, 0] == pytest.approx(_fit(pts[pts["mode"] == "long"]).cov[0, 0])


def test_lateral_velocity_keeps_the_wide_aperture():
    """With Doppler noise, v_y conditioned on the long v_x is closer to the truth than the long
    points' own v_y (+-20 deg hardly see v_y), and v_x is unbiased where the fused fit's is not."""
    err = {"fused": [], "long": [], "combined": []}
    for seed in range(20):
        pts = _scan(seed, noise_mps=3e-3)
        fused = _fit(pts)
        v, _ = speed_from_modes(pts, fused.velocity_mps, fused.cov, _long(pts), _fit)
        err["fused"].append(fused.velocity_mps[:2] - V_TRUE)
        err["long"].append(_fit(pts[pts["mode"] == "long"]).velocity_mps[:2] - V_TRUE)
        err["combined"].append(v - V_TRUE)
    e = {k: np.array(x) for k, x in err.items()}
    assert np.mean(e["fused"][:, 0]) / V_TRUE[0] < -0.003
    assert abs(np.mean(e["combined"][:, 0])) / V_TRUE[0] < 1e-3
    rms_y = {k: float(np.sqrt(np.mean(x[:, 1] ** 2))) for k, x in e.items()}
    assert rms_y["combined"] < 0.85 * rms_y["long"]


@pytest.mark.parametrize("modes", [[], ["long", "both", "short"], ["both"]])
def test_scan_left_alone_without_a_proper_subset(modes):
    """No modes, every point in the modes, or none of them: the fused fit as it is."""
    pts = _scan()
    fused = _fit(pts)
    v, cov = speed_from_modes(pts, fused.velocity_mps, fused.cov, speed_points(pts, modes, 20.0, 0.15), _fit)
    np.testing.assert_array_equal(v, fused.velocity_mps[:2])
    np.testing.assert_array_equal(cov, fused.cov[:2, :2])


def test_speed_points_leave_out_those_beside_a_reflector_beyond_the_fov():
    pts = empty_points(4)
    # a long point at 3 m, a both point at 5 m, a short point at 3 m and 63 deg (beyond the long
    # FOV: it shares the long point's range), a short point at 4 m straight ahead
    az = np.radians([0.0, 5.0, 63.0, 0.0])
    pts["range"] = [3.0, 5.0, 3.0, 4.0]
    pts["x"], pts["y"] = pts["range"] * np.cos(az), pts["range"] * np.sin(az)
    pts["mode"] = ["long", "both", "short", "short"]
    np.testing.assert_array_equal(speed_points(pts, ["long", "both"], 20.0, 0.15), [False, True, False, False])
    np.testing.assert_array_equal(speed_points(pts, ["long", "both"], 20.0, 0.0), [True, True, False, False])
    # a single-mode scan: every point
    pts["mode"] = "long"
    assert speed_points(pts, ["long", "both"], 20.0, 0.15).all()


def test_point_scans_give_the_ekf_the_long_modes_speed():
    pts = _scan(seed=1)
    errors = {}
    for key, modes in (("fused", []), ("long", ["long", "both"])):
        source = PointScans(FrontendSection(speed_modes=modes, speed_same_range_m=0.0))
        source.set_hint(V_TRUE)
        scan = source(Frame(index=0, t=0.0, points=pts))
        errors[key] = scan.ego_velocity[0] / V_TRUE[0] - 1.0
        # the stationary labels are the fused fit's either way
        assert scan.points["stationary"].all()
    assert errors["fused"] < -0.003
    assert abs(errors["long"]) < 5e-4
