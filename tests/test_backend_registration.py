"""Scan-to-map registration (kiss-icp) and its covariance, against geometry and the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from radarslam.backend.config import RegistrationConfig, load_config
from radarslam.backend.registration import ScanToMapRegistration
from radarslam.geometry import between, transform_xy


def _room_points(rng, n_per_wall=150):
    """A 6 m x 4 m room with a box in it, points on the outline (world frame)."""
    segs = [
        ((0, 0), (6, 0)),
        ((6, 0), (6, 4)),
        ((6, 4), (0, 4)),
        ((0, 4), (0, 0)),
        ((2, 1), (2.6, 1)),
        ((2.6, 1), (2.6, 1.5)),
    ]
    pts = []
    for a, b in segs:
        t = rng.uniform(0, 1, n_per_wall)
        pts.append(np.outer(1 - t, a) + np.outer(t, b))
    return np.vstack(pts) + rng.normal(0, 0.01, (len(segs) * n_per_wall, 2))


def test_registration_recovers_known_offset_in_a_room():
    rng = np.random.default_rng(0)
    world = _room_points(rng)
    reg = ScanToMapRegistration(RegistrationConfig())
    T_map = np.array([3.0, 2.0, 0.0])
    reg.add(reg.prepare(transform_xy(np.array([-3.0, -2.0, 0.0]), world)), T_map)
    T_true = np.array([3.2, 1.9, np.radians(4.0)])
    scan = reg.prepare(transform_xy(np.linalg.inv_pose if False else _inverse(T_true), _room_points(rng)))
    res = reg.register(scan, T_true + np.array([-0.08, 0.06, np.radians(-1.5)]))
    np.testing.assert_allclose(res.pose[:2], T_true[:2], atol=0.03)
    assert abs(res.pose[2] - T_true[2]) < np.radians(0.5)
    assert res.fitness > 0.9
    # a closed room pins every direction: no direction is much looser than another
    sx, sy = np.sqrt(np.diag(res.cov)[:2])
    assert max(sx, sy) / min(sx, sy) < 3.0
    # the estimated sigma is of the order of the actual error, not orders of magnitude off
    assert np.linalg.norm(res.pose[:2] - T_true[:2]) < 10 * max(sx, sy)


def _inverse(p):
    return between(p, np.zeros(3))


AZ = 0.5  # the oracle's default azimuth noise


def _corridor_scans(n_frames=160):
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.datasets import open_log

    log = open_log("scenarios/corridor.yaml", with_cubes=False)
    cfg = load_config(
        overrides={
            "frontend": {"source": "oracle", "oracle": {"azimuth_sigma_deg": AZ}},
            "loop_closure": {"enabled": False},
            "kiss_icp_peer": False,
        }
    )
    return SlamPipeline(cfg).run(log, progress=False, max_frames=n_frames), cfg


def test_corridor_covariance_is_loose_along_and_tight_across():
    """Walls pin lateral position and heading, not the position along the corridor (x)."""
    res, cfg = _corridor_scans()
    gt = res.ground_truth
    kfs = res.keyframes
    assert len(kfs) >= 3
    T = [gt.xyyaw[np.searchsorted(gt.t, kf.t)] for kf in kfs]
    reg = ScanToMapRegistration(cfg.registration)
    reg.add(reg.prepare(kfs[0].xy_robot), T[0])
    ratios = []
    for k in (1, 2):
        out = reg.register(reg.prepare(kfs[k].xy_robot), T[k])
        w, V = np.linalg.eigh(out.cov[:2, :2])
        loose = V[:, -1]
        # the loosest translation direction is the corridor axis (world x; robot heading ~ 0)
        assert abs(loose[0]) > 0.9, (w, V)
        ratios.append(np.sqrt(w[-1] / w[0]))
        reg.add(reg.prepare(kfs[k].xy_robot), T[k])
    assert min(ratios) > 2.0, ratios


def test_multistart_pose_from_the_guess_meets_the_mean_in_a_room_and_keeps_the_spread_in_a_corridor():
    """Where the scene pins the pose, every start ends at the same place, so the start from the
    guess is the mean; along a corridor the starts spread, and that spread stays in the
    covariance whichever pose is returned."""
    rng = np.random.default_rng(3)
    poses = {}
    for how in ("mean", "guess"):
        reg = ScanToMapRegistration(RegistrationConfig(multistart_pose=how))
        reg.add(
            reg.prepare(transform_xy(np.array([-3.0, -2.0, 0.0]), _room_points(np.random.default_rng(0)))),
            np.array([3.0, 2.0, 0.0]),
        )
        T_true = np.array([3.2, 1.9, np.radians(4.0)])
        scan = reg.prepare(transform_xy(_inverse(T_true), _room_points(rng)))
        poses[how] = reg.register(scan, T_true + np.array([-0.05, 0.04, 0.0])).pose
    np.testing.assert_allclose(poses["guess"][:2], poses["mean"][:2], atol=0.005)

    res, cfg = _corridor_scans()
    kfs, gt = res.keyframes, res.ground_truth
    T = [gt.xyyaw[np.searchsorted(gt.t, kf.t)] for kf in kfs[:2]]
    sigma_along = {}
    for how in ("mean", "guess"):
        reg = ScanToMapRegistration(cfg.registration.model_copy(update={"multistart_pose": how}))
        reg.add(reg.prepare(kfs[0].xy_robot), T[0])
        out = reg.register(reg.prepare(kfs[1].xy_robot), T[1])
        sigma_along[how] = float(np.sqrt(out.cov[0, 0]))
    assert sigma_along["guess"] > 0.7 * sigma_along["mean"], sigma_along


def test_normal_equations_match_the_direct_sums():
    """The batched normal equations against numpy's einsum of the definition."""
    from radarslam.backend.registration import normal_equations

    rng = np.random.default_rng(3)
    n = 200
    J = rng.normal(size=(n, 2, 3))
    A = rng.normal(size=(n, 2, 2))
    S = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    r = rng.normal(size=(n, 2))
    w = rng.random(n)
    H, b, chi2 = normal_equations(J, S, r, w)
    np.testing.assert_allclose(H, np.einsum("n,nai,nab,nbj->ij", w, J, S, J), rtol=1e-10)
    np.testing.assert_allclose(b, np.einsum("n,nai,nab,nb->i", w, J, S, r), rtol=1e-10)
    assert chi2 == pytest.approx(float(np.einsum("n,na,nab,nb->", w, r, S, r)), rel=1e-10)


