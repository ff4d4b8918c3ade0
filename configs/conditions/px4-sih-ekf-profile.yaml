# Condition preset for the shim: its PX4-calibrated profile (dynamics px4_sih + a GPS-aided
# inertial estimate) fitted to real PX4 v1.16 SIH flown with conditions/px4-sih-ekf.yaml's EKF2
# settings (EKF2_ACC_NOISE 1.0, EKF2_GYR_NOISE 0.1), so that a scenario flown on PX4 with those
# settings can be compared with the shim on one page:
#   fleet run configs/paper10-px4-wide.yaml --conditions configs/conditions/px4-sih-ekf-profile.yaml
# The defaults of `dynamics: {kind: px4_sih}` and `estimate_noise: {kind: ekf}` are the same kind
# of fit to PX4 with its default EKF2 settings.
#
# dynamics: fitted by tools/px4/fit_profile.py --wander zero_accel --recording
# tests/data/px4/responses-v1.16.0-sih-ekf.npz (4 runs of tools/px4/record_responses.py
# --conditions configs/conditions/px4-sih-ekf.yaml, 2026-12-16, load average 1.7-5.4). With EKF2
# told SIH's IMU noise the estimate's tilt bias drops from 0.256 to 0.023 m/s^2 sd, its heading
# error from 17.4 to 3.8 deg sd: 30 s of zero acceleration drift 1.9 m instead of 9.2 m. With the
# bias nearly gone the tilt's wander is what moves an acceleration-controlled follower, so it is
# fitted where the vehicle flies acceleration only (30 s of zero acceleration: 0.109 m/s^2,
# 1/e after 2.1 s) rather than in the position hold (0.085 m/s^2, 1.6 s), which the default
# profile uses. Flown through the recorded experiments (64 profile vehicles) against PX4's 4
# runs: v_north 3 s into 1 m/s^2 north 0.952 vs 0.940 m/s, at 6 s 0.059 vs 0.042; v_up at 1 s
# 0.628 vs 0.597 m/s; 30 s drift 1.73 vs 1.91 m (tests/test_px4_sih_profile.py).
#
# tau_xy_s / delay_xy_s: fitted by tools/px4/fit_profile.py --replay
# tests/data/px4/responses-v1.16.0-sih-ekf-replay.npz (tools/px4/record_responses.py --segments
# accel_replay: 6 followers' commands from ten-PX4 runs of paper10-px4-wide, 4 with gains tuned
# on this profile, 2 with the file's, flown open loop on one PX4; 2 runs, 2026-12-17, load
# 0.2-1.9). PX4's tilt answers ~0.16 s after the setpoint, then fast: a step fits the former
# 0.175 s lag as well, but the rough commands leave 0.15-0.27 m/s^2 of PX4's true acceleration
# unexplained by that lag and 0.06-0.17 by this dead time, the profile's own tilt wander being
# 0.09-0.16 (docs/px4-observations.md (p)). The steps and the holds above are unchanged by it
# (firm hold truth 0.143 / 0.083 / 0.209 m, was 0.142 / 0.083 / 0.209).
#
# estimate_noise: kind ins (sitl_shim.estimate.InsEstimate): the estimate dead-reckons what the
# attitude errors above do to the vehicle and learns it only from SIH's GPS (8 Hz, its own white
# noise), as EKF2 does. Its unknowns (the filter's effective acceleration noise, an
# accelerometer-bias error) are fitted by tools/px4/fit_profile.py --fit-ins to PX4's position
# holds in two recordings: the one above (PX4's default position gains) and
# tests/data/px4/responses-v1.16.0-sih-ekf-firm.npz (4 runs, 2026-12-17, load 0.2-1.1, also with
# conditions/px4-sih.yaml's gains MPC_XY_P 1.5, MPC_XY_VEL_P_ACC 3.0, MPC_XY_VEL_I_ACC 1.0,
# MPC_Z_P 1.5: the formation's). In that hold PX4's truth was 0.144 / 0.083 / 0.237 m RMS
# (E / N / U) off the setpoint, this profile's 0.142 / 0.083 / 0.209; with the default gains
# 0.171 / 0.109 / 0.225 and 0.188 / 0.115 / 0.240. The profile's former
# estimate (kind ekf, PX4's estimate - truth sizes, independent of the vehicle) had the same
# estimate error but held the truth 0.096 / 0.062 / 0.143 m: 25-40 % too tight, because the
# loop saw every motion the attitude errors caused (docs/px4-observations.md (o)).
# The sensors and the bearing noise are not touched; PX4 parameters in the scenario still apply.
dynamics:
  kind: px4_sih
  tau_xy_s: 0.02
  delay_xy_s: 0.16
  tau_z_s: 0.065
  drag_per_s: 0.985
  tilt_error_sd_m_s2: 0.109
  tilt_error_tau_s: 2.06
  tilt_bias_sd_m_s2: 0.023
  yaw_error_sd_deg: 3.8
  hover_bias_m_s2: 0.03
  hover_bias_sd_m_s2: 0.039
estimate_noise:
  kind: ins
  filter_acc_noise_m_s2: [4.0, 4.0, 1.5]
  acc_error_sd_m_s2: [0.2, 0.0, 0.1]
  acc_error_tau_s: [5.0, 1.0, 5.0]
