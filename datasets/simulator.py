"""Scenario simulator: truth motion, wheel odometry / gyro, and raw FMCW ADC cubes of both modes.

``Simulator(scenario)`` is a lazily evaluated log (the ``radarslam.types.Log`` protocol): frame
``i`` is synthesised on demand, deterministically from ``(seed, i)``, so frames can be read in any
order and a 1500-frame run needs no log on disk. ``open_log("x.yaml")`` returns one.

Physics (DESIGN.md "The radar model"):

- truth motion: unicycle segments (straight / rotate / arc / wait) integrated in closed form;
- walls and box/pillar faces: extended reflectors, scatterers spaced finer than the range
  resolution of each mode (jittered along the wall: a rough surface, no grating lobes), with an RCS
  per metre of wall = material x (diffuse cos(incidence) + specular lobe around the normal);
- chairs and carts: small clusters of point scatterers (legs, frame); people: a few moving points;
- occlusion by opaque walls and box/pillar faces (vectorised segment intersection); glass is
  mostly transparent (weak reflection, two-way power transmission 0.5);
- first-order multipath ghosts: the mirror image of each object / person scatterer across a
  reflecting wall (when the bounce point lies on the wall and is visible), attenuated by the wall's
  power reflection coefficient, so that points appear outside the walls;
- amplitude from the radar equation (``radarslam.radar.amplitude_from_radar_equation``), radial
  velocity from the relative velocity projected on the line of sight (incl. the lever arm),
  complex white noise; only scatterers inside the beam margin, inside the unambiguous range and
  above ``min_scatterer_snr_db`` are synthesised.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from radarslam.datasets.registry import Reader, open_log, register_reader
from radarslam.datasets.scenario import Scenario, load_scenario_source, scenario_to_yaml
from radarslam.errors import RadarSlamError
from radarslam.geometry import wrap_angle
from radarslam.radar import MODES, ModeConfig, RadarConfig, amplitude_from_radar_equation, synthesize_cube
from radarslam.types import (
    LABEL_GHOST,
    LABEL_MOVER,
    LABEL_OBJECT,
    LABEL_STATIC,
    SCATTERER_DTYPE,
    FloorPlan,
    Frame,
    ImuSamples,
    OdometrySamples,
    Trajectory2D,
    Wall,
)
from radarslam.workers import exit_code, start_worker, stop_workers

log = logging.getLogger(__name__)

ODOMETRY_RATE_HZ = 50.0

#: per material: diffuse and specular RCS per metre of wall (m^2/m), two-way power transmission
#: (0 = opaque) and the power reflection coefficient of a specular bounce (for ghosts)
MATERIALS: dict[str, dict[str, float]] = {
    "concrete": {"diffuse": 0.5, "specular": 5.0, "transmission": 0.0, "reflection": 0.25},
    "drywall": {"diffuse": 0.25, "specular": 2.0, "transmission": 0.0, "reflection": 0.1},
    "glass": {"diffuse": 0.03, "specular": 1.0, "transmission": 0.5, "reflection": 0.05},
    "metal": {"diffuse": 0.8, "specular": 20.0, "transmission": 0.0, "reflection": 0.8},
    # box faces (cardboard / wood)
    "box": {"diffuse": 0.3, "specular": 2.0, "transmission": 0.0, "reflection": 0.0},
}
OBJECT_FACE_MATERIAL = {"box": "box", "pillar": "concrete"}


_BLAS = {}


def _single_threaded_blas():
    """Synthesis with one BLAS thread, in this process as in the prefetch workers.

    OpenBLAS >= 0.3.30 splits a complex GEMM differently with more threads, so the same scenario
    would give cubes that differ in the last bit between a prefetched and a serial stream; with
    one thread everywhere a scenario's frames are one function of the scenario.
    """
    if "controller" not in _BLAS:
        from threadpoolctl import ThreadpoolController

        _BLAS["controller"] = ThreadpoolController()
    return _BLAS["controller"].limit(limits=1, user_api="blas")


class SimulatorOptions(BaseModel):
    """Knobs of the scene discretisation (not of the physics)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: wall scatterer spacing as a fraction of the mode's range resolution (< 1: finer)
    wall_spacing_factor: float = Field(0.7, gt=0, lt=1)
    #: specular lobe half-width (deg, Gaussian) of the wall RCS around the normal
    specular_width_deg: float = Field(10.0, gt=0)
    #: scatterers whose integrated SNR (dB) is below this are not synthesised
    min_scatterer_snr_db: float = -15.0
    #: scatterers up to this multiple of the FOV half-angle are synthesised (capped at 90 deg)
    beam_margin: float = Field(1.5, ge=1.0)
    #: minimum range (m) of a synthesised scatterer
    min_range_m: float = Field(0.1, ge=0)
    ghosts: bool = True


# ---- truth motion --------------------------------------------------------------------------


