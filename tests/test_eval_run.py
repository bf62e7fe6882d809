"""evaluate_run, the comparison table and report.md on a hand-made run folder (what ``radarslam run``
writes): a corridor floor plan, ground truth, four methods with known error levels, map points
near the walls. ``make_run`` is reused by the batch tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from radarslam.atomic import write_text
from radarslam.errors import LogFormatError
from radarslam.eval import io as eio
from radarslam.eval import report
from radarslam.eval.run import evaluate_run
from radarslam.types import Trajectory2D

WALLS = [
    {"from": [-1.0, -1.5], "to": [20.0, -1.5], "material": "concrete"},
    {"from": [-1.0, 1.5], "to": [20.0, 1.5], "material": "drywall"},
    {"from": [20.0, -1.5], "to": [20.0, 1.5], "material": "concrete"},
]
OBJECTS = [{"kind": "chair", "center": [6.0, 0.8], "size": [0.5, 0.5], "yaw": 0.0}]


def ground_truth(n: int = 240) -> Trajectory2D:
    t = 0.05 * np.arange(n)
    x = np.linspace(0.0, 18.0, n)
    y = 0.4 * np.sin(x / 3.0)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    return Trajectory2D(t=t, x=x, y=y, yaw=yaw)


def noisy(gt: Trajectory2D, scale: float, yaw_drift_rad: float, noise_m: float, seed: int) -> Trajectory2D:
    """Odometry-like: scale error and a heading drift integrated along the path, plus noise."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    dx, dy = np.diff(gt.x, prepend=gt.x[0]), np.diff(gt.y, prepend=gt.y[0])
    drift = yaw_drift_rad * np.linspace(0, 1, n)
    c, s = np.cos(drift), np.sin(drift)
    x = np.cumsum(scale * (c * dx - s * dy)) + gt.x[0]
    y = np.cumsum(scale * (s * dx + c * dy)) + gt.y[0]
    return Trajectory2D(
        t=gt.t.copy(), x=x + rng.normal(0, noise_m, n), y=y + rng.normal(0, noise_m, n), yaw=gt.yaw + drift
    )


def make_run(d: Path, with_gt: bool = True, seed: int = 0, n: int = 240) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    gt = ground_truth(n)
    methods = {
        "odometry": noisy(gt, 1.04, 0.15, 0.0, seed + 1),
        "ekf": noisy(gt, 1.02, 0.06, 0.01, seed + 2),
        "kiss_icp": noisy(gt, 1.01, 0.03, 0.03, seed + 3),
        "slam": noisy(gt, 1.0, 0.01, 0.02, seed + 4),
    }
    for m, traj in methods.items():
        eio.write_tum(d / eio.METHOD_FILES[m], traj)
    if with_gt:
        eio.write_tum(d / "ground_truth.tum", gt)
    write_text(d / "floorplan.json", json.dumps({"walls": WALLS, "objects": OBJECTS}))
    rng = np.random.default_rng(seed)
    xs = rng.uniform(0, 19.5, 600)
    ys = np.where(rng.random(600) < 0.5, -1.5, 1.5) + rng.normal(0, 0.03, 600)
    modes = rng.choice(["long", "short", "both"], 600)
    ghosts_x, ghosts_y = rng.uniform(2, 18, 12), rng.uniform(-0.5, 0.3, 12)
    # keyframes every 10 poses; each point belongs to the keyframe nearest along the SLAM path
    kf_idx = np.arange(0, n, 10)
    slam_x = methods["slam"].x[kf_idx]
    px = np.concatenate([xs, ghosts_x])
    keyframe = np.abs(px[:, None] - slam_x[None, :]).argmin(axis=1)
    np.savez(
        d / "map_points.npz",
        x=px,
        y=np.concatenate([ys, ghosts_y]),
        mode=np.concatenate([modes, np.full(12, "long")]),
        keyframe=keyframe,
        keyframe_t=gt.t[kf_idx],
    )
    write_text(d / "config.yaml", "source: null\n")
    write_text(d / "summary.json", json.dumps({"frames": n, "keyframes": n // 5}))
    return d


def test_evaluate_run_orders_methods_by_their_known_error_and_writes_metrics(tmp_path):
    run = make_run(tmp_path / "run")
    met = evaluate_run(run)
    assert json.loads((run / "metrics.json").read_text())["methods"].keys() == met["methods"].keys()
    ate = {m: met["methods"][m]["ate_se2"]["rmse"] for m in eio.METHOD_FILES}
    assert ate["slam"] < ate["kiss_icp"] < ate["ekf"] < ate["odometry"]
    fin = {m: met["methods"][m]["final"]["final_error_pct"] for m in eio.METHOD_FILES}
    assert fin["slam"] < fin["odometry"]
    # map: 12 ghosts out of 612 points; walls fitted, slope near 0 (noise only)
    assert met["map"]["distance"]["ghost_rate"] == pytest.approx(12 / 612, abs=1e-12)
    assert met["map"]["walls_fitted"] == 2
    assert met["map"]["slope_error_deg_max_abs"] < 0.5
    row = report.summary_row(met, "slam")
    assert row["ate_rmse_m"] == ate["slam"] and row["ghost_rate_pct"] == pytest.approx(100 * 12 / 612)
    # the same keyframe scans placed with the drifting odometry poses: walls come out tilted
    slope = {m: report.summary_row(met, m)["wall_slope_deg"] for m in eio.METHOD_FILES}
    assert slope["odometry"] > 2.0 > 0.5 > slope["slam"]
    assert slope["odometry"] > slope["ekf"] > slope["slam"]


def test_reprojection_onto_a_rotated_trajectory_tilts_walls_by_that_angle(tmp_path):
    """Physics check: the same scans placed with poses rotated by 3 deg about the origin give
    walls rotated by 3 deg."""
    from radarslam.eval import map_quality as mq
    from radarslam.eval import trajectory as et

    fp = eio.floorplan_from_dict({"walls": WALLS})
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(0, 19, 400), np.where(rng.random(400) < 0.5, -1.5, 1.5)])
    T_from = np.column_stack([np.linspace(0, 18, 10), np.zeros(10), np.zeros(10)])
    th = np.radians(3.0)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    T_to = np.column_stack([T_from[:, :2] @ R.T, np.full(10, th)])
    kf = np.clip((xy[:, 0] / 2).astype(int), 0, 9)
    moved = et.reproject_points(xy, kf, T_from, T_to)
    np.testing.assert_allclose(moved, xy @ R.T, atol=1e-12)
    fits = [w for w in mq.wall_fits(moved, fp, mq.WallFitConfig(band_m=1.2)) if w["fitted"]]
    assert len(fits) == 2
    for w in fits:
        assert w["slope_error_deg"] == pytest.approx(3.0, abs=0.01)


def test_run_without_ground_truth_gives_map_only_metrics_and_says_so(tmp_path, caplog):
    run = make_run(tmp_path / "run", with_gt=False)
    met = evaluate_run(run)
    assert met["has_ground_truth"] is False and met["methods"] == {}
    assert met["map"]["distance"]["n_points"] == 612
    assert any("no ground truth" in n and "map-only" in n for n in met["notes"])
    assert "no ground truth" in caplog.text
    table = report.comparison_table(met)
    assert "map-only" in str(table.caption)


def test_run_folder_missing_a_file_names_it(tmp_path):
    run = make_run(tmp_path / "run")
    (run / "slam.tum").unlink()
    with pytest.raises(eio.RunFolderError, match=r"run: run folder is missing slam\.tum"):
        evaluate_run(run)
    with pytest.raises(eio.RunFolderError, match="does not exist"):
        evaluate_run(tmp_path / "nope")


def test_malformed_line_in_a_run_names_file_and_line(tmp_path):
    run = make_run(tmp_path / "run")
    lines = (run / "ekf.tum").read_text().splitlines()
    lines[10] = lines[10].rsplit(" ", 1)[0]  # drop qw
    (run / "ekf.tum").write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=r"ekf\.tum, line 11: expected 8 numbers"):
        evaluate_run(run)


