"""CLI smoke tests: help, ``radarslam simulate`` on the smoke scenario, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from radarslam.cli import app
from radarslam.datasets.native import NativeLog
from radarslam.datasets.scenario import builtin_scenario, load_scenario
from radarslam.datasets.simulator import Simulator

runner = CliRunner()
SMOKE = builtin_scenario("smoke")


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def test_console_script_help_lists_the_commands():
    exe = Path(sys.executable).with_name("radarslam")
    proc = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=True)
    assert "simulate" in proc.stdout
    proc = subprocess.run([str(exe), "simulate", "--help"], capture_output=True, text=True, check=True)
    for opt in ("--frames", "--no-cubes", "--points", "--cube-format", "--vary", "-o"):
        assert opt in proc.stdout


def test_simulate_smoke_int16(tmp_path):
    out = tmp_path / "log"
    r = invoke("simulate", SMOKE, "-o", out, "--frames", "3", "--no-progress")
    assert r.exit_code == 0, r.output
    assert f"wrote {out}: 3 frames of 'smoke'" in r.stdout
    log = NativeLog(out)
    m = json.loads((out / "manifest.json").read_text())
    assert m["scenario"] == "smoke" and m["data"]["cubes"]["format"] == "int16" and m["n_frames"] == 3
    sim = Simulator(load_scenario(SMOKE))
    assert log.radar_config == sim.radar_config and log.radar_mount == sim.radar_mount
    for got, want in zip(log, (sim.frame(i) for i in range(3)), strict=True):
        assert got.t == want.t and got.index == want.index
        assert got.scatterers.tobytes() == want.scatterers.tobytes()
        assert got.odometry.v_mps.tobytes() == want.odometry.v_mps.tobytes()
        for m_ in ("long", "short"):
            err = np.mean(np.abs(got.cubes[m_] - want.cubes[m_]) ** 2)
            assert 10 * np.log10(err) < -40  # vs unit noise power


def test_simulate_by_builtin_name_complex64_is_bit_identical_to_the_simulator(tmp_path):
    out = tmp_path / "log"
    r = invoke("simulate", "smoke", "-o", out, "--frames", "2", "--cube-format", "complex64", "--no-progress")
    assert r.exit_code == 0, r.output
    sim = Simulator(load_scenario(SMOKE))
    for got in NativeLog(out):
        want = sim.frame(got.index)
        for m_ in ("long", "short"):
            assert got.cubes[m_].tobytes() == want.cubes[m_].tobytes()
        assert got.T_world_robot_true.tobytes() == want.T_world_robot_true.tobytes()


def test_simulate_vary_seed_writes_one_log_per_value(tmp_path):
    r = invoke(
        "simulate",
        SMOKE,
        "-o",
        tmp_path / "batch",
        "--vary",
        "seed=3..4",
        "--frames",
        "2",
        "--no-cubes",
        "--no-progress",
    )
    assert r.exit_code == 0, r.output
    logs = {p.name: NativeLog(p) for p in sorted((tmp_path / "batch").iterdir())}
    assert list(logs) == ["seed_3", "seed_4"]
    odo = {}
    for name, log in logs.items():
        assert log.manifest["data"]["cubes"] is None and len(log) == 2
        frames = list(log)
        assert frames[0].cubes is None and frames[0].scatterers is not None
        odo[name] = np.concatenate([f.odometry.v_mps for f in frames])
    # same truth, different noise draws
    assert not np.array_equal(odo["seed_3"], odo["seed_4"])
    assert np.allclose(odo["seed_3"], odo["seed_4"], atol=0.1)


def test_simulate_vary_other_scalar_key(tmp_path):
    r = invoke(
        "simulate",
        SMOKE,
        "-o",
        tmp_path / "b",
        "--vary",
        "wheel_odometry=true,false",
        "--frames",
        "1",
        "--no-cubes",
        "--no-progress",
    )
    assert r.exit_code == 0, r.output
    assert NativeLog(tmp_path / "b" / "wheel_odometry_true").has_wheel_odometry
    assert not NativeLog(tmp_path / "b" / "wheel_odometry_false").has_wheel_odometry


def _one_line_error(r, *needles):
    assert r.exit_code == 1, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("radarslam: error: "), r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    assert "Traceback" not in r.output


def test_missing_scenario_is_one_line(tmp_path):
    _one_line_error(
        invoke("simulate", tmp_path / "nope.yaml", "-o", tmp_path / "o"), "nope.yaml", "no such scenario file"
    )


def test_unknown_builtin_is_one_line(tmp_path):
    _one_line_error(invoke("simulate", "nosuchname", "-o", tmp_path / "o"), "nosuchname", "no such built-in scenario")


def test_bad_scenario_key_is_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SMOKE.read_text().replace("seed: 1", "seed: 1\nsede: 2"))
    _one_line_error(invoke("simulate", bad, "-o", tmp_path / "o"), "bad.yaml", "sede")


def test_bad_vary_value_is_one_line(tmp_path):
    # a value that breaks the scenario's schema: the error names the variant and the key
    _one_line_error(invoke("simulate", SMOKE, "-o", tmp_path / "o", "--vary", "seed=-2,-1"), "seed=-2", "seed")


def test_bad_vary_syntax_is_a_usage_error(tmp_path):
    r = invoke("simulate", SMOKE, "-o", tmp_path / "o", "--vary", "robot=1..2")
    assert r.exit_code == 2 and "not a top-level scalar scenario key" in r.output


def test_refuses_foreign_output_folder_in_one_line(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    _one_line_error(invoke("simulate", SMOKE, "-o", tmp_path, "--frames", "1", "--no-progress"), "not a native log")
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_simulate_points_stores_the_front_end_scan(tmp_path):
    from radarslam.frontend import DualModeFrontend

    out = tmp_path / "pts"
    r = invoke("simulate", SMOKE, "-o", out, "--frames", "1", "--points", "--no-cubes", "--no-progress")
    assert r.exit_code == 0, r.output
    (got,) = list(NativeLog(out))
    assert got.cubes is None and got.points is not None and got.points.size > 0
    sim = Simulator(load_scenario(SMOKE))
    want = DualModeFrontend(sim.radar_config).process(sim.frame(0).cubes).points
    assert got.points.dtype == want.dtype and got.points.tobytes() == want.tobytes()
    # and the points are where the simulator put reflectors: most within 0.3 m of a scatterer
    sc = got.scatterers
    d = np.hypot(got.points["x"][:, None] - sc["x"][None, :], got.points["y"][:, None] - sc["y"][None, :]).min(axis=1)
    assert np.mean(d < 0.3) > 0.8
