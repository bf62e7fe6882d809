"""Odometry EKF benchmark (issue 4): wheel dead reckoning vs the EKF on the simulated logs.

Figures, all measured in this run, trajectory metrics with evo's own tools (evo is the reference):

- ATE: RMSE of positions after SE(2) alignment (evo's Umeyama on xy, no scale correction);
- RPE 1 m: RMSE of the translation part of the relative pose over every pair 1 m of path apart
  (``metrics.RPE(translation_part, delta=1, delta_unit=meters, all_pairs=True)``);
- final-pose error (no alignment: every estimate starts at the true start pose);
- the wheel scale factor after 30 s, the yaw-rate bias estimate and its 1-sigma;
- the fraction of frames whose pose NEES lies inside the two-sided 95 % chi-square bounds (the
  error is gtsam's Logmap(T_est^-1 T_true), the tangent of the EKF's pose covariance);
- front-end rows: the front-end covariance against the truth (NEES of the 2D ego-velocity) and
  against the filter's innovations (NIS, no truth), the scale's information bounds;
- EKF cost per radar frame as a ratio to the bare range-Doppler FFT of one frame's cubes and to
  the full front-end (``DualModeFrontend.process``) on the same machine.

Radar ego-velocity: the true velocity of the radar frame (simulator twist through the mount) plus
white noise of 0.03 m/s per axis (an early front-end's level; it is now about 3 / 6.5 mm/s in v_x / v_y
with a -0.3 % bias) unless a row says "front-end".

Front-end rows ("ekf/front-end/<scenario>"): the EKF on the ego-velocity and covariance of the
real DSP front-end (``DualModeFrontend.process`` on the simulated cubes of the whole scenario,
the frame's wheel odometry as the RANSAC hint), cached in ``out/bench_cache/`` (the corridor
takes a few minutes, the loop about twice that; ``--refresh-frontend`` re-makes the cache).

"Scale error after 30 s" is printed both ways: the value at t = 30 s and the strict reading, the
largest |error| over all frames with t > 30 s.

``python bench/bench_ekf.py [--quick] [--refresh-frontend]`` prints the rows.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from rows import make_rows
from scipy.stats import chi2

from radarslam.backend.ekf import EkfConfig, EkfRun, OdometryEKF, run_ekf
from radarslam.backend.odometry import integrate_wheel_odometry
from radarslam.geometry import radar_velocity, wrap_angle
from radarslam.types import Frame, OdometrySamples, Trajectory2D

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "scenarios"
RADAR_SIGMA_MPS = 0.03
TRUE_SCALE = 0.02
TRUE_BIAS_DEGPS = 0.1


# ---- inputs from the simulator -------------------------------------------------------------------
def open_sim(name: str, seed: int | None = None, **update):
    """The simulator of ``scenarios/<name>.yaml`` (no cubes), optionally another seed or fields."""
    from radarslam.datasets.scenario import load_scenario
    from radarslam.datasets.simulator import Simulator

    sc = load_scenario(SCENARIOS / f"{name}.yaml")
    if seed is not None:
        update["seed"] = seed
    if update:
        sc = sc.model_copy(update=update)  # typed values only (the scenario is frozen)
    return Simulator(sc, with_cubes=False)


def light_frames(sim, n: int | None = None) -> list[Frame]:
    """Frames with odometry / gyro only (no scatterers: the EKF needs none)."""
    n = len(sim) if n is None else min(n, len(sim))
    return [Frame(index=i, t=float(sim.frame_times_s[i]), odometry=sim.odometry(i), imu=sim.imu(i)) for i in range(n)]


def radar_velocity_truth(sim, times: np.ndarray) -> np.ndarray:
    """(N, 2) true velocity of the radar frame in the radar frame: R_mount^T (v_robot + w x l)."""
    v, w = sim.motion.twist(np.asarray(times, float))
    return radar_velocity((v, np.zeros_like(v)), w, sim.radar_mount).T


def noisy_ego(sim, times, seed: int, sigma=RADAR_SIGMA_MPS):
    rng = np.random.default_rng(seed)
    vr = radar_velocity_truth(sim, times) + rng.normal(0.0, sigma, (len(times), 2))
    cov = np.eye(2) * sigma**2
    return [(v, cov) for v in vr]


def all_odometry(frames) -> OdometrySamples:
    ts = [f.odometry for f in frames if len(f.odometry)]
    if not ts:
        return OdometrySamples()
    return OdometrySamples(*(np.concatenate([getattr(o, k) for o in ts]) for k in ("t", "v_mps", "w_radps")))


def truth_of(sim, n: int) -> Trajectory2D:
    gt = sim.ground_truth
    return Trajectory2D(gt.t[:n], gt.x[:n], gt.y[:n], gt.yaw[:n])


# ---- the real front-end's ego-velocity (cached) ----------------------------------------------------
CACHE = REPO / "out" / "bench_cache"


def _frontend_sources_sha() -> str:
    """Hash of the front-end and radar-model sources: a cache made by other code is reported stale."""
    import hashlib

    h = hashlib.sha1()
    for f in sorted((REPO / "frontend").rglob("*.py")) + [REPO / "radarslam" / "radar.py"]:
        if f.exists():
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


def wheel_hint(frame: Frame, mount) -> np.ndarray | None:
    """Radar-frame velocity predicted from the frame's wheel samples (the RANSAC hint; no truth)."""
    o = frame.odometry
    if o is None or not len(o):
        return None
    return radar_velocity((float(np.mean(o.v_mps)), 0.0), float(np.mean(o.w_radps)), mount)


