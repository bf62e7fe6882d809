"""The map's objects (``objects.json``, DBSCAN clusters of the points on no wall) against the
floor plan's objects: found, missed, centroid error. No file I/O here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from radarslam.types import FloorPlan

#: a cluster matches a floor-plan object when its centroid lies within the object's half
#: diagonal plus this (m): the map sees an object's faces, not its inside
MATCH_MARGIN_M = 0.3


def match_objects(centroids_xy_m: np.ndarray, fp: FloorPlan) -> dict[str, Any]:
    """Each floor-plan object takes the nearest cluster centroid ((M, 2), world frame, m) within
    its match distance, each cluster at most once (nearest pairs first)."""
    c = np.asarray(centroids_xy_m, float).reshape(-1, 2)
    objs = list(fp.objects)
    pairs = []
    for i, (_kind, centre, size, _yaw) in enumerate(objs):
        reach = 0.5 * float(np.hypot(*size)) + MATCH_MARGIN_M
        for j in range(len(c)):
            d = float(np.hypot(*(c[j] - np.asarray(centre, float))))
            if d <= reach:
                pairs.append((d, i, j))
    used_i, used_j, per = set(), set(), {}
    for d, i, j in sorted(pairs):
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            per[i] = (j, d)
    entries = [
        {
            "kind": kind,
            "center": [float(v) for v in centre],
            "found": i in per,
            "cluster": per[i][0] if i in per else None,
            "centroid_error_m": per[i][1] if i in per else None,
        }
        for i, (kind, centre, _size, _yaw) in enumerate(objs)
    ]
    errors = [e["centroid_error_m"] for e in entries if e["found"]]
    return {
        "objects": entries,
        "found": len(per),
        "missed": len(objs) - len(per),
        "clusters": len(c),
        "unmatched_clusters": len(c) - len(used_j),
        "centroid_error_m_median": float(np.median(errors)) if errors else None,
    }
