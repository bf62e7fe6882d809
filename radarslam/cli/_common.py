"""Shared pieces of the CLI: the typer app, logging set-up and one-line error reporting."""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Callable, TypeVar

import typer

app = typer.Typer(
    name="radarslam",
    help="Offline batch 2D SLAM for a dual-mode 62 GHz FMCW MIMO radar with wheel odometry.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

F = TypeVar("F", bound=Callable[..., object])


def setup_logging(verbose: bool = False) -> None:
    from rich.console import Console
    from rich.logging import RichHandler

    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        datefmt="[%X]",
        handlers=[RichHandler(console=Console(stderr=True), show_path=False, rich_tracebacks=False)],
        force=True,
    )


def one_line_errors(func: F) -> F:
    """Turn the project's own errors (and missing files) into one line on stderr, exit code 1."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        from radarslam.errors import RadarSlamError

        try:
            return func(*args, **kwargs)
        except RadarSlamError as exc:
            typer.echo(f"radarslam: error: {exc}", err=True)
            raise typer.Exit(code=1) from None
        except OSError as exc:  # an unwritable folder, a missing file: the file and the reason
            where = f"{exc.filename}: " if exc.filename else ""
            typer.echo(f"radarslam: error: {where}{(exc.strerror or str(exc)).lower()}", err=True)
            raise typer.Exit(code=1) from None

    return wrapper  # type: ignore[return-value]


def resolve_source(source: Path) -> Path:
    """A path, or the name of a built-in scenario (``corridor``, ``loop``, ``smoke``...)."""
    if source.exists() or source.suffix in (".yaml", ".yml") or len(source.parts) > 1:
        return source
    from radarslam.datasets.scenario import builtin_scenario

    return builtin_scenario(str(source))
