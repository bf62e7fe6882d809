"""The occupancy grid against the geometry of a known scene, read back the way nav2's map_server
reads map.pgm + map.yaml (a PGM reader and the yaml keys here, independent of radarslam's own)."""

from __future__ import annotations

import math

import numpy as np
import yaml

from radarslam.backend.config import OccupancyConfig
from radarslam.backend.occupancy import beam_models, build_occupancy, map_yaml, to_pgm
from radarslam.radar import RadarConfig

MOUNT = (0.15, 0.0, 0.0)
WALL_X_M = 5.0


def _wall_points(poses: np.ndarray, mode: str, fov_deg: float, wall_x_m: float = WALL_X_M):
    """Points of a wall x = wall_x_m (y in [-4, 4]) inside each pose's sensor field of view."""
    xy, kf = [], []
    ys = np.arange(-4.0, 4.0, 0.03)
    for k, p in enumerate(poses):
        sx, sy = p[0] + MOUNT[0] * math.cos(p[2]), p[1] + MOUNT[0] * math.sin(p[2])
        bearing = np.degrees(np.arctan2(ys - sy, wall_x_m - sx)) - math.degrees(p[2])
        vis = np.abs(bearing) <= fov_deg
        xy.append(np.column_stack([np.full(vis.sum(), wall_x_m), ys[vis]]))
        kf.append(np.full(vis.sum(), k))
    xy_a = np.vstack(xy)
    return xy_a, np.full(len(xy_a), mode), np.concatenate(kf)


def _load_like_map_server(tmp_path, grid):
    """Write the pair, then read it as nav2 map_io does: occ = (255 - v) / 255 with negate 0,
    occupied above occupied_thresh, free below free_thresh; image row 0 is the top (max y)."""
    (tmp_path / "map.pgm").write_bytes(to_pgm(grid))
    (tmp_path / "map.yaml").write_text(map_yaml(grid, "map.pgm"))
    meta = yaml.safe_load((tmp_path / "map.yaml").read_text())
    raw = (tmp_path / meta["image"]).read_bytes()
    magic, w, h, maxval, pixels = raw.split(maxsplit=4)
    assert magic == b"P5" and maxval == b"255"
    img = np.frombuffer(pixels, dtype=np.uint8).reshape(int(h), int(w))
    occ = (255 - img.astype(float)) / 255.0
    state = np.where(occ > meta["occupied_thresh"], "occ", np.where(occ < meta["free_thresh"], "free", "unknown"))
    res, (x0, y0, yaw) = meta["resolution"], meta["origin"]
    assert meta["mode"] == "trinary" and meta["negate"] == 0 and yaw == 0.0

    def at(x_m: float, y_m: float) -> str:
        col = int(math.floor((x_m - x0) / res))
        row_from_bottom = int(math.floor((y_m - y0) / res))
        return str(state[int(h) - 1 - row_from_bottom, col])

    return meta, img, state, at


def test_wall_occupied_in_place_free_before_it_unknown_behind_and_outside_fov(tmp_path):
    cfg = OccupancyConfig()
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, 0.02], [1.0, -0.1, -0.02]])
    xy, mode, kf = _wall_points(poses, "long", 20.0)
    grid = build_occupancy(xy, mode, kf, poses, MOUNT, beam_models(RadarConfig.default(), cfg), cfg)
    meta, img, state, at = _load_like_map_server(tmp_path, grid)
    # the yaml and the image agree in size, and the three values map_saver writes decode apart
    assert img.shape == grid.log_odds.shape and meta["resolution"] == cfg.resolution_m
    assert set(np.unique(img).tolist()) == {0, 205, 254}
    # the wall, where the far keyframe's narrower view still sees it
    for y in np.arange(-1.2, 1.2, 0.1):
        assert at(WALL_X_M + 0.01, y) == "occ", y
    # between the robot and the wall, on the line of sight: free
    for x in (1.5, 2.5, 3.5, 4.5, 4.85):
        assert at(x, 0.02) == "free", x
    # behind the wall (never seen) and outside the +-20 deg field of view: unknown
    assert at(6.0, 0.0) == "unknown" and at(WALL_X_M + 0.3, 0.5) == "unknown"
    assert at(2.0, 2.5) == "unknown" and at(3.0, -2.5) == "unknown"
    assert at(-0.5, 0.0) == "unknown"  # behind the robot
    # the map server's view of every cell is the grid's own (rows flipped, origin at lower left)
    codes = {"occ": 100, "free": 0, "unknown": -1}
    assert np.array_equal(np.vectorize(codes.get)(state)[::-1], grid.classes())


