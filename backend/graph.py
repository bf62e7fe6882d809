"""GTSAM Pose2 graphs: the keyframe graph of the pipeline (iSAM2 + final LM) and g2o graphs.

Keys come from ``gtsam.symbol_shorthand.X``: keyframe / vertex ``i`` is ``X(i)``. Relative
measurements are ``BetweenFactorPose2`` whose covariance is expressed in the tangent space of the
measured pose (x_m, y_m, theta_rad), the same convention as g2o's EDGE_SE2 information.
No file I/O here except through :mod:`radarslam.backend.g2o`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from radarslam.backend.chi2 import chi2_quantile
from radarslam.backend.config import GraphConfig
from radarslam.backend.g2o import G2oEdge, G2oGraph
from radarslam.errors import RadarSlamError

log = logging.getLogger(__name__)

#: sigmas of the gauge prior on the first pose (m, m, rad), as in gtsam's g2o examples
GAUGE_PRIOR_SIGMAS = np.array([1e-3, 1e-3, 1e-4])


def pose2(xyyaw: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(xyyaw[0]), float(xyyaw[1]), float(xyyaw[2]))


def xyyaw(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _xyyaw_all(values: gtsam.Values, n: int) -> np.ndarray:
    """(n, 3) poses X(0..n-1) of ``values``, which hold exactly those keys."""
    if values.size() == n and (n == 0 or (values.exists(X(0)) and values.exists(X(n - 1)))):
        return np.asarray(gtsam.utilities.extractPose2(values), dtype=float).reshape(-1, 3)
    return np.array([xyyaw(values.atPose2(X(k))) for k in range(n)]).reshape(-1, 3)


def exc_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message, else its type's name (gtsam's
    IndeterminantLinearSystemException message starts with a newline)."""
    return next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)


