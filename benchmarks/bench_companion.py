"""Latency of one companion process at 50 Hz, as distributions: bearing-frame-in →
setpoint-out inside the process (the flight record's ``latency_ms``) and the MQTT publish →
the setpoint's arrival at the autopilot's UDP port; with the process's CPU and memory, the
machine's load average around each run, and (``--trace``) where the time of the slowest
frames went.

Set-up (all loopback): Mosquitto as ``fleet run`` starts it (``fleet.broker.start_mosquitto``:
Nagle off), the ``companion`` CLI for follower 3 of configs/paper10.yaml, a minimal autopilot
stand-in here (HEARTBEAT in OFFBOARD, armed, LOCAL_POSITION_NED at 30 Hz at the vehicle's
initial position so that form-up settles at once) that receives the setpoints, and a publisher
of bearing frames at ``--hz``. ``--runs N`` repeats the measurement (a shared machine's load
comes and goes); ``--nagle`` runs the broker with Nagle's algorithm on (Mosquitto's default,
and the earlier benchmark's broker) to show what it costs; ``--trace`` runs the companion under
benchmarks/companion_trace.py and splits each frame's path into stages. Writes
benchmarks/results/companion.json and (``--plot``) docs/img/companion_latency.png.

    python benchmarks/bench_companion.py [--seconds 20] [--hz 50] [--runs 3] [--trace] [--plot]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
import psutil
from pymavlink.dialects.v20 import common as mav2

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

from companion.record import load_record  # noqa: E402
from fleet.broker import (  # noqa: E402
    BrokerAddress,
    mosquitto_binary,
    mosquitto_config,
    start_mosquitto,
    wait_ready,
)
from formation.mqtt import no_delay  # noqa: E402
from formation.scenario import load_scenario  # noqa: E402

BIN = Path(sys.executable).parent
AGENT = 3
PCTS = (50, 90, 99, 99.9)
GOALS_MS = {"in_process_p99": 1.0, "publish_to_setpoint_p99": 5.0}


# What made the tail, as measured with --trace and the comparisons below on the shared 2-core
# machine (December 2026); written into the results with each run's own figures beside it.
CAUSE_ANALYSIS = [
    "Nagle's algorithm on the MQTT client sockets (paho-mqtt 2.x does not set TCP_NODELAY) and "
    "in Mosquitto (set_tcp_nodelay is off by default): a frame published 20 ms after the "
    "previous one waited in the kernel for the broker's delayed ACK. Traced, the 22-35 ms tail "
    "lay between the publisher's socket write and the companion's read while the companion's "
    "loop was idle; with Nagle off (formation.mqtt.no_delay on our clients, set_tcp_nodelay in "
    "fleet run's and the deployed Mosquitto configs) p99 fell from 40-43 ms to 4.8-5.7 ms "
    "under the same priority ('Nagle on' rows).",
    "CPU contention: with a load average of 7-17 on 2 cores the companion was runnable but "
    "waiting for a CPU 10-70 % of the time (run_queue_wait_share) and every stage stretched; "
    "the core's own CPU time per frame is 0.08 ms hot but 0.4-0.7 ms when other processes "
    "run between frames (cold caches). Giving the companion's process group CPU priority "
    "(here the session's autogroup at nice -10; on a vehicle systemd's Nice=/CPUWeight=) "
    "brings the wait to 1-2 %.",
    "Flight-record saves: rewriting the whole record every 10 s stalled the event loop in "
    "proportion to the flight's length (record_save_stall: 20 ms at 50 000 rows, 138 ms at "
    "180 000 = 1 h at 50 Hz, on this machine); the record is now saved in segments of the "
    "rows since the previous save (a few ms, whatever the length).",
    "Garbage collection: a full collection of the 52 000 objects alive after start-up took "
    "13-139 ms depending on load (gc); the companion freezes them after start-up (gc.freeze), "
    "after which a full collection takes microseconds. No gen-2 collection fell in a measured "
    "window; gen-0/1 collections took < 3 ms.",
    "Not causes: logging (about 20 lines per run, none per frame), status/telemetry JSON "
    "(1 Hz/5 Hz, < 0.1 ms), the UDP write (synchronous), aiomqtt's queue hop (p50 0.1 ms).",
]


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Autopilot(asyncio.DatagramProtocol):
    """Sends HEARTBEATs (OFFBOARD, armed) and positions; timestamps every setpoint it receives."""

    def __init__(self, sysid: int) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx = mav2.MAVLink(None)
        self.rx.robust_parsing = True
        self.transport: asyncio.DatagramTransport | None = None
        self.arrivals: dict[int, float] = {}  # time_boot_ms → perf_counter at arrival
        self.setpoints = 0
        self.t0 = time.perf_counter()

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        t = time.perf_counter()
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints += 1
                self.arrivals.setdefault(int(m.time_boot_ms), t)

    def _send(self, msg: Any, dest: tuple[str, int]) -> None:
        assert self.transport is not None
        self.transport.sendto(msg.pack(self.mav), dest)
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self, dest: tuple[str, int]) -> None:
        self._send(self.mav.heartbeat_encode(2, 12, 129 | 1, 0x00060000, 4), dest)

    def position(self, dest: tuple[str, int], ned: tuple[float, float, float]) -> None:
        ms = int((time.perf_counter() - self.t0) * 1000) + 1000
        self._send(self.mav.local_position_ned_encode(ms, *ned, 0.0, 0.0, 0.0), dest)


def frame(t_s: float, seq: int, nbrs: list[int]) -> bytes:
    bearings = {}
    for k, j in enumerate(nbrs):
        a = 0.3 * t_s + k
        g = np.array([math.cos(a), math.sin(a), 0.2])
        bearings[str(j)] = (g / np.linalg.norm(g)).tolist()
    doc = {
        "v": 1,
        "id": AGENT,
        "seq": seq,
        "t_s": round(t_s, 3),
        "frame": "ENU",
        "bearings": bearings,
    }
    return json.dumps(doc).encode()


def dist(x: np.ndarray) -> dict[str, float | int]:
    """p50/p90/p99/p99.9/max [ms] and the count of a sample."""
    if x.size == 0:
        return {"n": 0}
    out: dict[str, float | int] = {"n": int(x.size)}
    for p in PCTS:
        out[f"p{p:g}"] = round(float(np.percentile(x, p)), 4)
    out["max"] = round(float(x.max()), 4)
    out["mean"] = round(float(x.mean()), 4)
    return out


# log-spaced bins [ms] for the recorded histograms
BINS_MS = [0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 7.0, 10.0, 20.0, 50.0, 100.0]


def histogram(x: np.ndarray) -> dict[str, list[float] | list[int]]:
    edges = [*BINS_MS, max(1e3, float(x.max()) if x.size else 1e3)]
    counts, _ = np.histogram(x, bins=edges)
    return {"edges_ms": edges, "counts": [int(c) for c in counts]}


def load_avg() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def run_queue_wait_s(pid: int) -> float:
    """Time the process's main thread spent runnable but waiting for a CPU [s] (schedstat)."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return math.nan