def test_bounded_nearest_equals_a_whole_map_tree_within_the_bound():
    """Distances from the cropped per-query tree equal scipy's whole-map k-d tree wherever they
    are within the bound (also a point exactly at the bound), and are inf beyond it."""
    from scipy.spatial import cKDTree

    from radarslam.backend.registration import BoundedNearest

    rng = np.random.default_rng(2)
    map_xy = rng.uniform(-20, 20, (5000, 2))
    q = np.vstack([rng.uniform(-3, 5, (300, 2)), map_xy[:3] + np.array([0.3, 0.0])])
    d_ref, i_ref = cKDTree(map_xy).query(q, k=1)
    d, i = BoundedNearest(map_xy, 0.3).query(q)
    within = d_ref <= 0.3 + 1e-6  # the three points at the bound (0.3 up to rounding) count
    assert within.sum() > 50 and (~within).sum() > 50 and within[-3:].all()
    assert np.array_equal(d[within], d_ref[within])
    assert np.array_equal(i[within], i_ref[within])
    assert np.all(np.isinf(d[~within]))


def test_a_rebuilt_map_holds_what_adding_the_scans_one_by_one_made():
    """``rebuild`` clears the map and inserts the scans in order: at the same poses the same
    points (the range limit dropping the first scans' far points on the way), whatever the map
    held before; at moved poses what adding them at those poses makes."""
    rng = np.random.default_rng(4)
    cfg = RegistrationConfig(max_range_m=6.0)
    poses = [np.array([0.4 * k, 0.1 * np.sin(k), 0.03 * k]) for k in range(12)]
    reg = ScanToMapRegistration(cfg)
    scans = [reg.prepare(transform_xy(_inverse(T), _room_points(rng) * 1.5)) for T in poses]

    def incremental(at):
        r = ScanToMapRegistration(cfg)
        for s, T in zip(scans, at):
            r.add(s, T)
        return np.sort(r.map.point_cloud()[:, :2], axis=0)

    reg.add(scans[3], np.array([9.0, -4.0, 1.0]))  # a map that must go
    for at in (poses, [T + np.array([0.05, -0.03, 0.01]) for T in poses]):
        reg.rebuild(scans, at)
        got = np.sort(reg.map.point_cloud()[:, :2], axis=0)
        want = incremental(at)
        assert len(want) < sum(map(len, scans))  # the range limit and the voxel caps dropped points
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_interior_mask_leaves_out_points_past_the_end_of_a_wall():
    """A wall the map has seen from x 0 to 10 m: a scan point on it is inside its neighbourhood;
    one at its end or 0.3 m past it has the wall on one side only (its neighbours' mean back
    along the wall, sqrt(3) of their spread at the end and more past it); one far from any map
    point is kept (nothing pulls it)."""
    from radarslam.backend.registration import MapDistributions, interior_mask

    rng = np.random.default_rng(1)
    x = rng.uniform(0.0, 10.0, 400)
    wall = np.column_stack([x, rng.normal(0.0, 0.01, len(x))])
    cfg = RegistrationConfig()
    stats = MapDistributions(wall, cfg)
    q = np.array([[5.0, 0.02], [10.3, 0.0], [10.0, 0.0], [5.0, 3.0]])
    keep = interior_mask(stats, q, cfg, 1.3)
    assert keep.tolist() == [True, False, False, True]
    # the point at the wall's end sits sqrt(3) sigmas from its neighbours' mean: a bound above
    # that keeps it, and a point 0.2 m inside the end is inside its neighbourhood either way
    assert interior_mask(stats, np.array([[10.0, 0.0], [9.8, 0.0]]), cfg, 2.0).tolist() == [True, True]


