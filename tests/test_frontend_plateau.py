"""The plateau split (radarslam.frontend.plateau) against the physics: the window kernel it fits
is the response of the front-end's own windowed FFT, a single target never splits, and two
targets one bin apart come out at their own positions and angles.

Targets are synthesised with the shared signal model (radarslam.radar.synthesize_cube)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft
from test_frontend_physics import RC, amplitude, cube, pair_cube

from radarslam.frontend import DualModeFrontend, FrontendConfig
from radarslam.frontend.cfar import WindowKernel
from radarslam.frontend.range_doppler import window

ALWAYS = {"cfar": {"plateau_split": {"when": "always"}}}


def frontend(win: str) -> DualModeFrontend:
    return DualModeFrontend(
        RC, FrontendConfig.from_dict({"range_doppler": {"range_window": win, "doppler_window": win}, **ALWAYS})
    )


@pytest.mark.parametrize("name", ["rect", "hann", "hamming", "blackman"])
@pytest.mark.parametrize("n", [128, 256])
def test_kernel_is_the_windowed_fft_of_a_tone(name, n):
    """K(f - j) equals bin j of scipy.fft of a windowed tone at fractional bin f (sum-w scaled)."""
    w = window(name, n)
    kern = WindowKernel(w)
    rng = np.random.default_rng(0)
    for f in np.concatenate([[0.0, 0.5, 1.0], rng.uniform(0, n, 5)]):
        spec = scipy.fft.fft(w * np.exp(2j * np.pi * f * np.arange(n) / n)) / w.sum()
        j = np.arange(n)
        assert np.allclose(kern(f - j), spec, atol=1e-9), (name, n, f)


@pytest.mark.parametrize("win", ["rect", "hann"])
@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_a_single_tone_at_any_offset_gives_one_point(win, mode_name):
    """One target at 30 dB, offsets 0..1 bin (0.5 included) in range and separately in Doppler,
    four phases each, the split on: exactly one point at the target's range (any velocity) or
    velocity (any range): no split of the tone's plateau, and (rect) none of its sinc tails.
    The half-bin tone also at 45 dB (the kernel must explain a strong tone to the noise)."""
    fe = frontend(win)
    mode = RC.mode(mode_name)
    proc = fe.modes[mode_name]
    b, vb = mode.range_bin_m, proc.rd.velocity_resolution_mps
    shift = proc._doppler_range_m_per_mps + proc._t_mid_s
    rng = np.random.default_rng(21)
    cases = [(axis, f, 30.0) for axis in ("range", "doppler") for f in np.linspace(0.0, 1.0, 9)]
    cases += [(axis, 0.5, 45.0) for axis in ("range", "doppler")]
    for axis, frac, snr in cases:
        for phase in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
            v = (3.0 + (frac if axis == "doppler" else 0.0)) * vb
            R = (50.0 + (frac if axis == "range" else 0.0)) * b - v * shift
            pts = fe.mode_products(mode_name, cube(mode, R, v, 4.0, amplitude(mode, snr), rng, phases=[phase])).points
            near = (np.abs(pts["range"] - R) < 3 * b) | (np.abs(pts["radial_velocity"] - v) < 3 * vb)
            assert near.sum() == 1, (axis, frac, snr, phase, pts[near][["range", "radial_velocity"]])


@pytest.mark.parametrize("win", ["rect", "hann"])
@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_split_targets_keep_their_own_position_and_angle(win, mode_name):
    """Two targets one bin apart at -8 and +10 deg, 50 dB: along the split axis each point lies
    within 0.05 bin of its target (the fit's offset grid is 0.1 bin, refined), its azimuth within
    0.3 deg (the fitted per-channel amplitudes are each target's own snapshot)."""
    fe = frontend(win)
    mode = RC.mode(mode_name)
    b, vb = mode.range_bin_m, fe.modes[mode_name].rd.velocity_resolution_mps
    rng = np.random.default_rng(22)
    angles = (-8.0, 10.0)
    for axis in ("range", "doppler"):
        for phase in np.linspace(0.0, 2 * np.pi, 4, endpoint=False):
            c, R, v = pair_cube(fe, mode_name, axis, 1.0, rng, phase, angles=angles, snr_db=50.0)
            pts = fe.mode_products(mode_name, c).points
            for Ri, vi, th in zip(R, v, angles):
                m = (np.abs(pts["range"] - Ri) < 0.5 * b) & (np.abs(pts["radial_velocity"] - vi) < 0.5 * vb)
                assert m.any(), (axis, phase, Ri, vi)
                p = pts[m][np.argmin(np.abs(np.degrees(pts[m]["azimuth"]) - th))]
                err = (p["range"] - Ri) / b if axis == "range" else (p["radial_velocity"] - vi) / vb
                assert abs(err) < 0.05, (axis, phase, err)
                assert abs(np.degrees(p["azimuth"]) - th) < 0.3, (axis, phase, np.degrees(p["azimuth"]), th)


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_rect_window_sub_bin_offsets_are_not_pulled_to_the_bin_centre(mode_name):
    """Single targets at 30 dB, offsets uniform within their range and Doppler cells, rect window:
    the estimate is not pulled towards the bin centre (mean of error x sign(offset) within 0.04
    bin; the log-parabola read -0.11 bin, and the corridor's speed 11 % low), every error within
    0.25 bin (magnitudes alone cannot tell the sign of an offset near a rect bin's centre, whose
    two neighbours are both ~0)."""
    fe = DualModeFrontend(
        RC, FrontendConfig.from_dict({"range_doppler": {"range_window": "rect", "doppler_window": "rect"}})
    )
    mode = RC.mode(mode_name)
    proc = fe.modes[mode_name]
    b, vb = mode.range_bin_m, proc.rd.velocity_resolution_mps
    shift = proc._doppler_range_m_per_mps + proc._t_mid_s
    rng = np.random.default_rng(24)
    pull_r, pull_v = [], []
    for _ in range(24):
        fr, fv = rng.uniform(-0.5, 0.5, 2)
        v = (round(rng.uniform(-8, 8)) + fv) * vb
        R = (round(rng.uniform(20, 150)) + fr) * b - v * shift
        pts = fe.mode_products(mode_name, cube(mode, R, v, rng.uniform(-10, 10), amplitude(mode, 30), rng)).points
        p = pts[np.argmin(np.abs(pts["range"] - R) / b + np.abs(pts["radial_velocity"] - v) / vb)]
        er, ev = (p["range"] - R) / b, (p["radial_velocity"] - v) / vb
        assert abs(er) < 0.25 and abs(ev) < 0.25, (fr, fv, er, ev)
        pull_r.append(er * np.sign(fr))
        pull_v.append(ev * np.sign(fv))
    assert abs(np.mean(pull_r)) < 0.04 and abs(np.mean(pull_v)) < 0.04, (np.mean(pull_r), np.mean(pull_v))