async def save_stall(rows: int, how: str) -> dict[str, float]:
    """The worst event-loop stall [ms] a 1 ms probe task sees during one record save, for a
    record of ``rows`` rows: ``full`` = the whole file rewritten (snapshot on the loop, the
    file in a thread: the companion before segments), ``segment`` = the rows of the last 10 s
    at 50 Hz (what it saves now), ``none`` = no save, the same wait (the machine's own)."""
    from companion.record import FlightRecord, write_npz_atomic, write_segment

    rec = FlightRecord(3, [1, 2, 4], {"id": 3})
    for i in range(rows):
        rec.append(
            0.02 * i,
            3,
            e=[1.0, 2.0, 3.0],
            eps=[0.1, 0.2, 0.3],
            accel_cmd_enu=[0.0, 0.0, 0.1],
            pos_est_enu=[1.0, 2.0, 3.0],
            bearings={1: [1.0, 0.0, 0.0], 2: [0.0, 1.0, 0.0], 4: [0.0, 0.0, 1.0]},
            rates={1: [0.0, 0.1, 0.0]},
            latency_ms=0.5,
        )
    rec.mark_saved(max(0, rows - 501))
    p = Path(tempfile.mkdtemp(prefix="bench-save-")) / "r.npz"
    gaps: list[float] = []
    done = False

    async def probe() -> None:
        last = time.perf_counter()
        while not done:
            await asyncio.sleep(0.001)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    await asyncio.to_thread(lambda: None)  # the executor's thread exists, as in the companion
    task = asyncio.create_task(probe())
    await asyncio.sleep(0.05)
    gaps.clear()
    t0 = time.perf_counter()
    size = 0
    if how == "none":  # the same wait without a save: the machine's own stalls
        await asyncio.sleep(0.05)
    elif how == "full":
        snap = rec.snapshot()
        await asyncio.to_thread(write_npz_atomic, p, snap)
        size = p.stat().st_size
    else:
        seg = rec.segment()
        assert seg is not None
        q = await asyncio.to_thread(write_segment, p, seg[0], seg[2])
        size = q.stat().st_size
    t1 = time.perf_counter()
    await asyncio.sleep(0.01)
    done = True
    await task
    return {
        "rows": rows,
        "save_ms": round((t1 - t0) * 1e3, 2),
        "worst_loop_stall_ms": round(max(gaps) * 1e3, 2),
        "bytes_written": size,
    }


