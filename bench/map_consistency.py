"""How well a laser run's keyframe poses make the scans agree, next to the log's reference poses
(issue 18): the reference of the CARMEN logs is itself a SLAM result, so an ATE against it holds
its errors too; the scans' agreement judges both pose sets by the same data.

    python bench/map_consistency.py OUT        # OUT: a `radarslam run` folder of a laser log
    python bench/map_consistency.py OUT --refine iterations=3 odometry_cov_scale=100

(from the repository root: the run's ``summary.json`` names its log by the path it was given).

For each keyframe: its scan's points (as the back-end registered them) at its pose, each
point's distance to the nearest point of any other keyframe's scan (the keyframes within
``--window`` of it in sequence left out, so that a scan meets the other visits of its place, not
only its neighbours), within 0.5 m; the keyframe's median. Printed for the run's keyframe poses
(``graph.g2o``, the final ones) and the reference at the keyframe times: the median and mean
over keyframes (a lower figure is a sharper map) and the keyframe ATE. With ``--refine``: the
run's poses also through the map refinement (:func:`radarslam.backend.refine.
refine_keyframe_poses`, the ``refine`` config with those fields set) with the graph's odometry
factors, from a run made with ``--set refine.enabled=false`` (its ``graph.g2o`` holds the final
batch's poses), and its CPU seconds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from graph_check import edge_kinds, keyframe_ate, reference_at_keyframes
from scipy.spatial import cKDTree

from radarslam.backend.config import RefineConfig, RegistrationConfig
from radarslam.backend.g2o import read_g2o
from radarslam.backend.graph import GraphEdge
from radarslam.backend.refine import refine_keyframe_poses
from radarslam.backend.registration import downsample
from radarslam.datasets import open_log
from radarslam.geometry import transform_xy

#: distances beyond this (m) are no match: the point sees something the others did not
MATCH_M = 0.5
#: neighbours asked per point: enough that one outside the left-out window is among them
NEIGHBOURS = 40


def keyframe_scans(out: Path, min_range_m: float = 0.2) -> list[np.ndarray]:
    """Each keyframe's scan (robot frame), down-sampled as the registration prepares it."""
    s = json.loads((out / "summary.json").read_text())
    kt = np.asarray(s["keyframe_t"])
    frames = list(open_log(s["source"]))
    ft = np.array([f.t for f in frames])
    voxel = RegistrationConfig().voxel_size_m * 0.5
    scans = []
    for t in kt:
        p = frames[int(np.argmin(np.abs(ft - t)))].points
        ok = p["range"] >= min_range_m
        scans.append(downsample(np.column_stack([p["x"][ok], p["y"][ok]]), voxel))
    return scans


def medians(poses: np.ndarray, scans: list[np.ndarray], window: int) -> np.ndarray:
    """(K,) per keyframe the median distance of its points to the other keyframes' (NaN: none)."""
    world = [transform_xy(p, s) for p, s in zip(poses, scans)]
    owner = np.repeat(np.arange(len(world)), [len(w) for w in world])
    tree = cKDTree(np.concatenate(world))
    out = np.full(len(world), np.nan)
    for k, w in enumerate(world):
        d, j = tree.query(w, k=NEIGHBOURS, distance_upper_bound=MATCH_M)
        far = np.isfinite(d) & (np.abs(owner[np.minimum(j, len(owner) - 1)] - k) > window)
        nearest = np.where(far, d, np.inf).min(axis=1)
        if np.isfinite(nearest).any():
            out[k] = np.median(nearest[np.isfinite(nearest)])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--window", type=int, default=3, help="keyframes either side left out of a scan's map")
    ap.add_argument("--refine", nargs="*", default=None, help="KEY=VALUE fields of the refine config")
    a = ap.parse_args()
    ref = reference_at_keyframes(a.out)
    g = read_g2o(a.out / "graph.g2o")
    run = np.array([g.vertices[k] for k in sorted(g.vertices)])
    scans = keyframe_scans(a.out)
    sets = [("run", run), ("reference", ref)]
    if a.refine is not None:
        cfg = RefineConfig.model_validate({"enabled": True, **dict(kv.split("=", 1) for kv in a.refine)})
        kinds = edge_kinds(g.edges)
        odometry = [
            GraphEdge("odometry", e.i, e.j, np.asarray(e.measured), np.linalg.inv(e.information))
            for e, kind in zip(g.edges, kinds)
            if kind == "odometry"
        ]
        t0 = time.process_time()
        refined, _ = refine_keyframe_poses(run, scans, odometry, RegistrationConfig(), cfg)
        print(f"refined with {cfg.model_dump()}: {time.process_time() - t0:.2f} CPU s")
        sets.append(("refined", refined))
    for name, poses in sets:
        m = medians(poses, scans, a.window)
        print(
            f"{name:9s} point-to-map distance per keyframe: median {1e3 * np.nanmedian(m):.1f} mm, "
            f"mean {1e3 * np.nanmean(m):.1f} mm; keyframe ATE {keyframe_ate(poses, ref):.4f} m"
        )


if __name__ == "__main__":
    from radarslam.environment import versions_line

    main()
    print(f"environment: {versions_line()}")
