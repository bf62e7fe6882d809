"""CFAR detection on the channel-summed power map and local-maximum peak grouping.

Noise model: each cell of one channel is complex Gaussian, so the power summed over M virtual
channels is Gamma(M)-distributed (not exponential). Windowed FFT cells are correlated with their
neighbours; a training window's sum is matched to a Gamma law with the same mean and variance
(the variance follows from the windows' cell correlations), which keeps the measured false-alarm
rate close to the configured one.

The noise estimate is the smallest of three windows (range lead, range lag, Doppler both sides,
cyclic). With X ~ Gamma(M) the cell under test and Z_i the window estimates (independent),
Pfa(alpha) = int f_X(x) [1 - prod_i (1 - F_i(x / alpha))] dx, solved for alpha once per
configuration (``ca``: F_i Gamma; ``os``: F_i of an order statistic, a regularised incomplete beta
of the Gamma(M) CDF). Where a range window falls off the map the remaining windows are used with
their own factor.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.integrate
import scipy.ndimage
import scipy.optimize
import scipy.special

from .config import CfarConfig


@dataclass(frozen=True)
class Detections:
    """Peaks of one mode's power map: integer cells and CFAR noise estimate. Shapes (K,)."""

    doppler_bin: np.ndarray  # FFT-order Doppler index
    range_bin: np.ndarray
    power: np.ndarray  # channel-summed linear power at the peak
    noise: np.ndarray  # CFAR noise estimate: mean noise power of a cell (same units)
    #: side (-1, +1; 0: none) of the stronger range / Doppler neighbour that is also above the
    #: threshold (a two-cell plateau may be two targets, see :mod:`.plateau`); None: not known
    range_neighbour: np.ndarray | None = None
    doppler_neighbour: np.ndarray | None = None

    @property
    def snr_db(self) -> np.ndarray:
        """Per-channel SNR estimate of the peak cell, 10 log10(P / noise - 1) (floored)."""
        return 10.0 * np.log10(np.maximum(self.power / np.maximum(self.noise, 1e-30) - 1.0, 1e-3))

    def __len__(self) -> int:
        return int(self.range_bin.size)


def cell_correlation(w: np.ndarray, max_lag: int) -> np.ndarray:
    """|rho(lag)|^2, lag = 0..max_lag: power correlation of DFT cells of a windowed white signal."""
    n = w.size
    w2 = w**2
    lags = np.arange(max_lag + 1)
    rho = (w2[None, :] * np.exp(-2j * np.pi * lags[:, None] * np.arange(n)[None, :] / n)).sum(1) / w2.sum()
    return np.abs(rho) ** 2


def _block_var(rho: np.ndarray, offsets: np.ndarray) -> float:
    """sum_ij |r(o_i - o_j)|^2 over cells at integer offsets along one axis."""
    lag = np.abs(offsets[:, None] - offsets[None, :])
    r = np.where(lag < rho.size, rho[np.minimum(lag, rho.size - 1)], 0.0)
    return float(r.sum())


