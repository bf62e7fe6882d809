"""Ego-velocity RANSAC against ground truth on synthetic point scans (any source: 2D or 3D)."""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.frontend import EgoVelocityResult, estimate_ego_velocity
from radarslam.frontend.config import EgoVelocityConfig
from radarslam.frontend.ego_velocity import classify_stationary, grow_movers
from radarslam.types import empty_points


def scan(v_true, n_static, rng, *, fov_deg=60.0, sigma_v=0.01, z_sigma=0.0, movers=(), n_ghosts=0, snr_db=np.nan):
    """Static points seeing a radar moving with v_true (2 or 3,), plus movers (velocity, count)
    and ghosts (random v_r). Returns the points and the true stationary mask."""
    v_true = np.asarray(v_true, dtype=float)
    parts, truth = [], []

    def add(n, vel_obj, static):
        az = np.radians(rng.uniform(-fov_deg, fov_deg, n))
        el = rng.normal(0.0, z_sigma, n) if z_sigma else np.zeros(n)
        r = rng.uniform(1.0, 15.0, n)
        u = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        p = empty_points(n)
        p["x"], p["y"], p["z"] = (r[:, None] * u).T
        p["range"] = r
        p["azimuth"] = az
        rel = np.zeros(3)
        rel[: v_true.size] = v_true
        if vel_obj is not None:
            rel = rel - np.asarray(vel_obj, dtype=float)  # radar velocity relative to the object
        p["radial_velocity"] = -(u @ rel) + rng.normal(0.0, sigma_v, n)
        p["snr_db"] = snr_db
        p["mode"] = "long"
        parts.append(p)
        truth.append(np.full(n, static))

    add(n_static, None, True)
    for vel, n in movers:
        add(n, list(vel) + [0.0] * (3 - len(vel)), False)
    if n_ghosts:
        g = empty_points(n_ghosts)
        az = np.radians(rng.uniform(-fov_deg, fov_deg, n_ghosts))
        g["x"], g["y"] = 8 * np.cos(az), 8 * np.sin(az)
        g["radial_velocity"] = rng.uniform(-3, 3, n_ghosts)
        parts.append(g)
        truth.append(np.zeros(n_ghosts, dtype=bool))
    return np.concatenate(parts), np.concatenate(truth)


def test_recovers_velocity_and_stationary_points_with_outliers():
    rng = np.random.default_rng(0)
    v = np.array([0.8, -0.15])
    pts, static = scan(v, 60, rng, movers=[((1.2, 0.3), 8), ((-0.5, 1.0), 6)], n_ghosts=10)
    res = estimate_ego_velocity(pts, velocity_resolution_mps=0.315, angle_sigma_rad=np.radians(1))
    assert isinstance(res, EgoVelocityResult) and res.accepted
    assert np.linalg.norm(res.velocity_mps - v) < 0.01
    assert res.velocity_mps.shape == (2,) and res.cov.shape == (2, 2)
    # inliers are the static points; a ghost or mover consistent by chance may slip in
    assert res.inliers[static].mean() > 0.95
    assert res.inliers[~static].mean() < 0.15
    assert res.inlier_share == pytest.approx(res.inliers.sum() / pts.size)
    assert 0.005 < res.residual_rms_mps < 0.02


def test_covariance_matches_the_scatter_of_the_estimates():
    """z-scores of (estimate - truth) with the reported covariance have unit variance."""
    rng = np.random.default_rng(1)
    v = np.array([0.5, 0.1])
    z = []
    for _ in range(150):
        pts, _ = scan(v, 40, rng, fov_deg=40.0, sigma_v=0.02)
        res = estimate_ego_velocity(pts)
        assert res.accepted
        L = np.linalg.cholesky(np.linalg.inv(res.cov))
        z.append(L.T @ (res.velocity_mps - v))
    z = np.asarray(z)
    assert 0.75 < z.std() < 1.3
    assert np.all(np.abs(z.mean(axis=0)) < 0.3)


def test_three_dimensional_points_need_use_z():
    rng = np.random.default_rng(2)
    v = np.array([1.2, 0.2, -0.1])
    pts, static = scan(v, 80, rng, fov_deg=60.0, z_sigma=np.radians(20), movers=[((0.0, 1.5, 0.0), 10)])
    res = estimate_ego_velocity(pts, use_z=True, velocity_resolution_mps=0.1, angle_sigma_rad=np.radians(2))
    assert res.accepted and res.velocity_mps.shape == (3,) and res.cov.shape == (3, 3)
    assert np.linalg.norm(res.velocity_mps - v) < 0.02
    assert res.inliers[static].mean() > 0.95 and res.inliers[~static].mean() < 0.2
    # the planar model on 3D points sees v_x cos(el) and gets worse
    flat = estimate_ego_velocity(pts, velocity_resolution_mps=0.1, angle_sigma_rad=np.radians(2))
    assert not flat.accepted or np.linalg.norm(flat.velocity_mps - v[:2]) > np.linalg.norm(res.velocity_mps[:2] - v[:2])


