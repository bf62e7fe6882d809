"""ROS 1 ``.bag`` and ROS 2 (folder, ``.mcap``, ``.db3``) logs through ``rosbags``, no ROS needed.

One :class:`~radarslam.types.Frame` per radar ``sensor_msgs/PointCloud2`` message (or, with
``radar_topic=False``, per ``nav_msgs/Odometry`` message, with no points), carrying the wheel
odometry (``nav_msgs/Odometry``: twist.linear.x, twist.angular.z of the child frame) and gyro
(``sensor_msgs/Imu``) samples received since the previous frame.

Topics are picked by message type when there is one candidate, by ``radar_topic=``,
``odom_topic=``, ``imu_topic=`` otherwise (``False`` disables one); a missing one is an error that
lists the bag's topics.

PointCloud2 is decoded from its field table (names, datatypes, offsets, point_step, row_step,
endianness). Field names: x, y, z; the Doppler from the first of ``velocity, doppler,
v_doppler_mps, radial_velocity, range_rate, vel``; the SNR from ``snr_db, snr, intensity, power``;
``field_map={"radial_velocity": "my_doppler", "snr_db": "my_snr", "x": ...}`` overrides.
``doppler_sign`` maps the source's convention to this project's (receding > 0):
``radial_velocity = doppler_sign * field``. For ``ti_mmwave_rospkg`` the field is already
receding-positive (``doppler_sign=+1``, the default): RIO, which recorded the demo bag, solves
``u . v_radar = -velocity``; tests/test_rosbag.py checks it against the gyro through the lever arm.

Radar extrinsic: ``calibration="auto"`` (default) uses a RIO calibration YAML found beside the bag
whose ``topic_radar_scan`` is one of the bag's topics (the TI demo bag's is), so ``radarslam run
BAG`` needs no option; ``calibration=PATH`` names one (a RIO calibration YAML: ``l_b_r_*`` translation and
``q_b_r_*`` rotation of the radar frame in the body frame; RIO's radar frame has the boresight
on its y axis, i.e. ti_mmwave's (x, y) = (y_rio, -x_rio), which is applied) or
``radar_extrinsic={"translation": [x, y, z], "quaternion_xyzw": [...]}`` (radar frame = the point
cloud's frame, in the robot/body frame); ``calibration=None`` and no extrinsic: the identity. The 3D extrinsic R =
R_z(yaw) R_tilt is split into its
heading and a tilt; points are delivered in the *levelled* radar frame (R_tilt applied: x the
horizontal boresight, z up along the body z axis; Doppler is a scalar along the line of sight
and is unchanged), so ``radar_mount = (l_x, l_y, yaw)`` is exact for the 2D back-end and
``radar_height_m = l_z``.

Gyro: ``imu_yaw_axis="gravity"`` (default) projects the angular velocity on the up direction,
tracked in the body frame by a complementary filter (gyro propagation, accelerometer correction
with time constant ``imu_gravity_tau_s``); ``"z"`` takes angular_velocity.z.

Time: ``time_source="auto"`` (default) uses header stamps when every used topic has non-zero
stamps on one clock, else the recording time of every message: drivers leave stamps zero
(ti_mmwave), and the demo bag's IMU stamps are 3.9 days off the recording clock. ``"bag"`` /
``"header"`` force one. Odometry twist: ``odom_twist_hold="backward"`` (default) takes the twist
of message k as the mean velocity over (t_{k-1}, t_k] (diff-drive controllers differentiate the
wheels; on the TurtleBot MCAP this integrates to the pose field within 1 cm over 34 m, holding
it forward gives 0.2 m): the sample starts at t_{k-1}, or just after a frame that came between.
At open the odometry topic must cover the radar frames (the rules of
:mod:`radarslam.datasets.odometry_check`, on the recording clock). Within each topic times must
increase strictly: a message stamped at or before the previous one of its topic is moved to 1 us
after it (one warning with the count per pass).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import yaml

from radarslam.datasets import odometry_check as oc
from radarslam.datasets.registry import Reader, register_reader
from radarslam.errors import LogFormatError
from radarslam.types import Frame, ImuSamples, OdometrySamples, Trajectory2D, empty_points

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"

#: sensor_msgs/PointField datatype -> numpy kind
_PF_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_CANDIDATES = {
    "x": ("x",),
    "y": ("y",),
    "z": ("z",),
    "radial_velocity": ("velocity", "doppler", "v_doppler_mps", "radial_velocity", "range_rate", "vel"),
    "snr_db": ("snr_db", "snr", "intensity", "power"),
}
#: the ``mode`` label of points from a single-mode 3D radar
RADAR_MODE = "long"


def _claims(path: Path) -> bool:
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in (".bag", ".mcap", ".db3")


def _quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([qx, qy, qz, qw]).as_matrix()


def read_rio_calibration(path: str | Path) -> dict[str, Any]:
    """A RIO calibration YAML -> {"translation": (3,), "R_body_radar": (3, 3), "topics": {...}}.

    ``R_body_radar`` maps the point cloud's (ti_mmwave) frame into the body frame; RIO's own radar
    frame, which the file describes, has the boresight on y (rio_utils/radar_point_cloud.cpp reads
    ti_mmwave points as x_rio = -y, y_rio = x), so R = R_body_rio @ R_z(+90 deg).
    """
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
        t = np.array([float(doc[f"l_b_r_{a}"]) for a in "xyz"])
        q = [float(doc[f"q_b_r_{a}"]) for a in "xyzw"]
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise LogFormatError(p, f"not a RIO calibration file (l_b_r_x/y/z, q_b_r_x/y/z/w): {exc}") from None
    rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    topics = {k: v for k, v in doc.items() if k.startswith("topic_")}
    return {"translation": t, "R_body_radar": _quat_to_matrix(*q) @ rz90, "topics": topics}


def split_extrinsic(R_body_radar: np.ndarray) -> tuple[float, np.ndarray]:
    """R = R_z(yaw) @ R_tilt: the heading of the boresight in the body plane and the tilt (3, 3)."""
    yaw = math.atan2(R_body_radar[1, 0], R_body_radar[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return yaw, Rz.T @ R_body_radar


def pointcloud2_array(msg: Any, path: str, frame: int) -> np.ndarray:
    """Decode a PointCloud2 into a structured array with one field per PointField (first element)."""
    names, formats, offsets = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        kind = _PF_TYPES.get(int(f.datatype))
        if kind is None:
            raise LogFormatError(path, f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}", frame=frame)
        if f.name in names:
            continue
        names.append(f.name)
        formats.append(order + kind)
        offsets.append(int(f.offset))
    step = int(msg.point_step)
    width, height, row_step = int(msg.width), int(msg.height), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    n = width * height
    if n == 0:
        return np.zeros(
            0, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": max(step, 1)})
        )
    if step <= 0 or any(o + np.dtype(fm).itemsize > step for o, fm in zip(offsets, formats)):
        raise LogFormatError(path, f"PointCloud2 fields do not fit in point_step {step}", frame=frame)
    if row_step < width * step or data.size < height * row_step:
        raise LogFormatError(
            path, f"PointCloud2 data holds {data.size} bytes, needs {height} x {row_step}", frame=frame
        )
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * step]
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    return np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dt)


def _eps(t: float) -> float:
    """The smallest useful time step after t (s): 1 ns, or 4 ulp of t for large clocks."""
    return max(1e-9, 4.0 * float(np.spacing(abs(t))))


def _stamp_s(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _yaw_of(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class _GravityTracker:
    """Up direction in the body frame: gyro-propagated, pulled towards the accelerometer."""

    def __init__(self, tau_s: float):
        self.tau_s = tau_s
        self.up: np.ndarray | None = None
        self.t: float | None = None

    def update(self, t: float, omega: np.ndarray, acc: np.ndarray) -> np.ndarray:
        na = float(np.linalg.norm(acc))
        if self.up is None:
            self.up = acc / na if na > 1e-6 and np.all(np.isfinite(acc)) else np.array([0.0, 0.0, 1.0])
            self.t = t
            return self.up
        dt = max(0.0, t - self.t)
        self.t = t
        # a vector fixed in the world rotates by -omega in the body frame
        up = self.up - np.cross(omega, self.up) * dt
        if na > 1e-6 and np.all(np.isfinite(acc)):
            alpha = dt / (self.tau_s + dt)
            up = (1.0 - alpha) * up + alpha * acc / na
        n = float(np.linalg.norm(up))
        self.up = up / n if n > 1e-9 and np.isfinite(n) else self.up
        return self.up


_OPTIONS = (
    "radar_topic",
    "odom_topic",
    "imu_topic",
    "field_map",
    "doppler_sign",
    "calibration",
    "radar_extrinsic",
    "time_source",
    "imu_yaw_axis",
    "imu_gravity_tau_s",
    "odom_twist_hold",
)


class RosbagLog:
    """A ROS 1/2 bag opened for streaming (see the module docstring).

    Attributes follow :class:`radarslam.types.Log`, plus ``topics`` {topic: (msgtype, count)},
    ``radar_topic``/``odom_topic``/``imu_topic`` (None when absent), ``radar_height_m`` and
    ``R_tilt`` (3, 3) of the levelling.
    """

    radar_config = None
    floorplan = None
    ground_truth = None
    scenario_yaml = None  # a recorded log
    scenario_name = None

    sensor = "radar"  # what made the scans (Log protocol)

    def __init__(
        self,
        path: str | Path,
        *,
        radar_topic: str | bool | None = None,
        odom_topic: str | bool | None = None,
        imu_topic: str | bool | None = None,
        field_map: dict[str, str] | None = None,
        doppler_sign: float = 1.0,
        calibration: str | Path | None = "auto",
        radar_extrinsic: dict[str, Any] | None = None,
        time_source: str = "auto",
        odom_twist_hold: str = "backward",
        imu_yaw_axis: str = "gravity",
        imu_gravity_tau_s: float = 1.0,
    ):
        self.path = str(path)
        if time_source not in ("auto", "bag", "header"):
            raise LogFormatError(path, f"time_source must be 'auto', 'bag' or 'header', got {time_source!r}")
        if odom_twist_hold not in ("backward", "forward"):
            raise LogFormatError(path, f"odom_twist_hold must be 'backward' or 'forward', got {odom_twist_hold!r}")
        self.odom_twist_hold = odom_twist_hold
        if imu_yaw_axis not in ("gravity", "z"):
            raise LogFormatError(path, f"imu_yaw_axis must be 'gravity' or 'z', got {imu_yaw_axis!r}")
        if doppler_sign not in (1, -1, 1.0, -1.0):
            raise LogFormatError(path, f"doppler_sign must be +1 or -1, got {doppler_sign!r}")
        self.doppler_sign = float(doppler_sign)
        self.time_source = time_source
        self.imu_yaw_axis = imu_yaw_axis
        self.imu_gravity_tau_s = float(imu_gravity_tau_s)
        self.field_map = dict(field_map or {})
        unknown = sorted(set(self.field_map) - set(_CANDIDATES))
        if unknown:
            raise LogFormatError(path, f"field_map keys {unknown} unknown; known: {sorted(_CANDIDATES)}")

        cal_topics: dict[str, str] = {}
        t_br, R_br = np.zeros(3), np.eye(3)
        self.topics = self._read_topics()
        if calibration == "auto":
            calibration = None if radar_extrinsic is not None else self._find_calibration()
        self.calibration = str(calibration) if calibration is not None else None
        if calibration is not None:
            cal = read_rio_calibration(calibration)
            t_br, R_br, cal_topics = cal["translation"], cal["R_body_radar"], cal["topics"]
        if radar_extrinsic is not None:
            try:
                t_br = np.asarray(radar_extrinsic.get("translation", [0.0, 0.0, 0.0]), dtype=float).reshape(3)
                R_br = _quat_to_matrix(*radar_extrinsic.get("quaternion_xyzw", [0.0, 0.0, 0.0, 1.0]))
            except (TypeError, ValueError, AttributeError) as exc:
                raise LogFormatError(
                    path, f"radar_extrinsic needs translation [3] and quaternion_xyzw [4]: {exc}"
                ) from None
        yaw, self.R_tilt = split_extrinsic(R_br)
        self.radar_mount = (float(t_br[0]), float(t_br[1]), float(yaw))
        self.radar_height_m = float(t_br[2])

        listing = ", ".join(f"{t} ({m}, {n})" for t, (m, n) in sorted(self.topics.items())) or "none"
        self.radar_topic = self._pick(
            radar_topic, POINTCLOUD2, cal_topics.get("topic_radar_scan"), "radar", required=True, listing=listing
        )
        self.odom_topic = self._pick(odom_topic, ODOMETRY, None, "odometry", required=False, listing=listing)
        self.imu_topic = self._pick(imu_topic, IMU, cal_topics.get("topic_imu"), "IMU", required=False, listing=listing)
        self.has_wheel_odometry = self.odom_topic is not None
        self.has_imu = self.imu_topic is not None
        if self.radar_topic is None and self.odom_topic is None:
            raise LogFormatError(path, f"radar_topic=False needs an odometry topic to make frames; topics: {listing}")
        if time_source == "auto":
            self.time_source = self._auto_time_source()
        clock = self.radar_topic or self.odom_topic
        self._n_frames = self.topics[clock][1]
        if self._n_frames == 0:
            raise LogFormatError(path, f"empty log: topic {clock} has no messages")
        self.odometry_coverage = self._check_odometry()

    def _check_odometry(self) -> oc.OdometryCoverage | None:
        """The odometry topic covers the radar frames (radarslam.datasets.odometry_check), judged
        on the recording clock (the order the frames take the messages in); every twist is one a
        ground robot reports. Reads the odometry messages and the radar messages' times once."""
        if self.odom_topic is None:
            return None
        t_odo, t_radar, values = [], [], []
        try:
            with self._reader() as r:
                conns = [c for c in r.connections if c.topic in (self.odom_topic, self.radar_topic)]
                for c, t_ns, raw in r.messages(connections=conns):
                    if c.topic == self.radar_topic:
                        t_radar.append(t_ns * 1e-9)
                        continue
                    tw = r.deserialize(raw, c.msgtype).twist.twist
                    t_odo.append(t_ns * 1e-9)
                    values.append((float(tw.linear.x), float(tw.angular.z)))
        except Exception as exc:  # rosbags' read and deserialisation errors have no common base
            raise LogFormatError(self.path, f"cannot read odometry ({type(exc).__name__}: {exc})") from None
        v = np.array(values, dtype=float).reshape(-1, 2)
        oc.check_twists(self.path, v[:, 0], v[:, 1])
        oc.check_duplicates(self.path, t_odo, v)
        t_frames = t_radar or t_odo  # an odometry-only log: its frames are the odometry messages
        span = (min(t_frames), max(t_frames))
        return oc.check_coverage(self.path, np.sort(t_odo), span, len(t_frames), first_frame_takes_earlier=True)

    # -- opening -------------------------------------------------------------------------------

    def _reader(self):
        from rosbags.highlevel import AnyReader

        return AnyReader([Path(self.path)])

    def _read_topics(self) -> dict[str, tuple[str, int]]:
        try:
            with self._reader() as r:
                out: dict[str, tuple[str, int]] = {}
                for c in r.connections:
                    m, n = out.get(c.topic, (c.msgtype, 0))
                    out[c.topic] = (m, n + int(c.msgcount))
                return out
        except LogFormatError:
            raise
        except Exception as exc:  # rosbags raises its own ReaderError/AnyReaderError types per backend
            raise LogFormatError(
                self.path, f"cannot read bag ({type(exc).__name__}: {exc}); truncated or not a ROS bag?"
            ) from None

    def _find_calibration(self) -> Path | None:
        """A RIO calibration YAML beside the bag whose ``topic_radar_scan`` is one of its topics."""
        folder = Path(self.path).parent if Path(self.path).is_file() else Path(self.path)
        for cand in sorted(folder.glob("*.yaml")):
            if cand.name == "metadata.yaml":
                continue
            try:
                doc = yaml.safe_load(cand.read_text())
            except (OSError, yaml.YAMLError, UnicodeDecodeError):
                continue
            if isinstance(doc, dict) and doc.get("topic_radar_scan") in self.topics and "q_b_r_w" in doc:
                log.info("%s: radar extrinsic from %s", self.path, cand)
                return cand
        return None

    def _auto_time_source(self) -> str:
        """``header`` when every used topic has non-zero header stamps on one clock (their offsets
        to the recording time agree within 1 s, judged on each topic's first message), else ``bag``."""
        wanted = [t for t in (self.radar_topic, self.odom_topic, self.imu_topic) if t]
        offsets: dict[str, float] = {}
        try:
            with self._reader() as r:
                for c in r.connections:
                    if c.topic in wanted and c.topic not in offsets:
                        for _, t_ns, raw in r.messages(connections=[c]):
                            stamp = _stamp_s(r.deserialize(raw, c.msgtype).header.stamp)
                            offsets[c.topic] = stamp - t_ns * 1e-9 if stamp > 0 else math.nan
                            break
        except Exception as exc:  # rosbags' reader/deserialiser errors have no common base
            raise LogFormatError(self.path, f"cannot read bag ({type(exc).__name__}: {exc})") from None
        vals = np.array(list(offsets.values()))
        if vals.size and np.all(np.isfinite(vals)) and np.ptp(vals) < 1.0:
            return "header"
        return "bag"

    def _pick(self, given, msgtype: str, from_cal: str | None, what: str, *, required: bool, listing: str):
        if given is False:
            return None
        if isinstance(given, str):
            if given not in self.topics:
                raise LogFormatError(self.path, f"{what} topic {given!r} not in the bag; topics: {listing}")
            if self.topics[given][0] != msgtype:
                raise LogFormatError(
                    self.path,
                    f"{what} topic {given!r} is {self.topics[given][0]}, expected {msgtype}; topics: {listing}",
                )
            return given
        cands = sorted(t for t, (m, _) in self.topics.items() if m == msgtype)
        if from_cal in cands:
            return from_cal
        if len(cands) == 1:
            return cands[0]
        if not cands:
            if required:
                raise LogFormatError(
                    self.path,
                    f"no {what} topic ({msgtype}) in the bag; topics: {listing} "
                    f"(radar_topic=False reads an odometry-only log)",
                )
            return None
        raise LogFormatError(
            self.path,
            f"several {what} topics ({', '.join(cands)}); choose one with {what.lower()}_topic=...; topics: {listing}",
        )

    # -- decoding ------------------------------------------------------------------------------

    def _points(self, msg: Any, frame: int) -> np.ndarray:
        raw = pointcloud2_array(msg, self.path, frame)
        names = set(raw.dtype.names or ())
        chosen: dict[str, str | None] = {}
        for key, cands in _CANDIDATES.items():
            if key in self.field_map:
                name = self.field_map[key]
                if name not in names:
                    raise LogFormatError(
                        self.path,
                        f"{self.radar_topic}: field_map {key}={name!r} not among "
                        f"the PointCloud2 fields {sorted(names)}",
                        frame=frame,
                    )
                chosen[key] = name
            else:
                chosen[key] = next((c for c in cands if c in names), None)
        if chosen["x"] is None or chosen["y"] is None:
            raise LogFormatError(
                self.path,
                f"{self.radar_topic}: PointCloud2 without x/y fields (has {sorted(names)}; map them with field_map)",
                frame=frame,
            )
        n = raw.size
        p = (
            np.column_stack(
                [
                    raw[chosen["x"]].astype(float),
                    raw[chosen["y"]].astype(float),
                    raw[chosen["z"]].astype(float) if chosen["z"] else np.zeros(n),
                ]
            )
            @ self.R_tilt.T
        )
        pts = empty_points(n)
        pts["x"], pts["y"], pts["z"] = p[:, 0], p[:, 1], p[:, 2]
        pts["range"] = np.linalg.norm(p, axis=1)
        pts["azimuth"] = np.arctan2(p[:, 1], p[:, 0])
        pts["radial_velocity"] = (
            self.doppler_sign * raw[chosen["radial_velocity"]].astype(float) if chosen["radial_velocity"] else np.nan
        )
        if chosen["snr_db"]:
            pts["snr_db"] = raw[chosen["snr_db"]].astype(float)
        pts["mode"] = RADAR_MODE
        keep = np.isfinite(pts["x"]) & np.isfinite(pts["y"]) & np.isfinite(pts["z"])
        return pts[keep]

    def _time(self, msg: Any, t_bag_ns: int) -> float:
        if self.time_source == "header":
            return _stamp_s(msg.header.stamp)
        return t_bag_ns * 1e-9

    def __len__(self) -> int:
        return self._n_frames

    def scene_truth(self) -> None:
        """None: a recorded log."""
        return None

    def cube_storage(self) -> None:
        """None: a bag holds points, decoded from its messages on iteration: no cube store."""
        return None

    def _messages(self) -> Iterator[tuple[str, float, Any]]:
        wanted = {t for t in (self.radar_topic, self.odom_topic, self.imu_topic) if t}
        try:
            with self._reader() as r:
                conns = [c for c in r.connections if c.topic in wanted]
                for c, t_ns, raw in r.messages(connections=conns):
                    try:
                        msg = r.deserialize(raw, c.msgtype)
                    except Exception as exc:  # rosbags' deserialisation errors have no common base
                        raise LogFormatError(
                            self.path, f"{c.topic}: cannot decode message at t={t_ns * 1e-9:.9f} s ({exc})"
                        ) from None
                    yield c.topic, self._time(msg, t_ns), msg
        except LogFormatError:
            raise
        except Exception as exc:
            raise LogFormatError(self.path, f"cannot read bag ({type(exc).__name__}: {exc})") from None

    def __iter__(self) -> Iterator[Frame]:
        k = 0
        odo_t: list[float] = []
        odo_v: list[float] = []
        odo_w: list[float] = []
        imu_t: list[float] = []
        imu_w: list[float] = []
        grav = _GravityTracker(self.imu_gravity_tau_s)

        def frame(t: float, points: np.ndarray | None) -> Frame:
            nonlocal last_frame_t
            last_frame_t = t
            f = Frame(
                index=k,
                t=t,
                points=points,
                odometry=OdometrySamples(np.array(odo_t), np.array(odo_v), np.array(odo_w)),
                imu=ImuSamples(np.array(imu_t), np.array(imu_w)) if self.imu_topic else None,
            )
            for buf in (odo_t, odo_v, odo_w, imu_t, imu_w):
                buf.clear()
            return f

        last: dict[str, float] = {}
        n_fixed = 0
        prev_odom_t: float | None = None
        last_frame_t: float | None = None
        for topic, t, msg in self._messages():
            # each stream must increase strictly (recorders stamp bursts with one time): a repeated
            # or earlier time becomes 1 us after the previous message of that topic
            prev = last.get(topic)
            if prev is not None and not t > prev:
                t = prev + max(1e-6, _eps(prev))
                n_fixed += 1
            if topic != self.radar_topic and last_frame_t is not None and not t > last_frame_t:
                # a sample stamped with the frame before it belongs to the next frame's interval
                t = last_frame_t + _eps(last_frame_t)
                n_fixed += 1
            last[topic] = t
            if topic == self.imu_topic:
                om = msg.angular_velocity
                omega = np.array([om.x, om.y, om.z], dtype=float)
                if self.imu_yaw_axis == "z":
                    imu_w.append(float(omega[2]))
                else:
                    a = msg.linear_acceleration
                    up = grav.update(t, omega, np.array([a.x, a.y, a.z], dtype=float))
                    imu_w.append(float(omega @ up))
                imu_t.append(t)
            elif topic == self.odom_topic:
                # "backward": the twist is the mean over the interval since the previous message
                # (diff-drive controllers differentiate the wheel positions), so in the back-end's
                # forward-hold convention it starts at the previous message's time -- or just
                # after the last frame when that came in between
                t_start = t
                if self.odom_twist_hold == "backward" and prev_odom_t is not None:
                    t_start = (
                        max(prev_odom_t, last_frame_t + _eps(last_frame_t)) if last_frame_t is not None else prev_odom_t
                    )
                    if odo_t and not t_start > odo_t[-1]:
                        t_start = t
                prev_odom_t = t
                odo_t.append(t_start)
                odo_v.append(float(msg.twist.twist.linear.x))
                odo_w.append(float(msg.twist.twist.angular.z))
                if self.radar_topic is None:
                    yield frame(t, empty_points(0))
                    k += 1
            elif topic == self.radar_topic:
                yield frame(t, self._points(msg, k))
                k += 1
        if n_fixed:
            log.warning(
                "%s: %d messages had a time not after the previous one on their topic; "
                "moved to 1 us after it (file order kept)",
                self.path,
                n_fixed,
            )

    def odometry_poses(self) -> Trajectory2D:
        """The pose field of the odometry messages (x, y, yaw of the child frame in the odometry
        frame) at their times: the odometry's own dead-reckoned trajectory."""
        if self.odom_topic is None:
            raise LogFormatError(self.path, "no odometry topic in this log")
        t, x, y, yaw = [], [], [], []
        for topic, tt, msg in self._messages():
            if topic == self.odom_topic:
                p = msg.pose.pose
                t.append(tt), x.append(p.position.x), y.append(p.position.y), yaw.append(_yaw_of(p.orientation))
        return Trajectory2D(np.array(t), np.array(x), np.array(y), np.array(yaw))


def open_rosbag(path: str | Path, **options: Any) -> RosbagLog:
    """Open a ROS 1/2 bag; options are :class:`RosbagLog` keyword arguments."""
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise LogFormatError(path, f"unknown ROS bag reader option(s) {unknown}; known: {list(_OPTIONS)}")
    return RosbagLog(path, **options)


register_reader(Reader("rosbag", _claims, open_rosbag, "ROS 1 .bag, ROS 2 folder/.mcap/.db3 via rosbags"))
