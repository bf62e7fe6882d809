"""The front-end's hand-written small kernels against their numpy / LAPACK peers.

They replace general library calls on the per-frame hot path (np.isin, np.argpartition,
np.linalg.lstsq / solve on 2 x 2 systems) with cheaper special cases; each must give the
peer's answer, including its edge cases.
"""

import numpy as np
import pytest

from radarslam.frontend.angle import _fit_pair, _steer_rows
from radarslam.frontend.ego_velocity import _lstsq, _smallest_keys
from radarslam.frontend.pipeline import _contains
from radarslam.radar import RadarConfig


@pytest.mark.parametrize("n", [0, 1, 7, 300])
def test_contains_matches_isin(n):
    rng = np.random.default_rng(n)
    keys = rng.integers(0, 3 * max(n, 1), n)
    for queries in (keys + 1, keys - 1, rng.integers(-5, 3 * max(n, 1) + 5, 50)):
        assert np.array_equal(_contains(keys, queries), np.isin(queries, keys))


@pytest.mark.parametrize("p", [2, 3])
def test_smallest_keys_are_the_argpartition_set(p):
    rng = np.random.default_rng(p)
    keys = rng.random((200, 57))
    ref = np.sort(np.argpartition(keys, p - 1, axis=1)[:, :p], axis=1)
    got = _smallest_keys(keys.copy(), p)
    assert np.array_equal(np.sort(got, axis=1), ref)
    assert np.all(np.diff(np.take_along_axis(keys, got, axis=1), axis=1) > 0)  # smallest first


def test_lstsq_matches_lapack_and_falls_back_when_degenerate():
    rng = np.random.default_rng(0)
    for n in (2, 5, 400):
        A, b = rng.normal(size=(n, 2)), rng.normal(size=n)
        np.testing.assert_allclose(_lstsq(A, b), np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-9, atol=1e-12)
    # collinear columns: the minimum-norm solution, as LAPACK gives it
    A = np.column_stack([np.ones(30), 2.0 * np.ones(30)])
    np.testing.assert_allclose(_lstsq(A, np.ones(30)), np.linalg.lstsq(A, np.ones(30), rcond=None)[0], rtol=1e-9)
    A3 = rng.normal(size=(40, 3))
    np.testing.assert_allclose(_lstsq(A3, np.ones(40)), np.linalg.lstsq(A3, np.ones(40), rcond=None)[0], rtol=1e-12)


def test_fit_pair_matches_least_squares_and_the_one_source_case():
    mode = RadarConfig.default().short
    pos = np.asarray(mode.virtual_positions_m)
    rng = np.random.default_rng(1)
    K = 50
    th1, th2 = rng.uniform(-1.0, 1.0, K), rng.uniform(-1.0, 1.0, K)
    a1, a2 = _steer_rows(pos, th1, mode.wavelength_m), _steer_rows(pos, th2, mode.wavelength_m)
    x = rng.normal(size=(K, pos.size)) + 1j * rng.normal(size=(K, pos.size))
    amp, e = _fit_pair(x, a1, a2)
    for k in range(K):
        A = np.column_stack([a1[k], a2[k]])
        if np.linalg.cond(A) > 1e6:
            continue
        ref, *_ = np.linalg.lstsq(A, x[k], rcond=None)
        np.testing.assert_allclose(amp[k], ref, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(e[k], np.sum(np.abs(x[k] - A @ ref) ** 2), rtol=1e-6)
    # a zero second row: one source, amplitude a^H x / M, the second amplitude 0
    amp1, e1 = _fit_pair(x, a1, np.zeros_like(a1))
    np.testing.assert_allclose(amp1[:, 0], np.sum(a1.conj() * x, axis=1) / pos.size, rtol=1e-8)
    assert np.all(amp1[:, 1] == 0)
    np.testing.assert_allclose(e1, np.sum(np.abs(x - a1 * amp1[:, :1]) ** 2, axis=1), rtol=1e-9)
