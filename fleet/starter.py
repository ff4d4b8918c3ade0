"""``fleet start``: the ground station's part of a flight without launching anything — for
vehicles (or containers) that are already running: wait until every companion is ``ready``,
send ``start`` (t0 = shim time + 1 s), report progress, ``hold`` after ``--duration``, exit.

The decisions are ``fleet.launch_core.LaunchCore``'s, the same as ``fleet run``'s; this is only
the MQTT shell around it. The progress line's e_m comes from the shim's ``shim/status`` ground
truth (without a shim there is none). Exit 0 when the flight completed and every vehicle held.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from fleet.launch_core import Finish, LaunchCore, Publish, Say, Timeouts
from formation.mqtt import (
    BrokerSpec,
    add_broker_arguments,
    broker_from_args,
    no_delay,
    refusal_text,
)
from formation.scenario import Scenario, load_scenario


def add_start_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="the scenario file the vehicles fly")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    add_broker_arguments(p, "mqtt://127.0.0.1:1883")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="flight time after t0")
    p.add_argument("--ready-timeout", type=float, default=120.0, metavar="S")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the outcome as JSON")


async def start_flight(
    sc: Scenario, broker: BrokerSpec, duration_s: float, timeouts: Timeouts
) -> tuple[Finish, dict[str, Any]]:
    import aiomqtt

    core = LaunchCore(sc, duration_s, timeouts, now_s=time.monotonic())
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    e_m_last: float | None = None
    async with aiomqtt.Client(**broker.client_kwargs(), identifier=f"fleet-start-{sc.fleet}") as c:
        no_delay(c)  # commands leave at once (formation.mqtt.no_delay)
        for t in ("+/status", "+/cmd/ack", "shim/status"):
            await c.subscribe(f"swarm/{sc.fleet}/{t}", qos=1)

        async def reader() -> None:
            async for m in c.messages:
                payload = m.payload if isinstance(m.payload, bytes | bytearray) else b""
                core.on_message(str(m.topic), bytes(payload), time.monotonic())

        task = asyncio.create_task(reader())
        try:
            while core.finish is None:
                if stop.is_set():
                    core.interrupt("interrupted")
                if task.done():
                    core.fail(f"lost the broker: {task.exception()}")
                for act in core.tick(time.monotonic()):
                    if isinstance(act, Say):
                        print(f"fleet start: {act.text}", file=sys.stderr, flush=True)
                    elif isinstance(act, Publish) and not task.done():
                        await c.publish(act.topic, json.dumps(act.payload), qos=1)
                if core.flight_time_s() is not None:
                    e_m_last = core.e_m_now()
                await asyncio.sleep(0.05)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
    assert core.finish is not None
    return core.finish, {
        "ok": core.finish.ok,
        "reason": core.finish.reason,
        "t0_s": core.t0_s,
        "last_sim_t_s": core.shim_t_s,
        "flown_s": core.flight_time_s(),
        "e_m_final": e_m_last,
        "lockstep_timeouts": core.shim_timeouts,
    }


def start_command(args: argparse.Namespace) -> int:
    import aiomqtt

    sc = load_scenario(args.scenario, args.overrides)
    broker = broker_from_args(args)
    duration = float(args.duration) if args.duration is not None else sc.duration_s
    timeouts = Timeouts(ready_s=float(args.ready_timeout))
    try:
        fin, doc = asyncio.run(start_flight(sc, broker, duration, timeouts))
    except aiomqtt.MqttError as exc:
        print(f"fleet start: error: {refusal_text(exc, broker)}", file=sys.stderr)
        return 1
    print(json.dumps(doc))
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"fleet start: {'ok' if fin.ok else 'FAILED'}: {fin.reason}", file=sys.stderr)
    return 0 if fin.ok else 1
