"""Dual-mode fusion: the short-mode scan superimposed on the long-mode one.

A short-mode point and a long-mode point that are mutual nearest neighbours within one
resolution cell (range, azimuth and radial velocity tolerances) are one reflector seen by both
modes: they become one point marked ``both`` (the long mode's range and azimuth, which refer to
the frame time and come from the larger aperture; the SNR-weighted radial velocity). Short-mode
points are measured one burst offset (7.68 ms) after the frame time; :func:`compensate_offset`
moves them to the frame time with the ego-velocity.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .config import FusionConfig


def fuse(long_pts: np.ndarray, short_pts: np.ndarray, config: FusionConfig, velocity_tol_mps: float) -> np.ndarray:
    """One POINT_DTYPE array: long points (matched ones marked ``both``), then the unmatched
    short points."""
    if long_pts.size == 0 or short_pts.size == 0:
        return np.concatenate([long_pts, short_pts])
    scale = np.array([1.0 / config.range_tol_m, 1.0 / np.radians(config.azimuth_tol_deg), 1.0 / velocity_tol_mps])

    def feats(p):
        return np.column_stack([p["range"], p["azimuth"], p["radial_velocity"]]) * scale

    fl, fs = feats(long_pts), feats(short_pts)
    tl, ts = cKDTree(fl), cKDTree(fs)
    d_s, j_l = tl.query(fs, p=np.inf, distance_upper_bound=1.0)  # short -> nearest long
    d_l, j_s = ts.query(fl, p=np.inf, distance_upper_bound=1.0)
    s_idx = np.nonzero(np.isfinite(d_s))[0]
    mutual = s_idx[j_s[j_l[s_idx]] == s_idx]
    out_long = long_pts.copy()
    if mutual.size:
        li = j_l[mutual]
        w_l = 10.0 ** (np.nan_to_num(long_pts["snr_db"][li], nan=0.0) / 10.0)
        w_s = 10.0 ** (np.nan_to_num(short_pts["snr_db"][mutual], nan=0.0) / 10.0)
        out_long["radial_velocity"][li] = (
            w_l * long_pts["radial_velocity"][li] + w_s * short_pts["radial_velocity"][mutual]
        ) / (w_l + w_s)
        out_long["snr_db"][li] = 10.0 * np.log10(w_l + w_s)
        out_long["mode"][li] = "both"
    keep = np.ones(short_pts.size, dtype=bool)
    keep[mutual] = False
    return np.concatenate([out_long, short_pts[keep]])


def compensate_offset(points: np.ndarray, mask: np.ndarray, velocity_mps: np.ndarray, dt_s: float) -> None:
    """In place: move the masked points (radar frame at t + dt) to the radar frame at t.

    A static point at p in the later frame is at p + v dt in the earlier one (the radar moved by
    v dt, translation only: the yaw rate is not observable from one scan's Doppler).
    """
    if not mask.any():
        return
    points["x"][mask] += velocity_mps[0] * dt_s
    points["y"][mask] += velocity_mps[1] * dt_s
    points["range"][mask] = np.hypot(points["x"][mask], points["y"][mask])
    points["azimuth"][mask] = np.arctan2(points["y"][mask], points["x"][mask])
