"""The native log format: a folder that streams frames back bit-identically, one frame at a time.

Layout (format_version 1)::

    LOG/
      manifest.json        written LAST: its presence marks a complete log (see below)
      odometry.csv         t,v_mps,w_radps          wheel odometry, robot frame (absent if none)
      imu.csv              t,yaw_rate_radps         gyro (absent if none)
      ground_truth.tum     t x y z qx qy qz qw      T_world_robot, for evo_traj tum (unchanged)
      ground_truth.csv     t,x_m,y_m,yaw_rad        the same poses, yaw exact (what NativeLog reads)
      floorplan.json       the floor plan (schema: ``radarslam.datasets.floorplan``)
      scenario.yaml        the scenario a simulated log came from (replays it alone; absent if none)
      frames/chunk_000000.npz, chunk_000050.npz, ...  radar data, ``chunk_frames`` frames each

All floats in text files are written with ``%.17g`` (exact float64 round trip); times in s,
lengths in m, angles in rad (yaw_deg only in files meant for people: none here).

Chunks are uncompressed zip archives of ``.npy`` members (``np.load`` opens them) so that a
reader pulls one frame's arrays at a time and the zip CRC-32 catches flipped bytes. Per frame
``k`` (0-based position in the log) the members are ``{k:06d}/cube_long.npy``,
``{k:06d}/cube_short.npy``, ``{k:06d}/points.npy`` (POINT_DTYPE), ``{k:06d}/scatterers.npy``
(SCATTERER_DTYPE), each present only when the frame carries it; per chunk ``index.npy`` (n,)
int64 frame numbers, ``t.npy`` (n,) float64 frame times, ``pose_true.npy`` (n, 3) x, y, yaw
(NaN when absent), ``has_pose_true.npy``, ``has_points.npy``, ``has_scatterers.npy`` (n,) bool,
and with int16 cubes ``scale_long.npy``, ``scale_short.npy`` (n,) float64.

Cube storage (``manifest.data.cubes.format``):

- ``"int16"`` (default, 2 bytes per I and Q): member shape ``(n_virtual, n_chirps, n_samples, 2)``
  with I in ``[..., 0]`` and Q in ``[..., 1]``; the cube is ``(I + 1j Q) * scale``. The scale is
  per frame and mode, the smallest power of two with ``max(|I|, |Q|) <= 32767``. A power of two
  makes the decoded complex64 values exact, so read -> write -> read is bit-identical, and the
  quantisation error (step^2 / 6 per complex sample) is tens of dB below the unit noise power.
- ``"complex64"``: member shape ``(n_virtual, n_chirps, n_samples)``, lossless.

Frame odometry and IMU samples are those with t in (previous frame t, frame t] (the first
frame takes every sample up to its t). Frame times, odometry and IMU times increase strictly.
The sample files (a few numbers a sample, small next to the cubes) are read once, at open: their
count against the manifest, and the odometry against the frames' span (the rules of
:mod:`radarslam.datasets.odometry_check`), are checked before any frame is read.

Writing streams: ``write_native_log`` never holds more than one frame; each file goes to a
temporary name and is moved in place with ``os.replace``; an existing manifest is removed first
and the new one written last, so a re-run or an interrupted run leaves either the old complete
log, or a folder that ``NativeLog`` refuses as incomplete, never a half-written file.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import tokenize
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Callable, Iterator, Literal, Optional

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from radarslam.atomic import AtomicOutput, remove_stale_temps, write_text
from radarslam.datasets import odometry_check as oc
from radarslam.datasets.floorplan import read_floorplan, write_floorplan
from radarslam.datasets.registry import Reader, register_reader
from radarslam.datasets.tum import write_tum
from radarslam.errors import LogFormatError
from radarslam.types import CubeStorage, FloorPlan, Frame, ImuSamples, Log, OdometrySamples, Trajectory2D

if TYPE_CHECKING:
    from radarslam.radar import RadarConfig

__all__ = [
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "NativeLog",
    "write_native_log",
    "encode_cube_int16",
    "decode_cube_int16",
    "is_native_log",
]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
FRAMES_DIR = "frames"
ODOMETRY_NAME = "odometry.csv"
IMU_NAME = "imu.csv"
GT_TUM_NAME = "ground_truth.tum"
GT_CSV_NAME = "ground_truth.csv"
FLOORPLAN_NAME = "floorplan.json"
SCENARIO_NAME = "scenario.yaml"
CUBE_FORMATS = ("int16", "complex64")
ODOMETRY_HEADER = "t,v_mps,w_radps"
IMU_HEADER = "t,yaw_rate_radps"
GT_HEADER = "t,x_m,y_m,yaw_rad"
SCALE_CONVENTION = (
    "cube = (I + 1j*Q) * scale; I, Q = int16 member[..., 0], [..., 1]; scale per frame and mode "
    "is the smallest power of two with max(|I|, |Q|) <= 32767"
)
_INT16_MAX = 32767


# ---- int16 cube quantisation ---------------------------------------------------------------


def encode_cube_int16(cube: np.ndarray) -> tuple[np.ndarray, float]:
    """Quantise a complex cube to int16 I/Q with a power-of-two scale.

    Args:
        cube: complex array of any shape S (ADC counts); complex64 is used as is, others cast.

    Returns:
        ``(iq, scale)``: iq int16 of shape S + (2,), scale a power of two (float), such that
        ``cube ~= (iq[..., 0] + 1j * iq[..., 1]) * scale``.

    Raises:
        ValueError: the cube holds NaN or inf.
    """
    c = np.ascontiguousarray(cube, dtype=np.complex64)
    f = c.view(np.float32).reshape(c.shape + (2,))  # complex64 memory is already I, Q interleaved
    peak = float(max(np.max(f, initial=0.0), -np.min(f, initial=0.0)))
    if not math.isfinite(peak):
        raise ValueError("cube holds NaN or inf")
    if peak == 0.0:
        exp = 0
    else:
        exp = max(math.ceil(math.log2(peak / _INT16_MAX)), -120)
        # log2 is rounded: settle the exponent with exact power-of-two divisions
        while peak / 2.0**exp > _INT16_MAX:
            exp += 1
        while exp > -120 and peak / 2.0 ** (exp - 1) <= _INT16_MAX:
            exp -= 1
    scale = 2.0**exp
    tmp = np.multiply(f, np.float32(1.0 / scale))  # exact: a power of two
    np.rint(tmp, out=tmp)
    return tmp.astype(np.int16), scale


def decode_cube_int16(iq: np.ndarray, scale: float, out: np.ndarray | None = None) -> np.ndarray:
    """Inverse of ``encode_cube_int16``: int16 (..., 2) and scale -> complex64 (...).
    ``out``: a C-contiguous float32 array of ``iq``'s shape to decode into (reused buffers)."""
    if out is None:
        out = np.empty(iq.shape, dtype=np.float32)
    np.multiply(iq, np.float32(scale), out=out, casting="unsafe")  # int16 -> float32 exactly
    return out.view(np.complex64).reshape(iq.shape[:-1])


