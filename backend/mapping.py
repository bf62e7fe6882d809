"""The map: every keyframe's stationary points re-projected with the optimised poses, isolated
points (seen by one keyframe only, like most multipath ghosts) removed by a multi-keyframe
consistency check, then ghosts behind surfaces and clutter in free space removed
(:mod:`radarslam.backend.ghosts`), optionally clustered into objects (scipy DBSCAN-like via
open3d). The removed points are kept apart with the stage that removed them, so that the removal
can be scored. No file I/O here: :mod:`radarslam.backend.runner` writes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import MapConfig
from radarslam.backend.ghosts import CONSISTENCY, KEPT, GhostContext, ghost_removal
from radarslam.geometry import transform_xy


@dataclass
class MapPoints:
    xy: np.ndarray  # (N, 2) world frame, m
    mode: np.ndarray  # (N,) str
    keyframe: np.ndarray  # (N,) int
    cluster: np.ndarray | None = None  # (N,) int, -1 = noise
    n_raw: int = 0  # before the consistency filter
    #: the points the filters removed (world frame, m), their mode, keyframe and removal code
    #: (radarslam.backend.ghosts: CONSISTENCY, BEHIND_SURFACE, FREE_SPACE)
    removed_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    removed_mode: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="U5"))
    removed_keyframe: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    removed_by: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))


def consistent(xy: np.ndarray, keyframe: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """(N,) bool: points of at least ``min_keyframes`` distinct keyframes (itself included) lie
    within ``consistency_radius_m``."""
    if cfg.min_keyframes <= 1 or len(xy) == 0:
        return np.ones(len(xy), bool)
    neigh = cKDTree(xy).query_ball_point(xy, cfg.consistency_radius_m)
    return np.array([len(set(keyframe[nb].tolist())) >= cfg.min_keyframes for nb in neigh], dtype=bool)


def build_map(
    scans: list[np.ndarray],
    modes: list[np.ndarray],
    poses: np.ndarray,
    cfg: MapConfig,
    ghosts: GhostContext | None = None,
) -> MapPoints:
    """Re-project keyframe scans (robot frame, (N_k, 2)) with poses (K, 3); keep the consistent
    points (:func:`consistent`), then, with ``ghosts``, those the ghost tests keep."""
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
    code = np.where(consistent(xy_a, kf_a, cfg), KEPT, CONSISTENCY).astype(np.int8)
    if ghosts is not None:
        sel = np.nonzero(code == KEPT)[0]
        code[sel] = ghost_removal(xy_a[sel], md_a[sel], kf_a[sel], poses, ghosts)
    keep = code == KEPT
    mp = MapPoints(xy_a[keep], md_a[keep], kf_a[keep], None, len(xy_a))
    mp.removed_xy, mp.removed_mode, mp.removed_keyframe = xy_a[~keep], md_a[~keep], kf_a[~keep]
    mp.removed_by = code[~keep]
    if cfg.cluster and keep.any():
        mp.cluster = _clusters(mp.xy, cfg)
    return mp


def _clusters(xy: np.ndarray, cfg: MapConfig) -> np.ndarray:
    from radarslam.o3d import import_open3d

    o3d = import_open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([xy, np.zeros(len(xy))])))
    return np.asarray(pc.cluster_dbscan(eps=cfg.cluster_eps_m, min_points=cfg.cluster_min_points))
