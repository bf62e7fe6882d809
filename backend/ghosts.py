"""Ghost and clutter removal against the walls fitted to the map's own points and its occupancy grid.

Multipath ghosts are mirror images of strong reflectors across walls: they lie behind a wall
that the same keyframe's sensor sees in front of them, and the object they mirror lies in
front of it. Clutter (sidelobes, remnants of movers) lies in space that other keyframes' rays
carved free. The tests, on the consistency-filtered points, each point cast from its keyframe's
optimised pose through the radar mount:

- **behind a wall** (:func:`fit_walls`, :func:`blocking_walls`, :func:`behind_walls`): walls
  are RANSAC lines of the points cut at gaps into dense runs, kept when they block (few points
  are seen through them: a row of desks is no wall); a point is removed when its ray crosses a
  wall, it lies more than ``behind_margin_m`` beyond the wall's line, and its mirror image
  across the line has points off that wall's band around it (the reflector,
  :class:`_Reflectors`), or it lies more than ``deep_behind_m`` beyond. A point seen through
  glass has no reflector, and a point on another fitted wall is structure, unless most of that
  wall's points are mirror images themselves (:func:`mirror_walls`: a cart's image is a line);
- **behind a surface** (optional, ``surface_test``): the same on the occupancy grid's blocking
  cells, the surface's normal from the principal axes of the map points around the cell;
- **in free space**: the point's own cell (:func:`radarslam.backend.occupancy.build_occupancy`)
  has an occupancy probability below ``free_probability`` (the misses of other keyframes' rays
  outweigh its hits), and the point is not within ``wall_band_m`` of a fitted wall (grazing rays
  carve the near face of every wall's band of hits).

Removal codes (``MapPoints.removed_by``): ``KEPT``, ``CONSISTENCY`` (the multi-keyframe filter
of :mod:`radarslam.backend.mapping`), ``BEHIND_SURFACE`` (either behind test), ``FREE_SPACE``.
No file I/O here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import GhostConfig, OccupancyConfig
from radarslam.backend.occupancy import BeamModel, OccupancyGrid, build_occupancy
from radarslam.geometry import compose

KEPT, CONSISTENCY, BEHIND_SURFACE, FREE_SPACE = 0, 1, 2, 3
#: points per batch of ray samples (bounded memory: a few hundred samples a point)
_RAY_BATCH = 2000
#: ray samples per cell edge (2: no cell a ray crosses is skipped by more than a corner)
_SAMPLES_PER_CELL = 2
#: line hypotheses drawn per wall sought (pairs of nearby points; a wall's share of the pool
#: is rarely under 1 %, so a few hundred seeds hit it many times)
_WALL_HYPOTHESES = 300
#: cell of the grid in which a line hypothesis looks for its inliers (m): a line's cells span
#: 2 (wall_inlier_m + half a diagonal), about 1 m, of a map tens of metres across
_GRID_CELL_M = 0.25
#: walls sought at most (the corridor's floor plan has about 30 segments)
_MAX_WALLS = 200
#: bin along a fitted line for its coverage (m): a quarter of a door opening
_COVERAGE_BIN_M = 0.25
#: walls within this angle of each other are parallel: one mirrored across the other is no
#: reflector's image (deg)
_PARALLEL_DEG = 30.0
#: a point's local structure: the principal axes of the map points within this radius (m; wider
#: than a wall's band of hits, so that a wall's points see its direction), a line when the minor
#: variance is at most this share of the major one
_LOCAL_AXIS_RADIUS_M = 0.5
_LOCAL_AXIS_EIGEN_RATIO = 0.25
#: points whose neighbourhoods are gathered at once (bounds the memory of the pairs)
_LOCAL_AXIS_BLOCK = 2048
#: a local line within 45 deg of a fitted line runs along it (the cosine of that angle)
_CROSSING_COS = float(np.cos(np.deg2rad(45.0)))
#: the second pass of the wall fit (:func:`fit_walls`) keeps a run when at least this share of
#: its points lie on a local line along it (a line drawn through the scattered points the first
#: pass left is none)
_SECOND_PASS_ALONG_SHARE = 0.5


@dataclass(frozen=True)
class GhostContext:
    """What the ghost tests need beyond the points: the sensor mount, its beams, the configs."""

    radar_mount: tuple[float, float, float]
    beams: dict[str, BeamModel]
    occupancy: OccupancyConfig
    ghosts: GhostConfig


def cell_probability(grid: OccupancyGrid, xy: np.ndarray) -> np.ndarray:
    """Occupancy probability at world points (N, 2); 0.5 (unknown) outside the grid."""
    cell = _cell_index(grid, xy)
    out = np.full(len(xy), 0.5)
    out[cell >= 0] = grid.probability.ravel()[cell[cell >= 0]]
    return out


def surface_normals(grid: OccupancyGrid, xy: np.ndarray, cfg: GhostConfig) -> np.ndarray:
    """(H * W, 2) unit normal of the surface through each blocking cell, from the principal axes
    of the map points within ``surface_radius_m`` of its centre; NaN where the points are no
    line (a blob: a cart, a ghost cluster) or the cell does not block."""
    h, w = grid.log_odds.shape
    out = np.full((h * w, 2), np.nan)
    cells = np.nonzero(grid.probability.ravel() > cfg.blocking_probability)[0]
    if len(cells) == 0 or len(xy) < 2:
        return out
    res = grid.resolution_m
    centre = np.column_stack([(cells % w + 0.5) * res, (cells // w + 0.5) * res]) + np.asarray(grid.origin_xy_m)
    nb = cKDTree(xy).query_ball_point(centre, cfg.surface_radius_m)
    count = np.fromiter((len(n) for n in nb), dtype=np.int64, count=len(nb))
    line = count >= 3
    if not line.any():
        return out
    evals, evecs = np.linalg.eigh(_scatter_matrices(xy, [nb[i] for i in np.nonzero(line)[0]]))
    thin = evals[:, 0] <= cfg.line_eigen_ratio * evals[:, 1]
    out[cells[line][thin]] = evecs[thin, :, 0]
    return out


def _scatter_matrices(xy: np.ndarray, groups: list[list[int]]) -> np.ndarray:
    """(G, 2, 2) sample covariance (``np.cov``, n - 1) of the points ``xy[g]`` of each index group,
    batched: one gather and segment sums instead of a covariance call per group."""
    count = np.array([len(g) for g in groups], dtype=np.int64)
    flat = np.fromiter((i for g in groups for i in g), dtype=np.int64, count=int(count.sum()))
    start = np.cumsum(count) - count
    pts = xy[flat]
    mean = np.add.reduceat(pts, start, axis=0) / count[:, None]
    d = pts - np.repeat(mean, count, axis=0)
    outer = d[:, :, None] * d[:, None, :]
    return np.add.reduceat(outer, start, axis=0) / (count - 1)[:, None, None]


def behind_surface(
    xy: np.ndarray, sensor_xy: np.ndarray, grid: OccupancyGrid, normals: np.ndarray, cfg: GhostConfig
) -> np.ndarray:
    """(N,) bool: on the ray sensor -> point (world frame, one sensor position (N, 2) per point),
    more than ``behind_margin_m`` before the point, a blocking cell whose surface (its normal in
    ``normals``; a cell with none does not count) has the point more than ``behind_margin_m``
    behind it, on the side away from the sensor."""
    d = xy - sensor_xy
    r = np.hypot(d[:, 0], d[:, 1])
    step = grid.resolution_m / _SAMPLES_PER_CELL
    n = np.maximum(np.floor((r - cfg.behind_margin_m) / step).astype(np.int64), 0)
    if n.sum() == 0:
        return np.zeros(len(xy), bool)
    owner = np.repeat(np.arange(len(xy)), n)
    local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    u = d / np.maximum(r, 1e-9)[:, None]
    pts = sensor_xy[owner] + ((local + 1) * step)[:, None] * u[owner]
    cell = _cell_index(grid, pts)
    blocked = cell >= 0
    blocked[blocked] = grid.probability.ravel()[cell[blocked]] > cfg.blocking_probability
    owner, pts, cell = owner[blocked], pts[blocked], cell[blocked]
    line = ~np.isnan(normals[cell, 0])
    owner, pts, nrm = owner[line], pts[line], normals[cell[line]]
    behind = np.einsum("ij,ij->i", xy[owner] - pts, nrm)
    front = np.einsum("ij,ij->i", sensor_xy[owner] - pts, nrm)
    hit = (np.abs(behind) > cfg.behind_margin_m) & (np.sign(behind) != np.sign(front))
    out = np.zeros(len(xy), bool)
    out[owner[hit]] = True
    return out


def _cell_index(grid: OccupancyGrid, xy: np.ndarray) -> np.ndarray:
    """Flat cell index of world points (N, 2); -1 outside the grid."""
    h, w = grid.log_odds.shape
    col = np.floor((xy[:, 0] - grid.origin_xy_m[0]) / grid.resolution_m).astype(np.int64)
    row = np.floor((xy[:, 1] - grid.origin_xy_m[1]) / grid.resolution_m).astype(np.int64)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return np.where(inside, row * w + col, -1)


class _PoolTree:
    """A k-d tree over a superset of a shrinking pool of the points ``xy`` (N, 2), rebuilt when
    the pool falls below half of it: the pairs a ball query returns for points no longer in the
    pool cost less than a rebuild after every line."""

    def __init__(self, xy: np.ndarray):
        self.xy = xy
        self.alive = np.ones(len(xy), bool)
        self._build(np.arange(len(xy)))

    def _build(self, idx: np.ndarray) -> None:
        self.idx = idx
        self.in_tree = np.zeros(len(self.xy), bool)
        self.in_tree[idx] = True
        self.tree = cKDTree(self.xy[idx], balanced_tree=False, compact_nodes=False)

    def keep(self, idx: np.ndarray) -> None:
        """The pool is now the points ``idx`` (ascending indices into ``xy``); the tree is rebuilt
        when it lacks some of them (a pool grown again)."""
        self.alive[:] = False
        self.alive[idx] = True
        if len(idx) < len(self.idx) // 2 or not self.in_tree[idx].all():
            self._build(idx)

    def pairs(self, centres: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(centre, point) index pairs, the pool's points within ``radius_m`` of each centre
        (M, 2), by centre and then by point."""
        found = cKDTree(centres).sparse_distance_matrix(self.tree, radius_m, output_type="ndarray")
        n = len(self.xy)
        key = np.sort(found["i"].astype(np.int64) * n + self.idx[found["j"]])
        owner, point = key // n, key % n
        live = self.alive[point]
        return owner[live], point[live]