def frontend_ego_cache(name: str, refresh: bool = False, progress: bool = True) -> dict:
    """(t, v, cov) of ``DualModeFrontend.process`` on every frame of ``scenarios/<name>.yaml``.

    Cubes are synthesised by the simulator (``open_log(..., with_cubes=True)``, serially) and
    processed with the frame's wheel odometry as the RANSAC hint. Cached in
    ``out/bench_cache/ekf_frontend_ego_<name>.npz`` (written atomically); ``v``/``cov`` are NaN
    where the front-end returned no ego-velocity. ``stale`` is True when the front-end sources
    changed since the cache was made (re-run with ``--refresh-frontend``).
    """
    import os

    from tqdm import tqdm

    from radarslam.datasets import open_log
    from radarslam.frontend import DualModeFrontend

    path = CACHE / f"ekf_frontend_ego_{name}.npz"
    sha = _frontend_sources_sha()
    if path.exists() and not refresh:
        d = dict(np.load(path))
        d["stale"] = str(d["frontend_sha"]) != sha
        return d
    log = open_log(SCENARIOS / f"{name}.yaml", with_cubes=True, prefetch=False)
    mount = log.radar_mount if hasattr(log, "radar_mount") else (0.15, 0.0, 0.0)
    fe = DualModeFrontend(log.radar_config) if hasattr(log, "radar_config") else DualModeFrontend()
    ts, vs, covs, fe_s = [], [], [], []
    for frame in tqdm(log, desc=f"front-end {name}", unit="frame", disable=not progress):
        t0 = time.perf_counter()
        scan = fe.process(frame.cubes, hint_velocity_radar_mps=wheel_hint(frame, mount))
        fe_s.append(time.perf_counter() - t0)
        ts.append(frame.t)
        if scan.ego_velocity is None:
            vs.append(np.full(2, np.nan))
            covs.append(np.full((2, 2), np.nan))
        else:
            vs.append(np.asarray(scan.ego_velocity, float)[:2])
            covs.append(np.asarray(scan.ego_velocity_cov, float)[:2, :2])
    d = {
        "t": np.array(ts),
        "v": np.array(vs),
        "cov": np.array(covs),
        "frontend_s": np.array(fe_s),
        "frontend_sha": np.array(sha),
    }
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **d)
    os.replace(tmp, path)
    d["stale"] = False
    return d


def cached_ego_list(d: dict) -> list[tuple[np.ndarray, np.ndarray] | None]:
    return [None if not np.all(np.isfinite(v)) else (v, c) for v, c in zip(d["v"], d["cov"])]


