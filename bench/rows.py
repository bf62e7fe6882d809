"""The row format every bench returns (docs/CONTRIBUTING.md, "Benchmarks"), built in one place."""

from __future__ import annotations


def make_rows(bench: str, items: list[tuple[str, object, str]]) -> list[dict]:
    """``[(figure, value, unit), ...]`` of one bench -> its rows ``{"bench", "figure", "value", "unit"}``."""
    return [{"bench": bench, "figure": figure, "value": value, "unit": unit} for figure, value, unit in items]


def row(bench: str, figure: str, value: object, unit: str) -> dict:
    """One row ``{"bench", "figure", "value", "unit"}``."""
    return {"bench": bench, "figure": figure, "value": value, "unit": unit}
