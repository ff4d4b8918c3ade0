"""Benchmark: `make demo` — `fleet run configs/paper10.yaml --controller both` — wall time,
per-flight wall time and sim/wall ratio, and how close the stack's e_m is to `fleet lab`.
Per flight also the formation's own wall time (from the launcher's "ready ... start" line to
its "flight time ... reached" line, read from its stderr as it comes) and sim/wall over it.

Writes benchmarks/results/demo.json. Goals (issue 4): under 10 minutes on the 2-core reference
machine; median e_m within 5 % of the lab for both controllers (ideal shim, lockstep).
Run: .venv/bin/python benchmarks/bench_demo.py [--scenario configs/paper10.yaml] [--out-dir DIR]
[--brokers auto,embedded]: one run per broker kind (fleet run --local-broker); auto is Mosquitto
where it is installed. The load average before and after each run is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="configs/paper10.yaml")
    ap.add_argument("--controller", default="both", choices=["sta", "pd", "both"])
    ap.add_argument("--out-dir", default=str(ROOT / "out" / "bench_demo"))
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "demo.json"))
    ap.add_argument(
        "--brokers", default="auto,embedded", help="comma-separated --local-broker kinds to run"
    )
    args = ap.parse_args()
    runs = [one_run(args, kind) for kind in args.brokers.split(",")]
    result: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "runs": runs,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return max(int(r["exit_code"]) for r in runs)


def one_run(args: argparse.Namespace, broker: str) -> dict[str, Any]:
    fleet = "import sys; from fleet.cli import main; sys.exit(main())"
    cmd = [
        sys.executable,
        "-c",
        fleet,
        "run",
        args.scenario,
        "--controller",
        args.controller,
        "--out",
        args.out_dir,
        "--local-broker",
        broker,
    ]
    load0 = os.getloadavg()
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    starts: dict[str, float] = {}
    ends: dict[str, float] = {}
    held: dict[str, float] = {}  # sim time from the start line to t0 (lockstep's fixed start)
    for line in proc.stderr:  # the launcher's progress, passed on, timed as it comes
        sys.stderr.write(line)
        m = re.match(r"\[(\w+)\] ", line)
        if m and "companions ready at sim t" in line:
            starts.setdefault(m.group(1), time.perf_counter())
            if g := re.search(r"ready at sim t ([\d.]+) s: start, t0 = ([\d.]+) s", line):
                held[m.group(1)] = float(g.group(2)) - float(g.group(1))
        elif m and "s reached: holding" in line:
            ends.setdefault(m.group(1), time.perf_counter())
    proc.wait(timeout=1800)
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = Path(args.out_dir)
    result: dict[str, Any] = {
        "scenario": args.scenario,
        "controller": args.controller,
        "local_broker": broker,
        "exit_code": proc.returncode,
        "wall_s": round(wall, 2),
        "cpu_s_all_processes": round(ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime, 2),
        "max_rss_mb_largest_process": round(ru.ru_maxrss / 1024, 1),
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }
    summary_p = out / "summary.json"
    if summary_p.exists():
        s = json.loads(summary_p.read_text())
        for k in ("sta", "pd"):
            if k not in s:
                continue
            run = json.loads((out / k / "run.json").read_text())
            formation_wall = ends[k] - starts[k] if k in starts and k in ends else None
            span = float(run["duration_s"]) + held.get(k, 0.0)
            result[k] = {
                "flight_wall_s": run["wall_s"],
                "sim_per_wall": round(float(run["duration_s"]) / float(run["wall_s"]), 3),
                # the start line to the end: the hold until the fixed t0 and the formation
                "formation_wall_s": None if formation_wall is None else round(formation_wall, 2),
                "held_before_t0_s": round(held.get(k, 0.0), 2),
                "formation_sim_per_wall": None
                if formation_wall is None
                else round(span / formation_wall, 3),
                "lockstep_timeouts": run["lockstep_timeouts"],
                "stack_table_ii": s[k]["table_ii"],
                "lab_table_ii": s.get("lab", {}).get(k, {}).get("table_ii"),
                "median_rel_diff": s.get("median_rel_diff", {}).get(k),
            }
    return result


if __name__ == "__main__":
    sys.exit(main())