def test_comparison_table_and_report(tmp_path):
    from rich.console import Console

    run = make_run(tmp_path / "run")
    met = evaluate_run(run)
    console = Console(record=True, width=200)
    report.print_comparison_table(run, console=console)
    text = console.export_text()
    for label in ("wheel odometry", "EKF", "kiss-icp", "full SLAM", "ATE", "RPE 5 m"):
        assert label in text
    ate_slam = f"{met['methods']['slam']['ate_se2']['rmse']:.3f}"
    assert ate_slam in text
    md = report.write_report([run], tmp_path / "rep")
    body = md.read_text()
    assert ate_slam in body
    for name in ("trajectories.png", "map_by_mode.png", "error_over_time.png"):
        png = tmp_path / "rep" / "figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"figures/{name}" in body


def test_a_method_with_too_few_matching_stamps_is_reported_not_fatal(tmp_path):
    run = make_run(tmp_path / "run", n=120)
    lines = [ln for ln in (run / "kiss_icp.tum").read_text().splitlines() if not ln.startswith("#")]
    shifted = [" ".join([repr(float(ln.split()[0]) + 1000.0)] + ln.split()[1:]) for ln in lines]
    (run / "kiss_icp.tum").write_text("\n".join(lines[:2] + shifted[2:]) + "\n")
    met = evaluate_run(run)
    assert "only 2 of 120 poses matched" in met["methods"]["kiss_icp"]["error"]
    assert any("only 2 of 120" in n for n in met["notes"])
    assert met["methods"]["slam"]["ate_se2"]["rmse"] < 0.1


def test_ghost_removal_is_scored_for_a_scenario_source_only(tmp_path):
    """A run of a built-in scenario (simulated on demand) re-creates its labelled scatterers and
    gets ghost-removal scores; the same scenario stored as a native log gets a note instead."""
    from typer.testing import CliRunner

    from radarslam.cli import app

    runner = CliRunner()
    log = tmp_path / "log"
    res = runner.invoke(app, ["simulate", "smoke", "-o", str(log), "--frames", "12", "--no-progress"])
    assert res.exit_code == 0, res.output
    scored = {}
    for name, source in (("scenario", "smoke"), ("native", str(log))):
        out = tmp_path / name
        res = runner.invoke(app, ["run", source, "-o", str(out), "--frames", "12"])
        assert res.exit_code == 0, res.output
        scored[name] = json.loads((out / "metrics.json").read_text())
    assert scored["scenario"]["ghost_removal"] is not None
    assert scored["native"]["ghost_removal"] is None
    assert any("not a simulated log" in n for n in scored["native"].get("notes", []))
