"""Evaluate one run folder: every method's trajectory against ground truth, the map against the
floor plan, and (for simulated logs, on request) the front-end's mover removal. Writes
``metrics.json`` atomically; prints nothing (``report`` does the tables)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from radarslam.errors import RadarSlamError
from radarslam.eval import io as eio
from radarslam.eval import loops as el
from radarslam.eval import map_quality as mq
from radarslam.eval import trajectory as et

logger = logging.getLogger(__name__)

METRICS_FILE = "metrics.json"


def evaluate_run(
    run_dir: str | Path,
    *,
    max_diff_s: float = et.DEFAULT_MAX_DIFF_S,
    write: bool = True,
    mover_frames: int = 0,
    trajectory_config: et.TrajectoryEvalConfig | None = None,
) -> dict[str, Any]:
    """Evaluate a ``radarslam run`` output folder.

    Args:
        run_dir: the folder (needs ``slam.tum``; the other outputs are used when present).
        max_diff_s: timestamp association tolerance (s), stated in the result.
        write: write ``metrics.json`` into the folder (atomically).
        mover_frames: for simulated logs, score the front-end's mover removal on this many frames
            (half with a mover in view; 0: skip; it re-runs the front-end).

    Returns:
        ``{"run", "source", "has_ground_truth", "notes", "methods": {method: trajectory metrics},
        "map": the SLAM map's metrics or None, "maps": {method: map metrics} (other methods: the
        SLAM keyframe scans re-projected with their poses), "movers": counts or None,
        "loop_closures": the kept closures and the false ones among them (``loops.judge_loops``)
        or None}``.

    Raises:
        RunFolderError: the folder or ``slam.tum`` is missing (named).
        LogFormatError: a malformed file (file and line named).

    A method whose timestamps match too few ground-truth poses gets ``{"error": ...}`` (saying how
    many matched) instead of metrics, and the message goes into ``notes``.
    """
    if not max_diff_s > 0:  # nothing would match: a metrics.json of errors would replace a good one
        raise RadarSlamError(f"--max-diff {max_diff_s!r}: the association tolerance must be positive (s)")
    run = eio.load_run(run_dir)
    tcfg = trajectory_config or et.TrajectoryEvalConfig(max_diff_s=max_diff_s)
    notes: list[str] = []
    out: dict[str, Any] = {
        "run": str(run.path),
        "source": (run.config or {}).get("source"),
        "has_ground_truth": run.ground_truth is not None,
        "sensor": (run.summary or {}).get("sensor", "radar"),
        "max_diff_s": tcfg.max_diff_s,
        "methods": {},
        # what each method wrote, with or without ground truth
        "trajectories": {
            m: {
                "poses": int(t.num_poses),
                "path_length_m": float(t.path_length),
                "duration_s": float(t.timestamps[-1] - t.timestamps[0]),
            }
            for m, t in run.trajectories.items()
        },
        "map": None,
        "maps": {},
        "movers": None,
        "ghost_removal": None,
        "objects": None,
        "loop_closures": None,
        "notes": notes,
    }
    for fname in run.missing:
        if fname in eio.METHOD_FILES.values():
            notes.append(f"{fname} absent: that method is not evaluated")
    if run.ground_truth is None:
        notes.append("no ground truth (ground_truth.tum absent): map-only metrics")
    else:
        out["methods"] = _trajectory_metrics(run, tcfg, notes)
        out["loop_closures"] = _loop_closures(run, notes)
    if run.floorplan is None:
        notes.append("no floor plan (floorplan.json absent): no map metrics")
    elif run.map_points is None:
        notes.append("map_points.npz absent: no map metrics")
    else:
        xy = np.column_stack([run.map_points["x"], run.map_points["y"]])
        start = None if run.ground_truth is None else run.ground_truth.positions_xyz[0, :2]
        out["map"] = mq.map_quality(xy, run.floorplan, start_xy=start)
        out["objects"] = _objects(run, notes)
        out["map"]["method"] = "slam"
        out["map"]["points_by_mode"] = {
            m: int(c) for m, c in zip(*np.unique(run.map_points["mode"], return_counts=True))
        }
        out["maps"] = {"slam": out["map"], **_method_maps(run, xy, notes)}
        out["ghost_removal"] = ghost_removal_metrics(run, notes)
    if mover_frames > 0:
        out["movers"] = _mover_removal(out["source"], mover_frames, notes, run)
    for n in notes:  # each said once, here
        logger.warning("%s: %s", run.path, n)
    if write:
        eio.write_json_atomic(run.path / METRICS_FILE, out)
    return out


def _trajectory_metrics(run: Any, tcfg: et.TrajectoryEvalConfig, notes: list[str]) -> dict[str, Any]:
    """Each method's trajectory metrics against the ground truth (``{"error": ...}`` where its
    timestamps match too few poses, said in ``notes``)."""
    gt = run.ground_truth
    gt.name = "ground truth"
    methods: dict[str, Any] = {}
    for method, traj in run.trajectories.items():
        traj.name = method
        try:
            res = et.evaluate_trajectory(gt, traj, tcfg)
        except et.TrajectoryMatchError as exc:
            # one method's timestamps not matching must not hide the others' results
            methods[method] = {"error": str(exc)}
            notes.append(str(exc))
            continue
        res["errors_over_time"] = _errors_over_time(gt, traj, tcfg)
        methods[method] = res
    return methods


def _objects(run: eio.RunFolder, notes: list[str]) -> dict[str, Any] | None:
    """The run's objects.json matched against the floor plan's objects."""
    from radarslam.eval.map_objects import match_objects

    path = run.path / "objects.json"
    if not path.exists():
        notes.append("objects.json absent: objects not scored")
        return None
    objs = json.loads(path.read_text()).get("objects", [])
    return match_objects(np.array([o["centroid_xy_m"] for o in objs], float).reshape(-1, 2), run.floorplan)


def ghost_removal_metrics(run: eio.RunFolder, notes: list[str]) -> dict[str, Any] | None:
    """Removal of the map's filters (kept and removed points) scored per simulator label, with
    the floor-plan ghost share before and after (``radarslam.eval.map_labels``)."""
    from radarslam.eval import map_labels as ml

    rp, mp = run.removed_points, run.map_points
    if rp is None or run.keyframe_poses is None or run.keyframe_t is None:
        notes.append("map_points.npz has no removed points or keyframe poses: ghost removal not scored")
        return None
    log = _simulated_log((run.config or {}).get("source"))
    if log is None:
        notes.append("ghost removal not scored: the source is not a simulated log")
        return None
    xy = np.concatenate([np.column_stack([mp["x"], mp["y"]]), np.column_stack([rp["x"], rp["y"]])])
    mode = np.concatenate([mp["mode"], rp["mode"]])
    kf = np.concatenate([mp["keyframe"], rp["keyframe"]])
    removed_by = np.concatenate([np.zeros(len(mp["x"]), int), rp["removed_by"]])
    labels = ml.match_map_points(xy, mode, kf, run.keyframe_poses, run.keyframe_t, log)[0]
    res = ml.removal_scores(labels, removed_by)
    far = mq.nearest_structure_distance(xy, run.floorplan) > mq.GHOST_DISTANCE_M
    res["floorplan_ghost_share_before"] = float(far.mean()) if len(far) else None
    res["floorplan_ghost_share_after"] = float(far[removed_by == 0].mean()) if (removed_by == 0).any() else None
    res.update(ml.static_kept_by_plan_distance(labels, removed_by, far))
    return res


def _simulated_log(source: str | None):
    """The run's source opened without cubes when it is a simulated scenario (its frames carry
    the scatterers' labels), else None."""
    if not source:
        return None
    from radarslam.datasets import open_log

    try:
        log = open_log(source, with_cubes=False)
    except RadarSlamError:  # a reader without that option: a recorded log
        return None
    # labels come from re-simulating the scene's scatterers frame by frame
    return log.scene_truth()


