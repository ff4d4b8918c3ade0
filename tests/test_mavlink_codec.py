"""The sans-I/O MAVLink codec: frames, ids, our own seq, ENU→NED, and fuzzing."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav2

from companion.mavlink_codec import (
    MODE_OFFBOARD,
    TYPE_MASK_ACCEL,
    TYPE_MASK_VELOCITY,
    MavlinkCodec,
    enu_to_ned,
    mode_name,
    ned_to_enu,
    px4_mode,
)


def autopilot(sysid: int = 3) -> mav2.MAVLink:
    return mav2.MAVLink(None, srcSystem=sysid, srcComponent=1)


def decode_all(data: bytes) -> list:
    rx = mav2.MAVLink(None)
    rx.robust_parsing = True
    return rx.parse_buffer(data) or []


def test_accel_setpoint_is_ned_typemask_3135_with_our_ids() -> None:
    c = MavlinkCodec(sysid=3, target_system=3)
    (m,) = decode_all(c.accel_setpoint(16240, [1.0, 2.0, 3.0]))
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.get_srcSystem(), m.get_srcComponent()) == (3, 191)
    assert (m.target_system, m.target_component, m.coordinate_frame) == (3, 1, 1)
    assert m.type_mask == TYPE_MASK_ACCEL and m.time_boot_ms == 16240
    assert (m.afx, m.afy, m.afz) == (2.0, 1.0, -3.0)  # north = y_enu, east = x_enu, down = -z
    assert m.get_header().mlen > 0 and m._header.srcComponent == 191


def test_velocity_setpoint_typemask_3527() -> None:
    c = MavlinkCodec(sysid=1, target_system=1)
    (m,) = decode_all(c.velocity_setpoint(5, [0.03, 0.075, 0.048]))
    assert m.type_mask == TYPE_MASK_VELOCITY
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [0.075, 0.03, -0.048], rtol=1e-6)


def test_messages_are_mavlink2_and_the_seq_is_ours() -> None:
    c = MavlinkCodec(sysid=2, target_system=2)
    frames = [c.heartbeat(), c.set_mode(6, 0), c.arm(True), c.timesync(0, 123)]
    assert all(f[0] == 0xFD for f in frames)  # MAVLink 2 magic
    assert [f[4] for f in frames] == [0, 1, 2, 3]
    assert c.seq == 4
    hb, mode, arm, ts = (decode_all(f)[0] for f in frames)
    assert (hb.type, hb.autopilot) == (18, 8)
    assert (mode.command, mode.param1, mode.param2, mode.param3) == (176, 1.0, 6.0, 0.0)
    assert (arm.command, arm.param1, arm.param2) == (400, 1.0, 0.0)
    assert (ts.tc1, ts.ts1) == (0, 123)
    for _ in range(300):
        c.heartbeat()
    assert 0 <= c.seq < 256


def test_hold_mode_request_is_1_4_3() -> None:
    c = MavlinkCodec(sysid=2, target_system=2)
    (m,) = decode_all(c.set_mode(4, 3))
    assert (m.param1, m.param2, m.param3) == (1.0, 4.0, 3.0)
    (land,) = decode_all(c.land())
    assert land.command == 21 and math.isnan(land.param7)


def test_frames_and_mode_helpers() -> None:
    assert enu_to_ned([1, 2, 3]) == (2.0, 1.0, -3.0)
    assert ned_to_enu(enu_to_ned([1, 2, 3])) == (1.0, 2.0, 3.0)
    assert px4_mode(6) == MODE_OFFBOARD == 0x00060000
    assert px4_mode(4, 3) == 0x03040000
    assert mode_name(0x03040000) == "AUTO.LOITER" and mode_name(None) == "NONE"
    assert mode_name(0x12345678).startswith("UNKNOWN")


def test_receive_filters_other_systems_and_counts_bad_data() -> None:
    c = MavlinkCodec(sysid=3, target_system=3)
    ap, other = autopilot(3), autopilot(5)
    hb = ap.heartbeat_encode(2, 12, 129, MODE_OFFBOARD, 4).pack(ap)
    hb5 = other.heartbeat_encode(2, 12, 129, MODE_OFFBOARD, 4).pack(other)
    corrupt = bytearray(hb)
    corrupt[-1] ^= 0xFF  # CRC
    msgs = c.receive(b"\x00garbage" + hb5 + bytes(corrupt) + hb)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert msgs[0].custom_mode == MODE_OFFBOARD
    assert c.stats.foreign == 1 and c.stats.bad_data >= 2


def test_stream_split_anywhere_decodes_the_same() -> None:
    c = MavlinkCodec(sysid=3, target_system=3, datagram=False)
    ap = autopilot(3)
    data = b"".join(ap.attitude_encode(k, 0.1, 0.2, 0.3, 0, 0, 0).pack(ap) for k in range(5))
    got = []
    for i in range(len(data)):
        got += c.receive(data[i : i + 1])
    assert [m.time_boot_ms for m in got] == [0, 1, 2, 3, 4]


def test_unknown_message_ids_are_tolerated_and_counted() -> None:
    c = MavlinkCodec(sysid=3, target_system=3)
    ap = autopilot(3)
    hb = bytearray(ap.heartbeat_encode(2, 12, 0, 0, 3).pack(ap))
    # rewrite the message id (bytes 7..9) of a copy to an id outside the dialect
    unknown = bytearray(hb)
    unknown[7:10] = (60000).to_bytes(3, "little")
    msgs = c.receive(bytes(unknown) + bytes(hb))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert c.stats.unknown + c.stats.bad_data == 1


def test_stream_mode_resyncs_after_a_stray_magic_byte() -> None:
    """Regression: a lone 0xFD used to swallow the next 255 bytes of good frames."""
    c = MavlinkCodec(sysid=3, target_system=3, datagram=False)
    ap = autopilot(3)
    hbs = [ap.heartbeat_encode(2, 12, 0, k, 3).pack(ap) for k in range(20)]
    got = c.receive(b"\xfd")
    for h in hbs:
        got += c.receive(h)
    modes = [m.custom_mode for m in got]
    assert modes == list(range(len(hbs) - len(modes), len(hbs)))  # in order, none invented
    assert len(modes) >= 18  # only the frames inside the fake frame's claimed length are late


def test_datagram_mode_drops_a_truncated_frame_with_its_datagram() -> None:
    c = MavlinkCodec(sysid=3, target_system=3)
    ap = autopilot(3)
    hb = ap.heartbeat_encode(2, 12, 0, 7, 3).pack(ap)
    assert c.receive(hb + hb[:10]) != []
    assert [m.custom_mode for m in c.receive(hb)] == [7]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_never_raise(data: bytes) -> None:
    c = MavlinkCodec(sysid=3, target_system=3)
    out = c.receive(data)
    assert isinstance(out, list)
    # and the codec still decodes a good frame afterwards
    ap = autopilot(3)
    hb = ap.heartbeat_encode(2, 12, 0, 0, 3).pack(ap)
    c2 = MavlinkCodec(sysid=3, target_system=3)
    c2.receive(data)
    assert [m.get_type() for m in c2.receive(hb + hb)][-1:] == ["HEARTBEAT"]


MAGIC = (0xFD, 0xFE)  # MAVLink 2 and 1 start bytes
LONGEST_FRAME = 10 + 255 + 2 + 13  # header, payload, CRC, signature


def numbered_frames(ap: mav2.MAVLink, ks: range) -> tuple[list[bytes], list[tuple[str, int]]]:
    """Valid frames of three types; frame k carries k (custom_mode or time_boot_ms)."""
    frames, idents = [], []
    for k in ks:
        if k % 3 == 0:
            frames.append(ap.heartbeat_encode(2, 12, 129, k, 4).pack(ap))
            idents.append(("HEARTBEAT", k))
        elif k % 3 == 1:
            frames.append(ap.attitude_encode(k, 0.01 * k, -0.5, 0.25, 0, 0, 0).pack(ap))
            idents.append(("ATTITUDE", k))
        else:
            frames.append(ap.local_position_ned_encode(k, 0.5 * k, -1.5, 2.0, 0, 0, 0).pack(ap))
            idents.append(("LOCAL_POSITION_NED", k))
    return frames, idents


def ident(m: Any) -> tuple[str, int]:
    """(type, k) of a numbered frame, after checking the rest of its content."""
    kind = m.get_type()
    if kind == "HEARTBEAT":
        assert (m.type, m.autopilot, m.base_mode, m.system_status) == (2, 12, 129, 4)
        return kind, m.custom_mode
    if kind == "ATTITUDE":
        k = m.time_boot_ms
        assert (m.roll, m.pitch, m.yaw) == pytest.approx((0.01 * k, -0.5, 0.25), abs=1e-6)
        return kind, k
    assert kind == "LOCAL_POSITION_NED", kind
    k = m.time_boot_ms
    assert (m.x, m.y, m.z) == pytest.approx((0.5 * k, -1.5, 2.0), abs=1e-6)
    return kind, k


def cut(data: bytes, sizes: list[int]) -> list[bytes]:
    """``data`` in consecutive pieces of the given sizes (cycled)."""
    out, i, k = [], 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        out.append(data[i : i + n])
        i, k = i + n, k + 1
    return out


def is_subsequence(xs: list[Any], ys: list[Any]) -> bool:
    it = iter(ys)
    return all(x in it for x in xs)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.binary(max_size=80), min_size=1, max_size=20),
    st.lists(st.integers(1, 40), min_size=1, max_size=8),
)
def test_fuzz_byte_by_byte_and_mixed_with_valid_frames(
    chunks: list[bytes], sizes: list[int]
) -> None:
    ap = autopilot(3)
    frames, want = numbered_frames(ap, range(len(chunks)))
    # 1. garbage without start bytes between the frames, the stream cut anywhere: every frame
    # is decoded exactly once, in order, with its content
    c = MavlinkCodec(sysid=3, target_system=3, datagram=False)
    pairs = list(zip(chunks, frames, strict=True))
    clean = b"".join(bytes(b for b in g if b not in MAGIC) + f for g, f in pairs)
    got: list[Any] = []
    for piece in cut(clean, sizes):
        got += c.receive(piece)
    assert [ident(m) for m in got] == want
    assert c.stats.messages_in == len(want) and c.stats.bytes_in == len(clean)
    # 2. any garbage, byte by byte: a fake header with an unknown id hides what its claimed
    # length covers (that cannot be told from an unknown message), but nothing is invented,
    # repeated or reordered, the result does not depend on the split, and once a longest
    # frame's worth of filler has passed the codec is in sync again
    (last,), (last_id,) = numbered_frames(ap, range(len(chunks), len(chunks) + 1))
    raw = b"".join(g + f for g, f in pairs) + bytes(LONGEST_FRAME) + last
    c = MavlinkCodec(sysid=3, target_system=3, datagram=False)
    got = []
    for b in raw:
        got += c.receive(bytes([b]))
    ids = [ident(m) for m in got]
    assert ids[-1:] == [last_id]
    assert is_subsequence(ids[:-1], want)
    assert c.stats.messages_in == len(ids)
    whole = MavlinkCodec(sysid=3, target_system=3, datagram=False).receive(raw)
    assert [ident(m) for m in whole] == ids


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3))
def test_non_finite_setpoints_are_refused_with_the_field_name(v: list[float]) -> None:
    c = MavlinkCodec(sysid=3, target_system=3)
    if all(math.isfinite(x) and abs(x) < 1e30 for x in v):
        assert decode_all(c.accel_setpoint(0, v))
    elif not all(math.isfinite(x) for x in v):
        try:
            c.accel_setpoint(0, v)
        except ValueError as exc:
            assert "accel_enu_m_s2" in str(exc)
        else:
            raise AssertionError("non-finite accepted")


def _pymavlink_setpoint(
    seq: int, sysid: int, target: int, boot_ms: int, mask: int, p: Any, v: Any, a: Any
) -> bytes:
    out = mav2.MAVLink(None, srcSystem=sysid, srcComponent=191)
    out.seq = seq
    msg = out.set_position_target_local_ned_encode(boot_ms, target, 1, 1, mask, *p, *v, *a, 0, 0)
    return bytes(msg.pack(out))


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 255),
    st.integers(1, 255),
    st.integers(0, 2**32 - 1),
    st.lists(st.floats(-1e3, 1e3, width=32) | st.just(0.0), min_size=9, max_size=9),
    st.sampled_from(["accel", "velocity", "position", "pos_vel"]),
)
def test_setpoints_framed_without_pymavlink_are_its_bytes(
    sysid: int, target: int, boot_ms: int, xs: list[float], kind: str
) -> None:
    """The unsigned setpoint is framed by the codec itself (one per bearing frame): the bytes
    pymavlink packs for the same message, seq and ids, for every kind of setpoint (zero
    vectors and a zero boot time included)."""
    c = MavlinkCodec(sysid=sysid, target_system=target)
    c._seq = (boot_ms + sysid) % 256
    seq = c.seq
    p, v, a = xs[:3], xs[3:6], xs[6:]
    zero = (0.0, 0.0, 0.0)
    if kind == "accel":
        got, mask, want = c.accel_setpoint(boot_ms, a), 3135, (zero, zero, enu_to_ned(a))
    elif kind == "velocity":
        got, mask, want = c.velocity_setpoint(boot_ms, v), 3527, (zero, enu_to_ned(v), zero)
    elif kind == "position":
        got, mask, want = c.position_setpoint(boot_ms, p), 3576, (enu_to_ned(p), zero, zero)
    else:
        got = c.position_setpoint(boot_ms, p, v)
        mask, want = 3520, (enu_to_ned(p), enu_to_ned(v), zero)
    assert got == _pymavlink_setpoint(seq, sysid, target, boot_ms, mask, *want)
    assert c.seq == (seq + 1) % 256 and c.stats.messages_out == 1
