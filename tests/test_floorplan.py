"""One floor-plan schema: a native log's floor plan, read by the log reader, by eval and from the
run folder, gives the scenario's objects with their yaw in radians (the scenario says degrees)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from radarslam.cli import app
from radarslam.datasets import open_log
from radarslam.datasets.floorplan import floorplan_from_dict, read_floorplan
from radarslam.errors import LogFormatError
from radarslam.eval.io import load_run

SMOKE = Path(__file__).resolve().parents[1] / "scenarios" / "smoke.yaml"
runner = CliRunner()


def _cart_yaw(fp) -> float:
    (yaw,) = [o[3] for o in fp.objects if o[0] == "cart"]
    return yaw


def test_a_native_logs_floorplan_read_through_eval_has_the_scenarios_yaw(tmp_path):
    log = tmp_path / "log"
    r = runner.invoke(
        app, ["simulate", str(SMOKE), "-o", str(log), "--frames", "30", "--points", "--no-cubes", "--no-progress"]
    )
    assert r.exit_code == 0, r.output
    want = math.radians(10.0)  # scenarios/smoke.yaml: the cart at yaw 10 deg
    assert _cart_yaw(open_log(log).floorplan) == pytest.approx(want, abs=1e-12)
    assert _cart_yaw(read_floorplan(log / "floorplan.json")) == pytest.approx(want, abs=1e-12)
    out = tmp_path / "run"
    r = runner.invoke(app, ["run", str(log), "-o", str(out), "--no-eval"])
    assert r.exit_code == 0, r.output
    assert _cart_yaw(load_run(out).floorplan) == pytest.approx(want, abs=1e-12)


def test_floorplans_written_before_the_schema_version_read_as_radians():
    walls = [{"from": [0, 0], "to": [1, 0], "material": "glass"}]
    old_log = {"walls": walls, "objects": [{"kind": "cart", "center": [1, 2], "size": [1, 1], "yaw": 0.5}]}
    old_run = {"walls": walls, "objects": [{"kind": "cart", "center": [1, 2], "size": [1, 1], "yaw_rad": 0.5}]}
    assert _cart_yaw(floorplan_from_dict(old_log)) == _cart_yaw(floorplan_from_dict(old_run)) == 0.5


def test_a_bad_floorplan_is_one_error_naming_the_file(tmp_path):
    f = tmp_path / "floorplan.json"
    f.write_text(json.dumps({"schema_version": 7, "walls": []}))
    with pytest.raises(LogFormatError, match=r"floorplan\.json: floor plan schema_version 7"):
        read_floorplan(f)
    f.write_text(json.dumps({"walls": [{"from": [0, 0]}]}))
    with pytest.raises(LogFormatError, match=r"floorplan\.json: malformed floor plan \(KeyError"):
        read_floorplan(f)
