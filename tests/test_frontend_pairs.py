"""Two sources in one range-Doppler cell (a corridor's two walls at the same range and Doppler)
against the physics: targets synthesised with the shared signal model at chosen angles.

The short mode's sparse 4-element array {0, 1, 4, 6} sums two such sources, for some phases,
into one spectrum peak between them or into two peaks far from both (or into a pattern peaking
beyond the FOV); the angle step's pair search (``angle.pair_search``) finds the pair by the ML
criterion. Without it the corridor scans carried azimuth errors of about a degree at 20-40 deg.
"""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.frontend import DualModeFrontend, FrontendConfig, RadarConfig
from radarslam.radar import synthesize_cube

RC = RadarConfig.default()
FE = DualModeFrontend(RC)


def _amp(mode, snr_db: float) -> float:
    return float(np.sqrt(10 ** (snr_db / 10) / (mode.n_samples * mode.n_chirps_per_tx)))


def _pair_errors(fe, mode, th_deg, ratio, rng, trials):
    """Per trial: the larger of the two sources' azimuth errors (deg; inf when one is missing)."""
    worst = []
    for _ in range(trials):
        R = 3.0 + rng.uniform(0.0, mode.range_bin_m)
        v = -0.5 * np.cos(np.radians(th_deg))
        A = np.array([1.0, ratio]) * _amp(mode, 30.0) * np.exp(1j * rng.uniform(0, 2 * np.pi, 2))
        c = synthesize_cube(mode, np.array([R, R]), np.array([v, v]), np.radians([th_deg, -th_deg]), A, rng)
        pts = fe.mode_products(mode.name, c).points
        az = np.degrees(pts["azimuth"][np.abs(pts["range"] - R) < 1.5 * mode.range_bin_m])
        err = [np.min(np.abs(az - t)) if az.size else np.inf for t in (th_deg, -th_deg)]
        worst.append(max(err))
    return np.array(worst)


@pytest.mark.parametrize("th_deg", [20.0, 25.0, 30.0, 40.0])
@pytest.mark.parametrize("ratio", [1.0, 0.5])
def test_mirror_pair_in_one_cell_gives_both_angles(th_deg, ratio):
    """Short mode, 30 dB, random phases and a random range within the bin: both sources
    reported within 1.5 deg in at least 65 % of the cells (measured 70-100 %; 15-55 % without
    the pair search), the median error under 0.6 deg (0.23-0.43; up to 60 without)."""
    mode = RC.mode("short")
    rng = np.random.default_rng(int(th_deg * 10 + ratio * 100))
    worst = _pair_errors(FE, mode, th_deg, ratio, rng, trials=20)
    assert np.mean(worst < 1.5) >= 0.65, np.round(worst, 2)
    assert np.median(worst) < 0.6, np.round(worst, 2)


def test_single_targets_do_not_grow_a_second_source():
    """One target per cell at 15-30 dB over the short mode's FOV: a second point in its cell
    (the pair search fitting noise: 4 elements fit almost any snapshot with two sources) in at
    most 2 of 60 cells, and the reported azimuth within 2 deg in all but 2."""
    mode = RC.mode("short")
    rng = np.random.default_rng(11)
    extra, bad = 0, 0
    for _ in range(60):
        th = rng.uniform(-mode.fov_deg + 2, mode.fov_deg - 2)
        R = rng.uniform(1.5, mode.max_range_m - 1.0)
        A = _amp(mode, rng.uniform(15.0, 30.0)) * np.exp(1j * rng.uniform(0, 2 * np.pi, 1))
        c = synthesize_cube(mode, np.array([R]), np.array([0.5]), np.radians([th]), A, rng)
        pts = FE.mode_products("short", c).points
        near = pts[np.abs(pts["range"] - R) < 1.5 * mode.range_bin_m]
        extra += max(near.size - 1, 0)
        bad += bool(near.size == 0 or np.min(np.abs(np.degrees(near["azimuth"]) - th)) > 2.0)
    assert extra <= 2 and bad <= 2, (extra, bad)


def test_pair_search_can_be_switched_off():
    """The option reaches the estimator (and without it the ambiguous pairs stay wrong more often)."""
    mode = RC.mode("short")
    off = DualModeFrontend(RC, FrontendConfig.from_dict({"angle": {"pair_search": False}}))
    w_on = _pair_errors(FE, mode, 25.0, 1.0, np.random.default_rng(5), trials=20)
    w_off = _pair_errors(off, mode, 25.0, 1.0, np.random.default_rng(5), trials=20)
    assert np.mean(w_on < 1.5) > np.mean(w_off < 1.5)
