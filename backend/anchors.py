"""Which keyframes a scan-to-map registration actually matched: the anchors of its factors.

kiss-icp's local map keeps the first points that reach each voxel (up to its per-voxel cap)
and drops voxels beyond its range, so a wall or a door frame mapped twenty metres back is
still held by the points of the keyframe that first saw it. A registration factor from the
keyframe ``lag`` back (``graph.registration_anchor: lag``) ties keyframe k only to that
neighbour, and along a corridor the graph then follows the odometry between them. With
``graph.registration_anchor: matched`` the factor starts from the keyframe(s) whose map
points the scan's inliers landed on: between(pose at which anchor a's scan entered the map,
T_map_scan of k) is the alignment of k against a's own points, whatever the graph did since.

:class:`MapOrigins` mirrors the map's points with the keyframe that inserted each one (the
map's points are a subset of the inserted ones, bit for bit up to the transform's rounding);
:func:`matched_anchors` turns the matched keyframes' counts into the factors' anchors and
their shares of the registration's information.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from radarslam.geometry import transform_xy, wrap_angle

#: a map point is the inserted point it coincides with within this (m): kiss-icp transforms
#: the scan in C++ and this module in numpy, which differ by rounding only
SAME_POINT_M = 1e-6


class MapOrigins:
    """The points each keyframe inserted into the registration map (world frame), and the
    pose it inserted them at; keyframes whose points all lie beyond ``max_range_m`` of the
    newest insertion are dropped (the map has dropped them too)."""

    def __init__(self, max_range_m: float):
        self.max_range_m = float(max_range_m)
        self.points: dict[int, np.ndarray] = {}
        self.poses: dict[int, np.ndarray] = {}

    def add(self, k: int, src_xy: np.ndarray, pose: np.ndarray) -> None:
        """Keyframe k's scan (robot frame) entered the map at ``pose`` (T_map_scan)."""
        pose = np.asarray(pose, dtype=float).copy()
        self.poses[k] = pose
        if len(src_xy):
            self.points[k] = transform_xy(pose, np.asarray(src_xy, float))
        origin = pose[:2]
        for a in [a for a, p in self.points.items() if np.min(np.hypot(*(p - origin).T)) > self.max_range_m]:
            del self.points[a]

    def matched_counts(self, map_xy: np.ndarray, scan_xy: np.ndarray, inlier_m: float) -> dict[int, int]:
        """{keyframe: how many of the scan's points (world frame, at the registered pose) have
        their nearest map point within ``inlier_m`` among that keyframe's points}."""
        if not self.points or not len(map_xy) or not len(scan_xy):
            return {}
        ks = np.concatenate([np.full(len(p), a) for a, p in self.points.items()])
        pts = np.vstack(list(self.points.values()))
        d, j = cKDTree(pts).query(map_xy, k=1, distance_upper_bound=SAME_POINT_M)
        known = np.isfinite(d)
        if not np.any(known):
            return {}
        owner = ks[j[known]]
        d, i = cKDTree(map_xy[known]).query(scan_xy, k=1, distance_upper_bound=inlier_m)
        hit = owner[i[np.isfinite(d)]]
        a, n = np.unique(hit, return_counts=True)
        return {int(x): int(c) for x, c in zip(a, n)}


def matched_anchors(
    counts: dict[int, int],
    poses: dict[int, np.ndarray],
    pose: np.ndarray,
    min_share: float,
    max_anchors: int,
    max_rotation_rad: float,
) -> list[tuple[int, float]]:
    """[(anchor, weight)]: the keyframes that hold at least ``min_share`` of the matched points
    (most matched first, at most ``max_anchors``, the anchor's insertion heading within
    ``max_rotation_rad`` of ``pose``), each weighted by its share among those kept (the
    weights sum to 1: the registration's information is split, not repeated). Empty when
    none qualifies."""
    total = sum(counts.values())
    if total <= 0:
        return []
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    kept = [
        (a, n)
        for a, n in ranked
        if n >= min_share * total and abs(float(wrap_angle(poses[a][2] - pose[2]))) <= max_rotation_rad
    ][:max_anchors]
    n_kept = sum(n for _, n in kept)
    return [(a, n / n_kept) for a, n in kept]
