"""Scene families: valid scenes whose path stays in free space, ``family:NAME:SEED`` wherever a
scenario is accepted, and a scene's YAML replaying it bit for bit.

The free-space checks here are the test's own geometry on the simulator's true motion (not the
generator's check): distance to every wall segment and object footprint, no wall crossed between
samples, and the start enclosed by walls in every direction.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from radarslam.cli import app
from radarslam.datasets import open_log
from radarslam.datasets.families import FAMILIES, generate
from radarslam.datasets.native import NativeLog
from radarslam.datasets.scenario import load_scenario, scenario_to_yaml
from radarslam.datasets.simulator import Motion
from radarslam.errors import ScenarioError
from radarslam.types import Log

SEEDS = range(12)
ROBOT_RADIUS_M = 0.2  # the mission's robot-vacuum-sized platform
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def _path_xy(sc) -> np.ndarray:
    end = sc.segment_end_s
    return Motion(sc).pose(np.arange(0.0, end + 0.01, 0.01))[:, :2]  # <= 6 mm apart at 0.6 m/s


def _wall_distance(xy: np.ndarray, sc) -> np.ndarray:
    a = np.array([w.from_ for w in sc.floorplan.walls])
    b = np.array([w.to for w in sc.floorplan.walls])
    out = np.full(len(xy), np.inf)
    for p, q in zip(a, b):
        d = q - p
        s = np.clip((xy - p) @ d / (d @ d), 0.0, 1.0)
        out = np.minimum(out, np.linalg.norm(xy - (p + s[:, None] * d), axis=1))
    return out


def _object_distance(xy: np.ndarray, obj) -> np.ndarray:
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    rel = xy - np.array(obj.center)
    lx, ly = rel @ np.array([c, s]), rel @ np.array([-s, c])
    return np.hypot(np.maximum(np.abs(lx) - obj.size[0] / 2, 0), np.maximum(np.abs(ly) - obj.size[1] / 2, 0))


def _crossings(p0: np.ndarray, p1: np.ndarray, sc) -> int:
    """How many (path step, wall) pairs properly intersect."""
    n = 0
    for w in sc.floorplan.walls:
        a, b = np.array(w.from_), np.array(w.to)

        def side(p, q, r):
            return np.sign(
                (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
            )

        hit = (side(p0, p1, a) * side(p0, p1, b) < 0) & (side(a, b, p0) * side(a, b, p1) < 0)
        n += int(hit.sum())
    return n


def _enclosed(xy: np.ndarray, sc) -> bool:
    """Every ray from xy meets a wall within 100 m."""
    for ang in np.linspace(0, 2 * np.pi, 24, endpoint=False) + 0.1234:  # off the grid: no ray meets a wall end
        far = xy + 100.0 * np.array([math.cos(ang), math.sin(ang)])
        if _crossings(xy[None], far[None], sc) == 0:
            return False
    return True


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_family_gives_valid_scenes_whose_path_keeps_clear_of_walls_and_objects(family):
    kinds = set()
    for seed in SEEDS:
        sc = generate(family, seed)
        xy = _path_xy(sc)
        assert np.min(_wall_distance(xy, sc)) >= ROBOT_RADIUS_M, (family, seed)
        for obj in sc.objects:
            assert np.min(_object_distance(xy, obj)) >= ROBOT_RADIUS_M, (family, seed, obj)
        assert _crossings(xy[:-1], xy[1:], sc) == 0, (family, seed)
        assert _enclosed(xy[0], sc), (family, seed)
        assert len({w.material for w in sc.floorplan.walls}) >= 2, (family, seed)
        assert 0 <= len(sc.movers) <= 3
        # the stated error ranges, and a mount a vacuum-sized robot allows
        noise = sc.odometry_noise
        assert abs(noise.scale_error) <= 0.03 and abs(noise.yaw_rate_bias) <= 0.2
        lx, ly, yaw_deg = sc.robot.radar_mount
        assert abs(lx - 0.15) <= 0.03 and abs(ly) <= 0.02 and abs(yaw_deg) <= 3.0
        assert sc.wheel_odometry or sc.imu is not None
        kinds |= {s.kind for s in sc.robot.segments}
    assert {"straight", "rotate"} <= kinds


def test_scenes_are_reproducible_and_differ_between_seeds_and_families():
    assert scenario_to_yaml(generate("loop", 3)) == scenario_to_yaml(generate("loop", 3))
    texts = {scenario_to_yaml(generate(f, s)).split("\n", 2)[2] for f in FAMILIES for s in (0, 1)}
    assert len(texts) == 2 * len(FAMILIES)


def _wheel_speed_noise(source: str, n_frames: int = 40) -> np.ndarray:
    """The simulated wheel-speed noise of a scene's first frames, in units of its sigma."""
    log = open_log(source, with_cubes=False)
    samples = [log.odometry(i) for i in range(n_frames)]
    t = np.concatenate([s.t for s in samples])
    v_true, _ = log.motion.twist(t)
    noise = log.scenario.odometry_noise
    return (np.concatenate([s.v_mps for s in samples]) - v_true * (1.0 + noise.scale_error)) / noise.speed_sigma


