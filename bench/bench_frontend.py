"""Front-end benchmark: speed as a ratio to the bare 2D FFT, and accuracy on the simulated corridor.

Everything is measured in the same run:

- speed: per corridor frame, the whole front-end (both modes, all steps, ``DualModeFrontend.process``)
  against one bare ``scipy.fft.fft2`` (complex64, one worker) of the same two cubes, interleaved,
  medians over the repetitions; also against the 50 ms frame period;
- ego-velocity error against the ground truth (the radar velocity in the radar frame follows from
  the robot's twist and the mount lever arm), RMS of |v_est - v_true| over the scored frames, and
  the mean error (a bias the RMS hides, which the EKF's wheel-scale state absorbs);
- stationary/moving classification against the simulator's labels: each point is matched to the
  nearest scatterer of its mode (``both``: of either mode) within 0.3 m whose radial velocity is
  within half a Doppler bin (a person walking next to the wall is 0.1 m from wall scatterers; the
  velocity gate attributes a detection to the reflector that made it). Static = labels static and
  object; share of mover points removed, share of static points kept, ghosts removed (info). The
  frames are processed in order with their times, so the front-end's mover memory (a person
  crossing straight ahead has the Doppler of the static world there) links consecutive frames;
  the one-frame-Doppler figures are printed beside them.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import scipy.fft
from rows import make_rows
from scipy.spatial import cKDTree

from radarslam.datasets import open_log
from radarslam.datasets.scenario import builtin_scenario
from radarslam.frontend import DualModeFrontend
from radarslam.types import LABEL_GHOST, LABEL_MOVER, LABEL_OBJECT, LABEL_STATIC


def true_radar_velocity(log, t: float) -> np.ndarray:
    """(2,) radar velocity in the radar frame at time t from the simulator's truth."""
    _, yaw, vel = log.radar_state(t)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1]])


def match_labels(points: np.ndarray, scatterers: np.ndarray, vres_mps: float, radius_m: float = 0.3) -> np.ndarray:
    """(N,) label of the scatterer each point comes from, -1 when none matches."""
    out = np.full(points.size, -1, dtype=int)
    for mode in np.unique(points["mode"]):
        sel = np.nonzero(points["mode"] == mode)[0]
        sc = scatterers if mode == "both" else scatterers[scatterers["mode"] == mode]
        if sc.size == 0:
            continue
        tree = cKDTree(np.column_stack([sc["x"], sc["y"]]))
        cand = tree.query_ball_point(np.column_stack([points["x"][sel], points["y"][sel]]), r=radius_m)
        for i, c in zip(sel, cand):
            if not c:
                continue
            c = np.asarray(c)
            ok = np.abs(sc["radial_velocity"][c] - points["radial_velocity"][i]) <= vres_mps / 2
            if not ok.any():
                continue
            c = c[ok]
            d = np.hypot(sc["x"][c] - points["x"][i], sc["y"][c] - points["y"][i])
            out[i] = sc["label"][c[np.argmin(d)]]
    return out


