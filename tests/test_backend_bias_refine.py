"""The yaw-rate bias learnt from registrations and the registration's point-to-distribution
refinement, against ground truth: each fixes a heading error that the plain version leaves."""

from __future__ import annotations

import math

import numpy as np

from radarslam.backend.config import GraphConfig, RegistrationConfig
from radarslam.backend.graph import KeyframeGraph
from radarslam.backend.registration import ScanToMapRegistration
from radarslam.backend.yaw_bias import YawRateBiasFilter
from radarslam.geometry import between, compose, transform_xy

BIAS_RADPS = math.radians(0.1)


def _chain(use_filter: bool, rng) -> tuple[KeyframeGraph, np.ndarray, YawRateBiasFilter]:
    """100 keyframes 1 s apart on a gentle curve, fed as the pipeline feeds them: odometry
    increments carry a constant yaw-rate bias of 0.1 deg/s, registration factors are unbiased
    but weak in heading (0.4 deg each); with ``use_filter`` the bias learnt from the
    registrations so far is removed from each new odometry factor."""
    truth = [np.zeros(3)]
    for _ in range(99):
        truth.append(compose(truth[-1], np.array([0.5, 0.0, math.radians(0.3)])))
    truth = np.array(truth)
    cfg = GraphConfig()
    g = KeyframeGraph(cfg)
    f = YawRateBiasFilter(
        math.radians(cfg.yaw_bias_prior_degps), math.radians(cfg.yaw_bias_random_walk_degps_per_sqrt_s)
    )
    g.add_pose(0, truth[0], prior_sigmas=np.array([1e-3, 1e-3, 1e-4]))
    odo_cov = np.diag([0.005**2, 0.002**2, math.radians(0.05) ** 2])
    reg_cov = np.diag([0.02**2, 0.02**2, math.radians(0.4) ** 2])
    for k in range(1, len(truth)):
        d = between(truth[k - 1], truth[k])
        d_odo = d + np.array([0.0, 0.0, BIAS_RADPS * 1.0]) + rng.normal(0, np.sqrt(np.diag(odo_cov)))
        d_reg = d + rng.normal(0, np.sqrt(np.diag(reg_cov)))
        d_use, c_use = f.correct(d_odo, odo_cov, 1.0) if use_filter else (d_odo, odo_cov)
        g.add_pose(k, compose(g.latest(k - 1), d_use))
        assert g.add_between("odometry", k - 1, k, d_use, c_use)
        assert g.add_between("registration", k - 1, k, d_reg, reg_cov)
        if use_filter:
            f.update(d_odo[2], d_reg[2], odo_cov[2, 2] + reg_cov[2, 2], 1.0)
        g.update()
    return g, truth, f


def test_registrations_learn_the_odometry_yaw_rate_bias():
    errs = {}
    for use in (False, True):
        g, truth, f = _chain(use, np.random.default_rng(4))
        poses, _ = g.optimize_batch()
        errs[use] = abs(
            math.degrees(math.atan2(math.sin(poses[-1, 2] - truth[-1, 2]), math.cos(poses[-1, 2] - truth[-1, 2])))
        )
        if use:
            b, sb = math.degrees(f.bias_radps), math.degrees(f.sigma_radps)
            assert abs(b - 0.1) < 3 * sb, (b, sb)
            assert sb < 0.08, sb  # 99 registrations of 0.4 deg each: 0.04 deg/s, plus the random walk
            assert f.n_updates == 99
    # without it the heading follows the tight, biased odometry: ~10 deg after 100 s; with it
    # a fraction of that (the first keyframes are corrected before the filter has learnt)
    assert errs[False] > 5.0, errs
    assert errs[True] < 0.5 * errs[False], errs


def _corridor_points(rng, origin_xy, n=400, az_sigma_deg=1.0, range_sigma_m=0.03):
    """Radar-like points of two walls (y = +-1.5 m) seen from ``origin_xy`` looking along +x,
    +-60 deg, up to 12 m, with azimuth and range noise (world frame)."""
    x = rng.uniform(origin_xy[0] + 0.5, origin_xy[0] + 12.0, n)
    y = np.where(rng.uniform(size=n) < 0.5, -1.5, 1.5)
    rel = np.column_stack([x - origin_xy[0], y - origin_xy[1]])
    r, a = np.hypot(rel[:, 0], rel[:, 1]), np.arctan2(rel[:, 1], rel[:, 0])
    keep = np.abs(a) < math.radians(60)
    r = r[keep] + rng.normal(0, range_sigma_m, keep.sum())
    a = a[keep] + np.radians(rng.normal(0, az_sigma_deg, keep.sum()))
    return np.column_stack([r * np.cos(a), r * np.sin(a)]) + origin_xy


def _headings(refine: str) -> np.ndarray:
    """(seeds, 2) heading error (deg) of the result from a guess 1.5 deg right and left."""
    errs = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        reg = ScanToMapRegistration(RegistrationConfig(refine=refine, multistart_radius_m=0.0))
        for x0 in (0.0, 0.5, 1.0, 1.5):
            T = np.array([x0, 0.0, 0.0])
            reg.add(reg.prepare(transform_xy(between(T, np.zeros(3)), _corridor_points(rng, T[:2]))), T)
        T_true = np.array([2.0, 0.0, 0.0])
        scan = reg.prepare(transform_xy(between(T_true, np.zeros(3)), _corridor_points(rng, T_true[:2])))
        pair = []
        for off_deg in (-1.5, 1.5):
            res = reg.register(scan, T_true + np.array([0.0, 0.0, math.radians(off_deg)]))
            pair.append(math.degrees(res.pose[2] - T_true[2]))
        errs.append(pair)
    return np.array(errs)


def test_refinement_frees_the_heading_from_the_guess():
    """kiss-icp's point-to-point ICP on noisy wall points stops near a guess 1.5 deg off; the
    point-to-distribution refinement brings the heading back to the walls."""
    plain = _headings("none")
    refined = _headings("distribution")
    assert np.max(np.abs(refined)) < 0.4, refined
    # the result depends on where ICP started: the two guesses end apart without the
    # refinement, together with it
    gap_plain = np.abs(plain[:, 1] - plain[:, 0])
    gap_refined = np.abs(refined[:, 1] - refined[:, 0])
    assert np.mean(gap_refined) < 0.3 * np.mean(gap_plain), (plain, refined)
