"""SLAM benchmark: the issue-5 table (ATE and final-pose error of wheel odometry, EKF, kiss-icp's
own pipeline and the full SLAM) on the simulated corridor and loop, the loop closure and the
start/end error, and the speed of the whole pipeline on the 1500-frame corridor from a stored
cube log (frames per second per stage). With the front-end's workers (``frontend.workers``,
``FRONTEND_WORKERS=0`` runs it inline) the stage ``frontend`` is the loop's time in the
front-end (its stateful half and ``frontend_wait``, the wait for the workers' results),
``frontend_loop_read`` the loop reading the stored cubes into the memory it shares with the
workers, and ``frontend_workers_cpu`` the workers' CPU time (``frontend_workers_read_cpu``:
decoding, or reading too where they read the cubes); its "share of wall time" is the cores
it kept busy.

``quick``: the first frames only (a smoke check of the harness, not the goals).
Accuracy runs use the DSP front-end on cubes (the product path, the same figures as
``radarslam run``; the loop's cubes are synthesised on the fly, about 5 CPU minutes).
``SCANS=oracle`` runs the documented ablation instead: scans from the simulator's labelled
scatterers, no DSP (faster; the back-end's defaults are tuned on the DSP scans, and on these
the anchored registration factors do worse: see the README).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "out" / "bench_cache"
METHODS = ("odometry", "ekf", "kiss_icp", "slam")


def _row(figure: str, value, unit: str = "") -> dict:
    return {"bench": "slam", "figure": figure, "value": value, "unit": unit}


def trajectory_errors(result) -> dict[str, dict[str, float]]:
    """ATE (SE(2)-aligned RMSE, m) and final-pose error (m) per method, through evo."""
    from radarslam.eval.trajectory import associate, ate, final_error, to_evo

    gt = to_evo(result.ground_truth)
    out = {}
    for m in METHODS:
        traj = getattr(result, m)
        if traj is None or len(traj) < 3:
            continue
        ref, est = associate(gt, to_evo(traj))
        out[m] = {"ate_m": ate(ref, est, "se2")["rmse"], "final_m": final_error(ref, est)["final_error_m"]}
    return out


def start_end_error(result) -> float:
    """|T_start^-1 T_end| of the SLAM trajectory against the same of ground truth (m): the loop
    scenario returns to its start, so this is the closure error independent of alignment."""
    from radarslam.geometry import between

    s, g = result.slam, result.ground_truth
    gi = [int(np.argmin(np.abs(g.t - s.t[0]))), int(np.argmin(np.abs(g.t - s.t[-1])))]
    d_est = between(s.xyyaw[0], s.xyyaw[-1])
    d_gt = between(g.xyyaw[gi[0]], g.xyyaw[gi[1]])
    return float(np.hypot(*(d_est[:2] - d_gt[:2])))


def accuracy_rows(name: str, scans: str, max_frames: int | None) -> list[dict]:
    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.datasets import open_log

    log = open_log(REPO / "scenarios" / f"{name}.yaml", with_cubes=scans == "cubes")
    cfg = load_config(overrides={"frontend": {"source": scans}})
    t0 = time.perf_counter()
    res = SlamPipeline(cfg).run(log, progress=False, max_frames=max_frames)
    wall = time.perf_counter() - t0
    err = trajectory_errors(res)
    rows = []
    for m, e in err.items():
        rows.append(_row(f"{name} ({scans}): {m} ATE", e["ate_m"], "m"))
        rows.append(_row(f"{name} ({scans}): {m} final-pose error", e["final_m"], "m"))
    if "slam" in err and "odometry" in err:
        rows.append(
            _row(
                f"{name} ({scans}): wheel odometry ATE / SLAM ATE",
                err["odometry"]["ate_m"] / err["slam"]["ate_m"],
                "x (goal >= 5)",
            )
        )
    rows.append(_row(f"{name} ({scans}): loop closures", res.counts.get("loop_closures", 0)))
    if "loops_kept" in res.graph_info:
        rows.append(
            _row(
                f"{name} ({scans}): loop closures kept by the final batch ({res.graph_info['optimizer']})",
                res.graph_info["loops_kept"],
            )
        )
    if name == "loop" and max_frames is None:
        rows.append(_row(f"{name} ({scans}): SLAM start/end error", start_end_error(res), "m (goal < 0.10)"))
    rows.append(_row(f"{name} ({scans}): frames", res.counts.get("frames", 0)))
    rows.append(_row(f"{name} ({scans}): pipeline rate", res.counts.get("frames", 0) / wall, "frames/s"))
    if res.error:
        rows.append(_row(f"{name} ({scans}): error", res.error))
    return rows


def stored_cube_log(frames: int) -> Path:
    """The corridor simulated with cubes into a native log (cached across runs)."""
    from radarslam.datasets import simulate

    out = CACHE / f"corridor_cubes_{frames}"
    if not (out / ".complete").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        simulate(REPO / "scenarios" / "corridor.yaml", out, max_frames=frames, progress=False)
        (out / ".complete").write_text("ok\n")
    return out


def speed_rows(frames: int) -> list[dict]:
    """The whole pipeline (front-end included) on the corridor read from a stored cube log."""
    import resource

    from radarslam.backend.config import load_config
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.datasets import open_log

    path = stored_cube_log(frames)
    log = open_log(path)
    workers = os.environ.get("FRONTEND_WORKERS")  # e.g. 0: the front-end inline, for a before/after
    cfg = load_config(
        overrides={"frontend": {"workers": workers if workers in (None, "auto") else int(workers)}} if workers else None
    )
    cpu0 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    t0 = time.perf_counter()
    res = SlamPipeline(cfg).run(log, progress=False)
    wall = time.perf_counter() - t0
    cpu1 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    n = res.counts.get("frames", 0)
    rows = [
        _row(
            f"corridor from stored cube log ({n} frames, frontend.workers={cfg.frontend.workers}): wall time",
            wall,
            "s (goal < 60, stretch 20)",
        ),
        # the workers are reaped at the end of the run, so their CPU time is in RUSAGE_CHILDREN
        _row(
            "corridor from stored cube log: user CPU time (this process + front-end workers)",
            sum(b.ru_utime - a.ru_utime for a, b in zip(cpu0, cpu1)),
            "s",
        ),
        _row(
            "corridor from stored cube log: system CPU time",
            sum(b.ru_stime - a.ru_stime for a, b in zip(cpu0, cpu1)),
            "s",
        ),
        _row("corridor from stored cube log: pipeline rate", n / wall, "frames/s"),
        _row(
            "corridor from stored cube log: real-time factor",
            (res.frame_t[-1] - res.frame_t[0]) / wall if n > 1 else float("nan"),
            "x real time",
        ),
    ]
    for stage, sec in sorted(res.stage_seconds.items(), key=lambda kv: -kv[1]):
        rows.append(_row(f"stage {stage}: rate", n / sec if sec > 0 else float("inf"), "frames/s"))
        rows.append(_row(f"stage {stage}: share of wall time", sec / wall, ""))
    try:
        err = trajectory_errors(res)
        rows.append(_row("corridor (cubes): SLAM ATE", err["slam"]["ate_m"], "m (goal <= 0.10)"))
        rows.append(
            _row(
                "corridor (cubes): wheel odometry ATE / SLAM ATE",
                err["odometry"]["ate_m"] / err["slam"]["ate_m"],
                "x (goal >= 5)",
            )
        )
    except (KeyError, ValueError) as exc:
        rows.append(_row("corridor (cubes): trajectory error", str(exc)))
    return rows


def run(quick: bool = False) -> list[dict]:
    scans = os.environ.get("SCANS", "cubes")
    if quick:
        return accuracy_rows("corridor", scans, 300) + accuracy_rows("loop", scans, 300)
    rows = accuracy_rows("corridor", scans, None) + accuracy_rows("loop", scans, None)
    return rows + speed_rows(1500)


if __name__ == "__main__":
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    import sys

    for r in run(quick="--quick" in sys.argv):
        v = r["value"]
        print(
            f"{r['figure']:<62} {v:>12.4f} {r['unit']}"
            if isinstance(v, float)
            else f"{r['figure']:<62} {v!s:>12} {r['unit']}"
        )
