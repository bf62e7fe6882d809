"""The final batch's loop-free start on a graph with anchored registration factors (k-5 -> k, as
the pipeline makes them), and the one-line message of a gtsam exception."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from radarslam.backend.graph import chain_start, exc_line, optimize_gauss_newton, optimize_lm


def _anchored_graph(n: int, lag: int = 5, seed: int = 0) -> gtsam.NonlinearFactorGraph:
    """A prior, odometry k-1 -> k with a heading bias (it drifts), and tight registration-like
    factors k-lag -> k from the true poses (as scan-to-map registration against one map)."""
    rng = np.random.default_rng(seed)
    true = [gtsam.Pose2()]
    for k in range(1, n):
        turn = 0.3 if k % 60 < 5 else 0.01  # a turn every 60 steps, gentle curvature between
        true.append(true[-1].compose(gtsam.Pose2(0.4, 0.0, turn)))
    odo_sig = np.array([0.01, 0.01, 0.003])
    reg_sig = np.array([0.01, 0.01, 0.001])
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), true[0], gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))))
    for k in range(1, n):
        d = true[k - 1].between(true[k])
        d = d.compose(gtsam.Pose2.Expmap(odo_sig * rng.standard_normal(3) + np.array([0.0, 0.0, 0.002])))
        graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), d, gtsam.noiseModel.Diagonal.Sigmas(odo_sig)))
        if k >= lag:
            m = true[k - lag].between(true[k]).compose(gtsam.Pose2.Expmap(reg_sig * rng.standard_normal(3)))
            graph.add(gtsam.BetweenFactorPose2(X(k - lag), X(k), m, gtsam.noiseModel.Diagonal.Sigmas(reg_sig)))
    return graph


def _tight_lm(graph, start):
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()


def test_consecutive_start_reaches_the_optimum_in_as_many_iterations_at_any_length():
    iterations = {}
    for n in (150, 2400):
        graph = _anchored_graph(n)
        assert chain_start(graph, n) is None  # not a pure chain
        start = chain_start(graph, n, consecutive_only=True)
        assert start is not None and start.size() == n
        # the start is the composed odometry: far from the optimum where the registration
        # factors disagree with the drifting odometry, further the longer the graph
        res = optimize_lm(graph, start)
        opt = _tight_lm(graph, start)
        assert res.initial_error > 10 * res.final_error
        assert res.final_error == pytest.approx(graph.error(opt), rel=1e-5)
        for k in range(0, n, 7):
            a, b = res.values.atPose2(X(k)), opt.atPose2(X(k))
            assert np.hypot(a.x() - b.x(), a.y() - b.y()) < 1e-3 and abs(a.theta() - b.theta()) < 1e-4
        iterations[n] = res.iterations
    # 16x the length, about as many LM iterations (not more with the drift)
    assert iterations[2400] <= iterations[150] + 1 and iterations[2400] <= 6, iterations


def test_gauss_newton_steps_through_an_overshoot_to_lms_optimum():
    """The loop-free solve: from the composed chain of a long anchored graph the first full
    Gauss-Newton step raises the error (gtsam's GaussNewtonOptimizer.optimize stops there);
    optimize_gauss_newton goes on and ends on gtsam LM's optimum (tight tolerances as the peer)."""
    n = 2400
    graph = _anchored_graph(n)
    start = chain_start(graph, n, consecutive_only=True)
    first = gtsam.GaussNewtonOptimizer(graph, start, gtsam.GaussNewtonParams())
    first.iterate()
    assert first.error() > graph.error(start)  # the overshoot
    stock = gtsam.GaussNewtonOptimizer(graph, start, gtsam.GaussNewtonParams()).optimize()
    opt = _tight_lm(graph, start)
    assert graph.error(stock) > 10 * graph.error(opt)
    res = optimize_gauss_newton(graph, start)
    assert res.init == "gauss-newton" and res.iterations <= 6
    assert res.final_error == pytest.approx(graph.error(opt), rel=1e-6)
    for k in range(0, n, 7):
        a, b = res.values.atPose2(X(k)), opt.atPose2(X(k))
        assert np.hypot(a.x() - b.x(), a.y() - b.y()) < 1e-4 and abs(a.theta() - b.theta()) < 1e-5


def test_gauss_newton_falls_back_to_lm_on_a_singular_system():
    """No prior: the gauge is free, Gauss-Newton's system is singular, LM's damped one is not."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(5):
        values.insert(X(k), gtsam.Pose2(0.9 * k, 0.1, 0.0))
        if k:
            graph.add(
                gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(1, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 0.1))
            )
    res = optimize_gauss_newton(graph, values)
    assert res.init == "lm"
    assert res.final_error < 1e-6 * res.initial_error


def test_consecutive_start_of_a_pure_chain_is_the_chain_start():
    graph = _anchored_graph(40, lag=1)  # every factor consecutive: two per step, fused
    a, b = chain_start(graph, 40), chain_start(graph, 40, consecutive_only=True)
    assert a is not None and b is not None
    for k in range(40):
        assert a.atPose2(X(k)).equals(b.atPose2(X(k)), 1e-12)
    assert optimize_lm(graph, a).iterations <= 2


def test_a_step_without_consecutive_factor_or_a_backward_factor_has_no_start():
    graph = _anchored_graph(20)
    g2 = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.BetweenFactorPose2) and list(f.keys()) == [X(9), X(10)]:
            continue  # keyframe 10 reached only by its anchored factor
        g2.add(f)
    assert chain_start(g2, 20, consecutive_only=True) is None
    g3 = _anchored_graph(20)
    g3.add(gtsam.BetweenFactorPose2(X(12), X(3), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    assert chain_start(g3, 20, consecutive_only=True) is None


def test_exc_line_names_gtsams_indeterminant_system():
    """gtsam's IndeterminantLinearSystemException message starts with a newline: the log line
    must carry its first non-empty line, not '()'."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(1, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2())
    values.insert(X(1), gtsam.Pose2(1, 0, 0))
    with pytest.raises(RuntimeError) as info:
        gtsam.Marginals(graph, values)  # no prior: the gauge is free
    assert str(info.value).startswith("\n")
    line = exc_line(info.value)
    assert line.startswith("Indetermin") and "\n" not in line
    assert exc_line(RuntimeError("")) == "RuntimeError"
