"""``radarslam batch LOGS... -o OUT``: run and evaluate many logs; per method the median, 90th
percentile and worst of every figure, the failed runs, false loop closures and worst scenes."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from radarslam.cli._common import app, one_line_errors, setup_logging


@app.command()
@one_line_errors
def batch(
    logs: List[Path] = typer.Argument(..., help="logs (any format `radarslam run` reads) or existing run folders"),
    output: Path = typer.Option(..., "-o", "--output", help="folder: one run folder per log + batch_summary.json/.md"),
    workers: int = typer.Option(2, "-j", "--workers", help="local worker processes"),
    scheduler: Optional[str] = typer.Option(
        None, "--scheduler", help="dask.distributed scheduler address (tcp://host:8786); each log one task"
    ),
    config: Optional[Path] = typer.Option(None, "--config", help="pipeline config YAML (partial overrides)"),
    frames: Optional[int] = typer.Option(None, "--frames", help="only the first N frames of each log"),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Run and evaluate every log in its own worker (or Dask task); a failed log is reported and
    skipped; then per method the median / 90th percentile / worst of every figure (mean ± std in
    batch_summary.md), the kept loop closures that are false against ground truth, the worst
    scenes and ate_cdf.png. Exit 1 when any log failed."""
    setup_logging(verbose)
    from rich.console import Console

    from radarslam.eval.batch import run_batch, summary_table

    res = run_batch(
        [str(p) for p in logs], output, workers=workers, scheduler=scheduler, config_path=config, max_frames=frames
    )
    Console(width=160).print(summary_table(res))
    for item, err in res.failed.items():
        typer.echo(f"failed: {item}: {err}", err=True)
    typer.echo(f"wrote {output / 'batch_summary.json'}, batch_summary.md and ate_cdf.png")
    if res.failed:  # any failed log fails the batch (its summary still covers the others)
        raise typer.Exit(code=1)
