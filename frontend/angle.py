"""Azimuth estimation on one range-Doppler cell (the paper's Eqs. 2-3), batched over detections.

Per detection k the snapshot x_k (n_virtual,) is the same 2D-FFT cell of every virtual channel,
R_k = x_k x_k^H / N_v. Steps, all as matrix products over the K detections:

1. coarse Bartlett on the real array over +-90 deg: picks the sector, and drops detections whose
   energy comes from outside the FOV (otherwise a target at 30 deg leaks through the long mode's
   interpolation into about -14 deg);
2. fine spectrum on the interpolated uniform array over that sector: Bartlett a^H R a (default),
   Capon 1 / a^H R^-1 a or MUSIC 1 / |E_n^H a|^2, the last two on the forward-backward spatially
   smoothed covariance of the uniform array; up to ``max_targets_per_cell`` peaks per cell;
3. sub-grid refinement (parabola on the log spectrum), and for a single peak a local maximisation
   of the exact real-array Bartlett spectrum (removes the interpolation bias);
4. deflation (CLEAN) for cells that still hold one target: when the residual x - a(theta_1) s_1
   carries more energy than the cell's noise allows (chi-square test with the CFAR noise
   estimate), the strongest direction of the residual is a second target, and both angles are
   refined jointly. This finds the mirror pairs a corridor produces (the left and right walls
   at +-theta share range and Doppler) even when they fall into different sectors;
5. joint refinement of every two-target cell (from the spectrum or the deflation): the ML
   criterion, the energy of x projected on [a(theta_1), a(theta_2)], maximised by alternating
   projection then Newton steps (each peak of a two-target spectrum is biased by the other).

Angles are radians, > 0 on the left (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
import scipy.special

from radarslam.radar import ModeConfig, steering_vector

from .config import AngleConfig
from .interpolation import ArrayInterpolator

#: energy a searched pair must explain beyond the current model, in noise powers
PAIR_GAIN_NOISE_POWERS = 20.0
#: a second target within ``second_peak_db`` leaves at least this share of a cell's energy in
#: the one-source residual (>= ~15 % when 0.7 null widths apart); less is lobe smear
PAIR_RESIDUAL_SHARE = 0.08
#: a second source is looked for at least this many null-to-null half widths from the first
PAIR_MIN_SEPARATION_LOBES = 0.7
#: steering-vector coupling |a1^H a2| / M above which a pair gets the joint Newton polish
PAIR_POLISH_COUPLING = 0.2


class _PairGrid(NamedTuple):
    """Source pairs (i, j) of an angle grid for the two-source ML criterion (:meth:`AngleEstimator._pairs_of`)."""

    steering_conj: np.ndarray  # (M, n) conjugate steering vectors of the grid
    angles: np.ndarray  # (n,) rad
    I: np.ndarray  # (P,) first angle of each pair
    J: np.ndarray  # (P,) second angle, J > I
    two_re: np.ndarray  # (P,) 2 Re(a_i^H a_j)
    two_im: np.ndarray  # (P,) 2 Im(a_i^H a_j)
    inv_det: np.ndarray  # (P,) 1 / (M^2 - |a_i^H a_j|^2)
    both_in: np.ndarray  # (P,) both angles inside the FOV


@dataclass(frozen=True)
class AngleEstimates:
    """One row per target found. Shapes (T,)."""

    detection: np.ndarray  # index into the detections of the mode
    azimuth_rad: np.ndarray
    relative_db: np.ndarray  # spectrum peak relative to the cell's strongest peak (<= 0)


def _steer_rows(positions_m: np.ndarray, azimuth_rad: np.ndarray, wavelength_m: float) -> np.ndarray:
    """(..., n_elements) conj-free response for an array of angles of any shape."""
    ph = 2.0 * np.pi * np.sin(azimuth_rad)[..., None] * positions_m / wavelength_m
    return np.exp(1j * ph)


def _log_vertex(ym, y0, yp):
    den = ym - 2.0 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (ym - yp) / den, 0.0)
    return np.minimum(np.maximum(off, -0.5), 0.5)


def _fit_pair(x: np.ndarray, a1: np.ndarray, a2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares amplitudes (K, 2) of x (K, M) on the steering rows a1, a2 (K, M) with
    unit-modulus entries (a2 may be a zero row: no second source), ridge 1e-9, and the residual
    energy (K,). The 2 x 2 normal equations in closed form (batched LAPACK solves of 2 x 2
    systems cost more than the algebra)."""
    d0 = a1.shape[1] + 1e-9
    c1 = np.einsum("km,km->k", a1.conj(), x)
    c2 = np.einsum("km,km->k", a2.conj(), x)
    g = np.einsum("km,km->k", a1.conj(), a2)
    det = d0 * d0 - (g.real**2 + g.imag**2)
    s1 = (d0 * c1 - g * c2) / det
    s2 = (d0 * c2 - g.conj() * c1) / det
    res = x - a1 * s1[:, None] - a2 * s2[:, None]
    return np.stack([s1, s2], axis=1), (res.real**2 + res.imag**2).sum(axis=1)


