"""Pacing and the lockstep gate (pure: wall time passed in)."""

from __future__ import annotations

import pytest

from sitl_shim.clock import FREE_RUN_TICKS, MAX_LAG_TICKS, SimClock, missing_answers


def test_realtime_paces_by_wall_clock_times_speed() -> None:
    c = SimClock(lockstep=False, speed=2.0, timeout_s=0.5, wall0_s=100.0)
    assert c.target_tick(100.0, any_gated=True) == 0
    assert c.target_tick(100.05, any_gated=True) == 100  # never free-runs in realtime
    c.advance(100)
    assert c.target_tick(100.1, any_gated=True) == 200
    c.advance(100)
    assert c.t_s == 0.2
    c.hold(200, 100.1)  # a no-op in realtime
    assert c.gate is None


def test_lockstep_without_gated_vehicles_is_paced() -> None:
    c = SimClock(lockstep=True, speed=1.0, timeout_s=0.5, wall0_s=0.0)
    assert c.target_tick(0.1, any_gated=False) == 100


def test_lockstep_free_runs_then_holds_until_answered() -> None:
    c = SimClock(lockstep=True, speed=1.0, timeout_s=0.5, wall0_s=0.0)
    assert c.target_tick(0.0, any_gated=True) == FREE_RUN_TICKS
    c.advance(20)
    c.hold(20, wall_s=0.001)
    assert c.target_tick(0.002, any_gated=True) == 20  # held
    v = c.poll(0.01, missing=(3, 4))
    assert not v.open and v.missing == (3, 4) and v.wait_s == pytest.approx(0.491)
    v = c.poll(0.02, missing=())
    assert v.open and not v.timed_out and c.gate is None and c.timeouts == 0
    assert c.gates == 1


def test_lockstep_timeout_is_counted_and_reanchors() -> None:
    c = SimClock(lockstep=True, speed=1.0, timeout_s=0.5, wall0_s=0.0)
    c.advance(20)
    c.hold(20, wall_s=1.0)
    assert not c.poll(1.499, missing=(5,)).open
    v = c.poll(1.5, missing=(5,))
    assert v.open and v.timed_out and v.missing == (5,)
    assert c.timeouts == 1
    # after a gate, pacing restarts from here: no catching up on wall time spent waiting
    assert c.target_tick(1.6, any_gated=False) == 20 + 100


def test_missing_answers_uses_time_boot_ms() -> None:
    last = {3: 19, 4: 20, 5: None, 6: 25}
    assert missing_answers(last, [3, 4, 5, 6], 20) == (3, 5)
    assert missing_answers(last, [], 20) == ()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="speed"):
        SimClock(lockstep=True, speed=0.0, timeout_s=0.5, wall0_s=0.0)
    with pytest.raises(ValueError, match="timeout_s"):
        SimClock(lockstep=True, speed=1.0, timeout_s=-1, wall0_s=0.0)


def test_an_overloaded_sim_does_not_sprint_to_catch_up() -> None:
    c = SimClock(lockstep=False, speed=1.0, timeout_s=0.5, wall0_s=0.0)
    assert c.target_tick(5.0, any_gated=False) == MAX_LAG_TICKS  # 5 s behind: debt forgiven
    assert c.overruns == 1
    c.advance(MAX_LAG_TICKS)
    assert c.target_tick(5.1, any_gated=False) == MAX_LAG_TICKS + 100  # paced from here on
    assert c.overruns == 1
