"""Occupied cells of a run's occupancy grid against its floor plan, for several hit widths
(docs/occupancy.md): ``python bench/occupancy_hit_width.py RUN_DIR``. The run's radar is taken
as the default RadarConfig with the default 0.15 m mount (the built-in scenarios)."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from radarslam.backend.config import OccupancyConfig
from radarslam.backend.occupancy import FREE, OCCUPIED, beam_models, build_occupancy
from radarslam.radar import RadarConfig

HIT_WIDTHS_BEAMS = (1.0, 0.25, 0.1)
MOUNT = (0.15, 0.0, 0.0)


def _distance_to_walls(p: np.ndarray, walls: list[dict]) -> np.ndarray:
    d = np.full(len(p), np.inf)
    for w in walls:
        a, b = np.asarray(w["from"], float), np.asarray(w["to"], float)
        t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1))
    return d


def main(run: str) -> None:
    z = np.load(f"{run}/map_points.npz")
    walls = json.load(open(f"{run}/floorplan.json"))["walls"]
    xy = np.column_stack([z["x"], z["y"]])
    for frac in HIT_WIDTHS_BEAMS:
        cfg = OccupancyConfig(hit_width_beams=frac)
        beams = beam_models(RadarConfig.default(), cfg)
        t0 = time.perf_counter()
        g = build_occupancy(xy, z["mode"], z["keyframe"], z["keyframe_poses"], MOUNT, beams, cfg)
        sec = time.perf_counter() - t0
        c = g.classes()
        row, col = np.nonzero(c == OCCUPIED)
        x0, y0 = g.origin_xy_m
        centres = np.column_stack([x0 + (col + 0.5) * g.resolution_m, y0 + (row + 0.5) * g.resolution_m])
        d = _distance_to_walls(centres, walls)
        print(
            f"hit_width_beams {frac}: {sec:.2f} s, occupied {len(d)} cells, median to wall {np.median(d):.3f} m, "
            f"> 0.3 m {100 * np.mean(d > 0.3):.1f} %, free {int((c == FREE).sum())} cells"
        )


if __name__ == "__main__":
    from radarslam.environment import versions_line

    main(sys.argv[1])
    print(f"environment: {versions_line()}")
