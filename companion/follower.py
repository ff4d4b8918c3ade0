"""The follower's bearing-only control core: bearings in, acceleration command out (pure).

One law for a batch of followers (``FollowerGroup``): the companion process runs a group of one
(``BearingFollower``, bearings by neighbour id), the in-process simulator (``fleet lab``) all its
followers in one group, with every edge's bearing as one array. Each follower keeps one rate
estimator per neighbour (the edges of one estimator batch), forms

    e_i = −Σ_j (g_ij − g*_ij),     ε_i = −Σ_j ġ_ij   (ġ from the estimators)

and runs the configured controller. Positions and velocities are never used (Assumption 3).
A neighbour without a sample newer than ``stale_after_s`` makes the step unhealthy: the output
is then a zero acceleration and the caller decides what to do (the companion requests Hold).

The follower knows what it commands: every command it computes is passed to each estimator as
its known input (``RateEstimator.known_input``), and a caller that sends something else (a zero
setpoint outside the formation) says so with ``note_command``. ``distances_m`` gives each
neighbour's prior distance (the desired one) to the estimators that use it.

``weights`` (default 1 on every edge) weigh the edges in both sums, ``e_i = −Σ_j w_ij (g_ij −
g*_ij)`` and ``ε_i = −Σ_j w_ij ġ_ij``, so ε stays the rate of e; any positive weights keep the
equilibrium (the weighted bearing Laplacian has the unweighted one's null space). The scenario's
``controller.leader_weight`` weighs the edges to leaders, which carry the formation's motion.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.controllers import BatchOutput, Controller, ControlOutput
from companion.estimators import RateEstimator, RateEstimators, estimator_batch

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
_any = np.logical_or.reduce


@dataclass(frozen=True)
class FollowerStep:
    """Result of one follower update at sensor time ``t_s``."""

    t_s: float
    output: ControlOutput
    e: FloatArray
    eps: FloatArray
    healthy: bool
    stale: tuple[int, ...]  # neighbour ids without a fresh sample
    rejected: tuple[int, ...]  # neighbour samples refused by their estimator in this frame
    # the neighbours' rate estimates the command read (rows in ``neighbours`` order): what the
    # flight record keeps, so it needs no second prediction after the new command
    rates: FloatArray | None = None

    @property
    def accel_m_s2(self) -> FloatArray:
        return self.output.accel_m_s2


@dataclass(frozen=True)
class GroupStep:
    """One command of a ``FollowerGroup`` at sensor time ``t_s``: rows are followers, ``stale``
    marks the edges without a fresh sample."""

    t_s: float
    output: BatchOutput
    e: FloatArray
    eps: FloatArray
    healthy: BoolArray
    stale: BoolArray
    rates: FloatArray | None = None  # the edges' rate estimates the command read (raw)

    @property
    def accel_m_s2(self) -> FloatArray:
        """What is commanded ``(n, 3)``: the controller's, zero for an unhealthy follower."""
        return self.output.accel_m_s2


