"""Replay the map's ghost removal on one run's points with other ``ghosts`` settings.

``python bench/ghost_replay.py RUN SOURCE [JSON ...]``: RUN is a ``radarslam run`` folder, SOURCE
the simulated source it ran (labels by the simulator's scatterers, cached in RUN); each JSON is a
partial ``ghosts`` config. Prints, per variant (the run's own settings first), the floor-plan
ghost share after removal, the share of static-structure points kept, the kept points'
length-weighted wall slope, point-to-wall median and far-wall offsets, and the removal per stage
and label (docs/ghosts.md).

The points come from RUN/build_map_args.pkl when the run was made with ``--record`` (the map
stage's own arguments, in its order: the replay of the run's settings gives the run's figures
exactly), else from RUN/map_points.npz (kept points first, then the removed: the wall fit's
random draws fall on other points, so even the defaults give somewhat other figures).

``python bench/ghost_replay.py --record SOURCE RUN [radarslam run options]`` makes such a run:
``radarslam run SOURCE -o RUN ...`` with the map stage's arguments pickled into RUN.

``python bench/ghost_replay.py --true-poses RUN SOURCE [JSON ...]`` prints, per variant, the map
figures of the same kept points re-projected with their keyframes' true poses as well: what is
left of a figure then is the points' own (ranges, azimuths, the removal), the rest the trajectory's.
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path

import numpy as np

from radarslam.backend.config import GhostConfig, PipelineConfig
from radarslam.backend.ghosts import CONSISTENCY, KEPT, GhostContext, ghost_removal
from radarslam.backend.mapping import consistent
from radarslam.backend.occupancy import beam_models
from radarslam.datasets import open_log
from radarslam.eval import map_labels as ml
from radarslam.eval import map_quality as mq
from radarslam.geometry import between, transform_xy

ARGS_FILE = "build_map_args.pkl"


def record(source: str, run: Path, options: list[str]) -> int:
    """``radarslam run SOURCE -o RUN OPTIONS`` with ``build_map``'s arguments pickled into RUN."""
    import radarslam.backend.pipeline as pipeline
    from radarslam.cli import main as cli_main

    build_map = pipeline.build_map

    def recording(*args, **kwargs):
        run.mkdir(parents=True, exist_ok=True)
        (run / ARGS_FILE).write_bytes(pickle.dumps((args, kwargs)))
        return build_map(*args, **kwargs)

    pipeline.build_map = recording
    sys.argv = ["radarslam", "run", source, "-o", str(run), *options]
    try:
        cli_main()
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def _from_args(run: Path):
    """The map stage's points in its order, their mode, keyframe, the poses, the map config and
    the run's ghost context."""
    (scans, modes, poses, map_cfg, ctx), _ = pickle.loads((run / ARGS_FILE).read_bytes())
    xy, mode, kf = [], [], []
    for k, (s, m) in enumerate(zip(scans, modes)):
        if k < len(poses) and len(s):
            xy.append(transform_xy(poses[k], s))
            mode.append(np.asarray(m))
            kf.append(np.full(len(s), k))
    return np.concatenate(xy), np.concatenate(mode), np.concatenate(kf), poses, map_cfg, ctx


