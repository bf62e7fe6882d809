# Like smoke, but no wheel odometry and a gyro (for the EKF tests).
name: smoke_gyro
seed: 1
floorplan:
  walls:
    - {from: [-1, -1.5], to: [12, -1.5], material: concrete}
    - {from: [-1, 1.5], to: [5, 1.5], material: concrete}
    - {from: [5, 1.5], to: [6.5, 1.5], material: glass}
    - {from: [6.5, 1.5], to: [12, 1.5], material: drywall}
    - {from: [12, -1.5], to: [12, 1.5], material: metal}
objects:
  - {kind: chair, center: [4.0, 0.8], size: [0.5, 0.5], yaw: 0}
  - {kind: cart, center: [7.0, -0.9], size: [0.8, 0.5], yaw: 10}
movers:
  - {kind: person, path: [[5.0, 1.2], [5.0, -1.2]], speed: 1.0, start: 0.5}
robot:
  start: [0, 0, 0]
  radar_mount: [0.15, 0, 0]
  segments:
    - {straight: 0.8, speed: 0.4}
    - {rotate: 15, rate: 30}
    - {straight: 0.2, speed: 0.4}
odometry_noise:
  scale_error: 0.02
  yaw_rate_bias: 0.1
  speed_sigma: 0.01
  yaw_rate_sigma: 0.5
wheel_odometry: false
imu: {rate: 100, yaw_rate_bias: 0.05, yaw_rate_sigma: 0.2}
radar: {}
