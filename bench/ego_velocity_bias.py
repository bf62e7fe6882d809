"""The DSP front-end's radar ego-velocity against the simulator's, per mode (issues 16 and 17).

Per frame of a simulated log (cubes): the estimator on the long mode's points alone, on the
short mode's alone, the fused scan as ``DualModeFrontend.process`` gives it (the wheels as
the hint) and the speed the back-end gives the EKF (``speed``: v_x from the default
``frontend.speed_modes`` points, ``backend.scans.speed_from_modes``), against the true
radar-frame velocity (``geometry.radar_velocity`` of the scenario's twist). Printed over the
frames driving straight (|w| < 0.01 rad/s, v > 0.1 m/s): the mean relative v_x error with its
standard error, and the mean v_y error.

``python bench/ego_velocity_bias.py SOURCE [--frames N] [--stride S] [--frontend JSON]``, e.g.
``family:corridor:3 --frames 300 --stride 2`` (tuning seeds < 1000 only).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from bench_ekf import wheel_hint

from radarslam.backend.config import FrontendSection
from radarslam.backend.scans import speed_from_modes, speed_points
from radarslam.datasets import open_log
from radarslam.frontend import DualModeFrontend, FrontendConfig, estimate_ego_velocity
from radarslam.frontend.pipeline import ANGLE_SIGMA_RAD
from radarslam.geometry import radar_velocity

SOURCES = ("long", "short", "fused", "speed")


def frame_errors(log, fe: DualModeFrontend, i: int, section: FrontendSection) -> tuple[bool, dict[str, np.ndarray]]:
    """(straight, {source: (v_x relative error, v_y error m/s) or NaN}) of frame ``i``."""
    f = log.frame(i)
    v, w = log.motion.twist(np.array([f.t]))
    truth = radar_velocity((float(v[0]), 0.0), float(w[0]), log.radar_mount)
    hint = wheel_hint(f, log.radar_mount)
    est = {}
    for m in ("long", "short"):
        r = estimate_ego_velocity(
            fe.modes[m].products(f.cubes[m]).points,
            velocity_resolution_mps=fe._vres(),
            angle_sigma_rad=ANGLE_SIGMA_RAD,
            hint=hint,
            config=fe.config.ego_velocity,
        )
        est[m] = r.velocity_mps[:2] if r.accepted else None
    fe.movers.reset()  # frames are strided: no temporal cue
    scan = fe.process(f.cubes, hint)
    est["fused"] = scan.ego_velocity
    est["speed"] = None
    if scan.ego_velocity is not None:  # what the back-end gives the EKF (backend.scans.FrontendScans)

        def fit(p):
            return estimate_ego_velocity(
                p,
                velocity_resolution_mps=fe._vres(),
                angle_sigma_rad=ANGLE_SIGMA_RAD,
                hint=hint,
                config=fe.config.ego_velocity,
            )

        sel = speed_points(scan.points, section.speed_modes, log.radar_config.long.fov_deg, section.speed_same_range_m)
        est["speed"] = speed_from_modes(scan.points, scan.ego_velocity, scan.ego_velocity_cov, sel, fit)[0]
    out = {
        k: np.full(2, np.nan) if e is None else np.array([e[0] / truth[0] - 1.0, e[1] - truth[1]])
        for k, e in est.items()
    }
    return bool(abs(w[0]) < 0.01 and v[0] > 0.1), out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--frontend", default="{}", help="front-end overrides, JSON")
    a = ap.parse_args(argv)
    log = open_log(a.source)
    fe = DualModeFrontend(log.radar_config, FrontendConfig.from_dict(json.loads(a.frontend)))
    rows = {k: [] for k in SOURCES}
    for i in range(0, min(a.frames * a.stride, len(log)), a.stride):
        straight, err = frame_errors(log, fe, i, FrontendSection())
        if straight:
            for k in SOURCES:
                rows[k].append(err[k])
    for k in SOURCES:
        e = np.array(rows[k]).reshape(-1, 2)
        e = e[np.isfinite(e[:, 0])]
        if not len(e):
            print(f"{a.source} {k}: no straight frame with an ego-velocity")
            continue
        se = e[:, 0].std(ddof=1) / np.sqrt(len(e)) if len(e) > 1 else float("nan")
        print(
            f"{a.source} {k}: {len(e)} straight frames, v_x {100 * e[:, 0].mean():+.3f} % "
            f"(se {100 * se:.3f} %), v_y {1e3 * e[:, 1].mean():+.2f} mm/s"
        )
    return 0


if __name__ == "__main__":
    from radarslam.environment import versions_line

    rc = main(sys.argv[1:])
    print(f"environment: {versions_line()}")
    sys.exit(rc)
