# paper10-px4 (configs/paper10-px4.yaml: the same formation, gains, estimator and PX4 settings)
# with a start that GPS-grade holds can keep apart, and EKF2 told SIH's IMU noise
# (conditions/px4-sih-ekf.yaml). paper10 starts all ten vehicles in one plane at 5 m, vehicles 1
# and 10 0.82 m apart; on ten real PX4s (holds 0.29 m RMS off in SIH's truth) they came 0.399 m
# apart in the hold before the start in one of three boots (benchmarks/results/
# px4-paper10-px4-ekf-host.json). Here the lower layer of the formation (6-10, desired at 1 m)
# starts 1.5 m lower, at 3.5 m, so that every pair starts at least 1.34 m apart (1.5 m between
# the layers); the desired formation is paper10's.
#   fleet run configs/paper10-px4-wide.yaml --autopilot px4-sih --px4 ../shared/px4 \
#       --companions-per-process 10 --hold-before-start 20
version: 1
name: paper10-px4-wide
fleet: paper10px4w
seed: 1
duration_s: 100.0
metric_window_s: [15.0, 100.0]
conditions:
  - conditions/px4-plant.yaml
  - conditions/px4-sih.yaml
  - conditions/px4-sih-ekf.yaml
rates: {physics_hz: 250.0, control_hz: 50.0, sensing_hz: 50.0}
spawn: airborne
agents:
  - {id: 1,  role: leader,   initial: [1.0, 1.0, 5.0],    desired: [1.0, 1.0, 3.0],    trajectory: {kind: paper, bumps: true}}
  - {id: 2,  role: leader,   initial: [-1.0, 1.0, 5.0],   desired: [-1.0, 1.0, 3.0],   trajectory: {kind: paper, bumps: false}}
  - {id: 3,  role: follower, initial: [-2.52, -0.7, 5.0], desired: [-1.62, -0.9, 3.0]}
  - {id: 4,  role: follower, initial: [2.1, -1.88, 5.0],  desired: [0.0, -2.08, 3.0]}
  - {id: 5,  role: follower, initial: [2.72, -0.7, 5.0],  desired: [1.62, -0.9, 3.0]}
  - {id: 6,  role: follower, initial: [-0.1, 1.2, 3.5],   desired: [-1.0, 1.0, 1.0]}
  - {id: 7,  role: follower, initial: [-1.52, -0.7, 3.5], desired: [-1.62, -0.9, 1.0]}
  - {id: 8,  role: follower, initial: [0.5, -1.88, 3.5],  desired: [0.0, -2.08, 1.0]}
  - {id: 9,  role: follower, initial: [1.72, -0.7, 3.5],  desired: [1.62, -0.9, 1.0]}
  - {id: 10, role: follower, initial: [1.8, 1.2, 3.5],    desired: [1.0, 1.0, 1.0]}
graph:
  adjacency:   # rows and columns in agent order 1..10 (undirected)
    - [0, 0, 0, 1, 1, 1, 0, 0, 1, 0]
    - [0, 0, 1, 1, 0, 0, 1, 0, 1, 0]
    - [0, 1, 0, 1, 0, 0, 0, 1, 0, 0]
    - [1, 1, 1, 0, 1, 0, 0, 0, 0, 0]
    - [1, 0, 0, 1, 0, 0, 0, 0, 0, 1]
    - [1, 0, 0, 0, 0, 0, 1, 1, 0, 1]
    - [0, 1, 0, 0, 0, 1, 0, 1, 0, 1]
    - [0, 0, 1, 0, 0, 1, 1, 0, 1, 0]
    - [1, 1, 0, 0, 0, 0, 0, 1, 0, 1]
    - [0, 0, 0, 0, 1, 1, 1, 0, 1, 0]
controller:
  kind: sta
  sta:
    xy: {k0: 0.6, k1: 1.0, k2: 0.01}
    z:  {k0: 0.8, k1: 1.0, k2: 0.01}
  pd:                             # Table I (with the sign that converges, docs/design.md)
    xy: {k0: 5.12, k1: 8.7}
    z:  {k0: 4.12, k1: 7.7}
  limits: {accel_max_m_s2: 4.0, tilt_max_deg: 25.0}
estimator: {kind: kalman, q: 0.05}
sensors: {noise_deg: 0.0, latency_s: 0.0, dropout: 0.0, max_range_m: null}
