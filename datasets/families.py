"""Scene families: ``(family, seed)`` -> a valid :class:`Scenario`, the same bit for bit on any machine.

A family is a kind of floor plan (``FAMILIES``; ``radarslam family list``). The generator draws, from
named numpy streams of ``SeedSequence(seed, spawn_key=(family_id, attempt, stream))``:

- the layout: rectangles of free space on a ``GRID_M`` raster, each in a group (the corridors the
  robot drives are group 1, every side room its own group); walls are the raster edges between
  different groups or between free space and solid, less the door openings, merged into runs and
  cut into pieces of mixed materials (``WALL_MATERIALS``, ``PARTITION_MATERIALS``);
- the drive plan: the family's route of waypoints turned into straight runs, turns in place or
  arcs at the corners (arcs no wider than the corridor's half width), reversals in place, with
  ``SPEED_MPS``, ``ROTATE_RATE_DPS`` and ``ARC_YAW_RATE_MAX_DPS``;
- objects along the walls of the driven corridors (``OBJECT_SIZES_M``), never closer to the path
  than ``OBJECT_PATH_CLEARANCE_M``, and 0-3 people crossing the path (``PEOPLE_COUNT``);
- sensor errors and the radar mount from ``SENSOR_RANGES`` (uniform within each stated range);
- the scenario's own ``seed``, which seeds the simulator's per-frame noise (wheels, gyro, cubes):
  drawn from ``(family, seed)`` so that scenes of two families at one seed do not share their
  noise draws (with the family seed itself as the scenario seed they did, sample for sample).

Every scene is checked before it is returned: the robot's true path never comes within
``ROBOT_RADIUS_M`` of a wall or an object and stays in free space. A scene that fails is drawn
again from the next attempt's streams (``MAX_ATTEMPTS``). Seeds below ``TRAIN_SEED_LIMIT`` are
for tuning, seeds from it up for reporting; the generator treats them the same.

Sources: ``family:NAME:SEED`` wherever a scenario path is accepted (``open_log``, ``radarslam
simulate``, ``radarslam run``). Positions are rounded to millimetres, angles to millidegrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from radarslam.datasets.registry import Reader, register_reader
from radarslam.datasets.scenario import Scenario
from radarslam.errors import ScenarioError

SOURCE_PREFIX = "family:"
#: seeds below this are for tuning, from it up for reporting (README "Scene families")
TRAIN_SEED_LIMIT = 1000
#: the robot-vacuum-sized platform's radius: the path keeps at least this from walls and objects (m)
ROBOT_RADIUS_M = 0.2
#: objects keep this far from the path (robot radius plus room for the person who put them there)
OBJECT_PATH_CLEARANCE_M = 0.45
#: raster of the floor plans (m); every room corner is a multiple of it
GRID_M = 0.1
#: path samples for the clearance check are at most this far apart (m)
CHECK_STEP_M = 0.02
#: redraws of a scene that fails its checks before the generator gives up
MAX_ATTEMPTS = 8
#: waypoints keep this far from a corridor's end wall (m)
END_MARGIN_M = 1.2

#: corridor width (m)
CORRIDOR_WIDTH_M = (2.0, 3.2)
#: straight-run speed (m/s), turn-in-place rate (deg/s), arc yaw-rate cap (deg/s), arc probability
SPEED_MPS = (0.3, 0.6)
ROTATE_RATE_DPS = (20.0, 45.0)
ARC_YAW_RATE_MAX_DPS = 40.0
ARC_PROBABILITY = 0.5
#: side rooms: width along the corridor, depth, door width (m)
ROOM_WIDTH_M = (3.0, 6.0)
ROOM_DEPTH_M = (2.5, 5.0)
DOOR_WIDTH_M = (0.9, 1.4)
#: wall runs are cut into pieces of this length (m), each with its own material
WALL_PIECE_M = (3.0, 8.0)
#: material probabilities of walls between free space and solid, and of room partitions
WALL_MATERIALS = {"concrete": 0.5, "drywall": 0.35, "metal": 0.1, "glass": 0.05}
PARTITION_MATERIALS = {"drywall": 0.55, "glass": 0.25, "concrete": 0.2}
#: objects along the walls per 10 m of route, and their footprints (m): kind -> (x range, y range)
OBJECTS_PER_10M = (1.0, 3.0)
OBJECT_SIZES_M = {
    "chair": ((0.45, 0.6), (0.45, 0.6)),
    "cart": ((0.8, 1.0), (0.45, 0.6)),
    "box": ((0.4, 1.0), (0.4, 0.8)),
    "pillar": ((0.3, 0.5), (0.3, 0.5)),
}
#: desks in the open room are ``cart`` objects (legs and a frame, like a cart) of this footprint (m)
DESK_SIZE_M = ((1.2, 1.6), (0.6, 0.8))
#: people crossing the path: how many (inclusive), walking speed (m/s)
PEOPLE_COUNT = (0, 3)
PERSON_SPEED_MPS = (0.8, 1.4)

#: sensor errors and radar mount, uniform in each range (units in the key); probabilities of a
#: gyro and of wheel odometry (a robot without wheel odometry always has a gyro)
SENSOR_RANGES = {
    "wheel_scale_error": (-0.03, 0.03),
    "wheel_yaw_rate_bias_dps": (-0.2, 0.2),
    "wheel_speed_sigma_mps": (0.005, 0.02),
    "wheel_yaw_rate_sigma_dps": (0.2, 0.8),
    "gyro_yaw_rate_bias_dps": (-0.1, 0.1),
    "gyro_yaw_rate_sigma_dps": (0.1, 0.3),
    "mount_x_m": (0.12, 0.18),
    "mount_y_m": (-0.02, 0.02),
    "mount_yaw_deg": (-3.0, 3.0),
}
GYRO_PROBABILITY = 0.5
WHEELS_PROBABILITY = 0.9
GYRO_RATE_HZ = 100.0

# named streams of one attempt: drawing more of one never changes another
_LAYOUT, _ROUTE, _OBJECTS, _PEOPLE, _SENSORS, _MATERIALS = range(6)
#: spawn-key stream of the scenario seed (outside ``_rngs``' streams, independent of the attempt)
_SIMULATION_SEED_STREAM = 0x51D


@dataclass(frozen=True)
class Room:
    """Free space ``[x0, x1] x [y0, y1]`` (m) in ``group`` (1: the corridors the robot drives)."""

    x0: float
    y0: float
    x1: float
    y1: float
    group: int = 1


@dataclass
class Layout:
    """A family's floor plan before walls are traced, and the robot's route through it."""

    rooms: list[Room]
    route: list[tuple[float, float]]
    arc_radius_max_m: float
    doors: list[Room] = field(default_factory=list)  # wall edges inside these stay open
    glass: list[Room] = field(default_factory=list)  # wall edges inside these are glass
    objects: list[dict] = field(default_factory=list)  # free-standing objects (pillars, desks)


@dataclass(frozen=True)
class Family:
    name: str
    family_id: int  # part of every stream's key: fixed forever, never reused
    description: str
    layout: Callable[[np.random.Generator], Layout]


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _grid(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    """A length drawn on the raster, so that rooms meet exactly."""
    lo, hi = (int(round(v / GRID_M)) for v in lo_hi)
    return int(rng.integers(lo, hi + 1)) * GRID_M


def _width(rng: np.random.Generator) -> float:
    """A corridor width of whole raster cells on both sides of its centre line."""
    return 2 * _grid(rng, (CORRIDOR_WIDTH_M[0] / 2, CORRIDOR_WIDTH_M[1] / 2))


def _side_rooms(rng, x_lo: float, x_hi: float, y_wall: float, side: int, group0: int, n_max: int) -> tuple:
    """Rooms beside a corridor along x whose wall is at ``y = y_wall``, on ``side`` (+1 above, -1
    below), each with a door in the partition; returns (rooms, doors)."""
    rooms, doors = [], []
    x = x_lo + _grid(rng, (0.0, 3.0))
    while len(rooms) < n_max:
        w, d = _grid(rng, ROOM_WIDTH_M), _grid(rng, ROOM_DEPTH_M)
        if x + w > x_hi:
            break
        y0, y1 = (y_wall, y_wall + d) if side > 0 else (y_wall - d, y_wall)
        rooms.append(Room(x, y0, x + w, y1, group0 + len(rooms)))
        dw = _grid(rng, DOOR_WIDTH_M)
        dx = x + _grid(rng, (0.3, max(w - dw - 0.3, 0.3)))
        doors.append(Room(dx, y_wall - GRID_M / 2, dx + dw, y_wall + GRID_M / 2))
        x += w + _grid(rng, (0.0, 4.0))
    return rooms, doors


def _corridor(rng: np.random.Generator) -> Layout:
    length, width = _grid(rng, (18.0, 36.0)), _width(rng)
    h = width / 2
    rooms = [Room(0.0, -h, length, h)]
    side = 1 if rng.random() < 0.5 else -1
    extra, doors = _side_rooms(rng, 1.0, length - 1.0, side * h, side, 2, int(rng.integers(1, 5)))
    s, e = END_MARGIN_M, length - END_MARGIN_M
    route = [(s, 0.0), (e, 0.0), (s, 0.0)]
    if rng.random() < 0.5:  # back and forth on the way out
        xm = _u(rng, (s + 5.0, e - 2.0))
        route = [(s, 0.0), (xm, 0.0), (xm - _u(rng, (2.0, 4.0)), 0.0), (e, 0.0), (s, 0.0)]
    return Layout(rooms + extra, route, h, doors=doors)


def _l_corridor(rng: np.random.Generator) -> Layout:
    a, b, width = _grid(rng, (12.0, 24.0)), _grid(rng, (8.0, 18.0)), _width(rng)
    h = width / 2
    rooms = [Room(0.0, -h, a, h), Room(a - width, -h, a, b)]
    extra, doors = _side_rooms(rng, 1.0, a - width - 1.0, -h, -1, 2, int(rng.integers(0, 3)))
    corner = (a - h, 0.0)
    route = [(END_MARGIN_M, 0.0), corner, (a - h, b - END_MARGIN_M), corner, (END_MARGIN_M, 0.0)]
    return Layout(rooms + extra, route, h, doors=doors)


def _t_junction(rng: np.random.Generator) -> Layout:
    a, b, width = _grid(rng, (16.0, 30.0)), _grid(rng, (6.0, 14.0)), _width(rng)
    h = width / 2
    c = round(_u(rng, (0.35, 0.65)) * a / GRID_M) * GRID_M
    rooms = [Room(0.0, -h, a, h), Room(c - h, -h, c + h, b)]
    extra, doors = _side_rooms(rng, 1.0, a - 1.0, -h, -1, 2, int(rng.integers(0, 4)))
    s, e = END_MARGIN_M, a - END_MARGIN_M
    route = [(s, 0.0), (c, 0.0), (c, b - END_MARGIN_M), (c, 0.0), (e, 0.0)]
    if rng.random() < 0.5:  # and back to the start
        route.append((s, 0.0))
    return Layout(rooms + extra, route, h, doors=doors)


def _u_corridor(rng: np.random.Generator) -> Layout:
    width = _width(rng)
    h = width / 2
    a, gap = _grid(rng, (12.0, 22.0)), _grid(rng, (width + 3.0, width + 8.0))
    rooms = [Room(0.0, -h, a + h, h), Room(a - h, -h, a + h, gap + h), Room(0.0, gap - h, a + h, gap + h)]
    extra, doors = _side_rooms(rng, 1.0, a - h - 1.0, -h, -1, 2, int(rng.integers(0, 3)))
    s = END_MARGIN_M
    out = [(s, 0.0), (a, 0.0), (a, gap), (s, gap)]
    return Layout(rooms + extra, out + out[-2::-1], h, doors=doors)


def _loop_rooms(a: float, b: float, h: float) -> list[Room]:
    """The four corridors of a rectangular loop whose centre line has corners (0, 0) and (a, b)."""
    bottom, top = Room(-h, -h, a + h, h), Room(-h, b - h, a + h, b + h)
    return [bottom, Room(a - h, -h, a + h, b + h), top, Room(-h, -h, h, b + h)]


def _loop_route(rng: np.random.Generator, a: float, b: float) -> list[tuple[float, float]]:
    s = _u(rng, (1.5, a / 2))
    lap = [(a, 0.0), (a, b), (0.0, b), (0.0, 0.0)]
    return [(s, 0.0)] + lap * int(rng.integers(1, 3)) + [(s, 0.0)]


def _loop(rng: np.random.Generator) -> Layout:
    a, b, width = _grid(rng, (14.0, 24.0)), _grid(rng, (8.0, 14.0)), _width(rng)
    h = width / 2
    extra, doors = _side_rooms(rng, 0.0, a, -h, -1, 2, int(rng.integers(0, 3)))
    more, more_doors = _side_rooms(rng, 0.0, a, b + h, 1, 2 + len(extra), int(rng.integers(0, 3)))
    return Layout(_loop_rooms(a, b, h) + extra + more, _loop_route(rng, a, b), h, doors=doors + more_doors)


def _glass_loop(rng: np.random.Generator) -> Layout:
    a, b, width = _grid(rng, (14.0, 24.0)), _grid(rng, (9.0, 14.0)), _width(rng)
    h = width / 2
    w, depth = _grid(rng, (4.0, min(10.0, a - width - 3.0))), _grid(rng, (2.5, b - width - 1.0))
    x0 = _grid(rng, (h + 1.0, a - h - w - 1.0))
    room = Room(x0, h, x0 + w, h + depth, 2)  # inside the block, behind the glass
    glass = Room(x0, h - GRID_M / 2, x0 + w, h + GRID_M / 2)
    pillars = []
    for x in np.arange(_u(rng, (1.0, 4.0)), a, _u(rng, (4.0, 7.0))):  # against the outer wall
        size = _u(rng, OBJECT_SIZES_M["pillar"][0])
        pillars.append({"kind": "pillar", "center": [float(x), -h + size / 2], "size": [size, size], "yaw": 0.0})
    return Layout(_loop_rooms(a, b, h) + [room], _loop_route(rng, a, b), h, glass=[glass], objects=pillars)


def _office(rng: np.random.Generator) -> Layout:
    a, b = _grid(rng, (10.0, 16.0)), _grid(rng, (8.0, 12.0))
    d = _grid(rng, (1.6, 2.4))  # the lap's distance from the walls
    start = (d + _u(rng, (0.5, 2.0)), d)
    lap = [(a - d, d), (a - d, b - d), (d, b - d), (d, d)]
    route = [start] + lap * int(rng.integers(1, 3)) + [start]
    objects = []
    step = _u(rng, (3.5, 5.5))
    for x in np.arange(d + 1.0, a - d - 0.5, step):  # pillars inside the lap
        for y in np.arange(d + 1.0, b - d - 0.5, step):
            size = _u(rng, OBJECT_SIZES_M["pillar"][0])
            objects.append({"kind": "pillar", "center": [float(x), float(y)], "size": [size, size], "yaw": 0.0})
    for _ in range(int(rng.integers(2, 7))):  # desks, inside or outside the lap
        size = [_u(rng, DESK_SIZE_M[0]), _u(rng, DESK_SIZE_M[1])]
        center = [_u(rng, (0.8, a - 0.8)), _u(rng, (0.8, b - 0.8))]
        objects.append({"kind": "cart", "center": center, "size": size, "yaw": float(rng.choice([0.0, 90.0]))})
    return Layout([Room(0.0, 0.0, a, b)], route, min(1.5, d - 0.5), objects=objects)


#: the families, in the order ``radarslam family list`` shows them; ``family_id`` is fixed forever
FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("corridor", 1, "straight corridor, side rooms with doors, there and back (or to and fro)", _corridor),
        Family("l_corridor", 2, "L-shaped corridor: out along both legs and back", _l_corridor),
        Family("t_junction", 3, "T junction: main corridor, up the stem and back, out the other end", _t_junction),
        Family("u_corridor", 4, "U-shaped corridor: along the three legs and back", _u_corridor),
        Family("loop", 5, "rectangular corridor loop around a block, one or two laps, side rooms", _loop),
        Family("glass_loop", 6, "loop around a block with a glass wall onto a room inside it, pillars", _glass_loop),
        Family("office", 7, "open room with pillars and desks, one or two laps on arcs", _office),
    )
}


# ---- walls from the raster ---------------------------------------------------------------------


class _Raster:
    """Group label of every ``GRID_M`` cell (0: solid), with one solid cell around the rooms."""

    def __init__(self, rooms: list[Room]):
        self.x0 = min(r.x0 for r in rooms) - GRID_M
        self.y0 = min(r.y0 for r in rooms) - GRID_M
        nx = int(round((max(r.x1 for r in rooms) + GRID_M - self.x0) / GRID_M))
        ny = int(round((max(r.y1 for r in rooms) + GRID_M - self.y0) / GRID_M))
        self.label = np.zeros((nx, ny), dtype=np.int32)
        for r in rooms:  # a later room overrides an earlier one where they overlap
            i0, i1 = self._index(r.x0, self.x0), self._index(r.x1, self.x0)
            j0, j1 = self._index(r.y0, self.y0), self._index(r.y1, self.y0)
            self.label[i0:i1, j0:j1] = r.group

    @staticmethod
    def _index(v: float, origin: float) -> int:
        k = (v - origin) / GRID_M
        if abs(k - round(k)) > 1e-6:
            raise ValueError(f"room edge {v} m is not on the {GRID_M} m raster")
        return int(round(k))

    def group_at(self, xy: np.ndarray) -> np.ndarray:
        """Group of the cells holding the points ``xy`` (N, 2); 0 outside the raster."""
        i = np.floor((xy[:, 0] - self.x0) / GRID_M).astype(int)
        j = np.floor((xy[:, 1] - self.y0) / GRID_M).astype(int)
        inside = (i >= 0) & (i < self.label.shape[0]) & (j >= 0) & (j < self.label.shape[1])
        out = np.zeros(len(xy), dtype=np.int32)
        out[inside] = self.label[i[inside], j[inside]]
        return out


def _in_any(rects: list[Room], x: float, y: float) -> bool:
    return any(r.x0 <= x <= r.x1 and r.y0 <= y <= r.y1 for r in rects)


def _wall_runs(raster: _Raster, layout: Layout) -> list[tuple[tuple, tuple, str, tuple | None]]:
    """Maximal straight runs of wall edges of one kind: (from, to, kind, normal into group 1 or
    None), kind ``outer`` (free space against solid), ``partition`` (two groups) or ``glass``."""
    lab = raster.label
    runs = []
    for axis in (0, 1):  # 0: vertical walls between columns i and i+1; 1: horizontal ones
        a = lab[:-1, :] if axis == 0 else lab[:, :-1]
        b = lab[1:, :] if axis == 0 else lab[:, 1:]
        for line in range(a.shape[axis]):
            la, lb = (a[line, :], b[line, :]) if axis == 0 else (a[:, line], b[:, line])
            c = (raster.x0 if axis == 0 else raster.y0) + (line + 1) * GRID_M
            start, kind_prev = None, None
            for k in range(len(la) + 1):
                kind = None
                if k < len(la) and la[k] != lb[k]:
                    t = (raster.y0 if axis == 0 else raster.x0) + (k + 0.5) * GRID_M
                    x, y = (c, t) if axis == 0 else (t, c)
                    if not _in_any(layout.doors, x, y):
                        sign = 1 if lb[k] == 1 else -1 if la[k] == 1 else 0  # towards the driven corridors
                        name = "outer" if 0 in (la[k], lb[k]) else "partition"
                        kind = ("glass" if _in_any(layout.glass, x, y) else name, sign)
                if kind != kind_prev:
                    if kind_prev is not None:
                        runs.append(_run(axis, c, start, k, raster, kind_prev))
                    start, kind_prev = k, kind
    return runs


def _run(axis: int, c: float, k0: int, k1: int, raster: _Raster, kind: tuple) -> tuple:
    origin = raster.y0 if axis == 0 else raster.x0
    t0, t1 = origin + k0 * GRID_M, origin + k1 * GRID_M
    p0, p1 = ((c, t0), (c, t1)) if axis == 0 else ((t0, c), (t1, c))
    sign = kind[1]
    normal = None if sign == 0 else ((float(sign), 0.0) if axis == 0 else (0.0, float(sign)))
    return p0, p1, kind[0], normal


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _walls(runs: list, rng: np.random.Generator) -> list[dict]:
    """Runs cut into pieces of ``WALL_PIECE_M``, each with a material of its kind's table."""
    walls = []
    for p0, p1, kind, _ in runs:
        length = math.dist(p0, p1)
        s = 0.0
        while s < length - 1e-9:
            e = min(length, s + max(_grid(rng, WALL_PIECE_M), GRID_M))
            if length - e < 1.0:  # no sliver at the end of a run
                e = length
            table = WALL_MATERIALS if kind == "outer" else PARTITION_MATERIALS
            material = "glass" if kind == "glass" else _pick(rng, table)
            a, b = (np.array(p0) + (np.array(p1) - np.array(p0)) * (v / length) for v in (s, e))
            walls.append({"from": _mm(a), "to": _mm(b), "material": material})
            s = e
    return walls


