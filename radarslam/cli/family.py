"""``radarslam family list`` / ``radarslam family show NAME SEED``: the generated scene families."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from radarslam.cli._common import app, one_line_errors

family_app = typer.Typer(
    help="Generated scene families, used as family:NAME:SEED wherever a scenario is accepted.",
    no_args_is_help=True,
)
app.add_typer(family_app, name="family")


@family_app.command("list")
@one_line_errors
def list_families() -> None:
    """Name and describe every family (seeds below 1000 are for tuning, from 1000 up for reporting)."""
    from radarslam.datasets.families import FAMILIES, TRAIN_SEED_LIMIT

    width = max(len(name) for name in FAMILIES)
    for fam in FAMILIES.values():
        typer.echo(f"{fam.name:<{width}}  {fam.description}")
    typer.echo(f"use family:NAME:SEED; seeds < {TRAIN_SEED_LIMIT} tune, seeds >= {TRAIN_SEED_LIMIT} report")


@family_app.command("show")
@one_line_errors
def show(
    name: str = typer.Argument(..., help="family name (radarslam family list)"),
    seed: str = typer.Argument(..., help="non-negative integer seed"),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="write the scenario YAML here instead"),
) -> None:
    """Print (or write) the scenario YAML of family:NAME:SEED."""
    from radarslam.atomic import write_text
    from radarslam.datasets.families import SOURCE_PREFIX, family_scenario
    from radarslam.datasets.scenario import scenario_to_yaml

    text = scenario_to_yaml(family_scenario(f"{SOURCE_PREFIX}{name}:{seed}"))
    if out is None:
        typer.echo(text, nl=False)
    else:
        write_text(out, text)
        typer.echo(f"wrote {out}")
