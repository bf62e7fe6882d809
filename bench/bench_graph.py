"""Graph benchmarks: real pose graphs to gtsam's reference errors, and how the keyframe graph's
cost grows with log length.

1. ``intel`` and ``manhattan`` (../shared/data/real/posegraphs/): g2o import through the
   project's parser, gtsam LM from composed odometry, final error against the data README's
   reference (six digits), and the ``auto`` robust start.
2. Growth: the keyframe stream of one run of the loop scenario (by default the pipeline's own
   run, ADC cubes through the DSP front-end, recorded once and cached under out/; ``--stream
   oracle`` the run on oracle scans, whose registration factors are overconfident so the final
   batch rejects the true lap closures; its keyframes,
   EKF increments, registrations and verified closures) replayed 1x, 4x and 16x (laps chained,
   each lap closed to the previous one at every tenth keyframe by a closure that measures the
   two keyframes' true relative pose, with noise drawn from its own covariance: see
   :func:`lap_deltas`) through the pipeline's own
   :class:`KeyframeBackend` (see :func:`replay`). Reported: milliseconds per keyframe at each
   length and the growth exponent log(t16 / t1) / log(16) (1 = linear, 2 = quadratic), overall
   and for each part of the stage
   (iSAM2 update, ``latest``, the estimate after a closure, the final batch's loop-free solve,
   marginals and GNC), so that a reader sees where the time goes and which part grows.
   Laps tied to each other form a planar lattice (best possible elimination ~n^1.5); the same
   16 laps chained without the lap-to-lap closures (treewidth constant, elimination O(n)) show
   the growth of the code itself. x1 has no lap-to-lap closures in either case. A bare gtsam
   iSAM2 chain at the same lengths is the dependency's own reference; the variables iSAM2
   re-eliminates and relinearises per step, and one bare gtsam batch solve of the same graph
   (linearize + eliminate + back-substitute) at each length, show how much of the growth is
   gtsam's incremental work and how much the graph's own elimination cost. Times are this thread's CPU time (gtsam
   runs single-threaded here),
   each part's fastest of a few runs, with the spread of whole runs. The pipeline run whose
   stream is replayed is reported too (its closures kept, SLAM ATE and start/end error).
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from radarslam.geometry import wrap_angle

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real" / "posegraphs"
REFERENCE = {"intel": 22.502117, "manhattan": 1774.520535}


def _row(figure: str, value, unit: str = "") -> dict:
    return {"bench": "graph", "figure": figure, "value": value, "unit": unit}


def real_graph_rows() -> list[dict]:
    from radarslam.backend.g2o import read_g2o
    from radarslam.backend.graph import optimize_g2o

    rows = []
    for name, ref in REFERENCE.items():
        p = REAL / f"{name}.g2o"
        if not p.exists():
            rows.append(_row(f"{name}: data", f"absent ({p})"))
            continue
        g = read_g2o(p)
        # this thread's CPU time, as the growth rows (the machine is shared: wall clock would
        # count the waits for a core into either side of the ratio)
        t0 = time.thread_time()
        odo = optimize_g2o(g, init="odometry")
        t_odo = time.thread_time() - t0
        t0 = time.thread_time()
        auto = optimize_g2o(g, init="auto")
        t_auto = time.thread_time() - t0
        rows += [
            _row(f"{name}: final error from composed odometry", f"{odo.final_error:.6f}", "(reference %.6f)" % ref),
            _row(f"{name}: matches reference to 6 digits", f"{odo.final_error:.6f}" == f"{ref:.6f}"),
            _row(f"{name}: final error, auto start ({auto.init})", f"{auto.final_error:.6f}"),
            _row(f"{name}: auto / odometry-only time", t_auto / t_odo, "x (CPU time)"),
        ]
    return rows


#: the replayed streams: ``dsp`` the pipeline's default run of the loop scenario (ADC cubes through
#: the DSP front-end; recorded once and cached under out/, several minutes), ``oracle`` the same
#: run on oracle scans (seconds, but its registration factors are overconfident: docs/tuning.md,
#: "Branch graph6")
STREAMS = ("dsp", "oracle")
CACHE = REPO / "out" / "bench_graph"
#: what a recorded stream depends on: a change to any of these files records it again
STREAM_CODE = ("radarslam/**/*.py", "frontend/**/*.py", "backend/**/*.py", "datasets/**/*.py", "scenarios/loop.yaml")


def stream_code_hash() -> str:
    """12 hex digits over STREAM_CODE's files and the numerical libraries' versions."""
    from radarslam.environment import versions_line

    h = hashlib.sha256(versions_line().encode())
    for f in sorted({f for pattern in STREAM_CODE for f in REPO.glob(pattern)}):
        h.update(str(f.relative_to(REPO)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def _factor_stream(quick: bool, overrides: dict | None = None, stream: str = "dsp"):
    """(the run's stream, its config): keyframes, outcomes, ground truth and what
    :func:`pipeline_rows` reports. ``dsp`` streams without overrides are cached (pickled,
    keyed by :func:`stream_code_hash` and the overrides, written atomically)."""
    from radarslam.backend.config import _merge, load_config

    if stream not in STREAMS:
        raise ValueError(f"unknown stream {stream!r} (one of {', '.join(STREAMS)})")
    base = {"kiss_icp_peer": False} | ({"frontend": {"source": "oracle"}} if stream == "oracle" else {})
    cfg = load_config(overrides=_merge(base, overrides or {}))
    frames = 800 if quick else None
    if stream == "oracle":
        return _record(cfg, frames, with_cubes=False), cfg
    key = hashlib.sha256(json.dumps(overrides or {}, sort_keys=True).encode()).hexdigest()[:8]
    path = CACHE / stream_code_hash() / f"loop_dsp_{frames or 'all'}_{key}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes()), cfg
    res = _record(cfg, frames, with_cubes=True)
    from radarslam.atomic import write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, pickle.dumps(res))
    return res, cfg


def _record(cfg, frames: int | None, with_cubes: bool) -> SimpleNamespace:
    """One pipeline run of the loop scenario, reduced to what the replay and its rows read."""
    from radarslam.backend.pipeline import SlamPipeline
    from radarslam.datasets import open_log

    log = open_log(REPO / "scenarios" / "loop.yaml", with_cubes=with_cubes)
    full = SlamPipeline(cfg).run(log, progress=False, max_frames=frames)
    keep = ("outcomes", "keyframes", "ground_truth", "keyframe_poses", "graph_info", "counts", "loops", "slam")
    return SimpleNamespace(**{k: getattr(full, k) for k in keep})


#: parts of the graph stage, in the order they are printed (incremental, then final batch)
INCREMENTAL = ("add", "latest", "isam2_update", "isam2_after_loop", "full_estimate")
BATCH = ("loop_free_lm", "marginals_gate", "gnc_reduce", "gnc", "final_gn", "final_lm", "batch_other")
LABEL = {
    "add": "add_pose / add_between (Python, gtsam containers)",
    "latest": "latest / solved: iSAM2 estimate of one pose",
    "isam2_update": "iSAM2 update per keyframe",
    "isam2_after_loop": "iSAM2 update with a closure's extra relinearisation steps",
    "full_estimate": "poses(): the full estimate (only when the final batch fails)",
    "loop_free_lm": "batch: loop-free solve (chain start + Gauss-Newton)",
    "marginals_gate": "batch: loop-free Marginals + closure gate",
    "gnc_reduce": "batch: the loop-free graph marginalised onto the closures' endpoints",
    "gnc": "batch: GNC (graph.gnc_scope: over the endpoints or the whole graph)",
    "final_gn": "batch: Gauss-Newton of the whole graph with GNC's closures",
    "final_lm": "batch: LM (no GNC)",
    "batch_other": "batch: graph copies, iSAM2 estimate",
}
#: a lap-to-lap closure every this many keyframes, and its covariance (3 cm, 0.57 deg; its
#: measurement is the truth plus noise drawn from it)
LAP_CLOSURE_EVERY = 10
LAP_CLOSURE_COV = np.diag([1e-3, 1e-3, 1e-4])


def lap_deltas(res) -> np.ndarray:
    """(K, 3) the true pose of keyframe k of a replayed lap in keyframe k of the lap before.

    The replay chains lap r from where lap r - 1 ended (its first step is the run's step 0 -> 1),
    so in truth lap r is lap 0 moved by D, the true pose of lap 1's first keyframe in the
    world: D = T_{K-1} step_01 T_0^-1 with T_k the ground truth at keyframe k. The relative pose
    T_k^-1 D T_k is then the same for every pair of laps. The loop scenario ends where it
    started, so these are a few centimetres; what puts lap r 0.5 m and degrees from lap r - 1
    in the replay is the run's odometry drift, which the closures correct. Zeros without
    ground truth."""
    from radarslam.geometry import between, compose

    truth = _lap_truth(res)
    if truth is None:
        return np.zeros((len(res.keyframes), 3))
    T, D = truth
    return np.array([between(t, compose(D, t)) for t in T])


def _lap_truth(res) -> tuple[np.ndarray, np.ndarray] | None:
    """(K, 3) the ground truth at the run's keyframes and D, the pose lap r + 1 is lap r moved
    by (:func:`lap_deltas`); None without ground truth."""
    from radarslam.geometry import between, compose

    gt = res.ground_truth
    if gt is None:
        return None
    T = np.array([gt.xyyaw[int(np.argmin(np.abs(gt.t - kf.t)))] for kf in res.keyframes])
    return T, compose(compose(T[-1], between(T[0], T[1])), between(T[0], np.zeros(3)))


def _timed_graph_class():
    from radarslam.backend.graph import KeyframeGraph

    class TimedGraph(KeyframeGraph):
        """The pipeline's graph, with this thread's CPU time per part of the graph stage
        (``parts``; ``cov_bound`` is the loop-closure stage's, not in the totals). Inside
        ``optimize_batch`` only its own ``batch_timing_s`` counts."""

        def __init__(self, config, clock):
            super().__init__(config)
            self.clock = clock
            self.parts = dict.fromkeys(INCREMENTAL + ("cov_bound",), 0.0)
            self._in_batch = False
            self._inner = [0.0]  # seconds of timed calls nested in the current one

        def _timed(self, part, fn, *args, **kwargs):
            # a read commits the pending iSAM2 update first: that update counts as an update,
            # not as the read it is nested in
            if self._in_batch:
                return fn(*args, **kwargs)
            t0 = self.clock()
            self._inner.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                dt = self.clock() - t0
                inner = self._inner.pop()
                self.parts[part] += dt - inner
                self._inner[-1] += dt

        def add_pose(self, *args, **kwargs):
            return self._timed("add", super().add_pose, *args, **kwargs)

        def add_between(self, *args, **kwargs):
            return self._timed("add", super().add_between, *args, **kwargs)

        def latest(self, k):
            return self._timed("latest", super().latest, k)

        def solved(self, k):
            return self._timed("latest", super().solved, k)

        def update(self, extra_iterations=None):
            part = "isam2_after_loop" if extra_iterations or self._extra_due else "isam2_update"
            if not self._new_factors.size() and not self._new_values.size():
                return super().update(extra_iterations)  # nothing pending: no update, not timed
            return self._timed(part, super().update, extra_iterations)

        def poses(self):
            return self._timed("full_estimate", super().poses)

        def relative_cov_bound(self, i, k):
            return self._timed("cov_bound", super().relative_cov_bound, i, k)

        def optimize_batch(self):
            self._in_batch = True
            try:
                return super().optimize_batch()
            finally:
                self._in_batch = False

    return TimedGraph


class _RecordedRegistration:
    """Scan-to-map registration replayed from a run's outcomes (lap after lap): the recorded
    result when the replay's guess is the recorded one, else the recorded correction applied
    to the replay's guess. The back-end's gate and anchor decide on it again; no map is kept."""

    def __init__(self, config, outcomes):
        from radarslam.backend.registration import ScanToMapRegistration

        self._prepare = ScanToMapRegistration(config).prepare
        self.outcomes = outcomes
        self.k = 0  # keyframes added so far

    def prepare(self, xy):
        return self._prepare(xy)

    def _outcome(self):
        return self.outcomes[self.k % len(self.outcomes)]

    def empty(self) -> bool:
        # no recorded result (an empty map, or a lap's first keyframe): no registration factor
        return self._outcome().registration is None

    def rebuild(self, scans, poses) -> None:
        """Nothing to rebuild: the recorded results were aligned against the recorded run's map
        (``graph.registration_map`` there); the back-end's re-reads of the rows stay timed."""

    def register(self, src, guess):
        from dataclasses import replace

        from radarslam.geometry import between, compose

        o = self._outcome()
        if np.array_equal(guess, o.registration_guess):
            return o.registration
        return replace(o.registration, pose=compose(guess, between(o.registration_guess, o.registration.pose)))

    def add(self, src, pose) -> None:
        self.k += 1


class _RecordedCloser:
    """The loop closer replayed from a run's outcomes: each keyframe's verified closures
    (offset by the lap), and with ``lap_closures`` (K, 3) one to the same keyframe a lap
    earlier every LAP_CLOSURE_EVERY keyframes, measuring ``lap_closures[k]`` (:func:`lap_deltas`)
    plus noise from LAP_CLOSURE_COV (seeded by the keyframe); the back-end's selection,
    deferral and cooldown decide."""

    def __init__(self, outcomes, lap_closures: np.ndarray | None):
        self.outcomes, self.lap_closures = outcomes, lap_closures
        self._noise = np.linalg.cholesky(LAP_CLOSURE_COV)
        self.n_candidates = self.n_rejected = self.n_ambiguous = 0
        self._proposed: dict[int, object] = {}

    def add_keyframe(self, k, scans, poses) -> None:
        pass

    def candidates(self, gid, times, poses):
        from dataclasses import replace

        from radarslam.backend.loop_closure import LoopClosure
        from radarslam.geometry import compose

        K = len(self.outcomes)
        r, k = divmod(gid, K)
        self._proposed = {lc.i + r * K: replace(lc, i=lc.i + r * K, j=gid) for lc in self.outcomes[k].verified}
        if self.lap_closures is not None and r > 0 and k % LAP_CLOSURE_EVERY == 0:
            i = (r - 1) * K + k
            noise = self._noise @ np.random.default_rng(gid).standard_normal(3)
            delta = compose(self.lap_closures[k], noise)
            self._proposed[i] = LoopClosure(i, gid, delta, LAP_CLOSURE_COV, 1.0, 0, "lap")
        return [(i, lc.source, lc.delta) for i, lc in self._proposed.items()]

    def verify(self, i, k, guess, scans, poses, how, chain_cov=None):
        self.n_candidates += 1
        return self._proposed[i]


def replay(res, cfg, reps: int, lap_closures: bool = True) -> dict:
    """Feed ``reps`` chained copies of the run's keyframe stream (its keyframes and EKF
    increments) to a fresh :class:`KeyframeBackend`, the pipeline's own back-end object, with
    the registration and the loop closer replayed from the run's outcomes (the gate, anchors,
    yaw-bias filter, closure selection, deferral and cooldown run again); then ``finish()``.
    A 1x replay is the pipeline's own graph (reported as the poses' difference).

    Returns CPU seconds per part (keys of INCREMENTAL and BATCH), ``keyframes``, ``loops``, the
    batch's iteration counts, ``cov_bound_ms``: the cost of one ``relative_cov_bound`` (two
    iSAM2 marginals; the loop-closure stage calls it per candidate) at the final length, and
    the batch's ``poses`` (K, 3), ``info`` and the replayed ``graph``.
    """
    from radarslam.backend.graph import KeyframeGraph
    from radarslam.backend.keyframe_backend import KeyframeBackend
    from radarslam.backend.keyframes import Keyframe

    outcomes, kfs = res.outcomes, res.keyframes
    K = len(outcomes)
    lap_s = kfs[-1].t - kfs[0].t + (kfs[1].t - kfs[0].t)
    # CPU time of this thread (gtsam here runs single-threaded): the machine is shared, and
    # waiting for a core is not the graph's cost; process time would also count numpy's
    # OpenBLAS threads spinning after a call (seen: the same GNC at 1x or 2x the CPU time)
    clock = time.thread_time
    g = _timed_graph_class()(cfg.graph, clock)
    be = KeyframeBackend(
        cfg,
        registration=_RecordedRegistration(cfg.registration, outcomes),
        closer=_RecordedCloser(outcomes, lap_deltas(res) if lap_closures else None),
        graph=g,
    )
    for r in range(reps):
        for k, kf in enumerate(kfs):
            gid = r * K + k
            inc = outcomes[k].increment if k else outcomes[1].increment  # lap r starts where r - 1 ended
            copy = Keyframe(gid, kf.frame_index, kf.t + r * lap_s, kf.T_world_robot_ekf, kf.xy_robot, kf.mode)
            be.add_keyframe(copy, None if gid == 0 else inc)
    n = len(be)
    # one relative_cov_bound at the final length, between poses one lap apart
    probes = [(max(0, n - 1 - q - K), n - 1 - q) for q in range(0, 40, 2)]
    t0 = clock()
    for i, j in probes:
        g.relative_cov_bound(i, j)
    cov_bound_ms = 1e3 * (clock() - t0) / len(probes)
    t0 = clock()
    poses, info = be.finish()
    t_batch = clock() - t0
    t = {**{p: g.parts[p] for p in INCREMENTAL}, **dict.fromkeys(BATCH, 0.0)}
    for name, sec in g.batch_timing_s.items():
        t[name] += sec
    t["batch_other"] = max(0.0, t_batch - sum(g.batch_timing_s.values()))
    online = KeyframeGraph.poses(g)  # after the timed parts: not a part of the stage
    lap = np.array([lc.source == "lap" for lc in be.loops], dtype=bool)
    weights = g.loop_weights if g.loop_weights is not None else np.ones(len(be.loops))
    return {
        **t,
        "ate_final_m": _replay_ate(res, reps, poses),
        "ate_online_m": _replay_ate(res, reps, online),
        "keyframes": n,
        "loops": len(be.loops),
        "cov_bound_ms": cov_bound_ms,
        "loop_free_iterations": info.get("loop_free_iterations"),
        "loop_free_solver": info.get("loop_free_solver"),
        "gnc_base": info.get("gnc_base"),
        "loops_kept": info.get("loops_kept"),
        "lap_closures": int(lap.sum()),
        "lap_closures_kept": int(np.sum(weights[lap] > 0.5)),
        "poses": poses,
        "info": info,
        "graph": g,
        "isam_reeliminated": g.isam_stats["reeliminated"] / max(1, g.isam_stats["updates"]),
        "isam_relinearized": g.isam_stats["relinearized"] / max(1, g.isam_stats["updates"]),
    }


def _replay_ate(res, reps: int, poses: np.ndarray) -> float:
    """Keyframe ATE (m, evo SE(2) alignment) of replayed poses against the replay's truth: lap r
    is the run's ground truth at its keyframes moved by D^r (:func:`lap_deltas`). NaN without
    ground truth."""
    from radarslam.eval.trajectory import ate, to_evo
    from radarslam.geometry import compose
    from radarslam.types import Trajectory2D

    truth = _lap_truth(res)
    if truth is None:
        return float("nan")
    T, D = truth
    laps, lap = [T], T
    for _ in range(1, reps):
        lap = np.array([compose(D, p) for p in lap])
        laps.append(lap)
    truth = np.vstack(laps)
    t = np.arange(len(truth), dtype=float)
    ref = Trajectory2D(t, truth[:, 0], truth[:, 1], truth[:, 2])
    est = Trajectory2D(t, poses[:, 0], poses[:, 1], poses[:, 2])
    return float(ate(to_evo(ref), to_evo(est))["rmse"])


def batch_solve_reference(g, poses: np.ndarray, repeat: int = 3) -> float:
    """CPU seconds (fastest of ``repeat``) of one bare gtsam Gauss-Newton step over the whole
    replayed graph at its optimum: linearize, multifrontal elimination (gtsam's default
    ordering), back-substitution. What one full solve of that graph costs at that length,
    whatever the incremental solver does."""
    import gtsam
    from gtsam.symbol_shorthand import X

    values = gtsam.Values()
    for k, p in enumerate(poses):
        values.insert(X(k), gtsam.Pose2(*map(float, p)))
    best = math.inf
    for _ in range(repeat):
        t0 = time.thread_time()
        g.plain.linearize(values).eliminateMultifrontal().optimize()
        best = min(best, time.thread_time() - t0)
    return best


def isam2_chain_reference(cfg, n: int, relinearize: bool = True) -> float:
    """CPU seconds for ``n`` bare gtsam iSAM2 updates of a pure odometry chain (a prior, one
    BetweenFactorPose2 a step, fresh containers per update, the pipeline's ISAM2Params, or
    with ``relinearize`` False those without relinearisation), no project code: the
    dependency's own per-update cost at that length. It grows faster than linearly for two
    reasons of gtsam's, each a walk over the whole tree (docs/tuning.md "Branch graph11"):
    the destructor of each update's temporary Bayes tree, whose roots are by then the
    tree's own (gtsam 4.3's non-recursive destructor, PR #1441, visits every clique below
    them), and on every ``relinearizeSkip``-th update the relinearisation check (every
    variable's delta, then every clique for the marked ones' ancestors)."""
    import gtsam
    from gtsam.symbol_shorthand import X

    from radarslam.backend.graph import _isam2_params

    params = _isam2_params(cfg.graph)
    params.enableRelinearization = relinearize
    isam = gtsam.ISAM2(params)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.02, 0.02, 0.005]))
    step = gtsam.Pose2(0.5, 0.0, 0.02)
    pose = gtsam.Pose2()
    t0 = time.thread_time()
    for k in range(n):
        f, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            f.add(gtsam.PriorFactorPose2(X(0), pose, noise))
        else:
            f.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), step, noise))
            pose = isam.calculateEstimatePose2(X(k - 1)).compose(step)
        v.insert(X(k), pose)
        isam.update(f, v)
    return time.thread_time() - t0


