"""Train / test bench on the scene families (issue 16): ``radarslam batch`` (2 workers) over family
seeds below 1000 (train: the only ones tuning may look at) and from 1000 up (test: reported,
never tuned on), spread over the families, cubes through the DSP front-end, default config. Prints
both tables side by side: per method median / p90 / worst ATE, median RPE 1 m, median heading
RMSE; the scenes where SLAM's ATE is >= 5x lower than the wheels'; the scenes where the EKF's
ATE and heading RMSE are no worse than the wheels'; false loop closures kept; failed runs; wall
time.

Cubes are simulated and run through the DSP front-end once per scene and frame budget: the
point scans are cached as native logs under ``out/bench_families_points/<code hash>/`` (the hash
covers the source files the points depend on, ``POINTS_CODE``, and the numpy/scipy versions, so a
change there makes new entries), and ``radarslam batch`` runs the back-end and eval on them. The batch is
what the issue's 30-minute budget is measured on; the bench prints the time spent making points too.

``quick``: one seed per family and split, the first ``QUICK_FRAMES`` frames of each (a check of
the harness and a first look, not the goals). Full: ``FULL_SCENES`` seeds per split, the first
``FULL_FRAMES`` frames of each (see there for why not whole scenes).

``python bench/bench_families.py [--quick] [--frames=N] [--split=train,test] [--train-scenes=N]
[--test-scenes=N] [--points-only]``
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "out" / "bench_families"
#: point scans made once from the cubes by the DSP front-end, one native log per scene
POINTS_CACHE = REPO / "out" / "bench_families_points"
#: the source files that make a scene's point scans (scenario and family generator, simulator,
#: radar model, front-end, the native log writer and ``simulate --points``): their hash keys the
#: cache, so a change to a log reader, the back-end, eval or another CLI command keeps it
POINTS_CODE = (
    "datasets/families.py",
    "datasets/floorplan.py",
    "datasets/native.py",
    "datasets/odometry_check.py",
    "datasets/scenario.py",
    "datasets/simulator.py",
    "datasets/tum.py",
    "frontend/*.py",
    "radarslam/geometry.py",
    "radarslam/radar.py",
    "radarslam/types.py",
    "radarslam/yamlio.py",
    "radarslam/cli/simulate.py",
)
#: modules ``radarslam simulate --points`` loads that do not change the points it writes (package
#: init files, the other CLI commands, the log-reader registry, errors, progress lines, the
#: atomic rename, worker start-up); tests/test_bench_families.py checks that every module the
#: command loads is in one of the two lists
POINTS_CODE_EXEMPT = (
    "datasets/__init__.py",
    "datasets/registry.py",
    "radarslam/__init__.py",
    "radarslam/atomic.py",
    "radarslam/errors.py",
    "radarslam/progress.py",
    "radarslam/workers.py",
    "radarslam/cli/*.py",
)
WORKERS = 2
QUICK_FRAMES = 600
#: per-scene frame budget of the full run (``--frames=N`` overrides it): the first 2000 frames (100
#: s of driving, a whole scene where it is shorter; the median scene is ~150 s) of each scene, long
#: enough for the wheels' heading drift to show and for the loops to close. Whole scenes (about
#: 3500 frames on average) cost ~0.062 CPU s a frame to make point scans from the cubes once and
#: ~0.012 a frame for the back-end; the points of the 44 whole scenes are some 2.6 CPU hours, more
#: than this shared machine has for one bench run
FULL_FRAMES = 2000
FULL_SCENES = 30
#: the issue's time budget of the 30-scene test batch (s)
BUDGET_S = 30 * 60.0
TRAIN_BASE, TEST_BASE = 1, 1000
#: SLAM "much better than the wheels": ATE at least this many times lower (issue 16)
WHEEL_RATIO = 5.0
#: "no worse" to the resolution the reports print (ATE 1 mm, heading 0.01 deg): where nothing
#: observes the wheel yaw-rate bias the EKF's heading is the wheels' own, and the two heading
#: RMSEs then differ in the fourth digit through the position alignment alone
PARITY_ATE_M, PARITY_HEADING_DEG = 0.001, 0.01
METHODS = ("odometry", "ekf", "slam")


def sources(n: int, base: int) -> list[str]:
    """``n`` family sources, round-robin over the families, seeds from ``base`` up."""
    from radarslam.datasets.families import FAMILIES

    names = list(FAMILIES)
    return [f"family:{names[k % len(names)]}:{base + k // len(names)}" for k in range(n)]


def _exe() -> str:
    return str(Path(sys.executable).with_name("radarslam"))  # the console script of this environment


def points_code_hash() -> str:
    """12 hex digits over the source files that make point scans and the numeric libraries' versions:
    a change to any of them makes new cache entries (old ones are never reused)."""
    import numpy
    import scipy

    h = hashlib.sha256(f"numpy {numpy.__version__} scipy {scipy.__version__}".encode())
    for f in points_code_files():
        h.update(str(f.relative_to(REPO)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def points_code_files() -> list[Path]:
    """The files of ``POINTS_CODE``, sorted (a pattern that matches nothing is an error: a moved file
    must not drop out of the hash unnoticed)."""
    files: set[Path] = set()
    for pattern in POINTS_CODE:
        found = sorted(REPO.glob(pattern))
        if not found:
            raise FileNotFoundError(f"bench_families.POINTS_CODE: {pattern} matches no file under {REPO}")
        files.update(found)
    return sorted(files)


def points_log(source: str, frames: int, code: str) -> Path:
    """The cached point-scan log of ``source``'s first ``frames`` frames (cubes simulated and run
    through the DSP front-end once, ``radarslam simulate --points --no-cubes``). Written to a temporary folder and
    renamed, so an interrupted run leaves no half log under the final name."""
    stem = source.replace(":", "_")
    dest = POINTS_CACHE / code / f"{stem}_{frames}"
    # a longer cached log of the scene serves too (the batch runs its first ``frames`` frames)
    for have in sorted((POINTS_CACHE / code).glob(f"{stem}_*"), key=lambda p: int(p.name.rsplit("_", 1)[1])):
        if int(have.name.rsplit("_", 1)[1]) >= frames and (have / "manifest.json").is_file():
            return have
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    cmd = [_exe(), "simulate", source, "-o", str(tmp), "--points", "--no-cubes", "--frames", str(frames)]
    proc = subprocess.run([*cmd, "--no-progress"], capture_output=True, text=True, timeout=4 * BUDGET_S)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {proc.stderr.strip()[-400:]}")
    os.replace(tmp, dest)
    return dest


def cached_points(items: list[str], frames: int) -> tuple[list[Path], float, float]:
    """Point-scan logs of ``items`` (made where missing, ``WORKERS`` at a time); returns (logs,
    wall seconds, CPU seconds of the scenes made now)."""
    code = points_code_hash()
    before = _children_cpu()
    t0 = time.perf_counter()
    with ThreadPoolExecutor(WORKERS) as pool:
        logs = list(pool.map(lambda s: points_log(s, frames, code), items))
    return logs, time.perf_counter() - t0, _children_cpu() - before


def _children_cpu() -> float:
    c = os.times()
    return c.children_user + c.children_system


def run_split(name: str, items: list, frames: int, out: Path) -> tuple[dict, float, float]:
    """``radarslam batch`` over ``items`` (sources or logs) into ``out/name``; returns
    (batch_summary.json, wall seconds, CPU seconds of the batch and its workers)."""
    dest = out / name
    cmd = [_exe(), "batch", *map(str, items), "-o", str(dest), "-j", str(WORKERS)]
    cmd += ["--frames", str(frames)]
    t0, c0 = time.perf_counter(), os.times()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=4 * BUDGET_S)
    wall, c1 = time.perf_counter() - t0, os.times()
    summary_file = dest / "batch_summary.json"
    if not summary_file.is_file():
        raise RuntimeError(f"radarslam batch ({name}) wrote no summary: {proc.stderr.strip()[-400:]}")
    return (
        json.loads(summary_file.read_text()),
        wall,
        (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system),
    )


def _col(per_log: dict, method: str, key: str) -> dict[str, float]:
    return {k: v[method][key] for k, v in per_log.items() if v.get(method, {}).get(key) is not None}


def split_figures(summary: dict) -> dict[str, float | str]:
    """The bench's figures of one split from its batch_summary.json."""
    per_log = summary["per_log"]
    fig: dict[str, float | str] = {}
    for m in METHODS:
        s = summary["summary"].get(m, {})
        ate = s.get("ate_rmse_m")
        if ate:
            for stat in ("median", "p90", "worst"):
                fig[f"{m} ATE {stat} [m]"] = ate[stat]
        for key, label in (("rpe_1m_m", "RPE 1 m median [m]"), ("heading_rmse_deg", "heading RMSE median [deg]")):
            if s.get(key):
                fig[f"{m} {label}"] = s[key]["median"]
    wheel, ekf, slam = (_col(per_log, m, "ate_rmse_m") for m in METHODS)  # the order of METHODS
    wheel_h, ekf_h = _col(per_log, "odometry", "heading_rmse_deg"), _col(per_log, "ekf", "heading_rmse_deg")
    both = [k for k in slam if k in wheel]
    # scenes without wheels (a family option) have no wheel trajectory: counted out of those with
    fig[f"scenes SLAM ATE >= {WHEEL_RATIO:g}x lower than wheels (of scenes with wheels)"] = (
        f"{sum(wheel[k] >= WHEEL_RATIO * slam[k] for k in both)} of {len(both)}"
    )
    pairs = [k for k in ekf if k in wheel and k in ekf_h and k in wheel_h]
    no_worse = sum(ekf[k] <= wheel[k] and ekf_h[k] <= wheel_h[k] for k in pairs)
    fig["scenes EKF ATE and heading no worse than wheels (of scenes with wheels)"] = f"{no_worse} of {len(pairs)}"
    at_par = sum(ekf[k] <= wheel[k] + PARITY_ATE_M and ekf_h[k] <= wheel_h[k] + PARITY_HEADING_DEG for k in pairs)
    fig["  the same to 1 mm / 0.01 deg"] = f"{at_par} of {len(pairs)}"
    worse = [k for k in pairs if ekf[k] > wheel[k] + PARITY_ATE_M or ekf_h[k] > wheel_h[k] + PARITY_HEADING_DEG]
    fig["  EKF worse (ATE m, heading deg: EKF / wheels)"] = ", ".join(
        f"{Path(k).name} {ekf[k]:.3f}/{wheel[k]:.3f} {ekf_h[k]:.2f}/{wheel_h[k]:.2f}" for k in worse
    )
    if "rpe_1m_m" in summary["summary"].get("ekf", {}) and "rpe_1m_m" in summary["summary"].get("odometry", {}):
        fig["wheel / EKF median RPE 1 m"] = (
            summary["summary"]["odometry"]["rpe_1m_m"]["median"] / summary["summary"]["ekf"]["rpe_1m_m"]["median"]
        )
    lc = summary.get("loop_closures", {})
    fig["loop closures kept"] = lc.get("kept", 0)
    fig["false loop closures kept"] = lc.get("false", 0)
    fig["failed runs"] = summary.get("n_failed", 0)
    worst = summary.get("worst_slam_ate") or []
    names = [w["log"].rsplit("/", 1)[-1].split(":", 1)[-1] for w in worst]  # a log folder or a source
    fig["worst SLAM scenes"] = ", ".join(f"{n} {w['ate_rmse_m']:.3f} m" for n, w in zip(names, worst))
    return fig


