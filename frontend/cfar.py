"""CFAR detection on the channel-summed power map and local-maximum peak grouping.

Noise model: each cell of one channel is complex Gaussian, so the power summed over M virtual
channels is Gamma(M)-distributed (not exponential). Windowed FFT cells are correlated with
their neighbours; the sum of a training window is matched to a Gamma law with the same mean and
variance (the variance follows from the windows' cell correlations), which keeps the measured
false-alarm rate close to the configured one. Thresholds are computed once per configuration.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.integrate
import scipy.ndimage
import scipy.optimize
import scipy.special
import scipy.stats

from .config import CfarConfig


@dataclass(frozen=True)
class Detections:
    """Peaks of one mode's power map: integer cells and CFAR noise estimate. Shapes (K,)."""

    doppler_bin: np.ndarray  # FFT-order Doppler index
    range_bin: np.ndarray
    power: np.ndarray  # channel-summed linear power at the peak
    noise: np.ndarray  # CFAR noise estimate (same units, mean of the Gamma(M) noise)

    @property
    def snr_db(self) -> np.ndarray:
        return 10.0 * np.log10(np.maximum(self.power / np.maximum(self.noise, 1e-30), 1e-30))

    def __len__(self) -> int:
        return int(self.range_bin.size)


def cell_correlation(w: np.ndarray, max_lag: int) -> np.ndarray:
    """|rho(lag)|^2, lag = 0..max_lag: power correlation of DFT cells of a windowed white signal."""
    n = w.size
    w2 = w**2
    lags = np.arange(max_lag + 1)
    rho = (w2[None, :] * np.exp(-2j * np.pi * lags[:, None] * np.arange(n)[None, :] / n)).sum(1) / w2.sum()
    return np.abs(rho) ** 2


def _window_sum_var(rho_r: np.ndarray, rho_d: np.ndarray, n_r: int, n_d: int) -> float:
    """sum_ij |r_ij|^2 over a block of n_r range x n_d Doppler cells (separable correlation)."""
    def axis(rho: np.ndarray, n: int) -> float:
        lags = np.arange(-(n - 1), n)
        r = rho[np.minimum(np.abs(lags), rho.size - 1)] * (np.abs(lags) < rho.size)
        return float(((n - np.abs(lags)) * r).sum())

    return axis(rho_r, n_r) * axis(rho_d, n_d)


@lru_cache(maxsize=64)
def _ca_alpha(pfa: float, m: int, n: int, k_eff: float) -> float:
    # X ~ Gamma(M), training sum S ~ theta Gamma(k_eff) with k_eff theta = n M
    b = scipy.stats.beta.isf(pfa, m, k_eff)
    theta = n * m / k_eff
    return float(n * b / ((1.0 - b) * theta))


@lru_cache(maxsize=64)
def _so_alpha(pfa: float, m: int, n: int, k_eff: float) -> float:
    theta = n * m / k_eff

    def pfa_of(log_alpha: float) -> float:
        a = np.exp(log_alpha)

        def f(x: float) -> float:
            g = scipy.stats.gamma.sf(x * n / (a * theta), k_eff)
            return scipy.stats.gamma.pdf(x, m) * (1.0 - g * g)

        return scipy.integrate.quad(f, 0, np.inf, limit=200)[0]

    lo = np.log(_ca_alpha(pfa, m, n, k_eff))  # SO needs a higher factor than CA
    hi = lo + 3.0
    while pfa_of(hi) > pfa:
        hi += 2.0
    return float(np.exp(scipy.optimize.brentq(lambda la: np.log(pfa_of(la)) - np.log(pfa), lo - 0.5, hi, xtol=1e-6)))


