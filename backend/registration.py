"""Scan-to-map registration with kiss-icp's own components, and its covariance.

kiss-icp does the work: ``voxel_down_sample`` (once: its double voxelisation starves sparse
radar scans), ``VoxelHashMap`` (the local map), ``Registration.align_points_to_map``
(point-to-point ICP) and its adaptive threshold. Scans are 2D points with z = 0; the SE(3)
result is projected back to SE(2). The initial guess is the EKF prediction, not kiss-icp's
constant-velocity model.

Covariance: the Gauss-Newton Hessian of the point-to-point residuals at the final
correspondences, each residual weighted by its own 2x2 covariance, as in generalized ICP:
``H = sum_i J_i^T S_i^-1 J_i`` with ``S_i = C_i + s^2 I``, C_i the scatter of the map points
around the correspondence (within ``neighbourhood_m``) and s the point noise; then scaled by the
a-posteriori residual variance ``sum_i r_i^T S_i^-1 r_i / (2N - 3)`` and by N_eff / N for the
correlation of accumulated points. On a wall C_i is long along the wall and thin across it, so a
corridor gives information across and almost none along: the covariance is loose along the
corridor and tight across. (With a unit S_i, the plain point-to-point J^T J is N I in
translation whatever the geometry and cannot show that degeneracy.) ``xi`` is a right
perturbation (x_m, y_m, theta_rad) in the scan's own frame, gtsam's Pose2 tangent convention.

Refinement: kiss-icp's point-to-point ICP is sticky in heading on radar scans (walls a few
centimetres thick in noise, a few hundred points): started 1 deg off, it stops within about a
degree of its start, so the odometry's heading drift passes through registration almost
unchanged. ``refine="distribution"`` (default) adds Gauss-Newton iterations of the
point-to-distribution cost ``sum_i r_i^T S_i^-1 r_i`` (``r_i`` to the mean of the map
neighbourhood, ``S_i`` its scatter plus the point noise, Huber-weighted), in 3 DoF: the same
model the covariance uses, whose basin in heading is smooth along a wall. (open3d's GICP is
3D and degenerate for points on the z = 0 plane; kiss-icp has no point-to-line cost.)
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
from radarslam.backend.profiling import CallProfile
from radarslam.geometry import compose, matrix4_to_se2, se2_to_matrix4, transform_xy, wrap_angle

log = logging.getLogger(__name__)


def to_xyz(xy: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, 3) float64 with z = 0 (kiss-icp takes 3D points)."""
    out = np.zeros((len(xy), 3))
    out[:, :2] = xy
    return out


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


def build_tree(xy: np.ndarray) -> cKDTree:
    """A k-d tree for a few queries: split at the midpoint, not the median, and node boxes not
    shrunk (``balanced_tree=False, compact_nodes=False``), which builds 2-3x faster on a local
    map of thousands of points; its nearest neighbours are the same, its queries as fast."""
    return cKDTree(xy, balanced_tree=False, compact_nodes=False)


