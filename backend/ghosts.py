"""Ghost and clutter removal against the occupancy grid of the map's own points.

Multipath ghosts are mirror images of strong reflectors across walls: they lie behind a surface
that the same keyframe's sensor sees in front of them. Clutter (sidelobes, remnants of movers)
lies in space that other keyframes' rays carved free. Two tests on the grid of the
consistency-filtered points (:func:`radarslam.backend.occupancy.build_occupancy`), each point
cast from its keyframe's optimised pose through the radar mount:

- **behind a surface**: a cell with occupancy probability above ``blocking_probability`` lies on
  the point's ray more than ``behind_margin_m`` before it, and the point lies more than
  ``behind_margin_m`` behind the surface through that cell, measured along the surface's normal
  (the principal axes of the map points around the cell; cells whose points form no line, such
  as a cart or a cluster of ghosts, block nothing). Measured along the ray, a wall point seen
  at grazing incidence would be far "behind" its own wall's band of hits; across the wall it
  is within the band's thickness;
- **in free space**: the point's own cell has an occupancy probability below
  ``free_probability``: the misses of other keyframes' rays outweigh its hits.

Removal codes (``MapPoints.removed_by``): ``KEPT``, ``CONSISTENCY`` (the multi-keyframe filter
of :mod:`radarslam.backend.mapping`), ``BEHIND_SURFACE``, ``FREE_SPACE``. No file I/O here.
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


@dataclass(frozen=True)
class GhostContext:
    """What the ghost tests need beyond the points: the sensor mount, its beams, the configs."""

    radar_mount: tuple[float, float, float]
    beams: dict[str, BeamModel]
    occupancy: OccupancyConfig
    ghosts: GhostConfig


def _cell_probability(grid: OccupancyGrid, xy: np.ndarray) -> np.ndarray:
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
    for c, nb in zip(cells, cKDTree(xy).query_ball_point(centre, cfg.surface_radius_m)):
        if len(nb) < 3:
            continue
        evals, evecs = np.linalg.eigh(np.cov(xy[nb].T))
        if evals[0] <= cfg.line_eigen_ratio * evals[1]:
            out[c] = evecs[:, 0]
    return out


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


def ghost_removal(
    xy_world: np.ndarray, mode: np.ndarray, keyframe: np.ndarray, keyframe_poses: np.ndarray, ctx: GhostContext
) -> np.ndarray:
    """(N,) int8 removal code (``KEPT``, ``BEHIND_SURFACE``, ``FREE_SPACE``) of each point."""
    out = np.full(len(xy_world), KEPT, dtype=np.int8)
    if len(xy_world) == 0 or not ctx.ghosts.enabled:
        return out
    grid = build_occupancy(xy_world, mode, keyframe, keyframe_poses, ctx.radar_mount, ctx.beams, ctx.occupancy)
    mount = np.asarray(ctx.radar_mount, float)
    sensors = np.array([compose(p, mount)[:2] for p in np.asarray(keyframe_poses, float).reshape(-1, 3)])
    ok = (keyframe >= 0) & (keyframe < len(sensors))
    idx = np.nonzero(ok)[0]
    normals = surface_normals(grid, xy_world, ctx.ghosts)
    for lo in range(0, len(idx), _RAY_BATCH):
        b = idx[lo : lo + _RAY_BATCH]
        out[b[behind_surface(xy_world[b], sensors[keyframe[b]], grid, normals, ctx.ghosts)]] = BEHIND_SURFACE
    free = _cell_probability(grid, xy_world) < ctx.ghosts.free_probability
    out[(out == KEPT) & free] = FREE_SPACE
    return out