# ---- helpers -------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return "%.17g" % v


def _fsync(path: Path) -> None:
    """Flush a file or a folder entry to disk (folders: where the OS allows it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on folders
    finally:
        os.close(fd)


def _write_npy(zf: zipfile.ZipFile, name: str, arr: np.ndarray) -> None:
    with zf.open(name, "w", force_zip64=True) as f:
        np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)


class _CsvWriter:
    """Stream rows of floats to a CSV through a temporary file; ``commit`` moves it in place."""

    def __init__(self, path: Path, header: str):
        self.path = path
        self.out = AtomicOutput(path)
        self.tmp = self.out.tmp
        self.f = open(self.tmp, "w", encoding="utf-8", newline="\n")
        self.f.write(header + "\n")
        self.n = 0

    def write(self, *cols: np.ndarray) -> None:
        for row in zip(*cols):
            self.f.write(",".join(_fmt(float(v)) for v in row) + "\n")
            self.n += 1

    def commit(self) -> None:
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        self.out.commit()

    def abort(self) -> None:
        if not self.f.closed:
            self.f.close()
        self.out.abort()


class _ChunkWriter:
    """One chunk file being written: frame members stream in, the per-chunk index goes last."""

    def __init__(self, path: Path, first: int, cube_format: str | None, cube_modes: tuple[str, ...]):
        self.path = path
        self.out = AtomicOutput(path)
        self.tmp = self.out.tmp
        self.first = first
        self.cube_format = cube_format
        self.cube_modes = cube_modes
        self.zf = zipfile.ZipFile(self.tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True)
        self.index: list[int] = []
        self.t: list[float] = []
        self.scales: dict[str, list[float]] = {m: [] for m in cube_modes}
        self.pose = []
        self.has_pose: list[bool] = []
        self.has_points: list[bool] = []
        self.has_scatterers: list[bool] = []

    def __len__(self) -> int:
        return len(self.t)

    def add(self, k: int, frame: Frame, cubes: dict[str, np.ndarray] | None, points: np.ndarray | None) -> None:
        for mode in self.cube_modes:
            assert cubes is not None
            cube = cubes[mode]
            if self.cube_format == "int16":
                iq, scale = encode_cube_int16(cube)
                _write_npy(self.zf, f"{k:06d}/cube_{mode}.npy", iq)
                self.scales[mode].append(scale)
            else:
                _write_npy(self.zf, f"{k:06d}/cube_{mode}.npy", np.asarray(cube, dtype=np.complex64))
        if points is not None:
            _write_npy(self.zf, f"{k:06d}/points.npy", points)
        if frame.scatterers is not None:
            _write_npy(self.zf, f"{k:06d}/scatterers.npy", np.asarray(frame.scatterers))
        self.index.append(int(frame.index))
        self.t.append(float(frame.t))
        pose = frame.T_world_robot_true
        self.has_pose.append(pose is not None)
        self.pose.append(np.full(3, np.nan) if pose is None else np.asarray(pose, dtype=float).reshape(3))
        self.has_points.append(points is not None)
        self.has_scatterers.append(frame.scatterers is not None)

    def commit(self) -> dict:
        _write_npy(self.zf, "index.npy", np.asarray(self.index, dtype=np.int64))
        _write_npy(self.zf, "t.npy", np.asarray(self.t, dtype=np.float64))
        _write_npy(self.zf, "pose_true.npy", np.asarray(self.pose, dtype=np.float64).reshape(-1, 3))
        _write_npy(self.zf, "has_pose_true.npy", np.asarray(self.has_pose, dtype=bool))
        _write_npy(self.zf, "has_points.npy", np.asarray(self.has_points, dtype=bool))
        _write_npy(self.zf, "has_scatterers.npy", np.asarray(self.has_scatterers, dtype=bool))
        for mode, scales in self.scales.items():
            if self.cube_format == "int16":
                _write_npy(self.zf, f"scale_{mode}.npy", np.asarray(scales, dtype=np.float64))
        self.zf.close()
        # no fsync here: the kernel writes the chunk back while the next frames are made; all
        # chunks are fsynced once before the manifest is written (see write_native_log)
        self.out.commit()
        return {
            "file": f"{FRAMES_DIR}/{self.path.name}",
            "first_frame": self.first,
            "n_frames": len(self.t),
            "t_first": self.t[0],
            "t_last": self.t[-1],
            "bytes": self.path.stat().st_size,
        }

    def abort(self) -> None:
        try:
            self.zf.close()
        except Exception:  # closing a half-written zip may fail; the temp file goes anyway
            pass
        self.out.abort()


def _check_samples(
    src: Any, k: int, what: str, t: np.ndarray, t_prev: float, t_frame: float, t_last: float, *values: np.ndarray
) -> None:
    """The contract of Frame.odometry / Frame.imu: strictly increasing, within (t_prev, t]."""
    if t.ndim != 1 or any(np.shape(v) != t.shape for v in values):
        raise LogFormatError(
            src, f"{what} arrays have different shapes {[t.shape] + [np.shape(v) for v in values]}", frame=k
        )
    if t.size == 0:
        return
    if not np.all(np.isfinite(t)) or not all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in values):
        raise LogFormatError(src, f"{what} samples hold NaN or inf", frame=k)
    if np.any(np.diff(t) <= 0) or t[0] <= t_last:
        raise LogFormatError(src, f"{what} timestamps do not increase strictly", frame=k)
    if t[0] <= t_prev or t[-1] > t_frame:
        raise LogFormatError(
            src,
            f"{what} samples at t={t[0]!r}..{t[-1]!r} are outside the frame interval ({t_prev!r}, {t_frame!r}]",
            frame=k,
        )


def _prepare_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise LogFormatError(out, "exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / MANIFEST_NAME
    entries = [p.name for p in out.iterdir()]
    if entries and not manifest.exists() and FRAMES_DIR not in entries:
        raise LogFormatError(out, "is a non-empty folder that is not a native log; refusing to write into it")
    # the old log becomes invalid first, so an interrupted re-run cannot pass for a complete log
    manifest.unlink(missing_ok=True)
    frames = out / FRAMES_DIR
    frames.mkdir(exist_ok=True)
    for folder in (out, frames):
        remove_stale_temps(folder)  # temp files of an interrupted earlier run


def _check_write_args(cube_format: str, chunk_frames: int) -> None:
    if cube_format not in CUBE_FORMATS:
        raise ValueError(f"cube_format must be one of {CUBE_FORMATS}, got {cube_format!r}")
    if chunk_frames < 1:
        raise ValueError("chunk_frames must be >= 1")


class _LogWriter:
    """The frames part of one ``write_native_log``: checks each frame against the contract and
    streams it into the sample files and chunks, remembering what the manifest will say."""

    def __init__(
        self,
        src: Log,
        src_name: Any,
        out: Path,
        *,
        cubes: bool,
        points: bool,
        scatterers: bool,
        cube_format: str,
        chunk_frames: int,
        make_points: Callable[[Frame], np.ndarray] | None,
    ):
        self.src_name = src_name
        self.frames_dir = out / FRAMES_DIR
        self.cubes, self.points, self.scatterers = cubes, points, scatterers
        self.cube_format = cube_format
        self.chunk_frames = chunk_frames
        self.make_points = make_points
        self.has_odo = bool(src.has_wheel_odometry)
        self.has_imu = bool(src.has_imu)
        self.odo_w = _CsvWriter(out / ODOMETRY_NAME, ODOMETRY_HEADER) if self.has_odo else None
        self.imu_w = _CsvWriter(out / IMU_NAME, IMU_HEADER) if self.has_imu else None
        self.chunk: _ChunkWriter | None = None
        self.chunks: list[dict] = []
        self.written: set[str] = set()
        self.cube_modes: tuple[str, ...] | None = None
        self.cube_shapes: dict[str, list[int]] = {}
        self.any_points = self.any_scatterers = self.any_pose = False
        self.t_prev = -math.inf
        self.t_odo = self.t_imu = -math.inf
        self.k = 0

    def add(self, frame: Frame) -> None:
        """Check one frame and write it (the frame time, radar data, samples, then the chunk)."""
        t = float(frame.t)
        if not math.isfinite(t) or t <= self.t_prev:
            raise LogFormatError(
                self.src_name, f"frame time {t!r} does not follow the previous {self.t_prev!r}", frame=self.k
            )
        fcubes = self._checked_cubes(frame) if self.cubes else None
        fpoints = self._frame_points(frame) if self.points else None
        if not self.scatterers:
            frame = dataclasses.replace(frame, scatterers=None)
        self._write_samples(frame, t)
        self._add_to_chunk(frame, fcubes, fpoints)
        self.t_prev = t
        self.k += 1

    def _checked_cubes(self, frame: Frame) -> dict[str, np.ndarray]:
        """The frame's cubes; the first frame fixes the modes and shapes every later one must have."""
        src_name, k = self.src_name, self.k
        if not frame.cubes:
            raise LogFormatError(src_name, "frame has no ADC cubes (write with cubes=False)", frame=k)
        if self.cube_modes is None:
            self.cube_modes = tuple(m for m in ("long", "short") if m in frame.cubes) + tuple(
                sorted(m for m in frame.cubes if m not in ("long", "short"))
            )
            self.cube_shapes = {m: list(np.shape(frame.cubes[m])) for m in self.cube_modes}
        if set(frame.cubes) != set(self.cube_modes):
            raise LogFormatError(
                src_name, f"cube modes {sorted(frame.cubes)} differ from {list(self.cube_modes)}", frame=k
            )
        for m in self.cube_modes:
            if list(np.shape(frame.cubes[m])) != self.cube_shapes[m]:
                raise LogFormatError(
                    src_name,
                    f"{m} cube shape {np.shape(frame.cubes[m])} differs from {tuple(self.cube_shapes[m])}",
                    frame=k,
                )
        return frame.cubes

    def _frame_points(self, frame: Frame) -> np.ndarray:
        """The frame's point scan, made by ``make_points`` when the frame carries cubes only."""
        fpoints = frame.points
        if fpoints is None:
            if self.make_points is None:
                raise LogFormatError(
                    self.src_name, "frame has no point scan and no make_points was given", frame=self.k
                )
            fpoints = self.make_points(frame)
        fpoints = np.asarray(fpoints)
        if fpoints.dtype.hasobject:
            raise LogFormatError(self.src_name, "point array holds Python objects", frame=self.k)
        return fpoints

    def _write_samples(self, frame: Frame, t: float) -> None:
        """The frame's odometry and IMU samples, checked against its interval (t_prev, t]."""
        if self.odo_w is not None:
            o = frame.odometry
            ot = np.asarray(o.t, dtype=float)
            _check_samples(self.src_name, self.k, "odometry", ot, self.t_prev, t, self.t_odo, o.v_mps, o.w_radps)
            self.odo_w.write(ot, np.asarray(o.v_mps, dtype=float), np.asarray(o.w_radps, dtype=float))
            if ot.size:
                self.t_odo = float(ot[-1])
        if self.imu_w is not None and frame.imu is not None:
            it = np.asarray(frame.imu.t, dtype=float)
            _check_samples(self.src_name, self.k, "imu", it, self.t_prev, t, self.t_imu, frame.imu.yaw_rate_radps)
            self.imu_w.write(it, np.asarray(frame.imu.yaw_rate_radps, dtype=float))
            if it.size:
                self.t_imu = float(it[-1])

    def _add_to_chunk(self, frame: Frame, fcubes: dict[str, np.ndarray] | None, fpoints: np.ndarray | None) -> None:
        """Add the frame to the open chunk (a new one when none is open); a full chunk is committed."""
        k = self.k
        if self.chunk is None:
            path = self.frames_dir / f"chunk_{k:06d}.npz"
            self.chunk = _ChunkWriter(path, k, self.cube_format if self.cubes else None, self.cube_modes or ())
        try:
            self.chunk.add(k, frame, fcubes, fpoints)
        except ValueError as exc:
            raise LogFormatError(self.src_name, str(exc), frame=k) from None
        self.any_points |= fpoints is not None
        self.any_scatterers |= frame.scatterers is not None
        self.any_pose |= frame.T_world_robot_true is not None
        if len(self.chunk) >= self.chunk_frames:
            self._commit_chunk()

    def _commit_chunk(self) -> None:
        self.chunks.append(self.chunk.commit())
        self.written.add(self.chunk.path.name)
        self.chunk = None

    def finish(self) -> None:
        """Commit the last chunk and the sample files; a log without frames is an error."""
        if self.chunk is not None:
            self._commit_chunk()
        if self.k == 0:
            raise LogFormatError(self.src_name, "the log has no frames")
        for w in (self.odo_w, self.imu_w):
            if w is not None:
                w.commit()

    def abort(self) -> None:
        """Drop every temporary file still open (the committed chunks stay, the manifest is absent)."""
        for w in (self.odo_w, self.imu_w):
            if w is not None:
                w.abort()
        if self.chunk is not None:
            self.chunk.abort()


