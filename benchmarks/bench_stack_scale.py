"""The full stack at scale: sim/wall of `fleet run` in lockstep against the number of vehicles,
with one companion process per vehicle and with companions hosted together
(``--companions-per-process``).

    .venv/bin/python benchmarks/bench_stack_scale.py [--sizes 10,20,30,40] [--duration 20]
        [--modes process,host2,host1] [--repeat 1] [--broker mosquitto]
    .venv/bin/python benchmarks/bench_stack_scale.py --plot-only

Each run flies the stacked-ring scenario of that size (``tools.stacked_rings``: 10 agents per
ring, the ring20/ring30 pattern, with ring20's conditions) with STA for ``--duration`` s of
flight, without the report. Measured: sim/wall over the flight (the sim time from the launcher's
"start" line to its "flight time reached" line, i.e. the flight and the hold until lockstep's
fixed t0, divided by the wall time between the two lines), the whole run's
wall time, CPU seconds per process kind over the flight (shim, companions, broker, launcher,
read from /proc every 0.5 s), voluntary + involuntary context switches (wakeups), UDP datagrams
the machine received (/proc/net/snmp: every process on the machine, not only ours), the load
average, and the CPU the rest of the machine used meanwhile (/proc/stat busy minus ours).
Modes: ``process`` = one companion process per vehicle (the default), ``hostK`` = the companions
in K ``companion-host`` processes. Results: benchmarks/results/stack_scale.json; plot:
docs/img/stack_scaling.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from tools.stacked_rings import PER_RING, ring_raw  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "stack_scale.json"
PLOT = ROOT / "docs" / "img" / "stack_scaling.png"
FLEET = [sys.executable, "-c", "import sys; from fleet.cli import main; sys.exit(main())"]
HZ = os.sysconf("SC_CLK_TCK")
START_LINE = re.compile(r"ready at sim t ([\d.]+) s: start, t0 = ([\d.]+) s")


def _role(cmd: list[str]) -> str:
    s = " ".join(cmd)
    for key, role in (
        ("fleet.cli", "launcher"),
        ("bin/fleet", "launcher"),
        ("companion-host", "companions"),
        ("companion.host", "companions"),
        ("sitl-shim", "shim"),
        ("sitl_shim", "shim"),
        ("companion", "companions"),
        ("mosquitto", "broker"),
        ("fleet.broker", "broker"),
        ("amqtt", "broker"),
    ):
        if key in s:
            return role
    return "launcher"


def _proc_table() -> dict[int, tuple[int, float, int, list[str], int]]:
    """pid → (ppid, cpu s, context switches, cmdline, RSS kB) of every process."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            st = Path(f"/proc/{d}/stat").read_text()
            f = st[st.rfind(")") + 2 :].split()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            cs = rss = 0
            for line in Path(f"/proc/{d}/status").read_text().splitlines():
                if "ctxt_switches" in line:
                    cs += int(line.split()[1])
                elif line.startswith("VmRSS:"):
                    rss = int(line.split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(d)] = (
            int(f[1]),
            (int(f[11]) + int(f[12])) / HZ,
            cs,
            [c.decode(errors="replace") for c in cmd if c],
            rss,
        )
    return out


def _machine_busy_s() -> float:
    f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = f[3] + f[4]
    return (sum(f[:8]) - idle) / HZ


def _udp_in() -> int:
    lines = [
        ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln[:4] == "Udp:"
    ]
    return int(lines[1][lines[0].index("InDatagrams")])


