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
#: evo's ``transformations._EPS``: a quaternion with a smaller squared norm is the identity
_QUAT_EPS = np.finfo(float).eps * 4.0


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


def _se3(traj) -> np.ndarray:
    """(N, 4, 4) poses of an evo trajectory from its positions and unit quaternions (w, x, y, z),
    by the formula of evo's ``transformations.quaternion_matrix``, batched (evo builds one matrix
    per pose in Python); an (N, 4, 4) array is returned as is."""
    if isinstance(traj, np.ndarray):
        return traj
    q = np.array(traj.orientations_quat_wxyz, dtype=float).reshape(-1, 4)
    n = np.einsum("ij,ij->i", q, q)
    q *= np.sqrt(2.0 / np.where(n < _QUAT_EPS, 1.0, n))[:, None]
    o = q[:, :, None] * q[:, None, :]
    out = np.zeros((len(q), 4, 4))
    out[:, 0, 0] = 1.0 - o[:, 2, 2] - o[:, 3, 3]
    out[:, 0, 1] = o[:, 1, 2] - o[:, 3, 0]
    out[:, 0, 2] = o[:, 1, 3] + o[:, 2, 0]
    out[:, 1, 0] = o[:, 1, 2] + o[:, 3, 0]
    out[:, 1, 1] = 1.0 - o[:, 1, 1] - o[:, 3, 3]
    out[:, 1, 2] = o[:, 2, 3] - o[:, 1, 0]
    out[:, 2, 0] = o[:, 1, 3] - o[:, 2, 0]
    out[:, 2, 1] = o[:, 2, 3] + o[:, 1, 0]
    out[:, 2, 2] = 1.0 - o[:, 1, 1] - o[:, 2, 2]
    out[n < _QUAT_EPS, :3, :3] = np.eye(3)  # evo: a zero quaternion is the identity
    out[:, :3, 3] = traj.positions_xyz
    out[:, 3, 3] = 1.0
    return out


def _inverse(T: np.ndarray) -> np.ndarray:
    """Batched SE(3) inverse, as evo's ``lie.se3_inverse`` computes it (R^T, -R^T t)."""
    out = np.zeros_like(T)
    r_inv = np.swapaxes(T[:, :3, :3], 1, 2)
    out[:, :3, :3] = r_inv
    out[:, :3, 3] = -np.einsum("nij,nj->ni", r_inv, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``lie.relative_se3(a, b)`` = a^-1 b."""
    return _inverse(a) @ b


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """(N,) rotation angle (deg) of (N, 3, 3) rotations: evo's ``so3_log_angle`` (scipy's rotation
    vector), batched, without evo's per-matrix SO(3) check (the inputs are products of poses)."""
    from scipy.spatial.transform import Rotation

    if len(R) == 0:
        return np.zeros(0)
    return np.rad2deg(np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=1))


def _transformed(T: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Every pose left-multiplied by ``T`` (4, 4): evo's ``PosePath3D.transform``."""
    return T[None] @ poses


def _aligned_se3(ref: np.ndarray, est: np.ndarray, how: Alignment) -> np.ndarray:
    """(N, 4, 4) poses of ``est`` aligned to ``ref`` (associated, equal length); see :func:`align`."""
    from evo.core import geometry, lie_algebra

    if how == "se3":
        r, t, _ = geometry.umeyama_alignment(est[:, :3, 3].T, ref[:, :3, 3].T, False)
        return _transformed(lie_algebra.se3(r, t), est)
    if how == "se2":
        r2, t2, _ = geometry.umeyama_alignment(est[:, :2, 3].T, ref[:, :2, 3].T, False)
        r3 = np.eye(3)
        r3[:2, :2] = r2
        return _transformed(lie_algebra.se3(r3, np.array([t2[0], t2[1], 0.0])), est)
    if how == "origin":
        return _transformed(ref[0] @ lie_algebra.se3_inverse(est[0]), est)
    if how != "none":
        raise ValueError(f"unknown alignment {how!r}")
    return est


def align(ref, est, how: Alignment):
    """Return a copy of ``est`` aligned to ``ref`` (already associated, equal length).

    ``se3``: evo's Umeyama alignment in 3D; ``se2``: evo's Umeyama on the xy positions (rotation
    about z only, the right choice for planar robots); ``origin``: first poses made equal (drift
    from the start); ``none``: as is.
    """
    from evo.core.trajectory import PoseTrajectory3D

    poses = _aligned_se3(_se3(ref), _se3(est), how)
    out = PoseTrajectory3D(poses_se3=list(poses), timestamps=np.array(est.timestamps, float))
    out.name = est.name
    return out


def _stats_of(error: np.ndarray) -> dict[str, float]:
    """evo's ``PE.get_all_statistics`` of an error array (same formulas)."""
    return {
        "rmse": float(np.sqrt(np.mean(np.power(error, 2)))),
        "mean": float(np.mean(error)),
        "median": float(np.median(error)),
        "max": float(np.max(error)),
        "std": float(np.std(error)),
        "min": float(np.min(error)),
    }


def _ape_errors(ref: np.ndarray, est: np.ndarray, rotation: bool) -> np.ndarray:
    """(N,) evo APE errors: translation (m, position distance) or rotation angle (deg) of
    est^-1 ref."""
    if rotation:
        return _angle_deg(_relative(est, ref)[:, :3, :3])
    return np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)


