"""Shared fixtures of the test suite."""

from __future__ import annotations

from pathlib import Path

import pytest

from radarslam.datasets.realdata import missing_message, real_file


@pytest.fixture(scope="session")
def real():
    """``real(name)``: the path of a recorded real-data file (``radarslam.datasets.realdata``
    names them), or a skip with the one-line reason when it is absent (a clone without
    ``../shared``)."""

    def path(name: str) -> Path:
        p = real_file(name)
        if p is None:
            pytest.skip(missing_message(name))
        return p

    return path
