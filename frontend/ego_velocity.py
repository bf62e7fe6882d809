"""Radar ego-velocity from the Doppler of stationary points: RANSAC, then least squares.

A stationary point in direction u (unit vector, radar frame) seen by a radar moving with
velocity v (radar frame) has radial velocity v_r = -v . u (receding > 0), DESIGN.md. In 2D,
u = (cos theta, sin theta); with ``use_z`` u is the 3D unit direction of (x, y, z) and the
minimal sample has 3 points. Works on points from any source (simulator, TI radar bag): only x,
y, (z) and radial_velocity are read.

Per-point residual model: sigma_i^2 = sigma_v,i^2 + (|v_perp,i| * angle_sigma)^2, the second
term being the v_r error an azimuth error causes (v_perp,i: the velocity across the point's
direction). The Doppler error sigma_v,i shrinks with the
point's SNR like the frequency-estimation bound, sigma_v,i = v_res * sqrt(floor^2 + k^2 / snr_i)
(``velocity_sigma_floor``, ``velocity_sigma_snr_factor``), or is ``velocity_sigma_factor * v_res``
where the source gives no SNR. Inliers have |r_i| < n_sigma * sigma_i. A strong reflector moving
across the beam (a person walking through the corridor) differs from the static world by only a
fraction of a Doppler bin, so an SNR-aware gate is what lets it be removed. Straight ahead even
that fails (a purely tangential mover has the static Doppler there): :class:`MoverMemory` carries
the clear movers of the last few frames over to the next ones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .config import EgoVelocityConfig

log = logging.getLogger(__name__)


@dataclass
class EgoVelocityResult:
    """Result of :func:`estimate_ego_velocity`.

    Attributes:
        velocity_mps: (2,) (v_x, v_y) or (3,) with use_z, radar frame, m/s; NaN when no fit.
        cov: (2, 2) / (3, 3) covariance of velocity_mps, (m/s)^2, from the inlier residuals.
        inliers: (N,) bool, the points consistent with the fit (stationary).
        inlier_share: inliers / points with a finite radial velocity.
        residual_rms_mps: RMS of the inlier residuals, m/s.
        accepted: False when too few inliers, too low a share or ill-conditioned directions.
        condition: cond(A^T A) of the inlier directions.
        reason: why it was rejected ("" when accepted).
    """

    velocity_mps: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray
    inlier_share: float
    residual_rms_mps: float
    accepted: bool
    condition: float = float("nan")
    n_points: int = 0
    reason: str = ""
    threshold_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))


def directions(points: np.ndarray, use_z: bool = False) -> np.ndarray:
    """(N, 2|3) unit directions of the points (radar frame)."""
    cols = [points["x"], points["y"]] + ([points["z"]] if use_z else [])
    u = np.column_stack(cols).astype(float)
    n = np.linalg.norm(u, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return u / n


def doppler_sigma(
    points: np.ndarray, velocity_resolution_mps: float, config: EgoVelocityConfig | None = None
) -> np.ndarray:
    """(N,) per-point radial-velocity standard deviation (m/s) from the SNR (see module doc)."""
    cfg = config or EgoVelocityConfig()
    snr = 10.0 ** (np.asarray(points["snr_db"], dtype=float) / 10.0)
    s = np.sqrt(cfg.velocity_sigma_floor**2 + cfg.velocity_sigma_snr_factor**2 / np.maximum(snr, 1e-3))
    s = np.where(np.isfinite(snr), s, cfg.velocity_sigma_factor)
    return s * velocity_resolution_mps


def _thresholds(cfg: EgoVelocityConfig, v: np.ndarray, sv: np.ndarray, asig: float, U: np.ndarray) -> np.ndarray:
    """(n,) or (n, H) inlier gates for velocity hypotheses v (p,) or (H, p).

    The angle term uses the velocity component across each point's direction,
    |v - (v . u) u| (= |v_x sin theta - v_y cos theta| in 2D): straight ahead of a radar driving
    forward an azimuth error does not change v_r.
    """
    V = np.atleast_2d(v)  # (H, p)
    along = U @ V.T  # (n, H)
    across2 = np.maximum((V * V).sum(axis=1)[None, :] - along * along, 0.0)
    thr = cfg.n_sigma * np.sqrt(sv[:, None] ** 2 + across2 * asig * asig)
    return thr[:, 0] if np.ndim(v) == 1 else thr


def _lstsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(p,) least-squares solution of A v = b, A (n, p) with n >= p. For p = 2 the normal
    equations in closed form (a fraction of the SVD solver's cost) when their determinant is
    far from 0 (1 / condition number above 1e-10); otherwise the SVD solver."""
    if A.shape[1] == 2:
        N = A.T @ A
        c = A.T @ b
        det = N[0, 0] * N[1, 1] - N[0, 1] * N[1, 0]
        tr = N[0, 0] + N[1, 1]
        if det > 1e-10 * tr * tr:
            return np.array([N[1, 1] * c[0] - N[0, 1] * c[1], N[0, 0] * c[1] - N[1, 0] * c[0]]) / det
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _smallest_keys(keys: np.ndarray, p: int) -> np.ndarray:
    """(I, p) column indices of the p smallest entries of each row of ``keys`` (I, n), smallest
    first: the set ``np.argpartition(keys, p - 1)[:, :p]`` holds (the same order for p = 2), by
    p argmin passes, several times faster for p << n. Overwrites ``keys``."""
    rows = np.arange(keys.shape[0])
    out = np.empty((keys.shape[0], p), dtype=np.intp)
    for j in range(p):
        out[:, j] = keys.argmin(axis=1)
        keys[rows, out[:, j]] = np.inf
    return out


