"""The launcher against stand-in children over a real broker: the start/hold protocol, and the
cleanup when a child crashes (everything stopped, the crash reported, non-zero exit, no process
left behind). The real shim and companions are flown in test_fleet_e2e.py."""

from __future__ import annotations

import asyncio
import json
import os
import sys
from pathlib import Path

import pytest

from fleet.broker import BrokerAddress
from fleet.flight import (
    Flight,
    FlightOptions,
    Programs,
    RunPaths,
    fly_once,
    write_effective_scenario,
)
from fleet.launch_core import Timeouts
from formation.scenario import Scenario, load_scenario

SMALL5 = Path(__file__).resolve().parent.parent / "configs" / "small5.yaml"

FAKE_SHIM = r"""
import argparse, asyncio, json, os, signal, sys
import numpy as np, yaml, aiomqtt
ap = argparse.ArgumentParser(); ap.add_argument("scenario"); ap.add_argument("--broker")
ap.add_argument("--record"); a, _ = ap.parse_known_args()
sc = yaml.safe_load(open(a.scenario))
ids = [ag["id"] for ag in sc["agents"]]
pos = {ag["id"]: ag["initial"] for ag in sc["agents"]}
host, port = a.broker.split("//")[1].split(":")
async def main():
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    t, rows = 0.0, []
    async with aiomqtt.Client(host, int(port)) as c:
        while not stop.is_set():
            t += 0.1
            rows.append(t)
            await c.publish(f"swarm/{sc['fleet']}/shim/status", json.dumps({"v": 1, "t_s": t,
                "lockstep": True, "timeouts": 0, "vehicles": {str(i): {"mode": "OFFBOARD",
                "armed": True, "pos": pos[i]} for i in ids}}))
            try:
                await asyncio.wait_for(stop.wait(), 0.02)
            except TimeoutError:
                pass
    n = len(rows)
    p = np.array([[pos[i] for i in ids]] * n, float)
    np.savez(a.record, t_s=np.array(rows), ids=np.array(ids), pos_enu_m=p,
             cmd_accel_enu_m_s2=np.zeros_like(p), meta_json=json.dumps({"lockstep": True}))
    print("fake shim wrote", n, "rows", flush=True)
asyncio.run(main())
"""

FAKE_COMPANION = r"""
import argparse, asyncio, json, os, signal, sys
import aiomqtt
ap = argparse.ArgumentParser(); ap.add_argument("--id", type=int); ap.add_argument("--scenario")
ap.add_argument("--broker"); ap.add_argument("--record"); ap.add_argument("--controller")
a, _ = ap.parse_known_args()
import yaml
fleet = yaml.safe_load(open(a.scenario))["fleet"]
host, port = a.broker.split("//")[1].split(":")
crash = os.environ.get("FAKE_CRASH_ID") == str(a.id)
hang = os.environ.get("FAKE_HANG_ID") == str(a.id)
async def main():
    stop = asyncio.Event()
    if hang:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    else:
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    st = f"swarm/{fleet}/{a.id}/status"
    will = aiomqtt.Will(st, json.dumps({"v": 1, "id": a.id, "state": "offline"}), 1, True)
    async with aiomqtt.Client(host, int(port), will=will) as c:
        await c.subscribe(f"swarm/{fleet}/cmd", qos=1)
        await c.publish(st, json.dumps({"v": 1, "id": a.id, "state": "online", "phase": "ready"}),
                        qos=1, retain=True)
        async def serve():
            async for m in c.messages:
                cmd = json.loads(m.payload)
                print("got", cmd["cmd"], cmd.get("t0_s"), flush=True)
                await c.publish(f"swarm/{fleet}/{a.id}/cmd/ack", json.dumps({"v": 1,
                    "cmd_id": cmd["cmd_id"], "id": a.id, "ok": True, "detail": ""}), qos=1)
                if cmd["cmd"] == "start" and crash:
                    print("fake companion crashing on purpose", flush=True)
                    os._exit(7)
        task = asyncio.create_task(serve())
        await stop.wait()
        task.cancel()
        await c.publish(st, json.dumps({"v": 1, "id": a.id, "state": "offline"}), qos=1,
                        retain=True)
asyncio.run(main())
"""


@pytest.fixture()
def fakes(tmp_path: Path) -> Programs:
    (tmp_path / "fake_shim.py").write_text(FAKE_SHIM)
    (tmp_path / "fake_companion.py").write_text(FAKE_COMPANION)
    return Programs(
        (sys.executable, str(tmp_path / "fake_shim.py")),
        (sys.executable, str(tmp_path / "fake_companion.py")),
    )


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.split(")")[-1].split()[0] != "Z"


