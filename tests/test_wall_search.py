"""The wall fit's search structures (backend/ghosts.py: the pool's k-d tree, the cell index and
its bounded argmax) against the brute force they replace: every point against every seed and
every line, as ``fit_walls`` computed them before. The same random draws must give the same
hypotheses and the same best line, ties included."""

from __future__ import annotations

import numpy as np

from radarslam.backend.config import GhostConfig
from radarslam.backend.ghosts import _best_line, _CellIndex, _line_hypotheses, _PoolTree

CFG = GhostConfig()


def _scene(rng: np.random.Generator) -> np.ndarray:
    """Three walls, a dense one and two sparse, a blob and uniform clutter (m)."""
    parts = []
    for (a, b), n in [(((0, 0), (20, 0)), 2000), (((0, 3), (0, -4)), 300), (((5, 6), (18, 2)), 400)]:
        s = rng.uniform(0, 1, n)
        parts.append(np.asarray(a) + s[:, None] * (np.subtract(b, a)) + rng.normal(0, 0.04, (n, 2)))
    parts += [rng.normal((10, 3), 0.3, (300, 2)), rng.uniform((-2, -5), (22, 8), (800, 2))]
    return np.vstack(parts)


def _hypotheses_brute(pool: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    seeds = rng.choice(len(pool), min(300, len(pool)), replace=False)
    pts, nrm = [], []
    for i in seeds:
        d = pool - pool[i]
        r = np.hypot(d[:, 0], d[:, 1])
        far = (r <= CFG.wall_pair_radius_m) & (r > CFG.wall_pair_radius_m / 2)
        if far.any():
            v = d[far][rng.integers(int(far.sum()))]
            pts.append(pool[i])
            nrm.append(np.array([-v[1], v[0]]) / np.hypot(*v))
    return np.asarray(pts), np.asarray(nrm)


def test_hypotheses_and_best_line_equal_the_brute_force_on_a_shrinking_pool():
    xy = _scene(np.random.default_rng(5))
    tree, cells = _PoolTree(xy), _CellIndex(xy, 0.25)
    keep = np.arange(len(xy))
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    drop = np.random.default_rng(2)
    for _ in range(4):  # the pool shrinks below half: the tree is rebuilt on the way
        tree.keep(keep)
        cells.keep(keep)
        p0, nrm = _line_hypotheses(keep, tree, rng_a, CFG)
        q0, qn = _hypotheses_brute(xy[keep], rng_b)
        np.testing.assert_array_equal(p0, q0)
        np.testing.assert_allclose(nrm, qn, rtol=0, atol=1e-12)
        counts = [(np.abs((xy[keep] - p) @ n) < CFG.wall_inlier_m).sum() for p, n in zip(p0, nrm)]
        assert _best_line(cells, p0, nrm, CFG.wall_inlier_m) == (int(np.argmax(counts)), int(max(counts)))
        keep = keep[drop.random(len(keep)) < 0.6]


def test_best_line_takes_the_first_of_equal_counts():
    """Two copies of the same line and a weaker one: the argmax's first index wins."""
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(0, 10, 500), rng.normal(0, 0.03, 500)])
    cells = _CellIndex(xy, 0.25)
    p0 = np.array([[0.0, 0.5], [0.0, 0.0], [5.0, 0.0]])
    nrm = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
    assert _best_line(cells, p0, nrm, CFG.wall_inlier_m) == (1, 500)