def ate(ref, est, how: Alignment = "se2", rotation: bool = False) -> dict[str, float]:
    """Absolute trajectory error of associated ``ref``/``est`` after alignment ``how``: evo's
    ``APE`` (translation part or rotation angle), batched.

    Returns:
        statistics (rmse, mean, median, max, std, min) of the translation error (m), or of the
        rotation angle error (deg) when ``rotation``.
    """
    r = _se3(ref)
    return _stats_of(_ape_errors(r, _aligned_se3(r, _se3(est), how), rotation))


def ate_errors(ref, est, how: Alignment = "se2") -> np.ndarray:
    """(N,) per-pose translation error (m) after alignment, for error-over-time plots."""
    r = _se3(ref)
    return _ape_errors(r, _aligned_se3(r, _se3(est), how), rotation=False)


def pairs_by_path(positions_xyz: np.ndarray, delta_m: float, tol_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) as evo's ``filter_pairs_by_path`` picks them with ``all_pairs``: for each
    i, the first j > i whose travelled distance from i is nearest ``delta_m``, kept when within
    ``tol_m`` of it; by binary search on the accumulated distances (O(n log n) instead of evo's
    O(n^2)), the same floating-point comparisons on a few candidates around the crossing."""
    from evo.core import geometry

    d = geometry.accumulated_distances(np.asarray(positions_xyz, float))
    n = d.size
    i = np.arange(n - 1)
    if len(i) == 0:
        return i, i
    k0 = np.searchsorted(d, d[i] + delta_m, side="left")
    # the distance from i is monotone in j: its sign change around delta lies within a step of k0
    cand = np.clip(k0[:, None] + np.arange(-2, 3)[None, :], (i + 1)[:, None], n - 1)
    err = np.abs((d[cand] - d[i][:, None]) - delta_m)
    best = cand[np.arange(len(i)), np.argmin(err, axis=1)]
    # evo's argmin takes the first index among equal distances (a robot standing still)
    j = np.maximum(np.searchsorted(d, d[best], side="left"), i + 1)
    keep = np.abs((d[j] - d[i]) - delta_m) <= tol_m
    return i[keep], j[keep]


def _rpe_pairs(ref: np.ndarray, delta: float, unit: str, rel_delta_tol: float):
    """(i, j) pairs on the reference poses for evo's RPE with ``all_pairs``."""
    if unit == "frames":
        i = np.arange(max(len(ref) - int(delta), 0))
        return i, i + int(delta)
    return pairs_by_path(ref[:, :3, 3], delta, delta * rel_delta_tol)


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
    --all_pairs --pairs_from_reference`` (evo's own ``RPE`` with consecutive pairs when not
    ``all_pairs``; batched otherwise). Returns None when no pair of that length exists (a log
    shorter than the delta).
    """
    if not all_pairs:
        return _rpe_evo(ref, est, delta, unit, rotation, rel_delta_tol)
    r, e = _se3(ref), _se3(est)
    i, j = _rpe_pairs(r, delta, unit, rel_delta_tol)
    if len(i) == 0:
        return None
    E = _relative(_relative(r[i], r[j]), _relative(e[i], e[j]))
    err = _angle_deg(E[:, :3, :3]) if rotation else np.linalg.norm(E[:, :3, 3], axis=1)
    return _stats_of(err)


def _rpe_evo(ref, est, delta: float, unit: str, rotation: bool, rel_delta_tol: float) -> dict[str, float] | None:
    """evo's ``RPE`` with consecutive pairs."""
    from evo.core import filters, metrics

    rel = metrics.PoseRelation.rotation_angle_deg if rotation else metrics.PoseRelation.translation_part
    du = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
    m = metrics.RPE(rel, delta, du, rel_delta_tol, all_pairs=False, pairs_from_reference=True)
    try:
        m.process_data((ref, est))
    except filters.FilterException:
        return None
    return _stats_of(np.asarray(m.error, float))


