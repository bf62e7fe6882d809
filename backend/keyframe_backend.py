"""The keyframe back-end: one object that turns keyframes (a local scan and the EKF increment
since the previous keyframe) into an optimised pose graph.

It owns the graph, the scan-to-map registration, the acceptance gate against the EKF, the
choice of each registration factor's anchor, the yaw-rate bias filter and the loop closer with
its cooldown and deferral (kiss-icp's split: this is the core, :class:`SlamPipeline` the runner
that feeds it). ``add_keyframe(keyframe, increment) -> KeyframeOutcome`` once per keyframe,
then ``finish() -> (poses, info)``. Its collaborators (registration, loop closer, graph) can be
passed in, so that a recorded run can be replayed through the same decisions
(bench/bench_graph.py).

The decisions are module functions, testable on synthetic factors: :func:`reject_reason` (the
gate), :func:`registration_anchor`, :func:`split_closures` (deferral) and :class:`Cooldown`.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from radarslam.backend.config import PipelineConfig, RegistrationConfig
from radarslam.backend.graph import KeyframeGraph
from radarslam.backend.keyframes import Keyframe
from radarslam.backend.loop_closure import LoopCloser, LoopClosure, select_closures
from radarslam.backend.profiling import CallProfile
from radarslam.backend.registration import RegistrationResult, ScanToMapRegistration
from radarslam.backend.scan_filter import OlderScans, ScanSensor, keep_outside_free_space
from radarslam.backend.yaw_bias import YawRateBiasFilter
from radarslam.geometry import between, compose, wrap_angle

#: the registration status of the first keyframe (it starts the map; no factor)
FIRST = "first"
#: accepted registrations; every other status but FIRST names why there is no registration factor
ACCEPTED = "accepted"


@dataclass
class KeyframeOutcome:
    """What the back-end was given for one keyframe and what it decided."""

    index: int
    #: the EKF increment (delta (3,), cov (3, 3)) from the previous keyframe, as given (None: first)
    increment: tuple[np.ndarray, np.ndarray] | None
    #: FIRST, ACCEPTED, "too_few_points", "empty_map" or the gate's reject reason
    registration_status: str
    #: the scan-to-map result and the guess it started from (None when not registered)
    registration: RegistrationResult | None = None
    registration_guess: np.ndarray | None = None
    #: the keyframe the registration factor starts from (None: no registration factor)
    anchor: int | None = None
    #: the registration factor's measured pose of this keyframe in the anchor's frame and its
    #: covariance, as they entered the graph (None: no registration factor)
    factor_delta: np.ndarray | None = None
    factor_cov: np.ndarray | None = None
    #: every verified closure candidate of this keyframe, and those that entered the graph / were deferred
    verified: list[LoopClosure] = field(default_factory=list)
    closures: list[LoopClosure] = field(default_factory=list)
    deferred: list[LoopClosure] = field(default_factory=list)


def reject_reason(res: RegistrationResult, config: RegistrationConfig, delta_ekf, cov_ekf, T_reg_prev) -> str | None:
    """None when the registration is accepted, else the reason (counted in the summary).

    The gate against the EKF: the step ``between(T_reg_prev, res.pose)`` against the EKF
    increment ``delta_ekf``, Mahalanobis with the sum of both covariances, chi-square 3 dof."""
    if not res.converged or not np.all(np.isfinite(res.pose)) or not np.all(np.isfinite(res.cov)):
        return "not_converged"
    if res.n_inliers < config.min_inliers:
        return "overlap"
    if res.fitness < config.min_fitness:
        return "fitness"
    d = between(delta_ekf, between(T_reg_prev, res.pose))
    d[2] = float(wrap_angle(d[2]))
    S = cov_ekf + res.cov
    try:
        d2 = float(d @ np.linalg.solve(S, d))
    except np.linalg.LinAlgError:
        return "not_converged"
    if d2 > config.gate_chi2:
        return "ekf_gate"
    return None


def registration_anchor(
    k: int, accepted: dict[int, np.ndarray], lag: int, pose: np.ndarray, max_rotation_rad: float
) -> int | None:
    """The earlier keyframe a registration factor of keyframe k starts from: the accepted
    registration ``lag`` keyframes back (or the nearest accepted one between lag and 2 lag
    back). Scan-to-map poses share the map frame, so between(T_a, T_k) holds; its error is
    the two alignments' jitter, not the sum of the lag's consecutive jitters, and consecutive
    factors' errors (jitter_k - jitter_k-1) are anti-correlated, which a graph of independent
    factors would add up as a random walk. None: the consecutive factor from the previous
    keyframe's pose (``lag`` 1, no accepted registration far enough back, or the anchor's
    heading more than ``max_rotation_rad`` away: in a turn the two views share little map)."""
    if lag <= 1:
        return None
    for a in range(k - lag, max(k - 2 * lag, -1), -1):
        if a in accepted:
            return a if abs(float(wrap_angle(accepted[a][2] - pose[2]))) <= max_rotation_rad else None
    return None


def scaled_odometry_cov(cov: np.ndarray, scale: float, translation_scale: float | None) -> np.ndarray:
    """The EKF increment covariance (x, y, yaw) times ``scale``, its translation part (x, y
    rows and columns) times ``translation_scale`` instead when given: D cov D with D =
    diag(sqrt(s_xy), sqrt(s_xy), sqrt(s_yaw)), so the x-yaw correlations take the geometric mean
    and the result stays positive definite."""
    cov = np.asarray(cov, dtype=float)
    if translation_scale is None:
        return scale * cov
    d = np.sqrt([translation_scale, translation_scale, scale])
    return cov * np.outer(d, d)


def split_closures(verified: list[LoopClosure], how: str) -> tuple[list[LoopClosure], list[LoopClosure]]:
    """The closures of one keyframe to add online, and those held for the final batch: each
    group (within / outside the online drift gate) reduced by ``select_closures(how)``. The
    held ones are deferred only when none of the online ones enters the graph (the caller's
    part): the online gate trusts a graph that an earlier, slightly wrong closure may have
    made confident, and the final batch's loop-free gate and GNC judge them with the others."""
    online = select_closures([v for v in verified if not v.deferred], how)
    held = select_closures([v for v in verified if v.deferred], how)
    return online, held


