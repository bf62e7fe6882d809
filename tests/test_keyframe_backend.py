"""The keyframe back-end's decisions on synthetic factors and poses (ground truth constructed
here): the acceptance gate against the EKF, the registration anchor, deferral and cooldown of
loop closures; and the object itself on a synthetic room."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from radarslam.backend.config import RegistrationConfig, load_config
from radarslam.backend.keyframe_backend import (
    ACCEPTED,
    Cooldown,
    KeyframeBackend,
    registration_anchor,
    reject_reason,
    scaled_odometry_cov,
    split_closures,
)
from radarslam.backend.keyframes import Keyframe
from radarslam.backend.loop_closure import LoopClosure
from radarslam.backend.registration import RegistrationResult
from radarslam.geometry import between, compose, transform_xy


def _result(pose, cov, fitness=0.9, n_inliers=200, converged=True) -> RegistrationResult:
    return RegistrationResult(np.asarray(pose, float), np.asarray(cov, float), fitness, n_inliers, 250, 0.02, converged)


# ---- the acceptance gate ----------------------------------------------------------------------
def test_gate_rejects_the_chi_square_tail_of_consistent_registrations():
    """Registrations whose error against the EKF increment is drawn from the summed covariance
    are rejected at the gate's chi-square (3 dof) tail probability, no more."""
    cfg = RegistrationConfig()
    rng = np.random.default_rng(1)
    T_prev = np.array([4.0, -2.0, 0.7])
    delta = np.array([0.5, 0.02, math.radians(3.0)])
    cov_ekf = np.diag([0.02**2, 0.01**2, math.radians(0.5) ** 2])
    cov_reg = np.diag([0.01**2, 0.02**2, math.radians(0.3) ** 2])
    L = np.linalg.cholesky(cov_ekf + cov_reg)
    n, rejected = 4000, 0
    for _ in range(n):
        e = L @ rng.standard_normal(3)  # the registration's error, in the increment's frame
        pose = compose(T_prev, compose(delta, e))
        reason = reject_reason(_result(pose, cov_reg), cfg, delta, cov_ekf, T_prev)
        assert reason in (None, "ekf_gate")
        rejected += reason == "ekf_gate"
    p_tail = chi2.sf(cfg.gate_chi2, df=3)
    assert abs(rejected / n - p_tail) < 4 * math.sqrt(p_tail / n) + 1.0 / n


def test_gate_boundary_and_the_other_reasons():
    cfg = RegistrationConfig()
    T_prev = np.array([1.0, 1.0, -2.5])
    delta = np.array([0.4, 0.0, 0.0])
    cov = np.diag([0.01**2, 0.01**2, 1e-4])
    sigma_x = math.sqrt(2) * 0.01  # both covariances add along x
    for scale, expected in ((0.95, None), (1.05, "ekf_gate")):
        e = np.array([scale * math.sqrt(cfg.gate_chi2) * sigma_x, 0.0, 0.0])
        pose = compose(T_prev, compose(delta, e))
        assert reject_reason(_result(pose, cov), cfg, delta, cov, T_prev) == expected
    good = compose(T_prev, delta)
    assert reject_reason(_result(good, cov, converged=False), cfg, delta, cov, T_prev) == "not_converged"
    assert reject_reason(_result(good, cov * np.nan), cfg, delta, cov, T_prev) == "not_converged"
    assert reject_reason(_result(good, cov, n_inliers=cfg.min_inliers - 1), cfg, delta, cov, T_prev) == "overlap"
    assert reject_reason(_result(good, cov, fitness=cfg.min_fitness / 2), cfg, delta, cov, T_prev) == "fitness"


