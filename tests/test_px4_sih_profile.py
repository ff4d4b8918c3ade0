"""The ``px4_sih`` dynamics profile against the committed recordings of real PX4 v1.16 SIH:
``tests/data/px4/responses-v1.16.0.npz`` (4 runs, PX4's default EKF2 settings) against the
profile's defaults, and ``responses-v1.16.0-sih-ekf.npz`` (4 runs, EKF2 told SIH's IMU noise by
``configs/conditions/px4-sih-ekf.yaml``) against ``configs/conditions/px4-sih-ekf-profile.yaml``.
For each, the fit script reproduces the profile's numbers (dynamics and estimate noise), and the
profile's step responses match the recording's.

How the responses are compared (``tools/px4/fit_profile.py``): each experiment is flown by 32
profile vehicles in antithetic pairs (a seed and its mirror image, so their random attitude
and thrust errors cancel in the mean), started like the recorded runs from a position hold with
the recorded runs' initial velocities. The profile's **mean** is compared with the recording's
mean over its 4 runs:

- v_north 3 s after 1 m/s² north began: within 20 % of the recorded mean (0.885 m/s).
- v_north at 6 s (3 s after the command returned to 0): PX4's values scatter ±0.31 m/s around a
  mean near zero (−0.11), so 20 % *of that value* would be a window of ±0.02 m/s, narrower than
  the recording's own standard error (0.16 m/s). We take 20 % of the step instead: the
  difference of the means within 20 % of the recorded 3 s value (0.18 m/s); and the profile's
  mean within two standard errors of the recorded mean. (The profile is ~0.17 m/s above PX4
  here: PX4's tilt estimate shifts after the manoeuvre, which the profile does not model.)
- v_up 1 s and 2 s after 1 m/s² up began: within 30 % of the recorded means.
- zero acceleration for 30 s: the mean horizontal drift within 30 % of PX4's (9.2 m) and the
  mean height change within the recorded runs' range (it sinks).
- the spread: the profile's run-to-run sd of v_north at 3 s inside the 95 % confidence interval
  of a standard deviation estimated from 4 runs, 0.57-3.7x the recorded one (chi-square with 3
  degrees of freedom: sqrt(3/9.348) and sqrt(3/0.2158)). Measured 1.3x (default EKF2) and 2.0x
  (px4-sih-ekf, whose 4 runs scatter only 0.040 m/s).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from formation.scenario import load_yaml
from formation.schema import EkfEstimateNoise
from sitl_shim.estimate import EstimateErrorParams
from sitl_shim.px4_sih import Px4SihModel, Px4SihParams
from sitl_shim.quadrotor import Limits, Reference
from tools.px4.fit_profile import (
    RECORDING,
    fit,
    fly,
    hold_numbers,
    north_step,
    profile_from_conditions,
    profile_numbers,
    recorded_hold,
    recorded_initial_velocities,
    recorded_numbers,
)

ROOT = Path(__file__).resolve().parents[1]
#: the 95 % confidence interval of a true sd, as multiples of the sd of 4 samples
SD_CI_4_RUNS = (math.sqrt(3 / 9.348), math.sqrt(3 / 0.2158))
SIH_EKF_PROFILE = load_yaml(ROOT / "configs" / "conditions" / "px4-sih-ekf-profile.yaml")
#: recording → (the profile's dynamics parameters, its estimate-noise parameters, the segment
#: its tilt wander is fitted in: the hover for the default profile, zero acceleration for
#: px4-sih-ekf's, whose per-boot tilt bias is nearly gone so the wander drives the followers)
#: and the recording of formation commands flown open loop its lag and dead time come from
Case = tuple[Path, dict[str, Any], dict[str, Any], str, Path | None]
REPLAY = RECORDING.with_name("responses-v1.16.0-sih-ekf-replay.npz")
CASES: dict[str, Case] = {
    "default-ekf2": (RECORDING, {}, {}, "ekf_hover", None),
    "px4-sih-ekf": (
        RECORDING.with_name("responses-v1.16.0-sih-ekf.npz"),
        {k: v for k, v in SIH_EKF_PROFILE["dynamics"].items() if k != "kind"},
        dict(SIH_EKF_PROFILE["estimate_noise"]),
        "zero_accel",
        REPLAY,
    ),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request: pytest.FixtureRequest) -> Case:
    return CASES[request.param]


@pytest.fixture(scope="module")
def recorded(case: Case) -> dict[str, dict[str, float]]:
    return recorded_numbers(case[0])


@pytest.fixture(scope="module")
def flown(case: Case) -> dict[str, dict[str, float]]:
    path, dyn, _, _, _ = case
    v0 = recorded_initial_velocities(path)
    params = Px4SihParams(**dyn)
    out = profile_numbers(params, seeds=32, v0=v0, experiments=("north", "up"))
    out |= profile_numbers(params, seeds=64, v0=v0, experiments=("zero",))
    return out


def test_the_fit_script_reproduces_the_profile(case: Case) -> None:
    path, dyn, est, wander, replay = case
    f = fit(path, wander, replay)
    profile = Px4SihParams(**dyn)
    for name, value in f["params"].items():
        assert getattr(profile, name) == pytest.approx(value, rel=0.02, abs=1e-3), name
    assert f["thrust_gain"] == pytest.approx(1.0, abs=0.05)  # truth: v̇ = g·tilt − k·v
    if est.get("kind", "ekf") == "ekf":  # (an ins estimate is fitted to holds: below)
        noise = EkfEstimateNoise(**{k: v for k, v in est.items() if k != "kind"})
        for name, value in f["estimate_noise"].items():
            assert getattr(noise, name) == pytest.approx(value, rel=0.02, abs=0.011), name


def test_velocity_at_3_and_6_s_within_20_percent(
    recorded: dict[str, dict[str, float]], flown: dict[str, dict[str, float]]
) -> None:
    r3, r6 = recorded["v_north_3s"], recorded["v_north_6s"]
    m3, m6 = flown["v_north_3s"]["mean"], flown["v_north_6s"]["mean"]
    assert m3 == pytest.approx(r3["mean"], rel=0.20), (m3, r3)
    assert abs(m6 - r6["mean"]) <= 0.20 * r3["mean"], (m6, r6)
    assert abs(m6 - r6["mean"]) <= 2 * r6["sd"] / math.sqrt(4), (m6, r6)
    sd3 = flown["v_north_3s"]["sd"]
    assert SD_CI_4_RUNS[0] * r3["sd"] <= sd3 <= SD_CI_4_RUNS[1] * r3["sd"], (sd3, r3)


def test_vertical_response_within_30_percent(
    recorded: dict[str, dict[str, float]], flown: dict[str, dict[str, float]]
) -> None:
    for key in ("v_up_1s", "v_up_2s"):
        assert flown[key]["mean"] == pytest.approx(recorded[key]["mean"], rel=0.30), key


def test_zero_acceleration_drifts_as_px4_does(
    recorded: dict[str, dict[str, float]], flown: dict[str, dict[str, float]]
) -> None:
    h, up = recorded["drift_h_30s"], recorded["drift_up_30s"]
    assert flown["drift_h_30s"]["mean"] == pytest.approx(h["mean"], rel=0.30)
    assert up["min"] <= flown["drift_up_30s"]["mean"] <= up["max"]


def test_noiseless_step_response_is_drag_and_lag_exactly() -> None:
    """Without its random errors the profile is the lag x' = (u − x)/τ feeding v' = x − k v:
    v(t) = (1/k)·[1 − (e^(−kt) − kτ·e^(−t/τ)) / (1 − kτ)] for a unit step from rest."""
    p = Px4SihParams().noiseless
    r = fly(p, 0, north_step, 3.0, dt_s=0.001, sample_at=(1.0, 3.0))
    k, tau = p.drag_per_s, p.tau_xy_s
    for t in (1.0, 3.0):
        want = (1 - (math.exp(-k * t) - k * tau * math.exp(-t / tau)) / (1 - k * tau)) / k
        assert r[t][1][1] == pytest.approx(want, abs=2e-3)
        assert r[t][1][0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("dt_s", [0.001, 0.004, 0.01])
def test_a_dead_time_shifts_that_response_by_itself(dt_s: float) -> None:
    """With ``delay_xy_s`` the horizontal answer is the same curve ``delay_xy_s`` later (at
    every step size the shim and the fits use), and nothing moves before it."""
    from dataclasses import replace

    d = 0.16
    p = replace(Px4SihParams().noiseless, tau_xy_s=0.02, delay_xy_s=d)
    r = fly(p, 0, north_step, 3.0 + d, dt_s=dt_s, sample_at=(d - 0.02, 1.0 + d, 3.0 + d))
    k, tau = p.drag_per_s, p.tau_xy_s
    assert r[d - 0.02][1][1] == pytest.approx(0.0, abs=1e-12)
    for t in (1.0, 3.0):
        want = (1 - (math.exp(-k * t) - k * tau * math.exp(-t / tau)) / (1 - k * tau)) / k
        assert r[t + d][1][1] == pytest.approx(want, abs=max(2e-3, 2 * dt_s))
    with pytest.raises(ValueError, match="delay_xy_s"):
        Px4SihParams(delay_xy_s=-0.1)


def test_errors_are_seeded_per_vehicle_and_mirrored() -> None:
    a = Px4SihModel(np.zeros(3), seed=(3, 1))
    b = Px4SihModel(np.zeros(3), seed=(3, 1))
    c = Px4SihModel(np.zeros(3), seed=(3, 2))
    m = Px4SihModel(np.zeros(3), seed=(3, 1), mirror=True)
    assert a.yaw_error_rad == b.yaw_error_rad != c.yaw_error_rad
    assert m.yaw_error_rad == -a.yaw_error_rad
    assert m.tilt_error.value == pytest.approx(-a.tilt_error.value)
    ref, lim = Reference(acc_m_s2=np.zeros(3)), Limits()
    for _ in range(100):
        a.step(ref, np.zeros(3), 0.01, lim)
        m.step(ref, np.zeros(3), 0.01, lim)
    assert m.tilt_error.value == pytest.approx(-a.tilt_error.value)


#: the position holds the px4-sih-ekf profile's estimate is fitted to: PX4 with px4-sih-ekf's
#: EKF2 settings and its default position gains, and with the formation's (px4-sih.yaml)
HOLD_RECORDINGS = ("responses-v1.16.0-sih-ekf.npz", "responses-v1.16.0-sih-ekf-firm.npz")


@pytest.mark.parametrize("name", HOLD_RECORDINGS)
def test_the_px4_sih_ekf_profile_holds_a_point_as_px4_does(name: str) -> None:
    """The shim's hold against PX4's, per ENU axis (8 profile vehicles, 60 s each, the loop
    closed on the estimate with the recording's PX4 gains; PX4: mean of 4 runs). What a
    companion and a bearing sensor see: truth − setpoint within 20 %, estimate − truth within
    20 %, estimate − setpoint and the velocity error within 30 %; and the sign PX4 shows for
    the correlation of estimate − setpoint with estimate − truth (negative on every axis: the
    truth moves in ways the estimate misses). The ``ekf`` kind of the profile before, with
    PX4's own estimate − truth sizes, held 25–40 % too tight in truth with that correlation
    positive (docs/px4-observations.md (o))."""
    rec, lim = recorded_hold(RECORDING.with_name(name))
    dyn, est = profile_from_conditions(ROOT / "configs" / "conditions" / "px4-sih-ekf-profile.yaml")
    flown = hold_numbers(dyn, est, lim, seeds=8)
    tol = {"truth_vs_sp": 0.20, "est_minus_truth": 0.20, "est_vs_sp": 0.30, "vel_err": 0.30}
    for key, rel in tol.items():
        for axis in range(3):
            want, got = rec[key]["mean"][axis], flown[key]["mean"][axis]
            assert got == pytest.approx(want, rel=rel), (key, "ENU"[axis], got, want)
    for axis in range(3):
        assert rec["corr_est_sp_err"]["mean"][axis] < 0
        assert flown["corr_est_sp_err"]["mean"][axis] < 0, ("ENU"[axis], flown["corr_est_sp_err"])


def test_the_former_independent_estimate_error_fails_that_check() -> None:
    """The same profile with the estimate it had before (``kind: ekf``, PX4's own estimate −
    truth sizes and times, independent of the vehicle): the hold test above would catch it,
    the truth 25–40 % too tight and the correlation positive (what the ins kind fixes)."""
    rec, lim = recorded_hold(RECORDING.with_name("responses-v1.16.0-sih-ekf-firm.npz"))
    dyn, _ = profile_from_conditions(ROOT / "configs" / "conditions" / "px4-sih-ekf-profile.yaml")
    former = EstimateErrorParams(
        pos_sd_m=(0.06, 0.05, 0.12),
        pos_tau_s=(1.2, 1.9, 3.4),
        vel_sd_m_s=(0.13, 0.06, 0.11),
        vel_tau_s=(1.1, 1.7, 2.2),
    )
    flown = hold_numbers(dyn, former, lim, seeds=8)
    for axis in range(3):
        want, got = rec["est_minus_truth"]["mean"][axis], flown["est_minus_truth"]["mean"][axis]
        assert got == pytest.approx(want, rel=0.30)  # the estimate error itself is PX4's
        want, got = rec["truth_vs_sp"]["mean"][axis], flown["truth_vs_sp"]["mean"][axis]
        assert got < 0.8 * want, ("ENU"[axis], got, want)
        assert flown["corr_est_sp_err"]["mean"][axis] > 0


def _replay_rows(tmp_path: Path, **dynamics: float) -> list[dict[str, Any]]:
    """The replay recording's segments against px4-sih-ekf-profile.yaml with ``dynamics``
    changed: PX4's and the profile's unexplained acceleration on the same commands."""
    from tools.px4.follower_residual import replay_residuals

    doc = dict(SIH_EKF_PROFILE)
    doc["dynamics"] = {**doc["dynamics"], **dynamics}
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(doc))
    return replay_residuals(REPLAY, path, seeds=4)


def test_the_profile_explains_what_px4_does_with_formation_commands(tmp_path: Path) -> None:
    """Followers' commands from ten-PX4 formation runs (the file's gains and gains tuned on the
    profile, 0.2-1.4 m/s² RMS), flown open loop on one PX4 (the replay recording): with its
    lag and dead time, the profile leaves as much of PX4's true acceleration unexplained as
    of its own vehicles' (the tilt wander), on gentle and rough commands alike."""
    rows = _replay_rows(tmp_path)
    assert len(rows) == 12
    for r in rows:
        for axis in range(2):
            assert r["px4"][axis] < 1.3 * r["profile"][axis], (r["source"], r["id"], axis, r)


def test_a_lag_without_the_dead_time_does_not(tmp_path: Path) -> None:
    """The profile's former plant, a 0.175 s lag fitted to a step, fails that on the rough
    commands (PX4 ~2x the profile): why gains tuned on it did not carry over to PX4."""
    rows = _replay_rows(tmp_path, tau_xy_s=0.175, delay_xy_s=0.0)
    rough = [r for r in rows if min(r["cmd_rms"]) > 0.5]
    assert len(rough) == 8
    ratio = np.mean([r["px4"][a] / r["profile"][a] for r in rough for a in range(2)])
    assert ratio > 1.5, ratio
