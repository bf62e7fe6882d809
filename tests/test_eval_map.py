"""Map metrics against the floor plan on hand-built cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.eval import map_quality as mq
from radarslam.types import LABEL_MOVER, LABEL_STATIC, SCATTERER_DTYPE, FloorPlan, Wall, points_from_xy


def _corridor() -> FloorPlan:
    return FloorPlan(
        walls=[Wall((0.0, -1.5), (30.0, -1.5)), Wall((0.0, 1.5), (30.0, 1.5)), Wall((30.0, -1.5), (30.0, 1.5))],
        objects=[("chair", (6.0, 0.8), (0.5, 0.5), 0.0)],
    )


def _rotated_about(xy, centre, angle_deg):
    """Points (N, 2) turned by ``angle_deg`` about ``centre``: a map whose walls drifted in heading."""
    th = np.radians(angle_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    centre = np.asarray(centre, float)
    return (xy - centre) @ rot.T + centre


def _points_on_line(a, b, n, rng, jitter=0.0):
    s = rng.uniform(0.05, 0.95, n)
    p = np.asarray(a) + s[:, None] * (np.asarray(b) - np.asarray(a))
    return p + rng.normal(0, jitter, p.shape) if jitter else p


@pytest.mark.parametrize("tilt_deg,offset_m", [(1.7, 0.042), (-2.9, -0.11), (0.0, 0.0)])
def test_tilted_offset_wall_is_measured_to_a_hundredth_degree_and_a_millimetre(tilt_deg, offset_m):
    """Points on the south wall rotated by ``tilt`` about its midpoint and shifted by ``offset``
    along its left normal (+y): the fit must return exactly that."""
    fp = _corridor()
    rng = np.random.default_rng(3)
    mid = np.array([15.0, -1.5])
    th = np.radians(tilt_deg)
    u = np.array([np.cos(th), np.sin(th)])
    s = rng.uniform(-12.0, 12.0, 300)
    south = mid + np.array([0.0, offset_m]) + s[:, None] * u
    # the other walls' points, plus ghosts far from everything (RANSAC must ignore those near the band)
    north = _points_on_line((0, 1.5), (30, 1.5), 200, rng)
    # clutter 0.15-0.3 m off the tilted line, inside the wall's candidate band: RANSAC must reject it
    nrm = np.array([-u[1], u[0]])
    clutter = (
        mid
        + np.array([0.0, offset_m])
        + rng.uniform(-8, 8, 30)[:, None] * u
        + rng.uniform(0.15, 0.3, 30)[:, None] * nrm
    )
    fits = mq.wall_fits(np.vstack([south, north, clutter]), fp)
    w = fits[0]
    assert w["fitted"]
    assert w["slope_error_deg"] == pytest.approx(tilt_deg, abs=0.01)
    assert w["offset_m"] == pytest.approx(offset_m, abs=1e-3)
    assert fits[1]["slope_error_deg"] == pytest.approx(0.0, abs=0.01)
    assert fits[1]["offset_m"] == pytest.approx(0.0, abs=1e-3)
    assert not fits[2]["fitted"]  # the end wall has no points


def test_noisy_wall_slope_within_tolerance_of_its_truth():
    """With 2 cm noise the least-squares line still recovers a 2 deg tilt to well under 0.1 deg."""
    fp = _corridor()
    rng = np.random.default_rng(5)
    th = np.radians(2.0)
    s = rng.uniform(-12, 12, 2000)
    pts = np.array([15.0, -1.5]) + s[:, None] * np.array([np.cos(th), np.sin(th)]) + rng.normal(0, 0.02, (2000, 2))
    w = mq.wall_fits(pts, fp)[0]
    assert w["slope_error_deg"] == pytest.approx(2.0, abs=0.1)
    assert w["offset_m"] == pytest.approx(0.0, abs=0.005)


def test_points_within_2cm_of_walls_have_zero_ghost_rate():
    fp = _corridor()
    rng = np.random.default_rng(1)
    pts = [_points_on_line(w.start, w.end, 300, rng) for w in fp.walls]
    pts = np.vstack(pts)
    pts = pts + rng.uniform(-0.02, 0.02, pts.shape)
    # points on the chair's outline count as structure too
    chair = np.column_stack([rng.uniform(5.75, 6.25, 50), np.full(50, 0.55 + 0.01)])
    stats = mq.distance_stats(np.vstack([pts, chair]), fp)
    assert stats["ghost_rate"] == 0.0
    assert stats["p90_m"] <= 0.02 * np.sqrt(2) + 1e-12


def test_ghost_rate_counts_points_far_from_everything():
    fp = _corridor()
    rng = np.random.default_rng(2)
    walls = _points_on_line((0, -1.5), (30, -1.5), 90, rng)
    ghosts = np.column_stack([rng.uniform(10, 20, 10), np.full(10, 0.0)])  # mid-corridor, 1.5 m from walls
    d = mq.nearest_structure_distance(ghosts, fp)
    np.testing.assert_allclose(d, 1.5, atol=1e-12)
    assert mq.distance_stats(np.vstack([walls, ghosts]), fp)["ghost_rate"] == pytest.approx(0.1)


def test_distance_to_a_rotated_object_is_the_euclidean_distance_to_its_outline():
    fp = FloorPlan(walls=[], objects=[("box", (0.0, 0.0), (2.0, 2.0), np.radians(45.0))])
    # the box's corner sits at (sqrt(2), 0); a point 1 m beyond it on the x axis
    d = mq.nearest_structure_distance(np.array([[np.sqrt(2) + 1.0, 0.0], [0.0, 0.0]]), fp)
    assert d[0] == pytest.approx(1.0, abs=1e-12)
    assert d[1] == 0.0  # inside


def test_mover_removal_precision_recall_on_labelled_frame():
    sc = np.zeros(4, dtype=SCATTERER_DTYPE)
    sc["x"], sc["y"] = [5.0, 6.0, 7.0, 8.0], [0.0, 1.0, -1.0, 0.0]
    sc["label"] = [LABEL_STATIC, LABEL_STATIC, LABEL_MOVER, LABEL_MOVER]
    sc["mode"] = "long"
    # detections near each scatterer, the second mover missed (kept as stationary), one static wrongly removed,
    # one noise detection far from everything
    pts = points_from_xy(np.array([5.05, 6.02, 7.01, 7.98, 12.0]), np.array([0.0, 1.01, -0.99, 0.02, 3.0]), "long")
    pts["stationary"] = [True, False, False, True, True]
    c = mq.score_mover_removal(pts, sc).as_dict()
    assert (c["tp"], c["fp"], c["fn"], c["tn"], c["unmatched"]) == (1, 1, 1, 1, 1)
    assert c["precision"] == pytest.approx(0.5)
    assert c["recall"] == pytest.approx(0.5)


def test_far_wall_offset_is_the_known_shift_of_the_far_part_only():
    """The south wall's points beyond 20 m from the start are shifted 0.12 m outwards (-y), the
    near ones not, the north wall's far part 0.05 m inwards (-y): the metric returns each far
    part's shift, signed along the wall's left normal, and ignores the near parts."""
    fp = _corridor()
    rng = np.random.default_rng(11)
    south = _points_on_line((0, -1.5), (30, -1.5), 600, rng, jitter=0.01)
    north = _points_on_line((0, 1.5), (30, 1.5), 600, rng, jitter=0.01)
    start = np.array([0.0, 0.0])
    south[np.hypot(*(south - start).T) >= 20.0, 1] -= 0.12
    north[np.hypot(*(north - start).T) >= 20.0, 1] -= 0.05
    far = {w["wall"]: w for w in mq.far_wall_offsets(np.vstack([south, north]), fp, start)}
    assert set(far) == {0, 1}  # the end wall has no points
    # wall 0 runs +x: its left normal is +y; wall 1 too
    assert far[0]["offset_m"] == pytest.approx(-0.12, abs=0.005)
    assert far[1]["offset_m"] == pytest.approx(-0.05, abs=0.005)
    assert far[0]["n_points"] == pytest.approx(600 * (30 * 0.95 - 20) / (30 * 0.9), rel=0.15)


def test_objects_found_and_missed_against_the_floor_plan():
    from radarslam.eval.map_objects import match_objects

    fp = FloorPlan(objects=[("chair", (6.0, 0.8), (0.5, 0.5), 0.0), ("cart", (18.0, -0.9), (0.9, 0.5), 0.0)])
    res = match_objects(np.array([[6.1, 0.75], [25.0, 0.0]]), fp)
    assert (res["found"], res["missed"], res["unmatched_clusters"]) == (1, 1, 1)
    assert res["objects"][0]["centroid_error_m"] == pytest.approx(np.hypot(0.1, 0.05))
    assert not res["objects"][1]["found"]


def test_a_corner_blob_and_two_stray_points_are_no_fit_of_the_side_wall():
    """A side wall meeting the corridor wall at a T, hidden behind it: its only candidates are
    the corridor wall's band of hits at the corner (within its extent by a few cm) and two stray
    points 1.85 m up. Their ptp spans 0.46 of the wall, but they cover 2 of its 16 bins: the map
    shows no such wall, and a 12 deg "slope" would be the blob's; a wall seen along its length
    (tilted 1 deg) is still fitted to that slope."""
    fp = FloorPlan(walls=[Wall((0.0, 1.5), (20.0, 1.5)), Wall((11.0, 1.5), (11.0, 5.5))], objects=[])
    rng = np.random.default_rng(7)
    corridor = _points_on_line((0, 1.5), (20, 1.5), 400, rng, jitter=0.02)
    blob = np.column_stack([11.0 + rng.uniform(-0.04, 0.04, 12), 1.5 + rng.uniform(0.02, 0.13, 12)])
    stray = np.array([[11.34, 3.35], [11.40, 3.35]])
    blob_fit = mq.wall_fits(np.vstack([corridor, blob, stray]), fp)[1]
    assert blob_fit["n_candidates"] >= 10
    assert not blob_fit["fitted"]
    th = np.radians(1.0)
    s = rng.uniform(0.2, 3.8, 200)
    side = np.column_stack([11.0 - s * np.sin(th), 1.5 + s * np.cos(th)])
    side_fit = mq.wall_fits(np.vstack([corridor, side]), fp)[1]
    assert side_fit["fitted"]
    assert side_fit["slope_error_deg"] == pytest.approx(1.0, abs=0.1)


def test_a_blob_at_the_far_end_is_no_far_wall_offset():
    """The end wall x = 30 holds only a corner's blob (0.3 m of its 3 m): no offset for it, while
    the side wall's far stretch, covered, still gets one."""
    fp = _corridor()
    rng = np.random.default_rng(12)
    south = _points_on_line((0, -1.5), (30, -1.5), 600, rng, jitter=0.01)
    blob = np.array([29.9, 1.3]) + rng.normal(0, 0.05, (40, 2))
    far = {w["wall"]: w for w in mq.far_wall_offsets(np.vstack([south, blob]), fp, np.array([0.0, 0.0]))}
    assert set(far) == {0}
    assert far[0]["covered_m"] > 8.0


