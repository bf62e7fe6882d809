"""Two point targets one to three bins apart along range or Doppler: a fit of the window kernel.

Two equal targets one bin apart give the power map one plateau of two adjacent cells, and the
3x3 local-maximum grouping keeps one of them; two or three bins apart they give two peaks whose
3-bin power interpolation is pulled by the other target. Here the complex cells of every channel
along that axis (a window of J = 8 cells) are fitted with the window's own kernel,

    X[m, j] = sum_t a_{t,m} K(f_t - j),   K(delta) = sum_n w[n] exp(j 2 pi delta n / N) / sum_n w[n]

which is exactly the front-end's windowed FFT of a tone at fractional bin f (the amplitudes
a_{t,m} per channel are linear given the offsets f_t; a target's offset along the other axis
and its angle only scale them). The window correlates the noise of neighbouring cells,
C[i, j] = sum w^2 exp(-j 2 pi (i - j) n / N) / sum w^2, so the fit is generalised least squares
on cells whitened by C^{-1/2}: residual energies over the CFAR's per-channel noise are
chi-square.

- *Plateau*: a detection whose stronger range (or Doppler) neighbour is also above the CFAR
  threshold. If the one-target model leaves more residual than noise allows (chi-square,
  ``pfa``), the two-target model is tried, and two targets are accepted when the generalised
  likelihood ratio 2 (E_2 - E_1) / sigma^2 exceeds the chi-square quantile of its extra
  parameters (M complex amplitudes and one offset) at ``pfa``, the gain exceeds ``model_error``
  of the cells' energy (what the separable kernel misses of a lone target, e.g. range migration
  over the burst) and the two offsets are resolved (not at the search's closest separation).
- *Close pair*: two detections 1 to 3 cells apart on the same Doppler row (or range column)
  are fitted jointly with the two-target model (no test: both are detections already).

Either way each target gets its own sub-bin offset and its own per-channel amplitudes, which
are the angle step's snapshot. Fits are skipped where a third detection lies in the window or
leaks into it above the noise (the window's sidelobe envelope). The offsets are searched on a
grid (``grid_step`` bins, each within +-0.8 cell of its cell) through precomputed projectors: the
energy of every model is one real matrix product with the cells' Gram matrices; then a parabola
per offset. Cost: only detections with an above-threshold neighbour enter, both axes in one
batch, and only those one target does not explain reach the two-target search.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.special

from .cfar import Detections, WindowKernel, sidelobe_envelope
from .config import PlateauSplitConfig

#: fit window: J cells along the axis; the lower target's cell is _MARGIN, the upper one's
#: _MARGIN + D with D = 1 (plateau), 2 or 3 (close pairs); positions searched within +-0.8 cell
_MARGIN = 2
_J = 8
_PAIR_DISTANCES = (1, 2, 3)


#: relative position standing for "not on the same range row or Doppler column"
_FAR_CELLS = 1 << 20


class _AxisModel:
    """Whitening and model projectors of one axis (its window) over the J-cell fit window."""

    def __init__(self, w: np.ndarray, config: PlateauSplitConfig):
        self.kernel = WindowKernel(w)
        J = _J
        n = np.arange(w.size)
        lag = np.arange(J)[:, None] - np.arange(J)[None, :]
        C = (np.exp(-2j * np.pi * lag[..., None] * n / w.size) @ (w**2)) / (w**2).sum()
        # C is nearly singular for Hann (its symbol w^2 vanishes at n = 0): a small ridge
        L = np.linalg.cholesky(C + 1e-6 * np.eye(J))
        self.white = scipy.linalg.solve_triangular(L, np.eye(J), lower=True)  # C^{-1/2}
        # one target anywhere on the plateau (cells _MARGIN, _MARGIN + 1) or a cell beyond:
        # E1(g) = k^H Gram k / |k|^2 = Re(vec(Gram) . vec(conj(k) k^T)) / |k|^2, fine grid
        self.grid1 = np.arange(_MARGIN - 1.0, _MARGIN + 2.0 + 1e-9, 0.125 * config.grid_step)
        Kw = self.kernels(self.grid1)
        W1 = (Kw.conj()[:, :, None] * Kw[:, None, :]).reshape(self.grid1.size, J * J)
        self.W1 = W1 / np.sum(np.abs(Kw) ** 2, axis=1)[:, None]  # (G1, J*J)
        # two targets D cells apart: offsets within +-0.8 cell of cells _MARGIN and _MARGIN + D,
        # at least min_separation apart; projector on [k1, k2]
        h = config.grid_step
        u = np.arange(-0.8, 0.8 + 1e-9, h)
        G = u.size
        self.pairs, self.pair_neighbours, self.W2, self.B, self.dB = {}, {}, {}, {}, {}
        for D in _PAIR_DISTANCES:
            f1, f2 = _MARGIN + u, _MARGIN + D + u
            g1, g2 = np.nonzero(f2[None, :] - f1[:, None] >= config.min_separation_bins - 1e-9)
            index = np.full((G + 2, G + 2), -1)  # padded: a step off the grid is -1
            index[g1 + 1, g2 + 1] = np.arange(g1.size)
            # each pair's neighbours one step along either offset, (P, 2 offsets, 2 sides); where
            # one is missing (grid edge, closest separation) the pair itself (no refinement)
            nb = np.empty((g1.size, 2, 2), dtype=np.int64)
            for c, (da, db) in enumerate(((1, 0), (0, 1))):
                for j, sgn in enumerate((-1, 1)):
                    nb[:, c, j] = index[g1 + 1 + sgn * da, g2 + 1 + sgn * db]
            missing = (nb < 0).any(axis=2, keepdims=True)
            self.pair_neighbours[D] = np.where(missing, np.arange(g1.size)[:, None, None], nb)
            self.pairs[D] = pp = np.stack([f1[g1], f2[g2]], axis=1)  # (P, 2) positions in the window
            B = np.stack([self.kernels(pp[:, 0]), self.kernels(pp[:, 1])], axis=2)  # (P, J, 2)
            Q, _ = np.linalg.qr(B)
            self.W2[D] = np.einsum("pic,pjc->pij", Q.conj(), Q).reshape(g1.size, J * J)
            # the pairs' kernels and their derivatives along the positions (the refined
            # positions' kernels to first order; the step's second-order term is < 1 %)
            e = 1e-4
            dB = np.stack([self.kernels(pp[:, c] + e) - self.kernels(pp[:, c] - e) for c in range(2)], axis=2) / (2 * e)
            self.B[D], self.dB[D] = B, dB

    def kernels(self, pos: np.ndarray) -> np.ndarray:
        """(..., J) whitened kernel of targets at positions ``pos`` (cells from the window start)."""
        pos = np.asarray(pos, dtype=float)
        return self.kernel(pos[..., None] - np.arange(_J)) @ self.white.T


#: a Hermitian J x J matrix as J^2 reals: diagonal, then real and imaginary upper triangle
_IU = np.triu_indices(_J, 1)
_FEAT_RE = np.concatenate([np.arange(_J) * (_J + 1), _IU[0] * _J + _IU[1], np.zeros(_IU[0].size, int)])
_FEAT_IM = np.concatenate([np.zeros(_J + _IU[0].size, int), _IU[0] * _J + _IU[1]])
_FEAT_SCALE = np.concatenate([np.ones(_J), np.full(_IU[0].size, 2.0), np.zeros(_IU[0].size)])
_FEAT_IM_SCALE = np.concatenate([np.zeros(_J + _IU[0].size), np.full(_IU[0].size, 2.0)])


def _hermitian_features(Y: np.ndarray) -> np.ndarray:
    """(k, J^2) real features of the Grams G = Y Y^H of cells Y (k, J, M), Hermitian:
    Re(sum_ij G_ij W_ij) = f(G) . w(W) for Hermitian W (see :func:`_stack_weights`)."""
    G = (Y @ np.conj(np.swapaxes(Y, 1, 2))).reshape(Y.shape[0], _J * _J)
    return G[:, _FEAT_RE].real * _FEAT_SCALE + G[:, _FEAT_IM].imag * _FEAT_IM_SCALE


def _stack_weights(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(J^2, 2 G) real weights of two axes' (G, J*J) Hermitian model matrices, side by side."""
    out = []
    for W in (a, b):
        W = W.reshape(-1, _J, _J)
        u = W[:, _IU[0], _IU[1]]
        out.append(np.concatenate([np.einsum("gii->gi", W).real, u.real, -u.imag], axis=1))
    return np.concatenate(out, axis=0).T.copy()


