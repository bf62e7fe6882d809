"""The project's graph code: real pose graphs to gtsam's reference errors, robust start, iSAM2."""

from __future__ import annotations

import re

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from typer.testing import CliRunner

from radarslam.backend.config import GraphConfig
from radarslam.backend.g2o import G2oEdge, G2oGraph, read_g2o
from radarslam.backend.graph import KeyframeGraph, optimize_g2o

#: ../shared/data/real/README.md: gtsam 4.3 LM, default parameters, from composed odometry
REFERENCE = {"intel": 22.502117, "manhattan": 1774.520535}


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_real_graph_reaches_reference_error(real, name):
    g = read_g2o(real(f"posegraphs/{name}.g2o"))
    odo = optimize_g2o(g, init="odometry")
    assert f"{odo.final_error:.6f}" == f"{REFERENCE[name]:.6f}"
    auto = optimize_g2o(g, init="auto")
    assert f"{auto.final_error:.6f}" == f"{REFERENCE[name]:.6f}"
    assert set(auto.tried) == {"odometry", "lago", "chordal"}


def test_cli_optimize_prints_six_digits_and_writes_tum(real, tmp_path):
    from radarslam.cli import app

    path = real("posegraphs/intel.g2o")
    out = tmp_path / "intel.tum"
    res = CliRunner().invoke(app, ["optimize", str(path), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert re.search(r"final error 22\.502117\b", res.output)
    rows = np.loadtxt(out)
    assert rows.shape == (1728, 8)


def test_cli_optimize_bad_file_is_one_line(tmp_path):
    from radarslam.cli import app

    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 2\n")
    res = CliRunner().invoke(app, ["optimize", str(bad)])
    assert res.exit_code == 1
    assert "bad.g2o, line 2" in res.output


def _drifting_ring(seed=0):
    """Three laps of a ring with heading-biased odometry and exact cross-lap closures: composed
    odometry (and LAGO) end in a local minimum; the true poses are known."""
    rng = np.random.default_rng(seed)
    n, radius = 300, 10.0
    th = np.linspace(0, 6 * np.pi, n, endpoint=False)
    true = [gtsam.Pose2(radius * np.cos(t), radius * np.sin(t), t + np.pi / 2) for t in th]
    g = G2oGraph()
    for i in range(n - 1):
        d = true[i].between(true[i + 1])
        noise = [rng.normal(0, 0.05), rng.normal(0, 0.05), 0.03 + rng.normal(0, 0.02)]
        g.edges.append(G2oEdge(i, i + 1, np.array([d.x(), d.y(), d.theta()]) + noise, np.diag([400.0, 400.0, 2500.0])))
    for i in range(0, n - n // 3, 3):
        d = true[i].between(true[i + n // 3])
        g.edges.append(G2oEdge(i, i + n // 3, np.array([d.x(), d.y(), d.theta()]), np.diag([100.0, 100.0, 1000.0])))
    return g, true


def test_auto_init_escapes_local_minimum_of_composed_odometry():
    g, true = _drifting_ring()
    odo = optimize_g2o(g, init="odometry")
    auto = optimize_g2o(g, init="auto")
    # the global optimum, approached from the true poses
    from radarslam.backend.graph import g2o_factor_graph, optimize_lm

    truth = gtsam.Values()
    for i, p in enumerate(true):
        truth.insert(gtsam.symbol_shorthand.X(i), p)
    best = optimize_lm(g2o_factor_graph(g), truth)
    assert odo.final_error > 10 * best.final_error  # composed odometry stalls far from it
    assert auto.final_error == pytest.approx(best.final_error, rel=1e-4)


def _chain_graph(cfg=None, n=30, batched=False):
    kg = KeyframeGraph(cfg or GraphConfig())
    rng = np.random.default_rng(3)
    truth = [np.zeros(3)]
    kg.add_pose(0, np.zeros(3), prior_sigmas=np.array([1e-3, 1e-3, 1e-4]))
    step = np.array([1.0, 0.0, 2 * np.pi / n])
    cov = np.diag([0.01, 0.01, 0.001])
    guess = gtsam.Pose2()
    for k in range(1, n):
        tk = gtsam.Pose2(*truth[-1]).compose(gtsam.Pose2(*step))
        truth.append(np.array([tk.x(), tk.y(), tk.theta()]))
        meas = step + rng.multivariate_normal(np.zeros(3), cov)
        guess = guess.compose(gtsam.Pose2(*meas))
        kg.add_pose(k, np.array([guess.x(), guess.y(), guess.theta()]))
        kg.add_between("odometry", k - 1, k, meas, cov)
        if batched:
            kg.step()
        else:
            kg.update()
    return kg, np.array(truth), cov


def test_batched_isam2_updates_wait_and_a_read_commits_them():
    """With isam2_batch_keyframes 10, 24 steps after the first pose make two iSAM2 updates and
    leave 4 keyframes waiting;
    the first read commits them, and iSAM2's estimate is then LM's batch optimum of the same
    factors (a peer: gtsam's Levenberg-Marquardt over the whole graph)."""
    from gtsam.symbol_shorthand import X

    from radarslam.backend.graph import optimize_lm

    kg, _, _ = _chain_graph(GraphConfig(isam2_batch_keyframes=10), n=25, batched=True)
    assert kg.pending_keyframes == 4 and kg.isam.valueExists(X(20)) and not kg.isam.valueExists(X(21))
    last = kg.latest(24)
    assert kg.pending_keyframes == 0 and kg.isam.valueExists(X(24))
    lm = optimize_lm(kg.graph, kg.initial).values
    np.testing.assert_allclose(
        last, np.array([lm.atPose2(X(24)).x(), lm.atPose2(X(24)).y(), lm.atPose2(X(24)).theta()]), atol=1e-6
    )
    np.testing.assert_allclose(kg.poses(), np.array([kg.latest(k) for k in range(25)]), atol=1e-12)


def test_isam2_matches_batch_lm_and_loop_closure_corrects():
    kg, truth, cov = _chain_graph()
    before = kg.poses()
    # close the circle: last pose back to the first, exact
    n = len(truth)
    d = gtsam.Pose2(*truth[-1]).between(gtsam.Pose2(*truth[0]))
    kg.add_between("loop", n - 1, 0, np.array([d.x(), d.y(), d.theta()]), np.diag([1e-4, 1e-4, 1e-5]), robust=True)
    kg.update(extra_iterations=3)
    inc = kg.poses()
    batch, info = kg.optimize_batch()
    assert info["final_error"] <= info["initial_error"] + 1e-9
    np.testing.assert_allclose(inc[:, :2], batch[:, :2], atol=0.02)
    err_before = np.linalg.norm(before[-1, :2] - truth[-1, :2])
    err_after = np.linalg.norm(batch[-1, :2] - truth[-1, :2])
    assert err_after < 0.5 * err_before


def test_invalid_covariance_and_nan_are_skipped_and_counted():
    kg, _, cov = _chain_graph(n=5)
    n_edges = len(kg.edges)
    assert not kg.add_between("registration", 3, 4, np.array([np.nan, 0, 0]), cov)
    assert not kg.add_between("registration", 3, 4, np.ones(3), np.diag([1.0, -1.0, 1.0]))
    assert not kg.add_between("registration", 3, 4, np.ones(3), np.full((3, 3), np.nan))
    assert kg.n_invalid == 3 and len(kg.edges) == n_edges
    kg.update()
    assert np.all(np.isfinite(kg.poses()))


def _ring_with_two_factors_per_step(n=60, seed=5):
    """A ring driven twice around with odometry and a second (registration-like) factor per step
    that disagree by their noise, a true closure and a confident false one."""
    from gtsam.symbol_shorthand import X

    rng = np.random.default_rng(seed)
    step = gtsam.Pose2(1.0, 0.0, 4 * np.pi / n)
    true = [gtsam.Pose2()]
    for _ in range(1, n):
        true.append(true[-1].compose(step))
    cov_o, cov_r = np.diag([0.02**2, 0.02**2, 0.01**2]), np.diag([0.01**2, 0.03**2, 0.004**2])
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), true[0], gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))))
    for k in range(1, n):
        d = true[k - 1].between(true[k])
        for cov in (cov_o, cov_r):
            noisy = d.compose(gtsam.Pose2.Expmap(rng.multivariate_normal(np.zeros(3), cov)))
            graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), noisy, gtsam.noiseModel.Gaussian.Covariance(cov)))
    n_chain = graph.size()
    tight = gtsam.noiseModel.Gaussian.Covariance(np.diag([0.01**2, 0.01**2, 0.002**2]))
    half = n // 2
    graph.add(gtsam.BetweenFactorPose2(X(0), X(half), true[0].between(true[half]), tight))  # true: lap 2 over lap 1
    graph.add(gtsam.BetweenFactorPose2(X(5), X(half // 2), gtsam.Pose2(), tight))  # false: opposite sides
    return graph, n_chain, true


def test_chain_start_is_the_loop_free_optimum():
    """The composed chain start is gtsam LM's optimum of the loop-free graph (its cost already
    that of the optimum; LM from it moves by less than LM's own tolerance, in <= 2 iterations)."""
    from gtsam.symbol_shorthand import X

    from radarslam.backend.graph import chain_start, optimize_lm

    graph, n_chain, true = _ring_with_two_factors_per_step()
    chain = gtsam.NonlinearFactorGraph()
    for i in range(n_chain):
        chain.add(graph.at(i))
    n = len(true)
    start = chain_start(chain, n)
    assert start is not None and start.size() == n
    poor = gtsam.Values()
    for k in range(n):
        poor.insert(X(k), gtsam.Pose2(true[k].x() + 0.5 * np.sin(k), true[k].y() - 0.3, true[k].theta() + 0.2))
    ref = optimize_lm(chain, poor)
    fast = optimize_lm(chain, start)
    assert fast.iterations <= 2
    assert fast.initial_error == pytest.approx(ref.final_error, rel=1e-3)
    assert fast.final_error == pytest.approx(ref.final_error, rel=1e-6)
    for k in range(n):
        a, b = ref.values.atPose2(X(k)), fast.values.atPose2(X(k))
        assert np.hypot(a.x() - b.x(), a.y() - b.y()) < 1e-5 and abs(a.theta() - b.theta()) < 1e-6
    # not a chain: a closure in the graph, or a step without a factor
    assert chain_start(graph, n) is None
    assert chain_start(chain, n + 1) is None


def test_gnc_with_gauss_newton_matches_gtsam_gnc_with_lm():
    """The final batch's GNC (Gauss-Newton inner steps) keeps and rejects the same closures as
    gtsam's GncLMOptimizer and ends at the same poses."""
    from gtsam.symbol_shorthand import X

    from radarslam.backend.graph import _gnc_optimize, chain_start, optimize_lm

    graph, n_chain, true = _ring_with_two_factors_per_step()
    n = len(true)
    chain = gtsam.NonlinearFactorGraph()
    for i in range(n_chain):
        chain.add(graph.at(i))
    start = optimize_lm(chain, chain_start(chain, n)).values
    inliers = list(range(n_chain))
    values, w, base = _gnc_optimize(graph, start, inliers, 0.99)
    params = gtsam.GncLMParams()
    params.setKnownInliers(inliers)
    opt = gtsam.GncLMOptimizer(graph, start, params)
    opt.setInlierCostThresholdsAtProbability(0.99)
    ref = opt.optimize()
    w_ref = np.asarray(opt.getWeights())
    assert base == "gauss-newton"
    np.testing.assert_array_equal(w[n_chain:] > 0.5, w_ref[n_chain:] > 0.5)
    assert list(w[n_chain:] > 0.5) == [True, False]  # the true closure kept, the false one not
    for k in range(n):
        a, b = ref.atPose2(X(k)), values.atPose2(X(k))
        assert np.hypot(a.x() - b.x(), a.y() - b.y()) < 1e-4 and abs(a.theta() - b.theta()) < 1e-5


def test_gnc_falls_back_to_lm_when_gauss_newton_fails(monkeypatch):
    """A singular Gauss-Newton step (gtsam raises IndeterminantLinearSystemException, a
    RuntimeError) does not fail the batch: GNC runs again with Levenberg-Marquardt."""
    from gtsam.symbol_shorthand import X

    from radarslam.backend.graph import _gnc_optimize, chain_start, optimize_lm

    graph, n_chain, true = _ring_with_two_factors_per_step(n=40)
    chain = gtsam.NonlinearFactorGraph()
    for i in range(n_chain):
        chain.add(graph.at(i))
    start = optimize_lm(chain, chain_start(chain, len(true))).values

    class Singular:
        def __init__(self, *args):
            pass

        def setInlierCostThresholdsAtProbability(self, p):
            pass

        def optimize(self):
            raise RuntimeError("Indeterminant linear system detected while working near variable x7")

    monkeypatch.setattr(gtsam, "GncGaussNewtonOptimizer", Singular)
    values, w, base = _gnc_optimize(graph, start, list(range(n_chain)), 0.99)
    assert base == "lm"
    assert list(w[n_chain:] > 0.5) == [True, False]
    assert np.isfinite(values.atPose2(X(len(true) - 1)).x())


def test_closure_without_extra_updates_still_closes_the_loop_online():
    """The default closure handling (no extra iSAM2 updates, the closure committed with the next
    batch): a circle of 60 keyframes whose last one closes to the first moves the online
    estimate onto the batch optimum of the same factors (gtsam's Levenberg-Marquardt as the
    peer), as three extra updates do, and the extra updates relinearise nothing more (with
    ``isam2_relinearize_skip`` 10 an update without new factors is almost always empty)."""
    from radarslam.backend.graph import optimize_lm

    online, stats = {}, {}
    for extra in (0, 3):
        kg, truth, _ = _chain_graph(GraphConfig(isam2_closure_extra_updates=extra), n=60, batched=True)
        d = gtsam.Pose2(*truth[-1]).between(gtsam.Pose2(*truth[0]))
        kg.add_between("loop", 59, 0, np.array([d.x(), d.y(), d.theta()]), np.diag([1e-4, 1e-4, 1e-5]), robust=True)
        kg.extra_iterations_due(kg.config.isam2_closure_extra_updates)
        online[extra], stats[extra] = kg.poses(), dict(kg.isam_stats)
        lm = optimize_lm(kg.graph, kg.initial).values
        opt = np.array([[lm.atPose2(X(k)).x(), lm.atPose2(X(k)).y()] for k in range(60)])
        drift = np.abs(_chain_graph(n=60)[0].poses()[:, :2] - opt).max()
        assert drift > 0.5  # the closure had metres to correct
        np.testing.assert_allclose(online[extra][:, :2], opt, atol=0.02 * drift)
    assert GraphConfig().isam2_closure_extra_updates == 0
    assert stats[3]["updates"] == stats[0]["updates"] + 3
    assert stats[3]["relinearized"] == stats[0]["relinearized"]
    np.testing.assert_array_equal(online[3], online[0])  # the three extra updates changed nothing


def test_solved_reads_the_last_update_and_commits_nothing():
    """``solved`` leaves the 4 waiting keyframes waiting: for a keyframe iSAM2 holds it is iSAM2's
    estimate as of its last update, which is gtsam LM's optimum of the factors of keyframes
    0..20 alone (the peer); for a waiting one, its initial guess."""
    from gtsam.symbol_shorthand import X

    from radarslam.backend.graph import optimize_lm

    kg, _, _ = _chain_graph(GraphConfig(isam2_batch_keyframes=10), n=25, batched=True)
    assert kg.solved_keyframes == 21
    sub = gtsam.NonlinearFactorGraph()
    for i in range(kg.graph.size()):
        if all(gtsam.Symbol(key).index() <= 20 for key in kg.graph.at(i).keys()):
            sub.add(kg.graph.at(i))
    start = gtsam.Values()
    for k in range(21):
        start.insert(X(k), kg.initial.atPose2(X(k)))
    lm = optimize_lm(sub, start).values
    p20 = lm.atPose2(X(20))
    np.testing.assert_allclose(kg.solved(20), [p20.x(), p20.y(), p20.theta()], atol=1e-6)
    g24 = kg.initial.atPose2(X(24))
    np.testing.assert_allclose(kg.solved(24), [g24.x(), g24.y(), g24.theta()])
    assert kg.pending_keyframes == 4 and not kg.isam.valueExists(X(21))


def _laps_graph(
    scope: str, laps=4, per_lap=40, seed=7
) -> tuple[KeyframeGraph, np.ndarray, list[tuple[int, int, bool]]]:
    """A ring driven ``laps`` times with biased odometry (the laps drift apart), each lap closed to
    the one before at every 5th keyframe by its true relative pose plus noise, and two
    confident false lap closures 0.36 m and 3 deg off, which the loop-free graph's drift lets
    through the gate (GNC has to reject them)."""
    rng = np.random.default_rng(seed)
    kg = KeyframeGraph(GraphConfig(gnc_scope=scope))
    step = gtsam.Pose2(0.5, 0.0, 2 * np.pi / per_lap)
    truth = [gtsam.Pose2()]
    cov = np.diag([0.01**2, 0.01**2, 0.003**2])
    bias = np.array([0.004, 0.0, 0.002])  # drift the closures have to correct
    kg.add_pose(0, np.zeros(3), prior_sigmas=np.array([1e-3, 1e-3, 1e-4]))
    guess = gtsam.Pose2()
    n = laps * per_lap
    for k in range(1, n):
        truth.append(truth[-1].compose(step))
        meas = np.array([step.x(), step.y(), step.theta()]) + bias + rng.multivariate_normal(np.zeros(3), cov)
        guess = guess.compose(gtsam.Pose2(*meas))
        kg.add_pose(k, np.array([guess.x(), guess.y(), guess.theta()]))
        kg.add_between("odometry", k - 1, k, meas, cov)
        kg.step()
    closures = []
    loop_cov = np.diag([0.02**2, 0.02**2, 0.005**2])
    for j in range(per_lap, n, 5):
        i = j - per_lap
        d = truth[i].between(truth[j])
        meas = np.array([d.x(), d.y(), d.theta()]) + rng.multivariate_normal(np.zeros(3), loop_cov)
        assert kg.add_between("loop", i, j, meas, loop_cov, robust=True)
        closures.append((i, j, True))
    for i in (per_lap + 12, 2 * per_lap + 27):  # lap to lap, 0.3 m and 3 deg off: within the chain's drift
        d = truth[i].between(truth[i + per_lap])
        meas = np.array([d.x() + 0.3, d.y() - 0.2, d.theta() + 0.05])
        assert kg.add_between("loop", i, i + per_lap, meas, loop_cov, robust=True)
        closures.append((i, i + per_lap, False))
    return kg, np.array([[p.x(), p.y(), p.theta()] for p in truth]), closures


def test_gnc_on_the_closures_endpoints_decides_as_gnc_over_the_whole_graph():
    """``gnc_scope`` "closures" (GNC on the graph reduced to the closures' endpoints, then one
    Gauss-Newton solve of the whole graph) keeps the closures that GNC over the whole graph
    keeps, the true ones and not the false ones, and ends at gtsam LM's optimum of the graph
    with those closures (tight tolerances as the peer)."""
    from radarslam.backend.graph import _xyyaw_all, optimize_lm

    kg, truth, closures = _laps_graph("closures")
    poses, info = kg.optimize_batch()
    whole, whole_info = _laps_graph("whole")[0].optimize_batch()
    kept = kg.loop_weights > 0.5
    assert list(kept) == [true for _, _, true in closures]
    assert info["loops_kept"] == whole_info["loops_kept"] == sum(t for *_, t in closures)
    assert info["loops_inconsistent"] == 0  # the false ones passed the gate: GNC rejected them
    assert kg.batch_stats["gnc_endpoints"] < len(kg) // 2
    peer = gtsam.NonlinearFactorGraph()
    loop_slots = set(kg._loop_slots)
    for i in range(kg.plain.size()):
        if i not in loop_slots or kept[kg._loop_slots.index(i)]:
            peer.add(kg.plain.at(i))
    params_start = gtsam.Values()
    for k in range(len(kg)):
        params_start.insert(X(k), gtsam.Pose2(*truth[k]))
    lm = optimize_lm(peer, params_start)
    ref = np.array(
        [
            [lm.values.atPose2(X(k)).x(), lm.values.atPose2(X(k)).y(), lm.values.atPose2(X(k)).theta()]
            for k in range(len(kg))
        ]
    )
    np.testing.assert_allclose(poses[:, :2], ref[:, :2], atol=1e-5)
    np.testing.assert_allclose(poses[:, :2], whole[:, :2], atol=1e-4)
    # the closures moved the laps onto each other: well below the loop-free drift
    loop_free = _xyyaw_all(kg._loop_free, len(kg))
    assert np.abs(poses[:, :2] - truth[:, :2]).max() < 0.25 * np.abs(loop_free[:, :2] - truth[:, :2]).max()


def test_tls_bounds_are_gncs_own_inlier_thresholds():
    """The bound :func:`tls_consistent` checks against is the one gtsam's GNC sets for each
    closure at the same probability (the peer: ``getInlierCostThresholds`` of a GncOptimizer
    over the same graph)."""
    from radarslam.backend.graph import tls_bounds

    kg, _, _ = _laps_graph("closures")
    for p in (0.9, 0.99):
        params = gtsam.GncGaussNewtonParams()
        opt = gtsam.GncGaussNewtonOptimizer(kg.plain, kg.initial, params)
        opt.setInlierCostThresholdsAtProbability(p)
        peer = np.asarray(opt.getInlierCostThresholds())[kg._loop_slots]
        np.testing.assert_allclose(tls_bounds(kg.plain, kg._loop_slots, p), peer, rtol=1e-12)


def test_the_closures_decision_is_checked_on_the_whole_graph_not_by_another_gnc_pass():
    """After GNC on the closures' endpoints and the whole graph's solve, the decision stands when
    that solution is where truncated least squares ends with it (the true closures inside GNC's
    inlier bound, the false ones outside): one pass, no confirming GNC run. Keeping a false
    closure, or dropping a true one, at the same solution is no such decision."""
    from radarslam.backend.graph import tls_bounds, tls_consistent

    kg, _, closures = _laps_graph("closures")
    poses, _ = kg.optimize_batch()
    assert kg.batch_stats["gnc_passes"] == 1
    values = gtsam.Values()
    for k, p in enumerate(poses):
        values.insert(X(k), gtsam.Pose2(*p))
    slots = kg._loop_slots
    bounds = tls_bounds(kg.plain, slots, kg.config.gnc_inlier_probability)
    truth = np.array([true for *_, true in closures])
    assert tls_consistent(kg.plain, values, slots, truth, bounds)
    for flip in (int(np.flatnonzero(~truth)[0]), int(np.flatnonzero(truth)[0])):
        wrong = truth.copy()
        wrong[flip] = not wrong[flip]
        assert not tls_consistent(kg.plain, values, slots, wrong, bounds)
