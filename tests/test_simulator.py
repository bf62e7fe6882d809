"""The simulator against physics and ground truth: motion, odometry statistics, geometry of what
the radar sees (line of sight, occlusion, glass, ghosts, people), radial velocity, link budget."""

from __future__ import annotations

import math

import numpy as np
import pytest

from radarslam.datasets import open_log
from radarslam.datasets.scenario import Scenario, builtin_scenario, load_scenario
from radarslam.datasets.simulator import Simulator, simulate
from radarslam.types import LABEL_GHOST, LABEL_MOVER, LABEL_OBJECT, LABEL_STATIC, Log


def _scenario(walls=(), objects=(), movers=(), segments=({"wait": 1.0},), mount=(0.15, 0, 0), **extra):
    data = {
        "name": "t",
        "floorplan": {"walls": [dict(w) for w in walls]},
        "objects": list(objects),
        "movers": list(movers),
        "robot": {"start": [0, 0, 0], "radar_mount": list(mount), "segments": list(segments)},
    }
    data.update(extra)
    return Scenario.from_dict(data, source="test")


def _to_world(sim: Simulator, sc: np.ndarray, t: float) -> np.ndarray:
    """Radar-frame scatterer (x, y) -> world, with the true pose at time t."""
    x, y, yaw = sim.motion.pose(t)
    lx, ly, lyaw = sim.radar_mount
    c, s = math.cos(yaw), math.sin(yaw)
    rx, ry = x + c * lx - s * ly, y + s * lx + c * ly
    a = yaw + lyaw
    ca, sa = math.cos(a), math.sin(a)
    return np.column_stack([rx + ca * sc["x"] - sa * sc["y"], ry + sa * sc["x"] + ca * sc["y"]])


# ---- truth motion -------------------------------------------------------------------------


def test_loop_returns_to_its_start_pose():
    sim = Simulator(load_scenario(builtin_scenario("loop")), with_cubes=False)
    gt = sim.ground_truth
    assert gt.xyyaw[0] == pytest.approx(gt.xyyaw[-1], abs=1e-9)
    # and it went around the block: the far corner is about 23 m x 15 m away
    assert np.ptp(gt.x) == pytest.approx(23.0, abs=1e-6) and np.ptp(gt.y) == pytest.approx(15.0, abs=1e-6)


def test_segments_end_where_they_say():
    sc = _scenario(
        segments=[
            {"straight": 2.0, "speed": 0.5},
            {"rotate": 90, "rate": 30},
            {"arc": 2 * math.pi, "radius": 2.0, "speed": 0.5},
            {"rotate": -45, "rate": 45},
        ]
    )
    sim = Simulator(sc, with_cubes=False)
    # after the straight: (2, 0), heading 0; after the turn: heading +y; a half circle of radius 2
    # to the left around the origin ends at (-2, 0) heading -y; then 45 deg clockwise
    x, y, yaw = sim.motion.pose(sc.duration_s)
    assert (x, y) == pytest.approx((-2.0, 0.0), abs=1e-9)
    assert math.degrees(yaw) == pytest.approx(90 + 180 - 45)
    # the truth at the frame times integrates the twist: numerical integration agrees
    t = np.linspace(0, sc.duration_s, 20001)
    v, w = sim.motion.twist(t)
    yaw_num = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t))])
    yaw_true = sim.motion.pose(t)[:, 2]
    xn = np.concatenate(
        [[0.0], np.cumsum(0.5 * (v[1:] * np.cos(yaw_true[1:]) + v[:-1] * np.cos(yaw_true[:-1])) * np.diff(t))]
    )
    assert np.max(np.abs(yaw_num - yaw_true)) < 2e-3
    assert np.max(np.abs(xn - sim.motion.pose(t)[:, 0])) < 2e-3


def test_frames_and_ground_truth_timing():
    sim = Simulator(load_scenario(builtin_scenario("smoke")), with_cubes=False)
    assert len(sim) == sim.n_frames == 61
    assert np.allclose(sim.frame_times_s, np.arange(61) * 0.05)
    f = sim.frame(7)
    assert f.t == pytest.approx(0.35) and f.points is None
    assert f.T_world_robot_true == pytest.approx(sim.ground_truth.xyyaw[7])
    assert isinstance(sim, Log) and isinstance(open_log(builtin_scenario("smoke"), with_cubes=False), Log)


