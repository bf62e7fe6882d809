"""The map: every keyframe's stationary points re-projected with the optimised poses, isolated
points (seen by one keyframe only, like most multipath ghosts) removed by a multi-keyframe
consistency check, optionally clustered into objects (scipy DBSCAN-like via open3d). No file
I/O here: :mod:`radarslam.backend.runner` writes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import MapConfig
from radarslam.geometry import transform_xy


@dataclass
class MapPoints:
    xy: np.ndarray  # (N, 2) world frame, m
    mode: np.ndarray  # (N,) str
    keyframe: np.ndarray  # (N,) int
    cluster: np.ndarray | None = None  # (N,) int, -1 = noise
    n_raw: int = 0  # before the consistency filter


def build_map(scans: list[np.ndarray], modes: list[np.ndarray], poses: np.ndarray, cfg: MapConfig) -> MapPoints:
    """Re-project keyframe scans (robot frame, (N_k, 2)) with poses (K, 3); keep a point when
    points of at least ``min_keyframes`` distinct keyframes (itself included) lie within
    ``consistency_radius_m``."""
    xy, md, kf = [], [], []
    for k, (s, m) in enumerate(zip(scans, modes)):
        if k >= len(poses) or len(s) == 0:
            continue
        xy.append(transform_xy(poses[k], s))
        md.append(np.asarray(m))
        kf.append(np.full(len(s), k))
    if not xy:
        return MapPoints(np.zeros((0, 2)), np.zeros(0, dtype="U5"), np.zeros(0, dtype=int))
    xy_a, md_a, kf_a = np.concatenate(xy), np.concatenate(md), np.concatenate(kf)
    n_raw = len(xy_a)
    if cfg.min_keyframes > 1:
        tree = cKDTree(xy_a)
        neigh = tree.query_ball_point(xy_a, cfg.consistency_radius_m)
        keep = np.array([len(set(kf_a[nb].tolist())) >= cfg.min_keyframes for nb in neigh], dtype=bool)
        xy_a, md_a, kf_a = xy_a[keep], md_a[keep], kf_a[keep]
    mp = MapPoints(xy_a, md_a, kf_a, None, n_raw)
    if cfg.cluster and len(xy_a):
        from radarslam.o3d import import_open3d

        o3d = import_open3d()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([xy_a, np.zeros(len(xy_a))])))
        mp.cluster = np.asarray(pc.cluster_dbscan(eps=cfg.cluster_eps_m, min_points=cfg.cluster_min_points))
    return mp