def _total(o: dict) -> float:
    return sum(o[p] for p in INCREMENTAL + BATCH)


def _exp(a: float, b: float, ratio: float) -> float:
    return math.log(b / a) / math.log(ratio) if a > 0 and b > 0 else float("nan")


def pipeline_rows(res, stream: str) -> list[dict]:
    """The run whose factor stream is replayed: its closures, and SLAM against ground truth."""
    from radarslam.eval.trajectory import associate, ate, to_evo
    from radarslam.geometry import between

    gi = res.graph_info
    rows = [
        _row(
            f"loop ({stream} stream) pipeline: closures in the graph (deferred to the batch) / kept by the batch",
            f"{res.counts.get('loop_closures', len(res.loops))} ({res.counts.get('loop_deferred', 0)}) / "
            f"{gi.get('loops_kept')}",
            f"loop-free start {gi.get('loop_free_start')}, "
            f"{gi.get('loop_free_iterations')} {gi.get('loop_free_solver')} iterations",
        )
    ]
    if res.ground_truth is not None:
        ref, est = associate(to_evo(res.ground_truth), to_evo(res.slam))
        gt, sl = res.ground_truth, res.slam
        g0, g1 = (gt.xyyaw[int(np.argmin(np.abs(gt.t - t)))] for t in (sl.t[0], sl.t[-1]))
        se = between(sl.xyyaw[0], sl.xyyaw[-1])[:2] - between(g0, g1)[:2]
        rows.append(
            _row(
                f"loop ({stream} stream) pipeline: SLAM ATE / start-end error",
                f"{ate(ref, est)['rmse']:.3f} / {float(np.hypot(*se)):.3f}",
                "m",
            )
        )
    return rows


