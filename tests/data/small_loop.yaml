# an 11 m x 7 m hallway loop walked once (oracle-scan back-end tests: tests/test_backend_loop.py,
# tests/test_backend_graph_replay.py)
name: small_loop
seed: 3
floorplan:
  walls:
    - {from: [0, 0], to: [8, 0], material: drywall}
    - {from: [8, 0], to: [8, 4], material: concrete}
    - {from: [8, 4], to: [0, 4], material: drywall}
    - {from: [0, 4], to: [0, 0], material: concrete}
    - {from: [-3, -3], to: [11, -3], material: concrete}
    - {from: [11, -3], to: [11, 7], material: concrete}
    - {from: [11, 7], to: [-3, 7], material: concrete}
    - {from: [-3, 7], to: [-3, -3], material: concrete}
objects:
  - {kind: pillar, center: [4.0, -2.7], size: [0.4, 0.4], yaw: 0}
  - {kind: cart, center: [10.3, 2.0], size: [0.9, 0.5], yaw: 90}
  - {kind: box, center: [3.0, 6.4], size: [0.6, 0.6], yaw: 0}
  - {kind: chair, center: [-2.4, 3.0], size: [0.5, 0.5], yaw: 15}
robot:
  start: [-1.5, -1.5, 0]
  radar_mount: [0.15, 0, 0]
  segments:
    - {straight: 11.0, speed: 0.5}
    - {rotate: 90, rate: 30}
    - {straight: 7.0, speed: 0.5}
    - {rotate: 90, rate: 30}
    - {straight: 11.0, speed: 0.5}
    - {rotate: 90, rate: 30}
    - {straight: 7.0, speed: 0.5}
    - {rotate: 90, rate: 30}
odometry_noise: {scale_error: 0.02, yaw_rate_bias: 0.1, speed_sigma: 0.01, yaw_rate_sigma: 0.5}
wheel_odometry: true
radar: {}
