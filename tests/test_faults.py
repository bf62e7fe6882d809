"""Promises kept under faults (issue 15), through the CLI: a run never destroys its input, never
leaves an earlier run's results beside its own, says what went wrong in one line and exits 1,
and leaves no process or temporary file behind when killed."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from radarslam.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def one_line_error(r, *words: str) -> str:
    """The run failed with exit code 1 and exactly one line on stderr naming ``words``."""
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("radarslam: error: ")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    for w in words:
        assert w in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def smoke_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("log") / "smoke"
    r = invoke("simulate", "smoke", "-o", out, "--frames", "6", "--no-progress")
    assert r.exit_code == 0, r.output
    return out


def test_run_into_its_own_log_is_refused_and_the_log_survives(smoke_log):
    before = {p.name: p.read_bytes() for p in smoke_log.iterdir() if p.is_file()}
    for out in (smoke_log, smoke_log / "run"):
        one_line_error(invoke("run", smoke_log, "-o", out, "--no-eval"), str(out), "input log")
    assert {p.name: p.read_bytes() for p in smoke_log.iterdir() if p.is_file()} == before
    assert not (smoke_log / "run").exists()


def test_run_accepts_builtin_scenario_names(tmp_path):
    r = invoke("run", "smoke", "-o", tmp_path / "run", "--frames", "3", "--no-eval")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["counts"]["frames"] == 3


@pytest.mark.parametrize("frames", ["0", "-5"])
def test_run_refuses_no_frames(smoke_log, tmp_path, frames):
    one_line_error(invoke("run", smoke_log, "-o", tmp_path / "run", "--frames", frames), "--frames")
    assert not (tmp_path / "run").exists()


def test_run_into_an_existing_file_is_one_line(smoke_log, tmp_path):
    f = tmp_path / "taken"
    f.write_text("mine")
    one_line_error(invoke("run", smoke_log, "-o", f, "--no-eval"), str(f))
    assert f.read_text() == "mine"


def test_reused_run_folder_keeps_no_stale_result_and_no_user_file_is_touched(smoke_log, tmp_path):
    """A second run of a log without wheel odometry into the folder of a run with it: the earlier
    odometry.tum, metrics.json, report.md and figures are gone; the user's notes stay."""
    import yaml

    out = tmp_path / "run"
    r = invoke("run", smoke_log, "-o", out)
    assert r.exit_code == 0, r.output
    assert invoke("eval", out).exit_code == 0
    assert (out / "odometry.tum").is_file() and (out / "report.md").is_file()
    (out / "notes.txt").write_text("keep me")
    (out / "figures" / "my_plot.png").write_bytes(b"mine")
    scenario = yaml.safe_load((Path(__file__).parent / "data" / "small_loop.yaml").read_text())
    scenario["wheel_odometry"] = False
    scenario["imu"] = {"rate": 100, "yaw_rate_bias": 0.05, "yaw_rate_sigma": 0.2}
    src = tmp_path / "nowheels.yaml"
    src.write_text(yaml.safe_dump(scenario))
    r = invoke("run", src, "-o", out, "--frames", "4", "--no-eval")
    assert r.exit_code == 0, r.output
    for stale in ("odometry.tum", "metrics.json", "report.md", "figures/trajectories.png"):
        assert not (out / stale).exists(), stale
    assert (out / "notes.txt").read_text() == "keep me"
    assert (out / "figures" / "my_plot.png").read_bytes() == b"mine"


