# The paper's experiment: a straight corridor about 30 m long and 3 m wide with concrete walls,
# a glass door pair in the left wall (the room behind it stays visible through the glass),
# a chair and a cart at different distances, and a person crossing the corridor at 1 m/s.
# The robot drives straight at 0.4 m/s for 75 s (1500 frames at 20 Hz).
name: corridor
seed: 0
duration: 74.95            # 1500 frames
floorplan:
  walls:
    # right wall (y = -1.5), with a doorway niche at x = 21..22.2
    - {from: [-2, -1.5], to: [21, -1.5], material: concrete}
    - {from: [21, -1.5], to: [21, -2.5], material: concrete}
    - {from: [21, -2.5], to: [22.2, -2.5], material: metal}      # a metal door, recessed
    - {from: [22.2, -2.5], to: [22.2, -1.5], material: concrete}
    - {from: [22.2, -1.5], to: [34, -1.5], material: concrete}
    # left wall (y = +1.5) with the glass door pair at x = 14..16
    - {from: [-2, 1.5], to: [14, 1.5], material: concrete}
    - {from: [14, 1.5], to: [15, 1.5], material: glass}
    - {from: [15, 1.5], to: [16, 1.5], material: glass}
    - {from: [16, 1.5], to: [34, 1.5], material: concrete}
    # the room behind the glass doors
    - {from: [11, 1.5], to: [11, 5.5], material: drywall}
    - {from: [11, 5.5], to: [19, 5.5], material: concrete}
    - {from: [19, 5.5], to: [19, 1.5], material: drywall}
    # corridor ends
    - {from: [-2, -1.5], to: [-2, 1.5], material: concrete}
    - {from: [34, -1.5], to: [34, 1.5], material: concrete}
objects:
  - {kind: chair, center: [6.0, 0.9], size: [0.5, 0.5], yaw: 20}
  - {kind: cart, center: [18.0, -0.9], size: [0.9, 0.5], yaw: 0}
  - {kind: box, center: [15.0, 4.0], size: [0.6, 0.6], yaw: 30}     # in the room, seen through glass
  - {kind: pillar, center: [26.0, 1.25], size: [0.4, 0.5], yaw: 0}
movers:
  - {kind: person, path: [[12.0, 1.4], [12.0, -1.4]], speed: 1.0, start: 20.0}
robot:
  start: [0, 0, 0]
  radar_mount: [0.15, 0, 0]
  segments:
    - {straight: 30.0, speed: 0.4}
odometry_noise:
  scale_error: 0.02
  yaw_rate_bias: 0.1
  speed_sigma: 0.01
  yaw_rate_sigma: 0.5
wheel_odometry: true
radar: {}