# ---- the anchor -------------------------------------------------------------------------------
def test_anchor_is_the_accepted_registration_lag_back_unless_turned():
    lag, max_rot = 5, math.radians(30.0)
    straight = {k: np.array([0.5 * k, 0.0, 0.01 * k]) for k in range(20)}
    pose = np.array([10.0, 0.0, 0.2])
    assert registration_anchor(20, straight, lag, pose, max_rot) == 15
    # 15 and 14 rejected: the nearest accepted one between lag and 2 lag back
    gappy = {k: p for k, p in straight.items() if k not in (15, 14)}
    assert registration_anchor(20, gappy, lag, pose, max_rot) == 13
    # none accepted in [k - 2 lag, k - lag]: the consecutive factor
    assert registration_anchor(20, {k: p for k, p in straight.items() if k > 15 or k < 10}, lag, pose, max_rot) is None
    # in a turn the anchor's view shares little map: consecutive
    turned = dict(straight)
    turned[15] = np.array([7.5, 0.0, 0.2 + math.radians(31.0)])
    assert registration_anchor(20, turned, lag, pose, max_rot) is None
    assert registration_anchor(20, straight, 1, pose, max_rot) is None
    assert registration_anchor(3, straight, lag, pose, max_rot) is None  # nothing that far back


# ---- deferral and cooldown --------------------------------------------------------------------
def _closure(i, j, sigma, deferred=False) -> LoopClosure:
    return LoopClosure(i, j, np.zeros(3), np.diag([sigma**2, sigma**2, 1e-4]), 0.9, 100, "distance", deferred)


def test_split_closures_keeps_the_most_informative_of_each_group():
    verified = [_closure(1, 30, 0.05), _closure(2, 30, 0.02), _closure(3, 30, 0.01, True), _closure(4, 30, 0.03, True)]
    online, held = split_closures(verified, "information")
    assert [lc.i for lc in online] == [2] and [lc.i for lc in held] == [3]
    online, held = split_closures(verified, "all")
    assert [lc.i for lc in online] == [1, 2] and [lc.i for lc in held] == [3, 4]


def test_cooldown_skips_exactly_the_configured_keyframes():
    cd = Cooldown(2)
    assert cd.ready()
    cd.start()
    assert [cd.ready() for _ in range(4)] == [False, False, True, True]


class _StubCloser:
    """Proposes the closures given per keyframe (verify returns them as they are)."""

    def __init__(self, by_keyframe: dict[int, list[LoopClosure]]):
        self.by_keyframe = by_keyframe
        self.asked: list[int] = []
        self.n_candidates = self.n_rejected = self.n_ambiguous = 0

    def add_keyframe(self, k, scans, poses):
        pass

    def candidates(self, k, times, poses):
        self.asked.append(k)
        return [(lc.i, "distance", lc.delta) for lc in self.by_keyframe.get(k, [])]

    def verify(self, i, k, guess, scans, poses, how, chain_cov=None):
        return next(lc for lc in self.by_keyframe[k] if lc.i == i)


def _straight_keyframes(n, step_m=0.5):
    """Keyframes along a line with no points (registration never runs): odometry only."""
    out = []
    for k in range(n):
        pose = np.array([step_m * k, 0.0, 0.0])
        out.append(Keyframe(k, k, float(k), pose, np.zeros((0, 2)), np.zeros(0, dtype="U5")))
    return out


def test_backend_defers_held_closures_only_without_an_online_one_and_cools_down():
    cfg = load_config(overrides={"keyframes": {"min_points": 0}, "loop_closure": {"cooldown_keyframes": 2}})
    closer = _StubCloser(
        {
            10: [_closure(0, 10, 0.02), _closure(1, 10, 0.01, deferred=True)],  # online wins: nothing held
            14: [_closure(2, 14, 0.01, deferred=True)],  # alone: deferred to the batch
        }
    )
    be = KeyframeBackend(cfg, closer=closer)
    inc = (np.array([0.5, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-6]))
    outcomes = [be.add_keyframe(kf, inc) for kf in _straight_keyframes(18)]
    assert [(lc.i, lc.j) for lc in outcomes[10].closures] == [(0, 10)] and not outcomes[10].deferred
    assert [(lc.i, lc.j) for lc in outcomes[14].deferred] == [(2, 14)] and not outcomes[14].closures
    # the two keyframes after the closure at 10 do not search; the deferral starts no cooldown
    assert 11 not in closer.asked and 12 not in closer.asked and {13, 14, 15} <= set(closer.asked)
    n_loop_edges = sum(e.kind == "loop" for e in be.graph.edges)
    poses, info = be.finish()
    assert sum(e.kind == "loop" for e in be.graph.edges) == n_loop_edges + 1  # the deferred one, at the end
    assert be.summary_counts()["loop_deferred"] == 1 and len(poses) == 18


