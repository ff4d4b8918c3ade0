"""``estimate_noise: {kind: ins}``: the shim's GPS-aided inertial estimate error
(``sitl_shim.estimate.InsEstimate``), pure and through a shim vehicle over MAVLink.

What it must do, and why (docs/px4-observations.md (o)): on PX4 the vehicle's attitude errors
move the truth while the EKF, which believes the accelerometer in its own wrong frame, misses
that motion until the GPS shows it; so in a position hold the truth wanders further from the
setpoint than the estimate does and (estimate − setpoint) anti-correlates with (estimate −
truth). An error process independent of the vehicle (``kind: ekf``) gets that sign wrong.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from formation.scenario import load_yaml
from formation.schema import InsEstimateNoise
from sitl_shim.estimate import InsEstimate, InsEstimateParams, steady_state_gain
from sitl_shim.px4_sih import Px4SihModel, Px4SihParams
from sitl_shim.server import default_vehicle_factory
from sitl_shim.vehicle import Vehicle
from tests.helpers import ROOT, SMALL5
from tests.helpers_mavlink import Driver, Link, setpoint

LPN = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
QUIET = {"imu_vrw_m_s": (0.0, 0.0, 0.0), "gps_pos_sd_m": (0.0, 0.0, 0.0)}
QUIET |= {"gps_vel_sd_m_s": (0.0, 0.0, 0.0)}


def test_the_schema_and_the_core_share_their_defaults() -> None:
    assert InsEstimateParams(**InsEstimateNoise().params()) == InsEstimateParams()


def test_without_gps_fixes_a_missed_acceleration_is_integrated_exactly() -> None:
    ins = InsEstimate(InsEstimateParams(gps_hz=1e-3, **QUIET), np.random.default_rng(1))
    for _ in range(300):  # 1.2 s at 250 Hz (predictions every 3 steps), 0.3 m/s² east and
        ins.step(0.004, (0.3, -0.2, 0.0))  # −0.2 north missed
    assert ins.vel_enu_m_s == pytest.approx([0.36, -0.24, 0.0], abs=1e-9)
    assert ins.pos_enu_m == pytest.approx([0.216, -0.144, 0.0], abs=1e-9)


def test_gps_fixes_bound_a_constant_missed_acceleration() -> None:
    ins = InsEstimate(InsEstimateParams(**QUIET), np.random.default_rng(1))
    trace = []
    for k in range(40 * 250):  # 40 s
        ins.step(0.004, (0.3, 0.0, 0.0))
        if k % 250 == 249:
            trace.append(ins.pos_enu_m[0])
    # dead-reckoned it would be 240 m off; the fixes hold it at a steady offset
    assert 0.0 < trace[-1] < 1.0
    assert trace[-1] == pytest.approx(trace[-10], abs=1e-3)


@pytest.mark.parametrize("scale", [0.6, 1.6])
def test_the_steady_state_gain_is_the_best_one_for_the_noises_it_assumes(scale: float) -> None:
    """The defining property of the Kalman gain: when the world's noises are the ones the
    filter assumes, any other gain (here scaled by 0.6 and 1.6) gives a larger error."""
    acc, pos, vel, dt_fix = 1.0, 0.9, 0.4, 0.125
    k = np.array(steady_state_gain(acc, pos, vel, dt_fix)).reshape(2, 2)

    def error_var(gain: np.ndarray) -> float:
        rng = np.random.default_rng(7)
        e = np.zeros(2)
        out = []
        for _ in range(40000):  # fixes; 12 predictions of 0.01 s between them
            for _ in range(round(dt_fix / 0.01)):
                e = np.array([e[0] + 0.01 * e[1], e[1] + acc * 0.01 * rng.standard_normal()])
            y = e - np.array([pos, vel]) * rng.standard_normal(2)
            e = e - gain @ y
            out.append(e[0])
        return float(np.var(out))

    assert error_var(k) < error_var(k * scale)
    assert all(0.0 < x < 1.0 for x in (k[0, 0], k[1, 1]))


def test_seeded_and_per_vehicle() -> None:
    def run(seed: int) -> list[float]:
        ins = InsEstimate(InsEstimateParams(), np.random.default_rng(seed))
        for _ in range(500):
            ins.step(0.004, (0.05, 0.0, 0.0))
        return [*ins.pos_enu_m.tolist(), *ins.vel_enu_m_s.tolist()]

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_a_fix_rate_or_output_lag_that_is_not_positive_is_refused() -> None:
    with pytest.raises(ValueError, match="gps_hz"):
        InsEstimate(InsEstimateParams(gps_hz=0.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="output_tau_s"):
        InsEstimate(InsEstimateParams(output_tau_s=-1.0), np.random.default_rng(0))


def test_the_output_follows_a_fix_smoothly_with_its_time_constant() -> None:
    """One fix pulls the filter's error at once; the reported error follows it with
    e^(−t/τ) (here one fix of a quiet filter carrying a 1 m error, τ 0.25 s)."""
    ins = InsEstimate(InsEstimateParams(gps_hz=1.0, **QUIET), np.random.default_rng(0))
    ins._ep = [1.0, 0.0, 0.0]  # the filter and its output 1 m off east, still
    ins._op = [1.0, 0.0, 0.0]
    for _ in range(84):  # to just past the first fix at 1 s (predictions of 12 ms)
        ins.step(0.012)
    k_pp = ins._k[0][0]
    assert ins._ep[0] == pytest.approx(1.0 - k_pp, abs=1e-3)
    at_fix = ins.pos_enu_m[0]
    for _ in range(21):  # 0.252 s later: (1 − e^(−1)) of the way to the filter's error
        ins.step(0.012)
    want = ins._ep[0] + (at_fix - ins._ep[0]) * math.exp(-0.252 / 0.25)
    assert ins.pos_enu_m[0] == pytest.approx(want, abs=2e-3)


def test_px4_sih_reports_what_its_attitude_errors_do_as_missed_acceleration() -> None:
    m = Px4SihModel(np.array([0.0, 0.0, 10.0]), Px4SihParams(yaw_error_sd_deg=0.0), seed=2)
    from sitl_shim.quadrotor import Limits, Reference

    m.step(Reference(acc_m_s2=np.array([0.0, 0.0, 0.0])), np.zeros(3), 0.004, Limits())
    e = m.tilt_error.value
    # believed − true: the tilt error the controller does not know it has
    assert m.missed_acc_enu_m_s2 == pytest.approx((e[0], e[1], 0.0), abs=1e-12)


def _hold() -> tuple[np.ndarray, np.ndarray]:
    """A shim vehicle (px4_sih, the px4-sih-ekf profile) holding a point in OFFBOARD for 60 s
    under the formation's position gains: (truth − setpoint, reported − truth) per sample."""
    profile = load_yaml(ROOT / "configs" / "conditions" / "px4-sih-ekf-profile.yaml")
    dyn = {k: v for k, v in profile["dynamics"].items() if k != "kind"}
    est = {k: v for k, v in profile["estimate_noise"].items() if k != "kind"}
    assert profile["estimate_noise"]["kind"] == "ins"
    v = Vehicle(
        0,
        [1.0, 2.0, 10.0],
        airborne=True,
        dynamics="px4_sih",
        sih_params=Px4SihParams(**dyn),
        estimate=InsEstimateParams(**InsEstimateNoise(**est).params()),
        params={"MPC_XY_P": 1.5, "MPC_XY_VEL_P_ACC": 3.0, "MPC_XY_VEL_I_ACC": 1.0, "MPC_Z_P": 1.5},
        seed=(3,),
    )
    link = Link()
    d = Driver(v, dt_s=0.004)
    d.start_stream(setpoint(link, 3576, pos_ned=(0.0, 0.0, -10.0)), hz=50.0)
    d.run(0.2)
    assert d.cmd(176, 1, 6, 0) == 0
    d.run(10.0)
    tv, err = [], []
    for _ in range(1500):  # 60 s
        d.run(0.04)
        lp = link.roundtrip_out(v.build(LPN, d.t_s))
        truth = v.snapshot().pos_enu_m
        tv.append(truth - np.array([1.0, 2.0, 10.0]))
        err.append(np.array([lp.y, lp.x, -lp.z]) + v.home_enu_m - truth)
    return np.array(tv), np.array(err)