def _mm(xy) -> list[float]:
    return [round(float(v), 3) for v in xy]


# ---- the drive plan ------------------------------------------------------------------------------


def _quadrant(p: tuple, q: tuple) -> int:
    """Heading of the leg p -> q in quarter turns (0: +x, 1: +y, 2: -x, 3: -y). Routes are axis
    aligned, so every turn is an exact multiple of 90 deg and no libm call can make two machines
    differ in the last bit."""
    dx, dy = q[0] - p[0], q[1] - p[1]
    if (dx == 0) == (dy == 0):
        raise ValueError(f"route leg {p} -> {q} is not axis aligned")
    return (0 if dx > 0 else 2) if dy == 0 else (1 if dy > 0 else 3)


#: quarter turns between two legs -> turn (deg); a reversal turns left
_TURN_DEG = {0: 0.0, 1: 90.0, 2: 180.0, 3: -90.0}


def _corner_turns(rng, route: list[tuple], arc_radius_max_m: float, speed_mps: float) -> list[tuple[float, float]]:
    """(turn_deg, arc radius or 0 for a turn in place) at every inner waypoint."""
    r_min = speed_mps / math.radians(ARC_YAW_RATE_MAX_DPS)
    legs = [math.dist(p, q) for p, q in zip(route[:-1], route[1:])]
    turns = []
    for i in range(1, len(route) - 1):
        turn = _TURN_DEG[(_quadrant(route[i], route[i + 1]) - _quadrant(route[i - 1], route[i])) % 4]
        radius = 0.0
        if abs(turn) == 90.0 and arc_radius_max_m > r_min and rng.random() < ARC_PROBABILITY:
            # a quarter arc takes r of both legs; leave each leg a straight part
            radius = round(min(_u(rng, (r_min, arc_radius_max_m)), min(legs[i - 1], legs[i]) / 2 - 0.2), 3)
            if radius < r_min:
                radius = 0.0
        turns.append((turn, radius))
    return turns