# ---- odometry and gyro --------------------------------------------------------------------


def test_odometry_samples_partition_the_50hz_grid():
    sim = Simulator(load_scenario(builtin_scenario("smoke")), with_cubes=False)
    ts = []
    for i in range(len(sim)):
        od = sim.odometry(i)
        lo = sim.frame_times_s[i - 1] if i else -np.inf
        assert np.all(od.t > lo) and np.all(od.t <= sim.frame_times_s[i] + 1e-12)
        ts.append(od.t)
    ts = np.concatenate(ts)
    assert np.allclose(ts, np.arange(ts.size) / 50.0)
    assert ts[0] == 0.0 and ts[-1] == pytest.approx(3.0)


def test_odometry_error_model_statistics():
    noise = {"scale_error": 0.03, "yaw_rate_bias": 0.2, "speed_sigma": 0.02, "yaw_rate_sigma": 0.5}
    sc = _scenario(
        segments=[
            {"straight": 20, "speed": 0.5},
            {"rotate": 360, "rate": 20},
            {"arc": 10, "radius": 3, "speed": 0.25},
            {"straight": 10, "speed": 1.0},
        ],
        odometry_noise=noise,
        seed=11,
    )
    sim = Simulator(sc, with_cubes=False)
    od = [sim.odometry(i) for i in range(len(sim))]
    t = np.concatenate([o.t for o in od])
    v = np.concatenate([o.v_mps for o in od])
    w = np.concatenate([o.w_radps for o in od])
    v_true, w_true = sim.motion.twist(t)
    # scale recovered by least squares through the origin; white noise std recovered
    moving = v_true > 0
    scale = np.sum(v[moving] * v_true[moving]) / np.sum(v_true[moving] ** 2) - 1
    assert scale == pytest.approx(0.03, abs=0.002)
    assert np.std(v - v_true * 1.03) == pytest.approx(0.02, rel=0.05)
    assert math.degrees(np.mean(w - w_true)) == pytest.approx(0.2, abs=0.03)
    assert math.degrees(np.std(w - w_true)) == pytest.approx(0.5, rel=0.05)


def test_gyro_and_no_wheels():
    sim = open_log(builtin_scenario("smoke_gyro"), with_cubes=False)
    assert sim.has_imu and not sim.has_wheel_odometry
    imu = [sim.imu(i) for i in range(len(sim))]
    assert all(len(sim.odometry(i)) == 0 for i in range(len(sim)))
    t = np.concatenate([s.t for s in imu])
    w = np.concatenate([s.yaw_rate_radps for s in imu])
    assert np.allclose(np.diff(t), 0.01)  # 100 Hz
    _, w_true = sim.motion.twist(t)
    assert math.degrees(np.mean(w - w_true)) == pytest.approx(0.05, abs=0.03)
    assert Simulator(load_scenario(builtin_scenario("smoke")), with_cubes=False).imu(3) is None


# ---- frames: determinism, cubes -----------------------------------------------------------


def test_frames_are_deterministic_in_any_order():
    sim = open_log(builtin_scenario("smoke"))
    a = sim.frame(12)
    sim.frame(40)
    b = Simulator(load_scenario(builtin_scenario("smoke"))).frame(12)
    for m in ("long", "short"):
        assert a.cubes[m].dtype == np.complex64
        assert a.cubes[m].shape == sim.radar_config.mode(m).cube_shape
        assert np.array_equal(a.cubes[m], b.cubes[m])
    assert np.array_equal(a.scatterers, b.scatterers)
    assert np.array_equal(a.odometry.v_mps, b.odometry.v_mps)
    assert not np.array_equal(a.cubes["long"], sim.frame(13).cubes["long"])
    assert sim.radar_config.long.cube_shape == (8, 128, 256) and sim.radar_config.short.cube_shape == (4, 256, 256)


def test_simulate_without_out_dir_is_the_lazy_log():
    log = simulate(builtin_scenario("smoke"), with_cubes=False)
    assert len(log) == 61 and log.frame(0).cubes is None


