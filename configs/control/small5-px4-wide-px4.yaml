# STA gains and estimator q for configs/small5-px4-wide.yaml on real PX4 v1.16 SIH with
# conditions/px4-sih-ekf.yaml's EKF2: an overlay (apply with --conditions). Found by fleet tune in
# the lab on the shim's PX4-calibrated profile with PX4's 0.16 s tilt dead time
# (configs/conditions/px4-sih-ekf-profile.yaml, docs/px4-observations.md (p)):
#   fleet tune configs/small5-px4-wide.yaml --conditions configs/conditions/px4-sih-ekf-profile.yaml \
#       --set duration_s=30 --set "metric_window_s=[15, 30]" --seeds 3 --budget 120 --jobs 2
# lab 0.0364 -> 0.0301 (median of 3 seeds). On PX4 (fleet run configs/small5-px4-wide.yaml
# --autopilot px4-sih --hold-before-start 10 --duration 30 --set "metric_window_s=[15, 30]"),
# 8 boots each, alternated with the file's gains on 2026-12-17: e_m median 0.0220-0.0367 (mean
# 0.0314) against 0.0322-0.0502 (mean 0.0410), lower in each of the 8 pairs; 0.004-0.016 above
# the leader floor against 0.012-0.027; min separation 1.96 m;
# benchmarks/results/px4-small5-px4-wide-tuned-on-delay-profile.json. Not yet the file's own
# gains: the file's figures (README, the CI formation) were measured with its gains.
controller:
  sta:
    xy:
      k0: 1.08776
      k1: 1.45385
      k2: 0.0204892
    z:
      k0: 0.507431
      k1: 1.36463
      k2: 0.00809344
estimator:
  kind: kalman
  q: 0.0800886
