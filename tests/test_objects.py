"""Objects from the point map: DBSCAN (backend/objects.py) against the textbook algorithm and
against known objects in a synthetic map of walls, objects and clutter."""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.backend.config import GhostConfig, MapConfig
from radarslam.backend.mapping import map_objects
from radarslam.backend.objects import NOISE, dbscan


def _box_outline(centre, size, n, rng, jitter=0.02):
    """Points on the outline of an axis-aligned box (what a radar sees of an object)."""
    w, h = size
    t = rng.uniform(0, 2 * (w + h), n)
    x = np.where(t < w, t, np.where(t < w + h, w, np.where(t < 2 * w + h, 2 * w + h - t, 0.0)))
    y = np.where(t < w, 0.0, np.where(t < w + h, t - w, np.where(t < 2 * w + h, h, 2 * (w + h) - t)))
    return np.column_stack([x, y]) - np.array([w, h]) / 2 + np.asarray(centre) + rng.normal(0, jitter, (n, 2))


def test_dbscan_separates_two_blobs_and_leaves_isolated_points_noise():
    rng = np.random.default_rng(0)
    a = rng.normal([0, 0], 0.05, (40, 2))
    b = rng.normal([3, 0], 0.05, (40, 2))
    lone = np.array([[10.0, 10.0], [-8.0, 4.0]])
    lab = dbscan(np.vstack([a, b, lone]), eps_m=0.3, min_points=5)
    assert len(set(lab[:40])) == 1 and len(set(lab[40:80])) == 1 and lab[0] != lab[40]
    assert (lab[80:] == NOISE).all()


def _textbook_dbscan(xy, eps, min_points):
    """Ester et al.'s DBSCAN by breadth-first expansion over a dense distance matrix."""
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    nb = [np.nonzero(row <= eps)[0] for row in d]
    core = np.array([len(n) >= min_points for n in nb])
    lab = np.full(len(xy), NOISE)
    c = 0
    for i in range(len(xy)):
        if lab[i] != NOISE or not core[i]:
            continue
        lab[i], queue = c, [i]
        while queue:
            k = queue.pop()
            if not core[k]:
                continue
            for m in nb[k]:
                if lab[m] == NOISE:
                    lab[m] = c
                    queue.append(m)
        c += 1
    return lab, core


def test_dbscan_agrees_with_the_textbook_algorithm_on_random_points():
    rng = np.random.default_rng(1)
    xy = np.vstack([rng.normal(c, 0.2, (60, 2)) for c in ([0, 0], [2, 1], [4, -1])] + [rng.uniform(-3, 7, (50, 2))])
    ours = dbscan(xy, 0.25, 6)
    ref, core = _textbook_dbscan(xy, 0.25, 6)
    # noise and the partition of the core points agree exactly (up to renumbering); a border
    # point within reach of two clusters may go to either
    assert ((ours == NOISE) == (ref == NOISE)).all()
    pairs = {(o, r) for o, r, c in zip(ours, ref, core) if c}
    assert len(pairs) == len({o for o, _ in pairs}) == len({r for _, r in pairs})


def test_a_known_object_in_a_corridor_map_is_found_at_its_centroid():
    """Two 20 m walls, a 0.6 x 0.4 m box 1 m from the south wall, sparse clutter: one object,
    the box, at its centre within 5 cm, with the keyframes that saw it."""
    rng = np.random.default_rng(2)
    walls = np.vstack(
        [
            np.column_stack([rng.uniform(0, 20, 1500), -1.5 + rng.normal(0, 0.03, 1500)]),
            np.column_stack([rng.uniform(0, 20, 1500), 1.5 + rng.normal(0, 0.03, 1500)]),
        ]
    )
    box = _box_outline((8.0, -0.3), (0.6, 0.4), 150, rng)
    clutter = rng.uniform([0, -1.4], [20, 1.4], (15, 2))
    xy = np.vstack([walls, box, clutter])
    keyframe = np.concatenate([rng.integers(0, 20, len(walls)), rng.integers(5, 9, len(box)), np.zeros(15, int)])
    poses = np.column_stack([np.linspace(0, 19, 20), np.zeros(20), np.zeros(20)])
    _, objs = map_objects(xy, keyframe, poses, MapConfig(), GhostConfig())
    assert len(objs) == 1
    (ob,) = objs
    assert np.hypot(ob.centroid_xy_m[0] - 8.0, ob.centroid_xy_m[1] + 0.3) < 0.05
    assert ob.extent_xy_m == pytest.approx((0.6, 0.4), abs=0.1)
    assert set(ob.keyframes) <= {5, 6, 7, 8} and len(ob.keyframes) >= 3
