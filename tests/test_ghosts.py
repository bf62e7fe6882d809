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
    labels = ml.label_map_points(xy, mode, kf, res.keyframe_poses, kf_t, log)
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