def test_hint_keeps_the_static_consensus_when_movers_dominate():
    """A crowd moving together outnumbers the static points: without a hint RANSAC follows the
    crowd, with the odometry's prediction it stays on the world."""
    rng = np.random.default_rng(3)
    v = np.array([0.6, 0.0])
    pts, static = scan(v, 20, rng, movers=[((1.0, 0.8), 45)])
    kw = dict(velocity_resolution_mps=0.1, angle_sigma_rad=np.radians(0.5))
    free = estimate_ego_velocity(pts, **kw)
    hinted = estimate_ego_velocity(pts, hint=v + np.array([0.1, -0.08]), **kw)
    assert np.linalg.norm(free.velocity_mps - v) > 0.3
    assert np.linalg.norm(hinted.velocity_mps - v) < 0.02
    assert hinted.inliers[static].mean() > 0.9


def test_rejections_are_reported_not_raised():
    rng = np.random.default_rng(4)
    assert not estimate_ego_velocity(empty_points(0)).accepted
    few, _ = scan([0.5, 0.0], 3, rng)
    r = estimate_ego_velocity(few)
    assert not r.accepted and "points" in r.reason or "inliers" in r.reason
    # all points in one direction: v_y unobservable
    line, _ = scan([0.5, 0.2], 30, rng, fov_deg=0.01)
    r = estimate_ego_velocity(line)
    assert not r.accepted and "ill-conditioned" in r.reason
    # mostly movers in all directions, no consensus share
    cfg = EgoVelocityConfig(min_inlier_share=0.5)
    mixed, _ = scan([0.5, 0.0], 10, rng, n_ghosts=40)
    r = estimate_ego_velocity(mixed, config=cfg)
    assert not r.accepted and "share" in r.reason
    # points without Doppler (laser) are ignored, not an error
    laser, _ = scan([0.5, 0.0], 30, rng)
    laser["radial_velocity"] = np.nan
    assert not estimate_ego_velocity(laser).accepted


def test_snr_sets_the_gate_so_a_slow_crossing_mover_is_caught():
    """A strong reflector whose radial velocity differs from the static world by 0.06 m/s (a
    person crossing ahead) is an outlier at 30 dB but within the gate at 5 dB."""
    rng = np.random.default_rng(5)
    v = np.array([0.4, 0.0])
    pts, _ = scan(v, 40, rng, sigma_v=0.003, snr_db=30.0)
    mover = pts[:1].copy()
    mover["x"], mover["y"] = 3.0, 0.3
    mover["radial_velocity"] = -0.4 * 3.0 / np.hypot(3.0, 0.3) - 0.06
    strong = estimate_ego_velocity(np.concatenate([pts, mover]))
    assert strong.accepted and not strong.inliers[-1]
    mover["snr_db"] = 5.0
    weak = estimate_ego_velocity(np.concatenate([pts, mover]))
    assert weak.inliers[-1]
    flags = classify_stationary(np.concatenate([pts, mover]), strong.velocity_mps)
    assert flags[-1]  # the weak one: within its own (wider) gate


def test_region_growing_marks_the_rest_of_a_mover():
    rng = np.random.default_rng(6)
    v = np.array([0.4, 0.0])
    pts, _ = scan(v, 30, rng, sigma_v=0.002, snr_db=30.0)
    person = empty_points(3)
    person["x"], person["y"] = [3.0, 3.1, 3.05], [0.2, 0.35, 0.5]
    person["snr_db"] = 10.0
    u = np.column_stack([person["x"], person["y"]]) / np.hypot(person["x"], person["y"])[:, None]
    person["radial_velocity"] = -(u @ v) - 0.07  # all three move the same way
    allp = np.concatenate([pts, person])
    st = np.ones(allp.size, dtype=bool)
    st[-3] = False  # the strong part already caught
    grown = grow_movers(allp, st, v, 0.5)
    assert not grown[-2] and not grown[-1]
    assert grown[:-3].all()  # static points are not dragged along
