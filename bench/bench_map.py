"""Map bench (issue 17): per scene, the floor-plan ghost share after removal, the share of the
simulator's static-structure points kept (all of them, those within the ghost distance of the
floor plan, and the share of static points beyond it), the length-weighted wall slope error (and
the extent-weighted one over the fits that span 2 m of their wall), the point-to-wall median,
the far walls' offsets (20 m+ from the start) and the objects found / missed against the floor
plan. Beside the slope: the same figures of the map rebuilt by the same map stage from the same
keyframe scans on the keyframes' true poses (the map's share; the rest is the trajectory's), and
both maps' extent-weighted slope judged by least-squares and Theil-Sen lines through the points
the simulator matches to each wall's own scatterers (``eval.map_quality.judged_wall_slopes``),
which checks that the figure is the map's and not the metric's RANSAC fit's. Scenes: the
built-in corridor and loop and the families' train seeds (< 1000); with
``--test``, once at the end, the same families' test seeds (>= 1000), reported, never tuned on.
Over each split's family scenes it prints the median, the p90 and the worst of every figure.

Each scene is ``radarslam run SOURCE --frames N --no-eval`` (two at a time, through
``bench/ghost_replay.py --record``, which keeps the map stage's arguments), then evaluated here
(``radarslam.eval.evaluate_run``). ``python bench/bench_map.py [--frames N] [--seeds K] [--test]``
prints the table and the package versions; ``bench/run.py --only map`` runs the train scenes.
"""

from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from rows import row

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "out" / "bench_map"
WORKERS = 2
FRAMES = 400
QUICK_FRAMES = 200
BUILT_IN = ("corridor", "loop")
FAMILIES = ("corridor", "office", "loop")
#: seeds per family (train from 1, test from 1000)
SEEDS = 2
#: figures whose worst is the lowest (the rest: the highest); strings are not summarised
LOWER_IS_WORSE = ("static kept", "static on plan kept", "objects found")
#: one scene's run may take this long (s) before the bench gives up on it
RUN_TIMEOUT_S = 1200