def _stream_frames(writer: _LogWriter, src: Log, out: Path, progress: bool, max_frames: int | None) -> None:
    """Write the source's frames (up to ``max_frames``) with a progress bar; on any failure the
    temporary files go and the exception propagates."""
    from radarslam.progress import progress as progress_bar

    try:
        try:
            total = len(src)
        except TypeError:
            total = None
        if max_frames is not None:
            total = max_frames if total is None else min(total, max_frames)
        bar = progress_bar(total=total, unit="frame", desc=f"writing {out.name}", enabled=progress, leave=False)
        with bar:
            for frame in src if max_frames != 0 else ():
                writer.add(frame)
                bar.update(1)
                if max_frames is not None and writer.k >= max_frames:
                    break  # before the source makes (simulates) one more frame
        writer.finish()
    except BaseException:
        writer.abort()
        raise


def _settle_frames(out: Path, writer: _LogWriter) -> None:
    """Remove what an earlier log left that this one does not have, and put the chunks on disk."""
    frames_dir = writer.frames_dir
    # files of an earlier, longer log in the same folder
    for p in frames_dir.glob("chunk_*.npz"):
        if p.name not in writer.written:
            p.unlink()
    # the chunks are on disk before a manifest can say the log is complete
    for name in writer.written:
        _fsync(frames_dir / name)
    _fsync(frames_dir)
    for name, present in ((ODOMETRY_NAME, writer.has_odo), (IMU_NAME, writer.has_imu)):
        if not present:
            (out / name).unlink(missing_ok=True)


