"""Dense real logs end to end (issue 18): `radarslam run` on the CARMEN logs with corrupted
odometry, wall clock, next to kiss-icp's own rate on the same scans measured in the same run.

For each log and corruption seed: scans/s of the whole `radarslam run` (a subprocess, wall
clock, writing its run folder; and its CPU seconds, which other processes on a shared machine
inflate far less), the same for kiss-icp's own ``KissICP`` odometry on the log's scans (its
defaults, 2D points at z = 0, only ``register_frame`` timed), ATE (SE(2)-aligned RMSE,
metrics.json) of the corrupted odometry and of SLAM and their ratio, then the run's
``stage_seconds`` and the back-end's per-call profile (``call_profile`` in summary.json).

    python bench/bench_speed.py                         # intel + freiburg-079, seeds 0-4
    python bench/bench_speed.py --frames 250 --logs intel --seeds 0 --profile
"""

from __future__ import annotations

import argparse
import compileall
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rows import row

from radarslam.datasets import open_log
from radarslam.datasets.realdata import CARMEN_FREIBURG_079, CARMEN_INTEL, missing_message, real_file

LOGS = {"intel": CARMEN_INTEL, "freiburg079": CARMEN_FREIBURG_079}
#: the issue's error model
SCALE_ERROR = 0.02
HEADING_DRIFT_DEG_PER_M = 0.1


def precompile() -> float:
    """Write the bytecode of the project and its environment once (seconds taken), as ``pip
    install`` does: ``uv pip sync`` does not compile by default and with PYTHONDONTWRITEBYTECODE
    set every ``radarslam run`` would compile its ~2500 imported modules from source again (on this
    machine 12 s of imports against 5 s with bytecode, docs/tuning.md)."""
    import site

    t0 = time.perf_counter()
    root = Path(__file__).resolve().parents[1]
    dirs = [root / d for d in ("radarslam", "backend", "frontend", "eval", "datasets")] + [
        Path(p) for p in site.getsitepackages()
    ]
    for d in dirs:
        if d.is_dir():
            compileall.compile_dir(str(d), quiet=2, workers=1)
    return time.perf_counter() - t0


def kiss_icp_rate(path: Path, frames: int | None) -> tuple[float, int]:
    """(scans/s, scans) of kiss-icp's own odometry on the log's scans (reading not timed)."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    scans = []
    for n, frame in enumerate(open_log(path)):
        if frames is not None and n >= frames:
            break
        p = frame.points
        xyz = np.zeros((len(p), 3))
        xyz[:, 0], xyz[:, 1] = p["x"], p["y"]
        scans.append(xyz)
    cfg = KISSConfig(data={"deskew": False}, registration={"max_num_threads": 1})
    cfg.mapping.voxel_size = cfg.data.max_range / 100.0  # as kiss-icp's load_config sets it
    icp = KissICP(cfg)
    t0 = time.perf_counter()
    for xyz in scans:
        icp.register_frame(xyz, np.zeros(len(xyz)))
    return len(scans) / (time.perf_counter() - t0), len(scans)


def slam_run(path: Path, seed: int, frames: int | None, out: Path, extra: list[str]) -> dict:
    """`radarslam run` on the log with the issue's corruption; wall clock, summary and ATEs."""
    drift = HEADING_DRIFT_DEG_PER_M
    corrupt = f"corrupt={{scale_error: {SCALE_ERROR}, heading_drift_deg_per_m: {drift}, seed: {seed}}}"
    cli = str(Path(sys.executable).with_name("radarslam"))
    cmd = [cli, "run", str(path), "-o", str(out), "--log-option", "odometry=scan_poses"]
    cmd += ["--log-option", corrupt] + (["--frames", str(frames)] if frames else []) + extra
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall_s = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    methods = json.loads((out / "metrics.json").read_text())["methods"]
    return {
        "wall_s": wall_s,
        # the run's own CPU seconds (user + system): on a shared machine its wall clock also
        # counts the other processes' share of the cores
        "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        "frames": summary["counts"]["frames"],
        "keyframes": summary["counts"]["keyframes"],
        "ekf_odometry_updates": summary.get("ekf", {}).get("odometry_updates", 0),
        "loop_closures": summary["counts"].get("loop_closures", 0),
        "ate_odometry_m": methods["odometry"]["ate_se2"]["rmse"],
        "ate_slam_m": methods["slam"]["ate_se2"]["rmse"],
        "slam_poses": methods["slam"]["est_poses"],
        "stage_seconds": summary["stage_seconds"],
        "call_profile": summary.get("call_profile", {}),
    }