def stored_points(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """RUN/map_points.npz's points, the kept ones first and then the removed ones (N, 2), their
    mode and keyframe (N,), and the keyframe poses (K, 3)."""
    z = np.load(run / "map_points.npz")
    xy = np.column_stack([np.r_[z["x"], z["removed_x"]], np.r_[z["y"], z["removed_y"]]])
    mode = np.r_[z["mode"].astype(str), z["removed_mode"].astype(str)]
    return xy, mode, np.r_[z["keyframe"], z["removed_keyframe"]], z["keyframe_poses"]


def load(run: Path, source: str):
    """All map points of the run (kept and removed), their mode, keyframe, the keyframe poses,
    the map config, the run's ghost context (None: defaults), the log and the points' labels."""
    z = np.load(run / "map_points.npz")
    log = open_log(source, with_cubes=False)
    if (run / ARGS_FILE).exists():
        xy, mode, kf, poses, map_cfg, ctx = _from_args(run)
        cache = run / "labels_args.npy"
    else:
        xy, mode, kf, poses = stored_points(run)
        map_cfg, ctx = PipelineConfig().map, None
        cache = run / "labels_all.npy"
    if cache.exists():
        labels = np.load(cache)
    else:
        labels = ml.match_map_points(xy, mode, kf, poses, z["keyframe_t"], log)[0]
        np.save(cache, labels)
    return xy, mode, kf, poses, map_cfg, ctx, log, labels


def true_keyframe_poses(run: Path, log) -> np.ndarray:
    """(K, 3) the ground truth at the run's keyframe times (summary.json ``keyframe_t``)."""
    kt = np.asarray(json.loads((run / "summary.json").read_text())["keyframe_t"], float)
    return log.ground_truth.poses_at(kt)


def reprojected(xy: np.ndarray, keyframe: np.ndarray, poses: np.ndarray, other: np.ndarray) -> np.ndarray:
    """World points (N, 2) of keyframes posed at ``poses`` (K, 3), as the keyframes posed at
    ``other`` (K, 3) would have put them."""
    out = np.array(xy, float)
    for k in np.unique(keyframe):
        sel = keyframe == k
        out[sel] = transform_xy(other[k], transform_xy(between(poses[k], np.zeros(3)), xy[sel]))
    return out


def _figures(xy: np.ndarray, log, start_xy: np.ndarray) -> str:
    q = mq.map_quality(xy, log.floorplan, start_xy=start_xy)
    offsets = " ".join(f"{w['offset_m']:+.3f}" for w in q["far_walls"]) or "-"
    return (
        f"wall slope {q['slope_error_deg_weighted_abs']:.2f} deg "
        f"(2 m fits {q['slope_error_deg_extent_weighted_abs'] or float('nan'):.2f}) "
        f"pt-wall median {q['distance']['median_m']:.4f} m "
        f"far walls {offsets} m"
    )


def main(argv: list[str]) -> int:
    if argv and argv[0] == "--record":
        return record(argv[1], Path(argv[2]), argv[3:])
    with_truth = bool(argv) and argv[0] == "--true-poses"
    argv = argv[1:] if with_truth else argv
    run, source = Path(argv[0]), argv[1]
    xy, mode, kf, poses, map_cfg, ctx, log, labels = load(run, source)
    far = mq.nearest_structure_distance(xy, log.floorplan) > mq.GHOST_DISTANCE_M
    if ctx is None:
        cfg = PipelineConfig()
        ctx = GhostContext(log.radar_mount, beam_models(log.radar_config, cfg.occupancy), cfg.occupancy, GhostConfig())
    base = ctx.ghosts.model_dump()
    cons = consistent(xy, kf, map_cfg)
    for variant in [{}] + [json.loads(a) for a in argv[2:]]:
        c = GhostContext(ctx.radar_mount, ctx.beams, ctx.occupancy, GhostConfig(**{**base, **variant}))
        code = np.where(cons, KEPT, CONSISTENCY).astype(np.int8)
        sel = np.nonzero(code == KEPT)[0]
        code[sel] = ghost_removal(xy[sel], mode[sel], kf[sel], poses, c)[0]
        sc = ml.removal_scores(labels, code)
        by_stage = {n: sc["labels"][n]["by_stage"] for n in ("static", "ghost", "unmatched")}
        kept = code == KEPT
        print(
            f"{variant} ghost share {np.mean(far[kept]):.4f} static kept {sc['static_kept_share']:.4f} "
            f"{_figures(xy[kept], log, poses[0, :2])} ghost removed {sc['labels']['ghost']['recall'] or 0:.2f} "
            f"removed by stage {by_stage}",
            flush=True,
        )
        if with_truth:
            truth = true_keyframe_poses(run, log)
            moved = reprojected(xy[kept], kf[kept], poses, truth)
            print(f"{variant} with the true keyframe poses: {_figures(moved, log, poses[0, :2])}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
