"""Scan-to-map registration with kiss-icp's own components, and its covariance.

kiss-icp does the work: ``voxel_down_sample`` (once: its double voxelisation starves sparse
radar scans), ``VoxelHashMap`` (the local map), ``Registration.align_points_to_map``
(point-to-point ICP) and its adaptive threshold. Scans are 2D points with z = 0; the SE(3)
result is projected back to SE(2). The initial guess is the EKF prediction, not kiss-icp's
constant-velocity model.

Covariance: the Hessian of the point-to-point cost ``f(xi) = sum_i |T Exp(xi) p_i - q_nn(i)|^2``
with the nearest neighbours re-associated at every perturbation (central finite differences),
scaled by the residual variance: ``cov = 2 sigma^2 H^-1``, ``sigma^2 = f(0) / (2N - 3)``.
Re-association is what makes it honest for sparse radar maps: along a featureless corridor the
points slide onto other wall points and f stays flat (large variance along), across it f rises
at once (small variance across). The plain Gauss-Newton Hessian of point-to-point ICP, J^T J,
is ``N I`` in translation whatever the geometry, so it cannot show that degeneracy.
``xi`` is a right perturbation (x_m, y_m, theta_rad) in the scan's own frame, gtsam's Pose2
tangent convention.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from kiss_icp.threshold import get_threshold_estimator
from kiss_icp.voxelization import voxel_down_sample
from scipy.spatial import cKDTree

from radarslam.backend.config import RegistrationConfig
from radarslam.backend.keyframes import se2_from_matrix, se2_matrix, transform_xy

log = logging.getLogger(__name__)


def to_xyz(xy: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, 3) float64 with z = 0 (kiss-icp takes 3D points)."""
    out = np.zeros((len(xy), 3))
    out[:, :2] = xy
    return out


def pose2_to_matrix4(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = se2_matrix(p)[:2, :2]
    T[:2, 3] = p[:2]
    return T


def matrix4_to_pose2(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])


def downsample(xy: np.ndarray, voxel_m: float) -> np.ndarray:
    """kiss-icp voxel down-sampling of 2D points (first point per voxel)."""
    if len(xy) == 0:
        return np.zeros((0, 2))
    return np.asarray(voxel_down_sample(to_xyz(xy), float(voxel_m)))[:, :2]


@dataclass
class RegistrationResult:
    pose: np.ndarray  # (3,) T_map_scan, x_m, y_m, yaw_rad
    cov: np.ndarray  # (3, 3) right-perturbation tangent (x, y, theta)
    fitness: float  # inlier fraction of the source points
    n_inliers: int
    n_points: int
    rmse_m: float
    converged: bool


def nn_cost_hessian(tree: cKDTree, src_xy: np.ndarray, pose: np.ndarray, steps: np.ndarray) -> tuple[float, np.ndarray]:
    """f(0) and the (3, 3) central-difference Hessian of the re-associated point-to-point cost."""

    def f(xi: np.ndarray) -> float:
        T = se2_matrix(pose) @ se2_matrix(xi)
        d, _ = tree.query(transform_xy(se2_from_matrix(T), src_xy), k=1)
        return float(np.sum(d**2))

    f0 = f(np.zeros(3))
    H = np.zeros((3, 3))
    e = np.eye(3) * steps
    for a in range(3):
        H[a, a] = (f(e[a]) - 2 * f0 + f(-e[a])) / steps[a] ** 2
        for b in range(a + 1, 3):
            H[a, b] = H[b, a] = (f(e[a] + e[b]) - f(e[a] - e[b]) - f(-e[a] + e[b]) + f(-e[a] - e[b])) / (4 * steps[a] * steps[b])
    return f0, H


