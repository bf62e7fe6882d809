"""Ego-velocity bias on a dense static scene synthesised with the shared signal model.

A corridor-like scene: two walls at y = +-1.5 m with a weak diffuse scatterer every ~4 cm (random
phase), the radar driving straight along +x. At a given range the wall scatterers lie at
different azimuths and so, on the static Doppler ridge v_r = -|v| cos(theta), at different
Doppler values a fraction of a bin apart; a Doppler estimate that mixes them (or that the noise
floor pulls towards the integer bin) shrinks |v_r| and the ego-velocity comes out low (it was
-1.8 % long, -1.1 % short, -1.5 % fused at 0.4 m/s before the per-target Doppler beams).

The bound: the mean over frames must be within 0.5 % of the truth, or within 3 standard errors
of the mean over the frames when that is larger (the short mode's 4-element array scatters
~0.9 % a frame at 0.4 m/s, so 10 frames resolve ~0.85 % there); that noise allowance itself is
capped at 1 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.frontend import DualModeFrontend, FrontendConfig
from radarslam.radar import RadarConfig, amplitude_from_radar_equation, synthesize_cube

N_FRAMES = 10
SPACING_M = 0.04


def wall_scatterers(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) world positions (m) and (K,) complex RCS factors sqrt(rcs) e^{j phi} of two walls."""
    xs = np.arange(0.05, 25.0, SPACING_M)
    xs = xs + rng.uniform(-SPACING_M / 3, SPACING_M / 3, xs.size)
    pos = np.concatenate([np.column_stack([xs, np.full(xs.size, 1.5)]), np.column_stack([xs, np.full(xs.size, -1.5)])])
    rcs = 0.03 * rng.uniform(0.1, 1.0, len(pos))
    return pos, rcs * np.exp(2j * np.pi * rng.random(len(pos)))


def cube(mode, pos, rcs_c, speed_mps: float, rng: np.random.Generator) -> np.ndarray:
    """The mode's cube with the radar at (speed * burst_offset, 0), heading +x, moving at speed."""
    q = pos - np.array([speed_mps * mode.burst_offset_s, 0.0])
    r = np.hypot(q[:, 0], q[:, 1])
    th = np.arctan2(q[:, 1], q[:, 0])
    ok = (np.abs(th) < np.radians(89.0)) & (r < mode.max_range_m + 3.0)
    r, th, c = r[ok], th[ok], rcs_c[ok]
    amp = amplitude_from_radar_equation(mode, r, th, np.abs(c)) * np.exp(1j * np.angle(c))
    return synthesize_cube(mode, r, -speed_mps * np.cos(th), th, amp, rng=rng)


def ego_errors(config: FrontendConfig | None, speed_mps: float) -> dict[str, np.ndarray]:
    """(N_FRAMES, 2) relative ego-velocity errors (v_est - v_true) / |v| per mode and fused."""
    radar = RadarConfig.default()
    fe = DualModeFrontend(radar, config)
    out: dict[str, list] = {"long": [], "short": [], "fused": []}
    for f in range(N_FRAMES):
        rng = np.random.default_rng(1000 + f)
        pos, rcs_c = wall_scatterers(rng)
        cl = cube(radar.long, pos, rcs_c, speed_mps, rng)
        cs = cube(radar.short, pos, rcs_c, speed_mps, rng)
        for name, cubes in (("long", {"long": cl}), ("short", {"short": cs}), ("fused", {"long": cl, "short": cs})):
            v = fe.process(cubes).ego_velocity
            assert v is not None, f"{name} ego-velocity rejected on frame {f} at {speed_mps} m/s"
            out[name].append((v - np.array([speed_mps, 0.0])) / speed_mps)
    return {k: np.array(v) for k, v in out.items()}


def bias_violations(errors: dict[str, np.ndarray], bound: float = 0.005, noise_cap: float = 0.01) -> list[str]:
    bad = []
    for name, e in errors.items():
        mean = e.mean(axis=0)
        se = e.std(axis=0, ddof=1) / np.sqrt(len(e))
        allowed = np.maximum(bound, np.minimum(3.0 * se, noise_cap))
        for c, comp in enumerate("xy"):
            if abs(mean[c]) > allowed[c]:
                bad.append(f"{name} v_{comp}: mean error {100 * mean[c]:+.2f} % (allowed {100 * allowed[c]:.2f} %, "
                           f"frame spread {100 * e[:, c].std(ddof=1):.2f} %)")
    return bad


@pytest.mark.parametrize("speed_mps", [0.4, 1.0])
def test_ego_velocity_unbiased_on_dense_walls(speed_mps):
    bad = bias_violations(ego_errors(None, speed_mps))
    assert not bad, f"at {speed_mps} m/s: " + "; ".join(bad)
