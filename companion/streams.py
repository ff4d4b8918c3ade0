"""Which telemetry the companion asks its autopilot for (pure; times are passed in).

PX4's onboard link streams about 340 messages a second by default (ATTITUDE at 100 Hz,
HIGHRES_IMU, GLOBAL_POSITION_INT and ATTITUDE_QUATERNION at 50 Hz, ODOMETRY and
LOCAL_POSITION_NED at 30 Hz, ...), most of which the companion never reads; each one costs a
UDP datagram and a parse at both ends. PX4 sets a stream's rate on the link that asks, with
``MAV_CMD_SET_MESSAGE_INTERVAL`` (511: param 1 the message id, param 2 the interval in µs, -1
off), as the shim does. ``StreamPlan`` sends those commands one at a time once the autopilot's
heartbeat is seen (COMMAND_ACK 511 does not say which message it answers), each retried every
``retry_s`` up to ``max_attempts`` times and then left at the autopilot's rate; ``restart``
after a reboot (the autopilot forgot them).

What the companion reads (``companion.core``): HEARTBEAT, COMMAND_ACK, EXTENDED_SYS_STATE,
TIMESYNC, LOCAL_POSITION_NED (kept at PX4's 30 Hz: holds, form-up, the record),
GLOBAL_POSITION_INT (the home altitude for a takeoff: 5 Hz is plenty), ATTITUDE_QUATERNION
(body-frame bearings only) and GPS_GLOBAL_ORIGIN (requested). Streams not named here keep
the autopilot's rate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav2

from companion.mavlink_codec import MAV_CMD_SET_MESSAGE_INTERVAL

# message id → rate [Hz] asked for (0: off); every other stream keeps the autopilot's rate
UNUSED_OFF: dict[int, float] = {
    mav2.MAVLINK_MSG_ID_ATTITUDE: 0.0,  # PX4 100 Hz
    mav2.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,  # 50 Hz
    mav2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,  # 50 Hz
    mav2.MAVLINK_MSG_ID_ODOMETRY: 0.0,  # 30 Hz
    mav2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.0,  # 10 Hz
    mav2.MAVLINK_MSG_ID_SYS_STATUS: 0.0,  # 5 Hz
}


def stream_rates(body_frames: bool) -> dict[int, float]:
    """The rates to ask for: ``UNUSED_OFF``, and ATTITUDE_QUATERNION off unless bearings come
    in the body frame (the companion then rotates them with it, at PX4's 50 Hz)."""
    rates = {mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0} if not body_frames else {}
    return {**rates, **UNUSED_OFF}


def interval_us(rate_hz: float | None) -> float:
    """SET_MESSAGE_INTERVAL's param 2: the interval [µs], -1 for off, 0 for the autopilot's
    default rate (``rate_hz`` None)."""
    if rate_hz is None:
        return 0.0
    return -1.0 if rate_hz <= 0 else float(round(1e6 / rate_hz))


@dataclass(frozen=True)
class StreamRequest:
    """Send SET_MESSAGE_INTERVAL(``msg_id``, ``interval_us``) now (``attempt`` from 1)."""

    msg_id: int
    interval_us: float
    attempt: int


class StreamPlan:
    """The SET_MESSAGE_INTERVAL commands still to be acknowledged, in order."""

    def __init__(
        self, rates: Mapping[int, float | None], retry_s: float, max_attempts: int
    ) -> None:
        self.rates: dict[int, float | None] = dict(rates)
        self.retry_s = float(retry_s)
        self.max_attempts = int(max_attempts)
        self.started = False
        self.acked: dict[int, int] = {}  # msg id → MAV_RESULT of its ack
        self.given_up: list[int] = []
        self._todo: list[int] = []
        self._attempts = 0
        self._next_s = -math.inf

    def restart(self) -> None:
        """Everything to (re)send, from the first (the autopilot's first heartbeat, a reboot)."""
        self.started = True
        self._todo = list(self.rates)
        self._attempts = 0
        self._next_s = -math.inf

    def ask(self, msg_id: int, rate_hz: float | None) -> None:
        """Change one stream's rate (None: the autopilot's default), sent after what is queued
        (at once if the plan is done; with the rest if it has not started)."""
        self.rates[msg_id] = rate_hz
        in_flight = bool(self._todo) and self._todo[0] == msg_id and self._attempts > 0
        if self.started and (msg_id not in self._todo or in_flight):
            self._todo.append(msg_id)
        self.acked.pop(msg_id, None)

    def rate_of(self, msg_id: int) -> float | None:
        """The rate asked for ``msg_id`` (None: left at the autopilot's)."""
        return self.rates.get(msg_id)

    @property
    def done(self) -> bool:
        return self.started and not self._todo

    def due(self, now_s: float) -> StreamRequest | None:
        """The command to send now (the head, first or again after ``retry_s``), else None.
        A head sent ``max_attempts`` times without an ack is given up."""
        while self._todo and now_s >= self._next_s:
            head = self._todo[0]
            if self._attempts >= self.max_attempts:
                self.given_up.append(head)
                self._todo.pop(0)
                self._attempts = 0
                continue
            self._attempts += 1
            self._next_s = now_s + self.retry_s
            return StreamRequest(head, interval_us(self.rates[head]), self._attempts)
        return None

    def on_ack(self, command: int, result: int, now_s: float) -> StreamRequest | None:
        """A COMMAND_ACK: one for 511 answers the head (whatever its result, the autopilot
        has decided); returns the next command to send at once."""
        if command != MAV_CMD_SET_MESSAGE_INTERVAL or not self._todo or self._attempts == 0:
            return None
        self.acked[self._todo.pop(0)] = int(result)
        self._attempts = 0
        self._next_s = -math.inf
        return self.due(now_s)
