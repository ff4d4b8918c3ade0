"""What MQTT security and MAVLink signing cost: latency p50/p99 of one companion with and
without TLS and with and without signing.

Per configuration (plain MQTT / TLS) × (unsigned / signed): a private Mosquitto with the
fleet's users and ACL (``fleet secrets``; TLS with a CA made here by openssl), the
``companion`` CLI for follower 3 of configs/paper10.yaml logging in as ``vehicle3`` (with
``--mavlink-key`` when signed), the autopilot stand-in and bearing publisher of
bench_companion.py (publishing as ``shim``, commanding as ``ground``). Measured after the
formation starts: frame-in → setpoint-out inside the process (the flight record's
``latency_ms``) and MQTT publish → setpoint at the autopilot's UDP port. Writes
benchmarks/results/security.json.

    python benchmarks/bench_security.py [--seconds 15] [--hz 50]
"""

from __future__ import annotations

import argparse
import asyncio
import json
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

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from bench_companion import AGENT, BIN, Autopilot, frame, free_port  # noqa: E402

from companion.record import load_record  # noqa: E402
from fleet.secrets import make_fleet_secrets  # noqa: E402
from formation.mqtt import broker_spec  # noqa: E402
from formation.scenario import load_scenario  # noqa: E402


def make_ca(d: Path) -> tuple[Path, Path, Path]:
    def ossl(*a: str) -> None:
        subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True)

    ossl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-days",
        "2",
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
        "-subj",
        "/CN=bench CA",
    )
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    ossl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
        "-subj",
        "/CN=server",
    )
    ossl(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.crt",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-out",
        "server.crt",
        "-extfile",
        "san.ext",
    )
    return d / "ca.crt", d / "server.crt", d / "server.key"


def pct(x: np.ndarray) -> dict[str, float]:
    return {
        "p50": round(float(np.percentile(x, 50)), 4),
        "p99": round(float(np.percentile(x, 99)), 4),
        "n": int(x.size),
    }