@dataclass(frozen=True)
class SplitResult:
    """Detections after the fits (K' rows) and what the fit gives the later steps.

    ``axis`` is 0 for a detection left as it was, 1 for a target fitted along range, 2 along
    Doppler; for fitted rows ``offset`` is the sub-bin offset from the row's integer cell along
    that axis, ``snapshot`` (K', M) the fitted per-channel amplitude (the cell value of a lone
    target at its exact position, TDM phase not yet removed) and ``noise_gain`` the noise-power
    amplification of that amplitude against a single cell (1 for rows left as they were).
    """

    detections: Detections
    axis: np.ndarray
    offset: np.ndarray
    snapshot: np.ndarray
    noise_gain: np.ndarray
    n_split: int  # plateaus split into two targets
    n_pairs: int  # close pairs of detections fitted jointly


class PlateauSplitter:
    """Two-target fits of one mode (holds only the precomputed projectors).

    Args:
        range_window, doppler_window: the FFT windows (the kernels and the cell correlation).
        n_channels: M, virtual channels.
        config: the split section.
    """

    def __init__(
        self, range_window: np.ndarray, doppler_window: np.ndarray, n_channels: int, config: PlateauSplitConfig
    ):
        self.config = config
        self.m = M = int(n_channels)
        mr, md = _AxisModel(range_window, config), _AxisModel(doppler_window, config)
        self.models = (mr, md)
        # both axes' matrices side by side: each row of a batch takes its own axis's half
        self._white = np.stack([mr.white, md.white])  # (2, J, J)
        self._W1 = _stack_weights(mr.W1, md.W1)
        self._W2 = {D: _stack_weights(mr.W2[D], md.W2[D]) for D in _PAIR_DISTANCES}
        self._pairs = {D: np.stack([mr.pairs[D], md.pairs[D]]) for D in _PAIR_DISTANCES}
        self._B = {D: np.stack([mr.B[D], md.B[D]]) for D in _PAIR_DISTANCES}  # (2, P, J, 2)
        self._dB = {D: np.stack([mr.dB[D], md.dB[D]]) for D in _PAIR_DISTANCES}
        self._grid_step = config.grid_step
        self._env = np.stack([sidelobe_envelope(range_window, 64), sidelobe_envelope(doppler_window, 64)])
        # one target: 2 R / sigma^2 ~ chi2(2 M (J - 1)) (less one for the offset, ignored)
        self._chi2_one = float(2.0 * scipy.special.gammainccinv(M * (_J - 1), config.pfa))
        # two vs one target: 2 (E2 - E1) / sigma^2 ~ chi2(2 M + 1) under one target; the
        # search over the offsets adds about one more degree of freedom
        self._chi2_two = float(2.0 * scipy.special.gammainccinv(M + 1, config.pfa))

    # ---- batched model algebra (rows of both axes; ``a`` (k,) is each row's axis, 0 or 1) ----
    @staticmethod
    def _half(E: np.ndarray, a: np.ndarray) -> np.ndarray:
        """(k, G) each row's own axis half of (k, 2 G)."""
        k, G2 = E.shape
        return E.reshape(k, 2, G2 // 2)[np.arange(k), a]

    def _best_one(self, gram: np.ndarray, a: np.ndarray) -> np.ndarray:
        """(k,) largest energy a single target explains (on a grid of an eighth of the pair
        search's step: the energy it misses, < 1e-4 of a rect kernel's, is no split)."""
        return self._half(gram @ self._W1, a).max(axis=1)

    def _best_pair(
        self, gram: np.ndarray, a: np.ndarray, D: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(E2 (k,), positions (k, 2), grid pair (k,), refinement step (k, 2)): the best
        two-target model D cells apart, each offset refined by a parabola."""
        E2 = self._half(gram @ self._W2[D], a)
        k = np.arange(E2.shape[0])
        p = E2.argmax(axis=1)
        e = E2[k, p]
        nb = self.models[0].pair_neighbours[D][p]  # (k, 2, 2): the same grid on both axes
        em, ep = E2[k[:, None], nb[:, :, 0]], E2[k[:, None], nb[:, :, 1]]
        den = em - 2.0 * e[:, None] + ep
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(den < 0, 0.5 * (em - ep) / den, 0.0)
        step = self._grid_step * np.clip(off, -0.5, 0.5)
        return e, self._pairs[D][a, p] + step, p, step

    def _amplitudes(
        self, Y: np.ndarray, a: np.ndarray, D: int, p: np.ndarray, step: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Least-squares amplitudes (k, 2, M) of the two targets of grid pair ``p`` moved by
        ``step`` (k, 2) cells, and their noise-power gains (k, 2) (diagonal of (B^H B)^-1,
        whitened noise of unit power)."""
        B = self._B[D][a, p] + self._dB[D][a, p] * step[:, None, :]  # (k, J, 2)
        Bh = np.conj(np.swapaxes(B, 1, 2))
        inv = np.linalg.inv(Bh @ B)
        return inv @ (Bh @ Y), np.einsum("kcc->kc", inv).real

    # ---- the fits --------------------------------------------------------------------------
    def _fit_jobs(self, det: Detections, n_d: int):
        """The fit windows to try: (rel, detection, axis, window start relative to its cell,
        partner, cell distance) per job, or None when there is none. ``rel`` (2, K, K) holds the
        position of every detection relative to every other along range and Doppler."""
        d, r = det.doppler_bin, det.range_bin
        # positions of every detection relative to every other along range (same Doppler row)
        # and along Doppler (same range column, cyclic), (2, K, K); other lines: far away
        far = _FAR_CELLS
        rel = np.stack(
            [
                np.where(d[None, :] == d[:, None], r[None, :] - r[:, None], far),
                np.where(r[None, :] == r[:, None], (d[None, :] - d[:, None] + n_d // 2) % n_d - n_d // 2, far),
            ]
        )
        # jobs: detection, axis (0 range, 1 Doppler), window start relative to its cell,
        # partner detection (-1: a plateau) and cell distance of the two targets
        claimed = np.zeros(len(det), dtype=bool)
        pair_jobs = []
        a_ax, a_i, a_j = np.nonzero((rel >= 1) & (rel <= max(_PAIR_DISTANCES)))
        if a_i.size:  # close pairs, closest first; each detection in one pair at most
            g = rel[a_ax, a_i, a_j]
            for o in np.argsort(g, kind="stable"):
                i, j = a_i[o], a_j[o]
                if not (claimed[i] or claimed[j]):
                    claimed[i] = claimed[j] = True
                    pair_jobs.append((i, a_ax[o], -_MARGIN, j, g[o]))
        nb = np.stack([det.range_neighbour, det.doppler_neighbour])  # (2, K)
        p_ax, p_i = np.nonzero((nb != 0) & ~claimed[None, :])
        if p_i.size == 0 and not pair_jobs:
            return None
        jobs = np.array(pair_jobs, dtype=np.int64).reshape(-1, 5)
        ji = np.concatenate([jobs[:, 0], p_i])
        jax = np.concatenate([jobs[:, 1], p_ax])
        jlo = np.concatenate([jobs[:, 2], np.minimum(nb[p_ax, p_i], 0) - _MARGIN])
        jpart = np.concatenate([jobs[:, 3], np.full(p_i.size, -1)])
        jdist = np.concatenate([jobs[:, 4], np.ones(p_i.size, np.int64)])
        return rel, ji, jax, jlo, jpart, jdist

    def split(self, spec: np.ndarray, det: Detections) -> SplitResult | None:
        """Fitted targets of the plateaus and close pairs; None when nothing was fitted.

        Args:
            spec: (M, n_doppler, n_range) 2D spectrum (FFT-order Doppler).
            det: CFAR detections with their above-threshold neighbours.
        """
        K = len(det)
        if K == 0 or det.range_neighbour is None:
            return None
        n_d, n_r = spec.shape[1], spec.shape[2]
        d, r = det.doppler_bin, det.range_bin
        jobs = self._fit_jobs(det, n_d)
        if jobs is None:
            return None
        rel, ji, jax, jlo, jpart, jdist = jobs
        far = _FAR_CELLS
        # the window must be free of third detections, and of their leakage above the noise
        rj = rel[jax, ji]  # (n_jobs, K)
        gap = np.maximum(np.maximum(jlo[:, None] - rj, rj - (jlo[:, None] + _J - 1)), 0)
        leak = np.where(gap > 0, det.power[None, :] * self._env[jax[:, None], np.minimum(gap, 64)], np.inf)
        leak[rj >= far // 2] = 0.0
        n_jobs = ji.size
        leak[np.arange(n_jobs), ji] = 0.0
        has_p = np.nonzero(jpart >= 0)[0]
        leak[has_p, jpart[has_p]] = 0.0
        lo = np.where(jax == 0, r[ji], d[ji]) + jlo  # absolute window start
        ok = ~(leak > det.noise[ji][:, None]).any(axis=1) & ((jax == 1) | ((lo >= 0) & (lo + _J <= n_r)))
        sel = np.nonzero(ok)[0]
        if sel.size == 0:
            return None
        ji, jax, jpart, jdist, lo = ji[sel], jax[sel], jpart[sel], jdist[sel], lo[sel]
        # the fit windows' cells of every channel, (k, J, M), whitened with the axis's C^{-1/2}
        j = np.arange(_J)
        X = np.where(
            (jax == 0)[None, :, None],
            spec[:, d[ji][:, None], np.clip(lo[:, None] + j[None, :], 0, n_r - 1)],
            spec[:, (lo[:, None] + j[None, :]) % n_d, r[ji][:, None]],
        )  # (M, k, J)
        Y = self._white[jax] @ np.transpose(X, (1, 2, 0)).astype(np.complex128)
        gram = _hermitian_features(Y)  # (k, J^2) real
        # plateaus: one target unless its residual is too large for the noise and two targets
        # explain significantly more
        test = jpart < 0
        e_tot = gram[:, :_J].sum(axis=1)
        sigma2 = det.noise[ji] / self.m  # per-channel noise of a cell
        E1 = np.zeros(ji.size)
        t = np.nonzero(test)[0]
        if t.size:
            E1[t] = self._best_one(gram[t], jax[t])
        go = ~test | (2.0 * (e_tot - E1) / sigma2 > self._chi2_one)
        fits = []
        n_split = n_pairs = 0
        for D in _PAIR_DISTANCES:
            g = np.nonzero(go & (jdist == D))[0]
            if g.size == 0:
                continue
            E2, pos, pidx, step = self._best_pair(gram[g], jax[g], D)
            tg = test[g]
            if tg.any():
                gain = E2 - E1[g]
                # the best pair must be resolved: its separation not at the search's closest
                # (two sources a fraction of a bin apart, e.g. the two walls of a radar turning in
                # place at opposite Doppler, are not two targets along this axis, and the offsets
                # such a fit gives are pushed apart)
                sep_ok = pos[:, 1] - pos[:, 0] > self.config.min_separation_bins + 1.5 * self._grid_step
                acc = ~tg | (
                    (2.0 * gain / sigma2[g] > self._chi2_two) & (gain > self.config.model_error * e_tot[g]) & sep_ok
                )
                g, pos, tg, pidx, step = g[acc], pos[acc], tg[acc], pidx[acc], step[acc]
                if g.size == 0:
                    continue
            A, gain = self._amplitudes(Y[g], jax[g], D, pidx, step)
            fits.append((jax[g], ji[g], jpart[g], lo[g], pos, A, gain))
            n_split += int(tg.sum())
            n_pairs += int((~tg).sum())
        if not fits:
            return None
        return self._assemble(det, fits, n_d, n_split, n_pairs)

    def _assemble(self, det: Detections, fits: list, n_d: int, n_split: int, n_pairs: int) -> SplitResult:
        K, M = len(det), self.m
        ax, rows, partner, lo, pos, A, gain = (np.concatenate(v) for v in zip(*fits))
        used = np.zeros(K, dtype=bool)
        used[rows] = True
        used[partner[partner >= 0]] = True
        keep = np.nonzero(~used)[0]
        p = lo[:, None] + pos  # (k, 2) positions along the axis, cells
        cell = np.round(p).astype(np.int64)
        ax2 = np.repeat(ax, 2)
        along = cell.ravel()
        d_new = np.where(ax2 == 0, np.repeat(det.doppler_bin[rows], 2), along % n_d)
        r_new = np.where(ax2 == 0, along, np.repeat(det.range_bin[rows], 2))
        out = Detections(
            doppler_bin=np.concatenate([det.doppler_bin[keep], d_new]),
            range_bin=np.concatenate([det.range_bin[keep], r_new]),
            power=np.concatenate([det.power[keep], np.sum(np.abs(A) ** 2, axis=2).ravel()]),
            noise=np.concatenate([det.noise[keep], np.repeat(det.noise[rows], 2)]),
        )
        n_k = keep.size
        return SplitResult(
            out,
            axis=np.concatenate([np.zeros(n_k, np.int8), (ax2 + 1).astype(np.int8)]),
            offset=np.concatenate([np.zeros(n_k), (p - cell).ravel()]),
            snapshot=np.concatenate([np.zeros((n_k, M), complex), A.reshape(-1, M)]),
            noise_gain=np.concatenate([np.ones(n_k), gain.ravel()]),
            n_split=n_split,
            n_pairs=n_pairs,
        )
