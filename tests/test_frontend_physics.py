"""Front-end against the physics: targets synthesised with the shared signal model at chosen
positions (radarslam.radar.synthesize_cube), never the simulator's labels.

SNR conventions: ``snr_int`` is the radar module's integrated SNR of one virtual channel after
the 2D FFT *without* window (|A|^2 N_s N_c); ``snr_cell`` is the SNR of the peak cell of one
channel after the windowed 2D FFT (what a detection's snr_db reports), i.e. snr_int times the
windows' coherent-gain loss (Hann x Hann: -3.5 dB).
"""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.frontend import DualModeFrontend, FrontendConfig, RadarConfig
from radarslam.frontend.range_doppler import signed_doppler_index
from radarslam.radar import synthesize_cube

RC = RadarConfig.default()
FE = DualModeFrontend(RC)


def amplitude(mode, snr_db: float, fe: DualModeFrontend = FE, cell: bool = False) -> float:
    """Per-sample amplitude for an integrated (or, with ``cell``, a windowed peak-cell) SNR."""
    loss = 1.0
    if cell:
        rd = fe.modes[mode.name].rd
        loss = np.prod([w.sum() ** 2 / (w.size * (w**2).sum()) for w in (rd.w_range, rd.w_doppler)])
    return float(np.sqrt(10 ** (snr_db / 10) / (mode.n_samples * mode.n_chirps_per_tx * loss)))


def cube(mode, R, v, th_deg, amp, rng, noise=True, phases=None):
    R, v, th = np.atleast_1d(R), np.atleast_1d(v), np.radians(np.atleast_1d(th_deg))
    ph = rng.uniform(0, 2 * np.pi, R.size) if phases is None else np.asarray(phases)
    A = np.broadcast_to(np.asarray(amp, dtype=float), R.shape) * np.exp(1j * ph)
    return synthesize_cube(mode, R, v, th, A, rng, noise=noise)


def nearest(points, R):
    return points[np.argmin(np.abs(points["range"] - R))] if points.size else None


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_range_velocity_angle_within_a_fraction_of_a_bin(mode_name):
    mode = RC.mode(mode_name)
    rng = np.random.default_rng(1)
    r_err, v_err, a_err = [], [], []
    for _ in range(12):
        R = rng.uniform(1.0, mode.max_range_m - 0.5)
        v = rng.uniform(-3, 3)
        th = rng.uniform(-mode.fov_deg + 2, mode.fov_deg - 2)
        pts = FE.mode_products(mode_name, cube(mode, R, v, th, amplitude(mode, 30), rng)).points
        p = nearest(pts, R)
        assert p is not None
        r_err.append((p["range"] - R) / mode.range_bin_m)
        v_err.append((p["radial_velocity"] - v) / mode.velocity_resolution_mps)
        a_err.append(np.degrees(p["azimuth"]) - th)
    # at 30 dB a fraction of a bin: range and velocity within 0.1 bin, azimuth within 0.5 deg
    assert np.max(np.abs(r_err)) < 0.1
    assert np.max(np.abs(v_err)) < 0.1
    assert np.max(np.abs(a_err)) < 0.5


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_velocity_is_unbiased_at_high_snr(mode_name):
    """The Doppler scale is that of the sweep's centre frequency, not fc (1-2 % otherwise):
    at 50 dB a 3 m/s target is measured to 0.01 bin."""
    mode = RC.mode(mode_name)
    rng = np.random.default_rng(2)
    for v in (-3.0, 3.0):
        p = nearest(FE.mode_products(mode_name, cube(mode, 4.0, v, 5.0, amplitude(mode, 50), rng)).points, 4.0)
        assert abs(p["radial_velocity"] - v) < 0.01 * mode.velocity_resolution_mps
        assert abs(p["range"] - 4.0) < 0.01 * mode.range_bin_m


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_angle_rmse_at_20db_inside_the_fov(mode_name):
    mode = RC.mode(mode_name)
    rng = np.random.default_rng(3)
    errs = []
    for th in np.linspace(-mode.fov_deg + 1, mode.fov_deg - 1, 24):
        R = rng.uniform(1.5, mode.max_range_m - 1.0)
        pts = FE.mode_products(mode_name, cube(mode, R, 0.5, th, amplitude(mode, 20, cell=True), rng)).points
        p = nearest(pts, R)
        assert p is not None and abs(p["range"] - R) < mode.range_bin_m
        errs.append(np.degrees(p["azimuth"]) - th)
    rmse = float(np.sqrt(np.mean(np.square(errs))))
    assert rmse < 0.5, f"{mode_name}: angle RMSE {rmse:.3f} deg at 20 dB cell SNR"