def calibration_rows(summary: dict, dest: Path) -> list[tuple[str, str, str, str]]:
    """Per scene, what the EKF estimated for each calibration state against the scenario's truth
    (issue 16 item 4): wheel scale error, wheel yaw-rate bias, gyro bias (deg/s), each
    ``estimate +- 1 sigma (truth)``; read from every run folder's summary.json and scenario.yaml
    under the batch's ``dest``."""
    from radarslam.datasets.scenario import load_scenario

    rows = []
    for log in summary["per_log"]:
        run_dir = dest / Path(log).name
        if not (run_dir / "summary.json").is_file():
            continue
        ekf = json.loads((run_dir / "summary.json").read_text()).get("ekf") or {}
        if not ekf:
            continue
        sc = load_scenario(run_dir / "scenario.yaml")
        noise, imu = sc.odometry_noise, sc.imu
        scale = f"{ekf['scale']:+.4f}+-{ekf['scale_sigma']:.4f} ({noise.scale_error:+.4f})"
        bias = f"{ekf['yaw_rate_bias_degps']:+.3f}+-{ekf['yaw_rate_bias_sigma_degps']:.3f} ({noise.yaw_rate_bias:+.3f})"
        gyro = "no gyro"
        if imu is not None:
            gyro = f"{ekf['gyro_bias_degps']:+.3f}+-{ekf['gyro_bias_sigma_degps']:.3f} ({imu.yaw_rate_bias:+.3f})"
        rows.append((Path(log).name, scale, bias, gyro))
    return rows


