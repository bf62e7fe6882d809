"""Run the benchmarks: ``python bench/run.py [--quick] [--only TOPIC ...]``.

Discovers ``bench/bench_<topic>.py`` modules; each exposes ``run(quick: bool = False) -> list[dict]``
returning rows ``{"bench", "figure", "value", "unit"}``. Figures are ratios measured in the same
run (a cost against a reference cost on the same machine, a rate against real time), so they
mean something on another machine. Prints one table and writes ``out/bench.json`` atomically.
Exit code 1 when a benchmark fails (its error becomes a row, the others still run).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib.util
import json
import logging
import os
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def discover(folder: Path = HERE) -> dict[str, Path]:
    """{topic: path} of every bench_<topic>.py in ``folder``, sorted by topic."""
    return {p.stem[len("bench_") :]: p for p in sorted(folder.glob("bench_*.py"))}


def load(topic: str, path: Path):
    spec = importlib.util.spec_from_file_location(f"radarslam_bench_{topic}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent))  # lets a bench import a sibling helper module
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(path.parent))
    if not callable(getattr(mod, "run", None)):
        raise TypeError(f"{path.name} has no run(quick=False) function")
    return mod


def check_rows(topic: str, rows: object) -> list[dict]:
    if not isinstance(rows, list):
        raise TypeError(f"bench_{topic}.run() returned {type(rows).__name__}, expected a list of rows")
    out = []
    for i, r in enumerate(rows):
        missing = {"bench", "figure", "value", "unit"} - set(r)
        if missing:
            raise TypeError(f"bench_{topic}.run() row {i} lacks {sorted(missing)}")
        v = r["value"]
        out.append(
            {
                "bench": str(r["bench"]),
                "figure": str(r["figure"]),
                "unit": str(r["unit"]),
                "value": v if isinstance(v, str) else float(v),
            }
        )
    return out


def fmt(v: float | str) -> str:
    if isinstance(v, str):
        return v
    if v != v:  # NaN
        return "nan"
    if v == int(v) and abs(v) < 1e9:
        return f"{int(v)}"
    return f"{v:.4g}"


def write_json_atomic(path: Path, payload: dict) -> None:
    from radarslam.atomic import write_text

    write_text(path, json.dumps(payload, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs (fewer frames), same figures")
    ap.add_argument(
        "--only", action="append", metavar="TOPIC", help="run only this topic (repeatable, or comma-separated)"
    )
    ap.add_argument("--list", action="store_true", help="list the topics and exit")
    ap.add_argument(
        "-o", "--out", type=Path, default=REPO / "out" / "bench.json", help="JSON results (default: out/bench.json)"
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from rich.console import Console
    from rich.table import Table

    from radarslam.environment import package_versions, versions_line

    # piped output (CI logs, files) gets a wide table instead of rich's 80-column default
    console = Console() if sys.stdout.isatty() else Console(width=150)
    found = discover()
    if args.list:
        for topic, path in found.items():
            console.print(f"{topic:12s} {path.relative_to(REPO)}")
        return 0
    wanted = [t for item in (args.only or []) for t in item.split(",") if t]
    unknown = [t for t in wanted if t not in found]
    if unknown:
        console.print(f"[red]unknown bench topic(s) {unknown}; known: {sorted(found)}[/red]")
        return 2
    topics = wanted or list(found)

    rows: list[dict] = []
    failed = False
    for topic in topics:
        console.print(f"[bold]bench {topic}[/bold]{' (quick)' if args.quick else ''} ...")
        t0 = time.perf_counter()
        try:
            mod = load(topic, found[topic])
            rows.extend(check_rows(topic, mod.run(quick=args.quick)))
        except Exception as exc:  # a failing bench is reported, the others still run
            failed = True
            console.print(traceback.format_exc(), markup=False, highlight=False)
            rows.append({"bench": topic, "figure": "FAILED", "value": f"{type(exc).__name__}: {exc}", "unit": ""})
        console.print(f"  done in {time.perf_counter() - t0:.1f} s")

    table = Table(title=f"radarslam benchmarks{' (quick)' if args.quick else ''}")
    table.add_column("bench")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for r in rows:
        table.add_row(r["bench"], r["figure"], fmt(r["value"]), r["unit"])
    console.print(table)
    console.print(f"environment: {versions_line()}")
    write_json_atomic(
        args.out,
        {
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "quick": args.quick,
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
            "versions": package_versions(),
            "rows": rows,
        },
    )
    console.print(f"wrote {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    from radarslam.workers import exit_on_sigterm

    exit_on_sigterm()  # a stopped bench stops the radarslam processes it started
    sys.exit(main())
