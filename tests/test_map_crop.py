"""The registration's cropped thinned map (MapDistributions ``around``) answers as the whole map:
the point-to-distribution polish and the alignment's Hessian bit for bit, and a query beyond the
crop widens it to the whole map."""

from __future__ import annotations

import numpy as np

from radarslam.backend.config import RegistrationConfig
from radarslam.backend.registration import (
    MAP_CROP_MARGIN_M,
    MapDistributions,
    gicp_hessian,
    refine_point_to_distribution,
)
from radarslam.geometry import transform_xy


def _rooms(rng) -> np.ndarray:
    """Walls of a 40 m x 30 m floor with inner walls, sampled every ~2 cm with 1 cm noise."""
    segs = [((0, 0), (40, 0)), ((40, 0), (40, 30)), ((40, 30), (0, 30)), ((0, 30), (0, 0))]
    segs += [((10, 0), (10, 12)), ((10, 18), (10, 30)), ((0, 15), (25, 15)), ((25, 5), (33, 9))]
    pts = []
    for a, b in segs:
        a, b = np.array(a, float), np.array(b, float)
        n = int(np.linalg.norm(b - a) / 0.02)
        pts.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    xy = np.concatenate(pts)
    return xy + 0.01 * rng.normal(size=xy.shape)


def test_the_cropped_map_answers_as_the_whole_map():
    rng = np.random.default_rng(0)
    cfg = RegistrationConfig()
    map_xy = _rooms(rng)
    truth = np.array([8.0, 13.0, 0.4])  # T_map_scan, by two walls and a doorway's end
    near = map_xy[np.linalg.norm(map_xy - truth[:2], axis=1) < 6.0]
    c, s = np.cos(truth[2]), np.sin(truth[2])
    src = ((near - truth[:2]) @ np.array([[c, -s], [s, c]]))[::4]  # the scan frame
    src = src + 0.01 * rng.normal(size=src.shape)
    guess = truth + np.array([0.08, -0.05, 0.02])
    whole = MapDistributions(map_xy, cfg)
    cropped = MapDistributions(map_xy, cfg, transform_xy(guess, src), MAP_CROP_MARGIN_M)
    assert len(cropped.points) < 0.5 * len(whole.points)  # the crop is a real one

    p_whole = refine_point_to_distribution(whole, src, guess, cfg)
    p_crop = refine_point_to_distribution(cropped, src, guess, cfg)
    assert np.linalg.norm(p_whole[:2] - truth[:2]) < 0.03 and abs(p_whole[2] - truth[2]) < 0.005
    assert np.array_equal(p_whole, p_crop)
    H_w, chi2_w = gicp_hessian(whole, src, p_whole, cfg)
    H_c, chi2_c = gicp_hessian(cropped, src, p_crop, cfg)
    assert np.array_equal(H_w, H_c) and chi2_w == chi2_c
    assert len(cropped.points) < 0.5 * len(whole.points)  # no query needed the whole map

    # a pose far from the guess: the crop widens to the whole map and answers as it does
    far = np.array([30.0, 25.0, 1.0])
    H_w, chi2_w = gicp_hessian(whole, src, far, cfg)
    H_c, chi2_c = gicp_hessian(cropped, src, far, cfg)
    assert len(cropped.points) == len(whole.points)
    assert np.array_equal(np.sort(cropped.points, axis=0), np.sort(whole.points, axis=0))
    assert np.array_equal(H_w, H_c) and chi2_w == chi2_c


def test_no_crop_without_a_scan():
    cfg = RegistrationConfig()
    map_xy = _rooms(np.random.default_rng(1))
    a = MapDistributions(map_xy, cfg, np.zeros((0, 2)), MAP_CROP_MARGIN_M)
    b = MapDistributions(map_xy, cfg)
    assert len(a.points) == len(b.points)