def test_static_points_split_by_the_floor_plan():
    """10 static points on the plan (2 removed), 5 static off it (all removed), 3 ghosts off it
    (kept): 80 % of the on-plan static points kept, a third of the static points off the plan."""
    from radarslam.eval import map_labels as ml
    from radarslam.types import LABEL_GHOST

    labels = np.array([LABEL_STATIC] * 15 + [LABEL_GHOST] * 3)
    far = np.array([False] * 10 + [True] * 8)
    removed_by = np.array([0] * 8 + [2] * 2 + [1] * 5 + [0] * 3)
    out = ml.static_kept_by_plan_distance(labels, removed_by, far)
    assert out["static_on_plan_kept_share"] == pytest.approx(0.8)
    assert out["static_off_plan_share"] == pytest.approx(1 / 3)


def test_extent_weighted_slope_is_the_rotation_of_the_long_walls_not_a_short_fit_beside_an_object():
    """A room whose long walls' points are rotated 0.3 deg about the centre (the map's heading
    error) and whose 1.2 m door jamb holds a 5 deg streak (an object's smear against it): the
    extent-weighted figure over the fits spanning 2 m is the rotation; the plan-length-weighted
    one carries the streak."""
    fp = FloorPlan(
        walls=[
            Wall((0.0, -1.5), (12.0, -1.5)),
            Wall((0.0, 1.5), (12.0, 1.5)),
            Wall((4.0, 1.5), (4.0, 2.7)),  # the jamb
        ],
        objects=[],
    )
    rng = np.random.default_rng(11)
    south, north = _points_on_line((0, -1.5), (12, -1.5), 400, rng), _points_on_line((0, 1.5), (12, 1.5), 400, rng)
    long_walls = _rotated_about(np.vstack([south, north]), (6.0, 0.0), 0.3)
    t = rng.uniform(0.05, 1.15, 60)
    streak = np.column_stack([4.0 + np.tan(np.radians(5.0)) * (t - 0.6), 1.5 + t])
    q = mq.map_quality(np.vstack([long_walls, streak]), fp)
    assert q["slope_walls_counted"] == 2
    assert q["slope_error_deg_extent_weighted_abs"] == pytest.approx(0.3, abs=0.01)
    # the jamb's 5 deg weighs 1.2 m of 25.2 m: at least half of that excess is there
    assert q["slope_error_deg_weighted_abs"] > 0.3 + 0.5 * 1.2 * 4.7 / 25.2


