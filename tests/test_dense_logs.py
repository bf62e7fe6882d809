"""Dense laser logs (issue 18): keyframes of one scan chosen by motion keep the overlap between
consecutive keyframes, the loop search's work per keyframe stays bounded as laps add keyframes,
the verification's start grid follows the prior's uncertainty, and the laser defaults sit under
the user's own settings."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from radarslam.backend.config import KeyframeConfig, LoopClosureConfig, for_sensor, load_config
from radarslam.backend.keyframes import KeyframeSelector
from radarslam.backend.loop_closure import LoopCloser, start_offsets
from radarslam.backend.registration import RegistrationConfig
from radarslam.geometry import between, transform_xy

#: a convex room (every wall point is in sight from inside): corners, m
ROOM = np.array([[-2.0, -3.0], [14.0, -3.0], [14.0, 3.0], [-2.0, 3.0]])


def _wall_points(step_m: float = 0.05) -> np.ndarray:
    pts = []
    for a, b in zip(ROOM, np.roll(ROOM, -1, axis=0)):
        n = int(np.linalg.norm(b - a) / step_m)
        pts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(pts)


def _scan(pose: np.ndarray, walls: np.ndarray, max_range_m: float = 8.0) -> np.ndarray:
    """The wall points within range of ``pose``, in its frame (a 360 deg laser, no occlusion)."""
    local = transform_xy(between(pose, np.zeros(3)), walls)
    return local[np.hypot(local[:, 0], local[:, 1]) <= max_range_m]


def test_one_scan_keyframes_by_motion_overlap_their_predecessor():
    walls = _wall_points()
    cfg = KeyframeConfig(accumulate=False, distance_m=1.0, rotation_deg=15.0, time_s=60.0)
    sel = KeyframeSelector(cfg)
    kfs, n_frames = [], 0
    # a dense log: a scan every 5 cm along the room while turning slowly
    for n, x in enumerate(np.arange(0.0, 12.0, 0.05)):
        pose = np.array([x, 0.3 * math.sin(x / 3.0), 0.1 * math.sin(x / 2.0)])
        scan = _scan(pose, walls)
        sel.add_frame(n, pose, scan, np.full(len(scan), "laser"))
        n_frames += 1
        if sel.due(0.1 * n, pose):
            kfs.append((pose, sel.close(len(kfs), n, 0.1 * n, pose)))
    assert 8 <= len(kfs) <= 13 < n_frames  # about one a metre over 12 m, not one a scan
    for (p0, k0), (p1, k1) in zip(kfs, kfs[1:]):
        # the keyframe holds its own scan only (not the ~20 scans since the previous one)
        assert len(k1.xy_robot) == len(_scan(p1, walls))
        # and it overlaps the previous keyframe's scan: most points land on its walls
        q = transform_xy(between(p0, p1), k1.xy_robot)
        d, _ = cKDTree(k0.xy_robot).query(q, k=1)
        assert np.mean(d < 0.1) > 0.7


def test_loop_candidates_per_keyframe_stay_bounded_over_laps():
    cfg = LoopClosureConfig(descriptor=False, max_verifications=1, min_time_gap_s=5.0)
    closer = LoopCloser(cfg, RegistrationConfig())
    per_lap = 40
    laps = 6
    ang = np.linspace(0.0, 2 * math.pi, per_lap, endpoint=False)
    lap = np.column_stack([5 * np.cos(ang), 5 * np.sin(ang), ang + math.pi / 2])
    poses = np.concatenate([lap + np.array([0.05 * n, 0.0, 0.0]) for n in range(laps)])
    times = np.arange(len(poses), dtype=float)
    counts = [len(closer.candidates(k, times, poses)) for k in range(len(poses))]
    # revisits are found on every lap after the first, and never more than the bound
    assert max(counts) == 1
    assert all(sum(counts[n * per_lap : (n + 1) * per_lap]) > per_lap // 2 for n in range(1, laps))
    unbounded = LoopCloser(cfg.model_copy(update={"max_verifications": 0}), RegistrationConfig())
    assert max(len(unbounded.candidates(k, times, poses)) for k in range(len(poses))) > 1


def test_start_grid_follows_the_priors_uncertainty():
    cfg = LoopClosureConfig(search_radius_m=1.0, search_step_m=1.0, search_sigmas=3.0)
    # a prior that pins the place to a few centimetres: one start at the guess
    assert np.array_equal(start_offsets(cfg, np.diag([0.05**2, 0.02**2, 1e-4])), [0.0])
    # a loose prior (metre drift) or none: the full 3 x 3 grid
    assert np.array_equal(start_offsets(cfg, np.diag([0.1**2, 0.6**2, 1e-3])), [-1.0, 0.0, 1.0])
    assert np.array_equal(start_offsets(cfg, None), [-1.0, 0.0, 1.0])
    # the radar default keeps the full grid whatever the prior says
    assert len(start_offsets(LoopClosureConfig(), np.diag([1e-4, 1e-4, 1e-6]))) == 3


def test_laser_defaults_sit_under_the_users_settings():
    user = load_config(overrides={"keyframes": {"distance_m": 0.7}})
    laser = for_sensor(user, "laser")
    assert laser.sensor == "laser"
    assert laser.keyframes.distance_m == 0.7  # the user's key wins
    assert laser.keyframes.accumulate is False  # the laser default fills the rest
    assert for_sensor(user, "radar").keyframes.accumulate is True
    assert for_sensor(laser, "laser") is laser


def _verify(gate: float, guess: np.ndarray, k_pose: np.ndarray):
    """Keyframe 1 (at ``k_pose``) verified against keyframe 0 (the origin) of the room from
    ``guess`` with the laser's one-start settings and ``icp_min_fitness`` = ``gate``."""
    walls = _wall_points()
    poses = np.array([np.zeros(3), k_pose])
    scans = [_scan(p, walls) for p in poses]
    cfg = for_sensor(load_config(overrides={"loop_closure": {"icp_min_fitness": gate}}), "laser")
    closer = LoopCloser(cfg.loop_closure.model_copy(update={"min_keyframe_gap": 0}), cfg.registration)
    lc = closer.verify(0, 1, guess, scans, poses, "distance")
    return lc, closer.profile.as_dict().get("loop.refine", {}).get("calls", 0)


def test_icp_fitness_gate_keeps_true_closures_and_skips_the_polish_of_hopeless_starts():
    k_pose = np.array([1.5, 0.4, 0.1])
    truth = between(np.zeros(3), k_pose)
    # a start near the truth: the gate changes nothing (same closure, polished)
    near = truth + np.array([0.1, -0.05, 0.02])
    (off, n_off), (on, n_on) = _verify(0.0, near, k_pose), _verify(0.45, near, k_pose)
    assert off is not None and on is not None and n_off == n_on == 1
    np.testing.assert_array_equal(on.delta, off.delta)
    assert np.hypot(*(on.delta[:2] - truth[:2])) < 0.05
    # a start ICP cannot bring back (rotated 40 deg, 3 m off along the room): rejected either
    # way, and with the gate without the polish
    far = truth + np.array([3.0, 1.5, math.radians(40.0)])
    (off, n_off), (on, n_on) = _verify(0.0, far, k_pose), _verify(0.45, far, k_pose)
    assert off is None and on is None
    assert n_off == 1 and n_on == 0
