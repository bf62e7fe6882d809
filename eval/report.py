"""Comparison tables (rich, in the terminal) and report.md with the figures.

``summary_row`` turns one run's metrics into the headline figures of one method; the terminal
table, report.md and the batch summary all use it, so they cannot disagree.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, Iterable, Mapping

from radarslam.atomic import write_text
from radarslam.eval import io as eio

logger = logging.getLogger(__name__)

#: headline columns: key -> (header, unit, format)
COLUMNS: dict[str, tuple[str, str, str]] = {
    "ate_rmse_m": ("ATE", "m", "{:.3f}"),
    "rpe_1m_m": ("RPE 1 m", "m", "{:.4f}"),
    "rpe_5m_m": ("RPE 5 m", "m", "{:.3f}"),
    "heading_rmse_deg": ("heading", "deg", "{:.2f}"),
    "final_error_pct": ("final err", "%", "{:.2f}"),
    "drift_pct": ("drift", "%", "{:.2f}"),
    "wall_slope_deg": ("wall slope", "deg", "{:.2f}"),
    "wall_slope_2m_deg": ("slope 2 m fits", "deg", "{:.2f}"),
    "median_wall_dist_m": ("pt-wall med", "m", "{:.3f}"),
    "ghost_rate_pct": ("ghost", "%", "{:.1f}"),
}
METHOD_ORDER = ("odometry", "ekf", "kiss_icp", "slam")
#: short method names for the terminal table
SHORT_LABELS = {"odometry": "wheel odometry", "ekf": "EKF", "kiss_icp": "kiss-icp (radar)", "slam": "full SLAM"}


def method_label(method: str, metrics: Mapping | None = None) -> str:
    """The table's name of a method; the kiss-icp peer by the sensor of the run (``sensor``)."""
    if method == "kiss_icp" and metrics is not None:
        return f"kiss-icp ({metrics.get('sensor') or 'radar'})"
    return SHORT_LABELS.get(method, method)


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping) or d.get(k) is None:
            return None
        d = d[k]
    return d


def summary_row(metrics: Mapping[str, Any], method: str) -> dict[str, float | None]:
    """Headline figures of ``method`` in one run's metrics (None where not available).

    ATE is SE(2)-aligned RMSE; RPE 1 m / 5 m the RMSE of the translation error over 1 m / 5 m of
    reference path; heading the RMSE of the heading error after the same SE(2) alignment; final
    error is % of distance travelled; map columns belong to the method whose map was evaluated
    (the SLAM map).
    """
    m = _get(metrics, "methods", method) or {}
    row: dict[str, float | None] = {
        "ate_rmse_m": _get(m, "ate_se2", "rmse"),
        "rpe_1m_m": _get(m, "rpe_trans_1m", "rmse"),
        "rpe_5m_m": _get(m, "rpe_trans_5m", "rmse"),
        "heading_rmse_deg": _get(m, "ate_rot_se2_deg", "rmse"),
        "final_error_pct": _get(m, "final", "final_error_pct"),
        "drift_pct": _get(m, "drift", "translation_pct"),
        "wall_slope_deg": None,
        "wall_slope_2m_deg": None,
        "median_wall_dist_m": None,
        "ghost_rate_pct": None,
    }
    maps = metrics.get("maps") or ({metrics["map"].get("method", "slam"): metrics["map"]} if metrics.get("map") else {})
    mp = maps.get(method)
    if mp:
        row["wall_slope_deg"] = mp.get("slope_error_deg_weighted_abs", mp.get("slope_error_deg_mean_abs"))
        row["wall_slope_2m_deg"] = mp.get("slope_error_deg_extent_weighted_abs")
        row["median_wall_dist_m"] = _get(mp, "distance", "median_m")
        g = _get(mp, "distance", "ghost_rate")
        row["ghost_rate_pct"] = None if g is None else 100.0 * g
    return row