class Motion:
    """Piecewise-constant twist (v, w) from the scenario's segments; pose in closed form."""

    def __init__(self, scenario: Scenario):
        x, y, yaw = scenario.robot.start_rad
        t0s, durs, vs, ws, poses = [], [], [], [], []
        t = 0.0
        for seg in scenario.robot.segments:
            dur, v, w = seg.twist()
            t0s.append(t)
            durs.append(dur)
            vs.append(v)
            ws.append(w)
            poses.append((x, y, yaw))
            x, y, yaw = _integrate(np.array([x]), np.array([y]), np.array([yaw]), v, w, np.array([dur]))
            x, y, yaw = float(x[0]), float(y[0]), float(yaw[0])
            t += dur
        # a final stationary segment holds the end pose forever
        t0s.append(t)
        durs.append(np.inf)
        vs.append(0.0)
        ws.append(0.0)
        poses.append((x, y, yaw))
        self.t0 = np.asarray(t0s)
        self.v = np.asarray(vs)
        self.w = np.asarray(ws)
        self.pose0 = np.asarray(poses)  # (S, 3), yaw unwrapped
        self.end_s = t

    def _segment(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)

    def pose(self, t: np.ndarray | float) -> np.ndarray:
        """(..., 3) pose (x, y, yaw unwrapped) of the robot at times t (s); t < 0 is the start."""
        t = np.maximum(np.asarray(t, dtype=float), 0.0)
        s = self._segment(t)
        p0 = self.pose0[s]
        x, y, yaw = _integrate(p0[..., 0], p0[..., 1], p0[..., 2], self.v[s], self.w[s], t - self.t0[s])
        return np.stack([x, y, yaw], axis=-1)

    def twist(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(v_mps, w_radps) at times t (a segment boundary belongs to the next segment)."""
        t = np.asarray(t, dtype=float)
        s = self._segment(np.maximum(t, 0.0))
        return self.v[s], self.w[s]


def _integrate(x, y, yaw, v, w, dt):
    """Exact unicycle integration over dt with constant (v, w)."""
    x, y, yaw, v, w, dt = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, yaw, v, w, dt)))
    straight = np.abs(w) < 1e-12
    w_safe = np.where(straight, 1.0, w)
    yaw1 = yaw + w * dt
    xs = x + v * dt * np.cos(yaw)
    ys = y + v * dt * np.sin(yaw)
    xa = x + v / w_safe * (np.sin(yaw1) - np.sin(yaw))
    ya = y - v / w_safe * (np.cos(yaw1) - np.cos(yaw))
    return np.where(straight, xs, xa), np.where(straight, ys, ya), yaw1


# ---- the scene -------------------------------------------------------------------------------


class _Points:
    """A set of world-frame scatterers (columns as arrays)."""

    def __init__(self, pos, normal, rcs, label, owner, surface):
        self.pos = np.asarray(pos, dtype=float).reshape(-1, 2)
        self.normal = np.asarray(normal, dtype=float).reshape(-1, 2)  # unit normal, or 0 for points
        self.rcs = np.asarray(rcs, dtype=float).reshape(-1, 2)  # (diffuse, specular) or (rcs, 0)
        self.label = np.asarray(label, dtype=np.int8).ravel()
        self.owner = np.asarray(owner, dtype=int).ravel()  # occluder index of its own surface, or -1
        self.surface = np.asarray(surface, dtype=int).ravel()  # 1: extended surface, 0: point, 2: one-sided surface

    @staticmethod
    def concat(parts: list["_Points"]) -> "_Points":
        parts = [p for p in parts if p.pos.shape[0]]
        if not parts:
            return _Points(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), [], [], [])
        return _Points(
            np.concatenate([p.pos for p in parts]),
            np.concatenate([p.normal for p in parts]),
            np.concatenate([p.rcs for p in parts]),
            np.concatenate([p.label for p in parts]),
            np.concatenate([p.owner for p in parts]),
            np.concatenate([p.surface for p in parts]),
        )


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


class Scene:
    """Static geometry of a scenario: occluders, reflecting walls, per-mode scatterer sets."""

    def __init__(self, scenario: Scenario, radar: RadarConfig, options: SimulatorOptions):
        self.options = options
        rng = np.random.default_rng(np.random.SeedSequence([scenario.seed, 0x5CE4E]))
        # occluders / reflectors: segments (J, 2, 2), power transmission (J,), reflection (J,)
        segs, trans, refl, seg_material = [], [], [], []
        for w in scenario.floorplan.walls:
            segs.append((w.from_, w.to))
            trans.append(MATERIALS[w.material]["transmission"])
            refl.append(MATERIALS[w.material]["reflection"])
            seg_material.append(w.material)
        self.n_walls = len(segs)
        # faces of boxes and pillars (outward normals, one-sided), chairs/carts as point clusters
        object_points: list[_Points] = []
        for obj in scenario.objects:
            R = _rot(obj.yaw_rad)
            c = np.asarray(obj.center, dtype=float)
            hw, hh = obj.size[0] / 2.0, obj.size[1] / 2.0
            if obj.kind in OBJECT_FACE_MATERIAL:
                corners = np.array([[hw, hh], [-hw, hh], [-hw, -hh], [hw, -hh]]) @ R.T + c  # CCW
                for a, b in zip(corners, np.roll(corners, -1, axis=0)):
                    segs.append((tuple(a), tuple(b)))
                    trans.append(0.0)
                    refl.append(0.0)  # small faces: no ghost images of other things in them
                    seg_material.append(OBJECT_FACE_MATERIAL[obj.kind])
            else:
                object_points.append(_cluster(obj.kind, c, R, hw, hh))
        self.segments = np.asarray(segs, dtype=float).reshape(-1, 2, 2)
        self.transmission = np.asarray(trans, dtype=float)
        self.reflection = np.asarray(refl, dtype=float)
        self.object_cluster = _Points.concat(object_points)
        # per mode: wall and face scatterers spaced finer than the range resolution
        self.static: dict[str, _Points] = {}
        for name, mode in radar.modes.items():
            ds = options.wall_spacing_factor * mode.range_resolution_m
            parts = []
            for j, (seg, mat) in enumerate(zip(self.segments, seg_material)):
                label = LABEL_STATIC if j < self.n_walls else LABEL_OBJECT
                one_sided = j >= self.n_walls
                parts.append(_surface_points(seg, MATERIALS[mat], ds, j, label, one_sided, rng))
            parts.append(self.object_cluster)
            self.static[name] = _Points.concat(parts)


def _surface_points(seg, mat, ds, owner, label, one_sided, rng) -> _Points:
    a, b = seg
    d = b - a
    length = float(np.hypot(*d))
    n = max(1, int(math.ceil(length / ds)))
    step = length / n
    # one scatterer per cell, jittered within it: a rough surface without grating lobes
    s = (np.arange(n) + rng.uniform(0.0, 1.0, n)) * step
    u = d / length
    pos = a + s[:, None] * u
    normal = np.array([u[1], -u[0]])  # right of a->b: outward for the CCW object faces
    rcs = np.column_stack([np.full(n, mat["diffuse"] * step), np.full(n, mat["specular"] * step)])
    return _Points(
        pos, np.tile(normal, (n, 1)), rcs, np.full(n, label), np.full(n, owner), np.full(n, 2 if one_sided else 1)
    )


def _cluster(kind: str, center: np.ndarray, R: np.ndarray, hw: float, hh: float) -> _Points:
    """Chair: 4 thin legs, seat, backrest. Cart: metal frame corners, edges, handle."""
    if kind == "chair":
        local = [
            (0.8 * hw, 0.8 * hh),
            (0.8 * hw, -0.8 * hh),
            (-0.8 * hw, 0.8 * hh),
            (-0.8 * hw, -0.8 * hh),
            (0.0, 0.0),
            (-0.9 * hw, 0.5 * hh),
            (-0.9 * hw, -0.5 * hh),
        ]
        rcs = [0.02, 0.02, 0.02, 0.02, 0.1, 0.05, 0.05]
    else:  # cart
        local = [
            (hw, hh),
            (hw, -hh),
            (-hw, hh),
            (-hw, -hh),
            (hw, 0.0),
            (-hw, 0.0),
            (0.0, hh),
            (0.0, -hh),
            (-1.2 * hw, 0.6 * hh),
            (-1.2 * hw, -0.6 * hh),
            (0.3 * hw, 0.2 * hh),
            (-0.3 * hw, -0.2 * hh),
        ]
        rcs = [0.3, 0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
    pos = np.asarray(local) @ R.T + center
    k = len(local)
    return _Points(
        pos,
        np.zeros((k, 2)),
        np.column_stack([rcs, np.zeros(k)]),
        np.full(k, LABEL_OBJECT),
        np.full(k, -1),
        np.zeros(k),
    )


class Movers:
    """People walking along polylines: a few scatterers each (torso, arms, leg), same velocity."""

    OFFSETS = np.array([[0.0, 0.0], [0.0, 0.22], [0.0, -0.22], [0.1, 0.08]])  # (along, left) of walk
    RCS = np.array([0.3, 0.05, 0.05, 0.05])

    def __init__(self, scenario: Scenario):
        self.specs = list(scenario.movers)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World positions (P, 2), velocities (P, 2) and RCS (P,) of all people present at t."""
        pos, vel, rcs = [], [], []
        for m in self.specs:
            path = np.asarray(m.path, dtype=float)
            seg_len = np.hypot(*np.diff(path, axis=0).T)
            total = float(seg_len.sum())
            s = (t - m.start) * m.speed
            if s < 0:
                continue
            if m.repeat:
                s = s % (2 * total)
                forward = s <= total
                s = s if forward else 2 * total - s
            else:
                if s > total:
                    continue
                forward = True
            cum = np.concatenate([[0.0], np.cumsum(seg_len)])
            j = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1))
            u = (path[j + 1] - path[j]) / seg_len[j]
            p = path[j] + (s - cum[j]) * u
            direction = u if forward else -u
            left = np.array([-direction[1], direction[0]])
            pos.append(p + self.OFFSETS[:, :1] * direction + self.OFFSETS[:, 1:] * left)
            vel.append(np.tile(direction * m.speed, (len(self.RCS), 1)))
            rcs.append(self.RCS)
        if not pos:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        return np.concatenate(pos), np.concatenate(vel), np.concatenate(rcs)