@pytest.mark.parametrize("mode_name,th_out", [("long", 30.0), ("long", -30.0), ("short", 75.0)])
def test_targets_outside_the_fov_are_not_reported_inside(mode_name, th_out):
    """The long mode's interpolation matrix maps a 30 deg target to about -14 deg; the coarse
    real-array scan must catch it."""
    mode = RC.mode(mode_name)
    rng = np.random.default_rng(4)
    for R in (3.0, 6.0, 9.0):
        pts = FE.mode_products(mode_name, cube(mode, R, 0.4, th_out, amplitude(mode, 35), rng)).points
        near = pts[np.abs(pts["range"] - R) < 3 * mode.range_bin_m]
        assert near.size == 0, f"{th_out} deg target reported at {np.degrees(near['azimuth'])} deg"


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_left_stays_left_and_receding_stays_positive(mode_name):
    mode = RC.mode(mode_name)
    rng = np.random.default_rng(5)
    th = 0.6 * mode.fov_deg
    prod = FE.mode_products(mode_name, cube(mode, [3.0, 6.0], [1.2, -1.2], [th, -th], amplitude(mode, 30), rng))
    left, right = nearest(prod.points, 3.0), nearest(prod.points, 6.0)
    assert left["y"] > 0 and left["azimuth"] > 0 and left["radial_velocity"] > 0
    assert right["y"] < 0 and right["azimuth"] < 0 and right["radial_velocity"] < 0
    # the Doppler bins themselves: receding in a positive signed bin
    d = prod.detections
    k = signed_doppler_index(d.doppler_bin, mode.n_chirps_per_tx)
    r3 = np.argmin(np.abs(prod.range_m - 3.0))
    r6 = np.argmin(np.abs(prod.range_m - 6.0))
    assert k[r3] > 0 and k[r6] < 0


@pytest.mark.parametrize("v", [-7.0, -3.0, 3.0, 7.0])
def test_tdm_compensation_uses_the_signed_doppler(v):
    """An unsigned Doppler index would flip TX1's channels by pi for approaching targets and
    move the angle far off; with the signed one the angle holds at any speed."""
    mode = RC.long
    rng = np.random.default_rng(6)
    p = nearest(FE.mode_products("long", cube(mode, 7.0, v, 8.0, amplitude(mode, 30), rng)).points, 7.0)
    assert abs(p["radial_velocity"] - v) < 0.05
    assert abs(np.degrees(p["azimuth"]) - 8.0) < 0.5


