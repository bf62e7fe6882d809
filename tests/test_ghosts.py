"""Ghost removal on a scene built to make a known ghost (tests/data/ghost_wall.yaml): a metal cart
0.8 m in front of a concrete wall mirrors across it 0.5-1.1 m behind it. The judge is the
scene's geometry (nothing real lies behind the wall) and the simulator's labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from radarslam.backend import SlamPipeline
from radarslam.backend.config import load_config
from radarslam.datasets import open_log
from radarslam.eval import map_labels as ml
from radarslam.types import LABEL_GHOST, LABEL_STATIC

SCENE = Path(__file__).parent / "data" / "ghost_wall.yaml"
WALL_Y_M = 1.5
#: the cart's mirror image lies 0.5-1.1 m behind the wall; the wall's band of hits within 0.15 m
BEHIND_Y_M, WALL_BAND_M = WALL_Y_M + 0.3, 0.15


def _run(ghosts: dict):
    cfg = load_config(overrides={"frontend": {"source": "oracle"}, "kiss_icp_peer": False, "ghosts": ghosts})
    log = open_log(SCENE, with_cubes=False)
    res = SlamPipeline(cfg).run(log, progress=False)
    mp = res.map
    xy = np.vstack([mp.xy, mp.removed_xy])
    code = np.concatenate([np.zeros(len(mp.xy), int), mp.removed_by])
    return log, res, xy, code


@pytest.fixture(scope="module")
def default_run():
    return _run({})


def _shares(xy, code):
    behind = xy[:, 1] > BEHIND_Y_M
    wall = np.abs(xy[:, 1] - WALL_Y_M) < WALL_BAND_M
    return behind.sum(), float(np.mean(code[behind] > 0)), float(np.mean(code[wall] == 0))


def test_the_scene_makes_ghosts_behind_the_wall_and_the_labels_say_so(default_run):
    log, res, xy, code = default_run
    mp = res.map
    kf = np.concatenate([mp.keyframe, mp.removed_keyframe])
    mode = np.concatenate([mp.mode, mp.removed_mode])
    kf_t = np.array([k.t for k in res.keyframes])
    labels = ml.match_map_points(xy, mode, kf, res.keyframe_poses, kf_t, log)[0]
    behind = xy[:, 1] > BEHIND_Y_M
    wall = np.abs(xy[:, 1] - WALL_Y_M) < WALL_BAND_M
    assert behind.sum() >= 10
    # the match cell is a beam width wide in azimuth: a few take the wall behind the ray
    assert np.mean(labels[behind] == LABEL_GHOST) > 0.8
    assert np.mean(labels[wall] == LABEL_STATIC) > 0.9
    scores = ml.removal_scores(labels, code)
    assert scores["labels"]["ghost"]["points"] >= behind.sum() * 0.9


def test_defaults_keep_the_wall(default_run):
    _, _, xy, code = default_run
    _, _, wall_kept = _shares(xy, code)
    assert wall_kept >= 0.95


def test_defaults_remove_the_ghost(default_run):
    """The wall is fitted as a line, the ghost lies beyond it on its rays, and the cart it mirrors
    is in front of the wall: the whole ghost goes, the wall stays (test above)."""
    _, _, xy, code = default_run
    n, removed, _ = _shares(xy, code)
    assert n >= 10 and removed >= 0.9


def test_without_the_cart_nothing_behind_the_wall_is_a_ghost(default_run):
    """The mirror test: with the cart's points taken out of the map, no point behind the wall
    has a reflector in front of it, so the behind-wall test removes nothing."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import behind_walls, fit_walls
    from radarslam.geometry import compose

    log, res, xy, code = default_run
    mp = res.map
    kf = np.concatenate([mp.keyframe, mp.removed_keyframe])
    sensors = np.array([compose(p, np.asarray(log.radar_mount, float))[:2] for p in res.keyframe_poses])
    cfg = GhostConfig()
    behind = xy[:, 1] > BEHIND_Y_M
    no_cart = np.abs(xy[:, 1] - 0.7) > 0.6  # the cart spans y 0.45-0.95
    walls = fit_walls(xy[no_cart], cfg, sensors)
    with_cart = behind_walls(xy[behind], sensors[kf[behind]], walls, xy, cfg)
    without = behind_walls(xy[behind], sensors[kf[behind]], walls, xy[no_cart], cfg)
    assert with_cart.mean() >= 0.9
    assert not without.any()