def _best(res, cfg, r: int, lap_closures: bool, repeat: dict[int, int]) -> dict:
    """The replay at ``r`` laps, run ``repeat[r]`` times: each part's fastest, the whole runs' totals."""
    runs = []
    for _ in range(repeat.get(r, 1)):
        o = replay(res, cfg, r, lap_closures)
        if not runs:
            o["batch_solve_s"] = batch_solve_reference(o["graph"], o["poses"])
        del o["graph"]  # a finished run's graph kept alive would load the next runs' heap
        runs.append(o)
    totals = [_total(o) for o in runs]
    return {
        **runs[0],
        **{p: min(o[p] for o in runs) for p in INCREMENTAL + BATCH + ("cov_bound_ms",)},
        "run_totals": totals,
    }


def _length_rows(name: str, r: int, o: dict, what: str) -> list[dict]:
    """The rows of one replay length: keyframes and closures, the lap closures kept, the ATE,
    the graph stage per keyframe."""
    rows = []
    rows.append(
        _row(
            f"loop x{r} {name}: keyframes / closures / kept by the final batch",
            f"{o['keyframes']} / {o['loops']} / {o['loops_kept']}",
            what,
        )
    )
    if o["lap_closures"]:
        rows.append(
            _row(
                f"loop x{r} {name}: lap-to-lap closures kept by the final batch",
                f"{o['lap_closures_kept']} of {o['lap_closures']}",
                "(true closures: a batch that drops them solves a cheaper problem)",
            )
        )
    rows.append(
        _row(
            f"loop x{r} {name}: keyframe ATE, final batch / online iSAM2",
            f"{o['ate_final_m']:.3f} / {o['ate_online_m']:.3f}",
            "m, against the replay's truth (evo SE(2) alignment; lap_deltas)",
        )
    )
    spread = [1e3 * t / o["keyframes"] for t in o["run_totals"]]
    rows.append(
        _row(
            f"loop x{r} {name}: graph stage per keyframe",
            1e3 * _total(o) / o["keyframes"],
            f"ms (each part's fastest of {len(spread)} runs; whole runs {min(spread):.3f} .. {max(spread):.3f})",
        )
    )
    return rows