def _segments(rng, route: list[tuple], arc_radius_max_m: float) -> list[dict]:
    """Straight runs between the waypoints, turns in place or arcs at them, and a final turn to
    the start heading when the route ends where it began."""
    speed = round(_u(rng, SPEED_MPS), 3)
    rate = round(_u(rng, ROTATE_RATE_DPS), 3)
    turns = _corner_turns(rng, route, arc_radius_max_m, speed)
    cut = [0.0] + [r for _, r in turns] + [0.0]
    segs: list[dict] = []
    for i, (p, q) in enumerate(zip(route[:-1], route[1:])):
        length = round(math.dist(p, q) - cut[i] - cut[i + 1], 3)
        if length > 1e-3:
            segs.append({"straight": length, "speed": speed})
        if i < len(turns) and turns[i][0] != 0.0:
            turn, radius = turns[i]
            if radius > 0:
                arc_speed = round(min(speed, radius * math.radians(ARC_YAW_RATE_MAX_DPS)), 3)
                # the length is r pi / 2 exactly (not rounded): the arc turns by exactly 90 deg
                segs.append({"arc": radius * (math.pi / 2), "radius": math.copysign(radius, turn), "speed": arc_speed})
            else:
                segs.append({"rotate": turn, "rate": rate})
    if route[0] == route[-1]:
        turn = _TURN_DEG[(_quadrant(route[0], route[1]) - _quadrant(route[-2], route[-1])) % 4]
        if turn != 0.0:
            segs.append({"rotate": turn, "rate": rate})
    return segs