# ---- geometry of what the radar sees ------------------------------------------------------


def test_each_mode_sees_the_walls_at_its_own_burst_time():
    # driving fast at a wall ahead: the short burst starts 7.68 ms later, i.e. 3.8 cm closer
    sc = _scenario(walls=[{"from": [8, -3], "to": [8, 3]}], segments=[{"straight": 4, "speed": 5.0}])
    sim = Simulator(sc, with_cubes=False)
    f = sim.frame(10)
    for mode in ("long", "short"):
        s = f.scatterers[(f.scatterers["mode"] == mode) & (f.scatterers["label"] == LABEL_STATIC)]
        assert s.size > 10
        t_burst = f.t + sim.radar_config.mode(mode).burst_offset_s
        assert np.max(np.abs(_to_world(sim, s, t_burst)[:, 0] - 8.0)) < 1e-9
    s = f.scatterers[f.scatterers["mode"] == "short"]
    assert np.min(np.abs(_to_world(sim, s, f.t)[:, 0] - 8.0)) > 0.03


def test_static_radial_velocity_is_the_range_rate_incl_lever_arm():
    # turning in place with the radar 0.3 m ahead of the rotation centre: the radar moves sideways
    walls = [{"from": [6, -6], "to": [6, 6]}, {"from": [-6, 6], "to": [6, 6]}, {"from": [-6, -6], "to": [6, -6]}]
    sc = _scenario(
        walls=walls,
        segments=[{"rotate": 90, "rate": 30}, {"arc": 2, "radius": 4, "speed": 0.5}],
        mount=[0.3, 0.05, 5.0],
    )
    sim = Simulator(sc, with_cubes=False)
    for i in (10, 40, 65):
        f = sim.frame(i)
        for mode in ("long", "short"):
            s = f.scatterers[(f.scatterers["mode"] == mode) & (f.scatterers["label"] == LABEL_STATIC)]
            t0 = f.t + sim.radar_config.mode(mode).burst_offset_s
            world = _to_world(sim, s, t0)
            dt = 1e-5
            # range of the same world points from the radar a moment later (finite difference)
            x, y, yaw = sim.motion.pose(t0 + dt)
            lx, ly, _ = sim.radar_mount
            r = np.array([x + math.cos(yaw) * lx - math.sin(yaw) * ly, y + math.sin(yaw) * lx + math.cos(yaw) * ly])
            rate = (np.hypot(*(world - r).T) - s["range"]) / dt
            assert np.max(np.abs(rate - s["radial_velocity"])) < 1e-3
            # and the radar-frame projection formula of DESIGN.md holds with one radar velocity
            A = np.column_stack([np.cos(s["azimuth"]), np.sin(s["azimuth"])])
            v_xy, *_ = np.linalg.lstsq(A, -s["radial_velocity"], rcond=None)
            assert np.max(np.abs(-(A @ v_xy) - s["radial_velocity"])) < 1e-9


def test_scatterers_stay_in_beam_and_unambiguous_range():
    sim = Simulator(load_scenario(builtin_scenario("corridor")), with_cubes=False)
    f = sim.frame(300)
    for name, mode in sim.radar_config.modes.items():
        s = f.scatterers[f.scatterers["mode"] == name]
        assert s.size > 50
        assert np.all(s["range"] < mode.n_samples * mode.range_bin_m)
        assert np.all(np.abs(np.degrees(s["azimuth"])) <= min(1.5 * mode.fov_deg, 90) + 1e-9)
        assert np.allclose(np.hypot(s["x"], s["y"]), s["range"])
        # the wall scatterers of a wall are finer than the mode's range resolution
        st = s[s["label"] == LABEL_STATIC]
        world = _to_world(sim, st, f.t + mode.burst_offset_s)
        right = np.sort(world[np.abs(world[:, 1] + 1.5) < 1e-9, 0])
        assert np.median(np.diff(right)) < mode.range_resolution_m