GC_PROBE = """
import gc, json, sys, time
sys.path.insert(0, sys.argv[1])
import aiomqtt, numpy, pymavlink.dialects.v20.common
import companion.app
from companion.config import companion_config
from companion.core import CompanionCore
from formation.scenario import load_scenario
sc = load_scenario(sys.argv[2])
core = CompanionCore(sc, companion_config(sc, 3))
out = {"objects_tracked": len(gc.get_objects())}
for label in ("full_collection_ms", "full_collection_after_freeze_ms"):
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        gc.collect(2)
        ts.append((time.perf_counter() - t) * 1e3)
    out[label] = [round(min(ts), 3), round(max(ts), 3)]
    gc.freeze()
print(json.dumps(out))
"""


def gc_cost() -> dict[str, Any]:
    """A full garbage collection in a process holding what the companion holds at start-up,
    before and after ``gc.freeze()`` (which companion.app does): [min, max] of 5 [ms]."""
    r = subprocess.run(
        [sys.executable, "-c", GC_PROBE, str(ROOT), str(ROOT / "configs" / "paper10.yaml")],
        capture_output=True,
        text=True,
        check=True,
    )
    return dict(json.loads(r.stdout))


def _broker(tmp: Path, nagle: bool) -> tuple[subprocess.Popen[bytes], int]:
    binary = mosquitto_binary()
    if binary is None:
        raise SystemExit("bench_companion needs Mosquitto (apt install mosquitto)")
    port = free_port(socket.SOCK_STREAM)
    if not nagle:
        b = start_mosquitto(binary, port, tmp / "mosquitto.log")
        return b.proc, port
    conf = tmp / "mosquitto-nagle.conf"
    conf.write_text(mosquitto_config(port).replace("set_tcp_nodelay true\n", ""))
    proc = subprocess.Popen([binary, "-c", str(conf)], stderr=subprocess.DEVNULL)
    wait_ready(BrokerAddress("127.0.0.1", port), 15.0, proc)
    return proc, port


BENCH_WRITES: list[float] = []  # --trace: when the bench's paho wrote to the broker's socket


def _probe_bench_writes() -> None:
    import paho.mqtt.client as pc

    orig = pc.Client.loop_write

    def loop_write(self: Any) -> Any:
        t = time.perf_counter()
        r = orig(self)
        BENCH_WRITES.append(t)
        return r

    pc.Client.loop_write = loop_write  # type: ignore[method-assign]


