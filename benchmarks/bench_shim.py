"""Shim benchmarks: (1) how many vehicles this machine simulates in real time, (2) the lockstep
step rate for 10 vehicles answered by a trivial in-process responder over UDP.

    .venv/bin/python benchmarks/bench_shim.py [--quick]

(1) runs N vehicles (paper10's, then more on a grid) as fast as they go for a fixed stretch of
sim time, with their UDP telemetry and bearing sensors, and reports the real-time factor
(sim s per wall s; the fastest of --repeat runs, since other work on the shared machine only
slows a run down); the capacity is the largest N with a factor >= 1. (2) puts paper10's 10
vehicles in OFFBOARD under --lockstep; the responder gets each bearing frame straight from the
shim (a hook in place of the MQTT publisher, so the broker is not measured) and answers it with
a setpoint over real UDP; reported: frames (lockstep steps) per wall second and sim speed.
With Mosquitto installed, (2) is repeated through a real broker. Results go to
benchmarks/results/shim.json.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from formation.scenario import Scenario, load_yaml, parse_scenario  # noqa: E402
from sitl_shim.server import REMOTE_TO_LOCAL_OFFSET, Shim, ShimOptions  # noqa: E402
from tests.shim_support import free_udp_base_port  # noqa: E402

PAPER = ROOT / "configs" / "paper10.yaml"
SIZES = (3, 4, 8, 10, 16, 24, 32, 48, 64, 80, 100, 120)  # vehicles (a kind stops below 0.7x)
RESULTS = ROOT / "benchmarks" / "results" / "shim.json"


def world_of(n: int, dynamics: str = "ideal") -> Scenario:
    """paper10's agents, extended on a 2 m grid when n > 10; a ring plus chords as the graph."""
    base = load_yaml(PAPER)
    agents: list[dict[str, Any]] = base["agents"][:n]
    for k in range(len(agents), n):
        p = [2.0 * (k % 8) - 7.0, 2.0 * (k // 8) + 4.0, 5.0]
        agents.append({"id": k + 1, "role": "follower", "initial": p, "desired": p})
    edges = {
        (min(i, j), max(i, j))
        for i in range(1, n + 1)
        for j in (i % n + 1, (i + 2) % n + 1)
        if i != j
    }
    raw = {
        **base,
        "name": f"bench{n}",
        "fleet": f"bench{n}",
        "agents": agents,
        "graph": {"edges": [list(e) for e in sorted(edges)]},
        "dynamics": {"kind": dynamics},
    }
    # a shim benchmark world: any graph will do, rigid or not
    return parse_scenario(raw, check_formation=False)


# -- (1) real-time capacity -------------------------------------------------------------------


async def realtime_factor(n: int, sim_s: float, dynamics: str) -> tuple[float, float]:
    """(sim s per wall s, sim s per CPU s of this process: what it would run at with a core
    to itself, less the contention of a shared core)."""
    world = world_of(n, dynamics)
    opts = ShimOptions(mqtt=False, base_port=free_udp_base_port(n), speed=1e6, duration_s=sim_s)
    shim = Shim(world, opts)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = await shim.run()
    cpu = time.process_time() - c0
    return summary.sim_t_s / (time.perf_counter() - t0), summary.sim_t_s / cpu


# -- (2) lockstep step rate -------------------------------------------------------------------


class HookPublisher:
    """Stands where the MQTT publisher is: hands each bearing frame to a callback."""

    def __init__(self, on_frame: Any) -> None:
        self.on_frame = on_frame
        self.connected = True
        self.stats = {"published": 0, "dropped": 0, "connects": 1, "errors": 0}

    def publish(self, topic: str, payload: bytes) -> bool:
        self.stats["published"] += 1
        if topic.endswith("/bearings"):
            doc = json.loads(payload)
            self.on_frame(int(doc["id"]), float(doc["t_s"]))
        return True

    def pending(self) -> int:
        return 0


class UdpResponder:
    """One UDP socket per vehicle at base+i (where PX4 streams), answering each frame with a
    zero-acceleration setpoint stamped with the frame time."""

    def __init__(self, n: int, base: int) -> None:
        self.base = base
        self.mav = {
            i: mavlink.MAVLink(None, srcSystem=i, srcComponent=191) for i in range(1, n + 1)
        }
        self.socks: dict[int, socket.socket] = {}
        for i in range(1, n + 1):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", base + i - 1))
            s.setblocking(False)
            self.socks[i] = s
        self.loop = asyncio.get_running_loop()
        for s in self.socks.values():  # discard the telemetry
            self.loop.add_reader(s.fileno(), self._drain, s)
        self.answers = 0

    @staticmethod
    def _drain(s: socket.socket) -> None:
        for _ in range(1000):
            try:
                s.recvfrom(65535)
            except BlockingIOError:
                return

    def _send(self, i: int, msg: Any) -> None:
        buf = bytes(msg.pack(self.mav[i]))
        self.mav[i].seq = (self.mav[i].seq + 1) % 256
        self.socks[i].sendto(buf, ("127.0.0.1", self.base + REMOTE_TO_LOCAL_OFFSET + i - 1))

    def answer(self, i: int, t_s: float) -> None:
        self.answers += 1
        self._send(
            i,
            mavlink.MAVLink_set_position_target_local_ned_message(
                round(t_s * 1000), i, 1, 1, 3135, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            ),
        )

    def set_offboard(self, i: int) -> None:
        self._send(i, mavlink.MAVLink_command_long_message(i, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))

    def close(self) -> None:
        for s in self.socks.values():
            self.loop.remove_reader(s.fileno())
            s.close()


async def _lockstep_measure(
    shim: Shim, resp: UdpResponder, ids: list[int], measure_s: float
) -> dict[str, float]:
    deadline = time.monotonic() + 20.0
    while not all(v.snapshot().in_offboard for v in shim.vehicles.values()):
        if time.monotonic() > deadline:
            raise RuntimeError("vehicles did not enter OFFBOARD")
        for i in ids:
            resp.set_offboard(i)
        await asyncio.sleep(0.2)
    g0, s0, t0, to0 = shim.clock.gates, shim.t_s, time.monotonic(), shim.clock.timeouts
    await asyncio.sleep(measure_s)
    wall = time.monotonic() - t0
    return {
        "steps_per_s": (shim.clock.gates - g0) / wall,
        "sim_speed": (shim.t_s - s0) / wall,
        "timeouts": float(shim.clock.timeouts - to0),
    }


async def lockstep_rate_hook(n: int, measure_s: float) -> dict[str, float]:
    world = world_of(n)
    base = free_udp_base_port(n)
    shim = Shim(world, ShimOptions(mqtt=False, base_port=base, lockstep=True, speed=1.0))
    stop = asyncio.Event()
    task = asyncio.create_task(shim.run(stop))
    await shim.ready.wait()
    resp = UdpResponder(n, base)
    shim.mqtt = HookPublisher(lambda i, t: resp.loop.call_soon(resp.answer, i, t))  # type: ignore[assignment]
    try:
        return await _lockstep_measure(shim, resp, list(world.ids), measure_s)
    finally:
        stop.set()
        await task
        resp.close()


async def lockstep_rate_mosquitto(n: int, measure_s: float, binary: str) -> dict[str, float]:
    import aiomqtt

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = tempfile.mkdtemp()
    conf = Path(d) / "m.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\n")
    broker = subprocess.Popen(
        [binary, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        for _ in range(100):
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.1):
                break
            time.sleep(0.05)
        world = world_of(n)
        base = free_udp_base_port(n)
        shim = Shim(world, ShimOptions(broker_port=port, base_port=base, lockstep=True))
        stop = asyncio.Event()
        task = asyncio.create_task(shim.run(stop))
        await shim.ready.wait()
        resp = UdpResponder(n, base)

        async def listen() -> None:
            async with aiomqtt.Client("127.0.0.1", port) as c:
                await c.subscribe(f"swarm/{world.fleet}/+/bearings")
                async for m in c.messages:
                    doc = json.loads(bytes(m.payload))  # type: ignore[arg-type,unused-ignore]
                    resp.answer(int(doc["id"]), float(doc["t_s"]))

        lt = asyncio.create_task(listen())
        try:
            return await _lockstep_measure(shim, resp, list(world.ids), measure_s)
        finally:
            lt.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await lt
            stop.set()
            await task
            resp.close()
    finally:
        broker.terminate()
        broker.wait(timeout=5)
        shutil.rmtree(d, ignore_errors=True)


KINDS = ("ideal", "quadrotor", "px4_sih")


async def amain(
    quick: bool, repeat: int = 1, kinds: tuple[str, ...] = KINDS, lockstep: bool = True
) -> dict[str, Any]:
    sim_s = 1.0 if quick else 3.0
    out: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1min_at_start": os.getloadavg()[0],
        },
        "realtime_factor": {},  # vehicles -> the fastest of "repeat" runs
        "repeat": repeat,
        "realtime_factor_runs": {},
        "sim_s_per_cpu_s": {},  # the best of the runs: sim s per CPU s of the shim process
        "load_avg_1min": {},  # after each point: "dynamics/vehicles" -> load
    }
    load = out["load_avg_1min"]
    for dyn in kinds:
        rtf: dict[str, float] = {}
        for n in SIZES:
            # the fastest of `repeat` runs: other work on a shared machine only slows a run
            both = [await realtime_factor(n, sim_s, dyn) for _ in range(repeat)]
            runs = [r for r, _ in both]
            f = max(runs)
            rtf[str(n)] = round(f, 3)
            out["realtime_factor_runs"].setdefault(dyn, {})[str(n)] = [round(x, 3) for x in runs]
            out["sim_s_per_cpu_s"].setdefault(dyn, {})[str(n)] = round(max(c for _, c in both), 3)
            load[f"{dyn}/{n}"] = round(os.getloadavg()[0], 2)
            cpu_f = out["sim_s_per_cpu_s"][dyn][str(n)]
            print(
                f"  {dyn:9s} {n:3d} vehicles: {f:6.2f}x real time, {cpu_f:6.2f} sim s per CPU s "
                f"(load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
            if f < 0.7:
                break
        out["realtime_factor"][dyn] = rtf
        out.setdefault("vehicles_in_realtime", {})[dyn] = max(
            [int(k) for k, v in rtf.items() if v >= 1.0], default=0
        )
    out["measured_at"] = {k: time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()) for k in kinds}
    if not lockstep:
        return out
    m = await lockstep_rate_hook(10, 2.0 if quick else 4.0)
    out["lockstep_10_hook"] = {k: round(v, 2) for k, v in m.items()}
    print(
        f"  lockstep, 10 vehicles, in-process responder over UDP: "
        f"{m['steps_per_s']:.0f} steps/s = {m['sim_speed']:.2f}x real time",
        flush=True,
    )
    binary = shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None
    )
    if binary:
        m = await lockstep_rate_mosquitto(10, 2.0 if quick else 4.0, binary)
        out["lockstep_10_mosquitto"] = {k: round(v, 2) for k, v in m.items()}
        print(
            f"  lockstep, 10 vehicles, through Mosquitto: {m['steps_per_s']:.0f} steps/s = "
            f"{m['sim_speed']:.2f}x real time",
            flush=True,
        )
    out["machine"]["load_avg_1min_at_end"] = os.getloadavg()[0]
    return out