def test_judged_slope_is_the_rotation_of_the_walls_own_points_with_an_objects_smear_beside_it():
    """The map's long walls rotated 0.4 deg about the centre, each point matched to the scatterer
    it shows (its true place on the wall), plus an object's smear at one end of the south wall
    that the labeller gives the wall (0.1-0.25 m off it, within the ghost distance of its matched
    scatterer): the judged figures are the rotation, whatever a RANSAC fit makes of it; a point
    smeared farther than the ghost distance from its scatterer is not the wall's; the summary
    counts the walls the metric counts."""
    fp = FloorPlan(walls=[Wall((0.0, -1.5), (12.0, -1.5)), Wall((0.0, 1.5), (12.0, 1.5))], objects=[])
    rng = np.random.default_rng(5)
    south_t, north_t = _points_on_line((0, -1.5), (12, -1.5), 500, rng), _points_on_line((0, 1.5), (12, 1.5), 500, rng)
    truth = np.vstack([south_t, north_t])
    xy = _rotated_about(truth, (6.0, 0.0), 0.4) + rng.normal(0, 0.03, truth.shape)
    smear_at = np.column_stack([rng.uniform(10.5, 11.5, 60), np.full(60, -1.5)])
    smear = smear_at + np.column_stack([np.zeros(60), rng.uniform(0.1, 0.25, 60)])
    far_at = np.column_stack([rng.uniform(0.5, 1.5, 40), np.full(40, -1.5)])
    far = far_at + np.array([0.0, 0.6])  # 0.6 m off: beyond the ghost distance, not the wall's
    pts, at = np.vstack([xy, smear, far]), np.vstack([truth, smear_at, far_at])
    fits = mq.wall_fits(pts, fp)
    judged = mq.judged_wall_slopes(pts, at, fp, fits)
    assert judged["walls_counted"] == 2
    south, north = (next(w for w in judged["walls"] if w["wall"] == k) for k in (0, 1))
    assert north["slope_error_deg"] == pytest.approx(0.4, abs=0.02)
    assert north["slope_error_deg_theil_sen"] == pytest.approx(0.4, abs=0.02)
    assert south["n_points"] == 500 + 60  # the far-smeared 40 are left out
    # the smear pulls the lines up at the east end (counter-clockwise, +): the median of the
    # pairwise slopes less than the least-squares line, which moves by about its share and offset
    bound = 0.4 + 2 * np.degrees(0.11 * 0.175 / 6.0)
    assert 0.4 < south["slope_error_deg_theil_sen"] < south["slope_error_deg"] < bound
    # the smear inside an object's footprint against the wall is the object's, not the wall's
    boxed = FloorPlan(walls=fp.walls, objects=[("cart", (11.0, -1.2), (1.2, 0.6), 0.0)])
    south_boxed = next(w for w in mq.judged_wall_slopes(pts, at, boxed, fits)["walls"] if w["wall"] == 0)
    assert south_boxed["n_points"] < 500 and south_boxed["slope_error_deg"] == pytest.approx(0.4, abs=0.08)
    # no metric fit, nothing counted: the judged figure follows the metric's walls
    assert mq.judged_wall_slopes(pts, at, fp, [])["slope_error_deg_extent_weighted_abs_theil_sen"] is None
    # an unmatched point (NaN scatterer) is nobody's
    nan_at = at.copy()
    nan_at[:500] = np.nan
    assert next(w for w in mq.judged_wall_slopes(pts, nan_at, fp, fits)["walls"] if w["wall"] == 0)["n_points"] == 60