# ---- metrics (evo) -------------------------------------------------------------------------------
def to_evo(traj: Trajectory2D):
    from evo.core.trajectory import PoseTrajectory3D

    z = np.zeros_like(traj.x)
    q = np.column_stack([np.cos(traj.yaw / 2), z, z, np.sin(traj.yaw / 2)])
    return PoseTrajectory3D(
        positions_xyz=np.column_stack([traj.x, traj.y, z]), orientations_quat_wxyz=q, timestamps=traj.t
    )


def evo_metrics(truth: Trajectory2D, est: Trajectory2D) -> dict[str, float]:
    """ATE (SE(2)-aligned RMSE), RPE over 1 m, final position / heading error."""
    import copy

    from evo.core import geometry, metrics, sync

    ref, e = sync.associate_trajectories(to_evo(truth), to_evo(est), max_diff=1e-3)
    aligned = copy.deepcopy(e)
    # SE(2): evo's Umeyama (correct_scale=False) on the xy positions; in 3D a straight corridor
    # is rank-deficient, in the plane one direction suffices
    r2, t2, _ = geometry.umeyama_alignment(e.positions_xyz[:, :2].T, ref.positions_xyz[:, :2].T, False)
    T = np.eye(4)
    T[:2, :2], T[:2, 3] = r2, t2
    aligned.transform(T)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1.0, delta_unit=metrics.Unit.meters, all_pairs=True)
    rpe.process_data((ref, e))
    return {
        "ate_m": float(ape.get_statistic(metrics.StatisticsType.rmse)),
        "rpe_1m_m": float(rpe.get_statistic(metrics.StatisticsType.rmse)),
        "final_m": float(np.hypot(est.x[-1] - truth.x[-1], est.y[-1] - truth.y[-1])),
        "final_deg": float(abs(wrap_angle(est.yaw[-1] - truth.yaw[-1])) * 180 / math.pi),
    }


def _info_only(sigma_post: float, sigma_prior: float) -> float:
    """The 1-sigma the measurements alone would give: 1/s^2 = 1/s_post^2 - 1/s_prior^2."""
    info = 1.0 / sigma_post**2 - 1.0 / sigma_prior**2
    return math.inf if info <= 0 else 1.0 / math.sqrt(info)


def nees_inside(run: EkfRun, truth: Trajectory2D) -> float:
    """Share of frames whose pose NEES lies in the two-sided 95 % bounds; the error is gtsam's
    Logmap(T_est^-1 T_true), the tangent in which the EKF reports its pose covariance."""
    import gtsam

    e = np.array(
        [
            gtsam.Pose2.Logmap(gtsam.Pose2(*a).between(gtsam.Pose2(*b)))
            for a, b in zip(run.trajectory.xyyaw, truth.xyyaw)
        ]
    )
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(run.covariances), e)[1:]
    lo, hi = chi2.ppf([0.025, 0.975], df=3)
    return float(np.mean((nees >= lo) & (nees <= hi)))


def run_case(sim, frames, ego, config: EkfConfig | None = None) -> EkfRun:
    hist = EkfRun(Trajectory2D(*(np.zeros(0),) * 4), np.zeros((0, 3, 3)), {})
    g = sim.ground_truth
    run_ekf(
        frames,
        ego,
        config=config,
        radar_mount=sim.radar_mount,
        start_pose=(g.x[0], g.y[0], g.yaw[0]),
        source=str(sim.path),
        history=hist,
    )
    return hist