def test_a_local_surface_model_removes_the_whole_ghost():
    """With the cell-neighbourhood surface test and wall normals from a 0.3 m neighbourhood (the
    ghost's own points, 0.5 m behind the wall, do not blur the wall's line) every point behind the
    wall goes; the wall pays for it."""
    _, _, xy, code = _run(
        {"surface_test": True, "blocking_probability": 0.6, "surface_radius_m": 0.3, "line_eigen_ratio": 0.3}
    )
    n, removed, wall_kept = _shares(xy, code)
    assert n >= 10 and removed >= 0.9
    assert wall_kept >= 0.6


def test_batched_surface_normals_equal_one_covariance_per_cell():
    """The batched normals equal, up to sign and rounding, the principal axis of ``np.cov`` of
    each blocking cell's neighbours computed one cell at a time; NaN at the same cells."""
    from scipy.spatial import cKDTree

    from radarslam.backend.config import GhostConfig, OccupancyConfig
    from radarslam.backend.ghosts import surface_normals
    from radarslam.backend.occupancy import build_occupancy

    rng = np.random.default_rng(6)
    wall = np.column_stack([rng.uniform(0, 8, 3000), 3.0 + rng.normal(0, 0.02, 3000)])
    blob = rng.normal([4.0, 1.5], 0.15, (200, 2))  # a cart: no line
    xy = np.vstack([wall, blob])
    poses = np.array([[x, 0.0, np.pi / 2] for x in np.linspace(0.5, 7.5, 8)])
    kf = np.argmin(np.abs(xy[:, :1] - poses[None, :, 0]), axis=1)
    grid = build_occupancy(xy, np.full(len(xy), "laser"), kf, poses, (0.0, 0.0, 0.0), {}, OccupancyConfig())
    cfg = GhostConfig()
    ours = surface_normals(grid, xy, cfg)
    ref = np.full_like(ours, np.nan)
    h, w = grid.log_odds.shape
    cells = np.nonzero(grid.probability.ravel() > cfg.blocking_probability)[0]
    centre = np.column_stack([(cells % w + 0.5), (cells // w + 0.5)]) * grid.resolution_m + grid.origin_xy_m
    for c, nb in zip(cells, cKDTree(xy).query_ball_point(centre, cfg.surface_radius_m)):
        if len(nb) >= 3:
            evals, evecs = np.linalg.eigh(np.cov(xy[nb].T))
            if evals[0] <= cfg.line_eigen_ratio * evals[1]:
                ref[c] = evecs[:, 0]
    assert np.array_equal(np.isnan(ours[:, 0]), np.isnan(ref[:, 0]))
    ok = ~np.isnan(ref[:, 0])
    assert ok.sum() > 20 and (np.isnan(ref[cells, 0])).sum() > 0
    assert np.allclose(np.abs(np.sum(ours[ok] * ref[ok], axis=1)), 1.0, atol=1e-12)


def _line(a, b, n, rng, jitter_m=0.03):
    s = rng.uniform(0.0, 1.0, n)
    return np.asarray(a) + s[:, None] * (np.asarray(b) - np.asarray(a)) + rng.normal(0.0, jitter_m, (n, 2))


def _corridor_with_desks(rng):
    """A corridor's walls y = -1.5 and y = +1.5 (x 0-20), a row of desks 0.5 m in front of the
    left wall (y = 1.0, x 5-9) through whose gaps the wall is seen, and a sensor per point on
    the centre line 2-6 m before it (along x)."""
    right = _line((0, -1.5), (20, -1.5), 1500, rng)
    left = _line((0, 1.5), (20, 1.5), 1500, rng)
    desks = _line((5, 1.0), (9, 1.0), 600, rng)
    xy = np.vstack([right, left, desks])
    sensor = np.column_stack([np.clip(xy[:, 0] - rng.uniform(2, 6, len(xy)), 0, None), np.zeros(len(xy))])
    return xy, sensor


def test_a_row_of_desks_is_no_blocking_wall_the_corridor_walls_are():
    """The desks fit as a line with a dense 4 m run, but the wall behind them is seen through
    it, as many points as on the line: no wall. The corridor walls hide nothing."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import blocking_walls

    rng = np.random.default_rng(0)
    xy, sensor = _corridor_with_desks(rng)
    desks = np.array([[5.0, 1.0, 9.0, 1.0]])
    walls = np.array([[0.0, -1.5, 20.0, -1.5], [0.0, 1.5, 20.0, 1.5]])
    kept = blocking_walls(np.vstack([walls, desks]), xy, sensor, xy, GhostConfig())
    assert kept.tolist() == walls.tolist()


def test_a_box_against_the_end_wall_is_the_reflector_of_its_image_behind_a_side_wall():
    """A box in the corner against the end wall x = 20 (its points within the end wall's band)
    mirrors across the side wall y = -1.5: its image 1 m behind the side wall is removed,
    while the end wall's own band of hits mirrors onto nothing across it."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import behind_walls

    rng = np.random.default_rng(1)
    walls = np.array([[0.0, -1.5, 20.0, -1.5], [0.0, 1.5, 20.0, 1.5], [20.0, -1.5, 20.0, 1.5]])
    box = np.array([19.85, -0.5]) + rng.normal(0, 0.05, (40, 2))
    image = box * np.array([1.0, -1.0]) + np.array([0.0, -3.0])  # mirrored across y = -1.5
    behind_end = np.column_stack([rng.uniform(20.5, 21.0, 20), rng.uniform(-1.0, 1.0, 20)])  # no reflector
    wall_pts = np.vstack([_line(w[:2], w[2:], 800, rng) for w in walls])
    xy = np.vstack([wall_pts, box, image, behind_end])
    sensor = np.tile([12.0, 0.0], (len(xy), 1))
    out = behind_walls(xy, sensor, walls, xy, GhostConfig())
    n0 = len(wall_pts) + len(box)
    assert out[n0 : n0 + len(image)].mean() > 0.9
    assert not out[n0 + len(image) :].any()
    assert not out[:n0].any()


def test_a_desk_line_does_not_cut_the_far_end_wall_out_of_the_pool():
    """The band of a line fitted to a row of desks leaves the pool along its run only: the end
    wall its infinite line crosses 10 m on, seen sparsely, is still fitted."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import fit_walls

    rng = np.random.default_rng(2)
    desks = _line((5, 1.0), (9, 0.75), 700, rng)  # tilted: the line reaches x = 25 at y = 0
    end = _line((25, -1.5), (25, 1.5), 160, rng)
    walls = fit_walls(np.vstack([desks, end]), GhostConfig())
    vertical = [w for w in walls if abs(w[2] - w[0]) < 0.3 and abs(w[0] - 25) < 0.2]
    assert vertical and abs(vertical[0][3] - vertical[0][1]) > 2.5


def test_an_end_wall_crossed_by_a_desk_row_and_its_images_is_fitted_whole():
    """A row of desks 0.6 m before the left wall runs up to the end wall x = 25, and its mirror
    images across the end wall continue it to x = 26.6: one line, denser than the end wall, whose
    band and the left wall's cut the end wall's points between y = 0.55 and 2.0. What is left of
    the end wall below is 1.75 m, under a wall's 2 m; the end wall's points in the bands lie on a
    local line across them, so the wall is found whole."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import fit_walls

    rng = np.random.default_rng(3)
    sides = [_line((0, y), (25, y), 3000, rng) for y in (-1.6, 1.6)]
    desks = _line((19.7, 0.95), (26.6, 0.95), 1400, rng)
    end = _line((25, -1.6), (25, 1.6), 600, rng)
    walls = fit_walls(np.vstack([*sides, desks, end]), GhostConfig())
    vertical = [w for w in walls if abs(w[2] - w[0]) < 0.3 and abs(w[0] - 25) < 0.2]
    assert vertical and max(abs(w[3] - w[1]) for w in vertical) > 2.8


def test_a_box_face_and_its_image_across_the_side_wall_are_no_wall():
    """A box's face across the corridor (x = 18, y 0.3-1.2) and its mirror image across the side
    wall y = 1.5 (y 1.8-2.7) lie on one line through the wall. The wall's band leaves the points
    of that line in it, so the second pass finds the line whole, 1.2 m of it behind the wall from
    the path: no wall (a wall does not run through a wall)."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import fit_walls

    rng = np.random.default_rng(4)
    sides = [_line((0, y), (25, y), 3000, rng) for y in (-1.5, 1.5)]
    face = _line((18, 0.3), (18, 1.2), 150, rng, jitter_m=0.02)
    image = _line((18, 1.8), (18, 2.7), 150, rng, jitter_m=0.02)
    path = np.column_stack([np.linspace(0, 15, 16), np.zeros(16)])
    walls = fit_walls(np.vstack([*sides, face, image]), GhostConfig(), path)
    assert not [w for w in walls if abs(w[0] - 18) < 0.3 and abs(w[2] - 18) < 0.3]
    assert len([w for w in walls if abs(w[1] - w[3]) < 0.1]) == 2  # the side walls


def _image_scene(rng):
    """A side wall y = -1.5 (x 0-30, hidden by a diagonal reflector over x 15-18.5), the
    reflector (15, 0.2) -> (16.6, -1.15), 40 deg to the wall, and its mirror image across the
    wall, a line of its own behind it; the sensors on y = 1 a few metres before each point."""
    wall = _line((0, -1.5), (30, -1.5), 3000, rng)
    wall = wall[(wall[:, 0] < 15) | (wall[:, 0] > 18.5)]
    reflector = _line((15, 0.2), (16.6, -1.15), 250, rng)
    image = _line((15, -3.2), (16.6, -1.85), 250, rng)
    xy = np.vstack([wall, reflector, image])
    sensor_x = np.clip(np.round(xy[:, 0] - 4.0), 5, 14)
    return xy, sensor_x, len(wall), len(reflector)


def test_a_reflector_image_fitted_as_a_line_spares_nothing():
    """A reflector's image behind a wall is a line too, fitted as a wall: with every fitted wall
    sparing its points (mirror_wall_share 1) the image stays; its points are mirror images
    across the side wall, so by default it is no wall and goes, the wall and the reflector stay."""
    from radarslam.backend.config import GhostConfig, OccupancyConfig
    from radarslam.backend.ghosts import KEPT, GhostContext, ghost_removal
    from radarslam.backend.occupancy import beam_models
    from radarslam.radar import RadarConfig

    xy, sensor_x, n_wall, n_refl = _image_scene(np.random.default_rng(3))
    poses = np.column_stack([np.arange(5.0, 15.0), np.ones(10), np.zeros(10)])
    keyframe = (sensor_x - 5).astype(int)
    occ = OccupancyConfig()
    beams = beam_models(RadarConfig.default(), occ)
    mode = np.full(len(xy), "long")
    kept = {}
    for share in (1.0, 0.5):
        ctx = GhostContext((0.0, 0.0, 0.0), beams, occ, GhostConfig(mirror_wall_share=share))
        kept[share] = ghost_removal(xy, mode, keyframe, poses, ctx)[0] == KEPT
    image = slice(n_wall + n_refl, None)
    assert kept[1.0][image].mean() > 0.8
    assert kept[0.5][image].mean() < 0.2
    assert kept[0.5][: n_wall + n_refl].mean() > 0.95


def test_points_through_an_opaque_stretch_go_through_glass_and_a_doorway_stay():
    """A wall y = 1.5 (x 0-20) with a glass stretch (x 8-10: few hits, a room seen through it)
    and a doorway (x 14-15, no hits): points 0.3-0.8 m behind the concrete (the wall's own hits
    smeared in azimuth, no reflector) are behind it; the room seen through the glass and
    through the doorway is not."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import through_opaque

    rng = np.random.default_rng(4)
    concrete = _line((0, 1.5), (20, 1.5), 4000, rng)
    x = concrete[:, 0]
    concrete = concrete[((x < 8) | (x > 10)) & ((x < 14) | (x > 15))]
    glass = _line((8, 1.5), (10, 1.5), 40, rng)
    smear = np.column_stack([rng.uniform(1, 7, 60), rng.uniform(1.8, 2.3, 60)])
    room = np.column_stack([rng.uniform(8.2, 9.8, 300), rng.uniform(3.0, 5.0, 300)])
    door_room = np.column_stack([rng.uniform(14.2, 14.8, 100), rng.uniform(3.0, 4.0, 100)])
    xy = np.vstack([concrete, glass, smear, room, door_room])
    sensor = np.column_stack([xy[:, 0], np.zeros(len(xy))])  # seen square on from y = 0
    walls = np.array([[0.0, 1.5, 14.0, 1.5], [15.0, 1.5, 20.0, 1.5]])  # runs cut at the doorway
    out = through_opaque(xy, sensor, walls, np.zeros(len(xy), bool), GhostConfig())
    n0 = len(concrete) + len(glass)
    assert not out[:n0].any()
    assert out[n0 : n0 + len(smear)].all()
    assert not out[n0 + len(smear) :].any()


def _side_room_scene(rng):
    """A corridor wall y = 1.1 (x 0-20), a side room's wall x = 10.3 (y 1.4-3.9) seen past it, a
    chair's few hits in the corridor at (10.3, -0.5), where the room wall's mirror image across
    the corridor wall lands, and a box (5, 0.5) with its weaker image (5, 1.7) behind the wall;
    each point seen from 3 m before it on the corridor's centre line."""
    wall = _line((0, 1.1), (20, 1.1), 2000, rng)
    room = _line((10.3, 1.4), (10.3, 3.9), 300, rng)
    chair = np.array([10.3, -0.5]) + rng.normal(0, 0.05, (15, 2))
    box = np.array([5.0, 0.5]) + rng.normal(0, 0.05, (60, 2))
    image = np.array([5.0, 1.7]) + rng.normal(0, 0.05, (10, 2))
    xy = np.vstack([wall, room, chair, box, image])
    sensor = np.column_stack([xy[:, 0] - 3.0, np.zeros(len(xy))])
    parts = np.cumsum([0, len(wall), len(room), len(chair), len(box), len(image)])
    return xy, sensor, {n: slice(a, b) for n, a, b in zip(("wall", "room", "chair", "box", "image"), parts, parts[1:])}


def test_a_side_room_wall_denser_than_the_clutter_at_its_mirror_image_is_no_ghost():
    """The side room's wall behind the corridor wall has the chair's hits at its mirror image:
    counted as a mirror image without the density test; it is far denser than the chair, which
    an image of the chair cannot be (one bounce more), so it stays. The box's sparse image goes
    with and without the test."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import behind_walls

    xy, sensor, part = _side_room_scene(np.random.default_rng(5))
    walls = np.array([[0.0, 1.1, 20.0, 1.1]])
    without = behind_walls(xy, sensor, walls, xy, GhostConfig(mirror_density_ratio=0.0))
    with_test = behind_walls(xy, sensor, walls, xy, GhostConfig(mirror_density_ratio=1.0))
    assert without[part["room"]].sum() >= 20  # the chair's mirror band of the room wall
    assert not with_test[part["room"]].any()
    assert without[part["image"]].all() and with_test[part["image"]].all()
    for name in ("wall", "chair", "box"):
        assert not without[part[name]].any() and not with_test[part[name]].any()


def test_a_side_room_wall_whose_image_lands_in_the_far_walls_smeared_band_is_no_ghost():
    """A corridor (walls y = -1.5 and y = 1.5, x 0-20) whose far wall's hits smear up to 0.3 m
    into the corridor (azimuth smear: some 15 % of a wall's hits lie beyond 0.15 m of its line
    on the family scenes), a side room's back wall y = 4.3 (x 8-10) seen through glass in the
    near wall, and a box (5, 0.5) with its image (5, 2.5) behind the near wall. The room wall's
    mirror image across the near wall, y = -1.3, lies in the far wall's band: with that band
    0.15 m wide the far wall's smear is its "reflector" and the room wall goes; at the default
    it stays. The box's image goes either way."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import behind_walls

    rng = np.random.default_rng(6)
    near = _line((0, 1.5), (20, 1.5), 2000, rng)
    far = _line((0, -1.5), (20, -1.5), 2000, rng, jitter_m=0.0)
    far[:, 1] += np.abs(rng.normal(0.0, 0.1, len(far)))  # smeared towards the sensor: 13 % beyond 0.15 m
    room = _line((8.0, 4.3), (10.0, 4.3), 200, rng)
    box = np.array([5.0, 0.5]) + rng.normal(0, 0.05, (60, 2))
    image = np.array([5.0, 2.5]) + rng.normal(0, 0.05, (20, 2))
    xy = np.vstack([near, far, room, box, image])
    sensor = np.column_stack([xy[:, 0] - 2.0, np.zeros(len(xy))])
    walls = np.array([[0.0, 1.5, 20.0, 1.5], [0.0, -1.5, 20.0, -1.5]])
    n_room = slice(len(near) + len(far), len(near) + len(far) + len(room))
    narrow = behind_walls(xy, sensor, walls, xy, GhostConfig(reflector_band_m=0.15))
    default = behind_walls(xy, sensor, walls, xy, GhostConfig())
    assert narrow[n_room].mean() > 0.5
    assert default[n_room].mean() < 0.05
    assert narrow[-len(image) :].all() and default[-len(image) :].all()
    assert not default[: len(near) + len(far)].any() and not default[-len(image) - len(box) : -len(image)].any()


def test_a_doorway_the_rays_went_through_is_not_closed_by_the_walls_extension():
    """The corridor wall y = 1.5 ends at a doorway x 8-9.5; its 1 m extension in the behind test
    (``wall_extend_m``) would hide the side room's wall seen through the doorway, 3.5 m beyond
    the line (``deep_behind_m`` 3 m). With ``wall_extend_free_probability`` set, a ray that
    crosses the extension where the grid is free (the keyframes saw through the doorway) is not
    hidden, and one that crosses it where nothing was observed still is."""
    from radarslam.backend.config import GhostConfig
    from radarslam.backend.ghosts import mirrored_or_deep
    from radarslam.backend.occupancy import OccupancyGrid

    walls = np.array([[9.5, 1.5, 20.0, 1.5], [0.0, -1.5, 20.0, -1.5]])
    room = np.array([[9.2, 5.0], [9.1, 5.1]])  # through the doorway, just past the wall's end
    sensor = np.array([[9.0, 0.0], [9.0, 0.0]])
    res = 0.1
    log_odds = np.zeros((100, 250), np.float32)  # x 0..25, y -2..8: unknown
    col, row = slice(int(8.0 / res), int(9.5 / res)), slice(int((1.3 + 2) / res), int((1.7 + 2) / res))
    grid = OccupancyGrid(log_odds, (0.0, -2.0), res, 0.65, 0.25)
    off = GhostConfig()
    on = GhostConfig(wall_extend_free_probability=0.2)
    assert mirrored_or_deep(room, sensor, walls, room, off, grid)[1].all()  # the rule off: hidden
    assert mirrored_or_deep(room, sensor, walls, room, on, grid)[1].all()  # doorway unobserved
    grid.log_odds[row, col] = -3.0  # the keyframes' rays went through the doorway
    assert mirrored_or_deep(room, sensor, walls, room, off, grid)[1].all()
    assert not mirrored_or_deep(room, sensor, walls, room, on, grid)[1].any()
    # a ray through the wall itself (not its extension) is hidden whatever the grid says
    through = np.array([[12.0, 5.0]])
    assert mirrored_or_deep(through, np.array([[12.0, 0.0]]), walls, through, on, grid)[1].all()
