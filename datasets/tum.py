"""TUM trajectory files: ``t x y z qx qy qz qw``, one pose a line, as evo reads them.

A planar pose (x, y, yaw) is written with z = 0 and the quaternion of a rotation about +z,
``(qx, qy, qz, qw) = (0, 0, sin(yaw/2), cos(yaw/2))``. Floats are written with ``%.17g`` so t,
x and y round-trip exactly; yaw goes through the quaternion and comes back to within a few ulp
(a native log therefore also keeps an exact ``ground_truth.csv``). A header comment names the
frame, e.g. ``# T_world_robot, world frame``; evo skips ``#`` lines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from radarslam.atomic import write_text
from radarslam.errors import LogFormatError
from radarslam.types import Trajectory2D

__all__ = ["QUATERNION_NORM_TOLERANCE", "write_tum", "read_tum", "read_tum_rows", "yaw_from_quaternion"]

#: a quaternion whose norm is further than this from 1 is not a rotation (written with 6 digits
#: a unit quaternion is within 1e-5 of 1)
QUATERNION_NORM_TOLERANCE = 1e-3


def yaw_from_quaternion(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Yaw (rad, in (-pi, pi]) of unit quaternions: the heading of the rotated x axis (ZYX)."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def write_tum(path: str | Path, trajectory: Trajectory2D, frame_comment: str = "T_world_robot, world frame") -> Path:
    """Write a planar trajectory as a TUM file, atomically.

    Args:
        path: output file (``.tum`` or ``.txt``).
        trajectory: t (N,) s, x, y (N,) m, yaw (N,) rad.
        frame_comment: the header comment naming the frame(s), without the leading ``#``.
    """
    t = np.asarray(trajectory.t, dtype=float)
    x = np.asarray(trajectory.x, dtype=float)
    y = np.asarray(trajectory.y, dtype=float)
    yaw = np.asarray(trajectory.yaw, dtype=float)
    if not (t.shape == x.shape == y.shape == yaw.shape) or t.ndim != 1:
        raise ValueError("write_tum: t, x, y, yaw must be 1-D arrays of the same length")
    half = 0.5 * yaw
    zeros = np.zeros_like(t)
    cols = np.column_stack([t, x, y, zeros, zeros, zeros, np.sin(half), np.cos(half)])
    lines = [f"# {line}" for line in frame_comment.splitlines() or [""]]
    lines.append("# t x y z qx qy qz qw")
    lines.extend(" ".join("%.17g" % v for v in row) for row in cols)
    return write_text(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> Trajectory2D:
    """Read a TUM file into a planar trajectory (yaw from the quaternion; z, roll, pitch dropped).

    Raises:
        LogFormatError: as :func:`read_tum_rows`.
    """
    a = read_tum_rows(path)
    q = a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1)[:, None] if a.size else a[:, 4:8]
    yaw = yaw_from_quaternion(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return Trajectory2D(t=a[:, 0].copy(), x=a[:, 1].copy(), y=a[:, 2].copy(), yaw=yaw)


def read_tum_rows(path: str | Path) -> np.ndarray:
    """The (N, 8) rows ``t x y z qx qy qz qw`` of a TUM file, under the one rule every reader of
    radarslam applies: ``#`` comments and blank lines skipped, 8 finite numbers a line (spaces or
    commas), unit quaternions (within ``QUATERNION_NORM_TOLERANCE``), strictly increasing times.

    Raises:
        LogFormatError: the file is missing, a line does not hold 8 numbers, a value is not
            finite, a quaternion is not unit or the timestamps do not increase strictly; names
            the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LogFormatError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LogFormatError(path, f"cannot read: {exc}") from None
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise LogFormatError(path, f"expected 8 numbers 't x y z qx qy qz qw', got {len(parts)}", line=n)
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise LogFormatError(path, f"not a number in {s!r}", line=n) from None
        if not np.all(np.isfinite(vals)):
            raise LogFormatError(path, "non-finite value", line=n)
        if rows and vals[0] <= rows[-1][0]:
            what = "duplicate" if vals[0] == rows[-1][0] else "decreasing"
            raise LogFormatError(path, f"{what} timestamp {parts[0]} (timestamps must increase)", line=n)
        rows.append(vals)
        line_numbers.append(n)
    a = np.asarray(rows, dtype=float).reshape(-1, 8)
    norm = np.linalg.norm(a[:, 4:8], axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE)
    if bad.size:
        raise LogFormatError(path, f"quaternion norm {norm[bad[0]]:.6g} is not 1", line=line_numbers[bad[0]])
    return a