def _pair_rows(cells: np.ndarray, t1: np.ndarray, t2: np.ndarray, rel2_db: np.ndarray):
    """(det, az, rel) rows of accepted source pairs, strongest first: ``rel2_db`` (K,) is the
    second source's power relative to the first's."""
    strong_first = rel2_db <= 0.0
    return (
        np.concatenate([cells, cells]),
        np.concatenate([np.where(strong_first, t1, t2), np.where(strong_first, t2, t1)]),
        np.concatenate([np.zeros(cells.size), -np.abs(rel2_db)]),
    )


class AngleEstimator:
    """Angle estimation of one mode (holds the cached steering and sector matrices)."""

    def __init__(self, mode: ModeConfig, config: AngleConfig, interpolator: ArrayInterpolator):
        self.mode = mode
        self.config = config
        self.interp = interpolator
        lam = mode.wavelength_m
        self.positions = np.asarray(mode.virtual_positions_m)
        self._kd = 2.0 * np.pi * self.positions / lam
        self._max_newton_step = float(np.sin(np.radians(config.grid_step_deg)))
        # refine_real's moments of the phase slope (M, 3), joint_refine's Newton constants
        self._moments = np.column_stack([np.ones_like(self._kd), self._kd, self._kd**2]).astype(complex)
        self._newton = self._newton_pair_constants()
        # a single-target cell's residual energy: 2 |r|^2 / sigma^2 ~ chi2(2 (M - 1))
        self._deflate_chi2 = float(scipy.special.gammainccinv(self.positions.size - 1, 1e-3))
        # a two-source cell's residual energy: chi2(2 (M - 2))
        self._pair_chi2 = float(scipy.special.gammainccinv(max(self.positions.size - 2, 1), 1e-3))
        # the null-to-null half width of the aperture: nearer than that is the same lobe
        self._sep_rad = float(np.arcsin(min(1.0, mode.wavelength_m / (self.positions.max() - self.positions.min()))))
        self._outside_peak_share = 1.0  # out-of-FOV pair check: the coarse peak lies beyond the FOV
        self.fov_rad = np.radians(mode.fov_deg)
        self.fov_limit_rad = np.radians(mode.fov_deg + config.fov_margin_deg)
        self.coarse_grid = np.radians(np.arange(-90.0, 90.0 + 1e-9, config.coarse_step_deg))
        self._coarse_B = steering_vector(self.positions, self.coarse_grid, lam).conj()  # (M, Gc)
        self._coarse_in_fov = np.abs(self.coarse_grid) <= self.fov_limit_rad
        half = interpolator.config.sector_width_deg / 2.0 + interpolator.config.sector_margin_deg
        self._grids, self._fine_B, self._A_u = [], [], []
        n_u = interpolator.n_uniform
        L = max(2, int(round(config.smoothing_fraction * n_u)))
        self.subarray = L
        for s in interpolator.sectors:
            c = np.degrees(s.centre_rad)
            grid = np.radians(np.arange(c - half, c + half + 1e-9, config.grid_step_deg))
            A_u = steering_vector(interpolator.uniform_positions_m, grid, lam)  # (n_u, G)
            self._grids.append(grid)
            self._fine_B.append((A_u.conj().T @ s.T).T / n_u)  # (M, G): Bartlett through T
            self._A_u.append(steering_vector(interpolator.uniform_positions_m[:L], grid, lam))  # (L, G)
        # all sectors have the same grid length: stacked, the Bartlett path needs no sector loop
        self._grids_all = np.stack(self._grids)  # (S, G)
        self._fine_B_all = np.stack(self._fine_B)  # (S, M, G)

    # ---- spectra ------------------------------------------------------------------------
    def coarse_spectrum(self, x: np.ndarray) -> np.ndarray:
        """(K, Gc) real-array Bartlett spectrum over +-90 deg at ``coarse_step_deg``."""
        b = x @ self._coarse_B  # (BLAS: several times faster than einsum on complex operands)
        return (b.real**2 + b.imag**2) / self.positions.size**2

    def fine_spectrum(self, x: np.ndarray, sector: int) -> np.ndarray:
        """(K, G) spectrum of the configured method on the sector's interpolated array."""
        method = self.config.method
        if method == "bartlett":
            return np.abs(x @ self._fine_B[sector]) ** 2
        y = x @ self.interp.sectors[sector].T.T  # (K, n_u)
        R = self._smoothed_covariance(y)  # (K, L, L)
        A = self._A_u[sector]  # (L, G)
        L = R.shape[-1]
        if method == "capon":
            tr = np.trace(R, axis1=1, axis2=2).real / L
            Rl = R + (self.config.capon_loading * tr)[:, None, None] * np.eye(L)
            Ri = np.linalg.inv(Rl)
            den = np.einsum("lg,klm,mg->kg", A.conj(), Ri, A).real
            return 1.0 / np.maximum(den, 1e-300)
        # MUSIC: the signal subspace counts eigenvalues within 20 dB of the largest
        w, V = np.linalg.eigh(R)  # ascending
        n_sig = np.clip((w > w[:, -1:] * 1e-2).sum(axis=1), 1, min(self.config.max_targets_per_cell, L - 1))
        proj = np.abs(np.einsum("klj,lg->kjg", V.conj(), A)) ** 2  # (K, L, G)
        noise_mask = np.arange(L)[None, :] < (L - n_sig)[:, None]  # (K, L)
        den = (proj * noise_mask[:, :, None]).sum(axis=1)
        return 1.0 / np.maximum(den, 1e-300)

    def _smoothed_covariance(self, y: np.ndarray) -> np.ndarray:
        """Forward-backward spatially smoothed covariance (K, L, L) of uniform-array snapshots."""
        n_u = y.shape[1]
        L = self.subarray
        subs = np.stack([y[:, i : i + L] for i in range(n_u - L + 1)], axis=1)  # (K, S, L)
        R = np.einsum("ksl,ksm->klm", subs, subs.conj()) / subs.shape[1]
        J = np.eye(L)[::-1]
        return 0.5 * (R + J @ R.conj() @ J)

    # ---- estimation ---------------------------------------------------------------------
    def estimate(
        self, x: np.ndarray, snr_db: np.ndarray | None = None, noise_power: np.ndarray | None = None
    ) -> AngleEstimates:
        """Targets of K snapshots ``x`` (K, n_virtual); detections outside the FOV are dropped.

        Args:
            snr_db: (K,) cells below ``second_target_min_snr_db`` yield one target at most.
            noise_power: (K,) noise power per channel of each cell (enables deflation).
        """
        cfg = self.config
        K = x.shape[0]
        if K == 0:
            return AngleEstimates(np.zeros(0, int), np.zeros(0), np.zeros(0))
        pc = self.coarse_spectrum(x)
        pmax = pc.max(axis=1)
        local = np.zeros_like(pc, dtype=bool)
        local[:, 1:-1] = (pc[:, 1:-1] >= pc[:, :-2]) & (pc[:, 1:-1] >= pc[:, 2:])
        cand = np.where(local & self._coarse_in_fov[None, :], pc, -1.0)
        g = cand.argmax(axis=1)
        # energy from inside the FOV must be comparable with the strongest direction
        ok = cand[np.arange(K), g] >= pmax * 10.0 ** (-3.0 / 10.0)
        # the pair search (and, without it, the residual-spectrum deflation) needs noise powers
        pair_search = noise_power is not None and cfg.pair_search and cfg.max_targets_per_cell == 2
        rescued = None
        if pair_search and not ok.all():
            rescued = self._pairs_of_weak_cells(x, ~ok, noise_power, snr_db, pc)
        sector = self.interp.sector_index(self.coarse_grid[g])
        idx = np.nonzero(ok)[0]
        if idx.size == 0:
            if rescued is not None and rescued[0].size:
                return AngleEstimates(*rescued)
            return AngleEstimates(np.zeros(0, int), np.zeros(0), np.zeros(0))
        sec = sector[idx]
        grids = self._grids_all[sec]  # (K', G)
        if cfg.method == "bartlett":
            p = np.abs(np.einsum("km,kmg->kg", x[idx], self._fine_B_all[sec])) ** 2
        else:
            p = np.empty(grids.shape)
            for s in np.unique(sec):
                p[sec == s] = self.fine_spectrum(x[idx[sec == s]], int(s))
        d_i, az, rel = self._peaks(p, grids)
        if snr_db is not None and cfg.max_targets_per_cell > 1:
            keep = (snr_db[idx[d_i]] >= cfg.second_target_min_snr_db) | (rel >= 0.0)  # rel == 0: strongest
            d_i, az, rel = d_i[keep], az[keep], rel[keep]
        det = idx[d_i]
        if cfg.refine_on_real_array and det.size:
            single = np.bincount(det, minlength=K)[det] == 1
            if single.any():
                az[single] = self.refine_real(x[det[single]], az[single], iterations=2)
        if cfg.refine_on_real_array and cfg.max_targets_per_cell == 2 and det.size:
            # cells with two spectrum peaks: each peak is biased by the other's lobe
            counts = np.bincount(det, minlength=K)
            pairs = np.nonzero(counts == 2)[0]
            if pairs.size:
                first = np.searchsorted(det, pairs)  # det is grouped: rows come out of _peaks in order
                t1, t2 = self.joint_refine(x[pairs], az[first], az[first + 1], search=False)
                az[first], az[first + 1] = t1, t2
        if noise_power is not None and cfg.max_targets_per_cell > 1 and det.size and not pair_search:
            # (the pair search below covers these cells with a global two-source fit)
            single = np.bincount(det, minlength=K)[det] == 1
            if snr_db is not None:
                single &= snr_db[det] >= cfg.second_target_min_snr_db
            if single.any():
                d2, a1, a2, r2 = self._deflate(x[det[single]], az[single], noise_power[det[single]])
                rows = np.nonzero(single)[0][d2]
                az[rows] = a1
                det = np.concatenate([det, det[rows]])
                az = np.concatenate([az, a2])
                rel = np.concatenate([rel, r2])
        if pair_search and det.size:
            det, az, rel = self._pair_search(x, det, az, rel, noise_power, snr_db)
        if noise_power is not None and cfg.outside_fov_pairs and det.size:
            # first row of each cell (rows are grouped by cell): its strongest in-FOV source
            cells, first = np.unique(det, return_index=True)
            new_az = self._outside_fov_pairs(x[cells], az[first], noise_power[cells], pc[cells])
            changed = ~(new_az == az[first])
            if changed.any():
                hit = np.isin(det, cells[changed])
                az[hit] = np.nan  # the cell's other rows were sources of the in-FOV fit
                az[first[changed]] = new_az[changed]
        if rescued is not None and rescued[0].size:
            det, az, rel = (np.concatenate([a, b]) for a, b in zip((det, az, rel), rescued))
        keep = np.abs(az) <= self.fov_rad  # NaN (a cell explained by sources outside the FOV) drops
        order = np.lexsort((-rel[keep], det[keep]))
        return AngleEstimates(det[keep][order], az[keep][order], rel[keep][order])

    def _peaks(self, p: np.ndarray, grid: np.ndarray):
        """Up to max_targets peaks of each row of p (K, G) on grids (K, G): rows, az, rel_db."""
        cfg = self.config
        K, G = p.shape
        lp = np.log(np.maximum(p, 1e-300))
        peak = np.zeros((K, G), dtype=bool)
        peak[:, 1:-1] = (p[:, 1:-1] > p[:, :-2]) & (p[:, 1:-1] >= p[:, 2:])
        peak &= np.abs(grid) <= self.fov_limit_rad
        pm = np.where(peak, p, 0.0).max(axis=1, keepdims=True)
        peak &= p >= pm * 10.0 ** (-cfg.second_peak_db / 10.0)
        score = np.where(peak, p, -np.inf)
        top = np.argsort(-score, axis=1)[:, : cfg.max_targets_per_cell]
        rows = np.repeat(np.arange(K), top.shape[1])
        cols = top.ravel()
        valid = np.isfinite(score[rows, cols])
        rows, cols = rows[valid], cols[valid]
        off = _log_vertex(lp[rows, cols - 1], lp[rows, cols], lp[rows, cols + 1])
        step = grid[0, 1] - grid[0, 0]
        az = grid[rows, cols] + off * step
        rel = 10.0 * np.log10(p[rows, cols] / pm[rows, 0])
        return rows, az, rel

    def _deflate(self, x: np.ndarray, az1: np.ndarray, noise_power: np.ndarray):
        """Second targets of single-target cells. Returns (rows, az1', az2, rel_db)."""
        lam = self.mode.wavelength_m
        M = self.positions.size
        a1 = _steer_rows(self.positions, az1, lam)  # (K, M)
        s1 = np.einsum("km,km->k", a1.conj(), x) / M
        r = x - a1 * s1[:, None]
        e_r = np.einsum("km,km->k", r.conj(), r).real
        limit = noise_power * self._deflate_chi2
        # a second target within second_peak_db leaves a sizeable share of the energy in the
        # residual (>= ~15 % when 0.7 null widths apart); smaller residuals are lobe smear
        e_x = np.einsum("km,km->k", x.conj(), x).real
        cand = np.nonzero((e_r > limit) & (e_r > PAIR_RESIDUAL_SHARE * e_x))[0]
        if cand.size == 0:
            return np.zeros(0, int), np.zeros(0), np.zeros(0), np.zeros(0)
        pc = np.abs(r[cand] @ self._coarse_B) ** 2  # residual's coarse spectrum
        sep = self._sep_rad
        g = self.coarse_grid[None, :]
        ok = (np.abs(g) <= self.fov_rad) & (
            np.abs(np.sin(g) - np.sin(az1[cand, None])) >= np.sin(sep) * PAIR_MIN_SEPARATION_LOBES
        )
        j = np.where(ok, pc, -1.0).argmax(axis=1)
        valid = ok[np.arange(cand.size), j]
        cand, j = cand[valid], j[valid]
        th1, th2 = az1[cand].copy(), self.coarse_grid[j].copy()
        xc = x[cand]
        # cheap alternating round first; the Newton polish only for the cells that pass
        th1, th2 = self.joint_refine(xc, th1, th2, search=True, iterations=0)
        accept, rel, _, _ = self._two_source_test(xc, th1, th2, noise_power[cand], e_r[cand], sep)
        cand, xc, th1, th2, rel = cand[accept], xc[accept], th1[accept], th2[accept], rel[accept]
        # Newton polish where the two steering vectors are correlated enough to bias each other
        # (|a1^H a2| / M > PAIR_POLISH_COUPLING; the short mode's sparse array stays correlated
        # far apart)
        coupled = self._coupling(th1, th2) > PAIR_POLISH_COUPLING
        if coupled.any():
            c = np.nonzero(coupled)[0]
            t1, t2 = self.joint_refine(xc[c], th1[c], th2[c], search=False, rounds=0)
            th1[c], th2[c] = t1, t2
            accept, rel_c, _, _ = self._two_source_test(xc[c], t1, t2, noise_power[cand[c]], e_r[cand[c]], sep)
            rel[c] = rel_c
            keep = np.ones(cand.size, dtype=bool)
            keep[c[~accept]] = False
            cand, th1, th2, rel = cand[keep], th1[keep], th2[keep], rel[keep]
        return cand, th1, th2, np.minimum(rel, 0.0)  # rel: to the cell's strongest peak

    def _pair_search(self, x, det, az, rel, noise_power, snr_db):
        """Cells whose current targets (one, or the pair from two spectrum peaks) leave more
        residual energy than noise allows, searched for the best pair of sources inside the FOV
        (a grid search of the ML criterion, then joint refinement). The search's pair replaces
        the cell's targets when it leaves at most half the residual and passes the two-source
        test. Why: two sources in one cell (a corridor's two walls at the same range and
        Doppler) can sum on the short mode's 4 elements to a single peak between them, or to
        two peaks far from both; refinement from those peaks stays in the wrong optimum.
        Returns (det, az, rel) grouped by cell, strongest first."""
        lam = self.mode.wavelength_m
        cells, first, counts = np.unique(det, return_index=True, return_counts=True)
        ok = counts <= 2
        if snr_db is not None:
            ok &= snr_db[cells] >= self.config.second_target_min_snr_db
        cells, first, counts = cells[ok], first[ok], counts[ok]
        if cells.size == 0:
            return det, az, rel
        xc = x[cells]
        e_x = np.einsum("km,km->k", xc.conj(), xc).real
        th_a = az[first]
        th_b = np.where(counts == 2, az[np.minimum(first + 1, az.size - 1)], az[first])
        # current model's residual: one source, or the two sources of a two-peak cell
        a_b = _steer_rows(self.positions, th_b, lam)
        a_b[counts == 1] = 0.0  # no second source: amplitude 0, the first one unbiased
        _, e_cur = _fit_pair(xc, _steer_rows(self.positions, th_a, lam), a_b)
        chi2 = np.where(counts == 1, self._deflate_chi2, self._pair_chi2)
        cand = np.nonzero((e_cur > noise_power[cells] * chi2) & (e_cur > 0.04 * e_x))[0]
        if cand.size == 0:
            return det, az, rel
        grid = self._search_pair_grid
        angles, I, J = grid.angles, grid.I, grid.J
        f = self._pair_energy(xc[cand], grid)
        best = f.argmax(axis=1)
        # refinement only moves a grid pair by a fraction of a beam: a grid pair that is not
        # already close to the acceptance below will not pass it (most cells stop here)
        e_grid = e_x[cand] - f[np.arange(cand.size), best]
        promising = (e_grid < 0.75 * e_cur[cand]) & (
            e_cur[cand] - e_grid >= 0.5 * PAIR_GAIN_NOISE_POWERS * noise_power[cells[cand]]
        )
        if not promising.any():
            return det, az, rel
        cand, best = cand[promising], best[promising]
        t1, t2 = self.joint_refine(xc[cand], angles[I[best]], angles[J[best]], search=False, rounds=0)
        accept, r2, amp2, e_new = self._two_source_test(
            xc[cand],
            t1,
            t2,
            noise_power[cells[cand]],
            2.0 * e_cur[cand],
            self._sep_rad,
            max_rel_db=self.config.pair_search_max_rel_db,
        )
        # the pair must also beat the current model by half its residual and by far more than
        # the two extra sources' worth of noise (4 elements: a pair fits almost any snapshot)
        accept &= (e_new < 0.5 * e_cur[cand]) & (
            e_cur[cand] - e_new >= PAIR_GAIN_NOISE_POWERS * noise_power[cells[cand]]
        )
        # both sources significant on their own (a noise cell's second source is weak)
        accept &= np.abs(amp2).min(axis=1) ** 2 >= noise_power[cells[cand]] * 10.0 ** (
            self.config.second_target_min_snr_db / 10.0
        )
        if not accept.any():
            return det, az, rel
        c = cand[accept]
        t1, t2, r2 = t1[accept], t2[accept], r2[accept]
        new = _pair_rows(cells[c], t1, t2, r2)
        drop = np.isin(det, cells[c])
        det, az, rel = (np.concatenate([a[~drop], b]) for a, b in zip((det, az, rel), new))
        order = np.lexsort((-rel, det))
        return det[order], az[order], rel[order]

    def _pairs_of_weak_cells(self, x, weak, noise_power, snr_db, coarse):
        """Cells whose coarse spectrum peaks outside the FOV (otherwise dropped): two sources
        inside the FOV can sum on a sparse array (the short mode's {0, 1, 4, 6} at +-20 deg) to
        a pattern that peaks beyond it. Such a cell yields the best pair of the full pair grid
        when both of its sources lie in the FOV, pass the two-source test and explain the cell
        down to the noise. ``coarse``: the cells' coarse spectrum (K, Gc). Returns (det, az,
        rel) of the accepted pairs."""
        M = self.positions.size
        cand = np.nonzero(weak)[0]
        if snr_db is not None:
            cand = cand[snr_db[cand] >= self.config.second_target_min_snr_db]
        empty = (np.zeros(0, int), np.zeros(0), np.zeros(0))
        if cand.size == 0:
            return empty
        xc = x[cand]
        e_x = np.einsum("km,km->k", xc.conj(), xc).real
        grid = self._pair_grid
        I, J, both_in = grid.I, grid.J, grid.both_in
        f = self._pair_energy(xc, grid)
        best = f.argmax(axis=1)
        sel = both_in[best]
        if not sel.any():
            return empty
        cand, xc, e_x, best = cand[sel], xc[sel], e_x[sel], best[sel]
        # the best single source anywhere: |a^H x|^2 / M = M x the coarse spectrum's maximum
        e_one = e_x - M * coarse[cand].max(axis=1)
        t1, t2 = self.joint_refine(xc, grid.angles[I[best]], grid.angles[J[best]], search=False, rounds=0)
        accept, r2, amp2, e_new = self._two_source_test(
            xc, t1, t2, noise_power[cand], 2.0 * e_x, self._sep_rad, max_rel_db=self.config.pair_search_max_rel_db
        )
        accept &= e_new <= noise_power[cand] * self._pair_chi2
        # ... and far better than the best single source anywhere (one source beyond the FOV)
        accept &= e_one - e_new >= PAIR_GAIN_NOISE_POWERS * noise_power[cand]
        accept &= np.abs(amp2).min(axis=1) ** 2 >= noise_power[cand] * 10.0 ** (
            self.config.second_target_min_snr_db / 10.0
        )
        if not accept.any():
            return empty
        c, t1, t2, r2 = cand[accept], t1[accept], t2[accept], r2[accept]
        return _pair_rows(c, t1, t2, r2)

    def _outside_fov_pairs(
        self, x: np.ndarray, az1: np.ndarray, noise_power: np.ndarray, coarse: np.ndarray
    ) -> np.ndarray:
        """(K,) azimuth of each cell's one target after the out-of-FOV pair check (NaN: none).

        A pair of sources beyond the FOV (the corridor's two walls at +-25 deg in long mode, at
        +-60..70 deg in short mode: same range, same Doppler) sums on the array to a pattern whose
        single-source fit lands well inside the FOV (+-7 deg for +-25 deg), a point with the
        wrong azimuth whose Doppler reads the ego speed low (or two, when the deflation accepts
        an in-FOV pair). Such a cell is not explained by one source at ``az1`` (residual energy
        above the noise, as for the deflation), and the best two-source
        fit over +-90 deg (a grid search of the ML criterion, then joint refinement) puts a
        source outside the FOV and leaves less than half the residual of the best pair inside
        it. Then the in-FOV source of that pair, when it carries M |s|^2 >= 4 noise powers,
        replaces the single-source azimuth; otherwise the cell yields no point. Only cells whose
        coarse spectrum ``coarse`` (K, Gc) has its maximum beyond the FOV are searched.
        """
        lam = self.mode.wavelength_m
        M = self.positions.size
        out = az1.copy()
        a1 = _steer_rows(self.positions, az1, lam)
        s1 = np.einsum("km,km->k", a1.conj(), x) / M
        r = x - a1 * s1[:, None]
        e_r = np.einsum("km,km->k", r.conj(), r).real
        e_x = np.einsum("km,km->k", x.conj(), x).real
        outside_peak = np.where(~self._coarse_in_fov[None, :], coarse, 0.0).max(axis=1)
        cand = np.nonzero(
            (outside_peak >= self._outside_peak_share * coarse.max(axis=1))
            & (e_r > noise_power * self._deflate_chi2)
            & (e_r > PAIR_RESIDUAL_SHARE * e_x)
        )[0]
        if cand.size == 0:
            return out
        grid = self._pair_grid
        I, J, both_in = grid.I, grid.J, grid.both_in
        f = self._pair_energy(x[cand], grid)
        i_all = f.argmax(axis=1)
        i_in = np.where(both_in[None, :], f, -np.inf).argmax(axis=1)
        rows = np.arange(cand.size)
        e_all = e_x[cand] - f[rows, i_all]
        e_in = e_x[cand] - f[rows, i_in]
        outside = ~both_in[i_all] & (e_all < 0.5 * e_in) & (e_all < 0.5 * e_r[cand])
        if not outside.any():
            return out
        c = cand[outside]
        gi, gj = I[i_all[outside]], J[i_all[outside]]
        th1, th2 = grid.angles[gi], grid.angles[gj]
        t1, t2 = self.joint_refine(x[c], th1, th2, search=False, rounds=0)
        amp, _ = self._two_source_fit(x[c], t1, t2)
        strong = M * np.abs(amp) ** 2 >= 4.0 * noise_power[c, None]  # (C', 2)
        inside = np.column_stack([np.abs(t1) <= self.fov_rad, np.abs(t2) <= self.fov_rad]) & strong
        pick = np.where(inside[:, 0] & (~inside[:, 1] | (np.abs(amp[:, 0]) >= np.abs(amp[:, 1]))), t1, t2)
        out[c] = np.where(inside.any(axis=1), pick, np.nan)
        return out

    def _pairs_of(self, angles_rad: np.ndarray) -> "_PairGrid":
        """A two-source grid on ``angles_rad`` (n,): the resolvable pairs i < j
        (|a_i^H a_j| / M < 0.9), arranged for :meth:`_pair_energy`."""
        M = self.positions.size
        G = steering_vector(self.positions, angles_rad, self.mode.wavelength_m)
        g12 = G.conj().T @ G
        I, J = np.triu_indices(angles_rad.size, k=1)
        ok = np.abs(g12[I, J]) / M < 0.9
        I, J = I[ok], J[ok]
        g = g12[I, J]
        in_fov = np.abs(angles_rad) <= self.fov_rad + 1e-9
        return _PairGrid(
            np.ascontiguousarray(G.conj()),
            angles_rad,
            I,
            J,
            2.0 * g.real,
            2.0 * g.imag,
            1.0 / (M * M - np.abs(g) ** 2),
            in_fov[I] & in_fov[J],
        )

    def _pair_energy(self, x: np.ndarray, grid: "_PairGrid") -> np.ndarray:
        """(C, P) projection energy of cells x (C, M) on [a_i, a_j] for every pair of ``grid``
        (:meth:`_pairs_of`), amplitudes eliminated: the ML criterion."""
        I, J = grid.I, grid.J
        b = x @ grid.steering_conj  # (C, n): a_g^H x
        ab = self.positions.size * (b.real**2 + b.imag**2)
        t = np.conjugate(b[:, I])
        t *= b[:, J]
        f = ab[:, I]
        f += ab[:, J]
        f -= t.real * grid.two_re
        f += t.imag * grid.two_im
        f *= grid.inv_det
        return f

    @property
    def phase_slopes(self) -> np.ndarray:
        """(M,) ``2 pi d_m / lambda`` of the real array's elements (rad per unit sin theta)."""
        return self._kd

    @cached_property
    def _pair_grid(self) -> tuple:
        """The out-of-FOV checks' pair grid over +-90 deg (cached): 2 deg inside the FOV, 3 deg
        beyond (a start for the joint refinement; the beams are >= 8 deg wide)."""
        fov = self.mode.fov_deg
        inner = np.arange(-fov, fov + 1e-9, 2.0)
        outer = np.arange(fov + 3.0, 90.0 + 1e-9, 3.0)
        return self._pairs_of(np.radians(np.concatenate([-outer[::-1], inner, outer])))

    @cached_property
    def _search_pair_grid(self) -> tuple:
        """The pair search's grid inside the FOV (cached): a tenth of the beam width per step, at
        least 2 deg (coarser grids let mirror pairs at +-30 deg in the short mode converge to the
        wrong pair); the joint refinement's Newton steps finish from there."""
        step = max(2.0, np.degrees(self._sep_rad) / 10.0)
        n = int(np.floor(2 * self.mode.fov_deg / step)) + 1
        return self._pairs_of(np.radians(np.linspace(-self.mode.fov_deg, self.mode.fov_deg, n)))

    def _coupling(self, th1: np.ndarray, th2: np.ndarray) -> np.ndarray:
        """(K,) |a(theta_1)^H a(theta_2)| / M of the real array."""
        lam = self.mode.wavelength_m
        a1 = _steer_rows(self.positions, th1, lam)
        a2 = _steer_rows(self.positions, th2, lam)
        return np.abs(np.einsum("km,km->k", a1.conj(), a2)) / self.positions.size

    def _two_source_test(self, xc, th1, th2, noise_power, e_r, sep, max_rel_db: float | None = None):
        """(accept, rel_db, amplitudes (K, 2), residual energy (K,)): the second source is not
        much weaker (``max_rel_db``, default ``second_peak_db``), clearly above noise, explains
        the single-target residual, and both lie in the FOV, apart."""
        M = self.positions.size
        amp, e2 = self._two_source_fit(xc, th1, th2)
        p1, p2 = np.abs(amp[:, 0]) ** 2, np.abs(amp[:, 1]) ** 2
        rel = 10.0 * np.log10(np.maximum(p2, 1e-300) / np.maximum(p1, 1e-300))
        accept = (
            (np.abs(rel) <= (self.config.second_peak_db if max_rel_db is None else max_rel_db))
            & (M * p2 >= 4.0 * noise_power)
            & (e2 < 0.5 * e_r)
            & (np.abs(th1) <= self.fov_rad)
            & (np.abs(th2) <= self.fov_rad)
            & (np.abs(np.sin(th1) - np.sin(th2)) >= np.sin(sep) * 0.5)
        )
        return accept, rel, amp, e2

    def _two_source_fit(self, xc: np.ndarray, th1: np.ndarray, th2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Least-squares amplitudes (K, 2) of sources at th1, th2 (K,) in cells xc (K, M), and
        the residual energy (K,)."""
        lam = self.mode.wavelength_m
        return _fit_pair(xc, _steer_rows(self.positions, th1, lam), _steer_rows(self.positions, th2, lam))

    def joint_refine(
        self,
        x: np.ndarray,
        th1: np.ndarray,
        th2: np.ndarray,
        search: bool,
        iterations: int = 4,
        rounds: int | None = None,
    ):
        """Two-source angles of cells x (K, M): maximise the energy of x projected on
        [a(u1), a(u2)] (the ML criterion, amplitudes eliminated), u = sin(theta).

        Alternating-projection rounds start it (each angle refined on x minus the other's fit;
        with ``search`` from a coarse grid search over the FOV: a two-source cell can put the
        single-target peak between the sources). Then Newton steps on (u1, u2) with derivatives from a 3x3
        finite-difference stencil, bounded like :meth:`refine_real`.
        """
        lam = self.mode.wavelength_m
        M = self.positions.size
        th1, th2 = th1.copy(), th2.copy()
        in_fov = np.abs(self.coarse_grid) <= self.fov_rad
        n_rounds = (1 if search else 2) if rounds is None else rounds
        for _ in range(n_rounds):  # alternating projection gets near the optimum
            for which in (0, 1):
                a_o = _steer_rows(self.positions, th2 if which == 0 else th1, lam)  # (K, M)
                r = x - a_o * (np.einsum("km,km->k", a_o.conj(), x) / M)[:, None]
                if search:
                    pc = np.where(in_fov[None, :], np.abs(r @ self._coarse_B) ** 2, -1.0)
                    start = self.coarse_grid[pc.argmax(axis=1)]
                else:
                    start = th1 if which == 0 else th2
                th = self.refine_real(r, start)
                if which == 0:
                    th1 = th
                else:
                    th2 = th
        u = np.stack([np.sin(th1), np.sin(th2)], axis=1)  # (K, 2)
        offs_c, cross_offs, stencil, lim = self._newton
        kd, K = self._kd, u.shape[0]
        for _ in range(iterations):
            # b[k, s, i] = a(u_s + o_i)^H x: one exp per angle, the offsets' phases precomputed
            b = (np.exp(-1j * u[:, :, None] * kd) * x[:, None, :]) @ offs_c  # (K, 2, 3)
            p = b.real**2 + b.imag**2
            # a(u1 + o_i)^H a(u2 + o_j) depends on u2 - u1 and the offsets only
            g12 = (np.exp(1j * (u[:, 1:] - u[:, :1]) * kd) @ cross_offs).reshape(K, 3, 3)
            den = np.maximum(M * M - (g12.real**2 + g12.imag**2), 1e-9)
            cross = (b[:, 0, :, None].conj() * g12 * b[:, 1, None, :]).real
            f = (M * (p[:, 0, :, None] + p[:, 1, None, :]) - 2.0 * cross) / den  # (K, 3 of u1, 3 of u2)
            g1, g2, H11, H22, H12 = (f.reshape(K, 9) @ stencil).T
            detH = H11 * H22 - H12 * H12
            concave = (H11 < 0) & (detH > 0)
            inv = np.where(concave, -1.0 / np.where(concave, detH, 1.0), 0.0)
            step = np.stack([(H22 * g1 - H12 * g2) * inv, (H11 * g2 - H12 * g1) * inv], axis=1)
            step = np.minimum(np.maximum(step, -lim), lim)
            u = u + np.where(step == step, step, 0.0)  # (a NaN step: no step)
        u = np.clip(u, -1.0, 1.0)
        return np.arcsin(u[:, 0]), np.arcsin(u[:, 1])

    def _newton_pair_constants(self):
        """Constants of :meth:`joint_refine`'s Newton steps: the stencil offsets' phases (M, 3),
        the cross-offset phases conj(a_i) a_j (M, 9), the (9, 5) map from the 3 x 3 stencil of f
        (flat index i * 3 + j: offset i of u1, j of u2) to (g1, g2, H11, H22, H12), and the step
        bound."""
        kd = self._kd
        h = 0.25 * self._max_newton_step
        o = np.array([-h, 0.0, h])
        offs_c = np.exp(-1j * o[None, :] * kd[:, None])  # (M, 3)
        cross = np.exp(1j * (o[None, :, None] - o[:, None, None]) * kd[None, None, :]).reshape(9, kd.size).T
        D = np.zeros((9, 5))
        c1, c2, c12 = 1.0 / (2.0 * h), 1.0 / h**2, 1.0 / (4.0 * h * h)
        D[[7, 1], 0] = c1, -c1  # df/du1: f(+h, 0) - f(-h, 0)
        D[[5, 3], 1] = c1, -c1  # df/du2: f(0, +h) - f(0, -h)
        D[[7, 4, 1], 2] = c2, -2.0 * c2, c2
        D[[5, 4, 3], 3] = c2, -2.0 * c2, c2
        D[[8, 6, 2, 0], 4] = c12, -c12, -c12, c12
        return offs_c, cross, D, 2.0 * self._max_newton_step

    def refine_real(self, x: np.ndarray, az0: np.ndarray, iterations: int = 3) -> np.ndarray:
        """Maximise the real-array Bartlett spectrum |a(theta)^H x|^2 near ``az0`` (K,), rad.

        Newton steps in u = sin(theta), where a_m = exp(j k d_m u): b(u) = sum_m x_m e^{-j k d_m u},
        f = |b|^2, f' = 2 Re(b* b'), f'' = 2 Re(|b'|^2 + b* b''). Steps are bounded by one grid
        step and taken only where f is concave (the start is within half a grid step of the peak
        of a lobe several degrees wide).
        """
        kd = self._kd  # (M,) 2 pi d_m / lambda
        u = np.sin(az0)
        max_step = self._max_newton_step
        for _ in range(iterations):
            e = np.exp(np.outer(u, -1j * kd))
            e *= x  # (K, M)
            # m = (b, j b', -b''): f'/2 = Im(b* m1), f''/2 = |m1|^2 - Re(b* m2)
            m = e @ self._moments
            b_c = m[:, 0].conj()
            half_f1 = (b_c * m[:, 1]).imag
            half_f2 = m[:, 1].real ** 2 + m[:, 1].imag ** 2 - (b_c * m[:, 2]).real
            concave = half_f2 < 0
            step = np.where(concave, -half_f1 / np.where(concave, half_f2, -1.0), 0.0)
            u = u + np.minimum(np.maximum(step, -max_step), max_step)
        return np.arcsin(np.minimum(np.maximum(u, -1.0), 1.0))
