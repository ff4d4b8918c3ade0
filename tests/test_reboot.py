"""An autopilot reboot: the shim's vehicle restarts as PX4 does (time_boot_ms from 0, disarmed,
Hold, parameters at their boot values; the reboot command is DENIED, as PX4 v1.16 SITL's is),
and the companion notices, stops commanding, reports it and never re-enters OFFBOARD on its
own — only a new fleet start flies the vehicle again."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav2

from companion.core import Outbox
from companion.mavlink_codec import MODE_HOLD, MODE_OFFBOARD
from companion.session import Phase
from companion.streams import MAV_CMD_SET_MESSAGE_INTERVAL as SET_MESSAGE_INTERVAL
from companion.streams import stream_rates
from formation.scenario import load_scenario
from sitl_shim.vehicle import Vehicle
from tests.helpers import PAPER10
from tests.test_companion_core import Pair

REBOOT = mav2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN


def _cmd(v: Vehicle, command: int, *p: float, now_s: float) -> tuple[int, list[Any]]:
    gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    params = [*p, *[0.0] * (7 - len(p))]
    msg = gcs.command_long_encode(v.sysid, 1, command, 0, *params)
    out = v.handle(mav2.MAVLink(None).decode(bytearray(msg.pack(gcs))), now_s)
    acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
    return int(acks[0].result), out


def test_reboot_command_is_denied_and_the_hook_restarts_the_vehicle_disarmed() -> None:
    v = Vehicle(2, np.array([0.0, 0.0, 5.0]), airborne=True, params={"COM_OF_LOSS_T": 2.0})
    for k in range(1, 1001):
        v.step(k * 0.01, 0.01)
    assert v.cmdr.armed
    assert _cmd(v, REBOOT, 1, now_s=10.0)[0] == 2  # DENIED while armed (PX4 v1.16)
    assert _cmd(v, REBOOT, 0, now_s=10.0)[0] == 0  # 0: nothing to do, ACCEPTED
    assert v.build(mav2.MAVLINK_MSG_ID_ATTITUDE, 10.0).time_boot_ms == 10_000
    v.reboot(10.0)  # the test hook: a brown-out in flight
    att = v.build(mav2.MAVLINK_MSG_ID_ATTITUDE, 10.25)
    assert att.time_boot_ms == 250  # counts from the reboot
    st = v.snapshot()
    assert not st.armed and st.custom_mode == MODE_HOLD and v.reboots == 1
    assert v.params.get("COM_OF_LOSS_T") == 2.0  # boot values (scenario's px4_params kept)
    assert v.setpoint is None
    for k in range(1, 301):  # motors off in the air: it falls
        v.step(10.0 + k * 0.01, 0.01)
    assert v.snapshot().pos_enu_m[2] < 0.01
    # disarmed, PX4 v1.16 SITL still answers DENIED and keeps running (observed)
    assert _cmd(v, REBOOT, 1, now_s=14.0)[0] == 2 and v.reboots == 1


class CountingPair(Pair):
    """A Pair that also records every COMMAND_LONG the companion sends."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.commands: list[tuple[float, int]] = []

    def deliver(self, out: Outbox) -> None:
        for b in out.mavlink:
            for m in self.shim.decode(b):
                if m.get_type() == "COMMAND_LONG":
                    self.commands.append((self.t, int(m.command)))
        super().deliver(out)


