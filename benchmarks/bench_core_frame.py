"""CPU per bearing frame of one companion core, in process: a follower's ``CompanionCore`` wired
to a shim ``Vehicle`` in memory (``tests/test_companion_core.Pair``: no sockets, no clock), flown
to formation and then ``--seconds`` of 50 Hz frames (default: the 30-vehicle stacked rings of
``bench_stack_scale.py``, whose followers each see six neighbours through ``input_kalman``).
Measures the CPU time (``thread_time``) inside ``on_bearings``, ``on_mavlink`` and ``tick``
per frame, and a SHA-256 of everything the core sent (MAVLink bytes, acks) and of its flight
record: two versions of the code with the same hash flew the same numbers bit for bit.
Appends to benchmarks/results/core_frame.json.

    python benchmarks/bench_core_frame.py [--scenario configs/paper10.yaml] [--seconds 10]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import test_companion_core as T  # noqa: E402

from companion.session import Phase  # noqa: E402
from formation.scenario import load_scenario  # noqa: E402
from tools.stacked_rings import ring_raw  # noqa: E402

OUT = HERE / "results" / "core_frame.json"


def run(scenario: Path, seconds: float, n_followers: int) -> dict[str, Any]:
    sc = load_scenario(scenario)
    ids = [a for a in sc.ids if sc.agent(a).role == "follower"][:n_followers]
    digest = hashlib.sha256()
    cpu = {"on_bearings": 0.0, "on_mavlink": 0.0, "tick": 0.0}
    frames = 0
    for aid in ids:
        p = T.Pair(sc, aid)
        core = p.core

        def timed(f: Any, k: str) -> Any:
            def g(*a: Any) -> Any:
                t = time.thread_time()
                out = f(*a)
                cpu[k] += time.thread_time() - t
                for b in out.mavlink:
                    digest.update(b)
                for m in out.mqtt:
                    if not m.topic.endswith(("/telemetry", "/status")):  # those carry wall times
                        digest.update(m.payload)
                return out

            return g

        p.run(10.0, until=lambda c=core: c.session.phase is Phase.READY)
        p.command("start", t0_s=p.t + 0.2)
        core.on_bearings = timed(core.on_bearings, "on_bearings")
        core.on_mavlink = timed(core.on_mavlink, "on_mavlink")
        core.tick = timed(core.tick, "tick")
        n0 = len(core.record)
        p.run(seconds)
        frames += len(core.record) - n0
        arrays = core.record.arrays()
        for k in sorted(arrays):
            if k != "latency_ms":  # wall-clock latency
                digest.update(k.encode())
                digest.update(np.ascontiguousarray(arrays[k]).tobytes())
    return {
        "scenario": str(scenario),
        "followers": ids,
        "sim_s_each": seconds,
        "frames": frames,
        "cpu_us_per_frame": {k: round(1e6 * v / frames, 1) for k, v in cpu.items()},
        "sha256": digest.hexdigest(),
        "load": [round(x, 2) for x in os.getloadavg()],
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--scenario", type=Path, default=None, help="default: bench_stack_scale's ring30"
    )
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--followers", type=int, default=3)
    ap.add_argument("--label", default="")
    args = ap.parse_args()
    scn = args.scenario
    if scn is None:
        import tempfile

        scn = Path(tempfile.mkdtemp()) / "ring30.yaml"
        scn.write_text(yaml.safe_dump(ring_raw(3, conditions_dir=ROOT / "configs")))
    res = run(scn, args.seconds, args.followers)
    if args.scenario is None:
        res["scenario"] = "bench_stack_scale ring30 (tools.stacked_rings, 3 rings)"
    res["label"] = args.label
    print(json.dumps(res))
    data = json.loads(OUT.read_text()) if OUT.exists() else {}
    data["runs"] = [*data.get("runs", []), res]
    OUT.write_text(json.dumps(data, indent=2) + "\n")


if __name__ == "__main__":
    main()
