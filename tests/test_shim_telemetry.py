"""The shim's telemetry schedule and its server bookkeeping (pure parts, no sockets)."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.server import Shim, ShimOptions
from sitl_shim.vehicle import DEFAULT_RATES_HZ, Vehicle
from tests.shim_support import small_world


class _Sink:
    def __init__(self) -> None:
        self.sent: list[Any] = []

    def send(self, msgs: list[Any]) -> None:
        self.sent += msgs


def test_only_heartbeats_count_as_the_last_heartbeat() -> None:
    """Regression: HIGHRES_IMU has a field ``id`` (0, HEARTBEAT's msg id); it must not pass for
    a heartbeat, or a sim slower than real time sends no wall-clock heartbeats."""
    shim = Shim(small_world(3), ShimOptions(mqtt=False))
    sinks = {i: _Sink() for i in shim.vehicles}
    shim.endpoints = sinks  # type: ignore[assignment]
    shim._physics_step()  # t = 1 ms: every stream is due, the heartbeat too
    assert set(shim._last_hb_wall) == set(shim.vehicles)
    shim._last_hb_wall.clear()
    for _ in range(100):  # 1 s of heartbeat period not over: HIGHRES_IMU goes out, no HEARTBEAT
        shim._physics_step()
    sent = [m.get_type() for s in sinks.values() for m in s.sent[20:]]
    assert "HIGHRES_IMU" in sent and "HEARTBEAT" not in sent
    assert shim._last_hb_wall == {}


def test_telemetry_follows_intervals_when_polled_every_tick() -> None:
    """Polled every 1 ms (as the server does), each stream goes out at its interval, also after
    SET_MESSAGE_INTERVAL speeds one up, disables one, and restores another's default."""
    v = Vehicle(0, [0.0, 0.0, 5.0], airborne=True)
    counts: dict[str, int] = {}

    def poll(t0_ms: int, t1_ms: int) -> None:
        for k in range(t0_ms, t1_ms):
            for m in v.telemetry_due(k / 1000.0):
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1

    poll(0, 2000)
    for mid, hz in DEFAULT_RATES_HZ.items():
        name = mavlink.mavlink_map[mid].msgname
        assert abs(counts[name] - 2 * hz) <= 1, (name, counts[name])

    def set_interval(mid: int, us: float, t_s: float) -> None:
        cmd = mavlink.MAVLink_command_long_message(1, 1, 511, 0, mid, us, 0, 0, 0, 0, 0)
        (ack,) = v.handle(cmd, t_s)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED

    set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 5000, 2.0)  # 1 → 200 Hz
    set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, -1, 2.0)  # off
    set_interval(mavlink.MAVLINK_MSG_ID_ODOMETRY, 0, 2.0)  # default (30 Hz)
    counts.clear()
    poll(2000, 3000)
    assert abs(counts["SYSTEM_TIME"] - 200) <= 1
    assert "ATTITUDE" not in counts
    assert abs(counts["ODOMETRY"] - 30) <= 1
    v.reboot(3.0)  # default rates again
    counts.clear()
    poll(3000, 4000)
    assert abs(counts["ATTITUDE"] - 100) <= 1 and abs(counts["SYSTEM_TIME"] - 1) <= 1