def score_corridor(frames: list[int], fe: DualModeFrontend | None = None, log=None, temporal: bool = True) -> dict:
    """Ego-velocity and classification figures of the front-end on corridor frames.

    ``temporal``: pass the frame times, so that the front-end's mover memory links consecutive
    frames (False: every frame classified by its own Doppler alone)."""
    log = log or open_log(builtin_scenario("corridor"))
    fe = fe or DualModeFrontend(log.radar_config)
    vres = log.radar_config.long.velocity_resolution_mps
    errs, truth, n_rej = [], [], 0
    counts = {"static": [0, 0], "mover": [0, 0], "ghost": [0, 0]}
    n_pts = n_unmatched = 0
    for i in frames:
        fr = log.frame(int(i))
        scan = fe.process(fr.cubes, t_s=fr.t if temporal else None)
        if scan.ego_velocity is None:
            n_rej += 1
        else:
            truth.append(true_radar_velocity(log, fr.t))
            errs.append(scan.ego_velocity - truth[-1])
        lab = match_labels(scan.points, fr.scatterers, vres)
        st = scan.points["stationary"]
        n_pts += scan.points.size
        n_unmatched += int((lab < 0).sum())
        for name, mask in (
            ("static", (lab == LABEL_STATIC) | (lab == LABEL_OBJECT)),
            ("mover", lab == LABEL_MOVER),
            ("ghost", lab == LABEL_GHOST),
        ):
            counts[name][0] += int(mask.sum())
            counts[name][1] += int((mask & st).sum())
    e = np.asarray(errs).reshape(-1, 2)
    return {
        "frames": len(frames),
        "accepted": len(errs),
        "rejected": n_rej,
        "ego_rms_mps": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan"),
        "ego_rms_x_mps": float(np.sqrt(np.mean(e[:, 0] ** 2))) if len(e) else float("nan"),
        "ego_rms_y_mps": float(np.sqrt(np.mean(e[:, 1] ** 2))) if len(e) else float("nan"),
        # mean error: a bias the RMS hides, and what the EKF's wheel-scale state absorbs
        "ego_bias_mps": e.mean(axis=0) if len(e) else np.full(2, np.nan),
        "ego_bias_rel": float(e[:, 0].mean() / np.mean(np.asarray(truth)[:, 0])) if len(e) else float("nan"),
        "points_per_frame": n_pts / max(len(frames), 1),
        "unmatched_share": n_unmatched / max(n_pts, 1),
        "static_points": counts["static"][0],
        "static_kept": counts["static"][1] / max(counts["static"][0], 1),
        "mover_points": counts["mover"][0],
        "mover_removed": 1.0 - counts["mover"][1] / max(counts["mover"][0], 1),
        "ghost_points": counts["ghost"][0],
        "ghost_removed": 1.0 - counts["ghost"][1] / max(counts["ghost"][0], 1),
    }


def corridor_frames(quick: bool) -> list[int]:
    """The person crosses at t = 20..22.8 s (frames 400..456): densely there, sparse elsewhere."""
    if quick:
        return list(range(398, 462, 4)) + list(range(0, 1500, 150))
    return list(range(396, 464)) + list(range(0, 1500, 15))


def speed(log, fe: DualModeFrontend, frames: list[int], reps: int) -> dict:
    """Interleaved timings. The machine is shared, so the ratio uses this process's CPU time
    (``time.process_time``: waiting for a core does not count); wall-clock ratio as well."""
    cubes = [log.frame(int(i)).cubes for i in frames]
    for c in cubes[:2]:  # warm caches
        fe.process(c)
    t_fft, t_np, t_fe, w_fft, w_fe = [], [], [], [], []
    step_sums: dict[str, list[float]] = {}
    clock = time.process_time
    for _ in range(reps):
        for c in cubes:
            w0, t0 = time.perf_counter(), clock()
            for z in c.values():
                scipy.fft.fft2(z, axes=(1, 2), workers=1)
            w1, t1 = time.perf_counter(), clock()
            scan = fe.process(c)
            w2, t2 = time.perf_counter(), clock()
            for z in c.values():
                np.fft.fft2(z, axes=(1, 2))
            t3 = clock()
            t_fft.append(t1 - t0)
            t_fe.append(t2 - t1)
            t_np.append(t3 - t2)
            w_fft.append(w1 - w0)
            w_fe.append(w2 - w1)
            for k, v in scan.stats.items():
                if k.endswith("_ms"):
                    step_sums.setdefault(k, []).append(v)
    fft_ms = 1e3 * statistics.median(t_fft)
    fe_ms = 1e3 * statistics.median(t_fe)
    return {
        "fft_ms": fft_ms,
        "numpy_fft_ms": 1e3 * statistics.median(t_np),
        "frontend_ms": fe_ms,
        "ratio": fe_ms / fft_ms,
        "wall_fft_ms": 1e3 * statistics.median(w_fft),
        "wall_frontend_ms": 1e3 * statistics.median(w_fe),
        "wall_ratio": statistics.median(w_fe) / statistics.median(w_fft),
        "steps": {k: statistics.median(v) for k, v in step_sums.items()},
    }


