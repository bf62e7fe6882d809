"""The dual-mode front-end: two ADC cubes of one frame -> one stationary-marked 2D point scan.

``ModeProcessor`` holds the per-mode algorithm state (windows, CFAR thresholds, interpolation
matrices), computed once; ``DualModeFrontend.process`` runs one frame. No file I/O here.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from radarslam.radar import MODES, SPEED_OF_LIGHT_MPS, ModeConfig, RadarConfig
from radarslam.types import POINT_DTYPE, empty_points

from .angle import AngleEstimator
from .cfar import Cfar, Detections
from .config import FrontendConfig
from .ego_velocity import (
    MoverMemory,
    classify_stationary,
    estimate_ego_velocity,
    grow_movers,
    inlier_gates,
)
from .fusion import compensate_offset, fuse
from .interpolation import ArrayInterpolator
from .mimo import tdm_phase_compensation, virtual_snapshots
from .plateau import PlateauSplitter
from .range_doppler import RangeDoppler, peak_offset, signed_doppler_index
from .scan import Scan

log = logging.getLogger(__name__)

#: per-target Doppler beam: nulls on at most this many neighbouring Doppler cells
DOPPLER_BEAM_MAX_NULLS = 4
#: relative diagonal loading of the Doppler beam's normal matrix
DOPPLER_BEAM_RIDGE = 1e-2
#: Doppler beam: an unreported source of its cells is nulled above this many noise powers ...
UNRESOLVED_NULL_SNR = 2.0
#: ... outside this fraction of the main-lobe half width (sin theta) around the target
UNRESOLVED_NULL_LOBE = 0.7
#: a neighbour's direction is resolvable from the target's below this coupling |a_t^H a_k| / M
RESOLVABLE_COUPLING = 0.8
#: per-target Doppler profile: the detected cell's Doppler bin +- this many bins
DOPPLER_PROFILE_HALF_BINS = 2
#: azimuth error of the front-end's points (rad): widens the ego-velocity inlier gate by |v| sigma
ANGLE_SIGMA_RAD = float(np.radians(1.0))


@dataclass(frozen=True)
class ModeProducts:
    """Intermediate products of one mode for one cube (for figures and tests)."""

    spectrum: np.ndarray  # (n_virtual, n_doppler, n_range) complex
    power: np.ndarray  # (n_doppler, n_range) channel-summed power, Doppler in FFT order
    detections: Detections
    range_m: np.ndarray  # (K,) refined range at the burst start
    radial_velocity_mps: np.ndarray  # (K,) refined, signed
    points: np.ndarray  # POINT_DTYPE of this mode (before fusion)


@dataclass
class FrameDetections:
    """The state-free half of one frame (:meth:`DualModeFrontend.detect`), picklable.

    Attributes:
        points: (N,) POINT_DTYPE fused points of both modes, radar frame, ``stationary`` True.
        stats: detections / points per mode, ``points_both``.
        timings: per-mode step timings and ``fusion_ms`` (ms).
        elapsed_ms: wall time of the half (ms).
    """

    points: np.ndarray
    stats: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    elapsed_ms: float = 0.0


class ModeProcessor:
    """Range-Doppler, CFAR, TDM-MIMO, interpolation and angle estimation of one mode."""

    def __init__(self, mode: ModeConfig, config: FrontendConfig):
        self.mode = mode
        self.config = config
        self.rd = RangeDoppler(mode, config.range_doppler, config.cfar)
        self.cfar = Cfar(config.cfar, mode.n_virtual, self.rd.w_range, self.rd.w_doppler)
        self.interp = ArrayInterpolator(mode, config.interpolation)
        ps = config.cfar.plateau_split
        rect = "rect" in (config.range_doppler.range_window, config.range_doppler.doppler_window)
        use = ps.when == "always" or (ps.when == "rect_window" and rect)
        self.splitter = PlateauSplitter(self.rd.w_range, self.rd.w_doppler, mode.n_virtual, ps) if use else None
        self.angle = AngleEstimator(mode, config.angle, self.interp)
        # the 2D-FFT peak sits at the range of the burst's mean chirp time, and the beat
        # frequency carries 2 v / lambda: both are removed to give the range at the burst start
        self._t_mid_s = float(mode.chirp_start_times_s().mean())
        self._work: np.ndarray | None = None  # 2D-FFT buffer reused frame after frame
        vmax = config.cfar.max_radial_velocity_mps
        self._max_doppler_bin = None if vmax is None else int(np.ceil(vmax / self.rd.velocity_resolution_mps))
        self._doppler_range_m_per_mps = SPEED_OF_LIGHT_MPS / (mode.wavelength_m * mode.slope_hz_per_s)

    def validate(self, cube: np.ndarray) -> np.ndarray:
        name = self.mode.name
        if not isinstance(cube, np.ndarray):
            raise ValueError(f"{name} cube: expected a numpy array, got {type(cube).__name__}")
        if cube.shape != self.mode.cube_shape:
            raise ValueError(
                f"{name} cube: shape {cube.shape}, expected (n_virtual, n_chirps_per_tx, n_samples) = "
                f"{self.mode.cube_shape}"
            )
        if not np.issubdtype(cube.dtype, np.complexfloating):
            raise ValueError(f"{name} cube: dtype {cube.dtype}, expected complex64 I/Q samples")
        return cube.astype(np.complex64, copy=False)

    def products(self, cube: np.ndarray, timings: dict | None = None, reuse_buffer: bool = False) -> ModeProducts:
        """All products of one cube. With ``reuse_buffer`` the 2D spectrum lives in this
        processor's work buffer (``process`` uses it: the spectrum is consumed at once)."""
        mode = self.mode
        t0 = time.perf_counter()
        cube = self.validate(cube)
        if reuse_buffer and self._work is None:
            self._work = np.empty(mode.cube_shape, dtype=np.complex64)
        spec = self.rd.spectrum(cube, self._work if reuse_buffer else None)
        power = self.rd.power(spec)
        if not np.isfinite(power).all():  # cheap test on the small map; find the cause only then
            if np.isnan(cube).any():
                raise ValueError(f"{mode.name} cube: contains NaN samples")
            if np.isinf(cube).any():
                raise ValueError(f"{mode.name} cube: contains Inf samples")
            raise ValueError(f"{mode.name} cube: sample magnitudes too large (the power map overflows float32)")
        t1 = time.perf_counter()
        det = self.cfar.detect(
            power,
            self.rd.min_range_bin,
            self.rd.n_range_detect,
            self._max_doppler_bin,
            neighbours=self.splitter is not None,
        )
        split = self.splitter.split(spec, det) if self.splitter is not None else None
        if split is not None:
            det = split.detections
        t2 = time.perf_counter()
        # a neighbouring peak in range is another target: no sub-bin shift towards it
        key = det.doppler_bin * (power.shape[1] + 2) + det.range_bin
        skip = _contains(key, key + 1) | _contains(key, key - 1)
        off_d, off_r = self.rd.refine(power, det.doppler_bin, det.range_bin, skip)
        noise_ch = det.noise / mode.n_virtual
        if split is not None:
            # a plateau's sub-targets: the fitted offset along the split axis (the power profile
            # there holds both targets), the fitted amplitudes as the snapshot
            by_range, by_doppler = split.axis == 1, split.axis == 2
            off_r = np.where(by_range, split.offset, off_r)
            off_d = np.where(by_doppler, split.offset, off_d)
            noise_ch = noise_ch * split.noise_gain
        k_signed = signed_doppler_index(det.doppler_bin, mode.n_chirps_per_tx) + off_d
        vel = k_signed * self.rd.velocity_resolution_mps
        rng = (det.range_bin + off_r) * mode.range_bin_m - vel * (self._doppler_range_m_per_mps + self._t_mid_s)
        x = virtual_snapshots(mode, spec, det.doppler_bin, det.range_bin, vel)
        if split is not None and split.axis.any():
            s = np.nonzero(split.axis)[0]
            x[s] = split.snapshot[s] * tdm_phase_compensation(mode, vel[s]) if mode.n_tx > 1 else split.snapshot[s]
        t3 = time.perf_counter()
        ang = self.angle.estimate(x, det.snr_db, noise_ch)
        t4 = time.perf_counter()
        i = ang.detection
        vel_t, rng_t = vel[i], rng[i]
        if self.config.range_doppler.refine and self.config.range_doppler.doppler_per_target and i.size:
            off_t = self.target_doppler_offsets(spec, det, i, ang.azimuth_rad, vel_t)
            if split is not None:  # a Doppler plateau's beam profile holds both of its targets
                off_t = np.where(split.axis[i] == 2, split.offset[i], off_t)
            vel_t = (
                signed_doppler_index(det.doppler_bin[i], mode.n_chirps_per_tx) + off_t
            ) * self.rd.velocity_resolution_mps
            rng_t = rng_t - (vel_t - vel[i]) * (self._doppler_range_m_per_mps + self._t_mid_s)
        t5 = time.perf_counter()
        pts = empty_points(i.size)
        pts["range"] = rng_t
        pts["azimuth"] = ang.azimuth_rad
        pts["x"] = rng_t * np.cos(ang.azimuth_rad)
        pts["y"] = rng_t * np.sin(ang.azimuth_rad)
        pts["radial_velocity"] = vel_t
        pts["snr_db"] = det.snr_db[i] + ang.relative_db
        pts["mode"] = mode.name
        keep = (pts["range"] <= mode.max_range_m) & (pts["range"] >= self.config.range_doppler.min_range_m)
        pts = pts[keep]
        if timings is not None:
            timings[f"{mode.name}_fft_ms"] = 1e3 * (t1 - t0)
            timings[f"{mode.name}_cfar_ms"] = 1e3 * (t2 - t1)
            timings[f"{mode.name}_mimo_ms"] = 1e3 * (t3 - t2)
            timings[f"{mode.name}_angle_ms"] = 1e3 * (t4 - t3)
            timings[f"{mode.name}_doppler_ms"] = 1e3 * (t5 - t4)
        return ModeProducts(spec, power, det, rng, vel, pts)

    def target_doppler_offsets(
        self, spec: np.ndarray, det: Detections, i: np.ndarray, azimuth_rad: np.ndarray, vel_mps: np.ndarray
    ) -> np.ndarray:
        """(T,) sub-bin Doppler offset of each target, from its own beam.

        The channel-summed power of a cell's Doppler neighbours also holds the other reflectors
        of nearby ranges at other azimuths; on the static ridge these sit at other Doppler values
        (v_r = -|v| cos theta), so a power-sum profile pulls each target's Doppler towards its
        neighbours' and, with the noise floor lifting the weaker bins, towards the integer bin:
        |v_r| shrinks (the corridor's ego-velocity came out 2 % low). Here each target's Doppler
        profile (3 Doppler bins, power summed over 3 range bins) is that of a beam steered to
        its azimuth with nulls on the strongest other detected targets whose main lobes reach
        the profile (a two-target cell included), minus the expected noise power of that beam.

        Args:
            spec: (n_virtual, n_doppler, n_range) 2D spectrum; det: the detections.
            i: (T,) detection of each target; azimuth_rad: (T,); vel_mps: (T,) velocity used for
                the TDM compensation of the neighbouring cells.
        """
        mode = self.mode
        n_d, n_r = spec.shape[1], spec.shape[2]
        a = np.exp(
            1j
            * (2.0 * np.pi / mode.wavelength_m)
            * np.sin(azimuth_rad)[:, None]
            * np.asarray(mode.virtual_positions_m)[None, :]
        )  # (T, M)
        T, M = a.shape
        d, r = det.doppler_bin[i], det.range_bin[i]
        # neighbours: other targets whose Hann main lobe (+-2 bins) reaches the 3 x 3 profile and
        # whose direction is resolvable from the target's (coupling |a_t^H a_k| / M below
        # RESOLVABLE_COUPLING)
        dd_ = np.abs(d[:, None] - d[None, :])
        near = (np.minimum(dd_, n_d - dd_) <= 2) & (np.abs(r[:, None] - r[None, :]) <= 2)
        np.fill_diagonal(near, False)
        ii, jj = np.nonzero(near)  # (few: the coupling only where it matters)
        near[ii, jj] = np.abs(np.einsum("km,km->k", a[ii].conj(), a[jj])) / M < RESOLVABLE_COUPLING
        n_nb = min(M - 1, DOPPLER_BEAM_MAX_NULLS)
        strength = det.power[i]
        score = np.where(near, strength[None, :], -np.inf)
        nb = np.argsort(-score, axis=1)[:, :n_nb]  # strongest neighbours first
        valid = np.take_along_axis(score, nb, axis=1) > -np.inf  # (T, n_nb)
        comp = tdm_phase_compensation(mode, vel_mps) if mode.n_tx > 1 else None
        # the profile's 5 x 3 cells of every channel, (5 Doppler, 3 range, T, M): the cell's bin
        # +-2, so that a target whose own peak is the next bin can be interpolated around it
        # (range migration spreads a target over range bins); one gather, (M, 5, 3, T)
        o_d, o_r = np.arange(-DOPPLER_PROFILE_HALF_BINS, DOPPLER_PROFILE_HALF_BINS + 1), np.array([-1, 0, 1])
        cells = spec[
            :,
            ((d[None, :] + o_d[:, None]) % n_d)[:, None, :],
            np.clip(r[None, :] + o_r[:, None], 0, n_r - 1)[None, :, :],
        ]
        cells = np.moveaxis(cells, 0, -1)
        X = np.multiply(cells, comp, order="C") if comp is not None else np.ascontiguousarray(cells, dtype=complex)
        a_nb = a[nb] * valid[..., None]  # (T, n_nb, M); absent neighbours: zero columns
        if self.config.range_doppler.doppler_unresolved_null and n_nb > 0:
            h = DOPPLER_PROFILE_HALF_BINS
            a_nb = self._null_unresolved(X[h - 1 : h + 2], a, azimuth_rad, a_nb, valid, det.noise[i] / M)
        # beamformer w_t = first row of (A^H A + lambda I)^-1 A^H, A = [a_t, a_neighbours]:
        # unit gain on the target, nulls on its neighbours (absent neighbours: zero columns)
        A = np.concatenate([a[:, None, :], a_nb], axis=1)  # (T, S, M)
        G = np.einsum("tim,tjm->tij", A.conj(), A) + DOPPLER_BEAM_RIDGE * M * np.eye(A.shape[1])
        e0 = np.zeros((T, A.shape[1], 1), dtype=complex)
        e0[:, 0, 0] = 1.0
        row0 = np.linalg.solve(G, e0)[..., 0].conj()  # row 0 of G^-1 (G Hermitian)
        w = np.einsum("ts,tsm->tm", row0, A.conj())  # s_t = w_t . x
        noise_gain = np.sum(np.abs(w) ** 2, axis=1)
        # power of the beam output per Doppler bin, summed over the 3 range bins
        prof = (np.abs(np.einsum("tm,drtm->drt", w, X)) ** 2).sum(axis=1)  # (5, T)
        noise = 3.0 * (det.noise[i] / M) * noise_gain  # per-channel noise x beam gain, 3 range bins
        if self.config.range_doppler.doppler_noise_subtraction:
            prof = np.maximum(prof - noise[None, :], 0.0)
        return recentred_peak_offset(prof, self.config.range_doppler.doppler_window)

    @cached_property
    def _lag_maps(self):
        """(M^2, L) sum of the covariance entries with the same element-position difference
        (lag) and the real and imaginary parts (L, Gc) each of exp(-j k lag sin(theta_g)) over the
        angle estimator's coarse grid."""
        kd = self.angle.phase_slopes
        diff = (kd[:, None] - kd[None, :]).ravel()  # (M^2,)
        lags, inv = np.unique(np.round(diff, 9), return_inverse=True)
        S = np.zeros((diff.size, lags.size))
        S[np.arange(diff.size), inv.ravel()] = 1.0
        E = np.exp(-1j * lags[:, None] * np.sin(self.angle.coarse_grid)[None, :])
        return (S, (np.ascontiguousarray(E.real), np.ascontiguousarray(E.imag)))

    def _null_unresolved(self, X, a, azimuth_rad, a_nb, valid, noise_ch) -> np.ndarray:
        """a_nb (T, S, M) with the strongest unresolved source of each target's profile added in
        a free null slot.

        A source in the profile's cells that the angle estimator did not report (e.g. the mirror
        wall of a radar turning in place: same range, the opposite Doppler, less than a bin
        away) leaks through the beam's sidelobes and pulls the target's Doppler towards its own
        (|v_r| read 13 % low on such walls). Its direction is the peak, outside the target's
        main lobe, of the Bartlett spectrum of the cells with the target projected out; it is
        nulled when its per-channel power there exceeds twice the noise.

        Args: X (3, 3, T, M) the profile's cells; a (T, M) target steering; azimuth_rad (T,);
        a_nb (T, S, M) detected neighbours (zero rows: free); valid (T, S); noise_ch (T,).
        """
        M = a.shape[1]
        est = self.angle
        T = a.shape[0]
        proj = (X * a.conj()).sum(axis=-1) / M  # (3, 3, T)
        Xp = X - proj[..., None] * a  # (3, 3, T, M) the target removed
        free = ~valid
        slot = np.argmax(free, axis=1)  # first free slot
        rows = np.arange(T)
        # |a^H x|^2 / M^2 <= |x|^2 / M: only cells whose residual energy allows a source above
        # the threshold at some angle need the spectrum (the same result, less work)
        e_res = (Xp.real**2 + Xp.imag**2).sum(axis=-1).mean(axis=(0, 1)) / M  # (T,)
        cand = np.nonzero(free[rows, slot] & (e_res >= UNRESOLVED_NULL_SNR * noise_ch))[0]
        out = a_nb.copy()
        if cand.size == 0:
            return out
        # mean over the cells of |a_g^H x|^2 / M^2 = a_g^H R a_g / M^2 (R: their covariance), a
        # Fourier series over the array's difference lags: sum_l r_l exp(-j k l u_g)
        Xc = Xp[:, :, cand].reshape(9, cand.size, M)
        R = np.einsum("ktm,ktn->tmn", Xc, Xc.conj()).reshape(cand.size, M * M) / 9.0
        S, E = self._lag_maps
        RS = R @ S  # (BLAS: 5-10x faster than einsum here)
        p = (RS.real @ E[0] - RS.imag @ E[1]) / (M * M)
        aperture = est.positions.max() - est.positions.min()
        lobe = np.arcsin(min(1.0, self.mode.wavelength_m / aperture))
        grid = est.coarse_grid
        outside_lobe = np.abs(
            np.sin(grid)[None, :] - np.sin(azimuth_rad[cand])[:, None]
        ) >= UNRESOLVED_NULL_LOBE * np.sin(lobe)
        p = np.where(outside_lobe, p, 0.0)
        j = p.argmax(axis=1)
        use = p[np.arange(cand.size), j] >= UNRESOLVED_NULL_SNR * noise_ch[cand]
        b = np.exp(1j * np.sin(grid[j])[:, None] * est._kd[None, :])  # (C, M)
        out[cand[use], slot[cand[use]]] = b[use]
        return out