def estimate_ego_velocity(
    points: np.ndarray,
    *,
    velocity_resolution_mps: float = 0.315,
    angle_sigma_rad: float = np.radians(1.0),
    hint: np.ndarray | None = None,
    use_z: bool = False,
    config: EgoVelocityConfig | None = None,
) -> EgoVelocityResult:
    """Ego-velocity of the radar from one scan (POINT_DTYPE array, radar frame).

    Args:
        points: (N,) POINT_DTYPE; points with a NaN radial velocity are ignored.
        velocity_resolution_mps: Doppler bin size of the source (m/s); sets the inlier gate.
        angle_sigma_rad: azimuth error of the source (rad); adds |v| * sigma to the gate.
        hint: (2,)/(3,) predicted radar velocity (e.g. from odometry), m/s. It is tried as a
            hypothesis and hypotheses farther than ``hint_gate_mps`` from it are discarded, which
            keeps the consensus on the static world when movers dominate.
        use_z: 3D directions and a (3,) velocity (3-point RANSAC).
    """
    cfg = config or EgoVelocityConfig()
    p = 3 if use_z else 2
    n_all = int(points.size)
    inl_all = np.zeros(n_all, dtype=bool)
    nan_v = np.full(p, np.nan)
    nan_c = np.full((p, p), np.nan)

    def reject(reason: str, v=nan_v, cov=nan_c, inl=inl_all, share=0.0, rms=float("nan"), cond=float("nan"), thr=None):
        log.debug("ego-velocity fit rejected: %s", reason)
        return EgoVelocityResult(
            v, cov, inl, share, rms, False, cond, n_all, reason, np.zeros(n_all) if thr is None else thr
        )

    if n_all == 0:
        return reject("no points")
    vr_all = np.asarray(points["radial_velocity"], dtype=float)
    U_all = directions(points, use_z)
    valid = np.isfinite(vr_all) & np.all(np.isfinite(U_all), axis=1)
    idx = np.nonzero(valid)[0]
    n = idx.size
    if n < max(p, cfg.min_inliers):
        return reject(f"{n} points with Doppler (< {max(p, cfg.min_inliers)})")
    A = -U_all[idx]  # v_r = A v
    b = vr_all[idx]
    rng = np.random.default_rng(cfg.seed)
    hint_v = None if hint is None else np.asarray(hint, dtype=float)[:p]

    hyps, good = _hypotheses(A, b, p, cfg.ransac_iterations, rng)
    if hint_v is not None:
        hyps = np.vstack([hint_v[None, :], hyps])
        near = np.linalg.norm(hyps - hint_v[None, :], axis=1) <= cfg.hint_gate_mps
        hyps = hyps[near]
    if hyps.shape[0] == 0:
        if not good.any():
            return reject("ill-conditioned directions (every minimal sample is degenerate)")
        return reject(f"no RANSAC hypothesis within {cfg.hint_gate_mps} m/s of the hint")
    res = np.abs(A @ hyps.T - b[:, None])  # (n, H)
    sv = doppler_sigma(points[idx], velocity_resolution_mps, cfg)  # (n,)
    thr_h = _thresholds(cfg, hyps, sv, angle_sigma_rad, -A)  # (n, H)
    # MSAC score: truncated squared residuals (lower is better)
    score = np.minimum(res / thr_h, 1.0) ** 2
    best = int(np.argmin(score.sum(axis=0)))
    v, inl = _refine_on_consensus(
        A, b, hyps[best], res[:, best] < thr_h[:, best], thr_h[:, best], sv, angle_sigma_rad, hint_v, cfg
    )
    thr = _thresholds(cfg, v, sv, angle_sigma_rad, -A)
    n_in = int(inl.sum())
    share = n_in / n
    inl_all[idx[inl]] = True
    thr_all = np.zeros(n_all)
    thr_all[idx] = thr
    if n_in < max(p + 1, cfg.min_inliers):
        return reject(f"{n_in} inliers (< {max(p + 1, cfg.min_inliers)})", v, nan_c, inl_all, share, thr=thr_all)
    r = A[inl] @ v - b[inl]
    rms = float(np.sqrt(np.mean(r * r)))
    cov, cond = _fit_covariance(A[inl], r, thr[inl], cfg)
    if cov is None:
        cov = nan_c
    if cond > cfg.max_condition:
        return reject(f"ill-conditioned directions (cond {cond:.3g})", v, cov, inl_all, share, rms, cond, thr_all)
    if share < cfg.min_inlier_share:
        return reject(f"inlier share {share:.2f} < {cfg.min_inlier_share}", v, cov, inl_all, share, rms, cond, thr_all)
    return EgoVelocityResult(v, cov, inl_all, share, rms, True, cond, n_all, "", thr_all)


