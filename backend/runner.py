"""The runner: open a log, run :class:`SlamPipeline`, write every output atomically.

Outputs (docs/CONTRIBUTING.md "Run outputs"): odometry.tum, ekf.tum, slam.tum, kiss_icp.tum,
ground_truth.tum, floorplan.json, map.ply, map_points.npz, graph.g2o, config.yaml,
scenario.yaml (simulated logs), summary.json, map.pgm + map.yaml (ROS map_server occupancy
grid), map.png (the grid with the trajectories). Whatever the run computed is written even when
it stopped on an error; the error goes into summary.json.
"""

from __future__ import annotations

import io
import json
import logging
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from radarslam.atomic import OutputError, remove_stale_temps, write_bytes, write_text
from radarslam.backend.config import PipelineConfig, for_sensor
from radarslam.backend.g2o import write_g2o
from radarslam.backend.map_outputs import InlineMapWriter, MapJob, attempt_write, start_map_writer
from radarslam.backend.pipeline import SlamPipeline, SlamResult
from radarslam.datasets.floorplan import write_floorplan
from radarslam.errors import RadarSlamError

log = logging.getLogger(__name__)


def run_log(
    source: str | Path,
    out_dir: str | Path,
    config: PipelineConfig | None = None,
    progress: bool = True,
    log_options: dict | None = None,
    max_frames: int | None = None,
    while_map_writes: Callable[[dict], None] | None = None,
    front_worker=None,
) -> tuple[SlamResult, dict]:
    """Open ``source`` with ``open_log``, run the pipeline, write the outputs into ``out_dir``.

    Returns (result, summary dict). Raises only for an unreadable source or config; a failure
    during the run is in ``summary["error"]`` with everything computed so far written.
    ``while_map_writes``: see :func:`write_outputs`. ``front_worker``: a started
    :class:`~radarslam.backend.front_half.FrontWorker` (the CLI starts it before its imports);
    used when the front half runs ahead (``front_worker``, a laser log), else closed; the run
    starts its own when none is given and one is wanted.
    """
    from radarslam.datasets import open_log

    config = config or PipelineConfig()
    out = Path(out_dir)
    src = Path(source)
    opts = dict(log_options or {})
    if config.frontend.source == "oracle" and src.suffix in (".yaml", ".yml"):
        opts.setdefault("with_cubes", False)  # the oracle needs only the scatterers
    try:  # the caller's worker is closed on every early stop, a refused argument too
        if max_frames is not None and max_frames < 1:
            raise RadarSlamError(f"--frames {max_frames}: must be at least 1")
        _check_output_folder(src, out)
        log_obj = open_log(source, **opts)
        config = for_sensor(config, log_obj.sensor)  # config.yaml records the resolved defaults
        front_worker = _front_worker(front_worker, config, log_obj, source, opts, max_frames)
    except BaseException:
        if front_worker is not None:
            front_worker.close()
        raise
    map_writer = None
    try:
        clear_run_outputs(out)
        _write_config(out / "config.yaml", config, str(source))
        if log_obj.scenario_yaml is not None:  # a simulated log: the run can be replayed from its folder
            write_text(out / "scenario.yaml", log_obj.scenario_yaml)
        # the occupancy outputs' worker imports what it needs while the pipeline runs
        map_writer = start_map_writer(config.output_worker)
        t0 = time.perf_counter()
        result = SlamPipeline(config).run(log_obj, progress=progress, max_frames=max_frames, front_worker=front_worker)
        wall = time.perf_counter() - t0
        summary = write_outputs(result, out, config, str(source), wall, map_writer, while_map_writes)
    finally:
        if front_worker is not None:
            front_worker.close()
        if map_writer is not None:
            map_writer.close()
    return result, summary


def _front_worker(worker, config: PipelineConfig, log_obj, source, opts: dict, max_frames: int | None):
    """The front-half worker sent this run's job when the front half runs ahead (``worker``,
    or a new one), else None (``worker`` closed)."""
    from radarslam.backend.front_half import FrontJob, runs_ahead, start_front_worker

    if not runs_ahead(config, log_obj):
        if worker is not None:
            worker.close()
        return None
    worker = worker if worker is not None else start_front_worker()
    if worker is not None and not worker.submit(FrontJob(str(source), opts, config, max_frames)):
        worker.close()
        return None
    return worker


