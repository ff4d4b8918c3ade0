"""MAVLink 2 codec for the companion (sans-I/O): bytes in → messages out, messages → bytes.

pymavlink's generated ``common`` dialect is used purely as a codec: ``MAVLink(None, sysid, 191)``
with robust parsing, so bad bytes become counted ``BAD_DATA`` objects instead of exceptions, and
unknown message ids are tolerated (counted separately). The codec owns the sequence number.

Signing (``MavlinkSigning``): with a key every message sent is MAVLink 2 signed, its timestamp
never below the wall clock (``advance(now_s)``; the offset from the local monotonic clock to
Unix time is given, not read) and growing by at least 1 per message; incoming signatures are
not checked (PX4 v1.16 does not sign: docs/design.md).

Frames: every builder takes ENU inputs (the scenario's and MQTT's frame) and converts once,
here, to NED (``ned = (y_enu, x_enu, -z_enu)``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mav2

from formation.signing import KEY_BYTES, TIMESTAMP_MAX, timestamp_of_unix

FloatArray = NDArray[np.float64]

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_FRAME_LOCAL_NED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN = 49
MAVLINK_MSG_ID_ATTITUDE_QUATERNION = 31
MAV_RESULT_ACCEPTED = 0
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_IN_AIR = 2

TYPE_MASK_ACCEL = 3135  # acceleration only
TYPE_MASK_VELOCITY = 3527  # velocity only
TYPE_MASK_POSITION = 3576  # position only
TYPE_MASK_POS_VEL = 3520  # position with velocity feed-forward
MAV_AUTOPILOT_PX4 = 12

# PX4 main / sub modes (custom_mode = main << 16 | sub << 24)
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_LAND = 6

MODE_HOLD = 0x03040000
MODE_TAKEOFF = 0x02040000
MODE_LAND = 0x06040000
MODE_OFFBOARD = 0x00060000
MODE_POSCTL = 0x00030000

_MODE_NAMES = {
    MODE_HOLD: "AUTO.LOITER",
    MODE_TAKEOFF: "AUTO.TAKEOFF",
    MODE_LAND: "AUTO.LAND",
    MODE_OFFBOARD: "OFFBOARD",
    MODE_POSCTL: "POSCTL",
    0x00010000: "MANUAL",
    0x00020000: "ALTCTL",
    0x04040000: "AUTO.MISSION",
    0x05040000: "AUTO.RTL",
    0x00050000: "ACRO",
    0x00080000: "STABILIZED",
}


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4 ``custom_mode`` of a main/sub mode pair."""
    return (main << 16) | (sub << 24)


def mode_name(custom_mode: int | None) -> str:
    """Human name of a PX4 custom_mode (``"UNKNOWN(0x…)"`` for others, ``"NONE"`` for None)."""
    if custom_mode is None:
        return "NONE"
    return _MODE_NAMES.get(int(custom_mode), f"UNKNOWN(0x{int(custom_mode):08x})")


def enu_to_ned(v_enu: Sequence[float] | FloatArray) -> tuple[float, float, float]:
    """[x east, y north, z up] → [north, east, down]."""
    return (float(v_enu[1]), float(v_enu[0]), -float(v_enu[2]))


def ned_to_enu(v_ned: Sequence[float] | FloatArray) -> tuple[float, float, float]:
    """[north, east, down] → [x east, y north, z up]."""
    return (float(v_ned[1]), float(v_ned[0]), -float(v_ned[2]))


@dataclass(frozen=True)
class MavlinkSigning:
    """How to sign: the 32-byte key, the first timestamp (10 µs since 2015; from the timestamp
    file, never below what was used before), the link id, and the offset [s] from the local
    monotonic clock to Unix time (the clock the timestamp follows)."""

    key: bytes = field(repr=False)
    timestamp: int
    link_id: int = 0
    unix_offset_s: float = 0.0

    def __post_init__(self) -> None:
        if len(self.key) != KEY_BYTES:
            raise ValueError(f"a signing key has {KEY_BYTES} bytes, got {len(self.key)}")
        if not 0 <= self.timestamp <= TIMESTAMP_MAX or not 0 <= self.link_id <= 255:
            raise ValueError(f"bad timestamp {self.timestamp} or link id {self.link_id}")


