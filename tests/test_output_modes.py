"""Every output honours the umask: a run folder, its figures/ and a batch folder hold files of one
mode, the one ``open()`` gives (0644 under umask 022), not ``mkstemp``'s private 0600."""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
from test_eval_run import make_run  # noqa: E402

from radarslam.cli import app  # noqa: E402

runner = CliRunner()


@pytest.fixture
def umask():
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


def _modes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): stat.S_IMODE(p.stat().st_mode) for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("mask,want", [(0o022, 0o644), (0o027, 0o640)])
def test_a_run_folder_and_its_figures_have_the_umask_mode(tmp_path, umask, mask, want):
    umask(mask)
    out = tmp_path / "demo"
    res = runner.invoke(app, ["demo", "-o", str(out), "--scenario", "smoke", "--frames", "20", "--movers", "1"])
    assert res.exit_code == 0, res.output
    modes = _modes(out)
    assert {"metrics.json", "report.md", "slam.tum", "map.ply", "summary.json", "config.yaml"} <= set(modes)
    assert any(name.startswith("figures/") for name in modes)
    wrong = {name: oct(m) for name, m in modes.items() if m != want}
    assert not wrong, f"not {oct(want)}: {wrong}"


def test_a_batch_folder_has_the_umask_mode(tmp_path, umask):
    runs = [str(make_run(tmp_path / f"run{k}", seed=k, n=120)) for k in range(2)]
    out = tmp_path / "batch"
    res = runner.invoke(app, ["batch", *runs, "-o", str(out), "-j", "1"])
    assert res.exit_code == 0, res.output
    modes = _modes(out)
    assert {"batch_summary.json", "batch_summary.md"} <= set(modes)
    wrong = {name: oct(m) for name, m in modes.items() if m != 0o644}
    assert not wrong, f"not 0644: {wrong}"
