"""g2o 2D pose graphs (``VERTEX_SE2`` / ``EDGE_SE2``): a strict parser and an atomic writer.

The parser is pure Python + numpy and never raises anything but
:class:`radarslam.errors.LogFormatError` (naming the file and the line) on malformed input, so a
damaged graph is one clear line on the command line. Conversion to gtsam lives in
:mod:`radarslam.backend.graph`.

Format (one record per line, ``#`` starts a comment)::

    VERTEX_SE2 id x y theta
    EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33   # upper triangle of the information
    FIX id                                             # optional: pose held fixed

``dx, dy, dtheta`` is the pose of j in the frame of i (m, m, rad); the information matrix is
in that same tangent order (x, y, theta).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from radarslam.atomic import write_text
from radarslam.errors import LogFormatError

#: gtsam keys are unsigned 64-bit; Symbol('x', i) keeps 56 bits for the index
MAX_VERTEX_ID = (1 << 56) - 1


@dataclass
class G2oEdge:
    """A relative-pose measurement: pose of ``j`` in the frame of ``i``."""

    i: int
    j: int
    measured: np.ndarray  # (3,) dx_m, dy_m, dtheta_rad
    information: np.ndarray  # (3, 3) symmetric positive definite, (x, y, theta) order
    line: int = 0


@dataclass
class G2oGraph:
    """A parsed 2D pose graph.

    Attributes:
        vertices: id -> (3,) x_m, y_m, theta_rad initial guess (empty when the file has none).
        edges: measurements in file order.
        fixed: ids of ``FIX`` lines.
        path: source file, for error messages.
    """

    vertices: dict[int, np.ndarray] = field(default_factory=dict)
    edges: list[G2oEdge] = field(default_factory=list)
    fixed: list[int] = field(default_factory=list)
    path: str = "<memory>"

    @property
    def vertex_ids(self) -> list[int]:
        ids = set(self.vertices)
        for e in self.edges:
            ids.add(e.i)
            ids.add(e.j)
        return sorted(ids)


def _floats(tokens: list[str], path: str, line: int, what: str) -> list[float]:
    out = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise LogFormatError(path, f"{what}: {tok[:40]!r} is not a number", line=line) from None
        if not math.isfinite(v):
            raise LogFormatError(path, f"{what}: non-finite value {tok[:40]!r}", line=line)
        out.append(v)
    return out


def _is_spd(info: np.ndarray) -> bool:
    """Positive definite with a finite, usable inverse (huge entries overflow Cholesky)."""
    with np.errstate(all="ignore"):
        try:
            L = np.linalg.cholesky(info)
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return False
        return bool(np.all(np.isfinite(L)) and np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0))


def _vertex_id(tok: str, path: str, line: int) -> int:
    try:
        v = int(tok)
    except ValueError:
        raise LogFormatError(path, f"vertex id {tok[:40]!r} is not an integer", line=line) from None
    if v < 0 or v > MAX_VERTEX_ID:
        raise LogFormatError(path, f"vertex id {v} outside [0, 2^56)", line=line)
    return v


def parse_g2o(text: str, path: str | os.PathLike = "<memory>") -> G2oGraph:
    """Parse the text of a 2D g2o file.

    Raises:
        LogFormatError: unknown record, wrong field count, non-numeric or non-finite value,
            duplicate vertex, self-loop edge, information matrix not symmetric positive
            definite, or a file with no edges and no vertices. Names file and line.
    """
    path = str(path)
    g = G2oGraph(path=path)
    vertex_lines: dict[int, int] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        tok = body.split()
        tag = tok[0]
        if tag == "VERTEX_SE2":
            if len(tok) != 5:
                raise LogFormatError(path, f"VERTEX_SE2 needs 4 fields (id x y theta), got {len(tok) - 1}", line=lineno)
            vid = _vertex_id(tok[1], path, lineno)
            if vid in g.vertices:
                raise LogFormatError(
                    path, f"vertex {vid} defined twice (first on line {vertex_lines[vid]})", line=lineno
                )
            g.vertices[vid] = np.array(_floats(tok[2:5], path, lineno, "VERTEX_SE2"))
            vertex_lines[vid] = lineno
        elif tag == "EDGE_SE2":
            if len(tok) != 12:
                raise LogFormatError(
                    path,
                    f"EDGE_SE2 needs 11 fields (i j dx dy dtheta + 6 information), got {len(tok) - 1}",
                    line=lineno,
                )
            i = _vertex_id(tok[1], path, lineno)
            j = _vertex_id(tok[2], path, lineno)
            if i == j:
                raise LogFormatError(path, f"edge from vertex {i} to itself", line=lineno)
            vals = _floats(tok[3:12], path, lineno, "EDGE_SE2")
            a, b, c, d, e, f = vals[3:]
            info = np.array([[a, b, c], [b, d, e], [c, e, f]])
            if not _is_spd(info):
                raise LogFormatError(path, "information matrix is not symmetric positive definite", line=lineno)
            g.edges.append(G2oEdge(i, j, np.array(vals[:3]), info, lineno))
        elif tag == "FIX":
            if len(tok) < 2:
                raise LogFormatError(path, "FIX needs at least one vertex id", line=lineno)
            g.fixed.extend(_vertex_id(t, path, lineno) for t in tok[1:])
        elif tag.startswith(("VERTEX_", "EDGE_")):
            raise LogFormatError(path, f"record {tag[:40]!r} is not supported (2D SE2 graphs only)", line=lineno)
        else:
            raise LogFormatError(path, f"unknown record {tag[:40]!r}", line=lineno)
    if not g.edges and not g.vertices:
        raise LogFormatError(path, "no VERTEX_SE2 or EDGE_SE2 records")
    if g.vertices:
        for e in g.edges:
            for v in (e.i, e.j):
                if v not in g.vertices:
                    raise LogFormatError(path, f"edge refers to vertex {v}, which has no VERTEX_SE2 line", line=e.line)
    return g


def read_g2o(path: str | os.PathLike) -> G2oGraph:
    """Read and parse a g2o file (see :func:`parse_g2o`)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise LogFormatError(p, "no such file") from None
    except IsADirectoryError:
        raise LogFormatError(p, "is a directory, not a g2o file") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise LogFormatError(p, "not a text file (invalid UTF-8)", line=line) from None
    return parse_g2o(text, p)


def format_g2o(vertices: dict[int, np.ndarray], edges: list[G2oEdge]) -> str:
    """g2o text with full float precision (``repr``-exact)."""
    lines = []
    for vid in sorted(vertices):
        x, y, th = (float(v) for v in vertices[vid])
        lines.append(f"VERTEX_SE2 {vid} {x!r} {y!r} {th!r}")
    for e in edges:
        m = [float(v) for v in e.measured]
        I = e.information
        up = [I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2]]
        lines.append(f"EDGE_SE2 {e.i} {e.j} " + " ".join(repr(float(v)) for v in m + up))
    return "\n".join(lines) + "\n"


def write_g2o(path: str | os.PathLike, vertices: dict[int, np.ndarray], edges: list[G2oEdge]) -> None:
    """Write a 2D g2o file atomically."""
    write_text(path, format_g2o(vertices, edges))