async def run_once(
    seconds: float, hz: float, estimator: str, nagle: bool, trace: bool
) -> dict[str, Any]:
    sc_path = ROOT / "configs" / "paper10.yaml"
    sc = load_scenario(sc_path)
    nbrs = list(sc.neighbours(AGENT))
    z0 = sc.agent(AGENT).initial[2]
    ned = (0.0, 0.0, -float(z0))  # the initial position in the autopilot's local frame
    tmp = Path(tempfile.mkdtemp(prefix="bench-companion-"))
    mq, mq_port = _broker(tmp, nagle)
    comp_port = free_port(socket.SOCK_DGRAM)
    loop = asyncio.get_running_loop()
    _, ap = await loop.create_datagram_endpoint(
        lambda: Autopilot(AGENT), local_addr=("127.0.0.1", 0)
    )
    record = tmp / "c3.npz"
    trace_out = tmp / "trace.json"
    comp: subprocess.Popen[bytes] | None = None
    load_before = load_avg()
    try:
        args = [
            "--id",
            str(AGENT),
            "--scenario",
            str(sc_path),
            "--broker",
            f"mqtt://127.0.0.1:{mq_port}",
            "--mavlink",
            f"udpin://127.0.0.1:{comp_port}",
            "--record",
            str(record),
            "--set",
            f"estimator.kind={estimator}",
            "--clock",
            "sim",
        ]
        argv = (
            [sys.executable, str(HERE / "companion_trace.py"), str(trace_out), *args]
            if trace
            else [str(BIN / "companion"), *args]
        )
        comp = subprocess.Popen(
            argv, stdout=(tmp / "companion.log").open("wb"), stderr=subprocess.STDOUT
        )
        proc = psutil.Process(comp.pid)
        pids = {"companion": comp.pid, "mosquitto": mq.pid, "bench": os.getpid()}
        dest = ("127.0.0.1", comp_port)

        async def autopilot_streams() -> None:
            k = 0
            while True:
                if k % 15 == 0:
                    ap.heartbeat(dest)
                ap.position(dest, ned)
                k += 1
                await asyncio.sleep(1 / 30)

        streams = asyncio.create_task(autopilot_streams())
        fleet = sc.fleet
        async with aiomqtt.Client("127.0.0.1", mq_port, identifier="bench") as c:
            if not nagle:  # the shim's publisher does the same (formation.mqtt.no_delay)
                no_delay(c)
            await c.subscribe(f"swarm/{fleet}/{AGENT}/status")
            status: dict[str, Any] = {}

            async def watch() -> None:
                async for m in c.messages:
                    status.update(json.loads(m.payload))

            wt = asyncio.create_task(watch())
            period = 1.0 / hz
            t0_wall = time.perf_counter()
            sent: dict[int, float] = {}
            started = False
            measure_from: float | None = None
            cpu0 = None
            n_stop = 0
            n_total = int(seconds * hz) + int(30 * hz)
            for k in range(n_total):
                target = t0_wall + k * period
                now = time.perf_counter()
                if target > now:
                    await asyncio.sleep(target - now)
                t_s = 1.0 + k * period
                payload = frame(t_s, k + 1, nbrs)
                sent[int(round(t_s * 1000))] = time.perf_counter()
                await c.publish(f"swarm/{fleet}/{AGENT}/bearings", payload)
                if not started and status.get("phase") == "ready":
                    await c.publish(
                        f"swarm/{fleet}/cmd",
                        json.dumps({"v": 1, "cmd_id": "b1", "cmd": "start", "t0_s": t_s}),
                        qos=1,
                    )
                    started = True
                if started and measure_from is None and status.get("phase") == "formation":
                    measure_from = t_s
                    cpu0 = (proc.cpu_times(), time.perf_counter())
                    rq0 = {n: run_queue_wait_s(q) for n, q in pids.items()}
                    n_stop = k + int(seconds * hz)
                if measure_from is not None and k >= n_stop:
                    break
            if cpu0 is None:
                raise RuntimeError(f"the companion never reached formation: {status}")
            ct, w0 = cpu0
            ct1, w1 = proc.cpu_times(), time.perf_counter()
            rq = {n: (run_queue_wait_s(q) - rq0[n]) / (w1 - w0) for n, q in pids.items()}
            cpu_pct = 100.0 * ((ct1.user - ct.user) + (ct1.system - ct.system)) / (w1 - w0)
            rss_mb = proc.memory_info().rss / 2**20
            await asyncio.sleep(0.2)  # the last setpoints
            wt.cancel()
        streams.cancel()
        comp.send_signal(signal.SIGTERM)
        comp.wait(timeout=15)
        load_after = load_avg()
        cols, meta = load_record(record)
        assert measure_from is not None
        f = (cols["t_s"] >= measure_from) & np.isfinite(cols["latency_ms"])
        lat = cols["latency_ms"][f]
        frames_ms = [ms for ms in sent if ms / 1000.0 >= measure_from]
        lost = [ms for ms in frames_ms if ms not in ap.arrivals]
        e2e_of = {ms: (ap.arrivals[ms] - sent[ms]) * 1e3 for ms in frames_ms if ms in ap.arrivals}
        e2e = np.array(list(e2e_of.values()))
        res: dict[str, Any] = {
            "broker": "mosquitto, Nagle on (its default)" if nagle else "mosquitto (fleet run's)",
            "seconds_measured": round(w1 - w0, 2),
            "frames_measured": int(f.sum()),
            "setpoints_missing": len(lost),
            "latency_in_process_ms": dist(lat),
            "latency_publish_to_setpoint_ms": dist(e2e),
            "histogram_in_process": histogram(lat),
            "histogram_publish_to_setpoint": histogram(e2e),
            "cpu_percent_of_one_core": round(cpu_pct, 2),
            "rss_mb": round(rss_mb, 1),
            "rejected": meta.get("rejected"),
            # share of the measured time each process was runnable but waiting for a CPU
            # (its main thread, /proc/PID/schedstat): the machine's load as these processes
            # felt it
            "run_queue_wait_share": {n: round(v, 4) for n, v in rq.items()},
            "load_avg_before": load_before,
            "load_avg_after": load_after,
            "_lat": lat.tolist(),
            "_e2e": e2e.tolist(),
        }
        if trace:
            res["trace"] = analyse(json.loads(trace_out.read_text()), sent, ap.arrivals, e2e_of)
        return res
    finally:
        if comp is not None and comp.poll() is None:
            comp.kill()
        mq.terminate()
        mq.wait(timeout=5)


