"""The map: every keyframe's stationary points re-projected with the optimised poses, isolated
points (seen by one keyframe only, like most multipath ghosts) removed by a multi-keyframe
consistency check, then ghosts behind surfaces and clutter in free space removed
(:mod:`radarslam.backend.ghosts`), and the points on no fitted wall clustered into objects
(:mod:`radarslam.backend.objects`). The removed points are kept apart with the stage that
removed them, so that the removal can be scored. No file I/O here: :mod:`radarslam.backend.runner` writes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import GhostConfig, MapConfig
from radarslam.backend.ghosts import CONSISTENCY, KEPT, GhostContext, fit_walls, ghost_removal, near_walls
from radarslam.backend.objects import NOISE, MapObject, cluster_objects, dbscan
from radarslam.geometry import transform_xy

#: neighbours the consistency check asks for first (a keyframe's down-sampled scan holds about
#: a dozen points within the radius; more are asked for the few points that need them)
CONSISTENCY_NEIGHBOURS = 16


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
    #: DBSCAN clusters of the points on no fitted wall (None: clustering off)
    objects: list[MapObject] | None = None


def consistent(xy: np.ndarray, keyframe: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """(N,) bool: points of at least ``min_keyframes`` distinct keyframes (itself included) lie
    within ``consistency_radius_m``."""
    if cfg.min_keyframes <= 1 or len(xy) == 0:
        return np.ones(len(xy), bool)
    tree = cKDTree(xy)
    kf = np.append(np.asarray(keyframe, dtype=np.int64), -1)  # -1: the tree's "no neighbour"
    out = np.zeros(len(xy), bool)
    todo = np.arange(len(xy))
    k = CONSISTENCY_NEIGHBOURS
    # the k nearest decide a point when they hold enough keyframes or reach beyond the radius;
    # the few still open (more than k points of few keyframes within the radius) ask for more
    while len(todo):
        k = min(k, len(xy))
        d, idx = tree.query(xy[todo], k=k, distance_upper_bound=cfg.consistency_radius_m)
        idx = idx.reshape(len(todo), k)
        ks = np.sort(kf[idx], axis=1)
        distinct = (ks[:, :1] >= 0).sum(axis=1) + ((ks[:, 1:] != ks[:, :-1]) & (ks[:, 1:] >= 0)).sum(axis=1)
        out[todo] = distinct >= cfg.min_keyframes
        open_ = (distinct < cfg.min_keyframes) & np.isfinite(d.reshape(len(todo), k)[:, -1]) & (k < len(xy))
        todo, k = todo[open_], 2 * k
    return out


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
    walls = None
    if ghosts is not None:
        sel = np.nonzero(code == KEPT)[0]
        code[sel], walls = ghost_removal(xy_a[sel], md_a[sel], kf_a[sel], poses, ghosts)
    keep = code == KEPT
    mp = MapPoints(xy_a[keep], md_a[keep], kf_a[keep], None, len(xy_a))
    mp.removed_xy, mp.removed_mode, mp.removed_keyframe = xy_a[~keep], md_a[~keep], kf_a[~keep]
    mp.removed_by = code[~keep]
    if cfg.cluster and keep.any():
        walls_cfg = ghosts.ghosts if ghosts else GhostConfig()
        mp.cluster, mp.objects = map_objects(mp.xy, mp.keyframe, poses, cfg, walls_cfg, walls)
    return mp


def map_objects(
    xy: np.ndarray,
    keyframe: np.ndarray,
    poses: np.ndarray,
    cfg: MapConfig,
    walls_cfg: GhostConfig,
    walls: np.ndarray | None = None,
) -> tuple[np.ndarray, list[MapObject]]:
    """(N,) cluster index of each map point (``NOISE`` on walls and for noise) and the objects:
    DBSCAN of the points farther than ``walls_cfg.wall_band_m`` from every wall, the ``walls``
    (L, 4) the ghost removal fitted, or (None) walls fitted here to ``xy``."""
    if walls is None:
        walls = fit_walls(xy, walls_cfg, np.asarray(poses, float).reshape(-1, 3)[:, :2])
    off_wall = ~near_walls(xy, walls, walls_cfg.wall_band_m)
    cluster = np.full(len(xy), NOISE, dtype=np.int64)
    lab = dbscan(xy[off_wall], cfg.cluster_eps_m, cfg.cluster_min_points)
    cluster[off_wall] = lab
    return cluster, cluster_objects(xy[off_wall], keyframe[off_wall], lab)