#: the files a run (and ``eval`` on it) writes into its folder: a new run removes them first, so
#: that no result of an earlier run into the same folder survives beside the new ones
RUN_OUTPUTS = (
    "odometry.tum",
    "ekf.tum",
    "slam.tum",
    "kiss_icp.tum",
    "ground_truth.tum",
    "floorplan.json",
    "map.ply",
    "map_points.npz",
    "objects.json",
    "graph.g2o",
    "config.yaml",
    "summary.json",
    "map.png",
    "metrics.json",
    "report.md",
)
#: ``eval``'s report figures, in ``figures/`` of the run folder
RUN_FIGURE_GLOBS = ("trajectories*.png", "map_by_mode*.png", "error_over_time.png", "range_doppler.png")


def _check_output_folder(source: Path, out: Path) -> None:
    """Refuse an output folder that is a file, or is (or is inside) the input log."""
    if out.exists() and not out.is_dir():
        raise RadarSlamError(f"{out}: the output must be a folder, and this is an existing file")
    src, dst = source.resolve(), out.resolve()
    if dst == src or src in dst.parents:
        raise RadarSlamError(f"{out}: the output folder is the input log {source} (or inside it); choose another")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(out, exc) from None


def clear_run_outputs(out: Path) -> int:
    """Remove what an earlier run wrote into ``out`` (``RUN_OUTPUTS``, eval's figures and stale
    temporary files), never other files; returns how many were removed."""
    try:
        victims = [out / name for name in RUN_OUTPUTS]
        victims += [f for g in RUN_FIGURE_GLOBS for f in (out / "figures").glob(g)]
        n = 0
        for f in victims:
            if f.is_file():
                f.unlink()
                n += 1
        return n + remove_stale_temps(out)
    except OSError as exc:
        raise OutputError(out, exc) from None


def _write_config(path: Path, config: PipelineConfig, source: str) -> None:
    data = {"source": source, **config.model_dump(mode="json")}
    write_text(path, yaml.safe_dump(data, sort_keys=False))


