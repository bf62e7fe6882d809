"""Map quality against the floor plan: per-wall line fits, point-to-structure distances, mover removal.

The paper judged its maps by eye against the building plan (slope errors within 3 deg); here the
same judgement is automatic. No file I/O here.

Shapes and units: ``xy`` arrays are (N, 2) world-frame metres; angles in the results in degrees.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import theilslopes

from radarslam.types import LABEL_MOVER, FloorPlan

logger = logging.getLogger(__name__)

#: a point farther than this from every wall and object counts as ghost / clutter (m)
GHOST_DISTANCE_M = 0.3


def wall_segments(fp: FloorPlan, with_objects: bool = True) -> np.ndarray:
    """(M, 4) segments ``x0 y0 x1 y1`` (m): the walls, then the four edges of every object box."""
    segs = [[*w.start, *w.end] for w in fp.walls]
    if with_objects:
        for _kind, (cx, cy), (w, h), yaw in fp.objects:
            c, s = np.cos(yaw), np.sin(yaw)
            corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
            corners = corners @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
            for k in range(4):
                segs.append([*corners[k], *corners[(k + 1) % 4]])
    return np.asarray(segs, float).reshape(-1, 4)


def point_segment_distances(xy: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(N, M) Euclidean distance (m) of every point to every segment."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    a, b = segs[:, :2], segs[:, 2:]
    ab = b - a  # (M, 2)
    len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    ap = xy[:, None, :] - a[None, :, :]  # (N, M, 2)
    u = np.clip(np.einsum("nmj,mj->nm", ap, ab) / len2, 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(xy[:, None, :] - closest, axis=2)


def _inside_objects(xy: np.ndarray, fp: FloorPlan) -> np.ndarray:
    inside = np.zeros(len(xy), bool)
    for _kind, (cx, cy), (w, h), yaw in fp.objects:
        c, s = np.cos(yaw), np.sin(yaw)
        d = xy - np.array([cx, cy])
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        inside |= (np.abs(lx) <= w / 2) & (np.abs(ly) <= h / 2)
    return inside


def nearest_structure_distance(xy: np.ndarray, fp: FloorPlan, chunk: int = 20000) -> np.ndarray:
    """(N,) distance (m) of each point to the nearest wall or object outline (0 inside an object)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    segs = wall_segments(fp)
    if len(segs) == 0 or len(xy) == 0:
        return np.full(len(xy), np.inf)
    out = np.empty(len(xy))
    for i in range(0, len(xy), chunk):  # bounded memory: N x M x 2 floats per chunk
        out[i : i + chunk] = point_segment_distances(xy[i : i + chunk], segs).min(axis=1)
    out[_inside_objects(xy, fp)] = 0.0
    return out


def distance_stats(xy: np.ndarray, fp: FloorPlan, ghost_m: float = GHOST_DISTANCE_M) -> dict[str, float]:
    """Point-to-nearest-wall/object statistics: median, p90, mean (m) and the share of points
    farther than ``ghost_m`` (ghost and clutter rate, 0..1)."""
    d = nearest_structure_distance(xy, fp)
    if d.size == 0:
        return {
            "n_points": 0,
            "median_m": float("nan"),
            "p90_m": float("nan"),
            "mean_m": float("nan"),
            "ghost_rate": float("nan"),
        }
    return {
        "n_points": int(d.size),
        "median_m": float(np.median(d)),
        "p90_m": float(np.percentile(d, 90)),
        "mean_m": float(np.mean(d)),
        "ghost_rate": float(np.mean(d > ghost_m)),
        "ghost_threshold_m": ghost_m,
    }