# ---- the path and its clearance ------------------------------------------------------------------


def _path(robot: dict) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,), pose (N, 3)) of the true path, samples at most ``CHECK_STEP_M`` apart."""
    from radarslam.datasets.simulator import Motion

    sc = Scenario.from_dict({"name": "path", "robot": robot})
    v_max = max(s.twist()[1] for s in sc.robot.segments)
    end = sc.segment_end_s
    t = np.linspace(0.0, end, int(math.ceil(end * v_max / CHECK_STEP_M)) + 2)
    return t, Motion(sc).pose(t)


def _segment_distance(xy: np.ndarray, walls: list[dict]) -> np.ndarray:
    """Distance (N,) of each point to the nearest wall segment."""
    a = np.array([w["from"] for w in walls], dtype=float)
    d = np.array([w["to"] for w in walls], dtype=float) - a
    rel = xy[:, None, :] - a[None, :, :]
    s = np.clip(np.einsum("nmk,mk->nm", rel, d) / np.einsum("mk,mk->m", d, d), 0.0, 1.0)
    return np.min(np.linalg.norm(rel - s[..., None] * d[None], axis=-1), axis=1)


def _object_distance(xy: np.ndarray, obj: dict) -> np.ndarray:
    """Distance (N,) of each point to an object's footprint rectangle (0 inside)."""
    yaw = math.radians(obj["yaw"])
    rel = xy - np.asarray(obj["center"], dtype=float)
    local_x = rel[:, 0] * math.cos(yaw) + rel[:, 1] * math.sin(yaw)
    local_y = -rel[:, 0] * math.sin(yaw) + rel[:, 1] * math.cos(yaw)
    dx = np.maximum(np.abs(local_x) - obj["size"][0] / 2, 0.0)
    dy = np.maximum(np.abs(local_y) - obj["size"][1] / 2, 0.0)
    return np.hypot(dx, dy)


