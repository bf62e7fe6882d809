"""Map figures of the family runs that ``bench/bench_families.py`` made, with the map stage's
ghost removal replayed by this tree's code on each run's stored map points
(``map_points.npz``: the kept points and the removed ones, so the replay starts from the same
points; the wall fit's random draws fall on other points than in the run, so the run's own
figures differ, and so do the replay's on runs made by other code: their kept / removed split
orders the points otherwise; docs/ghosts.md). Compare two codes on the same runs. Per scene:
the floor-plan ghost share (kept points over 0.3 m from
every wall and object), the length-weighted wall slope, the point-to-wall median and the largest
far-wall offset; then median, p90 and worst over the split. The point logs carry no simulator
labels, so static kept is not scored here (``bench/bench_map.py`` scores it on 400-frame runs).

``python bench/map_families.py [--split train|test] [--frames 2000]`` after ``python
bench/bench_families.py --frames 2000 --split SPLIT``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from ghost_replay import stored_points

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "out" / "bench_families"


def _source(run: Path) -> str:
    """The run's point log: the path its summary names, or the same log in this tree's cache
    (a run made in another checkout)."""
    source = Path(json.loads((run / "summary.json").read_text())["source"])
    local = REPO / "out" / "bench_families_points" / source.parent.name / source.name
    return str(source if source.exists() or not local.exists() else local)


def replayed_figures(run: Path) -> dict[str, float]:
    """The map figures of one run's points after this code's consistency filter and ghost
    removal, on the run's keyframe poses."""
    from radarslam.backend.config import PipelineConfig
    from radarslam.backend.ghosts import KEPT, GhostContext, ghost_removal
    from radarslam.backend.mapping import consistent
    from radarslam.backend.occupancy import beam_models
    from radarslam.datasets import open_log
    from radarslam.eval import map_quality as mq

    log = open_log(_source(run), with_cubes=False)
    xy, mode, kf, poses = stored_points(run)
    cfg = PipelineConfig()
    ctx = GhostContext(log.radar_mount, beam_models(log.radar_config, cfg.occupancy), cfg.occupancy, cfg.ghosts)
    kept = consistent(xy, kf, cfg.map)
    sel = np.nonzero(kept)[0]
    kept[sel] = ghost_removal(xy[sel], mode[sel], kf[sel], poses, ctx)[0] == KEPT
    q = mq.map_quality(xy[kept], log.floorplan, start_xy=poses[0, :2])
    far_m = [abs(w["offset_m"]) for w in q["far_walls"] or []]
    return {
        "ghost %": 100.0 * float(np.mean(mq.nearest_structure_distance(xy[kept], log.floorplan) > mq.GHOST_DISTANCE_M)),
        "wall slope deg": float(q["slope_error_deg_weighted_abs"]),
        "pt-wall median m": float(q["distance"]["median_m"]),
        "far-wall max abs m": max(far_m) if far_m else float("nan"),
    }


def main(argv: list[str]) -> int:
    from radarslam.environment import versions_line

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("train", "test"), default="train")
    ap.add_argument("--frames", type=int, default=2000)
    args = ap.parse_args(argv)
    runs = sorted((RUNS / f"full_{args.frames}" / args.split).glob("family_*"))
    if not runs:
        print(f"no runs under {RUNS / f'full_{args.frames}' / args.split}: run bench/bench_families.py first")
        return 1
    figs = {}
    for run in runs:
        figs[run.name] = replayed_figures(run)
        print(f"{run.name:<34} " + "  ".join(f"{k} {v:.4g}" for k, v in figs[run.name].items()), flush=True)
    for name in next(iter(figs.values())):
        vals = np.array([f[name] for f in figs.values()], float)
        vals = vals[~np.isnan(vals)]
        if len(vals):
            stats = f"median {np.median(vals):.4g}, p90 {np.percentile(vals, 90):.4g}, worst {vals.max():.4g}"
            print(f"{args.split} {name}: {stats}")
    print(f"environment: {versions_line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
