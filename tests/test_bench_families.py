"""The point-scan cache of bench/bench_families.py is keyed by a hash over the source files the
points depend on: every repository module ``radarslam simulate --points`` loads must be in that
list or in the list of modules that cannot change the points, else a change there would reuse
stale points."""

import fnmatch
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_LOADED = """
import json, sys
from pathlib import Path
from radarslam.cli import main
repo = Path(sys.argv[1])
sys.argv = ["radarslam", "simulate", "family:corridor:1", "-o", sys.argv[2], "--points", "--no-cubes",
            "--frames", "2", "--no-progress"]
try:
    main()
except SystemExit as exc:
    assert not exc.code, exc.code
files = {getattr(m, "__file__", None) for m in list(sys.modules.values())}
mine = sorted(str(Path(f).resolve().relative_to(repo)) for f in files if f and Path(f).resolve().is_relative_to(repo))
print(json.dumps([f for f in mine if not f.startswith(".venv")]))
"""


@pytest.fixture(scope="module")
def bench_families():
    sys.path.insert(0, str(REPO / "bench"))
    try:
        import bench_families

        yield bench_families
    finally:
        sys.path.pop(0)


def test_every_module_simulate_points_loads_is_hashed_or_exempt(bench_families, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", _LOADED, str(REPO), str(tmp_path / "log")], capture_output=True, text=True, check=True
    )
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "frontend/cfar.py" in loaded and "datasets/simulator.py" in loaded  # the probe saw the run
    patterns = bench_families.POINTS_CODE + bench_families.POINTS_CODE_EXEMPT
    unlisted = [f for f in loaded if not any(fnmatch.fnmatch(f, p) for p in patterns)]
    assert unlisted == []


def test_the_hash_ignores_a_log_reader_and_follows_the_front_end(bench_families, tmp_path, monkeypatch):
    hashed = [str(f.relative_to(REPO)) for f in bench_families.points_code_files()]
    for rel in ("datasets/carmen.py", *hashed):
        dest = tmp_path / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes((REPO / rel).read_bytes())
    monkeypatch.setattr(bench_families, "REPO", tmp_path)
    before = bench_families.points_code_hash()
    (tmp_path / "datasets/carmen.py").write_text("# another reader\n")
    assert bench_families.points_code_hash() == before
    with (tmp_path / "frontend/cfar.py").open("a") as f:
        f.write("\n# a change to the front-end\n")
    assert bench_families.points_code_hash() != before
