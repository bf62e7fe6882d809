"""TDM-MIMO virtual array: Doppler-induced phase compensation of the later TXs' channels.

In TDM the chirp l of TX ``tx`` starts ``t0_tx = tx * chirp_time_s`` after TX0's chirp l, so a
target with radial velocity v gives TX ``tx``'s channels an extra phase 2 pi (2 v / lambda) t0_tx.
It is removed per detection with the *signed* velocity (for TX1 in the default long mode that is
pi * k / N_c with the signed Doppler index k; an unsigned index would flip TX1 by pi for every
approaching target).
"""

from __future__ import annotations

import numpy as np

from radarslam.radar import ModeConfig


def tdm_phase_compensation(mode: ModeConfig, radial_velocity_mps: np.ndarray) -> np.ndarray:
    """(K, n_virtual) complex factors that remove the TDM Doppler phase from each snapshot.

    Args:
        radial_velocity_mps: (K,) signed radial velocity of each detection (> 0 receding), m/s.
    """
    v = np.asarray(radial_velocity_mps, dtype=float)
    t0 = mode.chirp_start_times_s()[:, 0]  # (n_tx,) TX start offsets, s
    phase = -2.0 * np.pi * (2.0 * v[:, None] / mode.wavelength_m) * t0[None, :]  # (K, n_tx)
    return np.repeat(np.exp(1j * phase), mode.n_rx, axis=1)


def virtual_snapshots(
    mode: ModeConfig,
    spectrum: np.ndarray,
    doppler_bin: np.ndarray,
    range_bin: np.ndarray,
    radial_velocity_mps: np.ndarray,
) -> np.ndarray:
    """(K, n_virtual) compensated snapshots x_k of the detected cells.

    Args:
        spectrum: (n_virtual, n_doppler, n_range) 2D spectrum of the mode.
        doppler_bin, range_bin: (K,) integer cells.
        radial_velocity_mps: (K,) refined signed velocities used for the compensation.
    """
    x = spectrum[:, doppler_bin, range_bin].T  # (K, n_virtual)
    if mode.n_tx == 1:
        return x.astype(np.complex128)
    return x * tdm_phase_compensation(mode, radial_velocity_mps)