def path_length_m(traj) -> float:
    from evo.core.trajectory import PosePath3D

    return float((traj if isinstance(traj, PosePath3D) else to_evo(traj)).path_length)


def kitti_drift(
    ref, est, fractions: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5), rel_tol: float = 0.1
) -> dict[str, Any] | None:
    """KITTI-style drift: mean translation error (% of segment length) and rotation error
    (deg / 100 m) over all segments of the lengths ``fractions`` x the reference path length.

    KITTI uses 100..800 m segments on km-long drives; scaling the lengths to the log keeps the
    metric meaningful on a 30 m corridor. Segments are picked on the reference with evo's path
    filter; each error is divided by the segment's own reference length.
    """
    total = path_length_m(ref)
    if total <= 0:
        return None
    ref_poses, est_poses = _se3(ref), _se3(est)
    dists = ref.distances
    t_pct: list[np.ndarray] = []
    r_deg100: list[np.ndarray] = []
    lengths = []
    for f in fractions:
        length = f * total
        i, j = pairs_by_path(ref_poses[:, :3, 3], length, length * rel_tol)
        if len(i) == 0:
            continue
        lengths.append(length)
        seg = dists[j] - dists[i]
        ok = seg > 0
        i, j, seg = i[ok], j[ok], seg[ok]
        # evo's RPE error pose E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), batched (thousands of segments)
        E = _relative(_relative(ref_poses[i], ref_poses[j]), _relative(est_poses[i], est_poses[j]))
        t_pct.append(100.0 * np.linalg.norm(E[:, :3, 3], axis=1) / seg)
        r_deg100.append(100.0 * _angle_deg(E[:, :3, :3]) / seg)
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
    r = _se3(ref)
    d = np.linalg.norm(_aligned_se3(r, _se3(est), "origin")[:, :3, 3] - r[:, :3, 3], axis=1)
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

    r, e = _se3(ref_s), _se3(est_s)  # the poses once, for every metric
    for how in ("se2", "se3", "origin"):
        try:
            out[f"ate_{how}"] = ate(r, e, how)
        except GeometryException as exc:
            # a straight drive: 3D Umeyama is rank-deficient (the planar one still works)
            out[f"ate_{how}"] = None
            out[f"ate_{how}_note"] = f"not computed: {exc}"
            logger.debug("%s: ATE %s not computed: %s", getattr(est, "name", "") or "estimate", how, exc)
    out["ate_rot_se2_deg"] = ate(r, e, "se2", rotation=True)
    for k in cfg.rpe_frames:
        out[f"rpe_trans_{k}f"] = rpe(r, e, k, "frames")
        out[f"rpe_rot_{k}f_deg"] = rpe(r, e, k, "frames", rotation=True)
    for d in cfg.rpe_meters:
        tag = f"{d:g}m"
        out[f"rpe_trans_{tag}"] = rpe(r, e, d, "m")
        out[f"rpe_rot_{tag}_deg"] = rpe(r, e, d, "m", rotation=True)
    out["drift"] = kitti_drift(ref_s, est_s, cfg.drift_fractions)
    out["final"] = final_error(ref_s, e)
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