def _variant_rows(name: str, runs: dict, what: str, reps: tuple[int, ...]) -> list[dict]:
    """One variant's rows (with or without the lap-to-lap closures): keyframes, cost per keyframe,
    growth exponents, and each part per keyframe with its own exponent."""
    hi = reps[-1]
    at = ", ".join(f"x{r}" for r in reps)  # the lengths, for the labels
    rows = [row for r in reps for row in _length_rows(name, r, runs[r], what)]
    lo, top = runs[reps[0]], runs[hi]
    rows.append(
        _row(
            f"{name}: graph cost growth exponent (x1 -> x{hi})",
            _exp(_total(lo), _total(top), hi),
            "(1 linear, 2 quadratic)",
        )
    )
    rows.append(_row(f"{name}: graph cost ratio x{hi} / x1", _total(top) / _total(lo), f"x (linear would be {hi})"))
    if hi > 4:
        rows.append(
            _row(
                f"{name}: graph cost growth exponent (x4 -> x{hi})",
                _exp(_total(runs[4]), _total(top), hi / 4),
                "(1 linear, 2 quadratic)",
            )
        )
    # where the time goes: each part per keyframe at each length, and its own exponent
    for part in INCREMENTAL + BATCH:
        per_kf = [1e3 * runs[r][part] / runs[r]["keyframes"] for r in reps]
        if max(per_kf) == 0:
            continue
        share = top[part] / _total(top)
        exps = f"exp x1->x{hi} {_exp(lo[part], top[part], hi):.2f}"
        if hi > 4:
            exps += f", x4->x{hi} {_exp(runs[4][part], top[part], hi / 4):.2f}"
        rows.append(
            _row(
                f"  {name}: {LABEL[part]} (ms/kf at {at})",
                " / ".join(f"{v:.3f}" for v in per_kf),
                f"{exps}; {100 * share:.0f} % at x{hi}",
            )
        )
    rows.append(
        _row(
            f"  {name}: loop-free solve iterations ({at})",
            " / ".join(f"{runs[r]['loop_free_iterations']} {runs[r]['loop_free_solver']}" for r in reps),
            f"GNC inner optimiser {top['gnc_base']}",
        )
    )
    rows.append(
        _row(
            f"  {name}: iSAM2 variables re-eliminated / relinearised per step ({at})",
            " / ".join(f"{runs[r]['isam_reeliminated']:.0f}, {runs[r]['isam_relinearized']:.1f}" for r in reps),
            "gtsam's own work per update: what its cost follows",
        )
    )
    bs = [runs[r]["batch_solve_s"] for r in reps]
    rows.append(
        _row(
            f"  {name}: bare gtsam batch solve of the same graph, once (ms at {at})",
            " / ".join(f"{1e3 * v:.1f}" for v in bs),
            f"exp x1->x{hi} {_exp(bs[0], bs[-1], hi):.2f}"
            + (f", x4->x{hi} {_exp(bs[1], bs[-1], hi / 4):.2f}" if hi > 4 else "")
            + " (linearize + eliminate + back-substitute: the graph's own elimination cost)",
        )
    )
    rows.append(
        _row(
            f"  {name}: relative_cov_bound per call ({at})",
            " / ".join(f"{runs[r]['cov_bound_ms']:.3f}" for r in reps),
            "ms (loop-closure stage, per candidate; not in the graph stage)",
        )
    )
    return rows