def test_batch_counts_a_partial_run_as_a_failure_and_exits_1(tmp_path):
    """A log whose last chunk is damaged stops early: batch lists it as failed with the frames it
    did, keeps its metrics out of the summary and exits 1."""
    logs = []
    for name in ("good", "damaged"):
        out = tmp_path / name
        r = invoke("simulate", "smoke", "-o", out, "--frames", "6", "--chunk-frames", "2", "--no-progress")
        assert r.exit_code == 0, r.output
        logs.append(out)
    last = sorted(logs[1].glob("frames/chunk_*.npz"))[-1]
    data = bytearray(last.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    last.write_bytes(bytes(data))
    r = invoke("batch", *logs, "-o", tmp_path / "batch", "-j", "1")
    assert r.exit_code == 1, r.output
    summary = json.loads((tmp_path / "batch" / "batch_summary.json").read_text())
    assert summary["logs"] == [str(logs[0])]
    assert list(summary["failed"]) == [str(logs[1])]
    # the damage is in the last chunk (frames 4 and 5): the frames before it were done
    assert re.search(r"stopped early after [45] frames", summary["failed"][str(logs[1])])


def _descendants(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc), recursively."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["TERM", "KILL"])
@pytest.mark.parametrize("command", ["simulate", "batch"])
def test_killed_command_leaves_no_process_and_no_temporary_file(tmp_path, command, sig):
    import signal
    import subprocess
    import sys
    import time

    from radarslam.datasets.scenario import builtin_scenario

    exe = Path(sys.executable).with_name("radarslam")
    out = tmp_path / "out"
    # work that lasts a minute or more on any machine, so that the kill lands mid-way
    corridor = builtin_scenario("corridor")
    args = (
        ["simulate", "corridor", "-o", out, "--points", "--no-cubes", "--no-progress"]
        if command == "simulate"
        else ["batch", corridor, corridor, "-o", out, "-j", "2"]
    )
    err_file = tmp_path / "stderr.txt"
    with open(err_file, "w") as err:
        proc = subprocess.Popen([str(exe), *map(str, args)], stdout=subprocess.DEVNULL, stderr=err)
    seen: set[int] = set()
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and proc.poll() is None:
        seen |= _descendants(proc.pid)
        if command == "simulate" and (out / "frames").is_dir() and time.monotonic() > deadline - 55.0:
            break  # writing its first chunk (an unnamed O_TMPFILE, or a hidden .tmp-* file)
        if command == "batch" and len(seen) >= 3 and time.monotonic() > deadline - 50.0:
            break  # both pool workers and the resource tracker are up
        time.sleep(0.2)
    assert proc.poll() is None, "the command ended before it could be killed"
    seen |= _descendants(proc.pid)
    proc.send_signal(getattr(signal, f"SIG{sig}"))
    proc.wait(timeout=30)
    time.sleep(5.0)
    assert [p for p in seen if _alive(p)] == []
    if sig == "TERM":
        assert proc.returncode == 143, err_file.read_text()[-2000:]
    # SIGKILL too: the temporary files have no name until they are complete (O_TMPFILE)
    assert list(out.rglob("*.tmp-*")) == []
    assert not (out / "manifest.json").exists()


def test_full_disk_leaves_no_partial_output_and_exits_1_with_one_line(smoke_log, tmp_path, monkeypatch):
    """Every write of the run raises ENOSPC halfway (as a full disk does): no output exists under
    its final name, no temporary file is left, and the run says so in one line, exit 1."""
    import builtins
    import errno

    import yaml

    real_open = builtins.open
    out = tmp_path / "run"

    class FullDisk:
        def __init__(self, fh):
            self._fh = fh

        def write(self, data):
            self._fh.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self._fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._fh.close()

    def full_open(file, mode="r", *args, **kwargs):
        fh = real_open(file, mode, *args, **kwargs)
        # the disk fills after the config: the run's results (map.ply, summary.json...) hit it
        full = str(file).startswith(str(out)) and "config.yaml" not in str(file) and ("w" in mode or "a" in mode)
        return FullDisk(fh) if full else fh

    monkeypatch.setattr(builtins, "open", full_open)
    # named temporary files, so that the disk can fill by name (test_atomic covers O_TMPFILE)
    monkeypatch.setattr("radarslam.atomic._anonymous_file", lambda folder: None)
    r = invoke("run", smoke_log, "-o", out, "--no-eval")
    line = one_line_error(r, "no space left on device")
    assert str(out) in line
    assert [p.name for p in out.rglob("*") if p.is_file()] == ["config.yaml"]
    yaml.safe_load((out / "config.yaml").read_text())  # complete


def test_readme_states_the_promises_these_tests_check():
    text = (Path(__file__).parents[1] / "README.md").read_text()
    section = text.split("## What radarslam promises", 1)[1]
    for promise in ("Atomic outputs", "One-line errors", "Exit codes", "143", "partial run", "is inside"):
        assert promise in section


def test_exit_on_sigterm_stops_the_child_a_program_waits_for(tmp_path):
    """A bench or script that calls ``exit_on_sigterm`` and waits in ``subprocess.run`` takes its
    child with it when stopped by SIGTERM (without it the child is re-parented and runs on)."""
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "child.pid"
    child_py = tmp_path / "child.py"
    child_py.write_text(f"import os, time\nopen({str(pid_file)!r}, 'w').write(str(os.getpid()))\ntime.sleep(120)\n")
    code = (
        "import subprocess, sys\n"
        "from radarslam.workers import exit_on_sigterm\n"
        "exit_on_sigterm()\n"
        f"subprocess.run([sys.executable, {str(child_py)!r}])\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 60.0
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    child = int(pid_file.read_text())
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 143
    deadline = time.monotonic() + 10.0
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)
