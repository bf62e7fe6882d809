"""Logs in, frames out: scenario files, the simulator, native logs and real-log readers."""

from radarslam.datasets.registry import Reader, open_log, readers, register_reader


def simulate(scenario_path, out_dir=None, **options):
    """Simulate a scenario; with ``out_dir`` write a native log there and return it opened,
    otherwise return the lazily simulated log. See ``radarslam.datasets.simulator``."""
    from radarslam.datasets.simulator import simulate as _simulate

    return _simulate(scenario_path, out_dir, **options)


__all__ = ["open_log", "simulate", "register_reader", "readers", "Reader"]
