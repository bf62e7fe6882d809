"""Loop closure: candidates from the current estimate and from a place descriptor, each
verified by registering the two local submaps (kiss-icp) before it enters the graph.

The descriptor is a polar occupancy grid of the keyframe's local submap (rings x sectors,
binary, in the keyframe frame), as in Scan Context: occupancy tolerates sparse radar points
better than point features. Retrieval by the rotation-invariant ring key, then the best
column shift of the full grid gives the relative yaw. It finds closures after drift larger
than the distance gate. A forward-looking radar driven there and back along a corridor sees
the same walls from the stretch's two ends: keyframes facing each other whose views overlap
are candidates too (``opposite_views``); such a closure pins the heading and the position
across, and leaves the position along the keyframe's heading to the graph.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from scipy.spatial import cKDTree

from radarslam.backend.config import LoopClosureConfig, RegistrationConfig
from radarslam.backend.profiling import CallProfile
from radarslam.backend.registration import (
    MapDistributions,
    build_tree,
    effective_count,
    evaluate_alignment,
    map_distributions,
    nearest_inliers,
    polish_config,
    refine_point_to_distribution,
    to_xyz,
)
from radarslam.geometry import between, compose, matrix4_to_se2, se2_to_matrix4, transform_xy, wrap_angle

log = logging.getLogger(__name__)

#: verification targets kept for reuse (a keyframe near a revisited place is the target of
#: several later keyframes' candidates)
SUBMAP_CACHE_SIZE = 64
#: a cached target is reused while its keyframes' relative poses moved less than this (m, rad):
#: far below the registration's own noise, so the reuse does not change a verification
SUBMAP_REUSE_TOLERANCE = 1e-4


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
    n_sec = A.shape[1]
    cols = _shifted_columns(n_sec)  # (shift, sector): the column of B rolled by shift
    na = np.linalg.norm(A, axis=0)  # (sector,)
    nb = np.linalg.norm(B, axis=0)[cols]  # (shift, sector)
    both = (na[None, :] > 0) & (nb > 0)
    # dot[s, j] = sum_r A[r, j] B[r, (j - s) % n]: one (sector x sector) product of the binary
    # grids, then the shifted diagonals (sums of 0/1 products are exact in any order)
    G = A.T @ B
    dot = G[np.arange(n_sec)[None, :], cols]
    one_minus_cos = np.where(both, 1.0 - dot / np.where(both, na[None, :] * nb, 1.0), 0.0)
    n_both = both.sum(axis=1)
    d = np.where(n_both >= 3, one_minus_cos.sum(axis=1) / np.maximum(n_both, 1), np.inf)
    best = int(np.argmin(d))
    if not d[best] < 1.0:
        return 1.0, 0
    return float(d[best]), best


@functools.lru_cache(maxsize=4)
def _shifted_columns(n_sec: int) -> np.ndarray:
    """(shift, sector) the column index ``(sector - shift) % n_sec``."""
    return (np.arange(n_sec)[None, :] - np.arange(n_sec)[:, None]) % n_sec


class OccupiedCells:
    """The cells of size ``cell_m`` holding a point of ``xy`` (N, 2), dilated by ``dilate``
    cells, as a dense boolean grid over their bounding box (a vectorised lookup)."""

    def __init__(self, xy: np.ndarray, cell_m: float, dilate: int):
        self.cell_m = float(cell_m)
        cells = np.floor(xy / self.cell_m).astype(np.int64)
        self.origin = cells.min(axis=0) - dilate
        shape = cells.max(axis=0) - self.origin + dilate + 1
        self.grid = np.zeros(tuple(int(v) for v in shape), bool)
        rel = cells - self.origin
        for da in range(-dilate, dilate + 1):
            for db in range(-dilate, dilate + 1):
                self.grid[rel[:, 0] + da, rel[:, 1] + db] = True

    def contains(self, q: np.ndarray) -> np.ndarray:
        """(M,) bool: the points (M, 2) that fall in an occupied cell."""
        rel = np.floor(q / self.cell_m).astype(np.int64) - self.origin
        ok = np.all((rel >= 0) & (rel < np.array(self.grid.shape)), axis=1)
        out = np.zeros(len(q), bool)
        out[ok] = self.grid[rel[ok, 0], rel[ok, 1]]
        return out


class KeyframeIndex:
    """Keyframe positions in a k-d tree (scipy cKDTree), for the candidates within a radius.

    The tree covers the positions as of its last build; keyframes added since are checked one
    by one, and positions that moved since (the estimate's rows are re-read from the graph) are
    covered by widening the tree's query by the largest move, then checking every hit at its
    current position. It is rebuilt when the tail reaches ``rebuild_keyframes`` or a move
    exceeds the radius. The answer is exactly that of a scan over all positions."""

    def __init__(self, rebuild_keyframes: int):
        self.rebuild_keyframes = max(int(rebuild_keyframes), 1)
        self._xy = np.zeros((0, 2))
        self._tree: cKDTree | None = None

    def within(self, xy: np.ndarray, centre: np.ndarray, radius_m: float) -> np.ndarray:
        """Sorted indices of the positions ``xy`` (K, 2) within ``radius_m`` of ``centre``."""
        n = len(self._xy)
        moved = float(np.max(np.hypot(*(xy[:n] - self._xy).T))) if 0 < n <= len(xy) else 0.0
        if n > len(xy) or len(xy) - n >= self.rebuild_keyframes or moved > radius_m:
            self._xy = np.array(xy, dtype=float)
            self._tree = cKDTree(self._xy) if len(self._xy) else None
            n, moved = len(self._xy), 0.0
        hits = self._tree.query_ball_point(centre, radius_m + moved) if self._tree is not None else []
        idx = np.concatenate([np.asarray(hits, dtype=int), np.arange(n, len(xy))])
        idx = idx[np.hypot(*(xy[idx] - centre).T) <= radius_m] if len(idx) else idx
        return np.sort(idx)


@dataclass
class TargetSubmap:
    """A verification target: its points (keyframe frame) and what registration builds on them,
    each made on first use and kept while the submap's relative poses do not move."""

    xy: np.ndarray
    relative_poses: np.ndarray  # (m, 3) of the submap's keyframes in the target keyframe's frame
    voxel_map: VoxelHashMap | None = None
    distributions: MapDistributions | None = None
    tree: cKDTree | None = None
    occupied: OccupiedCells | None = field(default=None, repr=False)


def target_tree(tgt: TargetSubmap) -> cKDTree:
    """The target's k-d tree, built on first use."""
    if tgt.tree is None:
        tgt.tree = build_tree(tgt.xy)
    return tgt.tree


@dataclass
class LoopClosure:
    i: int  # older keyframe
    j: int  # newer keyframe
    delta: np.ndarray  # (3,) pose of j in i
    cov: np.ndarray  # (3, 3)
    fitness: float
    n_inliers: int
    source: str  # "distance" | "descriptor" | "opposite"
    #: outside the online drift gate: not in iSAM2, handed to the final batch (``defer_gated``)
    deferred: bool = False


def select_closures(closures: list[LoopClosure], how: str) -> list[LoopClosure]:
    """The verified closures of one new keyframe that enter the graph: ``information`` the one
    with the largest information (smallest covariance determinant: an ambiguous closure,
    loose along a corridor, loses to one that pins every direction), ``fitness`` the one with
    the best overlap, ``all`` every one."""
    if not closures or how == "all":
        return list(closures)
    if how == "fitness":
        return [max(closures, key=lambda lc: lc.fitness)]
    return [min(closures, key=lambda lc: np.linalg.slogdet(lc.cov)[1])]


def _unknown_cov() -> None:
    """The relative pose's covariance when the caller has none."""
    return None


def start_offsets(cfg: LoopClosureConfig, chain_cov: np.ndarray | None) -> np.ndarray:
    """The verification's start grid along each axis (m, around the guess): half-width
    ``search_radius_m``, narrowed to ``search_sigmas`` sigmas of the guess's position
    uncertainty ``chain_cov`` (its largest axis; None: unknown, the full grid), in steps of
    ``search_step_m``; one start at the guess when the prior is tighter than a step."""
    r = cfg.search_radius_m
    if chain_cov is not None and cfg.search_sigmas > 0:
        sigma_m = math.sqrt(max(float(np.linalg.eigvalsh(chain_cov[:2, :2])[-1]), 0.0))
        r = min(r, cfg.search_sigmas * sigma_m)
    n = int(math.floor(r / cfg.search_step_m + 1e-9)) if r > 0 and cfg.search_step_m > 0 else 0
    return np.arange(-n, n + 1) * cfg.search_step_m


class LoopCloser:
    """Keeps per-keyframe descriptors; proposes and verifies closures for a new keyframe."""

    def __init__(self, config: LoopClosureConfig, registration: RegistrationConfig, profile: CallProfile | None = None):
        self.config = config
        self.reg_config = registration
        self.polish_config = polish_config(registration)
        self.profile = profile if profile is not None else CallProfile()
        self.descriptors: list[np.ndarray] = []
        self.ring_keys: list[np.ndarray] = []
        # the ring keys as rows of one array (grown by doubling), for the gate's gather
        self._ring_key_rows = np.zeros((0, config.descriptor_rings))
        # descriptor distances of the newest keyframe to older ones: ``candidates`` asks twice
        # per keyframe (before and after its rows are re-read), and descriptors never change
        self._distances: dict[tuple[int, int], tuple[float, int]] = {}
        self.n_candidates = 0
        self.n_verified = 0
        self.n_rejected = 0
        self.n_ambiguous = 0
        self.n_deferred = 0
        self.n_target_reused = 0
        self._targets: OrderedDict[int, TargetSubmap] = OrderedDict()
        self._index = KeyframeIndex(config.refresh_keyframes)

    def target(self, i: int, scans: list[np.ndarray], poses: np.ndarray) -> TargetSubmap:
        """Submap(i) as a verification target, reused from the cache while its keyframes'
        relative poses are unchanged (within SUBMAP_REUSE_TOLERANCE)."""
        ms = range(max(0, i - self.config.submap_keyframes), i + 1)
        rel = np.array([between(poses[i], poses[m]) for m in ms])
        cached = self._targets.get(i)
        if cached is not None and cached.relative_poses.shape == rel.shape:
            d = rel - cached.relative_poses
            d[:, 2] = wrap_angle(d[:, 2])
            if np.max(np.abs(d)) <= SUBMAP_REUSE_TOLERANCE:
                self._targets.move_to_end(i)
                self.n_target_reused += 1
                return cached
        parts = [transform_xy(p, scans[m]) for p, m in zip(rel, ms) if len(scans[m])]
        t = TargetSubmap(np.concatenate(parts) if parts else np.zeros((0, 2)), rel)
        self._targets[i] = t
        if len(self._targets) > SUBMAP_CACHE_SIZE:
            self._targets.popitem(last=False)
        return t

    def submap(self, k: int, scans: list[np.ndarray], poses: np.ndarray) -> np.ndarray:
        """Points of keyframes k-n..k in the frame of keyframe k (current estimate)."""
        parts = []
        for m in range(max(0, k - self.config.submap_keyframes), k + 1):
            if len(scans[m]):
                parts.append(transform_xy(between(poses[k], poses[m]), scans[m]))
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    def add_keyframe(self, k: int, scans: list[np.ndarray], poses: np.ndarray) -> None:
        with self.profile("loop.descriptor"):
            D = polar_descriptor(self.submap(k, scans, poses), self.config)
        self.descriptors.append(D)
        self.ring_keys.append(D.mean(axis=1))
        n = len(self.ring_keys)
        if n > len(self._ring_key_rows):
            rows = np.zeros((max(2 * len(self._ring_key_rows), 64), D.shape[0]))
            rows[: n - 1] = self._ring_key_rows[: n - 1]
            self._ring_key_rows = rows
        self._ring_key_rows[n - 1] = self.ring_keys[-1]
        self._distances.clear()

    def _descriptor_distance(self, i: int, k: int) -> tuple[float, int]:
        key = (i, k)
        if key not in self._distances:
            self._distances[key] = descriptor_distance(self.descriptors[i], self.descriptors[k])
        return self._distances[key]

    def candidates(self, k: int, times: np.ndarray, poses: np.ndarray) -> list[tuple[int, str, np.ndarray]]:
        """(keyframe, source, guess of pose of k in that keyframe) for keyframe k."""
        c = self.config
        last = k - c.min_keyframe_gap
        if last < 0:
            return []
        # keyframe times increase: the keyframes old enough are a prefix
        n_old = min(last + 1, int(np.searchsorted(times[: last + 1], times[k] - c.min_time_gap_s, side="right")))
        if n_old <= 0:
            return []
        out: list[tuple[int, str, np.ndarray]] = []
        xy_old = poses[:n_old, :2]
        old = self._index.within(xy_old, poses[k, :2], c.distance_gate_m)
        dist = np.hypot(*(poses[old, :2] - poses[k, :2]).T)
        # a forward-looking radar shares little of the scene between views far apart in
        # heading (+-60 deg FOV: 75 deg apart they share a corner seen from two sides)
        dyaw = np.degrees(np.abs(wrap_angle(poses[old, 2] - poses[k, 2])))
        dist = np.where(dyaw <= c.max_heading_difference_deg, dist, np.inf)
        near = old[dist < c.distance_gate_m]
        for i in near[np.argsort(dist[dist < c.distance_gate_m])][: c.max_candidates]:
            out.append((int(i), "distance", between(poses[i], poses[k])))
        if c.opposite_views:
            out += self._opposite_candidates(k, n_old, poses)
        if 0 < c.max_verifications <= len(out):
            # the distance candidates fill the verifications: place matches would be cut below
            return out[: c.max_verifications]
        if c.descriptor and len(self.ring_keys) > k:
            # plausible drift: a place match farther away than drift_per_m of the path travelled
            # since then is a look-alike (corridors are self-similar), not a revisit
            path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[: k + 1, :2], axis=0).T))])
            old = self._index.within(xy_old, poses[k, :2], max(c.distance_gate_m, c.drift_per_m * path[k]))
            jump = np.hypot(*(poses[old, :2] - poses[k, :2]).T)
            old = old[jump <= np.maximum(c.distance_gate_m, c.drift_per_m * (path[k] - path[old]))]
        if c.descriptor and len(self.ring_keys) > k and old.size:
            rk = np.linalg.norm(self._ring_key_rows[old] - self.ring_keys[k], axis=1)
            seen = {i for i, _, _ in out}
            for i in old[np.argsort(rk)][: c.max_candidates]:
                if int(i) in seen:
                    continue
                d, shift = self._descriptor_distance(int(i), k)
                if d <= c.descriptor_max_distance:
                    # k rolled by `shift` sectors matches i: a bearing in i = bearing in k + yaw
                    yaw = shift * 2 * math.pi / c.descriptor_sectors
                    out.append((int(i), "descriptor", np.array([0.0, 0.0, float(wrap_angle(yaw))])))
        # the nearest by the estimate first, then the best place matches: a bound on the work
        return out[: c.max_verifications] if c.max_verifications > 0 else out

    def _opposite_candidates(self, k: int, n_old: int, poses: np.ndarray) -> list[tuple[int, str, np.ndarray]]:
        """Older keyframes (the first ``n_old``) facing keyframe k whose view centres lie within
        the distance gate of k's, nearest first (``opposite_views``)."""
        c = self.config
        ahead = np.array([c.view_ahead_m, 0.0, 0.0])
        centre_k = compose(poses[k], ahead)[:2]
        # a view centre within the gate of k's puts its keyframe within gate + view_ahead_m of it
        old = self._index.within(poses[:n_old, :2], centre_k, c.distance_gate_m + c.view_ahead_m)
        if not old.size:
            return []
        facing = np.degrees(np.abs(wrap_angle(poses[old, 2] - poses[k, 2] - math.pi))) <= c.max_heading_difference_deg
        old = old[facing]
        centres = np.array([compose(poses[i], ahead)[:2] for i in old]).reshape(-1, 2)
        d = np.hypot(*(centres - centre_k).T)
        near = old[d < c.distance_gate_m][np.argsort(d[d < c.distance_gate_m])]
        return [(int(i), "opposite", between(poses[i], poses[k])) for i in near[: c.max_candidates]]

    def _select(
        self,
        sols: list[np.ndarray],
        tgt: TargetSubmap,
        src: np.ndarray,
        guess: np.ndarray,
        chain_cov: np.ndarray | None,
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """The measurement among the multi-start solutions and the spread of its look-alikes.

        Each solution is scored on the overlap only: the source points that land in the
        target's occupied cells (``overlap_cell_m``, dilated by one cell), scored by the share
        of them within ``overlap_inlier_m`` of a target point. The plain inlier fraction
        prefers the alignment that overlaps most, which for two views of a hallway slides one
        along the other until the walls cover each other (on the loop scenario 1.5 m off while
        the pillar both views saw sat 1.4 m apart); the overlap score prefers the alignment
        whose overlap agrees. The solutions scoring within ``ambiguity_margin`` of the best are
        look-alikes (on a hallway they spread along it): the measurement is the one nearest the
        guess in the metric of ``chain_cov`` (the graph's uncertainty of the relative pose), and
        their spread enters the covariance, so the closure pins what the place pins.
        """
        c = self.config
        if tgt.occupied is None:
            tgt.occupied = OccupiedCells(tgt.xy, c.overlap_cell_m, c.overlap_dilate_cells)
        tree, occupied = target_tree(tgt), tgt.occupied
        scored = []
        for pose in sols:
            q = transform_xy(pose, src)
            inside = occupied.contains(q)
            n_in = int(inside.sum())
            if n_in < c.min_inliers:
                continue
            if len(sols) == 1:
                # one start: nothing to choose among and no look-alike spread, so the score below
                # cannot change the answer (the laser defaults verify from one start)
                return pose, np.zeros((3, 3))
            d, _ = tree.query(q[inside], k=1)
            n_eff = (
                effective_count(q[inside], self.reg_config.independent_cell_m)
                if self.reg_config.independent_cell_m > 0
                else n_in
            )
            scored.append((float(np.mean(d <= c.overlap_inlier_m)), n_in, pose, max(n_eff, 1)))
        if not scored:
            return None, np.zeros((3, 3))
        best_n = max(sc[1] for sc in scored)
        # an overlap much smaller than the largest one is a sliver that scores well by chance
        scored = [sc for sc in scored if sc[1] >= c.min_overlap_ratio * best_n]
        scored.sort(key=lambda sc: (-sc[0], -sc[1]))
        # scores closer to the best than its binomial noise (accumulated points counted once
        # per independent cell) do not tell the solutions apart
        p0, n0 = scored[0][0], scored[0][3]
        margin = max(c.ambiguity_margin, c.ambiguity_z * math.sqrt(max(p0 * (1 - p0), 0.0) / n0))
        near = np.array([sc[2] for sc in scored if sc[0] >= p0 - margin])
        # along a flat direction the data do not choose: take the look-alike the graph finds
        # most plausible (smallest correction in the chain's metric), so a loose direction
        # carries no arbitrary pull
        W = np.linalg.inv(chain_cov + 1e-6 * np.eye(3)) if chain_cov is not None else np.diag([1.0, 1.0, 100.0])
        corr = np.array([between(guess, p) for p in near])
        corr[:, 2] = wrap_angle(corr[:, 2])
        d2 = np.einsum("ni,ij,nj->n", corr, W, corr)
        best = near[int(np.argmin(d2))]
        if chain_cov is not None:
            # a look-alike the graph's drift cannot reach (the parallel corridor 3 m across)
            # is a different place, not a spread of this one
            near = near[(d2 <= c.lookalike_gate_chi2) | (d2 == d2.min())]
        dyaw = wrap_angle(near[:, 2] - best[2])
        dev = np.column_stack([near[:, :2] - best[:2], dyaw])
        # the look-alikes bound the flat direction: their summed scatter, not its mean (a
        # handful of starts underestimates how far a flat basin extends)
        spread = dev.T @ dev
        return best, spread

    def verify(
        self,
        i: int,
        k: int,
        guess: np.ndarray,
        scans: list[np.ndarray],
        poses: np.ndarray,
        source: str,
        chain_cov: Callable[[], np.ndarray | None] | None = None,
    ) -> LoopClosure | None:
        """Register submap(k) to submap(i) from ``guess`` (pose of k in i); accept by fitness,
        inlier count and covariance. A closure that passes those but not the drift gate against
        the graph's covariance of the relative pose comes back with ``deferred`` set when
        ``defer_gated`` (else None). ``chain_cov`` returns that covariance (or None: unknown);
        it is called only when a step needs it, at most once (two iSAM2 marginals, and most
        candidates of a dense log stop before the drift gate)."""
        c = self.config
        chain_cov = functools.cache(chain_cov or _unknown_cov)
        prof = self.profile
        self.n_candidates += 1
        with prof("loop.submaps"):
            tgt = self.target(i, scans, poses)
            target = tgt.xy
            src = self.submap(k, scans, poses)
        if len(target) < c.min_inliers or len(src) < c.min_inliers:
            self.n_rejected += 1
            return None
        with prof("loop.aligned_starts"):
            grid_cov = chain_cov() if source == "distance" and c.search_sigmas > 0 else None
            sols = self._aligned_starts(tgt, src, guess, start_offsets(c, grid_cov))
        if not sols:
            self.n_rejected += 1
            return None
        with prof("loop.select"):
            # (one solution: nothing to choose among, no covariance needed)
            pose, spread = self._select(sols, tgt, src, guess, chain_cov() if len(sols) > 1 else None)
        facing = math.pi if source == "opposite" else 0.0
        if pose is None or abs(math.degrees(wrap_angle(pose[2] - facing))) > c.max_heading_difference_deg:
            # (a descriptor match may propose views far apart in heading: the same rule)
            self.n_rejected += 1
            return None
        corr = self._plausible_correction(i, k, poses, pose, source)
        if corr is None:
            self.n_rejected += 1
            return None
        if source == "opposite":
            pose = self._along_from_graph(i, k, poses, corr)
        with prof("loop.covariance"):
            res = evaluate_alignment(
                target,
                src,
                pose,
                c.inlier_distance_m,
                self.reg_config,
                tree=tgt.tree,
                stats=self._covariance_stats(tgt),
            )
        cov = self._measurement_cov(res.cov + spread, source)
        deferred = self._outside_drift(corr, chain_cov(), cov, i, k, source)
        if deferred and not c.defer_gated:
            self.n_rejected += 1
            return None
        w = np.linalg.eigvalsh(cov[:2, :2])
        sig_tight, sig_loose = math.sqrt(w[0]), math.sqrt(w[1])
        sig_yaw = math.degrees(math.sqrt(cov[2, 2]))
        ok = (
            res.fitness >= c.min_fitness
            and res.n_inliers >= c.min_inliers
            and sig_tight <= c.max_sigma_m
            and sig_yaw <= c.max_sigma_yaw_deg
        )
        if sig_loose > c.max_sigma_m:
            self.n_ambiguous += 1
            cov = self._widened_along_ambiguity(cov)
        log.debug(
            "loop %d-%d (%s): fitness %.2f inliers %d sigma %.3f/%.3f m %.2f deg -> %s",
            i,
            k,
            source,
            res.fitness,
            res.n_inliers,
            sig_tight,
            sig_loose,
            sig_yaw,
            ok,
        )
        if not ok:
            self.n_rejected += 1
            return None
        res.cov = cov
        if deferred:
            self.n_deferred += 1
        else:
            self.n_verified += 1
        return LoopClosure(i, k, pose, res.cov, res.fitness, res.n_inliers, source, deferred)

    @staticmethod
    def _along_from_graph(i: int, k: int, poses: np.ndarray, corr: np.ndarray) -> np.ndarray:
        """The pose of k in i with the correction ``corr`` (3,) along k's heading taken out: a
        closure between facing views does not pin that direction (:meth:`_measurement_cov`),
        so the value along it is the graph's own and the closure carries no pull along it."""
        corr[0] = 0.0
        return compose(between(poses[i], poses[k]), corr)

    def _measurement_cov(self, cov: np.ndarray, source: str) -> np.ndarray:
        """The closure's covariance; between facing views scaled by ``opposite_cov_scale`` and
        loose along k's heading: views from the two ends of a stretch share its walls but not
        how a doorway or an object looks, and a look-alike along a corridor fits as well, so
        such a closure pins the heading and the position across, not along."""
        if source != "opposite":
            return cov
        return self._widened_along_ambiguity(self.config.opposite_cov_scale * cov, axis=np.array([1.0, 0.0]))

    def _aligned_starts(
        self, tgt: TargetSubmap, src: np.ndarray, guess: np.ndarray, offsets: np.ndarray
    ) -> list[np.ndarray]:
        """ICP of ``src`` to the target from the grid of starts ``offsets`` (per axis, m) around
        ``guess`` (coarse, then fine), each refined when ``refine`` is "distribution": the
        converged poses."""
        c = self.config
        prof = self.profile
        with prof("loop.target_statistics"):
            if tgt.voxel_map is None:
                tgt.voxel_map = VoxelHashMap(self.reg_config.voxel_size_m, 1e6, self.reg_config.max_points_per_voxel)
                tgt.voxel_map.add_points(to_xyz(tgt.xy))
            if tgt.distributions is None and self.reg_config.refine == "distribution":
                tgt.distributions = map_distributions(tgt.xy, self.polish_config)
        vmap, dist = tgt.voxel_map, tgt.distributions
        reg = Registration(self.reg_config.max_iterations, self.reg_config.convergence_criterion, 1)
        # multi-start: the guess carries the drift, and along a hallway ICP from one start
        # slides into a look-alike position with a high fitness; align from a grid of starts and
        # score them on their overlap (see _select)
        sols: list[np.ndarray] = []
        for ox in offsets:
            for oy in offsets:
                T = se2_to_matrix4(compose(np.array([ox, oy, 0.0]), guess))
                for dmax in (c.coarse_distance_m, c.fine_distance_m):
                    with prof("loop.icp"):
                        T = np.asarray(
                            reg.align_points_to_map(
                                points=to_xyz(src),
                                voxel_map=vmap,
                                initial_guess=T,
                                max_correspondance_distance=dmax,
                                kernel=dmax / 3,
                            )
                        )
                if not np.all(np.isfinite(T)):
                    continue
                pose = matrix4_to_se2(T)
                if c.icp_min_fitness > 0 and self._fitness(tgt, src, pose) < c.icp_min_fitness:
                    continue
                if dist is not None:
                    pose = self._refined(dist, src, pose)
                sols.append(pose)
        return sols

    def _fitness(self, tgt: TargetSubmap, src: np.ndarray, pose: np.ndarray) -> float:
        """The share of ``src`` placed at ``pose`` within ``inlier_distance_m`` of the target (the
        fitness :func:`evaluate_alignment` reports)."""
        with self.profile("loop.icp_fitness"):
            _, inl = nearest_inliers(target_tree(tgt), src, pose, self.config.inlier_distance_m)
            return int(inl.sum()) / max(len(src), 1)

    def _refined(self, dist: MapDistributions, src: np.ndarray, pose: np.ndarray) -> np.ndarray:
        with self.profile("loop.refine"):
            return refine_point_to_distribution(dist, src, pose, self.polish_config)

    def _covariance_stats(self, tgt: TargetSubmap) -> MapDistributions | None:
        """The target's statistics for the covariance: the polish's when they share one
        neighbourhood, else None (``evaluate_alignment`` builds the covariance's own)."""
        return tgt.distributions if self.polish_config is self.reg_config else None

    def _plausible_correction(self, i: int, k: int, poses: np.ndarray, pose: np.ndarray, source: str):
        """The correction (3,) the closure implies to the estimate, or None when it is not a
        plausible drift over the path between i and k."""
        c = self.config
        # the correction it implies must be a plausible drift: in a rectangular hallway a
        # look-alike at 90 or 180 degrees fits as well as the true place
        est = between(poses[i], poses[k])
        corr = between(est, pose)
        path = float(np.sum(np.hypot(*np.diff(poses[i : k + 1, :2], axis=0).T)))
        if abs(math.degrees(wrap_angle(corr[2]))) > max(c.min_yaw_drift_deg, c.yaw_drift_deg_per_m * path) or np.hypot(
            corr[0], corr[1]
        ) > max(c.distance_gate_m, c.drift_per_m * path):
            log.debug("loop %d-%d (%s): implausible correction %s", i, k, source, np.round(corr, 3))
            return None
        return corr

    def _outside_drift(self, corr: np.ndarray, chain_cov, cov: np.ndarray, i: int, k: int, source: str) -> bool:
        """True when the correction lies outside the drift the graph can have accumulated
        (chi-square against ``chain_cov + cov``); False without ``chain_cov``. Wraps corr's yaw."""
        c = self.config
        if chain_cov is None:
            return False
        # the correction against what the graph says about the relative pose: a place that
        # only looks alike lies far outside the drift the graph can have accumulated
        corr[2] = wrap_angle(corr[2])
        try:
            d2 = float(corr @ np.linalg.solve(chain_cov + cov, corr))
        except np.linalg.LinAlgError:
            d2 = math.inf
        if d2 > c.gate_chi2:
            log.debug(
                "loop %d-%d (%s): correction %s outside the graph's drift (d2 %.1f)%s",
                i,
                k,
                source,
                np.round(corr, 3),
                d2,
                ", deferred to the final batch" if c.defer_gated else "",
            )
            return True
        return False

    def _widened_along_ambiguity(self, cov: np.ndarray, axis: np.ndarray | None = None) -> np.ndarray:
        """With ``ambiguous_sigma_m`` > 0, the covariance loosened along its loose axis (or
        along ``axis``, a unit vector in the closure's own frame)."""
        c = self.config
        if c.ambiguous_sigma_m <= 0:
            return cov
        # look-alikes spread along one direction (a hallway): the place does not pin
        # it, and the value picked along it still carries the guess's drift, so the
        # closure constrains the other direction and the heading only
        if axis is None:
            wv, V = np.linalg.eigh(cov[:2, :2])
            loose_var = wv[1]
        else:
            V = np.column_stack([[-axis[1], axis[0]], axis])
            loose_var = float(axis @ cov[:2, :2] @ axis)
        T = np.eye(3)
        T[:2, :2] = V
        cov_rot = T.T @ cov @ T  # translation in its eigenbasis, loose axis second
        cov_rot[1, :] = cov_rot[:, 1] = 0.0
        cov_rot[1, 1] = max(loose_var, c.ambiguous_sigma_m**2)
        cov = T @ cov_rot @ T.T
        return cov
