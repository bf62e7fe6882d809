"""Evaluation cost: our full trajectory evaluation against evo's own main_ape/main_rpe on the same
pair, and batch evaluation locally (1 vs 2 worker processes) and on a Dask LocalCluster.

Ratios measured in the same run: they mean something on another machine.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _pair(n: int):
    from radarslam.types import Trajectory2D

    rng = np.random.default_rng(0)
    t = 0.05 * np.arange(n)
    yaw = np.cumsum(rng.normal(0, 0.01, n))
    x, y = np.cumsum(0.02 * np.cos(yaw)), np.cumsum(0.02 * np.sin(yaw))
    gt = Trajectory2D(t, x, y, yaw)
    est = Trajectory2D(
        t.copy(), 1.02 * x + rng.normal(0, 0.02, n), y + rng.normal(0, 0.02, n), yaw + 0.001 * np.arange(n) / n
    )
    return gt, est


def _timed(fn, repeat: int = 1) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(quick: bool = False) -> list[dict]:
    from evo.core import metrics, sync
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    from radarslam.eval import batch
    from radarslam.eval import trajectory as et

    B = "eval"
    n = 1500 if quick else 6000
    gt, est = _pair(n)
    ref_e, est_e = et.to_evo(gt), et.to_evo(est)

    def evo_calls():
        r, e = sync.associate_trajectories(ref_e, est_e, max_diff=0.01)
        ape(r, e, metrics.PoseRelation.translation_part, align=True)
        for d in (1.0, 5.0, 10.0):
            rpe(
                r,
                e,
                metrics.PoseRelation.translation_part,
                delta=d,
                delta_unit=metrics.Unit.meters,
                all_pairs=True,
                pairs_from_reference=True,
            )

    ours_s = _timed(lambda: et.evaluate_trajectory(gt, est), 2)
    evo_s = _timed(evo_calls, 2)
    rows = [
        {"bench": B, "figure": "poses in the trajectory pair", "value": n, "unit": "poses"},
        {
            "bench": B,
            "figure": "full evaluate_trajectory (3 ATE, 2x5 RPE, drift, final) / evo ATE + 3 RPE(m)",
            "value": ours_s / evo_s,
            "unit": "ratio",
        },
        {"bench": B, "figure": "full evaluate_trajectory", "value": n / ours_s, "unit": "poses/s"},
    ]
    from test_eval_run import make_run

    with tempfile.TemporaryDirectory(prefix="radarslam-bench-eval-") as tmp:
        k = 4 if quick else 8
        items = [str(make_run(Path(tmp) / f"run{i}", seed=i, n=600)) for i in range(k)]
        one = _timed(lambda: batch.run_batch(items, Path(tmp) / "o1", workers=1, progress=False))
        two = _timed(lambda: batch.run_batch(items, Path(tmp) / "o2", workers=2, progress=False))
        from dask.distributed import Client, LocalCluster

        with (
            LocalCluster(
                n_workers=2,
                processes=True,
                threads_per_worker=1,
                protocol="tcp",
                host="127.0.0.1",
                dashboard_address=None,
            ) as cl,
            Client(cl) as c,
        ):
            dk = _timed(lambda: batch.run_batch(items, Path(tmp) / "o3", scheduler=c, progress=False))
    rows += [
        {
            "bench": B,
            "figure": f"batch of {k} run folders: 1 worker / 2 workers (speed-up)",
            "value": one / two,
            "unit": "ratio",
        },
        {
            "bench": B,
            "figure": f"batch of {k}: Dask LocalCluster (2 procs) / local 2 workers",
            "value": dk / two,
            "unit": "ratio",
        },
    ]
    return rows
