"""EKF against wheel odometry on family scenes (issue 16 item 4), with each bias against the truth.

Per scene: ATE (m) and heading RMSE (deg) after SE(2) alignment, RPE over 1 m (m), for wheel dead
reckoning and the EKF (evo through radarslam.eval), and the filter's final wheel scale, wheel
yaw-rate bias and gyro bias with their 1-sigma next to the scenario's truth.

Radar ego-velocity, two sources:

- ``--logs DIR``: point-scan logs made once with ``radarslam simulate family:NAME:SEED -o
  DIR/NAME_SEED --points --no-cubes --frames N`` (the DSP front-end's points); the ego-velocity
  is the front-end's estimator on them, the wheels as the hint, with the covariance of the cube
  path (``--ego frontend``) or of the batch on stored points (``--ego points``:
  ``backend.scans.PointScans``, the estimator without the angle sigma, floored at 2 cm/s);
- otherwise ``family:NAME:SEED`` sources simulated without cubes, and the true radar-frame
  velocity plus white noise (2.2 / 10.6 mm/s in v_x / v_y, the front-end's level), optionally an
  offset and a scale error of v_y (``--vy-bias-mps``, ``--vy-scale``: the front-end's systematic
  errors) and a scale error of v_x (``--vx-scale``, the front-end's speed reads -0.1..-0.45 % low).
  ``--seeds A:B`` runs every family at the train seeds A..B-1 this way (the radar does not reach
  the heading, so the heading figures of many seeds need no cubes).

Per scene, besides the figures: the information each calibration state took from the data,
``1 - sigma_post^2 / sigma_prior^2`` (``info``: scale, wheel bias, gyro bias, and with a gyro the
difference and mean of the two biases: co-timed samples observe the difference, nothing the mean),
the ATE of the wheels had their scale been exact (``wheel@true scale``: where the wheels' own scale
error offsets their heading drift the EKF's better speed loses ATE to them), and the wheels' final
heading error beyond their bias (``wheel heading - bias t``: their noise and the forward hold's
steps at turns, which can offset their bias drift). The wheels are dead-reckoned with the EKF's
``sample_lead_fraction`` (as the pipeline's ``odometry.tum``); ``wheel hold RPE`` is their RPE over
1 m with the forward hold (lead 0, main's baseline before branch rpe10). The summary gives the
median / p10 / worst (lowest) of the per-scene ratio wheel / EKF RPE over 1 m beside the ratio of
the medians, and the same against the forward-hold wheels; ``--json PATH`` writes the rows.

``python bench/bench_ekf_families.py [--logs DIR [--ego points] [--speed-modes long,both|fused]
[--speed-same-range-m M]] [--seeds A:B] [--frames N] [--set ekf.KEY=VALUE ...] [--json PATH] [SOURCES]``
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
from bench_ekf import radar_velocity_truth, wheel_hint
from bench_families import PARITY_ATE_M, PARITY_HEADING_DEG  # "no worse" as the family bench counts it

from radarslam.backend.ekf import EkfConfig, EkfRun, run_ekf
from radarslam.backend.odometry import integrate_wheel_odometry
from radarslam.datasets.families import FAMILIES, TRAIN_SEED_LIMIT
from radarslam.types import Frame, OdometrySamples, Trajectory2D

TRAIN = [f"family:{f}:{s}" for s in (1, 2) for f in FAMILIES]
NOISE_MPS = (0.0022, 0.0106)  # the front-end on family:office:1 / loop:1 points, sd per axis


def _metrics(gt: Trajectory2D, est: Trajectory2D) -> tuple[float, float, float]:
    from radarslam.eval.trajectory import ate, rpe, to_evo

    ref, e = to_evo(gt), to_evo(est)
    r = rpe(ref, e, 1.0, unit="m")
    return ate(ref, e)["rmse"], ate(ref, e, rotation=True)["rmse"], (r["rmse"] if r else math.nan)


def _truth_ego(sim, frames, seed: int, vy_bias_mps: float = 0.0, vy_scale: float = 0.0, vx_scale: float = 0.0):
    rng = np.random.default_rng(seed)
    vr = radar_velocity_truth(sim, np.array([f.t for f in frames]))
    vr[:, 0] = (1.0 + vx_scale) * vr[:, 0]
    vr[:, 1] = (1.0 + vy_scale) * vr[:, 1] + vy_bias_mps
    vr = vr + rng.normal(0.0, 1.0, vr.shape) * np.array(NOISE_MPS)
    cov = np.diag(np.square(NOISE_MPS))
    return [(x, cov) for x in vr]


def _log_ego(log, frames, section):
    """The DSP front-end's ego-velocity on its stored points: its estimator and covariance as in
    ``DualModeFrontend.classify`` (without the point-scan path's 2 cm/s floor), v_x from the points
    of the section's ``speed_modes`` as ``backend.scans.FrontendScans`` gives it, the wheels as the hint."""
    from radarslam.backend.scans import PointScans, speed_from_modes, speed_points
    from radarslam.frontend import estimate_ego_velocity
    from radarslam.frontend.pipeline import ANGLE_SIGMA_RAD

    source = PointScans(section, log.radar_config)
    out = []
    for f in frames:
        hint = wheel_hint(f, log.radar_mount)
        pts = f.points[np.isfinite(f.points["radial_velocity"])]

        def fit(p, hint=hint):
            return estimate_ego_velocity(
                p, velocity_resolution_mps=source._v_res, angle_sigma_rad=ANGLE_SIGMA_RAD, hint=hint
            )

        res = fit(pts)
        ok = res.accepted and np.all(np.isfinite(res.velocity_mps))
        sel = speed_points(pts, section.speed_modes, source._speed_fov_deg, section.speed_same_range_m)
        out.append(speed_from_modes(pts, res.velocity_mps, res.cov, sel, fit) if ok else None)
    return out


def _points_ego(log, frames, section):
    """The ego-velocity the batch's point-scan path gives the EKF (``backend.scans.PointScans``:
    the estimator without the angle sigma, v_x from the section's speed points, its covariance
    floored at ``EGO_VELOCITY_SIGMA_FLOOR_MPS``), the wheels as the hint."""
    from radarslam.backend.scans import PointScans

    source = PointScans(section, log.radar_config)
    out = []
    for f in frames:
        hint = wheel_hint(f, log.radar_mount)
        source.set_hint(hint)
        scan = source(f)
        out.append(None if scan.ego_velocity is None else (scan.ego_velocity, scan.ego_velocity_cov))
    return out


def _log_dir(logs: Path, source: str) -> Path:
    """``LOGS/NAME_SEED`` for ``family:NAME:SEED``, ``LOGS/NAME`` for a built-in scene."""
    return logs / "_".join(source.split(":")[1:]) if ":" in source else logs / source


def _scenario(source: str):
    from radarslam.datasets.scenario import builtin_scenario, load_scenario_source

    return load_scenario_source(source if ":" in source or source.endswith(".yaml") else builtin_scenario(source))


def _truth_source(source: str) -> str:
    from radarslam.datasets.scenario import builtin_scenario

    return source if ":" in source or source.endswith(".yaml") else str(builtin_scenario(source))


def _vy_errors(source: str, frames, ego) -> tuple[float, float, float]:
    """The front-end's radar-frame velocity against the simulator's: mean v_y error (mm/s) while
    driving straight, the v_y scale error in turns (least squares of the error on the true v_y)
    and the v_x scale error, from the frames with an ego-velocity."""
    from radarslam.datasets import open_log

    sim = open_log(_truth_source(source), with_cubes=False)
    keep = [i for i, e in enumerate(ego) if e is not None]
    t = np.array([frames[i].t for i in keep])
    z = np.array([ego[i][0] for i in keep]).reshape(-1, 2)
    v, w = sim.motion.twist(t)
    u = radar_velocity_truth(sim, t)
    err = z - u
    straight = (np.abs(w) < 0.01) & (v > 0.1)
    turn = np.abs(w) > 0.1
    vy_off = 1e3 * float(np.mean(err[straight, 1])) if straight.any() else math.nan
    k = float(err[turn, 1] @ u[turn, 1] / (u[turn, 1] @ u[turn, 1])) if turn.any() else math.nan
    e = float(err[straight, 0] @ u[straight, 0] / (u[straight, 0] @ u[straight, 0])) if straight.any() else math.nan
    return vy_off, k, e


def _open(source: str, logs: Path | None, n: int | None):
    from radarslam.datasets import open_log

    if logs is not None:
        log = open_log(str(_log_dir(logs, source)))
    else:
        log = open_log(_truth_source(source), with_cubes=False)
    n = len(log) if n is None else min(n, len(log))
    if logs is not None:
        return log, list(itertools.islice(iter(log), n))
    # the EKF needs no scatterers: frames with the wheel and gyro samples only
    t = log.frame_times_s
    return log, [Frame(index=i, t=float(t[i]), odometry=log.odometry(i), imu=log.imu(i)) for i in range(n)]


def _information(stats: dict, cfg: EkfConfig, gyro: bool) -> dict[str, float]:
    """``1 - sigma_post^2 / sigma_prior^2`` of each calibration state (0: nothing learnt, the
    state kept its prior; 1: fully observed); with a gyro also of the biases' difference and mean."""
    radar_var = cfg.radar_scale_sigma**2 if stats["radar_accepted"] else 0.0
    priors = {
        "scale": (stats["scale_sigma"], math.sqrt(cfg.init_scale_sigma**2 + radar_var)),
        "bias": (stats["yaw_rate_bias_sigma_degps"], cfg.init_yaw_rate_bias_sigma_degps),
    }
    if gyro:
        sw, sg = cfg.init_yaw_rate_bias_sigma_degps, cfg.init_gyro_bias_sigma_degps
        priors["gyro"] = (stats["gyro_bias_sigma_degps"], sg)
        priors["diff"] = (stats["bias_difference_sigma_degps"], math.hypot(sw, sg))
        priors["mean"] = (stats["bias_mean_sigma_degps"], 0.5 * math.hypot(sw, sg))
    return {k: 1.0 - (post / prior) ** 2 for k, (post, prior) in priors.items()}


def _wheel_diagnostics(
    samples: OdometrySamples, start, gt: Trajectory2D, noise, lead=(0.0, np.inf)
) -> tuple[float, float]:
    """The wheels' ATE had their scale been exact, and their final heading error beyond their
    bias drift (deg): the two pieces of luck that can put the wheels ahead of a better filter."""
    exact = OdometrySamples(samples.t, samples.v_mps / (1.0 + noise.scale_error), samples.w_radps)
    ate_exact = _metrics(gt, integrate_wheel_odometry(exact, start, gt.t, *lead))[0]
    wheel = integrate_wheel_odometry(samples, start, gt.t, *lead)
    final = math.degrees(math.remainder(wheel.yaw[-1] - gt.yaw[-1], 2.0 * math.pi))
    return ate_exact, final - noise.yaw_rate_bias * (gt.t[-1] - gt.t[0])


def scene_row(
    source: str,
    cfg: EkfConfig,
    logs: Path | None,
    n: int | None,
    vy=(0.0, 0.0, 0.0),
    ego_path: str = "frontend",
    section=None,
) -> dict:
    from radarslam.backend.config import FrontendSection

    sc = _scenario(source)
    seed = sc.seed
    log, frames = _open(source, logs, n)
    if logs is None:
        ego = _truth_ego(log, frames, int(seed), *vy)
    else:
        section = FrontendSection() if section is None else section
        ego = _points_ego(log, frames, section) if ego_path == "points" else _log_ego(log, frames, section)
    gt_all = log.ground_truth
    t = np.array([f.t for f in frames])
    gt = Trajectory2D(t, *gt_all.poses_at(t).T)
    start = (gt.x[0], gt.y[0], gt.yaw[0])
    hist = EkfRun(trajectory=gt, covariances=np.zeros(0), stats={})
    ekf_traj, _, stats = run_ekf(frames, ego, cfg, tuple(log.radar_mount), start, history=hist)
    odo = [f.odometry for f in frames if f.odometry is not None and len(f.odometry)]
    wheel = wheel_hold = None  # a scene without wheels has no wheel row
    noise = sc.odometry_noise
    luck = (math.nan, math.nan)
    if odo:
        allo = OdometrySamples(*(np.concatenate([getattr(o, k) for o in odo]) for k in ("t", "v_mps", "w_radps")))
        lead = (cfg.sample_lead_fraction, cfg.hold_timeout_s)  # as the pipeline's odometry.tum
        wheel = integrate_wheel_odometry(allo, start, t, *lead)
        wheel_hold = integrate_wheel_odometry(allo, start, t)
        luck = _wheel_diagnostics(allo, start, gt, noise, lead)
    return {
        "scene": source,
        "frames": len(frames),
        "gyro": sc.imu is not None,
        "wheel": _metrics(gt, wheel) if wheel is not None else (math.nan,) * 3,
        "wheel_hold": _metrics(gt, wheel_hold) if wheel_hold is not None else (math.nan,) * 3,
        "ekf": _metrics(gt, ekf_traj),
        "scale": (
            stats.get("scale", hist.scale[-1]),
            stats.get("scale_sigma", hist.scale_sigma[-1]),
            noise.scale_error,
        ),
        "bias": (
            stats.get("yaw_rate_bias_degps", math.degrees(hist.yaw_rate_bias_radps[-1])),
            stats.get("yaw_rate_bias_sigma_degps", math.degrees(hist.yaw_rate_bias_sigma_radps[-1])),
            noise.yaw_rate_bias,
        ),
        "gbias": (
            stats.get("gyro_bias_degps", math.nan),
            stats.get("gyro_bias_sigma_degps", math.nan),
            sc.imu.yaw_rate_bias if sc.imu is not None else math.nan,
        ),
        "diff": (
            stats["bias_difference_degps"],
            stats["bias_difference_sigma_degps"],
            noise.yaw_rate_bias - sc.imu.yaw_rate_bias if sc.imu is not None else math.nan,
        ),
        "info": _information(stats, cfg, sc.imu is not None),
        "luck": luck,
        "radar": (stats["radar_accepted"], stats["radar_rejected"]),
        "vy": _vy_errors(source, frames, ego),
    }


def _worse(r: dict, ate_tol_m: float = 0.0, heading_tol_deg: float = 0.0) -> tuple[bool, bool]:
    """(EKF ATE above the wheels', EKF heading RMSE above the wheels') beyond the tolerances
    (both False without wheels)."""
    w, e = r["wheel"], r["ekf"]
    return bool(e[0] > w[0] + ate_tol_m), bool(e[1] > w[1] + heading_tol_deg)


def _fmt(r: dict) -> str:
    w, e = r["wheel"], r["ekf"]
    strict, par = _worse(r), _worse(r, PARITY_ATE_M, PARITY_HEADING_DEG)
    flag = "".join(f"  WORSE {k}{'' if p else ' (tie)'}" for k, s, p in zip(("ATE", "heading"), strict, par) if s)
    info = " ".join(f"{k} {v:.2f}" for k, v in r["info"].items())
    gyro = (
        f"gyro {r['gbias'][0]:+.3f}+-{r['gbias'][1]:.3f} ({r['gbias'][2]:+.3f}) "
        f"diff {r['diff'][0]:+.3f}+-{r['diff'][1]:.3f} ({r['diff'][2]:+.3f}) "
        if r["gyro"]
        else ""
    )
    return (
        f"{r['scene']:24s} {r['frames']:5d} {'g' if r['gyro'] else '-'} | "
        f"wheel {w[0]:.3f} m {w[1]:5.2f} deg {w[2]:.4f} | "
        f"ekf {e[0]:.3f} m {e[1]:5.2f} deg {e[2]:.4f} x{w[2] / e[2]:4.1f} | "
        f"wheel hold RPE {r['wheel_hold'][2]:.4f} | "
        f"scale {r['scale'][0]:+.4f}+-{r['scale'][1]:.4f} ({r['scale'][2]:+.4f}) "
        f"bias {r['bias'][0]:+.3f}+-{r['bias'][1]:.3f} ({r['bias'][2]:+.3f}) {gyro}"
        f"info {info} | wheel@true scale {r['luck'][0]:.3f} m, wheel heading - bias t {r['luck'][1]:+.2f} deg | "
        f"radar {r['radar'][0]}/{r['radar'][1]} | v_y off {r['vy'][0]:+.2f} mm/s turn {100 * r['vy'][1]:+.1f} % "
        f"v_x {100 * r['vy'][2]:+.2f} %{flag}"
    )


def _summary(rows: list[dict]) -> str:
    wheeled = [r for r in rows if math.isfinite(r["wheel"][0])]
    if not wheeled:
        return f"scenes {len(rows)}, none with wheels"
    ratio = np.median([r["wheel"][2] for r in wheeled]) / np.median([r["ekf"][2] for r in wheeled])
    per_scene = np.array([r["wheel"][2] / r["ekf"][2] for r in wheeled])
    hold = np.array([r["wheel_hold"][2] / r["ekf"][2] for r in wheeled])
    strict = [_worse(r) for r in wheeled]
    par = [_worse(r, PARITY_ATE_M, PARITY_HEADING_DEG) for r in wheeled]
    # the front-end's speed scale error over the scenes: what ekf.radar_scale_mean is set to
    v_x = [r["vy"][2] for r in rows if math.isfinite(r["vy"][2])]
    return (
        f"scenes {len(rows)} ({len(wheeled)} with wheels, {sum(r['gyro'] for r in wheeled)} of them with a gyro): "
        f"EKF no worse than wheels (ATE and heading) on {sum(not any(w) for w in strict)}, "
        f"to {1e3 * PARITY_ATE_M:.0f} mm / {PARITY_HEADING_DEG} deg on {sum(not any(w) for w in par)}; "
        f"worse ATE {sum(w[0] for w in strict)} ({sum(w[0] for w in par)} beyond the tolerance), "
        f"worse heading {sum(w[1] for w in strict)} ({sum(w[1] for w in par)}); "
        f"median RPE 1 m wheel/EKF {ratio:.2f}x; per scene wheel/EKF median {np.median(per_scene):.2f}x, "
        f"p10 {np.percentile(per_scene, 10):.2f}x, worst {per_scene.min():.2f}x, below 3x on "
        f"{int(np.sum(per_scene < 3.0))}; against the forward-hold wheels median {np.median(hold):.2f}x, "
        f"worst {hold.min():.2f}x; EKF RPE median {1e3 * np.median([r['ekf'][2] for r in wheeled]):.2f} mm; "
        f"front-end v_x scale error mean "
        f"{100 * np.mean(v_x):+.3f} % (sd {100 * np.std(v_x):.3f} %)"
    )


def _seed_sources(spec: str) -> list[str]:
    """``A:B``: every family at the train seeds A..B-1 (the test seeds, from 1000 up, are refused)."""
    lo, hi = (int(v) for v in spec.split(":"))
    if hi > TRAIN_SEED_LIMIT:
        raise SystemExit(
            f"bench_ekf_families.py: --seeds reaches the test seeds (>= {TRAIN_SEED_LIMIT}); "
            f"tune on seeds < {TRAIN_SEED_LIMIT} only"
        )
    return [f"family:{f}:{s}" for s in range(lo, hi) for f in FAMILIES]


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("sources", nargs="*", default=TRAIN)
    ap.add_argument("--logs", type=Path)
    ap.add_argument("--frames", type=int)
    ap.add_argument(
        "--ego",
        choices=("frontend", "points"),
        default="frontend",
        help="with --logs: the cube path's ego-velocity covariance (frontend) or the batch's point-scan path (points)",
    )
    ap.add_argument(
        "--speed-modes",
        help="with --logs: comma-separated point modes whose fit gives v_x (frontend.speed_modes; "
        "'fused': the whole scan's); default: the config's",
    )
    ap.add_argument("--speed-same-range-m", type=float, help="with --logs: frontend.speed_same_range_m")
    ap.add_argument("--vy-bias-mps", type=float, default=0.0, help="truth inputs: radar v_y offset")
    ap.add_argument("--vy-scale", type=float, default=0.0, help="truth inputs: radar v_y scale error")
    ap.add_argument("--vx-scale", type=float, default=0.0, help="truth inputs: radar v_x scale error")
    ap.add_argument("--seeds", help="A:B, truth inputs: every family at the train seeds A..B-1 (instead of SOURCES)")
    ap.add_argument("--set", action="append", default=[], help="ekf.KEY=VALUE (EkfConfig field)")
    ap.add_argument("--json", type=Path, help="write the rows to this file")
    a = ap.parse_args(argv)
    import yaml

    upd = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        upd[k.removeprefix("ekf.")] = yaml.safe_load(v)
    cfg = EkfConfig(**upd)
    from radarslam.backend.config import FrontendSection

    fe_upd = {}
    if a.speed_modes is not None:
        fe_upd["speed_modes"] = [] if a.speed_modes == "fused" else a.speed_modes.split(",")
    if a.speed_same_range_m is not None:
        fe_upd["speed_same_range_m"] = a.speed_same_range_m
    section = FrontendSection(**fe_upd)
    rows = []
    for s in _seed_sources(a.seeds) if a.seeds else a.sources:
        if a.logs is not None and not (_log_dir(a.logs, s) / "manifest.json").exists():
            continue
        r = scene_row(s, cfg, a.logs, a.frames, (a.vy_bias_mps, a.vy_scale, a.vx_scale), a.ego, section)
        rows.append(r)
        print(_fmt(r), flush=True)
    if rows:
        print(_summary(rows))
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    if a.json is not None:
        a.json.write_text(json.dumps(rows, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