def _write_side_files(out: Path, src: Log) -> tuple[Trajectory2D | None, FloorPlan | None]:
    """Ground truth, floor plan and scenario of the source, each removed when the source has none.
    Returns (ground truth, floor plan) for the manifest."""
    gt = src.ground_truth
    if gt is not None:
        write_tum(out / GT_TUM_NAME, gt, "T_world_robot, world frame (x forward, y left, yaw ccw)")
        rows = "\n".join(",".join(_fmt(float(v)) for v in row) for row in zip(gt.t, gt.x, gt.y, gt.yaw))
        write_text(out / GT_CSV_NAME, GT_HEADER + "\n" + rows + ("\n" if rows else ""))
    else:
        for name in (GT_TUM_NAME, GT_CSV_NAME):
            (out / name).unlink(missing_ok=True)
    fp = src.floorplan
    if fp is not None:
        write_floorplan(out / FLOORPLAN_NAME, fp)
    else:
        (out / FLOORPLAN_NAME).unlink(missing_ok=True)

    # optional like the floor plan above: a source that is not a simulated log has no scenario
    scenario_yaml = src.scenario_yaml
    if scenario_yaml is not None:
        write_text(out / SCENARIO_NAME, scenario_yaml)
    else:
        (out / SCENARIO_NAME).unlink(missing_ok=True)
    return gt, fp


def _cubes_entry(writer: _LogWriter) -> dict | None:
    """The manifest's ``data.cubes``: storage format, modes and shapes (None without cubes)."""
    if not writer.cubes:
        return None
    return {
        "format": writer.cube_format,
        "modes": list(writer.cube_modes or ()),
        "shapes": writer.cube_shapes,
        "scale_convention": SCALE_CONVENTION if writer.cube_format == "int16" else None,
    }


def _manifest(src: Log, writer: _LogWriter, gt: Trajectory2D | None, fp: FloorPlan | None) -> dict:
    """The manifest of a written log (what ``NativeLog`` validates with ``_Manifest``)."""
    rc = src.radar_config
    from radarslam import __version__

    odo_w, imu_w, chunks = writer.odo_w, writer.imu_w, writer.chunks
    return {
        "format": "radarslam-native-log",
        "format_version": FORMAT_VERSION,
        "created_by": f"radarslam {__version__}",
        "scenario": src.scenario_name,
        "source": str(writer.src_name),
        "units": {
            "t": "s",
            "x, y, range": "m",
            "yaw, azimuth": "rad",
            "v_mps, radial_velocity": "m/s",
            "w_radps, yaw_rate_radps": "rad/s",
            "cubes": "ADC counts, complex noise of unit variance per sample",
        },
        "radar_config": rc.to_dict() if rc is not None else None,
        "radar_mount": [float(v) for v in src.radar_mount],
        "n_frames": writer.k,
        "t_first": chunks[0]["t_first"],
        "t_last": chunks[-1]["t_last"],
        "data": {
            "cubes": _cubes_entry(writer),
            "points": writer.any_points,
            "scatterers": writer.any_scatterers,
            "pose_true": writer.any_pose,
        },
        "wheel_odometry": {"file": ODOMETRY_NAME, "n_samples": odo_w.n} if odo_w is not None else None,
        "imu": {"file": IMU_NAME, "n_samples": imu_w.n} if imu_w is not None else None,
        "ground_truth": (
            {"tum": GT_TUM_NAME, "exact": GT_CSV_NAME, "n_poses": len(gt), "frame": "T_world_robot"}
            if gt is not None
            else None
        ),
        "floorplan": FLOORPLAN_NAME if fp is not None else None,
        "chunk_frames": writer.chunk_frames,
        "chunks": chunks,
    }


def write_native_log(
    src: Log,
    out_dir: str | Path,
    *,
    cubes: bool = True,
    points: bool = False,
    scatterers: bool = True,
    cube_format: str = "int16",
    chunk_frames: int = 50,
    progress: bool = True,
    max_frames: int | None = None,
    make_points: Callable[[Frame], np.ndarray] | None = None,
) -> Path:
    """Stream a log to a native log folder (layout: module docstring).

    Args:
        src: any Log (a simulated log, another native log, a bag reader...).
        out_dir: the log folder; created, or an earlier native log there is replaced.
        cubes: store the ADC cubes of every mode the frames carry.
        points: store point scans; frames without ``points`` get them from ``make_points(frame)``.
        scatterers: store the simulator's scatterer truth when frames carry it.
        cube_format: ``"int16"`` (I/Q with a power-of-two scale) or ``"complex64"`` (lossless).
        chunk_frames: frames per chunk file.
        progress: show progress over frames (a bar on a terminal, plain lines elsewhere).
        max_frames: stop after this many frames (None: all).
        make_points: ``Frame -> POINT_DTYPE array`` for frames that carry cubes only.

    Returns:
        The log folder.

    Raises:
        LogFormatError: the source breaks the frame contract (non-increasing times, odometry
            outside its frame interval, a missing cube) or the folder cannot take a log.
    """
    _check_write_args(cube_format, chunk_frames)
    out = Path(out_dir)
    src_name = src.path or "log"
    if isinstance(src, NativeLog) and Path(src.path).resolve() == out.resolve():
        raise LogFormatError(out, "cannot rewrite a native log into its own folder; write to another folder")
    _prepare_out_dir(out)
    writer = _LogWriter(
        src,
        src_name,
        out,
        cubes=cubes,
        points=points,
        scatterers=scatterers,
        cube_format=cube_format,
        chunk_frames=chunk_frames,
        make_points=make_points,
    )
    _stream_frames(writer, src, out, progress, max_frames)
    _settle_frames(out, writer)
    gt, fp = _write_side_files(out, src)
    manifest = _manifest(src, writer, gt, fp)
    write_text(out / MANIFEST_NAME, json.dumps(manifest, indent=1) + "\n")
    _fsync(out)
    log.info("wrote native log %s: %d frames in %d chunks", out, writer.k, len(writer.chunks))
    return out


