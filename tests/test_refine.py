"""The map refinement after the final batch (radarslam.backend.refine) on simulated laser scans
of a known room: perturbed keyframe poses move back towards the true ones."""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.backend.config import RefineConfig, RegistrationConfig
from radarslam.backend.graph import GraphEdge
from radarslam.backend.refine import refine_keyframe_poses
from radarslam.backend.registration import downsample
from radarslam.geometry import between, wrap_angle

#: a 12 x 8 m room with a pillar and a partition: walls in every direction
WALLS = np.array(
    [
        [0, 0, 12, 0],
        [12, 0, 12, 8],
        [12, 8, 0, 8],
        [0, 8, 0, 0],
        [5, 3, 6, 3],
        [6, 3, 6, 4],
        [6, 4, 5, 4],
        [5, 4, 5, 3],
        [9, 8, 9, 5.5],
        [2, 0, 2, 1.5],
    ],
    dtype=float,
)


def laser_scan(pose: np.ndarray, rng: np.random.Generator, sigma_m: float = 0.01) -> np.ndarray:
    """180 beams over 180 deg ahead (CARMEN's FLASER), ranges ray-cast to the walls plus noise;
    points (N, 2) in the robot frame."""
    a = np.radians(np.arange(-90, 90)) + 0.5 * np.pi / 180
    d = np.column_stack([np.cos(a + pose[2]), np.sin(a + pose[2])])
    p, q = WALLS[:, :2], WALLS[:, 2:]
    e = q - p
    rng_m = np.full(len(a), np.inf)
    for pk, ek in zip(p, e):
        # pose + t d = pk + s ek, t > 0, 0 <= s <= 1
        den = d[:, 0] * ek[1] - d[:, 1] * ek[0]
        w = pk - pose[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * ek[1] - w[1] * ek[0]) / den
            s = (w[0] * d[:, 1] - w[1] * d[:, 0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0.05) & (s >= 0) & (s <= 1)
        rng_m = np.where(hit & (t < rng_m), t, rng_m)
    ok = np.isfinite(rng_m)
    r = rng_m[ok] + rng.normal(0.0, sigma_m, ok.sum())
    return np.column_stack([r * np.cos(a[ok]), r * np.sin(a[ok])])


def keyframes(n: int = 40):
    """True poses around the room's inside (a loop), their scans, and odometry edges from the
    true relative poses."""
    rng = np.random.default_rng(7)
    s = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.column_stack([6 + 4 * np.cos(s), 4 + 2.5 * np.sin(s), wrap_angle(s + np.pi / 2)])
    scans = [downsample(laser_scan(p, rng), 0.075) for p in truth]
    cov = np.diag([0.02**2, 0.02**2, np.radians(1.0) ** 2])
    odometry = [GraphEdge("odometry", k - 1, k, between(truth[k - 1], truth[k]), cov) for k in range(1, n)]
    return truth, scans, odometry


def position_error(poses: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((poses[:, :2] - truth[:, :2]) ** 2, axis=1))))


def test_perturbed_keyframes_move_back_to_the_room():
    truth, scans, odometry = keyframes()
    rng = np.random.default_rng(3)
    noise = np.column_stack([rng.normal(0, 0.05, (len(truth), 2)), rng.normal(0, np.radians(1.0), len(truth))])
    start = truth + noise
    poses, info = refine_keyframe_poses(start, scans, odometry, RegistrationConfig(), RefineConfig(enabled=True))
    # the map of the perturbed scans is blurred by the same errors, so each pass removes part
    # of them; three passes leave a fraction of the start's error, in position and heading
    assert position_error(poses, truth) < 0.4 * position_error(start, truth)
    yaw_err = np.abs(wrap_angle(poses[:, 2] - truth[:, 2]))
    assert np.sqrt(np.mean(yaw_err**2)) < 0.4 * np.sqrt(np.mean(noise[:, 2] ** 2))
    assert info["aligned"] == len(truth)
    assert info["moved_m"][0] > info["moved_m"][-1]


def test_true_poses_stay():
    truth, scans, odometry = keyframes()
    poses, _ = refine_keyframe_poses(truth, scans, odometry, RegistrationConfig(), RefineConfig(enabled=True))
    assert position_error(poses, truth) < 0.005
    assert np.max(np.abs(wrap_angle(poses[:, 2] - truth[:, 2]))) < np.radians(0.2)


def test_a_keyframe_without_points_follows_the_odometry():
    truth, scans, odometry = keyframes()
    scans[10] = np.zeros((0, 2))
    start = truth.copy()
    start[10, :2] += 0.2  # its only link to the others is the odometry from 9 and to 11
    poses, info = refine_keyframe_poses(start, scans, odometry, RegistrationConfig(), RefineConfig(enabled=True))
    assert info["aligned"] == len(truth) - 1
    assert np.hypot(*(poses[10, :2] - truth[10, :2])) < 0.02


@pytest.mark.parametrize("iterations", [1, 3])
def test_iterations_are_counted(iterations):
    truth, scans, odometry = keyframes(20)
    _, info = refine_keyframe_poses(
        truth, scans, odometry, RegistrationConfig(), RefineConfig(enabled=True, iterations=iterations)
    )
    assert len(info["moved_m"]) == iterations


def test_no_points_keeps_the_batch_poses():
    truth, scans, odometry = keyframes(10)
    empty = [np.zeros((0, 2)) for _ in scans]
    poses, info = refine_keyframe_poses(truth, empty, odometry, RegistrationConfig(), RefineConfig(enabled=True))
    assert info["aligned"] == 0
    np.testing.assert_array_equal(poses, truth)