def _corners(obj: dict) -> np.ndarray:
    yaw = math.radians(obj["yaw"])
    c, s = math.cos(yaw), math.sin(yaw)
    hx, hy = obj["size"][0] / 2, obj["size"][1] / 2
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy], [0.0, 0.0]])
    return np.asarray(obj["center"]) + local @ np.array([[c, s], [-s, c]])


# ---- objects and people --------------------------------------------------------------------------


def _wall_object(rng, runs: list) -> dict | None:
    """A candidate object against a random wall of the driven corridors."""
    faces = [r for r in runs if r[3] is not None and r[2] != "glass"]
    if not faces:
        return None
    p0, p1, _, normal = faces[int(rng.integers(len(faces)))]
    length = math.dist(p0, p1)
    if length < 1.0:
        return None
    kind = sorted(OBJECT_SIZES_M)[int(rng.integers(len(OBJECT_SIZES_M)))]
    size = [round(_u(rng, r), 3) for r in OBJECT_SIZES_M[kind]]
    along = _u(rng, (0.5, length - 0.5)) / length
    at = np.array(p0) + (np.array(p1) - np.array(p0)) * along
    center = at + np.array(normal) * (size[1] / 2 + _u(rng, (0.03, 0.15)))
    yaw = (0.0 if p0[1] == p1[1] else 90.0) + (_u(rng, (-30.0, 30.0)) if kind == "chair" else 0.0)
    return {"kind": kind, "center": _mm(center), "size": size, "yaw": round(yaw, 3)}


