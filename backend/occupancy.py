"""The occupancy grid: log-odds per cell from every keyframe's map points seen from its optimised
pose, with free space and unknown space, and its ROS map_server export (``map.pgm`` + ``map.yaml``).

Inverse sensor model, per keyframe and sensor mode (radar long / short, laser, ...):

- a hit covers the mode's resolution cell around the detection: +-half the range resolution
  along the ray and +-half the (scaled) beam width across it;
- free space runs along each detection's ray up to its hit footprint, and across the whole
  field of view up to the mode's first return in that keyframe (a radar sees everything in its
  beam nearer than its nearest echo);
- cells no ray crossed stay at log-odds 0: unknown.

Within a keyframe a cell is updated once (hit wins over free); log-odds are clamped after every
keyframe, as OctoMap does, so that the map stays able to change. The points are the map's
(consistency-filtered) points, all cast from the keyframe's sensor pose; a keyframe's points were
gathered over at most ``keyframes.distance_m`` of travel, which the rays ignore.

Cells are indexed (row, col) with row 0 at the lowest y, the world position of cell (0, 0)'s
lower-left corner is ``origin_xy_m``; the PGM flips rows (its first row is the top, the highest
y), as nav2's map_io reads it. No file I/O here: :mod:`radarslam.backend.runner` writes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from radarslam.backend.config import OccupancyConfig
from radarslam.geometry import compose, wrap_angle

#: -3 dB width of a uniformly weighted aperture of length L, in units of wavelength / L
HALF_POWER_BEAMWIDTH_FACTOR = 0.886
#: PGM pixel values as nav2's map_saver writes them (trinary, negate 0): occupied, free, unknown
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
#: thresholds written into map.yaml: map_io computes occ = (255 - v) / 255 and calls a cell
#: occupied when occ > occupied_thresh, free when occ < free_thresh; 205 gives occ = 0.1961,
#: so free_thresh 0.196 keeps it unknown (nav2's default 0.25 would turn unknown into free)
YAML_OCCUPIED_THRESH, YAML_FREE_THRESH = 0.65, 0.196
#: class codes of :meth:`OccupancyGrid.classes` (those of nav_msgs/OccupancyGrid, ternary)
OCCUPIED, FREE, UNKNOWN = 100, 0, -1
#: samples per cell edge along rays and across footprints (2: no cell a ray crosses is skipped
#: by more than a corner)
_SAMPLES_PER_CELL = 2


@dataclass(frozen=True)
class BeamModel:
    """What one sensor mode's detection covers and where its field of view ends."""

    range_resolution_m: float
    beam_width_rad: float
    #: half the field of view; None: the keyframe's own azimuth span of that mode's points
    fov_half_rad: float | None


