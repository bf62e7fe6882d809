"""``radarslam demo [-o OUT]``: the built-in corridor through the whole chain, then the comparison.

Simulate (lazily) -> ``radarslam run``'s pipeline -> evaluation -> comparison table -> report.md.
Nothing is faked: a stage that is not available stops the demo with a message saying so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from radarslam.cli._common import app, one_line_errors, setup_logging


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


@app.command()
@one_line_errors
def demo(
    output: Path = typer.Option(
        Path("out/demo"), "-o", "--output", help="run folder (trajectories, map, metrics.json, report.md)"
    ),
    scenario: str = typer.Option("corridor", "--scenario", help="built-in scenario name or a scenario .yaml"),
    frames: Optional[int] = typer.Option(None, "--frames", help="only the first N frames (a quicker look)"),
    movers: int = typer.Option(10, "--movers", help="score the front-end's mover removal on N frames (0: skip)"),
    prefetch: bool = typer.Option(
        True,
        "--prefetch/--no-prefetch",
        help="simulate frames ahead in a worker process (scenario logs; same frames bit for bit)",
    ),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Run the built-in corridor end to end and print the method comparison
    (wheel odometry, EKF, radar-only kiss-icp, full SLAM)."""
    setup_logging(verbose)
    import logging
    import time

    t0 = time.perf_counter()

    from radarslam.datasets import open_log
    from radarslam.datasets.scenario import builtin_scenario
    from radarslam.eval import evaluate_run, print_comparison_table, write_report
    from radarslam.eval.batch import run_pipeline

    log = logging.getLogger("radarslam.demo")
    src = Path(scenario) if scenario.endswith((".yaml", ".yml")) else builtin_scenario(scenario)
    lg = open_log(src)
    log.info("scenario %s: %d frames%s", src.name, len(lg), f" (demo uses the first {frames})" if frames else "")
    try:
        run_pipeline(
            src, output, max_frames=frames, progress=True, log_options=None if prefetch else {"prefetch": False}
        )
    except ImportError as exc:
        typer.echo(
            f"radarslam demo: the SLAM pipeline is not available ({exc}); stopped after opening the log, "
            f"nothing evaluated",
            err=True,
        )
        raise typer.Exit(code=1) from None
    met = evaluate_run(output, mover_frames=movers)
    report = write_report([output], output, title=f"radarslam demo: {src.stem}")
    typer.echo(f"wrote {report} (figures in {output / 'figures'})")
    mv = met.get("movers")
    if mv:
        typer.echo(
            f"front-end mover removal over {mv['frames']} frames: precision {_f(mv['precision'])}, recall "
            f"{_f(mv['recall'])}"
        )
    # the demo ends with the comparison table
    print_comparison_table(met, title=f"radarslam demo: {src.stem}")
    typer.echo(f"demo finished in {time.perf_counter() - t0:.0f} s wall")