def _isam2_closures(be) -> set[tuple[int, int]]:
    import gtsam

    fs = be.graph.isam.getFactorsUnsafe()
    pairs = set()
    for n in range(fs.size()):
        f = fs.at(n)
        keys = [int(gtsam.Symbol(key).index()) for key in f.keys()] if f is not None else []
        if len(keys) == 2 and keys[1] - keys[0] > 1:
            pairs.add((keys[0], keys[1]))
    return pairs


def test_closure_committed_with_the_next_batch_moves_the_online_estimate():
    """With batched iSAM2 updates and the closure committed by the next read, a closure 0.3 m
    off the odometry enters iSAM2 and moves the estimate, and the final batch judges it."""
    cfg = load_config(
        overrides={
            "keyframes": {"min_points": 0},
            "loop_closure": {"cooldown_keyframes": 0},
            "graph": {"isam2_batch_keyframes": 4, "isam2_closure_commit": "next"},
        }
    )
    cov = np.diag([1e-4, 1e-4, 1e-6])
    off = LoopClosure(2, 14, np.array([5.7, 0.0, 0.0]), cov, 0.9, 100, "distance")
    be = KeyframeBackend(cfg, closer=_StubCloser({14: [off]}))
    inc = (np.array([0.5, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-6]))
    for kf in _straight_keyframes(18):
        be.add_keyframe(kf, inc)
    assert [(lc.i, lc.j) for lc in be.loops] == [(2, 14)]
    assert be.graph.pending_keyframes == 3  # the closure at 14 and keyframes 15-17 wait for a read
    online = np.array([be.graph.latest(k) for k in (2, 14)])
    assert _isam2_closures(be) == {(2, 14)}
    assert 5.7 < between(*online)[0] < 5.99  # iSAM2 moved the two towards the closure (odometry: 6 m)
    poses, info = be.finish()
    assert info["loops_kept"] + info["loops_rejected"] == 1  # the batch judged it


# ---- the object on a synthetic room -----------------------------------------------------------
def _room(rng, spacing_m=0.03):
    """An 8 m x 5 m room with two pillars, points on the outline (world frame)."""
    segs = [((0, 0), (8, 0)), ((8, 0), (8, 5)), ((8, 5), (0, 5)), ((0, 5), (0, 0))]
    segs += [((3, 1.5), (3.4, 1.5)), ((3.4, 1.5), (3.4, 1.9)), ((5, 3.2), (5.4, 3.2)), ((5, 3.2), (5, 3.6))]
    pts = []
    for a, b in segs:
        n = int(np.hypot(b[0] - a[0], b[1] - a[1]) / spacing_m)
        t = rng.uniform(0, 1, n)
        pts.append(np.outer(1 - t, a) + np.outer(t, b))
    return np.vstack(pts)


