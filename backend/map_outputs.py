"""A run's occupancy outputs: the grid of its map points seen from their keyframes, ``map.pgm`` +
``map.yaml`` (ROS map_server) and ``map.png`` (the grid with the trajectories).

They need only the map and the trajectories, and nothing the runner writes afterwards needs
them, so :class:`MapWriterWorker` makes them in a worker process (:mod:`radarslam.workers`)
while the runner writes the other files. The worker starts with the run and imports matplotlib
and the grid's code while the pipeline computes (on a free core: no time of the run's); the
runner hands it a :class:`MapJob` at the end and collects its :class:`MapDone` before it writes
``summary.json``. :class:`InlineMapWriter` does the same work in this process (``output_worker:
false``, ``write_outputs`` called on its own, or a worker that cannot start); both write the same
files (the grid's arithmetic is the same in either process).
"""

from __future__ import annotations

import io
import logging
import os
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from radarslam.workers import worker_code

log = logging.getLogger(__name__)

_WORKER_CODE = worker_code("radarslam.backend.map_outputs")

#: the trajectories on map.png, in drawing order: (SlamResult field, matplotlib style, label)
PNG_TRAJECTORIES = (
    ("ground_truth", "g-", "ground truth"),
    ("odometry", "r:", "wheel odometry"),
    ("ekf", "c--", "EKF"),
    ("slam", "b-", "SLAM"),
)


@dataclass
class MapJob:
    """What the occupancy outputs are made of (plain arrays and the occupancy config)."""

    out: str
    #: the map points (world frame), their mode and keyframe; None: the run has no map
    xy: np.ndarray | None
    mode: np.ndarray | None
    keyframe: np.ndarray | None
    keyframe_poses: np.ndarray
    radar_mount: tuple[float, float, float]
    beams: dict
    occupancy: object  # OccupancyConfig
    #: (x, y, style, label) of each trajectory drawn on map.png
    trajectories: list[tuple[np.ndarray, np.ndarray, str, str]] = field(default_factory=list)
    #: (n, 2, 2) keyframe positions of each loop closure's two ends
    loop_segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))

    @classmethod
    def of(cls, result, config, out: Path) -> "MapJob":
        """The job of a :class:`~radarslam.backend.pipeline.SlamResult`."""
        from radarslam.backend.occupancy import beam_models

        mp = result.map
        kp = np.asarray(result.keyframe_poses, float).reshape(-1, 3)
        trajs = []
        for name, style, label in PNG_TRAJECTORIES:
            traj = getattr(result, name)
            if traj is not None and len(traj):
                trajs.append((np.asarray(traj.x), np.asarray(traj.y), style, label))
        segments = np.array([[kp[lc.i][:2], kp[lc.j][:2]] for lc in result.loops]).reshape(-1, 2, 2)
        return cls(
            str(out),
            None if mp is None else mp.xy,
            None if mp is None else mp.mode,
            None if mp is None else mp.keyframe,
            kp,
            tuple(float(v) for v in result.radar_mount),
            beam_models(result.radar_config, config.occupancy),
            config.occupancy,
            trajs,
            segments,
        )


@dataclass
class MapDone:
    """The job's outcome: the grid's seconds and one problem line per file not written."""

    occupancy_seconds: float
    errors: list[str]


#: what a failing writer raises (the runner lists the file and goes on)
WRITE_ERRORS = (OSError, ValueError, RuntimeError, ImportError, MemoryError)


def attempt_write(errors: list[str], out: Path, name: str, fn: Callable[[], object]) -> None:
    """Run one writer; its failure becomes a line in ``errors`` (and the log), not an exception."""
    from radarslam.errors import RadarSlamError

    try:
        fn()
    except WRITE_ERRORS as exc:
        problem = str(exc) if isinstance(exc, RadarSlamError) else f"{out / name}: {type(exc).__name__}: {exc}"
        errors.append(problem)
        log.error("could not write %s: %s", name, exc)


def make_map_outputs(job: MapJob) -> MapDone:
    """The grid, then map.pgm + map.yaml (when there is a grid) and map.png, into ``job.out``."""
    from radarslam.atomic import write_bytes, write_text
    from radarslam.backend.occupancy import map_yaml, to_pgm

    out = Path(job.out)
    errors: list[str] = []
    grids = []
    t0 = time.perf_counter()
    attempt_write(errors, out, "occupancy grid", lambda: grids.append(occupancy_grid(job)))
    occupancy_s = time.perf_counter() - t0
    grid = grids[0] if grids else None
    if grid is not None:
        attempt_write(errors, out, "map.pgm", lambda: write_bytes(out / "map.pgm", to_pgm(grid)))
        attempt_write(errors, out, "map.yaml", lambda: write_text(out / "map.yaml", map_yaml(grid, "map.pgm")))
    attempt_write(errors, out, "map.png", lambda: write_bytes(out / "map.png", map_png(job, grid)))
    return MapDone(occupancy_s, errors)