def physics(fe: DualModeFrontend, quick: bool) -> list[dict]:
    """Angle RMSE at 20 dB over each FOV (two SNR definitions) and CFAR false-alarm ratios."""
    from radarslam.frontend.cfar import Cfar
    from radarslam.radar import synthesize_cube

    rows = []
    rng = np.random.default_rng(0)
    for name, proc in fe.modes.items():
        mode = proc.mode
        wr, wd = proc.rd.w_range, proc.rd.w_doppler
        loss = np.prod([w.sum() ** 2 / (w.size * (w**2).sum()) for w in (wr, wd)])
        # single-snapshot Cramer-Rao bound of the real array: var(u) = 1 / (2 snr sum (k d - mean)^2)
        kd = 2 * np.pi * np.asarray(mode.virtual_positions_m) / mode.wavelength_m
        grid = np.radians(np.linspace(-mode.fov_deg + 1, mode.fov_deg - 1, 200))
        for label, scale in (("peak-cell SNR after the windowed FFT", loss), ("integrated SNR without window", 1.0)):
            snr_cell = 100.0 * loss / scale
            crb = np.sqrt(1.0 / (2 * snr_cell * np.sum((kd - kd.mean()) ** 2))) / np.cos(grid)
            errs, missed = [], 0
            for th in np.tile(np.linspace(-mode.fov_deg + 1, mode.fov_deg - 1, 24 if quick else 40), 1 if quick else 3):
                R = rng.uniform(1.5, mode.max_range_m - 1.0)
                A = np.sqrt(100.0 / (mode.n_samples * mode.n_chirps_per_tx * scale)) * np.exp(2j * np.pi * rng.random())
                pts = fe.mode_products(name, synthesize_cube(mode, [R], [0.5], [np.radians(th)], [A], rng)).points
                near = pts[np.abs(pts["range"] - R) < mode.range_bin_m] if pts.size else pts
                if near.size:
                    errs.append(float(np.min(np.abs(np.degrees(near["azimuth"]) - th))))
                else:
                    missed += 1  # e.g. 59 deg estimated beyond the 60 deg FOV edge: dropped
            rows.append(
                {
                    "bench": "frontend",
                    "figure": (
                        f"{name}: angle RMSE over the FOV at 20 dB {label} ({len(errs)} found, {missed} "
                        "not reported; goal < 0.5)"
                    ),
                    "value": round(float(np.sqrt(np.mean(np.square(errs)))), 3),
                    "unit": "deg",
                }
            )
            rows.append(
                {
                    "bench": "frontend",
                    "figure": f"{name}: Cramer-Rao bound, RMS over the FOV, same SNR (physics floor)",
                    "value": round(float(np.degrees(np.sqrt(np.mean(crb**2)))), 3),
                    "unit": "deg",
                }
            )
        pfa = 1e-4
        cfg = fe.config.with_overrides({"cfar": {"pfa": pfa}})
        cfar = Cfar(cfg.cfar, mode.n_virtual, wr, wd)
        alarms = cells = 0
        for _ in range(4 if quick else 12):
            pw = proc.rd.power(proc.rd.spectrum(synthesize_cube(mode, [], [], [], [], rng)))
            alarms += int(cfar.false_alarm_mask(pw).sum())
            cells += pw.size
        rows.append(
            {
                "bench": "frontend",
                "figure": f"{name}: CFAR measured / configured false-alarm rate (pfa 1e-4; goal within 0.5..2)",
                "value": round(alarms / cells / pfa, 3),
                "unit": "x",
            }
        )
    return rows


def speed_rows(log, fe, quick: bool) -> list[dict]:
    """The front-end's cost against the bare 2D FFT, whole and per step."""
    rows = []
    sp = speed(
        log, fe, [100, 420, 700, 1100] if quick else [50, 250, 420, 440, 600, 800, 1000, 1200, 1400], 3 if quick else 10
    )
    period_ms = 1e3 * log.radar_config.frame_period_s
    rows += make_rows(
        "frontend",
        [
            ("bare scipy.fft fft2 of both cubes (complex64, 1 worker), CPU time", round(sp["fft_ms"], 3), "ms"),
            ("numpy.fft fft2 of both cubes / scipy.fft", round(sp["numpy_fft_ms"] / sp["fft_ms"], 2), "x"),
            ("whole front-end per frame (both modes, all steps), CPU time", round(sp["frontend_ms"], 3), "ms"),
            ("front-end / bare 2D FFT, CPU time (goal <= 3)", round(sp["ratio"], 2), "x"),
            ("front-end / bare 2D FFT, wall clock (shared machine)", round(sp["wall_ratio"], 2), "x"),
            ("frame period / front-end CPU time (goal >= 5, stretch 10)", round(period_ms / sp["frontend_ms"], 2), "x"),
        ],
    )
    for k in (
        "long_fft_ms",
        "long_cfar_ms",
        "long_angle_ms",
        "long_doppler_ms",
        "short_fft_ms",
        "short_cfar_ms",
        "short_angle_ms",
        "short_doppler_ms",
        "ego_velocity_ms",
    ):
        if k in sp["steps"]:
            rows.append(
                {
                    "bench": "frontend",
                    "figure": f"step {k[:-3]} / bare 2D FFT (wall clock)",
                    "value": round(sp["steps"][k] / sp["wall_fft_ms"], 3),
                    "unit": "x",
                }
            )
    return rows


