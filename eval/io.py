"""File side of the evaluation: TUM trajectories, run folders, floor plans, atomic writes.

The metric modules (``trajectory``, ``map_quality``) never touch files; this one does.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from radarslam.atomic import write_text
from radarslam.datasets.floorplan import floorplan_from_dict, floorplan_to_dict, read_floorplan  # noqa: F401 (re-exported)
from radarslam.datasets.tum import read_tum_rows
from radarslam.errors import LogFormatError, RadarSlamError
from radarslam.types import FloorPlan, Trajectory2D

#: trajectory files of a run folder, by method name (CONTRIBUTING.md "Run outputs")
METHOD_FILES = {
    "odometry": "odometry.tum",
    "ekf": "ekf.tum",
    "kiss_icp": "kiss_icp.tum",
    "slam": "slam.tum",
}
#: how the methods are called in tables and legends
METHOD_LABELS = {
    "odometry": "wheel odometry",
    "ekf": "EKF (wheels + radar)",
    "kiss_icp": "radar-only kiss-icp",
    "slam": "full SLAM",
}
GROUND_TRUTH_FILE = "ground_truth.tum"


class RunFolderError(RadarSlamError, FileNotFoundError):
    """A run folder lacks a file the evaluation needs; the message names it."""


def read_tum(path: str | Path):
    """Read a TUM file into an evo ``PoseTrajectory3D`` (z, roll and pitch kept, so any TUM file,
    3D ones included, gives the numbers evo gives), under the rule of
    ``radarslam.datasets.tum.read_tum_rows``, which names the file and line of a bad one.

    Raises:
        LogFormatError: as ``read_tum_rows``, and for a file with no pose at all.
    """
    from evo.core.trajectory import PoseTrajectory3D

    mat = read_tum_rows(path)
    if not len(mat):
        raise LogFormatError(path, "no poses in trajectory file")
    quat_wxyz = np.roll(mat[:, 4:8], 1, axis=1)
    quat_wxyz /= np.linalg.norm(quat_wxyz, axis=1, keepdims=True)
    return PoseTrajectory3D(positions_xyz=mat[:, 1:4], orientations_quat_wxyz=quat_wxyz, timestamps=mat[:, 0])


def write_tum(path: str | Path, traj, header: str = "T_world_robot, world frame") -> Path:
    """Write a ``Trajectory2D`` (via ``radarslam.datasets.tum``) or an evo trajectory (full 3D)
    as TUM, full precision, atomically."""
    if isinstance(traj, Trajectory2D):
        from radarslam.datasets.tum import write_tum as write_tum_2d

        return write_tum_2d(path, traj, frame_comment=header)
    from radarslam.eval.trajectory import to_evo

    t = to_evo(traj)
    q_xyzw = np.roll(t.orientations_quat_wxyz, -1, axis=1)
    data = np.column_stack([t.timestamps, t.positions_xyz, q_xyzw])
    lines = [f"# {header}"] + [" ".join(f"{v:.17g}" for v in row) for row in data]
    return write_text(path, "\n".join(lines) + "\n")


def write_json_atomic(path: str | Path, data: Any) -> Path:
    return write_text(path, json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None  # strict JSON: NaN / inf become null
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


@dataclass
class RunFolder:
    """What the evaluation reads from a ``radarslam run`` output folder (all optional but checked)."""

    path: Path
    trajectories: dict[str, Any] = field(default_factory=dict)  # method -> evo PoseTrajectory3D
    ground_truth: Any = None  # evo PoseTrajectory3D or None
    floorplan: FloorPlan | None = None
    map_points: dict[str, np.ndarray] | None = None  # x, y (world, m), mode (str), keyframe (int)
    removed_points: dict[str, np.ndarray] | None = None  # the same, removed by the map's filters, + removed_by
    keyframe_t: np.ndarray | None = None  # (K,) keyframe times (s), from map_points.npz or summary.json
    keyframe_poses: np.ndarray | None = None  # (K, 3) optimised keyframe poses the map was built with
    summary: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)  # optional files absent (said in the metrics)


#: the map_server image of a run folder and its yaml (CONTRIBUTING.md "Run outputs")
OCCUPANCY_YAML = "map.yaml"


@dataclass
class OccupancyMap:
    """A map_server map as nav2 reads it: cell classes 100 occupied, 0 free, -1 unknown, row 0 at
    the lowest y (the image's last row), and the world extent (xmin, xmax, ymin, ymax), m."""

    cells: np.ndarray
    extent: tuple[float, float, float, float]
    resolution_m: float


def read_occupancy_map(yaml_path: str | Path) -> OccupancyMap:
    """Load a map.yaml + its PGM (binary P5, 8 bit) with nav2 map_io's trinary rule:
    occ = (255 - v) / 255 (negate 0), occupied above occupied_thresh, free below free_thresh.

    Raises:
        LogFormatError: a key or the image is missing or malformed (names the file).
    """
    import yaml

    yp = Path(yaml_path)
    try:
        meta = yaml.safe_load(yp.read_text())
        img_path = yp.parent / meta["image"]
        res, (x0, y0, _yaw) = float(meta["resolution"]), meta["origin"]
        occ_t, free_t, negate = float(meta["occupied_thresh"]), float(meta["free_thresh"]), int(meta["negate"])
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise LogFormatError(yp, f"not a map_server yaml ({type(exc).__name__}: {exc})") from None
    img = _read_pgm(img_path)
    shade = img.astype(float) / 255.0
    occ = shade if negate else 1.0 - shade
    cells = np.full(img.shape, -1, dtype=np.int8)
    cells[occ > occ_t] = 100
    cells[occ < free_t] = 0
    h, w = img.shape
    return OccupancyMap(cells[::-1], (float(x0), float(x0) + w * res, float(y0), float(y0) + h * res), res)


def _read_pgm(path: Path) -> np.ndarray:
    """A binary 8-bit PGM (P5) as an (H, W) uint8 array, first row the image's top."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogFormatError(path, f"cannot read ({exc.strerror})") from None
    tokens, pos = [], 0
    while len(tokens) < 4 and pos < len(data):
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.find(b"\n", pos) + 1 or len(data)
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        tokens.append(data[pos:end])
        pos = end
    if len(tokens) < 4 or tokens[0] != b"P5" or tokens[3] != b"255":
        raise LogFormatError(path, "not a binary 8-bit PGM (P5, maxval 255)")
    w, h = int(tokens[1]), int(tokens[2])
    pixels = np.frombuffer(data, dtype=np.uint8, count=w * h, offset=pos + 1) if len(data) >= pos + 1 + w * h else None
    if pixels is None:
        raise LogFormatError(path, f"image data shorter than {w} x {h}")
    return pixels.reshape(h, w)


def load_run(run_dir: str | Path, require: tuple[str, ...] = ("slam.tum",)) -> RunFolder:
    """Load a run folder.

    Args:
        run_dir: the ``radarslam run -o OUT`` folder.
        require: files that must exist; a missing one is an error naming it.

    Raises:
        RunFolderError: the folder or a required file is missing.
        LogFormatError: a file is malformed (names file and line).
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise RunFolderError(f"{d}: run folder does not exist")
    for name in require:
        if not (d / name).is_file():
            raise RunFolderError(f"{d}: run folder is missing {name}")
    run = RunFolder(path=d)
    for method, fname in METHOD_FILES.items():
        f = d / fname
        if f.is_file():
            run.trajectories[method] = read_tum(f)
        else:
            run.missing.append(fname)
    if (d / GROUND_TRUTH_FILE).is_file():
        run.ground_truth = read_tum(d / GROUND_TRUTH_FILE)
    else:
        run.missing.append(GROUND_TRUTH_FILE)
    fp_file = d / "floorplan.json"
    if fp_file.is_file():
        run.floorplan = read_floorplan(fp_file)
    else:
        run.missing.append("floorplan.json")
    mp = d / "map_points.npz"
    if mp.is_file():
        try:
            with np.load(mp, allow_pickle=False) as z:
                if "x" not in z or "y" not in z:
                    raise LogFormatError(mp, "map_points.npz needs arrays x and y")
                n = z["x"].shape[0]
                run.map_points = {
                    "x": np.asarray(z["x"], float),
                    "y": np.asarray(z["y"], float),
                    "mode": np.asarray(z["mode"]).astype(str) if "mode" in z else np.full(n, "long"),
                    "keyframe": np.asarray(z["keyframe"], int) if "keyframe" in z else np.full(n, -1),
                }
                if "removed_by" in z:  # what the map's filters removed (radarslam.backend.ghosts codes)
                    run.removed_points = {
                        "x": np.asarray(z["removed_x"], float),
                        "y": np.asarray(z["removed_y"], float),
                        "mode": np.asarray(z["removed_mode"]).astype(str),
                        "keyframe": np.asarray(z["removed_keyframe"], int),
                        "removed_by": np.asarray(z["removed_by"], int),
                    }
                if "keyframe_t" in z:
                    run.keyframe_t = np.asarray(z["keyframe_t"], float)
                if "keyframe_poses" in z:
                    run.keyframe_poses = np.asarray(z["keyframe_poses"], float).reshape(-1, 3)
        except (OSError, ValueError) as exc:
            raise LogFormatError(mp, f"cannot read map points ({exc})") from None
    else:
        run.missing.append("map_points.npz")
    for name, attr in (("summary.json", "summary"),):
        f = d / name
        if f.is_file():
            try:
                setattr(run, attr, json.loads(f.read_text()))
            except json.JSONDecodeError as exc:
                raise LogFormatError(f, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    if run.keyframe_t is None and isinstance(run.summary.get("keyframe_t"), list):
        run.keyframe_t = np.asarray(run.summary["keyframe_t"], float)
    cfg = d / "config.yaml"
    if cfg.is_file():
        import yaml

        try:
            run.config = yaml.safe_load(cfg.read_text()) or {}
        except yaml.YAMLError as exc:
            raise LogFormatError(cfg, f"invalid YAML ({exc})") from None
    return run


def frames_at(log, indices: Iterable[int]):
    """Frames of ``log`` at ``indices`` (ascending): random access where the log is a simulated
    scene (its ``scene_truth()``'s ``frame(i)``), else by streaming."""
    want = sorted(set(int(i) for i in indices))
    truth = log.scene_truth()
    if truth is not None:
        for i in want:
            yield truth.frame(i)
        return
    pending = iter(want)
    nxt = next(pending, None)
    for frame in log:
        if nxt is None:
            return
        if frame.index == nxt:
            yield frame
            nxt = next(pending, None)
