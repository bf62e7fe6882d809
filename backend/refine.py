"""Map refinement after the final batch: every keyframe scan re-registered to the map of all
keyframe scans at their optimised poses, and the keyframe poses re-solved from these
alignments and the odometry factors; repeated ``refine.iterations`` times.

Why: the streaming back-end registers each keyframe against the local map as it stood then,
built from poses placed before the loop closures moved them; the final batch corrects the
drift between keyframes but leaves each keyframe's own misregistration (its factor says where
it sat in that older map). Once the batch has placed every keyframe, the map of all of them
is the best reference each scan has, as a user of kiss-icp + GTSAM would re-register against
the optimised map and re-solve. Each pass is one point-to-distribution alignment a keyframe
(the cost of the registration's :func:`refine_point_to_distribution`, from the batch's pose,
against the whole map's neighbourhood statistics, solved for all keyframes at once; the
keyframe's own points are a small share of the map it meets) and one small
Levenberg-Marquardt solve: each alignment is a pose prior
in the map's frame (its Hessian covariance), the odometry factors join consecutive keyframes
so that a keyframe whose alignment fails follows its neighbours.

A run's keyframe poses, and so ``slam.tum``, the map and the vertices of ``graph.g2o`` (whose
edges stay the streaming graph's factors), are the refined ones; ``summary.json`` holds the
passes' counts under ``graph.refine`` and the stage's seconds as ``refine``.

The map's frame is the batch's world frame: the priors hold the batch's global shape (the
loop closures' work) and move each keyframe within it. On for laser logs only (docs/tuning.md "helper
laser5" measures it on the CARMEN logs); a radar keyframe holds tens of points, and the
refinement was not tried on radar.
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import RefineConfig, RegistrationConfig
from radarslam.backend.graph import GraphEdge, pose2, xyyaw
from radarslam.backend.profiling import CallProfile
from radarslam.backend.registration import (
    P2D_ITERATIONS,
    P2D_MAX_STEP_DEG,
    P2D_MAX_STEP_M,
    MapDistributions,
    covariance_from_hessian,
    effective_count,
    huber_weights,
)
from radarslam.geometry import transform_xy, wrap_angle


def world_map(poses: np.ndarray, scans: list[np.ndarray]) -> np.ndarray:
    """(N, 2) every keyframe scan (robot frame) placed at its pose (K, 3), world frame."""
    placed = [transform_xy(p, s) for p, s in zip(poses, scans) if len(s)]
    return np.concatenate(placed) if placed else np.zeros((0, 2))


#: a keyframe's alignment has converged when its step (m, m, rad together) is below this
CONVERGED_STEP = 1e-4


def _per_keyframe(owner: np.ndarray, values: np.ndarray, n_keyframes: int) -> np.ndarray:
    """Sum of the rows of ``values`` (M, ...) per keyframe ``owner`` (M,): (K, ...)."""
    flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
    out = np.stack([np.bincount(owner, weights=flat[:, c], minlength=n_keyframes) for c in range(flat.shape[1])], 1)
    return out.reshape((n_keyframes, *values.shape[1:]))


class _Points:
    """Every keyframe's scan points (robot frame) stacked, with the keyframe each belongs to."""

    def __init__(self, scans: list[np.ndarray]):
        sizes = [len(s) for s in scans]
        self.owner = np.repeat(np.arange(len(scans)), sizes)
        self.start = np.concatenate([[0], np.cumsum(sizes)]).astype(int)  # keyframe k: start[k]:start[k + 1]
        self.xy = np.concatenate(scans) if scans else np.zeros((0, 2))
        self.n_keyframes = len(scans)

    def placed(self, poses: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points ``sel`` (index) at their keyframe's pose of ``poses`` (K, 3): world points
        (M, 2) and the Jacobians (M, 2, 3) of each against a right perturbation of its pose."""
        p = poses[self.owner[sel]]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        x, y = self.xy[sel, 0], self.xy[sel, 1]
        q = np.column_stack([c * x - s * y + p[:, 0], s * x + c * y + p[:, 1]])
        J = np.empty((len(sel), 2, 3))
        J[:, 0, 0], J[:, 1, 0] = c, s  # R e_x
        J[:, 0, 1], J[:, 1, 1] = -s, c  # R e_y
        J[:, 0, 2], J[:, 1, 2] = -(q[:, 1] - p[:, 1]), q[:, 0] - p[:, 0]  # R (-y, x)
        return q, J


def _normal_terms(J: np.ndarray, S: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point ``J^T S J`` (M, 3, 3), ``J^T S r`` (M, 3) and ``r^T S r`` (M,) for Jacobians
    (M, 2, 3), symmetric weights (M, 2, 2) and residuals (M, 2), elementwise (a stack of 2 x 2
    products costs numpy more as ``matmul`` than as these few array operations)."""
    SJ = S[:, :, :1] * J[:, None, 0, :] + S[:, :, 1:] * J[:, None, 1, :]  # (M, 2, 3)
    H = J[:, 0, :, None] * SJ[:, 0, None, :] + J[:, 1, :, None] * SJ[:, 1, None, :]
    b = SJ[:, 0, :] * r[:, :1] + SJ[:, 1, :] * r[:, 1:]
    Sr = S[:, :, 0] * r[:, :1] + S[:, :, 1] * r[:, 1:]
    return H, b, np.sum(r * Sr, axis=1)


def _gauss_newton_step(stats: MapDistributions, pts: _Points, poses: np.ndarray, active: np.ndarray, reg):
    """One Gauss-Newton step of the point-to-distribution cost of the ``active`` keyframes (each
    point to the nearest thinned map point's neighbourhood, Huber-weighted). Returns the steps
    (K, 3) in each keyframe's own frame and the keyframes with enough associations to move."""
    sel = np.nonzero(active[pts.owner])[0]
    q, J = pts.placed(poses, sel)
    d, j = stats.tree.query(q, k=1, distance_upper_bound=reg.neighbourhood_m)
    ok = np.isfinite(d)
    stats.ensure(j[ok])
    ok[ok] = stats.usable[j[ok]]
    j, owner = j[ok], pts.owner[sel[ok]]
    H, b, m2 = _normal_terms(J[ok], stats.S_inv[j], q[ok] - stats.mean[j])
    wt = huber_weights(m2)
    H = _per_keyframe(owner, H * wt[:, None, None], pts.n_keyframes)
    b = _per_keyframe(owner, b * wt[:, None], pts.n_keyframes)
    movable = active & (np.bincount(owner, minlength=pts.n_keyframes) >= 3)
    dx = np.zeros((pts.n_keyframes, 3))
    dx[movable] = -np.linalg.solve(H[movable] + 1e-9 * np.eye(3), b[movable][:, :, None])[:, :, 0]
    return dx, movable


def _gauss_newton(stats: MapDistributions, pts: _Points, poses: np.ndarray, reg: RegistrationConfig) -> np.ndarray:
    """Every keyframe's pose (K, 3) refined on the point-to-distribution cost from ``poses``,
    all keyframes at once, each until its step is below ``CONVERGED_STEP`` (or it lacks associations); a
    keyframe whose result leaves the step bounds keeps its pose."""
    start = np.asarray(poses, dtype=float)
    pose = start.copy()
    active = np.ones(len(pose), bool)
    for _ in range(P2D_ITERATIONS):
        dx, movable = _gauss_newton_step(stats, pts, pose, active, reg)
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        pose[:, 0] += c * dx[:, 0] - s * dx[:, 1]  # right perturbation: the step is in the scan's frame
        pose[:, 1] += s * dx[:, 0] + c * dx[:, 1]
        pose[:, 2] += dx[:, 2]
        active = movable & (np.linalg.norm(dx, axis=1) >= CONVERGED_STEP)
        if not active.any():
            break
    step = pose - start
    bad = ~np.all(np.isfinite(pose), axis=1)
    too_far = (np.hypot(step[:, 0], step[:, 1]) > P2D_MAX_STEP_M) | (
        np.abs(wrap_angle(step[:, 2])) > np.radians(P2D_MAX_STEP_DEG)
    )
    bad |= too_far
    pose[bad] = start[bad]
    pose[:, 2] = wrap_angle(pose[:, 2])
    return pose


def _covariances(
    stats: MapDistributions, tree: cKDTree, pts: _Points, poses: np.ndarray, reg: RegistrationConfig
) -> list[np.ndarray | None]:
    """Per keyframe the covariance of its alignment at ``poses``: the Hessian of the cost it
    minimised over its inliers (within ``inlier_distance_m`` of a map point), scaled by the
    residual variance and the effective count as the registration's
    :func:`covariance_from_hessian` does; None where the registration's acceptance fails
    (inliers, fitness)."""
    q, J = pts.placed(poses, np.arange(len(pts.xy)))
    d, _ = tree.query(q, k=1, distance_upper_bound=reg.inlier_distance_m * (1 + 1e-9))
    inl = d <= reg.inlier_distance_m
    _, j = stats.tree.query(q, k=1, distance_upper_bound=reg.neighbourhood_m)
    use = inl & (j < len(stats.points))
    stats.ensure(j[use])
    use[use] = stats.usable[j[use]]
    H, _, m2 = _normal_terms(J[use], stats.S_inv[j[use]], q[use] - stats.mean[j[use]])
    H = _per_keyframe(pts.owner[use], H, pts.n_keyframes)
    chi2 = np.bincount(pts.owner[use], weights=m2, minlength=pts.n_keyframes)
    n_use = np.bincount(pts.owner[use], minlength=pts.n_keyframes)
    n_in = np.bincount(pts.owner[inl], minlength=pts.n_keyframes)
    n_all = np.bincount(pts.owner, minlength=pts.n_keyframes)
    accept = (n_in >= reg.min_inliers) & (n_in >= reg.min_fitness * np.maximum(n_all, 1)) & (n_use >= 3)
    covs: list[np.ndarray | None] = [None] * pts.n_keyframes
    for k in np.nonzero(accept)[0]:
        n_eff = None
        if reg.independent_cell_m > 0:
            a, b = pts.start[k], pts.start[k + 1]
            n_eff = effective_count(pts.xy[a:b][use[a:b]], reg.independent_cell_m)
        covs[k] = covariance_from_hessian(H[k], float(chi2[k]), int(n_use[k]), reg, n_eff)
    return covs


def align_to_map(
    poses: np.ndarray, scans: list[np.ndarray], reg: RegistrationConfig, profile: CallProfile
) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Each scan aligned to the map of all scans at ``poses``, from its own pose. Returns the
    aligned poses (K, 3) and per keyframe the alignment's covariance, None where it failed the
    registration's acceptance (too few inliers, fitness)."""
    with profile("refine.map"):
        map_xy = world_map(poses, scans)
        stats = MapDistributions(map_xy, reg)
        tree = cKDTree(map_xy)
        pts = _Points(scans)
    with profile("refine.align"):
        aligned = _gauss_newton(stats, pts, poses, reg)
    with profile("refine.covariance"):
        covs = _covariances(stats, tree, pts, aligned, reg)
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