def _loop_closures(run: eio.RunFolder, notes: list[str]) -> dict[str, Any] | None:
    """The run's loop closures (summary.json ``loops``) judged against the ground truth at the
    keyframe times; None when the summary lists none or the keyframe times are absent."""
    loops = run.summary.get("loops")
    if not isinstance(loops, list):
        return None
    if run.keyframe_t is None:
        notes.append("no keyframe times (summary.json keyframe_t): loop closures not judged")
        return None
    return el.judge_loops(loops, et.poses_at(run.ground_truth, run.keyframe_t))


def _method_maps(run: eio.RunFolder, xy: np.ndarray, notes: list[str]) -> dict[str, Any]:
    """The SLAM map's keyframe scans re-projected with every other method's poses at the
    keyframe times, so that wall slope and point-to-wall distance compare methods."""
    kf = run.map_points["keyframe"]
    slam = run.trajectories.get("slam")
    if kf.size == 0:
        notes.append("the map is empty (map_points.npz has no points): no map metrics")
        return {}
    if run.keyframe_t is None or slam is None or kf.size == 0 or kf.min() < 0 or kf.max() >= len(run.keyframe_t):
        notes.append("no keyframe times (map_points.npz keyframe_t): map metrics for the SLAM map only")
        return {}
    kp = run.keyframe_poses
    # the poses the map was built with; else the SLAM trajectory at the keyframe times
    T_slam = kp if kp is not None and len(kp) == len(run.keyframe_t) else et.poses_at(slam, run.keyframe_t)
    maps: dict[str, Any] = {}
    for method, traj in run.trajectories.items():
        if method == "slam":
            continue
        moved = et.reproject_points(xy, kf, T_slam, et.poses_at(traj, run.keyframe_t))
        ok = np.all(np.isfinite(moved), axis=1)
        maps[method] = mq.map_quality(moved[ok], run.floorplan)
        maps[method]["method"] = method
        maps[method]["reprojected_from"] = "slam"
    return maps


