"""radarslam.backend: EKF odometry, keyframes, kiss-icp scan-to-map registration, the GTSAM Pose2
graph (iSAM2 while streaming, final batch), loop closure and the map.

    from radarslam.backend import SlamPipeline, load_config
    result = SlamPipeline(load_config("my.yaml")).run(open_log("scenarios/loop.yaml"))

Modules: ``config`` (PipelineConfig, pydantic, partial YAML overrides), ``scans`` (front-end /
point / oracle scan sources), ``keyframes``, ``registration``, ``graph`` (KeyframeGraph, g2o
optimisation with robust starts), ``g2o`` (parser / writer), ``loop_closure``, ``mapping``,
``pipeline`` (SlamPipeline, the loop), ``runner`` (all run outputs, atomically); ``ekf`` and
``odometry`` (the EKF and wheel dead reckoning). Names resolve lazily, so that importing the
package does not load gtsam or kiss-icp.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SlamPipeline": "pipeline",
    "SlamResult": "pipeline",
    "PipelineConfig": "config",
    "load_config": "config",
    "KeyframeGraph": "graph",
    "optimize_g2o": "graph",
    "read_g2o": "g2o",
    "write_g2o": "g2o",
    "run_log": "runner",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"radarslam.backend.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'radarslam.backend' has no attribute {name!r}")
