# The recommended STA gains and bearing-rate estimator for camera bearings (0.2 deg at 50 Hz) on a
# PX4 multirotor (configs/conditions/px4-plant.yaml) under the disturbance suite: an overlay (apply
# with --conditions, or list it under a scenario's conditions:). Found with fleet tune (command and
# before/after table: docs/control.md "Tuning"); the estimator's tau_s and drag_per_s come from the
# scenario's dynamics section unless set here. On top of the tuned gains: the follower-to-leader
# edges weighed 2x (leader_weight) and a faster bearing-rate bias with a shorter lead (q 0.001,
# q_bias 1.0, lead_s 0.05): paper10-camera median e_m 0.0064-0.0066 over 3 seeds, from
# 0.0079-0.0081 (docs/control.md "What limits it").
controller:
  kind: sta
  leader_weight: 2.0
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
  q: 0.001
  q_bias: 1.0
  lead_s: 0.05
