# Control overlay: small5-px4-wide flown on motion capture (conditions/px4-sih-mocap.yaml):
#   fleet run configs/small5-px4-wide.yaml --autopilot px4-sih --px4 ../shared/px4 \
#       --conditions configs/conditions/px4-sih-mocap.yaml \
#       --conditions configs/control/small5-px4-wide-mocap.yaml
# - PX4's position gains firmer than the file's GPS-grade ones (MPC_XY_P 1.5 -> 2.0,
#   MPC_XY_VEL_P_ACC 3 -> 5, MPC_XY_VEL_I_ACC 1 -> 2, MPC_Z_VEL_P_ACC 4 -> 6): with a vision
#   estimate the loop can be stiffer. The leaders fly their line on them: 3 boots at the file's
#   formation gains, leader floor 0.005-0.006 and the hold 0.049-0.051 m RMS by the estimate,
#   against 0.006-0.009 and 0.063-0.066 m with the file's position gains (4 boots). Firmer still
#   (MPC_XY_P 2.5 / MPC_XY_VEL_P_ACC 6, or 3 / 7 with MPC_XY_VEL_I_ACC 3 and MPC_Z_P 1.5) was
#   worse: a floor of 0.011, or no form-up that settled (docs/px4-observations.md (r)).
# - PX4's attitude loop at its maximum gain (MC_ROLL_P, MC_PITCH_P 6.5 -> 12): the followers'
#   commands are answered ~0.06 s sooner (their unexplained acceleration is least against a dead
#   time of 0.12-0.14 s instead of 0.18-0.20 s in every boot, our pipeline included).
# - The formation gains found for that shorter dead time by
#   fleet tune configs/small5-px4-wide.yaml --conditions configs/conditions/px4-sih-mocap-profile.yaml
#     --conditions configs/control/small5-px4-wide-mocap.yaml --set dynamics.delay_xy_s=0.10
#     --seeds 3 --budget 120 --jobs 1
#   (from the gains tuned for 0.16 s on the same profile; lab e_m median of seeds 0.0083 -> 0.0077).
# On five real PX4s with px4-sih-mocap.yaml as it is now (EKF2's output predictor tight), 12
# boots: e_m median 0.0082-0.0113 (median 0.0090), 0.0055-0.0069 above a leader floor of
# 0.0022-0.0045 (benchmarks/results/px4-small5-px4-wide-mocap-preset.json); with the output
# predictor at PX4's defaults 0.0111-0.0148 in 9 boots, and 0.0127-0.0211 before the attitude
# gain and these gains (README "Flying real PX4").
px4_params:
  MPC_XY_P: 2.0
  MPC_XY_VEL_P_ACC: 5.0
  MPC_XY_VEL_I_ACC: 2.0
  MPC_Z_VEL_P_ACC: 6.0
  MC_ROLL_P: 12.0
  MC_PITCH_P: 12.0
controller:
  sta:
    xy: {k0: 1.85279, k1: 1.56261, k2: 0.049924}
    z: {k0: 1.05038, k1: 1.10544, k2: 0.0113939}
estimator:
  kind: kalman
  q: 0.565119
  sigma: 0.0035