def analyse(
    ev: dict[str, list[Any]],
    sent: dict[int, float],
    arrivals: dict[int, float],
    e2e_of: dict[int, float],
) -> dict[str, Any]:
    """Split each frame's publish → setpoint into stages and say what the slow ones met."""
    read = {int(round(t * 1000)): (r, cb) for t, r, cb in ev["read"]}
    core = {int(round(t * 1000)): (a, b) for t, a, b, _ in ev["frames"]}
    core_cpu = {int(round(t * 1000)): c * 1e3 for t, _, _, c in ev["frames"]}
    stages: dict[str, list[float]] = {
        k: []
        for k in (
            "bench_write",
            "broker_to_read",
            "paho",
            "aiomqtt_to_core",
            "core",
            "core_cpu",
            "after_core",
        )
    }
    writes = np.array(sorted(BENCH_WRITES))
    rows = []
    for ms, e in e2e_of.items():
        if ms not in read or ms not in core:
            continue
        r, cb = read[ms]
        a, b = core[ms]
        i = int(np.searchsorted(writes, sent[ms]))
        w = float(writes[i]) if i < writes.size and writes[i] < r else sent[ms]
        st = {
            # the bench's publish → its paho writes the socket (aiomqtt defers the write to
            # the event loop's writer callback)
            "bench_write": (w - sent[ms]) * 1e3,
            # → the companion's loop reads the broker's bytes (broker, kernel, scheduling,
            # and whatever else held the loop)
            "broker_to_read": (r - w) * 1e3,
            "paho": (cb - r) * 1e3,  # paho's read and parse
            "aiomqtt_to_core": (a - cb) * 1e3,  # aiomqtt's queue → our receive task
            "core": (b - a) * 1e3,  # CompanionCore.on_bearings
            "core_cpu": core_cpu[ms],  # its CPU time (core ≫ core_cpu: preempted)
            "after_core": (arrivals[ms] - b) * 1e3,  # dispatch, UDP, the bench's loop
        }
        for k, v in st.items():
            stages[k].append(v)
        rows.append((e, ms, st))
    rows.sort(reverse=True)
    thr = float(np.percentile([e for e, _, _ in rows], 99)) if rows else math.inf
    # only what happened while the frames measured were in flight
    lo = min((sent[ms] for ms in e2e_of), default=0.0)
    hi = max((arrivals[ms] for ms in e2e_of), default=0.0)
    slow = [(t, d, w) for t, d, w in ev["slow"] if lo <= t <= hi]
    gcs = [(t, d, g) for t, d, g in ev["gc"] if lo <= t <= hi]
    saves = [(n, t, d) for n, t, d in ev["save"] if lo <= t <= hi]
    worst: list[dict[str, Any]] = []
    blame: dict[str, int] = {}
    for e, ms, st in rows:
        if e < thr and len(worst) >= 10:
            break
        t_a, t_b = sent[ms], arrivals[ms]
        near_gc = [
            (round(d * 1e3, 2), g) for t, d, g in gcs if t < t_b and t + d > t_a and d > 2e-4
        ]
        near_slow = [(round(d * 1e3, 2), w) for t, d, w in slow if t < t_b and t + d > t_a]
        near_save = [(n, round(d * 1e3, 2)) for n, t, d in saves if t < t_b and t + d > t_a]
        stage = max((k for k in st if k != "core_cpu"), key=lambda k: st[k])
        if e >= thr:
            blame[stage] = blame.get(stage, 0) + 1
        worst.append(
            {
                "e2e_ms": round(e, 3),
                "stages_ms": {k: round(v, 3) for k, v in st.items()},
                "gc": near_gc,
                "slow_callbacks": near_slow[:3],
                "record_saves": near_save,
            }
        )
    gc_d = np.array([d for _, d, _ in gcs]) * 1e3
    return {
        "stages_ms": {k: dist(np.array(v)) for k, v in stages.items()},
        "slowest_frames": worst[:10],
        "p99_tail_dominant_stage": blame,
        "gc": {
            "count": len(gcs),
            "by_generation": {str(g): sum(1 for *_, x in gcs if x == g) for g in (0, 1, 2)},
            "max_ms": round(float(gc_d.max()), 3) if gc_d.size else None,
        },
        "window_s": round(hi - lo, 2),
        "slow_callbacks_over_1ms": len(slow),
        "slow_callback_kinds": _kinds(slow),
        "record_saves_ms": [(n, round(d * 1e3, 2)) for n, _, d in saves][:20],
    }


