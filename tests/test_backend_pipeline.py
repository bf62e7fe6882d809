"""SlamPipeline and the runner: outputs, counts, bad input, partial results on failure."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from radarslam.backend.config import load_config
from radarslam.backend.g2o import read_g2o
from radarslam.backend.pipeline import SlamPipeline
from radarslam.backend.runner import run_log, write_outputs
from radarslam.datasets import open_log
from radarslam.errors import RadarSlamError
from radarslam.types import empty_points

SMOKE = "scenarios/smoke.yaml"
ORACLE = {"frontend": {"source": "oracle"}}


class _Wrapped:
    """A log whose frames pass through ``edit(frame) -> frame`` (to inject bad input)."""

    def __init__(self, log, edit):
        self._log, self._edit = log, edit
        for a in (
            "path",
            "radar_config",
            "radar_mount",
            "ground_truth",
            "floorplan",
            "has_wheel_odometry",
            "has_imu",
            "sensor",
            "with_cubes",
        ):
            setattr(self, a, getattr(log, a, None))

    def __len__(self):
        return len(self._log)

    def __iter__(self):
        for f in self._log:
            yield self._edit(f)


def _ate(result):
    from radarslam.eval.trajectory import associate, ate, to_evo

    ref, est = associate(to_evo(result.ground_truth), to_evo(result.slam))
    return ate(ref, est)["rmse"]


def test_run_writes_every_output_and_they_read_back(tmp_path):
    cfg = load_config(overrides=ORACLE)
    result, summary = run_log(SMOKE, tmp_path, cfg, progress=False)
    for name in (
        "odometry.tum",
        "ekf.tum",
        "slam.tum",
        "kiss_icp.tum",
        "ground_truth.tum",
        "floorplan.json",
        "map.ply",
        "map_points.npz",
        "graph.g2o",
        "config.yaml",
        "summary.json",
        "map.png",
    ):
        assert (tmp_path / name).is_file(), name
    assert not list(tmp_path.glob(".*"))  # no temp files left behind
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["error"] is None and s["counts"]["frames"] == 61
    assert s["counts"]["keyframes"] == len(result.keyframes) >= 2
    # the exported graph is the graph: same number of edges, and it re-optimises
    g = read_g2o(tmp_path / "graph.g2o")
    assert len(g.edges) == len(result.graph.edges) and len(g.vertices) == len(result.keyframe_poses)
    # slam.tum holds every frame, readable by evo
    from radarslam.eval.io import read_tum

    assert read_tum(tmp_path / "slam.tum").num_poses == 61
    # the resolved config records the source and re-loads to the same config
    import yaml

    data = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert data.pop("source") == SMOKE
    # (resolved against the log's sensor: the simulated smoke log is a radar log)
    from radarslam.backend.config import for_sensor

    assert data["sensor"] == "radar"
    assert load_config(overrides=data) == for_sensor(cfg, "radar")
    # open3d reads the map back with the same number of points as map_points.npz
    from radarslam.o3d import import_open3d

    o3d = import_open3d()
    n_ply = len(o3d.io.read_point_cloud(str(tmp_path / "map.ply")).points)
    with np.load(tmp_path / "map_points.npz") as z:
        assert n_ply == z["x"].size > 0
        assert set(z.files) >= {"x", "y", "mode", "keyframe", "keyframe_t"}


def test_unknown_config_key_is_named(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("keyframes: {distance: 1.0}\n")
    with pytest.raises(RadarSlamError, match="keyframes.distance"):
        load_config(bad)


def test_empty_scans_are_counted_not_fatal():
    log = open_log(SMOKE, with_cubes=False)

    def drop(f):
        if f.index % 2 == 0:
            f = replace(f, scatterers=f.scatterers[:0])
        return f

    res = SlamPipeline(load_config(overrides=ORACLE)).run(_Wrapped(log, drop), progress=False)
    assert res.error is None
    assert res.counts["empty_scans"] >= 30
    assert len(res.slam) == 61


def test_too_few_points_skip_registration_and_keep_odometry():
    log = open_log(SMOKE, with_cubes=False)
    keep = lambda f: replace(f, scatterers=f.scatterers[:1])  # noqa: E731
    res = SlamPipeline(load_config(overrides=ORACLE)).run(_Wrapped(log, keep), progress=False)
    assert res.error is None
    assert res.counts.get("keyframes_too_few_points", 0) >= 1
    assert res.counts.get("registrations", 0) == 0
    # without registrations the graph holds only the EKF chain: SLAM equals the EKF
    np.testing.assert_allclose(res.slam.x, res.ekf.x, atol=1e-6)


def test_points_log_with_nan_points_are_filtered():
    """A point log (frame.points set, no Doppler) with NaN coordinates in it."""
    log = open_log(SMOKE, with_cubes=False)

    def to_points(f):
        s = f.scatterers[f.scatterers["label"] == 0]
        pts = empty_points(s.size + 2)
        pts["x"][:-2], pts["y"][:-2] = s["x"], s["y"]
        pts["range"][:-2] = s["range"]
        pts["x"][-2:] = np.nan
        pts["radial_velocity"] = np.nan
        pts["mode"] = "long"
        return replace(f, points=pts, scatterers=None)

    cfg = load_config(overrides={"frontend": {"source": "points"}})
    res = SlamPipeline(cfg).run(_Wrapped(log, to_points), progress=False)
    assert res.error is None and res.counts["frames"] == 61
    assert np.all(np.isfinite(res.slam.xyyaw))


def test_failure_midway_keeps_results_and_records_error(tmp_path):
    log = open_log(SMOKE, with_cubes=False)

    def bad(f):
        if f.index == 40:
            f.odometry.v_mps[:] = np.nan  # the EKF refuses NaN wheel speed
            f = replace(f, odometry=replace(f.odometry, t=f.odometry.t[::-1].copy()))
        return f

    cfg = load_config(overrides=ORACLE)
    res = SlamPipeline(cfg).run(_Wrapped(log, bad), progress=False)
    assert res.error is not None
    assert 0 < res.counts["frames"] < 61
    summary = write_outputs(res, tmp_path, cfg, SMOKE, 0.0)
    assert json.loads((tmp_path / "summary.json").read_text())["error"] == res.error
    assert (tmp_path / "slam.tum").is_file() and (tmp_path / "ekf.tum").is_file()
    assert summary["counts"]["frames"] == res.counts["frames"]


def test_cli_run_prints_table_and_exit_code(tmp_path):
    from radarslam.cli import app

    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["run", SMOKE, "-o", str(out), "--set", "frontend.source=oracle"])
    assert r.exit_code == 0, r.output
    assert "ATE" in r.output and "full SLAM" in r.output
    assert (out / "metrics.json").is_file()
    from radarslam.eval.io import read_occupancy_map

    grid = read_occupancy_map(out / "map.yaml")  # map.pgm as nav2's map_server reads it
    assert (out / "map.png").is_file() and {0, 100, -1} <= set(np.unique(grid.cells).tolist())
    r = CliRunner().invoke(app, ["run", SMOKE, "-o", str(out), "--set", "keyframes.nope=1"])
    assert r.exit_code == 1 and "keyframes.nope" in r.output


@pytest.mark.slow
def test_end_to_end_on_cubes_with_the_dsp_frontend(tmp_path):
    """The default path: simulated ADC cubes -> DualModeFrontend -> EKF -> graph (smoke)."""
    cfg = load_config()
    result, summary = run_log(SMOKE, tmp_path, cfg, progress=False)
    assert result.frontend_source == "cubes"
    assert summary["error"] is None
    assert result.counts["frames"] == 61 and result.counts["keyframes"] >= 2
    assert result.ekf_stats["radar_accepted"] > 40  # the front-end's ego-velocity reached the EKF
    assert _ate(result) < 0.05
    assert (tmp_path / "map.ply").is_file()


def test_non_converging_registration_is_rejected_and_counted(monkeypatch):
    """kiss-icp returning a non-finite pose (fault injected) is counted; the run goes on."""
    from radarslam.backend import registration as reg_mod

    real = reg_mod.ScanToMapRegistration.__init__

    def init(self, config, profile=None):
        real(self, config, profile)

        class Diverging:
            def align_points_to_map(self, **kwargs):
                return np.full((4, 4), np.nan)

        self.registration = Diverging()

    monkeypatch.setattr(reg_mod.ScanToMapRegistration, "__init__", init)
    cfg = load_config(overrides={**ORACLE, "keyframes": {"distance_m": 0.3}})
    res = SlamPipeline(cfg).run(open_log(SMOKE, with_cubes=False), progress=False)
    assert res.error is None
    n = res.counts["registrations"]
    assert n >= 1 and res.counts["registrations_rejected_not_converged"] == n
    np.testing.assert_allclose(res.slam.xyyaw[:, :2], res.ekf.xyyaw[:, :2], atol=1e-6)
