"""``radarslam eval OUT`` and ``radarslam compare OUT_A OUT_B ...``: judge runs, compare methods."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from radarslam.cli._common import app, one_line_errors, setup_logging


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _echo_map_extras(met: dict) -> None:
    """The far walls' offsets and the objects found, one line each."""
    far = (met.get("map") or {}).get("far_walls")
    if far:
        typer.echo(
            "far-wall offsets (20 m+ from the start): "
            + ", ".join(f"wall {w['wall']} {w['offset_m']:+.3f} m" for w in far)
        )
    ob = met.get("objects")
    if ob:
        typer.echo(
            f"objects: {ob['found']} found, {ob['missed']} missed of {ob['found'] + ob['missed']}, "
            f"{ob['unmatched_clusters']} clusters matched none, "
            f"centroid error median {_f(ob['centroid_error_m_median'])} m"
        )


@app.command("eval")
@one_line_errors
def eval_(
    run_dir: Path = typer.Argument(..., help="output folder of `radarslam run`"),
    max_diff: float = typer.Option(0.01, "--max-diff", help="timestamp association tolerance [s]"),
    movers: int = typer.Option(
        0, "--movers", help="score the front-end's mover removal on N frames of a simulated source log (0: skip)"
    ),
    report: bool = typer.Option(
        True, "--report/--no-report", help="also write report.md and its figures into the run folder"
    ),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Evaluate a run folder: trajectory errors against ground truth, map against the floor plan.

    Writes metrics.json (and report.md with PNG figures), prints the comparison table.
    """
    setup_logging(verbose)
    from radarslam.eval import evaluate_run, print_comparison_table, write_report

    met = evaluate_run(run_dir, max_diff_s=max_diff, mover_frames=movers)
    print_comparison_table(met, title=f"radarslam eval: {run_dir}")
    if met.get("movers"):
        mv = met["movers"]
        typer.echo(
            f"mover removal over {mv['frames']} frames: precision {_f(mv['precision'])}, recall {_f(mv['recall'])}"
        )
    gr = met.get("ghost_removal")
    if gr:
        typer.echo(
            f"ghost removal: floor-plan ghost share {_f(gr['floorplan_ghost_share_before'])} -> "
            f"{_f(gr['floorplan_ghost_share_after'])}, static points kept {_f(gr['static_kept_share'])} "
            f"(on the floor plan {_f(gr.get('static_on_plan_kept_share'))}), "
            f"ghost points removed {_f(gr['labels']['ghost']['recall'])}, precision {_f(gr['precision'])}, "
            f"recall {_f(gr['recall'])}"
        )
    _echo_map_extras(met)
    typer.echo(f"wrote {Path(run_dir) / 'metrics.json'}")
    if report:
        typer.echo(f"wrote {write_report([run_dir], run_dir)}")


@app.command()
@one_line_errors
def compare(
    run_dirs: List[Path] = typer.Argument(..., help="two or more `radarslam run` output folders"),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="folder for report.md and its figures"),
    max_diff: float = typer.Option(0.01, "--max-diff", help="timestamp association tolerance [s]"),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Compare runs: one table of every method of every run; report.md with figures with -o."""
    setup_logging(verbose)
    from radarslam.eval import evaluate_run, print_comparison_table, write_report

    mets = [evaluate_run(d, max_diff_s=max_diff) for d in run_dirs]
    print_comparison_table(mets, title="radarslam compare")
    if output is not None:
        typer.echo(f"wrote {write_report(run_dirs, output, title='radarslam comparison report')}")