PLOT = ROOT / "docs" / "img" / "shim_scaling.png"


def plot_scaling(res: dict[str, Any], path: Path = PLOT) -> None:
    """Vehicles → real-time factor, one line per dynamics kind, log-log, with the RTF 1 line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for dyn, rtf in res["realtime_factor"].items():
        n = [int(k) for k in rtf]
        ax.plot(n, list(rtf.values()), marker="o", label=dyn)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("vehicles in one sitl-shim process")
    ax.set_ylabel("real-time factor (sim s / wall s)")
    ax.set_title(f"sitl-shim scaling, {res['machine']['cpus']} cores")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    ap.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="runs per point of the real-time grid; the fastest is reported (default 3)",
    )
    ap.add_argument(
        "--dynamics",
        default=",".join(KINDS),
        help="comma-separated kinds to measure (default all); a subset replaces those kinds' "
        "results in the results file and skips the lockstep part",
    )
    ap.add_argument(
        "--plot-only", action="store_true", help="redraw the scaling plot from the results file"
    )
    args = ap.parse_args()
    if args.plot_only:
        plot_scaling(json.loads(RESULTS.read_text()))
        print(f"plot: {PLOT.relative_to(ROOT)}")
        return 0
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("sitl_shim").setLevel(logging.ERROR)  # "cannot keep up" is the point
    print("sitl-shim benchmark (shared machine: numbers move with its load)")
    kinds = tuple(args.dynamics.split(","))
    if not set(kinds) <= set(KINDS):
        ap.error(f"--dynamics: expected some of {','.join(KINDS)}, got {args.dynamics!r}")
    partial = kinds != KINDS
    res = asyncio.run(amain(args.quick, max(1, args.repeat), kinds, lockstep=not partial))
    if partial and RESULTS.exists():  # re-measured kinds replace theirs in the last results
        old = json.loads(RESULTS.read_text())
        for key in (
            "realtime_factor",
            "realtime_factor_runs",
            "sim_s_per_cpu_s",
            "vehicles_in_realtime",
        ):
            old.setdefault(key, {}).update(res[key])
        old.setdefault("load_avg_1min", {}).update(res["load_avg_1min"])
        old.setdefault("measured_at", {}).update(res["measured_at"])
        old.setdefault("machine_per_kind", {}).update({k: res["machine"] for k in kinds})
        res = old
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    plot_scaling(res)
    steps = res.get("lockstep_10_hook", {}).get("steps_per_s", 0.0)
    print(
        f"vehicles in real time: {res['vehicles_in_realtime']}; "
        f"lockstep 10 vehicles: {steps:.0f} steps/s; "
        f"written to {RESULTS.relative_to(ROOT)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
