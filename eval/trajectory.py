"""Trajectory metrics on evo: association, alignment, ATE, RPE, KITTI-style drift, final error.

Everything here is built on evo's own classes and metrics (``PoseTrajectory3D``,
``sync.associate_trajectories``, Umeyama alignment, ``metrics.APE`` / ``metrics.RPE``), so that
the numbers equal ``evo_ape`` / ``evo_rpe`` on the same files. No file I/O here (see ``io``).

Conventions: positions in metres, angles in degrees in the results (they are meant for people),
trajectories are T_world_robot. Planar trajectories live in evo's 3D classes with z = 0 and a yaw
quaternion.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from radarslam.errors import RadarSlamError
from radarslam.types import Trajectory2D

logger = logging.getLogger(__name__)

Alignment = Literal["se2", "se3", "origin", "none"]
#: default association tolerance (s): evo's own default; frame times of one log match exactly
DEFAULT_MAX_DIFF_S = 0.01
STAT_KEYS = ("rmse", "mean", "median", "max", "std", "min")


class TrajectoryMatchError(RadarSlamError):
    """Too few timestamps of an estimate match the reference."""


def to_evo(traj: Any, name: str = ""):
    """An evo ``PoseTrajectory3D`` from a ``Trajectory2D``, an (N, 4) array ``t x y yaw_rad`` or an
    evo trajectory (returned as a copy)."""
    from evo.core.trajectory import PoseTrajectory3D

    if isinstance(traj, PoseTrajectory3D):
        out = copy.deepcopy(traj)
    else:
        if isinstance(traj, Trajectory2D):
            t, x, y, yaw = (np.asarray(a, float) for a in (traj.t, traj.x, traj.y, traj.yaw))
        else:
            arr = np.asarray(traj, float)
            if arr.ndim != 2 or arr.shape[1] != 4:
                raise ValueError(f"expected (N, 4) array t, x, y, yaw_rad; got shape {arr.shape}")
            t, x, y, yaw = arr.T
        xyz = np.column_stack([x, y, np.zeros_like(x)])
        quat_wxyz = np.column_stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)])
        out = PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=quat_wxyz, timestamps=t)
    if name:
        out.name = name
    return out


def yaw_rad(traj) -> np.ndarray:
    """(N,) yaw of an evo trajectory (rad), from its rotation matrices."""
    R = np.array([p[:3, :3] for p in traj.poses_se3])
    return np.arctan2(R[:, 1, 0], R[:, 0, 0])


def associate(ref, est, max_diff_s: float = DEFAULT_MAX_DIFF_S, min_matches: int = 3):
    """Pair poses of ``ref`` and ``est`` with timestamps within ``max_diff_s`` (evo nearest-time).

    Returns:
        (ref_synced, est_synced): copies with equal length.

    Raises:
        TrajectoryMatchError: fewer than ``min_matches`` pairs; the message says how many matched.
    """
    from evo.core import sync

    ref, est = to_evo(ref), to_evo(est)
    name_r, name_e = ref.name or "reference", est.name or "estimate"
    try:
        ref_s, est_s = sync.associate_trajectories(ref, est, max_diff=max_diff_s)
        n = ref_s.num_poses
    except sync.SyncException:
        n = 0
    if n < min_matches:
        raise TrajectoryMatchError(
            f"{name_e}: only {n} of {est.num_poses} poses matched {name_r} ({ref.num_poses} poses) "
            f"within {max_diff_s} s; need at least {min_matches}"
        )
    return ref_s, est_s


def align(ref, est, how: Alignment):
    """Return a copy of ``est`` aligned to ``ref`` (already associated, equal length).

    ``se3``: evo's Umeyama alignment in 3D; ``se2``: evo's Umeyama on the xy positions (rotation
    about z only, the right choice for planar robots); ``origin``: first poses made equal (drift
    from the start); ``none``: as is.
    """
    from evo.core import geometry, lie_algebra

    est = copy.deepcopy(est)
    if how == "se3":
        est.align(ref, correct_scale=False)
    elif how == "se2":
        r2, t2, _ = geometry.umeyama_alignment(est.positions_xyz[:, :2].T, ref.positions_xyz[:, :2].T, False)
        r3 = np.eye(3)
        r3[:2, :2] = r2
        est.transform(lie_algebra.se3(r3, np.array([t2[0], t2[1], 0.0])))
    elif how == "origin":
        est.align_origin(ref)
    elif how != "none":
        raise ValueError(f"unknown alignment {how!r}")
    return est


def _stats(metric) -> dict[str, float]:
    s = metric.get_all_statistics()
    return {k: float(s[k]) for k in STAT_KEYS if k in s}


def ate(ref, est, how: Alignment = "se2", rotation: bool = False) -> dict[str, float]:
    """Absolute trajectory error of associated ``ref``/``est`` after alignment ``how``.

    Returns:
        statistics (rmse, mean, median, max, std, min) of the translation error (m), or of the
        rotation angle error (deg) when ``rotation``.
    """
    from evo.core import metrics

    est_a = align(ref, est, how)
    rel = metrics.PoseRelation.rotation_angle_deg if rotation else metrics.PoseRelation.translation_part
    m = metrics.APE(rel)
    m.process_data((ref, est_a))
    return _stats(m)


def ate_errors(ref, est, how: Alignment = "se2") -> np.ndarray:
    """(N,) per-pose translation error (m) after alignment, for error-over-time plots."""
    from evo.core import metrics

    m = metrics.APE(metrics.PoseRelation.translation_part)
    m.process_data((ref, align(ref, est, how)))
    return np.asarray(m.error, float)


def rpe(
    ref,
    est,
    delta: float,
    unit: Literal["frames", "m"] = "frames",
    rotation: bool = False,
    all_pairs: bool = True,
    rel_delta_tol: float = 0.1,
) -> dict[str, float] | None:
    """Relative pose error over ``delta`` frames or metres, pairs chosen on the reference.

    Same as ``evo_rpe --pose_relation trans_part|angle_deg --delta D --delta_unit f|m
    --all_pairs --pairs_from_reference``. Returns None when no pair of that length exists
    (a log shorter than the delta).
    """
    from evo.core import filters, metrics

    rel = metrics.PoseRelation.rotation_angle_deg if rotation else metrics.PoseRelation.translation_part
    du = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
    m = metrics.RPE(rel, delta, du, rel_delta_tol, all_pairs=all_pairs, pairs_from_reference=True)
    try:
        m.process_data((ref, est))
    except filters.FilterException:
        return None
    return _stats(m)


def path_length_m(traj) -> float:
    return float(to_evo(traj).path_length)


def kitti_drift(
    ref, est, fractions: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5), rel_tol: float = 0.1
) -> dict[str, Any] | None:
    """KITTI-style drift: mean translation error (% of segment length) and rotation error
    (deg / 100 m) over all segments of the lengths ``fractions`` x the reference path length.

    KITTI uses 100..800 m segments on km-long drives; scaling the lengths to the log keeps the
    metric meaningful on a 30 m corridor. Segments are picked on the reference with evo's path
    filter; each error is divided by the segment's own reference length.
    """
    from evo.core import filters, metrics
    from scipy.spatial.transform import Rotation

    total = path_length_m(ref)
    if total <= 0:
        return None
    ref_poses, est_poses = np.asarray(ref.poses_se3), np.asarray(est.poses_se3)
    dists = ref.distances
    t_pct: list[np.ndarray] = []
    r_deg100: list[np.ndarray] = []
    lengths = []
    for f in fractions:
        length = f * total
        try:
            pairs = metrics.id_pairs_from_delta(list(ref_poses), length, metrics.Unit.meters, rel_tol, all_pairs=True)
        except filters.FilterException:
            continue
        lengths.append(length)
        i, j = np.asarray(pairs, int).T
        seg = dists[j] - dists[i]
        ok = seg > 0
        i, j, seg = i[ok], j[ok], seg[ok]
        # evo's RPE error pose E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), batched (thousands of segments)
        inv = np.linalg.inv
        E = inv(inv(ref_poses[i]) @ ref_poses[j]) @ (inv(est_poses[i]) @ est_poses[j])
        t_pct.append(100.0 * np.linalg.norm(E[:, :3, 3], axis=1) / seg)
        r_deg100.append(100.0 * np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude()) / seg)
    t_pct = np.concatenate(t_pct) if t_pct else np.zeros(0)
    r_deg100 = np.concatenate(r_deg100) if r_deg100 else np.zeros(0)
    if t_pct.size == 0:
        return None
    return {
        "translation_pct": float(np.mean(t_pct)),
        "rotation_deg_per_100m": float(np.mean(r_deg100)),
        "segment_lengths_m": [float(x) for x in lengths],
        "n_segments": len(t_pct),
    }


def final_error(ref, est) -> dict[str, float]:
    """Final-pose error after origin alignment, absolute (m) and as % of distance travelled
    (reference path length), plus the mean position error as % of distance (the paper's 5 %)."""
    est_o = align(ref, est, "origin")
    d = np.linalg.norm(est_o.positions_xyz - ref.positions_xyz, axis=1)
    total = path_length_m(ref)
    pct = (lambda v: float(100.0 * v / total)) if total > 0 else (lambda v: float("nan"))
    return {
        "final_error_m": float(d[-1]),
        "final_error_pct": pct(d[-1]),
        "mean_error_pct": pct(float(np.mean(d))),
        "distance_m": total,
    }


@dataclass(frozen=True)
class TrajectoryEvalConfig:
    """What ``evaluate_trajectory`` computes."""

    max_diff_s: float = DEFAULT_MAX_DIFF_S
    min_matches: int = 3
    rpe_frames: tuple[int, ...] = (1, 10)
    rpe_meters: tuple[float, ...] = (1.0, 5.0, 10.0)
    drift_fractions: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)


