"""Simulator benchmark: ADC synthesis cost per frame as a ratio to plain FFTs of the same cubes.

Everything is measured in the same run on the built-in corridor scenario: per sampled frame, one
``scipy.fft.fft2`` of each mode's cube (the reference), the synthesis of both cubes incl. noise
(NUFFT and GEMM paths), and a whole frame (geometry, odometry, both cubes). Per frame the best
of a few interleaved repetitions (the machine is shared), then the median over the frames.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import scipy.fft
from rows import make_rows

from radarslam.datasets.scenario import builtin_scenario, load_scenario
from radarslam.datasets.simulator import Simulator
from radarslam.radar import (
    SPEED_OF_LIGHT_MPS,
    RadarConfig,
    amplitude_from_radar_equation,
    beam_power_gain,
    synthesize_cube,
)


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _cpu(fn) -> float:
    """Process CPU time: less disturbed than wall time by the other users of a shared machine."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def run(quick: bool = False) -> list[dict]:
    sim = Simulator(load_scenario(builtin_scenario("corridor")))
    n = 4 if quick else 10
    frames = np.linspace(0, len(sim) - 1, n).astype(int)
    cfg = sim.radar_config
    zeros = {m: np.zeros(mode.cube_shape, dtype=np.complex64) for m, mode in cfg.modes.items()}
    rng = np.random.default_rng(0)
    fft_s, nufft_s, gemm_s, frame_s = [], [], [], []
    cpu_fft_s, cpu_frame_s, cpu_synth_s = [], [], []
    counts = {m: [] for m in cfg.modes}
    for i in frames:
        sc = sim.frame(int(i)).scatterers  # warm and get this frame's scatterers
        per_mode = {m: sc[sc["mode"] == m] for m in cfg.modes}
        for m, s in per_mode.items():
            counts[m].append(len(s))

        def synth(method: str, per_mode=per_mode) -> None:
            for m, s in per_mode.items():
                synthesize_cube(
                    cfg.mode(m), s["range"], s["radial_velocity"], s["azimuth"], s["amplitude"], rng=rng, method=method
                )

        # the machine is shared: per frame, the best of a few interleaved repetitions
        reps = 2 if quick else 3
        best = [
            min(x)
            for x in zip(
                *[
                    (
                        sum(_timed(lambda z=z: scipy.fft.fft2(z)) for z in zeros.values()),
                        _timed(lambda: synth("nufft")),
                        _timed(lambda: synth("gemm")),
                        _timed(lambda i=i: sim.frame(int(i))),
                    )
                    for _ in range(reps)
                ]
            )
        ]
        for acc, value in zip((fft_s, nufft_s, gemm_s, frame_s), best):
            acc.append(value)
        cpu_best = [
            min(x)
            for x in zip(
                *[
                    (
                        sum(_cpu(lambda z=z: scipy.fft.fft2(z)) for z in zeros.values()),
                        _cpu(lambda i=i: sim.frame(int(i))),
                        _cpu(lambda: synth("nufft")),
                    )
                    for _ in range(reps)
                ]
            )
        ]
        cpu_fft_s.append(cpu_best[0])
        cpu_frame_s.append(cpu_best[1])
        cpu_synth_s.append(cpu_best[2])
    fft_t = statistics.median(fft_s)
    nufft_t = statistics.median(nufft_s)
    gemm_t = statistics.median(gemm_s)
    frame_t = statistics.median(frame_s)
    rows = make_rows(
        "sim",
        [
            ("synthesis both modes / fft2 both cubes (nufft)", nufft_t / fft_t, "x"),
            ("synthesis both modes / fft2 both cubes (gemm)", gemm_t / fft_t, "x"),
            ("gemm / nufft synthesis", gemm_t / nufft_t, "x"),
            ("whole frame / fft2 both cubes", frame_t / fft_t, "x"),
            ("whole frame / frame period (50 ms)", frame_t / cfg.frame_period_s, "x"),
            ("synthesis both modes (nufft)", nufft_t * 1e3, "ms"),
            ("whole frame", frame_t * 1e3, "ms"),
            ("fft2 both cubes (reference)", fft_t * 1e3, "ms"),
            ("frames per second (with cubes)", 1.0 / frame_t, "1/s"),
            (
                "whole frame / fft2 both cubes (CPU time)",
                statistics.median(cpu_frame_s) / statistics.median(cpu_fft_s),
                "x",
            ),
            ("whole frame (CPU time)", statistics.median(cpu_frame_s) * 1e3, "ms"),
            (
                "synthesis both modes / fft2 both cubes (nufft, CPU time)",
                statistics.median(cpu_synth_s) / statistics.median(cpu_fft_s),
                "x",
            ),
            ("synthesis both modes incl. noise (nufft, CPU time)", statistics.median(cpu_synth_s) * 1e3, "ms"),
        ],
    )
    for m, c in counts.items():
        rows.append(
            {
                "bench": "sim",
                "figure": f"scatterers per frame, {m} mode (median)",
                "value": float(statistics.median(c)),
                "unit": "count",
            }
        )
    return rows + physics_rows()


