"""Two ``sitl-shim --vehicles`` processes × 60 vehicles on this machine, sharing ground truth over
a loopback Mosquitto (issue 12 item 4) → benchmarks/results/partitions.json.

The 120-vehicle world is generated here (``world_yaml``): a 6 × 5 × 4 lattice, 2 m apart,
jittered (seeded) so that the bearing graph of its 286 lattice edges is rigid; leaders 1 and
120; every vehicle hovers (no companions). Ids go x, then y, then z: partition 1-60 holds the
two lower layers and 61-120 the two upper ones, so 30 vertical edges cross the cut (60
cross-partition bearings per frame, 30 boundary vehicles on each side).

Each run starts Mosquitto, both partitions (``sitl-shim SCENARIO --clock utc --vehicles …``, the
same --base-port: the port layout is the world's), waits until both report, measures for
``--measure`` seconds of wall time and stops them. Measured, per partition: the real-time factor
(Δ sim time / Δ UTC between its first and last ``shim/status`` of the window), its truth messages
and bytes per second as a subscriber receives them, the cross-partition bearings per second it
published and the remote neighbours it left out (missing / stale), the age of the remote truth
it used (its ``shim/status`` ``remote`` block), CPU of each process and of the broker
(/proc/<pid>/stat) and the machine's load. Numbers only, no assertions.

    .venv/bin/python benchmarks/bench_partitions.py [--quick] [--repeat N] [--measure S]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as paho
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleet.broker import mosquitto_binary, start_mosquitto  # noqa: E402
from formation.scenario import check_formation_report, load_scenario, load_yaml  # noqa: E402
from tests.shim_support import free_udp_base_port  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "partitions.json"
NX, NY, NZ = 6, 5, 4
SPACING_M = 2.0
FLEET = "part120"
TICK_S = os.sysconf("SC_CLK_TCK")


def world_yaml(dynamics: str = "ideal") -> dict[str, Any]:
    rng = np.random.default_rng(12)
    agents: list[dict[str, Any]] = []
    idx: dict[tuple[int, int, int], int] = {}
    for z in range(NZ):
        for y in range(NY):
            for x in range(NX):
                k = len(agents) + 1
                idx[(x, y, z)] = k
                p = np.array([x, y, z + 1.5]) * SPACING_M + rng.uniform(-0.3, 0.3, 3)
                p3 = [round(float(c), 3) for c in p]
                a: dict[str, Any] = {"id": k, "role": "follower", "initial": p3, "desired": p3}
                agents.append(a)
    for k in (1, len(agents)):
        agents[k - 1]["role"] = "leader"
        agents[k - 1]["trajectory"] = {"kind": "constant", "velocity": [0.0, 0.0, 0.0]}
    edges = []
    for (x, y, z), k in idx.items():
        for dx, dy, dz in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
            j = idx.get((x + dx, y + dy, z + dz))
            if j is not None:
                edges.append([k, j])
    return {
        **load_yaml(ROOT / "configs" / "paper10.yaml"),  # its controller, rates and sensors
        "name": FLEET,
        "fleet": FLEET,
        "spawn": "airborne",
        "dynamics": {"kind": dynamics},
        "agents": agents,
        "graph": {"edges": edges},
    }


class Listener:
    """Counts truth messages/bytes and keeps the shim/status documents (paho's own thread)."""

    def __init__(self, port: int) -> None:
        self.lock = threading.Lock()
        self.truth: dict[str, list[tuple[float, int, int]]] = {}  # part → (t, payload B, pkt B)
        self.status: dict[str, list[tuple[float, dict[str, Any]]]] = {}
        self._sub = threading.Event()
        self.c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id="bench-partitions")
        self.c.on_connect = lambda c, u, f, rc, p: c.subscribe(
            [(f"swarm/{FLEET}/shim/truth/+", 0), (f"swarm/{FLEET}/shim/status", 0)]
        )
        self.c.on_subscribe = lambda c, u, mid, rc, p: self._sub.set()
        self.c.on_message = self._on
        self.c.connect("127.0.0.1", port)
        self.c.loop_start()
        if not self._sub.wait(5.0):
            raise TimeoutError("no SUBACK")

    def _on(self, c: Any, u: Any, m: Any) -> None:
        now = time.time()
        topic = str(m.topic)
        if "/shim/truth/" in topic:
            n = len(m.payload)
            rem = 2 + len(topic.encode()) + n  # QoS 0: no packet id
            pkt = 1 + (1 if rem < 128 else 2 if rem < 16384 else 3) + rem
            with self.lock:
                self.truth.setdefault(topic.rsplit("/", 1)[1], []).append((now, n, pkt))
        else:
            doc = json.loads(m.payload)
            with self.lock:
                self.status.setdefault(str(doc.get("partition", "all")), []).append((now, doc))

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / TICK_S  # utime, stime


