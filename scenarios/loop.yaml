# A rectangular hallway loop around a 20 m x 12 m block: 3 m wide corridors with walls on both
# sides, turns in place at the corners (30 deg/s) and a return to the start pose, so that loop
# closure matters. Clutter makes the corridors distinguishable.
name: loop
seed: 0
floorplan:
  walls:
    # inner block (x 0..20, y 0..12): drywall, a glass section and a metal service door
    - {from: [0, 0], to: [8, 0], material: drywall}
    - {from: [8, 0], to: [10, 0], material: glass}
    - {from: [10, 0], to: [20, 0], material: drywall}
    - {from: [20, 0], to: [20, 5], material: concrete}
    - {from: [20, 5], to: [20, 6.5], material: metal}
    - {from: [20, 6.5], to: [20, 12], material: concrete}
    - {from: [20, 12], to: [0, 12], material: drywall}
    - {from: [0, 12], to: [0, 0], material: concrete}
    # the room behind the glass
    - {from: [7, 0], to: [7, 4], material: drywall}
    - {from: [7, 4], to: [11, 4], material: drywall}
    - {from: [11, 4], to: [11, 0], material: drywall}
    # outer walls (x -3..23, y -3..15), with a recess at the top
    - {from: [-3, -3], to: [23, -3], material: concrete}
    - {from: [23, -3], to: [23, 15], material: concrete}
    - {from: [23, 15], to: [12, 15], material: concrete}
    - {from: [12, 15], to: [12, 16.5], material: concrete}
    - {from: [12, 16.5], to: [9, 16.5], material: concrete}
    - {from: [9, 16.5], to: [9, 15], material: concrete}
    - {from: [9, 15], to: [-3, 15], material: concrete}
    - {from: [-3, 15], to: [-3, -3], material: concrete}
objects:
  - {kind: pillar, center: [5.0, -2.7], size: [0.4, 0.4], yaw: 0}
  - {kind: pillar, center: [15.0, -2.7], size: [0.4, 0.4], yaw: 0}
  - {kind: cart, center: [22.3, 3.0], size: [0.9, 0.5], yaw: 90}
  - {kind: chair, center: [16.0, 14.2], size: [0.5, 0.5], yaw: 10}
  - {kind: box, center: [4.0, 14.4], size: [0.8, 0.6], yaw: 0}
  - {kind: box, center: [-2.4, 8.0], size: [0.6, 0.6], yaw: 15}
movers:
  - {kind: person, path: [[21.5, 10.0], [21.5, 1.0]], speed: 1.0, start: 40.0}
robot:
  start: [-1.5, -1.5, 0]
  radar_mount: [0.15, 0, 0]
  segments:
    - {straight: 23.0, speed: 0.5}
    - {rotate: 90, rate: 30}
    - {straight: 15.0, speed: 0.5}
    - {rotate: 90, rate: 30}
    - {straight: 23.0, speed: 0.5}
    - {rotate: 90, rate: 30}
    - {straight: 15.0, speed: 0.5}
    - {rotate: 90, rate: 30}
odometry_noise:
  scale_error: 0.02
  yaw_rate_bias: 0.1
  speed_sigma: 0.01
  yaw_rate_sigma: 0.5
wheel_odometry: true
radar: {}
