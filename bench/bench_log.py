"""Native log I/O: memory stays flat while streaming; write and read rates against real time.

A synthetic source feeds full-size frames (both modes' cubes from the shared signal model, a
pool of a few pre-synthesised cubes reused so that synthesis is not timed) plus 50 Hz wheel
odometry. It is written as an int16 native log, then streamed back in a fresh subprocess whose
peak RSS (``ru_maxrss``) is sampled after opening, half-way and at the end: the growth is
compared with the size of one decoded frame and of the whole log. The raw read rate of the
same chunk files (plain ``read()``, same page-cache state) is the reference for the read rate.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FULL_FRAMES = 1500
QUICK_FRAMES = 120

_READER = r"""
import json, resource, sys, time
import numpy as np
from radarslam.datasets import open_log

def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # high-water mark; Linux: KiB

PAGE_MB = resource.getpagesize() / 2**20

def cur_mb():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE_MB  # resident now

path = sys.argv[1]
log = open_log(path)
n = len(log)
# reference first (it also warms the page cache for both): the raw bytes of the same files
t1 = time.perf_counter()
nbytes = 0
for c in log.manifest["chunks"]:
    with open(f"{path}/{c['file']}", "rb", buffering=0) as fh:
        while True:
            b = fh.read(1 << 22)
            if not b:
                break
            nbytes += len(b)
raw_dt = time.perf_counter() - t1

rss = {"open": rss_mb(), "cur_open": cur_mb()}
cur_max = cur_half = 0.0
acc = 0.0
t0 = time.perf_counter()
for k, f in enumerate(log):
    for c in f.cubes.values():
        acc += float(np.abs(c[0, 0, 0]))  # touch the data
    acc += f.odometry.v_mps.sum()
    cur_max = max(cur_max, cur_mb())
    if k == n // 2:
        rss["half"] = rss_mb()
        cur_half = cur_max