def occupancy_grid(job: MapJob):
    """The occupancy grid of the job's map points seen from their keyframes (None: no map)."""
    from radarslam.backend.occupancy import build_occupancy

    if job.xy is None or len(job.xy) == 0 or len(job.keyframe_poses) == 0:
        return None
    return build_occupancy(
        job.xy, job.mode, job.keyframe, job.keyframe_poses, job.radar_mount, job.beams, job.occupancy
    )


def map_png(job: MapJob, grid) -> bytes:
    """The occupancy grid (free white, occupied black, unknown grey) with the trajectories."""
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    from radarslam.backend.occupancy import UNKNOWN_RGB, occupancy_rgb

    fig = Figure(figsize=(9, 6))
    ax = fig.add_subplot()
    if grid is not None:
        ax.imshow(occupancy_rgb(grid.classes()), origin="lower", extent=grid.extent(), interpolation="nearest")
        ax.set_facecolor(np.asarray(UNKNOWN_RGB) / 255.0)  # beyond the grid: unknown, not free
    for x, y, style, label in job.trajectories:
        ax.plot(x, y, style, lw=1, label=label)
    if len(job.loop_segments):
        # one collection, not a line per closure (a dense log has hundreds: 0.15 s of drawing)
        ax.add_collection(LineCollection(list(job.loop_segments), colors="m", linewidths=0.8))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    cells = f"{grid.resolution_m:.3g} m cells" if grid is not None else "no map"
    legend = "free white, occupied black, unknown grey"
    ax.set_title(f"occupancy grid ({cells}: {legend}), {len(job.loop_segments)} loop closures")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    return buf.getvalue()


class InlineMapWriter:
    """The occupancy outputs made in this process, at ``submit``."""

    def __init__(self):
        self._done: MapDone | None = None

    def submit(self, job: MapJob) -> None:
        self._done = make_map_outputs(job)

    def wait(self) -> MapDone:
        return self._done if self._done is not None else MapDone(0.0, [])

    def close(self) -> None:
        pass


class MapWriterWorker:
    """The occupancy outputs made in a worker process: ``submit`` hands it the job and returns,
    ``wait`` collects its :class:`MapDone`; ``close`` stops it (at once when no job came)."""

    def __init__(self):
        from radarslam.workers import start_worker

        self.proc, self.rfile = start_worker(_WORKER_CODE)
        self._submitted = False
        self._done: MapDone | None = None

    def submit(self, job: MapJob) -> None:
        try:
            pickle.dump(job, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.close()
            self._submitted = True
        except OSError as exc:
            self._done = MapDone(0.0, [f"{Path(job.out) / 'map.png'}: the map worker is gone ({exc})"])

    def wait(self) -> MapDone:
        from radarslam.workers import exit_code

        if self._done is None and self._submitted:
            try:
                reply = pickle.load(self.rfile)
            except (EOFError, OSError, pickle.UnpicklingError):
                reply = None
            self._done = reply if isinstance(reply, MapDone) else None
            if self._done is None:
                code = exit_code(self.proc)
                self._done = MapDone(0.0, [f"map.pgm, map.yaml, map.png: the map worker died (exit code {code})"])
        self.close()
        return self._done if self._done is not None else MapDone(0.0, [])

    def close(self) -> None:
        from radarslam.workers import kill_worker, stop_workers

        if self._submitted:
            stop_workers([(self.proc, self.rfile)])
        else:
            kill_worker(self.proc, self.rfile)  # no job came (the run stopped): its imports are not worth waiting for


def start_map_writer(worker: bool) -> InlineMapWriter | MapWriterWorker:
    """The occupancy outputs' writer: a worker process when ``worker`` (inline if it cannot start)."""
    if worker:
        try:
            return MapWriterWorker()
        except OSError as exc:
            log.warning("map worker could not start (%s): the occupancy outputs are made in this process", exc)
    return InlineMapWriter()


def worker_main(data_fd: int) -> None:
    """Entry point of the map worker: imports what the job needs at once (while the run
    computes), then one pickled :class:`MapJob` on stdin, its :class:`MapDone` pickled to
    ``data_fd``. Exits quietly when stdin closes without a job (the run stopped)."""
    import sys

    import matplotlib.figure  # noqa: F401 - imported ahead, while the run computes

    import radarslam.backend.occupancy  # noqa: F401
    from radarslam.workers import die_with_parent

    die_with_parent()
    try:
        job = pickle.load(sys.stdin.buffer)
    except (EOFError, OSError, pickle.UnpicklingError):
        return
    done = make_map_outputs(job)
    with os.fdopen(data_fd, "wb") as out:
        try:
            pickle.dump(done, out, protocol=pickle.HIGHEST_PROTOCOL)
        except OSError:
            pass  # the run closed the pipe (it stopped)
