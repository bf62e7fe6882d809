"""``radarslam simulate SCENARIO -o LOG``: simulate a scenario into a native log folder."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any, Optional

import typer

from radarslam.cli._common import app, one_line_errors, resolve_source, setup_logging


class CubeFormat(str, enum.Enum):
    int16 = "int16"
    complex64 = "complex64"


def parse_vary(spec: str, scalar_keys: dict[str, type]) -> tuple[str, list[Any]]:
    """``seed=0..9`` (inclusive integer range) or ``key=v1,v2,...`` (YAML scalars) -> (key, values).

    Raises:
        typer.BadParameter: bad syntax, or a key that is not a top-level scalar of a scenario.
    """
    from radarslam.yamlio import YAMLError, load_yaml

    key, sep, rhs = spec.partition("=")
    key, rhs = key.strip(), rhs.strip()
    if not sep or not key or not rhs:
        raise typer.BadParameter(f"{spec!r}: expected KEY=A..B or KEY=V1,V2,...", param_hint="--vary")
    if key not in scalar_keys:
        raise typer.BadParameter(
            f"{key!r} is not a top-level scalar scenario key (one of: {', '.join(sorted(scalar_keys))})",
            param_hint="--vary",
        )
    if ".." in rhs:
        lo, _, hi = rhs.partition("..")
        try:
            a, b = int(lo), int(hi)
        except ValueError:
            raise typer.BadParameter(f"{spec!r}: a range A..B needs integers", param_hint="--vary") from None
        if b < a:
            raise typer.BadParameter(f"{spec!r}: empty range", param_hint="--vary")
        values: list[Any] = list(range(a, b + 1))
    else:
        try:
            values = [load_yaml(v.strip()) for v in rhs.split(",") if v.strip()]
        except YAMLError:
            raise typer.BadParameter(f"{spec!r}: values must be YAML scalars", param_hint="--vary") from None
    if not values:
        raise typer.BadParameter(f"{spec!r}: no values", param_hint="--vary")
    return key, values


def _scalar_keys() -> dict[str, type]:
    from radarslam.datasets.scenario import Scenario

    scalar = {}
    for name, field in Scenario.model_fields.items():
        ann = str(field.annotation)
        if any(t in ann for t in ("int", "float", "bool", "str")) and "list" not in ann and "dict" not in ann:
            scalar[field.alias or name] = field.annotation
    return scalar


@app.command()
@one_line_errors
def simulate(
    scenario: Path = typer.Argument(
        ..., help="scenario YAML file, or a built-in scenario name (corridor, loop, smoke)"
    ),
    out: Path = typer.Option(..., "-o", "--out", help="native log folder to write (with --vary: a folder of logs)"),
    frames: Optional[int] = typer.Option(None, "--frames", min=1, help="write only the first N frames"),
    no_cubes: bool = typer.Option(
        False, "--no-cubes", help="do not store ADC cubes (and skip their synthesis unless --points)"
    ),
    points: bool = typer.Option(False, "--points", help="store point scans made by the front-end"),
    cube_format: CubeFormat = typer.Option(
        CubeFormat.int16, "--cube-format", help="int16 I/Q with a scale, or lossless complex64"
    ),
    vary: Optional[str] = typer.Option(
        None, "--vary", help="one log per value, in OUT/<key>_<value>/: seed=0..9 or key=v1,v2"
    ),
    chunk_frames: int = typer.Option(50, "--chunk-frames", min=1, help="frames per chunk file"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    verbose: bool = typer.Option(False, "-v", "--verbose"),
) -> None:
    """Simulate a scenario (truth motion, wheel odometry, gyro, raw FMCW ADC cubes) into a native log."""
    setup_logging(verbose)
    from radarslam.datasets.native import write_native_log
    from radarslam.datasets.scenario import Scenario, load_scenario
    from radarslam.datasets.simulator import Simulator
    from radarslam.yamlio import load_yaml

    path = resolve_source(scenario)
    base = load_scenario(path)  # validates, with errors naming the file and key
    make_points = None
    if points:
        try:
            from radarslam.frontend import DualModeFrontend
        except ImportError:
            from radarslam.errors import RadarSlamError

            raise RadarSlamError(
                "--points needs the front-end (radarslam.frontend.DualModeFrontend), which is not installed"
            ) from None
        fe = None

        def make_points(frame):
            nonlocal fe
            if fe is None:
                fe = DualModeFrontend(sim.radar_config)
            return fe.process(frame.cubes).points

    runs: list[tuple[Scenario, Path]] = [(base, out)]
    if vary is not None:
        key, values = parse_vary(vary, _scalar_keys())
        raw = load_yaml(path.read_text(encoding="utf-8"))
        runs = []
        for v in values:
            data = dict(raw)
            data[key] = v
            label = str(v).lower() if isinstance(v, bool) else str(v)
            runs.append((Scenario.from_dict(data, source=f"{path} [{key}={label}]"), out / f"{key}_{label}"))
    for sc, dest in runs:
        sim = Simulator(sc, with_cubes=(not no_cubes) or points)
        write_native_log(
            sim,
            dest,
            cubes=not no_cubes,
            points=points,
            cube_format=cube_format.value,
            chunk_frames=chunk_frames,
            progress=progress,
            max_frames=frames,
            make_points=make_points,
        )
        n = min(len(sim), frames) if frames else len(sim)
        size_mb = sum(p.stat().st_size for p in dest.rglob("*") if p.is_file()) / 2**20
        typer.echo(f"wrote {dest}: {n} frames of {sc.name!r} ({size_mb:.1f} MiB)")
