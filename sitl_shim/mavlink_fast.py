"""Pre-built MAVLink 2 framers for the telemetry streams, and a fast decoder for the messages a
companion sends (pure: bytes in and out, no I/O).

pymavlink packs a message through several Python layers (a header object, a bytearray, a CRC
object per message); at PX4's onboard rates (~340 messages per vehicle per second) that is a
large part of a shim's CPU time. ``Framer`` does the same work for one message type with the
message class's own ``struct`` packer and one CRC call, and yields **the same bytes as
pymavlink** (unsigned MAVLink 2: trailing zero bytes of the payload dropped, CRC-16/MCRF4XX
with the message's CRC extra); ``tests/test_shim_codec.py`` checks byte equality for every type
in ``FAST_IDS``. Messages with text fields, other types, and signed links go through pymavlink.

``decode_single`` is the way in: a datagram that is exactly one unsigned MAVLink 2 (or 1) frame
of a type in ``RX_FAST_IDS`` with a good CRC becomes the message object pymavlink's
``MAVLink.decode`` would have built (same class, fields, header, buffers); anything else
(``None``) is left to pymavlink, which then also counts what is bad
(``tests/test_shim_codec.py`` compares both on random frames).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")

try:  # pymavlink's own fast CRC (fastcrc, one of its dependencies)
    from fastcrc import crc16 as _crc16

    def _mcrf4xx(data: bytes) -> int:
        return int(_crc16.mcrf4xx(data, 0xFFFF))

except ImportError:  # pragma: no cover - pymavlink then uses its pure-Python CRC too

    def _mcrf4xx(data: bytes) -> int:
        return int(mavlink.x25crc(data).crc)


# the streams a shim vehicle sends at its onboard rates (sitl_shim.vehicle.DEFAULT_RATES_HZ)
# and its common replies
FAST_IDS = (
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_ODOMETRY,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    mavlink.MAVLINK_MSG_ID_TIMESYNC,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
)


class Framer:
    """Frames messages of one pymavlink class as unsigned MAVLink 2 (see module docstring)."""

    def __init__(self, cls: type[Any]) -> None:
        if "char" in cls.fieldtypes:
            raise ValueError(f"{cls.__name__}: text fields are left to pymavlink")
        self.msg_id = int(cls.id)
        self._crc_extra = bytes([cls.crc_extra])
        # one generated call per type, as pymavlink's own pack(): fields in wire order, arrays
        # spliced (items 0..n-1; fewer is an error either way); the names are pymavlink's
        args = ", ".join(
            f"m.{name}" if n == 0 else f"*m.{name}[:{n}]"
            for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True)
        )
        scope: dict[str, Any] = {"_pack": cls.unpacker.pack}
        exec(f"def payload(m):\n    return _pack({args})\n", scope)
        self._payload: Callable[[Any], bytes] = scope["payload"]

    def payload(self, msg: Any) -> bytes:
        return self._payload(msg)

    def frame(self, msg: Any, seq: int, sysid: int, compid: int) -> bytes:
        """The whole frame; raises (struct.error, TypeError, ...) on a bad field value."""
        payload = self._payload(msg)
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2: trailing zeros dropped
        mid = self.msg_id
        header = _HEADER.pack(253, len(body), 0, 0, seq, sysid, compid, mid & 0xFFFF, mid >> 16)
        crc = _mcrf4xx(header[1:] + body + self._crc_extra)
        return header + body + _CRC.pack(crc)


def _framers() -> dict[int, Framer]:
    return {mid: Framer(mavlink.mavlink_map[mid]) for mid in FAST_IDS}


FRAMERS: dict[int, Framer] = _framers()
# by message class: an instance's ``id`` may be a field (HIGHRES_IMU's sensor id), not its type
FRAMER_OF: dict[type[Any], Framer] = {mavlink.mavlink_map[mid]: f for mid, f in FRAMERS.items()}


# what a companion (or MAVSDK / QGC) sends a vehicle, most frequent first
RX_FAST_IDS = (
    mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_TIMESYNC,
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
    mavlink.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
)

_V2_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id
_V1_HEADER = struct.Struct("<BBBBBB")  # magic, len, seq, sys, comp, id


class Unframer:
    """Builds messages of one pymavlink class from a frame's payload, as ``MAVLink.decode``."""

    def __init__(self, cls: type[Any]) -> None:
        if "char" in cls.fieldtypes or any(n for n in cls.array_lengths):
            raise ValueError(f"{cls.__name__}: text and array fields are left to pymavlink")
        self.cls = cls
        self.crc_extra = int(cls.crc_extra)
        self.size = int(cls.unpacker.size)
        self._zeros = bytes(self.size)
        # pymavlink: the constructor takes the fields in declared order, ``orders`` maps them
        # to the (wire-ordered) unpacked tuple
        args = ", ".join(f"t[{o}]" for o in cls.orders)
        scope: dict[str, Any] = {"_cls": cls, "_unpack": cls.unpacker.unpack}
        exec(f"def build(p):\n    t = _unpack(p)\n    return _cls({args})\n", scope)
        self.build: Callable[[bytes], Any] = scope["build"]

    def payload(self, body: bytes) -> bytes:
        """The payload padded with the zeros MAVLink 2 dropped (or cut to our size)."""
        n = len(body)
        if n < self.size:
            return body + self._zeros[n:]
        return body[: self.size]


UNFRAMERS: dict[int, Unframer] = {mid: Unframer(mavlink.mavlink_map[mid]) for mid in RX_FAST_IDS}


def decode_single(data: bytes) -> Any | None:
    """The message if ``data`` is exactly one unsigned frame of a ``RX_FAST_IDS`` type with a
    good CRC; else None (let pymavlink parse it: other types, several frames, signed, bad)."""
    n = len(data)
    if n < 8:
        return None
    magic = data[0]
    if magic == 253:
        if n < 12:
            return None
        _, mlen, incompat, compat, seq, sysid, compid, lo, hi = _V2_HEADER.unpack_from(data)
        if incompat or n != mlen + 12:
            return None
        mid = lo | hi << 16
        hl = 10
    elif magic == 254:
        _, mlen, seq, sysid, compid, mid = _V1_HEADER.unpack_from(data)
        if n != mlen + 8:
            return None
        compat = 0
        hl = 6
    else:
        return None
    u = UNFRAMERS.get(mid)
    if u is None:
        return None
    crc = data[n - 2] | data[n - 1] << 8
    if crc != _mcrf4xx(data[1 : n - 2] + bytes((u.crc_extra,))):
        return None  # pymavlink counts it (or, with MAV_IGNORE_CRC, accepts it)
    msg = u.build(u.payload(data[hl : n - 2]))
    # what pymavlink's decode sets on the message it returns
    msgbuf = bytearray(data)
    msg._signed = False
    msg._msgbuf = msgbuf
    msg._payload = msgbuf[6:-2]
    msg._crc = crc
    msg._header = mavlink.MAVLink_header(mid, 0, compat, mlen, seq, sysid, compid)
    return msg
