"""``radarslam run SOURCE -o OUT``: the whole chain on a log (or a scenario file) into a folder."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from radarslam.cli._common import app, one_line_errors, resolve_source, setup_logging


def _parse_set(items: list[str]) -> dict:
    """``section.key=value`` (value parsed as YAML) into nested dicts."""
    from radarslam.errors import RadarSlamError
    from radarslam.yamlio import YAMLError, load_yaml

    out: dict = {}
    for item in items:
        if "=" not in item:
            raise RadarSlamError(f"--set {item!r}: expected section.key=value")
        key, value = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        try:
            node[parts[-1]] = load_yaml(value)
        except YAMLError as exc:
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise RadarSlamError(f"{item!r}: the value is not valid YAML ({problem})") from None
    return out


@app.command()
@one_line_errors
def run(
    source: Path = typer.Argument(
        ..., help="native log, scenario .yaml or built-in name (smoke, corridor, loop), ROS bag, CARMEN log"
    ),
    output: Path = typer.Option(..., "-o", "--output", help="output folder"),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with partial overrides of the pipeline config"),
    set_: List[str] = typer.Option([], "--set", help="override one key, e.g. --set frontend.source=oracle"),
    log_option: List[str] = typer.Option(
        [],
        "--log-option",
        help=(
            "reader option key=value (YAML value), e.g. --log-option "
            "'corrupt={scale_error: 0.02, heading_drift_deg_per_m: 0.1, seed: 0}'"
        ),
    ),
    frames: Optional[int] = typer.Option(None, "--frames", help="only the first N frames"),
    no_eval: bool = typer.Option(False, "--no-eval", help="skip the evaluation table"),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Run the SLAM pipeline; write trajectories, map, graph, config and summary into OUTPUT."""
    setup_logging(verbose)
    from radarslam.backend.front_half import start_front_worker

    # started first: it imports the front half while this process imports the back-end (on a
    # log whose front half does not run ahead it is stopped once the log is open)
    front = start_front_worker()
    from radarslam.backend.config import load_config
    from radarslam.backend.runner import run_log

    cfg = load_config(config, _parse_set(set_))
    source = resolve_source(source)

    def report(summary: dict) -> None:
        """The counts and the evaluation table; run while the occupancy grid is made (the
        evaluation reads the trajectories and summary.json only)."""
        c = summary["counts"]
        typer.echo(
            f"{c.get('frames', 0)} frames, {c.get('keyframes', 0)} keyframes, "
            f"{c.get('registrations_accepted', 0)}/{c.get('registrations', 0)} registrations accepted, "
            f"{c.get('loop_closures', 0)} loop closures ({summary['frontend_source']} scans), "
            f"{summary['wall_seconds']:.1f} s"
        )
        if not no_eval and (output / "ground_truth.tum").is_file() and (output / "slam.tum").is_file():
            from radarslam.eval import evaluate_run, print_comparison_table

            met = evaluate_run(output)
            print_comparison_table(met, title=f"radarslam run: {source}")

    opts = _parse_set(log_option)
    _, summary = run_log(
        source, output, cfg, log_options=opts, max_frames=frames, while_map_writes=report, front_worker=front
    )
    typer.echo(f"wrote {output}")
    if summary.get("error"):
        typer.echo(f"radarslam: error: run stopped early: {summary['error']} (partial results written)", err=True)
        raise typer.Exit(code=1)
    if summary.get("write_errors"):
        for problem in summary["write_errors"]:
            typer.echo(f"radarslam: error: {problem}", err=True)
        raise typer.Exit(code=1)
