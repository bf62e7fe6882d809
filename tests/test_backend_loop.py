"""Loop closure on a short rectangular hallway loop (oracle scans), and a false closure that must
not wreck the optimised trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from radarslam.backend.config import load_config
from radarslam.backend.pipeline import SlamPipeline
from radarslam.datasets import open_log
from radarslam.geometry import between

SCENARIO = (Path(__file__).parent / "data" / "small_loop.yaml").read_text()


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("loop") / "small_loop.yaml"
    path.write_text(SCENARIO)
    # the oracle's radar velocity is exact (no v_y offset or turn scale error), so its lever arm
    # may inform the yaw-rate bias (the default withholds that from the DSP front-end's v_y, whose
    # offset exceeds the bias signal)
    overrides = {"frontend": {"source": "oracle"}, "kiss_icp_peer": False, "loop_closure": {"min_time_gap_s": 30.0}}
    exact = {"radar_vy_bias_sigma_mps": 0.0, "radar_vy_scale_sigma": 0.0}
    overrides["ekf"] = {"radar_updates_yaw_rate_biases": True, **exact}
    cfg = load_config(overrides=overrides)
    log = open_log(path, with_cubes=False)
    return SlamPipeline(cfg).run(log, progress=False)


def _ate(result, name):
    from radarslam.eval.trajectory import associate, ate, to_evo

    ref, est = associate(to_evo(result.ground_truth), to_evo(getattr(result, name)))
    return ate(ref, est)["rmse"]


def _start_end(traj):
    return between(traj.xyyaw[0], traj.xyyaw[-1])


def test_loop_is_closed_and_drift_removed(loop_run):
    r = loop_run
    assert r.error is None
    assert r.counts["loop_closures"] >= 1
    assert r.graph_info.get("loops_kept", 0) >= 1
    # every accepted closure is a true revisit: close to the ground-truth relative pose
    gt = r.ground_truth
    T = [gt.xyyaw[np.argmin(np.abs(gt.t - kf.t))] for kf in r.keyframes]
    for lc in r.loops:
        d = between(between(T[lc.i], T[lc.j]), lc.delta)
        assert abs(d[2]) < np.radians(3.0)
    # the start/end error of SLAM is a fraction of the EKF's
    gt_se = _start_end(gt)
    e_slam = np.hypot(*(_start_end(r.slam)[:2] - gt_se[:2]))
    e_ekf = np.hypot(*(_start_end(r.ekf)[:2] - gt_se[:2]))
    assert e_slam < 0.5 * e_ekf
    assert _ate(r, "slam") < _ate(r, "odometry") / 3


def test_summary_marks_each_closure_kept_and_the_kept_ones_are_true(loop_run):
    """summary.json's loop entries (runner): one per closure in the order of ``result.loops``,
    ``kept`` from the final batch's weights; judged against the simulator's ground truth at the
    keyframe times, none of the kept ones is false."""
    from radarslam.backend.runner import _loop_entries
    from radarslam.eval.loops import judge_loops

    r = loop_run
    entries = _loop_entries(r)
    assert [(e["i"], e["j"]) for e in entries] == [(lc.i, lc.j) for lc in r.loops]
    assert sum(e["kept"] for e in entries) == r.graph_info["loops_kept"] >= 1
    gt = r.ground_truth
    T = np.array([gt.xyyaw[np.argmin(np.abs(gt.t - kf.t))] for kf in r.keyframes])
    judged = judge_loops(entries, T)
    assert judged["kept"] == r.graph_info["loops_kept"] and judged["false"] == 0 and judged["unjudged"] == 0


def test_false_closure_barely_moves_the_trajectory(loop_run):
    r = loop_run
    g = r.graph
    base = r.keyframe_poses.copy()
    K = len(base)
    i, j = 2, K // 2  # opposite sides of the loop, metres apart
    assert np.hypot(*(base[i, :2] - base[j, :2])) > 4.0
    # a confident, wrong closure: "j is exactly where i is"
    assert g.add_between("loop", i, j, np.zeros(3), np.diag([0.02**2, 0.02**2, np.radians(0.5) ** 2]), robust=True)
    g.update()
    poses, info = g.optimize_batch()
    moved = np.hypot(*(poses[:, :2] - base[:, :2]).T)
    assert info["loops_rejected"] >= 1
    assert moved.max() < 0.10, moved.max()
    # one weight per closure slot, the false one (added last) rejected
    assert len(g.loop_weights) == len(r.loops) + 1 and g.loop_weights[-1] <= 0.5
    # the same closure taken at face value (plain Gaussian LM) drags the map by metres: the
    # test above is not vacuous
    from radarslam.backend.graph import X, optimize_lm, xyyaw

    res = optimize_lm(g.plain, g.estimate())
    naive = np.array([xyyaw(res.values.atPose2(X(k))) for k in range(K)])
    assert np.hypot(*(naive[:, :2] - base[:, :2]).T).max() > 1.0


def test_closure_selection_prefers_the_one_that_pins_every_direction():
    """Two verified closures of one keyframe: a corridor-ambiguous one (loose along x, best
    overlap) and a tight one. ``information`` keeps the tight one, ``fitness`` the overlap,
    ``all`` both; the pipeline's default is ``information``."""
    from radarslam.backend.config import LoopClosureConfig
    from radarslam.backend.loop_closure import LoopClosure, select_closures

    loose = LoopClosure(2, 167, np.array([-1.5, 0.0, 0.0]), np.diag([5.0**2, 0.08**2, 0.007**2]), 0.9, 300, "distance")
    tight = LoopClosure(0, 167, np.array([-0.5, 0.0, 0.0]), np.diag([0.12**2, 0.02**2, 0.006**2]), 0.8, 250, "distance")
    assert select_closures([loose, tight], "information") == [tight]
    assert select_closures([loose, tight], "fitness") == [loose]
    assert select_closures([loose, tight], "all") == [loose, tight]
    assert select_closures([], "information") == []
    assert LoopClosureConfig().select == "information"


