"""The ``companion`` CLI with timing probes, for bench_companion.py's cause analysis (never used
in flight): ``python benchmarks/companion_trace.py OUT.json <companion arguments>``.

Probes (all ``time.perf_counter`` — CLOCK_MONOTONIC, the same clock in every process on the
machine, so the benchmark can line them up with its own publish and arrival times):
- per bearing frame: when paho's socket read began (the event loop woke for the broker's
  bytes), when paho handed the message to aiomqtt, when the core got it and when it returned,
  and the CPU time the core's handling took (wall ≫ CPU: the process was preempted);
- every event-loop callback that ran longer than 1 ms (start, duration, what it was);
- every garbage collection (start, duration, generation);
- every flight-record save (start, duration, on the loop and in its thread).

Written as JSON at exit. The probes cost a few µs per callback; the figures without them are
bench_companion.py's untraced runs.
"""

from __future__ import annotations

import asyncio
import atexit
import gc
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

SLOW_CALLBACK_S = 0.001
_T_S = re.compile(rb'"t_s":\s*([0-9.]+)')

events: dict[str, list[Any]] = {"frames": [], "slow": [], "gc": [], "save": [], "read": []}
_read_start = [0.0]


def _install() -> None:
    import aiomqtt.client as ac
    import paho.mqtt.client as pc

    from companion import app as capp
    from companion import core as ccore
    from companion import record as crec

    # the event loop's callbacks
    orig_run = asyncio.events.Handle._run

    def run(self: asyncio.events.Handle) -> None:
        t = time.perf_counter()
        orig_run(self)
        d = time.perf_counter() - t
        if d > SLOW_CALLBACK_S:
            events["slow"].append((t, d, repr(self)[:160]))

    asyncio.events.Handle._run = run  # type: ignore[method-assign]

    # garbage collections
    gc_t = [0.0]

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            gc_t[0] = time.perf_counter()
        else:
            t = gc_t[0]
            events["gc"].append((t, time.perf_counter() - t, info.get("generation")))

    gc.callbacks.append(on_gc)

    # paho's socket reads and its hand-over to aiomqtt
    orig_read = pc.Client.loop_read

    def loop_read(self: Any, *a: Any, **k: Any) -> Any:
        _read_start[0] = time.perf_counter()
        return orig_read(self, *a, **k)

    pc.Client.loop_read = loop_read  # type: ignore[method-assign]
    orig_on_message = ac.Client._on_message

    def on_message(self: Any, client: Any, userdata: Any, message: Any) -> None:
        m = _T_S.search(message.payload[:200]) if message.topic.endswith("/bearings") else None
        if m is not None:
            events["read"].append((float(m.group(1)), _read_start[0], time.perf_counter()))
        orig_on_message(self, client, userdata, message)

    ac.Client._on_message = on_message  # type: ignore[method-assign]

    # the core's handling of a frame
    orig_on_bearings = ccore.CompanionCore.on_bearings

    def on_bearings(self: Any, payload: Any, now_s: float) -> Any:
        t, c = time.perf_counter(), time.thread_time()
        out = orig_on_bearings(self, payload, now_s)
        t1, c1 = time.perf_counter(), time.thread_time()
        m = _T_S.search(bytes(payload[:200]) if isinstance(payload, bytes) else payload.encode())
        if m is not None:
            events["frames"].append((float(m.group(1)), t, t1, c1 - c))
        return out

    ccore.CompanionCore.on_bearings = on_bearings  # type: ignore[method-assign]

    # record saves: on the loop (snapshot) and the file write in its thread
    orig_save = capp.CompanionApp.save_record

    async def save_record(self: Any, *a: Any, **k: Any) -> None:
        t = time.perf_counter()
        await orig_save(self, *a, **k)
        events["save"].append(("total", t, time.perf_counter() - t))

    capp.CompanionApp.save_record = save_record  # type: ignore[method-assign]
    for name in ("write_segment", "finish_record"):
        f = getattr(crec, name, None)
        if f is None:
            continue

        def wrapped(*a: Any, _f: Any = f, _n: str = name, **k: Any) -> Any:
            t = time.perf_counter()
            try:
                return _f(*a, **k)
            finally:
                events["save"].append((_n, t, time.perf_counter() - t))

        setattr(crec, name, wrapped)


def main() -> int:
    out = Path(sys.argv[1])
    atexit.register(lambda: out.write_text(json.dumps(events)))
    _install()
    from companion.cli import main as cli_main

    return cli_main(sys.argv[2:])


if __name__ == "__main__":
    sys.exit(main())
