# Control overlay: small5-px4-wide flown on motion capture (conditions/px4-sih-mocap.yaml):
#   fleet run configs/small5-px4-wide.yaml --autopilot px4-sih --px4 ../shared/px4 \
#       --conditions configs/conditions/px4-sih-mocap.yaml \
#       --conditions configs/control/small5-px4-wide-mocap.yaml
# - PX4's position gains firmer than the file's GPS-grade ones (MPC_XY_P 1.5 -> 2.0,
#   MPC_XY_VEL_P_ACC 3 -> 5, MPC_XY_VEL_I_ACC 1 -> 2, MPC_Z_VEL_P_ACC 4 -> 6): with a vision
#   estimate the loop can be stiffer. The leaders fly their line on them: 3 boots at the file's
#   formation gains, leader floor 0.005-0.006 and the hold 0.049-0.051 m RMS by the estimate,
#   against 0.006-0.009 and 0.063-0.066 m with the file's position gains (4 boots).
# - The formation gains found by
#   fleet tune configs/small5-px4-wide.yaml --conditions configs/conditions/px4-sih-mocap-profile.yaml
#     --set px4_params.MPC_XY_P=2.0 --set px4_params.MPC_XY_VEL_P_ACC=5.0
#     --set px4_params.MPC_XY_VEL_I_ACC=2.0 --set px4_params.MPC_Z_VEL_P_ACC=6.0
#     --seeds 3 --budget 120 --jobs 2
#   (lab J 0.0220 -> 0.0173, e_m median of seeds 0.0143 -> 0.0114; 40 candidates, seeds 3-5).
# On five real PX4s: benchmarks/results/px4-small5-px4-wide-mocap-tuned.json (README "Flying
# real PX4").
px4_params:
  MPC_XY_P: 2.0
  MPC_XY_VEL_P_ACC: 5.0
  MPC_XY_VEL_I_ACC: 2.0
  MPC_Z_VEL_P_ACC: 6.0
controller:
  sta:
    xy: {k0: 1.75472, k1: 1.15202, k2: 0.031516}
    z: {k0: 0.699932, k1: 2.62935, k2: 0.0057151}
estimator:
  kind: kalman
  q: 0.24486
  sigma: 0.0035