def test_companion_notices_a_reboot_mid_flight_and_waits_for_a_new_start() -> None:
    sc = load_scenario(PAPER10)
    p = CountingPair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.command("start", t0_s=p.t)
    p.run(2.0)
    assert p.core.session.phase is Phase.FORMATION
    t_reboot = p.t
    p.veh.reboot(p.t)
    p.run(0.2)
    assert p.core.session.phase is Phase.EXTERNAL, p.core.session.history[-3:]
    assert p.core.autopilot_reboots == 1
    status = json.loads(p.core.status_payload())
    assert status["phase"] == "external" and status["autopilot_reboots"] == 1
    assert json.loads(p.core.telemetry().encode())["autopilot_reboots"] == 1
    p.run(8.0)
    # no mode, arm or takeoff request after the reboot: the vehicle stays disarmed in Hold
    after = [c for t, c in p.commands if t > t_reboot]
    assert [c for c in after if c != SET_MESSAGE_INTERVAL] == []
    # only the telemetry rates, asked again: a rebooted autopilot forgot them
    assert after.count(SET_MESSAGE_INTERVAL) == len(stream_rates(False))
    st = p.veh.snapshot()
    assert not st.armed and st.custom_mode == MODE_HOLD
    assert p.core.session.phase is Phase.EXTERNAL
    # only a fleet start flies it again
    ack = p.command("start", t0_s=p.t + 1.0)
    assert ack[0]["ok"], ack
    p.run(10.0, until=lambda: p.core.session.phase is Phase.FORMATION)
    assert p.core.session.phase is Phase.FORMATION
    assert p.veh.snapshot().custom_mode == MODE_OFFBOARD and p.veh.snapshot().armed


def test_a_late_datagram_is_not_a_reboot() -> None:
    sc = load_scenario(PAPER10)
    p = Pair(sc, 3)
    p.run(5.0, until=lambda: p.core.session.phase is Phase.READY)
    late = mav2.MAVLink(None, srcSystem=3, srcComponent=1)
    tb = round(p.t * 1000) - 300  # 0.3 s old
    msg = late.attitude_encode(tb, 0, 0, 0, 0, 0, 0).pack(late)
    p.deliver(p.core.on_mavlink(bytes(msg), p.t))
    assert p.core.autopilot_reboots == 0 and p.core.session.phase is Phase.READY


def test_a_restarted_companion_waits_for_start_before_taking_over_an_armed_vehicle() -> None:
    """--armed-at-start wait (the systemd unit's): what makes Restart= safe in flight."""
    from companion.config import companion_config

    sc = load_scenario(PAPER10)
    p = CountingPair(sc, 3, companion_config(sc, 3, join_armed=False))
    assert p.veh.snapshot().armed  # airborne spawn: armed, hovering in Hold
    p.run(6.0)
    assert p.core.session.phase is Phase.EXTERNAL
    # nothing but the telemetry rates (companion.streams): no mode, arm or takeoff
    assert {c for _, c in p.commands} == {SET_MESSAGE_INTERVAL}
    assert p.veh.snapshot().custom_mode == MODE_HOLD
    ack = p.command("start", t0_s=p.t + 0.5)
    assert ack[0]["ok"], ack
    p.run(5.0, until=lambda: p.core.session.phase is Phase.FORMATION)
    assert p.core.session.phase is Phase.FORMATION and p.veh.snapshot().in_offboard


def test_an_old_sample_of_another_message_type_is_not_a_reboot() -> None:
    """PX4 stamps some messages with their data's time: one that arrives 2.4 s behind the
    newest message of other types is no reboot; the same type going back by seconds is."""
    sc = load_scenario(PAPER10)
    p = Pair(sc, 3)
    p.run(5.0, until=lambda: p.core.session.phase is Phase.READY)
    p.run(5.0)
    assert p.core.session.phase is Phase.READY
    ap = mav2.MAVLink(None, srcSystem=3, srcComponent=1)
    now_ms = round(p.t * 1000)

    def deliver(msg: Any) -> None:
        p.deliver(p.core.on_mavlink(bytes(msg.pack(ap)), p.t))

    deliver(ap.distance_sensor_encode(now_ms - 2400, 10, 4000, 300, 0, 0, 25, 0))
    assert p.core.autopilot_reboots == 0 and p.core.session.phase is Phase.READY
    deliver(ap.distance_sensor_encode(now_ms - 2300, 10, 4000, 300, 0, 0, 25, 0))
    assert p.core.autopilot_reboots == 0
    deliver(ap.distance_sensor_encode(now_ms - 4000, 10, 4000, 300, 0, 0, 25, 0))
    assert p.core.autopilot_reboots == 1 and p.core.session.phase is Phase.EXTERNAL
