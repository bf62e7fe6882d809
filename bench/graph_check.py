"""A run's pose graph against its log's reference poses (issue 18): is each factor kind's
covariance what its errors show, which closures did the final batch keep, and what would the
batch give with the covariances rescaled.

    python bench/graph_check.py OUT                       # OUT: a `radarslam run` folder
    python bench/graph_check.py OUT --scale loop=9 odometry=4

Reads ``graph.g2o`` (the factors with their information), ``summary.json`` (keyframe times,
closures and whether the batch kept them) and ``ground_truth.tum``. Edge kinds from the
pipeline's order: per keyframe its odometry factor (k-1 -> k) first, then its registration
factor (from an anchor at most ``2 * registration_anchor_keyframes - 1`` back), closures span at
least ``loop_closure.min_keyframe_gap`` keyframes. For each kind: the chi-square of its
measurement against the reference relative pose (3 dof: median 2.37 when the covariance is
right; the reference itself is a corrected log, so its own error is in there too). With
``--scale``: the graph re-solved by the pipeline's own final batch (``KeyframeGraph.
optimize_batch``) with those kinds' covariances multiplied, and the keyframe ATE (SE(2)-aligned
RMSE of the keyframe positions) before and after.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from radarslam.backend.config import GraphConfig
from radarslam.backend.g2o import read_g2o
from radarslam.backend.graph import KeyframeGraph
from radarslam.geometry import between, wrap_angle

#: closures span at least this many keyframes (the default loop_closure.min_keyframe_gap)
MIN_LOOP_GAP = 10


def reference_at_keyframes(out: Path) -> np.ndarray:
    """(K, 3) reference pose at each keyframe time (the nearest ground-truth stamp)."""
    s = json.loads((out / "summary.json").read_text())
    gt = np.loadtxt(out / "ground_truth.tum")
    ref = np.column_stack([gt[:, 1], gt[:, 2], 2 * np.arctan2(gt[:, 6], gt[:, 7])])
    idx = [int(np.argmin(np.abs(gt[:, 0] - t))) for t in s["keyframe_t"]]
    return ref[idx]


def edge_kinds(edges) -> list[str]:
    seen: set[int] = set()
    kinds = []
    for e in edges:
        if e.j - e.i >= MIN_LOOP_GAP:
            kinds.append("loop")
        elif e.j == e.i + 1 and e.j not in seen:
            seen.add(e.j)
            kinds.append("odometry")
        else:
            kinds.append("registration")
    return kinds


def residual(ref: np.ndarray, e) -> np.ndarray:
    r = between(between(ref[e.i], ref[e.j]), np.asarray(e.measured, dtype=float))
    r[2] = wrap_angle(r[2])
    return r


def chi2_rows(ref: np.ndarray, edges, kinds: list[str]) -> None:
    for kind in ("odometry", "registration", "loop"):
        es = [e for e, k in zip(edges, kinds) if k == kind]
        if not es:
            continue
        r = np.array([residual(ref, e) for e in es])
        c2 = np.array([ri @ e.information @ ri for ri, e in zip(r, es)])
        sig = np.array([np.sqrt(np.diag(np.linalg.inv(e.information))) for e in es])
        print(
            f"{kind:13s} {len(es):5d} factors: chi2 vs reference median {np.median(c2):7.2f} (2.37 if right); "
            f"error median {100 * np.median(np.hypot(r[:, 0], r[:, 1])):.1f} cm "
            f"{np.degrees(np.median(np.abs(r[:, 2]))):.2f} deg; sigma median {100 * np.median(sig[:, 0]):.2f} / "
            f"{100 * np.median(sig[:, 1]):.2f} cm {np.degrees(np.median(sig[:, 2])):.3f} deg"
        )


def closure_rows(out: Path, ref: np.ndarray) -> None:
    loops = json.loads((out / "summary.json").read_text())["loops"]
    for name, want in (("kept", True), ("rejected", False)):
        err = []
        for lc in loops:
            if lc["kept"] is want:
                r = between(between(ref[lc["i"]], ref[lc["j"]]), np.asarray(lc["delta"]))
                err.append(np.hypot(r[0], r[1]))
        if err:
            err = np.array(err)
            print(
                f"closures {name:8s} {len(err):4d}: error vs reference median {100 * np.median(err):.1f} cm, "
                f"max {np.max(err):.3f} m, {int(np.sum(err > 0.3))} beyond 0.3 m"
            )


def keyframe_ate(P: np.ndarray, Q: np.ndarray) -> float:
    """SE(2)-aligned RMSE of the positions P against Q (Umeyama without scale)."""
    mp, mq = P[:, :2].mean(0), Q[:, :2].mean(0)
    U, _, Vt = np.linalg.svd((P[:, :2] - mp).T @ (Q[:, :2] - mq))
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return float(np.sqrt(np.mean(np.sum(((R @ (P[:, :2] - mp).T).T + mq - Q[:, :2]) ** 2, axis=1))))


def resolve(g, kinds: list[str], scale: dict[str, float]) -> tuple[np.ndarray, dict]:
    """The graph through the pipeline's final batch with each kind's covariance scaled."""
    cfg = GraphConfig()
    kg = KeyframeGraph(cfg)
    for k in sorted(g.vertices):
        kg.add_pose(k, np.asarray(g.vertices[k]), prior_sigmas=np.asarray(cfg.prior_sigmas) if k == 0 else None)
    for e, kind in zip(g.edges, kinds):
        cov = scale.get(kind, 1.0) * np.linalg.inv(e.information)
        kg.add_between(kind, e.i, e.j, np.asarray(e.measured), cov, robust=kind == "loop")
    return kg.optimize_batch()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--scale", nargs="*", default=[], help="KIND=FACTOR (odometry, registration, loop)")
    a = ap.parse_args()
    ref = reference_at_keyframes(a.out)
    g = read_g2o(a.out / "graph.g2o")
    kinds = edge_kinds(g.edges)
    chi2_rows(ref, g.edges, kinds)
    closure_rows(a.out, ref)
    before = keyframe_ate(np.array([g.vertices[k] for k in sorted(g.vertices)]), ref)
    print(f"keyframe ATE of the run: {before:.4f} m")
    if a.scale:
        scale = {k: float(v) for k, v in (s.split("=") for s in a.scale)}
        P, info = resolve(g, kinds, scale)
        print(
            f"re-solved with {scale}: keyframe ATE {keyframe_ate(P, ref):.4f} m, closures kept "
            f"{info.get('loops_kept')} rejected {info.get('loops_rejected')}"
        )


if __name__ == "__main__":
    from radarslam.environment import versions_line

    main()
    print(f"environment: {versions_line()}")
