# small5-px4 (configs/small5-px4.yaml: the same PX4 settings) with its geometry spread out for
# GPS-grade position estimates, the formation the CI flies on real PX4 v1.16 SITL + SIH
# (tests/test_px4_fleet.py):
#   fleet run configs/small5-px4-wide.yaml --autopilot px4-sih --px4 ../shared/px4
# On PX4 SIH every vehicle's EKF (simulated GPS) is 0.4-0.6 m RMS off the truth while it holds a
# point, so two vehicles' true distance wanders by ~0.45 m (1 sd) along the line between them.
# small5-px4 puts vehicles 1 and 5 1.36 m apart at the start and 0.63 m apart horizontally on the
# ground below it: in the hold before the start they came 0.33 m apart in SIH's truth
# (benchmarks/results/px4-small5-px4-30s.json). Here the desired formation is small5's scaled 1.5x
# (xy, and z about 3 m, then 1 m higher: at least 2.7 m between any two vehicles), the followers
# start 0.6-0.7 m off it, every pair at least 2.1 m apart and every pair of ground points
# (homes below the initial positions) at least 1.6 m apart horizontally: >= 3.5 sd of that
# wander from the 0.5 m safety radius. 30 s of formation, the window [15, 30] s.
version: 1
name: small5-px4-wide
fleet: small5px4w
seed: 3
duration_s: 30.0
metric_window_s: [15.0, 30.0]
conditions:
  - conditions/px4-plant.yaml
  - conditions/px4-sih.yaml
  - conditions/px4-sih-ekf.yaml
rates: {physics_hz: 250.0, control_hz: 50.0, sensing_hz: 50.0}
spawn: airborne
agents:
  - {id: 1, role: leader,   initial: [1.5, 0.0, 4.0],    desired: [1.5, 0.0, 4.0],  trajectory: {kind: constant, velocity: [0.1, 0.0, 0.0]}}
  - {id: 2, role: leader,   initial: [-1.5, 0.0, 4.0],   desired: [-1.5, 0.0, 4.0], trajectory: {kind: constant, velocity: [0.1, 0.0, 0.0]}}
  - {id: 3, role: follower, initial: [0.45, 2.7, 4.3],   desired: [0.0, 2.25, 4.0]}
  - {id: 4, role: follower, initial: [-0.45, -1.8, 3.4], desired: [0.0, -2.25, 3.25]}
  - {id: 5, role: follower, initial: [0.0, 0.6, 2.2],    desired: [0.0, 0.0, 1.75]}
graph:
  edges: [[1, 3], [2, 3], [1, 4], [2, 4], [1, 5], [2, 5], [3, 5], [4, 5], [3, 4]]
# The STA gains and the estimator's q were tuned in the lab on the shim's PX4-calibrated profile
# with PX4's 0.16 s tilt dead time (small5-px4's were xy 0.6 / 1.0 / 0.01, z 0.8 / 1.0 / 0.01,
# q 0.05):
#   fleet tune configs/small5-px4-wide.yaml --conditions configs/conditions/px4-sih-ekf-profile.yaml \
#       --set duration_s=30 --set "metric_window_s=[15, 30]" --seeds 3 --budget 120 --jobs 2
# lab 0.0364 -> 0.0301; on five real PX4s, 8 boots alternated with 8 at small5-px4's gains, e_m
# median mean 0.0314 against 0.0410, lower in each pair
# (benchmarks/results/px4-small5-px4-wide-tuned-on-delay-profile.json); then 12 boots in a row
# with them, e_m median 0.027-0.042, 0.010-0.017 above the leader floor
# (benchmarks/results/px4-small5-px4-wide.json). In the lab they stay better with up to 0.15 s
# more latency in the bearing pipeline, with rougher commands.
controller:
  kind: sta
  sta:
    xy: {k0: 1.08776, k1: 1.45385, k2: 0.0204892}
    z:  {k0: 0.507431, k1: 1.36463, k2: 0.00809344}
  pd:
    xy: {k0: 5.12, k1: 8.7}
    z:  {k0: 4.12, k1: 7.7}
  limits: {accel_max_m_s2: 4.0, tilt_max_deg: 25.0}
estimator: {kind: kalman, q: 0.0800886}
sensors: {noise_deg: 0.0, latency_s: 0.0, dropout: 0.0, max_range_m: null}
