"""The motion-capture feed for real PX4 (sitl_shim.mocap): the origin before the first vision
sample, the frame (scenario ENU → NED), the noise, and the scenario's rule on the origin."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from fleet.lab import simulate
from formation.errors import ConfigError
from formation.scenario import ScenarioError, load_scenario
from sitl_shim.mocap import ORIGIN_REPEATS, VISION_AFTER_S, MocapFeed
from sitl_shim.px4_params import ParamStore

ROOT = Path(__file__).resolve().parents[1]

QUAT = (0.9, 0.1, -0.2, 0.3)


def feed(noise_m: float = 0.0, noise_m_s: float = 0.0) -> MocapFeed:
    return MocapFeed(47.397742, 8.545594, 0.0, {3: 43}, noise_m, noise_m_s, seed=7)


def test_the_origin_comes_first_then_one_odometry_per_new_sample() -> None:
    f = feed()
    got: list[tuple[float, str]] = []
    for k in range(200):  # 50 Hz for 4 s, a new sample every step
        t = 100.0 + 0.02 * k
        for m in f.messages(3, t, t, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), QUAT):
            got.append((t, m.get_type()))
    origins = [t for t, k in got if k == "SET_GPS_GLOBAL_ORIGIN"]
    vision = [t for t, k in got if k == "ODOMETRY"]
    assert len(origins) == ORIGIN_REPEATS
    assert max(origins) < min(vision)  # EKF2 shifts its frame for an origin after the vision
    assert min(vision) == pytest.approx(100.0 + VISION_AFTER_S, abs=0.021)
    assert len(vision) == len({t for t in vision})  # one per sample
    # the same sample again is not sent again
    assert [m.get_type() for m in f.messages(3, 105.0, 103.98, (1, 2, 3), (0, 0, 0), QUAT)] == []


def test_the_vision_sample_is_the_truth_in_ned_as_vision_for_ekf2() -> None:
    f = feed()
    f.messages(3, 0.0, 0.0, (0, 0, 0), (0, 0, 0), QUAT)
    (m,) = [
        m
        for m in f.messages(3, 5.0, 5.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), QUAT)
        if m.get_type() == "ODOMETRY"
    ]
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -3.0))  # north, east, down
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.2, 0.1, -0.3))
    assert list(m.q) == pytest.approx(list(QUAT))
    # PX4 gives MOCAP-typed odometry to a topic EKF2 does not read
    assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
    assert m.frame_id == m.child_frame_id == mavlink.MAV_FRAME_LOCAL_NED
    assert math.isnan(m.pose_covariance[0])  # EKF2 takes its EKF2_EV*_NOISE parameters
    buf = m.pack(mavlink.MAVLink(None, 255, 197))  # packs as real MAVLink bytes
    assert mavlink.MAVLink(None).decode(bytearray(buf)).get_type() == "ODOMETRY"
    (o,) = [
        m
        for m in feed().messages(3, 0.0, 0.0, (0, 0, 0), (0, 0, 0), QUAT)
        if m.get_type() == "SET_GPS_GLOBAL_ORIGIN"
    ]
    assert (o.target_system, o.latitude, o.longitude, o.altitude) == (43, 473977420, 85455940, 0)


def test_the_noise_has_the_sd_it_is_given_and_is_seeded() -> None:
    def run() -> np.ndarray:
        f = feed(0.005, 0.02)
        rows = []
        for k in range(3000):
            t = 0.02 * k
            for m in f.messages(3, t, t, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), QUAT):
                if m.get_type() == "ODOMETRY":
                    rows.append((m.x - 2.0, m.y - 1.0, m.z + 3.0, m.vx, m.vy, m.vz))
        return np.array(rows)

    a = run()
    sd = a.std(axis=0)
    assert sd[:3] == pytest.approx([0.005] * 3, rel=0.1)
    assert sd[3:] == pytest.approx([0.02] * 3, rel=0.1)
    assert np.abs(a.mean(axis=0)[:3]).max() < 0.001
    assert np.array_equal(a, run())


def test_the_scenario_needs_an_origin_on_the_floor_for_mocap() -> None:
    sc = load_scenario(
        "configs/small5-px4-wide.yaml", conditions=["configs/conditions/px4-sih-mocap.yaml"]
    )
    assert sc.mocap is not None and sc.origin is not None and sc.origin.alt_m == 0
    assert sc.px4_params["EKF2_GPS_CTRL"] == 0 and sc.px4_params["EKF2_EV_CTRL"] == 15
    with pytest.raises(ScenarioError, match=r"mocap: needs the scenario's origin.*488"):
        load_scenario(
            "configs/small5-px4-wide.yaml",
            [
                "mocap={noise_m: 0.005}",
                "origin={lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488}",
            ],
        )
    with pytest.raises(ScenarioError, match=r"mocap: .*got no origin"):
        load_scenario("configs/small5-px4-wide.yaml", ["mocap={noise_m: 0.005}"])
    with pytest.raises(ScenarioError, match=r"mocap.noise_m"):
        load_scenario(
            "configs/small5-px4-wide.yaml",
            ["mocap={noise_m: -1}"],
            conditions=["configs/conditions/px4-sih-mocap.yaml"],
        )


def test_a_slow_feed_is_reported_per_vehicle() -> None:
    """Ten PX4s on a 2-core host got their vision at 8 Hz and EKF2 refused to arm; the shim
    says so (per vehicle, over a window), and not while the feed is only starting."""
    f = MocapFeed(47.4, 8.5, 0.0, {1: 41, 2: 42}, 0.0, 0.0)
    reports = {}
    for k in range(751):  # 15 s at 50 Hz: vehicle 1 gets every sample, vehicle 2 every 5th
        t = k * 0.02
        f.messages(1, t, t, (0, 0, 0), (0, 0, 0), QUAT)
        if k % 5 == 0:
            f.messages(2, t, t, (0, 0, 0), (0, 0, 0), QUAT)
        if k % 250 == 0:
            reports[round(t)] = f.slow(t)
    # 0 s: the window starts; 5 s: it began before the vision (1.5 s in); 10 s and 15 s: 2 is slow
    assert reports[0] == {} and reports[5] == {}
    assert list(reports[10]) == [2] and reports[10][2] == pytest.approx(10.0, rel=0.05)
    assert list(reports[15]) == [2]
    assert f.stats["slow_reports"] == 2


def test_the_mocap_overlay_flies_the_lab_on_its_profile() -> None:
    """The tune command in configs/control/small5-px4-wide-mocap.yaml's header works: the lab
    accepts the overlay's PX4 parameters (the attitude gains included, which the shim stores
    and its dynamics do not read) and the formation converges on the profile."""
    sc = load_scenario(
        ROOT / "configs" / "small5-px4-wide.yaml",
        ["duration_s=8", "metric_window_s=[6, 8]", "dynamics.delay_xy_s=0.10"],
        conditions=[
            ROOT / "configs" / "conditions" / "px4-sih-mocap-profile.yaml",
            ROOT / "configs" / "control" / "small5-px4-wide-mocap.yaml",
        ],
    )
    assert sc.px4_params["MC_ROLL_P"] == sc.px4_params["MC_PITCH_P"] == 12.0
    r = simulate(sc, "sta")
    assert float(np.median(r.e_m[-20:])) < 0.5 * float(r.e_m[0]), r.e_m[[0, -1]]


def test_the_lab_takes_the_mocap_preset_so_a_px4_run_reports_beside_it() -> None:
    """``fleet run --autopilot px4-sih`` reports its flight next to the lab's: the lab must take
    the preset's EKF2 parameters, which only PX4 reads (the shim stores them). Its
    EKF2_EVA_NOISE 0.02 is below PX4's documented 0.05 and kept, as PX4 keeps it; a parameter
    the shim reads is still refused outside its range, naming it."""
    sc = load_scenario(
        ROOT / "configs" / "small5-px4-wide.yaml",
        ["duration_s=2", "metric_window_s=[1, 2]"],
        conditions=[ROOT / "configs" / "conditions" / "px4-sih-mocap.yaml"],
    )
    assert sc.px4_params["EKF2_EVA_NOISE"] == 0.02 and sc.px4_params["EKF2_GPS_CTRL"] == 0
    r = simulate(sc, "sta")
    assert np.isfinite(r.e_m).all()
    bad = load_scenario(ROOT / "configs" / "small5-px4-wide.yaml", ["px4_params.MPC_XY_P=9"])
    with pytest.raises(ConfigError, match=r"params\.MPC_XY_P: 9 outside \[0, 2\]"):
        ParamStore(dict(bad.px4_params))
    assert ParamStore({"EKF2_EVA_NOISE": 0.02}).raw("EKF2_EVA_NOISE") == 0.02
