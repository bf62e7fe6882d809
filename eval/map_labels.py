"""Ghost and clutter removal scored with the simulator's labels as the judge.

A map point does not carry a label: the front-end's detections are matched, here, to the
simulator's labelled scatterers (``radarslam.types.LABELS``). Each map point of keyframe ``k`` is
taken into that keyframe's sensor frame (through its optimised pose and the radar mount, so that
SLAM drift does not enter); the scatterers of the frames the keyframe accumulated are taken into
the same frame through the true poses. The point takes the label of its nearest scatterer of the
same mode in (range / range resolution, azimuth / beam width) units, when that is within 1; else it
is ``UNMATCHED`` (noise, sidelobes, smearing). Static ghosts (mirror images of static objects
across static walls) are fixed in the world, so a few frames a keyframe stand for all of them
(``LabelConfig.frames_per_keyframe``).

Removal is then scored per label: ``removed`` / ``kept`` counts, ``recall`` (the share of the
label's points removed) and ``precision`` (the share of all removed points that carry the label);
overall, ghosts, movers and unmatched points are the ones to remove.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from radarslam.eval.io import frames_at
from radarslam.geometry import between, compose, transform_xy
from radarslam.types import LABEL_GHOST, LABEL_MOVER, LABELS

#: label of a map point with no scatterer within the resolution cell
UNMATCHED = -1
#: the labels a removal should take out (clutter), the rest it should keep
CLUTTER_LABELS = (LABEL_GHOST, LABEL_MOVER, UNMATCHED)
#: names of ``MapPoints.removed_by`` codes (radarslam.backend.ghosts), in code order
REMOVAL_STAGES = ("kept", "consistency", "behind_surface", "free_space")


@dataclass(frozen=True)
class LabelConfig:
    #: scatterer frames sampled per keyframe (evenly over its frames; 0: all of them)
    frames_per_keyframe: int = 4
    #: match tolerance in resolution cells (range resolution x -3 dB beam width of the mode)
    match_cells: float = 1.0


def keyframe_frames(frame_times_s: np.ndarray, keyframe_t: np.ndarray, n_sample: int) -> list[np.ndarray]:
    """Frame indices each keyframe accumulated (times in (t_{k-1}, t_k]), ``n_sample`` of them
    spread evenly (0: all)."""
    out = []
    prev = -np.inf
    for t_k in keyframe_t:
        idx = np.nonzero((frame_times_s > prev + 1e-9) & (frame_times_s <= t_k + 1e-9))[0]
        if n_sample > 0 and len(idx) > n_sample:
            idx = idx[np.linspace(0, len(idx) - 1, n_sample).round().astype(int)]
        out.append(idx)
        prev = t_k
    return out


def _polar(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.hypot(xy[:, 0], xy[:, 1]), np.arctan2(xy[:, 1], xy[:, 0])


def match_keyframe(
    xy_sensor: np.ndarray,
    mode: np.ndarray,
    scatterers: list[tuple[np.ndarray, np.ndarray]],
    resolution: dict[str, tuple[float, float]],
    cfg: LabelConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels of one keyframe's points (sensor frame of the keyframe, (N, 2)) from scatterer sets
    ``(SCATTERER_DTYPE array, (M, 2) xy in the same frame)``, and the matched scatterer's position
    (N, 2) in that frame (NaN where unmatched); ``resolution`` maps a mode to (range resolution m,
    azimuth resolution rad)."""
    out = np.full(len(xy_sensor), UNMATCHED, dtype=np.int8)
    where = np.full((len(xy_sensor), 2), np.nan)
    if not scatterers or len(xy_sensor) == 0:
        return out, where
    sc = np.concatenate([s for s, _ in scatterers])
    sxy = np.concatenate([p for _, p in scatterers])
    s_r, s_a = _polar(sxy)
    p_r, p_a = _polar(xy_sensor)
    for name in np.unique(mode):
        sel = mode == name
        use = np.ones(len(sc), bool) if name not in resolution else sc["mode"] == name
        if name not in resolution:  # "both": either mode's scatterers, the sharper cell
            dr, da = (min(v) for v in zip(*resolution.values()))
        else:
            dr, da = resolution[name]
        if not use.any():
            continue
        tree = cKDTree(np.column_stack([s_r[use] / dr, s_a[use] / da]))
        d, i = tree.query(np.column_stack([p_r[sel] / dr, p_a[sel] / da]), distance_upper_bound=cfg.match_cells)
        ok = np.isfinite(d)
        lab = np.full(int(sel.sum()), UNMATCHED, dtype=np.int8)
        lab[ok] = sc["label"][use][i[ok]]
        out[sel] = lab
        at = np.full((int(sel.sum()), 2), np.nan)
        at[ok] = sxy[use][i[ok]]
        where[sel] = at
    return out, where