class Sampler(threading.Thread):
    """Every ``period_s``: CPU and context switches of each process under ``root`` (cumulative,
    by role; a process that has exited keeps its last value), the machine's busy CPU, UDP."""

    def __init__(self, root: int, period_s: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.root, self.period_s = root, period_s
        self.last: dict[int, tuple[str, float, int, int]] = {}
        self.series: list[dict[str, Any]] = []
        self.done = threading.Event()

    def sample(self) -> None:
        procs = _proc_table()
        tree, grew = {self.root}, True
        while grew:
            grew = False
            for pid, (ppid, *_) in procs.items():
                if ppid in tree and pid not in tree:
                    tree.add(pid)
                    grew = True
        for pid in tree:
            if pid in procs:
                _, cpu, cs, cmd, rss = procs[pid]
                self.last[pid] = (_role(cmd), cpu, cs, rss if pid in procs else 0)
        by: dict[str, dict[str, float]] = {}
        for pid, (role, cpu, cs, rss) in self.last.items():
            r = by.setdefault(role, {"cpu_s": 0.0, "ctx": 0, "procs": 0, "rss_kb": 0})
            r["cpu_s"] += cpu
            r["ctx"] += cs
            r["procs"] += 1
            r["rss_kb"] += rss if pid in procs else 0
        self.series.append(
            {"t": time.monotonic(), "by": by, "busy_s": _machine_busy_s(), "udp_in": _udp_in()}
        )

    def run(self) -> None:
        while not self.done.is_set():
            self.sample()
            self.done.wait(self.period_s)

    def at(self, t: float) -> dict[str, Any]:
        """The sample nearest to monotonic time ``t``."""
        return min(self.series, key=lambda s: abs(s["t"] - t))


def scenario_file(n: int, where: Path) -> Path:
    if n % PER_RING:
        raise ValueError(f"sizes must be multiples of {PER_RING}, got {n}")
    p = where / f"ring{n}.yaml"
    p.write_text(yaml.safe_dump(ring_raw(n // PER_RING, conditions_dir=ROOT / "configs")))
    return p


def per_process(mode: str, n: int) -> int:
    """``process`` → 1; ``hostK`` → the companions in K processes."""
    if mode == "process":
        return 1
    m = re.fullmatch(r"host(\d+)", mode)
    if not m or int(m.group(1)) < 1:
        raise ValueError(f"mode {mode!r}: process or hostK (K processes)")
    return max(2, math.ceil(n / int(m.group(1))))


def one_run(n: int, mode: str, duration_s: float, broker: str, work: Path) -> dict[str, Any]:
    scn = scenario_file(n, work)
    out = work / f"out-{n}-{mode}"
    cpp = per_process(mode, n)
    cmd = [
        *FLEET,
        "run",
        str(scn),
        "--controller",
        "sta",
        "--duration",
        f"{duration_s:g}",
        "--no-report",
        "--local-broker",
        broker,
        "--out",
        str(out),
        "--companions-per-process",
        str(cpp),
        # 30 companion processes on a loaded machine took more than the default 60 s to start
        "--ready-timeout",
        "300",
        # the companion's form-up to its initial position must end within 60 s of wall time
        # (a safety timeout on a real vehicle): at 0.1-0.2x under a load of 15 a follower of
        # ring20 did not make it and held, so the flight never started
        "--set",
        "companion.form_up_timeout_s=600",
    ]
    load0 = os.getloadavg()
    t_begin = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    sampler = Sampler(proc.pid)
    sampler.start()
    t_start = t_end = None
    ready_sim = t0_sim = None
    lines: list[str] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        now = time.monotonic()
        lines.append(line.rstrip())
        if t_start is None and "companions ready at sim t" in line:
            t_start = now
            if m := START_LINE.search(line):  # sim time at the start line, and t0 (--start-at)
                ready_sim, t0_sim = float(m.group(1)), float(m.group(2))
        if t_end is None and "s reached: holding" in line:
            t_end = now
    rc = proc.wait()
    wall = time.monotonic() - t_begin
    sampler.done.set()
    sampler.join()
    sampler.sample()
    res: dict[str, Any] = {
        "vehicles": n,
        "mode": mode,
        "duration_s": duration_s,
        "companions_per_process": cpp,
        "companion_processes": math.ceil(n / cpp) if cpp > 1 else n,
        "exit_code": rc,
        "run_wall_s": round(wall, 1),
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }
    run_json = out / "sta" / "run.json"
    if run_json.exists():
        run = json.loads(run_json.read_text())
        res["lockstep_timeouts"] = run["lockstep_timeouts"]
        res["ok"] = run["ok"]
    em = [m.group(1) for ln in lines if (m := re.search(r"e_m (\d+\.\d+)", ln))]
    res["e_m_last"] = float(em[-1]) if em else None
    if t_start is None or t_end is None:
        res["error"] = "\n".join(lines[-15:])
        return res
    flight_wall = t_end - t_start
    # the sim time from the start line to the end: the flight plus the hold until a fixed t0
    span = duration_s if ready_sim is None or t0_sim is None else t0_sim + duration_s - ready_sim
    a, b = sampler.at(t_start), sampler.at(t_end)
    dt = b["t"] - a["t"]
    ours = 0.0
    cpu: dict[str, Any] = {}
    for role, r in b["by"].items():
        r0 = a["by"].get(role, {"cpu_s": 0.0, "ctx": 0})
        d = r["cpu_s"] - r0["cpu_s"]
        ours += d
        cpu[role] = {
            "cpu_s": round(d, 2),
            "cores": round(d / dt, 3) if dt > 0 else None,
            "cpu_ms_per_sim_s_per_vehicle": round(1e3 * d / span / n, 2),
            "wakeups_per_s": round((r["ctx"] - r0["ctx"]) / dt) if dt > 0 else None,
            "processes": int(r["procs"]),
            "rss_mb_at_end_of_flight": round(r.get("rss_kb", 0) / 1024, 1),
        }
    busy = b["busy_s"] - a["busy_s"]
    res.update(
        flight_wall_s=round(flight_wall, 2),
        sim_span_s=round(span, 2),
        sim_per_wall=round(span / flight_wall, 3),
        cpu=cpu,
        our_cores=round(ours / dt, 3) if dt > 0 else None,
        others_cores=round(max(0.0, busy - ours) / dt, 3) if dt > 0 else None,
        udp_in_per_sim_s=round((b["udp_in"] - a["udp_in"]) / span),
    )
    return res


def _mode_label(mode: str) -> str:
    if mode == "process":
        return "one companion process per vehicle"
    k = mode[4:]
    return f"companions in {k} host process{'es' if k != '1' else ''}"


def plot(res: dict[str, Any], path: Path = PLOT) -> None:
    """Left: vehicles → sim/wall per mode (the best of the repeats, the least disturbed by
    other work; each run a dot), with the 1x line. Right: CPU per vehicle per sim second of
    the shim and of the companions (medians)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 4.0))
    modes = sorted({r["mode"] for r in res["runs"]}, key=lambda m: (m != "process", m))
    for mode in modes:
        runs = [r for r in res["runs"] if r["mode"] == mode and "sim_per_wall" in r]
        if not runs:
            continue
        pts: dict[int, list[dict[str, Any]]] = {}
        for r in runs:
            pts.setdefault(r["vehicles"], []).append(r)
        n = sorted(pts)

        def med(xs: list[float]) -> float:
            return float(statistics.median(xs))

        line = ax.plot(  # the best run: the least disturbed by the machine's other work
            n,
            [max(r["sim_per_wall"] for r in pts[k]) for k in n],
            marker="o",
            label=_mode_label(mode),
        )[0]
        for k in n:
            ax.scatter(
                [k] * len(pts[k]),
                [r["sim_per_wall"] for r in pts[k]],
                s=10,
                alpha=0.4,
                color=line.get_color(),
            )
        comp = [
            med([r["cpu"]["companions"]["cpu_ms_per_sim_s_per_vehicle"] for r in pts[k]]) for k in n
        ]
        bx.plot(n, comp, marker="o", color=line.get_color(), label=f"companions, {mode}")
    shim: dict[int, list[float]] = {}
    for r in res["runs"]:
        if "cpu" in r and "shim" in r["cpu"]:
            shim.setdefault(r["vehicles"], []).append(
                r["cpu"]["shim"]["cpu_ms_per_sim_s_per_vehicle"]
            )
    ns = sorted(shim)
    bx.plot(
        ns,
        [statistics.median(shim[k]) for k in ns],
        marker="s",
        color="k",
        ls="--",
        label="sitl-shim (all modes)",
    )
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("vehicles (shim + companions + Mosquitto, lockstep)")
    ax.set_ylabel("sim s / wall s")
    ax.set_title(
        f"full stack, {res['machine']['cpus']} shared cores (line: best run, dots: every run)",
        fontsize=10,
    )
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    bx.set_xlabel("vehicles")
    bx.set_ylabel("CPU ms per vehicle per sim s")
    bx.set_title("CPU per vehicle over the flight (medians)", fontsize=10)
    bx.set_ylim(bottom=0)
    bx.grid(True, alpha=0.3)
    bx.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,20,30,40", help="vehicles, multiples of 10")
    ap.add_argument("--modes", default="process,host2,host1", help="process and/or hostK")
    ap.add_argument("--duration", type=float, default=20.0, help="flight time per run [s]")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--broker", default="mosquitto", choices=["mosquitto", "embedded"])
    ap.add_argument("--append", action="store_true", help="add to the runs in the results file")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--label", default="", help="a note stored with each run (the code measured)")
    args = ap.parse_args()
    if args.plot_only:
        plot(json.loads(RESULTS.read_text()))
        print(f"plot: {PLOT.relative_to(ROOT)}")
        return 0
    sizes = [int(s) for s in args.sizes.split(",")]
    modes = args.modes.split(",")
    res: dict[str, Any] = {
        "what": "fleet run, stacked rings (tools.stacked_rings), STA, lockstep, no report",
        "duration_s": args.duration,
        "broker": args.broker,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "runs": [],
    }
    if args.append and RESULTS.exists():
        res["runs"] = json.loads(RESULTS.read_text())["runs"]
    with tempfile.TemporaryDirectory(prefix="stack-scale-") as tmp:
        for _ in range(args.repeat):
            for n in sizes:
                for mode in modes:
                    r = one_run(n, mode, args.duration, args.broker, Path(tmp))
                    r["when"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
                    if args.label:
                        r["label"] = args.label
                    res["runs"].append(r)
                    print(
                        json.dumps(
                            {
                                k: r.get(k)
                                for k in (
                                    "vehicles",
                                    "mode",
                                    "sim_per_wall",
                                    "run_wall_s",
                                    "our_cores",
                                    "others_cores",
                                    "lockstep_timeouts",
                                    "e_m_last",
                                    "exit_code",
                                )
                            }
                        ),
                        flush=True,
                    )
                    RESULTS.parent.mkdir(parents=True, exist_ok=True)
                    others = sorted(
                        x["others_cores"] for x in res["runs"] if x.get("others_cores") is not None
                    )
                    res["others_cores_median"] = others[len(others) // 2] if others else None
                    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    plot(res)
    print(f"written to {RESULTS.relative_to(ROOT)}, plot {PLOT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