def valid_covariance(cov: np.ndarray) -> bool:
    """Finite, symmetric positive definite 3x3."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return False
    try:
        np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        return False
    return True


def robust_kernel(name: str, param: float):
    """gtsam m-estimator by name: huber, cauchy, tukey, gemanmcclure, dcs."""
    m = gtsam.noiseModel.mEstimator
    table = {"huber": m.Huber, "cauchy": m.Cauchy, "tukey": m.Tukey, "gemanmcclure": m.GemanMcClure, "dcs": m.DCS}
    try:
        return table[name.lower()].Create(float(param))
    except KeyError:
        raise RadarSlamError(f"unknown robust kernel {name!r} (one of {', '.join(table)})") from None


def _isam2_params(config: GraphConfig, factorization: str = "CHOLESKY") -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(config.isam2_relinearize_threshold)
    params.relinearizeSkip = config.isam2_relinearize_skip
    params.setFactorization(factorization)
    return params


# ----------------------------------------------------------------------------- keyframe graph
@dataclass
class GraphEdge:
    kind: str  # "odometry" | "registration" | "loop"
    i: int
    j: int
    delta: np.ndarray  # (3,) pose of j in i
    cov: np.ndarray  # (3, 3)


class KeyframeGraph:
    """The pipeline's factor graph over keyframe poses X(k), solved incrementally with iSAM2.

    Holds only algorithm state: the iSAM2 object, the full factor graph (for the final batch
    Levenberg-Marquardt and for export) and the edge list.
    """

    #: clock of ``batch_timing_s`` (a benchmark on a shared machine may set time.process_time)
    clock = staticmethod(time.perf_counter)

    def __init__(self, config: GraphConfig):
        self.config = config
        self.isam = gtsam.ISAM2(_isam2_params(config))
        self.graph = gtsam.NonlinearFactorGraph()
        self.plain = gtsam.NonlinearFactorGraph()
        self._loop_slots: list[int] = []
        #: after ``optimize_batch``: the final weight of every loop closure, in the order they were
        #: added (``add_between(..., robust=True)``, which is the order of the back-end's
        #: ``loops``): 0 for one the gate rejected, GNC's weight (> 0.5 kept) for the others;
        #: None when the batch ran without the gate (``final_optimizer`` lm, or its fallback)
        self.loop_weights: np.ndarray | None = None
        self.initial = gtsam.Values()
        self.edges: list[GraphEdge] = []
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._estimate: gtsam.Values | None = None
        self.n_invalid = 0
        self.n_isam_restarts = 0
        #: keyframes added since the last iSAM2 update (:meth:`step` commits them in batches)
        self._pending_keyframes = 0
        self._extra_due = 0  # extra relinearisation steps the next update owes (a closure's)
        self._solved_keyframes = 0  # keyframes in iSAM2 (added before its last update)
        #: iSAM2 steps and the variables they re-eliminated and relinearised (summed): what an
        #: update's cost follows (bench/bench_graph.py prints them per keyframe)
        self.isam_stats = {"updates": 0, "reeliminated": 0, "relinearized": 0}
        #: seconds (``clock``) of the last optimize_batch's parts, and its iteration counts
        self.batch_timing_s: dict[str, float] = {}
        self.batch_stats: dict = {}

    def __len__(self) -> int:
        return self.initial.size()

    def add_pose(self, k: int, guess: np.ndarray, prior_sigmas: np.ndarray | None = None) -> None:
        """Add keyframe k with an initial guess (3,); a prior when ``prior_sigmas`` is given."""
        p = pose2(guess)
        self.initial.insert(X(k), p)
        self._new_values.insert(X(k), p)
        if prior_sigmas is not None:
            f = gtsam.PriorFactorPose2(X(k), p, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior_sigmas, float)))
            self.graph.add(f)
            self.plain.add(f)
            self._new_factors.add(f)

    def add_between(self, kind: str, i: int, j: int, delta: np.ndarray, cov: np.ndarray, robust: bool = False) -> bool:
        """Add a relative-pose factor; returns False (and counts) when delta/cov are not usable."""
        delta = np.asarray(delta, dtype=float)
        if delta.shape != (3,) or not np.all(np.isfinite(delta)) or not valid_covariance(cov):
            self.n_invalid += 1
            log.debug("skipping %s factor %d->%d: invalid measurement or covariance", kind, i, j)
            return False
        cov = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
        if kind == "loop":
            cov = self.config.loop_cov_scale * cov
        noise = gtsam.noiseModel.Gaussian.Covariance(cov)
        if robust:
            noise = gtsam.noiseModel.Robust.Create(
                robust_kernel(self.config.robust_kernel, self.config.robust_param), noise
            )
        f = gtsam.BetweenFactorPose2(X(i), X(j), pose2(delta), noise)
        self.graph.add(f)
        if robust and not self.config.isam2_robust_loops:
            # closures reach this point verified against the graph's marginals: iSAM2 takes
            # them as Gaussians so the streaming estimate closes the loop (a fixed robust
            # kernel would all but ignore a true closure after drift); the final batch checks
            # every closure again against the loop-free graph
            self._new_factors.add(
                gtsam.BetweenFactorPose2(X(i), X(j), pose2(delta), gtsam.noiseModel.Gaussian.Covariance(cov))
            )
        else:
            self._new_factors.add(f)
        # the same factor without the robust kernel, for the final GNC (which robustifies itself)
        if robust:
            self._loop_slots.append(self.plain.size())
        self.plain.add(gtsam.BetweenFactorPose2(X(i), X(j), pose2(delta), gtsam.noiseModel.Gaussian.Covariance(cov)))
        self.edges.append(GraphEdge(kind, i, j, delta, cov))
        return True

    def step(self) -> None:
        """One keyframe's factors are in: the iSAM2 update runs once ``isam2_batch_keyframes``
        keyframes wait (each update walks the top of the Bayes tree and relinearises, whatever
        it brings); a read that needs what waits (:meth:`latest`, the covariances) commits
        earlier, :meth:`solved` does not."""
        self._pending_keyframes += 1
        if self._pending_keyframes >= self.config.isam2_batch_keyframes:
            self.update()

    def extra_iterations_due(self, n: int) -> None:
        """The next iSAM2 update runs at least ``n`` extra relinearisation steps."""
        self._extra_due = max(self._extra_due, int(n))

    @property
    def pending_keyframes(self) -> int:
        """Keyframes added since the last iSAM2 update."""
        return self._pending_keyframes

    def update(self, extra_iterations: int | None = None) -> None:
        """One iSAM2 step with the factors and values added since the last one (fresh
        containers), then ``extra_iterations`` relinearisation steps (default from config;
        worth a few after a loop closure)."""
        self._pending_keyframes = 0
        if self._new_factors.size() == 0 and self._new_values.size() == 0:
            return
        self._solved_keyframes = len(self)
        try:
            results = [self.isam.update(self._new_factors, self._new_values)]
            extra = self.config.isam2_extra_updates if extra_iterations is None else extra_iterations
            extra, self._extra_due = max(extra, self._extra_due), 0
            for _ in range(extra):
                results.append(self.isam.update())
            for r in results:
                self.isam_stats["updates"] += 1
                self.isam_stats["reeliminated"] += r.getVariablesReeliminated()
                self.isam_stats["relinearized"] += r.getVariablesRelinearized()
        except RuntimeError as exc:
            # gtsam's IndeterminantLinearSystemException: iSAM2's incremental Cholesky met a
            # nearly singular step (seen on the hand-held TI bag, odometry sigmas from mm to m
            # in one factor); a batch Levenberg-Marquardt over the whole graph, which damps the
            # system, restarts iSAM2 from its solution. Counted; a second failure propagates.
            log.warning("iSAM2 update failed (%s); restarting it from a batch solution", exc_line(exc))
            start = gtsam.Values(self.initial)
            if self.isam.size():
                est = self.isam.calculateEstimate()
                for key in est.keys():
                    start.update(key, est.atPose2(key))
            values = optimize_lm(self.graph, start, max_iterations=self.config.lm_max_iterations).values
            # QR: slower, but it does not square the condition number
            self.isam = gtsam.ISAM2(_isam2_params(self.config, factorization="QR"))
            self.isam.update(self.graph, values)
            self.n_isam_restarts += 1
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._estimate = None

    def estimate(self) -> gtsam.Values:
        self.update()
        if self._estimate is None:
            self._estimate = self.isam.calculateEstimate() if self.isam.size() else gtsam.Values(self.initial)
        return self._estimate

    def pose(self, k: int) -> np.ndarray:
        est = self.estimate()
        key = X(k)
        return xyyaw(est.atPose2(key) if est.exists(key) else self.initial.atPose2(key))

    def latest(self, k: int) -> np.ndarray:
        """iSAM2 estimate of one pose (cheap: no full-estimate back-substitution), after
        committing what waits."""
        self.update()
        return self.solved(k)

    def solved(self, k: int) -> np.ndarray:
        """iSAM2 estimate of one pose as of its last update, without committing the factors
        that wait (an update walks the Bayes tree whatever it brings, and the first read after
        it back-substitutes; a read that only needs poses iSAM2 has solved need not pay both
        again); the initial guess for a keyframe iSAM2 does not hold yet."""
        key = X(k)
        # valueExists alone: ISAM2.size() counts the Bayes tree's cliques by walking the tree,
        # which made every read cost in proportion to the graph (15 us a read at 2688 keyframes)
        if self.isam.valueExists(key):
            return xyyaw(self.isam.calculateEstimatePose2(key))
        return xyyaw(self.initial.atPose2(key))

    @property
    def solved_keyframes(self) -> int:
        """Keyframes iSAM2 holds (0..n-1): those added before its last update."""
        return self._solved_keyframes

    def relative_cov_bound(self, i: int, k: int) -> np.ndarray | None:
        """A conservative (3, 3) covariance of the pose of k relative to i: the sum of the two
        iSAM2 marginals (their correlation, which would shrink it, is ignored), times
        ``loop_chain_cov_scale``."""
        self.update()
        try:
            cov = np.asarray(self.isam.marginalCovariance(X(k))) + np.asarray(self.isam.marginalCovariance(X(i)))
            return self.config.loop_chain_cov_scale * cov
        except RuntimeError:
            return None

    def poses(self) -> np.ndarray:
        """(K, 3) current estimate of every keyframe, in keyframe order."""
        est = self.estimate()
        if est.size() == len(self):
            # one C++ pass (Values are ordered by key, X(k) by k): the pipeline calls this after
            # every closure and every few keyframes, and a Python loop over the keys cost several
            # microseconds a pose
            return _xyyaw_all(est, len(self))
        return np.array([self.pose(k) for k in range(len(self))]).reshape(-1, 3)

    def optimize_batch(self) -> tuple[np.ndarray, dict]:
        """Final batch over the whole graph: with loop closures and ``final_optimizer`` "gnc"
        or "gated", the closure gate against the loop-free optimum and then GNC (or LM over the
        kept closures); otherwise Levenberg-Marquardt from the iSAM2 estimate.

        Returns (K, 3) poses and a dict with initial/final error, the closures kept and
        rejected, and how the batch ran (``loop_free_iterations`` and ``loop_free_solver``, ``loop_free_start``
        "chain" or "isam2", ``gnc_base`` "gauss-newton" or "lm"); ``batch_timing_s`` holds the
        seconds of its parts.
        """
        self.batch_timing_s, self.batch_stats = {}, {}
        self.loop_weights = None
        self.update()
        start = gtsam.Values(self.estimate())
        for k in range(len(self)):
            if not start.exists(X(k)):
                start.insert(X(k), self.initial.atPose2(X(k)))
        info: dict = {}
        values = None
        if self._loop_slots and self.config.final_optimizer in ("gnc", "gated"):
            try:
                values, info = self._gnc(start, use_gnc=self.config.final_optimizer == "gnc")
            except RuntimeError as exc:
                # gtsam raises IndeterminantLinearSystemException (a RuntimeError) when the
                # loop-free marginals are singular (seen on the hand-held TI bag); the plain LM
                # over the robust-kernel graph still solves it, so fall back and say so.
                log.warning(
                    "final %s batch failed (%s); falling back to Levenberg-Marquardt",
                    self.config.final_optimizer,
                    exc_line(exc),
                )
                info = {"fallback": f"lm after {self.config.final_optimizer} failed: {exc_line(exc)}"}
                self.loop_weights = None
        if values is None:
            t0 = self.clock()
            res = optimize_lm(self.graph, start, max_iterations=self.config.lm_max_iterations)
            self.batch_timing_s["final_lm"] = self.clock() - t0
            values = res.values
            info = {
                **info,
                "optimizer": "lm",
                "initial_error": res.initial_error,
                "final_error": res.final_error,
                "iterations": res.iterations,
            }
        info.update(self.batch_stats)
        return _xyyaw_all(values, len(self)), info

    def _loop_free_graph(self) -> gtsam.NonlinearFactorGraph:
        loops = set(self._loop_slots)
        return subgraph(self.plain, [i for i in range(self.plain.size()) if i not in loops])

    def _consistent_loops(self, start: gtsam.Values) -> list[int]:
        """Loop slots whose measurement agrees with the graph without any loop closure, within
        the chi-square gate of the two poses' marginals plus the closure's own covariance (the
        drift a closure may correct is what the odometry chain's uncertainty allows)."""
        odo = self._loop_free_graph()
        t0 = self.clock()
        # from the composed consecutive factors: from the iSAM2 estimate (closures already
        # applied) the solver needs iterations that grow with the log; the chain's distance
        # from the optimum is each step's disagreement with the anchored registration factors
        # (optimize_gauss_newton says why Gauss-Newton, not LM)
        chain = chain_start(odo, len(self), consecutive_only=True)
        res = optimize_gauss_newton(odo, chain if chain is not None else start)
        est = res.values
        self._loop_free = est
        self.batch_stats["loop_free_iterations"] = res.iterations
        self.batch_stats["loop_free_solver"] = res.init
        self.batch_stats["loop_free_start"] = "chain" if chain is not None else "isam2"
        t1 = self.clock()
        marg = gtsam.Marginals(odo, est)
        keep = []
        for slot in self._loop_slots:
            f = self.plain.at(slot)
            ki, kj = f.keys()
            pred = est.atPose2(ki).between(est.atPose2(kj))
            r = gtsam.Pose2.Logmap(pred.between(f.measured()))
            S = self.config.loop_chain_cov_scale * (
                marg.marginalCovariance(ki) + marg.marginalCovariance(kj)
            ) + np.linalg.inv(f.noiseModel().information())
            d2 = float(r @ np.linalg.solve(S, r))
            if d2 <= self.config.loop_gate_chi2:
                keep.append(slot)
            else:
                log.info(
                    "loop closure %s rejected: inconsistent with the odometry chain (d2 %.1f)",
                    tuple(int(gtsam.Symbol(k).index()) for k in (ki, kj)),
                    d2,
                )
        self.batch_timing_s["loop_free_lm"] = t1 - t0
        self.batch_timing_s["marginals_gate"] = self.clock() - t1
        return keep

    def _gnc(self, start: gtsam.Values, use_gnc: bool = True) -> tuple[gtsam.Values, dict]:
        """Loop closures first checked one by one against the loop-free graph's marginals, then
        (``use_gnc``) graduated non-convexity (truncated least squares) over the plain graph with odometry,
        registration and prior factors known inliers. A fixed robust kernel would discard a
        true closure whose residual is large only because of the drift it corrects; GNC alone
        can, with one confident false closure in the graph, reject the true ones with it. (On the
        loop scenario the gate alone let a wrong closure through that GNC then rejected: the
        default is the gate followed by GNC; ``gated`` skips GNC.)"""
        kept = self._consistent_loops(start)
        start = self._loop_free  # GNC starts from the loop-free optimum, not a closed-loop guess
        loops = set(self._loop_slots)
        graph = gtsam.NonlinearFactorGraph()
        inliers, new_loop_slots = [], []
        for i in range(self.plain.size()):
            if i in loops and i not in kept:
                continue
            if i in loops:
                new_loop_slots.append(graph.size())
            else:
                inliers.append(graph.size())
            graph.add(self.plain.at(i))
        n_inconsistent = len(self._loop_slots) - len(kept)
        if not kept or not use_gnc:
            t0 = self.clock()
            res = optimize_lm(graph, start, max_iterations=self.config.lm_max_iterations)
            self.batch_timing_s["final_lm"] = self.clock() - t0
            self.loop_weights = np.array([1.0 if sl in kept else 0.0 for sl in self._loop_slots])
            return res.values, {
                "optimizer": "gnc" if use_gnc else "gated",
                "initial_error": res.initial_error,
                "final_error": res.final_error,
                "iterations": res.iterations,
                "loops_kept": len(kept),
                "loops_rejected": n_inconsistent,
                "loops_inconsistent": n_inconsistent,
            }
        if self.config.gnc_scope == "closures":
            values, loop_w = self._gnc_on_closures(graph, start, inliers, new_loop_slots)
        else:
            t0 = self.clock()
            values, w, base = _gnc_optimize(graph, start, inliers, self.config.gnc_inlier_probability)
            self.batch_timing_s["gnc"] = self.clock() - t0
            self.batch_stats["gnc_base"] = base
            loop_w = w[new_loop_slots]
        # GNC saw only the closures the gate kept: spread its weights back over every slot
        self.loop_weights = np.zeros(len(self._loop_slots))
        self.loop_weights[[self._loop_slots.index(sl) for sl in kept]] = loop_w
        return values, {
            "optimizer": "gnc",
            "initial_error": float(graph.error(start)),
            "final_error": float(graph.error(values)),
            "loops_kept": int(np.sum(loop_w > 0.5)),
            "loops_rejected": int(np.sum(loop_w <= 0.5)) + n_inconsistent,
            "loops_inconsistent": n_inconsistent,
        }

    def _gnc_on_closures(
        self, graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, inliers: list[int], loops: list[int]
    ) -> tuple[gtsam.Values, np.ndarray]:
        """``gnc_scope`` "closures": GNC from ``start`` decides the closures on the graph reduced
        to their endpoints (:func:`closure_endpoint_graph`), then one Gauss-Newton solve of the
        whole graph from ``start`` with the closures GNC kept. The reduced graph is linear in
        the loop-free part, so the decision is checked on the whole graph's solution: it stands
        when every kept closure's error there is inside GNC's inlier bound and every dropped
        one's outside (:func:`tls_consistent`, the weights GNC's truncated least squares gives
        that solution). Otherwise the reduced graph is linearised again at that solution and
        GNC runs again, until the check passes or the closures kept stay the same (at most
        GNC_REDUCED_PASSES passes). Returns the poses and each closure's GNC weight (in the
        order of ``loops``)."""
        at, kept, values, loop_w = start, None, start, np.zeros(len(loops))
        timing = dict.fromkeys(("gnc_reduce", "gnc", "final_gn"), 0.0)
        bounds = tls_bounds(graph, loops, self.config.gnc_inlier_probability)
        passes = 0
        while passes < GNC_REDUCED_PASSES:
            passes += 1
            t0 = self.clock()
            reduced, sub = closure_endpoint_graph(graph, at, inliers, loops, start)
            t1 = self.clock()
            n_marginal = reduced.size() - len(loops)
            _, w, base = _gnc_optimize(reduced, sub, [], self.config.gnc_inlier_probability, marginal_factors=True)
            loop_w = w[n_marginal:]
            t2 = self.clock()
            timing["gnc_reduce"] += t1 - t0
            timing["gnc"] += t2 - t1
            if kept is not None and np.array_equal(kept, loop_w > 0.5):
                break
            kept = loop_w > 0.5
            dropped = {i for i, keep in zip(loops, kept) if not keep}
            res = optimize_gauss_newton(subgraph(graph, [i for i in range(graph.size()) if i not in dropped]), start)
            values = at = res.values
            timing["final_gn"] += self.clock() - t2
            if tls_consistent(graph, values, loops, kept, bounds):
                break
        self.batch_timing_s.update(timing)
        self.batch_stats.update(gnc_base=base, gnc_endpoints=sub.size(), gnc_passes=passes, final_solver=res.init)
        return values, loop_w

    def to_g2o(self, poses: np.ndarray) -> tuple[dict[int, np.ndarray], list[G2oEdge]]:
        """Vertices and edges for :func:`radarslam.backend.g2o.write_g2o` (robust kernels are not
        expressible in g2o and are dropped)."""
        verts = {k: np.asarray(poses[k]) for k in range(len(poses))}
        edges = [G2oEdge(e.i, e.j, e.delta, np.linalg.inv(e.cov)) for e in self.edges]
        return verts, edges


# ----------------------------------------------------------------------------- optimisation
def chain_start(graph: gtsam.NonlinearFactorGraph, n: int, consecutive_only: bool = False) -> gtsam.Values | None:
    """Initial guess for a graph over X(0..n-1) with one prior on X(0) and BetweenFactorPose2
    only, every X(k) reached by a factor from X(k-1): the factors of each step are fused
    (information-weighted mean in the tangent space of the first one) and composed from the
    prior's mean.

    A pure chain (only k-1 -> k factors) has no cycle, so this is its optimum up to the
    fusion's second-order terms and LM from it converges in one or two iterations. With
    ``consecutive_only``, factors joining non-consecutive poses (the pipeline's anchored
    registration factors, k-5 -> k) are left out of the guess, not out of the graph: the guess
    is then the composed odometry, whose distance from the optimum is each step's disagreement
    with the anchored factors, so the solver needs a few iterations more (Gauss-Newton 3 / 3 / 4
    at 1 / 4 / 16 chained laps of the loop scenario, see :func:`optimize_gauss_newton`).
    Composing the anchored factors into the guess too (fused, or the most informative one per
    pose) made it no closer for LM (3 / 3 / 5 on an earlier stream of that scenario).

    None when the graph holds any other factor (a second prior, a non-Pose2 factor, a factor
    backwards or out of range, or without ``consecutive_only`` a non-consecutive one) or a step
    has no consecutive factor.
    """
    steps: list[list] = [[] for _ in range(n)]
    prior = None
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.BetweenFactorPose2):
            ki, kj = (int(gtsam.Symbol(k).index()) for k in f.keys())
            if not 0 <= ki < kj < n:
                return None
            if kj == ki + 1:
                steps[kj].append(f)
            elif not consecutive_only:
                return None
        elif isinstance(f, gtsam.PriorFactorPose2) and prior is None and int(gtsam.Symbol(f.keys()[0]).index()) == 0:
            prior = f.prior()
        else:
            return None
    if prior is None or any(not s for s in steps[1:]):
        return None
    values = gtsam.Values()
    pose = prior
    values.insert(X(0), pose)
    for k in range(1, n):
        fs = steps[k]
        d0 = fs[0].measured()
        if len(fs) > 1:
            info_sum = np.zeros((3, 3))
            rhs = np.zeros(3)
            for f in fs:
                lam = f.noiseModel().information()
                info_sum += lam
                rhs += lam @ gtsam.Pose2.Logmap(d0.between(f.measured()))
            d0 = d0.compose(gtsam.Pose2.Expmap(np.linalg.solve(info_sum, rhs)))
        pose = pose.compose(d0)
        values.insert(X(k), pose)
    return values