@pytest.mark.parametrize("defer", [True, False])
def test_closures_the_online_gate_holds_back_reach_the_final_batch(tmp_path, defer):
    """An online drift gate so tight that every true closure fails it (as after a slightly
    wrong closure has made the graph over-confident): deferred, the closures still enter the
    final batch, whose loop-free gate and GNC keep the true ones; without deferral none is left."""
    path = tmp_path / "small_loop.yaml"
    path.write_text(SCENARIO)
    cfg = load_config(
        overrides={
            "frontend": {"source": "oracle"},
            "kiss_icp_peer": False,
            "loop_closure": {"min_time_gap_s": 30.0, "gate_probability": 1e-9, "defer_gated": defer},
        }
    )
    r = SlamPipeline(cfg).run(open_log(path, with_cubes=False), progress=False)
    assert r.error is None
    if not defer:
        assert r.counts["loop_closures"] == 0 and r.counts["loop_deferred"] == 0
        return
    assert r.counts["loop_deferred"] >= 1 and all(lc.deferred for lc in r.loops)
    assert r.graph_info.get("loops_kept", 0) >= 1
    gt_se = _start_end(r.ground_truth)
    e_slam = np.hypot(*(_start_end(r.slam)[:2] - gt_se[:2]))
    e_ekf = np.hypot(*(_start_end(r.ekf)[:2] - gt_se[:2]))
    assert e_slam < 0.5 * e_ekf


def test_occupied_cells_match_a_set_of_dilated_cells():
    """The dense grid lookup against the set of dilated integer cells it stands for."""
    from radarslam.backend.loop_closure import OccupiedCells

    rng = np.random.default_rng(5)
    xy = rng.uniform(-6, 9, size=(300, 2))
    q = rng.uniform(-12, 15, size=(2000, 2))
    cells = {tuple(c) for c in np.floor(xy / 0.7).astype(int)}
    near = [(da, db) for da in (-1, 0, 1) for db in (-1, 0, 1)]
    want = np.array([any((a + da, b + db) in cells for da, db in near) for a, b in np.floor(q / 0.7).astype(int)])
    got = OccupiedCells(xy, 0.7, 1).contains(q)
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < len(q)


def test_keyframe_index_answers_as_a_scan_over_all_positions():
    """Radius queries on a growing, sometimes moved set of positions against brute force."""
    from radarslam.backend.loop_closure import KeyframeIndex

    rng = np.random.default_rng(8)
    walk = np.cumsum(rng.normal(scale=0.7, size=(400, 2)), axis=0)
    index = KeyframeIndex(10)
    for k in range(1, len(walk)):
        xy = walk[:k] + (0.5 if k > 250 else 0.0)  # the estimate moves once (a closure)
        centre, radius = walk[k], 3.0 + (k % 5)
        want = np.flatnonzero(np.hypot(*(xy - centre).T) <= radius)
        np.testing.assert_array_equal(index.within(xy, centre, radius), want)


def test_keyframe_index_with_rows_moved_one_by_one():
    """The back-end re-reads single rows of the estimate (round robin, candidates): radius
    queries stay those of a scan over the current positions, moves small and large."""
    from radarslam.backend.loop_closure import KeyframeIndex

    rng = np.random.default_rng(9)
    xy = np.cumsum(rng.normal(scale=0.7, size=(400, 2)), axis=0)
    index = KeyframeIndex(10)
    for k in range(1, len(xy)):
        rows = rng.integers(0, k, size=3)
        xy[rows] += rng.normal(scale=0.05 if k % 50 else 4.0, size=(3, 2))
        centre, radius = xy[k], 3.0
        want = np.flatnonzero(np.hypot(*(xy[:k] - centre).T) <= radius)
        np.testing.assert_array_equal(index.within(xy[:k], centre, radius), want)


def test_descriptor_distance_is_the_best_roll_by_the_definition():
    """The vectorised distance against the definition, one roll of B at a time."""
    from radarslam.backend.loop_closure import descriptor_distance

    def by_rolls(A, B):
        best, best_shift = 1.0, 0
        na = np.linalg.norm(A, axis=0)
        for shift in range(A.shape[1]):
            Bs = np.roll(B, shift, axis=1)
            nb = np.linalg.norm(Bs, axis=0)
            both = (na > 0) & (nb > 0)
            if both.sum() >= 3:
                d = float(np.mean(1.0 - np.sum(A[:, both] * Bs[:, both], axis=0) / (na[both] * nb[both])))
                if d < best:
                    best, best_shift = d, shift
        return best, best_shift

    rng = np.random.default_rng(1)
    for _ in range(40):
        A = (rng.random((20, 60)) < 0.3 * rng.random()).astype(float)
        B = np.roll(A, rng.integers(60), axis=1) * (rng.random((20, 60)) < 0.8)
        want, got = by_rolls(A, B), descriptor_distance(A, B)
        assert got[0] == pytest.approx(want[0], abs=1e-12)
        assert got[1] == want[1] or want[0] == 1.0