def test_registration_with_the_edge_test_still_recovers_a_known_offset():
    """The room of the first test, its map cut short at x 4 m on the long walls (the scan sees
    them to 6 m): with the points past the map's ends left out the pose is recovered."""
    rng = np.random.default_rng(2)
    world = _room_points(rng)
    seen = world[(world[:, 0] <= 4.0) | (np.abs(world[:, 1] - 2.0) < 1.9)]
    cfg = RegistrationConfig(edge_offset_sigmas=1.3)
    reg = ScanToMapRegistration(cfg)
    reg.add(reg.prepare(seen), np.zeros(3))
    T_true = np.array([0.2, -0.1, np.radians(3.0)])
    scan = reg.prepare(transform_xy(_inverse(T_true), _room_points(rng)))
    res = reg.register(scan, T_true + np.array([-0.06, 0.05, np.radians(-1.0)]))
    np.testing.assert_allclose(res.pose[:2], T_true[:2], atol=0.03)
    assert abs(res.pose[2] - T_true[2]) < np.radians(0.5)
    assert res.n_points < len(scan)  # the points past the map's ends were left out


def test_interior_mask_against_the_scan_keeps_a_wall_end_both_see():
    """``reference="scan"``: the map's wall ends at x 10 m. A scan whose wall goes on to 12 m
    has its points at the map's end left out; a scan whose wall ends at 10 m too keeps its
    end (both neighbourhoods are one-sided alike)."""
    from radarslam.backend.registration import MapDistributions, interior_mask

    rng = np.random.default_rng(3)

    def wall(x_end, n_per_m=40):
        x = rng.uniform(0.0, x_end, int(n_per_m * x_end))
        return np.column_stack([x, rng.normal(0.0, 0.01, len(x))])

    cfg = RegistrationConfig()
    stats = MapDistributions(wall(10.0), cfg)
    for x_end, kept_at_end in ((12.0, False), (10.0, True)):
        scan = np.vstack([wall(x_end), [[9.95, 0.0]]])
        keep = interior_mask(stats, scan, cfg, 1.3, reference="scan")
        assert bool(keep[-1]) is kept_at_end
        assert keep[np.abs(scan[:, 0] - 5.0) < 1.0].all()  # the wall's middle stays either way


