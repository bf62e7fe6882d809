"""Trajectory metrics agree with evo's own main_ape / main_rpe, and bad input is named."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.main_ape import ape as evo_ape
from evo.main_rpe import rpe as evo_rpe
from evo.tools import file_interface

from radarslam.errors import LogFormatError
from radarslam.eval import io as eio
from radarslam.eval import trajectory as et
from radarslam.types import Trajectory2D

REAL_BAG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "ros2" / "nav2_turtlebot.mcap"
REL = 1e-9


def _corridor_loop(n: int = 400, seed: int = 0) -> Trajectory2D:
    """A ground-truth planar path: straight, turn, arc, straight (about 30 m)."""
    s = np.linspace(0.0, 1.0, n)
    t = 0.05 * np.arange(n)
    yaw = np.where(s < 0.4, 0.0, np.where(s < 0.6, (s - 0.4) / 0.2 * np.pi / 2, np.pi / 2 + (s - 0.6) * 1.5))
    v = 30.0 / n
    x = np.cumsum(v * np.cos(yaw))
    y = np.cumsum(v * np.sin(yaw))
    return Trajectory2D(t=t, x=x - x[0], y=y - y[0], yaw=yaw)


def _perturb(
    gt: Trajectory2D, offset=(2.0, -1.0, 0.3), noise_m=0.05, drift=0.02, seed=1, yaw_noise_rad=0.01
) -> Trajectory2D:
    """A known rigid offset plus noise plus heading drift: what an odometry would produce."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    yaw_drift = drift * np.linspace(0, 1, n)
    dx, dy, dth = offset
    c, s = np.cos(dth), np.sin(dth)
    x = c * gt.x - s * gt.y + dx + rng.normal(0, noise_m, n) + np.cumsum(np.full(n, drift * 0.01))
    y = s * gt.x + c * gt.y + dy + rng.normal(0, noise_m, n)
    return Trajectory2D(
        t=gt.t + rng.uniform(-0.003, 0.003, n), x=x, y=y, yaw=gt.yaw + dth + yaw_drift + rng.normal(0, yaw_noise_rad, n)
    )


def _evo_pair(ref, est, max_diff=et.DEFAULT_MAX_DIFF_S):
    return sync.associate_trajectories(et.to_evo(ref), et.to_evo(est), max_diff=max_diff)


def _assert_stats_equal(ours: dict, evo_stats: dict):
    for k in ("rmse", "mean", "median", "max"):
        assert ours[k] == pytest.approx(evo_stats[k], rel=REL, abs=1e-12), k


