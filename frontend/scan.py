"""The front-end's product, one frame's :class:`Scan`: in its own module (numpy only), so that
the back-end takes it from a laser or point log without importing the DSP chain (scipy.signal)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .ego_velocity import EgoVelocityResult


@dataclass
class Scan:
    """One frame's point scan, radar frame, at the frame time (the long burst start).

    Attributes:
        points: (N,) POINT_DTYPE; ``stationary`` False for points moving against the ego-velocity.
        ego_velocity: (2,) (v_x, v_y) radar frame, m/s, or None when rejected.
        ego_velocity_cov: (2, 2) (m/s)^2 or None.
        stats: detections / points per mode, fused count, inlier share, timings (ms)...
        ego: the full :class:`EgoVelocityResult` (also when rejected), or None for no points.
    """

    points: np.ndarray
    ego_velocity: np.ndarray | None = None
    ego_velocity_cov: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    ego: EgoVelocityResult | None = None