def neighbourhood_scatter(
    tree: cKDTree, points: np.ndarray, query: np.ndarray, cfg
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For query points (N, 2): the mean (N, 2) and scatter (N, 2, 2) of their map neighbours
    (up to ``neighbourhood_k`` within ``neighbourhood_m`` among ``points``, indexed by
    ``tree``), their count (N,), and the nearest neighbour (N, 2)."""
    k = max(min(cfg.neighbourhood_k, len(points)), 1)
    d, idx = tree.query(query, k=k, distance_upper_bound=cfg.neighbourhood_m)
    d, idx = d.reshape(len(query), k), idx.reshape(len(query), k)
    valid = np.isfinite(d)
    n = valid.sum(axis=1)
    P = points[np.where(valid, idx, 0)]  # (N, k, 2); invalid rows masked below
    w = valid[..., None].astype(float)
    mean = (P * w).sum(axis=1) / np.maximum(n, 1)[:, None]
    D = (P - mean[:, None, :]) * w
    C = np.einsum("nki,nkj->nij", D, D) / np.maximum(n - 1, 1)[:, None, None]
    return mean, C, n, P[:, 0, :]


class MapDistributions:
    """The map thinned to ``neighbourhood_m / 4`` (so that k neighbours span the neighbourhood:
    kiss-icp keeps up to 20 points per voxel, k raw neighbours would all sit in one voxel),
    its k-d tree, and per thinned point the mean and inverse scatter of its neighbourhood for
    the point-to-distribution cost. Those are computed on first use, for the points a scan
    associates with only: a scan touches a small part of the map, and the whole map's
    statistics cost more than the registration itself.

    With ``around`` (points in the map frame, the scan placed at its guess) only the thinning
    voxels within ``margin_m`` of their bounding box, plus two neighbourhoods and a voxel, are
    thinned and indexed: whole voxels, so each keeps the point it keeps in the whole map. A
    query within ``margin_m`` of that box has every neighbour and every neighbour's
    neighbourhood in the crop; :meth:`cover` widens to the whole map before a query that is
    not, so the answers are the whole map's."""

    def __init__(self, map_xy: np.ndarray, cfg, around: np.ndarray | None = None, margin_m: float = 0.0):
        self.cfg = cfg
        self._map_xy = map_xy
        self._inner: tuple[np.ndarray, np.ndarray] | None = None
        voxel_m = cfg.neighbourhood_m / 4
        kept = map_xy
        if around is not None and len(around) and len(map_xy):
            inset = 2 * cfg.neighbourhood_m + voxel_m
            lo = np.floor((around.min(axis=0) - margin_m - inset) / voxel_m)
            hi = np.floor((around.max(axis=0) + margin_m + inset) / voxel_m)
            cell = np.floor(map_xy / voxel_m)
            keep = np.all((cell >= lo) & (cell <= hi), axis=1)
            if not keep.all():
                kept = map_xy[keep]
                self._inner = (lo * voxel_m + inset, (hi + 1) * voxel_m - inset)
        self._build(kept)

    def _build(self, map_xy: np.ndarray) -> None:
        self.points = downsample(map_xy, self.cfg.neighbourhood_m / 4)
        self.tree = build_tree(self.points)
        m = len(self.points)
        self.mean = np.zeros((m, 2))
        self.S_inv = np.zeros((m, 2, 2))
        self.usable = np.zeros(m, bool)  # at least 3 neighbours
        self._done = np.zeros(m, bool)

    def cover(self, q: np.ndarray) -> None:
        """Make the thinned map whole before querying near ``q`` (N, 2) if ``q`` leaves the part
        a crop answers exactly for (the statistics computed so far are dropped with it)."""
        if self._inner is None or not len(q):
            return
        lo, hi = self._inner
        if np.all(q.min(axis=0) >= lo) and np.all(q.max(axis=0) <= hi):
            return
        self._inner = None
        self._build(self._map_xy)

    def ensure(self, j: np.ndarray) -> None:
        """Compute the statistics of the thinned points ``j`` not computed yet."""
        todo = j[~self._done[j]]
        if not len(todo):  # after the first iteration of a refinement, usually: skip the sort
            return
        todo = np.unique(todo)
        mean, C, n, _ = neighbourhood_scatter(self.tree, self.points, self.points[todo], self.cfg)
        self.mean[todo] = mean
        self.S_inv[todo] = scatter_inverse(C, self.cfg, mean - self.points[todo])
        self.usable[todo] = n >= 3
        self._done[todo] = True


#: with ``registration.line_along_at: end``, a line-like neighbourhood counts as the end of a
#: wall when its mean lies more than this many of its spreads along the axis from the point it
#: was gathered around (a uniform stretch ending at the point puts it sqrt(3) back; inside a
#: wall it sits within about 1 / sqrt(k) of a spread)
WALL_END_OFFSET_SPREADS = 1.0


def scatter_inverse(C: np.ndarray, cfg, shift: np.ndarray | None = None, use: str = "cost") -> np.ndarray:
    """(N, 2, 2) the inverse of each neighbourhood's model covariance: its scatter ``C`` (N, 2,
    2) plus the point noise. With ``cfg.line_along_sigma_m`` > 0, a line-like neighbourhood (its
    spread along the principal axis more than ``cfg.line_elongation`` times its spread across,
    point noise included) has its variance along that axis raised to at least
    ``line_along_sigma_m`` squared: a stretch of wall says where the wall is, not where along it
    a point sits. With the scatter's own along-wall variance (a few tenths of a metre over a
    0.5 m neighbourhood) each point near the end of the wall the map has seen so far is pulled
    back towards the map's side by its neighbourhood's one-sided mean, and the along-corridor
    position comes out biased short with a covariance that claims it measured (docs/tuning.md
    "Branch slam10"); the along-wall information then comes from corners, wall ends and objects
    only, and the covariance from the same model says so. With ``cfg.line_along_at`` "end" only
    the neighbourhoods at a wall's end are loosened: those whose ``shift`` (N, 2), the mean minus
    the point they were gathered around, is more than ``WALL_END_OFFSET_SPREADS`` along.
    ``use``: "cost" (the polish's statistics) or "covariance"; ``cfg.line_along_for`` says
    which of the two the floor applies to."""
    s2 = cfg.point_sigma_m**2
    along_m = cfg.line_along_sigma_m
    if along_m <= 0 or cfg.line_along_for not in ("both", use):
        return np.linalg.inv(C + s2 * np.eye(2))
    w_scatter, V = np.linalg.eigh(C)  # ascending: column 1 is the principal axis
    w = w_scatter + s2
    line = w[:, 1] > cfg.line_elongation**2 * w[:, 0]
    if cfg.line_along_at == "end" and shift is not None:
        line &= offset_along_axis_spreads(shift, w_scatter, V) > WALL_END_OFFSET_SPREADS
    w[line, 1] = np.maximum(w[line, 1], along_m**2)
    return np.einsum("nik,nk,njk->nij", V, 1.0 / w, V)


def interior_mask(
    stats: MapDistributions, q: np.ndarray, cfg, max_offset_sigmas: float, reference: str = "point"
) -> np.ndarray:
    """(N,) which points ``q`` (N, 2, map frame: the scan at its guess) sit inside their map
    neighbourhood: no map point within ``neighbourhood_m`` (nothing to pull them), or at least 3
    whose mean lies within ``max_offset_sigmas`` standard deviations of the reference along the
    neighbourhood's principal axis. A point past the end of a wall has the wall's last stretch
    on one side only (a uniform stretch ending at the point puts its mean sqrt(3) sigmas away),
    and its residual to that mean pulls the scan back along the wall, the way the map ends:
    short and turned towards the side the map has seen farther. The reference is the point
    (``"point"``) or the mean of its own neighbourhood among ``q`` (``"scan"``: a wall end the
    scan shares with the map offsets both alike and stays in)."""
    stats.cover(q)
    mean, C, n, _ = neighbourhood_scatter(stats.tree, stats.points, q, cfg)
    w, V = np.linalg.eigh(C)  # ascending: the last column is the principal axis
    ref = q if reference == "point" else neighbourhood_scatter(build_tree(q), q, q, cfg)[0]
    return (n == 0) | ((n >= 3) & (offset_along_axis_spreads(mean - ref, w, V) <= max_offset_sigmas))


def offset_along_axis_spreads(shift: np.ndarray, w: np.ndarray, V: np.ndarray) -> np.ndarray:
    """(N,) how far each neighbourhood's ``shift`` (N, 2; its mean minus a reference point)
    lies along its principal axis, in spreads along that axis (``w`` (N, 2) ascending
    eigenvalues of its scatter, ``V`` (N, 2, 2) their eigenvectors): the one-sided test of a
    wall's end, where a uniform stretch ending at the point puts the mean sqrt(3) spreads back."""
    along_m = np.abs(np.sum(shift * V[:, :, 1], axis=1))
    return along_m / np.sqrt(np.maximum(w[:, 1], 1e-12))


class BoundedNearest:
    """Nearest-map-point distances that are exact up to ``bound_m`` (inf beyond it), for inlier
    tests: each query builds a k-d tree over only the map points within ``bound_m`` of the
    query's bounding box. A scan covers a small part of the local map, and a tree over the whole
    map cost more than the alignment. ``query`` answers like ``cKDTree.query(q, k=1)`` for every
    distance within the bound (the index is into the map)."""

    def __init__(self, map_xy: np.ndarray, bound_m: float):
        self.map_xy = np.asarray(map_xy, float).reshape(-1, 2)
        self.bound_m = float(bound_m)
        self._last: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def query(self, q: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, float).reshape(-1, 2)
        # the inlier count and the covariance ask at the same pose when a single start wins
        key = q.tobytes()
        if self._last is None or self._last[0] != key:
            self._last = (key, *self._query(q))
        return self._last[1].copy(), self._last[2].copy()

    def _query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.full(len(q), np.inf)
        idx = np.full(len(q), len(self.map_xy))
        if len(q) == 0 or len(self.map_xy) == 0:
            return d, idx
        reach = self.bound_m * (1.0 + 1e-9) + 1e-9  # a point exactly at the bound stays in
        lo, hi = q.min(axis=0) - reach, q.max(axis=0) + reach
        m = self.map_xy
        near = np.nonzero((m[:, 0] >= lo[0]) & (m[:, 0] <= hi[0]) & (m[:, 1] >= lo[1]) & (m[:, 1] <= hi[1]))[0]
        if len(near) == 0:
            return d, idx
        dd, j = build_tree(m[near]).query(q, k=1, distance_upper_bound=reach)
        ok = np.isfinite(dd)
        d[ok], idx[ok] = dd[ok], near[j[ok]]
        return d, idx


def polish_config(cfg: RegistrationConfig) -> RegistrationConfig:
    """``cfg`` with the polish's own neighbourhood as its neighbourhood (``cfg`` itself when
    ``polish_neighbourhood_m`` is 0: the polish and the covariance share one)."""
    if cfg.polish_neighbourhood_m <= 0:
        return cfg
    return cfg.model_copy(
        update={"neighbourhood_m": cfg.polish_neighbourhood_m, "neighbourhood_k": cfg.polish_neighbourhood_k}
    )


def map_distributions(map_xy: np.ndarray, cfg) -> MapDistributions:
    """Neighbourhood statistics of a (thinned) map for the point-to-distribution cost."""
    return MapDistributions(map_xy, cfg)


def gicp_hessian(stats: MapDistributions, src_xy: np.ndarray, pose: np.ndarray, cfg) -> tuple[np.ndarray, float]:
    """(3, 3) information of the alignment (before the variance factor) and the weighted
    residual sum ``sum r^T S^-1 r``, for source points (N, 2) placed at ``pose``; the scatter
    around each placed point over the thinned map of ``stats``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R = np.array([[c, -s], [s, c]])
    q = src_xy @ R.T + pose[:2]
    stats.cover(q)
    mean, C, n_nb, nearest = neighbourhood_scatter(stats.tree, stats.points, q, cfg)
    use = n_nb > 0
    C[n_nb < 3] = 0.0
    S_inv = scatter_inverse(C, cfg, mean - q, use="covariance")
    r = q - nearest  # residual to the nearest neighbour
    # d q / d xi (right perturbation) = R [I | (-p_y, p_x)]
    J = np.zeros((len(q), 2, 3))
    J[:, :, 0] = R[:, 0]
    J[:, :, 1] = R[:, 1]
    J[:, :, 2] = (R @ np.column_stack([-src_xy[:, 1], src_xy[:, 0]]).T).T
    H, _, chi2 = normal_equations(J[use], S_inv[use], r[use])
    return H, chi2


def normal_equations(
    J: np.ndarray, S_inv: np.ndarray, r: np.ndarray, w: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """``H = sum w J^T S J`` (3, 3), ``b = sum w J^T S r`` (3,) and ``sum w r^T S r`` for
    Jacobians (N, 2, 3), weights S_inv (N, 2, 2) and residuals (N, 2); as batched products
    (numpy's einsum over four operands without a contraction path is ~10x slower)."""
    H, b = hessian_gradient(J, S_inv, r, w)
    Sr = np.matmul(S_inv, r[:, :, None])[:, :, 0]
    m2 = np.sum(r * Sr, axis=1)
    chi2 = float(np.sum(m2 if w is None else w * m2))
    return H, b, chi2


def hessian_gradient(
    J: np.ndarray, S_inv: np.ndarray, r: np.ndarray, w: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``H`` and ``b`` of :func:`normal_equations`: the (3, 2N) matrix of the stacked ``w J^T S``
    against the stacked Jacobians and residuals, two BLAS products (the operations of
    ``np.tensordot`` over those axes, without its per-call bookkeeping)."""
    JtS = np.matmul(J.transpose(0, 2, 1), S_inv)  # (N, 3, 2)
    if w is not None:
        JtS *= w[:, None, None]
    A = JtS.transpose(1, 0, 2).reshape(3, -1)
    return np.dot(A, J.reshape(-1, 3)), np.dot(A, r.reshape(-1))


#: the point-to-distribution polish (:func:`refine_point_to_distribution`, and its batched form
#: over all keyframes in backend/refine.py): Gauss-Newton iterations at most, the Huber threshold
#: (whitened units) and the largest step from the start (a polish of a pose, not a search)
P2D_ITERATIONS = 15
P2D_HUBER = 3.0
P2D_MAX_STEP_M = 2.0
P2D_MAX_STEP_DEG = 15.0

#: how far past the scan placed at its guess the registration's thinned map reaches (besides
#: the two neighbourhoods a query needs, see MapDistributions): ICP's correction of the guess
#: and the polish's steps, for most keyframes; a query beyond widens the map to the whole
MAP_CROP_MARGIN_M = 1.0


def huber_weights(m2: np.ndarray, huber: float = P2D_HUBER) -> np.ndarray:
    """IRLS weights of the Huber loss for squared whitened residuals ``m2``: 1 inside ``huber``,
    ``huber / |r|`` beyond."""
    return np.where(m2 > huber**2, huber / np.sqrt(np.maximum(m2, 1e-12)), 1.0)


def refine_point_to_distribution(
    dist: MapDistributions,
    src_xy: np.ndarray,
    pose: np.ndarray,
    cfg,
    iterations: int = P2D_ITERATIONS,
    huber: float = P2D_HUBER,
    min_points: int = 3,
    max_step_m: float = P2D_MAX_STEP_M,
    max_step_deg: float = P2D_MAX_STEP_DEG,
) -> np.ndarray:
    """Gauss-Newton on ``sum_i rho(r_i^T S_i^-1 r_i)`` from ``pose`` (3,), T_map_scan, with the
    source points (N, 2) associated to the nearest thinned map point within the neighbourhood
    radius; Huber weights at ``huber`` whitened units. Returns the refined pose (3,), or the
    start when fewer than ``min_points`` associate or the step leaves the neighbourhood."""
    start = np.asarray(pose, dtype=float).copy()
    pose = start.copy()
    if len(src_xy) < min_points:
        return pose
    cross = np.column_stack([-src_xy[:, 1], src_xy[:, 0]])
    for _ in range(iterations):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        R = np.array([[c, -s], [s, c]])
        q = src_xy @ R.T + pose[:2]
        dist.cover(q)
        d, j = dist.tree.query(q, k=1, distance_upper_bound=cfg.neighbourhood_m)
        ok = np.isfinite(d)
        j_ok = j[ok]
        dist.ensure(j_ok)
        ok[ok] = dist.usable[j_ok]
        if np.count_nonzero(ok) < min_points:
            break
        j = j[ok]
        r = q[ok] - dist.mean[j]
        S = dist.S_inv[j]
        J = np.empty((len(j), 2, 3))
        J[:, :, 0] = R[:, 0]
        J[:, :, 1] = R[:, 1]
        J[:, :, 2] = cross[ok] @ R.T
        m2 = np.sum(r * np.matmul(S, r[:, :, None])[:, :, 0], axis=1)
        H, b = hessian_gradient(J, S, r, huber_weights(m2, huber))
        try:
            dx = -np.linalg.solve(H + 1e-9 * np.eye(3), b)
        except np.linalg.LinAlgError:
            break
        pose[:2] += R @ dx[:2]  # right perturbation: the step is in the scan's frame
        pose[2] += dx[2]
        if np.linalg.norm(dx) < 1e-6:
            break
    pose[2] = float(wrap_angle(pose[2]))
    # a polish of ICP's solution, not a new search: a diverged step (sparse scans, a handful
    # of associations: the hand-held TI bag's graph became indeterminate) keeps ICP's pose
    step = np.asarray(pose) - np.asarray(start)
    if (
        not np.all(np.isfinite(pose))
        or np.hypot(step[0], step[1]) > max_step_m
        or abs(wrap_angle(step[2])) > math.radians(max_step_deg)
    ):
        return np.asarray(start, dtype=float).copy()
    return pose


def effective_count(xy: np.ndarray, cell_m: float) -> int:
    """Number of occupied ``cell_m`` cells: points of an accumulated scan within one cell come
    from the same scatterers over many frames and share their errors, so they count once."""
    if len(xy) == 0:
        return 0
    cells = np.floor(xy / cell_m).astype(np.int64)
    cells -= cells.min(axis=0)
    # one integer per cell (row-major over the bounding box): a 1-D unique, not the row sort of
    # ``np.unique(axis=0)``
    return int(np.unique(cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]).size)


def covariance_from_hessian(H: np.ndarray, chi2: float, n: int, cfg, n_eff: int | None = None) -> np.ndarray:
    """``k H^-1`` with k = chi2 / (2n - 3) (at least 1: the model noise is a floor), the
    information scaled by n_eff / n, clamped positive semi-definite and bounded by the config's
    sigma caps (a flat direction gets max_sigma, never infinity)."""
    k = max(chi2 / max(2 * n - 3, 1), 1.0)
    info = 0.5 * (H + H.T) / k
    if n_eff is not None and 0 < n_eff < n:
        info *= n_eff / n
    w, V = np.linalg.eigh(info)
    info = (V * np.clip(w, 0.0, None)) @ V.T
    info += np.diag([1 / cfg.max_sigma_m**2, 1 / cfg.max_sigma_m**2, 1 / cfg.max_sigma_rad**2])
    cov = np.linalg.inv(info)
    cov += np.diag([cfg.min_sigma_m**2, cfg.min_sigma_m**2, cfg.min_sigma_rad**2])
    return 0.5 * (cov + cov.T)


def nearest_inliers(
    tree, src_xy: np.ndarray, pose: np.ndarray, inlier_distance_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) each point of ``src_xy`` placed at ``pose``: its distance to the nearest point of
    ``tree`` (a cKDTree or BoundedNearest over the map) and whether it is within
    ``inlier_distance_m`` (the inliers that fitness counts)."""
    d, _ = tree.query(transform_xy(pose, src_xy), k=1)
    return d, d <= inlier_distance_m


def evaluate_alignment(
    map_xy: np.ndarray,
    src_xy: np.ndarray,
    pose: np.ndarray,
    inlier_distance_m: float,
    cfg,
    converged: bool = True,
    tree: cKDTree | BoundedNearest | None = None,
    stats: MapDistributions | None = None,
) -> RegistrationResult:
    """Fitness, RMSE and covariance of ``src_xy`` placed at ``pose`` against ``map_xy``; the
    map's k-d tree and statistics are built unless given (the caller's, on the same map)."""
    tree = tree if tree is not None else cKDTree(map_xy)
    d, inl = nearest_inliers(tree, src_xy, pose, inlier_distance_m)
    n_in = int(inl.sum())
    if n_in >= 3:
        stats = stats if stats is not None else MapDistributions(map_xy, cfg)
        H, chi2 = gicp_hessian(stats, src_xy[inl], pose, cfg)
        n_eff = effective_count(src_xy[inl], cfg.independent_cell_m) if cfg.independent_cell_m > 0 else None
        cov = covariance_from_hessian(H, chi2, n_in, cfg, n_eff)
        rmse = float(np.sqrt(np.mean(d[inl] ** 2)))
    else:
        cov = np.diag([cfg.max_sigma_m**2, cfg.max_sigma_m**2, cfg.max_sigma_rad**2])
        rmse = float("inf")
    return RegistrationResult(pose, cov, n_in / max(len(src_xy), 1), n_in, len(src_xy), rmse, converged)


def within_reach(src_xy: np.ndarray, max_range_m: float, min_points: int) -> np.ndarray:
    """The scan's points (N, 2, robot frame) within ``max_range_m`` of the robot (0: all), or
    all of them when fewer than ``min_points`` would be left."""
    if max_range_m <= 0:
        return src_xy
    near = np.hypot(src_xy[:, 0], src_xy[:, 1]) <= max_range_m
    return src_xy[near] if np.count_nonzero(near) >= min_points else src_xy


class ScanToMapRegistration:
    """kiss-icp's voxel map + registration + adaptive threshold, for 2D keyframe scans.

    Holds only algorithm state (map, registration, threshold).
    """

    def __init__(self, config: RegistrationConfig, profile: CallProfile | None = None):
        self.config = config
        self.profile = profile if profile is not None else CallProfile()
        kcfg = KISSConfig(
            data={"max_range": config.max_range_m, "min_range": 0.0, "deskew": False},
            mapping={"voxel_size": config.voxel_size_m, "max_points_per_voxel": config.max_points_per_voxel},
            registration={
                "max_num_iterations": config.max_iterations,
                "convergence_criterion": config.convergence_criterion,
                "max_num_threads": 1,
            },
            adaptive_threshold={"initial_threshold": config.initial_threshold_m, "min_motion_th": config.min_motion_m},
        )
        self.polish_config = polish_config(config)
        self.map = VoxelHashMap(config.voxel_size_m, config.max_range_m, config.max_points_per_voxel)
        self.registration = Registration(config.max_iterations, config.convergence_criterion, 1)
        self.threshold = get_threshold_estimator(kcfg)

    def prepare(self, xy: np.ndarray) -> np.ndarray:
        """The one down-sampling of a keyframe scan."""
        return downsample(xy, self.config.voxel_size_m * 0.5)

    def empty(self) -> bool:
        return self.map.empty()

    def register(self, src_xy: np.ndarray, guess: np.ndarray) -> RegistrationResult:
        """Align the (down-sampled) scan to the map from ``guess`` (3,), T_map_scan.

        With ``multistart_radius_m`` > 0, ICP also runs from starts shifted by that much along
        and across the guess's heading; the solutions nearly as good as the best (inlier count)
        are averaged and their spread added to the covariance. Along a corridor the starts end
        at different places along it (ICP's basin is flat there) and the factor is loose along
        it; where the scene pins the pose they all meet. With ``multistart_pose`` "guess" the
        pose is the solution from the guess itself (when it is among those nearly as good); the
        spread enters the covariance either way.
        """
        c = self.config
        src_xy = within_reach(src_xy, c.scan_max_range_m, c.min_inliers)
        sigma = float(self.threshold.get_threshold())
        T0 = se2_to_matrix4(guess)
        prof = self.profile
        with prof("registration.map_statistics"):
            map_xy = self.map.point_cloud()[:, :2]
            tree = BoundedNearest(map_xy, c.inlier_distance_m)
            # the scan at its guess: what the crop keeps the map around, and the edge test's points
            at_guess = transform_xy(guess, src_xy) if c.crop_map_statistics or c.edge_offset_sigmas > 0 else None
            around = at_guess if c.crop_map_statistics else None
            stats = MapDistributions(map_xy, c, around, MAP_CROP_MARGIN_M)  # the covariance's
            dist = None
            if c.refine == "distribution":
                pc = self.polish_config
                dist = stats if pc is c else MapDistributions(map_xy, pc, around, MAP_CROP_MARGIN_M)
        if c.edge_offset_sigmas > 0:
            src_xy = src_xy[interior_mask(stats, at_guess, c, c.edge_offset_sigmas, c.edge_reference)]
        r = c.multistart_radius_m
        starts = [np.zeros(3)] + (
            [np.array([dx, dy, 0.0]) for dx, dy in ((r, 0), (-r, 0), (0, r), (0, -r))] if r > 0 else []
        )
        sols, from_guess = [], None
        for off in starts:
            with prof("registration.icp"):
                Ts = np.asarray(
                    self.registration.align_points_to_map(
                        points=to_xyz(src_xy),
                        voxel_map=self.map,
                        initial_guess=se2_to_matrix4(compose(guess, off)),
                        max_correspondance_distance=3.0 * sigma,
                        kernel=sigma,
                    )
                )
            if not np.all(np.isfinite(Ts)):
                continue
            p_icp = matrix4_to_se2(Ts)
            n_in, p = self._refined(dist, tree, src_xy, p_icp)
            sols.append((n_in, p, se2_to_matrix4(p) if dist is not None else Ts, p_icp))
            if off is starts[0]:
                from_guess = sols[-1]
        converged = bool(sols)
        if not converged:
            guess = np.asarray(guess, float)
            return evaluate_alignment(map_xy, src_xy, guess, c.inlier_distance_m, c, False, tree, stats)
        enough_n = c.multistart_ratio * max(sol[0] for sol in sols)  # "nearly as good as the best"
        good = [sol for sol in sols if sol[0] >= enough_n]
        near = np.array([sol[1] for sol in good])
        # the spread is taken before the refinement: along a wall the refinement pulls every
        # start to the same place by the texture of the point density (neighbourhood means),
        # not by information, while kiss-icp's starts stay where the flat basin let them
        near_icp = np.array([sol[3] for sol in good])
        yaw0 = near[0, 2]
        dyaw = wrap_angle(near[:, 2] - yaw0)
        pose = np.array([near[:, 0].mean(), near[:, 1].mean(), yaw0 + dyaw.mean()])
        if c.multistart_pose == "guess" and from_guess is not None and from_guess[0] >= enough_n:
            pose = from_guess[1]
        with prof("registration.covariance"):
            res = evaluate_alignment(map_xy, src_xy, pose, c.inlier_distance_m, c, True, tree, stats)
        if len(near_icp) > 1:
            # spread in the scan's own frame (the factor's tangent convention)
            c_, s_ = math.cos(pose[2]), math.sin(pose[2])
            Rt = np.array([[c_, s_], [-s_, c_]])
            dyaw_icp = wrap_angle(near_icp[:, 2] - yaw0)
            local = np.column_stack(
                [(near_icp[:, :2] - near_icp[:, :2].mean(axis=0)) @ Rt.T, dyaw_icp - dyaw_icp.mean()]
            )
            res.cov = res.cov + local.T @ local / (len(near_icp) - 1)
        T_best = sols[0][2]
        self.threshold.update_model_deviation(np.linalg.inv(T0) @ T_best)
        return res

    def _refined(self, dist: MapDistributions | None, tree: BoundedNearest, src_xy: np.ndarray, p_icp: np.ndarray):
        """(inliers, pose): ICP's solution refined (when ``dist``), and its inlier count."""
        p = p_icp
        if dist is not None:
            with self.profile("registration.refine"):
                p = refine_point_to_distribution(dist, src_xy, p_icp, self.polish_config)
        _, inl = nearest_inliers(tree, src_xy, p, self.config.inlier_distance_m)
        return int(inl.sum()), p

    def rebuild(self, scans: list[np.ndarray], poses: np.ndarray) -> None:
        """Clear the local map and insert ``scans`` (robot frame) at ``poses`` (T_map_scan), in
        order, as :meth:`add` did them one by one (``graph.registration_map: graph``)."""
        self.map.clear()
        for src_xy, pose in zip(scans, poses):
            self.add(src_xy, pose)

    def add(self, src_xy: np.ndarray, pose: np.ndarray) -> None:
        """Insert the scan at ``pose`` (T_map_scan) and drop map points beyond max range."""
        if len(src_xy):
            with self.profile("registration.map_update"):
                self.map.update(to_xyz(src_xy), se2_to_matrix4(pose))
