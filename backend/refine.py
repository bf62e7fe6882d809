"""Map refinement after the final batch: every keyframe scan re-registered to the map of all
keyframe scans at their optimised poses, and the keyframe poses re-solved from these
alignments and the odometry factors; repeated ``refine.iterations`` times.

Why: the streaming back-end registers each keyframe against the local map as it stood then,
built from poses placed before the loop closures moved them; the final batch corrects the
drift between keyframes but leaves each keyframe's own misregistration (its factor says where
it sat in that older map). Once the batch has placed every keyframe, the map of all of them
is the best reference each scan has, as a user of kiss-icp + GTSAM would re-register against
the optimised map and re-solve. Each pass is one point-to-distribution alignment a keyframe
(the registration's own :func:`refine_point_to_distribution` from the batch's pose, against
the whole map's neighbourhood statistics; the keyframe's own points are a small share of
the map it meets) and one small Levenberg-Marquardt solve: each alignment is a pose prior
in the map's frame (its Hessian covariance), the odometry factors join consecutive keyframes
so that a keyframe whose alignment fails follows its neighbours.

The map's frame is the batch's world frame: the priors hold the batch's global shape (the
loop closures' work) and move each keyframe within it. Laser logs only by default (a radar
keyframe holds tens of points, too few against the map's neighbourhoods; docs/tuning.md
"helper laser5" measures it).
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import RefineConfig, RegistrationConfig
from radarslam.backend.graph import GraphEdge, pose2, xyyaw
from radarslam.backend.profiling import CallProfile
from radarslam.backend.registration import MapDistributions, evaluate_alignment, refine_point_to_distribution
from radarslam.geometry import transform_xy, wrap_angle


def world_map(poses: np.ndarray, scans: list[np.ndarray]) -> np.ndarray:
    """(N, 2) every keyframe scan (robot frame) placed at its pose (K, 3), world frame."""
    placed = [transform_xy(p, s) for p, s in zip(poses, scans) if len(s)]
    return np.concatenate(placed) if placed else np.zeros((0, 2))


def align_to_map(
    poses: np.ndarray, scans: list[np.ndarray], reg: RegistrationConfig, profile: CallProfile
) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Each scan aligned to the map of all scans at ``poses``, from its own pose. Returns the
    aligned poses (K, 3) and per keyframe the alignment's covariance, None where it failed the
    registration's acceptance (too few points, fitness or inliers)."""
    with profile("refine.map"):
        map_xy = world_map(poses, scans)
        stats = MapDistributions(map_xy, reg)
        tree = cKDTree(map_xy)
    aligned = np.asarray(poses, dtype=float).copy()
    covs: list[np.ndarray | None] = [None] * len(poses)
    for k, (pose, src) in enumerate(zip(poses, scans)):
        if len(src) < reg.min_inliers:
            continue
        with profile("refine.align"):
            p = refine_point_to_distribution(stats, src, pose, reg)
            res = evaluate_alignment(map_xy, src, p, reg.inlier_distance_m, reg, True, tree, stats)
        if res.n_inliers >= reg.min_inliers and res.fitness >= reg.min_fitness:
            aligned[k], covs[k] = p, res.cov
    return aligned, covs


def resolve(
    poses: np.ndarray,
    odometry: list[GraphEdge],
    aligned: np.ndarray,
    covs: list[np.ndarray | None],
    cfg: RefineConfig,
) -> np.ndarray:
    """Levenberg-Marquardt from ``poses`` over the alignments (pose priors, their covariance
    times ``map_cov_scale``) and the odometry factors (their covariance times
    ``odometry_cov_scale``). Returns the (K, 3) poses; ``poses`` unchanged when no alignment
    holds (nothing fixes the frame)."""
    if all(c is None for c in covs):
        return np.asarray(poses, dtype=float).copy()
    graph = gtsam.NonlinearFactorGraph()
    start = gtsam.Values()
    for k, p in enumerate(poses):
        start.insert(k, pose2(p))
    for e in odometry:
        noise = gtsam.noiseModel.Gaussian.Covariance(cfg.odometry_cov_scale * np.asarray(e.cov))
        graph.add(gtsam.BetweenFactorPose2(e.i, e.j, pose2(e.delta), noise))
    for k, c in enumerate(covs):
        if c is not None:
            noise = gtsam.noiseModel.Gaussian.Covariance(cfg.map_cov_scale * c)
            graph.add(gtsam.PriorFactorPose2(k, pose2(aligned[k]), noise))
    values = gtsam.LevenbergMarquardtOptimizer(graph, start, gtsam.LevenbergMarquardtParams()).optimize()
    return np.array([xyyaw(values.atPose2(k)) for k in range(len(poses))])


def refine_keyframe_poses(
    poses: np.ndarray,
    scans: list[np.ndarray],
    odometry: list[GraphEdge],
    reg: RegistrationConfig,
    cfg: RefineConfig,
    profile: CallProfile | None = None,
) -> tuple[np.ndarray, dict]:
    """``cfg.iterations`` passes of :func:`align_to_map` and :func:`resolve` from the batch's
    poses (K, 3), with the keyframe scans (robot frame, as registered) and the graph's odometry
    edges. Returns the refined poses and counts (aligned keyframes of the last pass, mean
    move of each pass in m and deg)."""
    profile = profile if profile is not None else CallProfile()
    poses = np.asarray(poses, dtype=float).copy()
    info: dict = {"iterations": cfg.iterations, "moved_m": [], "moved_deg": []}
    for _ in range(cfg.iterations):
        aligned, covs = align_to_map(poses, scans, reg, profile)
        with profile("refine.solve"):
            new = resolve(poses, odometry, aligned, covs, cfg)
        d = new - poses
        info["moved_m"].append(float(np.mean(np.hypot(d[:, 0], d[:, 1]))))
        info["moved_deg"].append(float(np.degrees(np.mean(np.abs(wrap_angle(d[:, 2]))))))
        info["aligned"] = sum(c is not None for c in covs)
        poses = new
    return poses, info
