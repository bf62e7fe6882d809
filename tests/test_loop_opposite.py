"""Loop closure between views facing each other (issue 17: a corridor driven there and back,
whose legs see the same walls from opposite ends): a forward-looking sensor's keyframe on the
way back is proposed against the keyframe of the way out whose view covers the same stretch,
and the verification recovers their true relative pose, 180 deg apart."""

from __future__ import annotations

import math

import numpy as np

from radarslam.backend.config import LoopClosureConfig, RegistrationConfig
from radarslam.backend.loop_closure import LoopCloser
from radarslam.geometry import between, compose, transform_xy, wrap_angle

#: a corridor 2.4 m wide with door recesses and a pillar at irregular places, so that a view
#: pins the position along it too (segments, m)
SEGMENTS = [
    ((-2.0, -1.2), (3.0, -1.2)),
    ((3.0, -1.2), (3.0, -2.0)),
    ((3.0, -2.0), (4.0, -2.0)),
    ((4.0, -2.0), (4.0, -1.2)),
    ((4.0, -1.2), (22.0, -1.2)),
    ((-2.0, 1.2), (9.5, 1.2)),
    ((9.5, 1.2), (9.5, 2.2)),
    ((9.5, 2.2), (10.7, 2.2)),
    ((10.7, 2.2), (10.7, 1.2)),
    ((10.7, 1.2), (22.0, 1.2)),
    ((6.5, -0.8), (6.8, -0.8)),
    ((6.8, -0.8), (6.8, -0.5)),
    ((6.8, -0.5), (6.5, -0.5)),
    ((6.5, -0.5), (6.5, -0.8)),
]


def _structure(step_m: float = 0.05) -> np.ndarray:
    pts = []
    for a, b in SEGMENTS:
        a, b = np.array(a), np.array(b)
        n = max(int(np.linalg.norm(b - a) / step_m), 1)
        pts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(pts)


def _scan(pose: np.ndarray, pts: np.ndarray, rng, fov_deg: float = 60.0, max_range_m: float = 9.0) -> np.ndarray:
    """What a forward-looking sensor at ``pose`` sees (+-fov_deg, no occlusion), with 2 cm noise,
    in its own frame."""
    local = transform_xy(between(pose, np.zeros(3)), pts)
    r = np.hypot(local[:, 0], local[:, 1])
    seen = local[(r <= max_range_m) & (np.abs(np.degrees(np.arctan2(local[:, 1], local[:, 0]))) <= fov_deg)]
    return seen + rng.normal(0.0, 0.02, seen.shape)


def _there_and_back():
    """True poses out (x 0 -> 14, heading 0) and back (x 14 -> 0, heading pi), one a metre."""
    out = [np.array([x, 0.1 * math.sin(x), 0.0]) for x in np.arange(0.0, 15.0, 1.0)]
    back = [np.array([x, -0.2 + 0.1 * math.cos(x), math.pi]) for x in np.arange(14.0, -1.0, -1.0)]
    return np.array(out + back)


def test_a_keyframe_on_the_way_back_closes_on_the_way_out():
    rng = np.random.default_rng(3)
    truth = _there_and_back()
    scans = [_scan(p, _structure(), rng) for p in truth]
    # the estimate of the way back has drifted: shifted and turned a little
    drift = np.array([0.25, 0.15, math.radians(1.5)])
    est = truth.copy()
    est[15:] = np.array([compose(drift, p) for p in truth[15:]])
    times = np.arange(len(truth), dtype=float) * 5.0
    k = 22  # x 7 on the way back: it looks towards x 0..7, which the way out saw from x 0..3
    cfg = LoopClosureConfig(descriptor=False, opposite_views=True)
    closer = LoopCloser(cfg, RegistrationConfig())
    cands = closer.candidates(k, times, est)
    opposite = [(i, guess) for i, src, guess in cands if src == "opposite"]
    assert opposite, cands
    i, guess = opposite[0]
    # the proposed keyframe faces k, and its view centre lies near k's
    assert abs(wrap_angle(truth[i, 2] - truth[k, 2] - math.pi)) < 0.1
    centre = [compose(truth[m], np.array([cfg.view_ahead_m, 0.0, 0.0]))[:2] for m in (i, k)]
    assert np.hypot(*(centre[0] - centre[1])) < cfg.distance_gate_m
    # same-direction views are all there is without the option: none faces k
    plain = LoopCloser(cfg.model_copy(update={"opposite_views": False}), RegistrationConfig())
    assert all(src != "opposite" for _, src, _ in plain.candidates(k, times, est))
    lc = closer.verify(i, k, guess, scans, est, "opposite")
    assert lc is not None
    true_delta = between(truth[i], truth[k])
    err_guess, err = between(true_delta, guess), between(true_delta, lc.delta)
    # the heading and the position across the corridor (k's frame: x along its heading) of the
    # true place, not the drifted guess's
    assert abs(math.degrees(err_guess[2])) > 1.0 and abs(err_guess[1]) > 0.1
    assert abs(math.degrees(err[2])) < 0.3 and abs(err[1]) < 0.03, err
    # along it the closure keeps the graph's own value and leaves it loose: a look-alike along
    # a corridor fits as well
    corr = between(guess, lc.delta)
    assert abs(corr[0]) < 1e-9
    assert math.sqrt(lc.cov[0, 0]) >= cfg.ambiguous_sigma_m
    assert math.sqrt(lc.cov[1, 1]) < 0.1 and math.degrees(math.sqrt(lc.cov[2, 2])) < 1.0