def evaluate_trajectory(ref, est, config: TrajectoryEvalConfig | None = None) -> dict[str, Any]:
    """All trajectory metrics of ``est`` against ``ref`` as a JSON-ready dict.

    Keys: ``matched`` (pairs), ``max_diff_s``, ``ate_se2``, ``ate_se3``, ``ate_origin`` (m stats),
    ``ate_rot_se2_deg``, ``rpe_trans_{k}f`` / ``rpe_rot_{k}f_deg`` (frame deltas),
    ``rpe_trans_{d}m`` / ``rpe_rot_{d}m_deg`` (metre deltas, None when the log is too short),
    ``drift`` (KITTI-style), ``final`` (final-pose error).
    """
    cfg = config or TrajectoryEvalConfig()
    ref_s, est_s = associate(ref, est, cfg.max_diff_s, cfg.min_matches)
    out: dict[str, Any] = {
        "matched": int(ref_s.num_poses),
        "est_poses": int(to_evo(est).num_poses),
        "max_diff_s": cfg.max_diff_s,
    }
    from evo.core.geometry import GeometryException

    for how in ("se2", "se3", "origin"):
        try:
            out[f"ate_{how}"] = ate(ref_s, est_s, how)
        except GeometryException as exc:
            # a straight drive: 3D Umeyama is rank-deficient (the planar one still works)
            out[f"ate_{how}"] = None
            out[f"ate_{how}_note"] = f"not computed: {exc}"
            logger.debug("%s: ATE %s not computed: %s", getattr(est, "name", "") or "estimate", how, exc)
    out["ate_rot_se2_deg"] = ate(ref_s, est_s, "se2", rotation=True)
    for k in cfg.rpe_frames:
        out[f"rpe_trans_{k}f"] = rpe(ref_s, est_s, k, "frames")
        out[f"rpe_rot_{k}f_deg"] = rpe(ref_s, est_s, k, "frames", rotation=True)
    for d in cfg.rpe_meters:
        tag = f"{d:g}m"
        out[f"rpe_trans_{tag}"] = rpe(ref_s, est_s, d, "m")
        out[f"rpe_rot_{tag}_deg"] = rpe(ref_s, est_s, d, "m", rotation=True)
    out["drift"] = kitti_drift(ref_s, est_s, cfg.drift_fractions)
    out["final"] = final_error(ref_s, est_s)
    return out


