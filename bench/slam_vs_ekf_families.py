"""SLAM against its own EKF and the wheels on stored family point logs, per config variant
(issue 16: "SLAM never worse than the EKF it starts from"; docs/tuning.md "Branch slamfam").

Each scene runs the whole back-end in process on its stored point log (front-end on the stored
points, EKF, keyframes, graph, map; no kiss-icp peer, no outputs), once per variant, and prints
the ATE (m, SE(2)-aligned, evo through radarslam.eval) of the wheels, the EKF and SLAM per
variant, then per variant: median, worst and mean SLAM ATE, the scenes where SLAM is worse than
the EKF, the scenes where it is at least 5x below the wheels (of those with wheels) and the CPU
seconds of the runs; and the registration factors (as they entered the graph) against the
true relative poses: z^2 (error^2 / claimed variance, 1 when the covariance is honest) along /
across the true heading and in yaw, along / across the factor's own weakest translation
direction, and the mean signed along error (mm: a bias shows as one sign). Only train seeds
(< 1000) are accepted.

``python bench/slam_vs_ekf_families.py [--logs DIR] [--frames N] SCENES VARIANT...``: SCENES
comma-separated ``NAME_SEED`` (``t_junction_1``; the log is ``DIR/family_NAME_SEED_N``, DIR by
default the point cache ``bench/bench_families.py`` made for this code), each
VARIANT ``key=value[;key=value...]`` as ``radarslam run --set`` takes them ("" for the default
config), e.g. ``"" "graph.odometry_translation_cov_scale=1"``.

``--oracle-seeds 0,1,2,3,4``: each scene instead simulated live through the oracle front-end
(the simulator's scatterers with range and azimuth noise, no DSP, without the 30-point cap) once
per ``frontend.oracle.seed``, at most ``--frames`` frames; a seed draws the same noise in every
variant, so the variants' along errors are compared pair by pair (docs/tuning.md "Branch reg11").
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_families import POINTS_CACHE, WHEEL_RATIO, points_code_hash

from radarslam.backend.config import for_sensor, load_config
from radarslam.backend.pipeline import SlamPipeline
from radarslam.cli.run import _parse_set
from radarslam.datasets import open_log
from radarslam.datasets.families import TRAIN_SEED_LIMIT
from radarslam.eval.trajectory import associate, ate
from radarslam.geometry import between, wrap_angle

METHODS = ("odometry", "ekf", "slam")


#: the oracle front-end of ``--oracle-seeds``: the simulator's scatterers without the 30-point
#: cap a mode and frame (the cap's strongest points, the nearest, made the scans' wall stretch
#: move with the robot: docs/tuning.md "Lead, session 13")
ORACLE_SETS = ["frontend.source=oracle", "frontend.oracle.max_points_per_mode=300"]


def run_scene(source: Path | str, sets: list[str], max_frames: int | None = None) -> dict[str, float]:
    """ATE rmse (m) of each method on one log with these ``--set`` overrides, and the CPU s."""
    log_obj = open_log(str(source), with_cubes=False)
    overrides = {"kiss_icp_peer": False, "output_worker": False, **_parse_set(sets)}
    cfg = for_sensor(load_config(None, overrides), log_obj.sensor)
    c0 = time.process_time()
    res = SlamPipeline(cfg).run(log_obj, progress=False, max_frames=max_frames)
    out = {m: ate(*associate(log_obj.ground_truth, getattr(res, m)))["rmse"] for m in METHODS if getattr(res, m)}
    out.update(loops=len(res.loops), keyframes=len(res.keyframes), cpu_s=time.process_time() - c0)
    truth = log_obj.ground_truth.poses_at(np.array([kf.t for kf in res.keyframes]))
    out["factors"] = factor_errors(res.outcomes, truth)
    return out


def factor_errors(outcomes, truth: np.ndarray) -> np.ndarray:
    """(F, 8) per registration factor: z along, z across, z yaw (the error in the true pose of
    the keyframe in its anchor, over the claimed sigma, x along the keyframe's heading), z along
    the factor's weakest and strongest translation eigen-direction, the along error (m), the
    weakest sigma over the strongest, and the true distance the factor spans (m)."""
    rows = []
    for o in outcomes:
        if o.factor_delta is None:
            continue
        true_delta = between(truth[o.anchor], truth[o.index])
        e = between(true_delta, o.factor_delta)
        e[2] = wrap_angle(e[2])
        C = np.asarray(o.factor_cov)
        w, V = np.linalg.eigh(C[:2, :2])  # ascending: column 1 is the weakest direction
        z = e / np.sqrt(np.diag(C))
        rows.append(
            [
                *z,
                (V[:, 1] @ e[:2]) / np.sqrt(w[1]),
                (V[:, 0] @ e[:2]) / np.sqrt(w[0]),
                e[0],
                np.sqrt(w[1] / w[0]),
                np.hypot(true_delta[0], true_delta[1]),
            ]
        )
    return np.array(rows).reshape(-1, 8)


def along_per_metre(f: np.ndarray) -> float:
    """The factors' along error per metre they span (mm/m; a chain's scale error, comparable
    across anchor spans and keyframe spacings, where the error a factor is not)."""
    return 1000 * f[:, 5].sum() / max(f[:, 7].sum(), 1e-9)


def factor_line(f: np.ndarray) -> str:
    """z^2 along / across / yaw, weak / strong, and the mean along error of factors ``f``."""
    if not len(f):
        return "no factors"
    z2 = (f[:, :5] ** 2).mean(axis=0)
    return (
        f"{len(f)} factors, z^2 along {z2[0]:.2f} across {z2[1]:.2f} yaw {z2[2]:.2f} | weak {z2[3]:.2f} "
        f"strong {z2[4]:.2f} | along error mean {1000 * f[:, 5].mean():+.1f} mm, "
        f"{100 * (f[:, 5] < 0).mean():.0f} % negative, {along_per_metre(f):+.2f} mm per m of span"
    )


def summary(rows: dict[str, list[dict]], i: int) -> str:
    """One variant's figures over the scenes (the EKF and wheels of the first variant)."""
    slam = np.array([r[i]["slam"] for r in rows.values()])
    ekf = np.array([r[0]["ekf"] for r in rows.values()])
    wheel = np.array([r[0].get("odometry", np.nan) for r in rows.values()])
    cpu = sum(r[i]["cpu_s"] for r in rows.values())
    factors = np.vstack([r[i]["factors"] for r in rows.values()])
    return (
        f"SLAM ATE median {np.median(slam):.4f} worst {slam.max():.4f} mean {slam.mean():.4f} m; "
        f"worse than EKF {(slam > ekf).sum()} of {len(slam)}; {WHEEL_RATIO:g}x below wheels "
        f"{(slam * WHEEL_RATIO <= wheel).sum()} of {np.isfinite(wheel).sum()}; CPU {cpu:.0f} s\n"
        f"    {factor_line(factors)}"
    )