def test_opaque_wall_shadows_and_glass_does_not():
    def back_wall(material, y0=-0.5):
        # front wall at x = 3 (or moved out of the way with y0), a long wall behind it at x = 6
        sc = _scenario(
            walls=[
                {"from": [3, y0], "to": [3, y0 + 1.0], "material": material},
                {"from": [6, -3], "to": [6, 3], "material": "concrete"},
            ]
        )
        sim = Simulator(sc, with_cubes=False, options={"min_scatterer_snr_db": -60})
        s = sim.frame(0).scatterers
        s = s[s["mode"] == "long"]
        w = _to_world(sim, s, 0.0)
        back = np.abs(w[:, 0] - 6.0) < 1e-9
        edge = 0.5 * (6 - 0.15) / (3 - 0.15)  # the shadow of the front wall seen from x = 0.15
        return s, w, back & (np.abs(w[:, 1]) < edge - 0.02), back & (np.abs(w[:, 1]) > edge + 0.02)

    s, _, shadow, lit = back_wall("concrete")
    assert shadow.sum() == 0 and lit.sum() > 10
    s_glass, w_glass, shadow_g, _ = back_wall("glass")
    s_open, w_open, shadow_o, _ = back_wall("glass", y0=20.0)
    assert shadow_g.sum() > 10 and shadow_g.sum() == shadow_o.sum()
    # seen through glass: the same points, weaker (transmission loss), but mostly transparent
    assert np.allclose(w_glass[shadow_g], w_open[shadow_o])
    ratio = s_glass["amplitude"][shadow_g] / s_open["amplitude"][shadow_o]
    assert np.all((ratio > 0.3) & (ratio < 0.95))

    # and the glass itself reflects much less than concrete in the same place
    def front(s, w):
        return s["amplitude"][np.abs(w[:, 0] - 3.0) < 1e-9]

    s_c, w_c, _, _ = back_wall("concrete")
    assert np.median(front(s_glass, w_glass)) < 0.5 * np.median(front(s_c, w_c))


def test_multipath_ghosts_appear_outside_the_walls():
    sim = Simulator(load_scenario(builtin_scenario("corridor")), with_cubes=False)
    n_ghost = 0
    for i in (0, 60, 120):
        f = sim.frame(i)
        g = f.scatterers[f.scatterers["label"] == LABEL_GHOST]
        n_ghost += g.size
        for mode in ("long", "short"):
            gm = g[g["mode"] == mode]
            world = _to_world(sim, gm, f.t + sim.radar_config.mode(mode).burst_offset_s)
            # mirror images across the corridor walls: beyond y = +-1.5 m
            assert np.all(np.abs(world[:, 1]) > 1.5)
            # and weaker than the objects they mirror
            o = f.scatterers[(f.scatterers["label"] == LABEL_OBJECT) & (f.scatterers["mode"] == mode)]
            if gm.size and o.size:
                assert np.max(gm["amplitude"]) < np.max(o["amplitude"])
    assert n_ghost > 0


def test_person_moves_with_its_velocity():
    sc = _scenario(
        movers=[{"path": [[5, 1.5], [5, -1.5]], "speed": 1.0, "start": 0.5}], segments=[{"wait": 4.0}], mount=[0, 0, 0]
    )
    sim = Simulator(sc, with_cubes=False)
    assert not np.any(sim.frame(5).scatterers["label"] == LABEL_MOVER)  # not yet walking
    assert not np.any(sim.frame(79).scatterers["label"] == LABEL_MOVER)  # gone through the door
    f = sim.frame(30)  # t = 1.5 s: 1 m walked, at y = 0.5 moving to -y
    m = f.scatterers[(f.scatterers["label"] == LABEL_MOVER) & (f.scatterers["mode"] == "long")]
    assert m.size >= 3
    # radial velocity = projection of (0, -1) on the line of sight from the (still) radar
    expected = -np.sin(m["azimuth"])
    assert np.allclose(m["radial_velocity"], expected, atol=1e-9)
    torso = m[np.argmax(m["amplitude"])]
    assert (torso["x"], torso["y"]) == pytest.approx((5.0, 0.5), abs=1e-9)


