"""The keyframe back-end replayed on a run's recorded keyframes, and its registrations against
ground truth (docs/tuning.md "Branch drift6", "Branch walls7").

``python bench/registration_replay.py --record SOURCE RUN REC.pkl [radarslam run options]``:
``radarslam run SOURCE -o RUN ...`` with the back-end's inputs (keyframes, EKF increments and
the per-frame state the result needs) pickled into REC.pkl.

``python bench/registration_replay.py REC.pkl SOURCE OUT [--set k=v ...] [--true-map]
[--plan-scans] [--every N]``: the keyframes through a fresh back-end with this config (front-end
and EKF do not depend on the back-end, so this is what a full run with the same settings gives),
the map stage, the outputs and ``radarslam eval OUT``; then the registration factors' errors (as
they entered the graph) against the true relative poses with their NEES (3 dof: mean 3), and,
every 12th keyframe (or every N-th with ``--every N``), its factor's error and sigma, its
scan-to-map pose and its optimised pose against the truth (along / across the true heading,
yaw).

``--true-map``: every scan enters the registration's map at its keyframe's true pose (the
registration's own error without the map's; with ``graph.registration_map: registration``, so
that no rebuild moves them). ``--plan-scans``: every keyframe scan keeps only its points within
0.3 m of a floor-plan wall or object at its true pose (an oracle ghost filter: what the
off-plan points cost the registration; docs/tuning.md "Branch walls7"). ``--filter-stats``
(with ``--set scan_filter.enabled=true``): the points the free-space scan filter dropped
against the oracle's off-plan points of the same down-sampled scans (docs/tuning.md "Branch
walls8").
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np

import radarslam.backend.pipeline as pipeline
from radarslam.geometry import between, transform_xy, wrap_angle

STATE = ("frame_t", "ekf_poses", "frame_kf", "wheel", "last_good", "error")


def record(source: str, run: str, rec: str, options: list[str]) -> None:
    from radarslam.cli import main as cli_main

    increments: list = []
    add, result = pipeline.KeyframeBackend.add_keyframe, pipeline._Run.result

    def recording_add(self, kf, increment):
        increments.append(increment)
        return add(self, kf, increment)

    def recording_result(self):
        state = {k: getattr(self, k) for k in STATE}
        state.update(keyframes=self.keyframes, increments=increments, counts=dict(self.counts))
        Path(rec).write_bytes(pickle.dumps(state))
        return result(self)

    pipeline.KeyframeBackend.add_keyframe = recording_add
    pipeline._Run.result = recording_result
    sys.argv = ["radarslam", "run", source, "-o", run, *options]
    cli_main()


def keep_plan_points(keyframes: list, truth: np.ndarray, floorplan) -> int:
    """An oracle ghost filter: each keyframe scan keeps only its points within the eval's ghost
    distance of a floor-plan wall or object at the keyframe's true pose. Returns the count
    removed."""
    from radarslam.eval.map_quality import GHOST_DISTANCE_M, nearest_structure_distance

    removed = 0
    for kf, T in zip(keyframes, truth):
        keep = nearest_structure_distance(transform_xy(T, kf.xy_robot), floorplan) <= GHOST_DISTANCE_M
        removed += int((~keep).sum())
        kf.xy_robot, kf.mode = kf.xy_robot[keep], np.asarray(kf.mode)[keep]
    return removed


def watch_scan_filter() -> list:
    """(scan, keep mask) of every call of the back-end's free-space scan filter, as it runs."""
    import radarslam.backend.keyframe_backend as kb

    calls: list = []
    keep_outside = kb.keep_outside_free_space

    def watched(src, *args):
        keep = keep_outside(src, *args)
        calls.append((src.copy(), keep.copy()))
        return keep

    kb.keep_outside_free_space = watched
    return calls


def filter_stats(calls: list, truth: np.ndarray, floorplan) -> str:
    """The filter's drops against the off-plan points (> the eval's ghost distance from every
    floor-plan wall and object at the true pose); calls[i] is keyframe i + 1's."""
    from radarslam.eval.map_quality import GHOST_DISTANCE_M, nearest_structure_distance

    n = np.zeros(4, dtype=int)
    for k, (src, keep) in enumerate(calls, start=1):
        off = nearest_structure_distance(transform_xy(truth[k], src), floorplan) > GHOST_DISTANCE_M
        n += [len(src), off.sum(), (~keep).sum(), (~keep & off).sum()]
    return "scan filter: %d points, %d off the plan; dropped %d, %d of them off the plan" % tuple(n)