def segment_hits(p0: np.ndarray, p1: np.ndarray, segments: np.ndarray, exclude: np.ndarray | None = None) -> np.ndarray:
    """(K, J) bool: does the open segment p0[k] -> p1[k] cross segment j (closed)?

    ``exclude`` (K,) is a segment index per ray that never counts (the scatterer's own surface).
    """
    K, J = p0.shape[0], segments.shape[0]
    if K == 0 or J == 0:
        return np.zeros((K, J), dtype=bool)
    d = (p1 - p0)[:, None, :]  # (K, 1, 2)
    q = segments[None, :, 0, :]  # (1, J, 2)
    e = (segments[:, 1, :] - segments[:, 0, :])[None, :, :]  # (1, J, 2)
    qp = q - p0[:, None, :]  # (K, J, 2)
    denom = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    ok = np.abs(denom) > 1e-12
    denom = np.where(ok, denom, 1.0)
    t = (qp[..., 0] * e[..., 1] - qp[..., 1] * e[..., 0]) / denom
    s = (qp[..., 0] * d[..., 1] - qp[..., 1] * d[..., 0]) / denom
    hit = ok & (t > 1e-6) & (t < 1.0 - 1e-6) & (s >= 0.0) & (s <= 1.0)
    if exclude is not None:
        hit &= exclude[:, None] != np.arange(J)[None, :]
    return hit


