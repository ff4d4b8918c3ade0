"""The UDP endpoint's MAVLink codec: own ids and sequence, per-datagram robust decoding that
never raises (fed whole frames, garbage, truncations and unknown ids)."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.udp import MavlinkCodec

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
