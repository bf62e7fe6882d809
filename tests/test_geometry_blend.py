from __future__ import annotations

import math

import numpy as np

from radarslam.geometry import blend_poses


def test_blend_takes_the_ends_and_the_short_way_across_pi():
    a = np.array([1.0, 2.0, math.radians(170)])
    b = np.array([3.0, -2.0, math.radians(-170)])
    np.testing.assert_allclose(blend_poses(a, b, 0.0), a)
    np.testing.assert_allclose(blend_poses(a, b, 1.0)[:2], b[:2])
    assert math.isclose(math.cos(blend_poses(a, b, 1.0)[2] - b[2]), 1.0)
    mid = blend_poses(a, b, 0.5)
    np.testing.assert_allclose(mid[:2], [2.0, 0.0])
    # halfway between 170 and -170 deg the short way is 180 deg, not 0
    assert abs(abs(math.degrees(mid[2])) - 180.0) < 1e-9