def _load() -> str:
    """The machine's 1 / 5 minute load averages (the cores are shared: wall clock depends on them)."""
    one, five, _ = os.getloadavg()
    return f"{one:.1f} / {five:.1f}"


def print_profile(r: dict) -> None:
    for k, v in sorted(r["stage_seconds"].items(), key=lambda kv: -kv[1]):
        print(f"    stage {k:34s} {v:8.2f} s")
    for k, v in sorted(r["call_profile"].items(), key=lambda kv: -kv[1]["seconds"]):
        print(f"    call  {k:34s} {v['seconds']:8.2f} s {v['calls']:7d} calls {v['ms_per_call']:8.2f} ms/call")


def run(quick: bool = False) -> list[dict]:
    """bench/run.py's rows: per log, kiss-icp's own rate, then per seed the run's rate and ATEs
    (quick: intel's first 250 scans, seed 0)."""
    logs, seeds, frames = (["intel"], [0], 250) if quick else (list(LOGS), [0, 1, 2, 3, 4], None)
    precompile()
    rows = []
    for name in logs:
        b = f"speed_{name}"
        path = real_file(LOGS[name])
        if path is None:
            rows.append(row(b, "skipped", "absent", missing_message(LOGS[name])))
            continue
        rate, _ = kiss_icp_rate(path, frames)
        rows.append(row(b, "kiss-icp's own odometry", rate, "scans/s"))
        for seed in seeds:
            with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmp:
                r = slam_run(path, seed, frames, Path(tmp) / "run", [])
            rows += [
                row(b, f"seed {seed}: radarslam run (goal >= 50)", r["frames"] / r["wall_s"], "scans/s"),
                row(b, f"seed {seed}: ATE corrupted odometry", r["ate_odometry_m"], "m"),
                row(b, f"seed {seed}: ATE SLAM (goal <= 0.10)", r["ate_slam_m"], "m"),
                row(b, f"seed {seed}: ATE odometry / SLAM (goal >= 10)", r["ate_odometry_m"] / r["ate_slam_m"], "x"),
            ]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--frames", type=int, default=None, help="only the first N scans")
    ap.add_argument("--profile", action="store_true", help="print stage seconds and the per-call profile")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="passed to radarslam run --set")
    ap.add_argument("--no-precompile", action="store_true", help="time the runs without writing bytecode first")
    a = ap.parse_args()
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    if not a.no_precompile:
        print(f"bytecode written in {precompile():.1f} s (kept: later runs read it)")
    extra = [x for s in a.sets for x in ("--set", s)]
    for name in a.logs:
        path = real_file(LOGS[name])
        if path is None:
            print(f"{name}: skipped, {missing_message(LOGS[name])}")
            continue
        rate, n = kiss_icp_rate(path, a.frames)
        print(f"{name}: kiss-icp's own odometry {rate:8.1f} scans/s ({n} scans), load {_load()}")
        for seed in a.seeds:
            with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmp:
                r = slam_run(path, seed, a.frames, Path(tmp) / "run", extra)
            print(
                f"{name} seed {seed}: radarslam run {r['frames'] / r['wall_s']:7.1f} scans/s "
                f"({r['frames']} scans, {r['keyframes']} keyframes, {r['wall_s']:.1f} s; CPU {r['cpu_s']:.1f} s, "
                f"{r['frames'] / r['cpu_s']:.1f} scans per CPU second), "
                f"ATE odometry {r['ate_odometry_m']:.3f} m, SLAM {r['ate_slam_m']:.3f} m "
                f"({r['ate_odometry_m'] / r['ate_slam_m']:.1f}x), {r['loop_closures']} closures, "
                f"slam.tum {r['slam_poses']} poses, load {_load()}"
            )
            if a.profile:
                print_profile(r)


if __name__ == "__main__":
    from radarslam.workers import exit_on_sigterm

    exit_on_sigterm()  # a stopped bench stops the radarslam processes it started
    main()
