"""The kiss-icp peer in its worker process gives kiss-icp's own poses, bit for bit."""

import numpy as np

from radarslam.backend.peer import KissIcpPeer, PeerSettings, PeerWorker, start_peer


def _room_scans(n: int = 25) -> list[np.ndarray]:
    """Points of a 10 x 6 m room's walls seen from a robot driving 5 cm a frame along x."""
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 120)[:, None]
    corners = np.array([[-5.0, -3.0], [5.0, -3.0], [5.0, 3.0], [-5.0, 3.0], [-5.0, -3.0]])
    walls = np.concatenate([a + s * (b - a) for a, b in zip(corners[:-1], corners[1:])])
    walls = np.concatenate([walls, [[1.0, 1.0], [1.2, 1.0], [-2.0, -1.5]]])  # a few posts
    return [walls - [0.05 * k - 2.0, 0.0] + rng.normal(0.0, 0.01, walls.shape) for k in range(n)]


def _settings() -> PeerSettings:
    return PeerSettings(30.0, 0.1, 20, 2.0, 0.01, (1.0, -2.0, 0.3))


def test_the_worker_gives_the_inline_peers_poses_bit_for_bit():
    scans = _room_scans()
    inline, worker = KissIcpPeer(_settings()), PeerWorker(_settings())
    for xy in scans:
        inline.add(xy)
        worker.add(xy)
    expected, got = np.array(inline.finish()), np.array(worker.finish())
    assert got.shape == (len(scans), 3)
    assert np.array_equal(got, expected)
    # kiss-icp follows the robot: 5 cm a frame along the start pose's heading
    step = np.hypot(*np.diff(got[:, :2], axis=0).T)
    assert np.allclose(step[2:], 0.05, atol=0.01)
    assert worker.seconds > 0.0


def test_a_dead_worker_leaves_no_peer_trajectory_and_no_error():
    peer = start_peer(_settings(), worker=True)
    peer.add(_room_scans(2)[0])
    peer.proc.kill()
    peer.proc.wait()
    peer.add(_room_scans(2)[1])  # the pipe is gone: not an error here
    assert peer.finish() == []
