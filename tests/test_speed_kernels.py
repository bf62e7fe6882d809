"""The dense-log kernels (issue 18) against their definitions: the Scan-Context distance, the
independent-cell count, the quickly built k-d tree, and a laser run's imports without the DSP
chain."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from radarslam.backend.config import load_config
from radarslam.backend.loop_closure import descriptor_distance
from radarslam.backend.registration import build_tree, effective_count


def _distance_by_definition(A: np.ndarray, B: np.ndarray) -> tuple[float, int]:
    """Mean (1 - cosine) over the columns non-empty in both, B rolled by each shift; the best."""
    best = (np.inf, 0)
    for shift in range(A.shape[1]):
        Bs = np.roll(B, shift, axis=1)
        terms = [
            1.0 - A[:, j] @ Bs[:, j] / (np.linalg.norm(A[:, j]) * np.linalg.norm(Bs[:, j]))
            for j in range(A.shape[1])
            if A[:, j].any() and Bs[:, j].any()
        ]
        if len(terms) >= 3 and np.mean(terms) < best[0]:
            best = (float(np.mean(terms)), shift)
    return (1.0, 0) if not best[0] < 1.0 else best


def test_descriptor_distance_is_the_scan_context_definition():
    cfg = load_config().loop_closure
    rng = np.random.default_rng(7)
    for trial in range(20):
        A = (rng.random((cfg.descriptor_rings, cfg.descriptor_sectors)) < rng.uniform(0.05, 0.4)).astype(float)
        shift = int(rng.integers(cfg.descriptor_sectors))
        B = np.roll(A, -shift, axis=1)  # B rolled by `shift` is A
        B = np.where(rng.random(B.shape) < 0.05, 1.0 - B, B)
        d, s = descriptor_distance(A, B)
        d_ref, s_ref = _distance_by_definition(A, B)
        assert s == s_ref
        assert d == pytest.approx(d_ref, rel=1e-12, abs=1e-15)
        assert s == shift, (trial, s, shift)  # the 5 % flipped cells do not hide the true shift


def test_effective_count_is_the_number_of_distinct_cells():
    rng = np.random.default_rng(8)
    for _ in range(50):
        n = int(rng.integers(1, 400))
        xy = rng.normal(0.0, rng.uniform(0.1, 30.0), (n, 2)) + rng.uniform(-500.0, 500.0, 2)
        cell = float(rng.uniform(0.05, 2.0))
        cells = {(int(np.floor(x / cell)), int(np.floor(y / cell))) for x, y in xy}
        assert effective_count(xy, cell) == len(cells)
    assert effective_count(np.zeros((0, 2)), 0.5) == 0


def test_quick_tree_finds_the_same_neighbours():
    rng = np.random.default_rng(9)
    xy = rng.uniform(-10.0, 10.0, (3000, 2))
    xy[:1500, 1] = np.round(xy[:1500, 1])  # walls: many points on a few lines
    q = xy[rng.integers(0, len(xy), 500)] + rng.normal(0.0, 0.2, (500, 2))
    d0, i0 = cKDTree(xy).query(q, k=10, distance_upper_bound=0.5)
    d1, i1 = build_tree(xy).query(q, k=10, distance_upper_bound=0.5)
    np.testing.assert_array_equal(d0, d1)
    np.testing.assert_array_equal(i0, i1)


def test_a_run_imports_the_dsp_chain_only_when_it_needs_it():
    code = (
        "import sys, radarslam.backend.runner, radarslam.backend.pipeline\n"
        "assert 'scipy.signal' not in sys.modules and 'radarslam.frontend.pipeline' not in sys.modules\n"
        "from radarslam.frontend import DualModeFrontend, Scan\n"
        "import radarslam.frontend.pipeline as p\n"
        "assert p.DualModeFrontend is DualModeFrontend and p.Scan is Scan\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
