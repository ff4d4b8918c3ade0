# Condition preset: PX4's EKF2 told how noisy SIH's IMU is, for flying real PX4 v1.16 SITL + SIH.
# PX4 v1.16's SIH adds white noise to every IMU sample (250 Hz) while the motors run:
# accelerometer sd 0.5 / 1.7 / 1.4 m/s^2 and gyro sd 0.14 / 0.07 / 0.03 rad/s (body x/y/z),
# while EKF2 assumes 0.35 m/s^2 (EKF2_ACC_NOISE) and 0.015 rad/s (EKF2_GYR_NOISE); the simulated
# GPS reports eph 0.9 m / sacc 0.4 m/s (its true noise: 0.2 m, 0.13 m east, 0.5 m up, white) and
# EKF2 takes the larger of that and EKF2_GPS_P_NOISE, so no parameter makes it trust the GPS
# more. Over-trusting the IMU, each boot's EKF dead-reckons a new slow wander: in a 40 s hover
# the estimate was 0.12-0.21 m (east) / 0.06-0.14 m (north) / 0.21-0.40 m (up) sd off the truth,
# with means up to 0.16 m / 0.2 m, and its yaw -6.6..+15.8 deg off (5 boots). With the two
# parameters at their maxima (still below SIH's noise): 0.04-0.07 / 0.03-0.05 / 0.10-0.15 m sd,
# means within 0.06 m, yaw -3.1..+2.7 deg (4 boots; docs/px4-observations.md (n)). The sensors
# stay PX4's defaults; only the estimator's model of them changes, as one tunes EKF2 to a real
# IMU. The shim accepts and ignores both (it has no EKF).
px4_params: {EKF2_ACC_NOISE: 1.0, EKF2_GYR_NOISE: 0.1}
