"""The map's multi-keyframe consistency filter and the place descriptor, against geometry."""

from __future__ import annotations

import math

import numpy as np

from radarslam.backend.config import LoopClosureConfig, MapConfig
from radarslam.backend.loop_closure import descriptor_distance, polar_descriptor
from radarslam.backend.mapping import build_map
from radarslam.geometry import between, transform_xy


def test_isolated_points_dropped_consistent_walls_kept():
    rng = np.random.default_rng(0)
    wall_world = np.column_stack([rng.uniform(0, 10, 400), np.full(400, 2.0) + rng.normal(0, 0.01, 400)])
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.1, 0.05], [2.0, -0.1, -0.03]])
    scans = [transform_xy(between(p, np.zeros(3)), wall_world[k::3]) for k, p in enumerate(poses)]
    ghost_world = np.array([[5.0, -3.0], [7.5, 4.0]])  # seen by keyframe 1 only
    scans[1] = np.vstack([scans[1], transform_xy(between(poses[1], np.zeros(3)), ghost_world)])
    modes = [np.full(len(s), "long") for s in scans]
    mp = build_map(scans, modes, poses, MapConfig())
    assert mp.n_raw == 402
    # the wall survives (re-projected onto y = 2), the ghosts do not
    assert len(mp.xy) >= 390
    assert np.all(np.abs(mp.xy[:, 1] - 2.0) < 0.05)
    assert set(np.unique(mp.keyframe)) == {0, 1, 2}


def test_descriptor_recovers_relative_heading():
    """The same place seen with the robot turned by 36 deg: the best column shift gives it."""
    rng = np.random.default_rng(1)
    cfg = LoopClosureConfig()
    room = np.vstack(
        [
            np.column_stack([rng.uniform(-5, 7, 300), np.full(300, -2.5)]),
            np.column_stack([rng.uniform(-5, 7, 300), np.full(300, 3.0)]),
            np.column_stack([np.full(150, 7.0), rng.uniform(-2.5, 3.0, 150)]),
            np.column_stack([rng.uniform(1, 1.6, 40), rng.uniform(0.5, 1.1, 40)]),  # a box
        ]
    )
    yaw = math.radians(36.0)
    A = polar_descriptor(room, cfg)
    B = polar_descriptor(transform_xy(between(np.array([0.0, 0.0, yaw]), np.zeros(3)), room), cfg)
    d, shift = descriptor_distance(A, B)
    est = shift * 2 * math.pi / cfg.descriptor_sectors
    assert abs(math.degrees(math.atan2(math.sin(est - yaw), math.cos(est - yaw)))) <= 360 / cfg.descriptor_sectors
    assert d < 0.15
    # a different place is farther in descriptor space than the same place turned
    other = np.column_stack([rng.uniform(-8, 8, 600), rng.uniform(-8, 8, 600)])
    d_other, _ = descriptor_distance(A, polar_descriptor(other, cfg))
    assert d_other > 2 * d