def _brute_force(mode, R, v, th, A) -> np.ndarray:
    """Eq. (1) of DESIGN.md evaluated sample by sample (tiny configs only)."""
    lam, S, Ts, c = mode.wavelength_m, mode.slope_hz_per_s, 1.0 / mode.sample_rate_hz, SPEED_OF_LIGHT_MPS
    out = np.zeros(mode.cube_shape, dtype=complex)
    n = np.arange(mode.n_samples)
    d = mode.virtual_positions_m
    for m in range(mode.n_virtual):
        for l in range(mode.n_chirps_per_tx):
            t = (l * mode.n_tx + m // mode.n_rx) * mode.chirp_time_s
            for k in range(len(R)):
                cyc = (
                    (2 * S * (R[k] + v[k] * t) / c + 2 * v[k] / lam) * n * Ts
                    + 2 * (R[k] + v[k] * t) / lam
                    + d[m] * np.sin(th[k]) / lam
                )
                out[m, l] += A[k] * np.exp(2j * np.pi * cyc)
    return out


def physics_rows() -> list[dict]:
    """Accuracy figures of the signal model (what tests/test_signal_model.py asserts)."""
    cfg = RadarConfig.default()
    rows = []
    rng = np.random.default_rng(3)
    for name in ("long", "short"):
        mode = cfg.mode(name).replace(n_samples=24, n_chirps_per_tx=16)
        R, v, th = rng.uniform(0.5, 12, 6), rng.uniform(-8, 8, 6), rng.uniform(-1.2, 1.2, 6)
        A = rng.uniform(0.5, 2, 6) * np.exp(1j * rng.uniform(0, 2 * np.pi, 6))
        ref = _brute_force(mode, R, v, th, A)
        for method in ("gemm", "nufft"):
            got = synthesize_cube(mode, R, v, th, A, noise=False, coupling_tol=1e-7, method=method)
            rows.append(
                {
                    "bench": "sim",
                    "figure": f"synthesis vs brute-force Eq. 1, {name}, {method} (max err / sum|A|)",
                    "value": float(np.abs(got - ref).max() / np.abs(A).sum()),
                    "unit": "rel",
                }
            )
    worst = 0.0
    for name, R, az, rcs in (("long", 9.0, 0.0, 1.0), ("long", 15.0, 12.0, 0.5), ("short", 4.0, -30.0, 1.0)):
        mode = cfg.mode(name)
        th = np.radians(az)
        R = round(R / mode.range_bin_m) * mode.range_bin_m
        A = amplitude_from_radar_equation(mode, np.array([R]), np.array([th]), np.array([rcs]))
        snr = []
        for seed in range(4):
            rd = np.fft.fft(
                np.fft.fft(synthesize_cube(mode, [R], [0.0], [th], A, rng=np.random.default_rng(seed))[0], axis=-1),
                axis=-2,
            )
            noise = np.mean(np.abs(rd[mode.n_chirps_per_tx // 4 : 3 * mode.n_chirps_per_tx // 4]) ** 2)
            snr.append(10 * np.log10(np.abs(rd[0, int(round(R / mode.range_bin_m))]) ** 2 / noise))
        expected = (
            mode.snr_at_max_range_db
            + 10 * np.log10(rcs)
            + 40 * np.log10(mode.max_range_m / R)
            + 10 * np.log10(beam_power_gain(mode, th))
        )
        worst = max(worst, abs(float(np.mean(snr)) - expected))
    rows.append(
        {"bench": "sim", "figure": "measured SNR vs radar equation (worst of 3 targets)", "value": worst, "unit": "dB"}
    )
    for name in ("long", "short"):
        max_range = cfg.mode(name).max_range_m
        for frac in (1.1, 0.55):
            rows.append(
                {
                    "bench": "sim",
                    "figure": f"concrete wall at {frac:g} x max range, 50 deg incidence, {name} (per channel)",
                    "value": _wall_snr_db(name, frac * max_range),
                    "unit": "dB",
                }
            )
    return rows


def _wall_snr_db(mode_name: str, distance_m: float) -> float:
    """Excess power over noise of a simulated 2 m concrete wall's cells (as in test_simulator)."""
    from radarslam.datasets.scenario import Scenario

    c = np.array([distance_m + 0.15, 0.0])
    u = np.array([np.cos(np.radians(140)), np.sin(np.radians(140))])
    sc = Scenario.from_dict(
        {
            "name": "wall",
            "floorplan": {"walls": [{"from": (c - u).tolist(), "to": (c + u).tolist()}]},
            "robot": {"segments": [{"wait": 1.0}]},
        },
        source="bench",
    )
    sim = Simulator(sc)
    mode = sim.radar_config.mode(mode_name)
    f = sim.frame(0)
    rd = np.fft.fft(np.fft.fft(f.cubes[mode_name], axis=-1), axis=-2)
    P = np.mean(np.abs(rd) ** 2, axis=0) / (mode.n_samples * mode.n_chirps_per_tx)
    s = f.scatterers[f.scatterers["mode"] == mode_name]
    bins = np.unique(np.round(s["range"] / mode.range_bin_m).astype(int))
    noise = np.mean(P[:, 5 : int((distance_m - 3) / mode.range_bin_m)])
    return float(10 * np.log10(max(np.mean(P[0, bins]) / noise - 1.0, 1e-6)))


if __name__ == "__main__":
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    import sys

    for row in run(quick="--quick" in sys.argv):
        v = row["value"]
        print(f"{row['figure']:<70} {v:10.4g} {row['unit']}" if isinstance(v, float) else row)