def _print_calibration(name: str, summary: dict, dest: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{name}: EKF calibration estimate +- 1 sigma (truth)")
    for col in ("scene", "wheel scale error", "wheel yaw-rate bias [deg/s]", "gyro bias [deg/s]"):
        table.add_column(col)
    for row in calibration_rows(summary, dest):
        table.add_row(*row)
    Console(width=150).print(table)


def _print_side_by_side(figs: dict[str, dict], title: str) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=title)
    table.add_column("figure")
    for split in figs:
        table.add_column(split, justify="right")
    keys = list(dict.fromkeys(k for f in figs.values() for k in f))
    for k in keys:
        cells = [f[k] if isinstance(f.get(k), str) else ("-" if k not in f else f"{f[k]:.4g}") for f in figs.values()]
        table.add_row(escape(k), *cells)
    Console(width=150).print(table)


SPLITS = {"train": TRAIN_BASE, "test": TEST_BASE}


def run(
    quick: bool = False,
    splits: tuple[str, ...] = tuple(SPLITS),
    points_only: bool = False,
    frames: int | None = None,
    scenes: dict[str, int] | None = None,
) -> list[dict]:
    """Both splits (or ``splits``): point scans from the cache (made where missing), then ``radarslam
    batch`` on them; ``points_only`` fills the cache and runs nothing else."""
    from radarslam.datasets.families import FAMILIES

    n = len(FAMILIES) if quick else FULL_SCENES
    frames = frames or (QUICK_FRAMES if quick else FULL_FRAMES)
    out = OUT / ("quick" if quick else f"full_{frames}")
    figs: dict[str, dict] = {}
    rows: list[dict] = []
    for split in splits:
        base = SPLITS[split]
        items = sources((scenes or {}).get(split, n), base)
        logs, made_wall, made_cpu = cached_points(items, frames)
        if points_only:
            row = {"bench": "families", "figure": f"{split}: point scans made now", "value": made_cpu}
            rows.append({**row, "unit": "CPU s"})
            continue
        summary, wall, cpu = run_split(split, logs, frames, out)
        _print_calibration(split, summary, out / split)
        f = split_figures(summary)
        f["scenes"] = len(items)
        f["frames per scene (budget)"] = frames
        f["point scans made now: wall [s] (0: cached)"] = made_wall
        f["batch wall time [s] (back-end + eval, 2 workers)"] = wall
        f["batch CPU s a scene"] = cpu / len(items)
        figs[f"{split} (seeds {base}..)"] = f
        rows += [{"bench": "families", "figure": f"{split}: {k}", "value": v, "unit": ""} for k, v in f.items()]
    if figs:
        title = f"scene families, train vs test{' (quick)' if quick else ''}: default config, cubes -> DSP points"
        _print_side_by_side(figs, title)
    return rows


