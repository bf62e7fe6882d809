"""SLAM against its own EKF and the wheels on stored family point logs, per config variant
(issue 16: "SLAM never worse than the EKF it starts from"; docs/tuning.md "Branch slamfam").

Each scene runs the whole back-end in process on its stored point log (front-end on the stored
points, EKF, keyframes, graph, map; no kiss-icp peer, no outputs), once per variant, and prints
the ATE (m, SE(2)-aligned, evo through radarslam.eval) of the wheels, the EKF and SLAM per
variant, then per variant: median, worst and mean SLAM ATE, the scenes where SLAM is worse than
the EKF, the scenes where it is at least 5x below the wheels (of those with wheels) and the CPU
seconds of the runs. Only train seeds (< 1000) are accepted.

``python bench/slam_vs_ekf_families.py [--logs DIR] [--frames N] SCENES VARIANT...``: SCENES
comma-separated ``NAME_SEED`` (``t_junction_1``; the log is ``DIR/family_NAME_SEED_N``, DIR by
default the point cache ``bench/bench_families.py`` made for this code), each
VARIANT ``key=value[;key=value...]`` as ``radarslam run --set`` takes them ("" for the default
config), e.g. ``"" "graph.odometry_translation_cov_scale=1"``.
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

METHODS = ("odometry", "ekf", "slam")


def run_scene(source: Path, sets: list[str]) -> dict[str, float]:
    """ATE rmse (m) of each method on one log with these ``--set`` overrides, and the CPU s."""
    log_obj = open_log(str(source), with_cubes=False)
    overrides = {"kiss_icp_peer": False, "output_worker": False, **_parse_set(sets)}
    cfg = for_sensor(load_config(None, overrides), log_obj.sensor)
    c0 = time.process_time()
    res = SlamPipeline(cfg).run(log_obj, progress=False)
    out = {m: ate(*associate(log_obj.ground_truth, getattr(res, m)))["rmse"] for m in METHODS if getattr(res, m)}
    out.update(loops=len(res.loops), keyframes=len(res.keyframes), cpu_s=time.process_time() - c0)
    return out


def summary(rows: dict[str, list[dict]], i: int) -> str:
    """One variant's figures over the scenes (the EKF and wheels of the first variant)."""
    slam = np.array([r[i]["slam"] for r in rows.values()])
    ekf = np.array([r[0]["ekf"] for r in rows.values()])
    wheel = np.array([r[0].get("odometry", np.nan) for r in rows.values()])
    cpu = sum(r[i]["cpu_s"] for r in rows.values())
    return (
        f"SLAM ATE median {np.median(slam):.4f} worst {slam.max():.4f} mean {slam.mean():.4f} m; "
        f"worse than EKF {(slam > ekf).sum()} of {len(slam)}; {WHEEL_RATIO:g}x below wheels "
        f"{(slam * WHEEL_RATIO <= wheel).sum()} of {np.isfinite(wheel).sum()}; CPU {cpu:.0f} s"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes")
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--logs", type=Path, default=None, help="default: bench_families' point cache of this code")
    ap.add_argument("--frames", type=int, default=800)
    a = ap.parse_args()
    logs = a.logs if a.logs is not None else POINTS_CACHE / points_code_hash()
    variants = [v.split(";") if v else [] for v in a.variants]
    rows: dict[str, list[dict]] = {}
    for scene in a.scenes.split(","):
        if int(scene.rsplit("_", 1)[1]) >= TRAIN_SEED_LIMIT:
            raise SystemExit(f"{scene}: seeds >= {TRAIN_SEED_LIMIT} are for reporting, not for this bench")
        source = logs / f"family_{scene}_{a.frames}"
        rows[scene] = [run_scene(source, sets) for sets in variants]
        r0 = rows[scene][0]
        cells = " ".join(f"{r['slam']:.3f}" for r in rows[scene])
        print(f"{scene:16s} wheels {r0.get('odometry', np.nan):.3f} EKF {r0['ekf']:.3f} | SLAM {cells}", flush=True)
    for i, v in enumerate(a.variants):
        print(f"[{i}] {v or 'default'}: {summary(rows, i)}")


if __name__ == "__main__":
    main()
