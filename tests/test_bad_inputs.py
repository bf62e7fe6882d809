"""Bad inputs a user meets, each one line naming the file or option (issue 15, cases 6, 8, 9)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from radarslam.cli import app
from radarslam.datasets import open_log
from radarslam.datasets.scenario import Scenario, load_scenario
from radarslam.errors import LogFormatError, ScenarioError

SMOKE = Path(__file__).resolve().parents[1] / "scenarios" / "smoke.yaml"
runner = CliRunner()


@pytest.fixture(scope="module")
def points_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("bad") / "log"
    r = runner.invoke(
        app, ["simulate", str(SMOKE), "-o", str(out), "--frames", "20", "--points", "--no-cubes", "--no-progress"]
    )
    assert r.exit_code == 0, r.output
    return out


def _one_line(res, *needles):
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output and res.output.count("radarslam: error:") == 1
    for n in needles:
        assert n in res.output, res.output


@pytest.mark.parametrize("keep", [0, 5])
def test_a_truncated_odometry_csv_is_an_error_naming_it(points_log, tmp_path, keep):
    import shutil

    log = tmp_path / "log"
    shutil.copytree(points_log, log)
    n_stated = json.loads((log / "manifest.json").read_text())["wheel_odometry"]["n_samples"]
    lines = (log / "odometry.csv").read_text().splitlines()
    (log / "odometry.csv").write_text("\n".join(lines[: 1 + keep]) + "\n")
    with pytest.raises(LogFormatError, match=rf"odometry\.csv: {keep} samples, the manifest says {n_stated}"):
        open_log(log)


def test_an_unknown_log_option_is_one_line(points_log, tmp_path):
    res = runner.invoke(app, ["run", str(points_log), "-o", str(tmp_path / "o"), "--log-option", "foo=1", "--no-eval"])
    _one_line(res, "has no option 'foo'", "with_cubes")


def test_a_malformed_log_option_value_is_one_line(points_log, tmp_path):
    res = runner.invoke(
        app, ["run", str(points_log), "-o", str(tmp_path / "o"), "--log-option", "corrupt={scale_error: [", "--no-eval"]
    )
    _one_line(res, "corrupt={scale_error: [", "not valid YAML")


@pytest.mark.parametrize(
    "edit, key",
    [({"duration": 1.0e12}, "duration"), ({"speed": 1.0e-9}, "robot.segments[0]")],
)
def test_a_scenario_asking_for_too_much_names_its_key_before_allocating(tmp_path, edit, key):
    data = yaml.safe_load(SMOKE.read_text())
    if "speed" in edit:
        data["robot"]["segments"][0]["speed"] = edit["speed"]
    else:
        data.update(edit)
    f = tmp_path / "big.yaml"
    f.write_text(yaml.safe_dump(data))
    res = runner.invoke(app, ["simulate", str(f), "-o", str(tmp_path / "log"), "--no-progress"])
    _one_line(res, "big.yaml", key, "a scenario may last")


def test_exponent_floats_are_numbers_in_scenarios(tmp_path):
    text = SMOKE.read_text().replace("speed_sigma: 0.01", "speed_sigma: 1e-2")
    assert "1e-2" in text
    f = tmp_path / "exp.yaml"
    f.write_text(text)
    assert load_scenario(f).odometry_noise == load_scenario(SMOKE).odometry_noise


def test_scenario_from_dict_still_rejects_a_string(tmp_path):
    data = yaml.safe_load(SMOKE.read_text())
    data["odometry_noise"]["speed_sigma"] = "fast"
    with pytest.raises(ScenarioError, match="speed_sigma"):
        Scenario.from_dict(data, "s.yaml")


def test_an_mcap_renamed_log_is_named_as_a_bag_by_its_content(tmp_path, real):
    from radarslam.datasets.realdata import TURTLEBOT_MCAP

    renamed = tmp_path / "drive.log"
    renamed.write_bytes(real(TURTLEBOT_MCAP).read_bytes())
    with pytest.raises(LogFormatError, match=r"drive\.log: is an MCAP \(ROS 2\) bag by its content.*\.mcap"):
        open_log(renamed)


def test_a_carmen_pose_far_beyond_any_building_is_an_error_naming_the_line(tmp_path):
    log = tmp_path / "far.log"
    beams = " ".join(["1.0"] * 180)
    line = "FLASER 180 {b} {x} 0 0 {x} 0 0 {t} host {t}\n"
    log.write_text(line.format(b=beams, x=0.0, t=1.0) + line.format(b=beams, x=1e300, t=1.2))
    with pytest.raises(LogFormatError, match=r"far\.log, line 2: laser pose x 1e\+300 is beyond"):
        list(open_log(log))


def test_eval_refuses_a_negative_association_tolerance(tmp_path):
    sys_path = Path(__file__).parent
    import sys

    sys.path.insert(0, str(sys_path))
    from test_eval_run import make_run

    run = make_run(tmp_path / "run", n=60)
    before = (run / "metrics.json").read_bytes() if (run / "metrics.json").exists() else None
    res = runner.invoke(app, ["eval", str(run), "--max-diff", "-1", "--no-report"])
    _one_line(res, "--max-diff -1", "must be positive")
    assert ((run / "metrics.json").read_bytes() if (run / "metrics.json").exists() else None) == before
