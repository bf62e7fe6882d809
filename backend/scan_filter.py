"""A keyframe scan filtered by the free space of the keyframes before it, ahead of its registration.

The map stage removes ghosts and clutter (:mod:`radarslam.backend.ghosts`) only after the run,
so the scan-to-map registration sees them all: detections that move with the sensor (a few
metres ahead in a corridor) pull its heading. Online, the keyframes registered so far already
carved free space: the new scan's points in cells their rays crossed, far from any hit, are
dropped before the scan is registered and enters the local map. The grid is the map stage's
inverse sensor model (:func:`radarslam.backend.occupancy.build_occupancy`) over the last
``ScanFilterConfig.keyframes`` scans at their local-map poses, in the frame of the guess the
new scan is registered from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from radarslam.backend.config import GhostConfig, OccupancyConfig, ScanFilterConfig
from radarslam.backend.ghosts import cell_probability, fit_walls, near_walls
from radarslam.backend.occupancy import BeamModel, OccupancyGrid, build_occupancy
from radarslam.geometry import transform_xy


@dataclass(frozen=True)
class ScanSensor:
    """The sensor the free space is carved with: its mount in the robot frame and its beams per
    point mode (:func:`radarslam.backend.occupancy.beam_models` of the log's radar config)."""

    radar_mount: tuple[float, float, float]
    beams: dict[str, BeamModel]


@dataclass(frozen=True)
class OlderScans:
    """The keyframe scans before the new one: points (robot frame), the mode of each point, and
    each scan's pose (T_world_robot, the local map's)."""

    scans: list[np.ndarray]
    modes: list[np.ndarray]
    poses: list[np.ndarray]

    def empty(self) -> bool:
        return sum(len(s) for s in self.scans) == 0

    def world_xy(self) -> np.ndarray:
        return np.vstack([transform_xy(p, s) for p, s in zip(self.poses, self.scans)]).reshape(-1, 2)


def older_grid(
    older: OlderScans, sensor: ScanSensor, occupancy: OccupancyConfig, cfg: ScanFilterConfig
) -> OccupancyGrid:
    """The occupancy grid of the older scans at their poses, at the filter's resolution."""
    mode = np.concatenate([np.asarray(m).astype(str) for m in older.modes])
    keyframe = np.repeat(np.arange(len(older.scans)), [len(s) for s in older.scans])
    grid_cfg = occupancy.model_copy(update={"resolution_m": cfg.resolution_m})
    poses = np.asarray(older.poses)
    return build_occupancy(older.world_xy(), mode, keyframe, poses, sensor.radar_mount, sensor.beams, grid_cfg)


def keep_outside_free_space(
    src: np.ndarray,
    T_world_robot: np.ndarray,
    older: OlderScans,
    sensor: ScanSensor,
    occupancy: OccupancyConfig,
    ghosts: GhostConfig,
    cfg: ScanFilterConfig,
) -> np.ndarray:
    """(N,) bool keep mask of the new scan ``src`` (robot frame) placed at ``T_world_robot``:
    False where the older scans carved the space free."""
    if len(src) == 0 or older.empty():
        return np.ones(len(src), dtype=bool)
    xy = transform_xy(T_world_robot, src)
    # outside the grid the probability is 0.5 (unknown), never below free_probability (< 0.5)
    drop = cell_probability(older_grid(older, sensor, occupancy, cfg), xy) < cfg.free_probability
    if drop.any():
        # grazing rays carve the near face of a wall's band of hits free (a radar sees a side
        # wall in sparse spots): as in the map stage, a point near a wall fitted to the older
        # scans stays, else the filter would pull the wall back
        walls = fit_walls(older.world_xy(), ghosts, np.asarray(older.poses)[:, :2])
        drop[drop] = ~near_walls(xy[drop], walls, ghosts.wall_band_m)
    return ~drop
