"""The committed lock and pyproject.toml must agree: every declared dependency (dev extras
included) is pinned in requirements.lock at a version its range admits, and the numerical
packages installed here are the locked ones when the suite runs from `make test`."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from radarslam.environment import NUMERICAL_PACKAGES, package_versions

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the project's machines run 3.11
    tomllib = pytest.importorskip("tomli")

REPO = Path(__file__).resolve().parents[1]
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)(\[[^\]]*\])?==([^\s;]+)")


def _lock() -> dict[str, str]:
    pins = {}
    for line in (REPO / "requirements.lock").read_text(encoding="utf-8").splitlines():
        m = PIN.match(line)
        if m:
            pins[canonicalize_name(m.group(1))] = m.group(3)
    return pins


def _declared() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    reqs = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        reqs.extend(extra)
    return [Requirement(r) for r in reqs]


def test_every_declared_dependency_is_locked_within_its_range():
    pins = _lock()
    problems = []
    for req in _declared():
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req.name} is declared in pyproject.toml but not in requirements.lock")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(f"{req.name}=={pins[name]} in requirements.lock is outside {req.specifier}")
    assert not problems, "; ".join(problems) + " (run `make lock`)"


def test_the_lock_pins_transitive_dependencies_too():
    pins = _lock()
    declared = {canonicalize_name(r.name) for r in _declared()}
    # numpy's and matplotlib's own dependencies are pinned, not only the declared ones
    assert {"contourpy", "pyparsing", "kiwisolver"} <= set(pins) - declared


def test_the_lock_is_what_make_test_installed():
    if Path(sys.prefix).resolve() != (REPO / ".venv").resolve():
        pytest.skip("not running from `make test`'s .venv")
    pins = _lock()
    installed = package_versions(NUMERICAL_PACKAGES)
    wrong = {
        k: (v, pins.get(canonicalize_name(k))) for k, v in installed.items() if v != pins.get(canonicalize_name(k))
    }
    assert not wrong, f"installed (version, locked) differ: {wrong}"
