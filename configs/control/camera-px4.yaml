# The recommended STA gains and bearing-rate estimator for camera bearings (0.2 deg at 50 Hz) on a
# PX4 multirotor (configs/conditions/px4-plant.yaml) under the disturbance suite: an overlay (apply
# with --conditions, or list it under a scenario's conditions:). Found with fleet tune (command and
# before/after table: docs/control.md "Tuning"); the estimator's tau_s and drag_per_s come from the
# scenario's dynamics section unless set here. On top of the tuned gains: the follower-to-leader
# edges weighed 3x (leader_weight) and the estimator's jerk state (q_jerk: the neighbours'
# acceleration has a rate of its own, which follows the leaders' wobble with less lag), found by a
# coordinate search on the worst of 3 seeds' median e_m over [15, 100] s: paper10-camera
# 0.0060 / 0.0060 / 0.0060 (seeds 1-3), from 0.0064-0.0066 (docs/control.md "What limits it").
controller:
  kind: sta
  leader_weight: 3.0
  sta:
    xy:
      k0: 1.0869
      k1: 2.99222
      k2: 0.0850934
    z:
      k0: 1.67131
      k1: 2.09688
      k2: 0.110051
estimator:
  kind: input_kalman
  q: 0.0013
  q_bias: 0.41644
  q_jerk: 5.9172
  lead_s: 0.05
