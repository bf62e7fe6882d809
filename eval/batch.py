"""Batch evaluation over many logs: each log run and evaluated in its own task, locally in worker
processes (concurrent.futures) or on a Dask distributed cluster; then one summary table of the
distribution of every headline figure per method: median, 90th percentile and worst (mean and
std beside them: alone they hide the failures users meet), the failed runs, the kept loop
closures that are false against ground truth, the worst scenes by SLAM ATE and a PNG of the ATE
distribution (CDF) per method.

An item is a log (anything ``open_log`` reads: it is run through the pipeline into
``OUT/<name>/`` first) or an existing run folder (it holds ``slam.tum``: evaluated as is). A failed
item (one that could not run, or a run that stopped early: its frames done are in the error) is
reported with its error, counted and kept out of the summary; the others go on. So is a run
folder whose ``summary.json`` says the run stopped early.
"""

from __future__ import annotations

import logging
import math
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from radarslam.atomic import write_text
from radarslam.eval import io as eio
from radarslam.eval import loops as el
from radarslam.eval import report

logger = logging.getLogger(__name__)


@dataclass
class BatchResult:
    """Per-item outcomes and the per-method summary (``summarize``)."""

    ok: dict[str, dict[str, Any]] = field(default_factory=dict)  # item -> metrics
    failed: dict[str, str] = field(default_factory=dict)  # item -> one-line error
    summary: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    loops: dict[str, Any] = field(default_factory=dict)  # ``loop_totals``
    worst: list[tuple[str, float]] = field(default_factory=list)  # ``worst_scenes``


def is_run_folder(p: Path) -> bool:
    return p.is_dir() and (p / "slam.tum").is_file()


def _item_name(item: str, taken: set[str]) -> str:
    p = Path(item.replace(":", "_"))  # family:NAME:SEED -> family_NAME_SEED
    stem = p.name
    for suf in (".gz", ".log", ".yaml", ".yml", ".bag", ".mcap", ".db3"):
        if stem.endswith(suf):
            stem = stem[: -len(suf)]
    name, k = stem or "log", 1
    while name in taken:
        k += 1
        name = f"{stem}_{k}"
    taken.add(name)
    return name


def run_pipeline(
    log_path: str | Path,
    out_dir: str | Path,
    config_path: str | Path | None = None,
    max_frames: int | None = None,
    progress: bool = False,
    log_options: dict[str, Any] | None = None,
) -> Path:
    """Run the SLAM pipeline on one log into ``out_dir`` (the backend's runner, the same code as
    ``radarslam run``), without evaluating (the caller does). ``log_options`` go to ``open_log``
    (e.g. ``prefetch=False`` for a scenario simulated serially).

    Raises:
        ImportError: the back-end's runner is not available.
    """
    from radarslam.datasets import open_log
    from radarslam.errors import RadarSlamError

    open_log(log_path)  # fail fast with the reader's own error (names the file) before any work
    # a later layer; an ImportError says it is absent
    from radarslam.backend.config import load_config
    from radarslam.backend.runner import run_log

    cfg = load_config(config_path)
    # a batch runs its logs side by side, so no core is left for a run's own helper processes (the
    # kiss-icp peer's, the map outputs' and a laser log's front half's workers): they would only
    # add their start-up
    unset = {"kiss_icp_peer_worker", "output_worker", "front_worker"} - cfg.model_fields_set
    cfg = cfg.model_copy(update=dict.fromkeys(unset, False))
    _, summary = run_log(log_path, out_dir, cfg, progress=progress, max_frames=max_frames, log_options=log_options)
    if summary.get("write_errors"):
        raise RadarSlamError(f"{log_path}: outputs not written: {'; '.join(summary['write_errors'])}")
    if summary.get("error"):
        # a partial run is a failure: its metrics would bias the mean; its folder keeps what it did
        frames = summary.get("counts", {}).get("frames", 0)
        raise RadarSlamError(
            f"{log_path}: the run stopped early after {frames} frames (partial results in {out_dir}): "
            f"{summary['error']}"
        )
    return Path(out_dir)


