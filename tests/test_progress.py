"""Progress off a terminal: a plain line every few seconds, never a carriage-return bar per frame."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

from radarslam import progress as progress_mod

REPO = Path(__file__).resolve().parents[1]


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_off_a_terminal_a_1500_frame_run_writes_a_few_plain_lines(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(progress_mod.time, "monotonic", clock)
    stream = io.StringIO()  # not a terminal
    bar = progress_mod.progress(total=1500, desc="SLAM corridor", unit="frame", stream=stream)
    for _ in range(1500):
        clock.t += 0.08  # 2 minutes in all
        bar.update(1)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert 5 <= len(lines) <= 120 / progress_mod.PLAIN_INTERVAL_S + 1
    assert lines[-1].startswith("SLAM corridor: 1500/1500 frames") and lines[-1].endswith("done")


def test_an_hour_long_run_off_a_terminal_still_writes_only_a_few_dozen_lines(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(progress_mod.time, "monotonic", clock)
    stream = io.StringIO()
    bar = progress_mod.progress(total=72000, desc="SLAM loop", unit="frame", stream=stream)
    for _ in range(72000):
        clock.t += 0.05
        bar.update(1)
    bar.close()
    assert len(stream.getvalue().splitlines()) < 50


def test_disabled_progress_writes_nothing_and_still_iterates():
    stream = io.StringIO()
    items = list(progress_mod.progress(desc="EKF", enabled=False, iterable=range(7), stream=stream))
    assert items == list(range(7)) and stream.getvalue() == ""


def test_a_run_into_a_file_has_no_carriage_return_bar(tmp_path):
    log = tmp_path / "run.log"
    with open(log, "w") as fh:
        r = subprocess.run(
            [
                str(Path(sys.executable).parent / "radarslam"),
                "run",
                str(REPO / "scenarios" / "smoke.yaml"),
                "-o",
                str(tmp_path / "out"),
                "--frames",
                "40",
            ],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
            timeout=600,
        )
    text = log.read_text()
    assert r.returncode == 0, text
    assert "\r" not in text
    assert len([ln for ln in text.splitlines() if " frames, " in ln and " frame/s" in ln]) < 50
