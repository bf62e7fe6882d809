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
                bad.append(
                    f"{name} v_{comp}: mean error {100 * mean[c]:+.2f} % (allowed {100 * allowed[c]:.2f} %, "
                    f"frame spread {100 * e[:, c].std(ddof=1):.2f} %)"
                )
    return bad


@pytest.mark.parametrize("speed_mps", [0.4, 1.0])
def test_ego_velocity_unbiased_on_dense_walls(speed_mps):
    bad = bias_violations(ego_errors(None, speed_mps))
    assert not bad, f"at {speed_mps} m/s: " + "; ".join(bad)


# ---- reflector pairs beyond the FOV ---------------------------------------------------------
def _pairs_beyond_fov_cube(mode, speed_mps: float, rng: np.random.Generator, with_points: bool = True):
    """Long-mode cube: point reflectors inside the FOV and, between them in range, pairs of equal
    reflectors at +-22..30 deg (the corridor's two walls just beyond the long mode's +-20 deg:
    same range, same Doppler). Returns the cube and the pairs' ranges (m)."""
    r_pairs = np.arange(2.3, 14.0, 0.5)
    th_pairs = np.radians(rng.uniform(22.0, 30.0, r_pairs.size))
    R = np.concatenate([r_pairs, r_pairs])
    th = np.concatenate([th_pairs, -th_pairs])
    rcs = np.concatenate([np.full(r_pairs.size, 0.3), 0.3 * rng.uniform(0.5, 1.0, r_pairs.size)])
    if with_points:
        r_pts = np.arange(3.05, 18.0, 1.0)
        R = np.concatenate([R, r_pts])
        th = np.concatenate([th, np.radians(rng.uniform(-18.0, 18.0, r_pts.size))])
        rcs = np.concatenate([rcs, rng.uniform(0.02, 0.2, r_pts.size)])
    amp = amplitude_from_radar_equation(mode, R, th, rcs) * np.exp(2j * np.pi * rng.random(R.size))
    return synthesize_cube(mode, R, -speed_mps * np.cos(th), th, amp, rng=rng), r_pairs


def test_reflector_pairs_beyond_the_fov_leave_no_point_inside_it():
    """A pair at +-25 deg sums on the long mode's array to a pattern whose one-source fit lies near
    +-7 deg (before the out-of-FOV pair check: a point for about a third of the pairs, each
    reading |v_r| ~35 mm/s low at 0.4 m/s); the cell is now explained by the pair, no point."""
    radar = RadarConfig.default()
    fe = DualModeFrontend(radar)
    found = total = 0
    for f in range(6):
        rng = np.random.default_rng(50 + f)
        cube_l, r_pairs = _pairs_beyond_fov_cube(radar.long, 0.4, rng, with_points=False)
        pts = fe.process({"long": cube_l}).points
        for r in r_pairs:
            found += int(np.sum(np.abs(pts["range"] - r) < 2 * radar.long.range_bin_m))
            total += 1
    assert found <= 0.05 * total, f"{found} points from {total} reflector pairs beyond the FOV"


def test_ego_velocity_unbiased_next_to_reflector_pairs_beyond_the_fov():
    """Long mode at 0.4 m/s, point reflectors inside the FOV plus wall pairs just beyond it: the
    mean error of the speed (v_x) over the frames within 0.5 % (it was -1.6 % with the pairs' ghosts)."""
    radar = RadarConfig.default()
    fe = DualModeFrontend(radar)
    err = []
    for f in range(N_FRAMES):
        rng = np.random.default_rng(70 + f)
        cube_l, _ = _pairs_beyond_fov_cube(radar.long, 0.4, rng)
        v = fe.process({"long": cube_l}).ego_velocity
        assert v is not None
        err.append((v[0] - 0.4) / 0.4)
    # the speed only: a long-mode scan inside +-18 deg hardly sees v_y (5 % a frame)
    bad = bias_violations({"long": np.column_stack([err, np.zeros(len(err))])})
    assert not bad, "; ".join(bad)


