"""Data types shared by every layer: frames, point scans, odometry samples, the log protocol.

numpy only. Frames: world and robot x forward, y left, yaw counter-clockwise (rad); radar
points are in the radar frame (x boresight, y left).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator, Protocol, runtime_checkable

import numpy as np

#: one radar point in the radar frame. ``mode`` is "long", "short" or "both";
#: ``z`` is 0 for the planar sensor (3D radars fill it); ``snr_db`` is NaN when unknown;
#: ``radial_velocity`` is NaN when the source has no Doppler (laser scans).
POINT_DTYPE = np.dtype(
    [
        ("x", "f8"),
        ("y", "f8"),
        ("z", "f8"),
        ("range", "f8"),
        ("azimuth", "f8"),
        ("radial_velocity", "f8"),
        ("snr_db", "f8"),
        ("mode", "U5"),
        ("stationary", "?"),
    ]
)

#: label of a simulated scatterer (what the simulator put there)
LABELS = ("static", "object", "mover", "ghost")
LABEL_STATIC, LABEL_OBJECT, LABEL_MOVER, LABEL_GHOST = range(4)

#: a simulated scatterer as seen by one mode at its burst start, radar frame
SCATTERER_DTYPE = np.dtype(
    [
        ("x", "f8"),
        ("y", "f8"),
        ("range", "f8"),
        ("azimuth", "f8"),
        ("radial_velocity", "f8"),
        ("amplitude", "f8"),
        ("label", "i1"),
        ("mode", "U5"),
    ]
)


def empty_points(n: int = 0) -> np.ndarray:
    """A point array of length n, zero-filled, ``stationary`` True, ``snr_db`` NaN."""
    pts = np.zeros(n, dtype=POINT_DTYPE)
    pts["snr_db"] = np.nan
    pts["stationary"] = True
    return pts


def points_from_xy(x: np.ndarray, y: np.ndarray, mode: str = "long", **fields: np.ndarray) -> np.ndarray:
    """Build a point array from radar-frame x, y (m); range and azimuth are derived."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    pts = empty_points(x.size)
    pts["x"], pts["y"] = x, y
    pts["range"] = np.hypot(x, y)
    pts["azimuth"] = np.arctan2(y, x)
    pts["radial_velocity"] = np.nan
    pts["mode"] = mode
    for k, v in fields.items():
        pts[k] = v
    return pts


@dataclass
class OdometrySamples:
    """Wheel odometry samples (robot frame): forward speed and yaw rate. Shapes (N,)."""

    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    w_radps: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return int(np.asarray(self.t).size)


@dataclass
class ImuSamples:
    """Gyro yaw-rate samples (robot frame, rad/s). Shapes (N,)."""

    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_rate_radps: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return int(np.asarray(self.t).size)


@dataclass
class Frame:
    """One radar frame and the odometry / IMU samples since the previous frame.

    Attributes:
        index: frame number in the log (0-based).
        t: frame time (s); the long burst starts at t, the short one at t + its burst offset.
        cubes: {"long": cube, "short": cube} complex64 ADC cubes, or None.
        points: POINT_DTYPE array in the radar frame, or None (then the front-end makes them).
        odometry: wheel odometry samples with t in (previous frame t, t], possibly empty.
        imu: gyro samples in the same interval, or None when the log has no gyro.
        scatterers: simulator only: SCATTERER_DTYPE truth of what was synthesised, or None.
        T_world_robot_true: simulator only: (3,) true pose (x, y, yaw) at t, or None.
    """

    index: int
    t: float
    cubes: dict[str, np.ndarray] | None = None
    points: np.ndarray | None = None
    odometry: OdometrySamples = field(default_factory=OdometrySamples)
    imu: ImuSamples | None = None
    scatterers: np.ndarray | None = None
    T_world_robot_true: np.ndarray | None = None