#: |det| of a minimal sample's direction matrix below which the sample is degenerate (two
#: points at nearly the same azimuth determine no 2D velocity)
MIN_SAMPLE_DET = 1e-3


def _hypotheses(A: np.ndarray, b: np.ndarray, p: int, n_it: int, rng: np.random.Generator):
    """RANSAC hypotheses from ``n_it`` minimal samples of the rows of ``v_r = A v``, solved all at
    once; returns (hypotheses (H, p), mask of the non-degenerate samples (n_it,))."""
    n = A.shape[0]
    # minimal samples without repeats: the p smallest of random keys per row
    samples = _smallest_keys(rng.random((n_it, n)), p) if n > p else np.tile(np.arange(n), (n_it, 1))
    As = A[samples]  # (I, p, p)
    bs = b[samples]  # (I, p)
    if p == 2:  # Cramer's rule: the batched LAPACK calls cost more than the 2 x 2 algebra
        det = As[:, 0, 0] * As[:, 1, 1] - As[:, 0, 1] * As[:, 1, 0]
        good = np.abs(det) > MIN_SAMPLE_DET
        a, d_ = As[good], det[good]
        bg = bs[good]
        hyps = (
            np.stack(
                [a[:, 1, 1] * bg[:, 0] - a[:, 0, 1] * bg[:, 1], a[:, 0, 0] * bg[:, 1] - a[:, 1, 0] * bg[:, 0]], axis=1
            )
            / d_[:, None]
        )
    else:
        det = np.linalg.det(As)
        good = np.abs(det) > MIN_SAMPLE_DET
        hyps = np.linalg.solve(As[good], bs[good][..., None])[..., 0] if good.any() else np.zeros((0, p))
    return hyps, good


