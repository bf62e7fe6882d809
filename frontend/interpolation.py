"""Array interpolation by linear least squares (Friedlander): real sparse array -> filled ULA.

For a sector of directions, T = A_u A_r^H (A_r A_r^H + mu I)^-1 maps the real array's response
A_r(theta) to the uniform array's A_u(theta) in the least-squares sense; mu (Tikhonov, relative
to the mean eigenvalue of A_r A_r^H) bounds the noise amplification of T. One matrix over a wide
FOV fails (the short mode's +-60 deg), so the FOV is covered by overlapping sectors, centred every
``sector_width / 4``; a detection uses the sector centred nearest to its coarse real-array peak.
Matrices are computed once per (mode, configuration) and cached.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from radarslam.radar import ModeConfig, steering_vector

from .config import InterpolationConfig


@dataclass(frozen=True)
class Sector:
    centre_rad: float
    lo_rad: float  # validity span (the design span is wider by the margin)
    hi_rad: float
    T: np.ndarray  # (n_uniform, n_virtual)
    max_rel_error: float  # max over the sector of ||T a_r - a_u|| / ||a_u||
    noise_gain: float  # ||T||_F^2 / n_uniform: noise power per uniform element (white input = 1)


class ArrayInterpolator:
    """The sector transforms of one mode.

    Attributes:
        uniform_positions_m: (n_uniform,) filled array 0..D at d_R = lambda / 2 spacing.
        sectors: list of :class:`Sector`; ``centres_rad`` (n_sectors,).
    """

    def __init__(self, mode: ModeConfig, config: InterpolationConfig):
        self.mode = mode
        self.config = config
        self.uniform_positions_m, self.sectors = _design(
            tuple(mode.virtual_positions_m),
            mode.wavelength_m,
            mode.fov_deg,
            config.sector_width_deg,
            config.sector_margin_deg,
            config.regularisation,
            config.design_step_deg,
        )
        self.centres_rad = np.array([s.centre_rad for s in self.sectors])

    @property
    def n_uniform(self) -> int:
        return self.uniform_positions_m.size

    @property
    def noise_gain(self) -> float:
        """Worst noise amplification over the sectors (reported in Scan.stats)."""
        return max(s.noise_gain for s in self.sectors)

    @property
    def max_rel_error(self) -> float:
        return max(s.max_rel_error for s in self.sectors)

    def sector_index(self, azimuth_rad: np.ndarray) -> np.ndarray:
        """(K,) index of the sector centred nearest to each azimuth."""
        return np.abs(np.asarray(azimuth_rad)[:, None] - self.centres_rad[None, :]).argmin(axis=1)


@lru_cache(maxsize=16)
def _design(
    positions: tuple,
    wavelength_m: float,
    fov_deg: float,
    width_deg: float,
    margin_deg: float,
    reg: float,
    step_deg: float,
):
    d = np.asarray(positions)
    d_r = wavelength_m / 2.0
    n_u = int(round(d.max() / d_r)) + 1
    du = np.arange(n_u) * d_r
    half = width_deg / 2.0
    if 2 * fov_deg <= width_deg:
        centres = np.array([0.0])
    else:
        n = int(np.ceil((2 * fov_deg - width_deg) / (width_deg / 4.0)))
        centres = np.linspace(-fov_deg + half, fov_deg - half, n + 1)
        # the outer sectors end at the FOV edge; widen the centre grid so edge targets are central
        step = centres[1] - centres[0] if centres.size > 1 else width_deg / 4.0
        centres = np.concatenate([[centres[0] - step], centres, [centres[-1] + step]])
        centres = centres[np.abs(centres) <= fov_deg]
    sectors = []
    for c in centres:
        grid = np.radians(np.arange(c - half - margin_deg, c + half + margin_deg + 1e-9, step_deg))
        A_r = steering_vector(d, grid, wavelength_m)
        A_u = steering_vector(du, grid, wavelength_m)
        G = A_r @ A_r.conj().T
        mu = reg * np.trace(G).real / d.size
        T = A_u @ A_r.conj().T @ np.linalg.inv(G + mu * np.eye(d.size))
        check = np.radians(np.arange(c - half, c + half + 1e-9, step_deg / 2))
        err = np.linalg.norm(
            T @ steering_vector(d, check, wavelength_m) - steering_vector(du, check, wavelength_m), axis=0
        )
        sectors.append(
            Sector(
                centre_rad=float(np.radians(c)),
                lo_rad=float(np.radians(c - half)),
                hi_rad=float(np.radians(c + half)),
                T=T,
                max_rel_error=float(err.max() / np.sqrt(n_u)),
                noise_gain=float(np.linalg.norm(T) ** 2 / n_u),
            )
        )
    return du, sectors
