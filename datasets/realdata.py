"""Where the recorded real-data files live (never copied into the repository).

``real_data_dir()`` is ``$RADARSLAM_REAL_DATA`` when set, otherwise ``<project root>/../shared/data/real``;
it returns None when that folder does not exist, so tests and benchmarks can skip with a clear
message. See that folder's README for what each file is.
"""

from __future__ import annotations

import os
from pathlib import Path

#: file names inside the real-data folder, relative to it
TI_BAG = "ti_mmwave_rospkg_demo.bag"
TI_CALIB = "calib_ti_mmwave_rospkg_dataset.yaml"
TURTLEBOT_MCAP = "ros2/nav2_turtlebot.mcap"
CARMEN_INTEL = "carmen/intel-corrected.log.gz"
CARMEN_FREIBURG_079 = "carmen/freiburg-079-corrected.log.gz"
G2O_INTEL = "posegraphs/intel.g2o"
G2O_MANHATTAN = "posegraphs/manhattan.g2o"

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def real_data_dir() -> Path | None:
    """The real-data folder, or None when it is absent."""
    env = os.environ.get("RADARSLAM_REAL_DATA")
    p = Path(env) if env else PROJECT_ROOT.parent / "shared" / "data" / "real"
    return p if p.is_dir() else None


def real_file(name: str) -> Path | None:
    """``real_data_dir() / name`` when both exist, else None."""
    d = real_data_dir()
    if d is None:
        return None
    p = d / name
    return p if p.exists() else None


def missing_message(name: str) -> str:
    """The one-line reason a test or benchmark skips when ``name`` is absent."""
    d = real_data_dir()
    if d is None:
        return (
            "real-data folder absent (set RADARSLAM_REAL_DATA or provide "
            f"{PROJECT_ROOT.parent / 'shared' / 'data' / 'real'})"
        )
    return f"{name} not found in {d}"