def test_pure_offset_gives_zero_aligned_ate_and_the_offset_unaligned():
    gt = _corridor_loop()
    est = _perturb(gt, offset=(1.5, 0.5, 0.0), noise_m=0.0, drift=0.0, yaw_noise_rad=0.0)
    est.t = gt.t.copy()
    r, e = et.associate(gt, est)
    assert et.ate(r, e, "se2")["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert et.ate(r, e, "none")["rmse"] == pytest.approx(np.hypot(1.5, 0.5), rel=1e-12)
    # a pure translation keeps relative poses: RPE is zero
    assert et.rpe(r, e, 5.0, "m")["max"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("seed", [1, 2])
def test_ate_matches_evo_main_ape_on_synthetic_pairs(seed):
    gt = _corridor_loop(seed=seed)
    est = _perturb(gt, seed=seed)
    r, e = et.associate(gt, est)
    for how, kw in (("se3", {"align": True}), ("origin", {"align_origin": True}), ("none", {})):
        ref_evo, est_evo = _evo_pair(gt, est)
        res = evo_ape(ref_evo, est_evo, metrics.PoseRelation.translation_part, **kw)
        _assert_stats_equal(et.ate(r, e, how), res.stats)
    # SE(2) Umeyama on a planar pair equals evo's SE(3) one
    ref_evo, est_evo = _evo_pair(gt, est)
    res = evo_ape(ref_evo, est_evo, metrics.PoseRelation.translation_part, align=True)
    _assert_stats_equal(et.ate(r, e, "se2"), res.stats)
    # rotation ATE
    ref_evo, est_evo = _evo_pair(gt, est)
    res = evo_ape(ref_evo, est_evo, metrics.PoseRelation.rotation_angle_deg, align=True)
    _assert_stats_equal(et.ate(r, e, "se2", rotation=True), res.stats)


@pytest.mark.parametrize("delta,unit", [(1, "frames"), (10, "frames"), (1.0, "m"), (5.0, "m"), (10.0, "m")])
def test_rpe_matches_evo_main_rpe(delta, unit):
    gt = _corridor_loop()
    est = _perturb(gt)
    r, e = et.associate(gt, est)
    du = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
    for rotation, rel in (
        (False, metrics.PoseRelation.translation_part),
        (True, metrics.PoseRelation.rotation_angle_deg),
    ):
        ref_evo, est_evo = _evo_pair(gt, est)
        res = evo_rpe(ref_evo, est_evo, rel, delta=delta, delta_unit=du, all_pairs=True, pairs_from_reference=True)
        _assert_stats_equal(et.rpe(r, e, delta, unit, rotation=rotation), res.stats)


def test_drift_and_final_error_against_a_known_scale_error():
    # an odometry 2 % too long on a straight line: final error 2 % of distance, drift 2 %
    t = np.arange(200) * 0.1
    gt = Trajectory2D(t=t, x=0.1 * np.arange(200), y=np.zeros(200), yaw=np.zeros(200))
    est = Trajectory2D(t=t, x=1.02 * gt.x, y=gt.y.copy(), yaw=gt.yaw.copy())
    r, e = et.associate(gt, est)
    fin = et.final_error(r, e)
    assert fin["final_error_pct"] == pytest.approx(2.0, rel=1e-9)
    assert fin["mean_error_pct"] == pytest.approx(1.0, rel=1e-9)
    drift = et.kitti_drift(r, e)
    assert drift["translation_pct"] == pytest.approx(2.0, rel=1e-6)
    assert drift["rotation_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)


def test_too_few_matches_says_how_many():
    gt = _corridor_loop(50)
    est = Trajectory2D(t=gt.t[:2] + 0.001, x=gt.x[:2], y=gt.y[:2], yaw=gt.yaw[:2])
    with pytest.raises(et.TrajectoryMatchError, match=r"only 2 of 2 poses matched .*within 0.01 s"):
        et.evaluate_trajectory(gt, est)
    shifted = Trajectory2D(t=gt.t + 100.0, x=gt.x, y=gt.y, yaw=gt.yaw)
    with pytest.raises(et.TrajectoryMatchError, match=r"only 0 of 50"):
        et.associate(gt, shifted)


def test_tum_roundtrip_through_files_matches_evo_reader(tmp_path):
    gt = _corridor_loop(120)
    est = _perturb(gt)
    eio.write_tum(tmp_path / "gt.tum", gt)
    eio.write_tum(tmp_path / "est.tum", est)
    ours = et.evaluate_trajectory(eio.read_tum(tmp_path / "gt.tum"), eio.read_tum(tmp_path / "est.tum"))
    ref_evo = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    est_evo = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    ref_evo, est_evo = sync.associate_trajectories(ref_evo, est_evo, max_diff=0.01)
    res = evo_ape(ref_evo, est_evo, metrics.PoseRelation.translation_part, align=True)
    _assert_stats_equal(ours["ate_se3"], res.stats)


def test_malformed_trajectory_line_names_file_and_line(tmp_path):
    f = tmp_path / "slam.tum"
    f.write_text("# T_world_robot\n0 0 0 0 0 0 0 1\n0.1 0.1 0 0 0 0 0 1\n0.2 0.2 0 0 0 oops 0 1\n")
    with pytest.raises(LogFormatError, match=r"slam\.tum, line 4: not a number"):
        eio.read_tum(f)
    f.write_text("0 0 0 0 0 0 0 1\n0.1 0.1 0 0 0 0 1\n")
    with pytest.raises(LogFormatError, match=r"slam\.tum, line 2: expected 8 numbers"):
        eio.read_tum(f)


@pytest.mark.skipif(not REAL_BAG.exists(), reason=f"real data absent: {REAL_BAG}")
def test_real_turtlebot_odometry_matches_evo(tmp_path):
    """Real /odom poses (ROS 2 bag) as reference; a drifting, noisy copy as estimate; both written
    as TUM and evaluated by us and by evo's main_ape/main_rpe."""
    from rosbags.rosbag2 import Reader

    with Reader(REAL_BAG) as reader:
        ref = file_interface.read_bag_trajectory(reader, "/odom")
    rng = np.random.default_rng(7)
    est = copy.deepcopy(ref)
    n = est.num_poses
    xyz = est.positions_xyz.copy()
    xyz[:, 0] *= 1.03
    xyz[:, :2] += rng.normal(0, 0.02, (n, 2)) + np.array([0.4, -0.2])
    est = type(est)(
        positions_xyz=xyz, orientations_quat_wxyz=est.orientations_quat_wxyz, timestamps=est.timestamps + 0.002
    )
    file_interface.write_tum_trajectory_file(str(tmp_path / "gt.tum"), ref)
    file_interface.write_tum_trajectory_file(str(tmp_path / "est.tum"), est)
    r_file, e_file = eio.read_tum(tmp_path / "gt.tum"), eio.read_tum(tmp_path / "est.tum")
    r, e = et.associate(r_file, e_file)
    assert r.num_poses > 2000
    ref_evo = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    est_evo = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    pair = lambda: sync.associate_trajectories(ref_evo, est_evo, max_diff=0.01)  # noqa: E731
    _assert_stats_equal(et.ate(r, e, "se3"), evo_ape(*pair(), metrics.PoseRelation.translation_part, align=True).stats)
    _assert_stats_equal(
        et.ate(r, e, "origin"), evo_ape(*pair(), metrics.PoseRelation.translation_part, align_origin=True).stats
    )
    res = evo_rpe(
        *pair(),
        metrics.PoseRelation.translation_part,
        delta=1.0,
        delta_unit=metrics.Unit.meters,
        all_pairs=True,
        pairs_from_reference=True,
    )
    _assert_stats_equal(et.rpe(r, e, 1.0, "m"), res.stats)
    res = evo_rpe(
        *pair(),
        metrics.PoseRelation.translation_part,
        delta=1,
        delta_unit=metrics.Unit.frames,
        all_pairs=True,
        pairs_from_reference=True,
    )
    _assert_stats_equal(et.rpe(r, e, 1, "frames"), res.stats)


def test_kitti_drift_equals_evo_rpe_per_segment_over_segment_length():
    """Drift is evo's RPE over all reference segments of one length, each divided by its length."""
    from evo.core.filters import filter_pairs_by_path

    gt = _corridor_loop()
    est = _perturb(gt)
    r, e = et.associate(gt, est)
    length = 0.2 * r.path_length
    ours = et.kitti_drift(r, e, fractions=(0.2,))
    m_t = metrics.RPE(
        metrics.PoseRelation.translation_part,
        length,
        metrics.Unit.meters,
        0.1,
        all_pairs=True,
        pairs_from_reference=True,
    )
    m_t.process_data((r, e))
    m_r = metrics.RPE(
        metrics.PoseRelation.rotation_angle_deg,
        length,
        metrics.Unit.meters,
        0.1,
        all_pairs=True,
        pairs_from_reference=True,
    )
    m_r.process_data((r, e))
    i, j = np.asarray(filter_pairs_by_path(r.poses_se3, length, 0.1 * length, all_pairs=True)).T
    seg = r.distances[j] - r.distances[i]
    assert ours["n_segments"] == len(seg) == len(m_t.error)
    assert ours["translation_pct"] == pytest.approx(np.mean(100 * m_t.error / seg), rel=1e-9)
    assert ours["rotation_deg_per_100m"] == pytest.approx(np.mean(100 * m_r.error / seg), rel=1e-9)


def test_straight_drive_has_se2_ate_and_says_why_se3_is_missing():
    t = np.arange(100) * 0.1
    gt = Trajectory2D(t=t, x=0.04 * np.arange(100), y=np.zeros(100), yaw=np.zeros(100))
    est = Trajectory2D(t=t, x=1.02 * gt.x, y=np.zeros(100), yaw=np.zeros(100))
    res = et.evaluate_trajectory(gt, est)
    assert res["ate_se3"] is None and "Degenerate" in res["ate_se3_note"]
    # a 2 % scale error on a straight line: SE(2)-aligned residuals are 2 % of the offset from the centroid
    x = gt.x
    expected = 0.02 * np.abs(x - x.mean())
    assert res["ate_se2"]["max"] == pytest.approx(expected.max(), rel=1e-6)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=15, deadline=None)
@given(dx=st.floats(-50, 50), dy=st.floats(-50, 50), dth=st.floats(-np.pi, np.pi), seed=st.integers(0, 2**16))
def test_aligned_ate_and_rpe_do_not_depend_on_where_the_estimate_starts(dx, dy, dth, seed):
    """Physics: moving the whole estimate rigidly changes neither its aligned ATE nor its RPE."""
    gt = _corridor_loop(150)
    est = _perturb(gt, offset=(0.0, 0.0, 0.0), seed=seed)
    moved = _perturb(est, offset=(dx, dy, dth), noise_m=0.0, drift=0.0, yaw_noise_rad=0.0, seed=seed)
    moved.t = est.t.copy()
    r, e = et.associate(gt, est)
    r2, m = et.associate(gt, moved)
    assert et.ate(r2, m, "se2")["rmse"] == pytest.approx(et.ate(r, e, "se2")["rmse"], rel=1e-7, abs=1e-9)
    assert et.rpe(r2, m, 5.0, "m")["rmse"] == pytest.approx(et.rpe(r, e, 5.0, "m")["rmse"], rel=1e-7, abs=1e-9)


def _evo_metric(kind, relation, ref, est, **kw):
    m = kind(relation, **kw) if kind is metrics.APE else kind(relation, all_pairs=True, pairs_from_reference=True, **kw)
    m.process_data((ref, est))
    return m.get_all_statistics()


def test_batched_metrics_equal_evo_on_the_intel_trajectory(real):
    """The batched ATE / RPE (all pairs, metre and frame deltas) and drift equal evo's own metrics
    on a real trajectory (intel's 910 corrected poses, with stops) against a drifting, noisy copy."""
    from radarslam.datasets import open_log
    from radarslam.datasets.realdata import CARMEN_INTEL

    gt = open_log(real(CARMEN_INTEL), odometry="scan_poses").ground_truth
    rng = np.random.default_rng(3)
    n = len(gt)
    yaw_drift = np.cumsum(rng.normal(0.0, 0.002, n))
    est = Trajectory2D(
        t=gt.t.copy(), x=1.02 * gt.x + rng.normal(0, 0.03, n), y=gt.y + rng.normal(0, 0.03, n), yaw=gt.yaw + yaw_drift
    )
    r, e = et.associate(gt, est)
    assert r.num_poses == n
    trans, rot = metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg
    for delta in (1.0, 5.0, 10.0):
        kw = {"delta": delta, "delta_unit": metrics.Unit.meters}
        _assert_stats_equal(et.rpe(r, e, delta, "m"), _evo_metric(metrics.RPE, trans, r, e, **kw))
        _assert_stats_equal(et.rpe(r, e, delta, "m", rotation=True), _evo_metric(metrics.RPE, rot, r, e, **kw))
    for k in (1, 10):
        kw = {"delta": k, "delta_unit": metrics.Unit.frames}
        _assert_stats_equal(et.rpe(r, e, k), _evo_metric(metrics.RPE, trans, r, e, **kw))
        _assert_stats_equal(et.rpe(r, e, k, rotation=True), _evo_metric(metrics.RPE, rot, r, e, **kw))
    e_se3 = copy.deepcopy(e)
    e_se3.align(r)
    _assert_stats_equal(et.ate(r, e, "se3"), _evo_metric(metrics.APE, trans, r, e_se3))
    _assert_stats_equal(et.ate(r, e, "se3", rotation=True), _evo_metric(metrics.APE, rot, r, e_se3))
    e_o = copy.deepcopy(e)
    e_o.align_origin(r)
    _assert_stats_equal(et.ate(r, e, "origin"), _evo_metric(metrics.APE, trans, r, e_o))


def test_path_pairs_equal_evo_filter_with_stops_and_ties():
    """Pairs by travelled distance equal evo's ``filter_pairs_by_path(all_pairs=True)`` where the
    path stands still (repeated accumulated distances) and deltas fall exactly between poses."""
    from evo.core.filters import filter_pairs_by_path
    from evo.core.lie_algebra import se3

    rng = np.random.default_rng(5)
    steps = rng.choice([0.0, 0.1, 0.25], size=300)  # stops, and steps that tie at the deltas
    x = np.cumsum(steps)
    poses = [se3(np.eye(3), np.array([v, 0.0, 0.0])) for v in x]
    for delta, tol in ((0.5, 0.05), (1.0, 0.0), (0.35, 0.1), (3.0, 0.3), (100.0, 1.0)):
        i, j = et.pairs_by_path(np.column_stack([x, np.zeros((len(x), 2))]), delta, tol)
        ref_pairs = filter_pairs_by_path(poses, delta, tol, all_pairs=True)
        assert list(zip(i.tolist(), j.tolist())) == ref_pairs, delta