def replay(rec: str, source: str, out: str, sets: list[str], true_map: bool, plan_scans: bool = False):
    from radarslam.backend.config import for_sensor, load_config
    from radarslam.backend.runner import _write_config, clear_run_outputs, write_outputs
    from radarslam.cli.run import _parse_set
    from radarslam.datasets import open_log

    state = pickle.loads(Path(rec).read_bytes())
    overrides = {"kiss_icp_peer": False, "output_worker": False, **_parse_set(sets)}
    if true_map:
        # the map's scans at the truth, each added once: a rebuild from the graph's estimate
        # would put them back at the estimate
        overrides.setdefault("graph", {})["registration_map"] = "registration"
    log_obj = open_log(source, with_cubes=False)
    cfg = for_sensor(load_config(None, overrides), log_obj.sensor)
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    clear_run_outputs(outp)
    _write_config(outp / "config.yaml", cfg, source)
    if log_obj.scenario_yaml is not None:
        (outp / "scenario.yaml").write_text(log_obj.scenario_yaml)
    run = pipeline._Run(cfg, log_obj)
    for k in STATE:
        setattr(run, k, state[k])
    kf_t = np.array([kf.t for kf in state["keyframes"]])
    if plan_scans:
        n = keep_plan_points(state["keyframes"], log_obj.ground_truth.poses_at(kf_t), log_obj.floorplan)
        print(f"--plan-scans: {n} of the keyframe scans' points off the floor plan removed")
    if true_map:
        truth = log_obj.ground_truth.poses_at(kf_t)
        registration = run.backend.registration
        add = registration.add
        registration.add = lambda src, pose: add(src, truth[len(run.backend.scans) - 1])
    for kf, increment in zip(state["keyframes"], state["increments"]):
        run.keyframes.append(kf)
        run.backend.add_keyframe(kf, increment)
    result = run.result()
    write_outputs(result, outp, cfg, source, 0.0)
    return result, log_obj.ground_truth.poses_at(kf_t)


def error_in(T_true: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(along m, across m, yaw deg) of T - T_true in T_true's heading frame."""
    c, s = np.cos(T_true[2]), np.sin(T_true[2])
    d = T[:2] - T_true[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], np.degrees(wrap_angle(T[2] - T_true[2]))])


def report(result, truth: np.ndarray, every: int | None = None) -> None:
    """The registration factors (anchor -> k, as they entered the graph) against the true
    relative poses; every ``every``-th keyframe's (default: about 12 rows) factor error and
    sigma (along / across m, yaw deg), scan-to-map and optimised errors."""
    outs = result.outcomes
    at = {o.index: o.registration.pose for o in outs if o.registration is not None}
    at[0] = result.keyframes[0].T_world_robot_ekf
    z, nees, rows = [], [], {}
    for o in outs:
        if o.factor_delta is None:
            continue
        e = between(between(truth[o.anchor], truth[o.index]), o.factor_delta)
        e[2] = wrap_angle(e[2])
        C = o.factor_cov
        nees.append(float(e @ np.linalg.solve(C, e)))
        z.append(e / np.sqrt(np.diag(C)))
        rows[o.index] = (e, np.sqrt(np.diag(C)))
    z2 = (np.array(z) ** 2).mean(axis=0)
    print(
        f"registration factors: {len(nees)}, NEES mean {np.mean(nees):.2f}, z^2 along / across / yaw "
        f"{z2[0]:.2f} / {z2[1]:.2f} / {z2[2]:.2f}"
    )
    print("keyframe status anchor: factor error / sigma | scan-to-map error | optimised error")
    print("  (each along m, across m, yaw deg)")
    for o in outs[:: every or max(1, len(outs) // 12)]:
        k = o.index
        reg = error_in(truth[k], at[k]) if k in at else np.full(3, np.nan)
        opt = error_in(truth[k], result.keyframe_poses[k])
        fac = ""
        if k in rows:
            e, sig = rows[k]
            fac = f"{e[0]:+.3f} {e[1]:+.3f} {np.degrees(e[2]):+.2f} / "
            fac += f"{sig[0]:.3f} {sig[1]:.3f} {np.degrees(sig[2]):.2f}"
        print(
            f"  {k:4d} {o.registration_status[:8]:8s} {o.anchor!s:>4s}: {fac:44s} | {reg[0]:+.3f} {reg[1]:+.3f} "
            f"{reg[2]:+.2f} | {opt[0]:+.3f} {opt[1]:+.3f} {opt[2]:+.2f}"
        )


def main(argv: list[str]) -> None:
    if argv and argv[0] == "--record":
        record(argv[1], argv[2], argv[3], argv[4:])
        return
    rec, source, out, rest = argv[0], argv[1], argv[2], argv[3:]
    sets = [rest[i + 1] for i, a in enumerate(rest) if a == "--set"]
    calls = watch_scan_filter() if "--filter-stats" in rest else None
    result, truth = replay(rec, source, out, sets, "--true-map" in rest, "--plan-scans" in rest)
    from radarslam.cli import main as cli_main

    sys.argv = ["radarslam", "eval", out]
    try:
        cli_main()
    except SystemExit:
        pass
    every = int(rest[rest.index("--every") + 1]) if "--every" in rest else None
    report(result, truth, every)
    if calls is not None:
        from radarslam.datasets import open_log

        print(filter_stats(calls, truth, open_log(source, with_cubes=False).floorplan))


if __name__ == "__main__":
    from radarslam.environment import versions_line

    main(sys.argv[1:])
    print(f"environment: {versions_line()}")
