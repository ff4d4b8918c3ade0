"""Disturbance library: additive accelerations on a vehicle (the paper's Δ_i), pure.

One contract (``Disturbance``): ``accel(t_s, pos_m) -> ndarray(3)`` [m/s²; ENU] at flight time
``t_s`` (0 at the formation's start; the shim shifts its sim clock by ``--flight-epoch``) and
position ``pos_m`` [m; ENU]. Every kind is bounded and Lipschitz in time (the paper's Assumption 1)
except ``step``, which is bounded and piecewise constant (a deliberate violation for robustness
tests). Random kinds are seeded and reproducible.

Scenario form (validated by ``formation.schema``; built by ``disturbance_from_spec``), one list
per agent id, ``all`` or ``followers``::

    {kind: constant, accel: [ax, ay, az]}
    {kind: step, t0_s: 30, accel: [..]}
    {kind: sinusoid, amplitude: [..], freq_hz: 0.2, phase_rad: 0, offset: [..]}
    {kind: gust, t0_s: 40, duration_s: 3, peak: [..]}          # 1 − cos gust
    {kind: random, sigma: 0.2, bandwidth_hz: 0.5, seed: 7}      # band-limited, |a_axis| ≤ 4 sigma
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from formation.scenario import Scenario
from formation.schema import (
    ConstantDisturbance,
    GustDisturbance,
    RandomDisturbance,
    SinusoidDisturbance,
    StepDisturbance,
)
from formation.schema import Disturbance as DisturbanceSpec

FloatArray = NDArray[np.float64]


class Disturbance(Protocol):
    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray: ...


@dataclass(frozen=True)
class Constant:
    accel_m_s2: tuple[float, float, float]

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        return np.array(self.accel_m_s2, dtype=float)


@dataclass(frozen=True)
class Step:
    t0_s: float
    accel_m_s2: tuple[float, float, float]

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        if t_s >= self.t0_s:
            return np.array(self.accel_m_s2, dtype=float)
        return np.zeros(3)


@dataclass(frozen=True)
class Sinusoid:
    amplitude_m_s2: tuple[float, float, float]
    freq_hz: float
    phase_rad: float = 0.0
    offset_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # the tuples as arrays, built once (accel runs every physics step of every vehicle)
    _offset: NDArray[Any] = field(init=False, repr=False, compare=False)
    _amplitude: NDArray[Any] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_offset", np.array(self.offset_m_s2))
        object.__setattr__(self, "_amplitude", np.array(self.amplitude_m_s2))

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        s = math.sin(2 * math.pi * self.freq_hz * t_s + self.phase_rad)
        out: FloatArray = self._offset + self._amplitude * s
        return out


@dataclass(frozen=True)
class Gust:
    """1 − cos gust: ``peak · (1 − cos(2π (t − t0)/T)) / 2`` for t0 ≤ t ≤ t0 + T."""

    t0_s: float
    duration_s: float
    peak_m_s2: tuple[float, float, float]

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        tau = t_s - self.t0_s
        if 0.0 <= tau <= self.duration_s:
            w = 0.5 * (1.0 - math.cos(2 * math.pi * tau / self.duration_s))
            return np.array(self.peak_m_s2) * w
        return np.zeros(3)


@dataclass
class BandLimitedRandom:
    """Seeded sum of ``n_modes`` sinusoids per axis with frequencies uniform in
    (0, bandwidth_hz] and random phases, scaled so each axis has RMS ``sigma`` [m/s²]; bounded by
    ``sigma·sqrt(2·n_modes)`` and Lipschitz with constant ≤ 2π·bandwidth·bound."""

    sigma_m_s2: float
    bandwidth_hz: float
    seed: int = 0
    n_modes: int = 8
    _f: FloatArray = field(init=False, repr=False)
    _ph: FloatArray = field(init=False, repr=False)
    _amp: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self._f = rng.uniform(0.05, 1.0, size=(3, self.n_modes)) * self.bandwidth_hz
        self._ph = rng.uniform(0.0, 2 * math.pi, size=(3, self.n_modes))
        self._amp = self.sigma_m_s2 * math.sqrt(2.0 / self.n_modes)

    @property
    def bound_m_s2(self) -> float:
        return self._amp * self.n_modes

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        return np.asarray(
            self._amp * np.sin(2 * math.pi * self._f * t_s + self._ph).sum(axis=1), dtype=float
        )


@dataclass(frozen=True)
class Shifted:
    """``part`` on flight time: ``accel(t)`` is ``part.accel(t − epoch_s)``, so that a scenario's
    ``t0_s: 40`` comes 40 s after the formation's start on a sim clock that also ran the
    take-off and the hold (the lab's time is flight time from 0)."""

    part: Disturbance
    epoch_s: float

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        return self.part.accel(t_s - self.epoch_s, pos_m)


@dataclass(frozen=True)
class Sum:
    parts: tuple[Disturbance, ...]

    def accel(self, t_s: float, pos_m: FloatArray) -> FloatArray:
        out = np.zeros(3)
        for p in self.parts:
            out += p.accel(t_s, pos_m)
        return out


def disturbance_from_spec(spec: DisturbanceSpec, seed: int = 0) -> Disturbance:
    """Build one disturbance from its validated scenario spec; ``seed`` is the default seed of
    a ``random`` kind."""
    match spec:
        case ConstantDisturbance():
            return Constant(spec.accel)
        case StepDisturbance():
            return Step(spec.t0_s, spec.accel)
        case SinusoidDisturbance():
            return Sinusoid(spec.amplitude, spec.freq_hz, spec.phase_rad, spec.offset)
        case GustDisturbance():
            return Gust(spec.t0_s, spec.duration_s, spec.peak)
        case RandomDisturbance():
            return BandLimitedRandom(
                spec.sigma, spec.bandwidth_hz, seed=seed if spec.seed is None else spec.seed
            )
    raise TypeError(f"not a disturbance spec: {spec!r}")


def disturbances_for(sc: Scenario, agent_id: int, epoch_s: float = 0.0) -> Disturbance | None:
    """The summed disturbance of one agent (the scenario's ``all``, ``followers`` for a
    follower, and its own id's list), or None. A ``random`` kind without its own seed is
    seeded from the scenario seed and the agent id. The scenario's times are flight times:
    ``epoch_s`` is the time of the formation's start on the clock ``accel`` is called with."""
    parts = [
        disturbance_from_spec(d, sc.seed * 1000 + agent_id) for d in sc.disturbance_specs(agent_id)
    ]
    if not parts:
        return None
    d: Disturbance = parts[0] if len(parts) == 1 else Sum(tuple(parts))
    return d if epoch_s == 0.0 else Shifted(d, float(epoch_s))