def paired_along(rows: dict[str, list[dict]], i: int) -> str:
    """Variant i's along error per metre (mm/m) over the runs (scene and oracle seed): mean,
    its standard error and the spread between runs, and its paired difference to variant 0
    (the same scene and noise draws)."""
    x = np.array([along_per_metre(r[i]["factors"]) for r in rows.values()])
    se = x.std(ddof=1) / np.sqrt(len(x))
    line = f"along {x.mean():+.2f} +- {se:.2f} mm/m (runs' std {x.std(ddof=1):.2f}, n {len(x)})"
    if i:
        d = x - np.array([along_per_metre(r[0]["factors"]) for r in rows.values()])
        line += f"; minus [0]: {d.mean():+.2f} +- {d.std(ddof=1) / np.sqrt(len(d)):.2f} mm/m"
    return line


def scene_runs(scene: str, a: argparse.Namespace, logs: Path) -> list[tuple[str, Path | str, list[str], int | None]]:
    """(row name, source, extra sets, frame limit) of each run of one scene: its stored point
    log, or with ``--oracle-seeds`` the scene live through the uncapped oracle once per seed."""
    if not a.oracle_seeds:
        return [(scene, logs / f"family_{scene}_{a.frames}", [], None)]
    name, seed = scene.rsplit("_", 1)
    return [
        (f"{scene}/o{s}", f"family:{name}:{seed}", [*ORACLE_SETS, f"frontend.oracle.seed={s}"], a.frames)
        for s in map(int, a.oracle_seeds.split(","))
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes")
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--logs", type=Path, default=None, help="default: bench_families' point cache of this code")
    ap.add_argument("--frames", type=int, default=800)
    ap.add_argument("--factors", action="store_true", help="each scene's factor z^2 too")
    ap.add_argument(
        "--oracle-seeds",
        default="",
        help="comma-separated: each scene simulated live through the uncapped oracle front-end "
        "(no DSP) once per frontend.oracle.seed, instead of its stored point log",
    )
    a = ap.parse_args()
    logs = a.logs if a.logs is not None else POINTS_CACHE / points_code_hash()
    variants = [v.split(";") if v else [] for v in a.variants]
    rows: dict[str, list[dict]] = {}
    for scene in a.scenes.split(","):
        if int(scene.rsplit("_", 1)[1]) >= TRAIN_SEED_LIMIT:
            raise SystemExit(f"{scene}: seeds >= {TRAIN_SEED_LIMIT} are for reporting, not for this bench")
        for row, source, extra, limit in scene_runs(scene, a, logs):
            rows[row] = [run_scene(source, [*extra, *sets], limit) for sets in variants]
            r0 = rows[row][0]
            cells = " ".join(f"{r['slam']:.3f} ({r['loops']} loops)" for r in rows[row])
            print(f"{row:16s} wheels {r0.get('odometry', np.nan):.3f} EKF {r0['ekf']:.3f} | SLAM {cells}", flush=True)
            if a.factors:
                for i, r in enumerate(rows[row]):
                    print(f"    [{i}] {factor_line(r['factors'])}", flush=True)
    for i, v in enumerate(a.variants):
        print(f"[{i}] {v or 'default'}: {summary(rows, i)}")
        if len(rows) > 1:
            print(f"    {paired_along(rows, i)}")
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")


if __name__ == "__main__":
    main()