# ---- reading -------------------------------------------------------------------------------


def _read_samples(path: Path, header: str, n_stated: int) -> tuple[np.ndarray, np.ndarray]:
    """A sample CSV read once, at open: (values (N, columns), their line numbers (N,)). A
    truncated or emptied file is an error naming it, not a run on part of it."""
    n_cols = header.count(",") + 1
    rows, lines = [], []
    for lineno, vals in _iter_csv(path, header):
        rows.append(vals), lines.append(lineno)
    if len(rows) != n_stated:
        raise LogFormatError(path, f"{len(rows)} samples, the manifest says {n_stated} (truncated or altered)")
    return np.array(rows, dtype=float).reshape(-1, n_cols), np.array(lines, dtype=int)


def _iter_csv(path: Path, header: str) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (line number, values) of a numeric CSV with this header line; strict, increasing t."""
    n_cols = header.count(",") + 1
    try:
        f = open(path, encoding="utf-8")
    except FileNotFoundError:
        raise LogFormatError(path, "missing (the manifest lists it)") from None
    except OSError as exc:
        raise LogFormatError(path, f"cannot read: {exc.strerror or exc}") from None
    with f:
        t_last = -math.inf
        n = 0
        lines = iter(f)
        while True:
            try:
                raw = next(lines)
            except StopIteration:
                break
            except UnicodeDecodeError:
                raise LogFormatError(path, "not UTF-8 text", line=n + 1) from None
            n += 1
            s = raw.strip()
            if n == 1:
                if s.replace(" ", "") != header:
                    raise LogFormatError(path, f"expected the header {header!r}, got {s[:60]!r}", line=1)
                continue
            if not s or s.startswith("#"):
                continue
            parts = s.split(",")
            if len(parts) != n_cols:
                raise LogFormatError(path, f"expected {n_cols} comma-separated values, got {len(parts)}", line=n)
            try:
                vals = np.array([float(p) for p in parts])
            except ValueError:
                raise LogFormatError(path, f"not a number in {s!r}", line=n) from None
            if not np.all(np.isfinite(vals)):
                raise LogFormatError(path, "non-finite value", line=n)
            if vals[0] <= t_last:
                what = "duplicate" if vals[0] == t_last else "decreasing"
                raise LogFormatError(path, f"{what} timestamp {parts[0]} (timestamps must increase)", line=n)
            t_last = vals[0]
            yield n, vals


class _SampleStream:
    """Hands out the samples (rows read at open) with t in (t_prev, t] frame by frame."""

    def __init__(self, rows: np.ndarray):
        self.rows = rows
        self.next = 0

    def take(self, t: float) -> np.ndarray:
        end = self.next + int(np.searchsorted(self.rows[self.next :, 0], t, side="right"))
        out = self.rows[self.next : end]
        self.next = end
        return out


#: what a damaged zip member can raise from zipfile or from numpy's .npy header parser
_DAMAGE_ERRORS = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    ValueError,
    TypeError,
    SyntaxError,
    tokenize.TokenError,
    OSError,
    EOFError,
    OverflowError,
    IndexError,
    NotImplementedError,
)


def _open_chunk(path: Path, frame: int) -> zipfile.ZipFile:
    """The chunk file as a zip; LogFormatError naming it and ``frame`` when missing or damaged."""
    try:
        return zipfile.ZipFile(path, "r")
    except FileNotFoundError:
        raise LogFormatError(path, "chunk file missing", frame=frame) from None
    except _DAMAGE_ERRORS as exc:
        raise LogFormatError(
            path, f"damaged chunk (not a readable zip: {type(exc).__name__}: {exc})", frame=frame
        ) from None


def _checked_member(zf: zipfile.ZipFile, path: Path, name: str, frame: int) -> np.ndarray:
    """:func:`_read_member`, its failures as LogFormatError naming the chunk, member and frame."""
    try:
        return _read_member(zf, name)
    except KeyError:
        raise LogFormatError(path, f"member {name} missing", frame=frame) from None
    except _DAMAGE_ERRORS as exc:
        raise LogFormatError(path, f"damaged chunk: {name}: {type(exc).__name__}: {exc}", frame=frame) from None


def _read_member(zf: zipfile.ZipFile, name: str) -> np.ndarray:
    """One .npy member; its header is checked against the member size before any allocation,
    so a damaged header cannot ask for gigabytes. Raises KeyError (absent) or _DAMAGE_ERRORS."""
    info = zf.getinfo(name)
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
        header_len = f.tell()
    if dtype.hasobject:
        raise ValueError("holds Python objects")
    n_bytes = math.prod(shape) * dtype.itemsize
    if header_len + n_bytes != info.file_size:
        raise ValueError(
            f"header says {dtype}{shape} ({n_bytes} bytes), the member holds {info.file_size - header_len}"
        )
    with zf.open(info) as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def is_native_log(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and ((p / MANIFEST_NAME).is_file() or (p / FRAMES_DIR).is_dir())


def _check_radar_config(rc: Any) -> None:
    """Every ModeConfig field has the type of its default (RadarConfig itself does not check)."""
    from radarslam.radar import RadarConfig

    ref = RadarConfig.default()
    if not isinstance(rc.frame_period_s, (int, float)) or isinstance(rc.frame_period_s, bool) or rc.frame_period_s <= 0:
        raise ValueError(f"frame_period_s: {rc.frame_period_s!r} is not a positive number")
    for m, mode in rc.modes.items():
        for f in dataclasses.fields(mode):
            v, d = getattr(mode, f.name), getattr(ref.mode(m), f.name)
            if isinstance(v, bool) or isinstance(d, bool):  # bool is an int subclass: compare exactly
                ok = isinstance(v, bool) and isinstance(d, bool)
            elif isinstance(d, int):
                ok = isinstance(v, int) and v > 0
            elif isinstance(d, float):
                ok = isinstance(v, (int, float)) and math.isfinite(v)
            elif isinstance(d, tuple):
                ok = (
                    isinstance(v, tuple)
                    and len(v) > 0
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
                )
            else:
                ok = isinstance(v, type(d))
            if not ok:
                raise ValueError(f"{m}.{f.name}: {v!r} is not a valid {type(d).__name__}")


def _relative_file(v: str) -> str:
    p = Path(v)
    if not v or p.is_absolute() or ".." in p.parts:
        raise ValueError(f"{v!r} is not a file name inside the log folder")
    return v


RelFile = Annotated[str, AfterValidator(_relative_file)]


class _Entry(BaseModel):
    model_config = ConfigDict(extra="allow")  # later minor additions within a version are fine


class _Chunk(_Entry):
    file: RelFile
    first_frame: int = Field(ge=0)
    n_frames: int = Field(ge=1)
    t_first: float
    t_last: float
    bytes: int = Field(ge=0)


class _Cubes(_Entry):
    format: Literal["int16", "complex64"]
    modes: list[str]
    shapes: dict[str, Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=1, max_length=8)]]
    scale_convention: Optional[str] = None

    @model_validator(mode="after")
    def _every_mode_has_a_shape(self) -> "_Cubes":
        missing = [m for m in self.modes if m not in self.shapes]
        if missing:
            raise ValueError(f"no shape for mode(s) {missing}")
        return self


class _Data(_Entry):
    cubes: Optional[_Cubes]
    points: bool
    scatterers: bool
    pose_true: bool = False


class _Samples(_Entry):
    file: RelFile
    n_samples: int = Field(ge=0)


class _GroundTruth(_Entry):
    tum: RelFile
    exact: Optional[RelFile] = GT_CSV_NAME
    n_poses: int = Field(ge=0)


class _Manifest(_Entry):
    format_version: int
    n_frames: int = Field(ge=0)
    scenario: Optional[str] = None
    radar_config: Optional[dict[str, Any]]
    radar_mount: tuple[float, float, float]
    data: _Data
    wheel_odometry: Optional[_Samples]
    imu: Optional[_Samples]
    ground_truth: Optional[_GroundTruth]
    floorplan: Optional[RelFile]
    chunks: list[_Chunk]


def _read_manifest_json(mpath: Path) -> dict:
    """The manifest as a JSON object; a missing one means the write did not finish."""
    if not mpath.is_file():
        raise LogFormatError(mpath, "missing: not a complete native log (was the write interrupted?)")
    try:
        m = json.loads(mpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise LogFormatError(mpath, f"not valid JSON: {exc.msg}", line=exc.lineno) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LogFormatError(mpath, f"cannot read: {exc}") from None
    if not isinstance(m, dict):
        raise LogFormatError(mpath, "not a JSON object")
    return m


def _check_format_version(mpath: Path, m: dict) -> int:
    """The manifest's format version, refused when it is newer than this reader (checked before
    the schema, so a newer log gets "upgrade", not a schema error)."""
    version = m.get("format_version")
    if not isinstance(version, int):
        raise LogFormatError(mpath, "format_version missing or not an integer")
    if version > FORMAT_VERSION:
        raise LogFormatError(
            mpath,
            f"format_version {version} is newer than this radarslam reads ({FORMAT_VERSION}); upgrade radarslam",
        )
    return version


def _validate_manifest(mpath: Path, m: dict) -> _Manifest:
    """The manifest checked against the schema; the first violation names its key."""
    try:
        return _Manifest.model_validate(m)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(k) for k in err["loc"]) or "(top level)"
        raise LogFormatError(mpath, f"{key}: {err['msg']}") from None


def _check_chunk_sequence(mpath: Path, chunks: list[dict], n_frames: int) -> None:
    """The chunks follow each other without gap or overlap and hold ``n_frames`` in all."""
    first = 0
    for i, c in enumerate(chunks):
        if c["first_frame"] != first:
            raise LogFormatError(mpath, f"chunks.{i}.first_frame is {c['first_frame']}, expected {first}")
        first += c["n_frames"]
    if first != n_frames:
        raise LogFormatError(mpath, f"chunks hold {first} frames, n_frames says {n_frames}")


def _read_radar_config(mpath: Path, rc: dict | None, cube_info: dict | None) -> RadarConfig | None:
    """The manifest's radar configuration (None when absent), checked field by field and
    against the stored cube shapes."""
    if rc is None:
        return None
    from radarslam.radar import RadarConfig

    try:
        radar_config = RadarConfig.from_dict(rc)
        _check_radar_config(radar_config)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise LogFormatError(mpath, f"radar_config: {exc}") from None
    for m, shape in (cube_info or {}).get("shapes", {}).items():
        if m in radar_config.modes and tuple(shape) != radar_config.mode(m).cube_shape:
            raise LogFormatError(
                mpath,
                f"data.cubes.shapes.{m} {shape} disagrees with radar_config {radar_config.mode(m).cube_shape}",
            )
    return radar_config


def _read_floorplan(fpath: Path) -> FloorPlan:
    """The floor plan file the manifest lists, read by ``radarslam.datasets.floorplan``."""
    if not fpath.is_file():
        raise LogFormatError(fpath, "missing (the manifest lists it)")
    return read_floorplan(fpath)


class NativeLog:
    """A native log folder opened for streaming (implements radarslam.types.Log).

    Metadata (manifest, ground truth, floor plan) is read on open and every listed file is
    checked to exist with its recorded size; frames are read one at a time on iteration.
    """

    sensor = "radar"  # what made the scans (Log protocol)

    def __init__(self, path: str | Path, *, max_frames: int | None = None, with_cubes: bool = True):
        """Args: path: the log folder; max_frames: stream only the first N frames; with_cubes:
        False skips reading the ADC cubes (``frame.cubes`` None), as ``Simulator(with_cubes=False)``."""
        self.root = Path(path)
        self.path = str(self.root)
        self.max_frames = max_frames
        self.with_cubes = bool(with_cubes)
        mpath = self.root / MANIFEST_NAME
        m = _read_manifest_json(mpath)
        version = _check_format_version(mpath, m)
        man = _validate_manifest(mpath, m)
        self.n_frames = man.n_frames
        self.chunks = [c.model_dump() for c in man.chunks]
        self.radar_mount = tuple(man.radar_mount)
        self.cube_info = man.data.cubes.model_dump() if man.data.cubes is not None else None
        odo, imu = man.wheel_odometry, man.imu
        gt = man.ground_truth.model_dump() if man.ground_truth is not None else None
        _check_chunk_sequence(mpath, self.chunks, self.n_frames)
        self.manifest = m
        self.format_version = version
        self.scenario_name = m.get("scenario")
        self.radar_config = _read_radar_config(mpath, man.radar_config, self.cube_info)
        self.has_wheel_odometry = odo is not None
        self.has_imu = imu is not None
        self._odometry_file = self.root / (odo.file if odo is not None else ODOMETRY_NAME)
        self._imu_file = self.root / (imu.file if imu is not None else IMU_NAME)
        self._odometry = self._read_sample_file(odo, self._odometry_file, ODOMETRY_HEADER)
        self._imu = self._read_sample_file(imu, self._imu_file, IMU_HEADER)
        self._check_listed_files(odo, imu, gt)
        self.odometry_coverage = self._check_odometry()
        self.ground_truth = self._read_ground_truth(gt) if gt is not None else None
        self.floorplan = _read_floorplan(self.root / man.floorplan) if man.floorplan is not None else None
        spath = self.root / SCENARIO_NAME
        self.scenario_yaml: str | None = spath.read_text(encoding="utf-8") if spath.is_file() else None

    @staticmethod
    def _read_sample_file(entry: _Samples | None, path: Path, header: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(rows, line numbers) of a sample file the manifest lists, with its stated count; None
        when it lists none."""
        return _read_samples(path, header, entry.n_samples) if entry is not None else None

    def _check_listed_files(self, odo: _Samples | None, imu: _Samples | None, gt: dict | None) -> None:
        """Every file the manifest lists exists and chunks hold their recorded size."""
        for c in self.chunks:
            p = self.root / c["file"]
            if not p.is_file():
                raise LogFormatError(p, "chunk file missing", frame=c["first_frame"])
            size = p.stat().st_size
            if size != c["bytes"]:
                raise LogFormatError(
                    p,
                    f"chunk truncated or altered: {size} bytes, the manifest says {c['bytes']}",
                    frame=c["first_frame"],
                )
        listed = [e.file for e in (odo, imu) if e is not None] + ([gt["tum"]] if gt is not None else [])
        for name in listed:
            if not (self.root / name).is_file():
                raise LogFormatError(self.root / name, "missing (the manifest lists it)")

    def _check_odometry(self) -> oc.OdometryCoverage | None:
        """The wheel odometry covers the frames (radarslam.datasets.odometry_check): frame 0 takes
        every sample up to its time, samples after the last frame are never used."""
        if self._odometry is None:
            return None
        rows, lines = self._odometry

        def where(i: int) -> dict:
            return {"line": int(lines[i])}

        path = self._odometry_file
        oc.check_twists(path, rows[:, 1], rows[:, 2], where)
        span = (float(self.chunks[0]["t_first"]), float(self.chunks[-1]["t_last"])) if self.chunks else (0.0, 0.0)
        return oc.check_coverage(path, rows[:, 0], span, self.n_frames, first_frame_takes_earlier=True, where=where)

    def _read_ground_truth(self, entry: dict) -> Trajectory2D:
        exact = entry.get("exact")
        if exact is None or not (self.root / exact).is_file():
            # the exact copy is optional: fall back to the TUM file (yaw within a few ulp)
            from radarslam.datasets.tum import read_tum

            return read_tum(self.root / entry["tum"])
        path = self.root / exact
        rows = [v for _, v in _iter_csv(path, GT_HEADER)]
        a = np.array(rows, dtype=float).reshape(-1, 4)
        return Trajectory2D(t=a[:, 0].copy(), x=a[:, 1].copy(), y=a[:, 2].copy(), yaw=a[:, 3].copy())

    def __len__(self) -> int:
        return self.n_frames if self.max_frames is None else min(self.n_frames, self.max_frames)

    def scene_truth(self) -> None:
        """None: a stored log keeps no per-frame scene to re-create the labelled scatterers from
        (even one that carries its scenario.yaml: its frame times are the stored ones)."""
        return None

    def cube_storage(self) -> CubeStorage:
        """The manifest says whether the frames carry cubes; when they do, a copy of this log
        that reads none on iteration is both the store (random access by position) and the
        loop's frames (``frame.cubes`` None)."""
        if self.cube_info is None or not self.with_cubes:
            return CubeStorage(self, None, self)
        view = copy.copy(self)
        view.with_cubes = False
        view.__dict__.pop("_cube_chunk", None)  # its own open chunk and buffers, not this log's
        view.__dict__.pop("_cube_buffers", None)
        return CubeStorage(self, view, view)

    def stored_layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """{mode: (shape, dtype)} of what :meth:`read_stored_cubes` returns ({} without cubes)."""
        if self.cube_info is None:
            return {}
        int16 = self.cube_info["format"] == "int16"
        return {
            m: (tuple(shape) + ((2,) if int16 else ()), np.dtype(np.int16 if int16 else np.complex64))
            for m, shape in self.cube_info["shapes"].items()
        }

    def read_cubes(self, position: int, reuse_buffers: bool = False) -> dict[str, np.ndarray] | None:
        """The ADC cubes of the frame at ``position`` (0-based place in the log), bit-identical
        to what iteration yields, or None when the log stores no cubes.

        Random access for a reader that takes frames out of order or in another process (the
        front-end's worker processes, ``frontend.workers``); the chunk last read stays open until
        another chunk is asked for or :meth:`close_cubes`. With ``reuse_buffers`` the cubes are
        read and decoded into arrays of this object that the next call overwrites (no fresh
        4 MB a frame: half the reading cost, most of it page faults), for a caller that is done
        with a frame's cubes before it asks for the next.

        Raises:
            IndexError: ``position`` outside the log.
            LogFormatError: the member is missing, damaged or of the wrong shape (names the frame).
        """
        stored = self.read_stored_cubes(position, reuse_buffers)
        if stored is None:
            return None
        cubes = {}
        for m, (arr, scale) in stored.items():
            if scale is None:
                cubes[m] = arr
            else:
                out = self._cube_buffer(f"decoded_{m}", arr.shape, np.float32) if reuse_buffers else None
                cubes[m] = decode_cube_int16(arr, scale, out=out)
        return cubes

    def read_stored_cubes(
        self, position: int, reuse_buffers: bool = False, into: dict[str, np.ndarray] | None = None
    ) -> dict[str, tuple[np.ndarray, float | None]] | None:
        """The frame's cubes as stored: {mode: (int16 I/Q (..., 2), scale)} for int16 logs (decode
        with ``decode_cube_int16``), {mode: (complex64 cube, None)} otherwise; None without cubes.
        The zip CRC is checked. Half the bytes of the decoded cubes, for a reader that hands them
        on (``frontend.workers`` puts them in memory shared with a worker). ``into``: {mode: C-order
        array of the stored shape and dtype} to read into (returned in place of a new array).
        Other args and errors as :meth:`read_cubes`."""
        if self.cube_info is None:
            return None
        if not 0 <= position < self.n_frames:
            raise IndexError(f"{self.path}: frame position {position} outside 0..{self.n_frames - 1}")
        import bisect

        c = self.chunks[bisect.bisect_right([ch["first_frame"] for ch in self.chunks], position) - 1]
        path = self.root / c["file"]
        fmt = self.cube_info["format"]
        modes = list(self.cube_info["modes"])
        cached = self.__dict__.get("_cube_chunk")
        if cached is None or cached[0] != path:
            self.close_cubes()
            zf = _open_chunk(path, position)
            self._cube_chunk = (path, zf, {})
            if fmt == "int16":
                for m in modes:
                    self._cube_chunk[2][m] = _checked_member(zf, path, f"scale_{m}.npy", position)
        _, zf, scales = self._cube_chunk
        j = position - int(c["first_frame"])
        stored = {}
        for m in modes:
            want = tuple(self.cube_info["shapes"][m]) + ((2,) if fmt == "int16" else ())
            want_dtype = np.int16 if fmt == "int16" else np.complex64
            name = f"{position:06d}/cube_{m}.npy"
            dest = None if into is None else into.get(m)
            arr = (
                self._cube_member_into(zf, path, name, position, want, want_dtype, m, dest)
                if reuse_buffers or dest is not None
                else None
            )
            if arr is None:  # not reused, or not of the expected layout: read the checked way
                arr = _checked_member(zf, path, name, position)
                if arr.shape != want or arr.dtype != want_dtype:
                    raise LogFormatError(
                        path,
                        f"{m} cube is {arr.dtype}{arr.shape}, expected {np.dtype(want_dtype)}{want}",
                        frame=position,
                    )
                if dest is not None:
                    dest[...] = arr
                    arr = dest
            if fmt != "int16":
                stored[m] = (arr, None)
                continue
            if scales[m].shape[:1] != (int(c["n_frames"]),):
                raise LogFormatError(
                    path,
                    f"scale_{m} holds {scales[m].shape[:1]} entries, the chunk has {c['n_frames']} frames",
                    frame=position,
                )
            stored[m] = (arr, float(scales[m][j]))
        return stored

    def _cube_buffer(self, key: str, shape: tuple, dtype) -> np.ndarray:
        bufs = self.__dict__.setdefault("_cube_buffers", {})
        buf = bufs.get(key)
        if buf is None or buf.shape != shape or buf.dtype != dtype:
            buf = bufs[key] = np.empty(shape, dtype=dtype)
        return buf

    def _cube_member_into(
        self,
        zf: zipfile.ZipFile,
        path: Path,
        name: str,
        frame: int,
        shape: tuple,
        dtype,
        key: str,
        buf: np.ndarray | None = None,
    ):
        """The member read into a reused buffer (or ``buf``), or None when it is not a C-order
        ``dtype`` array of ``shape`` (the caller then reads it the checked way, which reports the
        problem)."""
        try:
            info = zf.getinfo(name)
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                if version != (1, 0):
                    return None
                m_shape, fortran, m_dtype = np.lib.format.read_array_header_1_0(f)
                if fortran or tuple(m_shape) != shape or m_dtype != np.dtype(dtype) or not m_dtype.isnative:
                    return None
                if buf is None:
                    buf = self._cube_buffer(key, shape, m_dtype)
                if f.tell() + buf.nbytes != info.file_size:
                    return None
                n = f.readinto(memoryview(buf).cast("B"))
                if n != buf.nbytes or f.read(1):
                    raise ValueError(f"member holds {n} bytes of data, its header says {buf.nbytes}")
                return buf
        except KeyError:
            raise LogFormatError(path, f"member {name} missing", frame=frame) from None
        except _DAMAGE_ERRORS as exc:
            raise LogFormatError(path, f"damaged chunk: {name}: {type(exc).__name__}: {exc}", frame=frame) from None

    def close_cubes(self) -> None:
        """Close the chunk :meth:`read_cubes` keeps open (if any)."""
        cached = self.__dict__.pop("_cube_chunk", None)
        if cached is not None:
            cached[1].close()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_cube_chunk", None)  # an open zip does not pickle; a copy reopens on demand
        state.pop("_cube_buffers", None)
        return state

    def __repr__(self) -> str:
        return f"NativeLog({self.path!r}, {self.n_frames} frames)"

    def __iter__(self) -> Iterator[Frame]:
        odo = _SampleStream(self._odometry[0]) if self._odometry is not None else None
        imu = _SampleStream(self._imu[0]) if self._imu is not None else None
        t_prev = -math.inf
        limit = len(self)
        for c in self.chunks:
            if c["first_frame"] >= limit:
                return
            for frame in self._iter_chunk(c, t_prev, limit):
                if odo is not None:
                    a = odo.take(frame.t)
                    frame.odometry = OdometrySamples(t=a[:, 0].copy(), v_mps=a[:, 1].copy(), w_radps=a[:, 2].copy())
                if imu is not None:
                    a = imu.take(frame.t)
                    frame.imu = ImuSamples(t=a[:, 0].copy(), yaw_rate_radps=a[:, 1].copy())
                t_prev = frame.t
                yield frame

    def _iter_chunk(self, c: dict, t_prev: float, limit: int) -> Iterator[Frame]:
        path = self.root / c["file"]
        first, n = int(c["first_frame"]), int(c["n_frames"])
        cube_fmt = self.cube_info["format"] if self.cube_info and self.with_cubes else None
        modes = list(self.cube_info["modes"]) if self.cube_info else []
        shapes = {m: tuple(s) for m, s in self.cube_info["shapes"].items()} if self.cube_info else {}

        def read(zf: zipfile.ZipFile, name: str, frame: int) -> np.ndarray:
            return _checked_member(zf, path, name, frame)

        with _open_chunk(path, first) as zf:
            meta = {
                key: read(zf, f"{key}.npy", first)
                for key in ("index", "t", "pose_true", "has_pose_true", "has_points", "has_scatterers")
            }
            scales = {m: read(zf, f"scale_{m}.npy", first) for m in modes} if cube_fmt == "int16" else {}
            for key, arr in list(meta.items()) + list(scales.items()):
                if arr.shape[:1] != (n,):
                    raise LogFormatError(
                        path, f"{key} holds {arr.shape[:1]} entries, the chunk has {n} frames", frame=first
                    )
            t = meta["t"].astype(float)
            for j in range(n):
                k = first + j
                if k >= limit:
                    return
                tk = float(t[j])
                if not math.isfinite(tk) or tk <= t_prev:
                    what = "duplicate" if tk == t_prev else "non-monotonic"
                    raise LogFormatError(path, f"{what} frame time {tk!r} after {t_prev!r}", frame=k)
                t_prev = tk
                cubes = None
                if cube_fmt is not None:
                    cubes = {}
                    for m in modes:
                        arr = read(zf, f"{k:06d}/cube_{m}.npy", k)
                        want = shapes[m] + ((2,) if cube_fmt == "int16" else ())
                        want_dtype = np.int16 if cube_fmt == "int16" else np.complex64
                        if arr.shape != want or arr.dtype != want_dtype:
                            raise LogFormatError(
                                path,
                                f"{m} cube is {arr.dtype}{arr.shape}, expected {np.dtype(want_dtype)}{want}",
                                frame=k,
                            )
                        cubes[m] = decode_cube_int16(arr, float(scales[m][j])) if cube_fmt == "int16" else arr
                points = read(zf, f"{k:06d}/points.npy", k) if meta["has_points"][j] else None
                scat = read(zf, f"{k:06d}/scatterers.npy", k) if meta["has_scatterers"][j] else None
                pose = meta["pose_true"][j].astype(float) if meta["has_pose_true"][j] else None
                yield Frame(
                    index=int(meta["index"][j]),
                    t=tk,
                    cubes=cubes,
                    points=points,
                    imu=None,
                    scatterers=scat,
                    T_world_robot_true=pose,
                )


register_reader(
    Reader(
        "native",
        # a folder with frames/ but no manifest is claimed too, so that an interrupted write gets
        # the clear "manifest missing" error rather than "no reader recognises this path"
        claims=is_native_log,
        open=NativeLog,
        description="radarslam native log folder (manifest.json)",
    )
)