def _corridor_with_pillar(rng, x_end, n_per_m=30):
    """Walls at y = +-1.5 m from x 0 to ``x_end`` and a 0.3 m pillar corner at (4.85, 1.05)."""
    pts = []
    for y in (-1.5, 1.5):
        x = rng.uniform(0.0, x_end, int(n_per_m * x_end))
        pts.append(np.column_stack([x, y + rng.normal(0, 0.01, len(x))]))
    t = rng.uniform(0, 1, 60)
    side = np.column_stack([4.85 + 0.3 * t, np.full_like(t, 1.05)])
    corner = np.vstack([side, side[:, ::-1] + [4.85 - 1.05, 1.05 - 4.85]])
    pts.append(corner + rng.normal(0, 0.01, corner.shape))
    return np.vstack(pts)


def test_line_along_sigma_removes_the_pull_of_the_map_walls_end():
    """A corridor map seen to x 10 m with one pillar corner; the scan from x = 3 m sees the walls
    on to 12 m. With the walls' own along-wall scatter, the scan points past the map's end are
    pulled back by their one-sided neighbourhoods and the polish ends short along the corridor;
    with ``line_along_sigma_m`` on every wall ("all") only the corner places it along, and the
    covariance says it is looser along than across; on the walls' ends alone ("end") the pull
    is gone too."""
    from radarslam.backend.registration import MapDistributions, downsample, evaluate_alignment
    from radarslam.backend.registration import refine_point_to_distribution as refine

    rng = np.random.default_rng(4)
    T_true = np.array([3.0, 0.0, 0.0])
    start = T_true + np.array([0.05, 0.02, 0.005])
    configs = {
        "off": RegistrationConfig(line_along_sigma_m=0.0),
        "all": RegistrationConfig(line_along_sigma_m=1.0, line_along_for="both"),
        "end": RegistrationConfig(line_along_sigma_m=1.0, line_along_at="end", line_along_for="both"),
    }
    along = {name: [] for name in configs}
    for _ in range(3):
        m = downsample(_corridor_with_pillar(rng, 10.0), 0.075)
        scan = downsample(transform_xy(_inverse(T_true), _corridor_with_pillar(rng, 14.0)), 0.075)
        scan = scan[np.hypot(*scan.T) < 9.0]
        for name, cfg in configs.items():
            p = refine(MapDistributions(m, cfg), scan, start, cfg)
            along[name].append(abs(p[0] - T_true[0]))
            assert abs(p[1] - T_true[1]) < 0.01
            if name == "all":
                sx, sy = np.sqrt(np.diag(evaluate_alignment(m, scan, p, 0.3, cfg).cov)[:2])
                assert sx > 3 * sy
    for name in ("all", "end"):
        assert max(along[name]) < 0.04, along
        assert np.mean(along[name]) < 0.5 * np.mean(along["off"]), along


