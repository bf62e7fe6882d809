"""Scenario files: the built-ins load, and every bad file gives one line naming file, key, problem."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from radarslam.datasets.scenario import Scenario, builtin_scenario, load_scenario
from radarslam.errors import ScenarioError

BUILTINS = ("corridor", "loop", "smoke", "smoke_gyro")


def _base() -> dict:
    return {
        "name": "t",
        "floorplan": {"walls": [{"from": [0, -1.5], "to": [10, -1.5], "material": "concrete"}]},
        "objects": [{"kind": "chair", "center": [3, 0.5], "size": [0.5, 0.5], "yaw": 0}],
        "movers": [{"kind": "person", "path": [[5, 1], [5, -1]], "speed": 1.0, "start": 0.0}],
        "robot": {
            "start": [0, 0, 0],
            "radar_mount": [0.15, 0, 0],
            "segments": [
                {"straight": 2.0, "speed": 0.4},
                {"rotate": 90, "rate": 30},
                {"arc": 1.0, "radius": 2.0, "speed": 0.3},
            ],
        },
    }


def _write(tmp_path: Path, data: dict, name: str = "bad.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_scenarios_load(name):
    sc = load_scenario(builtin_scenario(name))
    assert sc.name == name
    assert sc.source.endswith(f"{name}.yaml")


def test_corridor_matches_the_papers_experiment():
    sc = load_scenario(builtin_scenario("corridor"))
    walls = sc.floorplan.walls
    ys = [w.from_[1] for w in walls if w.from_[1] == w.to[1] and abs(w.from_[1]) == 1.5]
    assert set(ys) == {-1.5, 1.5}  # 3 m wide
    length = sum(w.length_m for w in walls if w.from_[1] == w.to[1] == -1.5)
    assert 30.0 <= length <= 40.0
    assert sum(w.material == "glass" for w in walls) == 2  # the glass door pair
    assert {o.kind for o in sc.objects} >= {"chair", "cart"}
    person = sc.movers[0]
    assert person.speed == pytest.approx(1.0)
    assert abs(person.path[0][1] - person.path[-1][1]) > 2.5  # crosses the corridor
    assert sc.odometry_noise.scale_error == pytest.approx(0.02)
    assert sc.odometry_noise.yaw_rate_bias_radps == pytest.approx(math.radians(0.1))
    assert round(sc.duration_s / 0.05) + 1 == 1500
    seg = sc.robot.segments[0]
    assert seg.kind == "straight" and seg.speed == pytest.approx(0.4)


def test_from_dict_and_units():
    sc = Scenario.from_dict(_base(), source="unit")
    assert sc.robot.radar_mount_rad == (0.15, 0.0, 0.0)
    dur, v, w = sc.robot.segments[1].twist()
    assert (dur, v, w) == pytest.approx((3.0, 0.0, math.radians(30)))
    dur, v, w = sc.robot.segments[2].twist()
    assert (dur, v, w) == pytest.approx((1.0 / 0.3, 0.3, 0.15))
    assert sc.duration_s == pytest.approx(5.0 + 3.0 + 1.0 / 0.3)


def _expect(tmp_path, data, key, *words):
    p = _write(tmp_path, data)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(p) in msg, msg
    assert key in msg, msg
    for w in words:
        assert w in msg.lower(), msg
    return msg


def test_wrong_type_names_file_key_problem(tmp_path):
    d = _base()
    d["robot"]["segments"][0]["speed"] = "fast"
    _expect(tmp_path, d, "robot.segments[0].speed", "valid number", "fast")


def test_quoted_number_is_a_wrong_type(tmp_path):
    d = _base()
    d["seed"] = "3"
    _expect(tmp_path, d, "seed", "valid integer")


def test_unknown_key_names_file_key_problem(tmp_path):
    d = _base()
    d["robot"]["segmets"] = []
    _expect(tmp_path, d, "robot.segmets", "unknown key", "segments")
    d = _base()
    d["colour"] = "red"
    _expect(tmp_path, d, "colour", "unknown key")


def test_zero_length_wall(tmp_path):
    d = _base()
    d["floorplan"]["walls"].append({"from": [2, 2], "to": [2, 2]})
    _expect(tmp_path, d, "floorplan.walls[1]", "zero-length wall")


def test_negative_speed(tmp_path):
    d = _base()
    d["robot"]["segments"][2]["speed"] = -0.3
    _expect(tmp_path, d, "robot.segments[2].speed", "greater than 0")
    d = _base()
    d["movers"][0]["speed"] = -1
    _expect(tmp_path, d, "movers[0].speed", "greater than 0")


def test_bad_material_and_kind(tmp_path):
    d = _base()
    d["floorplan"]["walls"][0]["material"] = "wood"
    _expect(tmp_path, d, "floorplan.walls[0].material", "concrete", "glass")
    d = _base()
    d["objects"][0]["kind"] = "sofa"
    _expect(tmp_path, d, "objects[0].kind", "chair")


def test_bad_segments(tmp_path):
    d = _base()
    d["robot"]["segments"][0] = {"straight": 2.0, "rotate": 90, "speed": 0.4}
    _expect(tmp_path, d, "robot.segments[0]", "exactly one")
    d = _base()
    d["robot"]["segments"][1] = {"rotate": 90}
    _expect(tmp_path, d, "robot.segments[1]", "needs 'rate'")
    d = _base()
    d["robot"]["segments"][1] = {"rotate": 90, "rate": 30, "speed": 1}
    _expect(tmp_path, d, "robot.segments[1]", "not a parameter")
    d = _base()
    d["robot"]["segments"] = []
    _expect(tmp_path, d, "robot.segments", "at least 1")
    d = _base()
    del d["robot"]
    _expect(tmp_path, d, "robot", "missing")


def test_bad_radar_override(tmp_path):
    d = _base()
    d["radar"] = {"long": {"max_rang_m": 10}}
    _expect(tmp_path, d, "radar.long.max_rang_m", "unknown")
    d["radar"] = {"long": {"max_range_m": "far"}}
    _expect(tmp_path, d, "radar.long.max_range_m", "expected float")


def test_radar_override_applies():
    d = _base()
    d["radar"] = {"long": {"max_range_m": 15}, "short": {"fov_deg": 45}}
    cfg = Scenario.from_dict(d).radar_config()
    assert cfg.long.max_range_m == 15 and cfg.short.fov_deg == 45
    assert cfg.long.fov_deg == 20  # partial override keeps the rest


def test_yaml_syntax_error_names_line(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: x\nrobot:\n  segments: [\n    {straight: 1, speed: 0.4\n")
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    assert str(p) in str(ei.value) and "line" in str(ei.value)


def test_missing_file_and_top_level(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.yaml")
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ScenarioError, match="mapping"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="available"):
        builtin_scenario("does_not_exist")


def test_scenario_is_read_only():
    sc = Scenario.from_dict(_base())
    with pytest.raises(ValidationError):
        sc.seed = 5  # frozen: a validated scenario cannot drift
    assert np.isfinite(sc.duration_s)