def check_complete(run_dir: Path) -> None:
    """Raise when a run folder's ``summary.json`` says the run stopped early or lost outputs: its
    metrics would cover only part of the log and bias the distribution.

    Raises:
        RadarSlamError: naming the folder, the frames done and the run's error.
    """
    import json

    from radarslam.errors import LogFormatError, RadarSlamError

    f = run_dir / "summary.json"
    if not f.is_file():
        return
    try:
        summary = json.loads(f.read_text())
    except json.JSONDecodeError as exc:
        raise LogFormatError(f, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    if summary.get("error") or summary.get("write_errors"):
        frames = (summary.get("counts") or {}).get("frames", 0)
        problem = summary.get("error") or "; ".join(summary["write_errors"])
        raise RadarSlamError(f"{f}: the run stopped early after {frames} frames: {problem}")


def evaluate_item(
    item: str, out_dir: str, config_path: str | None = None, max_frames: int | None = None
) -> dict[str, Any]:
    """One batch task (runs in a worker): run (if a log; its first ``max_frames`` frames) and
    evaluate. Never raises: errors come back as ``{"item", "error"}`` so that one bad log does
    not stop the batch."""
    from radarslam.errors import RadarSlamError
    from radarslam.eval.run import evaluate_run

    try:
        p = Path(item)
        if is_run_folder(p):
            check_complete(p)
            run_dir = p
        else:
            run_dir = run_pipeline(p, out_dir, config_path, max_frames=max_frames)
        return {"item": item, "run": str(run_dir), "metrics": evaluate_run(run_dir)}
    except (RadarSlamError, OSError, ValueError, ImportError) as exc:
        return {"item": item, "error": f"{type(exc).__name__}: {exc}"}
    except Exception as exc:  # noqa: BLE001 - a worker must report any failure of its log, not die
        tb = traceback.format_exc(limit=3).strip().splitlines()[-1]
        return {"item": item, "error": f"{type(exc).__name__}: {exc} ({tb})"}


#: the percentile the summary reports beside the median and the worst (numpy's linear rule)
TAIL_PERCENTILE = 90.0
#: how many of the worst scenes (highest SLAM ATE) the summary names
N_WORST_SCENES = 3


def _method_order(metrics_by_item: dict[str, dict[str, Any]]) -> list[str]:
    methods: list[str] = []
    for met in metrics_by_item.values():
        for m in report.methods_in(met):
            if m not in methods:
                methods.append(m)
    return [m for m in report.METHOD_ORDER if m in methods] + [m for m in methods if m not in report.METHOD_ORDER]


def column_values(metrics_by_item: dict[str, dict[str, Any]], method: str, key: str) -> dict[str, float]:
    """item -> the finite value of one headline column of one method (items without it left out)."""
    out: dict[str, float] = {}
    for item, met in metrics_by_item.items():
        v = report.summary_row(met, method)[key]
        if v is not None and math.isfinite(v):
            out[item] = float(v)
    return out


def distribution(values: Sequence[float]) -> dict[str, float]:
    """median, ``TAIL_PERCENTILE`` percentile (``p90``), worst (the largest: every headline figure
    is an error), mean, sample std (ddof=1; 0 for one log), best and n of the values."""
    v = np.asarray(values, float)
    return {
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, TAIL_PERCENTILE)),
        "worst": float(v.max()),
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "best": float(v.min()),
        "n": int(v.size),
    }