def _line_hypotheses(
    pool_idx: np.ndarray, tree: _PoolTree, rng: np.random.Generator, cfg: GhostConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate lines (point (M, 2), unit normal (M, 2)) through pairs of nearby points of the
    pool (the points ``pool_idx`` of ``tree``): a seed point and one of its neighbours within
    ``wall_pair_radius_m`` lie on the same wall far more often than two points drawn from the
    whole map."""
    seeds = pool_idx[rng.choice(len(pool_idx), min(_WALL_HYPOTHESES, len(pool_idx)), replace=False)]
    owner, point = tree.pairs(tree.xy[seeds], cfg.wall_pair_radius_m)
    d = tree.xy[point] - tree.xy[seeds[owner]]
    far = np.hypot(d[:, 0], d[:, 1]) > cfg.wall_pair_radius_m / 2
    d, owner = d[far], owner[far]
    n_far = np.bincount(owner, minlength=len(seeds))
    first = np.cumsum(n_far) - n_far
    has = np.nonzero(n_far)[0]
    # one draw per seed with a far neighbour, in seed order: the generator's stream decides
    v = d[[first[s] + rng.integers(int(n_far[s])) for s in has]].reshape(-1, 2)
    nrm = np.column_stack([-v[:, 1], v[:, 0]]) / np.hypot(v[:, 0], v[:, 1])[:, None]
    return tree.xy[seeds[has]].reshape(-1, 2), nrm.reshape(-1, 2)


class _CellIndex:
    """The points ``xy`` (N, 2) bucketed in square cells of ``cell_m``, those of a shrinking pool
    among them (:meth:`keep`): the cells a line's band reaches hold all its inliers, so a line's
    inliers are counted on a few of them."""

    def __init__(self, xy: np.ndarray, cell_m: float):
        self.xy = xy
        lo = xy.min(axis=0)
        ij = np.floor((xy - lo) / cell_m).astype(np.int64)
        w = int(ij[:, 0].max()) + 1
        cell = ij[:, 1] * w + ij[:, 0]
        self._order = np.argsort(cell, kind="stable")  # point indices by cell
        occupied, self._rank = np.unique(cell[self._order], return_inverse=True)
        self._centres = lo + (np.column_stack([occupied % w, occupied // w]) + 0.5) * cell_m
        self.half_diagonal_m = cell_m / np.sqrt(2.0)
        self.keep(np.arange(len(xy)))

    def keep(self, idx: np.ndarray) -> None:
        """The pool is now the points ``idx`` (indices into ``xy``); only its cells are searched."""
        alive = np.zeros(len(self.xy), bool)
        alive[idx] = True
        live = alive[self._order]
        self.members = self._order[live]
        count = np.bincount(self._rank[live], minlength=len(self._centres))
        self.start = (np.cumsum(count) - count)[count > 0]
        self.count, self.centres = count[count > 0], self._centres[count > 0]

    def near_line(self, p0: np.ndarray, nrm: np.ndarray, margin_m: float) -> np.ndarray:
        """(M, C) bool: cell c may hold points within ``margin_m`` of line m (point ``p0``, unit
        normal ``nrm``, (M, 2)): its centre lies within ``margin_m`` plus half a diagonal."""
        # outer products, not a (M, 2) @ (2, C) matmul: BLAS is slow at an inner dimension of 2
        across = np.multiply.outer(nrm[:, 0], self.centres[:, 0]) + np.multiply.outer(nrm[:, 1], self.centres[:, 1])
        across -= np.einsum("ij,ij->i", p0, nrm)[:, None]
        return np.abs(across) < margin_m + self.half_diagonal_m + 1e-9

    def points_of(self, cells: np.ndarray) -> np.ndarray:
        """Indices into ``xy`` of the pool's points in ``cells`` (indices of the pool's cells)."""
        n = self.count[cells]
        return self.members[np.repeat(self.start[cells], n) + np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)]


def _best_line(cells: _CellIndex, p0: np.ndarray, nrm: np.ndarray, inlier_m: float) -> tuple[int, int]:
    """(index, inliers) of the line (point ``p0``, unit normal ``nrm``, (M, 2)) with most of the
    pool's points (``cells``) within ``inlier_m``, the first of equals, as an argmax over every
    line's count. Each line's points in the cells its band reaches bound its count from above;
    the lines are counted exactly in order of that bound until the bound falls below the best."""
    near = cells.near_line(p0, nrm, inlier_m)
    bound = (near * cells.count).sum(axis=1)
    best, best_count = -1, -1
    for m in np.argsort(-bound, kind="stable"):
        if bound[m] < best_count:
            break
        pts = cells.xy[cells.points_of(np.nonzero(near[m])[0])]
        count = int((np.abs((pts - p0[m]) @ nrm[m]) < inlier_m).sum())
        if count > best_count or (count == best_count and m < best):
            best, best_count = int(m), count
    return best, best_count


def _inlier_runs(t: np.ndarray, cfg: GhostConfig) -> list[np.ndarray]:
    """Index sets of the inliers (positions ``t`` along the line, m) that form runs with no gap
    over ``wall_gap_m`` (a door opening splits a wall) and are long and dense enough to be a wall
    (a line drawn through scattered clutter is neither)."""
    order = np.argsort(t)
    breaks = np.nonzero(np.diff(t[order]) > cfg.wall_gap_m)[0] + 1
    runs = []
    for r in np.split(order, breaks):
        length_m = np.ptp(t[r]) if len(r) else 0.0
        if length_m < cfg.wall_min_length_m or len(r) < cfg.wall_min_points:
            continue
        # a wall's points cover it; a line through two dense blobs and sparse clutter does not
        bins = np.floor((t[r] - t[r].min()) / _COVERAGE_BIN_M).astype(np.int64)
        if len(np.unique(bins)) >= cfg.wall_min_coverage * (bins.max() + 1):
            runs.append(r)
    return runs


def _crosses_path(seg: np.ndarray, path_xy: np.ndarray) -> bool:
    """Whether the segment ``x0 y0 x1 y1`` crosses the polyline ``path_xy`` (K, 2): the robot
    drove through it, so it is no wall (a cart's smear across the corridor, say)."""
    if len(path_xy) < 2:
        return False
    a, b = seg[:2], seg[2:]
    p, q = path_xy[:-1], path_xy[1:]

    def side(o, d, x):  # sign of the cross product (d - o) x (x - o), rows of x
        return np.sign(
            (d[..., 0] - o[..., 0]) * (x[..., 1] - o[..., 1]) - (d[..., 1] - o[..., 1]) * (x[..., 0] - o[..., 0])
        )

    return bool(np.any((side(a, b, p) != side(a, b, q)) & (side(p, q, a) != side(p, q, b))))


def fit_walls(xy: np.ndarray, cfg: GhostConfig, path_xy: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """(L, 4) wall segments ``x0 y0 x1 y1`` (m) found in map points (N, 2): greedy RANSAC, the
    line with most points within ``wall_inlier_m`` first, refined by total least squares on its
    inliers, cut at gaps into runs (:func:`_inlier_runs`); the points of its band (``wall_band_m``) leave the pool and
    the next line is sought, until no line has ``wall_min_points`` inliers. A segment that the
    sensor's path ``path_xy`` (K, 2) crosses is dropped. Then a second such pass over every point
    but those of the found walls' bands that lie on a local line along their wall
    (:func:`local_line_axes`): a wall that an earlier line's band cut below a wall's length (an
    end wall crossed by a row of desks whose mirror images continue past it) is found whole."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    if len(xy) < cfg.wall_min_points:
        return np.zeros((0, 4))
    finder = _WallFinder(xy, cfg, path_xy, seed)
    taken = finder.run(np.arange(len(xy)))
    finder.first_pass = np.asarray(finder.segs, float).reshape(-1, 4)
    finder.run(np.setdiff1d(np.arange(len(xy)), taken), _SECOND_PASS_ALONG_SHARE)
    return np.asarray(finder.segs, float).reshape(-1, 4)


class _WallFinder:
    """The greedy line search of :func:`fit_walls` over pools of the points ``xy``; the segments
    found accumulate in ``segs``."""

    def __init__(self, xy: np.ndarray, cfg: GhostConfig, path_xy: np.ndarray | None, seed: int):
        self.xy, self.cfg, self.path_xy = xy, cfg, path_xy
        self.rng = np.random.default_rng(seed)
        self.tree, self.cells = _PoolTree(xy), _CellIndex(xy, _GRID_CELL_M)
        self._axes: np.ndarray | None = None
        self.segs: list[np.ndarray] = []
        self.first_pass = np.zeros((0, 4))

    @property
    def axes(self) -> np.ndarray:
        if self._axes is None:
            self._axes = local_line_axes(self.xy)
        return self._axes

    def _along(self, idx: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """(len(idx),) bool: the point lies on a local line within 45 deg of ``direction``."""
        ax = self.axes[idx]
        return ax.any(axis=1) & (np.abs(ax @ direction) >= _CROSSING_COS)

    def _runs_behind_a_wall(self, seg: np.ndarray) -> bool:
        """Whether the segment crosses a wall of the first pass and runs on more than half a
        wall's length (``wall_min_length_m`` / 2) on its far side from the sensor's path: a wall
        does not run through a wall; a reflector's face and its images beyond the wall do."""
        if self.path_xy is None or not len(self.path_xy):
            return False
        a, b = seg[:2], seg[2:]
        for w in self.first_pass:
            if not _crosses_path(seg, w.reshape(2, 2)):
                continue
            u = (w[2:] - w[:2]) / max(np.hypot(*(w[2:] - w[:2])), 1e-12)
            n = np.array([-u[1], u[0]])
            sa, sb = (a - w[:2]) @ n, (b - w[:2]) @ n
            x = a + (b - a) * sa / (sa - sb)  # the crossing
            near = self.path_xy[np.argmin(np.hypot(*(self.path_xy - x).T))]
            far_end = a if np.sign(sa) != np.sign((near - w[:2]) @ n) else b
            if np.hypot(*(far_end - x)) > self.cfg.wall_min_length_m / 2:
                return True
        return False

    def run(self, pool_idx: np.ndarray, along_share: float = 0.0) -> np.ndarray:
        """Lines from the pool ``pool_idx`` (indices into ``xy``) until none has enough inliers;
        a run is a wall when at least ``along_share`` of its points lie on a local line along it.
        Returns the points of the bands of the runs found that lie on a local line along them
        (not those of a wall across the band, nor those where two walls meet)."""
        cfg, taken = self.cfg, []
        for _ in range(_MAX_WALLS):
            if len(pool_idx) < cfg.wall_min_points:
                break
            pool = self.xy[pool_idx]
            self.tree.keep(pool_idx)
            self.cells.keep(pool_idx)
            p0, nrm = _line_hypotheses(pool_idx, self.tree, self.rng, cfg)
            if len(p0) == 0:
                break
            best, best_count = _best_line(self.cells, p0, nrm, cfg.wall_inlier_m)
            if best_count < cfg.wall_min_points:
                break
            centroid, direction, runs_t = self._line(pool, pool_idx, p0[best], nrm[best], along_share)
            used, band = _used_by_line(pool, centroid, direction, runs_t, cfg)
            taken.append(pool_idx[band][self._along(pool_idx[band], direction)])
            pool_idx = pool_idx[~used]
        return np.concatenate(taken) if taken else np.zeros(0, np.int64)

    def _line(
        self, pool: np.ndarray, pool_idx: np.ndarray, p0: np.ndarray, nrm: np.ndarray, along_share: float
    ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """The line through the inliers among the pool's points ``pool`` (``xy[pool_idx]``) of the
        hypothesis (``p0``, ``nrm``), refined by total least squares: its centroid, direction and
        runs (positions along it, m) of which at least ``along_share`` of the points lie on a
        local line along it; each run not crossed by the sensor's path is a wall segment."""
        cfg = self.cfg
        inl = np.nonzero(np.abs((pool - p0) @ nrm) < cfg.wall_inlier_m)[0]
        centroid = pool[inl].mean(axis=0)
        direction = np.linalg.svd(pool[inl] - centroid, full_matrices=False)[2][0]
        normal = np.array([-direction[1], direction[0]])
        inl = np.nonzero(np.abs((pool - centroid) @ normal) < cfg.wall_inlier_m)[0]
        t = (pool[inl] - centroid) @ direction
        runs = _inlier_runs(t, cfg)
        if along_share > 0:
            runs = [r for r in runs if np.mean(self._along(pool_idx[inl[r]], direction)) >= along_share]
        for r in runs:
            seg = np.r_[centroid + t[r].min() * direction, centroid + t[r].max() * direction]
            if self.path_xy is not None and _crosses_path(seg, self.path_xy):
                continue
            if along_share > 0 and self._runs_behind_a_wall(seg):
                continue
            self.segs.append(seg)
        return centroid, direction, [t[r] for r in runs]


def local_line_axes(xy: np.ndarray) -> np.ndarray:
    """(N, 2) unit direction of the local line through each point (N, 2): the major axis of the
    points within ``_LOCAL_AXIS_RADIUS_M``; (0, 0) where they form no line (minor variance above
    ``_LOCAL_AXIS_EIGEN_RATIO`` x the major, or fewer than 3 points). In blocks of
    ``_LOCAL_AXIS_BLOCK`` points: a dense wall holds hundreds of points within the radius, and
    the neighbour pairs of a whole map at once would take gigabytes."""
    tree = cKDTree(xy)
    out = np.zeros_like(xy, dtype=float)
    for lo in range(0, len(xy), _LOCAL_AXIS_BLOCK):
        block = xy[lo : lo + _LOCAL_AXIS_BLOCK]
        pairs = cKDTree(block).sparse_distance_matrix(tree, _LOCAL_AXIS_RADIUS_M, output_type="ndarray")
        i, j, n = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64), len(block)
        self_pair = np.arange(n)  # a point at distance 0 from itself is not a stored entry
        i, j = np.r_[i[i + lo != j], self_pair], np.r_[j[i + lo != j], self_pair + lo]
        count = np.bincount(i, minlength=n).astype(float)
        mean = np.column_stack([np.bincount(i, xy[j, k], minlength=n) for k in (0, 1)]) / count[:, None]
        d = xy[j] - mean[i]
        a, b, c = (np.bincount(i, w, minlength=n) / count for w in (d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2))
        half_gap = np.sqrt(((a - c) / 2) ** 2 + b**2)
        major, minor = (a + c) / 2 + half_gap, (a + c) / 2 - half_gap
        angle = 0.5 * np.arctan2(2 * b, a - c)
        line = (count >= 3) & (minor <= _LOCAL_AXIS_EIGEN_RATIO * major) & (major > 0)
        out[lo : lo + n] = np.column_stack([np.cos(angle), np.sin(angle)]) * line[:, None]
    return out


def _used_by_line(
    pool: np.ndarray, centroid: np.ndarray, direction: np.ndarray, runs_t: list[np.ndarray], cfg: GhostConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool: the points of ``pool`` a fitted line takes out of the pool. Along each of its
    runs (positions ``runs_t`` along the line, m) the whole band of hits (``wall_band_m``): no
    second line inside the same wall's band; off its runs only its own inliers
    (``wall_inlier_m``): a line's scattered inliers form no other wall either, but the band of an
    infinite line through a row of desks would cut a strip out of every wall it crosses (the end
    wall of a corridor, seen sparsely from far away, no longer holds a run). Also (N,) bool: the
    points of the runs' bands."""
    normal = np.array([-direction[1], direction[0]])
    across = np.abs((pool - centroid) @ normal)
    along = (pool - centroid) @ direction
    used = across < cfg.wall_inlier_m
    band = np.zeros(len(pool), bool)
    for t in runs_t:
        band |= (across < cfg.wall_band_m) & (along >= t.min() - cfg.wall_band_m) & (along <= t.max() + cfg.wall_band_m)
    return used | band, band


def _beyond_segment(
    xy: np.ndarray, sensor_xy: np.ndarray, seg: np.ndarray, margin_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which points (N, 2) a wall segment ``x0 y0 x1 y1`` hides from their sensors (N, 2): the
    ray sensor -> point crosses the segment and the point lies more than ``margin_m`` beyond its
    line. Returns that mask and each point's signed distance to the line along its left normal."""
    hidden, s_p, _ = _crossings(xy, sensor_xy, seg, margin_m)
    return hidden, s_p


def _crossings(
    xy: np.ndarray, sensor_xy: np.ndarray, seg: np.ndarray, margin_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_beyond_segment`'s mask and signed distances, and where each ray meets the
    segment's line (m along it from its first end)."""
    a, u = seg[:2], seg[2:] - seg[:2]
    length = np.hypot(*u)
    u = u / max(length, 1e-12)
    n = np.array([-u[1], u[0]])
    s_p, s_s = (xy - a) @ n, (sensor_xy - a) @ n
    cross = (np.sign(s_p) != np.sign(s_s)) & (np.abs(s_p) > margin_m)
    # where the ray meets the wall's line, along the wall
    frac = s_s / np.where(cross, s_s - s_p, 1.0)
    t = ((sensor_xy - a) + frac[:, None] * (xy - sensor_xy)) @ u
    return cross & (t >= 0) & (t <= length), s_p, t


def through_opaque(
    xy: np.ndarray, sensor_xy: np.ndarray, walls: np.ndarray, mirrored: np.ndarray, cfg: GhostConfig
) -> np.ndarray:
    """(N,) bool: the point's ray crosses a stretch of a wall of ``walls`` that hides almost
    nothing, more than ``behind_margin_m`` before the point: along each wall, in bins of
    ``opaque_bin_m``, at most ``wall_see_through_share`` of the points on the bin (within
    ``wall_inlier_m``) or seen through it (other than the mirror images, ``mirrored``) are seen
    through it. A concrete wall's own detections smeared across it in azimuth land there; a glass
    door's stretch, with the room behind it seen through it, is not opaque, nor is a door opening
    (no points on it)."""
    out = np.zeros(len(xy), bool)
    for seg in walls:
        hidden, _, t = _crossings(xy, sensor_xy, seg, cfg.behind_margin_m)
        length = float(np.hypot(*(seg[2:] - seg[:2])))
        n_bins = max(int(np.ceil(length / cfg.opaque_bin_m)), 1)
        u = (seg[2:] - seg[:2]) / max(length, 1e-12)
        on = near_walls(xy, seg[None], cfg.wall_inlier_m)
        t_on = np.clip((xy[on] - seg[:2]) @ u, 0.0, length)
        seen = hidden & ~mirrored
        n_on = np.bincount(_bins(t_on, cfg.opaque_bin_m, n_bins), minlength=n_bins)
        n_through = np.bincount(_bins(t[seen], cfg.opaque_bin_m, n_bins), minlength=n_bins)
        opaque = (n_on > 0) & (n_through <= cfg.wall_see_through_share * (n_through + n_on))
        # the wall's ends are no stretch: a side room's wall is seen past the corner it makes
        idx = np.nonzero(hidden & (t > cfg.opaque_end_m) & (t < length - cfg.opaque_end_m))[0]
        out[idx[opaque[_bins(t[idx], cfg.opaque_bin_m, n_bins)]]] = True
    return out


def _bins(t_m: np.ndarray, bin_m: float, n_bins: int) -> np.ndarray:
    """Bin index of positions ``t_m`` (m, >= 0) along a wall of ``n_bins`` bins of ``bin_m``."""
    return np.minimum((t_m / bin_m).astype(np.int64), n_bins - 1)


def _extended(seg: np.ndarray, by_m: float) -> np.ndarray:
    """The segment ``x0 y0 x1 y1`` lengthened by ``by_m`` at both ends."""
    u = (seg[2:] - seg[:2]) / max(np.hypot(*(seg[2:] - seg[:2])), 1e-12)
    return np.r_[seg[:2] - by_m * u, seg[2:] + by_m * u]


def _wall_bands(map_xy: np.ndarray, walls: np.ndarray, cfg: GhostConfig) -> np.ndarray:
    """(L, N) bool: the map points within ``reflector_band_m`` of each wall of ``walls`` (L, 4),
    computed once for the reflector sets of every wall (:class:`_Reflectors`)."""
    bands = np.zeros((len(walls), len(map_xy)), bool)
    for i, w in enumerate(walls):
        bands[i] = near_walls(map_xy, w[None], cfg.reflector_band_m)
    return bands


class _Reflectors:
    """The map points (``map_xy``) that can be the reflector of a mirror image across wall ``i``
    of ``walls`` (:meth:`of`): those off the band of hits (``bands``, :func:`_wall_bands`) of this
    wall and of every wall within ``_PARALLEL_DEG`` of it. A box against the end wall mirrors
    across the side walls; a wall mirrored across a parallel wall lands on another parallel wall
    (the room behind a corridor's glass onto the far corridor wall), which the simulator,
    mirroring objects and people only, never makes a ghost of. One tree per distinct set of
    parallel walls: the walls of a building share a few directions."""

    def __init__(self, map_xy: np.ndarray, walls: np.ndarray, bands: np.ndarray):
        self.map_xy, self.walls, self.bands = map_xy, walls, bands
        self._trees: dict[bytes, cKDTree] = {}
        self._all: cKDTree | None = None

    def density(self, xy: np.ndarray, radius_m: float) -> np.ndarray:
        """(N,) number of map points within ``radius_m`` of each point (N, 2), itself included."""
        if self._all is None:
            self._all = cKDTree(self.map_xy)
        return self._all.query_ball_point(xy, radius_m, return_length=True)

    def of(self, i: int) -> cKDTree:
        seg, walls = self.walls[i], self.walls
        u = (seg[2:] - seg[:2]) / max(np.hypot(*(seg[2:] - seg[:2])), 1e-12)
        d = walls[:, 2:] - walls[:, :2]
        cos = np.abs(d @ u) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        parallel = cos > np.cos(np.radians(_PARALLEL_DEG))
        parallel[i] = True
        key = np.packbits(parallel).tobytes()
        if key not in self._trees:
            self._trees[key] = cKDTree(self.map_xy[~self.bands[parallel].any(axis=0)])
        return self._trees[key]


def _mirror_images(
    xy: np.ndarray, seg: np.ndarray, s_p: np.ndarray, reflectors: _Reflectors, i: int, cfg: GhostConfig
) -> np.ndarray:
    """(N,) bool: the mirror image of each point (N, 2, its signed distance ``s_p`` to the line
    of ``seg``, wall ``i`` of ``reflectors.walls``) across that line has ``mirror_min_points``
    reflectors (:meth:`_Reflectors.of`) within ``mirror_radius_m``: the real reflector a
    first-order multipath ghost is the image of; and at least ``mirror_density_ratio`` times as
    many as the map holds around the point itself. An image comes back weaker than its reflector
    (one bounce more, a longer path), so fewer of its detections pass CFAR; a side room's wall
    seen through a glass stretch or past a corridor wall's end is denser than the clutter its
    mirror image happens to land on."""
    if len(xy) == 0:
        return np.zeros(0, bool)
    u = (seg[2:] - seg[:2]) / max(np.hypot(*(seg[2:] - seg[:2])), 1e-12)
    mirror = xy - 2.0 * s_p[:, None] * np.array([-u[1], u[0]])
    n_reflectors = reflectors.of(i).query_ball_point(mirror, cfg.mirror_radius_m, return_length=True)
    image = n_reflectors >= cfg.mirror_min_points
    if cfg.mirror_density_ratio > 0 and image.any():
        own = reflectors.density(xy[image], cfg.mirror_radius_m)
        image[np.nonzero(image)[0][n_reflectors[image] < cfg.mirror_density_ratio * own]] = False
    return image


def blocking_walls(
    walls: np.ndarray, xy: np.ndarray, sensor_xy: np.ndarray, map_xy: np.ndarray, cfg: GhostConfig
) -> np.ndarray:
    """The wall segments (L, 4) that block: of the map points (N, 2, each with its sensor
    position) on a segment (within ``wall_inlier_m``) or seen through it (hidden by it,
    :func:`_beyond_segment`, and no mirror image of a reflector among ``map_xy``), at most
    ``wall_see_through_share`` are seen through it. Behind a wall the sensor sees ghosts (mirror
    images) and a room through glass, a few against the wall's own hits; through a row of desks
    or a line of clutter across the corridor it sees the walls beyond, as many as on the line."""
    keep = []
    reflectors = _Reflectors(map_xy, walls, _wall_bands(map_xy, walls, cfg))
    for i, seg in enumerate(walls):
        hidden, s_p = _beyond_segment(xy, sensor_xy, seg, cfg.behind_margin_m)
        idx = np.nonzero(hidden)[0]
        through = len(idx)
        if len(idx):
            through -= int(_mirror_images(xy[idx], seg, s_p[idx], reflectors, i, cfg).sum())
        on = int(near_walls(xy, seg[None], cfg.wall_inlier_m).sum())
        keep.append(through <= cfg.wall_see_through_share * (through + on))
    return walls[np.asarray(keep, bool)] if len(walls) else walls


def behind_walls(
    xy: np.ndarray, sensor_xy: np.ndarray, walls: np.ndarray, map_xy: np.ndarray, cfg: GhostConfig
) -> np.ndarray:
    """(N,) bool: the point is a mirror image across a wall. The ray sensor -> point (world
    frame, one sensor position per point) crosses a wall segment of ``walls`` (L, 4), lengthened
    by ``wall_extend_m``, the point lies more than ``behind_margin_m`` beyond its line, and its
    mirror image across the line, on the sensor's side, has reflectors among the map points
    ``map_xy`` around it (:func:`_mirror_images`), or it lies more than ``deep_behind_m`` beyond
    (the reflector may be out of the map: behind the radar, say). A point behind a line of
    desks, or seen through a glass wall, has no such reflector."""
    mirrored, deep = mirrored_or_deep(xy, sensor_xy, walls, map_xy, cfg)
    return mirrored | deep


def mirrored_or_deep(
    xy: np.ndarray,
    sensor_xy: np.ndarray,
    walls: np.ndarray,
    map_xy: np.ndarray,
    cfg: GhostConfig,
    grid: OccupancyGrid | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The two reasons of :func:`behind_walls`, apart: (N,) bool the point is the mirror image of
    a reflector across a wall, (N,) bool it lies beyond ``deep_behind_m`` (and is no such image
    across an earlier wall of ``walls``). With the occupancy ``grid``, a ray that crosses a
    wall's extension (``wall_extend_m``) in free space (:func:`_through_open_extension`) is not
    hidden by it."""
    mirrored, deep = np.zeros(len(xy), bool), np.zeros(len(xy), bool)
    reflectors = _Reflectors(map_xy, walls, _wall_bands(map_xy, walls, cfg))
    for i, seg in enumerate(walls):
        hidden, s_p, t = _crossings(xy, sensor_xy, _extended(seg, cfg.wall_extend_m), cfg.behind_margin_m)
        if grid is not None and cfg.wall_extend_free_probability > 0:
            h = np.nonzero(hidden)[0]
            hidden[h[_through_open_extension(seg, t[h], grid, cfg)]] = False
        cand = np.nonzero(hidden & ~mirrored & ~deep)[0]
        if len(cand) == 0:
            continue
        image = _mirror_images(xy[cand], seg, s_p[cand], reflectors, i, cfg)
        mirrored[cand[image]] = True
        deep[cand[~image & (np.abs(s_p[cand]) > cfg.deep_behind_m)]] = True
    return mirrored, deep


def _through_open_extension(seg: np.ndarray, t_m: np.ndarray, grid: OccupancyGrid, cfg: GhostConfig) -> np.ndarray:
    """(N,) bool: a ray meets the line of wall ``seg`` at ``t_m`` (m along the wall lengthened by
    ``wall_extend_m``, :func:`_crossings`) beyond the fitted segment's ends, in a cell whose
    occupancy probability is below ``wall_extend_free_probability``: the rays of the keyframes
    went through there, so it is an opening (a doorway next to the wall's end), not a stretch of
    the wall that something in front of it hid."""
    length = float(np.hypot(*(seg[2:] - seg[:2])))
    u = (seg[2:] - seg[:2]) / max(length, 1e-12)
    t_seg = t_m - cfg.wall_extend_m  # along the fitted segment, from its first end
    beyond = (t_seg < 0) | (t_seg > length)
    out = np.zeros(len(t_m), bool)
    if beyond.any():
        at = seg[:2] + np.clip(t_seg[beyond], -cfg.wall_extend_m, length + cfg.wall_extend_m)[:, None] * u
        out[beyond] = cell_probability(grid, at) < cfg.wall_extend_free_probability
    return out


def mirror_walls(walls: np.ndarray, xy: np.ndarray, mirrored: np.ndarray, cfg: GhostConfig) -> np.ndarray:
    """(L,) bool: more than ``mirror_wall_share`` of the points (N, 2) on the wall (within
    ``wall_inlier_m``) are mirror images across another wall (``mirrored``, :func:`mirrored_or_deep`):
    the image of an extended reflector (a cart's side) fitted as a line, no structure."""
    out = np.zeros(len(walls), bool)
    for i, w in enumerate(walls):
        on = near_walls(xy, w[None], cfg.wall_inlier_m)
        out[i] = on.any() and mirrored[on].mean() > cfg.mirror_wall_share
    return out


def near_walls(xy: np.ndarray, walls: np.ndarray, margin_m: float) -> np.ndarray:
    """(N,) bool: the point lies within ``margin_m`` of a wall segment."""
    out = np.zeros(len(xy), bool)
    for x0, y0, x1, y1 in walls:
        # only the points in the segment's box grown by the margin can be that close
        box = np.nonzero(
            (xy[:, 0] > min(x0, x1) - margin_m)
            & (xy[:, 0] < max(x0, x1) + margin_m)
            & (xy[:, 1] > min(y0, y1) - margin_m)
            & (xy[:, 1] < max(y0, y1) + margin_m)
        )[0]
        a, u, p = np.array([x0, y0]), np.array([x1 - x0, y1 - y0]), xy[box]
        t = np.clip((p - a) @ u / max(u @ u, 1e-12), 0.0, 1.0)
        out[box[np.hypot(*(p - a - t[:, None] * u).T) < margin_m]] = True
    return out


def ghost_removal(
    xy_world: np.ndarray, mode: np.ndarray, keyframe: np.ndarray, keyframe_poses: np.ndarray, ctx: GhostContext
) -> tuple[np.ndarray, np.ndarray | None]:
    """(N,) int8 removal code (``KEPT``, ``BEHIND_SURFACE``, ``FREE_SPACE``) of each point, and
    the blocking walls (L, 4) fitted to the points (None: removal off), which the map's object
    clustering reuses."""
    out = np.full(len(xy_world), KEPT, dtype=np.int8)
    if len(xy_world) == 0 or not ctx.ghosts.enabled:
        return out, None
    grid = build_occupancy(xy_world, mode, keyframe, keyframe_poses, ctx.radar_mount, ctx.beams, ctx.occupancy)
    mount = np.asarray(ctx.radar_mount, float)
    sensors = np.array([compose(p, mount)[:2] for p in np.asarray(keyframe_poses, float).reshape(-1, 3)])
    ok = (keyframe >= 0) & (keyframe < len(sensors))
    idx = np.nonzero(ok)[0]
    g = ctx.ghosts
    walls = blocking_walls(fit_walls(xy_world, g, sensors), xy_world[idx], sensors[keyframe[idx]], xy_world, g)
    mirrored, deep = mirrored_or_deep(xy_world[idx], sensors[keyframe[idx]], walls, xy_world, g, grid)
    behind = mirrored | deep
    if g.behind_opaque:
        behind |= through_opaque(xy_world[idx], sensors[keyframe[idx]], walls, mirrored, g)
    if g.behind_spares_walls:
        # a point on a fitted wall is structure (the real wall behind a row of desks taken for a
        # wall), not a mirror image: the simulator, like physics, mirrors objects, not walls;
        # unless the wall's own points are mirror images (a cart's image is a line too)
        walls = walls[~mirror_walls(walls, xy_world[idx], mirrored, g)]
        behind &= ~near_walls(xy_world[idx], walls, g.wall_inlier_m)
    out[idx[behind]] = BEHIND_SURFACE
    if g.surface_test:
        normals = surface_normals(grid, xy_world, g)
        for lo in range(0, len(idx), _RAY_BATCH):
            b = idx[lo : lo + _RAY_BATCH]
            out[b[behind_surface(xy_world[b], sensors[keyframe[b]], grid, normals, g)]] = BEHIND_SURFACE
    free = cell_probability(grid, xy_world) < g.free_probability
    out[(out == KEPT) & free & ~near_walls(xy_world, walls, g.wall_band_m)] = FREE_SPACE
    return out, walls
