"""Objects in the map: DBSCAN clusters of the map points that lie on no wall (the seed paper's
suggestion), each with its centroid, extent and the keyframes that saw it.

DBSCAN here is the textbook one on a KD-tree (scipy): a core point has ``min_points`` points
(itself included) within ``eps_m``; connected cores form a cluster; a non-core point within
``eps_m`` of a core joins that core's cluster; the rest is noise (-1). No file I/O here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

NOISE = -1


@dataclass(frozen=True)
class MapObject:
    centroid_xy_m: tuple[float, float]  # world frame
    #: axis-aligned extent in the world frame (m): max - min of the cluster's points in x and y
    extent_xy_m: tuple[float, float]
    n_points: int
    keyframes: tuple[int, ...]  # keyframes whose points the cluster holds, ascending

    def as_dict(self) -> dict:
        return {
            "centroid_xy_m": list(self.centroid_xy_m),
            "extent_xy_m": list(self.extent_xy_m),
            "n_points": self.n_points,
            "keyframes": list(self.keyframes),
        }


def dbscan(xy: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """(N,) cluster index of each point (N, 2), ``NOISE`` for noise; clusters numbered from 0 in
    the order of their first point."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    out = np.full(n, NOISE, dtype=np.int64)
    if n == 0:
        return out
    tree = cKDTree(xy)
    pairs = tree.query_pairs(eps_m, output_type="ndarray")
    counts = np.bincount(pairs.ravel(), minlength=n) + 1
    core = counts >= min_points
    both = core[pairs[:, 0]] & core[pairs[:, 1]]
    cp = pairs[both]
    graph = coo_matrix((np.ones(len(cp)), (cp[:, 0], cp[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    out[core] = comp[core]
    # border points: the cluster of a core neighbour (the first one found, as DBSCAN does):
    # per border point its first pair with a core point, in the order of ``pairs``
    mixed = pairs[core[pairs[:, 0]] != core[pairs[:, 1]]]
    a_core = core[mixed[:, 0]]
    border = np.where(a_core, mixed[:, 1], mixed[:, 0])
    border_u, first = np.unique(border, return_index=True)
    out[border_u] = comp[np.where(a_core, mixed[:, 0], mixed[:, 1])[first]]
    # renumber 0.. in order of first appearance
    labelled = out >= 0
    _, first, inv = np.unique(out[labelled], return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))
    out[labelled] = rank[inv]
    return out


def cluster_objects(xy: np.ndarray, keyframe: np.ndarray, lab: np.ndarray) -> list[MapObject]:
    """Objects from map points (N, 2), their keyframe indices (N,) and cluster indices (N,), as
    :func:`dbscan` numbers them: one object per cluster."""
    objs = []
    for c in range(int(lab.max()) + 1 if len(lab) else 0):
        pts = xy[lab == c]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        objs.append(
            MapObject(
                centroid_xy_m=(float(pts[:, 0].mean()), float(pts[:, 1].mean())),
                extent_xy_m=(float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                n_points=int(len(pts)),
                keyframes=tuple(int(k) for k in np.unique(keyframe[lab == c])),
            )
        )
    return objs