def _range_profile(fe, mode_name, c, v):
    power, r_axis, v_axis = fe.range_doppler(mode_name, c)
    return power[:, np.argmin(np.abs(v_axis - v))], r_axis


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_rect_window_resolves_one_range_bin_and_one_doppler_bin(mode_name):
    """Two equal targets one bin apart (0.10 m long / 0.05 m short; 0.315 m/s), on bin centres:
    with a rectangular window each target's energy stays in its own cell (the paper's
    resolution), and the cells beyond the pair hold none of it."""
    mode = RC.mode(mode_name)
    fe = DualModeFrontend(
        RC, FrontendConfig.from_dict({"range_doppler": {"range_window": "rect", "doppler_window": "rect"}})
    )
    rng = np.random.default_rng(7)
    b = mode.range_bin_m
    k0 = 50
    v0 = 3 * fe.modes[mode_name].rd.velocity_resolution_mps
    proc = fe.modes[mode_name]
    # place the targets on bin centres: undo the range corrections the front-end applies
    shift = v0 * (proc._doppler_range_m_per_mps + proc._t_mid_s)
    R = np.array([k0 * b, (k0 + 1) * b]) - shift
    amp = amplitude(mode, 40)
    c = cube(mode, R, [v0, v0], [3.0, 3.0], amp, rng)
    prof, _ = _range_profile(fe, mode_name, c, v0)
    peak = amp**2 * mode.n_virtual  # channel-summed power of one unit-gain target
    assert prof[k0] > 0.8 * peak and prof[k0 + 1] > 0.8 * peak
    assert prof[k0 - 1] < 0.05 * peak and prof[k0 + 2] < 0.05 * peak
    # Doppler: one bin apart at one range
    vb = proc.rd.velocity_resolution_mps
    Rc = k0 * b
    c = cube(
        mode,
        [
            Rc - 2 * vb * (proc._doppler_range_m_per_mps + proc._t_mid_s),
            Rc - 3 * vb * (proc._doppler_range_m_per_mps + proc._t_mid_s),
        ],
        [2 * vb, 3 * vb],
        [3.0, 3.0],
        amp,
        rng,
    )
    power, r_axis, v_axis = fe.range_doppler(mode_name, c)
    row = power[k0]
    j2, j3 = np.argmin(np.abs(v_axis - 2 * vb)), np.argmin(np.abs(v_axis - 3 * vb))
    assert j3 == j2 + 1
    assert row[j2] > 0.8 * peak and row[j3] > 0.8 * peak
    assert row[j2 - 1] < 0.05 * peak and row[j3 + 1] < 0.05 * peak


RECT = {"range_doppler": {"range_window": "rect", "doppler_window": "rect"}}


def pair_cube(fe, mode_name, axis, sep_bins, rng, phase, angles=(4.0, 4.0), snr_db=30.0):
    """Two equal targets ``sep_bins`` apart along ``axis`` ("range" or "doppler"), the pair at a
    random offset within its cells, relative phase ``phase``. Returns (cube, R (2,), v (2,))."""
    mode = RC.mode(mode_name)
    proc = fe.modes[mode_name]
    b, vb = mode.range_bin_m, proc.rd.velocity_resolution_mps
    f_r, f_v = rng.uniform(0.0, 1.0, 2)
    v = (3.0 + f_v) * vb + (np.array([0.0, sep_bins]) * vb if axis == "doppler" else np.zeros(2))
    # the range the front-end reports is the range at the burst start (its Doppler terms undone)
    R = (50.0 + f_r + (np.array([0.0, sep_bins]) if axis == "range" else np.zeros(2))) * b
    R = R - v * (proc._doppler_range_m_per_mps + proc._t_mid_s)
    c = cube(mode, R, v, list(angles), amplitude(mode, snr_db), rng, phases=[0.0, phase])
    return c, R, v