def test_two_families_at_one_seed_draw_independent_sensor_noise():
    # the bench's scenes are a sample of noise realisations too: scenes of different families at
    # one seed must not repeat each other's draws (correlation 1.0 when the family seed seeded them)
    draws = [_wheel_speed_noise(f"family:{f}:1") for f in ("corridor", "loop", "office")]
    n = min(d.size for d in draws)
    corr = np.corrcoef([d[:n] for d in draws])
    assert n > 50 and np.all(np.abs(corr[np.triu_indices(3, 1)]) < 0.4)
    assert all(abs(np.std(d) - 1.0) < 0.3 for d in draws)  # still the stated noise level


def test_written_yaml_reads_back_as_the_same_scene(tmp_path):
    for family in FAMILIES:
        sc = generate(family, 7)
        path = tmp_path / f"{family}.yaml"
        path.write_text(scenario_to_yaml(sc))
        back = load_scenario(path)
        assert scenario_to_yaml(back).split("\n", 1)[1] == scenario_to_yaml(sc).split("\n", 1)[1]


def test_open_log_accepts_a_family_source():
    log = open_log("family:corridor:5", with_cubes=False)
    assert isinstance(log, Log) and len(log) > 100
    frame = next(iter(log))
    assert frame.t == 0.0 and log.ground_truth is not None and log.floorplan.walls
    assert load_scenario_text_name(log.scenario_yaml) == "family:corridor:5"


def load_scenario_text_name(text: str) -> str:
    import yaml

    return yaml.safe_load(text)["name"]


@pytest.mark.parametrize(
    "source, needle",
    [
        ("family:nope:3", "no such family 'nope'"),
        ("family:office:x", "seed 'x' is not a non-negative integer"),
        ("family:office:-1", "seed '-1'"),
        ("family:office", "expected family:NAME:SEED"),
    ],
)
def test_a_bad_family_source_is_one_line_naming_it(tmp_path, source, needle):
    with pytest.raises(ScenarioError, match=needle) as info:
        open_log(source)
    assert str(info.value).startswith(source) and "\n" not in str(info.value)
    r = invoke("simulate", source, "-o", tmp_path / "o")
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and source in lines[0] and needle in lines[0], r.stderr


def test_family_list_names_every_family():
    r = invoke("family", "list")
    assert r.exit_code == 0
    for name in FAMILIES:
        assert name in r.stdout


def _chunk_arrays(log_dir) -> dict[str, np.ndarray]:
    out = {}
    for chunk in sorted((log_dir / "frames").glob("chunk_*.npz")):
        with np.load(chunk) as z:
            out.update({f"{chunk.name}/{k}": z[k] for k in z.files})
    return out


def test_a_family_log_replayed_from_its_yaml_is_bit_identical_and_its_run_folder_keeps_the_yaml(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    common = ("--frames", "3", "--points", "--no-cubes", "--no-progress")
    assert invoke("simulate", "family:office:2", "-o", a, *common).exit_code == 0
    assert (a / "scenario.yaml").is_file() and NativeLog(a).scenario_yaml == (a / "scenario.yaml").read_text()
    assert invoke("simulate", a / "scenario.yaml", "-o", b, *common).exit_code == 0
    arrays_a, arrays_b = _chunk_arrays(a), _chunk_arrays(b)
    assert arrays_a.keys() == arrays_b.keys() and any(k.endswith("/points") for k in arrays_a)
    for key, value in arrays_a.items():
        assert value.dtype == arrays_b[key].dtype and value.tobytes() == arrays_b[key].tobytes(), key
    for name in ("odometry.csv", "ground_truth.csv", "floorplan.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name

    from radarslam.backend.runner import run_log

    run_log(a, tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "scenario.yaml").read_text() == (a / "scenario.yaml").read_text()
