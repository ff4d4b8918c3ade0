"""The companion asks its autopilot for only the telemetry it reads (companion.streams):
MAV_CMD_SET_MESSAGE_INTERVAL, one at a time, each retried until acknowledged, again after a
reboot; the shim's PX4-like vehicle then stops the unread streams and the flight is the same."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav2

from companion.config import companion_config
from companion.payloads import encode_bearings
from companion.session import Phase
from companion.streams import (
    MAV_CMD_SET_MESSAGE_INTERVAL,
    UNUSED_OFF,
    StreamPlan,
    interval_us,
    stream_rates,
)
from formation.scenario import Scenario, load_scenario
from tests.test_companion_core import Pair

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper10.yaml"
ATT_Q = mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario(PAPER)


def test_plan_sends_one_at_a_time_retries_gives_up_and_restarts() -> None:
    p = StreamPlan({30: 0.0, 105: 0.0, 33: 5.0}, retry_s=1.0, max_attempts=2)
    assert p.due(0.0) is None and not p.done  # nothing before the autopilot is seen
    p.restart()
    r = p.due(0.0)
    assert r is not None and (r.msg_id, r.interval_us, r.attempt) == (30, -1.0, 1)
    assert p.due(0.5) is None  # waiting for its ack
    assert p.on_ack(176, 0, 0.6) is None  # another command's ack answers nothing here
    r = p.on_ack(MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0.6)  # acked: the next at once
    assert r is not None and (r.msg_id, r.interval_us) == (105, -1.0)
    r = p.due(1.6)  # no ack within retry_s: again
    assert r is not None and (r.msg_id, r.attempt) == (105, 2)
    r = p.due(2.6)  # max_attempts without an ack: given up, the next one goes
    assert r is not None and (r.msg_id, r.interval_us) == (33, 200_000.0)
    assert p.given_up == [105]
    assert p.on_ack(MAV_CMD_SET_MESSAGE_INTERVAL, 4, 2.7) is None  # FAILED is an answer too
    assert p.done and p.acked == {30: 0, 33: 4}
    p.restart()  # a reboot: the autopilot forgot them all
    r = p.due(3.0)
    assert r is not None and r.msg_id == 30 and not p.done


def test_rates_keep_what_the_companion_reads() -> None:
    enu, body = stream_rates(body_frames=False), stream_rates(body_frames=True)
    assert enu[ATT_Q] == 0.0 and ATT_Q not in body  # attitude only for body-frame bearings
    for used in (
        mav2.MAVLINK_MSG_ID_HEARTBEAT,
        mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        mav2.MAVLINK_MSG_ID_TIMESYNC,
    ):
        assert used not in enu and used not in body  # left at the autopilot's rate
    assert enu[mav2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] > 0  # the home altitude, slower
    assert interval_us(0.0) == -1.0 and interval_us(None) == 0.0 and interval_us(30.0) == 33333


def _count_streams(p: Pair, seconds: float) -> Counter[str]:
    seen: Counter[str] = Counter()
    due = p.veh.telemetry_due

    def counting(now_s: float) -> list[Any]:
        msgs = due(now_s)
        seen.update(m.get_type() for m in msgs)
        return msgs

    p.veh.telemetry_due = counting  # type: ignore[method-assign]
    p.run(seconds)
    p.veh.telemetry_due = due  # type: ignore[method-assign]
    return seen


def test_the_vehicle_stops_the_unread_streams_and_the_flight_goes_on(sc: Scenario) -> None:
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    assert p.core.session.phase is Phase.READY, p.core.session.history
    plan = p.core.streams
    assert plan is not None and plan.done and not plan.given_up
    asked = [m for m in p.shim_in if m.get_type() == "COMMAND_LONG" and m.command == 511]
    assert sorted(int(m.param1) for m in asked) == sorted(stream_rates(False))
    seen = _count_streams(p, 2.0)
    for off in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "ODOMETRY", "SYS_STATUS"):
        assert seen[off] == 0, seen
    assert 58 <= seen["LOCAL_POSITION_NED"] <= 62  # PX4's 30 Hz, untouched
    assert 8 <= seen["GLOBAL_POSITION_INT"] <= 12  # 5 Hz
    assert seen["HEARTBEAT"] >= 1
    assert sum(seen.values()) < 0.25 * 2.0 * 342  # PX4's onboard defaults: ~342 a second
    assert p.command("start", t0_s=p.t + 0.5)[0]["ok"]
    p.run(2.0)
    assert p.core.session.phase is Phase.FORMATION and p.sent[-1].type_mask == 3135
    meta = p.core._meta()["streams"]
    assert meta["asked_hz"][str(ATT_Q)] == 0.0 and meta["given_up"] == []


def test_keep_streams_leaves_the_rates_alone(sc: Scenario) -> None:
    cfg = companion_config(sc, 3, clock="sim", request_streams=False)
    p = Pair(sc, 3, cfg)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    assert p.core.streams is None
    assert not [m for m in p.shim_in if m.get_type() == "COMMAND_LONG" and m.command == 511]
    seen = _count_streams(p, 1.0)
    assert seen["ATTITUDE"] >= 95 and seen["ATTITUDE_QUATERNION"] >= 45


def test_a_body_frame_asks_for_the_attitude_back(sc: Scenario) -> None:
    """The scenario said ENU bearings; a body frame arrives: ATTITUDE_QUATERNION at the
    autopilot's default rate again (interval 0), so later body frames can be rotated."""
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.streams is not None and p.core.streams.done)
    plan = p.core.streams
    assert plan is not None and plan.done
    body = encode_bearings(3, 99, round(p.t, 3), {1: (1.0, 0.0, 0.0)}, frame="body")
    p.deliver(p.core.on_bearings(body, p.t))
    p.run(1.5)
    again = [
        m
        for m in p.shim_in
        if m.get_type() == "COMMAND_LONG" and m.command == 511 and int(m.param1) == ATT_Q
    ]
    assert [m.param2 for m in again] == [-1.0, 0.0]
    assert plan.done and plan.acked[ATT_Q] == 0
    assert _count_streams(p, 1.0)["ATTITUDE_QUATERNION"] >= 45


def test_unused_streams_are_ones_the_shim_knows() -> None:
    """Every stream asked for is one of PX4's onboard-link streams (the shim's table)."""
    from sitl_shim.vehicle import DEFAULT_RATES_HZ

    assert set(stream_rates(False)) <= set(DEFAULT_RATES_HZ)
    assert set(UNUSED_OFF) <= set(DEFAULT_RATES_HZ)
