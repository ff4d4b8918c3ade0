"""Bearing sensor model (pure) and its payload."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from formation.schema import Sensors as SensorSpec
from sitl_shim.sensors import BearingSensors, PayloadError, decode_frame, encode_frame

POS = {1: np.array([0.0, 0.0, 0.0]), 2: np.array([3.0, 4.0, 0.0]), 3: np.array([0.0, 0.0, 10.0])}
NB = {1: (2, 3), 2: (1,), 3: (1,)}


def _angle_deg(a: tuple[float, float, float], b: np.ndarray) -> float:
    c = float(np.clip(np.dot(a, b) / np.linalg.norm(b), -1.0, 1.0))
    return math.degrees(math.acos(c))


def test_noiseless_bearings_are_exact_unit_vectors() -> None:
    s = BearingSensors(SensorSpec(), NB, seed=1)
    frames = {f.id: f for f in s.measure(20, POS)}
    assert frames[1].bearings[2] == pytest.approx((0.6, 0.8, 0.0))
    assert frames[1].bearings[3] == pytest.approx((0.0, 0.0, 1.0))
    assert frames[2].bearings[1] == pytest.approx((-0.6, -0.8, 0.0))
    assert frames[1].t_ms == 20 and frames[1].publish_ms == 20 and frames[1].seq == 1


def test_noise_statistics_match_sigma() -> None:
    sigma = 0.5
    s = BearingSensors(SensorSpec(noise_deg=sigma), {1: (2,), 2: (1,)}, seed=7)
    true = np.array([0.6, 0.8, 0.0])
    errs = []
    for k in range(4000):
        for f in s.measure(k, POS):
            if f.id == 1:
                errs.append(_angle_deg(f.bearings[2], true))
    e = np.radians(np.array(errs))
    # two tangent components of σ each: E[angle²] = 2σ²
    rms_deg = math.degrees(math.sqrt(np.mean(e**2) / 2.0))
    assert rms_deg == pytest.approx(sigma, rel=0.05)


def test_dropout_fraction() -> None:
    s = BearingSensors(SensorSpec(dropout=0.3), NB, seed=3)
    n_seen = 0
    n_total = 0
    for k in range(2000):
        for f in s.measure(k, POS):
            n_seen += len(f.bearings)
            n_total += len(NB[f.id])
    assert 1 - n_seen / n_total == pytest.approx(0.3, abs=0.02)
    assert s.stats["dropped"] == n_total - n_seen


def test_max_range() -> None:
    s = BearingSensors(SensorSpec(max_range_m=6.0), NB, seed=0)
    frames = {f.id: f for f in s.measure(0, POS)}
    assert set(frames[1].bearings) == {2}  # 3 is 10 m away
    assert frames[3].bearings == {}  # still a frame, with nothing visible
    assert s.stats["out_of_range"] == 2


def test_latency_delays_publication_and_keeps_the_stamp() -> None:
    s = BearingSensors(SensorSpec(latency_s=0.035), NB, seed=0)
    s.measure(100, POS)
    s.measure(120, POS)
    assert s.due(134) == []
    out = s.due(135)
    assert [f.t_ms for f in out] == [100, 100, 100]
    assert all(f.publish_ms == 135 for f in out)
    assert s.next_publish_ms() == 155
    assert [f.t_ms for f in s.due(10_000)] == [120, 120, 120]


def test_seeded_and_reproducible_per_vehicle() -> None:
    spec = SensorSpec(noise_deg=1.0, dropout=0.2)
    a = BearingSensors(spec, NB, seed=5)
    b = BearingSensors(spec, NB, seed=5)
    c = BearingSensors(spec, NB, seed=6)
    fa = [f.bearings for _ in range(5) for f in a.measure(0, POS)]
    fb = [f.bearings for _ in range(5) for f in b.measure(0, POS)]
    fc = [f.bearings for _ in range(5) for f in c.measure(0, POS)]
    assert fa == fb and fa != fc


def test_missing_or_non_finite_positions_do_not_crash() -> None:
    s = BearingSensors(SensorSpec(), NB, seed=0)
    frames = {f.id: f for f in s.measure(0, {1: POS[1], 2: np.array([np.nan, 0, 0])})}
    assert set(frames) == {1}
    assert frames[1].bearings == {}


def test_payload_round_trip_and_schema() -> None:
    s = BearingSensors(SensorSpec(noise_deg=0.1), NB, seed=0)
    f = next(fr for fr in s.measure(16240, POS) if fr.id == 1)
    doc = json.loads(encode_frame(f))
    assert doc["v"] == 1 and doc["id"] == 1 and doc["seq"] == 1 and doc["frame"] == "ENU"
    assert doc["t_s"] == 16.24
    assert set(doc["bearings"]) == {"2", "3"}
    back = decode_frame(encode_frame(f))
    assert back.t_ms == 16240 and back.id == 1
    for j in (2, 3):
        assert back.bearings[j] == pytest.approx(f.bearings[j], abs=1e-9)


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b"not json", "payload"),
        (b"[]", "payload"),
        (b'{"v":2}', "v"),
        (b'{"v":1,"frame":"NED"}', "frame"),
        (b'{"v":1,"frame":"ENU","id":"3","seq":1,"t_s":1,"bearings":{}}', "id"),
        (b'{"v":1,"frame":"ENU","id":3,"seq":1,"t_s":-1,"bearings":{}}', "t_s"),
        (b'{"v":1,"frame":"ENU","id":3,"seq":1,"t_s":1,"bearings":{"4":[1,0]}}', "bearings.4"),
        (b'{"v":1,"frame":"ENU","id":3,"seq":1,"t_s":1,"bearings":{"4":[2,0,0]}}', "bearings.4"),
    ],
)
def test_bad_payloads_name_the_field(payload: bytes, field: str) -> None:
    with pytest.raises(PayloadError, match=rf"^{field}:"):
        decode_frame(payload)


def test_encode_frame_writes_the_bytes_json_writes() -> None:
    """The hand-written payload equals ``json.dumps`` of the same document byte for byte:
    random unit vectors, negative zero, tiny components, no bearings, both frame kinds, and
    non-finite components (which go through json)."""
    from sitl_shim.sensors import BearingFrame, encode_frame, encode_frame_json

    rng = np.random.default_rng(8)
    for k in range(2000):
        n = int(rng.integers(0, 6))
        g = rng.normal(size=(n, 3))
        g /= np.linalg.norm(g, axis=1, keepdims=True) if n else 1.0
        if k % 5 == 0 and n:
            g[0] = (-0.0, 1e-12, -1.0)
        bearings = {
            int(j): (float(a), float(b), float(c))
            for j, (a, b, c) in zip(rng.choice(250, n, replace=False), g, strict=True)
        }
        if k % 97 == 0 and n:
            bearings[next(iter(bearings))] = (math.nan, 0.0, 1.0)
        fr = BearingFrame(
            int(rng.integers(1, 250)),
            k,
            int(rng.integers(0, 10**9)),
            0,
            bearings,
            ("ENU", "body")[k % 2],
        )
        assert encode_frame(fr) == encode_frame_json(fr), k