def test_clamping_bounds_log_odds_and_lets_a_moved_wall_clear(tmp_path):
    """Fifty views of a wall at x = 5 then ten of one at x = 8 (a door opened): clamped, the old
    wall's cells are free again; their log-odds never leave the clamps."""
    cfg = OccupancyConfig()
    beams = beam_models(RadarConfig.default(), cfg)
    poses = np.tile([0.0, 0.0, 0.0], (60, 1))
    xy1, m1, k1 = _wall_points(poses[:50], "long", 20.0)
    xy2, m2, k2 = _wall_points(poses[50:], "long", 20.0, wall_x_m=8.0)
    xy, mode, kf = np.vstack([xy1, xy2]), np.concatenate([m1, m2]), np.concatenate([k1, k2 + 50])
    grid = build_occupancy(xy, mode, kf, poses, MOUNT, beams, cfg)
    lo, hi = math.log(cfg.p_clamp_min / (1 - cfg.p_clamp_min)), math.log(cfg.p_clamp_max / (1 - cfg.p_clamp_max))
    assert grid.log_odds.min() >= lo - 1e-6 and grid.log_odds.max() <= hi + 1e-6
    _, _, _, at = _load_like_map_server(tmp_path, grid)
    assert at(5.01, 0.0) == "free" and at(8.01, 0.0) == "occ"
    # the same first fifty views alone: the wall at x = 5 is there, at the upper clamp
    alone = build_occupancy(xy1, m1, k1, poses[:50], MOUNT, beams, cfg)
    x0, y0 = alone.origin_xy_m
    cell = alone.log_odds[int((0.0 - y0) / alone.resolution_m), int((5.01 - x0) / alone.resolution_m)]
    assert cell == np.float32(hi)


def test_laser_points_narrow_beam_and_their_own_field_of_view(tmp_path):
    """A point source with no radar config (a laser log): a narrow beam, the field of view
    spanned by the scan itself."""
    cfg = OccupancyConfig()
    poses = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])  # one view is not enough to call a cell free
    xy, mode, kf = _wall_points(poses, "laser", 30.0)
    grid = build_occupancy(xy, mode, kf, poses, MOUNT, beam_models(None, cfg), cfg)
    _, _, _, at = _load_like_map_server(tmp_path, grid)
    assert at(WALL_X_M + 0.01, 1.0) == "occ" and at(3.0, 1.0) == "free"
    assert at(3.0, 2.5) == "unknown"  # 40 deg off boresight: outside the scan's +-30 deg
    assert at(WALL_X_M + 0.2, 0.0) == "unknown"


def test_linear_time_cell_sets_give_the_grid_of_sorted_sets(monkeypatch):
    """The stamp-array dedup and difference of cells give bit for bit the grid that numpy's
    sorting ``unique`` / ``setdiff1d`` give, on random scans from random poses (overlapping rays,
    clamping, points outside the field of view)."""
    from radarslam.backend import occupancy as occ

    rng = np.random.default_rng(4)
    poses = np.column_stack([rng.uniform(-3, 3, 40), rng.uniform(-3, 3, 40), rng.uniform(-np.pi, np.pi, 40)])
    kf = np.repeat(np.arange(40), 150)
    xy = poses[kf, :2] + rng.normal(0.0, 3.0, (len(kf), 2))
    mode = np.where(rng.random(len(kf)) < 0.5, "long", "short")
    cfg = OccupancyConfig(resolution_m=0.1)
    beams = beam_models(RadarConfig.default(), cfg)
    fast = build_occupancy(xy, mode, kf, poses, MOUNT, beams, cfg)
    monkeypatch.setattr(occ._Frame, "distinct", lambda self, flat: np.unique(flat))
    monkeypatch.setattr(occ._Frame, "without", lambda self, c, o: np.setdiff1d(c, o, assume_unique=True))
    sorted_sets = build_occupancy(xy, mode, kf, poses, MOUNT, beams, cfg)
    assert np.array_equal(fast.log_odds, sorted_sets.log_odds)
    assert (fast.log_odds != 0).mean() > 0.1