def _errors_over_time(gt, traj, cfg: et.TrajectoryEvalConfig) -> dict[str, list[float]]:
    """Origin-aligned per-pose translation error (drift from the start) with time since start, for the figures."""
    r, e = et.associate(gt, traj, cfg.max_diff_s, cfg.min_matches)
    err = et.ate_errors(r, e, "origin")
    return {"alignment": "origin", "t_s": (r.timestamps - r.timestamps[0]).tolist(), "error_m": err.tolist()}


def frontend_from_config(run_config: dict, radar_config):
    """The run's own front-end: ``DualModeFrontend`` with the DSP settings from its config.yaml
    (``frontend.dsp``), so that re-running it here reproduces what the run saw."""
    from radarslam.frontend import DualModeFrontend, FrontendConfig

    section = (run_config or {}).get("frontend") or {}
    dsp = section.get("dsp") if isinstance(section, dict) else None
    try:
        fe_cfg = FrontendConfig.model_validate(dsp) if isinstance(dsp, dict) else FrontendConfig()
    except ValueError as exc:
        logger.warning("config.yaml frontend.dsp not understood (%s); front-end defaults used", exc)
        fe_cfg = FrontendConfig()
    return DualModeFrontend(radar_config, fe_cfg)


def frames_with_movers(log, n_run: int | None = None) -> list[int]:
    """Frame indices (coarse scan, at most ~300 looks) where the simulator has a mover in view of
    the long mode; [] for logs without simulator truth. Uses the simulator's cheap scatterer
    list, no cubes."""
    n = min(len(log), n_run or len(log))
    truth = log.scene_truth()
    if truth is None:
        return []
    scat, times = truth.scatterers, truth.frame_times_s
    from radarslam.types import LABEL_MOVER

    step = max(1, n // 300)
    return [i for i in range(0, n, step) if np.any(scat("long", float(times[i]))["label"] == LABEL_MOVER)]


def pick_mover_frames(log, n_frames: int, n_run: int | None = None) -> np.ndarray:
    """Frame indices to score mover removal on: half where the simulator puts a mover in view,
    half spread evenly over the frames run."""
    n = min(len(log), n_run or len(log))
    seen = frames_with_movers(log, n_run)
    if not seen:
        return np.unique(np.linspace(0, n - 1, min(n_frames, n)).round().astype(int))
    k = max(1, n_frames // 2)
    with_movers = np.asarray(seen)[np.linspace(0, len(seen) - 1, min(k, len(seen))).round().astype(int)]
    rest = np.linspace(0, n - 1, max(1, n_frames - len(with_movers))).round().astype(int)
    return np.unique(np.concatenate([with_movers, rest]))


def _mover_removal(
    source: str | None, n_frames: int, notes: list[str], run: eio.RunFolder | None = None
) -> dict | None:
    """Re-run the front-end on ``n_frames`` frames of a simulated log and score mover removal."""
    if not source:
        notes.append("mover removal not scored: config.yaml names no source log")
        return None
    try:
        import radarslam.frontend  # noqa: F401
        from radarslam.datasets import open_log
    except ImportError as exc:
        notes.append(f"mover removal not scored: {exc}")
        return None
    log = open_log(source)
    if log.radar_config is None:
        notes.append("mover removal not scored: the log has no ADC cubes")
        return None
    fe = frontend_from_config(run.config if run else {}, log.radar_config)
    n_run = (run.summary.get("counts") or {}).get("frames") if run else None
    idx = pick_mover_frames(log, n_frames, n_run)
    # the front-end's mover memory carries labels over the last frames: each scored frame is
    # preceded by the frames that memory spans, as in a run
    memory_s = fe.config.ego_velocity.mover_memory_s
    warm = int(np.ceil(memory_s / log.radar_config.frame_period_s)) if memory_s > 0 else 0
    scored_set = {int(i) for i in idx}
    need = sorted({j for i in scored_set for j in range(max(0, i - warm), i + 1)})
    total = mq.MoverRemovalCounts()
    scored = 0
    for frame in eio.frames_at(log, need):
        if frame.scatterers is None or frame.cubes is None:
            notes.append("mover removal not scored: the log has no simulator labels")
            return None
        scan = fe.process(frame.cubes, t_s=float(frame.t))
        if frame.index in scored_set:
            total = total.add(mq.score_mover_removal(scan.points, frame.scatterers))
            scored += 1
    res = total.as_dict()
    res["frames"] = scored
    res["frame_indices"] = [int(i) for i in idx]
    return res