@dataclass
class CodecStats:
    """Counters of what the codec saw. ``bad_data``: framing/CRC errors; ``unknown``: valid
    frames with message ids outside the dialect; ``foreign``: messages from any other system
    or component than our autopilot (``foreign_from`` counts them by "sysid/compid")."""

    bytes_in: int = 0
    messages_in: int = 0
    bad_data: int = 0
    unknown: int = 0
    foreign: int = 0
    messages_out: int = 0
    foreign_from: dict[str, int] = field(default_factory=dict)


class MavlinkCodec:
    """Sans-I/O MAVLink 2 endpoint of one companion.

    ``receive(data)`` parses any chunk of bytes (datagrams or a serial stream, split anywhere)
    and returns the decoded messages of our autopilot only — system ``target_system``,
    component ``target_component`` (1) — and counts the rest as foreign; it never raises.
    ``datagram``: each ``receive`` call is a whole UDP datagram (False for a serial
    stream, where a frame may continue in the next chunk). Builders return the packed
    bytes of one message with our sysid, compid 191 and our own sequence number."""

    def __init__(
        self,
        sysid: int,
        target_system: int,
        compid: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        target_component: int = MAV_COMP_ID_AUTOPILOT1,
        datagram: bool = True,
        signing: MavlinkSigning | None = None,
    ) -> None:
        for name, v in (("sysid", sysid), ("target_system", target_system), ("compid", compid)):
            if not 0 <= int(v) <= 255:
                raise ValueError(f"{name} must be in 0..255, got {v!r}")
        self.sysid = sysid
        self.compid = compid
        self.target_system = target_system
        self.target_component = target_component
        self.datagram = datagram
        self.stats = CodecStats()
        self._seq = 0
        self._new_parser()
        self._out = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.signing = signing
        if signing is not None:
            self._out.signing.secret_key = signing.key
            self._out.signing.timestamp = signing.timestamp
            self._out.signing.link_id = signing.link_id
            self._out.signing.sign_outgoing = True

    def _new_parser(self) -> None:
        self._in = mav2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._in.robust_parsing = True

    def advance(self, now_s: float) -> None:
        """Keep the signing timestamp at or above the wall clock (``now_s``: local monotonic)."""
        if self.signing is not None:
            floor = timestamp_of_unix(now_s + self.signing.unix_offset_s)
            if floor > self._out.signing.timestamp:
                self._out.signing.timestamp = floor

    @property
    def signing_timestamp(self) -> int | None:
        """The timestamp the next signed message carries (None: not signing)."""
        return None if self.signing is None else int(self._out.signing.timestamp)

    @property
    def seq(self) -> int:
        """Sequence number of the next message sent."""
        return self._seq

    # -- receive ---------------------------------------------------------------------------
    def receive(self, data: bytes) -> list[Any]:
        """Decode a chunk of bytes; bad data is counted, never raised.

        After a frame that fails its CRC or length check, parsing resumes one byte after that
        frame's start (not after its claimed length), so a stray magic byte cannot swallow the
        good frames behind it. In datagram mode (UDP: a datagram never splits a frame), bytes
        left over at the end of a datagram are garbage and are resynchronised the same way."""
        self.stats.bytes_in += len(data)
        out: list[Any] = []
        try:
            self._drain(data, out)
            while self.datagram and self._in.buf_len() > 0:
                p = self._in
                rest = bytes(p.buf[p.buf_index + 1 :])
                self.stats.bad_data += 1
                self._new_parser()
                self._drain(rest, out)
        except Exception:  # pymavlink may raise outside MAVError on crafted input
            self.stats.bad_data += 1
            self._new_parser()
        return out

    def _drain(self, data: bytes, out: list[Any]) -> None:
        m = self._in.parse_char(data)
        while m is not None:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.stats.bad_data += 1
                raw = bytes(getattr(m, "data", b""))
                if len(raw) > 1 and raw[0] in (0xFD, 0xFE):  # a framing error: resync
                    p = self._in
                    rest = raw[1:] + bytes(p.buf[p.buf_index :])
                    self._new_parser()
                    m = self._in.parse_char(rest)
                    continue
            elif kind.startswith("UNKNOWN_"):
                self.stats.unknown += 1
            elif (m.get_srcSystem(), m.get_srcComponent()) != (
                self.target_system,
                self.target_component,
            ):
                self.stats.foreign += 1
                key = f"{m.get_srcSystem()}/{m.get_srcComponent()}"
                if key in self.stats.foreign_from or len(self.stats.foreign_from) < 32:
                    self.stats.foreign_from[key] = self.stats.foreign_from.get(key, 0) + 1
            else:
                self.stats.messages_in += 1
                out.append(m)
            m = self._in.parse_char(b"")

    # -- send ------------------------------------------------------------------------------
    def _pack(self, msg: Any) -> bytes:
        self._out.seq = self._seq
        buf = bytes(msg.pack(self._out))
        self._seq = (self._seq + 1) % 256
        self.stats.messages_out += 1
        return buf

    def heartbeat(self) -> bytes:
        """HEARTBEAT of an onboard controller (type 18, autopilot INVALID, state ACTIVE)."""
        return self._pack(
            self._out.heartbeat_encode(
                MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
            )
        )

    def accel_setpoint(
        self, time_boot_ms: int, accel_enu_m_s2: Sequence[float] | FloatArray
    ) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED, acceleration only (type_mask 3135), LOCAL_NED."""
        a_ned = enu_to_ned(_finite3("accel_enu_m_s2", accel_enu_m_s2))
        return self._local_ned_setpoint(time_boot_ms, TYPE_MASK_ACCEL, acc_ned=a_ned)

    def velocity_setpoint(
        self, time_boot_ms: int, vel_enu_m_s: Sequence[float] | FloatArray
    ) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED, velocity only (type_mask 3527), LOCAL_NED."""
        v_ned = enu_to_ned(_finite3("vel_enu_m_s", vel_enu_m_s))
        return self._local_ned_setpoint(time_boot_ms, TYPE_MASK_VELOCITY, vel_ned=v_ned)

    def position_setpoint(
        self,
        time_boot_ms: int,
        pos_enu_m: Sequence[float] | FloatArray,
        vel_enu_m_s: Sequence[float] | FloatArray | None = None,
    ) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED in the autopilot's local frame: position only
        (type_mask 3576), or with velocity feed-forward (3520) when ``vel_enu_m_s`` is given."""
        p_ned = enu_to_ned(_finite3("pos_enu_m", pos_enu_m))
        if vel_enu_m_s is None:
            return self._local_ned_setpoint(time_boot_ms, TYPE_MASK_POSITION, pos_ned=p_ned)
        v_ned = enu_to_ned(_finite3("vel_enu_m_s", vel_enu_m_s))
        return self._local_ned_setpoint(
            time_boot_ms, TYPE_MASK_POS_VEL, pos_ned=p_ned, vel_ned=v_ned
        )

    def _local_ned_setpoint(
        self,
        time_boot_ms: int,
        type_mask: int,
        pos_ned: Sequence[float] = (0.0, 0.0, 0.0),
        vel_ned: Sequence[float] = (0.0, 0.0, 0.0),
        acc_ned: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> bytes:
        if self.signing is None:  # one per bearing frame: framed here, pymavlink's bytes
            payload = _SP_STRUCT.pack(
                _boot_ms(time_boot_ms),
                *pos_ned,
                *vel_ned,
                *acc_ned,
                0.0,
                0.0,
                type_mask,
                self.target_system,
                self.target_component,
                MAV_FRAME_LOCAL_NED,
            )
            body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2: trailing zeros dropped
            head = _SP_HEADER.pack(253, len(body), 0, 0, self._seq, self.sysid, self.compid)
            crc = mav2.x25crc(head[1:] + _SP_ID + body + _SP_CRC_EXTRA).crc
            self._seq = (self._seq + 1) % 256
            self.stats.messages_out += 1
            return head + _SP_ID + body + _CRC.pack(crc)
        return self._pack(
            self._out.set_position_target_local_ned_encode(
                _boot_ms(time_boot_ms),
                self.target_system,
                self.target_component,
                MAV_FRAME_LOCAL_NED,
                type_mask,
                *pos_ned,
                *vel_ned,
                *acc_ned,
                0,
                0,
            )
        )

    def command_long(self, command: int, *params: float, confirmation: int = 0) -> bytes:
        """COMMAND_LONG to the autopilot; up to 7 params (the rest 0)."""
        if len(params) > 7:
            raise ValueError(f"command {command}: at most 7 params, got {len(params)}")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        return self._pack(
            self._out.command_long_encode(
                self.target_system, self.target_component, int(command), confirmation, *p
            )
        )

    def set_mode(self, main: int, sub: int = 0, confirmation: int = 0) -> bytes:
        """MAV_CMD_DO_SET_MODE(1 = custom, main, sub): OFFBOARD is (6, 0), Hold (4, 3)."""
        return self.command_long(MAV_CMD_DO_SET_MODE, 1, main, sub, confirmation=confirmation)

    def arm(self, arm: bool = True, force: bool = False, confirmation: int = 0) -> bytes:
        return self.command_long(
            MAV_CMD_COMPONENT_ARM_DISARM,
            1.0 if arm else 0.0,
            21196.0 if force else 0.0,
            confirmation=confirmation,
        )

    def takeoff(self, alt_amsl_m: float = math.nan, confirmation: int = 0) -> bytes:
        """NAV_TAKEOFF from the current position, NaN yaw; ``alt_amsl_m`` (param 7, metres above
        mean sea level) is the altitude to climb to, NaN for PX4's MIS_TAKEOFF_ALT."""
        nan = math.nan
        alt = float(alt_amsl_m) if math.isfinite(alt_amsl_m) else nan
        return self.command_long(
            MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, alt, confirmation=confirmation
        )

    def land(self, confirmation: int = 0) -> bytes:
        nan = math.nan
        return self.command_long(
            MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan, confirmation=confirmation
        )

    def request_message(self, msg_id: int) -> bytes:
        """MAV_CMD_REQUEST_MESSAGE: the autopilot sends that message once (e.g. 49,
        GPS_GLOBAL_ORIGIN)."""
        return self.command_long(MAV_CMD_REQUEST_MESSAGE, float(msg_id))

    def set_message_interval(self, msg_id: int, interval_us: float) -> bytes:
        """MAV_CMD_SET_MESSAGE_INTERVAL: stream ``msg_id`` every ``interval_us`` µs on this
        link (-1 off, 0 the autopilot's default rate)."""
        return self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), float(interval_us))

    def timesync(self, tc1: int, ts1: int) -> bytes:
        """TIMESYNC: a request is (0, our_ns); a reply is (our_ns, their ts1)."""
        return self._pack(self._out.timesync_encode(int(tc1), int(ts1)))


