"""The occupancy outputs made in the map worker are the files made in the run's own process."""

import numpy as np

from radarslam.backend.config import OccupancyConfig
from radarslam.backend.map_outputs import InlineMapWriter, MapJob, MapWriterWorker
from radarslam.eval.io import read_occupancy_map


def _job(out) -> MapJob:
    """A 6 x 4 m room's walls seen by a laser from three keyframes along its middle."""
    s = np.linspace(0.0, 1.0, 150)[:, None]
    corners = np.array([[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0], [-3.0, -2.0]])
    walls = np.concatenate([a + s * (b - a) for a, b in zip(corners[:-1], corners[1:])])
    poses = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.5], [1.0, 0.0, 1.0]])
    xy = np.concatenate([walls] * 3)
    keyframe = np.repeat(np.arange(3), len(walls))
    trajectory = (poses[:, 0], poses[:, 1], "b-", "SLAM")
    return MapJob(
        str(out),
        xy,
        np.full(len(xy), "laser"),
        keyframe,
        poses,
        (0.0, 0.0, 0.0),
        {},
        OccupancyConfig(),
        [trajectory],
        np.array([[poses[0, :2], poses[2, :2]]]),
    )


def test_the_worker_writes_the_inline_files(tmp_path):
    a, b = tmp_path / "inline", tmp_path / "worker"
    a.mkdir()
    b.mkdir()
    inline = InlineMapWriter()
    inline.submit(_job(a))
    worker = MapWriterWorker()
    worker.submit(_job(b))
    done_a, done_b = inline.wait(), worker.wait()
    assert done_a.errors == [] and done_b.errors == []
    assert done_b.occupancy_seconds > 0.0
    for name in ("map.pgm", "map.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert (b / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the grid is the room: the cell at a wall occupied, its middle free
    grid = read_occupancy_map(b / "map.yaml")
    x0, _, y0, _ = grid.extent

    def cell(x, y):
        return grid.cells[int((y - y0) / grid.resolution_m), int((x - x0) / grid.resolution_m)]

    assert cell(3.0, 0.3) == 100
    assert cell(0.0, 1.0) == 0


def test_a_worker_closed_without_a_job_stops(tmp_path):
    worker = MapWriterWorker()
    worker.close()
    assert worker.proc.poll() is not None
    assert worker.wait().errors == []


def test_batch_runs_default_the_helper_workers_off_and_keep_a_configs_choice(tmp_path, monkeypatch):
    import radarslam.backend.runner as runner
    from radarslam.eval import batch

    seen = []

    def fake_run_log(log_path, out_dir, cfg, **kw):
        seen.append(cfg)
        return None, {}

    monkeypatch.setattr(runner, "run_log", fake_run_log)
    monkeypatch.setattr("radarslam.datasets.open_log", lambda path: None)
    batch.run_pipeline("log", tmp_path / "a")
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("output_worker: true\n")
    batch.run_pipeline("log", tmp_path / "b", config_path=cfg_file)
    assert (seen[0].output_worker, seen[0].kiss_icp_peer_worker, seen[0].front_worker) == (False, False, False)
    assert (seen[1].output_worker, seen[1].kiss_icp_peer_worker, seen[1].front_worker) == (True, False, False)