@dataclass
class OccupancyGrid:
    log_odds: np.ndarray  # (H, W) float32, row 0 at the lowest y
    origin_xy_m: tuple[float, float]  # world position of cell (0, 0)'s lower-left corner
    resolution_m: float
    occupied_probability: float
    free_probability: float

    @property
    def probability(self) -> np.ndarray:
        return 1.0 - 1.0 / (1.0 + np.exp(self.log_odds))

    def classes(self) -> np.ndarray:
        """(H, W) int8: OCCUPIED, FREE or UNKNOWN per cell."""
        p = self.probability
        out = np.full(p.shape, UNKNOWN, dtype=np.int8)
        out[p > self.occupied_probability] = OCCUPIED
        out[p < self.free_probability] = FREE
        return out

    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the grid, m (matplotlib's imshow extent)."""
        h, w = self.log_odds.shape
        x0, y0 = self.origin_xy_m
        return x0, x0 + w * self.resolution_m, y0, y0 + h * self.resolution_m


def radar_beam_width_rad(mode) -> float:
    """-3 dB beam width of a radar mode's (interpolated, uniform) virtual array on boresight:
    its aperture is the virtual array's span plus one half-wavelength element spacing."""
    d = np.asarray(mode.virtual_positions_m, float)
    aperture_m = float(d.max() - d.min()) + mode.wavelength_m / 2.0
    return HALF_POWER_BEAMWIDTH_FACTOR * mode.wavelength_m / aperture_m


def beam_models(radar_config, cfg: OccupancyConfig) -> dict[str, BeamModel]:
    """Beam model per point ``mode`` label: the radar's modes from its config (and "both", a
    detection fused from the two, with the sharper of each), every other label a narrow beam."""
    models: dict[str, BeamModel] = {}
    if radar_config is not None:
        for name, m in radar_config.modes.items():
            models[name] = BeamModel(
                m.range_resolution_m, cfg.hit_width_beams * radar_beam_width_rad(m), math.radians(m.fov_deg)
            )
        lo, sh = models["long"], models["short"]
        models["both"] = BeamModel(
            min(lo.range_resolution_m, sh.range_resolution_m),
            min(lo.beam_width_rad, sh.beam_width_rad),
            min(lo.fov_half_rad, sh.fov_half_rad),
        )
    return models


def _default_beam(cfg: OccupancyConfig) -> BeamModel:
    return BeamModel(cfg.laser_range_resolution_m, math.radians(cfg.laser_beam_width_deg), None)


def _wedge_samples(r0, r1, a0, a1, step_m: float):
    """Polar sample points filling each wedge [r0, r1] x [a0, a1] (arrays, one per wedge) at
    about ``step_m`` spacing, without a loop per wedge: (range, azimuth) arrays."""
    ok = r1 >= r0
    r0, r1, a0, a1 = r0[ok], r1[ok], a0[ok], a1[ok]
    n_r = np.floor((r1 - r0) / step_m).astype(np.int64) + 1
    n_a = np.ceil(np.maximum(r1, 0.0) * (a1 - a0) / step_m).astype(np.int64) + 1
    counts = n_r * n_a
    owner = np.repeat(np.arange(len(r0)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    na, nr = n_a[owner], n_r[owner]
    ia, ir = local % na, local // na
    r = r0[owner] + (r1 - r0)[owner] * ir / np.maximum(nr - 1, 1)
    a = a0[owner] + (a1 - a0)[owner] * ia / np.maximum(na - 1, 1)
    return r, a


def _ray_samples(r0, r1, a, step_m: float):
    """:func:`_wedge_samples` of zero-width wedges (rays, ``a0 == a1 == a``) without a trig call
    per sample: (range of each sample, the ray's azimuth, each sample's ray)."""
    ok = r1 >= r0
    r0, r1, a = r0[ok], r1[ok], a[ok]
    n_r = np.floor((r1 - r0) / step_m).astype(np.int64) + 1
    owner = np.repeat(np.arange(len(r0)), n_r)
    local = np.arange(int(n_r.sum())) - np.repeat(np.cumsum(n_r) - n_r, n_r)
    r = r0[owner] + (r1 - r0)[owner] * local / np.maximum(n_r[owner] - 1, 1)
    return r, a, owner


def _keyframe_wedges(r, az, mode, beams: dict[str, BeamModel], default: BeamModel, cell_m: float):
    """Hit footprints, detection rays and field-of-view sectors of one keyframe's points in its
    sensor frame: three (r0, r1, a0, a1) tuples of arrays."""
    dr = np.empty(len(r))
    bw = np.empty(len(r))
    sectors = []
    for name in np.unique(mode):
        sel = mode == name
        b = beams.get(str(name), default)
        dr[sel], bw[sel] = b.range_resolution_m, b.beam_width_rad
        r_first = float(r[sel].min()) - b.range_resolution_m / 2.0 - cell_m
        if b.fov_half_rad is None:
            lo, hi = float(az[sel].min()), float(az[sel].max())
        else:
            lo, hi = -b.fov_half_rad, b.fov_half_rad
        sectors.append((0.0, r_first, lo, hi))
    hits = (r - dr / 2.0, r + dr / 2.0, az - bw / 2.0, az + bw / 2.0)
    rays = (np.zeros(len(r)), r - dr / 2.0 - cell_m, az, az)
    sec = tuple(np.array(col, float) for col in zip(*sectors))
    return hits, rays, sec


class _Frame:
    """Cell indexing of the grid: world xy -> flat cell index (or -1 outside), and the distinct
    cells of a batch of samples in linear time (two scratch arrays of the grid's size instead of
    a sort per keyframe)."""

    def __init__(self, origin_xy_m: np.ndarray, resolution_m: float, shape: tuple[int, int]):
        self.origin, self.res, self.shape = origin_xy_m, resolution_m, shape
        self._stamp = np.zeros(shape[0] * shape[1], dtype=np.int64)
        self._mark = np.zeros(shape[0] * shape[1], dtype=bool)

    def cells(self, sensor_pose: np.ndarray, r: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Distinct flat indices (in no particular order) of the cells holding polar samples
        (r, a) of the sensor frame."""
        ang = sensor_pose[2] + a
        return self.distinct(self._flat(sensor_pose, r, np.cos(ang), np.sin(ang)))

    def ray_cells(self, sensor_pose: np.ndarray, r: np.ndarray, a_ray: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """:meth:`cells` of ray samples (:func:`_ray_samples`): one cosine and sine per ray (the
        same values a per-sample call computes, so the same cells)."""
        ang = sensor_pose[2] + a_ray
        return self._flat(sensor_pose, r, np.cos(ang)[owner], np.sin(ang)[owner])

    def _flat(self, sensor_pose: np.ndarray, r: np.ndarray, cos_a: np.ndarray, sin_a: np.ndarray) -> np.ndarray:
        """Flat indices of the samples inside the grid (repeats kept)."""
        col = np.floor((sensor_pose[0] + r * cos_a - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((sensor_pose[1] + r * sin_a - self.origin[1]) / self.res).astype(np.int64)
        h, w = self.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return row[inside] * w + col[inside]

    def distinct(self, flat: np.ndarray) -> np.ndarray:
        """Each cell of ``flat`` once: every sample writes its position into its cell's stamp,
        and exactly one sample per cell finds its own position there afterwards."""
        pos = np.arange(len(flat))
        self._stamp[flat] = pos
        return flat[self._stamp[flat] == pos]

    def without(self, cells: np.ndarray, other: np.ndarray) -> np.ndarray:
        """``cells`` not in ``other`` (both distinct flat indices)."""
        self._mark[other] = True
        out = cells[~self._mark[cells]]
        self._mark[other] = False
        return out


def _grid_layout(xy: np.ndarray, sensors: np.ndarray, cfg: OccupancyConfig, reach_m: float):
    """Origin, resolution and shape covering the points and sensors with margin; the resolution
    is coarsened when the extent would need more than ``max_cells`` (a diverged run)."""
    pts = np.vstack([xy, sensors[:, :2]])
    lo = pts.min(axis=0) - cfg.margin_m - reach_m
    hi = pts.max(axis=0) + cfg.margin_m + reach_m
    span = hi - lo
    res = max(cfg.resolution_m, float(np.sqrt(span[0] * span[1] / cfg.max_cells)))
    shape = (max(1, int(np.ceil(span[1] / res))), max(1, int(np.ceil(span[0] / res))))
    return lo, res, shape


def build_occupancy(
    xy_world: np.ndarray,
    mode: np.ndarray,
    keyframe: np.ndarray,
    keyframe_poses: np.ndarray,
    radar_mount: tuple[float, float, float],
    beams: dict[str, BeamModel],
    cfg: OccupancyConfig,
) -> OccupancyGrid:
    """The log-odds grid of map points (world frame, with the keyframe each came from) seen from
    their keyframes' optimised poses (T_world_robot, (K, 3)) through the radar mount."""
    xy_world = np.asarray(xy_world, float).reshape(-1, 2)
    keyframe = np.asarray(keyframe, int)
    mode = np.asarray(mode).astype(str)
    poses = np.asarray(keyframe_poses, float).reshape(-1, 3)
    mount = np.asarray(radar_mount, float)
    sensors = np.array([compose(p, mount) for p in poses]).reshape(-1, 3)
    default = _default_beam(cfg)
    reach_m = max([b.range_resolution_m for b in beams.values()] + [default.range_resolution_m])
    origin, res, shape = _grid_layout(xy_world, sensors, cfg, reach_m)
    frame = _Frame(origin, res, shape)
    log_odds = np.zeros(shape[0] * shape[1], dtype=np.float32)
    l_hit, l_miss = _logit(cfg.p_hit), _logit(cfg.p_miss)
    l_min, l_max = _logit(cfg.p_clamp_min), _logit(cfg.p_clamp_max)
    step = res / _SAMPLES_PER_CELL
    order = np.argsort(keyframe, kind="stable")  # each keyframe's points, in their order
    bounds = np.searchsorted(keyframe[order], np.arange(len(sensors) + 1))
    for k in range(len(sensors)):
        sel = order[bounds[k] : bounds[k + 1]]
        if len(sel) == 0:
            continue
        S = sensors[k]
        d = xy_world[sel] - S[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        az = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - S[2])
        hits, rays, sectors = _keyframe_wedges(r, az, mode[sel], beams, default, res)
        hit_cells = frame.cells(S, *_wedge_samples(*hits, step))
        ray_r0, ray_r1, ray_a, _ = rays
        ray_cells = frame.ray_cells(S, *_ray_samples(ray_r0, ray_r1, ray_a, step))
        sector_cells = frame.cells(S, *_wedge_samples(*sectors, step))
        free_cells = frame.without(frame.distinct(np.concatenate([ray_cells, sector_cells])), hit_cells)
        log_odds[free_cells] = np.maximum(log_odds[free_cells] + l_miss, l_min)
        log_odds[hit_cells] = np.minimum(log_odds[hit_cells] + l_hit, l_max)
    origin_xy_m = (float(origin[0]), float(origin[1]))
    return OccupancyGrid(log_odds.reshape(shape), origin_xy_m, res, cfg.occupied_probability, cfg.free_probability)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def to_pgm(grid: OccupancyGrid) -> bytes:
    """Binary P5 8-bit PGM of the grid's classes, first row the top (highest y)."""
    cls = grid.classes()[::-1]
    img = np.full(cls.shape, PGM_UNKNOWN, dtype=np.uint8)
    img[cls == OCCUPIED] = PGM_OCCUPIED
    img[cls == FREE] = PGM_FREE
    h, w = img.shape
    return f"P5\n{w} {h}\n255\n".encode("ascii") + img.tobytes()


def map_yaml(grid: OccupancyGrid, image_name: str = "map.pgm") -> str:
    """The map_server yaml next to :func:`to_pgm`'s image (origin: lower-left cell corner, yaw 0)."""
    x0, y0 = grid.origin_xy_m
    return (
        f"image: {image_name}\n"
        "mode: trinary\n"
        f"resolution: {grid.resolution_m!r}\n"
        f"origin: [{x0!r}, {y0!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {YAML_OCCUPIED_THRESH}\n"
        f"free_thresh: {YAML_FREE_THRESH}\n"
    )


#: colours of :func:`occupancy_rgb`: free, occupied, unknown
#: colour of unknown cells, and of the plot outside the grid (nothing was observed there either)
UNKNOWN_RGB = (190, 190, 200)
_RGB = {FREE: (255, 255, 255), OCCUPIED: (0, 0, 0), UNKNOWN: UNKNOWN_RGB}


def occupancy_rgb(classes: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 image of a class grid (free white, occupied black, unknown grey), row 0
    at the lowest y (``imshow(..., origin="lower")``)."""
    out = np.empty(classes.shape + (3,), dtype=np.uint8)
    for code, rgb in _RGB.items():
        out[classes == code] = rgb
    return out