# ---- the simulator ---------------------------------------------------------------------------


class Simulator:
    """A scenario as a lazily simulated log (``radarslam.types.Log``).

    Args:
        scenario: a validated Scenario (see ``load_scenario``).
        radar: base radar configuration (default ``RadarConfig.default()``); the scenario's
            ``radar:`` overrides are applied on top.
        with_cubes: synthesise ADC cubes; False gives frames with scatterers only (fast).
        options: scene discretisation knobs.
        prefetch: iterate with frames synthesised ahead in worker processes, so that the
            simulation runs on the other core(s) while the consumer processes the previous
            frames. ``False`` / 0: serial; ``True``: ``PREFETCH_DEPTH`` frames ahead; an int: that
            many; ``"auto"``: ``True`` when the log has at least ``PREFETCH_MIN_FRAMES`` frames
            (below that the workers' start-up costs more than it saves) and the machine has
            more than one core. The frames are the serial ones bit for bit (each is a function
            of ``(seed, i)`` alone). Only iteration is prefetched; ``frame(i)`` always computes
            in this process.
        prefetch_workers: worker processes when prefetching (frames dealt round-robin); default
            ``PREFETCH_WORKERS``. Two on two cores: a frame's simulation costs about twice its
            front-end and back-end, so one worker alone would keep the consumer waiting.
    """

    sensor = "radar"  # what made the scans (Log protocol)

    def __init__(
        self,
        scenario: Scenario,
        radar: RadarConfig | None = None,
        with_cubes: bool = True,
        options: SimulatorOptions | dict | None = None,
        prefetch: bool | int | str = False,
        prefetch_workers: int | None = None,
    ):
        self.scenario = scenario
        self.path = scenario.source
        self.with_cubes = bool(with_cubes)
        self.options = options if isinstance(options, SimulatorOptions) else SimulatorOptions(**(options or {}))
        self.radar_config: RadarConfig = scenario.radar_config(radar)
        self.prefetch = _prefetch_depth(prefetch)
        self.prefetch_workers = PREFETCH_WORKERS if prefetch_workers is None else int(prefetch_workers)
        if self.prefetch_workers < 1:
            raise ValueError(f"Simulator: prefetch_workers must be >= 1, not {prefetch_workers!r}")
        self.radar_mount: tuple[float, float, float] = scenario.robot.radar_mount_rad
        self.frame_period_s = float(self.radar_config.frame_period_s)
        self.n_frames = int(math.floor(scenario.duration_s / self.frame_period_s + 1e-9)) + 1
        self.frame_times_s = np.arange(self.n_frames) * self.frame_period_s
        self.motion = Motion(scenario)
        pose = self.motion.pose(self.frame_times_s)
        self.ground_truth = Trajectory2D(
            t=self.frame_times_s.copy(), x=pose[:, 0].copy(), y=pose[:, 1].copy(), yaw=wrap_angle(pose[:, 2])
        )
        self.floorplan = FloorPlan(
            walls=[Wall(tuple(w.from_), tuple(w.to), w.material) for w in scenario.floorplan.walls],
            objects=[(o.kind, tuple(o.center), tuple(o.size), o.yaw_rad) for o in scenario.objects],
        )
        self.has_wheel_odometry = bool(scenario.wheel_odometry)
        self.has_imu = scenario.imu is not None
        self.scenario_yaml: str | None = scenario_to_yaml(scenario)
        self.scenario_name: str | None = scenario.name
        self.scene = Scene(scenario, self.radar_config, self.options)
        self.movers = Movers(scenario)
        if self.prefetch < 0:  # "auto"
            self.prefetch = PREFETCH_DEPTH if self.n_frames >= PREFETCH_MIN_FRAMES and (os.cpu_count() or 1) > 1 else 0
        log.debug(
            "scenario %s: %d frames, %d walls, %d objects, %d movers, scene scatterers %s",
            scenario.name,
            self.n_frames,
            len(scenario.floorplan.walls),
            len(scenario.objects),
            len(scenario.movers),
            {m: p.pos.shape[0] for m, p in self.scene.static.items()},
        )

    # -- Log protocol ----------------------------------------------------------------------
    def __len__(self) -> int:
        return self.n_frames

    def scene_truth(self) -> "Simulator":
        """Itself: it re-creates the labelled scatterers of any frame."""
        return self

    def cube_storage(self) -> None:
        """None: the cubes are synthesised on iteration (in the prefetch workers): no store to read them from."""
        return None

    def __iter__(self) -> Iterator[Frame]:
        if self.prefetch > 0:
            yield from self._iter_prefetched(self.prefetch, self.prefetch_workers)
            return
        for i in range(self.n_frames):
            yield self.frame(i)

    def __repr__(self) -> str:
        return (
            f"Simulator({self.scenario.name!r}, n_frames={self.n_frames}, with_cubes={self.with_cubes}, "
            f"prefetch={self.prefetch})"
        )

    def __getstate__(self) -> dict:
        # the copy a prefetch worker receives computes serially
        state = dict(self.__dict__)
        state["prefetch"] = 0
        return state

    def _iter_prefetched(self, depth: int, n_workers: int) -> Iterator[Frame]:
        """Frames 0.. in order, synthesised ahead by ``n_workers`` worker processes (see
        ``prefetch``): worker k makes frames k, k + n_workers, ... and keeps at most
        ``ceil(depth / n_workers)`` of them waiting (memory: a few frames of cubes).

        A worker is a plain ``python -c`` subprocess (not multiprocessing's spawn, which would
        re-import the caller's main script) fed this simulator pickled on its stdin; it sends the
        pickled frames back through a pipe. It ignores SIGINT and exits as soon as its stdin
        closes, so the end of the iteration, a ``break``, an error or Ctrl-C here, or this
        process dying, stop it.
        """
        import pickle

        n = self.n_frames
        n_workers = max(1, min(int(n_workers), n))
        per_worker = max(1, -(-int(depth) // n_workers))
        workers: list = []
        i = 0
        try:
            for k in range(n_workers):
                workers.append(_start_worker(self, k, n_workers, per_worker))
            log.debug("%s: frames synthesised by %d worker processes, %d ahead each", self.path, n_workers, per_worker)
            while i < n:
                proc, rfile = workers[i % n_workers]
                try:
                    kind, payload = pickle.load(rfile)
                except (EOFError, OSError, pickle.UnpicklingError) as exc:
                    code = exit_code(proc)
                    if i < n_workers:  # this worker never delivered a frame: it did not start
                        log.warning(
                            "%s: a prefetch worker did not start (exit code %s, %s); simulating in this process",
                            self.path,
                            code,
                            exc,
                        )
                        break
                    raise RadarSlamError(
                        f"{self.path}, frame {i}: the simulator's prefetch worker process died (exit code {code})"
                    ) from None
                if kind == "error":
                    raise payload
                yield payload
                i += 1
        finally:
            stop_workers(workers)
        for j in range(i, n):  # only when a worker could not start
            yield self.frame(j)

    # -- frames ----------------------------------------------------------------------------
    def _rng(self, i: int, stream: int) -> np.random.Generator:
        # SFC64: the fastest of numpy's bit generators; the noise of two cubes is most of the draw
        return np.random.Generator(np.random.SFC64(np.random.SeedSequence([self.scenario.seed, i, stream])))

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (0-based), deterministic and independent of access order."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} out of range (0..{self.n_frames - 1})")
        t = float(self.frame_times_s[i])
        parts, cubes = [], {} if self.with_cubes else None
        for k, (name, mode) in enumerate(self.radar_config.modes.items()):
            sc = self.scatterers(name, t + mode.burst_offset_s)
            parts.append(sc)
            if cubes is not None:
                with _single_threaded_blas():
                    cubes[name] = synthesize_cube(
                        mode, sc["range"], sc["radial_velocity"], sc["azimuth"], sc["amplitude"], rng=self._rng(i, k)
                    )
        return Frame(
            index=i,
            t=t,
            cubes=cubes,
            points=None,
            odometry=self.odometry(i),
            imu=self.imu(i),
            scatterers=np.concatenate(parts),
            T_world_robot_true=_wrapped(self.motion.pose(t)),
        )

    def _sample_range(self, i: int, rate_hz: float) -> np.ndarray:
        """Sample times k / rate with t in (t_{i-1}, t_i] (frame 0: t = 0)."""
        t_i = self.frame_times_s[i]
        k_hi = math.floor(t_i * rate_hz + 1e-9)
        k_lo = 0 if i == 0 else math.floor(self.frame_times_s[i - 1] * rate_hz + 1e-9) + 1
        return np.arange(k_lo, k_hi + 1) / rate_hz

    def odometry(self, i: int) -> OdometrySamples:
        """Wheel odometry of frame i through the scenario's error model (empty without wheels)."""
        if not self.has_wheel_odometry:
            return OdometrySamples()
        ts = self._sample_range(i, ODOMETRY_RATE_HZ)
        v, w = self.motion.twist(ts)
        noise = self.scenario.odometry_noise
        rng = self._rng(i, 2)
        v_meas = v * (1.0 + noise.scale_error) + rng.normal(0.0, noise.speed_sigma, ts.size)
        w_meas = w + noise.yaw_rate_bias_radps + rng.normal(0.0, noise.yaw_rate_sigma_radps, ts.size)
        return OdometrySamples(t=ts, v_mps=v_meas, w_radps=w_meas)

    def imu(self, i: int) -> ImuSamples | None:
        """Gyro yaw rate of frame i (bias + white noise), or None without an ``imu:`` section."""
        spec = self.scenario.imu
        if spec is None:
            return None
        ts = self._sample_range(i, float(spec.rate))
        _, w = self.motion.twist(ts)
        rng = self._rng(i, 3)
        w_meas = w + spec.yaw_rate_bias_radps + rng.normal(0.0, spec.yaw_rate_sigma_radps, ts.size)
        return ImuSamples(t=ts, yaw_rate_radps=w_meas)

    def radar_state(self, t: float) -> tuple[np.ndarray, float, np.ndarray]:
        """Radar position (2,), yaw (rad) and velocity (2,) in the world frame at time t."""
        x, y, yaw = self.motion.pose(t)
        v, w = self.motion.twist(t)
        lx, ly, lyaw = self.radar_mount
        lever = _rot(yaw) @ np.array([lx, ly])
        pos = np.array([x, y]) + lever
        vel = float(v) * np.array([math.cos(yaw), math.sin(yaw)]) + float(w) * np.array([-lever[1], lever[0]])
        return pos, float(yaw + lyaw), vel

    def scatterers(self, mode_name: str, t: float) -> np.ndarray:
        """SCATTERER_DTYPE array of what the radar mode sees at burst start t (radar frame).

        ``amplitude`` is the per-sample amplitude A_k handed to ``synthesize_cube`` (its
        integrated SNR on one virtual channel is 10 log10(N_s N_c A^2) dB); ``label`` is one of
        ``radarslam.types.LABELS`` (static structure, object, mover, ghost).
        """
        mode: ModeConfig = self.radar_config.mode(mode_name)
        opt = self.options
        r_pos, r_yaw, r_vel = self.radar_state(t)
        static = self.scene.static[mode_name]
        m_pos, m_vel, m_rcs = self.movers.at(t)
        pos = np.concatenate([static.pos, m_pos])
        vel = np.concatenate([np.zeros_like(static.pos), m_vel])
        normal = np.concatenate([static.normal, np.zeros_like(m_pos)])
        rcs2 = np.concatenate([static.rcs, np.column_stack([m_rcs, np.zeros_like(m_rcs)])])
        label = np.concatenate([static.label, np.full(m_rcs.size, LABEL_MOVER, dtype=np.int8)])
        owner = np.concatenate([static.owner, np.full(m_rcs.size, -1)])
        surface = np.concatenate([static.surface, np.zeros(m_rcs.size, dtype=int)])

        max_range = (mode.n_samples - 1) * mode.range_bin_m
        max_az = math.radians(min(opt.beam_margin * mode.fov_deg, 90.0))

        # --- direct returns ---
        d = pos - r_pos
        rng_m = np.hypot(d[:, 0], d[:, 1])
        az = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - r_yaw)
        in_range = (rng_m >= opt.min_range_m) & (rng_m < max_range)
        # one-sided faces (boxes, pillars) only when the radar is in front of them
        facing = np.einsum("kj,kj->k", normal, -d)
        in_range &= (surface != 2) | (facing > 0)
        direct_mask = in_range & (np.abs(az) <= max_az)
        src_mask = (
            in_range & ((label == LABEL_OBJECT) | (label == LABEL_MOVER)) if opt.ghosts else np.zeros_like(in_range)
        )
        idx = np.nonzero(direct_mask | src_mask)[0]
        rcs = self._rcs(rcs2[idx], normal[idx], d[idx], rng_m[idx], surface[idx])
        # the cheap SNR bound first (no occlusion): most of the far wall never matters
        amp = amplitude_from_radar_equation(mode, rng_m[idx], np.where(direct_mask[idx], az[idx], 0.0), rcs)
        loud = (
            10.0 * np.log10(np.maximum(amp * amp * mode.n_samples * mode.n_chirps_per_tx, 1e-30))
            >= opt.min_scatterer_snr_db
        )
        loud |= src_mask[idx]  # a weak-looking source can still make a ghost in the beam
        idx, rcs = idx[loud], rcs[loud]
        rcs = rcs * self._transmission(np.broadcast_to(r_pos, (idx.size, 2)), pos[idx], owner[idx])
        is_direct = direct_mask[idx]
        direct = dict(pos=pos[idx[is_direct]], vel=vel[idx[is_direct]], rcs=rcs[is_direct], label=label[idx[is_direct]])

        # --- first-order multipath ghosts of objects and people ---
        ghost = None
        is_src = src_mask[idx] & (rcs > 0)
        if np.any(is_src) and self.scene.n_walls:
            ghost = self._ghosts(r_pos, pos[idx[is_src]], vel[idx[is_src]], rcs[is_src])

        allp = [direct] + ([ghost] if ghost is not None else [])
        P = np.concatenate([a["pos"] for a in allp])
        V = np.concatenate([a["vel"] for a in allp])
        S = np.concatenate([a["rcs"] for a in allp])
        L = np.concatenate([a["label"] for a in allp])
        d = P - r_pos
        R = np.hypot(d[:, 0], d[:, 1])
        th = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - r_yaw)
        ok = (R >= opt.min_range_m) & (R < max_range) & (np.abs(th) <= max_az) & (S > 0)
        A = np.zeros_like(R)
        A[ok] = amplitude_from_radar_equation(mode, R[ok], th[ok], S[ok])
        snr_db = 10.0 * np.log10(np.maximum(A * A * mode.n_samples * mode.n_chirps_per_tx, 1e-30))
        ok &= snr_db >= opt.min_scatterer_snr_db
        P, V, R, th, A, L, d = P[ok], V[ok], R[ok], th[ok], A[ok], L[ok], d[ok]
        los = d / R[:, None]
        v_r = np.einsum("kj,kj->k", los, V - r_vel)
        out = np.zeros(R.size, dtype=SCATTERER_DTYPE)
        out["x"] = R * np.cos(th)
        out["y"] = R * np.sin(th)
        out["range"] = R
        out["azimuth"] = th
        out["radial_velocity"] = v_r
        out["amplitude"] = A
        out["label"] = L
        out["mode"] = mode_name
        return out

    def _rcs(self, rcs2, normal, d, rng_m, surface):
        """RCS (m^2) per scatterer: points as given, surfaces diffuse cos(inc) + specular lobe."""
        is_surf = surface > 0
        cos_inc = np.abs(np.einsum("kj,kj->k", normal, d)) / np.maximum(rng_m, 1e-9)
        inc = np.arccos(np.clip(cos_inc, 0.0, 1.0))
        width = math.radians(self.options.specular_width_deg)
        surf = rcs2[:, 0] * cos_inc + rcs2[:, 1] * np.exp(-((inc / width) ** 2))
        return np.where(is_surf, surf, rcs2[:, 0])

    def _transmission(self, p0, p1, owner):
        """Two-way power transmission along p0 -> p1: 0 behind an opaque surface."""
        segs = self.scene.segments
        hits = segment_hits(p0, p1, segs, owner)
        if not hits.size:
            return np.ones(p0.shape[0])
        # product of per-surface transmission over the surfaces crossed
        logt = np.where(hits, np.log(np.maximum(self.scene.transmission, 1e-300))[None, :], 0.0).sum(axis=1)
        return np.where(np.any(hits & (self.scene.transmission[None, :] <= 0), axis=1), 0.0, np.exp(logt))

    def _ghosts(self, r_pos, src_pos, src_vel, src_rcs):
        """Mirror images of the sources across each reflecting wall (double bounce, attenuated).

        A ghost exists when the source and the radar are on the same side of the wall and the
        bounce point (where the ray radar -> image crosses the wall line) lies on the wall, with
        clear lines of sight radar -> bounce -> source.
        """
        nw = self.scene.n_walls
        refl = self.scene.reflection[:nw]
        walls = np.nonzero(refl > 0)[0]
        if walls.size == 0:
            return None
        a = self.scene.segments[walls, 0]  # (J, 2)
        b = self.scene.segments[walls, 1]
        length = np.hypot(*(b - a).T)
        u = (b - a) / length[:, None]
        n = np.column_stack([-u[:, 1], u[:, 0]])  # (J, 2)
        side_r = np.einsum("jk,jk->j", r_pos[None, :] - a, n)  # (J,)
        side_p = np.einsum("sjk,jk->sj", src_pos[:, None, :] - a[None], n)  # (S, J)
        ok = (np.sign(side_p) == np.sign(side_r)[None, :]) & (np.abs(side_p) > 1e-6) & (np.abs(side_r) > 1e-6)[None, :]
        si, ji = np.nonzero(ok)
        if si.size == 0:
            return None
        img = src_pos[si] - 2.0 * side_p[si, ji][:, None] * n[ji]
        vel = src_vel[si] - 2.0 * np.einsum("kj,kj->k", src_vel[si], n[ji])[:, None] * n[ji]
        # bounce point on the wall line, on the ray radar -> image
        t = side_r[ji] / (side_r[ji] - np.einsum("kj,kj->k", img - a[ji], n[ji]))
        bounce = r_pos + t[:, None] * (img - r_pos)
        s = np.einsum("kj,kj->k", bounce - a[ji], u[ji])
        on_wall = (s >= 0) & (s <= length[ji])
        si, ji, img, vel, bounce = si[on_wall], ji[on_wall], img[on_wall], vel[on_wall], bounce[on_wall]
        excl = walls[ji]
        t1 = self._transmission(np.broadcast_to(r_pos, bounce.shape), bounce, excl)
        t2 = self._transmission(bounce, src_pos[si], excl)
        rcs = src_rcs[si] * refl[walls[ji]] * t1 * t2
        keep = rcs > 0
        if not np.any(keep):
            return None
        return dict(
            pos=img[keep], vel=vel[keep], rcs=rcs[keep], label=np.full(int(keep.sum()), LABEL_GHOST, dtype=np.int8)
        )