@pytest.mark.parametrize("mode_name", ["long", "short"])
def test_wall_fades_beyond_max_range(mode_name):
    """A concrete wall seen at 50 deg incidence: below the noise floor (per virtual channel)
    beyond the mode's max range, well above it at half that range. An extended surface fills
    more cells as it recedes, so it fades as R^-3 (9 dB per halving), not R^-4."""

    def wall_snr_db(D):
        c = np.array([D + 0.15, 0.0])
        u = np.array([math.cos(math.radians(140)), math.sin(math.radians(140))])  # normal 50 deg off the LOS
        sc = _scenario(walls=[{"from": (c - u).tolist(), "to": (c + u).tolist()}])
        sim = Simulator(sc)
        mode = sim.radar_config.mode(mode_name)
        f = sim.frame(0)
        rd = np.fft.fft(np.fft.fft(f.cubes[mode_name], axis=-1), axis=-2)
        P = np.mean(np.abs(rd) ** 2, axis=0) / (mode.n_samples * mode.n_chirps_per_tx)
        s = f.scatterers[f.scatterers["mode"] == mode_name]
        bins = np.unique(np.round(s["range"] / mode.range_bin_m).astype(int))
        noise = np.mean(P[:, 5 : int((D - 3) / mode.range_bin_m)])
        excess = np.mean(P[0, bins]) / noise - 1.0  # Doppler bin 0: a static wall
        return 10 * np.log10(max(excess, 1e-6))

    max_range = Simulator(_scenario()).radar_config.mode(mode_name).max_range_m
    assert wall_snr_db(1.1 * max_range) < 0.0
    assert wall_snr_db(0.55 * max_range) > 4.0


def test_person_walking_back_and_forth():
    sc = _scenario(
        movers=[{"path": [[5, 1.0], [5, -1.0]], "speed": 1.0, "start": 0.0, "repeat": True}],
        segments=[{"wait": 4.0}],
        mount=[0, 0, 0],
    )
    sim = Simulator(sc, with_cubes=False)
    for i, (y, vy) in {10: (0.5, -1.0), 50: (-0.5, 1.0), 70: (0.5, 1.0)}.items():  # t = 0.5, 2.5, 3.5 s
        m = sim.frame(i).scatterers
        m = m[(m["label"] == LABEL_MOVER) & (m["mode"] == "long")]
        torso = m[np.argmax(m["amplitude"])]
        assert torso["y"] == pytest.approx(y, abs=1e-9)
        assert torso["radial_velocity"] == pytest.approx(vy * math.sin(torso["azimuth"]), abs=1e-9)


def test_box_shows_its_near_faces_and_hides_its_back():
    sc = _scenario(objects=[{"kind": "box", "center": [4.0, 0.0], "size": [1.0, 1.0], "yaw": 0}])
    sim = Simulator(sc, with_cubes=False, options={"min_scatterer_snr_db": -60})
    s = sim.frame(0).scatterers
    s = s[(s["mode"] == "short") & (s["label"] == LABEL_OBJECT)]
    w = _to_world(sim, s, 0.0)
    assert np.sum(np.abs(w[:, 0] - 3.5) < 1e-9) > 10  # the face towards the radar
    assert np.sum(np.abs(np.abs(w[:, 1]) - 0.5) < 1e-9) == 0  # side faces seen edge-on from x < 3.5: hidden
    assert np.sum(np.abs(w[:, 0] - 4.5) < 1e-9) == 0  # the back face
    # from the side, the side face shows up
    sc = _scenario(objects=[{"kind": "pillar", "center": [4.0, 2.0], "size": [0.4, 0.4], "yaw": 0}])
    sim = Simulator(sc, with_cubes=False, options={"min_scatterer_snr_db": -60})
    s = sim.frame(0).scatterers
    w = _to_world(sim, s[(s["mode"] == "short") & (s["label"] == LABEL_OBJECT)], 0.0)
    assert np.sum(np.abs(w[:, 1] - 1.8) < 1e-9) > 3 and np.sum(np.abs(w[:, 0] - 3.8) < 1e-9) > 3
    assert np.sum(np.abs(w[:, 1] - 2.2) < 1e-9) == 0 and np.sum(np.abs(w[:, 0] - 4.2) < 1e-9) == 0
