"""g2o parser: cross-checked against gtsam.readG2o on the real graphs, strict errors, fuzzed."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from radarslam.backend.g2o import G2oEdge, parse_g2o, read_g2o, write_g2o
from radarslam.errors import LogFormatError

GRAPHS = ["intel", "manhattan"]


@pytest.mark.parametrize("name", GRAPHS)
def test_parser_matches_gtsam_readg2o(real, name):
    """Every edge's measurement and information equals what gtsam's own reader produces."""
    path = real(f"posegraphs/{name}.g2o")
    g = read_g2o(path)
    peer, peer_values = gtsam.readG2o(str(path), False)
    assert len(g.edges) == peer.size()
    for k, e in enumerate(g.edges):
        f = peer.at(k)
        assert tuple(f.keys()) == (e.i, e.j)
        m = f.measured()
        np.testing.assert_allclose(e.measured, [m.x(), m.y(), m.theta()], rtol=0, atol=1e-12)
        np.testing.assert_allclose(e.information, f.noiseModel().information(), rtol=1e-9, atol=1e-9)
    if g.vertices:
        for vid, v in g.vertices.items():
            p = peer_values.atPose2(vid)
            np.testing.assert_allclose(v, [p.x(), p.y(), p.theta()], atol=1e-12)


def test_write_then_read_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    verts = {i: rng.normal(size=3) for i in range(5)}
    edges = []
    for i in range(4):
        A = rng.normal(size=(3, 3))
        edges.append(G2oEdge(i, i + 1, rng.normal(size=3), A @ A.T + 3 * np.eye(3)))
    out = tmp_path / "g.g2o"
    write_g2o(out, verts, edges)
    back = read_g2o(out)
    for i in verts:
        np.testing.assert_array_equal(back.vertices[i], verts[i])  # repr-exact floats
    for a, b in zip(edges, back.edges):
        np.testing.assert_array_equal(a.measured, b.measured)
        np.testing.assert_allclose(a.information, b.information, rtol=1e-15)
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temp file


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0\n", 2, "11 fields"),
        ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n", 1, "positive definite"),
        ("EDGE_SE2 0 1 1 0 nan 1 0 0 1 0 1\n", 1, "non-finite"),
        ("EDGE_SE2 0 0 1 0 0 1 0 0 1 0 1\n", 1, "itself"),
        ("# c\nVERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n", 2, "not supported"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n", 2, "defined twice"),
        ("VERTEX_SE2 -3 0 0 0\n", 1, "outside"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 7 1 0 0 1 0 0 1 0 1\n", 2, "no VERTEX_SE2"),
        ("HELLO 1 2\n", 1, "unknown record"),
        ("VERTEX_SE2 0 x 0 0\n", 1, "not a number"),
    ],
)
def test_bad_input_names_file_and_line(text, line, words):
    with pytest.raises(LogFormatError) as exc:
        parse_g2o(text, "bad.g2o")
    assert exc.value.line == line
    assert str(exc.value).startswith(f"bad.g2o, line {line}: ")
    assert words in str(exc.value)


def test_empty_and_missing_files(tmp_path):
    (tmp_path / "e.g2o").write_text("# only a comment\n\n")
    with pytest.raises(LogFormatError, match="no VERTEX_SE2 or EDGE_SE2"):
        read_g2o(tmp_path / "e.g2o")
    with pytest.raises(LogFormatError, match="no such file"):
        read_g2o(tmp_path / "missing.g2o")
    (tmp_path / "b.g2o").write_bytes(b"VERTEX_SE2 0 0 0 0\n\xff\xfe\n")
    with pytest.raises(LogFormatError) as exc:
        read_g2o(tmp_path / "b.g2o")
    assert exc.value.line == 2


_tokens = st.one_of(
    st.sampled_from(["VERTEX_SE2", "EDGE_SE2", "FIX", "VERTEX_XY", "#", "nan", "inf", "-0", "1e308", "1e-320"]),
    st.integers(-5, 2**64).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=6),
)
_line = st.lists(_tokens, max_size=13).map(" ".join)
_valid_edge = st.tuples(
    st.integers(0, 5), st.integers(0, 5), st.lists(st.floats(-1e3, 1e3), min_size=9, max_size=9)
).map(lambda t: f"EDGE_SE2 {t[0]} {t[1]} " + " ".join(repr(v) for v in t[2]))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(_line, _valid_edge), max_size=8).map("\n".join))
def test_fuzz_parser_gives_result_or_logformaterror(text):
    try:
        g = parse_g2o(text, "fuzz.g2o")
    except LogFormatError as exc:
        assert str(exc).startswith("fuzz.g2o")
        return
    # whatever parses is usable: finite values and SPD information
    for e in g.edges:
        assert np.all(np.isfinite(e.measured))
        np.linalg.cholesky(e.information)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_bytes_from_file(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("fz") / "x.g2o"
    p.write_bytes(data)
    try:
        read_g2o(p)
    except LogFormatError:
        pass
