"""Replay the map's ghost removal on one run's stored points with other ``ghosts`` settings.

``python bench/ghost_replay.py RUN SOURCE [JSON ...]``: RUN is a ``radarslam run`` folder (its
``map_points.npz`` holds the kept and the removed points), SOURCE the simulated source it ran
(labels by the simulator's scatterers, cached as RUN/labels_all.npy); each JSON is a partial
``ghosts`` config. Prints, per variant (the defaults first), the floor-plan ghost share after
removal, the share of static-structure points kept, the kept points' length-weighted wall slope,
point-to-wall median and far-wall offsets, and the removal per stage and label (docs/ghosts.md).
"""

from __future__ import annotations

import json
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


def load(run: Path, source: str):
    """All map points of the run (kept and removed), their mode, keyframe, the keyframe poses,
    the log and the points' labels."""
    z = np.load(run / "map_points.npz")
    xy = np.column_stack([np.r_[z["x"], z["removed_x"]], np.r_[z["y"], z["removed_y"]]])
    mode = np.r_[z["mode"].astype(str), z["removed_mode"].astype(str)]
    kf = np.r_[z["keyframe"], z["removed_keyframe"]]
    log = open_log(source, with_cubes=False)
    cache = run / "labels_all.npy"
    if cache.exists():
        labels = np.load(cache)
    else:
        labels = ml.label_map_points(xy, mode, kf, z["keyframe_poses"], z["keyframe_t"], log)
        np.save(cache, labels)
    return xy, mode, kf, z["keyframe_poses"], log, labels


def main(argv: list[str]) -> int:
    run, source = Path(argv[0]), argv[1]
    xy, mode, kf, poses, log, labels = load(run, source)
    far = mq.nearest_structure_distance(xy, log.floorplan) > mq.GHOST_DISTANCE_M
    cfg = PipelineConfig()
    beams = beam_models(log.radar_config, cfg.occupancy)
    cons = consistent(xy, kf, cfg.map)
    for variant in [{}] + [json.loads(a) for a in argv[2:]]:
        ctx = GhostContext(log.radar_mount, beams, cfg.occupancy, GhostConfig(**variant))
        code = np.where(cons, KEPT, CONSISTENCY).astype(np.int8)
        sel = np.nonzero(code == KEPT)[0]
        code[sel] = ghost_removal(xy[sel], mode[sel], kf[sel], poses, ctx)[0]
        sc = ml.removal_scores(labels, code)
        by_stage = {n: sc["labels"][n]["by_stage"] for n in ("static", "ghost", "unmatched")}
        q = mq.map_quality(xy[code == KEPT], log.floorplan, start_xy=poses[0, :2])
        offsets = " ".join(f"{w['offset_m']:+.3f}" for w in q["far_walls"]) or "-"
        print(
            f"{variant} ghost share {np.mean(far[code == KEPT]):.3f} static kept {sc['static_kept_share']:.3f} "
            f"wall slope {q['slope_error_deg_weighted_abs']:.2f} deg pt-wall median {q['distance']['median_m']:.3f} m "
            f"far walls {offsets} m ghost removed {sc['labels']['ghost']['recall'] or 0:.2f} "
            f"removed by stage {by_stage}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
