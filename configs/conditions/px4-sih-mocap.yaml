# Condition preset: real PX4 v1.16 SITL + SIH positioned by motion capture instead of GPS, as a
# formation lab flies indoors. With `fleet run --autopilot px4-sih` the shim sends each vehicle's
# SIH truth to its PX4 as external vision (MAVLink ODOMETRY, 50 Hz, with `mocap`'s white noise:
# 5 mm, 0.02 m/s per axis; sitl_shim/mocap.py) and EKF2 fuses it instead of GPS, baro and
# magnetometer: vision position, velocity and yaw (EKF2_EV_CTRL 15), vision as the height
# reference (EKF2_HGT_REF 3), with the noise it is told (EKF2_EV_NOISE_MD 1: EKF2_EVP_NOISE
# 0.01 m, EKF2_EVV_NOISE 0.05 m/s, EKF2_EVA_NOISE 0.02 rad). EKF2's output predictor (what the
# position loop flies) follows the filter tightly (EKF2_TAU_POS 0.1 s, its minimum; EKF2_TAU_VEL
# 0.05 s; both 0.25 by default): left at the defaults it integrates SIH's noisy accelerometer
# between corrections, and its estimate wandered 1-2.7 cm per axis off the truth (0.5 s
# correlation time) under this 5 mm feed (docs/px4-observations.md (s)).
#   fleet run configs/small5-px4-wide.yaml --autopilot px4-sih --px4 ../shared/px4 \
#       --conditions configs/conditions/px4-sih-mocap.yaml
# The room: PX4's default home latitude/longitude, its floor at 0 m AMSL (PX4's EKF2 keeps its
# height when the origin is set, so an origin altitude other than the vision heights' becomes a
# height bias; docs/px4-observations.md (q)). One vehicle's position hold with it: estimate -
# truth 0.01 / 0.03 / 0.02 m sd (N / E / D), the truth 0.03 / 0.07 / 0.03 m sd about its mean,
# against 0.06 / 0.05 / 0.17 m and 0.14 / 0.08 / 0.24 m RMS on GPS (conditions/px4-sih-ekf.yaml).
# The shim's own vehicles ignore `mocap` and these parameters.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 0.0}
mocap: {noise_m: 0.005, noise_m_s: 0.02}
px4_params:
  EKF2_GPS_CTRL: 0
  EKF2_BARO_CTRL: 0
  EKF2_MAG_TYPE: 5
  COM_ARM_MAG_STR: 0
  EKF2_EV_CTRL: 15
  EKF2_HGT_REF: 3
  EKF2_EV_DELAY: 0
  EKF2_EV_NOISE_MD: 1
  EKF2_EVP_NOISE: 0.01
  EKF2_EVV_NOISE: 0.05
  EKF2_EVA_NOISE: 0.02
  EKF2_TAU_POS: 0.1
  EKF2_TAU_VEL: 0.05