def poses_at(traj, t_s: np.ndarray) -> np.ndarray:
    """(K, 3) planar poses (x, y, yaw_rad) of an evo trajectory at times ``t_s``, linearly
    interpolated (yaw unwrapped); NaN outside the trajectory's time span."""
    tt = np.asarray(traj.timestamps, float)
    xyz = traj.positions_xyz
    yaw = np.unwrap(yaw_rad(traj))
    t_s = np.asarray(t_s, float)
    out = np.column_stack([np.interp(t_s, tt, xyz[:, 0]), np.interp(t_s, tt, xyz[:, 1]), np.interp(t_s, tt, yaw)])
    out[(t_s < tt[0] - 1e-9) | (t_s > tt[-1] + 1e-9)] = np.nan
    return out


def reproject_points(xy_world: np.ndarray, keyframe: np.ndarray, T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
    """Move map points built with keyframe poses ``T_from`` (K, 3) onto poses ``T_to`` (K, 3):
    p' = T_to[k] * T_from[k]^-1 * p for each point of keyframe k. Points of keyframes with a NaN
    pose come out NaN.

    Shapes: xy_world (N, 2) m, keyframe (N,) int in [0, K).
    """
    xy = np.asarray(xy_world, float)
    k = np.asarray(keyframe, int)
    a, b = T_from[k], T_to[k]
    d = xy - a[:, :2]
    ca, sa = np.cos(a[:, 2]), np.sin(a[:, 2])
    lx, ly = ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1]
    cb, sb = np.cos(b[:, 2]), np.sin(b[:, 2])
    return np.column_stack([b[:, 0] + cb * lx - sb * ly, b[:, 1] + sb * lx + cb * ly])
