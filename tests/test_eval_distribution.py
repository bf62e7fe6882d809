"""Distribution reports of ``radarslam batch`` on hand-made run folders: a partial run is counted
as failed and kept out of the figures; kept loop closures are judged against a ground truth built
here (0.5 m or 4 deg off: false; 0.1 m off: not); RPE over 1 m and heading RMSE are evo's."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.main_ape import ape as evo_ape
from evo.main_rpe import rpe as evo_rpe

sys.path.insert(0, str(Path(__file__).parent))
from test_eval_run import ground_truth, make_run, noisy  # noqa: E402

from radarslam.atomic import write_text  # noqa: E402
from radarslam.eval import batch, report  # noqa: E402
from radarslam.eval import io as eio  # noqa: E402
from radarslam.eval.run import evaluate_run  # noqa: E402
from radarslam.geometry import between, compose  # noqa: E402

N = 120
KF_STEP = 10  # make_run's keyframes: every 10th pose


def _summary(d: Path, **extra) -> None:
    gt = ground_truth(N)
    data = {"counts": {"frames": N}, "keyframe_t": gt.t[::KF_STEP].tolist(), **extra}
    write_text(d / "summary.json", json.dumps(data))


def _closure(i: int, j: int, error: tuple[float, float, float], kept: bool | None = True) -> dict:
    """A summary.json loop entry whose measured pose of j in i is the truth composed with ``error``."""
    gt = ground_truth(N).xyyaw[::KF_STEP]
    delta = compose(between(gt[i], gt[j]), np.asarray(error, float))
    return {"i": i, "j": j, "source": "distance", "fitness": 0.9, "inliers": 100, "delta": delta.tolist(), "kept": kept}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist_runs")
    good = [make_run(root / f"good{k}", seed=10 * k, n=N) for k in range(3)]
    for d in good:
        _summary(d)
    # a run that stopped early, with a SLAM trajectory far worse than any good run's
    partial = make_run(root / "partial", seed=99, n=N)
    eio.write_tum(partial / "slam.tum", noisy(ground_truth(N), 1.3, 0.8, 0.5, 7))
    _summary(partial, error="RuntimeError: killed", counts={"frames": 57})
    # closures: 0.5 m off (false), 0.1 m off (true), 4 deg off (false), 0.5 m off but rejected
    loops = [
        _closure(0, 8, (0.5, 0.0, 0.0)),
        _closure(1, 9, (0.0, 0.1, 0.0)),
        _closure(2, 10, (0.0, 0.0, np.radians(4.0))),
        _closure(3, 11, (0.0, 0.5, 0.0), kept=False),
    ]
    _summary(good[1], loops=loops)
    return good, partial


def test_a_partial_run_is_counted_failed_and_kept_out_of_the_distribution(folders, tmp_path):
    good, partial = folders
    items = [str(d) for d in good] + [str(partial)]
    res = batch.run_batch(items, tmp_path / "out", workers=1, progress=False)
    assert list(res.failed) == [str(partial)] and "stopped early after 57 frames" in res.failed[str(partial)]
    partial_ate = report.summary_row(evaluate_run(partial, write=False), "slam")["ate_rmse_m"]
    slam = res.summary["slam"]["ate_rmse_m"]
    assert slam["n"] == 3 and slam["worst"] < partial_ate
    assert str(partial) not in dict(res.worst) and len(res.worst) == 3
    assert res.worst[0][1] == slam["worst"]
    js = json.loads((tmp_path / "out" / "batch_summary.json").read_text())
    assert js["n_failed"] == 1 and set(js["per_log"]) == {str(d) for d in good}
    assert (tmp_path / "out" / "ate_cdf.png").stat().st_size > 0
    md = (tmp_path / "out" / "batch_summary.md").read_text()
    assert "failed runs: 1" in md and "partial" in md


def test_closures_are_judged_false_beyond_0_3_m_or_3_deg_and_only_if_kept(folders):
    good, _ = folders
    lc = evaluate_run(good[1], write=False)["loop_closures"]
    assert lc["kept"] == 3 and lc["false"] == 2 and lc["unjudged"] == 0
    assert lc["false_pairs"] == [[0, 8], [2, 10]]
    by_pair = {(c["i"], c["j"]): c for c in lc["closures"]}
    assert by_pair[(0, 8)]["error_m"] == pytest.approx(0.5, abs=1e-9)
    assert by_pair[(1, 9)]["error_m"] == pytest.approx(0.1, abs=1e-9) and by_pair[(1, 9)]["false"] is False
    assert by_pair[(2, 10)]["error_deg"] == pytest.approx(4.0, abs=1e-9)
    assert by_pair[(3, 11)]["kept"] is False and by_pair[(3, 11)]["false"] is None


def test_batch_sums_false_closures_over_the_logs(folders, tmp_path):
    good, _ = folders
    res = batch.run_batch([str(d) for d in good], tmp_path / "out", workers=1, progress=False)
    assert res.loops["kept"] == 3 and res.loops["false"] == 2
    assert res.loops["false_pairs"] == {str(good[1]): [[0, 8], [2, 10]]}


def test_rpe_1m_and_heading_columns_equal_evo(folders):
    """The batch's RPE 1 m and heading columns are evo_rpe (delta 1 m, all pairs from the
    reference) and evo_ape (rotation angle, Umeyama-aligned) on the run folder's TUM files."""
    good, _ = folders
    run = good[0]
    row = report.summary_row(evaluate_run(run, write=False), "ekf")

    def pair():  # evo's main functions may change the trajectories they are given: fresh ones each
        return sync.associate_trajectories(
            eio.read_tum(run / "ground_truth.tum"), eio.read_tum(run / "ekf.tum"), max_diff=0.01
        )

    rpe = evo_rpe(
        *pair(),
        metrics.PoseRelation.translation_part,
        delta=1.0,
        delta_unit=metrics.Unit.meters,
        all_pairs=True,
        pairs_from_reference=True,
    )
    assert row["rpe_1m_m"] == pytest.approx(rpe.stats["rmse"], rel=1e-9)
    ape = evo_ape(*pair(), metrics.PoseRelation.rotation_angle_deg, align=True)
    assert row["heading_rmse_deg"] == pytest.approx(ape.stats["rmse"], rel=1e-9)