def methods_in(metrics: Mapping[str, Any]) -> list[str]:
    present = (
        set((metrics.get("methods") or {}).keys())
        | set((metrics.get("maps") or {}).keys())
        | set((metrics.get("trajectories") or {}).keys())
    )
    if metrics.get("map"):
        present.add(metrics["map"].get("method", "slam"))
    return [m for m in METHOD_ORDER if m in present] + sorted(present - set(METHOD_ORDER))


def _fmt(v: float | None, fmt: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return fmt.format(v)


def _as_metrics(item: Any) -> dict[str, Any]:
    if isinstance(item, Mapping):
        return dict(item)
    p = Path(item)
    f = p / "metrics.json" if p.is_dir() else p
    if f.is_file():
        return json.loads(f.read_text())
    from radarslam.eval.run import evaluate_run

    return evaluate_run(p, write=False)


def comparison_table(items: Any, title: str | None = None):
    """A rich ``Table``: one row per (run, method), the ``COLUMNS`` figures.

    Args:
        items: one run's metrics dict, a run folder, or an iterable of those.
    """
    from rich.markup import escape
    from rich.table import Table

    if isinstance(items, (Mapping, str, Path)):
        items = [items]
    runs = [_as_metrics(i) for i in items]
    table = Table(title=title or "radarslam: method comparison", show_lines=False)
    multi = len(runs) > 1
    if multi:
        table.add_column("run", no_wrap=True)
    table.add_column("method", no_wrap=True)
    for header, unit, _ in COLUMNS.values():
        table.add_column(escape(f"{header}\n[{unit}]"), justify="right")
    for met in runs:
        for method in methods_in(met):
            row = summary_row(met, method)
            cells = [_fmt(row[k], f) for k, (_, _, f) in COLUMNS.items()]
            lead = [Path(str(met.get("run", "?"))).name] if multi else []
            table.add_row(*lead, method_label(method, met), *cells)
    notes = sorted({n for met in runs for n in met.get("notes", [])})
    if notes:
        table.caption = "; ".join(notes)
    return table


def print_comparison_table(items: Any, console=None, title: str | None = None):
    """Print the comparison table to the terminal (rich) and return it.

    ``items``: ``{"methods": ...}`` metrics as returned by ``evaluate_run``, run folders, or a list.
    """
    from rich.console import Console

    table = comparison_table(items, title)
    if console is None:
        console = Console()
        if not console.is_terminal:  # piped / captured output: do not squeeze to 80 columns
            console = Console(width=max(console.width, 130))
    console.print(table)
    return table


def markdown_table(items: Any) -> str:
    """The comparison table as GitHub markdown."""
    if isinstance(items, (Mapping, str, Path)):
        items = [items]
    runs = [_as_metrics(i) for i in items]
    multi = len(runs) > 1
    heads = (["run"] if multi else []) + ["method"] + [f"{h} [{u}]" for h, u, _ in COLUMNS.values()]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for met in runs:
        for method in methods_in(met):
            row = summary_row(met, method)
            cells = [_fmt(row[k], f) for k, (_, _, f) in COLUMNS.items()]
            lead = [Path(str(met.get("run", "?"))).name] if multi else []
            lines.append("| " + " | ".join(lead + [eio.METHOD_LABELS.get(method, method)] + cells) + " |")
    return "\n".join(lines)


def _objects_and_far_walls(met: dict) -> list[str]:
    """Report lines: the far walls' offsets and the objects against the floor plan."""
    parts: list[str] = []
    far = (met.get("map") or {}).get("far_walls")
    if far:
        parts += ["", "Far walls (map points 20 m+ from the start), median offset along the wall's left normal: "]
        parts[-1] += ", ".join(f"wall {w['wall']} {w['offset_m']:+.3f} m ({w['n_points']} points)" for w in far) + "."
    ob = met.get("objects")
    if ob:
        parts += [
            "",
            f"Objects (DBSCAN clusters of the points on no wall, objects.json): {ob['found']} of "
            f"{ob['found'] + ob['missed']} floor-plan objects found, {ob['unmatched_clusters']} clusters match none.",
            "",
            "| object | centre | found | centroid error [m] |",
            "|---|---|---|---|",
        ]
        for o in ob["objects"]:
            err = _fmt(o["centroid_error_m"], "{:.3f}")
            parts.append(f"| {o['kind']} | {o['center']} | {'yes' if o['found'] else 'no'} | {err} |")
    return parts


def write_report(
    run_dirs: Iterable[str | Path] | str | Path,
    out_dir: str | Path | None = None,
    title: str = "radarslam evaluation report",
    figures: bool = True,
) -> Path:
    """Write ``report.md`` (+ PNG figures) comparing one or more run folders.

    Args:
        run_dirs: run folders (each evaluated, or its metrics.json read).
        out_dir: where report.md and the figures go (default: the first run folder).

    Returns:
        the path of report.md.
    """
    from radarslam.eval import figures as fig

    if isinstance(run_dirs, (str, Path)):
        run_dirs = [run_dirs]
    run_dirs = [Path(r) for r in run_dirs]
    out = Path(out_dir) if out_dir else run_dirs[0]
    out.mkdir(parents=True, exist_ok=True)
    runs = [_as_metrics(r) for r in run_dirs]
    parts = [f"# {title}", ""]
    for r, met in zip(run_dirs, runs):
        src = met.get("source")
        parts.append(f"- run `{r}`" + (f", source log `{src}`" if src else ""))
    parts += ["", "## Comparison", "", markdown_table(runs), ""]
    parts.append(
        "ATE: SE(2)-aligned RMSE (evo Umeyama). RPE 1 m / 5 m: RMSE of the translation error over "
        "1 m / 5 m of reference path (all pairs). Heading: RMSE of the heading error after the SE(2) "
        "alignment. Final error: origin-aligned final position error as % of the "
        "distance travelled. Drift: KITTI-style translation error over segments of 10-50 % of the "
        "path. Wall slope: length-weighted mean absolute slope error of the "
        "RANSAC line fitted to each wall's map points; slope 2 m fits: the same weighted by the span of "
        "the fit's points, over the fits that span at least 2 m (shorter ones follow the smear of "
        "objects against the wall and of corners). Point-to-wall: median distance of the map points "
        "to the nearest wall or object; ghost: share of points > 0.3 m from any. Map columns of methods "
        "other than SLAM: the SLAM map's keyframe scans re-projected with that method's poses."
    )
    notes = sorted({n for met in runs for n in met.get("notes", [])})
    if notes:
        parts += ["", "Notes: " + "; ".join(notes) + "."]
    for met in runs:
        mp = met.get("map")
        if mp and mp.get("walls"):
            parts += [
                "",
                f"## Walls ({Path(str(met.get('run'))).name})",
                "",
                "| wall | from | to | points | slope err [deg] | offset [m] |",
                "|---|---|---|---|---|---|",
            ]
            for w in mp["walls"]:
                se = (
                    f"{w['slope_error_deg']:+.2f}"
                    if w.get("fitted")
                    else "not fitted" + (f" ({w['reason']})" if w.get("reason") else "")
                )
                off = f"{w['offset_m']:+.3f}" if w.get("fitted") else "-"
                parts.append(f"| {w['wall']} | {w['from']} | {w['to']} | {w['n_candidates']} | {se} | {off} |")
        parts += _objects_and_far_walls(met)
        mv = met.get("movers")
        if mv:
            parts += [
                "",
                f"Mover removal over {mv.get('frames')} frames: precision "
                f"{_fmt(mv.get('precision'), '{:.3f}')}, recall {_fmt(mv.get('recall'), '{:.3f}')} "
                f"(tp {mv['tp']}, fp {mv['fp']}, fn {mv['fn']}).",
            ]
    if figures:
        parts += ["", "## Figures", ""]
        for caption, path, note in fig.make_all(run_dirs, runs, out):
            if path is None:
                parts += [f"*{caption}: not drawn ({note}).*", ""]
            else:
                parts += [f"### {caption}", "", f"![{caption}]({Path(path).relative_to(out)})", ""]
    report = out / "report.md"
    write_text(report, "\n".join(parts) + "\n")
    logger.info("wrote %s", report)
    return report
