"""The graph benchmark's replay (bench/bench_graph.py) is the pipeline's own graph: a 1x replay of
a pipeline run's factor stream rebuilds the same factors and reaches the same optimised poses and
closure decisions, so that the growth figures it prints at 4x and 16x are the pipeline's."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from radarslam.backend.config import load_config
from radarslam.backend.pipeline import SlamPipeline
from radarslam.datasets import open_log

REPO = Path(__file__).resolve().parents[1]

# the 11 m x 7 m hallway loop of tests/test_backend_loop.py, walked once: ~90 keyframes,
# anchored registration factors along the straights, a closure at the end
SCENARIO = (REPO / "tests" / "data" / "small_loop.yaml").read_text()


def _bench_graph():
    spec = importlib.util.spec_from_file_location("bench_graph", REPO / "bench" / "bench_graph.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "replay_loop.yaml"
    path.write_text(SCENARIO)
    cfg = load_config(
        overrides={"frontend": {"source": "oracle"}, "kiss_icp_peer": False, "loop_closure": {"min_time_gap_s": 30.0}}
    )
    return SlamPipeline(cfg).run(open_log(path, with_cubes=False), progress=False), cfg


def test_replay_x1_is_the_pipelines_graph(run):
    res, cfg = run
    assert res.error is None
    edges = res.graph.edges
    # the workload the replay must carry: anchored registration factors and a closure
    assert sum(e.kind == "registration" and e.j - e.i > 1 for e in edges) > 20
    assert res.graph_info.get("loops_kept", 0) >= 1
    out = _bench_graph().replay(res, cfg, 1)
    g = out["graph"]
    assert [(e.kind, e.i, e.j) for e in g.edges] == [(e.kind, e.i, e.j) for e in edges]
    assert g.graph.size() == res.graph.graph.size() and g.plain.size() == res.graph.plain.size()
    # same factors: the pipeline's optimum has the replayed graph's cost
    assert g.graph.error(res.graph.estimate()) == pytest.approx(res.graph.graph.error(res.graph.estimate()), rel=1e-12)
    assert out["keyframes"] == len(res.keyframe_poses)
    d = out["poses"] - res.keyframe_poses
    assert np.abs(d[:, :2]).max() < 1e-6 and np.abs(d[:, 2]).max() < 1e-6
    assert out["info"]["loops_kept"] == res.graph_info["loops_kept"]
    assert out["info"]["loops_rejected"] == res.graph_info["loops_rejected"]