def summarize(metrics_by_item: dict[str, dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per method, per headline column (``report.COLUMNS``): its ``distribution`` over the logs."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for method in _method_order(metrics_by_item):
        out[method] = {
            key: distribution(list(vals.values()))
            for key in report.COLUMNS
            if (vals := column_values(metrics_by_item, method, key))
        }
    return out


def per_log_rows(metrics_by_item: dict[str, dict[str, Any]]) -> dict[str, dict[str, dict[str, float | None]]]:
    """item -> method -> its headline figures (``report.summary_row``), for per-scene comparisons."""
    return {
        item: {m: report.summary_row(met, m) for m in report.methods_in(met)} for item, met in metrics_by_item.items()
    }


def worst_scenes(
    metrics_by_item: dict[str, dict[str, Any]], method: str = "slam", n: int = N_WORST_SCENES
) -> list[tuple[str, float]]:
    """The ``n`` items with the highest ATE of ``method``, worst first, with that ATE (m)."""
    vals = column_values(metrics_by_item, method, "ate_rmse_m")
    return sorted(vals.items(), key=lambda kv: -kv[1])[:n]


def loop_totals(metrics_by_item: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Kept loop closures and the false ones among them (``metrics.json`` ``loop_closures``), summed
    over the logs; ``false_pairs`` per item; ``runs`` how many logs had closures judged."""
    tot: dict[str, Any] = {"kept": 0, "false": 0, "unjudged": 0, "runs": 0, "false_pairs": {}}
    for item, met in metrics_by_item.items():
        lc = met.get("loop_closures")
        if not lc:
            continue
        tot["runs"] += 1
        for k in ("kept", "false", "unjudged"):
            tot[k] += int(lc.get(k, 0))
        if lc.get("false_pairs"):
            tot["false_pairs"][item] = lc["false_pairs"]
    return tot


#: the statistics a summary cell shows, in order
HEADLINE_STATS = ("median", "p90", "worst")


def _cell(c: dict[str, float] | None, fmt: str, sep: str = " / ") -> str:
    """``median / p90 / worst`` of one column (``sep`` between them)."""
    return "-" if c is None else sep.join(fmt.format(c[k]) for k in HEADLINE_STATS)


def _caption(result: BatchResult) -> str:
    lc = result.loops
    parts = [
        f"failed runs: {len(result.failed)}",
        f"loop closures kept: {lc.get('kept', 0)}, false (> {el.FALSE_TRANSLATION_M:g} m or "
        f"> {el.FALSE_ROTATION_DEG:g} deg from the truth): {lc.get('false', 0)}",
    ]
    if result.worst:
        parts.append("worst SLAM ATE: " + ", ".join(f"{Path(k).name} {v:.3f} m" for k, v in result.worst))
    if result.failed:
        parts.append("failed: " + "; ".join(f"{Path(k).name}: {v}" for k, v in result.failed.items()))
    return "\n".join(parts)


def summary_table(result: BatchResult, title: str = "radarslam batch: median / p90 / worst over logs"):
    """A rich Table of ``result.summary`` (one row per method, median / p90 / worst per column),
    the failed runs, false closures and worst scenes in the caption."""
    from rich.markup import escape
    from rich.table import Table

    n_ok, n_all = len(result.ok), len(result.ok) + len(result.failed)
    table = Table(title=f"{title} ({n_ok} of {n_all} logs)", show_lines=True)
    table.add_column("method", no_wrap=True)
    table.add_column("")
    for header, unit, _ in report.COLUMNS.values():
        table.add_column(escape(f"{header}\n[{unit}]"), justify="right")
    for method, cols in result.summary.items():
        cells = [_cell(cols.get(key), fmt, "\n") for key, (_, _, fmt) in report.COLUMNS.items()]
        table.add_row(report.SHORT_LABELS.get(method, method), "\n".join(HEADLINE_STATS), *cells)
    table.caption = _caption(result)
    return table


def summary_markdown(result: BatchResult) -> str:
    """The summary as markdown: median / p90 / worst per column, then mean ± std (n), then the caption."""
    heads = ["method"] + [f"{h} [{u}]" for h, u, _ in report.COLUMNS.values()]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    spread = list(lines)
    for method, cols in result.summary.items():
        label = [report.SHORT_LABELS.get(method, method)]
        cells = [_cell(cols.get(k), f) for k, (_, _, f) in report.COLUMNS.items()]
        lines.append("| " + " | ".join(label + cells) + " |")
        cells = [
            "-" if (c := cols.get(k)) is None else f"{f.format(c['mean'])} ± {f.format(c['std'])} (n={c['n']})"
            for k, (_, _, f) in report.COLUMNS.items()
        ]
        spread.append("| " + " | ".join(label + cells) + " |")
    return "\n".join(
        ["Median / 90th percentile / worst:", ""]
        + lines
        + ["", "Mean ± std:", ""]
        + spread
        + [""]
        + [f"- {line}" for line in _caption(result).splitlines()]
    )


def run_batch(
    items: Sequence[str | Path],
    out_dir: str | Path,
    *,
    workers: int = 2,
    scheduler: str | None = None,
    config_path: str | Path | None = None,
    progress: bool = True,
    max_frames: int | None = None,
) -> BatchResult:
    """Run and evaluate every item; write ``batch_summary.json``, ``batch_summary.md`` and
    ``ate_cdf.png`` into ``out_dir``.

    Args:
        items: logs or run folders.
        workers: local worker processes (ignored with ``scheduler``).
        scheduler: a dask.distributed scheduler address (``tcp://host:8786``) or a ``Client``;
            each item becomes one task on that cluster.
        max_frames: run only the first N frames of each log (run folders are taken as they are).
    """
    from radarslam.progress import progress as progress_bar

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    taken: set[str] = set()
    cfg = str(config_path) if config_path else None
    jobs = [(str(it), str(out / _item_name(str(it), taken)), cfg, max_frames) for it in items]
    result = BatchResult()
    bar = progress_bar(total=len(jobs), desc="batch", unit="log", enabled=progress)

    def _collect(res: dict[str, Any]) -> None:
        if "error" in res:
            result.failed[res["item"]] = res["error"]
            logger.error("%s: failed, skipped: %s", res["item"], res["error"])
        else:
            result.ok[res["item"]] = res["metrics"]
        bar.update(1)

    try:
        if scheduler is not None:
            _run_dask(jobs, scheduler, _collect)
        else:
            _run_local(jobs, workers, _collect)
    finally:
        bar.close()
    # results arrive in completion order; the summary must not depend on it
    result.ok = {job[0]: result.ok[job[0]] for job in jobs if job[0] in result.ok}
    result.summary = summarize(result.ok)
    result.loops = loop_totals(result.ok)
    result.worst = worst_scenes(result.ok)
    write_batch_outputs(result, out)
    return result


def write_batch_outputs(result: BatchResult, out: Path) -> None:
    """``batch_summary.json`` (summary, failed runs, per-log rows, loop closures, worst scenes),
    ``batch_summary.md`` and ``ate_cdf.png`` (skipped when no log has an ATE)."""
    from radarslam.eval.figures import ate_cdf_figure

    eio.write_json_atomic(
        out / "batch_summary.json",
        {
            "summary": result.summary,
            "failed": result.failed,
            "n_failed": len(result.failed),
            "logs": list(result.ok),
            "per_log": per_log_rows(result.ok),
            "loop_closures": result.loops,
            "worst_slam_ate": [{"log": k, "ate_rmse_m": v} for k, v in result.worst],
        },
    )
    write_text(out / "batch_summary.md", "# radarslam batch summary\n\n" + summary_markdown(result) + "\n")
    ate = {m: list(column_values(result.ok, m, "ate_rmse_m").values()) for m in result.summary}
    n_all = len(result.ok) + len(result.failed)
    ate_cdf_figure(ate, out / "ate_cdf.png", f"ATE distribution over {len(result.ok)} of {n_all} logs")


def _run_local(jobs, workers: int, collect) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from radarslam.workers import die_with_parent

    # spawn: gtsam / open3d / BLAS threads do not survive fork reliably; workers die with this
    # process even when it is SIGKILLed
    ex = ProcessPoolExecutor(
        max_workers=max(1, workers), mp_context=mp.get_context("spawn"), initializer=die_with_parent
    )
    try:
        futs = {ex.submit(evaluate_item, *job): job[0] for job in jobs}
        for fut in as_completed(futs):
            try:
                collect(fut.result())
            except BrokenProcessPool as exc:  # a worker died (crash in native code) on this log
                collect({"item": futs[fut], "error": f"worker process died: {exc}"})
    except BaseException:  # SIGTERM, Ctrl-C: stop the workers now instead of finishing every log
        ex.shutdown(wait=False, cancel_futures=True)
        for child in mp.active_children():
            child.terminate()
        raise
    ex.shutdown(wait=True)


def _run_dask(jobs, scheduler, collect) -> None:
    from dask.distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        futs = [
            client.submit(evaluate_item, *job, key=f"radarslam-eval-{i}-{Path(job[0]).name}", pure=False)
            for i, job in enumerate(jobs)
        ]
        item_of = {f.key: job[0] for f, job in zip(futs, jobs)}
        for fut in as_completed(futs):
            try:
                collect(fut.result())
            except Exception as exc:  # noqa: BLE001 - a lost worker / task error is that log's failure
                collect({"item": item_of[fut.key], "error": f"dask task failed: {type(exc).__name__}: {exc}"})
    finally:
        if own:
            client.close()
