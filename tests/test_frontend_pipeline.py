"""DualModeFrontend end to end: API, bad input, dual-mode fusion, burst-offset compensation, and a
short stretch of the simulated corridor scored against ground truth."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from radarslam.frontend import DualModeFrontend, FrontendConfig, RadarConfig, Scan
from radarslam.radar import synthesize_cube
from radarslam.types import POINT_DTYPE

RC = RadarConfig.default()
FE = DualModeFrontend(RC)


def _cubes(rng, targets_long=(), targets_short=(), snr_db=30.0):
    out = {}
    for name, targets in (("long", targets_long), ("short", targets_short)):
        mode = RC.mode(name)
        t = np.asarray(targets, dtype=float).reshape(-1, 3)  # range, v_r, azimuth deg
        A = np.sqrt(10 ** (snr_db / 10) / (mode.n_samples * mode.n_chirps_per_tx)) * np.exp(
            2j * np.pi * rng.random(len(t))
        )
        out[name] = synthesize_cube(mode, t[:, 0], t[:, 1], np.radians(t[:, 2]), A, rng)
    return out


def _static_scene(v, n, rng, burst_offset_s=0.0, max_range=9.0, fov_deg=55.0):
    """(n, 3) targets (range, v_r, az deg) of static points seen at the burst start by a radar
    moving with v (2,) that was at the origin at the frame time."""
    az = np.radians(np.linspace(-fov_deg, fov_deg, n))
    R0 = np.linspace(2.0, max_range, n)[rng.permutation(n)]
    p = np.column_stack([R0 * np.cos(az), R0 * np.sin(az)]) - np.asarray(v) * burst_offset_s
    R = np.hypot(p[:, 0], p[:, 1])
    th = np.arctan2(p[:, 1], p[:, 0])
    vr = -(v[0] * np.cos(th) + v[1] * np.sin(th))
    return np.column_stack([R, vr, np.degrees(th)]), np.column_stack([R0 * np.cos(az), R0 * np.sin(az)])


def test_scan_api_and_point_fields():
    rng = np.random.default_rng(0)
    scan = FE.process(_cubes(rng, [(6.0, 0.3, 5.0), (12.0, -0.5, -10.0)], [(3.0, 0.2, 40.0)]))
    assert isinstance(scan, Scan)
    assert scan.points.dtype == POINT_DTYPE
    assert np.all(scan.points["z"] == 0.0)
    assert set(scan.points["mode"]) <= {"long", "short", "both"}
    np.testing.assert_allclose(scan.points["x"], scan.points["range"] * np.cos(scan.points["azimuth"]), atol=1e-9)
    np.testing.assert_allclose(scan.points["y"], scan.points["range"] * np.sin(scan.points["azimuth"]), atol=1e-9)
    for key in ("detections_long", "detections_short", "points_both", "inlier_share", "total_ms"):
        assert key in scan.stats
    power, r_axis, v_axis = FE.range_doppler("long", _cubes(rng)["long"])
    assert power.shape == (r_axis.size, v_axis.size) and np.all(np.diff(v_axis) > 0)


def test_modes_are_fused_within_a_resolution_cell():
    """Seen by both modes (in both FOVs and ranges): one point marked both. Outside the long
    FOV: short only. Beyond the short range: long only."""
    rng = np.random.default_rng(1)
    both, wide, far = (5.0, 0.4, 6.0), (3.0, 0.4, 40.0), (15.0, 0.4, -6.0)
    scan = FE.process(_cubes(rng, [both, far], [both, wide]))
    pts = scan.points

    def near(R, th):
        return pts[(np.abs(pts["range"] - R) < 0.1) & (np.abs(np.degrees(pts["azimuth"]) - th) < 2)]

    assert list(near(5.0, 6.0)["mode"]) == ["both"]
    assert list(near(3.0, 40.0)["mode"]) == ["short"]
    assert list(near(15.0, -6.0)["mode"]) == ["long"]
    assert scan.stats["points_both"] == 1


def test_burst_offset_compensated_with_the_ego_velocity():
    """The short burst starts 7.68 ms after the frame time: at 2 m/s the radar has moved 15 mm.
    Short-mode points come back at the frame-time positions."""
    rng = np.random.default_rng(2)
    v = np.array([2.0, 0.3])
    dt = RC.short.burst_offset_s
    long_t, _ = _static_scene(v, 14, rng, 0.0, max_range=18.0, fov_deg=18.0)
    short_t, truth = _static_scene(v, 18, rng, dt)
    scan = FE.process(_cubes(rng, long_t, short_t, snr_db=40.0))
    assert scan.ego_velocity is not None and np.linalg.norm(scan.ego_velocity - v) < 0.02

    def mean_offset(pts):
        sp = pts[pts["mode"] == "short"]
        assert sp.size >= 12
        j = np.hypot(sp["x"][:, None] - truth[:, 0], sp["y"][:, None] - truth[:, 1]).argmin(axis=1)
        # azimuth errors (~0.05 deg at 40 dB, a few mm at 5 m) average out, the shift does not
        return np.mean(np.column_stack([sp["x"] - truth[j, 0], sp["y"] - truth[j, 1]]), axis=0)

    assert np.linalg.norm(mean_offset(scan.points)) < 0.003
    raw = DualModeFrontend(RC, FrontendConfig.from_dict({"fusion": {"compensate_burst_offset": False}}))
    off = mean_offset(raw.process(_cubes(np.random.default_rng(2), long_t, short_t, snr_db=40.0)).points)
    np.testing.assert_allclose(off, -v * dt, atol=0.003)  # uncompensated: the 15 mm shift


def test_stationary_flags_and_ego_velocity_of_a_synthetic_scene():
    rng = np.random.default_rng(3)
    v = np.array([0.8, -0.1])
    long_t, _ = _static_scene(v, 12, rng, 0.0, max_range=18.0, fov_deg=18.0)
    short_t, _ = _static_scene(v, 16, rng, RC.short.burst_offset_s)
    mover = (4.0, 1.5, 10.0)  # receding while the world approaches
    scan = FE.process(_cubes(rng, np.vstack([long_t, mover]), np.vstack([short_t, mover])))
    assert np.linalg.norm(scan.ego_velocity - v) < 0.02
    assert scan.ego_velocity_cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(scan.ego_velocity_cov) > 0)
    m = scan.points[np.abs(scan.points["radial_velocity"] - 1.5) < 0.2]
    assert m.size >= 1 and not m["stationary"].any()
    assert scan.points["stationary"].mean() > 0.9


@pytest.mark.parametrize(
    "cubes,match",
    [
        ({"long": np.zeros((8, 128, 255), np.complex64)}, r"long cube: shape"),
        ({"short": np.zeros((4, 256, 256), np.float64)}, r"short cube: dtype"),
        ({"short": np.zeros((4, 256, 256), np.int16)}, r"short cube: dtype"),
        ({"medium": np.zeros((8, 128, 256), np.complex64)}, r"unknown radar mode 'medium'"),
        ({"long": [[1, 2]]}, r"long cube: expected a numpy array"),
    ],
)
def test_bad_input_is_one_clear_value_error(cubes, match):
    with pytest.raises(ValueError, match=match):
        FE.process(cubes)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_samples_are_named(bad):
    c = np.zeros(RC.short.cube_shape, np.complex64)
    c[1, 2, 3] = bad
    with pytest.raises(ValueError, match="short cube: contains " + ("NaN" if np.isnan(bad) else "Inf")):
        FE.process({"short": c})


def test_config_sections_are_partial_and_strict():
    cfg = FrontendConfig.from_dict({"cfar": {"pfa": 1e-4}, "angle": {"method": "capon"}})
    assert cfg.cfar.pfa == 1e-4 and cfg.cfar.train_range == FrontendConfig().cfar.train_range
    assert cfg.with_overrides({"cfar": {"kind": "os"}}).cfar.pfa == 1e-4
    with pytest.raises(pydantic.ValidationError, match="pfaa"):
        FrontendConfig.from_dict({"cfar": {"pfaa": 1e-4}})
    with pytest.raises(pydantic.ValidationError):
        FrontendConfig.from_dict({"angle": {"method": "esprit"}})
    FrontendConfig.model_validate(cfg.model_dump())  # round trip (config.yaml)


def test_corridor_stretch_against_ground_truth():
    """A stretch of the simulated corridor with the person crossing (it passes straight ahead,
    where one frame's Doppler cannot see it move): ego-velocity error RMS under 0.05 m/s, 95 %
    of static points kept and 95 % of mover points removed (the whole-run figures are in
    bench/bench_frontend.py)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    try:
        import bench_frontend as bf
    finally:
        sys.path.pop(0)
    sc = bf.score_corridor(list(range(404, 446)))  # consecutive frames with their times: mover memory on
    assert sc["accepted"] == sc["frames"]
    assert sc["ego_rms_mps"] < 0.05
    assert sc["static_kept"] >= 0.95
    assert sc["mover_points"] >= 60 and sc["mover_removed"] >= 0.95


def test_one_mode_alone_and_random_scenes_never_raise():
    rng = np.random.default_rng(7)
    only_long = FE.process({"long": _cubes(rng, [(6.0, 0.3, 5.0)])["long"]})
    assert only_long.points.size >= 1 and set(only_long.points["mode"]) == {"long"}
    for _ in range(4):  # random clutter: any scan (possibly empty, possibly rejected) is valid
        n = int(rng.integers(0, 40))
        t = np.column_stack([rng.uniform(0.1, 25, n), rng.uniform(-15, 15, n), rng.uniform(-90, 90, n)])
        scan = FE.process(_cubes(rng, t, t, snr_db=float(rng.uniform(0, 50))))
        assert scan.points.dtype == POINT_DTYPE
        assert np.all(np.abs(np.degrees(scan.points["azimuth"][scan.points["mode"] == "long"])) <= RC.long.fov_deg)
        assert np.all(scan.points["range"] <= RC.long.max_range_m)
        assert (scan.ego_velocity is None) == (scan.ego_velocity_cov is None)
