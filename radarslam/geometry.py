"""Planar geometry: the one home of SE(2) poses, angle wrapping and the lever-arm velocity.

Conventions (DESIGN.md, "Frames and signs"): x forward, y left, yaw counter-clockwise in radians;
a pose is ``(x, y, yaw)``, ``T_a_b`` the pose of frame b in frame a. numpy only.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "between",
    "compose",
    "matrix4_to_se2",
    "radar_velocity",
    "relative_pose",
    "se2_from_matrix",
    "se2_matrix",
    "se2_to_matrix4",
    "transform_xy",
    "wrap_angle",
]


def wrap_angle(a_rad):
    """Wrap angles (scalar or array) to [-pi, pi)."""
    return (np.asarray(a_rad) + np.pi) % (2.0 * np.pi) - np.pi


def se2_matrix(p: np.ndarray) -> np.ndarray:
    """(3,) x, y, yaw -> (3, 3) homogeneous matrix."""
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def se2_from_matrix(T: np.ndarray) -> np.ndarray:
    """(3, 3) homogeneous matrix -> (3,) x, y, yaw."""
    return np.array([T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0])])


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose of b in the frame of a, ``a^-1 b`` (both (3,) x, y, yaw), as gtsam's Pose2.between."""
    return se2_from_matrix(np.linalg.inv(se2_matrix(a)) @ se2_matrix(b))


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b`` like :func:`between`, in closed form with the heading difference wrapped
    (the EKF's increments: no matrix inverse, exact yaw difference)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(b[2] - a[2]))])


def compose(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``a * d``: the pose d, given in the frame of a, in a's parent frame."""
    return se2_from_matrix(se2_matrix(a) @ se2_matrix(d))


def transform_xy(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply the (3,) pose T to (N, 2) points."""
    c, s = math.cos(T[2]), math.sin(T[2])
    R = np.array([[c, -s], [s, c]])
    return xy @ R.T + T[:2]


def se2_to_matrix4(p: np.ndarray) -> np.ndarray:
    """(3,) pose -> (4, 4) homogeneous matrix in the z = 0 plane (kiss-icp's pose type)."""
    T = np.eye(4)
    T[:2, :2] = se2_matrix(p)[:2, :2]
    T[:2, 3] = p[:2]
    return T


def matrix4_to_se2(T: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous matrix -> (3,) x, y, yaw (its rotation about z)."""
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])


def radar_velocity(v_robot_xy, w_radps: float, mount) -> np.ndarray:
    """Velocity of the radar in the radar frame, from the robot's.

    ``v_radar = R_mount^T (v_robot + w x l)`` with the mount ``(l_x, l_y, yaw)`` in the robot
    frame and ``w x l = (-w l_y, w l_x)``: the 0.15 m lever arm puts the yaw rate into v_y.
    """
    lx, ly, myaw = mount
    vx = v_robot_xy[0] - w_radps * ly
    vy = v_robot_xy[1] + w_radps * lx
    c, s = math.cos(myaw), math.sin(myaw)
    return np.array([c * vx + s * vy, -s * vx + c * vy])