def _object_fits(obj: dict, placed: list[dict], path_xy: np.ndarray, raster: _Raster, layout: Layout) -> bool:
    if np.any(raster.group_at(_corners(obj)) == 0):
        return False
    if any(_in_any(layout.doors, *xy) for xy in _corners(obj)):
        return False
    if np.min(_object_distance(path_xy, obj)) < OBJECT_PATH_CLEARANCE_M:
        return False
    return all(np.min(_object_distance(_corners(o), obj)) > 0.1 for o in placed) and all(
        np.min(_object_distance(_corners(obj), o)) > 0.1 for o in placed
    )


def _objects(rng, layout: Layout, runs: list, path_xy: np.ndarray, raster: _Raster) -> list[dict]:
    """The layout's free-standing objects and objects along the walls, those that fit."""
    placed: list[dict] = []
    for obj in layout.objects:
        obj = {**obj, "center": _mm(obj["center"]), "size": [round(float(v), 3) for v in obj["size"]]}
        if _object_fits(obj, placed, path_xy, raster, layout):
            placed.append(obj)
    route_m = sum(math.dist(p, q) for p, q in zip(layout.route[:-1], layout.route[1:]))
    target = len(placed) + int(round(_u(rng, OBJECTS_PER_10M) * route_m / 10.0))
    for _ in range(20 * target):
        if len(placed) >= target:
            break
        obj = _wall_object(rng, runs)
        if obj is not None and _object_fits(obj, placed, path_xy, raster, layout):
            placed.append(obj)
    return placed