# ---- cost ----------------------------------------------------------------------------------------
def _best_of(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def cost_rows(frames, ego, mount, quick: bool) -> list[dict]:
    """EKF cost per radar frame vs the bare 2D FFT of that frame's cubes and the front-end."""
    import scipy.fft

    from radarslam.radar import RadarConfig

    n = min(len(frames), 300 if quick else 1000)

    def ekf_pass():
        ekf = OdometryEKF(EkfConfig(), mount, start_time_s=0.0)
        for f, ev in zip(frames[:n], ego):
            ekf.process_frame_inputs(f.odometry, f.imu, f.t)
            ekf.update_radar_velocity(f.t, *ev)

    t_ekf = _best_of(ekf_pass, 3) / n
    cfg = RadarConfig.default()
    rng = np.random.default_rng(0)
    cubes = {
        name: (rng.normal(size=m.cube_shape) + 1j * rng.normal(size=m.cube_shape)).astype(np.complex64)
        for name, m in cfg.modes.items()
    }

    def fft_pass():
        for c in cubes.values():
            scipy.fft.fft2(c, axes=(1, 2), workers=1)

    t_fft = _best_of(fft_pass, 10)
    rows = make_rows(
        "ekf",
        [
            ("EKF cost per radar frame (wheels 50 Hz + radar update)", t_ekf * 1e3, "ms"),
            ("EKF cost / bare range-Doppler FFT of one frame", t_ekf / t_fft, "ratio"),
        ],
    )
    try:
        from radarslam.frontend import DualModeFrontend

        fe = DualModeFrontend(cfg)
        t_fe = _best_of(lambda: fe.process(cubes), 2 if quick else 3)
        rows.append(
            {
                "bench": "ekf",
                "figure": "EKF cost / front-end (DualModeFrontend.process) of one frame",
                "value": t_ekf / t_fe,
                "unit": "ratio",
            }
        )
    except Exception as exc:  # noqa: BLE001 - the bench reports a missing peer as a row
        rows.append(
            {
                "bench": "ekf",
                "figure": "EKF cost / front-end",
                "value": f"n/a ({type(exc).__name__}: {exc})",
                "unit": "",
            }
        )
    return rows


# ---- the benchmark -------------------------------------------------------------------------------
def scenario_rows(name: str, quick: bool) -> list[dict]:
    """Radar ego-velocity = truth + 0.03 m/s white noise (the front-end rows use the real one)."""
    sim = open_sim(name)
    n = 900 if quick else len(sim)
    frames = light_frames(sim, n)
    truth = truth_of(sim, n)
    ego = noisy_ego(sim, truth.t, seed=1)
    wheel = integrate_wheel_odometry(all_odometry(frames), (truth.x[0], truth.y[0], truth.yaw[0]), truth.t)
    run = run_case(sim, frames, ego)
    mw, me = evo_metrics(truth, wheel), evo_metrics(truth, run.trajectory)
    full = run_case(sim, frames, ego, EkfConfig(correct_pose=True))
    mf = evo_metrics(truth, full.trajectory)
    after = truth.t > 30.0
    scale_err = np.abs(run.scale - TRUE_SCALE)
    k30 = int(np.searchsorted(truth.t, 30.0))
    B = f"ekf/{name}"
    rows = make_rows(
        B,
        [
            (f"frames ({truth.t[-1]:.0f} s); radar = truth + {RADAR_SIGMA_MPS} m/s white noise", float(n), ""),
            ("RPE 1 m wheel odometry", mw["rpe_1m_m"] * 1e3, "mm"),
            ("RPE 1 m EKF", me["rpe_1m_m"] * 1e3, "mm"),
            ("RPE 1 m wheel / EKF (goal >= 3)", mw["rpe_1m_m"] / me["rpe_1m_m"], "ratio"),
            ("RPE 1 m EKF with full pose update (correct_pose=True)", mf["rpe_1m_m"] * 1e3, "mm"),
            ("ATE wheel odometry", mw["ate_m"], "m"),
            ("ATE EKF", me["ate_m"], "m"),
            ("ATE EKF full pose update", mf["ate_m"], "m"),
            ("final position error wheel", mw["final_m"], "m"),
            ("final position error EKF", me["final_m"], "m"),
            ("final heading error wheel", mw["final_deg"], "deg"),
            ("final heading error EKF", me["final_deg"], "deg"),
        ],
    )
    if after.any():
        rows += make_rows(
            B,
            [
                ("scale error at t = 30 s (truth 2 %; goal < 0.3 %)", scale_err[k30] * 100, "%"),
                ("scale error, max |err| over t > 30 s (strict reading)", scale_err[after].max() * 100, "%"),
                ("scale 1-sigma at t = 30 s (white 0.03 m/s: the goal is ~1 sigma)", run.scale_sigma[k30] * 100, "%"),
                ("  against the true speed (with radar_scale_sigma)", run.wheel_scale_sigma[k30] * 100, "%"),
            ],
        )
    rows += make_rows(
        B,
        [
            ("scale error at the end", scale_err[-1] * 100, "%"),
            ("yaw-rate bias estimate at the end (truth 0.1)", run.yaw_rate_bias_radps[-1] * 180 / math.pi, "deg/s"),
            (
                "yaw-rate bias 1-sigma at the end (prior 0.1)",
                run.yaw_rate_bias_sigma_radps[-1] * 180 / math.pi,
                "deg/s",
            ),
            (
                "yaw-rate bias 1-sigma from the radar alone (prior removed)",
                _info_only(
                    run.yaw_rate_bias_sigma_radps[-1], EkfConfig().init_yaw_rate_bias_sigma_degps * math.pi / 180
                )
                * 180
                / math.pi,
                "deg/s",
            ),
            ("frames with pose NEES inside 95 % bounds (goal >= 90 %)", nees_inside(run, truth) * 100, "%"),
            ("radar updates rejected by the gate", float(run.stats["radar_rejected"]), "frames"),
        ],
    )
    if not quick:
        # the same scenario over independent seeds: how typical the figures above are
        ratios, nees_ok, s30 = [], [], []
        for seed in range(1, 6):
            s = open_sim(name, seed=seed)
            fr = light_frames(s)
            tr = truth_of(s, len(s))
            ev = noisy_ego(s, tr.t, seed=100 + seed)
            wh = integrate_wheel_odometry(all_odometry(fr), (tr.x[0], tr.y[0], tr.yaw[0]), tr.t)
            r = run_case(s, fr, ev)
            ratios.append(evo_metrics(tr, wh)["rpe_1m_m"] / evo_metrics(tr, r.trajectory)["rpe_1m_m"])
            nees_ok.append(nees_inside(r, tr))
            s30.append(abs(r.scale[int(np.searchsorted(tr.t, 30.0))] - TRUE_SCALE))
        rows += make_rows(
            B,
            [
                ("5 seeds: RPE ratio wheel / EKF, min", min(ratios), "ratio"),
                ("5 seeds: RPE ratio wheel / EKF, mean", float(np.mean(ratios)), "ratio"),
                ("5 seeds: scale error at 30 s, max", max(s30) * 100, "%"),
                ("5 seeds: NEES inside 95 % bounds, min", min(nees_ok) * 100, "%"),
            ],
        )
    return rows


def no_wheel_rows(quick: bool) -> list[dict]:
    """Gyro + radar only: smoke_gyro as shipped, and the corridor with the wheels off and a gyro."""
    from radarslam.datasets.scenario import ImuSpec

    rows = []
    cases = [("smoke_gyro", open_sim("smoke_gyro"))]
    cases.append(
        (
            "corridor, wheels off, gyro",
            open_sim("corridor", wheel_odometry=False, imu=ImuSpec(rate=100, yaw_rate_bias=0.05, yaw_rate_sigma=0.2)),
        )
    )
    for label, sim in cases:
        n = min(len(sim), 600) if quick else len(sim)
        frames = light_frames(sim, n)
        truth = truth_of(sim, n)
        ego = noisy_ego(sim, truth.t, seed=2)
        run = run_case(sim, frames, ego, EkfConfig(use_wheels=False))
        m = evo_metrics(truth, run.trajectory)
        B = "ekf/no-wheels"
        rows += make_rows(
            B,
            [
                (f"{label}: ATE EKF (gyro + radar)", m["ate_m"], "m"),
                (f"{label}: final position error", m["final_m"], "m"),
                (f"{label}: NEES inside 95 % bounds", nees_inside(run, truth) * 100, "%"),
            ],
        )
    return rows


def _ego_nees(err: np.ndarray, covs: np.ndarray) -> float:
    """Mean 2-dof NEES of ego-velocity errors (N, 2) under covariances (N, 2, 2); 2 if calibrated."""
    return float(np.mean(np.einsum("ni,nij,nj->n", err, np.linalg.inv(covs), err)))


def radar_nis(sim, frames, ego, config: EkfConfig) -> tuple[float, float, float]:
    """Mean NIS of the radar updates (2 dof) and its per-axis parts y_i^2 / S_ii (1 each): the
    filter's own innovations, no ground truth; the calibration check of the radar covariance."""
    g = sim.ground_truth
    ekf = OdometryEKF(config, sim.radar_mount, (g.x[0], g.y[0], g.yaw[0]), start_time_s=0.0)
    ys, Ss = [], []
    for f, ev in zip(frames, ego):
        ekf.process_frame_inputs(f.odometry, f.imu)
        if ev is None:
            ekf.update_radar_velocity(f.t, None)
            continue
        ekf.update_radar_velocity(f.t, *ev)
        y, S = ekf.last_radar_innovation
        ys.append(y)
        Ss.append(S)
    y, S = np.array(ys), np.array(Ss)
    return _ego_nees(y, S), float(np.mean(y[:, 0] ** 2 / S[:, 0, 0])), float(np.mean(y[:, 1] ** 2 / S[:, 1, 1]))


def scale_information_bound(frames, ego, v_true, cfg: EkfConfig) -> tuple[float, float]:
    """Cramer-Rao 1-sigma of the wheel scale from wheel and radar speeds over the given frames.

    The scale is seen through v_wheel / v_radar - 1 at the radar frame times: each frame gives
    v^2 / (R_xx + sigma_w^2 / n) of information, R_xx the EKF's radar variance along boresight
    (straight mount), sigma_w the wheel speed noise, n = 1 when only the wheel sample held at the
    frame time counts (the EKF's model: the speed may step at every wheel sample) and n = the
    frame's wheel samples when the speed is taken constant over the frame.
    """
    sw2 = cfg.wheel_speed_sigma_mps**2
    held = avg = 0.0
    for f, ev, v in zip(frames, ego, v_true):
        if ev is None or v <= 0.0:
            continue
        rxx = cfg.radar_cov_scale * float(ev[1][0, 0]) + cfg.radar_sigma_floor_mps**2
        held += v * v / (rxx + sw2)
        avg += v * v / (rxx + sw2 / max(1, len(f.odometry)))
    return 1.0 / math.sqrt(held), 1.0 / math.sqrt(avg)


def _config_rows(B: str, label: str, cfg: EkfConfig, sim, frames, ego, truth: Trajectory2D, mw: dict) -> list[dict]:
    """The EKF with ``cfg`` on the front-end's ego-velocity: NIS, gate, scale error and its
    bounds at 30 s, RPE/ATE against the wheels, yaw-rate bias, NEES."""
    L = f"[{label}] "
    v_true, _ = sim.motion.twist(truth.t)
    k30 = int(np.searchsorted(truth.t, 30.0))
    after = truth.t > 30.0
    run = run_case(sim, frames, ego, cfg)
    me = evo_metrics(truth, run.trajectory)
    serr = run.scale - TRUE_SCALE
    nis, nis_x, nis_y = radar_nis(sim, frames, ego, cfg)
    # is the scale random walk too loose? the same filter without it, over 0..30 s
    rw0 = run_case(sim, frames[: k30 + 1], ego[: k30 + 1], cfg.model_copy(update={"scale_rw_sigma": 0.0}))
    crb_held, crb_avg = scale_information_bound(frames[: k30 + 1], ego[: k30 + 1], v_true[: k30 + 1], cfg)
    return make_rows(
        B,
        [
            (L + "radar NIS mean (2 dof; per axis x, y: 1 each)", f"{nis:.2f} ({nis_x:.2f}, {nis_y:.2f})", ""),
            (
                L + "radar updates accepted / rejected by the gate",
                f"{run.stats['radar_accepted']} / {run.stats['radar_rejected']}",
                "frames",
            ),
            (L + "scale error at t = 30 s (goal < 0.3 %)", abs(serr[k30]) * 100, "%"),
            (
                L + "scale error, max |err| over t > 30 s (strict reading; goal < 0.3 %)",
                float(np.abs(serr[after]).max() * 100),
                "%",
            ),
            (L + "scale error at the end", abs(serr[-1]) * 100, "%"),
            (
                L + "scale 1-sigma at 30 s (filter: the ratio to the radar's speed)",
                float(run.scale_sigma[k30] * 100),
                "%",
            ),
            (
                L + "  against the true speed (with the radar's own scale error)",
                float(run.wheel_scale_sigma[k30] * 100),
                "%",
            ),
            (L + "scale 1-sigma at 30 s with no scale random walk", float(rw0.scale_sigma[-1] * 100), "%"),
            (L + "scale information bound at 30 s, one wheel sample per radar frame", crb_held * 100, "%"),
            (L + "scale information bound at 30 s, all wheel samples of a frame", crb_avg * 100, "%"),
            (L + "RPE 1 m wheel / EKF (goal >= 3)", mw["rpe_1m_m"] / me["rpe_1m_m"], "ratio"),
            (L + "ATE wheel / EKF", f"{mw['ate_m']:.3f} / {me['ate_m']:.3f}", "m"),
            (L + "final position error wheel / EKF", f"{mw['final_m']:.3f} / {me['final_m']:.3f}", "m"),
            (
                L + "yaw-rate bias at the end +- 1-sigma (truth 0.1)",
                f"{run.yaw_rate_bias_radps[-1] * 180 / math.pi:.3f} +- "
                f"{run.yaw_rate_bias_sigma_radps[-1] * 180 / math.pi:.3f}",
                "deg/s",
            ),
            (L + "frames with pose NEES inside 95 % bounds", nees_inside(run, truth) * 100, "%"),
        ],
    )


def _default_configs(default: EkfConfig) -> dict[str, EkfConfig]:
    """The filter variants the front-end rows compare."""
    # the radar covariance calibrated from the filter's own innovations (no ground truth):
    # without the floor the lateral NIS is 1.8-1.9 on both scenarios, i.e. the front-end
    # reports about half the variance of v_y; scale 2 with a 1 mm/s floor brings both axes near 1
    return {
        "defaults": default,
        "NIS-calibrated: radar_cov_scale 2, floor 1 mm/s": default.model_copy(
            update={"radar_cov_scale": 2.0, "radar_sigma_floor_mps": 0.001}
        ),
        "radar_scale_sigma 0 (radar speed taken as exact)": default.model_copy(update={"radar_scale_sigma": 0.0}),
    }


def frontend_rows(
    name: str, quick: bool, refresh: bool = False, configs: dict[str, EkfConfig] | None = None
) -> list[dict]:
    """The EKF on the real front-end's ego-velocity (DualModeFrontend.process on the simulated
    cubes of the whole scenario, cached): front-end calibration, scale factor, RPE, NEES."""
    B = f"ekf/front-end/{name}"
    path = CACHE / f"ekf_frontend_ego_{name}.npz"
    if quick and not path.exists() and not refresh:
        return make_rows(B, [("front-end rows", "n/a (no cache; run without --quick once)", "")])
    d = frontend_ego_cache(name, refresh=refresh)
    sim = open_sim(name)
    n = len(d["t"])
    frames = light_frames(sim, n)
    truth = truth_of(sim, n)
    if not np.allclose(truth.t, d["t"]):
        raise RuntimeError(f"{path}: frame times do not match scenarios/{name}.yaml; re-run with --refresh-frontend")
    ego = cached_ego_list(d)
    got = np.array([e is not None for e in ego])
    vr = radar_velocity_truth(sim, truth.t)
    err = d["v"][got] - vr[got]
    cov = d["cov"][got]
    v_true, _ = sim.motion.twist(truth.t)
    wheel = integrate_wheel_odometry(all_odometry(frames), (truth.x[0], truth.y[0], truth.yaw[0]), truth.t)
    mw = evo_metrics(truth, wheel)
    default = EkfConfig()
    R_ekf = default.radar_cov_scale * cov + np.eye(2) * default.radar_sigma_floor_mps**2
    moving = v_true[got] > 0.05
    rows = make_rows(
        B,
        [
            (f"frames ({truth.t[-1]:.0f} s), ego-velocity returned", float(got.mean() * 100), "%"),
            (
                "cache: front-end sources changed since it was made",
                "yes (--refresh-frontend)" if d["stale"] else "no",
                "",
            ),
            ("front-end cost per frame (median, synthesised cubes)", float(np.median(d["frontend_s"]) * 1e3), "ms"),
            (
                "front-end ego-velocity error RMS (v_x, v_y)",
                f"{np.sqrt(np.mean(err[:, 0] ** 2)) * 1e3:.2f}, {np.sqrt(np.mean(err[:, 1] ** 2)) * 1e3:.2f}",
                "mm/s",
            ),
            (
                "front-end ego-velocity mean error (v_x, v_y)",
                f"{err[:, 0].mean() * 1e3:.2f}, {err[:, 1].mean() * 1e3:.2f}",
                "mm/s",
            ),
            (
                "front-end mean v_x error / mean true speed (scale error it leaves)",
                float(err[moving, 0].mean() / v_true[got][moving].mean() * 100),
                "%",
            ),
            (
                "front-end reported 1-sigma, median (v_x, v_y)",
                f"{np.median(np.sqrt(cov[:, 0, 0])) * 1e3:.2f}, {np.median(np.sqrt(cov[:, 1, 1])) * 1e3:.2f}",
                "mm/s",
            ),
            ("front-end covariance vs truth: mean 2D NEES (calibrated: 2)", _ego_nees(err, cov), ""),
            (
                "  per axis: std of error / reported sigma (v_x, v_y)",
                f"{np.std(err[:, 0] / np.sqrt(cov[:, 0, 0])):.2f}, {np.std(err[:, 1] / np.sqrt(cov[:, 1, 1])):.2f}",
                "",
            ),
            ("EKF radar R (scale x cov + floor^2) vs truth: mean 2D NEES", _ego_nees(err, R_ekf), ""),
        ],
    )
    _, w_true = sim.motion.twist(truth.t)
    rot = np.abs(w_true[got]) > 0
    if rot.any():
        lx = sim.radar_mount[0]
        rows += make_rows(
            B,
            [
                (
                    f"turning in place ({rot.sum()} frames): mean v_y error +- its standard error",
                    f"{err[rot, 1].mean() * 1e3:.2f} +- {err[rot, 1].std() / math.sqrt(rot.sum()) * 1e3:.2f}",
                    "mm/s",
                ),
                (
                    "  the same as a yaw-rate error through the lever arm (v_y / l_x)",
                    float(np.mean(err[rot, 1] * np.sign(w_true[got][rot])) / lx * 180 / math.pi),
                    "deg/s (sign: along the turn)",
                ),
            ],
        )
    if configs is None:
        configs = _default_configs(default)
    for label, cfg in configs.items():
        rows += _config_rows(B, label, cfg, sim, frames, ego, truth, mw)
    return rows


def run(quick: bool = False, refresh: bool = False) -> list[dict]:
    rows: list[dict] = []
    for name in ("corridor", "loop"):
        rows += scenario_rows(name, quick)
    rows += no_wheel_rows(quick)
    sim = open_sim("corridor")
    frames = light_frames(sim, 300 if quick else 1000)
    rows += cost_rows(frames, noisy_ego(sim, np.array([f.t for f in frames]), seed=3), sim.radar_mount, quick)
    for name in ("corridor", "loop"):
        rows += frontend_rows(name, quick, refresh=refresh)
    return rows


if __name__ == "__main__":
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    quick = "--quick" in sys.argv
    for row in run(quick=quick, refresh="--refresh-frontend" in sys.argv):
        v = row["value"]
        v = f"{v:.4g}" if isinstance(v, float) else str(v)
        print(f"{row['bench']:<16} {row['figure']:<66} {v:>14} {row['unit']}")
