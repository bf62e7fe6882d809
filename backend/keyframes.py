"""Keyframes: chosen by travelled distance, rotation and time; the stationary points of the
frames since the previous keyframe are accumulated into the new keyframe's local scan,
motion-compensated with the EKF poses (one radar frame holds only tens to hundreds of points),
or, with ``accumulate`` off (a laser scan covers the scene alone), the keyframe's own frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from radarslam.backend.config import KeyframeConfig
from radarslam.geometry import between, se2_from_matrix, se2_matrix, transform_xy


@dataclass
class Keyframe:
    """A keyframe: its frame, time, EKF pose and its accumulated local scan (robot frame)."""

    index: int
    frame_index: int
    t: float
    T_world_robot_ekf: np.ndarray  # (3,)
    xy_robot: np.ndarray  # (N, 2) stationary points, robot frame of this keyframe
    mode: np.ndarray  # (N,) "long" / "short" / ...
    frames: list[int] = field(default_factory=list)  # frame indices whose points it holds


class KeyframeSelector:
    """Accumulates per-frame stationary points and decides when a keyframe closes."""

    def __init__(self, config: KeyframeConfig):
        self.config = config
        self._buffer: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # (frame, T_ekf, xy_robot, mode)
        self._last: tuple[float, np.ndarray] | None = None  # (t, T_ekf) of the last keyframe

    def add_frame(
        self, frame_index: int, T_world_robot_ekf: np.ndarray, xy_robot: np.ndarray, mode: np.ndarray
    ) -> None:
        self._buffer.append((frame_index, np.asarray(T_world_robot_ekf, float).copy(), xy_robot, mode))

    def due(self, t: float, T_world_robot_ekf: np.ndarray) -> bool:
        """True when distance, rotation or time since the last keyframe (or since the first
        buffered frame, for the first keyframe) exceed their thresholds."""
        if not self._buffer:
            return False
        if self._last is None:
            t0, T0 = None, self._buffer[0][1]
        else:
            t0, T0 = self._last
        d = between(T0, T_world_robot_ekf)
        c = self.config
        if math.hypot(d[0], d[1]) >= c.distance_m or abs(math.degrees(d[2])) >= c.rotation_deg:
            return True
        return t0 is not None and t - t0 >= c.time_s

    def close(self, index: int, frame_index: int, t: float, T_world_robot_ekf: np.ndarray) -> Keyframe:
        """Make keyframe ``index`` at the current frame from the buffered frames."""
        T_kf = np.asarray(T_world_robot_ekf, float)
        inv = np.linalg.inv(se2_matrix(T_kf))
        xy, modes, frames = [], [], []
        held = self._buffer if self.config.accumulate else self._buffer[-1:]
        for fi, T_f, pts, mode in held:
            frames.append(fi)
            if len(pts):
                rel = se2_from_matrix(inv @ se2_matrix(T_f))
                xy.append(transform_xy(rel, pts))
                modes.append(mode)
        self._buffer = []
        self._last = (float(t), T_kf.copy())
        xy_all = np.concatenate(xy) if xy else np.zeros((0, 2))
        mode_all = np.concatenate(modes) if modes else np.zeros(0, dtype="U5")
        return Keyframe(index, frame_index, float(t), T_kf.copy(), xy_all, mode_all, frames)

    @property
    def pending(self) -> int:
        return len(self._buffer)
