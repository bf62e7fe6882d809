"""Batch evaluation over many logs: each log run and evaluated in its own task, locally in worker
processes (concurrent.futures) or on a Dask distributed cluster; then one summary table with the
mean and spread of every headline figure per method.

An item is a log (anything ``open_log`` reads: it is run through the pipeline into
``OUT/<name>/`` first) or an existing run folder (it holds ``slam.tum``: evaluated as is). A failed
item (one that could not run, or a run that stopped early: its frames done are in the error) is
reported with its error and kept out of the summary; the others go on.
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
from radarslam.eval import report

logger = logging.getLogger(__name__)


@dataclass
class BatchResult:
    """Per-item outcomes and the per-method summary (``summarize``)."""

    ok: dict[str, dict[str, Any]] = field(default_factory=dict)  # item -> metrics
    failed: dict[str, str] = field(default_factory=dict)  # item -> one-line error
    summary: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)


def is_run_folder(p: Path) -> bool:
    return p.is_dir() and (p / "slam.tum").is_file()


def _item_name(item: str, taken: set[str]) -> str:
    p = Path(item)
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

    _, summary = run_log(
        log_path, out_dir, load_config(config_path), progress=progress, max_frames=max_frames, log_options=log_options
    )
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


def evaluate_item(item: str, out_dir: str, config_path: str | None = None) -> dict[str, Any]:
    """One batch task (runs in a worker): run (if a log) and evaluate. Never raises: errors
    come back as ``{"item", "error"}`` so that one bad log does not stop the batch."""
    from radarslam.errors import RadarSlamError
    from radarslam.eval.run import evaluate_run

    try:
        p = Path(item)
        run_dir = p if is_run_folder(p) else run_pipeline(p, out_dir, config_path)
        return {"item": item, "run": str(run_dir), "metrics": evaluate_run(run_dir)}
    except (RadarSlamError, OSError, ValueError, ImportError) as exc:
        return {"item": item, "error": f"{type(exc).__name__}: {exc}"}
    except Exception as exc:  # noqa: BLE001 - a worker must report any failure of its log, not die
        tb = traceback.format_exc(limit=3).strip().splitlines()[-1]
        return {"item": item, "error": f"{type(exc).__name__}: {exc} ({tb})"}


def summarize(metrics_by_item: dict[str, dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per method, per headline column: mean, sample std (ddof=1; 0 for one log), min, max, n."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    methods: list[str] = []
    for met in metrics_by_item.values():
        for m in report.methods_in(met):
            if m not in methods:
                methods.append(m)
    order = [m for m in report.METHOD_ORDER if m in methods] + [m for m in methods if m not in report.METHOD_ORDER]
    for method in order:
        cols: dict[str, dict[str, float]] = {}
        for key in report.COLUMNS:
            vals = np.array(
                [
                    v
                    for met in metrics_by_item.values()
                    if (v := report.summary_row(met, method)[key]) is not None and math.isfinite(v)
                ],
                float,
            )
            if vals.size:
                cols[key] = {
                    "mean": float(vals.mean()),
                    "std": float(vals.std(ddof=1)) if vals.size > 1 else 0.0,
                    "min": float(vals.min()),
                    "max": float(vals.max()),
                    "n": int(vals.size),
                }
        out[method] = cols
    return out


def summary_table(result: BatchResult, title: str = "radarslam batch: mean ± std over logs"):
    """A rich Table of ``result.summary`` (one row per method)."""
    from rich.markup import escape
    from rich.table import Table

    n_ok, n_all = len(result.ok), len(result.ok) + len(result.failed)
    table = Table(title=f"{title} ({n_ok} of {n_all} logs)")
    table.add_column("method", no_wrap=True)
    for header, unit, _ in report.COLUMNS.values():
        table.add_column(escape(f"{header}\n[{unit}]"), justify="right")
    for method, cols in result.summary.items():
        cells = []
        for key, (_, _, fmt) in report.COLUMNS.items():
            c = cols.get(key)
            cells.append("-" if c is None else f"{fmt.format(c['mean'])} ± {fmt.format(c['std'])}")
        table.add_row(report.SHORT_LABELS.get(method, method), *cells)
    if result.failed:
        table.caption = "failed: " + "; ".join(f"{Path(k).name}: {v}" for k, v in result.failed.items())
    return table


def summary_markdown(result: BatchResult) -> str:
    heads = ["method"] + [f"{h} [{u}]" for h, u, _ in report.COLUMNS.values()]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for method, cols in result.summary.items():
        cells = [
            "-" if (c := cols.get(k)) is None else f"{f.format(c['mean'])} ± {f.format(c['std'])} (n={c['n']})"
            for k, (_, _, f) in report.COLUMNS.items()
        ]
        lines.append("| " + " | ".join([report.SHORT_LABELS.get(method, method)] + cells) + " |")
    return "\n".join(lines)


def run_batch(
    items: Sequence[str | Path],
    out_dir: str | Path,
    *,
    workers: int = 2,
    scheduler: str | None = None,
    config_path: str | Path | None = None,
    progress: bool = True,
) -> BatchResult:
    """Run and evaluate every item; write ``batch_summary.json`` and ``batch_summary.md`` into ``out_dir``.

    Args:
        items: logs or run folders.
        workers: local worker processes (ignored with ``scheduler``).
        scheduler: a dask.distributed scheduler address (``tcp://host:8786``) or a ``Client``;
            each item becomes one task on that cluster.
    """
    from radarslam.progress import progress as progress_bar

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    taken: set[str] = set()
    jobs = [(str(it), str(out / _item_name(str(it), taken)), str(config_path) if config_path else None) for it in items]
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
    result.ok = {k: result.ok[k] for k, _, _ in jobs if k in result.ok}
    result.summary = summarize(result.ok)
    eio.write_json_atomic(
        out / "batch_summary.json", {"summary": result.summary, "failed": result.failed, "logs": list(result.ok)}
    )
    write_text(out / "batch_summary.md", "# radarslam batch summary\n\n" + summary_markdown(result) + "\n")
    return result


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