dt = time.perf_counter() - t0
rss["end"] = rss_mb()
rss["cur_max"], rss["cur_half"] = cur_max, cur_half
print(json.dumps({"n": n, "read_s": dt, "raw_s": raw_dt, "raw_bytes": nbytes, "rss": rss, "acc": acc}))
"""


class _PoolLog:
    """A Log of ``n`` full-size frames cycling through a pool of synthesised cubes."""

    def __init__(self, n: int, pool: int = 4, seed: int = 0):
        from radarslam.radar import RadarConfig, amplitude_from_radar_equation, synthesize_cube

        self.path = "bench-pool"
        self.radar_config = RadarConfig.default()
        self.radar_mount = (0.15, 0.0, 0.0)
        self.has_wheel_odometry, self.has_imu = True, False
        self.ground_truth = None
        self.floorplan = None
        self.n = n
        rng = np.random.default_rng(seed)
        self.pool = []
        for _ in range(pool):
            cubes = {}
            for name, mode in self.radar_config.modes.items():
                K = 200
                r = rng.uniform(0.5, mode.max_range_m, K)
                az = np.radians(rng.uniform(-mode.fov_deg, mode.fov_deg, K))
                amp = amplitude_from_radar_equation(mode, r, az, rng.uniform(0.1, 5.0, K))
                cubes[name] = synthesize_cube(mode, r, rng.normal(0, 0.5, K), az, amp, rng=rng)
            self.pool.append(cubes)
        self.frame_bytes = sum(c.nbytes for c in self.pool[0].values())

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        from radarslam.types import Frame, OdometrySamples

        dt = self.radar_config.frame_period_s
        for k in range(self.n):
            t = k * dt
            t_odo = t - dt + np.array([0.02, 0.04]) if k else np.array([t])
            t_odo[-1] = t
            yield Frame(
                index=k,
                t=t,
                cubes=self.pool[k % len(self.pool)],
                odometry=OdometrySamples(t=t_odo, v_mps=np.full(t_odo.size, 0.4), w_radps=np.zeros(t_odo.size)),
                T_world_robot_true=np.array([0.4 * t, 0.0, 0.0]),
            )


def run(quick: bool = False) -> list[dict]:
    from radarslam.datasets.native import decode_cube_int16, encode_cube_int16, write_native_log

    n = QUICK_FRAMES if quick else FULL_FRAMES
    src = _PoolLog(n)
    frame_mb = src.frame_bytes / 2**20
    rate_hz = 1.0 / src.radar_config.frame_period_s
    with tempfile.TemporaryDirectory(prefix="radarslam-bench-log-") as tmp:
        out = Path(tmp) / "log"
        t0 = time.perf_counter()
        write_native_log(src, out, progress=False)
        write_s = time.perf_counter() - t0
        log_bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        proc = subprocess.run([sys.executable, "-c", _READER, str(out)], capture_output=True, text=True, check=True)
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    rss = r["rss"]
    growth = rss["end"] - rss["open"]  # of the high-water mark (imports may already have set it)
    cur_growth = rss["cur_max"] - rss["cur_open"]
    log_mb = log_bytes / 2**20
    read_fps = r["n"] / r["read_s"]
    write_fps = n / write_s
    raw_fps = r["n"] / r["raw_s"]
    # int16 quantisation error against the unit complex noise power of the cubes
    err_db = []
    for cubes in src.pool:
        for c in cubes.values():
            iq, scale = encode_cube_int16(c)
            err_db.append(10 * np.log10(np.mean(np.abs(decode_cube_int16(iq, scale) - c) ** 2)))
    B = "log"
    return [
        {
            "bench": B,
            "figure": "int16 quantisation error / noise power (worst cube)",
            "value": max(err_db),
            "unit": "dB",
        },
        {"bench": B, "figure": "frames in the log (int16 cubes, both modes)", "value": n, "unit": "frames"},
        {"bench": B, "figure": "one decoded frame (complex64, both modes)", "value": frame_mb, "unit": "MiB"},
        {"bench": B, "figure": "log size on disk", "value": log_mb, "unit": "MiB"},
        {
            "bench": B,
            "figure": "disk size / (frames x decoded frame)",
            "value": log_mb / (n * frame_mb),
            "unit": "ratio",
        },
        {"bench": B, "figure": "reader RSS after open (imports included)", "value": rss["open"], "unit": "MiB"},
        {
            "bench": B,
            "figure": "ru_maxrss: after open -> after the last frame",
            "value": f"{rss['open']:.1f} -> {rss['end']:.1f}",
            "unit": "MiB",
        },
        {"bench": B, "figure": "peak RSS growth while streaming (ru_maxrss)", "value": growth, "unit": "MiB"},
        {
            "bench": B,
            "figure": "peak resident growth while streaming (sampled per frame)",
            "value": cur_growth,
            "unit": "MiB",
        },
        {
            "bench": B,
            "figure": "peak resident growth / one decoded frame",
            "value": cur_growth / frame_mb,
            "unit": "ratio",
        },
        {"bench": B, "figure": "peak resident growth / log size", "value": cur_growth / log_mb, "unit": "ratio"},
        {
            "bench": B,
            "figure": "resident growth in the 2nd half / one frame",
            "value": (rss["cur_max"] - rss["cur_half"]) / frame_mb,
            "unit": "ratio",
        },
        {"bench": B, "figure": "write rate", "value": write_fps, "unit": "frames/s"},
        {
            "bench": B,
            "figure": "write rate / radar frame rate (20 Hz)",
            "value": write_fps / rate_hz,
            "unit": "x real time",
        },
        {"bench": B, "figure": "read rate", "value": read_fps, "unit": "frames/s"},
        {
            "bench": B,
            "figure": "read rate / radar frame rate (20 Hz)",
            "value": read_fps / rate_hz,
            "unit": "x real time",
        },
        {
            "bench": B,
            "figure": "read rate / raw read() of the same files",
            "value": read_fps / raw_fps,
            "unit": "ratio",
        },
    ]


if __name__ == "__main__":
    from radarslam.workers import exit_on_sigterm

    exit_on_sigterm()  # a stopped bench stops the radarslam processes it started
    from radarslam.environment import versions_line

    print(f"environment: {versions_line()}")
    for row in run(quick="--quick" in sys.argv):
        print(row)