def recentred_peak_offset(profile: np.ndarray, window_name: str) -> np.ndarray:
    """(T,) sub-bin peak offset (bins) of each column of ``profile`` (2h + 1, T), the power at the
    detected cell's Doppler bin +-h, relative to that bin.

    A target's own peak need not be the cell's bin: the CFAR keeps one cell of a 3 x 3 group,
    the strongest, and on the static ridge that is often a stronger reflector of the same range a
    fraction of a bin away (a wall beyond the FOV, whose |v_r| = |v| cos theta is the smallest
    of the ridge). Interpolating the target's beam around the cell's bin then clips its offset
    at half a bin, always towards the ridge's smaller |v_r|: the ego-velocity read low
    (docs/tuning.md, branch ego4). The interpolation is centred on the beam's own peak among the
    cell's bin and its two neighbours, so the offset spans +-1.5 bins.
    """
    h = profile.shape[0] // 2
    cols = np.arange(profile.shape[1])
    c = np.argmax(profile[h - 1 : h + 2], axis=0) - 1  # (T,) -1, 0, +1: the beam's peak bin
    pm, p0, pp = (profile[h + c + k, cols] for k in (-1, 0, 1))
    return c + peak_offset(pm, p0, pp, window_name)


def _contains(keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(Q,) whether each query is among ``keys`` (np.isin for small integer arrays, by one sort
    and a binary search: several times cheaper at a few hundred detections)."""
    if keys.size == 0:
        return np.zeros(queries.shape, dtype=bool)
    s = np.sort(keys)
    pos = np.minimum(np.searchsorted(s, queries), s.size - 1)
    return s[pos] == queries


class DualModeFrontend:
    """ADC cubes of both modes -> :class:`Scan` (DESIGN.md, "The seams").

    Args:
        radar_config: the radar (both modes).
        config: front-end configuration (defaults when None).
    """

    def __init__(self, radar_config: RadarConfig | None = None, config: FrontendConfig | None = None):
        self.radar_config = radar_config or RadarConfig.default()
        self.config = config or FrontendConfig()
        self.modes = {m: ModeProcessor(self.radar_config.mode(m), self.config) for m in MODES}
        self._noise_gain = self.interpolation_noise_gain()
        ev = self.config.ego_velocity
        #: the only state across frames (used when ``process`` is given the frame time)
        self.movers = MoverMemory(ev.mover_memory_s, ev.mover_memory_radius_m, ev.mover_seed_gates)

    # ---- per-mode products (figures, tests) -----------------------------------------------
    def _proc(self, mode: str) -> ModeProcessor:
        if mode not in self.modes:
            raise ValueError(f"unknown radar mode {mode!r}; expected one of {MODES}")
        return self.modes[mode]

    def range_doppler(self, mode: str, cube: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(power_map (n_range, n_doppler), range_axis_m (n_range,), velocity_axis_mps (n_doppler,)).

        Channel-summed linear power (window-normalised: a unit tone gives a unit peak per
        channel); the velocity axis is ascending (fftshifted), ranges up to max range + CFAR span.
        """
        p = self._proc(mode)
        spec = p.rd.spectrum(p.validate(cube))
        power = np.fft.fftshift(p.rd.power(spec), axes=0).T
        return power, p.rd.range_axis_m.copy(), np.fft.fftshift(p.rd.velocity_axis_mps)

    def cfar_detections(self, mode: str, cube: np.ndarray) -> Detections:
        """CFAR peaks (integer cells, FFT-order Doppler) of one mode, after the plateau split
        when it runs (``cfar.plateau_split``: a split plateau is two rows)."""
        return self._proc(mode).products(cube).detections

    def mode_products(self, mode: str, cube: np.ndarray) -> ModeProducts:
        return self._proc(mode).products(cube)

    def interpolation_noise_gain(self) -> dict[str, float]:
        """Worst noise-power amplification of the interpolation matrices per mode."""
        return {m: p.interp.noise_gain for m, p in self.modes.items()}

    # ---- one frame ----------------------------------------------------------------------
    def process(
        self, cubes: dict[str, np.ndarray], hint_velocity_radar_mps: np.ndarray | None = None, t_s: float | None = None
    ) -> Scan:
        """One frame: cubes {"long": ..., "short": ...} (either may be absent) -> Scan.

        ``detect`` (state-free) then ``classify`` (the state across frames).

        Args:
            hint_velocity_radar_mps: (2,) predicted radar velocity (radar frame, m/s), optional.
            t_s: frame time (s), optional. Given for consecutive frames, it enables the temporal
                mover cue (:class:`MoverMemory`, ``ego_velocity.mover_memory_s``); without it
                (or after a gap longer than the memory) each frame is classified on its own.
        """
        return self.classify(self.detect(cubes), hint_velocity_radar_mps, t_s)

    def detect(self, cubes: dict[str, np.ndarray]) -> FrameDetections:
        """The state-free half of :meth:`process`: cubes -> fused points of both modes.

        Depends on the cubes and the configuration only (no hint, no frame time, no memory),
        so frames may run in any order or in other processes (``frontend.workers`` does); the
        result is picklable.
        """
        if not isinstance(cubes, dict):
            raise ValueError(f"cubes: expected a dict {{mode: cube}}, got {type(cubes).__name__}")
        for name in cubes:
            if name not in self.modes:
                raise ValueError(f"unknown radar mode {name!r} in cubes; expected one of {MODES}")
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        per_mode = {}
        for name in MODES:
            if name in cubes and cubes[name] is not None:
                per_mode[name] = self.modes[name].products(cubes[name], timings, reuse_buffer=True)
        stats: dict = {f"detections_{m}": len(p.detections) for m, p in per_mode.items()}
        stats.update({f"points_{m}": int(p.points.size) for m, p in per_mode.items()})
        t0 = time.perf_counter()
        long_pts = per_mode["long"].points if "long" in per_mode else empty_points(0)
        short_pts = per_mode["short"].points if "short" in per_mode else empty_points(0)
        pts = fuse(long_pts, short_pts, self.config.fusion, self.config.fusion.velocity_tol_bins * self._vres())
        stats["points_both"] = int((pts["mode"] == "both").sum())
        t1 = time.perf_counter()
        timings["fusion_ms"] = 1e3 * (t1 - t0)
        return FrameDetections(points=pts, stats=stats, timings=timings, elapsed_ms=1e3 * (t1 - t_start))

    def classify(
        self, det: FrameDetections, hint_velocity_radar_mps: np.ndarray | None = None, t_s: float | None = None
    ) -> Scan:
        """The stateful half of :meth:`process`: ego-velocity (with the hint), stationary and
        mover marking (the mover memory carries over frames: call it in frame order), burst
        offset compensation. ``det`` is left unchanged. Args as :meth:`process`."""
        t1 = time.perf_counter()
        pts = det.points.copy()
        stats = dict(det.stats)
        timings = dict(det.timings)
        vres = self._vres()
        hint = None if hint_velocity_radar_mps is None else np.asarray(hint_velocity_radar_mps, dtype=float)[:2]
        ego = self.ego_velocity(pts, hint) if pts.size else None
        v_use = None
        if ego is not None and ego.accepted:
            v_use = ego.velocity_mps
            pts["stationary"] = ego.inliers
        elif hint is not None and pts.size:
            v_use = hint
            pts["stationary"] = classify_stationary(
                pts,
                hint,
                velocity_resolution_mps=vres,
                angle_sigma_rad=ANGLE_SIGMA_RAD,
                config=self.config.ego_velocity,
            )
        ev_cfg = self.config.ego_velocity
        if v_use is not None and ev_cfg.mover_neighbourhood_m > 0:
            pts["stationary"] = grow_movers(pts, pts["stationary"], v_use, ev_cfg.mover_neighbourhood_m)
        n_doppler_moving = int((~pts["stationary"]).sum())
        if v_use is not None and t_s is not None and ev_cfg.mover_memory_s > 0:
            gates = (
                ego.threshold_mps
                if v_use is not hint
                else inlier_gates(
                    pts, v_use, velocity_resolution_mps=vres, angle_sigma_rad=ANGLE_SIGMA_RAD, config=ev_cfg
                )
            )
            pts["stationary"] = self.movers.update(pts, pts["stationary"], v_use, gates, float(t_s))
        else:
            self.movers.reset()  # no time or no velocity: the memory cannot be carried over
        if v_use is not None and self.config.fusion.compensate_burst_offset:
            dt = self.radar_config.short.burst_offset_s - self.radar_config.long.burst_offset_s
            compensate_offset(pts, pts["mode"] == "short", v_use, dt)
        t2 = time.perf_counter()
        timings["ego_velocity_ms"] = 1e3 * (t2 - t1)
        timings["total_ms"] = det.elapsed_ms + 1e3 * (t2 - t1)
        stats.update(timings)
        stats["points"] = int(pts.size)
        stats["points_moving"] = int((~pts["stationary"]).sum())
        stats["points_moving_temporal"] = stats["points_moving"] - n_doppler_moving
        stats["inlier_share"] = float(ego.inlier_share) if ego is not None else 0.0
        stats["ego_velocity_accepted"] = bool(ego is not None and ego.accepted)
        stats["ego_velocity_reason"] = "no points" if ego is None else ego.reason
        stats["residual_rms_mps"] = float(ego.residual_rms_mps) if ego is not None else float("nan")
        for m, g in self._noise_gain.items():
            stats[f"interpolation_noise_gain_{m}"] = g
        accepted = ego is not None and ego.accepted
        if not accepted:
            log.debug("ego-velocity rejected: %s (%d points)", stats["ego_velocity_reason"], pts.size)
        return Scan(
            points=pts.astype(POINT_DTYPE, copy=False),
            ego_velocity=ego.velocity_mps.copy() if accepted else None,
            ego_velocity_cov=ego.cov.copy() if accepted else None,
            stats=stats,
            ego=ego,
        )

    def ego_velocity(self, points: np.ndarray, hint_velocity_radar_mps: np.ndarray | None = None):
        """The ego-velocity estimator on ``points`` with this front-end's settings (its velocity
        resolution, angle sigma and ``ego_velocity`` config), as :meth:`classify` runs it."""
        hint = None if hint_velocity_radar_mps is None else np.asarray(hint_velocity_radar_mps, dtype=float)[:2]
        return estimate_ego_velocity(
            points,
            velocity_resolution_mps=self._vres(),
            angle_sigma_rad=ANGLE_SIGMA_RAD,
            hint=hint,
            config=self.config.ego_velocity,
        )

    def _vres(self) -> float:
        """The coarser velocity resolution of the two modes (m/s): fusion and ego-velocity gates."""
        return max(p.mode.velocity_resolution_mps for p in self.modes.values())