def covariance_from_hessian(f0: float, H: np.ndarray, n: int, cfg) -> np.ndarray:
    """``2 sigma^2 H^-1`` with the information clamped to be positive semi-definite and bounded
    by the config's sigma caps (a flat direction gets max_sigma, never infinity)."""
    sigma2 = max(f0 / max(2 * n - 3, 1), 1e-12)
    info = 0.5 * (H + H.T) / (2.0 * sigma2)
    w, V = np.linalg.eigh(info)
    info = (V * np.clip(w, 0.0, None)) @ V.T
    info += np.diag([1 / cfg.max_sigma_m**2, 1 / cfg.max_sigma_m**2, 1 / cfg.max_sigma_rad**2])
    cov = np.linalg.inv(info)
    cov += np.diag([cfg.min_sigma_m**2, cfg.min_sigma_m**2, cfg.min_sigma_rad**2])
    return 0.5 * (cov + cov.T)


def evaluate_alignment(map_xy: np.ndarray, src_xy: np.ndarray, pose: np.ndarray, inlier_distance_m: float, cfg, converged: bool = True) -> RegistrationResult:
    """Fitness, RMSE and covariance of ``src_xy`` placed at ``pose`` against ``map_xy``."""
    tree = cKDTree(map_xy)
    d, _ = tree.query(transform_xy(pose, src_xy), k=1)
    inl = d <= inlier_distance_m
    n_in = int(inl.sum())
    if n_in >= 3:
        f0, H = nn_cost_hessian(tree, src_xy[inl], pose, np.array([cfg.fd_step_m, cfg.fd_step_m, cfg.fd_step_rad]))
        cov = covariance_from_hessian(f0, H, n_in, cfg)
        rmse = float(np.sqrt(np.mean(d[inl] ** 2)))
    else:
        cov = np.diag([cfg.max_sigma_m**2, cfg.max_sigma_m**2, cfg.max_sigma_rad**2])
        rmse = float("inf")
    return RegistrationResult(pose, cov, n_in / max(len(src_xy), 1), n_in, len(src_xy), rmse, converged)


class ScanToMapRegistration:
    """kiss-icp's voxel map + registration + adaptive threshold, for 2D keyframe scans.

    Holds only algorithm state (map, registration, threshold).
    """

    def __init__(self, config: RegistrationConfig):
        self.config = config
        kcfg = KISSConfig(
            data={"max_range": config.max_range_m, "min_range": 0.0, "deskew": False},
            mapping={"voxel_size": config.voxel_size_m, "max_points_per_voxel": config.max_points_per_voxel},
            registration={"max_num_iterations": config.max_iterations, "convergence_criterion": config.convergence_criterion, "max_num_threads": 1},
            adaptive_threshold={"initial_threshold": config.initial_threshold_m, "min_motion_th": config.min_motion_m},
        )
        self.map = VoxelHashMap(config.voxel_size_m, config.max_range_m, config.max_points_per_voxel)
        self.registration = Registration(config.max_iterations, config.convergence_criterion, 1)
        self.threshold = get_threshold_estimator(kcfg)

    def prepare(self, xy: np.ndarray) -> np.ndarray:
        """The one down-sampling of a keyframe scan."""
        return downsample(xy, self.config.voxel_size_m * 0.5)

    def empty(self) -> bool:
        return self.map.empty()

    def register(self, src_xy: np.ndarray, guess: np.ndarray) -> RegistrationResult:
        """Align the (down-sampled) scan to the map from ``guess`` (3,), T_map_scan."""
        sigma = float(self.threshold.get_threshold())
        T0 = pose2_to_matrix4(guess)
        T = self.registration.align_points_to_map(
            points=to_xyz(src_xy),
            voxel_map=self.map,
            initial_guess=T0,
            max_correspondance_distance=3.0 * sigma,
            kernel=sigma,
        )
        T = np.asarray(T)
        converged = bool(np.all(np.isfinite(T)))
        pose = matrix4_to_pose2(T) if converged else np.asarray(guess, float)
        map_xy = self.map.point_cloud()[:, :2]
        res = evaluate_alignment(map_xy, src_xy, pose, self.config.inlier_distance_m, self.config, converged)
        self.threshold.update_model_deviation(np.linalg.inv(T0) @ (T if converged else T0))
        return res

    def add(self, src_xy: np.ndarray, pose: np.ndarray) -> None:
        """Insert the scan at ``pose`` (T_map_scan) and drop map points beyond max range."""
        if len(src_xy):
            self.map.update(to_xyz(src_xy), pose2_to_matrix4(pose))