def subgraph(graph: gtsam.NonlinearFactorGraph, indices) -> gtsam.NonlinearFactorGraph:
    """The factors ``indices`` of ``graph``, in that order (the factors are shared, not copied)."""
    out = gtsam.NonlinearFactorGraph()
    for i in indices:
        out.add(graph.at(i))
    return out


#: most passes of :meth:`KeyframeGraph._gnc_on_closures` (the reduced graph linearised again at
#: the last pass's solution); the loop scenario's replays need 1 (x1, x4) and 2 (x16, whose
#: first pass, linearised at the loop-free optimum, misjudges 3 of 303 closures)
GNC_REDUCED_PASSES = 3


def closure_endpoint_graph(
    graph: gtsam.NonlinearFactorGraph,
    at: gtsam.Values,
    inliers: list[int],
    loops: list[int],
    start: gtsam.Values | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The factors ``inliers`` of ``graph`` linearised at ``at`` with every pose but the
    endpoints of the factors ``loops`` eliminated (the Schur complement of the loop-free graph
    onto those poses, as gtsam's fixed-lag smoothers marginalise), as LinearContainerFactors,
    followed by the ``loops`` factors themselves; and ``start`` (default ``at``) at the endpoints.

    With ``at`` the loop-free optimum, GNC over this graph sees each closure's residual and
    the chain's information between the closures as over the whole graph, to first order in
    the correction, on a graph as large as the closures' endpoints (on a log that revisits its
    route lap after lap a fraction of the keyframes) instead of the whole lattice: each of
    GNC's ~20 inner solves costs that much less."""
    ends = sorted({key for i in loops for key in graph.at(i).keys()})
    end_set = set(ends)
    linear = subgraph(graph, inliers).linearize(at)
    order = gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(linear, ends)
    eliminate = gtsam.Ordering()
    for i in range(order.size()):
        if order.at(i) not in end_set:
            eliminate.push_back(order.at(i))
    _, marginal = linear.eliminatePartialMultifrontal(eliminate)
    lin_point, sub = gtsam.Values(), gtsam.Values()
    for key in ends:
        lin_point.insert(key, at.atPose2(key))
        sub.insert(key, (start if start is not None else at).atPose2(key))
    reduced = gtsam.NonlinearFactorGraph()
    for i in range(marginal.size()):
        if marginal.at(i) is not None:
            reduced.add(gtsam.LinearContainerFactor(marginal.at(i), lin_point))
    for i in loops:
        reduced.add(graph.at(i))
    return reduced, sub


def tls_bounds(graph: gtsam.NonlinearFactorGraph, loops: list[int], inlier_probability: float) -> np.ndarray:
    """GNC's inlier bound of each factor ``loops`` of ``graph``: the largest factor error (0.5
    times the whitened squared residual) of an inlier, half the chi-square quantile of the
    factor's dimension at ``inlier_probability``, as gtsam's
    ``setInlierCostThresholdsAtProbability``."""
    return np.array([0.5 * chi2_quantile(inlier_probability, graph.at(i).dim()) for i in loops])


def tls_consistent(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, loops: list[int], kept: np.ndarray, bounds: np.ndarray
) -> bool:
    """Whether ``values`` (the solution with the closures ``kept``) is where GNC's truncated
    least squares ends with that decision: every kept closure's error inside its inlier bound,
    every dropped one's outside (TLS weights 1 and 0 as mu grows; docs/tuning.md "Branch
    graph11")."""
    errors = np.array([graph.at(i).error(values) for i in loops])
    return bool(np.all((errors <= bounds) == kept))


def _weighted_error(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, weights: np.ndarray) -> float:
    return float(sum(w * graph.at(i).error(values) for i, w in enumerate(weights) if w > 0))


def _gnc_optimize(
    graph: gtsam.NonlinearFactorGraph,
    start: gtsam.Values,
    inliers: list[int],
    inlier_probability: float,
    marginal_factors: bool = False,
) -> tuple[gtsam.Values, np.ndarray, str]:
    """gtsam's graduated non-convexity (TLS) with ``inliers`` known, from ``start``.

    gtsam's GNC restarts every inner optimisation from ``start``; with Levenberg-Marquardt as the
    inner optimiser each run needed trials that grow with the log (3 per run at one lap of the
    loop scenario, 12 at 16 chained laps: the lambda-damped steps crawl along the long, weakly
    constrained modes of a chain). Gauss-Newton takes them in one step each: same weights and
    poses to ~0.002 mm on the loop replays, 4x less time at 16 laps. Gauss-Newton has no step
    control, so its result is kept only when it is finite and lowers the weighted error from
    ``start``; otherwise (or when its linear system is singular) GNC runs again with LM.

    ``marginal_factors``: ``graph`` holds factors without a noise model (the
    LinearContainerFactors of :func:`closure_endpoint_graph`), which GNC keeps at weight 1.

    Returns (values, weights per factor of ``graph``, inner optimiser name).
    """
    for name, params_cls, opt_cls in (
        ("gauss-newton", gtsam.GncGaussNewtonParams, gtsam.GncGaussNewtonOptimizer),
        ("lm", gtsam.GncLMParams, gtsam.GncLMOptimizer),
    ):
        params = params_cls()
        params.setKnownInliers(inliers)
        params.setAllowNonNoiseModelFactors(marginal_factors)
        if name == "gauss-newton":
            # every inner solve eliminates the same structure (the weights change the values
            # only): COLAMD once, not at each of GNC's ~100 inner iterations
            inner = params.baseOptimizerParams
            inner.setOrdering(graph.orderingCOLAMD())
            params.baseOptimizerParams = inner
        opt = opt_cls(graph, start, params)
        # gtsam's default inlier threshold is a factor error of 1 (whitened norm sqrt 2); use
        # the chi-square quantile of the factor's dimension instead
        opt.setInlierCostThresholdsAtProbability(inlier_probability)
        try:
            values = opt.optimize()
        except RuntimeError as exc:
            if name == "lm":
                raise
            log.info("GNC with Gauss-Newton failed (%s); again with Levenberg-Marquardt", exc_line(exc))
            continue
        w = np.asarray(opt.getWeights(), dtype=float)
        if name == "lm":
            return values, w, name
        after = _weighted_error(graph, values, w)
        if np.isfinite(after) and after <= _weighted_error(graph, start, w):
            return values, w, name
        log.info("GNC with Gauss-Newton did not lower the weighted error; again with Levenberg-Marquardt")
    raise AssertionError("unreachable")


@dataclass
class LmResult:
    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int
    init: str = ""
    tried: dict = field(default_factory=dict)


def optimize_lm(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int | None = None
) -> LmResult:
    """gtsam Levenberg-Marquardt with default parameters (optionally capped iterations)."""
    params = gtsam.LevenbergMarquardtParams()
    if max_iterations is not None:
        params.setMaxIterations(int(max_iterations))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    values = opt.optimize()
    return LmResult(values, float(graph.error(initial)), float(graph.error(values)), int(opt.iterations()))


#: Gauss-Newton iterations :func:`optimize_gauss_newton` allows before it falls back to LM (the
#: loop-free graphs of the loop scenario's replays converge in 3 / 3 / 4 at 1 / 4 / 16 laps)
GAUSS_NEWTON_MAX_ITERATIONS = 10


def optimize_gauss_newton(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> LmResult:
    """Gauss-Newton to convergence (gtsam's default tolerances), Levenberg-Marquardt from
    ``initial`` when it fails: singular, not finite, not converged within
    GAUSS_NEWTON_MAX_ITERATIONS, or ending above the start's error. ``init`` of the result names
    the solver ("gauss-newton" or "lm").

    Unlike gtsam's GaussNewtonOptimizer.optimize, which stops at the first step that raises the
    error, a step may raise it: from a composed chain whose heading is off by the anchored
    factors' disagreement, the first full step overshoots (a 16-lap replay of the loop scenario:
    error 9029 -> 154040 -> 2842.05 -> 2841.85) and the second lands on the optimum. LM rejects
    that step and then crawls along the chain's weak modes under its damping (22 iterations
    there, 4 at 4 laps), an iteration count that grows with the log."""
    params = gtsam.GaussNewtonParams()
    # the ordering gtsam would compute again at every iteration (COLAMD of the same structure)
    params.setOrdering(graph.orderingCOLAMD())
    start_error = float(graph.error(initial))
    try:
        opt = gtsam.GaussNewtonOptimizer(graph, initial, params)
        prev = start_error
        for it in range(1, GAUSS_NEWTON_MAX_ITERATIONS + 1):
            opt.iterate()
            err = float(opt.error())
            if not np.isfinite(err):
                break
            if abs(prev - err) <= max(params.getAbsoluteErrorTol(), params.getRelativeErrorTol() * prev):
                if err <= start_error:
                    return LmResult(opt.values(), start_error, err, it, init="gauss-newton")
                break
            prev = err
    except RuntimeError as exc:
        log.info("Gauss-Newton failed (%s); Levenberg-Marquardt instead", exc_line(exc))
    res = optimize_lm(graph, initial)
    res.init = "lm"
    return res


def g2o_factor_graph(g: G2oGraph) -> gtsam.NonlinearFactorGraph:
    """The g2o edges as BetweenFactorPose2 with full-information Gaussian noise (+ FIX priors)."""
    graph = gtsam.NonlinearFactorGraph()
    for e in g.edges:
        noise = gtsam.noiseModel.Gaussian.Information(e.information)
        graph.add(gtsam.BetweenFactorPose2(X(e.i), X(e.j), pose2(e.measured), noise))
    for vid in g.fixed:
        p = g.vertices.get(vid, np.zeros(3))
        graph.add(gtsam.PriorFactorPose2(X(vid), pose2(p), gtsam.noiseModel.Diagonal.Sigmas(GAUGE_PRIOR_SIGMAS)))
    return graph


def composed_odometry(g: G2oGraph) -> gtsam.Values:
    """Initial guess by composing the odometry edges (i -> i+1) from the first vertex at the
    origin (or at its VERTEX_SE2 value); a vertex that no odometry edge reaches keeps its
    VERTEX_SE2 value.

    Raises:
        RadarSlamError: a vertex is reached by no odometry edge and has no VERTEX_SE2 line.
    """
    ids = g.vertex_ids
    odo: dict[int, G2oEdge] = {}
    for e in g.edges:
        if e.j == e.i + 1 and e.i not in odo:
            odo[e.i] = e
    values = gtsam.Values()
    prev = None
    for vid in ids:
        if prev is not None and vid == prev[0] + 1 and prev[0] in odo:
            p = prev[1].compose(pose2(odo[prev[0]].measured))
        elif vid in g.vertices:
            p = pose2(g.vertices[vid])
        elif prev is None:
            p = gtsam.Pose2()
        else:
            raise RadarSlamError(f"{g.path}: vertex {vid} has no VERTEX_SE2 line and no odometry edge from {vid - 1}")
        values.insert(X(vid), p)
        prev = (vid, p)
    return values


def file_vertices(g: G2oGraph) -> gtsam.Values:
    values = gtsam.Values()
    for vid, v in g.vertices.items():
        values.insert(X(vid), pose2(v))
    return values


def _anchored_diagonal_copy(graph: gtsam.NonlinearFactorGraph, anchor_key: int) -> gtsam.NonlinearFactorGraph:
    """LAGO accepts only diagonal noise and needs an anchor: keep each factor's marginal
    variances (an approximation used for the initial guess only) and pin the first key."""
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if not isinstance(f, gtsam.BetweenFactorPose2):
            continue
        cov = np.linalg.inv(f.noiseModel().information())
        k = f.keys()
        out.add(gtsam.BetweenFactorPose2(k[0], k[1], f.measured(), gtsam.noiseModel.Diagonal.Variances(np.diag(cov))))
    out.add(gtsam.PriorFactorPose2(anchor_key, gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(GAUGE_PRIOR_SIGMAS)))
    return out


def lago_initial(graph: gtsam.NonlinearFactorGraph, anchor_key: int) -> gtsam.Values:
    """gtsam.lago (linear orientation estimate then linear positions) on a diagonal copy."""
    return gtsam.lago.initialize(_anchored_diagonal_copy(graph, anchor_key))


def chordal_initial(graph: gtsam.NonlinearFactorGraph, anchor_key: int) -> gtsam.Values:
    """Chordal relaxation through the 3D embedding: each Pose2 factor becomes a Pose3 factor in
    the plane (z, roll, pitch held stiff), solved by gtsam.InitializePose3, projected back."""
    g3 = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if not isinstance(f, gtsam.BetweenFactorPose2):
            continue
        info2 = f.noiseModel().information()
        info3 = np.diag([1e6, 1e6, 0.0, 0.0, 0.0, 1e6]).astype(float)
        # Pose3 tangent order is (rx, ry, rz, tx, ty, tz); Pose2 is (x, y, theta)
        idx = [3, 4, 2]
        for a in range(3):
            for b in range(3):
                info3[idx[a], idx[b]] = info2[a, b]
        m = f.measured()
        p3 = gtsam.Pose3(gtsam.Rot3.Rz(m.theta()), gtsam.Point3(m.x(), m.y(), 0.0))
        k = f.keys()
        g3.add(gtsam.BetweenFactorPose3(k[0], k[1], p3, gtsam.noiseModel.Gaussian.Information(info3)))
    g3.add(gtsam.PriorFactorPose3(anchor_key, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    v3 = gtsam.InitializePose3.initialize(g3)
    out = gtsam.Values()
    for key in v3.keys():
        p = v3.atPose3(key)
        out.insert(key, gtsam.Pose2(p.x(), p.y(), p.rotation().yaw()))
    return out


INITS = ("auto", "odometry", "vertices", "lago", "chordal")


def optimize_g2o(g: G2oGraph, init: str = "auto", max_iterations: int | None = None) -> LmResult:
    """Optimise a g2o graph with gtsam LM from the chosen initial guess.

    ``init``: ``odometry`` (composed odometry edges), ``vertices`` (the file's VERTEX_SE2),
    ``lago``, ``chordal`` or ``auto``. Rule for ``auto``: run LM from composed odometry, from
    LAGO and from the chordal relaxation, and keep the lowest final error (ties go to the
    earlier one, odometry first). Neither robust start depends on the odometry chain's
    accumulated heading, so they escape the local minima that composed odometry falls into on
    graphs with long loops and heading drift; on such a graph (tests/test_graph.py) LAGO, whose
    orientations are unwrapped along the odometry path, can stall too while chordal does not,
    hence both. Each LM run costs about as much as one, so ``auto`` costs ~3x. ``tried``
    reports every start's (initial, final) error.

    Raises:
        RadarSlamError: unknown init name, or no initial guess possible.
    """
    if init not in INITS:
        raise RadarSlamError(f"unknown initialisation {init!r} (one of {', '.join(INITS)})")
    graph = g2o_factor_graph(g)
    anchor = X(g.vertex_ids[0])
    starts = {
        "odometry": lambda: composed_odometry(g),
        "vertices": lambda: file_vertices(g),
        "lago": lambda: lago_initial(graph, anchor),
        "chordal": lambda: chordal_initial(graph, anchor),
    }
    if init == "vertices" and len(g.vertices) < len(g.vertex_ids):
        raise RadarSlamError(f"{g.path}: init 'vertices' needs a VERTEX_SE2 line for every vertex")
    names = ["odometry", "lago", "chordal"] if init == "auto" else [init]
    best: LmResult | None = None
    tried = {}
    for name in names:
        res = optimize_lm(graph, starts[name](), max_iterations)
        res.init = name
        tried[name] = {"initial_error": res.initial_error, "final_error": res.final_error, "iterations": res.iterations}
        log.debug(
            "init %-8s initial error %.6f final error %.6f (%d iterations)",
            name,
            res.initial_error,
            res.final_error,
            res.iterations,
        )
        if best is None or res.final_error < best.final_error * (1 - 1e-9):
            best = res
    assert best is not None
    best.tried = tried
    return best


def values_to_xyyaw(values: gtsam.Values, ids: list[int]) -> np.ndarray:
    return np.array([xyyaw(values.atPose2(X(i))) for i in ids]).reshape(-1, 3)
