"""Real PX4 v1.16 SITL + SIH positioned by motion capture (``sitl_shim.mocap``,
``configs/conditions/px4-sih-mocap.yaml``) instead of GPS: the binary takes the feed, and a
formation flies on it through ``fleet run --autopilot px4-sih`` (skipped, with that reason,
only where ``PX4_SIH_DIR`` / ``../shared/px4`` is missing)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from fleet.px4 import FLEET_PARAMS, Px4Sih, home_of, poll_links
from formation.scenario import load_scenario
from sitl_shim.external import TruthTracker
from sitl_shim.mocap import MocapFeed
from tests.helpers import ROOT
from tests.test_px4_fleet import NEEDS_PX4, PX4_DIR, _stalled_s, assert_px4s_stopped, fly_px4_fleet

pytestmark = pytest.mark.integration

SCENARIO = ROOT / "configs" / "small5-px4-wide.yaml"
MOCAP = ROOT / "configs" / "conditions" / "px4-sih-mocap.yaml"
MOCAP_GAINS = ROOT / "configs" / "control" / "small5-px4-wide-mocap.yaml"


@NEEDS_PX4
def test_px4_aligns_on_the_mocap_feed_and_its_estimate_is_the_room_frame() -> None:
    """One PX4 booted with the preset's EKF2 settings, 3 m east and 2 m north of the room's
    origin: it gets ready for takeoff only once the feed comes (no GPS, baro or magnetometer
    fused), reports the room's origin as its EKF origin, and its LOCAL_POSITION_NED is the
    vehicle's place in the room (the shared mocap frame) to within 3 cm of SIH's truth."""
    sc = load_scenario(SCENARIO, conditions=[MOCAP])
    o, m = sc.origin, sc.mocap
    assert o is not None and m is not None
    tracker = TruthTracker(o.lat_deg, o.lon_deg, o.alt_m)
    params = {**FLEET_PARAMS, **sc.px4_params}
    with Px4Sih(
        home=home_of((o.lat_deg, o.lon_deg, o.alt_m), 3.0, 2.0),  # type: ignore[arg-type]
        params=params,
        ready_timeout_s=None,
        px4_dir=PX4_DIR,
    ) as px4:
        px4.wait_console("Startup script returned successfully", 60.0)
        feed = MocapFeed(o.lat_deg, o.lon_deg, o.alt_m, {1: px4.ports.sysid}, m.noise_m, 0.02)
        sih, onboard = px4.sih_link(keep=False), px4.onboard_link(keep=False)
        est: list[tuple[float, float, float, float]] = []
        origins: list[tuple[int, int, int]] = []

        def on_sih(r: object) -> None:
            tracker.on_message(1, r.msg, time.time())  # type: ignore[attr-defined]

        def on_onboard(r: object) -> None:
            msg = r.msg  # type: ignore[attr-defined]
            if msg.get_type() == "LOCAL_POSITION_NED":
                est.append((time.time(), msg.x, msg.y, msg.z))
            elif msg.get_type() == "GPS_GLOBAL_ORIGIN":
                origins.append((msg.latitude, msg.longitude, msg.altitude))

        sih.on_message, onboard.on_message = on_sih, on_onboard
        rate = mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
        sih.command_long(px4.ports.sysid, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, rate, 20_000)
        time.sleep(3.0)  # booted, no feed yet: not ready
        poll_links([sih, onboard], 0.0)
        assert "Ready for takeoff" not in px4.console()
        t_feed, ready_at, deadline = time.time(), math.nan, time.time() + 40.0
        while time.time() < deadline:
            poll_links([sih, onboard], 0.01)
            s = tracker.sample(1)
            if s is not None:
                for msg in feed.messages(1, time.time(), s.t_s, s.pos, s.vel, s.quat):
                    sih.send(msg)
            if math.isnan(ready_at) and "Ready for takeoff" in px4.console():
                ready_at = time.time()
                onboard.command_long(
                    px4.ports.sysid,
                    mav2.MAV_CMD_REQUEST_MESSAGE,
                    mav2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                )
            if not math.isnan(ready_at) and time.time() > ready_at + 5.0:
                break
        assert not math.isnan(ready_at), px4.console()[-3000:]
        assert ready_at - t_feed < 30.0
        assert origins and origins[-1] == (round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), 0)
        s = tracker.sample(1)
        assert s is not None
        # on the ground 3 m east, 2 m north of the room's origin (PX4 keeps the home as float32:
        # within ~0.2 m), and the estimate there to a few cm
        assert s.pos[:2] == pytest.approx([3.0, 2.0], abs=0.3)
        last = np.array([e[1:] for e in est if e[0] > ready_at + 1.0])
        assert len(last) > 20
        n, e, d = np.median(last, axis=0)
        assert (e, n, -d) == pytest.approx(tuple(float(x) for x in s.pos), abs=0.03), (n, e, d)
        assert feed.stats["origin"] == 3 and feed.stats["vision"] > 100


@pytest.fixture(scope="module")
def mocap_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str, int]]:
    out = tmp_path_factory.mktemp("px4mocap") / "run"
    yield fly_px4_fleet(out, SCENARIO, "--conditions", str(MOCAP), "--conditions", str(MOCAP_GAINS))


@NEEDS_PX4
def test_a_px4_formation_on_motion_capture_converges_below_the_gps_floor(
    mocap_run: tuple[Path, str, int],
) -> None:
    """small5-px4-wide on five PX4s positioned by the mocap feed, with the gains and PX4
    position gains of ``configs/control/small5-px4-wide-mocap.yaml``: the whole flight
    (takeoff, form-up, 10 s hold, 30 s of formation) through the fleet launcher, which waits
    for the PX4s to align until the shim feeds them. The leaders fly their line on it (EKF2's
    output predictor tight), so the leader floor falls far below every GPS boot's, the holds
    tighten, and the formation converges to within 0.015 of that floor; every PX4 is stopped."""
    out, full_log, rc = mocap_run
    log = full_log[-4000:]
    summary = json.loads((out / "summary.json").read_text())
    assert rc == 0 and summary["complete"], log
    assert "PX4s ready on motion capture" in full_log, log
    assert not summary["failed"], (summary["failed"], _stalled_s(out))
    s, floor = summary["sta"], summary["leader_floor"]["sta"]
    hold = summary["stack"]["sta"]["hold"]
    why = (s["table_ii"], floor, hold, _stalled_s(out))
    assert s["min_separation_m"] >= 0.5 and hold["min_separation_m"] >= 0.5, why
    assert floor["median"] <= MOCAP_FLOOR_MAX, why
    assert hold["est_rms_m"] <= MOCAP_HOLD_MAX_M, why
    for vid, h in hold["vehicles"].items():
        assert h["truth_rms_m"] <= MOCAP_HOLD_MAX_M, (vid, h)
    assert s["table_ii"]["median"] <= floor["median"] + MOCAP_ABOVE_FLOOR, why
    assert not s["diverged"], why
    assert_px4s_stopped(full_log, 5)


# Twelve boots of this test's configuration (2026-12-17, load average 2.8-11.6;
# benchmarks/results/px4-small5-px4-wide-mocap-preset.json), min .. max: e_m median over
# [15, 30] s 0.0082 .. 0.0113, leader floor 0.0022 .. 0.0045 (every GPS boot: 0.010 .. 0.032), so
# 0.0055 .. 0.0069 above it; the hold 0.037 .. 0.044 m RMS by the estimate, at most 0.052 m in
# truth (GPS: 0.13 .. 0.16 and 0.37 m); min separation 2.10 m in the formation, 1.48 m before it;
# 77 .. 81 s of wall time per run. With EKF2's output predictor at PX4's defaults (9 boots:
# 0.0111 .. 0.0148, floor 0.0045 .. 0.0081, truth up to 0.083 m) the floor bound fails in most
# boots. The bounds leave room for a loaded CI machine.
MOCAP_FLOOR_MAX = 0.006
MOCAP_HOLD_MAX_M = 0.1
MOCAP_ABOVE_FLOOR = 0.015