def match_map_points(
    xy_world: np.ndarray,
    mode: np.ndarray,
    keyframe: np.ndarray,
    keyframe_poses: np.ndarray,
    keyframe_t: np.ndarray,
    log,
    cfg: LabelConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) int8 label of each map point (``LABELS`` index or ``UNMATCHED``), judged by the
    simulated log's scatterers (its frames' ``scatterers`` and ``T_world_robot_true``), and per
    point the true world position (N, 2) of the scatterer it was matched to (NaN where
    unmatched): where the simulator put what the point shows, whatever the map did with it."""
    from radarslam.backend.occupancy import radar_beam_width_rad

    cfg = cfg or LabelConfig()
    mount = np.asarray(log.radar_mount, float)
    resolution = {n: (m.range_resolution_m, radar_beam_width_rad(m)) for n, m in log.radar_config.modes.items()}
    frames = keyframe_frames(np.asarray(log.frame_times_s), np.asarray(keyframe_t), cfg.frames_per_keyframe)
    T_true = log.ground_truth.poses_at(keyframe_t)  # T_world_robot of each keyframe, true
    labels = np.full(len(xy_world), UNMATCHED, dtype=np.int8)
    where = np.full((len(xy_world), 2), np.nan)
    for k in np.unique(keyframe):
        if k < 0 or k >= len(frames) or k >= len(keyframe_poses):
            continue
        sel = keyframe == k
        S_slam = compose(keyframe_poses[k], mount)  # T_world_radar of the keyframe, as the map has it
        xy_sensor = transform_xy(between(S_slam, np.zeros(3)), xy_world[sel])
        S_true = compose(T_true[k], mount)
        sets = []
        for fr in frames_at(log, frames[k]):
            sc = fr.scatterers
            if sc is None or not len(sc) or fr.T_world_robot_true is None:
                continue
            T_f_radar = compose(fr.T_world_robot_true, mount)
            rel = between(S_true, T_f_radar)  # the frame's radar in the keyframe's radar frame
            sets.append((sc, transform_xy(rel, np.column_stack([sc["x"], sc["y"]]))))
        labels[sel], at = match_keyframe(xy_sensor, np.asarray(mode)[sel], sets, resolution, cfg)
        where[sel] = transform_xy(S_true, at)
    return labels, where


def label_name(code: int) -> str:
    return "unmatched" if code == UNMATCHED else LABELS[code]


def removal_scores(labels: np.ndarray, removed_by: np.ndarray) -> dict[str, Any]:
    """Precision / recall of removal per label and overall (clutter = ghost, mover, unmatched),
    for the whole filter chain and for each stage alone (``REMOVAL_STAGES``)."""
    labels = np.asarray(labels)
    removed_by = np.asarray(removed_by)
    removed = removed_by > 0
    n_removed = int(removed.sum())
    per_label = {}
    for code in list(range(len(LABELS))) + [UNMATCHED]:
        is_l = labels == code
        n = int(is_l.sum())
        r = int((is_l & removed).sum())
        per_label[label_name(code)] = {
            "points": n,
            "removed": r,
            "kept": n - r,
            "recall": r / n if n else None,
            "precision": r / n_removed if n_removed else None,
            "by_stage": {s: int((is_l & (removed_by == c)).sum()) for c, s in enumerate(REMOVAL_STAGES) if c > 0},
        }
    clutter = np.isin(labels, CLUTTER_LABELS)
    tp = int((clutter & removed).sum())
    n_static = per_label["static"]["points"]
    return {
        "points": int(len(labels)),
        "removed": n_removed,
        "labels": per_label,
        "precision": tp / n_removed if n_removed else None,
        "recall": tp / int(clutter.sum()) if clutter.any() else None,
        "static_kept_share": per_label["static"]["kept"] / n_static if n_static else None,
        "clutter_labels": [label_name(c) for c in CLUTTER_LABELS],
    }


def static_kept_by_plan_distance(labels: np.ndarray, removed_by: np.ndarray, far: np.ndarray) -> dict[str, Any]:
    """The static-structure points split by the floor plan: the share of those on it (``far``
    False: within the ghost distance of a wall or object) that the filters kept, and the share of
    static points off it. The labeller's cell is a beam width wide, so a wall's detections smeared
    0.3-1 m off it in azimuth are labelled static while the floor-plan ghost share counts them as
    ghosts: both goals cannot be met on them, and the first figure shows what the filters do to
    the points a map should keep."""
    static = np.asarray(labels) == LABELS.index("static")
    far = np.asarray(far, bool)
    kept = np.asarray(removed_by) == 0
    on_plan = static & ~far
    return {
        "static_on_plan_kept_share": float(kept[on_plan].mean()) if on_plan.any() else None,
        "static_off_plan_share": float(far[static].mean()) if static.any() else None,
    }
