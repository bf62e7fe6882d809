# a metal cart 0.8 m from a concrete wall, driven past: its multipath mirror image appears 0.8 m
# behind the wall (tests/test_ghosts.py: the ghost is removed from the map, the wall kept)
name: ghost_wall
seed: 5
floorplan:
  walls:
    - {from: [-2, 1.5], to: [12, 1.5], material: concrete}
    - {from: [-2, -1.5], to: [12, -1.5], material: concrete}
    - {from: [12, -1.5], to: [12, 1.5], material: concrete}
objects:
  - {kind: cart, center: [5.0, 0.7], size: [0.9, 0.5], yaw: 0}
robot:
  start: [0, 0, 0]
  radar_mount: [0.15, 0, 0]
  segments:
    - {straight: 8.0, speed: 0.5}
odometry_noise: {scale_error: 0.0, yaw_rate_bias: 0.0, speed_sigma: 0.005, yaw_rate_sigma: 0.1}
wheel_odometry: true
radar: {}
