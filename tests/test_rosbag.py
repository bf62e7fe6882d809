"""ROS bag reader: the TI radar bag and the TurtleBot MCAP against physics and their own pose
fields, synthetic bags written with rosbags for the field-table decoding, and bad input."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import gtsam
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from radarslam.datasets import open_log
from radarslam.datasets.realdata import TI_BAG, TI_CALIB, TURTLEBOT_MCAP
from radarslam.errors import LogFormatError
from radarslam.frontend import estimate_ego_velocity

TS = get_typestore(Stores.ROS1_NOETIC)
FLOAT32, FLOAT64 = 7, 8


@pytest.fixture(scope="module")
def ti(real):
    log = open_log(real(TI_BAG), calibration=real(TI_CALIB))
    return log, list(log)


# ---- the TI radar bag -----------------------------------------------------------------------------


def test_ti_bag_all_scans_with_velocities(ti):
    log, frames = ti
    assert len(log) == len(frames) == 412
    assert log.radar_topic == "/ti_mmwave/radar_scan_pcl" and log.imu_topic == "/sensor_platform/imu"
    assert log.odom_topic is None and not log.has_wheel_odometry and log.has_imu
    assert log.time_source == "bag"  # the driver leaves the radar stamps at zero
    assert all(19 <= len(f.points) <= 87 for f in frames)  # the data README
    assert all(np.isfinite(f.points["radial_velocity"]).all() for f in frames)
    assert sum(np.any(f.points["radial_velocity"] != 0) for f in frames) > 150  # moving half the time
    t = np.array([f.t for f in frames])
    assert np.all(np.diff(t) > 0) and 39.0 < t[-1] - t[0] < 40.3
    # ~410 Hz gyro: about 20 samples a scan, all inside the frame interval
    n_imu = np.array([len(f.imu) for f in frames[1:]])
    assert 15 < n_imu.mean() < 25
    assert all(np.all((f.imu.t > p.t) & (f.imu.t <= f.t)) for p, f in zip(frames, frames[1:]))
    # the calibration puts this radar on the right ("radar_right" trigger topic), 3 cm off centre
    assert -90 < math.degrees(log.radar_mount[2]) < 0
    assert log.radar_mount[:2] == pytest.approx((0.03, 0.03))


def _imu_3d(path):
    with AnyReader([Path(path)]) as r:
        conns = [c for c in r.connections if c.topic == "/sensor_platform/imu"]
        t, w = [], []
        for c, t_ns, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            t.append(t_ns * 1e-9)
            w.append([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z])
    return np.array(t), np.array(w)


def test_ti_doppler_sign_explains_how_the_scene_moves(ti):
    """With the reader's sign (receding > 0), the ego-velocity fitted to the Doppler, integrated over
    0.3 s and combined with the gyro's rotation, moves each scan onto an earlier one better than the
    opposite sign does: the Doppler convention is checked against the geometry, not assumed."""
    log, frames = ti
    t_imu, w_imu = _imu_3d(log.path)
    c, s = math.cos(log.radar_mount[2]), math.sin(log.radar_mount[2])
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # levelled radar frame -> body frame
    fits = [estimate_ego_velocity(f.points, use_z=True, velocity_resolution_mps=0.125) for f in frames]

    def body(f):
        return np.column_stack([f.points["x"], f.points["y"], f.points["z"]]) @ Rz.T

    def rotation(t0, t1):
        R, tt = np.eye(3), t0
        sel = (t_imu > t0) & (t_imu <= t1)
        for ti_, wi in zip(t_imu[sel], w_imu[sel]):
            R = R @ Rotation.from_rotvec(wi * (ti_ - tt)).as_matrix()
            tt = ti_
        return R

    score = {+1: [], -1: []}
    for k in range(0, len(frames) - 3, 2):
        a, b = frames[k], frames[k + 3]
        if not all(fits[j].accepted for j in range(k, k + 4)):
            continue
        v_body = np.mean([Rz @ fits[j].velocity_mps for j in range(k, k + 4)], axis=0)
        R = rotation(a.t, b.t)
        tree = cKDTree(body(a))
        for sign in score:
            d, _ = tree.query(body(b) @ R.T + sign * v_body * (b.t - a.t))
            score[sign].append(np.median(d))
    assert len(score[1]) > 100
    assert np.median(score[1]) < 0.85 * np.median(score[-1])


def test_ti_gyro_yaw_rate_about_gravity(real, ti):
    """The yaw rate about the tracked up direction agrees with angular_velocity.z while the
    platform is roughly level, and differs from it (3D hand-held motion) by a measurable amount."""
    log, frames = ti
    z_log = open_log(log.path, calibration=real(TI_CALIB), imu_yaw_axis="z")
    g = np.concatenate([f.imu.yaw_rate_radps for f in frames])
    z = np.concatenate([f.imu.yaw_rate_radps for f in z_log])
    assert g.shape == z.shape
    assert np.corrcoef(g, z)[0, 1] > 0.9
    assert 0.0 < np.sqrt(np.mean((g - z) ** 2)) < 0.5 * np.std(z)


def test_ti_points_are_levelled(real, ti):
    """Levelled points keep their range (a rotation) and Doppler; the raw frame is upside down
    (the calibration's radar z points down), so without levelling the heights flip sign."""
    log, frames = ti
    raw = open_log(log.path, radar_extrinsic={"translation": [0.03, 0.03, -0.06]})
    assert raw.calibration is None and np.array_equal(raw.R_tilt, np.eye(3))
    auto = open_log(log.path)  # the calibration file beside the bag is found
    assert auto.calibration == str(real(TI_CALIB)) and auto.radar_mount == log.radar_mount
    f_lev, f_raw = frames[200], list(raw)[200]
    assert np.allclose(f_lev.points["range"], f_raw.points["range"])
    assert np.array_equal(f_lev.points["radial_velocity"], f_raw.points["radial_velocity"])
    assert np.allclose(np.linalg.norm(log.R_tilt @ [0, 0, 1.0]), 1.0)
    assert (log.R_tilt @ [0, 0, 1.0])[2] < -0.9  # radar z is body-down: mounted upside down


# ---- the TurtleBot MCAP ----------------------------------------------------------------------------


def _dead_reckon(samples_t, v, w, start, query_t):
    """gtsam Pose2 exponential map, each (v, w) held from its time to the next (forward)."""
    pose = gtsam.Pose2(*start)
    out, j = [], 0
    t_cur, vw = None, (0.0, 0.0)
    for tq in query_t:
        while j < len(samples_t) and samples_t[j] <= tq:
            if t_cur is not None:
                pose = pose.compose(
                    gtsam.Pose2.Expmap(np.array([vw[0] * (samples_t[j] - t_cur), 0, vw[1] * (samples_t[j] - t_cur)]))
                )
            t_cur, vw = samples_t[j], (v[j], w[j])
            j += 1
        dt = tq - t_cur if t_cur is not None else 0.0
        at = pose.compose(gtsam.Pose2.Expmap(np.array([vw[0] * dt, 0, vw[1] * dt])))
        out.append([at.x(), at.y(), at.theta()])
    return np.array(out)


def test_mcap_odometry_twist_integrates_to_its_pose_field(real):
    """TOLERANCE: over the 34 m drive, the integrated twist stays within 2 cm and 0.5 deg of the
    pose field of the same messages (measured: 7 mm, 0.21 deg)."""
    path = real(TURTLEBOT_MCAP)
    log = open_log(path, radar_topic=False)
    assert log.odom_topic == "/odom" and log.has_wheel_odometry and not log.has_imu
    assert log.time_source == "header"
    frames = list(log)
    assert len(frames) == 2639
    t = np.concatenate([f.odometry.t for f in frames])
    v = np.concatenate([f.odometry.v_mps for f in frames])
    w = np.concatenate([f.odometry.w_radps for f in frames])
    assert np.all(np.diff(t) > 0)
    ref = log.odometry_poses()
    assert np.sum(np.hypot(np.diff(ref.x), np.diff(ref.y))) > 30.0
    dr = _dead_reckon(t, v, w, ref.xyyaw[0], ref.t)
    assert np.hypot(dr[:, 0] - ref.x, dr[:, 1] - ref.y).max() < 0.02
    dyaw = (dr[:, 2] - ref.yaw + np.pi) % (2 * np.pi) - np.pi
    assert np.degrees(np.abs(dyaw)).max() < 0.5
    # holding each twist forward instead (the wrong convention for this driver) is 10x worse
    fwd = list(open_log(path, radar_topic=False, odom_twist_hold="forward"))
    tf = np.concatenate([f.odometry.t for f in fwd])
    drf = _dead_reckon(tf, v, w, ref.xyyaw[0], ref.t)
    assert np.hypot(drf[:, 0] - ref.x, drf[:, 1] - ref.y).max() > 0.1


# ---- synthetic bags --------------------------------------------------------------------------------


def _cloud(fields, points_bytes, width, point_step, row_step=None, height=1, bigendian=False):
    PF = TS.types["sensor_msgs/msg/PointField"]
    H = TS.types["std_msgs/msg/Header"]
    T = TS.types["builtin_interfaces/msg/Time"]
    PC = TS.types["sensor_msgs/msg/PointCloud2"]
    return PC(
        header=H(seq=0, stamp=T(sec=0, nanosec=0), frame_id="radar"),
        height=height,
        width=width,
        fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=row_step or point_step * width,
        data=np.frombuffer(points_bytes, dtype=np.uint8),
        is_dense=True,
    )


def _write_bag(path, messages, topic="/radar/points", msgtype="sensor_msgs/msg/PointCloud2"):
    with Writer(path) as w:
        conn = w.add_connection(topic, msgtype, typestore=TS)
        for k, msg in enumerate(messages):
            w.write(conn, 1_000_000_000 + k * 100_000_000, TS.serialize_ros1(msg, msgtype))
    return path


def test_field_table_offsets_padding_types_and_doppler_sign(tmp_path):
    """A big-endian cloud with float64 Doppler named 'doppler', padding and a row_step larger
    than width * point_step decodes to the right points; doppler_sign=-1 flips an approaching-
    positive driver into receding > 0."""
    rng = np.random.default_rng(0)
    n = 7
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "snr", "doppler"],
            "formats": [">f4", ">f4", ">f4", ">f4", ">f8"],
            "offsets": [0, 4, 8, 16, 24],
            "itemsize": 40,
        }
    )
    rec = np.zeros(n, dtype=dt)
    rec["x"], rec["y"], rec["z"] = rng.uniform(1, 5, n), rng.uniform(-2, 2, n), rng.uniform(-0.5, 0.5, n)
    rec["snr"], rec["doppler"] = rng.uniform(5, 30, n), rng.uniform(-2, 2, n)
    data = rec.tobytes() + b"\0" * 16  # row padding
    fields = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("snr", 16, FLOAT32), ("doppler", 24, FLOAT64)]
    bag = _write_bag(tmp_path / "r.bag", [_cloud(fields, data, n, 40, row_step=40 * n + 16, bigendian=True)])
    pts = next(iter(open_log(bag, doppler_sign=-1))).points
    assert np.allclose(pts["x"], rec["x"]) and np.allclose(pts["y"], rec["y"]) and np.allclose(pts["z"], rec["z"])
    assert np.allclose(pts["radial_velocity"], -rec["doppler"]) and np.allclose(pts["snr_db"], rec["snr"])
    assert np.allclose(
        pts["range"], np.linalg.norm(np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(float), axis=1)
    )
    # a custom name mapping reads a field the defaults would not pick
    pts2 = next(iter(open_log(bag, field_map={"radial_velocity": "snr"}))).points
    assert np.allclose(pts2["radial_velocity"], rec["snr"])