def test_a_shim_hold_on_the_ins_estimate_anticorrelates_as_px4s_does() -> None:
    tv, e = _hold()
    c = tv + e  # estimate − setpoint: what PX4's position loop sees
    for i in range(3):
        corr = np.corrcoef(c[:, i], e[:, i])[0, 1]
        assert corr < -0.1, (i, corr)  # PX4: −0.43 / −0.29 / −0.70 (E / N / U)
    # the truth wanders further than the estimate does (PX4: 0.144 vs 0.103 m east)
    assert np.sqrt((tv[:, 0] ** 2).mean()) > np.sqrt((c[:, 0] ** 2).mean())
    # the reported error is smooth, as PX4's output predictor makes it (PX4: at most 1.6 cm
    # between 40 ms samples; the filter's own fixes jump by up to 8 cm)
    assert np.abs(np.diff(e, axis=0)).max() < 0.025


def test_a_scenario_selects_it_and_the_shim_builds_it() -> None:
    from formation.scenario import load_scenario

    sc = load_scenario(
        SMALL5,
        overrides=["dynamics={kind: px4_sih}", "estimate_noise={kind: ins, gps_hz: 5.0}"],
    )
    v = default_vehicle_factory(sc, sc.agents[0])
    assert isinstance(v, Vehicle) and isinstance(v.estimate, InsEstimate)
    assert v.estimate.params.gps_hz == 5.0
    assert math.isclose(1.0 / v.estimate.params.gps_hz, 0.2)