def test_line_along_sigma_for_the_covariance_alone_keeps_the_alignment():
    """``line_along_for: covariance`` (its default): the polish is the scatter's own, pose for
    pose, and the covariance along the corridor is looser than the scatter's (the walls' along
    information gone; the pillar corner is what is left), across it the same to 20 %."""
    from radarslam.backend.registration import MapDistributions, downsample, evaluate_alignment
    from radarslam.backend.registration import refine_point_to_distribution as refine

    rng = np.random.default_rng(5)
    T_true = np.array([3.0, 0.0, 0.0])
    m = downsample(_corridor_with_pillar(rng, 14.0), 0.075)
    scan = downsample(transform_xy(_inverse(T_true), _corridor_with_pillar(rng, 14.0)), 0.075)
    scan = scan[np.hypot(*scan.T) < 9.0]
    off, cov = RegistrationConfig(line_along_sigma_m=0.0), RegistrationConfig(line_along_sigma_m=1.0)
    assert cov.line_along_for == "covariance"
    start = T_true + np.array([0.05, 0.02, 0.005])
    p_off = refine(MapDistributions(m, off), scan, start, off)
    p_cov = refine(MapDistributions(m, cov), scan, start, cov)
    np.testing.assert_array_equal(p_off, p_cov)
    s_off = np.sqrt(np.diag(evaluate_alignment(m, scan, p_off, 0.3, off).cov))
    s_cov = np.sqrt(np.diag(evaluate_alignment(m, scan, p_cov, 0.3, cov).cov))
    assert s_cov[0] > 1.5 * s_off[0], (s_off, s_cov)
    assert abs(s_cov[1] / s_off[1] - 1.0) < 0.2, (s_off, s_cov)


def test_within_reach_keeps_the_near_points_or_all():
    """``scan_max_range_m``: the points within the range of the robot, or all of them when
    fewer than the minimum would be left (a sparse scan is not thinned to nothing); 0 is off."""
    from radarslam.backend.registration import within_reach

    xy = np.array([[1.0, 0.0], [0.0, 4.9], [3.0, 4.0], [10.0, 1.0]])
    assert within_reach(xy, 5.0, 2).tolist() == xy[:3].tolist()
    assert within_reach(xy, 1.5, 2) is xy
    assert within_reach(xy, 0.0, 2) is xy


def test_scan_max_range_keeps_the_scan_inside_the_map_it_is_aligned_to():
    """The corridor map seen to x 10 m with one pillar corner, the scan from x 3 m looking ahead
    (as a radar does) and seeing the walls on to 12 m: the whole scan's points past the map's end are pulled back by
    their one-sided neighbourhoods and the registration ends short along the corridor (0.19 m
    here); with the scan cut at 6 m (inside what the map has seen) it ends within a few cm,
    where the pillar puts it. The pull grows with the polish's neighbourhood: a 0.3 m one of
    its own (``polish_neighbourhood_m``, the pose from the guess's start) is pulled back less
    than half as far."""
    T_true = np.array([3.0, 0.0, 0.0])
    wide = {"polish_neighbourhood_m": 0.0, "multistart_pose": "mean"}
    small = {"polish_neighbourhood_m": 0.3, "polish_neighbourhood_k": 6, "multistart_pose": "guess"}
    err = {}
    for name, fields in (("whole", wide), ("cut", {**wide, "scan_max_range_m": 6.0}), ("small", small)):
        rng = np.random.default_rng(6)
        reg = ScanToMapRegistration(RegistrationConfig(**fields))
        reg.add(reg.prepare(_corridor_with_pillar(rng, 10.0)), np.zeros(3))
        scan = reg.prepare(transform_xy(_inverse(T_true), _corridor_with_pillar(rng, 14.0)))
        scan = scan[(np.hypot(*scan.T) < 9.0) & (scan[:, 0] > 0.0)]
        res = reg.register(scan, T_true + np.array([0.05, 0.02, 0.005]))
        err[name] = res.pose[:2] - T_true[:2]
    assert err["whole"][0] < -0.03, err
    assert abs(err["cut"][0]) < 0.3 * abs(err["whole"][0]) and abs(err["cut"][0]) < 0.05, err
    assert abs(err["cut"][1]) < 0.01, err
    assert abs(err["small"][0]) < 0.5 * abs(err["whole"][0]), err