@lru_cache(maxsize=64)
def _os_alpha(pfa: float, m: int, n_cells: int, rank: int) -> float:
    """Threshold factor on the rank-th (1-based) smallest of n_cells Gamma(M) training cells."""
    logc = scipy.special.gammaln(n_cells + 1) - scipy.special.gammaln(rank) - scipy.special.gammaln(n_cells - rank + 1)

    def pfa_of(log_alpha: float) -> float:
        a = np.exp(log_alpha)

        def f(y: float) -> float:
            F = scipy.stats.gamma.cdf(y, m)
            return np.exp(
                logc + (rank - 1) * np.log(max(F, 1e-300)) + (n_cells - rank) * np.log(max(1 - F, 1e-300))
            ) * scipy.stats.gamma.pdf(y, m) * scipy.stats.gamma.sf(a * y, m)

        return scipy.integrate.quad(f, 0, m, limit=200)[0] + scipy.integrate.quad(f, m, np.inf, limit=200)[0]

    lo, hi = -2.0, 3.0
    while pfa_of(hi) > pfa:
        hi += 2.0
    return float(np.exp(scipy.optimize.brentq(lambda la: np.log(pfa_of(la)) - np.log(pfa), lo, hi, xtol=1e-6)))


class Cfar:
    """CFAR detector of one mode (holds only the thresholds and the window geometry).

    Args:
        config: CFAR section.
        n_channels: M, the number of virtual channels summed in the power map.
        range_window, doppler_window: the FFT windows (for the training cells' correlation).
    """

    def __init__(self, config: CfarConfig, n_channels: int, range_window: np.ndarray, doppler_window: np.ndarray):
        self.config = config
        self.m = int(n_channels)
        c = config
        self.n_doppler_train = 2 * c.train_doppler + 1
        self.n_train = c.train_range * self.n_doppler_train  # cells of one side
        rho_r = cell_correlation(range_window, c.train_range)
        rho_d = cell_correlation(doppler_window, self.n_doppler_train)
        s = _window_sum_var(rho_r, rho_d, c.train_range, self.n_doppler_train)
        #: Gamma shape of one side's training sum (n_train * M if the cells were independent)
        self.k_eff = self.m * self.n_train**2 / s
        self.independent_share = self.k_eff / (self.m * self.n_train)
        self.alpha_single = _ca_alpha(c.pfa, self.m, self.n_train, self.k_eff)
        if c.kind == "ca":
            self.alpha = _so_alpha(c.pfa, self.m, self.n_train, self.k_eff)
        else:
            n_eff = max(int(round(2 * self.n_train * self.independent_share)), 2)
            rank = min(max(int(np.ceil(c.os_rank * n_eff)), 1), n_eff)
            self.alpha = _os_alpha(c.pfa, self.m, n_eff, rank)
            self.os_rank_index = min(max(int(np.ceil(c.os_rank * 2 * self.n_train)) - 1, 0), 2 * self.n_train - 1)
            # the noise mean M relative to the order statistic, so that `noise` is a mean
            self.os_to_mean = 1.0
        self._os_footprint = None

    # ---- thresholds ------------------------------------------------------------------------
    def noise_and_threshold(self, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(noise mean estimate, threshold) maps, both (n_doppler, n_range); threshold inf where
        no training window fits."""
        if self.config.kind == "ca":
            return self._ca(power)
        return self._os(power)

    def _doppler_sum(self, power: np.ndarray) -> np.ndarray:
        t = self.config.train_doppler
        if t == 0:
            return power
        n_d = power.shape[0]
        pad = np.concatenate([power[n_d - t :], power, power[:t]], axis=0)
        cs = np.cumsum(pad, axis=0)
        cs = np.concatenate([np.zeros((1, power.shape[1])), cs], axis=0)
        w = 2 * t + 1
        return cs[w : w + n_d] - cs[:n_d]

    def _ca(self, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        n_d, n_r = power.shape
        q = self._doppler_sum(power.astype(np.float64))
        cs = np.zeros((n_d, n_r + 1))
        np.cumsum(q, axis=1, out=cs[:, 1:])
        g, t = c.guard_range, c.train_range
        r = np.arange(n_r)
        lo_a, lo_b = r - g - t, r - g  # lead: [r-g-t, r-g)
        hi_a, hi_b = r + g + 1, r + g + t + 1  # lag: [r+g+1, r+g+t+1)
        lead_ok = lo_a >= 0
        lag_ok = hi_b <= n_r
        lead = cs[:, np.clip(lo_b, 0, n_r)] - cs[:, np.clip(lo_a, 0, n_r)]
        lag = cs[:, np.clip(hi_b, 0, n_r)] - cs[:, np.clip(hi_a, 0, n_r)]
        n = self.n_train
        both = lead_ok & lag_ok
        noise = np.full((n_d, n_r), np.nan)
        thr = np.full((n_d, n_r), np.inf)
        so = np.minimum(lead[:, both], lag[:, both]) / n
        noise[:, both] = so
        thr[:, both] = self.alpha * so
        only_lead = lead_ok & ~lag_ok
        only_lag = lag_ok & ~lead_ok
        noise[:, only_lead] = lead[:, only_lead] / n
        noise[:, only_lag] = lag[:, only_lag] / n
        thr[:, only_lead] = self.alpha_single * noise[:, only_lead]
        thr[:, only_lag] = self.alpha_single * noise[:, only_lag]
        return noise, thr

    def _os(self, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        g, t, td = c.guard_range, c.train_range, c.train_doppler
        if self._os_footprint is None:
            fp = np.zeros((2 * td + 1, 2 * (g + t) + 1), dtype=bool)
            fp[:, :t] = True
            fp[:, -t:] = True
            self._os_footprint = fp
        n_d = power.shape[0]
        pad = np.concatenate([power[n_d - td :], power, power[:td]], axis=0) if td else power
        os = scipy.ndimage.rank_filter(pad, self.os_rank_index, footprint=self._os_footprint, mode="reflect")
        os = os[td : td + n_d] if td else os
        noise = os.astype(np.float64)
        # edges where the reflected window overlaps the CUT's guard are still usable for OS
        return noise, self.alpha * noise

    # ---- detection -------------------------------------------------------------------------
    def detect(self, power: np.ndarray, range_lo: int, range_hi: int) -> Detections:
        """Threshold crossings that are 3x3 local maxima (Doppler wraps) and not window sidelobes
        of a stronger peak, restricted to range bins [range_lo, range_hi)."""
        noise, thr = self.noise_and_threshold(power)
        sub = slice(range_lo, range_hi)
        p = power[:, sub]
        above = p > thr[:, sub]
        if not above.any():
            return _empty()
        local = scipy.ndimage.maximum_filter(power, size=3, mode=("wrap", "nearest"))[:, sub]
        mask = above & (p >= local)
        d, r = np.nonzero(mask)
        pk = p[d, r]
        if self.config.sidelobe_rejection_db > 0 and self.config.sidelobe_span > 0 and d.size > 1:
            size = 2 * self.config.sidelobe_span + 1
            big_r = scipy.ndimage.maximum_filter1d(power, size, axis=1, mode="nearest")[:, sub]
            big_d = scipy.ndimage.maximum_filter1d(power, size, axis=0, mode="wrap")[:, sub]
            big = np.maximum(big_r[d, r], big_d[d, r])
            keep = pk >= big * 10.0 ** (-self.config.sidelobe_rejection_db / 10.0)
            d, r, pk = d[keep], r[keep], pk[keep]
        r = r + range_lo
        return Detections(doppler_bin=d, range_bin=r, power=pk.astype(np.float64), noise=noise[d, r])

    def false_alarm_mask(self, power: np.ndarray) -> np.ndarray:
        """Raw threshold crossings (before peak grouping), for false-alarm measurements."""
        _, thr = self.noise_and_threshold(power)
        return power > thr


def _empty() -> Detections:
    z = np.zeros(0, dtype=np.int64)
    return Detections(z, z, np.zeros(0), np.zeros(0))