def test_ego_velocity_from_a_synthetic_3d_scene(tmp_path):
    """Doppler synthesised with the project's convention (v_r = -v . u) for a radar moving at
    (0.8, -0.3, 0.1) m/s is read back and the 3D estimator recovers that velocity."""
    rng = np.random.default_rng(1)
    n = 40
    p = np.column_stack([rng.uniform(1, 8, n), rng.uniform(-4, 4, n), rng.uniform(-1, 1, n)])
    u = p / np.linalg.norm(p, axis=1, keepdims=True)
    v_true = np.array([0.8, -0.3, 0.1])
    dt = np.dtype(
        {"names": ["x", "y", "z", "velocity"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12], "itemsize": 16}
    )
    rec = np.zeros(n, dtype=dt)
    rec["x"], rec["y"], rec["z"], rec["velocity"] = p[:, 0], p[:, 1], p[:, 2], -u @ v_true
    fields = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("velocity", 12, FLOAT32)]
    bag = _write_bag(tmp_path / "s.bag", [_cloud(fields, rec.tobytes(), n, 16)])
    fr = next(iter(open_log(bag)))
    res = estimate_ego_velocity(fr.points, use_z=True, velocity_resolution_mps=0.05)
    assert res.accepted and np.allclose(res.velocity_mps, v_true, atol=1e-4)


