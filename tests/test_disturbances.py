"""Disturbance library: values, boundedness and Lipschitz continuity (Assumption 1), seeded
reproducibility, per-agent composition, and the one-method contract."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from formation.scenario import load_scenario
from formation.schema import Disturbance as DisturbanceSpec
from sitl_shim.disturbances import (
    BandLimitedRandom,
    Constant,
    Disturbance,
    Gust,
    Step,
    Sum,
    disturbance_from_spec,
    disturbances_for,
)
from tests.helpers import SMALL5, scenario_error, spec_of

POS = np.array([1.0, 2.0, 3.0])
SPECS: dict[str, dict[str, Any]] = {
    "constant": {"kind": "constant", "accel": [0.1, -0.2, 0.3]},
    "step": {"kind": "step", "t0_s": 30.0, "accel": [0.0, 0.5, 0.0]},
    "sinusoid": {
        "kind": "sinusoid",
        "amplitude": [0.2, 0.0, 0.1],
        "freq_hz": 0.2,
        "phase_rad": 0.3,
        "offset": [0.0, 0.05, 0.0],
    },
    "gust": {"kind": "gust", "t0_s": 40.0, "duration_s": 3.0, "peak": [0.8, 0.0, -0.4]},
    "random": {"kind": "random", "sigma": 0.2, "bandwidth_hz": 0.5, "seed": 7},
}


def built(spec: dict[str, Any]) -> Disturbance:
    return disturbance_from_spec(spec_of(DisturbanceSpec, spec))


def sample(d: Disturbance, t: np.ndarray) -> np.ndarray:
    return np.array([d.accel(float(x), POS) for x in t])


def test_constant_and_step_values() -> None:
    np.testing.assert_array_equal(Constant((0.1, -0.2, 0.3)).accel(12.0, POS), [0.1, -0.2, 0.3])
    s = Step(30.0, (0.0, 0.5, 0.0))
    np.testing.assert_array_equal(s.accel(29.999, POS), np.zeros(3))
    np.testing.assert_array_equal(s.accel(30.0, POS), [0.0, 0.5, 0.0])
    np.testing.assert_array_equal(s.accel(99.0, POS), [0.0, 0.5, 0.0])


def test_sinusoid_values() -> None:
    d = built(SPECS["sinusoid"])
    for t in (0.0, 1.25, 7.0):
        a = math.sin(2 * math.pi * 0.2 * t + 0.3)
        np.testing.assert_allclose(d.accel(t, POS), [0.2 * a, 0.05, 0.1 * a], atol=1e-15)


def test_gust_values_and_continuity() -> None:
    g = Gust(40.0, 3.0, (0.8, 0.0, -0.4))
    np.testing.assert_array_equal(g.accel(39.9, POS), np.zeros(3))
    np.testing.assert_allclose(g.accel(41.5, POS), [0.8, 0.0, -0.4], atol=1e-15)  # peak at T/2
    np.testing.assert_allclose(g.accel(40.75, POS), [0.4, 0.0, -0.2], atol=1e-12)  # half at T/4
    np.testing.assert_array_equal(g.accel(43.1, POS), np.zeros(3))
    for edge in (40.0, 43.0):
        assert np.linalg.norm(g.accel(edge + 1e-6, POS) - g.accel(edge - 1e-6, POS)) < 1e-9


@pytest.mark.parametrize(
    ("kind", "bound", "lipschitz"),
    [
        ("constant", math.sqrt(0.14), 0.0),
        ("sinusoid", math.hypot(0.2, 0.1) + 0.05, 2 * math.pi * 0.2 * math.hypot(0.2, 0.1)),
        ("gust", math.hypot(0.8, 0.4), math.pi / 3.0 * math.hypot(0.8, 0.4)),
        ("random", None, None),
    ],
)
def test_assumption1_bounded_and_lipschitz(
    kind: str, bound: float | None, lipschitz: float | None
) -> None:
    d = built(SPECS[kind])
    if isinstance(d, BandLimitedRandom):
        per_axis = d.bound_m_s2
        bound = per_axis * math.sqrt(3)
        lipschitz = 2 * math.pi * d.bandwidth_hz * per_axis * math.sqrt(3)
    assert bound is not None and lipschitz is not None
    t = np.arange(0.0, 200.0, 0.01)
    a = sample(d, t)
    norms = np.linalg.norm(a, axis=1)
    assert norms.max() <= bound * (1 + 1e-9)
    slope = np.linalg.norm(np.diff(a, axis=0), axis=1) / 0.01
    assert slope.max() <= lipschitz * (1 + 1e-6) + 1e-12
    if kind != "constant":
        assert slope.max() > 0.3 * lipschitz  # the bound is not vacuous


def test_step_is_bounded_but_not_lipschitz() -> None:
    d = built(SPECS["step"])
    jump = np.linalg.norm(d.accel(30.0, POS) - d.accel(30.0 - 1e-9, POS))
    assert jump == pytest.approx(0.5)


def test_random_statistics_and_per_axis_bound() -> None:
    d = BandLimitedRandom(0.2, 0.5, seed=7)
    a = sample(d, np.arange(0.0, 4000.0, 0.05))
    assert np.abs(a).max() <= d.bound_m_s2 + 1e-12
    assert d.bound_m_s2 == pytest.approx(0.2 * math.sqrt(16))
    np.testing.assert_allclose(np.sqrt(np.mean(a * a, axis=0)), 0.2, rtol=0.25)
    np.testing.assert_allclose(np.mean(a, axis=0), 0.0, atol=0.05)
    # band-limited: no power above bandwidth_hz
    spec = np.abs(np.fft.rfft(a[:, 0]))
    freqs = np.fft.rfftfreq(a.shape[0], 0.05)
    assert spec[freqs > 0.6].max() < 0.05 * spec.max()


def test_random_is_seeded_and_reproducible() -> None:
    t = np.linspace(0.0, 50.0, 101)
    a = sample(built(SPECS["random"]), t)
    b = sample(built(SPECS["random"]), t)
    np.testing.assert_array_equal(a, b)
    c = sample(built({**SPECS["random"], "seed": 8}), t)
    assert np.abs(a - c).max() > 0.05


def test_disturbances_do_not_depend_on_position() -> None:
    for spec in SPECS.values():
        d = built(spec)
        np.testing.assert_array_equal(d.accel(41.0, POS), d.accel(41.0, -10 * POS))


def _of(disturbances: str, agent_id: int, seed: int = 3) -> Disturbance | None:
    sc = load_scenario(SMALL5, [f"disturbances={disturbances}", f"seed={seed}"])
    return disturbances_for(sc, agent_id)


def test_per_agent_composition() -> None:
    spec = (
        "{all: [{kind: constant, accel: [0.1, 0, 0]}],"
        " followers: [{kind: constant, accel: [0, 0.2, 0]}],"
        " '3': [{kind: constant, accel: [0, 0, 0.3]}, {kind: step, t0_s: 5, accel: [1, 0, 0]}],"
        " 4: [{kind: constant, accel: [0, 0, -1]}]}"
    )
    lead = _of(spec, 1)  # small5: 1 and 2 lead, 3..5 follow
    assert lead is not None
    np.testing.assert_allclose(lead.accel(0.0, POS), [0.1, 0, 0])
    f5 = _of(spec, 5)
    assert f5 is not None
    np.testing.assert_allclose(f5.accel(0.0, POS), [0.1, 0.2, 0])
    f3 = _of(spec, 3)
    assert isinstance(f3, Sum)
    np.testing.assert_allclose(f3.accel(0.0, POS), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(f3.accel(6.0, POS), [1.1, 0.2, 0.3])
    f4 = _of(spec, 4)  # integer keys (YAML) work too
    assert f4 is not None
    np.testing.assert_allclose(f4.accel(0.0, POS), [0.1, 0.2, -1.0])
    assert _of("{'3': [{kind: gust, t0_s: 1, duration_s: 2, peak: [1, 0, 0]}]}", 5) is None
    assert _of("{}", 1) is None
    only = _of("{'4': [{kind: constant, accel: [1, 0, 0]}]}", 4)
    assert isinstance(only, Constant)


def test_default_random_seed_differs_per_agent_and_scenario_seed() -> None:
    spec = "{followers: [{kind: random, sigma: 0.2, bandwidth_hz: 0.5}]}"
    t = np.linspace(0.0, 20.0, 41)
    a3, a3b = _of(spec, 3, seed=1), _of(spec, 3, seed=1)
    a4, a3s = _of(spec, 4, seed=1), _of(spec, 3, seed=2)
    assert a3 is not None and a3b is not None and a4 is not None and a3s is not None
    np.testing.assert_array_equal(sample(a3, t), sample(a3b, t))
    assert np.abs(sample(a3, t) - sample(a4, t)).max() > 0.05
    assert np.abs(sample(a3, t) - sample(a3s, t)).max() > 0.05


@pytest.mark.parametrize("kind", list(SPECS))
def test_contract_every_kind(kind: str) -> None:
    d = built(SPECS[kind])
    for t in (0.0, 30.0, 41.5, 1e3):
        a = d.accel(t, POS)
        assert isinstance(a, np.ndarray) and a.shape == (3,) and a.dtype == np.float64
        assert np.all(np.isfinite(a))


@pytest.mark.parametrize(
    ("spec", "field", "shown"),
    [
        ("{kind: hurricane}", "followers[0].kind", "'hurricane'"),
        ("{kind: constant, accel: [1, 2]}", "followers[0].accel", "[1, 2]"),
        ("{kind: gust, t0_s: 1, duration_s: 0, peak: [1, 0, 0]}", "followers[0].duration_s", "0"),
        ("{kind: random, sigma: -1, bandwidth_hz: 1}", "followers[0].sigma", "-1"),
        ("{kind: random, sigma: 1, bandwidth_hz: 1, seed: 1.5}", "followers[0].seed", "1.5"),
        ("{kind: step, t0_s: soon, accel: [1, 0, 0]}", "followers[0].t0_s", "'soon'"),
        ("{kind: step, t0_s: 1, accel: [1, 0, 0], peak: [1, 0, 0]}", "followers[0].peak", "gust"),
    ],
)
def test_spec_errors_name_field_and_value(spec: str, field: str, shown: str) -> None:
    err = scenario_error([f"disturbances.followers=[{spec}]"])
    assert err.field == f"--set disturbances.{field}", str(err)
    assert shown in str(err), str(err)


def test_flight_epoch_shifts_every_kind_onto_flight_time() -> None:
    """The scenario's times are flight times: with the formation starting at sim time 10 s, a
    step at t0_s 5 acts from sim 15 s, a sinusoid has the phase the lab gives it at flight 0."""
    spec = (
        "{followers: [{kind: step, t0_s: 5, accel: [1, 0, 0]},"
        " {kind: sinusoid, amplitude: [0, 0.5, 0], freq_hz: 0.2}]}"
    )
    sc = load_scenario(SMALL5, [f"disturbances={spec}"])
    lab, stack = disturbances_for(sc, 3), disturbances_for(sc, 3, epoch_s=10.0)
    assert lab is not None and stack is not None
    for flight_t in (0.0, 4.9, 5.0, 7.3, 41.0):
        want = lab.accel(flight_t, POS)  # (10 + t) - 10 may differ from t in the last bit
        np.testing.assert_allclose(stack.accel(10.0 + flight_t, POS), want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(stack.accel(14.9, POS)[0], 0.0)  # before flight t 5: no step
    assert stack.accel(15.0, POS)[0] == 1.0
    assert disturbances_for(sc, 1, epoch_s=10.0) is None  # leaders: none, shifted or not
