"""The closure information gate: the graph's relative-pose covariance against gtsam's batch
marginals, and what a closure's gain says about a closure the graph already holds."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from radarslam.backend.config import GraphConfig
from radarslam.backend.graph import KeyframeGraph
from radarslam.backend.loop_closure import closure_gain
from radarslam.geometry import between, compose

ODO_COV = np.diag([0.02**2, 0.01**2, 0.005**2])
LOOP_COV = np.diag([0.03**2, 0.03**2, 0.01**2])


def _square_loop(n_side: int = 6):
    """A square path (4 sides, ``n_side`` steps each) with noisy odometry; poses and graph."""
    rng = np.random.default_rng(3)
    steps = [np.array([0.5, 0.0, np.pi / 2 if (k + 1) % n_side == 0 else 0.0]) for k in range(4 * n_side)]
    truth = [np.zeros(3)]
    for s in steps:
        truth.append(compose(truth[-1], s))
    g = KeyframeGraph(GraphConfig())
    g.add_pose(0, truth[0], prior_sigmas=np.array([1e-3, 1e-3, 1e-4]))
    for k, s in enumerate(steps, start=1):
        meas = s + rng.multivariate_normal(np.zeros(3), ODO_COV)
        g.add_pose(k, compose(g.latest(k - 1), meas))
        g.add_between("odometry", k - 1, k, meas, ODO_COV)
        g.update()
    return truth, g


def test_relative_covariance_matches_gtsam_batch_marginals():
    """iSAM2's joint marginal, mapped to the relative pose, against gtsam.Marginals' joint
    covariance of the batch solution mapped the same way by finite differences."""
    truth, g = _square_loop()
    n = len(truth) - 1
    g.add_between("loop", 0, n, between(truth[0], truth[n]), LOOP_COV, robust=True)
    g.update(extra_iterations=2)
    i, k = 3, 17
    got = g.relative_covariance(i, k)
    values = g.isam.calculateEstimate()
    joint = gtsam.Marginals(g.plain, values).jointMarginalCovariance([X(i), X(k)])
    S = np.block([[joint.at(X(a), X(b)) for b in (i, k)] for a in (i, k)])
    Ti, Tk = values.atPose2(X(i)), values.atPose2(X(k))
    rel = Ti.between(Tk)
    J = np.zeros((3, 6))
    eps = 1e-6
    for c in range(6):
        d = np.zeros(6)
        d[c] = eps
        Ti_d = Ti.compose(gtsam.Pose2.Expmap(d[:3]))
        Tk_d = Tk.compose(gtsam.Pose2.Expmap(d[3:]))
        J[:, c] = gtsam.Pose2.Logmap(rel.between(Ti_d.between(Tk_d))) / eps
    # iSAM2 linearises where it last relinearised, the batch marginals at the optimum: a few %
    np.testing.assert_allclose(got, J @ S @ J.T, rtol=0.05, atol=1e-7)


def test_a_repeated_closure_carries_less_than_its_own_noise():
    """After one closure, the graph knows that relative pose to within the closure's own
    covariance: the same measurement again has gain below one half; before it, well above."""
    truth, g = _square_loop()
    n = len(truth) - 1
    delta = between(truth[0], truth[n])
    before = closure_gain(g.relative_covariance(0, n), LOOP_COV)
    g.add_between("loop", 0, n, delta, LOOP_COV, robust=True)
    g.update(extra_iterations=2)
    after = closure_gain(g.relative_covariance(0, n), LOOP_COV)
    assert before > 0.9
    assert after < 0.5