#: gated least-squares passes before the reweighted (biweight) ones
N_GATED_PASSES = 3


def _refine_on_consensus(A, b, v, inl, thr, sv, angle_sigma_rad, hint_v, cfg):
    """Least squares on the consensus (weighted by 1 / sigma), re-gated, then Tukey-reweighted;
    returns (velocity, inlier mask)."""
    p = A.shape[1]
    for it in range(N_GATED_PASSES + cfg.robust_iterations):
        if inl.sum() < p:
            break
        row = 1.0 / thr[inl]  # row weight 1 / sigma (the gate is n_sigma sigma)
        if it >= N_GATED_PASSES:
            # then Tukey's biweight on z = r / (c sigma): points near the gate (a tail the hard
            # gate lets in, mostly one-sided: cells whose azimuth is pulled towards boresight
            # read |v_r| low) count less than the bulk; row factor sqrt((1 - z^2)^2)
            z = (A[inl] @ v - b[inl]) / thr[inl] * (cfg.n_sigma / cfg.biweight_c)
            row = row * (1.0 - np.minimum(z * z, 1.0))
        v = _lstsq(A[inl] * row[:, None], b[inl] * row)
        if hint_v is not None and np.linalg.norm(v - hint_v) > cfg.hint_gate_mps:
            break
        thr = _thresholds(cfg, v, sv, angle_sigma_rad, -A)
        new = np.abs(A @ v - b) < thr
        if it < N_GATED_PASSES and np.array_equal(new, inl):
            # the gated fit has settled: go on to the reweighted steps (or stop without them)
            if cfg.robust_iterations == 0:
                break
        inl = new
    return v, inl


def _fit_covariance(Ai: np.ndarray, r: np.ndarray, thr_in: np.ndarray, cfg) -> tuple[np.ndarray | None, float]:
    """Covariance of the weighted fit on the inlier rows ``Ai`` with residuals ``r`` and gates
    ``thr_in``, and the condition number of ``Ai^T Ai``; covariance None when singular.

    Scaled by the residuals (the weights fix only the shape). With the biweight it is Huber's
    M-estimator covariance (Robust Statistics, 1981, 7.10): K^2 [sum psi^2 / (n - p)] /
    mean(psi')^2 (A~^T A~)^-1 in the standardised residuals u = r / sigma, psi(u) = u (1 -
    (u/c)^2)^2, c = biweight_c (plain least squares: psi = u, K = 1). Without it the biweight's
    variance loss against least squares goes unreported.
    """
    n_in, p = Ai.shape
    w = 1.0 / thr_in
    Aw = Ai * w[:, None]
    N = Aw.T @ Aw
    ev = np.linalg.eigvalsh(Ai.T @ Ai)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    u = r * w * cfg.n_sigma  # in sigma units (the gate is n_sigma sigma)
    if cfg.robust_iterations:
        t = np.minimum((u / cfg.biweight_c) ** 2, 1.0)
        psi = u * (1.0 - t) ** 2
        dpsi = (1.0 - t) * (1.0 - 5.0 * t)
    else:
        psi, dpsi = u, np.ones_like(u)
    m1 = max(float(np.mean(dpsi)), 0.1)  # (most points near the gate: a conservative floor)
    K = 1.0 + p / n_in * float(np.var(dpsi)) / (m1 * m1)
    sigma2 = K * K * float(psi @ psi) / max(n_in - p, 1) / (m1 * m1) / cfg.n_sigma**2
    return (sigma2 * np.linalg.inv(N) if ev[0] > 0 else None), cond


