"""Stationary/moving classification of a person crossing straight ahead of the radar.

Straight ahead, a person walking across the line of sight has the Doppler of the static world
there (v_r = v_person . u = 0 when v_person is perpendicular to u), so one frame cannot tell it
moving; the front-end's temporal cue (``MoverMemory``, enabled by passing the frame time) can.
Scored against geometry (hand-built point scans) and against the simulator's labels (a short
custom scenario, not the corridor the defaults were measured on).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from radarslam.datasets.scenario import Scenario
from radarslam.datasets.simulator import Simulator
from radarslam.frontend import DualModeFrontend, EgoVelocityConfig
from radarslam.frontend.ego_velocity import MoverMemory, classify_stationary, inlier_gates
from radarslam.types import LABEL_MOVER, LABEL_OBJECT, LABEL_STATIC, points_from_xy

DT_S = 0.05
V_RADAR = np.array([0.4, 0.0])


def _scan(t_s: float, rng: np.random.Generator, person_xy0=(3.5, -0.6), person_v=(0.0, 1.0)):
    """Points of two walls (y = +-1.5 m) and a 3-point person, radar frame at t_s, with their
    true radial velocity plus noise; returns (points, is_person)."""
    xs = np.arange(1.0, 8.0, 0.25)
    wall = np.concatenate([np.column_stack([xs, np.full(xs.size, 1.5)]), np.column_stack([xs, np.full(xs.size, -1.5)])])
    wall = wall - V_RADAR * t_s  # the world as seen from the moving radar
    centre = np.asarray(person_xy0) + (np.asarray(person_v) - V_RADAR) * t_s
    person = centre + np.array([[0.0, 0.0], [0.2, 0.05], [-0.15, -0.05]])
    xy = np.vstack([wall, person])
    u = xy / np.linalg.norm(xy, axis=1, keepdims=True)
    v_world = np.vstack([np.zeros_like(wall), np.tile(person_v, (3, 1))])
    vr = ((v_world - V_RADAR) * u).sum(axis=1) + rng.normal(0.0, 0.004, len(xy))
    pts = points_from_xy(xy[:, 0], xy[:, 1], radial_velocity=vr, snr_db=np.full(len(xy), 30.0))
    return pts, np.r_[np.zeros(len(wall), bool), np.ones(3, bool)]


def _run(memory: MoverMemory | None, n_frames: int, rng, **kw):
    """Doppler labels (+ the cue) over consecutive frames; per frame (points, person, stationary)."""
    out = []
    for k in range(n_frames):
        t = k * DT_S
        pts, person = _scan(t, rng, **kw)
        st = classify_stationary(pts, V_RADAR)
        if memory is not None:
            st = memory.update(pts, st, V_RADAR, inlier_gates(pts, V_RADAR), t)
        out.append((pts, person, st))
    return out


def test_person_crossing_boresight_is_moving_only_with_the_memory():
    """The person walks from y = -0.6 to +0.6 at 1 m/s, 3.5 m ahead: near y = 0 its Doppler is
    the static one (one frame labels it static there). With the memory at least 95 % of its
    points are moving, under half as many missed, and every wall point stays static. (The
    remembered movers are those with |r| beyond the gate, so the extrapolated residual is biased
    away from 0 right at the crossing: a point or two a frame can still be missed there.)"""
    cfg = EgoVelocityConfig()
    frames_0 = _run(None, 25, np.random.default_rng(0))
    frames_m = _run(
        MoverMemory(cfg.mover_memory_s, cfg.mover_memory_radius_m, cfg.mover_seed_gates), 25, np.random.default_rng(0)
    )
    missed_0 = sum(int((st & person).sum()) for _, person, st in frames_0)
    missed_m = sum(int((st & person).sum()) for _, person, st in frames_m)
    n_person = sum(int(person.sum()) for _, person, _ in frames_m)
    assert missed_0 >= 6  # the physics: a tangential mover at boresight looks static
    assert missed_m <= 0.05 * n_person and missed_m < missed_0 / 2
    for _pts, person, st in frames_m:
        assert st[~person].all()


def _points_with_residuals(xy, residual_mps):
    """Points at radar-frame xy (K, 2) whose radial velocity is the static one for V_RADAR plus
    the given residual (m/s)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    u = xy / np.linalg.norm(xy, axis=1, keepdims=True)
    return points_from_xy(xy[:, 0], xy[:, 1], radial_velocity=-(u @ V_RADAR) + np.asarray(residual_mps, dtype=float))