_FLAGS = ("--quick", "--points-only")
_OPTIONS = ("split", "frames", "train-scenes", "test-scenes")

if __name__ == "__main__":
    from radarslam.workers import exit_on_sigterm

    exit_on_sigterm()  # a stopped bench stops the radarslam processes it started
    unknown = [a for a in sys.argv[1:] if a not in _FLAGS and a.removeprefix("--").split("=", 1)[0] not in _OPTIONS]
    if unknown:  # e.g. --help: print the usage rather than start an hour of simulation
        raise SystemExit(f"bench_families.py: unknown argument {unknown[0]}\n{__doc__.rsplit(chr(10) * 2, 1)[-1]}")
    opts = dict(a.removeprefix("--").split("=", 1) for a in sys.argv[1:] if "=" in a)
    chosen = tuple(opts["split"].split(",")) if "split" in opts else tuple(SPLITS)
    n_frames = int(opts["frames"]) if "frames" in opts else None
    n_scenes = {k.removesuffix("-scenes"): int(v) for k, v in opts.items() if k.endswith("-scenes")}
    for r in run("--quick" in sys.argv, chosen, "--points-only" in sys.argv, n_frames, n_scenes):
        v = r["value"]
        print(f"{r['figure']:<70} {v if isinstance(v, str) else np.round(v, 4)} {r['unit']}")
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
