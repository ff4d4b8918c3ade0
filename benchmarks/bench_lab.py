"""Benchmark: wall time of a 100 s, 10-agent ``fleet lab`` run (the paper scenario), per controller.

Writes benchmarks/results/lab.json with the median and minimum of ``--repeat`` runs per
controller and the machine's load average before and after (the 2-core machine is shared: the
minimum is the least disturbed run; the process's CPU time is recorded too). Goal (issue 12):
at most 1 s.
Run: .venv/bin/python benchmarks/bench_lab.py [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

from fleet.lab import simulate
from formation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "lab.json"))
    args = ap.parse_args()
    sc = load_scenario(ROOT / "configs" / "paper10.yaml")
    results: dict[str, dict[str, Any]] = {}
    load_before = os.getloadavg()
    simulate(sc, "sta")  # warm-up: imports, caches
    for kind in ("sta", "pd"):
        times = []
        cpu = []
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            res = simulate(sc, kind)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        results[kind] = {
            "wall_s_median": statistics.median(times),
            "wall_s_min": min(times),
            "wall_s_all": [round(x, 4) for x in times],
            "cpu_s_median": statistics.median(cpu),  # this process's CPU time (less load-bound)
            "sim_s": sc.duration_s,
            "realtime_factor": sc.duration_s / statistics.median(times),
            "median_e_m": res.summary.table_ii["median"],
        }
        print(
            f"{kind}: 100 s of 10 agents in {statistics.median(times):.3f} s (median of "
            f"{args.repeat}, min {min(times):.3f} s), {results[kind]['realtime_factor']:.0f}x "
            "real time"
        )
    out = {
        "benchmark": "fleet lab, paper10, 100 s, physics 1 kHz, sensing/control 50 Hz",
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "load_avg_before": [round(x, 2) for x in load_before],
            "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        },
        "repeat": args.repeat,
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