def growth_rows(quick: bool, overrides: dict | None = None, stream: str = "dsp") -> list[dict]:
    res, cfg = _factor_stream(quick, overrides, stream)
    reps = (1, 4) if quick else (1, 4, 16)
    hi = reps[-1]
    # one throw-away run first: the first calls into gtsam pay one-off costs that would make
    # x1 look slow and flatter the exponents; each length is then run a few times and each
    # part's fastest kept (x1 more often than x16: the machine's load can steepen the growth
    # figures, not hide growth)
    replay(res, cfg, 1)
    repeat = {1: 5, 4: 3, 16: 3}

    out = {r: _best(res, cfg, r, True, repeat) for r in reps}
    x1 = replay(res, cfg, 1)
    d = x1["poses"] - res.keyframe_poses
    d[:, 2] = wrap_angle(d[:, 2])  # a yaw near +-pi on one side and the other is no difference
    # Laps tied to each other make the graph a planar lattice (laps x keyframes), whose sparse
    # elimination costs at best n^1.5 (nested dissection): that is the graph, not the code.
    # The same laps chained without lap-to-lap closures (only each lap's own closures) have
    # constant treewidth: elimination is O(n), so what grows faster there is the code's.
    # x1 has no lap-to-lap closures either, so x1 -> x16 is one kind of workload here.
    chain = {r: (out[r] if r == 1 else _best(res, cfg, r, False, repeat)) for r in reps}
    rows = pipeline_rows(res, stream)
    rows.append(
        _row(
            "x1 replay through KeyframeBackend vs the pipeline: max keyframe pose difference (xy / yaw)",
            f"{np.abs(d[:, :2]).max():.1e} / {np.abs(d[:, 2]).max():.1e}",
            f"m / rad; closures kept {x1['loops_kept']} vs {res.graph_info.get('loops_kept')}",
        )
    )
    for name, runs, what in (
        ("with lap-to-lap closures", out, "x1 has none, x4/x16 one every 10th keyframe"),
        ("without lap-to-lap closures", chain, "each lap's own closures only"),
    ):
        rows += _variant_rows(name, runs, what, reps)
    K = out[1]["keyframes"]
    for relinearize, what in ((True, ""), (False, ", relinearisation off")):
        ref = {r: min(isam2_chain_reference(cfg, r * K, relinearize) for _ in range(repeat.get(r, 1))) for r in reps}
        rows.append(
            _row(
                f"bare gtsam iSAM2, pure chain{what}, update + one-pose estimate (ms/kf at "
                + ", ".join(f"x{r}" for r in reps)
                + ")",
                " / ".join(f"{1e3 * ref[r] / (r * K):.3f}" for r in reps),
                f"exp x1->x{hi} {_exp(ref[1], ref[hi], hi):.2f}"
                + (f", x4->x{hi} {_exp(ref[4], ref[hi], hi / 4):.2f}" if hi > 4 else "")
                + " (the dependency alone at the same lengths"
                + ("; the growth left is mostly the tree destructor's walk)" if what else ")"),
            )
        )
    return rows


def run(quick: bool = False, overrides: dict | None = None, stream: str = "dsp") -> list[dict]:
    return real_graph_rows() + growth_rows(quick, overrides, stream)


def _overrides(sets: list[str]) -> dict:
    """``--set section.key=value`` (YAML value) as nested overrides of the replayed run's config."""
    import yaml

    out: dict = {}
    for item in sets:
        key, _, value = item.partition("=")
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    return out


if __name__ == "__main__":
    import argparse

    from radarslam.environment import versions_line

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--set", dest="sets", action="append", default=[], help="config override, e.g. graph.isam2_batch_keyframes=1"
    )
    ap.add_argument(
        "--stream", choices=STREAMS, default="dsp", help="the replayed run: dsp (default, cached) or oracle scans"
    )
    a = ap.parse_args()
    print(f"environment: {versions_line()}")
    for r in run(quick=False, overrides=_overrides(a.sets), stream=a.stream):
        print(f"{r['figure']:<104} {r['value']!s:>22} {r['unit']}")
