"""Loop closure: candidates from the current estimate and from a place descriptor, each
verified by registering the two local submaps (kiss-icp) before it enters the graph.

The descriptor is a polar occupancy grid of the keyframe's local submap (rings x sectors,
binary, in the keyframe frame), as in Scan Context: occupancy tolerates sparse radar points
better than point features. Retrieval by the rotation-invariant ring key, then the best
column shift of the full grid gives the relative yaw. It finds closures after drift larger
than the distance gate.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from scipy.spatial import cKDTree

from radarslam.backend.config import LoopClosureConfig, RegistrationConfig
from radarslam.backend.keyframes import between, compose, transform_xy
from radarslam.backend.registration import evaluate_alignment, matrix4_to_pose2, pose2_to_matrix4, to_xyz

log = logging.getLogger(__name__)


def polar_descriptor(xy: np.ndarray, cfg: LoopClosureConfig) -> np.ndarray:
    """(rings, sectors) binary occupancy of points (N, 2) around the origin."""
    D = np.zeros((cfg.descriptor_rings, cfg.descriptor_sectors))
    if len(xy) == 0:
        return D
    r = np.hypot(xy[:, 0], xy[:, 1])
    a = np.arctan2(xy[:, 1], xy[:, 0])
    ok = r < cfg.descriptor_max_range_m
    ri = (r[ok] / cfg.descriptor_max_range_m * cfg.descriptor_rings).astype(int)
    si = ((a[ok] + math.pi) / (2 * math.pi) * cfg.descriptor_sectors).astype(int) % cfg.descriptor_sectors
    D[ri, si] = 1.0
    return D


def descriptor_distance(A: np.ndarray, B: np.ndarray) -> tuple[float, int]:
    """Scan-Context distance: mean (1 - cosine) over non-empty sector columns, minimised over
    column shifts of B. Returns (distance in [0, 1], shift in sectors: B rolled by shift ~ A)."""
    best, best_shift = 1.0, 0
    na = np.linalg.norm(A, axis=0)
    for shift in range(A.shape[1]):
        Bs = np.roll(B, shift, axis=1)
        nb = np.linalg.norm(Bs, axis=0)
        both = (na > 0) & (nb > 0)
        if both.sum() < 3:
            continue
        cos = np.sum(A[:, both] * Bs[:, both], axis=0) / (na[both] * nb[both])
        d = float(np.mean(1.0 - cos))
        if d < best:
            best, best_shift = d, shift
    return best, best_shift


@dataclass
class LoopClosure:
    i: int  # older keyframe
    j: int  # newer keyframe
    delta: np.ndarray  # (3,) pose of j in i
    cov: np.ndarray  # (3, 3)
    fitness: float
    n_inliers: int
    source: str  # "distance" | "descriptor"


class LoopCloser:
    """Keeps per-keyframe descriptors; proposes and verifies closures for a new keyframe."""

    def __init__(self, config: LoopClosureConfig, registration: RegistrationConfig):
        self.config = config
        self.reg_config = registration
        self.descriptors: list[np.ndarray] = []
        self.ring_keys: list[np.ndarray] = []
        self.n_candidates = 0
        self.n_verified = 0
        self.n_rejected = 0
        self.n_ambiguous = 0

    def submap(self, k: int, scans: list[np.ndarray], poses: np.ndarray) -> np.ndarray:
        """Points of keyframes k-n..k in the frame of keyframe k (current estimate)."""
        parts = []
        for m in range(max(0, k - self.config.submap_keyframes), k + 1):
            if len(scans[m]):
                parts.append(transform_xy(between(poses[k], poses[m]), scans[m]))
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    def add_keyframe(self, k: int, scans: list[np.ndarray], poses: np.ndarray) -> None:
        D = polar_descriptor(self.submap(k, scans, poses), self.config)
        self.descriptors.append(D)
        self.ring_keys.append(D.mean(axis=1))

    def candidates(self, k: int, times: np.ndarray, poses: np.ndarray) -> list[tuple[int, str, np.ndarray]]:
        """(keyframe, source, guess of pose of k in that keyframe) for keyframe k."""
        c = self.config
        last = k - c.min_keyframe_gap
        if last < 0:
            return []
        old = np.arange(0, last + 1)
        old = old[times[k] - times[old] >= c.min_time_gap_s]
        if old.size == 0:
            return []
        out: list[tuple[int, str, np.ndarray]] = []
        dist = np.hypot(*(poses[old, :2] - poses[k, :2]).T)
        near = old[dist < c.distance_gate_m]
        for i in near[np.argsort(dist[dist < c.distance_gate_m])][: c.max_candidates]:
            out.append((int(i), "distance", between(poses[i], poses[k])))
        if c.descriptor and len(self.ring_keys) > k:
            # plausible drift: a place match farther away than drift_per_m of the path travelled
            # since then is a look-alike (corridors are self-similar), not a revisit
            path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[: k + 1, :2], axis=0).T))])
            jump = np.hypot(*(poses[old, :2] - poses[k, :2]).T)
            old = old[jump <= np.maximum(c.distance_gate_m, c.drift_per_m * (path[k] - path[old]))]
        if c.descriptor and len(self.ring_keys) > k and old.size:
            keys = np.array([self.ring_keys[i] for i in old])
            rk = np.linalg.norm(keys - self.ring_keys[k], axis=1)
            seen = {i for i, _, _ in out}
            for i in old[np.argsort(rk)][: c.max_candidates]:
                if int(i) in seen:
                    continue
                d, shift = descriptor_distance(self.descriptors[i], self.descriptors[k])
                if d <= c.descriptor_max_distance:
                    # k rolled by `shift` sectors matches i: a bearing in i = bearing in k + yaw
                    yaw = shift * 2 * math.pi / c.descriptor_sectors
                    out.append((int(i), "descriptor", np.array([0.0, 0.0, math.atan2(math.sin(yaw), math.cos(yaw))])))
        return out

    def verify(self, i: int, k: int, guess: np.ndarray, scans: list[np.ndarray], poses: np.ndarray, source: str,
               chain_cov: np.ndarray | None = None) -> LoopClosure | None:
        """Register submap(k) to submap(i) from ``guess`` (pose of k in i); accept by fitness,
        inlier count and covariance."""
        c = self.config
        self.n_candidates += 1
        target = self.submap(i, scans, poses)
        src = self.submap(k, scans, poses)
        if len(target) < c.min_inliers or len(src) < c.min_inliers:
            self.n_rejected += 1
            return None
        vmap = VoxelHashMap(self.reg_config.voxel_size_m, 1e6, self.reg_config.max_points_per_voxel)
        vmap.add_points(to_xyz(target))
        reg = Registration(self.reg_config.max_iterations, self.reg_config.convergence_criterion, 1)
        # multi-start: the guess carries the drift, and along a hallway ICP from one start
        # slides into a look-alike position with a high fitness; align from a grid of starts and
        # keep the best only when no distinct solution scores nearly as well
        sols: list[tuple[int, np.ndarray]] = []
        tree = cKDTree(target)
        r = c.search_radius_m
        offsets = np.arange(-r, r + 1e-9, c.search_step_m) if r > 0 else np.zeros(1)
        for ox in offsets:
            for oy in offsets:
                T = pose2_to_matrix4(compose(np.array([ox, oy, 0.0]), guess))
                for dmax in (c.coarse_distance_m, c.fine_distance_m):
                    T = np.asarray(reg.align_points_to_map(points=to_xyz(src), voxel_map=vmap, initial_guess=T, max_correspondance_distance=dmax, kernel=dmax / 3))
                if not np.all(np.isfinite(T)):
                    continue
                pose = matrix4_to_pose2(T)
                d, _ = tree.query(transform_xy(pose, src), k=1)
                sols.append((int(np.sum(d <= c.inlier_distance_m)), pose))
        if not sols:
            self.n_rejected += 1
            return None
        sols.sort(key=lambda s: -s[0])
        best_n = sols[0][0]
        # alignments nearly as good as the best: along a hallway they spread along it. Their
        # mean is the measurement and their spread enters its covariance, so the closure pins
        # what the place pins (lateral position, heading) and stays loose along the hallway.
        near = np.array([p for n, p in sols if n >= c.ambiguity_ratio * best_n])
        yaw0 = near[0, 2]
        dyaw = np.arctan2(np.sin(near[:, 2] - yaw0), np.cos(near[:, 2] - yaw0))
        pose = np.array([near[:, 0].mean(), near[:, 1].mean(), yaw0 + dyaw.mean()])
        spread = np.cov(np.column_stack([near[:, :2], dyaw]).T) if len(near) > 1 else np.zeros((3, 3))
        # the correction it implies must be a plausible drift: in a rectangular hallway a
        # look-alike at 90 or 180 degrees fits as well as the true place
        est = between(poses[i], poses[k])
        corr = between(est, pose)
        path = float(np.sum(np.hypot(*np.diff(poses[i : k + 1, :2], axis=0).T)))
        if abs(math.degrees(math.atan2(math.sin(corr[2]), math.cos(corr[2])))) > max(c.min_yaw_drift_deg, c.yaw_drift_deg_per_m * path) or np.hypot(corr[0], corr[1]) > max(c.distance_gate_m, c.drift_per_m * path):
            log.debug("loop %d-%d (%s): implausible correction %s", i, k, source, np.round(corr, 3))
            self.n_rejected += 1
            return None
        res = evaluate_alignment(target, src, pose, c.inlier_distance_m, self.reg_config)
        cov = res.cov + spread
        if chain_cov is not None:
            # the correction against what the graph says about the relative pose: a place that
            # only looks alike lies far outside the drift the graph can have accumulated
            corr[2] = math.atan2(math.sin(corr[2]), math.cos(corr[2]))
            try:
                d2 = float(corr @ np.linalg.solve(chain_cov + cov, corr))
            except np.linalg.LinAlgError:
                d2 = math.inf
            if d2 > c.gate_chi2:
                log.debug("loop %d-%d (%s): correction %s outside the graph's drift (d2 %.1f)", i, k, source, np.round(corr, 3), d2)
                self.n_rejected += 1
                return None
        w = np.linalg.eigvalsh(cov[:2, :2])
        sig_tight, sig_loose = math.sqrt(w[0]), math.sqrt(w[1])
        sig_yaw = math.degrees(math.sqrt(cov[2, 2]))
        ok = (res.fitness >= c.min_fitness and res.n_inliers >= c.min_inliers and sig_tight <= c.max_sigma_m
              and sig_yaw <= c.max_sigma_yaw_deg)
        if sig_loose > c.max_sigma_m:
            self.n_ambiguous += 1
        log.debug("loop %d-%d (%s): fitness %.2f inliers %d sigma %.3f/%.3f m %.2f deg (%d near-best starts) -> %s",
                  i, k, source, res.fitness, res.n_inliers, sig_tight, sig_loose, sig_yaw, len(near), ok)
        if not ok:
            self.n_rejected += 1
            return None
        res.cov = cov
        self.n_verified += 1
        return LoopClosure(i, k, pose, res.cov, res.fitness, res.n_inliers, source)