def corridor_rows(log, fe, quick: bool) -> list[dict]:
    """Ego-velocity, mover and ghost removal on the corridor against the simulator's truth."""
    sc = score_corridor(corridor_frames(quick), fe, log)
    sc1 = score_corridor(corridor_frames(quick), fe, log, temporal=False)
    return make_rows(
        "frontend",
        [
            (
                f"corridor ego-velocity error RMS ({sc['accepted']}/{sc['frames']} frames accepted; goal < 0.05)",
                round(sc["ego_rms_mps"], 4),
                "m/s",
            ),
            (
                "corridor ego-velocity error RMS, v_x / v_y",
                f"{sc['ego_rms_x_mps']:.4f} / {sc['ego_rms_y_mps']:.4f}",
                "m/s",
            ),
            (
                "corridor ego-velocity mean error (bias), v_x / v_y",
                f"{sc['ego_bias_mps'][0]:+.4f} / {sc['ego_bias_mps'][1]:+.4f}",
                "m/s",
            ),
            (
                "corridor ego-velocity bias, mean v_x error / mean true v_x (goal |.| < 0.005)",
                f"{100 * sc['ego_bias_rel']:+.2f}",
                "%",
            ),
            (
                f"corridor mover points removed ({sc['mover_points']} points; goal >= 0.95)",
                round(sc["mover_removed"], 4),
                "share",
            ),
            (
                f"corridor static points kept ({sc['static_points']} points; goal >= 0.95)",
                round(sc["static_kept"], 4),
                "share",
            ),
            (
                "corridor mover points removed / static kept by one-frame Doppler alone (no frame times: "
                "no mover memory; info)",
                f"{sc1['mover_removed']:.4f} / {sc1['static_kept']:.4f}",
                "share",
            ),
            (
                f"corridor ghost points removed ({sc['ghost_points']} points; info)",
                round(sc["ghost_removed"], 4),
                "share",
            ),
            (
                "corridor points per frame / unmatched share",
                f"{sc['points_per_frame']:.1f} / {sc['unmatched_share']:.3f}",
                "",
            ),
        ],
    )


def loop_and_gain_rows(fe, quick: bool) -> list[dict]:
    """The loop's ego-velocity while turning (info) and the interpolation matrices' noise gain."""
    rows = []
    if not quick:  # turns in place: lateral radar velocity from the lever arm
        loop = open_log(builtin_scenario("loop"))
        sl = score_corridor(list(range(0, len(loop), len(loop) // 60)), DualModeFrontend(loop.radar_config), loop)
        rows.append(
            {
                "bench": "frontend",
                "figure": f"loop ego-velocity error RMS ({sl['accepted']}/{sl['frames']} frames; info)",
                "value": round(sl["ego_rms_mps"], 4),
                "unit": "m/s",
            }
        )
        rows.append(
            {
                "bench": "frontend",
                "figure": "loop static points kept (info)",
                "value": round(sl["static_kept"], 4),
                "unit": "share",
            }
        )
    for m, g in fe.interpolation_noise_gain().items():
        rows.append(
            {
                "bench": "frontend",
                "figure": f"{m}: worst noise-power gain of the interpolation matrices (info)",
                "value": round(g, 3),
                "unit": "x",
            }
        )
    return rows


def run(quick: bool = False) -> list[dict]:
    log = open_log(builtin_scenario("corridor"))
    fe = DualModeFrontend(log.radar_config)
    return (
        speed_rows(log, fe, quick) + corridor_rows(log, fe, quick) + loop_and_gain_rows(fe, quick) + physics(fe, quick)
    )


if __name__ == "__main__":
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    import sys

    for row in run(quick="--quick" in sys.argv):
        print(f"{row['figure']:<80} {row['value']} {row['unit']}")
