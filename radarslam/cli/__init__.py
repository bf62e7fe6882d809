"""The ``radarslam`` command line: a thin typer layer over the library.

Each command lives in its own module here and imports the heavy libraries inside the command
body, so that ``radarslam --help`` stays fast. Errors of the project's own kind become one line.
"""

from __future__ import annotations

import importlib

from radarslam.cli._common import app
from radarslam.workers import exit_on_sigterm

_COMMAND_MODULES = ("simulate", "run", "evaluate", "batch", "optimize", "demo", "family")

for _name in _COMMAND_MODULES:
    try:
        importlib.import_module(f"radarslam.cli.{_name}")
    except ModuleNotFoundError as _exc:  # a command module not written yet
        if _exc.name != f"radarslam.cli.{_name}":
            raise


def main() -> None:
    exit_on_sigterm()
    app()


__all__ = ["app", "main"]


@app.command()
def version() -> None:
    """Print the radarslam version."""
    import typer

    from radarslam import __version__

    typer.echo(__version__)