# ---- bad input -------------------------------------------------------------------------------------


def test_bag_without_radar_topic_lists_topics(real):
    with pytest.raises(LogFormatError, match=r"no radar topic .*topics: .*/odom \(nav_msgs/msg/Odometry, 2639\)"):
        open_log(real(TURTLEBOT_MCAP))


def test_pointcloud_without_xy_fields(tmp_path):
    fields = [("a", 0, FLOAT32), ("b", 4, FLOAT32)]
    bag = _write_bag(tmp_path / "noxy.bag", [_cloud(fields, np.zeros(8, np.float32).tobytes(), 4, 8)])
    with pytest.raises(
        LogFormatError, match=r"noxy\.bag, frame 0: /radar/points: PointCloud2 without x/y fields \(has \['a', 'b'\]"
    ):
        list(open_log(bag))


def test_truncated_bag(real, tmp_path):
    src = real(TI_BAG)
    dst = tmp_path / "cut.bag"
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        fo.write(fi.read(1_000_000))
    with pytest.raises(LogFormatError, match=r"cut\.bag: cannot read bag"):
        open_log(dst)


def test_empty_bag(tmp_path):
    bag = _write_bag(tmp_path / "empty.bag", [])
    with pytest.raises(LogFormatError, match="empty log"):
        open_log(bag)


def test_unknown_option_and_topic(tmp_path):
    bag = _write_bag(
        tmp_path / "one.bag", [_cloud([("x", 0, FLOAT32), ("y", 4, FLOAT32)], np.ones(2, np.float32).tobytes(), 1, 8)]
    )
    with pytest.raises(LogFormatError, match="unknown ROS bag reader option"):
        open_log(bag, radar_topik="/x")
    with pytest.raises(LogFormatError, match=r"radar topic '/nope' not in the bag; topics: /radar/points"):
        open_log(bag, radar_topic="/nope")
    shutil.copy(bag, tmp_path / "copy.bag")
    assert len(open_log(tmp_path / "copy.bag")) == 1
