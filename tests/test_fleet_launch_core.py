"""LaunchCore (pure): ready → start with t0 = shim time + 1 → progress → hold at t0 + duration;
failures (not ready, no acks, stall, crash, Ctrl-C) finish not-ok after holding."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleet.launch_core import Finish, LaunchCore, Publish, Say, Stage, Timeouts
from fleet.metrics import e_m_series
from formation.scenario import Scenario, load_scenario

SMALL5 = Path(__file__).resolve().parent.parent / "configs" / "small5.yaml"


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario(SMALL5)


def _b(d: dict) -> bytes:  # type: ignore[type-arg]
    return json.dumps(d).encode()


def status(core: LaunchCore, vid: int, phase: str, now: float, state: str = "online") -> None:
    core.on_message(
        f"swarm/{core.sc.fleet}/{vid}/status",
        _b({"v": 1, "id": vid, "state": state, "phase": phase, "mode": "OFFBOARD", "armed": True}),
        now,
    )


def shim(core: LaunchCore, t_s: float, now: float, pos: np.ndarray | None = None) -> None:
    veh = {}
    if pos is not None:
        veh = {
            str(i): {"mode": "OFFBOARD", "armed": True, "pos": list(map(float, pos[r]))}
            for r, i in enumerate(core.sc.ids)
        }
    core.on_message(
        f"swarm/{core.sc.fleet}/shim/status",
        _b({"v": 1, "t_s": t_s, "lockstep": True, "timeouts": 2, "vehicles": veh}),
        now,
    )


def ack(core: LaunchCore, cid: str, vid: int, now: float, ok: bool = True) -> None:
    core.on_message(
        f"swarm/{core.sc.fleet}/{vid}/cmd/ack",
        _b({"v": 1, "cmd_id": cid, "id": vid, "ok": ok, "detail": "x"}),
        now,
    )


def pubs(actions: list) -> list[Publish]:  # type: ignore[type-arg]
    return [a for a in actions if isinstance(a, Publish)]


def test_happy_path(sc: Scenario) -> None:
    core = LaunchCore(sc, duration_s=10.0, now_s=0.0)
    assert core.tick(0.1) == []
    shim(core, 3.25, 0.2)
    for vid in sc.ids[:-1]:
        status(core, vid, "ready", 0.3)
    assert pubs(core.tick(0.4)) == []  # one still not ready
    status(core, sc.ids[-1], "ready", 0.5)
    acts = core.tick(0.6)
    (start,) = pubs(acts)
    assert start.topic == "swarm/small5/cmd"
    assert start.payload["cmd"] == "start" and start.payload["v"] == 1
    assert start.payload["t0_s"] == pytest.approx(4.25)
    assert core.stage is Stage.FLYING
    for vid in sc.ids:
        ack(core, start.payload["cmd_id"], vid, 0.7)
    shim(core, 10.0, 1.0, sc.initial_positions())
    line = [a for a in core.tick(1.1) if isinstance(a, Say)]
    assert line and "e_m" in line[0].text and "ready:5" in line[0].text
    shim(core, 14.2, 2.0)
    assert pubs(core.tick(2.1)) == []  # 14.2 < t0 + duration = 14.25
    shim(core, 14.3, 3.0)
    (hold,) = pubs(core.tick(3.1))
    assert hold.payload["cmd"] == "hold" and core.stage is Stage.HOLDING
    assert core.tick(3.2) == []  # waits for the hold acks
    for vid in sc.ids:
        ack(core, hold.payload["cmd_id"], vid, 3.3)
    acts = core.tick(3.4)
    assert acts[-1] == Finish(True, "flight time 10 s reached")
    assert core.tick(3.5) == []


def test_e_m_from_shim_positions(sc: Scenario) -> None:
    core = LaunchCore(sc, duration_s=10.0)
    assert core.e_m_now() is None
    p = sc.initial_positions()
    shim(core, 1.0, 0.0, p)
    want = e_m_series(p[None], sc.row_edges(), sc.desired_edge_bearings(), 3)[0]
    assert core.e_m_now() == pytest.approx(want, rel=1e-3)
    assert want > 0.05
    shim(core, 1.5, 0.0, sc.desired_positions())
    assert core.e_m_now() == pytest.approx(0.0, abs=1e-4)


def test_start_at_fixes_t0_unless_the_fleet_is_ready_late(sc: Scenario) -> None:
    """Lockstep: t0 is the fixed start (a rerun is bit-identical) when the fleet is ready in
    time, else as soon as possible, with a line saying why the rerun may differ."""
    for ready_at, want_t0, late in ((3.25, 10.0, False), (9.5, 10.5, True)):
        core = LaunchCore(sc, duration_s=10.0, start_at_s=10.0)
        shim(core, ready_at, 0.2)
        for vid in sc.ids:
            status(core, vid, "ready", 0.3)
        acts = core.tick(0.6)
        (start,) = pubs(acts)
        assert start.payload["t0_s"] == want_t0 == core.t0_s
        said = " ".join(a.text for a in acts if isinstance(a, Say))
        assert ("later than the start at 10 s" in said) is late, said
        assert f"t0 = {want_t0:.2f} s" in said


def test_not_ready_times_out_naming_the_laggards(sc: Scenario) -> None:
    core = LaunchCore(sc, 10.0, Timeouts(ready_s=5.0), now_s=0.0)
    shim(core, 1.0, 0.0)
    for vid in sc.ids:
        status(core, vid, "ready" if vid != 4 else "preflight", 0.1)
    assert core.tick(4.9) == []
    (fin,) = core.tick(5.1)
    assert isinstance(fin, Finish) and not fin.ok
    assert "4:preflight" in fin.reason and "3:" not in fin.reason


def test_offline_and_garbage_messages(sc: Scenario) -> None:
    core = LaunchCore(sc, 10.0)
    status(core, 3, "ready", 0.0)
    status(core, 3, "ready", 0.0, state="offline")
    assert core.vehicles[3].phase == "offline"
    core.on_message("swarm/small5/3/status", b"{not json", 0.0)
    core.on_message("swarm/small5/3/status", b'{"v": 2}', 0.0)
    core.on_message("swarm/small5/99/status", b'{"v": 1, "phase": "ready"}', 0.0)
    status(core, 4, "ready", 0.0)
    core.on_message("swarm/small5/4/status", b"", 0.0)  # cleared retained: forgotten
    assert core.vehicles[4].phase == "unknown"
    core.on_message("swarm/other/3/status", b'{"v": 1, "phase": "ready"}', 0.0)
    shim(core, float("nan"), 0.0)
    assert core.vehicles[3].phase == "offline" and core.shim_t_s is None
    assert core.ignored == {"bad-json": 1, "bad-version": 1, "unknown-id": 1}


def _started(sc: Scenario, timeouts: Timeouts | None = None) -> tuple[LaunchCore, str]:
    core = LaunchCore(sc, 10.0, timeouts or Timeouts(), now_s=0.0)
    shim(core, 2.0, 0.0)
    for vid in sc.ids:
        status(core, vid, "ready", 0.0)
    (start,) = pubs(core.tick(0.1))
    return core, start.payload["cmd_id"]


def test_missing_start_ack_holds_and_fails(sc: Scenario) -> None:
    core, cid = _started(sc, Timeouts(ack_s=2.0))
    for vid in sc.ids[:-1]:
        ack(core, cid, vid, 0.5)
    shim(core, 2.5, 1.0)
    assert pubs(core.tick(1.0)) == []
    (hold,) = pubs(core.tick(2.2))
    assert hold.payload["cmd"] == "hold"
    (fin,) = [a for a in core.tick(8.0) if isinstance(a, Finish)]
    assert not fin.ok and f"[{sc.ids[-1]}]" in fin.reason


def test_refused_start_holds(sc: Scenario) -> None:
    core, cid = _started(sc)
    ack(core, cid, 3, 0.2, ok=False)
    acts = core.tick(0.3)
    assert pubs(acts)[0].payload["cmd"] == "hold"
    assert "start refused by 3" in core._hold_why


def test_stall_crash_and_interrupt(sc: Scenario) -> None:
    core, cid = _started(sc, Timeouts(stall_s=3.0, hold_s=1.0))
    for vid in sc.ids:
        ack(core, cid, vid, 0.2)
    shim(core, 2.5, 1.0)
    assert pubs(core.tick(3.9)) == []  # 2.9 s since the last progress
    (hold,) = pubs(core.tick(4.1))
    assert hold.payload["cmd"] == "hold"
    fin = core.tick(5.2)[-1]
    assert isinstance(fin, Finish) and not fin.ok and "stalled" in fin.reason

    core, cid = _started(sc)
    core.fail("companion-4 exit 1")
    assert pubs(core.tick(0.2))[0].payload["cmd"] == "hold"
    for vid in sc.ids:
        ack(core, core._hold_cmd or "", vid, 0.3)
    assert core.tick(0.4)[-1] == Finish(False, "companion-4 exit 1")

    core = LaunchCore(sc, 10.0, now_s=0.0)
    core.interrupt("interrupted")
    assert core.tick(0.1) == [Finish(False, "interrupted")]  # nothing started: nothing to hold


def test_hold_is_resent_to_vehicles_that_have_not_acknowledged_it(sc: Scenario) -> None:
    core, cid = _started(sc, Timeouts(hold_s=5.0, hold_resend_s=1.0))
    for vid in sc.ids:
        ack(core, cid, vid, 0.2)
    core.interrupt("interrupted")
    (hold,) = pubs(core.tick(1.0))
    hid = hold.payload["cmd_id"]
    for vid in sc.ids[:-1]:
        ack(core, hid, vid, 1.1)
    assert pubs(core.tick(1.5)) == []  # not a second yet
    (again,) = pubs(core.tick(2.05))
    assert again.payload == hold.payload  # the same command, the same cmd_id
    assert pubs(core.tick(2.5)) == []
    assert len(pubs(core.tick(3.1))) == 1
    ack(core, hid, sc.ids[-1], 3.2)  # the last one answers: done, nothing more is sent
    acts = core.tick(3.3)
    assert pubs(acts) == [] and acts[-1] == Finish(False, "interrupted")