def _wrapped(pose: np.ndarray) -> np.ndarray:
    out = np.array(pose, dtype=float)
    out[2] = float(wrap_angle(out[2]))
    return out


# ---- prefetch worker -------------------------------------------------------------------------

#: frames synthesised ahead by the prefetch workers together (``prefetch=True``)
PREFETCH_DEPTH = 6
#: worker processes when prefetching: one per core, at most two (measured by bench_demo)
PREFETCH_WORKERS = max(1, min(2, os.cpu_count() or 1))
#: ``prefetch="auto"`` starts a worker only for logs at least this long
PREFETCH_MIN_FRAMES = 100

#: SIGINT ignored before anything else: Ctrl-C goes to the consumer, which closes our stdin
_WORKER_CODE = (
    "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); import sys; "
    "from radarslam.datasets.simulator import _prefetch_worker_main; _prefetch_worker_main(int(sys.argv[1]))"
)


def _prefetch_depth(prefetch: bool | int | str) -> int:
    """Frames ahead: 0 serial, > 0 that many, -1 for "auto" (decided once n_frames is known)."""
    if isinstance(prefetch, str):
        if prefetch != "auto":
            raise ValueError(f"Simulator: prefetch must be a bool, an int >= 0 or 'auto', not {prefetch!r}")
        return -1
    if isinstance(prefetch, bool):
        return PREFETCH_DEPTH if prefetch else 0
    depth = int(prefetch)
    if depth < 0:
        raise ValueError(f"Simulator: prefetch must be >= 0 frames, not {prefetch!r}")
    return depth


