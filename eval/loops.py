"""Loop closures judged against ground truth: a closure the final batch kept is false when its
measured relative pose is further from the true one than the issue's bounds. No file I/O here
(``run`` reads the summary and the ground truth).

Conventions: a closure's ``delta`` is the pose of keyframe j in keyframe i (x_m, y_m, yaw_rad,
robot frame), as ``LoopClosure.delta``; the truth is ``between(T_world_robot_i, T_world_robot_j)``
of the ground truth at the keyframe times.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from radarslam.geometry import between

#: a closure is false when its relative pose is more than this far from the truth (m), ...
FALSE_TRANSLATION_M = 0.3
#: ... or more than this far in heading (deg); both from issue 16's acceptance criterion
FALSE_ROTATION_DEG = 3.0


def closure_error(delta: Sequence[float], T_i: np.ndarray, T_j: np.ndarray) -> tuple[float, float]:
    """(translation m, |heading| deg) of the measured ``delta`` against the true pose of j in i."""
    err = between(between(np.asarray(T_i, float), np.asarray(T_j, float)), np.asarray(delta, float))
    return float(math.hypot(err[0], err[1])), float(abs(math.degrees(err[2])))


def judge_loops(loops: Sequence[Mapping[str, Any]], gt_at_keyframes: np.ndarray) -> dict[str, Any]:
    """Count the kept closures and the false ones among them.

    Args:
        loops: ``summary.json`` entries with ``i``, ``j``, ``delta`` and ``kept`` (True / False,
            or None when the batch had no closure gate: such a closure stayed in the final graph
            under a robust kernel and counts as kept).
        gt_at_keyframes: (K, 3) ground-truth poses (x, y, yaw_rad) at the keyframe times; NaN
            where the ground truth does not reach.

    Returns:
        ``{"kept", "false", "false_pairs": [[i, j], ...], "unjudged", "closures": [{i, j, kept,
        error_m, error_deg, false}]}``; ``unjudged`` counts kept closures without a measured
        delta or without ground truth at both keyframes (never counted false).
    """
    gt = np.asarray(gt_at_keyframes, float).reshape(-1, 3)
    kept = false = unjudged = 0
    false_pairs: list[list[int]] = []
    closures: list[dict[str, Any]] = []
    for lc in loops:
        i, j, in_graph = int(lc["i"]), int(lc["j"]), lc.get("kept") is not False
        entry: dict[str, Any] = {"i": i, "j": j, "kept": in_graph, "error_m": None, "error_deg": None, "false": None}
        closures.append(entry)
        if not in_graph:
            continue
        kept += 1
        delta = lc.get("delta")
        if delta is None or max(i, j) >= len(gt) or not np.all(np.isfinite(gt[[i, j]])):
            unjudged += 1
            continue
        entry["error_m"], entry["error_deg"] = closure_error(delta, gt[i], gt[j])
        entry["false"] = entry["error_m"] > FALSE_TRANSLATION_M or entry["error_deg"] > FALSE_ROTATION_DEG
        if entry["false"]:
            false += 1
            false_pairs.append([i, j])
    return {"kept": kept, "false": false, "false_pairs": false_pairs, "unjudged": unjudged, "closures": closures}
