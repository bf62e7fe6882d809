"""Graph benchmarks: real pose graphs to gtsam's reference errors, and how the keyframe graph's
cost grows with log length.

1. ``intel`` and ``manhattan`` (../shared/data/real/posegraphs/): g2o import through the
   project's parser, gtsam LM from composed odometry, final error against the data README's
   reference (six digits), and the ``auto`` robust start.
2. Growth: the factor stream of one run of the loop scenario (oracle scans; odometry,
   registration and loop-closure factors as the pipeline made them) replayed 1x, 4x and 16x
   (laps chained, each lap closed to the previous one at every tenth keyframe) through the
   pipeline's own :class:`KeyframeGraph` (iSAM2 per keyframe, final batch). Reported: seconds
   per keyframe at each length and the growth exponent log(t16 / t1) / log(16) (1 = linear,
   2 = quadratic).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real" / "posegraphs"
REFERENCE = {"intel": 22.502117, "manhattan": 1774.520535}


def _row(figure: str, value, unit: str = "") -> dict:
    return {"bench": "graph", "figure": figure, "value": value, "unit": unit}


def real_graph_rows() -> list[dict]:
    from radarslam.backend.g2o import read_g2o
    from radarslam.backend.graph import optimize_g2o

    rows = []
    for name, ref in REFERENCE.items():
        p = REAL / f"{name}.g2o"
        if not p.exists():
            rows.append(_row(f"{name}: data", f"absent ({p})"))
            continue
        g = read_g2o(p)
        t0 = time.perf_counter()
        odo = optimize_g2o(g, init="odometry")
        t_odo = time.perf_counter() - t0
        t0 = time.perf_counter()
        auto = optimize_g2o(g, init="auto")
        t_auto = time.perf_counter() - t0
        rows += [
            _row(f"{name}: final error from composed odometry", f"{odo.final_error:.6f}", "(reference %.6f)" % ref),
            _row(f"{name}: matches reference to 6 digits", f"{odo.final_error:.6f}" == f"{ref:.6f}"),
            _row(f"{name}: final error, auto start ({auto.init})", f"{auto.final_error:.6f}"),
            _row(f"{name}: auto / odometry-only time", t_auto / t_odo, "x"),
        ]
    return rows


def _factor_stream(quick: bool):
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.datasets import open_log

    log = open_log(REPO / "scenarios" / "loop.yaml", with_cubes=False)
    cfg = load_config(overrides={"frontend": {"source": "oracle"}, "kiss_icp_peer": False})
    res = SlamPipeline(cfg).run(log, progress=False, max_frames=800 if quick else None)
    return res, cfg


def replay(res, cfg, reps: int, lap_closures: bool = True) -> dict[str, float]:
    """Feed ``reps`` chained copies of the run's factor stream to a fresh KeyframeGraph
    (``lap_closures``: each lap also closed to the previous one every tenth keyframe)."""
    from radarslam.backend.graph import KeyframeGraph
    from radarslam.backend.keyframes import compose

    K = len(res.keyframe_poses)
    by_j: dict[int, list] = {}
    for e in res.graph.edges:
        by_j.setdefault(e.j if e.kind != "loop" else max(e.i, e.j), []).append(e)
    first_odo = next(e for e in res.graph.edges if e.kind == "odometry")
    g = KeyframeGraph(cfg.graph)
    guess = res.keyframe_poses[0].copy()
    t_inc = 0.0
    n = 0
    for r in range(reps):
        for k in range(K):
            gid = r * K + k
            t0 = time.perf_counter()
            if gid == 0:
                g.add_pose(0, guess, prior_sigmas=np.asarray(cfg.graph.prior_sigmas))
            else:
                edges = by_j.get(k, []) if k > 0 else []
                odo = next((e for e in edges if e.kind == "odometry"), first_odo)
                guess = compose(g.latest(gid - 1), odo.delta)
                g.add_pose(gid, guess)
                g.add_between("odometry", gid - 1, gid, odo.delta, odo.cov)
                for e in edges:
                    if e.kind == "registration":
                        g.add_between("registration", gid - 1, gid, e.delta, e.cov)
                    elif e.kind == "loop":
                        g.add_between("loop", r * K + e.i, r * K + e.j, e.delta, e.cov, robust=True)
                if lap_closures and r > 0 and k % 10 == 0:
                    # the same place one lap earlier (laps are copies)
                    g.add_between("loop", (r - 1) * K + k, gid, np.zeros(3), np.diag([1e-3, 1e-3, 1e-4]), robust=True)
            g.update()
            t_inc += time.perf_counter() - t0
            n += 1
    t0 = time.perf_counter()
    g.optimize_batch()
    t_batch = time.perf_counter() - t0
    return {"keyframes": n, "incremental_s": t_inc, "batch_s": t_batch}


def growth_rows(quick: bool) -> list[dict]:
    res, cfg = _factor_stream(quick)
    reps = (1, 4) if quick else (1, 4, 16)
    out = {r: replay(res, cfg, r) for r in reps}
    rows = []
    base = out[1]
    for r in reps:
        o = out[r]
        rows.append(_row(f"loop x{r}: keyframes", o["keyframes"]))
        rows.append(_row(f"loop x{r}: graph stage per keyframe", 1e3 * (o["incremental_s"] + o["batch_s"]) / o["keyframes"], "ms"))
    hi = reps[-1]
    tot = lambda o: o["incremental_s"] + o["batch_s"]  # noqa: E731
    rows.append(_row(f"graph cost growth exponent (x1 -> x{hi})", math.log(tot(out[hi]) / tot(base)) / math.log(hi), "(1 linear, 2 quadratic)"))
    rows.append(_row(f"graph cost ratio x{hi} / x1", tot(out[hi]) / tot(base), f"x (linear would be {hi})"))
    if hi > 4:
        # x1 has no lap-to-lap closures; from x4 on every lap has them, so x4 -> x16 is the
        # growth at a fixed kind of workload
        rows.append(_row(f"graph cost growth exponent (x4 -> x{hi})", math.log(tot(out[hi]) / tot(out[4])) / math.log(hi / 4), "(1 linear, 2 quadratic)"))
    # Laps tied to each other make the graph a planar lattice (laps x keyframes), whose sparse
    # elimination costs at best n^1.5 (nested dissection): that is the graph, not the code.
    # The same laps chained without lap-to-lap closures (only each lap's own closures) show
    # what the pipeline's own bookkeeping adds.
    chain = replay(res, cfg, hi, lap_closures=False)
    rows.append(_row(f"loop x{hi} without lap-to-lap closures: graph stage per keyframe", 1e3 * tot(chain) / chain["keyframes"], "ms"))
    rows.append(_row(f"graph cost growth exponent without lap-to-lap closures (x1 -> x{hi})", math.log(tot(chain) / tot(base)) / math.log(hi), "(1 linear, 2 quadratic)"))
    return rows


def run(quick: bool = False) -> list[dict]:
    return real_graph_rows() + growth_rows(quick)


if __name__ == "__main__":
    for r in run(quick=False):
        print(f"{r['figure']:<55} {r['value']!s:>14} {r['unit']}")
