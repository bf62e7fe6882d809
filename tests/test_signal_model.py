"""The shared FMCW signal model against the physics of DESIGN.md (not against itself).

A point target at known range, velocity and angle must land in the range bin, Doppler bin and
beamformer peak that the formulas predict; ``synthesize_cube`` must equal a brute-force
evaluation of Eq. (1); the noise and the radar equation must give the configured SNR.
The FFT and Bartlett beamformer here are deliberately minimal and test-local.
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest

from radarslam import radar
from radarslam.radar import (
    SPEED_OF_LIGHT_MPS,
    RadarConfig,
    amplitude_from_radar_equation,
    beam_power_gain,
    nufft_usable,
    synthesize_cube,
)

CFG = RadarConfig.default()
METHODS = ("gemm", "nufft")


def brute_force(mode, R, v, th, A):
    """Eq. (1) of DESIGN.md term by term, loops and all (tiny configs only)."""
    lam, S, Ts, c = mode.wavelength_m, mode.slope_hz_per_s, 1.0 / mode.sample_rate_hz, SPEED_OF_LIGHT_MPS
    d = mode.virtual_positions_m
    out = np.zeros(mode.cube_shape, dtype=complex)
    n = np.arange(mode.n_samples)
    for m in range(mode.n_virtual):
        tx = m // mode.n_rx
        for l in range(mode.n_chirps_per_tx):
            t = (l * mode.n_tx + tx) * mode.chirp_time_s  # chirps back to back, TX interleaved
            for k in range(len(R)):
                cycles = (
                    (2 * S * (R[k] + v[k] * t) / c + 2 * v[k] / lam) * n * Ts
                    + 2 * (R[k] + v[k] * t) / lam
                    + d[m] * math.sin(th[k]) / lam
                )
                out[m, l] += A[k] * np.exp(2j * np.pi * cycles)
    return out


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_matches_brute_force_eq1(mode_name, method):
    # 16 chirps so that the GEMM's chirp blocks are exercised; fast targets so the range-migration
    # coupling needs several Taylor orders
    mode = CFG.mode(mode_name).replace(n_samples=24, n_chirps_per_tx=16)
    rng = np.random.default_rng(3)
    K = 6
    R = rng.uniform(0.5, 12.0, K)
    v = rng.uniform(-8.0, 8.0, K)
    th = rng.uniform(-1.2, 1.2, K)
    A = rng.uniform(0.5, 2.0, K) * np.exp(1j * rng.uniform(0, 2 * np.pi, K))
    if method == "nufft":
        # the NUFFT path itself, not the GEMM fallback, must run with the installed finufft
        assert nufft_usable(), "finufft refuses the NUFFT settings of radarslam.radar"
    got = synthesize_cube(mode, R, v, th, A, noise=False, coupling_tol=1e-7, method=method)
    want = brute_force(mode, R, v, th, A)
    assert got.dtype == np.complex64 and got.shape == mode.cube_shape
    err = np.max(np.abs(got - want)) / np.sum(np.abs(A))
    assert err < 1e-4


def test_methods_agree_on_a_full_size_scene():
    mode = CFG.long
    rng = np.random.default_rng(4)
    K = 400
    R, v, th = rng.uniform(0.5, 20, K), rng.uniform(-0.5, 0.5, K), rng.uniform(-0.6, 0.6, K)
    v[:4] = [6.0, -5.0, 1.5, -1.4]  # a few fast movers need the high Taylor orders
    A = rng.uniform(0.1, 1.0, K)
    a = synthesize_cube(mode, R, v, th, A, noise=False, method="gemm", coupling_tol=1e-6)
    b = synthesize_cube(mode, R, v, th, A, noise=False, method="nufft", coupling_tol=1e-6)
    assert np.max(np.abs(a - b)) < 3e-5 * np.abs(a).max()


def test_a_finufft_that_refuses_the_plan_falls_back_to_gemm_with_one_warning(monkeypatch, caplog):
    class RefusingFinufft:
        __version__ = "9.9"

        @staticmethod
        def Plan(*args, **kwargs):
            raise RuntimeError("FINUFFT eps tolerance too small to achieve")

    monkeypatch.setattr(radar, "_finufft", lambda: RefusingFinufft)
    monkeypatch.setattr(radar, "_NUFFT_STATE", {})
    monkeypatch.setattr(radar, "_PLANS", threading.local())
    mode = CFG.long.replace(n_samples=32, n_chirps_per_tx=32)
    rng = np.random.default_rng(5)
    K = 200
    R, v, th, A = rng.uniform(0.5, 9, K), rng.uniform(-1, 1, K), rng.uniform(-0.3, 0.3, K), np.ones(K)
    with caplog.at_level(logging.WARNING, logger="radarslam.radar"):
        auto = synthesize_cube(mode, R, v, th, A, noise=False, method="auto")
        forced = synthesize_cube(mode, R, v, th, A, noise=False, method="nufft")
    gemm = synthesize_cube(mode, R, v, th, A, noise=False, method="gemm")
    assert np.array_equal(auto, gemm) and np.array_equal(forced, gemm)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "finufft 9.9 refuses" in warnings[0].getMessage()


def _range_doppler(cube):
    """Plain 2D FFT: range over fast time (no shift, complex sampling), Doppler over chirps."""
    return np.fft.fft(np.fft.fft(cube, axis=-1), axis=-2)


def _bartlett_deg(snapshot, positions_m, lam, grid_deg):
    a = np.exp(2j * np.pi * np.outer(positions_m, np.sin(np.radians(grid_deg))) / lam)
    return grid_deg[np.argmax(np.abs(a.conj().T @ snapshot) ** 2)]


TARGETS = [  # (mode, range m, radial velocity m/s, azimuth deg)
    ("long", 7.3, 1.6, 10.0),  # receding, left
    ("long", 12.15, -2.2, -14.0),  # approaching, right
    ("long", 3.04, 0.0, 0.0),
    ("short", 4.21, -1.1, 35.0),  # approaching, left
    ("short", 2.57, 2.9, -42.0),  # receding, right
]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("mode_name,R,v,az_deg", TARGETS)
def test_point_target_lands_where_the_formulas_say(mode_name, R, v, az_deg, method):
    mode = CFG.mode(mode_name)
    lam = mode.wavelength_m
    # 40 dB integrated SNR per channel: high SNR, as the goal asks
    A = math.sqrt(1e4 / (mode.n_samples * mode.n_chirps_per_tx))
    cube = synthesize_cube(mode, [R], [v], [math.radians(az_deg)], [A], rng=np.random.default_rng(0), method=method)
    rd = _range_doppler(cube)
    power = np.sum(np.abs(rd) ** 2, axis=0)
    i_dop, i_rng = np.unravel_index(np.argmax(power), power.shape)
    # range: beat frequency 2 S R / c -> bin R / (c f_s / (2 S N)) = R / range_bin_m
    assert abs(i_rng - R / mode.range_bin_m) <= 1.0
    assert abs(i_rng * mode.range_bin_m - R) <= mode.range_bin_m
    # Doppler: signed bin (fftfreq order), v = k lambda / (2 N_c T_rep); > 0 receding
    k = np.fft.fftfreq(mode.n_chirps_per_tx, 1.0 / mode.n_chirps_per_tx)[i_dop]
    v_est = k * mode.velocity_resolution_mps
    assert abs(v_est - v) <= mode.velocity_resolution_mps
    # angle: TX1 fires one chirp time later, compensate its Doppler phase with the signed estimate
    snap = rd[:, i_dop, i_rng].copy()
    tx_of = np.arange(mode.n_virtual) // mode.n_rx
    snap *= np.exp(-2j * np.pi * (2 * v_est / lam) * tx_of * mode.chirp_time_s)
    grid = np.arange(-80.0, 80.0, 0.05)
    az_est = _bartlett_deg(snap, mode.virtual_positions_m, lam, grid)
    assert abs(az_est - az_deg) <= 1.0
    assert np.sign(az_est) == np.sign(az_deg) or az_deg == 0


def test_left_target_phase_grows_with_element_position():
    mode = CFG.short
    cube = synthesize_cube(mode, [3.0], [0.0], [math.radians(20)], [1.0], noise=False)
    ph = np.angle(cube[:, 0, 0] * np.conj(cube[0, 0, 0]))
    expected = 2 * np.pi * mode.virtual_positions_m * math.sin(math.radians(20)) / mode.wavelength_m
    assert np.allclose(np.angle(np.exp(1j * (ph - expected))), 0.0, atol=1e-3)


def test_noise_is_unit_variance_complex_white():
    mode = CFG.short
    cube = synthesize_cube(mode, [], [], [], [], rng=np.random.default_rng(1))
    p = np.mean(np.abs(cube) ** 2)
    assert abs(10 * np.log10(p)) < 0.05
    assert abs(np.mean(cube.real**2) - 0.5) < 0.01 and abs(np.mean(cube.imag**2) - 0.5) < 0.01
    assert abs(np.mean(cube.real * cube.imag)) < 0.01
    # white: flat spectrum over range and Doppler bins
    rd = np.abs(_range_doppler(cube[0])) ** 2 / cube[0].size
    assert abs(np.mean(rd) - 1.0) < 0.02
    assert np.std(rd.mean(axis=0)) < 0.15


@pytest.mark.parametrize(
    "mode_name,R,az_deg,rcs", [("long", 9.0, 0.0, 1.0), ("long", 15.0, 12.0, 0.5), ("short", 4.0, -30.0, 1.0)]
)
def test_measured_snr_matches_radar_equation_within_1db(mode_name, R, az_deg, rcs):
    mode = CFG.mode(mode_name)
    th = math.radians(az_deg)
    # put the target on a bin centre (no scalloping loss): range bin exact after the Doppler term
    R = round(R / mode.range_bin_m) * mode.range_bin_m
    A = amplitude_from_radar_equation(mode, np.array([R]), np.array([th]), np.array([rcs]))
    snr_db = []
    for seed in range(4):
        cube = synthesize_cube(mode, [R], [0.0], [th], A, rng=np.random.default_rng(seed))
        rd = _range_doppler(cube[0])
        peak = np.abs(rd[0, int(round(R / mode.range_bin_m))]) ** 2
        noise = np.mean(np.abs(rd[mode.n_chirps_per_tx // 4 : 3 * mode.n_chirps_per_tx // 4]) ** 2)
        snr_db.append(10 * np.log10(peak / noise))
    expected = (
        mode.snr_at_max_range_db
        + 10 * np.log10(rcs)
        + 40 * np.log10(mode.max_range_m / R)
        + 10 * np.log10(beam_power_gain(mode, th))
    )
    assert abs(np.mean(snr_db) - expected) < 1.0


def test_one_square_metre_fades_at_max_range():
    # by the link budget: 1 m^2 on boresight has the reference SNR at max range, 12 dB more at half
    for mode in CFG.modes.values():
        a_max, a_half = amplitude_from_radar_equation(
            mode, np.array([mode.max_range_m, mode.max_range_m / 2]), np.zeros(2), np.ones(2)
        )
        assert 20 * np.log10(a_half / a_max) == pytest.approx(40 * np.log10(2), abs=1e-9)
        assert 10 * np.log10(beam_power_gain(mode, math.radians(mode.fov_deg))) == pytest.approx(
            -mode.beam_loss_at_fov_db
        )


@pytest.mark.parametrize("method", METHODS)
def test_taylor_terms_dropped_under_noise_stay_below_the_floor(method):
    # strong fast targets: what the noise-floor truncation leaves out is < -20 dB of the noise
    # in every range-Doppler cell, while the coupling term itself is far above the noise
    mode = CFG.short
    R, v, th = [3.0, 6.5, 8.0], [7.5, -6.0, 2.0], [0.2, -0.4, 0.6]
    A = np.full(3, math.sqrt(10**4.5 / (mode.n_samples * mode.n_chirps_per_tx)))  # 45 dB
    exact = synthesize_cube(mode, R, v, th, A, noise=False, coupling_tol=1e-9, method="gemm")
    cut = synthesize_cube(mode, R, v, th, A, rng=np.random.default_rng(0), method=method, coupling_tol=1e-9)
    noise = synthesize_cube(mode, [], [], [], [], rng=np.random.default_rng(0))
    per_cell = mode.n_samples * mode.n_chirps_per_tx  # noise power of one cell, unit-variance samples
    err = np.abs(_range_doppler(cut - noise - exact)) ** 2 / per_cell
    assert 10 * np.log10(err.max()) < -19.0
    no_coupling = synthesize_cube(
        mode, R, v, th, A, noise=False, coupling_tol=10.0, method="gemm", truncation_floor_db=None
    )
    assert 10 * np.log10((np.abs(_range_doppler(no_coupling - exact)) ** 2 / per_cell).max()) > 10.0
