"""The UDP endpoint's MAVLink codec: own ids and sequence, per-datagram robust decoding that
never raises (fed whole frames, garbage, truncations and unknown ids)."""

from __future__ import annotations

import math
import random
import struct
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.mavlink_fast import FAST_IDS, FRAMERS, RX_FAST_IDS, decode_single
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


# -- the fast way in (sitl_shim.mavlink_fast.decode_single) builds pymavlink's message -------


def _pymavlink_decode(data: bytes) -> list[Any]:
    """What the codec did before the fast path: a fresh robust pymavlink parser per datagram."""
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    return rx.parse_buffer(data) or []


def _state(m: Any) -> dict[str, Any]:
    """Everything pymavlink sets on a decoded message, floats by their bits (NaN == NaN)."""
    d = {}
    for k, v in vars(m).items():
        if k == "_header":
            v = vars(v)
        elif isinstance(v, float):
            v = struct.pack("<d", v)
        d[k] = v
    return {"class": type(m), **d}


def _pymavlink_stats(data: bytes) -> dict[str, int]:
    """The codec's counters as its pymavlink-only decoding gave them."""
    msgs = _pymavlink_decode(data)
    bad = sum(isinstance(m, mavlink.MAVLink_bad_data) for m in msgs)
    unknown = sum(isinstance(m, mavlink.MAVLink_unknown) for m in msgs)
    return {"rx_bad": bad, "rx_unknown": unknown, "rx_msgs": len(msgs) - bad - unknown}


_F32_EXTREMES = (3.4028234663852886e38, -3.4028234663852886e38, 1.401298464324817e-45, -0.0)


def _rx_frames(rng: random.Random, n: int) -> list[tuple[int, bytes]]:
    """Random frames of every fast type: MAVLink 2 and 1, random ids and sequence numbers,
    fields random / zero (trailing zeros dropped) / NaN / inf / float32 extremes."""
    out = []
    for mid in RX_FAST_IDS:
        cls = mavlink.mavlink_map[mid]
        for k in range(n):
            msg = _random_message(cls, rng, (0.0, 0.3, 0.8, 1.0)[k % 4])
            for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
                if ftype == "float" and rng.random() < 0.2:
                    setattr(msg, name, rng.choice(_F32_EXTREMES))
            link = mavlink.MAVLink(
                None, srcSystem=rng.randint(1, 255), srcComponent=rng.randint(0, 255)
            )
            link.seq = rng.randrange(256)
            out.append((mid, bytes(msg.pack(link, force_mavlink1=k % 5 == 4))))
    return out


def test_fast_decode_builds_pymavlink_message_for_every_fast_type() -> None:
    rng = random.Random(21)
    frames = _rx_frames(rng, 300)
    assert {buf[0] for _, buf in frames} == {0xFD, 0xFE}  # both protocol versions
    assert any(len(buf) < 12 + mavlink.mavlink_map[mid].unpacker.size for mid, buf in frames)
    for mid, buf in frames:
        fast = decode_single(buf)
        (ref,) = _pymavlink_decode(buf)
        assert fast is not None, (mid, buf.hex())
        assert _state(fast) == _state(ref), (mid, buf.hex())
        codec = MavlinkCodec(1)
        (got,) = codec.decode(buf)
        assert _state(got) == _state(ref)
        assert codec.stats["rx_msgs"] == 1 and codec.stats["rx_bad"] == 0


def test_fast_decode_leaves_everything_else_to_pymavlink_counted_as_before() -> None:
    """Bad CRCs, wrong lengths, truncation, extra and garbage bytes, signed frames, several
    frames, other types: the fast path declines and the codec counts them as pymavlink-only
    decoding did (the same messages and the same rx_bad / rx_unknown / rx_msgs)."""
    rng = random.Random(22)
    frames = [buf for _, buf in _rx_frames(rng, 40)]
    other = _frame(mavlink.MAVLink_param_request_list_message(1, 1))
    signer = mavlink.MAVLink(None, srcSystem=3, srcComponent=191)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(signer))
    cases: list[tuple[str, bytes]] = [("other type", other), ("signed", signed)]
    for buf in frames:
        b = bytearray(buf)
        b[-1 - rng.randrange(2)] ^= 1 << rng.randrange(8)
        cases.append(("bad crc", bytes(b)))
        b = bytearray(buf)
        b[rng.randrange(1, len(b) - 2)] ^= 1 << rng.randrange(8)  # header or payload bit
        cases.append(("flipped bit", bytes(b)))
        b = bytearray(buf)
        b[1] = (b[1] + rng.choice((-1, 1, 7))) % 256
        cases.append(("wrong length", bytes(b)))
        cases.append(("truncated", buf[: rng.randrange(1, len(buf))]))
        cases.append(("extra byte", buf + bytes([rng.randrange(256)])))
        cases.append(("garbage first", bytes(rng.randrange(256) for _ in range(5)) + buf))
        cases.append(("two frames", buf + frames[rng.randrange(len(frames))]))
        cases.append(("garbage", bytes(rng.randrange(256) for _ in range(len(buf)))))
    declined = 0
    for what, data in cases:
        codec = MavlinkCodec(1)
        got = codec.decode(data)
        ref = _pymavlink_decode(data)
        if decode_single(data) is None:
            declined += 1
        assert [_state(m) for m in got] == [
            _state(m)
            for m in ref
            if not isinstance(m, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown))
        ], what
        stats = {k: codec.stats[k] for k in ("rx_bad", "rx_unknown", "rx_msgs")}
        assert stats == _pymavlink_stats(data), (what, data.hex())
    assert declined == len(cases)  # (a flip that keeps the CRC good would be one frame again)
    # the counting is exercised: bad CRCs and garbage prefixes are bad data
    codec = MavlinkCodec(1)
    b = bytearray(frames[0])
    b[-1] ^= 0xFF
    assert decode_single(bytes(b)) is None and codec.decode(bytes(b)) == []
    assert codec.stats["rx_bad"] == 1
    assert [m.get_type() for m in codec.decode(b"\x00\x01\x02" + frames[0])] == [
        "SET_POSITION_TARGET_LOCAL_NED"
    ]
    assert codec.stats["rx_bad"] == 2