def run_scene(source: str, frames: int, out: Path) -> Path:
    """``radarslam run`` of one source into ``out/<source>``, the map stage's arguments recorded
    beside it (``bench/ghost_replay.py --record``); returns the run folder."""
    dest = out / source.replace(":", "_")
    replay = Path(__file__).with_name("ghost_replay.py")
    cmd = [sys.executable, str(replay), "--record", source, str(dest), "--frames", str(frames), "--no-eval"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    if proc.returncode != 0:
        raise RuntimeError(f"radarslam run {source} failed: {proc.stderr.strip()[-400:]}")
    return dest


def judged_slope(mp, poses: np.ndarray, keyframe_t: np.ndarray, log) -> dict[str, float | None]:
    """The extent-weighted wall slope of map ``mp`` (``MapPoints``, built on ``poses``) judged by
    a least-squares line and a Theil-Sen line through the points the simulator matches to each
    wall's own scatterers (``radarslam.eval.map_quality.judged_wall_slopes``), not by the map
    metric's RANSAC fit, over the walls the metric counts."""
    from radarslam.eval import map_labels as ml
    from radarslam.eval import map_quality as mq

    labels, at = ml.match_map_points(mp.xy, mp.mode, mp.keyframe, poses, keyframe_t, log)
    static = labels == ml.LABELS.index("static")
    fits = mq.wall_fits(mp.xy, log.floorplan)
    judged = mq.judged_wall_slopes(mp.xy[static], at[static], log.floorplan, fits)
    return {n: judged[f"slope_error_deg_extent_weighted_abs_{n}"] for n in ("least_squares", "theil_sen")}


def source_of(run_dir: Path) -> str:
    """The source the run read, as its config.yaml resolved it (a built-in name is a path there)."""
    from radarslam.yamlio import load_yaml

    return str(load_yaml((run_dir / "config.yaml").read_text())["source"])


def true_pose_figures(run_dir: Path) -> dict[str, float | None]:
    """The wall slope of the map built from the run's own keyframe scans by the same map stage on
    the keyframes' TRUE poses (what is left is the map's share, the rest the trajectory's), and
    both maps' slope judged by the simulator's wall points (:func:`judged_slope`)."""
    import ghost_replay

    from radarslam.backend.mapping import build_map
    from radarslam.datasets import open_log
    from radarslam.eval import map_quality as mq

    (scans, modes, poses, map_cfg, ctx), kwargs = pickle.loads((run_dir / ghost_replay.ARGS_FILE).read_bytes())
    log = open_log(source_of(run_dir), with_cubes=False)
    keyframe_t = np.asarray(json.loads((run_dir / "summary.json").read_text())["keyframe_t"], float)
    slam_poses = np.asarray(poses, float)
    truth = log.ground_truth.poses_at(keyframe_t)[: len(slam_poses)]
    slam_map = build_map(scans, modes, slam_poses, map_cfg, ctx, **kwargs)
    true_map = build_map(scans, modes, truth, map_cfg, ctx, **kwargs)
    q = mq.map_quality(true_map.xy, log.floorplan)
    out = {
        "wall slope true poses deg": q["slope_error_deg_weighted_abs"],
        "wall slope 2 m fits true poses deg": q["slope_error_deg_extent_weighted_abs"],
    }
    judged_maps = {"": (slam_map, slam_poses), " true poses": (true_map, truth)}
    for tag, (mp, at_poses) in judged_maps.items():
        judged = judged_slope(mp, at_poses, keyframe_t, log)
        out[f"wall slope 2 m fits judged LS{tag} deg"] = judged["least_squares"]
        out[f"wall slope 2 m fits judged Theil-Sen{tag} deg"] = judged["theil_sen"]
    return out


def scene_figures(run_dir: Path) -> dict[str, float | str | None]:
    """The bench's figures of one run folder (metrics.json written beside it)."""
    from radarslam.eval import evaluate_run

    met = evaluate_run(run_dir)
    mp, gr, ob = met.get("map") or {}, met.get("ghost_removal") or {}, met.get("objects") or {}
    far = mp.get("far_walls") or []
    return {
        "ghost share": gr.get("floorplan_ghost_share_after"),
        "static kept": gr.get("static_kept_share"),
        "static on plan kept": gr.get("static_on_plan_kept_share"),
        "static off plan": gr.get("static_off_plan_share"),
        "wall slope deg": mp.get("slope_error_deg_weighted_abs"),
        "wall slope 2 m fits deg": mp.get("slope_error_deg_extent_weighted_abs"),
        **true_pose_figures(run_dir),
        "pt-wall median m": (mp.get("distance") or {}).get("median_m"),
        "far-wall offsets m": " ".join(f"{w['offset_m']:+.3f}" for w in far) or "-",
        "far-wall max abs m": max((abs(w["offset_m"]) for w in far), default=None),
        "objects found": ob.get("found"),
        "objects missed": ob.get("missed"),
    }


def measure(sources: tuple[str, ...], frames: int, out: Path) -> dict[str, dict]:
    """{source: figures} of every source, two runs at a time."""
    with ThreadPoolExecutor(WORKERS) as pool:
        runs = list(pool.map(lambda s: run_scene(s, frames, out), sources))
    return {s: scene_figures(r) for s, r in zip(sources, runs)}


def rows_of(figs: dict[str, dict], split: str) -> list[dict]:
    rows = []
    for source, f in figs.items():
        for name, value in f.items():
            unit = "m" if name.endswith(" m") else ("deg" if name.endswith("deg") else "")
            short = name.removesuffix(" m").removesuffix(" deg")
            rows.append(row("map", f"{split} {source} {short}", float("nan") if value is None else value, unit))
    return rows


def family_sources(first_seed: int, seeds: int) -> tuple[str, ...]:
    return tuple(f"family:{f}:{first_seed + k}" for f in FAMILIES for k in range(seeds))


def summary_rows(figs: dict[str, dict], split: str) -> list[dict]:
    """Median, p90 and worst of every numeric figure over the family scenes of ``figs``."""
    fam = [f for s, f in figs.items() if s.startswith("family:")]
    rows = []
    for name in fam[0] if fam else []:
        vals = np.array([f[name] for f in fam if isinstance(f[name], (int, float))], float)
        if len(vals) == 0:
            continue
        low = name in LOWER_IS_WORSE
        stats = {
            "median": np.median(vals),
            "p90": np.percentile(vals, 10 if low else 90),
            "worst": vals.min() if low else vals.max(),
        }
        unit = "m" if name.endswith(" m") else ("deg" if name.endswith("deg") else "")
        short = name.removesuffix(" m").removesuffix(" deg")
        for stat, v in stats.items():
            rows.append(row("map", f"{split} families {short} {stat}", float(v), unit))
    return rows


def run(
    quick: bool = False, frames: int | None = None, test: bool = False, seeds: int = SEEDS, out: Path = OUT
) -> list[dict]:
    n = frames or (QUICK_FRAMES if quick else FRAMES)
    train = measure(BUILT_IN + family_sources(1, seeds), n, out / "train")
    rows = rows_of(train, "train") + summary_rows(train, "train")
    if test:
        held_out = measure(family_sources(1000, seeds), n, out / "test")
        rows += rows_of(held_out, "test") + summary_rows(held_out, "test")
    return rows


def _print(rows: list[dict]) -> None:
    from radarslam.environment import versions_line

    width = max(len(r["figure"]) for r in rows)
    for r in rows:
        v = r["value"]
        shown = v if isinstance(v, str) else ("nan" if v != v else f"{v:.4g}")
        print(f"{r['figure']:<{width}}  {shown:>24} {r['unit']}")
    print(f"environment: {versions_line()}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=FRAMES, help=f"frames of each scene (default {FRAMES})")
    ap.add_argument("--seeds", type=int, default=SEEDS, help=f"seeds per family (default {SEEDS})")
    ap.add_argument("--test", action="store_true", help="also the test seeds (>= 1000), once, at the end")
    ap.add_argument("--out", type=Path, default=OUT, help=f"the scenes' run folders (default {OUT})")
    args = ap.parse_args(argv)
    _print(run(frames=args.frames, test=args.test, seeds=args.seeds, out=args.out))
    return 0


if __name__ == "__main__":
    from radarslam.workers import exit_on_sigterm

    exit_on_sigterm()  # a stopped bench stops the radarslam processes it started
    sys.exit(main())