def test_memory_expires_and_a_stopped_person_is_static_at_once():
    """Clear movers (residual -0.06 m/s, gate 0.02: 3 gates) at one place for 5 frames, then only
    a weak point there (gate 0.06) whose residual -0.02 m/s is within its gate of both 0 and the
    movers': moving while the movers are remembered (memory_s), static after. A point with
    residual 0 (a person who stopped) is closer to 0 than to the movers' -0.06: static at once.
    A gap longer than the memory forgets everything."""
    cfg = EgoVelocityConfig()
    mem = MoverMemory(cfg.mover_memory_s, cfg.mover_memory_radius_m, cfg.mover_seed_gates)
    place = np.array([3.0, 0.4])  # world-fixed, in the radar frame at t = 0
    for k in range(5):
        t = k * DT_S
        pts = _points_with_residuals(place - V_RADAR * t + [[0, 0], [0.1, 0.05]], [-0.06, -0.06])
        st = mem.update(pts, np.zeros(2, bool), V_RADAR, np.full(2, 0.02), t)
        assert not st.any()
    weak, stopped = [], []
    for k in range(5, 16):
        t = k * DT_S
        pts = _points_with_residuals(place - V_RADAR * t + [[0, 0], [0.05, -0.05]], [-0.02, 0.0])
        st = mem.update(pts, np.ones(2, bool), V_RADAR, np.array([0.06, 0.02]), t)
        weak.append(not st[0])
        stopped.append(not st[1])
    n_memory = int(np.floor(cfg.mover_memory_s / DT_S + 1e-9))  # frames after the last clear one
    assert weak == [True] * n_memory + [False] * (11 - n_memory)
    assert not any(stopped)
    # a gap longer than the memory empties it first
    mem.update(_points_with_residuals(place, [-0.06]), np.zeros(1, bool), V_RADAR, np.full(1, 0.02), 1.0)
    st = mem.update(
        _points_with_residuals(place, [-0.02]),
        np.ones(1, bool),
        V_RADAR,
        np.full(1, 0.06),
        1.0 + 1.5 * cfg.mover_memory_s,
    )
    assert st.all() and mem.t.size == 0


def _crossing_scenario() -> Scenario:
    """Walls at y = +-1.5 m, a chair, the robot at 0.8 m/s, a person crossing 6 m ahead at 1.5 m/s."""
    return Scenario.from_dict(
        {
            "name": "crossing",
            "seed": 2,
            "duration": 4.0,
            "floorplan": {
                "walls": [
                    {"from": [-1, -1.5], "to": [14, -1.5], "material": "concrete"},
                    {"from": [-1, 1.5], "to": [14, 1.5], "material": "concrete"},
                ]
            },
            "objects": [{"kind": "chair", "center": [3.0, -0.9], "size": [0.5, 0.5], "yaw": 0}],
            "movers": [{"kind": "person", "path": [[6.0, -1.4], [6.0, 1.4]], "speed": 1.5, "start": 1.0}],
            "robot": {"start": [0, 0, 0], "radar_mount": [0.15, 0, 0], "segments": [{"straight": 3.5, "speed": 0.8}]},
        },
        source="<crossing test>",
    )


def test_simulated_crossing_scored_against_the_simulator_labels():
    """The whole front-end on raw cubes, with and without the frame time: at least 95 % of the
    person's points removed and 95 % of the wall/chair points kept with the memory, more person
    points removed than by one-frame Doppler, and the cue costs under 1 % of the static points."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    try:
        import bench_frontend as bf
    finally:
        sys.path.pop(0)
    sim = Simulator(_crossing_scenario())
    fe_t, fe_0 = DualModeFrontend(sim.radar_config), DualModeFrontend(sim.radar_config)
    counts = {k: np.zeros(4, int) for k in ("t", "0")}  # mover points, kept; static points, kept
    for i in range(15, 80):
        fr = sim.frame(i)
        for key, scan in (("t", fe_t.process(fr.cubes, t_s=fr.t)), ("0", fe_0.process(fr.cubes))):
            assert scan.ego_velocity is not None
            lab = bf.match_labels(scan.points, fr.scatterers, sim.radar_config.long.velocity_resolution_mps)
            st = scan.points["stationary"]
            mover, static = lab == LABEL_MOVER, (lab == LABEL_STATIC) | (lab == LABEL_OBJECT)
            counts[key] += [mover.sum(), (mover & st).sum(), static.sum(), (static & st).sum()]
    removed = {k: 1.0 - c[1] / c[0] for k, c in counts.items()}
    kept = {k: c[3] / c[2] for k, c in counts.items()}
    assert counts["t"][0] >= 50
    assert removed["t"] >= 0.95 and kept["t"] >= 0.95
    assert removed["t"] > removed["0"]
    assert kept["t"] >= kept["0"] - 0.01
