"""Corrupt the wheel odometry of any log with the scenarios' error model, reproducibly.

Real benchmark logs (the corrected CARMEN logs read with ``odometry="scan_poses"``) carry odometry
without error; to measure a back-end on their real scans the odometry is corrupted on the fly.
For every odometry sample (t_k, v_k, w_k) of every frame, in log order::

    v'_k = (1 + scale_error) v_k + n_v,            n_v ~ N(0, speed_sigma^2)            [m/s]
    w'_k = w_k + heading_drift |v_k| + yaw_rate_bias + n_w,  n_w ~ N(0, yaw_rate_sigma^2)  [rad/s]

``scale_error`` is the multiplicative wheel-speed error (0.02 = 2 % too long), ``heading_drift``
(``heading_drift_deg_per_m``) a yaw error that grows with the distance travelled, counter-clockwise
positive (logs with one scan every few seconds make a drift per second meaningless),
``yaw_rate_bias`` (``yaw_rate_bias_deg_s``) a constant gyro-like bias; the noise is white per
sample, as in the scenarios' ``odometry_noise``. The generator is ``numpy.random.default_rng(seed)``
restarted at every iteration, so every pass over the log sees the same corruption.

From any reader: ``open_log(path, corrupt={"scale_error": 0.02, "heading_drift_deg_per_m": 0.1})``
(unknown keys are an error naming them). The CLI and pipeline reach it through the same option.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Iterator, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from radarslam.errors import LogFormatError
from radarslam.types import CubeStorage, Frame, Log, OdometrySamples, cube_storage_of


class OdometryCorruption(BaseModel):
    """The error model (see the module docstring); defaults are the issue's CARMEN benchmark."""

    model_config = ConfigDict(extra="forbid")

    scale_error: float = 0.02
    heading_drift_deg_per_m: float = 0.1
    yaw_rate_bias_deg_s: float = 0.0
    speed_sigma: float = Field(0.01, ge=0.0, description="m/s, white, per sample")
    yaw_rate_sigma: float = Field(0.1, ge=0.0, description="deg/s, white, per sample")
    seed: int = 0


class CorruptedOdometryLog:
    """A log whose frames' odometry is corrupted; every other attribute is the wrapped log's."""

    def __init__(self, log: Log, model: OdometryCorruption):
        self._log = log
        self.corruption = model

    def __getattr__(self, name: str) -> Any:
        # only called for attributes not set here: path, ground_truth, radar_mount, ... of the log
        return getattr(self._log, name)

    def __len__(self) -> int:
        return len(self._log)

    def cube_storage(self) -> CubeStorage | None:
        """The wrapped log's cube storage, with this log's frames: the corruption touches the
        odometry only, so the cubes a frame carries are the wrapped log's."""
        inner = cube_storage_of(self._log)
        if inner is None:
            return None
        if inner.store is None:
            return CubeStorage(self, None, self)
        return CubeStorage(self, inner.store, CorruptedOdometryLog(inner.frames_without_cubes, self.corruption))

    def __iter__(self) -> Iterator[Frame]:
        m = self.corruption
        rng = np.random.default_rng(m.seed)
        drift = math.radians(m.heading_drift_deg_per_m)
        bias = math.radians(m.yaw_rate_bias_deg_s)
        sw = math.radians(m.yaw_rate_sigma)
        for frame in self._log:
            odo = frame.odometry
            n = len(odo)
            if n:
                v = np.asarray(odo.v_mps, dtype=float)
                w = np.asarray(odo.w_radps, dtype=float)
                nv = rng.normal(0.0, 1.0, n) * m.speed_sigma
                nw = rng.normal(0.0, 1.0, n) * sw
                odo = OdometrySamples(
                    t=np.asarray(odo.t, dtype=float).copy(),
                    v_mps=(1.0 + m.scale_error) * v + nv,
                    w_radps=w + drift * np.abs(v) + bias + nw,
                )
                frame = replace(frame, odometry=odo)
            yield frame


def corrupt_odometry(
    log: Log,
    scale_error: float = 0.02,
    heading_drift_deg_per_m: float = 0.1,
    yaw_rate_bias_deg_s: float = 0.0,
    speed_sigma: float = 0.01,
    yaw_rate_sigma: float = 0.1,
    seed: int = 0,
) -> CorruptedOdometryLog:
    """Wrap ``log`` so that its odometry carries the error model of the module docstring.

    Args:
        scale_error: multiplicative speed error (-).
        heading_drift_deg_per_m: yaw error per metre travelled (deg/m).
        yaw_rate_bias_deg_s: constant yaw-rate bias (deg/s).
        speed_sigma: white speed noise per sample (m/s).
        yaw_rate_sigma: white yaw-rate noise per sample (deg/s).
        seed: generator seed.
    """
    model = OdometryCorruption(
        scale_error=scale_error,
        heading_drift_deg_per_m=heading_drift_deg_per_m,
        yaw_rate_bias_deg_s=yaw_rate_bias_deg_s,
        speed_sigma=speed_sigma,
        yaw_rate_sigma=yaw_rate_sigma,
        seed=seed,
    )
    return CorruptedOdometryLog(log, model)


def corrupt_from_options(log: Log, options: Mapping[str, Any] | OdometryCorruption | bool) -> Log:
    """The ``open_log(..., corrupt=...)`` hook: a mapping of :class:`OdometryCorruption` fields
    (partial: the rest keep their defaults), a model, or True for the defaults."""
    if options is True:
        model = OdometryCorruption()
    elif isinstance(options, OdometryCorruption):
        model = options
    else:
        try:
            model = OdometryCorruption(**dict(options))
        except (ValidationError, TypeError) as exc:
            problems = (
                "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
                if isinstance(exc, ValidationError)
                else str(exc)
            )
            raise LogFormatError(getattr(log, "path", "?"), f"invalid corrupt option ({problems})") from None
    if not getattr(log, "has_wheel_odometry", True):
        raise LogFormatError(getattr(log, "path", "?"), "corrupt: this log has no wheel odometry to corrupt")
    return CorruptedOdometryLog(log, model)