def _descendant_pids() -> set[int]:
    import psutil

    return {p.pid for p in psutil.Process(os.getpid()).children(recursive=True)}


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario(SMALL5)


async def _fly(
    sc: Scenario,
    tmp_path: Path,
    mosquitto: tuple[str, int],
    programs: Programs,
    duration_s: float = 3.0,
    timeouts: Timeouts | None = None,
    stagger: bool = True,
):  # type: ignore[no-untyped-def]
    out = tmp_path / "out"
    scp = write_effective_scenario(sc, out)
    lines: list[str] = []
    res = await asyncio.wait_for(
        fly_once(
            Flight(sc, scp, RunPaths(out, "sta"), BrokerAddress(*mosquitto), duration_s),
            FlightOptions(
                timeouts=timeouts
                or Timeouts(
                    ready_s=20.0, ack_s=5.0, stall_s=10.0, hold_s=3.0, stop_companions_s=2.0
                ),
                programs=programs,
                stagger=stagger,
            ),
            log=lines.append,
        ),
        timeout=60.0,
    )
    return res, lines, out


@pytest.mark.integration
@pytest.mark.parametrize("stagger", [True, False], ids=["one-at-a-time", "all-at-once"])
async def test_protocol_start_progress_hold(
    sc: Scenario, tmp_path: Path, mosquitto: tuple[str, int], fakes: Programs, stagger: bool
) -> None:
    before = _descendant_pids()
    res, lines, out = await _fly(sc, tmp_path, mosquitto, fakes, duration_s=3.0, stagger=stagger)
    assert res.ok, (res.reason, res.problems, lines)
    assert res.reason == "flight time 3 s reached"
    assert res.t0_s is not None and res.last_sim_t_s is not None
    assert res.last_sim_t_s >= res.t0_s + 3.0
    assert res.last_sim_t_s < res.t0_s + 3.0 + 1.0  # stops promptly once the time is reached
    assert any("e_m" in ln for ln in lines)
    log3 = (out / "sta" / "logs" / "companion-3.log").read_text()
    assert f"got start {res.t0_s}" in log3 and "got hold" in log3
    assert (out / "sta" / "truth.npz").exists()
    run = json.loads((out / "sta" / "run.json").read_text())
    assert run["ok"] and run["t0_s"] == res.t0_s and run["duration_s"] == 3.0
    assert all(code in (0, -15) for code in res.exit_codes.values()), res.exit_codes
    assert _descendant_pids() - before == set()


@pytest.mark.integration
async def test_crash_stops_everything_and_is_reported(
    sc: Scenario,
    tmp_path: Path,
    mosquitto: tuple[str, int],
    fakes: Programs,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("FAKE_CRASH_ID", "4")
    monkeypatch.setenv("FAKE_HANG_ID", "5")  # and one ignores SIGTERM: it must get SIGKILL
    before = _descendant_pids()
    res, lines, out = await _fly(sc, tmp_path, mosquitto, fakes, duration_s=30.0)
    assert not res.ok
    assert res.reason == "companion-4 exit 7"
    (crash,) = res.crashes
    assert crash.name == "companion-4" and crash.returncode == 7
    assert "crashing on purpose" in crash.describe()
    assert any("CRASH: companion-4" in ln for ln in lines)
    assert res.exit_codes["companion-5"] == -9
    assert res.exit_codes["shim"] in (0, -15)
    assert (out / "sta" / "truth.npz").exists()  # the shim was stopped with SIGTERM: it flushed
    run = json.loads((out / "sta" / "run.json").read_text())
    assert not run["ok"] and "companion-4" in run["crashes"][0]
    assert _descendant_pids() - before == set()
    assert res.wall_s < 40.0


@pytest.mark.integration
async def test_not_ready_fails_and_cleans_up(
    sc: Scenario, tmp_path: Path, mosquitto: tuple[str, int]
) -> None:
    sleeper = (sys.executable, "-c", "import time; time.sleep(60)")
    import aiomqtt

    # regression: a previous flight's retained "ready" must not start this one
    async with aiomqtt.Client(*mosquitto) as c:
        for vid in sc.ids:
            await c.publish(
                f"swarm/{sc.fleet}/{vid}/status",
                json.dumps({"v": 1, "id": vid, "state": "online", "phase": "ready"}),
                qos=1,
                retain=True,
            )
    before = _descendant_pids()
    res, _, _ = await _fly(
        sc,
        tmp_path,
        mosquitto,
        Programs(sleeper, sleeper),
        timeouts=Timeouts(ready_s=1.0, stop_companions_s=2.0),
    )
    assert not res.ok and "not ready within 1 s" in res.reason
    assert "no shim/status" in res.reason
    assert any("no ground truth" in p for p in res.problems)
    assert _descendant_pids() - before == set()