def fit_line_ransac(
    xy: np.ndarray,
    inlier_m: float = 0.05,
    iterations: int = 200,
    seed: int = 0,
    prior_direction: np.ndarray | None = None,
    max_angle_deg: float = 90.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC line fit, refined by total least squares (SVD) on the inliers.

    Args:
        xy: (N, 2) points (m), N >= 2.
        inlier_m: inlier distance to the line (m).
        prior_direction: (2,) unit vector; hypotheses more than ``max_angle_deg`` away from it
            are not considered (a wall's points do not run across it).

    Returns:
        (centroid (2,), unit direction (2,), inlier mask (N,)).
    """
    xy = np.asarray(xy, float)
    rng = np.random.default_rng(seed)
    n = len(xy)
    best = np.ones(n, bool) if n <= 2 else np.zeros(n, bool)
    best_count = -1
    cos_max = np.cos(np.radians(max_angle_deg))
    if n > 2:
        for _ in range(iterations):
            i, j = rng.choice(n, 2, replace=False)
            d = xy[j] - xy[i]
            norm = np.hypot(*d)
            if norm < 1e-9:
                continue
            if prior_direction is not None and abs(d @ prior_direction) / norm < cos_max:
                continue
            normal = np.array([-d[1], d[0]]) / norm
            inl = np.abs((xy - xy[i]) @ normal) < inlier_m
            if (c := int(inl.sum())) > best_count:
                best, best_count = inl, c
    if not best.any():  # no hypothesis within the allowed angle
        return np.full(2, np.nan), np.full(2, np.nan), best
    centroid, direction = _tls_line(xy[best])
    return centroid, direction, best


def _tls_line(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (2,), unit direction (2,)) of the total least squares line through ``pts`` (N, 2)."""
    centroid = pts.mean(axis=0)
    return centroid, np.linalg.svd(pts - centroid, full_matrices=False)[2][0]


def _slope_deg(direction: np.ndarray, u: np.ndarray) -> float:
    """Signed angle (deg) from a wall's unit direction ``u`` to a line's ``direction`` (either sense)."""
    if direction @ u < 0:
        direction = -direction
    return float(np.degrees(np.arctan2(u[0] * direction[1] - u[1] * direction[0], u @ direction)))


@dataclass(frozen=True)
class WallFitConfig:
    band_m: float = (
        0.75  # points within this distance of a wall (and nearer to it than to any other) are its candidates
    )
    inlier_m: float = 0.1
    min_points: int = 10
    min_length_m: float = 0.5  # shorter walls are not fitted (slope is meaningless)
    iterations: int = 200
    max_angle_deg: float = 20.0  # RANSAC hypotheses within this angle of the wall (the paper's errors are < 3 deg)
    min_extent_frac: float = 0.3  # the inliers must cover this share of the wall's length (in coverage_bin_m bins)
    coverage_bin_m: float = 0.25  # bin along a wall for its coverage: a quarter of a door opening
    far_wall_min_cover_m: float = 1.0  # ... or a far wall's points a metre of it (in those bins)
    #: the extent-weighted slope figure counts the fits whose inliers span this much of their wall
    #: (m): over a shorter span the fit follows the smear of an object against the wall or of a
    #: corner, not the map's orientation (docs/tuning.md "Branch map10"; the back-end's own walls
    #: need 2 m too, ``ghosts.wall_min_length_m``, but this figure must not move with its tuning)
    slope_min_extent_m: float = 2.0


def _coverage(t: np.ndarray, length_m: float, bin_m: float) -> float:
    """Share of a wall's ``bin_m`` bins (positions ``t`` along it, m, 0..``length_m``) that hold
    a point."""
    n_bins = max(int(np.ceil(length_m / bin_m)), 1)
    return len(np.unique(np.clip(np.floor(t / bin_m), 0, n_bins - 1))) / n_bins


def wall_fits(xy: np.ndarray, fp: FloorPlan, config: WallFitConfig | None = None) -> list[dict[str, Any]]:
    """Per wall: RANSAC line fit of the map points near it, then slope error (deg, signed,
    counter-clockwise positive) and offset (m, signed along the wall's left normal, measured at
    the wall's midpoint).

    A wall with fewer than ``min_points`` candidates gets ``fitted: False``.
    """
    cfg = config or WallFitConfig()
    xy = np.asarray(xy, float).reshape(-1, 2)
    walls = wall_segments(fp, with_objects=False)
    out: list[dict[str, Any]] = []
    if len(walls) == 0:
        return out
    all_segs = wall_segments(fp)
    d_all = point_segment_distances(xy, all_segs) if len(xy) else np.zeros((0, len(all_segs)))
    owner = d_all.argmin(axis=1) if len(xy) else np.zeros(0, int)
    for k, seg in enumerate(walls):
        a, b = seg[:2], seg[2:]
        length = float(np.hypot(*(b - a)))
        u = (b - a) / max(length, 1e-12)
        normal = np.array([-u[1], u[0]])
        # candidates: near this wall, nearest to it, and within its extent (corners belong to both)
        t = (xy - a) @ u if len(xy) else np.zeros(0)
        cand = (owner == k) & (d_all[:, k] < cfg.band_m) & (t > 0) & (t < length) if len(xy) else np.zeros(0, bool)
        entry: dict[str, Any] = {
            "wall": k,
            "from": a.tolist(),
            "to": b.tolist(),
            "length_m": length,
            "n_candidates": int(cand.sum()),
        }
        if length < cfg.min_length_m or cand.sum() < cfg.min_points:
            why = (
                f"shorter than {cfg.min_length_m:g} m"
                if length < cfg.min_length_m
                else f"{int(cand.sum())} map points near it"
            )
            entry.update(fitted=False, reason=why)
            out.append(entry)
            continue
        centroid, direction, inl = fit_line_ransac(
            xy[cand], cfg.inlier_m, cfg.iterations, seed=k, prior_direction=u, max_angle_deg=cfg.max_angle_deg
        )
        if int(inl.sum()) < cfg.min_points:
            entry.update(
                fitted=False,
                reason=f"only {int(inl.sum())} points on a line within {cfg.max_angle_deg:g} deg of the wall",
            )
            out.append(entry)
            continue
        if direction @ u < 0:
            direction = -direction
        # a blob of points (a corner, an object against the wall) is not a wall line, nor is a
        # blob and a stray point or two far along the wall: the inliers must cover the wall
        extent = float(np.ptp((xy[cand][inl] - a) @ u))
        coverage = _coverage((xy[cand][inl] - a) @ u, length, cfg.coverage_bin_m)
        angle = float(np.degrees(np.arccos(np.clip(direction @ u, -1.0, 1.0))))
        if angle > cfg.max_angle_deg or coverage < cfg.min_extent_frac:
            why = (
                f"fitted line {angle:.0f} deg off the wall"
                if angle > cfg.max_angle_deg
                else f"points cover {coverage:.2f} of its {length:.2f} m"
            )
            entry.update(fitted=False, reason=why, n_inliers=int(inl.sum()))
            out.append(entry)
            continue
        slope_deg = _slope_deg(direction, u)
        # fitted line at the wall's midpoint: intersect the line with the normal through the midpoint
        mid = (a + b) / 2
        denom = direction @ u
        s = ((mid - centroid) @ u) / denom if abs(denom) > 1e-9 else 0.0
        on_line = centroid + s * direction
        offset_m = float((on_line - mid) @ normal)
        entry.update(
            fitted=True,
            slope_error_deg=slope_deg,
            offset_m=offset_m,
            n_inliers=int(inl.sum()),
            extent_m=extent,
            coverage=coverage,
        )
        out.append(entry)
    return out


#: a matched scatterer this near a floor-plan wall (m) is one of that wall's (the simulator puts
#: a wall's scatterers on its line; an object's stand off it by at least its half-size)
ON_WALL_M = 0.05


def judged_wall_slopes(
    xy: np.ndarray, scatterer_xy: np.ndarray, fp: FloorPlan, metric_fits: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """The wall slope judged without this module's fitter: per floor-plan wall, a total least
    squares line and a Theil-Sen line (across-wall offset against position along the wall)
    through every map point ``xy`` (N, 2, the points the simulator labels static structure)
    within the wall's extent whose matched scatterer (``scatterer_xy`` (N, 2), true world
    positions, NaN for none: :func:`radarslam.eval.map_labels.match_map_points`) lies on that
    wall, nearer to it than to any other wall or object, and within ``GHOST_DISTANCE_M`` of the
    point, the point not inside an object's footprint; no candidate band around the wall, no
    RANSAC, no inlier band. The summary averages the walls the metric counts (``metric_fits``,
    the :func:`wall_fits` of the same map: fitted, inliers spanning ``slope_min_extent_m``) with
    the metric's weights, so that the figures differ only by the points and the line through
    each wall."""
    cfg = WallFitConfig()
    xy = np.asarray(xy, float).reshape(-1, 2)
    at = np.asarray(scatterer_xy, float).reshape(-1, 2)
    walls = wall_segments(fp, with_objects=False)
    ok = np.isfinite(at).all(axis=1)
    # the labeller's cell is a beam width wide: a point smeared 0.5 m off the wall by an object
    # against it is still matched to the wall; the ghost share calls it off the plan, so does this
    near = ok & (np.hypot(*(xy - np.where(ok[:, None], at, 0.0)).T) < GHOST_DISTANCE_M)
    # a point inside an object's footprint is not where the wall behind the object is
    near &= ~_inside_objects(xy, fp)
    owner = np.full(len(at), -1)
    if ok.any() and len(walls):
        d = point_segment_distances(at[ok], wall_segments(fp))
        owner[np.nonzero(ok)[0]] = np.where(d.min(axis=1) < ON_WALL_M, d.argmin(axis=1), -1)
    fits: dict[int, dict[str, Any]] = {}
    for k, seg in enumerate(walls):
        a, b = seg[:2], seg[2:]
        length = max(float(np.hypot(*(b - a))), 1e-12)
        u = (b - a) / length
        t = (xy - a) @ u
        sel = (owner == k) & near & (t > 0) & (t < length)
        if sel.sum() < cfg.min_points:
            continue
        pts = xy[sel]
        slope = _slope_deg(_tls_line(pts)[1], u)
        across = (pts - a) @ np.array([-u[1], u[0]])
        fits[k] = {
            "wall": k,
            "n_points": int(sel.sum()),
            "extent_m": float(np.ptp(t[sel])),
            "slope_error_deg": slope,
            # the median of the pairwise slopes: a third of the points may be smear (an object's
            # against the wall, which the labeller's beam-wide cell gives the wall) and not move it
            "slope_error_deg_theil_sen": float(np.degrees(np.arctan(theilslopes(across, t[sel])[0]))),
        }
    counted = [
        f
        for f in (metric_fits or [])
        if f.get("fitted") and f["extent_m"] >= cfg.slope_min_extent_m and f["wall"] in fits
    ]
    weights = np.array([f["extent_m"] for f in counted])
    out: dict[str, Any] = {"walls_counted": len(counted), "walls": list(fits.values())}
    for key, name in (("slope_error_deg", "least_squares"), ("slope_error_deg_theil_sen", "theil_sen")):
        slopes = np.array([abs(fits[f["wall"]][key]) for f in counted])
        out[f"slope_error_deg_extent_weighted_abs_{name}"] = (
            float(np.average(slopes, weights=weights)) if counted else None
        )
    return out


#: walls this far from the start (m) are the "far walls" of issue 17: heading drift shows there
FAR_WALL_DISTANCE_M = 20.0


def far_wall_offsets(
    xy: np.ndarray,
    fp: FloorPlan,
    start_xy: np.ndarray,
    min_distance_m: float = FAR_WALL_DISTANCE_M,
    config: WallFitConfig | None = None,
) -> list[dict[str, Any]]:
    """Per floor-plan wall with at least ``min_points`` map points farther than ``min_distance_m``
    from ``start_xy``: the median signed offset (m, along the wall's left normal) of those points,
    the ones nearer to this wall than to any other wall or object and within ``band_m`` of it.
    As in :func:`wall_fits`, a blob is no wall: in ``coverage_bin_m`` bins the points must cover
    ``min_extent_frac`` of the wall, or ``far_wall_min_cover_m`` of a longer one, whose far part
    may be partly in range only (a recess's short wall seen edge-on from the corridor holds only
    a corner's smear, a long wall at the edge of the range a clump of points smeared off it)."""
    cfg = config or WallFitConfig()
    xy = np.asarray(xy, float).reshape(-1, 2)
    walls = wall_segments(fp, with_objects=False)
    if len(walls) == 0 or len(xy) == 0:
        return []
    far = np.hypot(*(xy - np.asarray(start_xy, float)).T) >= min_distance_m
    d_all = point_segment_distances(xy, wall_segments(fp))
    owner = d_all.argmin(axis=1)
    out = []
    for k, seg in enumerate(walls):
        a, b = seg[:2], seg[2:]
        length = float(np.hypot(*(b - a)))
        u = (b - a) / max(length, 1e-12)
        t = (xy - a) @ u
        sel = far & (owner == k) & (d_all[:, k] < cfg.band_m) & (t > 0) & (t < length)
        if sel.sum() < cfg.min_points:
            continue
        covered_m = len(np.unique(np.floor(t[sel] / cfg.coverage_bin_m))) * cfg.coverage_bin_m
        if covered_m < min(cfg.far_wall_min_cover_m, cfg.min_extent_frac * length):
            continue
        offset = float(np.median((xy[sel] - a) @ np.array([-u[1], u[0]])))
        out.append(
            {
                "wall": k,
                "from": a.tolist(),
                "to": b.tolist(),
                "n_points": int(sel.sum()),
                "offset_m": offset,
                "covered_m": covered_m,
            }
        )
    return out


def map_quality(
    xy: np.ndarray, fp: FloorPlan, wall_config: WallFitConfig | None = None, start_xy: np.ndarray | None = None
) -> dict[str, Any]:
    """All map metrics of world-frame points ``xy`` (N, 2) against the floor plan; with the
    trajectory's start ``start_xy``, the far walls' offsets too."""
    cfg = wall_config or WallFitConfig()
    fits = wall_fits(xy, fp, cfg)
    fitted = [f for f in fits if f.get("fitted")]
    slopes = np.array([abs(f["slope_error_deg"]) for f in fitted])
    offsets = np.array([abs(f["offset_m"]) for f in fitted])
    lengths = np.array([f["length_m"] for f in fitted])
    extents = np.array([f["extent_m"] for f in fitted])
    long_fit = extents >= cfg.slope_min_extent_m
    return {
        # length-weighted: a 1 m door jamb must not weigh as much as a 20 m corridor wall
        "slope_error_deg_weighted_abs": float(np.average(slopes, weights=lengths)) if slopes.size else None,
        # weighted by the span of wall the map shows, over the fits that span slope_min_extent_m
        "slope_error_deg_extent_weighted_abs": (
            float(np.average(slopes[long_fit], weights=extents[long_fit])) if long_fit.any() else None
        ),
        "slope_walls_counted": int(long_fit.sum()),
        "slope_min_extent_m": cfg.slope_min_extent_m,
        "walls": fits,
        "walls_fitted": len(fitted),
        "walls_total": len(fits),
        "slope_error_deg_mean_abs": float(slopes.mean()) if slopes.size else None,
        "slope_error_deg_max_abs": float(slopes.max()) if slopes.size else None,
        "offset_m_mean_abs": float(offsets.mean()) if offsets.size else None,
        "offset_m_max_abs": float(offsets.max()) if offsets.size else None,
        "distance": distance_stats(xy, fp),
        "far_walls": None if start_xy is None else far_wall_offsets(xy, fp, start_xy, config=cfg),
    }


@dataclass
class MoverRemovalCounts:
    """Confusion counts of the front-end's mover removal against simulator labels.

    Positive class: a detection of a mover. "Removed" = the front-end marked it not stationary.
    Detections with no scatterer within the match radius (noise, sidelobes) are counted apart.
    """

    tp: int = 0  # mover detection, removed
    fp: int = 0  # static detection, removed
    fn: int = 0  # mover detection, kept
    tn: int = 0  # static detection, kept
    unmatched: int = 0

    def add(self, other: "MoverRemovalCounts") -> "MoverRemovalCounts":
        return MoverRemovalCounts(
            *(getattr(self, f) + getattr(other, f) for f in ("tp", "fp", "fn", "tn", "unmatched"))
        )

    def as_dict(self) -> dict[str, Any]:
        prec = self.tp / (self.tp + self.fp) if self.tp + self.fp else None
        rec = self.tp / (self.tp + self.fn) if self.tp + self.fn else None
        return {
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "tn": self.tn,
            "unmatched": self.unmatched,
            "precision": prec,
            "recall": rec,
        }


def score_mover_removal(points: np.ndarray, scatterers: np.ndarray, match_radius_m: float = 0.3) -> MoverRemovalCounts:
    """Score one frame: each detected point (POINT_DTYPE, radar frame) takes the label of the
    nearest simulated scatterer (SCATTERER_DTYPE, same frame, same mode when available) within
    ``match_radius_m``.
    """
    from scipy.spatial import cKDTree

    counts = MoverRemovalCounts()
    if points is None or len(points) == 0 or scatterers is None or len(scatterers) == 0:
        counts.unmatched = 0 if points is None else len(points)
        return counts
    p_modes = points["mode"]
    s_modes = scatterers["mode"]
    for mode in np.unique(p_modes):
        pm = points[p_modes == mode]
        # "both" points were seen by both modes: match against every scatterer
        sm = scatterers if mode == "both" or not np.any(s_modes == mode) else scatterers[s_modes == mode]
        tree = cKDTree(np.column_stack([sm["x"], sm["y"]]))
        d, idx = tree.query(np.column_stack([pm["x"], pm["y"]]), distance_upper_bound=match_radius_m)
        ok = np.isfinite(d)
        counts.unmatched += int((~ok).sum())
        is_mover = sm["label"][idx[ok]] == LABEL_MOVER
        removed = ~pm["stationary"][ok]
        counts.tp += int((is_mover & removed).sum())
        counts.fn += int((is_mover & ~removed).sum())
        counts.fp += int((~is_mover & removed).sum())
        counts.tn += int((~is_mover & ~removed).sum())
    return counts
