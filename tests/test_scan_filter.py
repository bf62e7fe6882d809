"""The registration's free-space scan filter on a corridor drawn by hand: older keyframes see
both side walls and the end wall; a new scan's detection in the corridor's middle (where their
rays to the end wall passed) goes, its wall points and a point behind the end wall stay."""

import numpy as np

from radarslam.backend.config import GhostConfig, OccupancyConfig, ScanFilterConfig
from radarslam.backend.occupancy import beam_models
from radarslam.backend.scan_filter import OlderScans, ScanSensor, keep_outside_free_space
from radarslam.frontend import RadarConfig

END_WALL_X = 15.0
MOUNT = (0.15, 0.0, 0.0)


def corridor_world(x_robot: float) -> np.ndarray:
    """World points a radar at x_robot sees: side walls y = +-1.5 from 1 m to 10 m ahead, the
    end wall across the corridor."""
    x = np.arange(x_robot + 1.0, min(x_robot + 10.0, END_WALL_X), 0.1)
    y = np.arange(-1.4, 1.41, 0.1)
    return np.vstack(
        [
            np.column_stack([x, np.full_like(x, -1.5)]),
            np.column_stack([x, np.full_like(x, 1.5)]),
            np.column_stack([np.full_like(y, END_WALL_X), y]),
        ]
    )


def robot_scan(pose: np.ndarray, world: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = world - pose[:2]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def test_detection_in_carved_space_goes_walls_stay():
    poses = [np.array([0.5 * i, 0.0, 0.0]) for i in range(10)]
    scans = [robot_scan(p, corridor_world(p[0])) for p in poses]
    modes = [np.full(len(s), "long") for s in scans]
    sensor = ScanSensor(MOUNT, beam_models(RadarConfig.default(), OccupancyConfig()))
    new_pose = np.array([5.0, 0.0, 0.0])
    walls = robot_scan(new_pose, corridor_world(5.0))
    # in the middle 3 m and 8 m ahead (moving with the sensor), and 1 m behind the end wall
    extra = robot_scan(new_pose, np.array([[8.0, 0.1], [13.0, -0.2], [END_WALL_X + 1.0, 0.0]]))
    src = np.vstack([walls, extra])
    older = OlderScans(scans, modes, poses)
    cfg = ScanFilterConfig(enabled=True)
    keep = keep_outside_free_space(src, new_pose, older, sensor, OccupancyConfig(), GhostConfig(), cfg)
    assert not keep[len(walls)] and not keep[len(walls) + 1]
    assert keep[len(walls) + 2]  # nothing saw behind the end wall: unknown, kept
    assert keep[: len(walls)].mean() >= 0.98