def classify_stationary(
    points: np.ndarray,
    velocity_mps: np.ndarray,
    *,
    velocity_resolution_mps: float = 0.315,
    angle_sigma_rad: float = np.radians(1.0),
    use_z: bool = False,
    config: EgoVelocityConfig | None = None,
) -> np.ndarray:
    """(N,) True where a point's Doppler agrees with a static world seen at ``velocity_mps``
    (same per-point gate as :func:`estimate_ego_velocity`).

    Points without Doppler (NaN) are kept as stationary (nothing says they move).
    """
    v = np.asarray(velocity_mps, dtype=float)
    r = np.abs(-directions(points, use_z) @ v - points["radial_velocity"])
    thr = inlier_gates(
        points,
        v,
        velocity_resolution_mps=velocity_resolution_mps,
        angle_sigma_rad=angle_sigma_rad,
        use_z=use_z,
        config=config,
    )
    return ~(r >= thr)


def inlier_gates(
    points: np.ndarray,
    velocity_mps: np.ndarray,
    *,
    velocity_resolution_mps: float = 0.315,
    angle_sigma_rad: float = np.radians(1.0),
    use_z: bool = False,
    config: EgoVelocityConfig | None = None,
) -> np.ndarray:
    """(N,) per-point inlier gate (m/s) on |v_r - v_r,static| for a radar moving at ``velocity_mps``."""
    cfg = config or EgoVelocityConfig()
    v = np.asarray(velocity_mps, dtype=float)
    return _thresholds(
        cfg, v, doppler_sigma(points, velocity_resolution_mps, cfg), angle_sigma_rad, directions(points, use_z)
    )


def grow_movers(
    points: np.ndarray, stationary: np.ndarray, velocity_mps: np.ndarray, radius_m: float, use_z: bool = False
) -> np.ndarray:
    """(N,) stationary flags after region growing from the clearly moving points.

    A stationary-classified point within ``radius_m`` of a moving point is re-labelled moving
    when its residual r = v_r - v_r,static is closer to that neighbour's residual than to 0, i.e.
    it fits the neighbour's (the same object's) motion better than the static world. Static
    points next to a mover keep r ~ 0 and stay; one pass, no chaining through re-labelled points.
    """
    from scipy.spatial import cKDTree

    st = np.asarray(stationary, dtype=bool).copy()
    if radius_m <= 0 or st.all() or not st.any():
        return st
    res = points["radial_velocity"] + directions(points, use_z) @ np.asarray(velocity_mps, dtype=float)
    xy = np.column_stack([points["x"], points["y"]])
    moving = np.nonzero(~st & np.isfinite(res))[0]
    tree = cKDTree(xy[moving])
    cand = np.nonzero(st & np.isfinite(res))[0]
    for i, nb in zip(cand, tree.query_ball_point(xy[cand], r=radius_m)):
        if nb:
            r_nb = res[moving[nb]]
            if np.any(np.abs(res[i] - r_nb) < np.abs(res[i])):
                st[i] = False
    return st