def _free_extent(raster: _Raster, xy: np.ndarray, direction: np.ndarray) -> float:
    """How far (m) one can walk from xy along direction before leaving free space."""
    steps = np.arange(0.0, 12.0, GRID_M / 2)
    free = raster.group_at(xy[None, :] + steps[:, None] * direction[None, :]) > 0
    return float(steps[np.argmin(free)]) if not free.all() else float(steps[-1])


_DIRECTIONS = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


def _straight_runs(start: tuple, quadrant: int, segments: list[dict]) -> list[tuple]:
    """(start xy, direction, start time, speed, length) of every straight run, by exact arithmetic
    (routes are axis aligned), so people are placed the same on every machine."""
    x, y, t, runs = start[0], start[1], 0.0, []
    for seg in segments:
        dx, dy = _DIRECTIONS[quadrant]
        if "straight" in seg:
            runs.append(((x, y), (dx, dy), t, seg["speed"], seg["straight"]))
            x, y, t = x + dx * seg["straight"], y + dy * seg["straight"], t + seg["straight"] / seg["speed"]
        elif "rotate" in seg:
            quadrant = (quadrant + int(round(seg["rotate"] / 90.0))) % 4
            t += abs(seg["rotate"]) / seg["rate"]
        else:  # a quarter arc of radius |r|
            turn = 1 if seg["radius"] > 0 else 3
            ex, ey = _DIRECTIONS[(quadrant + turn) % 4]
            r = abs(seg["radius"])
            x, y, t = x + dx * r + ex * r, y + dy * r + ey * r, t + seg["arc"] / seg["speed"]
            quadrant = (quadrant + turn) % 4
    return runs


def _people(rng, runs: list[tuple], raster: _Raster) -> list[dict]:
    """0-3 people crossing the path where the robot passes, about when it passes."""
    people = []
    for _ in range(int(rng.integers(PEOPLE_COUNT[0], PEOPLE_COUNT[1] + 1))):
        (x0, y0), (dx, dy), t0, speed_robot, length = runs[int(rng.integers(len(runs)))]
        s = _u(rng, (0.0, length))
        xy = np.array([x0 + dx * s, y0 + dy * s])
        perp = np.array([-dy, dx])
        left, right = (_free_extent(raster, xy, k * perp) - 0.3 for k in (1.0, -1.0))
        if left + right < 1.0:
            continue
        a, b = xy + left * perp, xy - right * perp
        if rng.random() < 0.5:
            a, b, left = b, a, right
        speed = round(_u(rng, PERSON_SPEED_MPS), 3)
        start = max(0.0, round(t0 + s / speed_robot - left / speed + _u(rng, (-2.0, 2.0)), 3))
        people.append({"kind": "person", "path": [_mm(a), _mm(b)], "speed": speed, "start": start})
    return people


def _sensors(rng) -> dict:
    """Wheel odometry, gyro and radar mount, drawn from ``SENSOR_RANGES``."""

    def r(key: str) -> float:
        return round(_u(rng, SENSOR_RANGES[key]), 6)

    out: dict[str, Any] = {
        "radar_mount": [r("mount_x_m"), r("mount_y_m"), r("mount_yaw_deg")],
        "odometry_noise": {
            "scale_error": r("wheel_scale_error"),
            "yaw_rate_bias": r("wheel_yaw_rate_bias_dps"),
            "speed_sigma": r("wheel_speed_sigma_mps"),
            "yaw_rate_sigma": r("wheel_yaw_rate_sigma_dps"),
        },
        "wheel_odometry": bool(rng.random() < WHEELS_PROBABILITY),
    }
    gyro = {"rate": GYRO_RATE_HZ, "yaw_rate_bias": r("gyro_yaw_rate_bias_dps")}
    gyro["yaw_rate_sigma"] = r("gyro_yaw_rate_sigma_dps")
    if rng.random() < GYRO_PROBABILITY or not out["wheel_odometry"]:
        out["imu"] = gyro
    return out


# ---- the scene -----------------------------------------------------------------------------------


class _Rejected(Exception):
    """A drawn scene failed a check; the generator draws the next attempt."""


def _check_path(pose_xy: np.ndarray, walls: list[dict], objects: list[dict], raster: _Raster) -> None:
    if np.any(raster.group_at(pose_xy) == 0):
        raise _Rejected("the path leaves the free space")
    d_wall = float(np.min(_segment_distance(pose_xy, walls)))
    if d_wall < ROBOT_RADIUS_M:
        raise _Rejected(f"the path comes within {d_wall:.3f} m of a wall")
    for obj in objects:
        d = float(np.min(_object_distance(pose_xy, obj)))
        if d < ROBOT_RADIUS_M:
            raise _Rejected(f"the path comes within {d:.3f} m of a {obj['kind']} at {obj['center']}")


