"""Sim-time pacing and the lockstep gate (pure: wall time is passed in, never read).

Sim time is counted in integer ticks of 1 ms (the physics step), so that frame times and
``time_boot_ms`` are exact.

- ``realtime``: sim time follows the wall clock times ``speed``.
- ``lockstep``: when no vehicle is gated (none armed in OFFBOARD) time runs like ``realtime``.
  When some are, the sim runs as fast as it can, but it stops at the publication of each
  bearing frame (``hold``) until every gated vehicle has sent a valid setpoint whose
  ``time_boot_ms`` is at least the frame's time, or until ``timeout_s`` of wall time has
  passed (counted in ``timeouts``). After a gate opens, pacing is re-anchored, so the sim never
  "catches up" on wall time spent waiting.

When the machine cannot keep the pace (too many vehicles), the sim runs as fast as it can but
never owes more than ``MAX_LAG_TICKS`` to the wall clock (``overruns`` counts the debts
forgiven), so it does not sprint to catch up when the load drops.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

FREE_RUN_TICKS = 1 << 30  # "as far as you like": the caller bounds its own batch
MAX_LAG_TICKS = 200  # paced runs that fall this far behind the wall clock stop owing the debt


@dataclass(frozen=True)
class Gate:
    frame_ms: int  # the frame's measurement time; setpoints must carry time_boot_ms >= this
    tick: int  # sim tick the sim is held at
    since_wall_s: float


@dataclass(frozen=True)
class GateVerdict:
    """Result of ``SimClock.poll``: ``open`` (the sim may go on), ``timed_out`` (it opened by
    timeout; ``missing`` lists who did not answer), else ``wait_s`` of wall time left."""

    open: bool
    timed_out: bool = False
    missing: tuple[int, ...] = ()
    wait_s: float = 0.0


def missing_answers(
    last_setpoint_ms: Mapping[int, int | None], gated: Iterable[int], frame_ms: int
) -> tuple[int, ...]:
    """Gated vehicle ids whose last valid setpoint is older than ``frame_ms`` (or absent)."""
    out = []
    for i in gated:
        t = last_setpoint_ms.get(i)
        if t is None or t < frame_ms:
            out.append(i)
    return tuple(sorted(out))


class SimClock:
    def __init__(self, *, lockstep: bool, speed: float, timeout_s: float, wall0_s: float) -> None:
        if not speed > 0:
            raise ValueError(f"speed: must be > 0, got {speed!r}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s!r}")
        self.lockstep = lockstep
        self.speed = float(speed)
        self.timeout_s = float(timeout_s)
        self.tick = 0
        self.timeouts = 0
        self.gates = 0
        self.overruns = 0
        self.gate: Gate | None = None
        self._anchor_tick = 0
        self._anchor_wall_s = float(wall0_s)
        self._free_running = False

    @property
    def t_s(self) -> float:
        return self.tick / 1000.0

    def reanchor(self, wall_s: float) -> None:
        self._anchor_tick = self.tick
        self._anchor_wall_s = wall_s

    def paced_tick(self, wall_s: float) -> int:
        """The tick wall-clock pacing allows at ``wall_s``."""
        return self._anchor_tick + math.floor(
            (wall_s - self._anchor_wall_s) * self.speed * 1000.0 + 1e-6
        )

    def target_tick(self, wall_s: float, any_gated: bool) -> int:
        """Up to which tick the sim may step now (the current tick while a gate holds)."""
        if self.gate is not None:
            return self.tick
        free = self.lockstep and any_gated
        if free != self._free_running:  # switching between free run and pacing
            self._free_running = free
            self.reanchor(wall_s)
        if free:
            return self.tick + FREE_RUN_TICKS
        paced = self.paced_tick(wall_s)
        if paced - self.tick > MAX_LAG_TICKS:
            self.overruns += 1
            self._anchor_tick = self.tick + MAX_LAG_TICKS
            self._anchor_wall_s = wall_s
            paced = self._anchor_tick
        return max(self.tick, paced)

    def advance(self, ticks: int = 1) -> None:
        self.tick += ticks

    def hold(self, frame_ms: int, wall_s: float) -> None:
        """Stop at the current tick until the frame at ``frame_ms`` is answered (lockstep)."""
        if self.lockstep:
            self.gate = Gate(frame_ms, self.tick, wall_s)
            self.gates += 1

    def poll(self, wall_s: float, missing: tuple[int, ...]) -> GateVerdict:
        """Decide the held gate given who has not answered yet."""
        g = self.gate
        if g is None:
            return GateVerdict(open=True)
        if not missing:
            self.gate = None
            self.reanchor(wall_s)
            return GateVerdict(open=True)
        waited = wall_s - g.since_wall_s
        if waited >= self.timeout_s:
            self.gate = None
            self.timeouts += 1
            self.reanchor(wall_s)
            return GateVerdict(open=True, timed_out=True, missing=missing)
        return GateVerdict(open=False, missing=missing, wait_s=self.timeout_s - waited)