class FollowerGroup:
    """``n`` followers as one batch. Their edges (follower by follower, neighbours in
    ascending id) are the rows of one estimator batch; the controller has ``n`` agents.

    A follower with a neighbour without a sample newer than ``stale_after_s`` is unhealthy: a
    zero command, its controller state untouched."""

    def __init__(
        self,
        agent_ids: Sequence[int],
        desired: Sequence[Mapping[int, FloatArray]],
        controller: Controller,
        estimator_factory: Callable[..., RateEstimator],
        stale_after_s: float = 0.5,
        distances_m: Sequence[Mapping[int, float] | None] | None = None,
        weights: Sequence[Mapping[int, float] | None] | None = None,
    ) -> None:
        if len(desired) != len(agent_ids):
            raise ValueError("one desired-bearing map per follower")
        for aid, d in zip(agent_ids, desired, strict=True):
            if not d:
                raise ValueError(f"follower {aid} has no neighbours")
        self.agent_ids = tuple(agent_ids)
        self.n = len(self.agent_ids)
        self.neighbours = tuple(tuple(sorted(d)) for d in desired)
        counts = [len(nb) for nb in self.neighbours]
        self.m = sum(counts)
        self.starts = np.cumsum([0, *counts[:-1]]).astype(np.intp)
        self.owner = np.repeat(np.arange(self.n), counts)
        self.g_star = np.array(
            [
                np.asarray(d[j], dtype=float)
                for d, nb in zip(desired, self.neighbours, strict=True)
                for j in nb
            ]
        ).reshape(self.m, 3)
        dist: list[float | None] | None = None
        if distances_m is not None:
            dist = [
                None if dm is None else dm.get(j)
                for dm, nb in zip(distances_m, self.neighbours, strict=True)
                for j in nb
            ]
        self.weights: FloatArray | None = None  # (m, 1) per edge, None: all 1
        if weights is not None:
            w = np.array(
                [
                    1.0 if wm is None else float(wm.get(j, 1.0))
                    for wm, nb in zip(weights, self.neighbours, strict=True)
                    for j in nb
                ]
            )
            if not bool(np.all(np.isfinite(w) & (w > 0))):
                raise ValueError("edge weights must be finite and > 0")
            if bool(np.any(w != 1.0)):
                self.weights = w[:, None]
        self._check(controller)
        self.controller = controller
        self.estimators: RateEstimators = estimator_batch(estimator_factory, dist, self.m)
        self.stale_after_s = stale_after_s
        self._all_healthy = np.ones(self.n, dtype=bool)
        self._all_healthy.flags.writeable = False  # handed out by every healthy step

    def _check(self, controller: Controller) -> None:
        if controller.n_agents != self.n:
            raise ValueError(f"a controller of {controller.n_agents} agents for {self.n} followers")

    def reset(self) -> None:
        self.controller.reset()
        self.estimators.reset()

    def set_controller(self, controller: Controller) -> None:
        """Switch controllers; the new one starts from rest."""
        self._check(controller)
        controller.reset()
        self.controller = controller

    def observe(self, t_s: float, g: FloatArray, idx: NDArray[np.intp] | None = None) -> BoolArray:
        """Bearings ``g`` of edges ``idx`` (None: every edge, in order) measured at ``t_s``;
        which samples were accepted."""
        return self.estimators.update_many(t_s, g, idx)

    def note_command(self, t_s: float, accel_m_s2: FloatArray) -> None:
        """Follower ``k`` is commanded ``accel_m_s2[k]`` from ``t_s`` on (the known input)."""
        if self.estimators.uses_input:
            self.estimators.known_input_many(t_s, accel_m_s2[self.owner])

    def command(self, t_s: float) -> GroupStep:
        """Every follower's command at time ``t_s`` from the latest estimates."""
        est = self.estimators
        times = est.times
        # NaN (no sample yet): stale; a NaN time makes no sample late (the controller refuses it)
        late = np.isnan(times) if math.isnan(t_s) else ~(t_s - times <= self.stale_after_s)
        stale: BoolArray = late
        diff = est.bearings - self.g_star
        rates = raw_rates = est.rates
        any_stale = bool(_any(stale))
        if any_stale:  # a stale edge counts as at its desired bearing, at rest
            diff = np.where(stale[:, None], 0.0, diff)
            rates = np.where(stale[:, None], 0.0, rates)
            healthy = ~np.logical_or.reduceat(stale, self.starts)
        else:
            healthy = self._all_healthy
        if self.weights is not None:
            diff = diff * self.weights
            rates = rates * self.weights
        e = -np.add.reduceat(diff, self.starts, axis=0)
        eps = -np.add.reduceat(rates, self.starts, axis=0)
        out = self.controller.update_batch(t_s, e, eps, healthy if any_stale else None)
        self.note_command(t_s, out.accel_m_s2)
        return GroupStep(t_s, out, e, eps, healthy, stale, raw_rates)


