"""Batch evaluation: local worker processes and a Dask LocalCluster give the same table; a bad
log is reported and skipped."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_eval_run import make_run  # noqa: E402

from radarslam.eval import batch  # noqa: E402


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_runs")
    items = [str(make_run(root / f"run{k}", seed=10 * k, n=120)) for k in range(3)]
    bad = root / "broken.log"
    bad.write_text("not a log\n")
    return items + [str(bad)]


@pytest.fixture(scope="module")
def local(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch_local")
    return batch.run_batch(runs, out, workers=2, progress=False), out


def test_local_batch_reports_and_skips_a_bad_log(runs, local):
    res, out = local
    assert len(res.ok) == 3
    assert list(res.failed) == [runs[-1]] and "broken.log" in res.failed[runs[-1]]
    ate = res.summary["slam"]["ate_rmse_m"]
    per_log = [batch.report.summary_row(m, "slam")["ate_rmse_m"] for m in res.ok.values()]
    assert ate["n"] == 3 and ate["mean"] == pytest.approx(sum(per_log) / 3, rel=1e-12)
    assert ate["best"] <= ate["median"] <= ate["p90"] <= ate["worst"] and ate["std"] > 0
    assert (out / "batch_summary.json").is_file()
    assert "± " in (out / "batch_summary.md").read_text() and (out / "ate_cdf.png").is_file()


def test_dask_localcluster_batch_equals_local(runs, local, tmp_path):
    from dask.distributed import Client, LocalCluster

    local, _ = local
    with LocalCluster(
        n_workers=1,
        processes=False,
        threads_per_worker=1,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        with Client(cluster) as client:
            distributed = batch.run_batch(runs, tmp_path / "dask", scheduler=client, progress=False)
        # by address too, as `radarslam batch --scheduler ADDRESS` does
        by_addr = batch.run_batch(runs[:2], tmp_path / "dask2", scheduler=cluster.scheduler_address, progress=False)
    assert distributed.summary == local.summary
    assert set(distributed.failed) == set(local.failed)
    assert len(by_addr.ok) == 2
    from rich.console import Console

    c = Console(record=True, width=200)
    c.print(batch.summary_table(local))
    t_local = c.export_text()
    c.print(batch.summary_table(distributed))
    assert c.export_text() == t_local
