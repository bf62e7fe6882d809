"""The radar: configuration of both modes and the shared FMCW signal model (DESIGN.md, Eq. 1).

The simulator (``radarslam.datasets``) and the front-end (``radarslam.frontend``) both use this
module, so that they cannot drift apart in sign or scale. numpy only.

Conventions:

- radar frame: x along boresight, y to the left; azimuth theta > 0 on the left;
- radial velocity v_r > 0 for a receding target;
- cube layout: ``complex64`` of shape ``(n_virtual, n_chirps_per_tx, n_samples)``, virtual index
  ``m = tx * n_rx + rx``, element position ``d_m = tx_position + rx_position`` along +y;
- TDM chirp timing: chirps follow each other with no idle time; chirp ``l`` of TX ``tx`` starts at
  ``(l * n_tx + tx) * chirp_time_s`` after the burst start.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass, field
from functools import lru_cache
from math import factorial
from typing import Any, Mapping

import numpy as np

SPEED_OF_LIGHT_MPS = 299_792_458.0
MODES = ("long", "short")


@dataclass(frozen=True)
class ModeConfig:
    """One radar mode. All quantities in SI units (Hz, s, m, degrees only for the FOV)."""

    name: str
    fc_hz: float = 62e9
    bandwidth_hz: float = 1.5e9
    chirp_time_s: float = 30e-6
    sample_rate_hz: float = 256 / 30e-6
    n_samples: int = 256
    n_chirps_per_tx: int = 128
    # element positions along +y in units of d_R = lambda / 2 are turned into metres by default()
    tx_positions_m: tuple[float, ...] = (0.0,)
    rx_positions_m: tuple[float, ...] = (0.0,)
    fov_deg: float = 20.0
    max_range_m: float = 20.0
    # burst start relative to the frame time (long burst first, then the short one)
    burst_offset_s: float = 0.0
    # link budget: integrated SNR (after the 2D FFT, one virtual channel, no window) of a
    # 1 m^2 target on boresight at max_range_m. Noise is unit-variance complex white Gaussian.
    snr_at_max_range_db: float = 13.0
    # two-way beam-pattern power loss at the FOV edge (Gaussian in azimuth)
    beam_loss_at_fov_db: float = 6.0

    # ---- derived quantities -------------------------------------------------------------
    @property
    def wavelength_m(self) -> float:
        return SPEED_OF_LIGHT_MPS / self.fc_hz

    @property
    def slope_hz_per_s(self) -> float:
        return self.bandwidth_hz / self.chirp_time_s

    @property
    def n_tx(self) -> int:
        return len(self.tx_positions_m)

    @property
    def n_rx(self) -> int:
        return len(self.rx_positions_m)

    @property
    def n_virtual(self) -> int:
        return self.n_tx * self.n_rx

    @property
    def cube_shape(self) -> tuple[int, int, int]:
        return (self.n_virtual, self.n_chirps_per_tx, self.n_samples)

    @property
    def virtual_positions_m(self) -> np.ndarray:
        """(n_virtual,) element positions along +y, index m = tx * n_rx + rx."""
        tx = np.asarray(self.tx_positions_m, dtype=float)
        rx = np.asarray(self.rx_positions_m, dtype=float)
        return (tx[:, None] + rx[None, :]).ravel()

    @property
    def chirp_repetition_s(self) -> float:
        """Time between two chirps of the same TX."""
        return self.n_tx * self.chirp_time_s

    @property
    def burst_duration_s(self) -> float:
        return self.n_tx * self.n_chirps_per_tx * self.chirp_time_s

    @property
    def range_resolution_m(self) -> float:
        """c / 2B."""
        return SPEED_OF_LIGHT_MPS / (2.0 * self.bandwidth_hz)

    @property
    def range_bin_m(self) -> float:
        """Range spacing of one FFT bin: c f_s / (2 S N)."""
        return SPEED_OF_LIGHT_MPS * self.sample_rate_hz / (2.0 * self.slope_hz_per_s * self.n_samples)

    @property
    def velocity_resolution_mps(self) -> float:
        """lambda / (2 N_c T_rep): the spacing of one Doppler bin."""
        return self.wavelength_m / (2.0 * self.n_chirps_per_tx * self.chirp_repetition_s)

    @property
    def max_unambiguous_velocity_mps(self) -> float:
        """Half the Doppler span: lambda / (4 T_rep)."""
        return self.wavelength_m / (4.0 * self.chirp_repetition_s)

    def chirp_start_times_s(self) -> np.ndarray:
        """(n_tx, n_chirps_per_tx) start time of chirp l of TX tx after the burst start."""
        l = np.arange(self.n_chirps_per_tx)
        tx = np.arange(self.n_tx)
        return (l[None, :] * self.n_tx + tx[:, None]) * self.chirp_time_s

    def range_axis_m(self) -> np.ndarray:
        """(n_samples,) range of each range-FFT bin (no fftshift: complex sampling)."""
        return np.arange(self.n_samples) * self.range_bin_m

    def velocity_axis_mps(self) -> np.ndarray:
        """(n_chirps_per_tx,) radial velocity of each Doppler bin in FFT order (signed bins)."""
        k = np.fft.fftfreq(self.n_chirps_per_tx, d=1.0 / self.n_chirps_per_tx)
        return k * self.velocity_resolution_mps

    def replace(self, **changes: Any) -> "ModeConfig":
        return dataclasses.replace(self, **changes)


def _default_long() -> ModeConfig:
    lam_half = SPEED_OF_LIGHT_MPS / 62e9 / 2.0
    return ModeConfig(
        name="long",
        bandwidth_hz=1.5e9,
        n_chirps_per_tx=128,
        tx_positions_m=tuple(lam_half * np.array([0.0, 7.0])),
        rx_positions_m=tuple(lam_half * np.array([0.0, 1.0, 4.0, 6.0])),
        fov_deg=20.0,
        max_range_m=20.0,
        burst_offset_s=0.0,
    )


def _default_short() -> ModeConfig:
    lam_half = SPEED_OF_LIGHT_MPS / 62e9 / 2.0
    return ModeConfig(
        name="short",
        bandwidth_hz=3e9,
        n_chirps_per_tx=256,
        tx_positions_m=(0.0,),
        rx_positions_m=tuple(lam_half * np.array([0.0, 1.0, 4.0, 6.0])),
        fov_deg=60.0,
        max_range_m=10.0,
        burst_offset_s=256 * 30e-6,  # 7.68 ms: after the long burst
    )


@dataclass(frozen=True)
class RadarConfig:
    """Both modes of the dual-mode radar and the frame period."""

    long: ModeConfig = field(default_factory=_default_long)
    short: ModeConfig = field(default_factory=_default_short)
    frame_period_s: float = 0.05

    @classmethod
    def default(cls) -> "RadarConfig":
        return cls()

    @property
    def modes(self) -> dict[str, ModeConfig]:
        return {"long": self.long, "short": self.short}

    def mode(self, name: str) -> ModeConfig:
        if name not in MODES:
            raise ValueError(f"unknown radar mode {name!r}; expected one of {MODES}")
        return getattr(self, name)

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> "RadarConfig":
        """Return a copy with per-mode field overrides, e.g. ``{"long": {"max_range_m": 15}}``.

        Unknown modes or fields raise ``ValueError`` naming the key.
        """
        if not overrides:
            return self
        changes: dict[str, Any] = {}
        names = {f.name for f in dataclasses.fields(ModeConfig)}
        for key, value in overrides.items():
            if key == "frame_period_s":
                changes[key] = float(value)
                continue
            if key not in MODES:
                raise ValueError(f"radar.{key}: unknown key (expected 'long', 'short' or 'frame_period_s')")
            if not isinstance(value, Mapping):
                raise ValueError(f"radar.{key}: expected a mapping of ModeConfig fields")
            for sub in value:
                if sub not in names or sub == "name":
                    raise ValueError(f"radar.{key}.{sub}: unknown ModeConfig field")
            fixed = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in value.items()}
            changes[key] = self.mode(key).replace(**fixed)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for m in MODES:
            for k, v in out[m].items():
                if isinstance(v, tuple):
                    out[m][k] = list(v)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RadarConfig":
        base = cls()
        over = {m: {k: v for k, v in data[m].items() if k != "name"} for m in MODES if m in data}
        if "frame_period_s" in data:
            over["frame_period_s"] = data["frame_period_s"]
        return base.with_overrides(over)


# ---- the signal model ----------------------------------------------------------------------


def beam_power_gain(mode: ModeConfig, azimuth_rad: np.ndarray) -> np.ndarray:
    """Two-way power gain of the beam pattern (1 on boresight), Gaussian in azimuth."""
    u = np.degrees(np.asarray(azimuth_rad, dtype=float)) / mode.fov_deg
    return 10.0 ** (-mode.beam_loss_at_fov_db * u * u / 10.0)


def amplitude_from_radar_equation(
    mode: ModeConfig, range_m: np.ndarray, azimuth_rad: np.ndarray, rcs_m2: np.ndarray
) -> np.ndarray:
    """Per-sample amplitude A_k (noise has unit variance per complex sample).

    The integrated SNR of the 2D FFT is N_s N_c |A|^2, and follows the radar equation
    SNR = SNR_ref * (rcs / 1 m^2) * (R_max / R)^4 * G(theta).
    """
    r = np.maximum(np.asarray(range_m, dtype=float), 0.05)
    snr = (
        10.0 ** (mode.snr_at_max_range_db / 10.0)
        * np.asarray(rcs_m2, dtype=float)
        * (mode.max_range_m / r) ** 4
        * beam_power_gain(mode, azimuth_rad)
    )
    return np.sqrt(snr / (mode.n_samples * mode.n_chirps_per_tx))


def steering_vector(positions_m: np.ndarray, azimuth_rad: np.ndarray, wavelength_m: float) -> np.ndarray:
    """(n_elements, n_angles) array response exp(j 2 pi d_m sin(theta) / lambda)."""
    d = np.asarray(positions_m, dtype=float)[:, None]
    s = np.sin(np.atleast_1d(np.asarray(azimuth_rad, dtype=float)))[None, :]
    return np.exp(2j * np.pi * d * s / wavelength_m)


def _cis(cycles: np.ndarray) -> np.ndarray:
    """complex64 exp(j 2 pi cycles); the phase is reduced in float64 before the float32 sin/cos."""
    ph = ((cycles - np.round(cycles)) * (2.0 * np.pi)).astype(np.float32)
    out = np.empty(ph.shape, dtype=np.complex64)
    np.cos(ph, out=out.real)
    np.sin(ph, out=out.imag)
    return out


def synthesize_cube(
    mode: ModeConfig,
    range_m: np.ndarray,
    radial_velocity_mps: np.ndarray,
    azimuth_rad: np.ndarray,
    amplitude: np.ndarray,
    rng: np.random.Generator | None = None,
    noise: bool = True,
    coupling_tol: float = 1e-3,
    method: str = "auto",
    truncation_floor_db: float | None = -20.0,
) -> np.ndarray:
    """ADC cube of point scatterers by Eq. (1) of DESIGN.md, plus unit-variance complex noise.

    Args:
        mode: the radar mode.
        range_m, radial_velocity_mps, azimuth_rad: (K,) scatterer range at the burst start, radial
            velocity (> 0 receding) and azimuth (> 0 left), in the radar frame.
        amplitude: (K,) real or complex amplitude A_k per sample (see
            ``amplitude_from_radar_equation``).
        rng: noise generator (required when ``noise``).
        coupling_tol: the range-migration term 2 S v t_l n T_s / c couples chirps and samples;
            after separating what is separable, its residual is a Taylor series with as many
            orders as keep the relative phasor error below this bound.
        method: ``"gemm"`` (complex64 matrix products, exact to ``coupling_tol``), ``"nufft"``
            (type-1 NUFFT by finufft, relative error ~1e-5, cost nearly independent of K) or
            ``"auto"``: nufft from ``NUFFT_MIN_SCATTERERS`` scatterers on when finufft is
            installed, else gemm.
        truncation_floor_db: with ``noise``, a scatterer's Taylor terms are also dropped once
            what they add to any range-Doppler cell is this far below the noise floor of that
            cell (|A| sqrt(N_s N_c) eps^p / p! < 10^(floor / 20)); None: ``coupling_tol`` only.

    Returns:
        ``complex64`` cube of shape ``(n_virtual, n_chirps_per_tx, n_samples)``.

    The cube is a sum of separable exponentials. gemm: per block of chirps (over which the
    coupling term is expanded about the block centre), (rows tx, rx, chirp) @ (K, samples); all
    blocks together cost one (n_virtual * chirps, K) @ (K, samples) product, plus small products
    for the scatterers that need Taylor orders. nufft: per TX and block of 32 chirps, the
    (chirp, sample) grid is a type-1 NUFFT of the scatterers' (Doppler, beat) phase steps, one
    transform per RX element and Taylor order needed by many scatterers; the few scatterers
    (movers) needing higher orders get them by a small product.
    """
    R = np.atleast_1d(np.asarray(range_m, dtype=float))
    v = np.atleast_1d(np.asarray(radial_velocity_mps, dtype=float))
    th = np.atleast_1d(np.asarray(azimuth_rad, dtype=float))
    A = np.atleast_1d(np.asarray(amplitude)).astype(complex)
    K = R.size
    if not (v.size == th.size == A.size == K):
        raise ValueError("range, velocity, azimuth and amplitude must have the same length")
    if method not in ("auto", "gemm", "nufft"):
        raise ValueError(f"synthesize_cube: unknown method {method!r} (auto, gemm, nufft)")
    if noise and rng is None:
        raise ValueError("synthesize_cube: noise=True needs an rng")
    if K == 0:
        cube = np.zeros(mode.cube_shape, dtype=np.complex64)
    else:
        if method == "auto":
            method = "nufft" if K >= NUFFT_MIN_SCATTERERS and nufft_usable() else "gemm"
        tol = np.full(K, float(coupling_tol))
        if noise and truncation_floor_db is not None:
            # invisible below the noise: relative tolerance floor / (|A| sqrt(N_s N_c))
            scale = np.abs(A) * math.sqrt(mode.n_samples * mode.n_chirps_per_tx)
            tol = np.maximum(tol, 10.0 ** (truncation_floor_db / 20.0) / np.maximum(scale, 1e-30))
        if method == "nufft" and nufft_usable():
            cube = _cube_nufft(mode, R, v, th, A, tol)
        else:
            cube = _cube_gemm(mode, R, v, th, A, tol)
    if noise:
        w = rng.standard_normal(2 * cube.size, dtype=np.float32).view(np.complex64).reshape(cube.shape)
        w *= np.float32(np.sqrt(0.5))
        cube += w
    return cube


#: from this many scatterers on, ``synthesize_cube(method="auto")`` uses the NUFFT
NUFFT_MIN_SCATTERERS = 120  # the CPU-time crossover measured on this machine
#: requested relative accuracy of the NUFFT (single precision). finufft >= 2.6 refuses 1e-5 for
#: complex64 on these grids ("below cond#-limited achievable error 1.1e-05"); 2e-5 is accepted
#: by 2.5 and 2.6 and keeps the cube within 3e-5 of the GEMM path (tests/test_signal_model.py).
NUFFT_EPS = 2e-5
#: finufft's upsampling factor: 1.5 is ~15 % faster than the standard 2.0 at this accuracy and is
#: supported for single precision from finufft 2.5 (the range pyproject.toml admits)
NUFFT_UPSAMPFAC = 1.5

_log = logging.getLogger(__name__)
_NUFFT_STATE: dict[str, bool] = {}


def _finufft():
    try:
        import finufft
    except ImportError:  # optional accelerator; the gemm path is always available
        return None
    return finufft


def nufft_usable() -> bool:
    """Whether finufft is installed and accepts this module's plan settings (checked once).

    A finufft release that refuses ``NUFFT_EPS`` or ``NUFFT_UPSAMPFAC`` must never stop a
    simulation: synthesis then takes the GEMM path (same cube to 1e-4, slower) and one warning
    says why.
    """
    if "usable" not in _NUFFT_STATE:
        ok = _finufft() is not None
        if ok:
            try:
                _nufft_plan(NUFFT_BLOCK_CHIRPS, 16, 1)
            except (RuntimeError, ValueError) as exc:  # finufft refuses a plan with RuntimeError
                ok = False
                version = getattr(_finufft(), "__version__", "?")
                _log.warning(
                    "finufft %s refuses eps=%g upsampfac=%g for complex64 (%s); simulating with the GEMM path",
                    version,
                    NUFFT_EPS,
                    NUFFT_UPSAMPFAC,
                    str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__,
                )
        _NUFFT_STATE["usable"] = ok
    return _NUFFT_STATE["usable"]


def _taylor_orders(eps_k: np.ndarray, tol: np.ndarray | float) -> np.ndarray:
    """(K,) number of Taylor terms of exp(j eps x y), |x|, |y| <= 1, for a remainder below tol."""
    a = np.abs(eps_k)
    orders = np.ones(a.size, dtype=int)
    term = a.copy()
    for p in range(1, 32):
        need = term > tol
        if not np.any(need):
            break
        orders[need] = p + 1
        term = term * a / (p + 1)
    return orders


def _cube_gemm(mode: ModeConfig, R, v, th, A, coupling_tol, n_blocks: int | None = None) -> np.ndarray:
    lam = mode.wavelength_m
    S = mode.slope_hz_per_s
    Ts = 1.0 / mode.sample_rate_hz
    c = SPEED_OF_LIGHT_MPS
    n_tx, n_rx = mode.n_tx, mode.n_rx
    L, N = mode.n_chirps_per_tx, mode.n_samples
    K = R.size
    B = n_blocks if n_blocks is not None else (8 if L % 8 == 0 else 1)
    Lb = L // B
    t_n = np.arange(N) * Ts  # (N,)
    t_chirp = mode.chirp_start_times_s()  # (n_tx, L)
    # alpha t_l t_n with t_n = tau_c + eps_n and t_l = t_b + r_l (t_b: centre of the chirp block):
    # alpha t_b t_n is a fast-time frequency shift per block, alpha tau_c r_l a slow phase, and
    # only the small alpha r_l eps_n needs the Taylor series.
    tau_c = 0.5 * t_n[-1]
    eps_n = t_n - tau_c  # (N,)
    tb = t_chirp.reshape(n_tx, B, Lb)
    t_b = 0.5 * (tb.min(axis=(0, 2)) + tb.max(axis=(0, 2)))  # (B,) block centres
    r = tb - t_b[None, :, None]  # (n_tx, B, Lb)
    f_dop = 2.0 * v / lam  # (K,)
    alpha = 2.0 * S * v / c  # (K,) beat-frequency drift per second of slow time
    f_fast = 2.0 * S * R / c + f_dop  # (K,)
    # per-scatterer constant: amplitude, two-way range phase, array response of each element
    const = A * np.exp(2j * np.pi * 2.0 * R / lam)  # (K,)
    rx_resp = steering_vector(mode.rx_positions_m, th, lam)  # (n_rx, K)
    tx_resp = steering_vector(mode.tx_positions_m, th, lam)  # (n_tx, K)
    chan = (const[None, None, :] * tx_resp[:, None, :] * rx_resp[None, :, :]).astype(np.complex64)
    slow = _cis(f_dop[None, None, None, :] * tb[..., None] + (alpha * tau_c)[None, None, None, :] * r[..., None])
    # left[b, tx, rx, l', k]: the rows of block b are contiguous
    left = chan[None, :, :, None, :] * slow.transpose(1, 0, 2, 3)[:, :, None, :, :]
    left = left.reshape(B, n_tx * n_rx * Lb, K)
    # right[b, k, n] = exp(j 2 pi (f_fast + alpha t_b) t_n); block b+1 = block b * a step phasor
    right = np.empty((B, K, N), dtype=np.complex64)
    right[0] = _cis(np.outer(f_fast + alpha * t_b[0], t_n))
    if B > 1:
        step = _cis(np.outer(alpha * (t_b[1] - t_b[0]), t_n))
        for b in range(1, B):
            np.multiply(right[b - 1], step, out=right[b])
    out = np.matmul(left, right)  # (B, rows_b, N)
    # Taylor terms of exp(j eps_k x y), x = r / max|r| per row, y = eps / max|eps|
    r_max = float(np.max(np.abs(r))) or 1.0
    e_max = float(np.max(np.abs(eps_n))) or 1.0
    eps_k = 2.0 * np.pi * alpha * r_max * e_max  # (K,) signed
    orders = _taylor_orders(eps_k, coupling_tol)
    x_rows = np.broadcast_to((r / r_max).transpose(1, 0, 2)[:, :, None, :], (B, n_tx, n_rx, Lb))
    x_rows = x_rows.reshape(B, -1, 1).astype(np.float32)
    y_cols = (eps_n / e_max).astype(np.float32)
    for p in range(1, int(orders.max())):
        need = orders > p
        coef = ((1j * eps_k[need]) ** p / factorial(p)).astype(np.complex64)
        lp = left[:, :, need] * coef * x_rows**p
        rp = right[:, need, :] * y_cols**p
        out += np.matmul(lp, rp)
    # (B, tx, rx, l', N) -> (tx, rx, B, l', N)
    cube = out.reshape(B, n_tx, n_rx, Lb, N).transpose(1, 2, 0, 3, 4).reshape(mode.cube_shape)
    return np.ascontiguousarray(cube)


@lru_cache(maxsize=32)
def _centred_grid_power(L: int, N: int, p: int, axis: str) -> np.ndarray:
    """float32 ((l - l_c) / l_c)^p as (L, 1) for axis 'l', ((n - n_c) / n_c)^p as (1, N) for 'n'."""
    if axis == "l":
        c = (L - 1) / 2.0 or 1.0
        out = (((np.arange(L) - c) / c) ** p)[:, None]
    else:
        c = (N - 1) / 2.0 or 1.0
        out = (((np.arange(N) - c) / c) ** p)[None, :]
    out = out.astype(np.float32)
    out.flags.writeable = False
    return out


#: a Taylor order goes through the NUFFT when more scatterers than this need it, else a GEMM
#: (one NUFFT order costs about as much as the GEMM of ~150 scatterers)
NUFFT_MIN_PER_ORDER = 150
#: chirps per NUFFT block: the coupling term is expanded about each block's centre chirp
NUFFT_BLOCK_CHIRPS = 32


_PLANS = threading.local()


def _nufft_plan(n1: int, n2: int, n_trans: int):
    """A finufft type-1 plan per grid and batch size, reused (one set per thread: plans hold state)."""
    cache = getattr(_PLANS, "cache", None)
    if cache is None:
        cache = _PLANS.cache = {}
    key = (n1, n2, n_trans)
    if key not in cache:
        cache[key] = _finufft().Plan(
            1,
            (n1, n2),
            n_trans=n_trans,
            eps=NUFFT_EPS,
            isign=1,
            dtype="complex64",
            nthreads=1,
            upsampfac=NUFFT_UPSAMPFAC,
        )
    return cache[key]


def _cube_nufft(mode: ModeConfig, R, v, th, A, coupling_tol) -> np.ndarray:
    finufft = _finufft()
    if finufft is None:
        raise RuntimeError("synthesize_cube(method='nufft') needs the finufft package")
    lam = mode.wavelength_m
    S = mode.slope_hz_per_s
    Ts = 1.0 / mode.sample_rate_hz
    c = SPEED_OF_LIGHT_MPS
    n_tx, n_rx = mode.n_tx, mode.n_rx
    L, N = mode.n_chirps_per_tx, mode.n_samples
    Lb = NUFFT_BLOCK_CHIRPS if L % NUFFT_BLOCK_CHIRPS == 0 else L
    T_rep, T_c = mode.chirp_repetition_s, mode.chirp_time_s
    f_dop = 2.0 * v / lam
    alpha = 2.0 * S * v / c
    f_beat = 2.0 * S * R / c + f_dop
    # phase in cycles of sample n of chirp l of TX tx (t_l = l T_rep + tx T_c):
    #   f_beat n Ts + f_dop t_l + 2R/lam + d_m sin(th)/lam + alpha t_l n Ts
    # In a block of chirps with centre l_b, l = l_b + a and n = n_c + b, the l*n part is
    #   g (l_b n + n_c l - l_b n_c + a b),  g = alpha T_rep Ts:
    # a frequency shift of both axes, a constant, and the small a b term for the Taylor series.
    g = alpha * T_rep * Ts
    a_c, n_c = (Lb - 1) / 2.0, (N - 1) / 2.0
    eps_k = 2.0 * np.pi * g * a_c * n_c  # (K,) coupling of a b, |a / a_c|, |b / n_c| <= 1
    orders = _taylor_orders(eps_k, coupling_tol)
    n_orders = int(orders.max())
    # orders needed by many scatterers go through the NUFFT, the rare high ones via GEMM
    counts = np.array([np.count_nonzero(orders > p) for p in range(n_orders)])
    P_nu = max(1, int(np.count_nonzero(counts > NUFFT_MIN_PER_ORDER)))
    coefs = np.stack([(1j * eps_k) ** p / factorial(p) for p in range(P_nu)])  # (P_nu, K)
    rx_resp = steering_vector(mode.rx_positions_m, th, lam)  # (n_rx, K)
    tx_resp = steering_vector(mode.tx_positions_m, th, lam)  # (n_tx, K)
    cube = np.empty(mode.cube_shape, dtype=np.complex64)
    w_l = f_dop * T_rep + g * n_c  # cycles per chirp
    x = (2.0 * np.pi * (w_l - np.round(w_l))).astype(np.float32)
    for tx in range(n_tx):
        for l0 in range(0, L, Lb):
            l_b = l0 + a_c
            w_n = f_beat * Ts + alpha * tx * T_c * Ts + g * l_b  # cycles per sample
            # constant phase of chirp l0 (the block's first), sample 0
            phase0 = 2.0 * R / lam + f_dop * tx * T_c - g * l_b * n_c + w_l * l0
            const = A * np.exp(2j * np.pi * (phase0 - np.round(phase0))) * tx_resp[tx]
            # NUFFT modes run from -Lb/2: output index l' is mode l' - Lb // 2
            shift = w_l * (Lb // 2) + w_n * (N // 2)
            const_nu = const * np.exp(2j * np.pi * (shift - np.round(shift)))
            y = (2.0 * np.pi * (w_n - np.round(w_n))).astype(np.float32)
            strengths = (coefs[:, None, :] * rx_resp[None, :, :] * const_nu[None, None, :]).reshape(P_nu * n_rx, -1)
            plan = _nufft_plan(Lb, N, P_nu * n_rx)
            plan.setpts(x, y)
            f = plan.execute(strengths.astype(np.complex64)).reshape(P_nu, n_rx, Lb, N)
            acc = f[0]
            for p in range(1, P_nu):
                acc += f[p] * (_centred_grid_power(Lb, N, p, "l") * _centred_grid_power(Lb, N, p, "n"))
            for p in range(P_nu, n_orders):
                k = np.nonzero(orders > p)[0]
                cp = ((1j * eps_k[k]) ** p / factorial(p)) * const[k]
                left = (rx_resp[:, None, k] * cp[None, None, :]) * _cis(np.outer(np.arange(Lb), w_l[k]))[None]
                left *= _centred_grid_power(Lb, N, p, "l")[None]
                right = _cis(np.outer(w_n[k], np.arange(N))) * _centred_grid_power(Lb, N, p, "n")
                left = left.astype(np.complex64)
                if k.size < 32:  # a few movers: no BLAS threads for a tiny product
                    acc += np.einsum("rlk,kn->rln", left, right)
                else:
                    acc += (left.reshape(n_rx * Lb, -1) @ right).reshape(n_rx, Lb, N)
            cube[tx * n_rx : (tx + 1) * n_rx, l0 : l0 + Lb] = acc
    return cube