class Cooldown:
    """After an accepted closure, the loop search skips the next ``keyframes`` keyframes."""

    def __init__(self, keyframes: int):
        self.keyframes = int(keyframes)
        self.remaining = 0

    def ready(self) -> bool:
        """Called once per keyframe: True when this keyframe may search (else one fewer to wait)."""
        if self.remaining > 0:
            self.remaining -= 1
            return False
        return True

    def start(self) -> None:
        self.remaining = self.keyframes


def yaw_bias_filter(config: PipelineConfig) -> YawRateBiasFilter | None:
    """The graph section's yaw-rate bias filter, or None when it is off."""
    g = config.graph
    if not g.yaw_bias:
        return None
    return YawRateBiasFilter(
        math.radians(g.yaw_bias_prior_degps),
        math.radians(g.yaw_bias_random_walk_degps_per_sqrt_s),
        g.yaw_bias_gate_sigmas,
    )


class KeyframeBackend:
    """Keyframes in, optimised keyframe poses out (see the module docstring).

    Args:
        config: the pipeline config (its keyframes, registration, graph and loop_closure sections).
        counts, timers: where the counts and stage seconds go (shared with the runner's summary).
        registration, closer, graph: collaborators; default the pipeline's own.
        sensor: mount and beams of the scans' sensor, for ``config.scan_filter`` (None: no filter).
    """

    def __init__(
        self,
        config: PipelineConfig,
        counts: dict[str, int] | None = None,
        timers: dict[str, float] | None = None,
        registration: ScanToMapRegistration | None = None,
        closer: LoopCloser | None = None,
        graph: KeyframeGraph | None = None,
        sensor: ScanSensor | None = None,
    ):
        self.config = config
        self.sensor = sensor
        self.counts = counts if counts is not None else defaultdict(int)
        self.timers = timers if timers is not None else defaultdict(float)
        #: per-call counts and seconds of the sub-steps (shared with the default collaborators)
        self.profile = CallProfile()
        self.registration = (
            registration if registration is not None else ScanToMapRegistration(config.registration, self.profile)
        )
        self.graph = graph if graph is not None else KeyframeGraph(config.graph)
        self.closer = (
            closer if closer is not None else LoopCloser(config.loop_closure, config.registration, self.profile)
        )
        self.yaw_bias = yaw_bias_filter(config)
        self.cooldown = Cooldown(config.loop_closure.cooldown_keyframes)
        self.scans: list[np.ndarray] = []  # down-sampled keyframe scans, robot frame
        self.modes: list[np.ndarray] = []  # the mode of each scan point's nearest raw point
        self.times: list[float] = []
        self.loops: list[LoopClosure] = []
        self.deferred: list[LoopClosure] = []
        self.outcomes: list[KeyframeOutcome] = []
        # the graph's estimate for candidate gating, each row as iSAM2 last gave it (rows are
        # re-read round robin and where a candidate needs them, never all at once: a full
        # estimate per keyframe is a back-substitution over the whole graph)
        self._est_rows = np.zeros((64, 3))
        self._refresh_next = 0
        self._read_upto = -1  # rows after this one hold their guesses, not iSAM2's estimate
        self._stale: set[int] = set()  # older rows to re-read at the next sync (a closure moved them)
        self._T_reg_prev: np.ndarray | None = None
        self._reg_accepted: dict[int, np.ndarray] = {}  # keyframe -> its accepted scan-to-map pose
        self._map_poses: list[np.ndarray] = []  # keyframe -> the pose its scan sits at in the local map
        self._rebuilt_upto = 0  # the last estimate row read when the local map was rebuilt from the rows

    def __len__(self) -> int:
        return len(self.scans)

    # ---- one keyframe ----------------------------------------------------------------------
    def add_keyframe(self, kf: Keyframe, increment: tuple[np.ndarray, np.ndarray] | None) -> KeyframeOutcome:
        """Add keyframe ``len(self)`` with the EKF increment (delta, cov) from the previous one
        (ignored for the first): its pose and odometry factor, the registration against the
        local map and its factor, the iSAM2 step (an update every ``isam2_batch_keyframes``, and
        then the estimate's rows re-read), then the loop-closure search."""
        k = len(self.scans)
        src = self.registration.prepare(kf.xy_robot)
        self.scans.append(src)
        self.modes.append(_nearest_modes(kf.xy_robot, kf.mode, src))
        self.times.append(kf.t)
        out = KeyframeOutcome(k, None if k == 0 else increment, FIRST)
        t0 = time.perf_counter()
        odometry = self._add_odometry(k, kf, increment)
        self.timers["graph"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        factor = self._register(k, kf, src, odometry, out)
        self.timers["registration"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        if factor is not None and not self.graph.add_between("registration", factor[0], k, *factor[1:]):
            self.counts["invalid_registration_factors"] += 1
        self.graph.step()
        if not self.graph.pending_keyframes:
            self._sync_estimate(k)  # iSAM2 has just solved: its estimate costs one back-substitution
        self.timers["graph"] += time.perf_counter() - t0
        if self.config.loop_closure.enabled:
            self._close_loops(k, src, out)
        self.outcomes.append(out)
        return out

    def _add_odometry(self, k: int, kf: Keyframe, increment) -> tuple | None:
        """The pose of keyframe k and its odometry factor (bias-corrected, covariance scaled and
        floored). Returns (delta, cov, raw delta, raw cov, dt) for the registration step, None for k = 0."""
        g = self.config.graph
        if k == 0:
            self._predict_row(0, kf.T_world_robot_ekf)
            self.graph.add_pose(0, kf.T_world_robot_ekf, prior_sigmas=np.asarray(g.prior_sigmas))
            return None
        delta, cov = increment
        cov = scaled_odometry_cov(cov, g.odometry_cov_scale, g.odometry_translation_cov_scale)
        cov = cov + np.diag(g.odometry_cov_floor)
        # the guess: the previous keyframe's row of the estimate (iSAM2's when it was read
        # since, else its own guess: between reads the newest poses follow the odometry chain)
        self._predict_row(k, compose(self._est_rows[k - 1], delta))
        self.graph.add_pose(k, self._est_rows[k])
        dt_kf = self.times[k] - self.times[k - 1]
        delta_raw, cov_raw = delta, cov
        if self.yaw_bias is not None:
            delta, cov = self.yaw_bias.correct(delta, cov, dt_kf)
        if not self.graph.add_between("odometry", k - 1, k, delta, cov):
            self.counts["invalid_odometry_factors"] += 1
        return delta, cov, delta_raw, cov_raw, dt_kf

    def _register(self, k: int, kf: Keyframe, src: np.ndarray, odometry, out: KeyframeOutcome) -> tuple | None:
        """Scan-to-map registration of keyframe k from the odometry guess, the gate, the anchor;
        the scan enters the map at the accepted pose (else at the guess). Returns the
        registration factor (anchor, delta, cov) or None."""
        if k == 0:
            T_reg = kf.T_world_robot_ekf.copy()
            self._reg_accepted[0] = T_reg.copy()  # the map's frame starts at the first keyframe
            return self._map_add(src, T_reg, None)
        delta, cov, delta_raw, cov_raw, dt_kf = odometry
        if self.config.graph.registration_map == "graph" and self._read_upto > self._rebuilt_upto:
            self._rebuild_map(k)
        guess = compose(self._T_reg_prev, delta)
        src = self._free_space_filtered(k, src, guess)
        if len(src) < self.config.keyframes.min_points:
            out.registration_status = "too_few_points"
            self.counts["keyframes_too_few_points"] += 1
            return self._map_add(src, guess, None)
        if self.registration.empty():
            out.registration_status = "empty_map"
            self.counts["registration_empty_map"] += 1
            return self._map_add(src, guess, None)
        res = self.registration.register(src, guess)
        out.registration, out.registration_guess = res, guess
        self.counts["registrations"] += 1
        reason = reject_reason(res, self.config.registration, delta, cov, self._T_reg_prev)
        if reason is not None:
            out.registration_status = reason
            self.counts[f"registrations_rejected_{reason}"] += 1
            self.counts["registrations_rejected"] += 1
            return self._map_add(src, guess, None)
        out.registration_status = ACCEPTED
        reg_cov = self.config.graph.registration_cov_scale * res.cov
        step = between(self._T_reg_prev, res.pose)
        if self.yaw_bias is not None:
            self.yaw_bias.update(delta_raw[2], step[2], cov_raw[2, 2] + reg_cov[2, 2], dt_kf)
        g = self.config.graph
        anchor = registration_anchor(
            k,
            self._reg_accepted,
            g.registration_anchor_keyframes,
            res.pose,
            math.radians(g.registration_anchor_max_rotation_deg),
        )
        if anchor is None:
            factor = (k - 1, step, reg_cov)
        else:
            factor = (anchor, between(self._reg_accepted[anchor], res.pose), reg_cov)
        out.anchor, out.factor_delta, out.factor_cov = factor
        self._reg_accepted[k] = np.asarray(res.pose, dtype=float).copy()
        self.counts["registrations_accepted"] += 1
        return self._map_add(src, res.pose, factor)

    def _free_space_filtered(self, k: int, src: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """Scan k without its points (at the guess) in the free space of the keyframes before it
        at their local-map poses (``config.scan_filter``); what is left replaces scan k for the
        map, the rebuilds and the closures too."""
        cfg = self.config.scan_filter
        if not cfg.enabled or self.sensor is None:
            return src
        rows = range(max(0, k - cfg.keyframes), k)
        older = OlderScans(
            [self.scans[a] for a in rows], [self.modes[a] for a in rows], [self._map_poses[a] for a in rows]
        )
        keep = keep_outside_free_space(
            src,
            guess,
            older,
            self.sensor,
            self.config.occupancy,
            self.config.ghosts,
            cfg,
        )
        self.counts["scan_filter_points_removed"] += int((~keep).sum())
        self.scans[k], self.modes[k] = src[keep], self.modes[k][keep]
        return self.scans[k]

    def _rebuild_map(self, k: int) -> None:
        """The local map again, from the graph's estimate of keyframes 0..k-1 (those within twice
        the map's range of k-1: a farther one's points are all out of the map's range): iSAM2
        has just fused odometry and registration, and a scan placed where its own registration
        put it carries that registration's error into every later alignment against it (the
        registration chain then drifts like an odometry: docs/tuning.md "Branch drift6"). Each
        keyframe's map pose, and the accepted registration pose a factor is anchored at, moves
        to its estimate: a later factor measures against the scan where it now sits."""
        reach = 2.0 * self.config.registration.max_range_m
        last = self._est_rows[k - 1]
        dist_m = np.hypot(*(np.asarray(self._map_poses[:k])[:, :2] - last[:2]).T)
        rows = np.flatnonzero(dist_m <= reach)[-self.config.graph.registration_map_keyframes :].tolist()
        self._refresh(rows)
        for a in rows:
            self._map_poses[a] = self._est_rows[a].copy()
            if a in self._reg_accepted:
                self._reg_accepted[a] = self._map_poses[a]
        self.registration.rebuild([self.scans[a] for a in rows], [self._map_poses[a] for a in rows])
        self._T_reg_prev = self._map_poses[k - 1]
        self._rebuilt_upto = self._read_upto
        self.counts["registration_map_rebuilds"] += 1

    def _map_add(self, src: np.ndarray, T_reg: np.ndarray, factor: tuple | None) -> tuple | None:
        self.registration.add(src, T_reg)
        self._map_poses.append(np.asarray(T_reg, dtype=float).copy())
        self._T_reg_prev = T_reg
        return factor

    @property
    def _est(self) -> np.ndarray:
        """(k + 1, 3) the estimate rows of the keyframes searched so far (a view)."""
        return self._est_rows[: len(self.scans)]

    def _predict_row(self, k: int, pose: np.ndarray) -> None:
        """Row k of the estimate before iSAM2 has solved for it: its initial guess."""
        if k >= len(self._est_rows):
            self._est_rows = np.vstack([self._est_rows, np.zeros_like(self._est_rows)])
        self._est_rows[k] = pose

    def _refresh(self, rows) -> None:
        """Re-read these keyframes' rows of the estimate from iSAM2 (one pose each) as of its
        last update: a read commits nothing (the local map's rebuild after each update reads
        the rows that update solved; committing the next keyframe's odometry then cost an
        iSAM2 update and a back-substitution more per batch of keyframes)."""
        for m in rows:
            self._est_rows[m] = self.graph.solved(m)

    def _sync_estimate(self, k: int) -> None:
        """Re-read the rows iSAM2 has solved since the last read (up to k) and, for each of
        them, ``refresh_keyframes`` older rows round robin."""
        k = min(k, self.graph.solved_keyframes - 1)
        new = range(self._read_upto + 1, k + 1)
        if not new and not self._stale:
            return
        m = self._read_upto + 1  # rows 0..m-1 are the older ones
        n = self.config.loop_closure.refresh_keyframes * len(new)
        old = [(self._refresh_next + q) % m for q in range(min(n, m))] if m else []
        if old:
            self._refresh_next = (old[-1] + 1) % m
        stale = sorted(self._stale.difference(new, old))
        self._stale.clear()
        self._refresh([*old, *stale, *new])
        self._read_upto = max(k, self._read_upto)

    def _close_loops(self, k: int, src: np.ndarray, out: KeyframeOutcome) -> None:
        """Search and verify closures of keyframe k (unless cooling down or too few points), add
        the selected ones; defer the held ones when none was added."""
        t0 = time.perf_counter()
        lc_cfg = self.config.loop_closure
        self.closer.add_keyframe(k, self.scans, self._est)
        if self.cooldown.ready() and len(src) >= self.config.keyframes.min_points:
            out.verified = self._verified(k)
            online, held = split_closures(out.verified, lc_cfg.select)
            for lc in online:
                if self.graph.add_between("loop", lc.i, lc.j, lc.delta, lc.cov, robust=True):
                    self.loops.append(lc)
                    out.closures.append(lc)
                    self.cooldown.start()
            if not out.closures:
                out.deferred = held
                self.deferred.extend(held)
        self.timers["loop_closure"] += time.perf_counter() - t0
        if out.closures and self.config.graph.isam2_closure_commit == "now":
            t0 = time.perf_counter()
            self.graph.update(extra_iterations=self.config.graph.isam2_closure_extra_updates)
            self._refresh(range(max(0, k - lc_cfg.submap_keyframes), k + 1))
            self.timers["graph"] += time.perf_counter() - t0
        elif out.closures:
            # with the next commit (the next batch or read): its relinearisation steps then,
            # and this keyframe's submap rows re-read at the next sync
            self.graph.extra_iterations_due(self.config.graph.isam2_closure_extra_updates)
            self._stale.update(range(max(0, k - lc_cfg.submap_keyframes), k + 1))

    def _verified(self, k: int) -> list[LoopClosure]:
        tarr = np.asarray(self.times)
        verified = []
        s = self.config.loop_closure.submap_keyframes
        with self.profile("loop.candidates"):
            candidates = self.closer.candidates(k, tarr, self._est)
            if candidates:
                # iSAM2 takes its pending factors here (the candidates' covariances need this
                # keyframe in iSAM2); the candidates' submaps and guesses from their current
                # estimate (and this keyframe's), then the candidates again (an old row may
                # have moved since it was last read)
                self.graph.update()
                self._sync_estimate(k)
                self._refresh(sorted({m for i, _, _ in candidates for m in range(max(0, i - s), i + 1)}))
                candidates = self.closer.candidates(k, tarr, self._est)
        for i, how, guess in candidates:
            lc = self.closer.verify(i, k, guess, self.scans, self._est, how, chain_cov=partial(self._chain_cov, i, k))
            if lc is not None:
                verified.append(lc)
        return verified

    def _chain_cov(self, i: int, k: int) -> np.ndarray | None:
        with self.profile("loop.chain_covariance"):
            return self.graph.relative_cov_bound(i, k)

    # ---- the end ---------------------------------------------------------------------------
    def finish(self) -> tuple[np.ndarray, dict]:
        """Add the deferred closures and run the final batch. Returns the (K, 3) optimised
        keyframe poses and the graph's info (with the yaw-bias filter's). Raises gtsam's
        RuntimeError when the batch fails (the runner falls back to :meth:`current_poses`)."""
        for lc in self.deferred:
            if self.graph.add_between("loop", lc.i, lc.j, lc.delta, lc.cov, robust=True):
                self.loops.append(lc)
        if not len(self.graph):
            return np.zeros((0, 3)), {}
        t0 = time.perf_counter()
        try:
            poses, info = self.graph.optimize_batch()
        finally:
            self.timers["graph"] += time.perf_counter() - t0
        info["isam2_restarts"] = self.graph.n_isam_restarts
        if self.yaw_bias is not None:
            info.update(
                yaw_bias_degps=math.degrees(self.yaw_bias.bias_radps),
                yaw_bias_sigma_degps=math.degrees(self.yaw_bias.sigma_radps),
                yaw_bias_updates=self.yaw_bias.n_updates,
                yaw_bias_gated=self.yaw_bias.n_gated,
            )
        return poses, info

    def current_poses(self) -> np.ndarray:
        """(K, 3) the incremental estimate (when the final batch failed)."""
        return self.graph.poses()

    def call_profile(self) -> dict[str, dict[str, float]]:
        """The sub-steps' calls and seconds (those of the default collaborators, which share
        :attr:`profile`; an injected collaborator reports nothing here)."""
        return self.profile.as_dict()

    def summary_counts(self) -> dict[str, int]:
        """The back-end's end-of-run counts for the summary."""
        return {
            "loop_candidates": self.closer.n_candidates,
            "loop_closures": len(self.loops),
            "loop_deferred": len(self.deferred),  # handed to the final batch
            "loop_rejected": self.closer.n_rejected,
            "loop_ambiguous": self.closer.n_ambiguous,
            "invalid_factors": self.graph.n_invalid,
        }


def _nearest_modes(xy: np.ndarray, mode: np.ndarray, src: np.ndarray) -> np.ndarray:
    """The mode of each down-sampled point's nearest raw point (for the map)."""
    if len(src) == 0:
        return np.zeros(0, dtype="U5")
    mode = np.asarray(mode)
    if len(mode) and np.all(mode == mode[0]):
        # one mode (a laser scan, a single-mode radar frame): every nearest point has it, no tree
        return np.full(len(src), mode[0], dtype=mode.dtype)
    from scipy.spatial import cKDTree

    _, idx = cKDTree(xy).query(src, k=1)
    return mode[idx]
