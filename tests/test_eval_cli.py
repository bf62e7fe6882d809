"""The eval / compare / batch commands end to end on hand-made run folders."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
from test_eval_run import make_run  # noqa: E402

from radarslam.cli import app  # noqa: E402

runner = CliRunner()


def test_eval_prints_table_and_writes_metrics_and_report(tmp_path):
    run = make_run(tmp_path / "run", n=120)
    res = runner.invoke(app, ["eval", str(run)])
    assert res.exit_code == 0, res.output
    assert "full SLAM" in res.output and "wheel odometry" in res.output
    met = json.loads((run / "metrics.json").read_text())
    assert f"{met['methods']['slam']['ate_se2']['rmse']:.3f}" in res.output
    assert (run / "report.md").is_file() and (run / "figures" / "trajectories.png").is_file()


def test_eval_missing_file_is_one_line_naming_it(tmp_path):
    run = make_run(tmp_path / "run", n=120)
    (run / "slam.tum").unlink()
    res = runner.invoke(app, ["eval", str(run), "--no-report"])
    assert res.exit_code == 1
    assert "missing slam.tum" in res.output and "Traceback" not in res.output


def test_eval_without_ground_truth_says_map_only(tmp_path):
    run = make_run(tmp_path / "run", n=120, with_gt=False)
    res = runner.invoke(app, ["eval", str(run), "--no-report"])
    assert res.exit_code == 0, res.output
    assert "map-only" in res.output


def test_compare_two_runs(tmp_path):
    a, b = make_run(tmp_path / "a", seed=1, n=120), make_run(tmp_path / "b", seed=2, n=120)
    res = runner.invoke(app, ["compare", str(a), str(b), "-o", str(tmp_path / "cmp")])
    assert res.exit_code == 0, res.output
    body = (tmp_path / "cmp" / "report.md").read_text()
    assert "| a |" in body and "| b |" in body
    assert (tmp_path / "cmp" / "figures" / "trajectories_a.png").is_file()


def test_batch_command_skips_a_bad_log(tmp_path):
    a = make_run(tmp_path / "a", seed=1, n=120)
    bad = tmp_path / "missing.log"
    res = runner.invoke(app, ["batch", str(a), str(bad), "-o", str(tmp_path / "out"), "-j", "1"])
    assert res.exit_code == 1, res.output  # any failed log fails the batch
    assert "1 of 2 logs" in res.output and "missing.log" in res.output
    summary = json.loads((tmp_path / "out" / "batch_summary.json").read_text())
    assert list(summary["failed"]) == [str(bad)]


def test_demo_ends_with_the_comparison_table_and_writes_the_report(tmp_path):
    """The demo chain on the short smoke scenario (the corridor is `make demo`'s job)."""
    out = tmp_path / "demo"
    res = runner.invoke(app, ["demo", "-o", str(out), "--scenario", "smoke", "--frames", "30", "--movers", "1"])
    assert res.exit_code == 0, res.output
    for label in (
        "wheel odometry",
        "EKF",
        "kiss-icp (radar)",
        "full SLAM",
        "ATE",
        "RPE 5 m",
        "final err",
        "wall slope",
        "pt-wall",
    ):
        assert label in res.output
    assert res.output.rindex("full SLAM") > res.output.rindex("wrote")  # it ends with the table
    body = (out / "report.md").read_text()
    for name in ("trajectories.png", "error_over_time.png", "range_doppler.png"):
        assert (out / "figures" / name).read_bytes()[:4] == b"\x89PNG"
        assert f"figures/{name}" in body
    met = json.loads((out / "metrics.json").read_text())
    assert met["movers"]["frames"] >= 1