def _kinds(slow: list[tuple[float, float, str]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for _, _, w in slow:
        k = w.split(" at ")[0][:80]
        out[k] = out.get(k, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1])[:8])


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, goal, title in (
        (axes[0], "_lat", GOALS_MS["in_process_p99"], "bearing frame in → setpoint out"),
        (axes[1], "_e2e", GOALS_MS["publish_to_setpoint_p99"], "broker publish → setpoint"),
    ):
        labels = list(dict.fromkeys(r["label"] for r in runs))
        for r in runs:
            x = np.sort(np.array(r[key]))
            if not x.size:
                continue
            q = 1.0 - np.arange(x.size) / x.size
            same = [u for u in runs if u["label"] == r["label"]]
            loads = [u["load_avg_before"][0] for u in same]
            first = r is same[0]
            ax.step(
                x,
                q,
                where="post",
                color=f"C{labels.index(r['label'])}",
                lw=1.0,
                label=f"{r['label']} (load {min(loads):g}-{max(loads):g})" if first else None,
            )
        ax.axvline(goal, color="k", ls="--", lw=0.8)
        ax.axhline(0.01, color="grey", ls=":", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("latency [ms]")
        ax.set_ylabel("fraction of frames slower")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=6.5, loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=20.0, help="measured duration (default 20)")
    p.add_argument("--hz", type=float, default=50.0, help="bearing frame rate (default 50)")
    p.add_argument("--runs", type=int, default=3, help="repetitions (default 3)")
    p.add_argument("--estimator", default="fd", choices=("fd", "levant", "kalman"))
    p.add_argument("--nagle", action="store_true", help="broker with Nagle's algorithm on")
    p.add_argument("--trace", action="store_true", help="probe the stages (companion_trace.py)")
    p.add_argument("--label", default="", help="a name for these runs in the results")
    p.add_argument("--plot", type=Path, nargs="?", const=ROOT / "docs/img/companion_latency.png")
    p.add_argument("--append", action="store_true", help="add these runs to --out's")
    p.add_argument("--save-stall", action="store_true", help="also measure record-save stalls")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "companion.json")
    a = p.parse_args()
    runs = []
    if a.trace:
        _probe_bench_writes()
    for i in range(a.runs):
        r = asyncio.run(run_once(a.seconds, a.hz, a.estimator, a.nagle, a.trace))
        r["label"] = a.label or ("nagle" if a.nagle else "default")
        r["run"] = i + 1
        r["nice"] = os.nice(0)
        runs.append(r)
        lat, e2e = r["latency_in_process_ms"], r["latency_publish_to_setpoint_ms"]
        print(
            f"run {i + 1}: load {r['load_avg_before']} → {r['load_avg_after']}  in-process "
            f"p50 {lat['p50']} p99 {lat['p99']} max {lat['max']}  publish→setpoint "
            f"p50 {e2e['p50']} p99 {e2e['p99']} p99.9 {e2e['p99.9']} max {e2e['max']} ms",
            flush=True,
        )
    old: list[dict[str, Any]] = []
    if a.append and a.out.exists():
        old = json.loads(a.out.read_text()).get("runs", [])
    raw_path = a.out.with_suffix(".samples.json")
    raw: dict[str, Any] = json.loads(raw_path.read_text()) if a.append and raw_path.exists() else {}
    for r in runs:
        raw[f"{r['label']}#{r['run']}"] = {"in_process": r.pop("_lat"), "e2e": r.pop("_e2e")}
    all_runs = old + runs
    stall = (
        json.loads(a.out.read_text()).get("record_save_stall")
        if a.append and a.out.exists()
        else None
    )
    if a.save_stall:
        stall = {
            "what": save_stall.__doc__,
            "load_avg": load_avg(),
            "rows": [
                {"how": how, **asyncio.run(save_stall(n, how))}
                for n in (5_000, 50_000, 180_000)
                for how in ("none", "full", "segment")
            ],
        }
        for row in stall["rows"]:
            print("record save", row, flush=True)
        stall["gc"] = gc_cost()
        print("gc", stall["gc"], flush=True)
    res = {
        "what": "one companion (follower 3 of paper10), event drive, bearing frames at "
        f"{a.hz:g} Hz over loopback Mosquitto, setpoints to a UDP autopilot stand-in",
        "estimator": a.estimator,
        "hz": a.hz,
        "goals_ms": GOALS_MS,
        "cause_analysis": CAUSE_ANALYSIS,
        "machine": {
            "python": platform.python_version(),
            "cpus": psutil.cpu_count(),
            "kernel": platform.release(),
        },
        "runs": all_runs,
        "record_save_stall": stall,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1) + "\n")
    raw_path.write_text(json.dumps(raw) + "\n")
    if a.plot:
        for r in all_runs:
            key = f"{r['label']}#{r['run']}"
            r["_lat"], r["_e2e"] = raw[key]["in_process"], raw[key]["e2e"]
        plot(all_runs, a.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