def machine_busy() -> tuple[float, float]:
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + v[4]
    return float(sum(v)), float(idle)


def one_run(
    scenario: Path,
    measure_s: float,
    warmup_s: float,
    truth_max_age_s: float,
    parts: tuple[str, ...] = ("1-60", "61-120"),
) -> dict[str, Any]:
    """One measurement; ``parts`` ("all": one process with every vehicle, the baseline)."""
    binary = mosquitto_binary()
    if binary is None:
        raise SystemExit("mosquitto is not installed")
    with tempfile.TemporaryDirectory(prefix="bench-part-") as tmp:
        broker = start_mosquitto(binary, log_path=Path(tmp) / "mosquitto.log")
        port = broker.address.port
        base = free_udp_base_port(120)
        lis = Listener(port)
        procs: dict[str, subprocess.Popen[bytes]] = {}
        logs = {p: open(Path(tmp) / f"shim-{p}.log", "wb") for p in parts}  # noqa: SIM115
        try:
            for p in parts:
                procs[p] = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "sitl_shim.cli",
                        str(scenario),
                        "--broker",
                        f"mqtt://127.0.0.1:{port}",
                        "--clock",
                        "utc",
                        *([] if p == "all" else ["--vehicles", p]),
                        "--base-port",
                        str(base),
                        "--truth-max-age",
                        str(truth_max_age_s),
                    ],
                    cwd=ROOT,
                    stdout=subprocess.DEVNULL,
                    stderr=logs[p],
                )
            deadline = time.time() + 180.0
            while time.time() < deadline:
                with lis.lock:
                    if all(lis.status.get(p) for p in parts):
                        break
                for p, pr in procs.items():
                    if pr.poll() is not None:
                        raise RuntimeError(f"partition {p} exited: {pr.returncode}")
                time.sleep(0.2)
            else:
                raise TimeoutError("partitions did not report within 180 s")
            time.sleep(warmup_s)
            pids = {**{p: pr.pid for p, pr in procs.items()}, "mosquitto": broker.proc.pid}
            c0 = {k: cpu_s(pid) for k, pid in pids.items()}
            m0 = machine_busy()
            load0 = os.getloadavg()
            t0 = time.time()
            time.sleep(measure_s)
            t1 = time.time()
            c1 = {k: cpu_s(pid) for k, pid in pids.items()}
            m1 = machine_busy()
            load1 = os.getloadavg()
            with lis.lock:
                truth = {k: list(v) for k, v in lis.truth.items()}
                status = {k: list(v) for k, v in lis.status.items()}
        finally:
            for pr in procs.values():
                pr.terminate()
            for pr in procs.values():
                try:
                    pr.wait(10)
                except subprocess.TimeoutExpired:
                    pr.kill()
            lis.close()
            broker.stop()
            for f in logs.values():
                f.close()
    wall = t1 - t0
    out: dict[str, Any] = {
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)),
        "measure_wall_s": round(wall, 2),
        "truth_max_age_s": truth_max_age_s,
        "partitions": {},
    }
    for p in parts:
        # the last status before the window and the last in it (2 Hz of sim time: few of them
        # when the sim runs far below real time)
        before = [d for t, d in status[p] if t <= t0] or [status[p][0][1]]
        st = [d for t, d in status[p] if t0 < t <= t1]
        a, b = before[-1], (st or before)[-1]
        dt = b["t_s"] - a["t_s"]
        rtf = (b["sim_t_s"] - a["sim_t_s"]) / dt if dt > 0 else None
        zero = {"bearings": 0, "missing": 0, "stale": 0}
        ra, rb = a.get("remote", zero), b.get("remote", zero)
        dt = max(dt, 1e-9)
        tr = [x for x in truth.get(p, []) if t0 <= x[0] <= t1]
        out["partitions"][p] = {
            "vehicles": len(b["vehicles"]),
            "realtime_factor": None if rtf is None else round(rtf, 3),
            "status_span_s": round(dt, 2),
            "truth_msgs_per_s": round(len(tr) / wall, 1),
            "truth_payload_B_per_msg": round(float(np.mean([x[1] for x in tr])), 1) if tr else None,
            "truth_payload_B_per_s": round(sum(x[1] for x in tr) / wall),
            "truth_publish_B_per_s": round(sum(x[2] for x in tr) / wall),
            "cross_bearings_per_s": round((rb["bearings"] - ra["bearings"]) / dt, 1),
            "left_out_missing_per_s": round((rb["missing"] - ra["missing"]) / dt, 2),
            "left_out_stale_per_s": round((rb["stale"] - ra["stale"]) / dt, 2),
            "remote_truth_age_ms": {
                "p50": rb.get("age_ms_p50"),
                "p99": rb.get("age_ms_p99"),
                "max": rb.get("age_ms_max"),
            },  # over the partition's last 20,000 uses, warm-up included
            "cpu_core_fraction": round((c1[p] - c0[p]) / wall, 3),
            "mqtt_dropped": b.get("mqtt_dropped"),
        }
    out["mosquitto_cpu_core_fraction"] = round((c1["mosquitto"] - c0["mosquitto"]) / wall, 3)
    tot, idle = m1[0] - m0[0], m1[1] - m0[1]
    out["machine_busy_fraction"] = round(1.0 - idle / tot, 3) if tot > 0 else None
    out["load_avg_1min"] = [round(load0[0], 2), round(load1[0], 2)]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one short run (10 s)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--measure", type=float, default=30.0, metavar="S")
    ap.add_argument("--warmup", type=float, default=5.0, metavar="S")
    ap.add_argument(
        "--baseline", action="store_true", help="also run all 120 in one process, --repeat times"
    )
    ap.add_argument(
        "--gap", type=float, default=0.0, metavar="S", help="wall seconds between repeats"
    )
    ap.add_argument("--dynamics", default="ideal", choices=("ideal", "quadrotor", "px4_sih"))
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument(
        "--append", action="store_true", help="keep the runs already in --out (a later session)"
    )
    ap.add_argument(
        "--truth-max-age",
        type=float,
        action="append",
        metavar="S",
        help="sitl-shim --truth-max-age of the runs (repeatable: each value is run --repeat "
        "times; default 0.1, the shim's default)",
    )
    args = ap.parse_args()
    # SIGTERM: stop the partitions and the broker (the finally blocks), not orphan them
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.quick:
        args.repeat, args.measure, args.warmup = 1, 10.0, 3.0
    with tempfile.TemporaryDirectory(prefix="bench-part-world-") as tmp:
        scenario = Path(tmp) / f"{FLEET}.yaml"
        scenario.write_text(yaml.safe_dump(world_yaml(args.dynamics), sort_keys=False))
        sc = load_scenario(scenario)  # the schema and the formation check (rigid, Lemma 1)
        rep = check_formation_report(sc)
        cross = sum(1 for i, j in sc.edges if (i <= 60) != (j <= 60))
        runs = []
        baseline = []
        for k in range(args.repeat):  # the baseline right after each run: the same load
            if k and args.gap > 0:
                time.sleep(args.gap)
            for age in args.truth_max_age or [0.1]:
                r = one_run(scenario, args.measure, args.warmup, age)
                print(json.dumps(r), flush=True)
                runs.append(r)
            if args.baseline:
                r = one_run(scenario, args.measure, args.warmup, 0.1, ("all",))
                print(json.dumps(r), flush=True)
                baseline.append(r)
    res = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "note": "2 cores shared with other sessions' work; see load_avg_1min and "
            "machine_busy_fraction of each run",
        },
        "world": {
            "vehicles": sc.n,
            "edges": rep.n_edges,
            "rigid": rep.rigid,
            "cross_partition_edges": cross,
            "dynamics": args.dynamics,
            "sensing_hz": sc.rates.sensing_hz,
            "partitions": ["1-60", "61-120"],
            "command": "sitl-shim SCENARIO --clock utc --vehicles 1-60 | 61-120 "
            "--broker mqtt://127.0.0.1:P --base-port B",
        },
        "runs": runs,
        "one_process_120": baseline,  # the same world in one sitl-shim (no --vehicles)
    }
    if args.append and args.out.exists():
        old = json.loads(args.out.read_text())
        res["runs"] = [*old.get("runs", []), *runs]
        res["one_process_120"] = [*old.get("one_process_120", []), *baseline]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