class MoverMemory:
    """The movers of the last ``memory_s`` seconds: the front-end's only state (a temporal cue).

    One frame's Doppler cannot tell a mover whose motion is across the line of sight from the
    static world (a person crossing straight ahead of the radar has the Doppler of a static point
    there). Such a point is moving when the same place held a clear mover a moment ago: a point
    the Doppler calls static is re-labelled moving when within ``radius_m`` of it lie movers of
    the last ``memory_s`` seconds (ego-motion compensated, translation only), one of them clear
    (residual beyond ``seed_gates`` inlier gates), and its residual r is closer to the movers'
    residual extrapolated to now (a weighted least-squares line in time: a mover's residual drifts
    as its azimuth changes) than to 0, or within its own gate of it. Static points next to a
    clearly moving object keep r ~ 0 against the mover's r and stay static. Only Doppler-labelled movers
    are remembered, never re-labelled ones, so a label cannot chain along a wall and expires
    ``memory_s`` after the last Doppler evidence.

    State (radar frame of the last frame): xy (K, 2) m, residual (K,) m/s, gate (K,) m/s,
    clear (K,) bool, t (K,) s; t_last_s the last frame time.
    """

    def __init__(self, memory_s: float, radius_m: float, seed_gates: float):
        self.memory_s = float(memory_s)
        self.radius_m = float(radius_m)
        self.seed_gates = float(seed_gates)
        self.reset()

    def reset(self) -> None:
        self.xy = np.zeros((0, 2))
        self.residual = np.zeros(0)
        self.clear = np.zeros(0, dtype=bool)
        self.t = np.zeros(0)
        self.gate = np.zeros(0)
        self.t_last_s: float | None = None

    def update(
        self,
        points: np.ndarray,
        stationary: np.ndarray,
        velocity_mps: np.ndarray,
        threshold_mps: np.ndarray,
        t_s: float,
    ) -> np.ndarray:
        """(N,) stationary flags after the temporal cue; remembers this frame's Doppler movers.

        Args:
            points: (N,) POINT_DTYPE, radar frame at ``t_s``; stationary: (N,) Doppler labels.
            velocity_mps: (2,) radar velocity (radar frame) used for the labels and to move the
                memory into this frame; threshold_mps: (N,) each point's inlier gate (m/s).
            t_s: frame time (s). A gap outside (0, memory_s] empties the memory first.
        """
        from scipy.spatial import cKDTree

        st = np.asarray(stationary, dtype=bool).copy()
        v = np.asarray(velocity_mps, dtype=float)[:2]
        res = points["radial_velocity"] + directions(points) @ v
        thr = np.asarray(threshold_mps, dtype=float)
        xy = np.column_stack([points["x"], points["y"]])
        if self.t_last_s is None or not (0.0 < t_s - self.t_last_s <= self.memory_s):
            self.reset()
        else:
            self.xy = self.xy - v * (t_s - self.t_last_s)  # static world seen from the new pose
            keep = t_s - self.t <= self.memory_s + 1e-9
            self.xy, self.residual, self.clear, self.t, self.gate = (
                self.xy[keep],
                self.residual[keep],
                self.clear[keep],
                self.t[keep],
                self.gate[keep],
            )
        if self.t.size and self.clear.any():
            cand = np.nonzero(st & np.isfinite(res))[0]
            for j, nb in zip(cand, cKDTree(self.xy).query_ball_point(xy[cand], r=self.radius_m)):
                nb = np.asarray(nb, dtype=int)
                if nb.size == 0 or not self.clear[nb].any():
                    continue
                r_now = _extrapolate(self.t[nb] - t_s, self.residual[nb], self.gate[nb])
                if abs(res[j] - r_now) < max(abs(res[j]), thr[j]):
                    st[j] = False
        moving = np.nonzero(~np.asarray(stationary, dtype=bool) & np.isfinite(res))[0]
        self.xy = np.vstack([self.xy, xy[moving]])
        self.residual = np.concatenate([self.residual, res[moving]])
        self.clear = np.concatenate([self.clear, np.abs(res[moving]) > self.seed_gates * thr[moving]])
        self.t = np.concatenate([self.t, np.full(moving.size, float(t_s))])
        self.gate = np.concatenate([self.gate, thr[moving]])
        self.t_last_s = float(t_s)
        return st


def _extrapolate(dt_s: np.ndarray, r: np.ndarray, gate: np.ndarray) -> float:
    """Weighted least-squares line r(dt) at dt = 0 (the weighted mean when all dt are equal);
    weights 1 / gate^2, so that the sharp high-SNR residuals lead."""
    w = 1.0 / np.maximum(gate, 1e-9) ** 2
    if np.ptp(dt_s) <= 0:
        return float(np.sum(w * r) / w.sum())
    return float(np.polyfit(dt_s, r, 1, w=np.sqrt(w))[1])