class BearingFollower:
    """One follower (a ``FollowerGroup`` of one) with its bearings by neighbour id: the
    companion's control core."""

    def __init__(
        self,
        agent_id: int,
        desired: Mapping[int, FloatArray],
        controller: Controller,
        estimator_factory: Callable[..., RateEstimator],
        stale_after_s: float = 0.5,
        distances_m: Mapping[int, float] | None = None,
        weights: Mapping[int, float] | None = None,
    ) -> None:
        self.agent_id = agent_id
        self.group = FollowerGroup(
            [agent_id],
            [desired],
            controller,
            estimator_factory,
            stale_after_s,
            None if distances_m is None else [distances_m],
            None if weights is None else [weights],
        )
        self.neighbours = self.group.neighbours[0]
        self._col = {j: i for i, j in enumerate(self.neighbours)}
        self._views: dict[int, RateEstimator] | None = None

    @property
    def controller(self) -> Controller:
        return self.group.controller

    @property
    def stale_after_s(self) -> float:
        return self.group.stale_after_s

    @stale_after_s.setter
    def stale_after_s(self, value: float) -> None:
        self.group.stale_after_s = value

    @property
    def estimators(self) -> dict[int, RateEstimator]:
        """Each neighbour's estimator (the edges of the group's batch)."""
        if self._views is None:
            est = self.group.estimators
            self._views = {j: est.edge(i) for j, i in self._col.items()}
        return self._views

    def reset(self) -> None:
        self.group.reset()
        self._views = None

    def note_command(self, t_s: float, accel_m_s2: FloatArray) -> None:
        """The follower's vehicle is commanded ``accel_m_s2`` [m/s²; ENU] from sensor time
        ``t_s`` on (the estimators' known input). ``command`` calls it with what it computes."""
        self.group.note_command(t_s, np.asarray(accel_m_s2, dtype=float).reshape(1, 3))

    def set_controller(self, controller: Controller) -> None:
        """Switch controllers (fleet command ``set-controller``); the new one starts from rest."""
        self.group.set_controller(controller)

    def observe(self, t_s: float, bearings: Mapping[int, FloatArray]) -> tuple[int, ...]:
        """Feed the bearings of one frame measured at sensor time ``t_s`` (neighbours may be
        missing from a frame). Returns the neighbours whose sample was refused."""
        col = self._col
        nb = self.neighbours
        if len(bearings) == len(nb) and all(j in bearings for j in nb):  # the usual frame
            try:
                g = np.array([bearings[j] for j in nb], dtype=float)
            except (TypeError, ValueError):
                g = None
            if g is not None and g.shape == (len(nb), 3):
                acc = self.group.observe(t_s, g).tolist()
                return tuple(j for j in bearings if not acc[col[j]])
        ok: dict[int, bool] = {}
        idx: list[int] = []
        rows: list[FloatArray] = []
        for j, gj in bearings.items():
            i = col.get(j)
            try:
                ga = np.asarray(gj, dtype=float) if i is not None else None
            except (TypeError, ValueError):
                ga = None
            if i is None or ga is None or ga.shape != (3,):
                ok[j] = False
                continue
            ok[j] = True
            idx.append(i)
            rows.append(ga)
        if idx:
            acc_ = self.group.observe(t_s, np.array(rows), np.array(idx, dtype=np.intp))
            for i, a in zip(idx, acc_.tolist(), strict=True):
                ok[nb[i]] = a
        return tuple(j for j, a in ok.items() if not a)

    def command(self, t_s: float, rejected: tuple[int, ...] = ()) -> FollowerStep:
        """Compute the command at time ``t_s`` from the latest estimates."""
        step = self.group.command(t_s)
        e, eps = step.e[0], step.eps[0]
        if not bool(step.healthy[0]):
            stale = tuple(
                j for j, st in zip(self.neighbours, step.stale.tolist(), strict=True) if st
            )
            zero = np.zeros(3)
            out = ControlOutput(t_s, zero, zero, False)
            return FollowerStep(t_s, out, e, eps, False, stale, rejected, step.rates)
        return FollowerStep(t_s, step.output.row(0), e, eps, True, (), rejected, step.rates)

    def update(self, t_s: float, bearings: Mapping[int, FloatArray]) -> FollowerStep:
        """``observe`` a frame, then ``command`` at its time (the event-driven drive)."""
        return self.command(t_s, self.observe(t_s, bearings))