# SET_POSITION_TARGET_LOCAL_NED framed without pymavlink's message objects (unsigned only):
# the class's own struct (wire order: time_boot_ms, x..yaw_rate, type_mask, target system and
# component, frame), MAVLink 2's header and CRC with the message's CRC extra (test: the same
# bytes as pymavlink for every kind of setpoint)
_SP_CLS = mav2.MAVLink_set_position_target_local_ned_message
_SP_STRUCT = _SP_CLS.unpacker
_SP_HEADER = struct.Struct("<BBBBBBB")  # magic, len, incompat, compat, seq, sysid, compid
_SP_ID = struct.pack("<I", _SP_CLS.id)[:3]
_SP_CRC_EXTRA = bytes([_SP_CLS.crc_extra])
_CRC = struct.Struct("<H")


def _boot_ms(t: int) -> int:
    t = int(t)
    if not 0 <= t <= 0xFFFFFFFF:
        raise ValueError(f"time_boot_ms must be in 0..2^32-1, got {t}")
    return t


def _finite3(field: str, v: Sequence[float] | FloatArray) -> tuple[float, float, float]:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{field} must be 3 finite numbers, got {v!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def is_armed(base_mode: int) -> bool:
    return bool(int(base_mode) & MAV_MODE_FLAG_SAFETY_ARMED)