async def run_one(tls: bool, signed: bool, seconds: float, hz: float, tmp: Path) -> dict[str, Any]:
    sc_path = ROOT / "configs" / "paper10.yaml"
    sc = load_scenario(sc_path)
    nbrs = list(sc.neighbours(AGENT))
    fs = make_fleet_secrets(sc, tmp / f"secrets-{tls}-{signed}")
    ca, crt, key = (
        make_ca(tmp)
        if not (tmp / "ca.crt").exists()
        else (tmp / "ca.crt", tmp / "server.crt", tmp / "server.key")
    )
    port = free_port(socket.SOCK_STREAM)
    tls_conf = f"cafile {ca}\ncertfile {crt}\nkeyfile {key}\n" if tls else ""
    conf = tmp / f"mosquitto-{port}.conf"
    conf.write_text(
        f"per_listener_settings false\nallow_anonymous false\npassword_file {fs.passwd}\n"
        f"acl_file {fs.acl}\npersistence false\nuser root\nlistener {port} 127.0.0.1\n{tls_conf}"
    )
    mq = subprocess.Popen(
        ["/usr/sbin/mosquitto", "-c", str(conf)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"{'mqtts' if tls else 'mqtt'}://127.0.0.1:{port}"
    comp_port = free_port(socket.SOCK_DGRAM)
    loop = asyncio.get_running_loop()
    _, ap = await loop.create_datagram_endpoint(
        lambda: Autopilot(AGENT), local_addr=("127.0.0.1", 0)
    )
    record = tmp / f"c3-{tls}-{signed}.npz"
    comp: subprocess.Popen[bytes] | None = None
    try:
        for _ in range(100):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            await asyncio.sleep(0.05)
        args = [
            str(BIN / "companion"),
            "--id",
            str(AGENT),
            "--scenario",
            str(sc_path),
            "--broker",
            url,
            "--mqtt-credentials",
            str(fs.credentials("vehicle3")),
            "--mavlink",
            f"udpin://127.0.0.1:{comp_port}",
            "--record",
            str(record),
            "--clock",
            "sim",
        ]
        if tls:
            args += ["--mqtt-ca", str(ca)]
        if signed:
            args += ["--mavlink-key", str(fs.key(AGENT))]
        comp = subprocess.Popen(
            args,
            stdout=(tmp / f"companion-{tls}-{signed}.log").open("wb"),
            stderr=subprocess.STDOUT,
        )
        dest = ("127.0.0.1", comp_port)
        fleet = sc.fleet
        shim = broker_spec(url, credentials=fs.credentials("shim"), ca_file=ca if tls else None)
        ground = broker_spec(url, credentials=fs.credentials("ground"), ca_file=ca if tls else None)
        async with (
            aiomqtt.Client(**shim.client_kwargs(), identifier="bench-shim") as pub,
            aiomqtt.Client(**ground.client_kwargs(), identifier="bench-ground") as gc,
        ):
            await gc.subscribe(f"swarm/{fleet}/{AGENT}/status")
            status: dict[str, Any] = {}

            async def watch() -> None:
                async for m in gc.messages:
                    status.update(json.loads(m.payload))

            wt = asyncio.create_task(watch())
            period = 1.0 / hz
            t0_wall = time.perf_counter()
            sent: dict[int, float] = {}
            started = False
            measure_from: float | None = None
            n_stop = 0
            next_hb = 0.0
            for k in range(int(seconds * hz) + int(20 * hz)):
                target = t0_wall + k * period
                now = time.perf_counter()
                if target > now:
                    await asyncio.sleep(target - now)
                t_s = 1.0 + k * period
                if time.perf_counter() >= next_hb:
                    ap.heartbeat(dest)
                    next_hb = time.perf_counter() + 0.5
                if k % 2 == 0:  # at the initial position: form-up settles at once
                    ap.position(dest, (0.0, 0.0, -float(sc.agent(AGENT).initial[2])))
                sent[int(round(t_s * 1000))] = time.perf_counter()
                await pub.publish(f"swarm/{fleet}/{AGENT}/bearings", frame(t_s, k + 1, nbrs))
                if not started and status.get("phase") == "ready":
                    cmd = {"v": 1, "cmd_id": "b1", "cmd": "start", "t0_s": t_s}
                    await gc.publish(f"swarm/{fleet}/cmd", json.dumps(cmd))
                    started = True
                if started and measure_from is None and status.get("phase") == "formation":
                    measure_from = t_s
                    n_stop = k + int(seconds * hz)
                if measure_from is not None and k >= n_stop:
                    break
            wt.cancel()
            if measure_from is None:
                raise RuntimeError(
                    f"never reached formation (tls={tls}, signed={signed}): {status}"
                )
        comp.send_signal(signal.SIGTERM)
        comp.wait(timeout=15)
        cols, _ = load_record(record)
        f = (cols["t_s"] >= measure_from) & np.isfinite(cols["latency_ms"])
        e2e = np.array(
            [
                (ap.arrivals[ms] - sent[ms]) * 1e3
                for ms in sent
                if ms in ap.arrivals and ms / 1000.0 >= measure_from
            ]
        )
        return {
            "mqtt": "mqtts (TLS, password login)" if tls else "mqtt (TCP, password login)",
            "mavlink": "signed" if signed else "unsigned",
            "frame_in_to_setpoint_out_ms": pct(cols["latency_ms"][f]),
            "publish_to_setpoint_ms": pct(e2e),
            "load_avg_1min": round(psutil.getloadavg()[0], 2),
        }
    finally:
        if comp is not None and comp.poll() is None:
            comp.kill()
        mq.terminate()
        mq.wait(timeout=5)


def sign_cost_us(n: int = 20000, reps: int = 7) -> dict[str, float]:
    """The codec alone: building one acceleration setpoint, unsigned and signed [µs]; the
    best of ``reps`` alternating repetitions (the machine is shared: the minimum is the cost)."""
    import os

    from companion.mavlink_codec import MavlinkCodec, MavlinkSigning

    codecs = {
        "unsigned": MavlinkCodec(3, 3),
        "signed": MavlinkCodec(3, 3, signing=MavlinkSigning(os.urandom(32), 1)),
    }
    best = dict.fromkeys(codecs, float("inf"))
    for _ in range(reps):
        for name, c in codecs.items():
            t = time.perf_counter()
            for i in range(n):
                c.accel_setpoint(i, (0.1, 0.2, 0.3))
            best[name] = min(best[name], (time.perf_counter() - t) / n * 1e6)
    return {k: round(v, 2) for k, v in best.items()}


async def main_async(seconds: float, hz: float) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-security-"))
    runs = []
    for tls in (False, True):
        for signed in (False, True):
            r = await run_one(tls, signed, seconds, hz, tmp)
            print(json.dumps(r), flush=True)
            runs.append(r)
    return {
        "what": "one companion (follower 3 of paper10), event drive, bearing frames at "
        f"{hz:g} Hz through a loopback Mosquitto with users and ACL, setpoints to a UDP "
        "autopilot stand-in; latency after the formation started",
        "seconds_measured_each": seconds,
        "runs": runs,
        "codec_setpoint_build_us": sign_cost_us(),
        "machine": {
            "python": platform.python_version(),
            "cpus": psutil.cpu_count(),
            "load_avg_1min": round(psutil.getloadavg()[0], 2),
        },
    }


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--hz", type=float, default=50.0)
    p.add_argument("--out", type=Path, default=HERE / "results" / "security.json")
    a = p.parse_args()
    res = asyncio.run(main_async(a.seconds, a.hz))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