def test_lateral_velocity_of_a_turn_in_place_next_to_dense_walls():
    """The radar 0.15 m ahead of the rotation centre of a robot turning at 30 deg/s moves
    sideways at 0.0785 m/s: the two walls at the same range have opposite Doppler, a fraction
    of a bin apart. Where the angle estimator reports only one of them, the other leaks into the
    Doppler beam and |v_r| reads low; the beam now nulls the strongest unreported source of its
    cells (``range_doppler.doppler_unresolved_null``, off by default: see its note). Short mode,
    32 frames: the mean v_y error is -5.0 +- 2.0 % of v_y without it (48 frames: -6.7 +- 1.3 %),
    -2.8 +- 1.2 % with it (48 frames: -2.5 +- 1.0 %); the bound is 4 %."""
    radar = RadarConfig.default()
    fe = DualModeFrontend(radar, FrontendConfig.from_dict({"range_doppler": {"doppler_unresolved_null": True}}))
    v = np.array([0.0, 0.0785])
    err = []
    for f in range(32):
        rng = np.random.default_rng(1000 + f)
        pos, rcs_c = wall_scatterers(rng)
        mode = radar.short
        q = pos - v * mode.burst_offset_s
        r = np.hypot(q[:, 0], q[:, 1])
        th = np.arctan2(q[:, 1], q[:, 0])
        ok = (np.abs(th) < np.radians(89.0)) & (r < mode.max_range_m + 3.0) & (r > 0.3)
        amp = amplitude_from_radar_equation(mode, r[ok], th[ok], np.abs(rcs_c[ok])) * np.exp(1j * np.angle(rcs_c[ok]))
        cube_s = synthesize_cube(mode, r[ok], -v[1] * np.sin(th[ok]), th[ok], amp, rng=rng)
        est = fe.process({"short": cube_s}).ego_velocity
        assert est is not None, f"frame {f}: ego-velocity rejected"
        err.append((est[1] - v[1]) / v[1])
    mean = float(np.mean(err))
    assert abs(mean) < 0.04, (
        f"mean v_y error {100 * mean:+.2f} % of v_y (se {100 * np.std(err) / np.sqrt(len(err)):.2f} %)"
    )


# ---- a stronger static reflector of the same range just beyond the FOV ----------------------
def _targets_with_wall_beyond_fov(mode, speed_mps: float, rng: np.random.Generator, wall_db: float):
    """Cube of point reflectors inside the long mode's FOV, each with a reflector ``wall_db``
    stronger at the same range and 26 deg (beyond the FOV, where a corridor's wall is). On the
    static ridge the wall's |v_r| = |v| cos 26 deg is the smaller: at 0.48 m/s it is 1.39 bins,
    the targets 1.48-1.55 bins. Returns the cube, the targets' ranges, azimuths and v_r."""
    R = np.arange(1.0, mode.max_range_m - 0.5, 10 * mode.range_bin_m)
    th = rng.uniform(-np.radians(15.0), np.radians(15.0), R.size)
    RR = np.concatenate([R, R])
    TH = np.concatenate([th, np.full(R.size, np.radians(26.0))])
    rcs = 20.0 * np.concatenate([np.full(R.size, 1.0), np.full(R.size, 10.0 ** (wall_db / 10.0))])
    amp = amplitude_from_radar_equation(mode, RR, TH, rcs) * np.exp(2j * np.pi * rng.random(RR.size))
    v_r = -speed_mps * np.cos(TH)
    return synthesize_cube(mode, RR, v_r, TH, amp, rng=rng), R, th, v_r[: R.size]


def test_doppler_of_a_target_next_to_a_stronger_reflector_beyond_the_fov():
    """The CFAR keeps the stronger reflector's cell, a bin away in Doppler from where the target's
    own peak is; the target's beam profile interpolated around that cell clipped its offset at
    half a bin, |v_r| 2.3 % low (at 0.48 m/s: -1.5 bins instead of -1.54). Interpolated around
    the beam's own peak, the mean error of the well-localised targets (azimuth within 1 deg) is
    within 0.3 % of |v_r| (and their mean signed error within 3 standard errors of 0)."""
    radar = RadarConfig.default()
    mode = radar.long
    fe = DualModeFrontend(radar)
    err = []
    for f in range(8):
        rng = np.random.default_rng(200 + f)
        cube_l, R, th, v_r = _targets_with_wall_beyond_fov(mode, 0.48, rng, 10.0)
        pts = fe.modes["long"].products(cube_l).points
        for k in range(R.size):
            j = np.argmin(np.abs(pts["range"] - R[k]) + np.abs(pts["azimuth"] - th[k]))
            if abs(pts["range"][j] - R[k]) < 0.1 and abs(pts["azimuth"][j] - th[k]) < np.radians(1.0):
                err.append((pts["radial_velocity"][j] - v_r[k]) / abs(v_r[k]))
    err = np.array(err)
    assert err.size >= 60, f"only {err.size} well-localised targets"
    mean, se = float(err.mean()), float(err.std(ddof=1) / np.sqrt(err.size))
    assert abs(mean) < max(0.003, 3.0 * se), f"mean Doppler error {100 * mean:+.2f} % of |v_r| (se {100 * se:.2f} %)"