def kernel(w: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Complex response of the normalised windowed DFT (window ``w``, ``sum w`` scaling) to a tone
    ``delta`` bins away from the cell: K(delta) = sum_n w[n] exp(j 2 pi delta n / N) / sum_n w[n]."""
    n = np.arange(w.size)
    return np.exp(2j * np.pi * np.asarray(delta, dtype=float)[..., None] * n / w.size) @ (w / w.sum())


class WindowKernel:
    """:func:`kernel` of one window in closed form: a cosine-sum window (rect, Hann, Hamming,
    Blackman) has a few DFT coefficients W_c, and K(delta) = sum_c W_c D(delta + c) / W_0 with
    the Dirichlet kernel D(x) = exp(j pi x (N - 1) / N) sin(pi x) / (N sin(pi x / N))."""

    def __init__(self, w: np.ndarray):
        self.w = np.asarray(w, dtype=float)
        self.n = n = self.w.size
        W = np.fft.fft(self.w)
        c = np.nonzero(np.abs(W) > 1e-10 * np.abs(W[0]))[0]
        self.closed = c.size <= 9
        self.coef = W[c] / W[0]
        self.shift = np.where(c > n // 2, c - n, c).astype(float)

    def __call__(self, delta: np.ndarray) -> np.ndarray:
        delta = np.asarray(delta, dtype=float)
        if not self.closed:
            return kernel(self.w, delta)
        n = self.n
        x = delta[..., None] + self.shift  # (..., C)
        x = x - n * np.round(x / n)  # D is N-periodic; the closed form's 0/0 is only at x = 0
        s = np.sin(np.pi * x / n)
        small = np.abs(s) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            amp = np.where(small, 1.0, np.sin(np.pi * x) / (n * np.where(small, 1.0, s)))
        return (np.exp(1j * np.pi * x * ((n - 1) / n)) * amp) @ self.coef


def sidelobe_envelope(w: np.ndarray, max_lag: int) -> np.ndarray:
    """(max_lag + 1,) worst power of the cell ``k`` bins from a lone target's peak cell, relative to
    that peak cell, over the target's offset within its cell: max_phi |K(k - phi)|^2 / |K(-phi)|^2."""
    phi = np.linspace(-0.5, 0.5, 41)
    k = np.arange(max_lag + 1)
    ratio = np.abs(kernel(w, k[:, None] - phi[None, :])) ** 2 / np.abs(kernel(w, -phi))[None, :] ** 2
    return ratio.max(axis=1)


def main_lobe_half_width(w: np.ndarray) -> int:
    """Bins from the peak to the first null of the window's kernel (rect 1, Hann 2, Blackman 3)."""
    delta = np.linspace(0.0, 8.0, 801)
    a = np.abs(kernel(w, delta))
    minima = np.nonzero((a[1:-1] <= a[:-2]) & (a[1:-1] <= a[2:]))[0]
    return int(np.ceil(delta[minima[0] + 1] - 1e-6)) if minima.size else 1


@dataclass(frozen=True)
class _Window:
    """A training window: n cells, Gamma shape k_eff of their sum (n M if independent)."""

    n: int
    k_eff: float


def _cdf_ca(z: np.ndarray, w: _Window, m: int) -> np.ndarray:
    # window mean Z = S / n, S ~ Gamma(k_eff, n M / k_eff)  ->  Z ~ Gamma(k_eff, M / k_eff)
    return scipy.special.gammainc(w.k_eff, z * (w.k_eff / m))


def _os_params(w: _Window, m: int, rank: float) -> tuple[int, int]:
    n_eff = max(int(round(w.n * w.k_eff / (w.n * m))), 2)
    k = min(max(int(np.ceil(rank * n_eff)), 1), n_eff)
    return n_eff, k


def _cdf_os(y: np.ndarray, w: _Window, m: int, rank: float) -> np.ndarray:
    n_eff, k = _os_params(w, m, rank)
    return scipy.special.betainc(k, n_eff - k + 1, scipy.special.gammainc(m, y))


def _pfa(alpha: float, windows: tuple[_Window, ...], m: int, kind: str, rank: float) -> float:
    log_norm = -scipy.special.gammaln(m)

    def f(x: float) -> float:
        surv = 1.0
        for w in windows:
            F = _cdf_ca(x / alpha, w, m) if kind == "ca" else _cdf_os(x / alpha, w, m, rank)
            surv *= 1.0 - F
        return np.exp(log_norm + (m - 1) * np.log(max(x, 1e-300)) - x) * (1.0 - surv)

    hi = scipy.special.gammainccinv(m, 1e-16) * 4  # Gamma(m) upper 1e-16 quantile
    return sum(scipy.integrate.quad(f, a, b, limit=200)[0] for a, b in ((0, m), (m, hi), (hi, np.inf)))


@lru_cache(maxsize=128)
def threshold_factor(pfa: float, windows: tuple[_Window, ...], m: int, kind: str, rank: float) -> float:
    """alpha such that P(X > alpha * min_i Z_i) = pfa (see module doc)."""

    def g(la):
        return np.log(max(_pfa(np.exp(la), windows, m, kind, rank), 1e-300)) - np.log(pfa)

    lo, hi = -3.0, 1.0
    while g(hi) > 0:
        hi += 1.0
    while g(lo) < 0:
        lo -= 1.0
    return float(np.exp(scipy.optimize.brentq(g, lo, hi, xtol=1e-7)))


@lru_cache(maxsize=128)
def _os_mean(w: _Window, m: int, rank: float) -> float:
    """E[Y] of the order statistic over Gamma(M) noise, to turn it into a noise mean."""

    def f(y):
        return 1.0 - _cdf_os(np.array(y), w, m, rank)

    return float(scipy.integrate.quad(f, 0, np.inf, limit=200)[0])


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
        rho_r = cell_correlation(range_window, c.train_range)
        rho_d = cell_correlation(doppler_window, 2 * (c.guard_doppler + c.train_doppler) + 1)
        off_r = np.arange(c.train_range)
        self.w_range = _Window(c.train_range, self.m * c.train_range**2 / _block_var(rho_r, off_r))
        side = np.arange(c.guard_doppler + 1, c.guard_doppler + c.train_doppler + 1)
        off_d = np.concatenate([-side[::-1], side])
        self.w_doppler = _Window(off_d.size, self.m * off_d.size**2 / _block_var(rho_d, off_d))
        # sidelobe levels per lag along range and Doppler: the configured floor, or the window's
        # own sidelobe envelope plus a margin for the noise where that is higher (rect: -9.5 dB
        # two bins away, still -21 dB six bins away); the span reaches as far as it matters
        floor = 10.0 ** (-c.sidelobe_rejection_db / 10.0)
        self._sidelobe_level = []
        for w in (range_window, doppler_window):
            env = sidelobe_envelope(w, w.size // 2) * 10.0 ** (c.sidelobe_margin_db / 10.0)
            level = np.maximum(env, floor)
            # inside the main lobe a lone target's response falls too steeply for noise to make
            # a local maximum there: a peak that close is another target
            level[: main_lobe_half_width(w) + 1] = floor
            # the span reaches 10 dB beyond where the envelope crosses the floor (rect: 40 bins)
            above = np.nonzero(env > 0.1 * floor)[0]
            span = max(c.sidelobe_span, int(above.max()) if above.size else 0)
            level = level[: span + 1] if span > 0 else level[:1]
            off = np.arange(-(level.size - 1), level.size)
            self._sidelobe_level.append((off, level[np.abs(off)]))  # lags, level per lag
        self._sidelobe_envelope_active = any(bool((lv > floor).any()) for _, lv in self._sidelobe_level)
        kind, rank = c.kind, c.os_rank
        wr, wd = self.w_range, self.w_doppler
        #: threshold factors for the window sets available: all three, one range side missing
        self.alpha = threshold_factor(c.pfa, (wr, wr, wd), self.m, kind, rank)
        self.alpha_edge = threshold_factor(c.pfa, (wr, wd), self.m, kind, rank)
        if kind == "os":
            self._os_k_range = _os_params(wr, self.m, rank)
            self._os_k_doppler = _os_params(wd, self.m, rank)
            self._os_scale_range = self.m / _os_mean(wr, self.m, rank)
            self._os_scale_doppler = self.m / _os_mean(wd, self.m, rank)

    # ---- window estimates ------------------------------------------------------------------
    def _ca_noise(self, power: np.ndarray) -> np.ndarray:
        """(n_doppler, n_range) smallest of the lead, lag (range) and Doppler window means, from
        running means (scipy.ndimage, double precision inside); a range window off the map
        does not count (the cell takes the smallest of the others)."""
        c = self.config
        n_d, n_r = power.shape
        g, t = c.guard_range, c.train_range
        gd, td = c.guard_doppler, c.train_doppler
        n_out, n_in = 2 * (gd + td) + 1, 2 * gd + 1
        # Doppler: the outer running sum minus the guard cells' (in place, float32)
        noise = scipy.ndimage.uniform_filter1d(power, n_out, axis=0, mode="wrap")
        noise *= np.float32(n_out)
        noise -= (
            scipy.ndimage.uniform_filter1d(power, n_in, axis=0, mode="wrap") * np.float32(n_in)
            if gd
            else power * np.float32(n_in)
        )
        noise *= np.float32(1.0 / (2 * td))
        # the difference of two running sums can dip below 0 by rounding next to a huge target
        np.maximum(noise, np.float32(0.0), out=noise)
        # the running mean of size t at index i averages [i - t//2, i - t//2 + t)
        u = scipy.ndimage.uniform_filter1d(power, t, axis=1, mode="constant")
        a = g + t  # CUT r >= a has its lead window [r - g - t, r - g) on the map
        if a < n_r:
            np.minimum(noise[:, a:], u[:, t // 2 : t // 2 + n_r - a], out=noise[:, a:])
        b = n_r - g - t  # CUT r < b has its lag window [r + g + 1, r + g + t + 1) on the map
        if b > 0:
            np.minimum(noise[:, :b], u[:, g + 1 + t // 2 : g + 1 + t // 2 + b], out=noise[:, :b])
        return noise

    def _os_windows(self, power: np.ndarray):
        c = self.config
        g, t, gd, td = c.guard_range, c.train_range, c.guard_doppler, c.train_doppler
        rank_r = self._os_rank_index(t, self._os_k_range)
        fp_lead = np.zeros((1, 2 * (g + t) + 1), dtype=bool)
        fp_lead[0, :t] = True
        fp_lag = fp_lead[:, ::-1].copy()
        lead = scipy.ndimage.rank_filter(power, rank_r, footprint=fp_lead, mode="nearest") * self._os_scale_range
        lag = scipy.ndimage.rank_filter(power, rank_r, footprint=fp_lag, mode="nearest") * self._os_scale_range
        fp_d = np.zeros((2 * (gd + td) + 1, 1), dtype=bool)
        fp_d[:td] = True
        fp_d[-td:] = True
        rank_d = self._os_rank_index(2 * td, self._os_k_doppler)
        dop = scipy.ndimage.rank_filter(power, rank_d, footprint=fp_d, mode="wrap") * self._os_scale_doppler
        return lead, lag, dop

    @staticmethod
    def _os_rank_index(n_cells: int, params: tuple[int, int]) -> int:
        n_eff, k = params
        return min(max(int(round(k / n_eff * n_cells)) - 1, 0), n_cells - 1)

    def noise_and_threshold(self, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(noise mean estimate, threshold) maps, both (n_doppler, n_range)."""
        c = self.config
        # float32 maps: scipy.ndimage's running means accumulate in double precision
        n_r = power.shape[1]
        r = np.arange(n_r)
        lead_ok = r - c.guard_range - c.train_range >= 0
        lag_ok = r + c.guard_range + c.train_range + 1 <= n_r
        if c.kind == "ca":
            noise = self._ca_noise(power)
        else:
            lead, lag, dop = self._os_windows(power)
            lead = np.where(lead_ok, lead, np.inf)
            lag = np.where(lag_ok, lag, np.inf)
            noise = np.minimum(np.minimum(lead, lag), dop)
        alpha = np.where(lead_ok & lag_ok, self.alpha, self.alpha_edge).astype(noise.dtype)
        return noise, alpha[None, :] * noise

    # ---- detection -------------------------------------------------------------------------
    def detect(
        self,
        power: np.ndarray,
        range_lo: int,
        range_hi: int,
        max_doppler_bin: int | None = None,
        neighbours: bool = True,
    ) -> Detections:
        """Threshold crossings that are 3x3 local maxima (Doppler wraps) and not window sidelobes
        of a stronger peak, restricted to range bins [range_lo, range_hi) and, when given, to
        signed Doppler bins |k| <= max_doppler_bin. With ``neighbours`` each detection notes its
        stronger above-threshold range and Doppler neighbour (for :mod:`.plateau`).

        The band is cut from the map cyclically with the Doppler window's span on either side,
        so its thresholds equal those of the whole cyclic map."""
        n_d, n_r = power.shape
        span = self.config.guard_doppler + self.config.train_doppler
        if max_doppler_bin is None or 2 * (max_doppler_bin + span) + 1 >= n_d:
            rows = np.arange(n_d)
            band, inner = power, slice(0, n_d)
        else:
            rows = np.arange(-max_doppler_bin - span, max_doppler_bin + span + 1) % n_d
            band, inner = power[rows], slice(span, 2 * max_doppler_bin + span + 1)
        noise, thr = self.noise_and_threshold(band)
        ds, r = np.nonzero(band[inner, range_lo:range_hi] > thr[inner, range_lo:range_hi])
        if ds.size == 0:
            return _empty()
        ds = ds + inner.start  # row in the band
        r = r + range_lo
        d = rows[ds]  # FFT-order Doppler bin
        noise_vals = noise[ds, r]
        pk = power[d, r]
        # 3x3 local maximum, Doppler cyclic, range clipped (the few candidates only)
        nb = power[(d[:, None] + _NB_D) % n_d, np.clip(r[:, None] + _NB_R, 0, n_r - 1)]  # (N, 8)
        is_max = pk >= nb.max(axis=1)
        d, r, pk, noise_vals, ds = d[is_max], r[is_max], pk[is_max], noise_vals[is_max], ds[is_max]
        nb_r = nb_d = np.zeros(d.size, dtype=np.int8)
        if neighbours:
            # the stronger range / Doppler neighbour, when above its own threshold (band rows
            # ds +- 1 exist: the band keeps the Doppler training span beyond its inner rows)
            n_b = band.shape[0]
            rm, rp = np.clip(r - 1, 0, n_r - 1), np.clip(r + 1, 0, n_r - 1)
            p_rm, p_rp = power[d, rm], power[d, rp]
            up_rm = (p_rm > thr[ds, rm]) & (r > 0)
            up_rp = (p_rp > thr[ds, rp]) & (r < n_r - 1)
            nb_r = np.where(up_rp & (~up_rm | (p_rp >= p_rm)), 1, np.where(up_rm, -1, 0)).astype(np.int8)
            dsm, dsp = (ds - 1) % n_b, (ds + 1) % n_b
            p_dm, p_dp = band[dsm, r], band[dsp, r]
            up_dm, up_dp = p_dm > thr[dsm, r], p_dp > thr[dsp, r]
            nb_d = np.where(up_dp & (~up_dm | (p_dp >= p_dm)), 1, np.where(up_dm, -1, 0)).astype(np.int8)
        if self.config.sidelobe_rejection_db > 0 and self.config.sidelobe_span > 0 and d.size > 1:
            (off_r, lev_r), (off_d, lev_d) = self._sidelobe_level
            # (range clipped at the map's edges: the edge cell again, at a level <= 1)
            row = (power[d[:, None], np.clip(r[:, None] + off_r, 0, n_r - 1)] * lev_r).max(axis=1)
            col = (power[(d[:, None] + off_d) % n_d, r[:, None]] * lev_d).max(axis=1)
            leak = np.maximum(row, col)
            if self._sidelobe_envelope_active:
                # where the window's own envelope is the limit (rect), a sidelobe is the leak
                # plus the cell's noise: sum over M channels of |l + n|^2 reaches
                # P_leak + N (1 + 4 / sqrt(M)) + 4 sqrt(2 P_leak N / M) at 4 sigma
                nz = noise_vals.astype(np.float64)
                leak = leak + nz * (1.0 + 4.0 / np.sqrt(self.m)) + 4.0 * np.sqrt(2.0 * leak * nz / self.m)
            keep = pk >= leak
            d, r, pk, noise_vals, nb_r, nb_d = d[keep], r[keep], pk[keep], noise_vals[keep], nb_r[keep], nb_d[keep]
        return Detections(
            doppler_bin=d,
            range_bin=r,
            power=pk.astype(np.float64),
            noise=noise_vals.astype(np.float64),
            range_neighbour=nb_r if neighbours else None,
            doppler_neighbour=nb_d if neighbours else None,
        )

    def false_alarm_mask(self, power: np.ndarray) -> np.ndarray:
        """Raw threshold crossings (before peak grouping), for false-alarm measurements."""
        _, thr = self.noise_and_threshold(power)
        return power > thr


#: the 8 neighbours of a cell, (Doppler, range) offsets
_NB_D, _NB_R = np.array([o for o in np.ndindex(3, 3) if o != (1, 1)]).T - 1


def _empty() -> Detections:
    z = np.zeros(0, dtype=np.int64)
    return Detections(z, z, np.zeros(0), np.zeros(0))
