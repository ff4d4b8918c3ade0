# A small rigid formation for quick end-to-end tests: 2 leaders, 3 followers, 20 s.
# STA gains chosen for a fast, quiet convergence at 50 Hz (e_m < 0.01 in ~5 s, u_rms 0.03 m/s^2).
version: 1
name: small5
fleet: small5
seed: 3
duration_s: 20.0
metric_window_s: [10.0, 20.0]
rates: {physics_hz: 1000.0, control_hz: 50.0, sensing_hz: 50.0}
spawn: airborne
dynamics: {kind: ideal}
agents:
  - {id: 1, role: leader,   initial: [1.0, 0.0, 3.0],   desired: [1.0, 0.0, 3.0],  trajectory: {kind: constant, velocity: [0.1, 0.0, 0.0]}}
  - {id: 2, role: leader,   initial: [-1.0, 0.0, 3.0],  desired: [-1.0, 0.0, 3.0], trajectory: {kind: constant, velocity: [0.1, 0.0, 0.0]}}
  - {id: 3, role: follower, initial: [0.3, 1.8, 3.2],   desired: [0.0, 1.5, 3.0]}
  - {id: 4, role: follower, initial: [-0.3, -1.2, 2.6], desired: [0.0, -1.5, 2.5]}
  - {id: 5, role: follower, initial: [0.4, 0.2, 1.8],   desired: [0.0, 0.0, 1.5]}
graph:
  edges: [[1, 3], [2, 3], [1, 4], [2, 4], [1, 5], [2, 5], [3, 5], [4, 5], [3, 4]]
controller:
  kind: sta
  sta:
    xy: {k0: 0.6, k1: 1.0, k2: 0.01}
    z:  {k0: 0.8, k1: 1.0, k2: 0.01}
  pd:
    xy: {k0: 5.12, k1: 8.7}
    z:  {k0: 4.12, k1: 7.7}
  limits: {accel_max_m_s2: 6.0, tilt_max_deg: 35.0}
estimator: {kind: fd}
sensors: {noise_deg: 0.0, latency_s: 0.0, dropout: 0.0, max_range_m: null}
disturbances: {}
