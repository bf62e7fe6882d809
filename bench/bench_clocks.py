"""Broken CARMEN clocks end to end (issue 15): `radarslam run` on a real log and on copies of it
whose every timestamp is 0, or printed with ``%g`` (10,000 s resolution), wall clock, odometry
used and SLAM ATE, each copy against the original in the same run.

The copies are made in a temporary folder from the shared intel and freiburg-079 logs. Every run
uses the corruption of bench/bench_speed.py (``odometry=scan_poses`` and its ``corrupt=``
option, seed 0). Odometry used / present is counted by the reader itself: the ODOM lines its
frames take against those in the file between the first and the last scan run (``odometry="odom_lines"``, where a
broken clock used to lose them), and the scan intervals that carry odometry in the run's own
``scan_poses`` mode. Goals: wall time about the original's, every odometry sample the original
uses used, SLAM ATE within 10 % of the original's.

    python bench/bench_clocks.py                        # intel + freiburg-079, whole logs
    python bench/bench_clocks.py --frames 150 --logs intel
"""

from __future__ import annotations

import argparse
import gzip
import logging
import tempfile
from pathlib import Path

import bench_speed
from rows import row

from radarslam.datasets import open_log
from radarslam.datasets.realdata import CARMEN_FREIBURG_079, CARMEN_INTEL, missing_message, real_file

LOGS = {"intel": CARMEN_INTEL, "freiburg079": CARMEN_FREIBURG_079}
KINDS = ("zero", "g")
#: the seed of bench/bench_speed.py's corruption (the issue's error model)
SEED = 0
#: added to the logs' relative times before ``%g``: an absolute clock (Dec 2005) as real logs
#: carry, 100 s short of a 10,000 s rounding boundary so that the copy's clock steps once
EPOCH_S = 1.134865e9 - 100.0
#: scans of the quick check (bench/run.py --quick): intel only
QUICK_FRAMES = 150


def break_clock(src: Path, dst: Path, kind: str) -> Path:
    """Copy a CARMEN log with every timestamp of its FLASER and ODOM lines set to 0 (``zero``)
    or printed with ``%g`` as an absolute time (``g``)."""
    with gzip.open(src, "rt") as fi, open(dst, "w") as fo:
        for line in fi:
            tok = line.split()
            if tok and tok[0] in ("FLASER", "ODOM"):
                i = 7 if tok[0] == "ODOM" else 8 + int(tok[1])
                for j in (i, i + 2):  # ipc_timestamp and logger_timestamp
                    tok[j] = "0" if kind == "zero" else "%g" % (float(tok[j]) + EPOCH_S)
                line = " ".join(tok) + "\n"
            fo.write(line)
    return dst


def odometry_used(path: Path, frames: int | None) -> dict:
    """What the reader hands the first ``frames`` scans: ODOM lines taken / present between the
    first and the last of them (odom_lines; lines before the first scan only seed the chain and
    are counted apart), scan intervals with odometry / intervals (scan_poses)."""
    lg = open_log(path, odometry="odom_lines")
    n = len(lg) if frames is None else min(frames, len(lg))
    for k, _ in enumerate(lg):
        if k + 1 >= n:
            break
    delivered = lg.odometry_lines_delivered
    before, between = _odom_lines_before_scan(path, n)
    lg = open_log(path, odometry="scan_poses")
    with_odo = sum(1 for k, f in zip(range(n), lg) if k > 0 and len(f.odometry) > 0)
    return {
        "odom_lines_used": delivered,
        "odom_lines_present": between,
        "odom_lines_before_first_scan": before,
        "intervals": with_odo,
        "of": n - 1,
    }


def _odom_lines_before_scan(path: Path, n: int) -> tuple[int, int]:
    """ODOM lines in the file (before the first FLASER line, between it and the n-th one)."""
    opener = gzip.open if path.name.endswith(".gz") else open
    before = between = scans = 0
    with opener(path, "rt") as f:
        for line in f:
            tag = line.split(maxsplit=1)[:1]
            if tag == ["FLASER"]:
                scans += 1
                if scans == n:
                    break
            elif tag == ["ODOM"]:
                before += scans == 0
                between += scans > 0
    return before, between


