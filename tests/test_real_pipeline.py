"""The full pipeline on recorded data: the TI radar bag (gyro + 3D radar ego-velocity, no wheels)
and a CARMEN log with corrupted odometry, against the logs' own reference poses."""

from __future__ import annotations

import logging

import numpy as np

from radarslam.datasets import open_log
from radarslam.datasets.realdata import CARMEN_INTEL, TI_BAG, TI_CALIB

log = logging.getLogger(__name__)


def test_ti_bag_end_to_end_with_gyro_and_radar_ego_velocity(real):
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.frontend import estimate_ego_velocity

    lg = open_log(real(TI_BAG), calibration=real(TI_CALIB))
    frames = list(lg)
    fits = [estimate_ego_velocity(f.points, use_z=True) for f in frames]
    acc = np.array([r.accepted for r in fits])
    rms = np.sqrt(np.mean(np.array([r.residual_rms_mps for r in fits])[acc] ** 2))
    speeds = np.array([np.linalg.norm(r.velocity_mps) for r in fits])[acc]
    print(
        f"TI bag: ego-velocity accepted {acc.mean():.3f} of {len(frames)} scans, residual RMS {rms:.4f} m/s, "
        f"max speed {speeds.max():.3f} m/s"
    )
    assert acc.mean() >= 0.8
    assert speeds.max() < 3.0  # hand-held
    # the residuals are those of a quantised Doppler (TI: 0.125 m/s steps), not of a wrong model
    assert 0.0 < rms < 0.125

    cfg = load_config(
        overrides={
            "frontend": {"source": "points", "z_min_m": -1.0, "z_max_m": 1.0},
            "ekf": {"use_wheels": False, "use_gyro": True, "use_radar": True},
            # the default final batch ("gnc", and "gated") raises gtsam's IndeterminateSystem on this
            # hand-held graph (backend issue, reported); plain Levenberg-Marquardt solves it
            "graph": {"final_optimizer": "lm"},
        }
    )
    res = SlamPipeline(cfg).run(lg, progress=False)
    assert res.error is None
    assert res.counts["frames"] == 412
    st = res.ekf_stats
    assert st["odometry_updates"] == 0 and st["gyro_updates"] > 8000 and st["radar_accepted"] > 100
    e = res.ekf
    speed = np.hypot(np.diff(e.x), np.diff(e.y)) / np.diff(e.t)
    assert speed.max() < 3.0
    # the EKF moves only when the radar says so: at standstill (every Doppler zero) it stays put
    still = np.array([np.all(f.points["radial_velocity"] == 0) for f in frames[1:]])
    assert still.sum() > 50 and np.median(speed[still]) < 0.1 < np.median(speed[~still])


def test_carmen_slam_beats_corrupted_odometry_and_closes_loops(real):
    """The first 300 scans of intel (about a third of the log, with its first loops), odometry
    corrupted by the issue's model: SLAM against the reference poses is far better than the
    corrupted odometry."""
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.eval.trajectory import ate, to_evo

    n = 300
    lg = open_log(
        real(CARMEN_INTEL),
        odometry="scan_poses",
        corrupt={"scale_error": 0.02, "heading_drift_deg_per_m": 0.1, "seed": 0},
    )
    res = SlamPipeline(load_config(overrides={"frontend": {"source": "points"}})).run(lg, progress=False, max_frames=n)
    assert res.error is None and res.counts["frames"] == n
    gt = lg.ground_truth
    ref = to_evo(type(gt)(gt.t[:n], gt.x[:n], gt.y[:n], gt.yaw[:n]))
    a_odo = ate(ref, to_evo(res.odometry), how="se2")["rmse"]
    a_slam = ate(ref, to_evo(res.slam), how="se2")["rmse"]
    print(
        f"intel first {n} scans: ATE corrupted odometry {a_odo:.3f} m, SLAM {a_slam:.3f} m, "
        f"loop closures {res.counts['loop_closures']}"
    )
    assert a_slam < 0.4 * a_odo
    # issue 18's bound for dense laser logs (the laser defaults: one scan a keyframe, 1 m apart)
    assert a_slam <= 0.10
    assert res.counts["keyframes"] < n
    assert res.counts["loop_closures"] > 0


def test_ti_bag_runs_with_the_default_config_through_the_runner(real, tmp_path):
    """`radarslam run BAG -o OUT` with no options: every scan processed, no error, outputs
    written (the automatic scan source must not feed the no-wheel EKF's own estimate back as
    the ego-velocity hint, which stalled the fit and broke the graph at frame 229)."""
    import json

    from radarslam.backend.runner import run_log

    result, summary = run_log(real(TI_BAG), tmp_path, progress=False)
    assert summary["error"] is None
    assert result.counts["frames"] == 412
    assert summary["ekf"]["odometry_updates"] == 0 and summary["ekf"]["gyro_updates"] > 8000
    assert json.loads((tmp_path / "summary.json").read_text())["counts"]["frames"] == 412
    assert (tmp_path / "slam.tum").is_file() and (tmp_path / "map.ply").is_file()
    assert (tmp_path / "map.pgm").is_file() and (tmp_path / "map.yaml").is_file()
