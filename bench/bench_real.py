"""The pipeline on recorded real data (../shared/data/real, see its README).

- TI IWR6843AOP bag (hand-held, 3D radar points with Doppler, gyro, no wheels): scans read, the
  share with velocities, the share of scans whose 3D ego-velocity fit is accepted (the front-end's
  estimator, called as the pipeline calls it), the fit's residual RMS, the largest estimated
  speed, then the full SLAM run with gyro + radar ego-velocity (EKF acceptance, run time against
  the log's duration).
- CARMEN intel and freiburg-079, real laser scans with their error-free ``scan_poses`` odometry
  corrupted by ``radarslam.datasets.corrupt`` (2 % scale, 0.1 deg/m heading drift, white noise,
  seed 0): ATE (evo, SE(2)-aligned RMSE against the logs' reference poses) of the corrupted
  odometry and of the full SLAM, their ratio, loop closures, run time, with the default config
  (the pipeline pins the EKF's wheel scale itself: nothing in a laser log observes it,
  ``ekf.pin_scale_without_aiding``).

``quick`` cuts the CARMEN logs to their first frames and skips freiburg's full length.
Rows are skipped (value "absent") when the data folder is missing.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from rows import row

from radarslam.datasets import open_log
from radarslam.datasets.realdata import CARMEN_FREIBURG_079, CARMEN_INTEL, TI_BAG, TI_CALIB, missing_message, real_file

log = logging.getLogger(__name__)

#: the issue's CARMEN error model (speed / yaw-rate noise: the corrupt module's defaults)
CORRUPTION = {"scale_error": 0.02, "heading_drift_deg_per_m": 0.1, "seed": 0}
#: 3D points kept for the planar map: height band in the levelled radar frame (m)
TI_HEIGHT_BAND_M = (-1.0, 1.0)


def ti_figures() -> list[dict]:
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.frontend import estimate_ego_velocity

    b = "real_ti_bag"
    bag, cal = real_file(TI_BAG), real_file(TI_CALIB)
    if bag is None or cal is None:
        return [row(b, "skipped", "absent", missing_message(TI_BAG))]
    lg = open_log(bag, calibration=cal)
    frames = list(lg)
    with_v = [f for f in frames if f.points.size and np.all(np.isfinite(f.points["radial_velocity"]))]
    fits = [estimate_ego_velocity(f.points, use_z=True) for f in frames]
    acc = np.array([r.accepted for r in fits])
    rms = np.array([r.residual_rms_mps for r in fits])[acc]
    speed = np.array([np.linalg.norm(r.velocity_mps) for r in fits])[acc]
    duration = frames[-1].t - frames[0].t

    cfg = load_config(
        overrides={
            "frontend": {"source": "points", "z_min_m": TI_HEIGHT_BAND_M[0], "z_max_m": TI_HEIGHT_BAND_M[1]},
            "ekf": {"use_wheels": False, "use_gyro": True, "use_radar": True},
            # the default final batch ("gnc", and "gated") raises gtsam's IndeterminateSystem on this
            # hand-held graph (backend issue, reported); plain Levenberg-Marquardt solves it
            "graph": {"final_optimizer": "lm"},
        }
    )
    t0 = time.perf_counter()
    res = SlamPipeline(cfg).run(lg, progress=False)
    run_s = time.perf_counter() - t0
    st = res.ekf_stats
    n_radar = st.get("radar_accepted", 0) + st.get("radar_rejected", 0) + st.get("radar_missing", 0)
    ekf_speed = np.nan
    if res.ekf is not None and len(res.ekf) > 1:
        e = res.ekf
        ekf_speed = float(np.max(np.hypot(np.diff(e.x), np.diff(e.y)) / np.diff(e.t)))
    return [
        row(b, "scans read", len(frames), "scans"),
        row(b, "scans with velocities", len(with_v) / len(frames), "share"),
        row(b, "ego-velocity fit accepted (goal >= 0.8)", float(acc.mean()), "share"),
        row(b, "ego-velocity residual RMS", float(np.sqrt(np.mean(rms**2))), "m/s"),
        row(b, "largest estimated speed (goal < 3)", float(speed.max()), "m/s"),
        row(b, "median estimated speed while moving (> 0.05 m/s)", float(np.median(speed[speed > 0.05])), "m/s"),
        row(b, "SLAM run error", res.error or "none", ""),
        row(b, "SLAM frames processed", res.counts.get("frames", 0) / len(frames), "share"),
        row(b, "EKF radar velocity updates accepted", st.get("radar_accepted", 0) / max(n_radar, 1), "share"),
        row(b, "EKF largest speed", ekf_speed, "m/s"),
        row(b, "SLAM keyframes", res.counts.get("keyframes", 0), "keyframes"),
        row(b, "SLAM run time", run_s, "s"),
        row(b, "SLAM run time / log duration", run_s / duration, "x real time"),
    ]


def carmen_figures(name: str, path_name: str, max_frames: int | None = None) -> list[dict]:
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.eval.trajectory import associate, ate, to_evo

    b = f"real_carmen_{name}"
    p = real_file(path_name)
    if p is None:
        return [row(b, "skipped", "absent", missing_message(path_name))]
    lg = open_log(p, odometry="scan_poses", corrupt=CORRUPTION)
    cfg = load_config(
        overrides={"frontend": {"source": "points"}}
    )  # wheel scale pinned by the pipeline (no Doppler, no gyro)
    t0 = time.perf_counter()
    res = SlamPipeline(cfg).run(lg, progress=False, max_frames=max_frames)
    run_s = time.perf_counter() - t0
    gt = to_evo(lg.ground_truth)
    rows = [row(b, "frames", res.counts.get("frames", 0), "scans"), row(b, "SLAM run error", res.error or "none", "")]
    ates = {}
    for what in ("odometry", "ekf", "slam"):
        tr = getattr(res, what)
        if tr is not None and len(tr) > 3:
            ref_s, est_s = associate(gt, to_evo(tr))  # a run stopped early covers part of the log
            ates[what] = ate(ref_s, est_s, how="se2")["rmse"]
            label = "corrupted odometry" if what == "odometry" else what.upper()
            rows.append(row(b, f"ATE {label}", ates[what], "m"))
    if "odometry" in ates and "slam" in ates:
        rows.append(row(b, "ATE corrupted odometry / ATE SLAM (goal >= 5)", ates["odometry"] / ates["slam"], "x"))
    duration = float(
        lg.ground_truth.t[min(len(lg.ground_truth), res.counts.get("frames", 1)) - 1] - lg.ground_truth.t[0]
    )
    rows += [
        row(b, "loop closures", res.counts.get("loop_closures", 0), "closures"),
        row(
            b,
            "registrations accepted",
            res.counts.get("registrations_accepted", 0) / max(res.counts.get("registrations", 0), 1),
            "share",
        ),
        row(b, "SLAM run time", run_s, "s"),
        row(b, "SLAM run time / log duration", run_s / max(duration, 1e-9), "x real time"),
    ]
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = ti_figures()
    rows += carmen_figures("intel", CARMEN_INTEL, max_frames=250 if quick else None)
    rows += carmen_figures("freiburg079", CARMEN_FREIBURG_079, max_frames=600 if quick else None)
    return rows


if __name__ == "__main__":
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    logging.basicConfig(level=logging.WARNING)
    for r in run():
        v = r["value"]
        print(f"{r['bench']:22s} {r['figure']:48s} {v if isinstance(v, str) else f'{v:.6g}':>12} {r['unit']}")
