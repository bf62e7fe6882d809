"""``radarslam optimize GRAPH.g2o``: optimise a 2D g2o pose graph with the project's graph code."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from radarslam.cli._common import app, one_line_errors, setup_logging


@app.command()
@one_line_errors
def optimize(
    graph_file: Path = typer.Argument(..., help="2D pose graph (VERTEX_SE2 / EDGE_SE2)"),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="optimised poses as TUM (t = vertex id)"),
    init: str = typer.Option(
        "auto", help="auto | odometry | vertices | lago | chordal (auto: best of odometry, LAGO and chordal)"
    ),
    g2o_out: Optional[Path] = typer.Option(None, "--g2o-out", help="also write the optimised graph as g2o"),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Optimise a g2o pose graph with gtsam Levenberg-Marquardt; print initial and final error."""
    setup_logging(verbose)
    import numpy as np

    from radarslam.backend.g2o import read_g2o, write_g2o
    from radarslam.backend.graph import optimize_g2o, values_to_xyyaw
    from radarslam.datasets.tum import write_tum
    from radarslam.types import Trajectory2D

    g = read_g2o(graph_file)
    res = optimize_g2o(g, init=init)
    for name, r in res.tried.items():
        typer.echo(
            f"{name:>9} start: initial error {r['initial_error']:.6f}  final error {r['final_error']:.6f}  "
            f"({r['iterations']} iterations)"
        )
    typer.echo(
        f"{graph_file.name}: {len(g.vertex_ids)} poses, {len(g.edges)} edges, init {res.init}: "
        f"initial error {res.initial_error:.6f}, final error {res.final_error:.6f}"
    )
    ids = g.vertex_ids
    poses = values_to_xyyaw(res.values, ids)
    if output is not None:
        traj = Trajectory2D(np.asarray(ids, float), poses[:, 0], poses[:, 1], poses[:, 2])
        write_tum(output, traj, frame_comment=f"optimised poses of {graph_file.name}, t = vertex id")
        typer.echo(f"wrote {output}")
    if g2o_out is not None:
        write_g2o(g2o_out, {i: poses[k] for k, i in enumerate(ids)}, g.edges)
        typer.echo(f"wrote {g2o_out}")