def write_outputs(
    result: SlamResult,
    out: Path,
    config: PipelineConfig,
    source: str,
    wall_s: float,
    map_writer=None,
    while_map_writes: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Write every output of ``result`` into ``out``; each step is independent so one failing
    writer does not lose the others (its error is listed in the summary). The occupancy grid,
    map.pgm, map.yaml and map.png go to ``map_writer`` first (a worker process makes them while
    the other files are written here; None: made in this process); summary.json, last, waits for
    it and holds its time and write errors.

    ``while_map_writes(summary)``: work on the run folder that needs no occupancy output (the
    CLI's evaluation), done while the map writer works: summary.json is then written first
    without the map writer's time and errors, and again with them once it is done."""
    from radarslam.datasets.tum import write_tum

    out = Path(out)
    errors: list[str] = []

    def attempt(name: str, fn) -> None:
        attempt_write(errors, out, name, fn)

    map_writer = map_writer if map_writer is not None else InlineMapWriter()
    attempt("occupancy grid", lambda: map_writer.submit(MapJob.of(result, config, out)))
    for name, traj in (
        ("odometry", result.odometry),
        ("ekf", result.ekf),
        ("slam", result.slam),
        ("kiss_icp", result.kiss_icp),
        ("ground_truth", result.ground_truth),
    ):
        if traj is not None and len(traj):
            comment = "T_world_robot, world frame" + (f" ({name})" if name != "ground_truth" else " (ground truth)")
            attempt(f"{name}.tum", lambda t=traj, n=name, c=comment: write_tum(out / f"{n}.tum", t, frame_comment=c))
    if result.floorplan is not None:
        attempt(
            "floorplan.json",
            lambda: write_floorplan(out / "floorplan.json", result.floorplan),
        )
    kf_t = np.array([k.t for k in result.keyframes[: len(result.keyframe_poses)]])
    if result.map is not None:
        attempt("map_points.npz", lambda: _write_npz(out / "map_points.npz", result, kf_t))
        attempt("map.ply", lambda: _write_ply(out / "map.ply", result))
        if result.map.objects is not None:
            objs = {"frame": "world", "objects": [o.as_dict() for o in result.map.objects]}
            attempt("objects.json", lambda: write_text(out / "objects.json", json.dumps(objs, indent=1)))
    if result.graph is not None and len(result.keyframe_poses):

        def g2o():
            verts, edges = result.graph.to_g2o(result.keyframe_poses)
            write_g2o(out / "graph.g2o", verts, edges)

        attempt("graph.g2o", g2o)
    st = result.stage_seconds
    n = max(result.counts.get("frames", 0), 1)
    summary = {
        "source": source,
        "frontend_source": result.frontend_source,
        "sensor": result.sensor,
        "error": result.error,
        "write_errors": errors,
        "counts": result.counts,
        "ekf": result.ekf_stats,
        "graph": result.graph_info,
        "loops": _loop_entries(result),
        "stage_seconds": st,
        "call_profile": result.call_profile,
        "frames_per_second": {k: (n / v if v > 0 else None) for k, v in st.items()},
        "wall_seconds": wall_s,
        "occupancy_seconds": None,
        "keyframe_t": kf_t.tolist(),
    }
    try:
        if while_map_writes is not None:
            # (on a dense log the occupancy grid takes longer than every other output together)
            write_text(out / "summary.json", json.dumps(summary, indent=1, default=float))
            while_map_writes(summary)
    finally:  # the map outputs and the whole summary also when the callback failed
        maps = map_writer.wait()
        summary["write_errors"] = errors + maps.errors
        summary["occupancy_seconds"] = maps.occupancy_seconds
        write_text(out / "summary.json", json.dumps(summary, indent=1, default=float))
    return summary


#: a closure whose final GNC weight exceeds this is kept (GNC's weights converge to 0 or 1)
KEPT_WEIGHT = 0.5


def _loop_entries(result: SlamResult) -> list[dict[str, Any]]:
    """Every loop closure the graph was given: keyframes, measured ``delta`` (pose of j in i,
    x_m, y_m, yaw_rad) and whether the final batch ``kept`` it (its weight > 0.5; None when the
    batch ran without the closure gate), so that eval can judge the kept ones against the truth."""
    weights = result.graph.loop_weights if result.graph is not None else None
    if weights is not None and len(weights) != len(result.loops):
        log.warning("%d loop weights for %d closures: kept not recorded", len(weights), len(result.loops))
        weights = None
    return [
        {
            "i": lc.i,
            "j": lc.j,
            "source": lc.source,
            "fitness": lc.fitness,
            "inliers": lc.n_inliers,
            "delta": [float(v) for v in lc.delta],
            "kept": None if weights is None else bool(weights[n] > KEPT_WEIGHT),
        }
        for n, lc in enumerate(result.loops)
    ]


def _write_npz(path: Path, result: SlamResult, kf_t: np.ndarray) -> None:
    mp = result.map
    buf = io.BytesIO()
    arrays = {
        "x": mp.xy[:, 0],
        "y": mp.xy[:, 1],
        "mode": mp.mode.astype("U5"),
        "keyframe": mp.keyframe,
        "keyframe_t": kf_t,
        "keyframe_poses": result.keyframe_poses,
    }
    if mp.cluster is not None:
        arrays["cluster"] = mp.cluster
    # what the ghost and consistency filters removed, and which stage did (eval scores it)
    arrays.update(
        removed_x=mp.removed_xy[:, 0],
        removed_y=mp.removed_xy[:, 1],
        removed_mode=mp.removed_mode.astype("U5"),
        removed_keyframe=mp.removed_keyframe,
        removed_by=mp.removed_by,
    )
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def _write_ply(path: Path, result: SlamResult) -> None:
    """The point map as a binary PLY (x, y, z float32; red, green, blue uint8; long mode blue,
    short mode orange), written here rather than by open3d, which refuses an empty cloud."""
    mp = result.map
    n = len(mp.xy)
    rows = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rows["x"], rows["y"] = mp.xy[:, 0], mp.xy[:, 1]
    short = np.asarray(mp.mode) == "short"
    rows["red"], rows["green"], rows["blue"] = (
        np.where(short, 230, 51),
        np.where(short, 102, 51),
        np.where(short, 26, 204),
    )
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    write_bytes(path, header.encode("ascii") + rows.tobytes())