@pytest.mark.parametrize("local_map", ["registration", "graph"])
def test_backend_on_a_synthetic_room_recovers_the_trajectory_with_anchored_factors(local_map):
    """Keyframes along the room with exact scans and EKF increments biased in heading: every
    registration passes the gate, factors are anchored lag keyframes back, and the optimised
    poses follow the truth where the biased odometry alone drifts; with the local map rebuilt
    from the graph's estimate after each iSAM2 update (every 4 keyframes here), each scan sits
    in it at the estimate iSAM2 last gave its keyframe."""
    rng = np.random.default_rng(3)
    graph = {"yaw_bias": False, "registration_map": local_map, "isam2_batch_keyframes": 4}
    cfg = load_config(overrides={"loop_closure": {"enabled": False}, "graph": graph})
    be = KeyframeBackend(cfg)
    truth = [np.array([1.0 + 0.25 * k, 2.5 + 0.4 * math.sin(0.15 * k), 0.06 * math.cos(0.15 * k)]) for k in range(22)]
    cov = np.diag([0.01**2, 0.01**2, math.radians(0.3) ** 2])
    bias_rad = math.radians(0.4)  # per keyframe: 8 deg over the run
    T_ekf = truth[0].copy()
    for k, T in enumerate(truth):
        world = _room(rng) + rng.normal(0, 0.01, (1, 2))
        xy = transform_xy(between(T, np.zeros(3)), world)
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < 8.0]
        delta = None
        if k:
            delta = between(truth[k - 1], T) + np.array([0.0, 0.0, bias_rad])
            T_ekf = compose(T_ekf, delta)
        kf = Keyframe(k, k, 0.5 * k, T_ekf.copy(), xy, np.full(len(xy), "long"))
        out = be.add_keyframe(kf, None if delta is None else (delta, cov))
        if k:
            assert out.registration_status == ACCEPTED
            assert out.anchor == (k - 5 if k >= 5 else k - 1)
            # the factor as it entered the graph measures the true relative pose, not the
            # biased odometry's
            e = between(between(truth[out.anchor], T), out.factor_delta)
            assert np.hypot(e[0], e[1]) < 0.05 and math.degrees(abs(e[2])) < 1.0
            assert out.factor_cov.shape == (3, 3)
    if local_map == "graph":
        assert be.counts["registration_map_rebuilds"] == 5  # after the updates at keyframes 3, 7, ..., 19
        # each rebuild reads the rows that update solved and commits nothing: the next
        # keyframe's odometry waits for its batch (no iSAM2 update per rebuild)
        assert be.graph.isam_stats["updates"] == 5
        rebuilt = range(be._rebuilt_upto + 1)
        np.testing.assert_allclose([be._map_poses[a] for a in rebuilt], [be._est_rows[a] for a in rebuilt])
    poses, _ = be.finish()
    err = np.array([between(t, p) for t, p in zip(truth, poses)])
    assert np.abs(err[:, :2]).max() < 0.05 and np.degrees(np.abs(err[:, 2]).max()) < 1.0
    assert math.degrees(abs(between(truth[-1], T_ekf)[2])) > 7.0  # what the odometry alone does


def test_scaled_odometry_cov_scales_translation_and_heading_apart():
    """The translation part scaled by its own factor, the heading by the other, correlations
    kept: a sample of the scaled Gaussian has the variances asked for (a peer: numpy's sampler)."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    cov = A @ A.T + 0.1 * np.eye(3)
    np.testing.assert_allclose(scaled_odometry_cov(cov, 8.0, None), 8.0 * cov)
    out = scaled_odometry_cov(cov, 8.0, 2.0)
    np.testing.assert_allclose(np.diag(out), np.diag(cov) * [2.0, 2.0, 8.0])
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    np.testing.assert_allclose(corr(out), corr(cov))
    assert np.all(np.linalg.eigvalsh(out) > 0.0)
    # the same as scaling samples of the increment error: x, y by sqrt(2), yaw by sqrt(8)
    x = rng.multivariate_normal(np.zeros(3), cov, size=200_000) * np.sqrt([2.0, 2.0, 8.0])
    np.testing.assert_allclose(np.cov(x.T), out, rtol=0.03, atol=0.03 * np.abs(out).max())