@dataclass
class Trajectory2D:
    """Planar trajectory: t (N,), x, y (m), yaw (rad), robot frame in the world frame."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def xyyaw(self) -> np.ndarray:
        return np.column_stack([self.x, self.y, self.yaw])

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        """(K, 3) x, y, yaw (rad, unwrapped) at times ``t_s`` (K,), linearly interpolated (held
        at the ends outside the trajectory's span, as ``np.interp``)."""
        t_s = np.asarray(t_s, float)
        return np.column_stack([np.interp(t_s, self.t, a) for a in (self.x, self.y, np.unwrap(self.yaw))])


@dataclass
class Wall:
    """A floor-plan segment in the world frame (m)."""

    start: tuple[float, float]
    end: tuple[float, float]
    material: str = "concrete"


@dataclass
class FloorPlan:
    walls: list[Wall] = field(default_factory=list)
    #: static objects: (kind, center (x, y), size (w, h), yaw rad)
    objects: list[tuple[str, tuple[float, float], tuple[float, float], float]] = field(default_factory=list)


@runtime_checkable
class CubeStore(Protocol):
    """Random access to a log's ADC cubes by frame position (0-based place in the log), for a
    reader that takes them out of order or in another process (the front-end's worker
    processes). Picklable: a worker process gets its own copy, which opens the files again."""

    def stored_layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """{mode: (shape, dtype)} of the arrays :meth:`read_stored_cubes` returns."""
        ...

    def read_stored_cubes(
        self, position: int, reuse_buffers: bool = False, into: dict[str, np.ndarray] | None = None
    ) -> dict[str, tuple[np.ndarray, float | None]]:
        """{mode: (array as stored, int16 scale or None)}; ``into``: {mode: array of the stored
        layout} to read into."""
        ...

    def read_cubes(self, position: int, reuse_buffers: bool = False) -> dict[str, np.ndarray]:
        """{mode: complex64 cube}, bit-identical to what iterating the log yields."""
        ...


@dataclass(frozen=True)
class CubeStorage:
    """What a log knows about its frames' ADC cubes without reading a frame.

    Attributes:
        log: the log this answer is about. A wrapper that forwards attributes to the log it
            wraps (``__getattr__``) passes the wrapped log's answer on unchanged; that answer
            names the wrapped log, so it does not vouch for the wrapper's frames (see
            :func:`cube_storage_of`).
        store: random access to the cubes the log's frames carry, or None when they carry none.
        frames_without_cubes: the log's frames as iteration yields them, but without their
            cubes (``frame.cubes`` None): for a loop that leaves the cubes to ``store``.
    """

    log: "Log"
    store: CubeStore | None
    frames_without_cubes: Iterable[Frame]


def cube_storage_of(log: "Log") -> CubeStorage | None:
    """``log.cube_storage()`` when it answers for ``log`` itself, else None (unknown: read a
    frame). A wrapper that changes frames on their way (their cubes, say) but forwards the rest
    through ``__getattr__`` would otherwise hand on the wrapped log's store, whose cubes are not
    the ones its frames carry."""
    storage = log.cube_storage()
    return storage if storage is not None and storage.log is log else None


@runtime_checkable
class Log(Protocol):
    """What ``open_log`` returns: a stream of frames in time order plus metadata.

    Iterating never loads the whole log at once.
    """

    path: str
    radar_config: object  # radarslam.radar.RadarConfig or None for point-only sources
    radar_mount: tuple[float, float, float]  # (l_x, l_y, yaw_rad) of the radar in the robot frame
    ground_truth: Trajectory2D | None
    floorplan: FloorPlan | None
    has_wheel_odometry: bool
    has_imu: bool
    #: what made the scans, "radar" or "laser" (labels the kiss-icp peer in eval's tables)
    sensor: str
    #: the scenario file a simulated log came from (replays it alone), None for recorded logs
    scenario_yaml: str | None
    #: the scenario's name (``corridor``, ``family:office:17``) for a simulated log, None for recorded logs
    scenario_name: str | None

    def __iter__(self) -> Iterator[Frame]: ...

    def __len__(self) -> int: ...

    def scene_truth(self) -> object | None:
        """The simulator that re-creates any frame's labelled scatterers (its ``frame_times_s``
        and ``scatterers(mode, t)``, what eval labels map points with, and ``frame(i)``, any
        frame by index) when the log is a scenario simulated on demand, else None (a recorded or
        stored log)."""
        ...

    def cube_storage(self) -> CubeStorage | None:
        """Where the frames' cubes are stored, when the log knows without reading a frame (a
        native log: its manifest), else None. A wrapper that keeps the cubes as they are
        forwards it with its own frames (``CubeStorage(self, store, <its frames without
        cubes>)``); one that changes them returns None."""
        ...