def slam_run(path: Path, frames: int | None, out: Path) -> dict:
    """`radarslam run` with bench_speed's corruption, seed 0: wall clock, EKF updates, ATEs."""
    return bench_speed.slam_run(path, SEED, frames, out, [])


def measure(name: str, frames: int | None, tmp: Path) -> dict[str, dict]:
    """{original, zero, g: run figures and odometry counts} for one shared log."""
    src = real_file(LOGS[name])
    out = {}
    for kind in ("original",) + KINDS:
        path = src if kind == "original" else break_clock(src, tmp / f"{name}-{kind}.log", kind)
        r = slam_run(path, frames, tmp / f"run-{name}-{kind}")
        r.update(odometry_used(path, frames))
        out[kind] = r
    return out


def rows_of(name: str, res: dict[str, dict]) -> list[dict]:
    b, o = f"clocks_{name}", res["original"]
    rows = [row(b, "original: wall time", o["wall_s"], "s"), row(b, "original: ATE SLAM", o["ate_slam_m"], "m")]
    for kind in KINDS:
        r = res[kind]
        used = r["odom_lines_used"]
        rows += [
            row(b, f"{kind} clock: wall time / original's (goal about 1)", r["wall_s"] / o["wall_s"], "x"),
            row(b, f"{kind} clock: ODOM lines used / present", used / r["odom_lines_present"], "x"),
            row(b, f"{kind} clock: ODOM lines used / original's (goal 1)", used / o["odom_lines_used"], "x"),
            row(b, f"{kind} clock: ATE SLAM / original's (goal <= 1.10)", r["ate_slam_m"] / o["ate_slam_m"], "x"),
        ]
    return rows


def run(quick: bool = False) -> list[dict]:
    """bench/run.py's rows (quick: intel's first 150 scans)."""
    logs, frames = (["intel"], QUICK_FRAMES) if quick else (list(LOGS), None)
    rows = []
    for name in logs:
        if real_file(LOGS[name]) is None:
            rows.append(row(f"clocks_{name}", "skipped", "absent", missing_message(LOGS[name])))
            continue
        with tempfile.TemporaryDirectory(prefix="bench_clocks_") as tmp:
            rows += rows_of(name, measure(name, frames, Path(tmp)))
    return rows


def print_log(name: str, res: dict[str, dict]) -> None:
    o = res["original"]
    for kind, r in res.items():
        line = (
            f"{name} {kind:8s}: {r['frames']} scans, {r['wall_s']:7.1f} s, ODOM lines used {r['odom_lines_used']} / "
            f"{r['odom_lines_present']} (+{r['odom_lines_before_first_scan']} before the first scan), "
            f"scan intervals with odometry {r['intervals']} / {r['of']}, EKF odometry "
            f"updates {r['ekf_odometry_updates']}, ATE odometry {r['ate_odometry_m']:.4f} m, "
            f"SLAM {r['ate_slam_m']:.4f} m"
        )
        if kind != "original":
            line += (
                f"; / original: time {r['wall_s'] / o['wall_s']:.2f}, ODOM lines "
                f"{r['odom_lines_used'] / o['odom_lines_used']:.3f}, SLAM ATE {r['ate_slam_m'] / o['ate_slam_m']:.3f}"
            )
        print(line, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    ap.add_argument("--frames", type=int, default=None, help="only the first N scans")
    a = ap.parse_args()
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}", flush=True)
    # the reader's one warning per open (clock broken, scans re-timed) is the runs' business
    logging.getLogger("radarslam.datasets.carmen").setLevel(logging.ERROR)
    for name in a.logs:
        if real_file(LOGS[name]) is None:
            print(f"{name}: skipped, {missing_message(LOGS[name])}")
            continue
        with tempfile.TemporaryDirectory(prefix="bench_clocks_") as tmp:
            print_log(name, measure(name, a.frames, Path(tmp)))


if __name__ == "__main__":
    main()
