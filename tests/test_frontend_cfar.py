"""CFAR against its noise statistics: measured false-alarm rates on noise-only cubes."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from radarslam.frontend import DualModeFrontend, FrontendConfig, RadarConfig
from radarslam.frontend.cfar import Cfar, cell_correlation
from radarslam.frontend.range_doppler import RangeDoppler, window
from radarslam.radar import synthesize_cube

RC = RadarConfig.default()


def _noise_maps(mode, rd, n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rd.power(rd.spectrum(synthesize_cube(mode, [], [], [], [], rng)))


@pytest.mark.parametrize("mode_name", ["long", "short"])
@pytest.mark.parametrize("kind,pfa,n_cubes", [("ca", 1e-4, 12), ("os", 1e-3, 3)])
def test_measured_false_alarm_rate_within_factor_two(mode_name, kind, pfa, n_cubes):
    mode = RC.mode(mode_name)
    cfg = FrontendConfig.from_dict({"cfar": {"kind": kind, "pfa": pfa}})
    rd = RangeDoppler(mode, cfg.range_doppler, cfg.cfar)
    cfar = Cfar(cfg.cfar, mode.n_virtual, rd.w_range, rd.w_doppler)
    alarms = cells = 0
    for p in _noise_maps(mode, rd, n_cubes, seed=11):
        alarms += int(cfar.false_alarm_mask(p).sum())
        cells += p.size
    rate = alarms / cells
    assert pfa / 2 <= rate <= 2 * pfa, f"{kind} {mode_name}: measured {rate:.3g}, configured {pfa:g}"


def test_channel_sum_is_gamma_distributed_not_exponential():
    """The power map summed over M channels: mean M sigma^2, variance M sigma^4 (Gamma(M)); an
    exponential law (M = 1) would put the pfa = 1e-4 quantile at a very different level."""
    mode = RC.long
    cfg = FrontendConfig()
    rd = RangeDoppler(mode, cfg.range_doppler, cfg.cfar)
    p = np.concatenate([m.ravel() for m in _noise_maps(mode, rd, 4, seed=12)])
    z = p / p.mean() * mode.n_virtual  # unit-scale Gamma(M) if the model is right
    assert abs(z.var() / mode.n_virtual - 1.0) < 0.05
    q = np.quantile(z, 1 - 1e-3)
    assert abs(q - scipy.stats.gamma.isf(1e-3, mode.n_virtual)) < 0.05 * q
    assert abs(q - scipy.stats.expon.isf(1e-3) * mode.n_virtual) > 0.3 * q


def test_cell_correlation_of_rect_window_is_zero():
    rho = cell_correlation(window("rect", 128), 3)
    assert rho[0] == pytest.approx(1.0)
    assert np.all(rho[1:] < 1e-20)
    # Hann: adjacent cells correlated (|rho|^2 = 4/9 for the power of DFT-even Hann^2)
    assert cell_correlation(window("hann", 128), 1)[1] == pytest.approx(4 / 9, rel=1e-6)


def test_noise_only_frame_is_an_empty_scan_not_an_error():
    fe = DualModeFrontend(RC, FrontendConfig.from_dict({"cfar": {"pfa": 1e-9}}))
    rng = np.random.default_rng(13)
    cubes = {m: synthesize_cube(RC.mode(m), [], [], [], [], rng) for m in ("long", "short")}
    scan = fe.process(cubes)
    assert scan.points.size == 0
    assert scan.ego_velocity is None and scan.ego_velocity_cov is None
    assert scan.stats["detections_long"] == 0 and scan.stats["detections_short"] == 0


def test_strong_target_sidelobes_are_not_points():
    """A 60 dB target: Hann range/Doppler sidelobes (-31 dB) are above the noise but are not
    reported as separate points."""
    mode = RC.long
    fe = DualModeFrontend(RC)
    rng = np.random.default_rng(14)
    A = np.sqrt(1e6 / (mode.n_samples * mode.n_chirps_per_tx))
    c = synthesize_cube(mode, [6.03], [0.41], [np.radians(4.0)], [A], rng)
    pts = fe.mode_products("long", c).points
    assert pts.size == 1
