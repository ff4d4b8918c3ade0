# Condition preset for the shim (lab and stack): a rough PX4-calibrated profile of real PX4 v1.16
# SIH positioned by motion capture (conditions/px4-sih-mocap.yaml), to tune for it in the lab:
#   fleet tune configs/small5-px4-wide.yaml --conditions configs/conditions/px4-sih-mocap-profile.yaml \
#       --conditions configs/control/small5-px4-wide-mocap.yaml ...
# Set by hand (not by tools/px4/fit_profile.py) from PX4's own formation flights on motion
# capture (benchmarks/results/px4-small5-px4-wide-mocap*.json, docs/px4-observations.md (q)):
# - dynamics: px4-sih-ekf-profile's plant (0.16 s tilt dead time, then 0.02 s; SIH's drag) with
#   the attitude errors PX4's followers met on motion capture (tools/px4/follower_residual.py):
#   a fast tilt jitter (the north residual fell as 0.12 m/s^2 with a 0.15-0.6 s correlation
#   time would: 0.09 / 0.065 / 0.045 / 0.03 over 0.5 / 1 / 2 / 4 s windows) and a per-vehicle
#   offset for the whole flight (east sd ~0.09, north ~0.045 m/s^2: 0.1 per axis here), heading
#   from the vision yaw (0.5 deg).
# - estimate_noise: the vision-aided EKF2's estimate - truth in one vehicle's hold, 0.011 / 0.026
#   / 0.019 m sd (N / E / D), as a short-correlated error independent of the vehicle.
# With small5-px4-wide's gains and configs/control/small5-px4-wide-mocap.yaml's PX4 position
# gains, lab seeds 1-6: e_m median 0.0154, mean of seeds (PX4's 3 boots 0.0154-0.0165, mean
# 0.0160: -4 %). With the gains tuned on it (that overlay's before (r)): 0.0122 (PX4's 6 boots
# 0.0127-0.0211, median 0.0140: -13 %). Its leaders fly their line better than PX4's (floor
# 0.004 against 0.005-0.011): its tilt errors are isotropic, PX4's larger east, along the
# leaders' baseline.
# PX4 with MC_ROLL_P / MC_PITCH_P 12 (that overlay since, docs/px4-observations.md (r)) answers
# ~0.06 s sooner: --set dynamics.delay_xy_s=0.10 with it. Lab seeds 1-6 with the overlay's
# gains then 0.0069-0.0087 (mean 0.0080, floor 0.0027-0.0038) against PX4's 12 boots with
# conditions/px4-sih-mocap.yaml as it is now (EKF2's output predictor tight, (s)): 0.0082-0.0113,
# median 0.0090, floor 0.0022-0.0045 (the lab 11 % below). With the output predictor at PX4's
# defaults PX4's leaders flew worse than these (floor 0.0045-0.008; e_m 0.0111-0.0148, median
# 0.0125, the lab 36 % below). The estimate error here is the defaults' size, not modelled on
# the output predictor: its leaders fly as PX4's now do all the same.
dynamics:
  kind: px4_sih
  tau_xy_s: 0.02
  delay_xy_s: 0.16
  tau_z_s: 0.065
  drag_per_s: 0.985
  tilt_error_sd_m_s2: 0.13
  tilt_error_tau_s: 0.6
  tilt_bias_sd_m_s2: 0.1
  yaw_error_sd_deg: 0.5
  hover_bias_m_s2: 0.03
  hover_bias_sd_m_s2: 0.039
estimate_noise:
  kind: ekf
  pos_sd_m: [0.02, 0.012, 0.02]
  pos_tau_s: [0.5, 0.5, 0.5]
  vel_sd_m_s: [0.03, 0.02, 0.03]
  vel_tau_s: [0.3, 0.3, 0.3]