def _rngs(family: Family, seed: int, attempt: int) -> list[np.random.Generator]:
    return [
        np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(family.family_id, attempt, k))))
        for k in range(_MATERIALS + 1)
    ]


def _simulation_seed(family: Family, seed: int) -> int:
    """The scenario seed of ``(family, seed)``: a 32-bit draw of its own stream."""
    sequence = np.random.SeedSequence(seed, spawn_key=(family.family_id, _SIMULATION_SEED_STREAM))
    return int(sequence.generate_state(1, np.uint32)[0])


def _draw(family: Family, seed: int, attempt: int) -> dict:
    """One attempt at the scene of ``(family, seed)``, as the mapping a scenario file holds."""
    rng = _rngs(family, seed, attempt)
    layout = family.layout(rng[_LAYOUT])
    raster = _Raster(layout.rooms)
    runs = _wall_runs(raster, layout)
    walls = _walls(runs, rng[_MATERIALS])
    route = [tuple(_mm(p)) for p in layout.route]
    start = route[0]
    quadrant = _quadrant(route[0], route[1])
    segments = _segments(rng[_ROUTE], route, layout.arc_radius_max_m)
    sensors = _sensors(rng[_SENSORS])
    robot = {"start": [*start, (0.0, 90.0, 180.0, -90.0)[quadrant]], "radar_mount": sensors.pop("radar_mount")}
    robot["segments"] = segments
    _, pose = _path(robot)
    objects = _objects(rng[_OBJECTS], layout, runs, pose[:, :2], raster)
    movers = _people(rng[_PEOPLE], _straight_runs(start, quadrant, segments), raster)
    _check_path(pose[:, :2], walls, objects, raster)
    return {
        "name": f"{SOURCE_PREFIX}{family.name}:{seed}",
        "seed": _simulation_seed(family, seed),
        "floorplan": {"walls": walls},
        "objects": objects,
        "movers": movers,
        "robot": robot,
        **sensors,
        "radar": {},
    }


def generate(family: str, seed: int) -> Scenario:
    """The scene of ``(family, seed)``: a validated Scenario, the same on every machine.

    Raises:
        ScenarioError: an unknown family or a bad seed (one line naming it).
    """
    source = f"{SOURCE_PREFIX}{family}:{seed}"
    fam = _family(source, family)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ScenarioError(f"{source}: seed {seed!r} is not a non-negative integer")
    problem = ""
    for attempt in range(MAX_ATTEMPTS):
        try:
            return Scenario.from_dict(_draw(fam, int(seed), attempt), source=source)
        except _Rejected as exc:
            problem = str(exc)
    raise ScenarioError(f"{source}: no valid scene in {MAX_ATTEMPTS} attempts (last: {problem})")


def _family(source: str, name: str) -> Family:
    if name not in FAMILIES:
        raise ScenarioError(f"{source}: no such family {name!r} (families: {', '.join(FAMILIES)})")
    return FAMILIES[name]


def is_family_source(source: str | Path) -> bool:
    """True for ``family:...`` (whether or not the rest is valid)."""
    return str(source).startswith(SOURCE_PREFIX)


def parse_family_source(source: str | Path) -> tuple[str, int]:
    """``family:NAME:SEED`` -> (NAME, SEED). Raises ScenarioError naming the source."""
    text = str(source)
    parts = text.split(":")
    if len(parts) != 3 or parts[0] + ":" != SOURCE_PREFIX:
        raise ScenarioError(f"{text}: expected {SOURCE_PREFIX}NAME:SEED (e.g. {SOURCE_PREFIX}office:17)")
    _family(text, parts[1])
    if not parts[2].isascii() or not parts[2].isdigit():
        raise ScenarioError(f"{text}: seed {parts[2]!r} is not a non-negative integer")
    return parts[1], int(parts[2])


def family_scenario(source: str | Path) -> Scenario:
    """The Scenario of a ``family:NAME:SEED`` source."""
    return generate(*parse_family_source(source))


def open_family(path: str | Path, **options: Any):
    """Open ``family:NAME:SEED`` as a lazily simulated log (the options of ``open_scenario``)."""
    from radarslam.datasets.simulator import open_scenario

    return open_scenario(str(path), **options)


register_reader(
    Reader(
        "family",
        claims=is_family_source,
        open=open_family,
        description="family:NAME:SEED, a generated scene simulated lazily",
        virtual=True,
    )
)

__all__ = [
    "FAMILIES",
    "Family",
    "ROBOT_RADIUS_M",
    "TRAIN_SEED_LIMIT",
    "family_scenario",
    "generate",
    "is_family_source",
    "open_family",
    "parse_family_source",
]
