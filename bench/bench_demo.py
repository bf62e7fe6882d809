"""End-to-end demo benchmark: ``radarslam demo --frames N`` with and without the simulator's
prefetch worker, in the same run.

Each variant runs as its own process (imports, simulation, front-end, back-end, kiss-icp peer,
evaluation, report: what a user waits for), interleaved serial / prefetch and repeated, best
of the repetitions per variant (the machine is shared). Figures: wall seconds of each, the
speed-up ratio, frames per second against the 20 Hz real-time rate, and the CPU seconds of each
(the prefetch workers' pickling and pipe transfer show up as extra CPU).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FRAME_RATE_HZ = 20.0  # the corridor's radar frame rate


def _demo(frames: int, out: Path, prefetch: bool) -> tuple[float, float]:
    """(wall s, CPU s incl. the prefetch worker) of one ``radarslam demo`` process."""
    cmd = [
        sys.executable,
        "-c",
        "from radarslam.cli import main; main()",
        "demo",
        "-o",
        str(out),
        "--frames",
        str(frames),
        "--prefetch" if prefetch else "--no-prefetch",
    ]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=dict(os.environ, TERM="dumb")
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(
            f"radarslam demo --frames {frames} ({'prefetch' if prefetch else 'serial'}) failed: {tail[0]}"
        )
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def run(quick: bool = False) -> list[dict]:
    frames = 120 if quick else 400
    reps = 1 if quick else 2
    wall = {False: [], True: []}
    cpu = {False: [], True: []}
    with tempfile.TemporaryDirectory(prefix="bench_demo_") as tmp:
        for r in range(reps):
            for prefetch in (False, True):
                w, c = _demo(frames, Path(tmp) / f"{'prefetch' if prefetch else 'serial'}_{r}", prefetch)
                wall[prefetch].append(w)
                cpu[prefetch].append(c)
    ws, wp = min(wall[False]), min(wall[True])
    cs, cp = min(cpu[False]), min(cpu[True])
    real_s = frames / FRAME_RATE_HZ
    b = "demo"
    return [
        {"bench": b, "figure": f"demo --frames {frames}, serial simulation: wall", "value": ws, "unit": "s"},
        {"bench": b, "figure": f"demo --frames {frames}, prefetch workers: wall", "value": wp, "unit": "s"},
        {
            "bench": b,
            "figure": "speed-up of the prefetch workers (serial wall / prefetch wall)",
            "value": ws / wp,
            "unit": "x",
        },
        {"bench": b, "figure": "frames per second, serial", "value": frames / ws, "unit": "frame/s"},
        {"bench": b, "figure": "frames per second, prefetch", "value": frames / wp, "unit": "frame/s"},
        {
            "bench": b,
            "figure": "real time / wall, serial (> 1: faster than the 20 Hz radar)",
            "value": real_s / ws,
            "unit": "x",
        },
        {"bench": b, "figure": "real time / wall, prefetch", "value": real_s / wp, "unit": "x"},
        {"bench": b, "figure": "CPU seconds, prefetch / serial (transfer overhead)", "value": cp / cs, "unit": "x"},
        {
            "bench": b,
            "figure": "CPU use of the wall time, prefetch (2 = both cores)",
            "value": cp / wp,
            "unit": "cores",
        },
    ]


if __name__ == "__main__":
    from radarslam.workers import exit_on_sigterm

    exit_on_sigterm()  # a stopped bench stops the radarslam processes it started
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    for row in run(quick="--quick" in sys.argv):
        print(row)