def both_found(points, mode_name, R, v, fe) -> bool:
    """Every target has a point within half a bin in range and in velocity."""
    b, vb = RC.mode(mode_name).range_bin_m, fe.modes[mode_name].rd.velocity_resolution_mps
    return all(
        np.any((np.abs(points["range"] - Ri) < 0.5 * b) & (np.abs(points["radial_velocity"] - vi) < 0.5 * vb))
        for Ri, vi in zip(R, v)
    )


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_detector_resolves_one_bin_with_the_rect_window(mode_name):
    """Detection level (points out of ``mode_products``): two equal targets at 30 dB one range
    bin apart (0.10 m long / 0.05 m short), and separately one Doppler bin (0.315 m/s) apart, at
    random offsets within their cells and relative phases around the whole circle: two points,
    each within half a bin of its target, with a rectangular window. The 3x3 grouping keeps one
    cell of their plateau; the window-kernel fit (``cfar.plateau_split``, on by default for a
    rect window) splits it. (Without the split the rect window needed 2 bins.) A pair at
    different angles keeps each target's own angle: the angle step takes the fitted per-channel
    amplitudes of each target as its snapshot."""
    fe = DualModeFrontend(RC, FrontendConfig.from_dict(RECT))
    rng = np.random.default_rng(8)
    for axis in ("range", "doppler"):
        for phase in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            c, R, v = pair_cube(fe, mode_name, axis, 1.0, rng, phase)
            assert both_found(fe.mode_products(mode_name, c).points, mode_name, R, v, fe), (axis, phase)
        angles = (-8.0, 10.0)
        for phase in (0.0, np.pi / 2, np.pi):
            c, R, v = pair_cube(fe, mode_name, axis, 1.0, rng, phase, angles=angles)
            pts = fe.mode_products(mode_name, c).points
            assert both_found(pts, mode_name, R, v, fe), (axis, phase, angles)
            for Ri, th in zip(R, angles):
                near = pts[np.abs(pts["range"] - Ri) < 0.5 * RC.mode(mode_name).range_bin_m]
                assert np.min(np.abs(np.degrees(near["azimuth"]) - th)) < 1.0, (
                    axis,
                    phase,
                    np.degrees(near["azimuth"]),
                    th,
                )


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_detector_resolution_of_the_default_hann_window(mode_name):
    """Default configuration (Hann window, no plateau split: see ``PlateauSplitConfig.when``):
    2.5 bins (0.25 m / 0.125 m in range, 0.79 m/s in velocity) for any phase; at 1.5 bins it
    fails for about half the phases (measured 6-8 of 16). With ``cfar.plateau_split.when:
    always`` the Hann window resolves 1 bin (0.10 m / 0.05 m, 0.315 m/s) at 30 dB for any phase
    (measured 16 of 16 at 1, 1.25, 1.5, 2 and 2.5 bins, both axes, both modes)."""
    rng = np.random.default_rng(12)
    split = DualModeFrontend(RC, FrontendConfig.from_dict({"cfar": {"plateau_split": {"when": "always"}}}))
    for fe, sep in ((FE, 2.5), (split, 1.0)):
        for axis in ("range", "doppler"):
            for phase in np.linspace(0.0, 2 * np.pi, 6, endpoint=False):
                c, R, v = pair_cube(fe, mode_name, axis, sep, rng, phase)
                assert both_found(fe.mode_products(mode_name, c).points, mode_name, R, v, fe), (sep, axis, phase)


@pytest.mark.parametrize("mode_name,angles", [("long", (-8.0, 9.0)), ("long", (-15.0, 5.0)), ("short", (-35.0, 35.0))])
def test_two_targets_in_one_cell_give_two_points(mode_name, angles):
    """Same range and Doppler, different angles: two points. (The short mode's 4-element array
    holds 4 complex samples per cell; for asymmetric pairs a single snapshot is often ambiguous,
    the mirror pairs of a corridor's two walls are resolved.)"""
    mode = RC.mode(mode_name)
    rng = np.random.default_rng(9)
    for _ in range(3):
        pts = FE.mode_products(mode_name, cube(mode, [5.0, 5.0], [0.5, 0.5], angles, amplitude(mode, 30), rng)).points
        near = pts[np.abs(pts["range"] - 5.0) < mode.range_bin_m]
        got = np.sort(np.degrees(near["azimuth"]))
        assert got.size == 2, got
        assert np.allclose(got, np.sort(angles), atol=1.5), got


@pytest.mark.parametrize("method", ["capon", "music"])
def test_capon_and_music_estimate_single_and_pairs(method):
    fe = DualModeFrontend(RC, FrontendConfig.from_dict({"angle": {"method": method, "refine_on_real_array": False}}))
    mode = RC.long
    rng = np.random.default_rng(10)
    for th in (-15.0, 0.0, 11.0):
        p = nearest(fe.mode_products("long", cube(mode, 6.0, 0.3, th, amplitude(mode, 30), rng)).points, 6.0)
        assert abs(np.degrees(p["azimuth"]) - th) < 1.0
    pts = fe.mode_products("long", cube(mode, [6.0, 6.0], [0.3, 0.3], [-6.0, 6.0], amplitude(mode, 30), rng)).points
    got = np.sort(np.degrees(pts[np.abs(pts["range"] - 6.0) < 0.1]["azimuth"]))
    assert got.size == 2 and np.allclose(got, [-6.0, 6.0], atol=1.5), got


def test_interpolation_noise_gain_is_bounded():
    gains = FE.interpolation_noise_gain()
    for m, g in gains.items():
        assert 0.3 < g < 2.0, (m, g)
    for p in FE.modes.values():
        assert p.interp.max_rel_error < 0.05
