"""The UDP endpoint's MAVLink codec: own ids and sequence, per-datagram robust decoding that
never raises (fed whole frames, garbage, truncations and unknown ids)."""

from __future__ import annotations

import math
import random

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.mavlink_fast import FAST_IDS, FRAMERS
from sitl_shim.udp import MavlinkCodec
from sitl_shim.vehicle import DEFAULT_RATES_HZ, Vehicle

CLIENT = mavlink.MAVLink(None, srcSystem=3, srcComponent=191)


def _frame(msg: object) -> bytes:
    buf = bytes(msg.pack(CLIENT))  # type: ignore[attr-defined]
    CLIENT.seq = (CLIENT.seq + 1) % 256
    return buf


def _heartbeat() -> bytes:
    return _frame(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3))


def test_encode_uses_our_ids_and_own_sequence() -> None:
    codec = MavlinkCodec(4)
    rx = mavlink.MAVLink(None)
    seqs = []
    for _ in range(300):
        buf = codec.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0x03040000, 3, 3))
        assert buf is not None and buf[0] == 0xFD  # MAVLink 2
        m = rx.parse_buffer(buf)[0]
        assert (m.get_srcSystem(), m.get_srcComponent()) == (4, 1)
        seqs.append(m.get_seq())
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0  # wraps at 256
    assert codec.stats["tx_msgs"] == 300


def test_unpackable_message_is_counted_not_raised() -> None:
    codec = MavlinkCodec(1)
    bad = mavlink.MAVLink_heartbeat_message(2, 12, 999, 0, 3, 3)  # uint8 out of range
    assert codec.encode(bad) is None
    assert codec.stats["tx_errors"] == 1


def test_decode_several_frames_in_one_datagram() -> None:
    codec = MavlinkCodec(3)
    data = _heartbeat() + _heartbeat()
    msgs = codec.decode(data)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HEARTBEAT"]


def test_truncated_frame_does_not_swallow_the_next_datagram() -> None:
    codec = MavlinkCodec(3)
    hb = _heartbeat()
    assert codec.decode(hb[:7]) == []
    assert [m.get_type() for m in codec.decode(_heartbeat())] == ["HEARTBEAT"]


def test_unknown_message_id_is_counted() -> None:
    codec = MavlinkCodec(3)
    hb = bytearray(_heartbeat())
    hb[7:10] = (0x3F, 0x42, 0x0F)  # message id 1000000+: not in the dialect
    assert codec.decode(bytes(hb)) == []
    assert codec.stats["rx_unknown"] + codec.stats["rx_bad"] == 1


@settings(max_examples=300, deadline=None)
@given(chunks=st.lists(st.binary(max_size=300), max_size=6), cut=st.integers(0, 40))
def test_garbage_never_raises_and_decoding_recovers(chunks: list[bytes], cut: int) -> None:
    codec = MavlinkCodec(3)
    hb = _heartbeat()
    for c in chunks:
        codec.decode(c)
        codec.decode(hb[: cut % len(hb)])  # truncated frame
        codec.decode(c + hb[:cut])
    # after anything, a clean datagram decodes
    assert [m.get_type() for m in codec.decode(_heartbeat())] == ["HEARTBEAT"]


def test_bit_flipped_frames_never_raise() -> None:
    rng = random.Random(11)
    codec = MavlinkCodec(3)
    sp = _frame(
        mavlink.MAVLink_set_position_target_local_ned_message(
            10, 3, 1, 1, 3135, 0, 0, 0, 0, 0, 0, 1.0, float("nan"), 1e38, 0, 0
        )
    )
    for _ in range(2000):
        b = bytearray(sp)
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        codec.decode(bytes(b))
    assert [m.get_type() for m in codec.decode(sp)] == ["SET_POSITION_TARGET_LOCAL_NED"]


# -- the pre-built framers (sitl_shim.mavlink_fast) give pymavlink's bytes -------------------

_INT_RANGES = {
    "uint8_t": (0, 0xFF),
    "int8_t": (-0x80, 0x7F),
    "uint16_t": (0, 0xFFFF),
    "int16_t": (-0x8000, 0x7FFF),
    "uint32_t": (0, 0xFFFFFFFF),
    "int32_t": (-0x80000000, 0x7FFFFFFF),
    "uint64_t": (0, 0xFFFFFFFFFFFFFFFF),
    "int64_t": (-0x8000000000000000, 0x7FFFFFFFFFFFFFFF),
}


def _random_message(cls: type, rng: random.Random, zeros: float) -> object:
    """A message of ``cls`` with random field values (a share ``zeros`` of them 0, so that
    payloads end in zero bytes that MAVLink 2 drops), NaN and infinities among the floats."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # type: ignore[attr-defined]

    def value(ftype: str) -> object:
        if rng.random() < zeros:
            return 0.0 if ftype in ("float", "double") else 0
        if ftype in ("float", "double"):
            return rng.choice([math.nan, math.inf, -math.inf, rng.uniform(-1e4, 1e4), 1e-3])
        lo, hi = _INT_RANGES[ftype]
        return rng.randint(lo, hi)

    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):  # type: ignore[attr-defined]
        n = lengths[name]
        args.append([value(ftype) for _ in range(n)] if n else value(ftype))
    return cls(*args)


def test_fast_framers_give_pymavlink_bytes_for_every_type() -> None:
    """Byte equality with pymavlink for each hand-framed type: random values (trailing zeros,
    NaN, extremes of every integer type), an all-zero payload, and every sequence number."""
    rng = random.Random(12)
    assert set(FRAMERS) == set(FAST_IDS)
    for mid, framer in FRAMERS.items():
        cls = mavlink.mavlink_map[mid]
        for k in range(400):
            zeros = (0.0, 0.3, 0.8, 1.0)[k % 4]
            msg = _random_message(cls, rng, zeros)
            sysid, compid, seq = rng.randint(1, 255), rng.randint(0, 255), k % 256
            ref = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            ref.seq = seq
            expected = bytes(msg.pack(ref))  # type: ignore[attr-defined]
            assert framer.frame(msg, seq, sysid, compid) == expected, (cls.__name__, k)


def test_codec_frames_vehicle_telemetry_as_pymavlink_does() -> None:
    """What a shim vehicle streams (every default stream, in flight and on the ground, with
    and without a setpoint) leaves the codec as pymavlink would frame it."""
    ref = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    codec = MavlinkCodec(7)
    for airborne in (True, False):
        v = Vehicle(6, [1.0, -2.0, 5.0 if airborne else 0.0], airborne=airborne)
        msgs = [v.build(mid, 1.234) for mid in (*DEFAULT_RATES_HZ, *FAST_IDS)]
        for t in range(200):
            msgs += v.telemetry_due(t * 0.001)
        for m in msgs:
            if m is None:
                continue
            expected = bytes(m.pack(ref))
            ref.seq = (ref.seq + 1) % 256
            assert codec.encode(m) == expected, m.get_type()
