"""Range-Doppler processing of one mode: windowed range FFT, then Doppler FFT (scipy.fft).

Layout: cube ``(n_virtual, n_chirps_per_tx, n_samples)`` -> spectrum
``(n_virtual, n_doppler, n_range_kept)``; Doppler bins stay in FFT order (signed: bin k and
k - n map to the same signed index, see :func:`signed_doppler_index`), range bins are not shifted
(complex sampling: bin k is range k * range_bin_m). Range bins beyond the mode's maximum range
plus the CFAR training span are dropped before the Doppler FFT (they cannot yield a point).
"""

from __future__ import annotations

import numpy as np
import scipy.fft
import scipy.signal

from radarslam.radar import ModeConfig

from .config import CfarConfig, RangeDopplerConfig


def window(name: str, n: int) -> np.ndarray:
    """(n,) float64 window (periodic/DFT-even, which keeps cell correlations cyclic)."""
    if name == "rect":
        return np.ones(n)
    return scipy.signal.get_window(name, n, fftbins=True)


def signed_doppler_index(k: np.ndarray, n: int) -> np.ndarray:
    """FFT-order Doppler bin -> signed index in [-n/2, n/2): receding targets are > 0."""
    k = np.asarray(k)
    return np.where(k >= n // 2, k - n, k)


class RangeDoppler:
    """The 2D FFT of one mode; holds only the windows and sizes.

    Args:
        mode: the radar mode.
        config: window and range settings.
        cfar: used to keep enough range bins beyond the maximum range for the CFAR training.
    """

    def __init__(self, mode: ModeConfig, config: RangeDopplerConfig, cfar: CfarConfig):
        self.mode = mode
        self.config = config
        n_max = int(np.ceil(mode.max_range_m / mode.range_bin_m)) + 1
        self.n_range_detect = min(n_max, mode.n_samples)
        self.n_range = min(n_max + cfar.guard_range + cfar.train_range + 1, mode.n_samples)
        self.min_range_bin = int(np.ceil(config.min_range_m / mode.range_bin_m))
        self.w_range = window(config.range_window, mode.n_samples)
        self.w_doppler = window(config.doppler_window, mode.n_chirps_per_tx)
        # scale so that a unit-amplitude tone gives a unit-amplitude peak: amplitudes stay
        # comparable across windows, noise power per cell is sum(w^2)/sum(w)^2 per channel
        w_r = self.w_range / self.w_range.sum()
        w_d = self.w_doppler / self.w_doppler.sum()
        # both windows act on different axes before any FFT: one separable 2D window, one pass
        self._w_2d = (w_d[:, None] * w_r[None, :]).astype(np.float32)
        # the same, each value twice: multiplies the cube's interleaved (re, im) floats directly
        # (float32 x float32 runs faster than numpy's complex64 x float32 loop, same values)
        self._w_2d_iq = np.repeat(self._w_2d, 2, axis=1)
        self.noise_power_per_cell = float((w_r**2).sum() * (w_d**2).sum())
        self.range_axis_m = mode.range_axis_m()[: self.n_range]
        # The chirp-to-chirp phase of a range bin is measured at the centre of the sampled sweep,
        # i.e. at fc + S N T_s / 2, not at fc: the Doppler scale is that of the centre frequency
        # (1.2 % in long mode, 2.4 % in short mode, otherwise a velocity bias).
        f_centre = mode.fc_hz + 0.5 * mode.slope_hz_per_s * mode.n_samples / mode.sample_rate_hz
        self.velocity_scale = mode.fc_hz / f_centre
        self.velocity_resolution_mps = mode.velocity_resolution_mps * self.velocity_scale
        self.velocity_axis_mps = mode.velocity_axis_mps() * self.velocity_scale

    def spectrum(self, cube: np.ndarray, work: np.ndarray | None = None) -> np.ndarray:
        """(n_virtual, n_doppler, n_range_kept) complex64 2D spectrum.

        ``work``: optional complex64 buffer of the cube's shape, reused across calls (no fresh
        2 MB allocation and page faults per frame); the result is then a view into it, valid
        until the next call with the same buffer.
        """
        x = np.empty(cube.shape, dtype=np.complex64) if work is None else work
        if cube.dtype == np.complex64 and cube.flags.c_contiguous:
            np.multiply(cube.view(np.float32), self._w_2d_iq, out=x.view(np.float32))
        else:
            np.multiply(cube, self._w_2d, out=x)
        x = scipy.fft.fft(x, axis=2, workers=1, overwrite_x=True)
        # in place on the kept bins: the result is a (non-contiguous) view into the range-FFT buffer
        return scipy.fft.fft(x[:, :, : self.n_range], axis=1, workers=1, overwrite_x=True)

    @staticmethod
    def power(spectrum: np.ndarray) -> np.ndarray:
        """(n_doppler, n_range_kept) linear power summed over the virtual channels (float32)."""
        if spectrum.dtype != np.complex64 or spectrum.strides[-1] != 8:
            spectrum = np.ascontiguousarray(spectrum, dtype=np.complex64)
        v = spectrum.view(np.float32)  # (m, n_d, 2 n_r): re, im interleaved, no copy
        s = np.einsum("mdk,mdk->dk", v, v)  # float32 products and sums: 1e-7 relative, ample here
        return s[:, 0::2] + s[:, 1::2]

    def refine(self, power: np.ndarray, d: np.ndarray, r: np.ndarray, skip_range: np.ndarray | None = None):
        """Sub-bin offsets (doppler, range) of peaks at integer cells (d, r) of ``power``.

        The Doppler profile is the power summed over the 3 range bins around the peak (range
        migration over a burst moves energy between range bins, which would distort a single
        bin's Doppler profile), the range profile the power summed over the 3 Doppler bins.
        Hann windows use the exact 3-bin magnitude interpolator of the Hann kernel, the
        rectangular window the exact 2-bin ratio of the Dirichlet kernel, other windows a
        Gaussian fit (parabola on log power). Doppler wraps. Where a range
        neighbour is itself a detected peak (``skip_range``) the range offset stays 0.
        """
        n_d, n_r = power.shape
        if not self.config.refine or d.size == 0:
            return np.zeros(d.size), np.zeros(d.size)
        dm, dp = (d - 1) % n_d, (d + 1) % n_d
        rm, rp = np.clip(r - 1, 0, n_r - 1), np.clip(r + 1, 0, n_r - 1)
        pw = power
        f8 = np.float64
        dop = [pw[dd, rm].astype(f8) + pw[dd, r] + pw[dd, rp] for dd in (dm, d, dp)]
        rng = [pw[dm, rr].astype(f8) + pw[d, rr] + pw[dp, rr] for rr in (rm, r, rp)]
        off_d = peak_offset(*dop, self.config.doppler_window)
        off_r = peak_offset(*rng, self.config.range_window)
        off_r[(r == 0) | (r == n_r - 1)] = 0.0
        if skip_range is not None:
            off_r[skip_range] = 0.0
        return off_d, off_r


def peak_offset(pm: np.ndarray, p0: np.ndarray, pp: np.ndarray, window_name: str) -> np.ndarray:
    """Sub-bin offset (bins, in [-0.5, 0.5]) of a spectral peak from its power and its two
    neighbours' powers, exact for the window's kernel."""
    if window_name == "hann":
        am, a0, ap = np.sqrt(pm), np.sqrt(p0), np.sqrt(pp)
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(a0 > 0, 2.0 * (ap - am) / (am + 2.0 * a0 + ap), 0.0)
        return np.clip(off, -0.5, 0.5)
    if window_name == "rect":
        # the Dirichlet kernel's magnitudes sin(pi phi) / (pi |k - phi|) give phi exactly from
        # the peak and its larger neighbour (a log-parabola pulls it towards the bin centre)
        am, a0, ap = (np.sqrt(np.maximum(p, 0.0)) for p in (pm, p0, pp))
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(ap >= am, ap / (a0 + ap), -am / (a0 + am))
        return np.clip(np.nan_to_num(off), -0.5, 0.5)
    tiny = np.finfo(np.float64).tiny
    return _vertex(np.log(np.maximum(pm, tiny)), np.log(np.maximum(p0, tiny)), np.log(np.maximum(pp, tiny)))


def _vertex(ym: np.ndarray, y0: np.ndarray, yp: np.ndarray) -> np.ndarray:
    den = ym - 2.0 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (ym - yp) / den, 0.0)
    return np.clip(off, -0.5, 0.5)
