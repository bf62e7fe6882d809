"""Each keyframe scan of a recorded run registered against a map of the earlier keyframes' scans
at their true poses (issues 16/17: the along-heading offset of each registration, which in the
pipeline compounds through the map; docs/tuning.md "Lead, session 15").

``python bench/registration_bias.py REC.pkl SOURCE [k=v ...]``: REC.pkl from
``bench/registration_replay.py --record SOURCE RUN REC.pkl``; ``k=v`` override fields of the
``registration`` config section (``polish_neighbourhood_m=0``: session 14's polish). Prints, along the true heading (mm,
mean / median / standard error over the keyframes), each started at the true pose: the whole
registration (and its yaw error, deg), kiss-icp's point-to-point alignment alone and the
point-to-distribution polish alone. Then, at the true pose, the polish's pull (the Gauss-Newton
step along the heading its cost asks for), split by the shape of the map neighbourhood each
point is matched to (the ratio of its scatter's principal spreads, point noise included) and by
how far ahead of the robot the point is.
"""

from __future__ import annotations

import math
import pickle
import sys

import numpy as np

import radarslam.backend.registration as rg
from radarslam.backend.config import RegistrationConfig
from radarslam.datasets import open_log
from radarslam.environment import versions_line
from radarslam.geometry import matrix4_to_se2, se2_to_matrix4, transform_xy, wrap_angle

SHAPES = (("line (ratio > 9)", 9.0, np.inf), ("elongated (3-9)", 3.0, 9.0), ("blob (< 3)", 0.0, 3.0))
AHEAD_M = ((-25.0, 0.0), (0.0, 3.0), (3.0, 6.0), (6.0, 10.0), (10.0, 25.0))


def polish_pull(dist: rg.MapDistributions, src_xy: np.ndarray, pose: np.ndarray) -> tuple:
    """Per matched point at ``pose``: the polish cost's gradient and curvature along the heading,
    the scatter's spread ratio and the point's distance ahead (robot frame); ``dist`` the map's
    statistics for the polish."""
    q = transform_xy(pose, src_xy)
    d, j = dist.tree.query(q, k=1, distance_upper_bound=dist.cfg.neighbourhood_m)
    ok = np.isfinite(d)
    dist.ensure(j[ok])
    ok[ok] = dist.usable[j[ok]]
    j, r, S = j[ok], q[ok] - dist.mean[j[ok]], dist.S_inv[j[ok]]
    w = rg.huber_weights(np.einsum("ni,nij,nj->n", r, S, r))
    h = np.array([math.cos(pose[2]), math.sin(pose[2])])
    Sh = S @ h
    ev = np.linalg.eigvalsh(S)
    return w * np.sum(Sh * r, 1), w * (Sh @ h), ev[:, 1] / np.maximum(ev[:, 0], 1e-12), src_xy[ok, 0]


def errors_from_truth(
    reg: rg.ScanToMapRegistration, dist: rg.MapDistributions, src_xy: np.ndarray, pose: np.ndarray
) -> list[float]:
    """Along-heading error (m) of the whole registration, kiss-icp alone and the polish alone (on
    ``dist``, the map's statistics for the polish), and the whole registration's yaw error (rad)."""
    h = np.array([math.cos(pose[2]), math.sin(pose[2])])
    sigma = float(reg.threshold.get_threshold())
    icp = reg.registration.align_points_to_map(
        points=rg.to_xyz(src_xy),
        voxel_map=reg.map,
        initial_guess=se2_to_matrix4(pose),
        max_correspondance_distance=3.0 * sigma,
        kernel=sigma,
    )
    polished = rg.refine_point_to_distribution(dist, src_xy, pose, dist.cfg)
    whole = reg.register(src_xy, pose).pose
    along = [float((p[:2] - pose[:2]) @ h) for p in (whole, matrix4_to_se2(np.asarray(icp)), polished)]
    return [*along, float(wrap_angle(whole[2] - pose[2]))]


def main(rec_path: str, source: str, sets: list[str]) -> None:
    cfg = RegistrationConfig(**dict(s.split("=", 1) for s in sets))
    kfs = pickle.loads(open(rec_path, "rb").read())["keyframes"]
    truth = open_log(source, with_cubes=False).ground_truth.poses_at(np.array([kf.t for kf in kfs]))
    reg = rg.ScanToMapRegistration(cfg)
    errs, pulls = [], []
    for k, (kf, pose) in enumerate(zip(kfs, truth)):
        src = reg.prepare(kf.xy_robot)
        if k >= 3 and len(src) >= cfg.min_inliers:
            dist = rg.MapDistributions(reg.map.point_cloud()[:, :2], reg.polish_config)
            pulls.append(polish_pull(dist, src, pose))
            errs.append(errors_from_truth(reg, dist, src, pose))
        reg.add(src, pose)
    E = 1000 * np.array(errs)[:, :3]
    yaw_deg = np.degrees(np.array(errs)[:, 3])
    print(f"{len(E)} keyframes against a true-pose map ({' '.join(sets) or 'default registration'}), along mm:")
    for i, name in enumerate(("whole registration", "kiss-icp alone", "polish alone")):
        e = E[:, i]
        print(
            f"  {name:18s} from the truth: mean {e.mean():+7.2f}  median {np.median(e):+7.2f}  "
            f"s.e. {e.std() / math.sqrt(len(e)):.2f}"
        )
    rms = np.sqrt(np.mean(yaw_deg**2))
    print(f"  whole registration's yaw from the truth: mean {yaw_deg.mean():+.3f} deg, rms {rms:.3f}")
    g, hh, ratio, ahead = (np.concatenate(c) for c in zip(*pulls))
    print(f"  polish's step at the truth (pooled): {-1000 * g.sum() / hh.sum():+.2f} mm, of which")
    for name, lo, hi in SHAPES:
        for a0, a1 in AHEAD_M:
            m = (ratio > lo) & (ratio <= hi) & (ahead >= a0) & (ahead < a1)
            if m.any():
                print(
                    f"    {name:16s} {a0:+5.0f}..{a1:+3.0f} m ahead: {m.sum():6d} points, "
                    f"{-1000 * g[m].sum() / hh.sum():+6.2f} mm"
                )
    print(f"environment: {versions_line()}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