def _start_worker(sim: "Simulator", start: int, step: int, depth: int):
    """(Popen, pipe reader) of a worker making frames start, start + step, ... of ``sim``."""
    import pickle

    proc, rfile = start_worker(_WORKER_CODE)
    try:
        pickle.dump((sim, start, step, depth), proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        proc.stdin.flush()
    except OSError:
        pass  # the worker is already gone: the first read reports it
    return proc, rfile


def _prefetch_worker_main(data_fd: int) -> None:
    """Entry point of a prefetch worker process: frames start, start + step, ... of the simulator
    read from stdin, pickled to ``data_fd``, at most ``depth`` computed ahead of what the
    consumer has read."""
    import pickle
    import queue
    import sys
    import traceback

    inp = sys.stdin.buffer
    sim, start, step, depth = pickle.load(inp)
    out = os.fdopen(data_fd, "wb", buffering=1 << 20)
    ready: queue.Queue = queue.Queue(maxsize=max(1, depth))

    def watch_consumer() -> None:
        inp.read()  # returns at EOF: the consumer is done, interrupted or dead
        os._exit(0)  # this process only ever serves that consumer; nothing to clean up

    def send() -> None:
        try:
            while True:
                item = ready.get()
                pickle.dump(item, out, protocol=pickle.HIGHEST_PROTOCOL)
                out.flush()
                if item[0] != "frame":
                    break
        except OSError:  # the consumer closed the pipe
            pass
        os._exit(0)

    threading.Thread(target=watch_consumer, daemon=True).start()
    threading.Thread(target=send, daemon=True).start()
    for i in range(start, sim.n_frames, step):
        try:
            item = ("frame", sim.frame(i))
        except Exception as exc:  # noqa: BLE001 - handed to the consumer, which raises it
            exc.add_note(f"(in the simulator's prefetch worker: {traceback.format_exc(limit=-3).strip()})")
            try:
                pickle.dumps(exc)
            except Exception:  # noqa: BLE001 - an exception that does not pickle goes as text
                exc = RadarSlamError(f"{sim.path}, frame {i}: {type(exc).__name__}: {exc}")
            ready.put(("error", exc))
            break
        ready.put(item)
    threading.Event().wait()  # the sender exits the process once everything is written


# ---- entry points ----------------------------------------------------------------------------


def open_scenario(path: str | Path, **options: Any) -> Simulator:
    """Open a scenario file (or ``family:NAME:SEED``) as a lazily simulated log (options: radar, with_cubes, options,
    prefetch, prefetch_workers; the reader's default is ``prefetch="auto"``: worker processes
    synthesise frames ahead for logs of ``PREFETCH_MIN_FRAMES`` frames or more)."""
    options.setdefault("prefetch", "auto")
    return Simulator(load_scenario_source(path), **options)


def simulate(scenario_path: str | Path, out_dir: str | Path | None = None, **options: Any):
    """Simulate a scenario: the lazy log, or (with ``out_dir``) a native log written there.

    ``radar``, ``with_cubes`` and ``sim_options`` configure the simulator; the other options go to
    ``radarslam.datasets.native.write_native_log``.
    """
    sim_kwargs = {k: options.pop(k) for k in ("radar", "with_cubes", "prefetch", "prefetch_workers") if k in options}
    if "sim_options" in options:
        sim_kwargs["options"] = options.pop("sim_options")
    sim = open_scenario(scenario_path, **sim_kwargs)
    if out_dir is None:
        return sim
    from radarslam.datasets.native import write_native_log

    write_native_log(sim, out_dir, **options)
    return open_log(out_dir)


def _claims(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in (".yaml", ".yml")


register_reader(Reader("scenario", claims=_claims, open=open_scenario, description="scenario YAML, simulated lazily"))

__all__ = ["Simulator", "SimulatorOptions", "Motion", "Scene", "simulate", "open_scenario", "segment_hits", "MODES"]
