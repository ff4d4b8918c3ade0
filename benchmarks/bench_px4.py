"""Benchmark: a formation flown on real PX4 v1.16 SITL + SIH (`fleet run --autopilot px4-sih`)
next to the same scenario on the shim, with the numbers README's "Flying real PX4" quotes.

For each run: e_m over the second half of the flight (min/median/max), the leader floor (the e_m the
leaders' true geometry allows: on PX4 they fly their EKF estimate), the time to e_m < 0.05,
the minimum separation, the hold before the start (PX4's estimate and SIH's truth against the
initial positions, RMS) and the start after t0, the wall time and the machine's load.

    .venv/bin/python benchmarks/bench_px4.py --px4 ../shared/px4
        [--scenario configs/small5-px4.yaml] [--runs 3] [--duration 40] [--hold 20] [--no-shim]
        [--fleet-args '--companions-per-process 10']

The shim flies the file twice: as it is, and with the shim's PX4-calibrated profile fitted to
PX4 with the scenario's EKF2 settings (PX4's defaults, or conditions/px4-sih-ekf.yaml's when the
scenario sets those: conditions/px4-sih-ekf-profile.yaml).

Writes benchmarks/results/px4-<scenario name>.json. Each PX4 run goes into a private network
namespace when `unshare -n` works, so that nothing else on the machine shares PX4's ports.
Real time: a loaded machine delays PX4 and the companions alike; the load is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleet.px4 import default_px4_dir, netns_prefix  # noqa: E402
from formation.scenario import load_scenario  # noqa: E402

FLEET = [sys.executable, "-c", "import sys; from fleet.cli import main; sys.exit(main())"]


def time_below(out: Path, level: float) -> float | None:
    """First formation time after which e_m stays below ``level`` (from the truth record)."""
    from fleet.metrics import e_m_series

    sc = load_scenario(out / "scenario.yaml")
    truth = np.load(out / "sta" / "truth.npz")
    run = json.loads((out / "sta" / "run.json").read_text())
    ids = [int(i) for i in truth["ids"]]
    t = np.asarray(truth["t_s"], dtype=float) - float(run["t0_s"])
    keep = t >= 0
    pos = np.asarray(truth["pos_enu_m"], dtype=float)[keep][:, [ids.index(i) for i in sc.ids]]
    em = e_m_series(pos, sc.row_edges(), sc.desired_edge_bearings(), len(sc.follower_ids))
    above = np.nonzero(em >= level)[0]
    if above.size == 0:
        return 0.0
    if above[-1] == len(em) - 1:
        return None
    return float(t[keep][above[-1] + 1])


#: the shim's PX4-calibrated profile (PX4 SIH's measured response and EKF-like estimate error),
#: flown on the same scenario file for comparison with the real binary: fitted to PX4 with its
#: default EKF2 settings, and to PX4 with conditions/px4-sih-ekf.yaml's (EKF2 told SIH's IMU
#: noise), which a scenario that sets those parameters is compared with
PROFILE = ("--set", "dynamics={kind: px4_sih}", "--set", "estimate_noise={kind: ekf}")
PROFILE_SIH_EKF = ("--conditions", "configs/conditions/px4-sih-ekf-profile.yaml")
SIH_EKF_PARAMS = {"EKF2_ACC_NOISE": 1.0, "EKF2_GYR_NOISE": 0.1}


def profile_for(px4_params: dict[str, Any]) -> tuple[str, ...]:
    """The shim profile fitted to PX4 with these EKF2 settings (px4-sih-ekf's or the defaults)."""
    if all(px4_params.get(k) == v for k, v in SIH_EKF_PARAMS.items()):
        return PROFILE_SIH_EKF
    return PROFILE


def one_run(
    args: argparse.Namespace, autopilot: str, out: Path, extra: tuple[str, ...] = ()
) -> dict[str, Any]:
    """One ``fleet run`` of the scenario; ``extra``: further ``fleet run`` arguments."""
    cmd = [*FLEET, "run", args.scenario, "--controller", "sta", "--no-lab", "--out", str(out)]
    cmd += ["--duration", str(args.duration), "--hold-before-start", str(args.hold)]
    cmd += ["--set", f"metric_window_s=[{args.duration / 2:g}, {args.duration:g}]"]
    cmd += shlex.split(args.fleet_args) + list(extra)
    if autopilot == "px4-sih":
        cmd = [*netns_prefix(), *cmd, "--autopilot", "px4-sih", "--px4", str(args.px4)]
        cmd += ["--px4-boot-stagger", str(args.stagger)]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd, cwd=ROOT, capture_output=True, text=True, timeout=3600, stdin=subprocess.DEVNULL
    )
    wall = time.perf_counter() - t0
    res: dict[str, Any] = {
        "autopilot": autopilot,
        "set": list(extra),
        "exit_code": proc.returncode,
        "wall_s": round(wall, 1),
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }
    sp = out / "summary.json"
    if not sp.exists():
        res["error"] = proc.stderr[-2000:]
        return res
    return res | summarise(out)


def e_m_at_start(out: Path) -> float:
    """Median e_m over the first second of the formation (from the truth record)."""
    from fleet.metrics import e_m_series

    sc = load_scenario(out / "scenario.yaml")
    truth = np.load(out / "sta" / "truth.npz")
    run = json.loads((out / "sta" / "run.json").read_text())
    ids = [int(i) for i in truth["ids"]]
    t = np.asarray(truth["t_s"], dtype=float) - float(run["t0_s"])
    pos = np.asarray(truth["pos_enu_m"], dtype=float)[:, [ids.index(i) for i in sc.ids]]
    em = e_m_series(pos, sc.row_edges(), sc.desired_edge_bearings(), len(sc.follower_ids))
    return float(np.median(em[(t >= 0.0) & (t <= 1.0)]))


def stream_gaps(out: Path) -> tuple[float, float]:
    """The fleet's truth/bearing stream during the formation: its longest gap [s] and the time
    lost in gaps longer than 0.1 s (50 Hz when the machine keeps up). Seen: 0.5-1.9 s of 30 s
    in runs that converged, 2.4-4.6 s in ones an overloaded machine spoiled."""
    truth = np.load(out / "sta" / "truth.npz")
    run = json.loads((out / "sta" / "run.json").read_text())
    t = np.asarray(truth["t_s"], dtype=float) - float(run["t0_s"])
    dt = np.diff(np.sort(t[(t >= 0.0) & (t <= float(run.get("duration_s") or 1e9))]))
    if not dt.size:
        return float("nan"), float("nan")
    return float(dt.max()), float(dt[dt > 0.1].sum())


def summarise(out: Path) -> dict[str, Any]:
    """The figures of one `fleet run` directory (STA) that README and the tests quote."""
    s = json.loads((out / "summary.json").read_text())
    sta = s.get("sta", {})
    hold = s.get("stack", {}).get("sta", {}).get("hold") or {}
    per = hold.get("vehicles") or {}
    return {
        "status": s["flights"]["sta"]["text"] or s["flights"]["sta"]["status"],
        "window_s": s["flights"]["sta"]["metric_window_s"],
        "table_ii": sta.get("table_ii"),
        "leader_floor": s.get("leader_floor", {}).get("sta"),
        "min_separation_m": sta.get("min_separation_m"),
        "pos_err_final_m": sta.get("pos_err_final_m"),
        "t_below_0.05_s": time_below(out, 0.05) if sta else None,
        "hold_held_s": hold.get("held_s"),
        "hold_est_rms_m": hold.get("est_rms_m"),
        "hold_truth_rms_m": hold.get("truth_rms_m"),
        "hold_est_rms_max_m": max((v["est_rms_m"] for v in per.values()), default=None),
        "hold_truth_rms_max_m": max((v["truth_rms_m"] for v in per.values()), default=None),
        "start_lag_s": hold.get("start_lag_s"),
        "prestart_min_separation_m": hold.get("min_separation_m"),
        "prestart_min_separation_ids": hold.get("min_separation_ids"),
        "prestart_min_separation_t_s": hold.get("min_separation_t_s"),
        "e_m_start": e_m_at_start(out) if sta else None,
        "stream_gap_max_s": stream_gaps(out)[0] if sta else None,
        "stream_stalled_s": stream_gaps(out)[1] if sta else None,
        "failed": s.get("failed", {}).get("sta"),
        # bearing frames refused as too old on arrival, and the accepted frames' age (utc)
        "rejected": s.get("stack", {}).get("sta", {}).get("rejected"),
        "frame_age_ms": s.get("stack", {}).get("sta", {}).get("frame_age_ms"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4", type=Path, default=default_px4_dir(), help="PX4 SITL directory")
    ap.add_argument("--scenario", default="configs/small5-px4.yaml")
    ap.add_argument("--runs", type=int, default=3, help="PX4 runs (each boots fresh EKFs)")
    ap.add_argument("--duration", type=float, default=40.0, help="formation seconds per run")
    ap.add_argument("--hold", type=float, default=20.0, help="--hold-before-start seconds")
    ap.add_argument("--stagger", type=float, default=2.0, help="--px4-boot-stagger seconds")
    ap.add_argument(
        "--no-shim",
        action="store_true",
        help="leave out the shim comparison runs (the file as is, and the px4_sih profile)",
    )
    ap.add_argument("--json", type=Path, default=None, help="results file")
    ap.add_argument(
        "--fleet-args",
        default="",
        metavar="ARGS",
        help="more `fleet run` arguments for every run, e.g. '--companions-per-process 10'",
    )
    ap.add_argument(
        "--adopt",
        type=Path,
        default=None,
        metavar="JSONL",
        help="fly nothing: summarise PX4 runs already flown with this benchmark's command line, "
        "one JSON object per line with out (the --out directory), rc, wall_s, load0, load1 and "
        "optionally set (the --set/--conditions arguments flown)",
    )
    args = ap.parse_args()
    sc = load_scenario(ROOT / args.scenario)
    dest = args.json or ROOT / "benchmarks" / "results" / f"px4-{sc.name}.json"
    runs: list[dict[str, Any]] = []
    if args.adopt is not None:
        for line in args.adopt.read_text().splitlines():
            a = json.loads(line)
            r: dict[str, Any] = {"autopilot": "px4-sih", "set": a.get("set", [])}
            r["exit_code"] = a["rc"]
            r |= {"wall_s": a["wall_s"], "load_before": [float(x) for x in a["load0"].split()]}
            r["load_after"] = [float(x) for x in a["load1"].split()]
            out = Path(a["out"])
            runs.append(r | summarise(out) if (out / "summary.json").exists() else r)
    with tempfile.TemporaryDirectory(prefix="bench-px4-") as tmp:
        profile = profile_for(dict(sc.px4_params))
        shim: list[tuple[str, tuple[str, ...]]] = [("sitl-shim", ()), ("sitl-shim", profile)]
        plan = ([] if args.no_shim else shim) + [("px4-sih", ())] * args.runs
        if args.adopt is not None:
            plan = []
        for i, (autopilot, sets) in enumerate(plan):
            what = f"{autopilot} {' '.join(sets)}".strip()
            print(f"== run {i + 1}/{len(plan)}: {sc.name} on {what}", flush=True)
            r = one_run(args, autopilot, Path(tmp) / f"run{i}", sets)
            print(json.dumps(r), flush=True)
            runs.append(r)
    px4 = [r for r in runs if r["autopilot"] == "px4-sih" and r.get("table_ii")]
    agg: dict[str, Any] = {}
    if px4:
        med = [r["table_ii"]["median"] for r in px4]
        agg = {
            "runs_with_results": len(px4),
            "median_e_m": [round(min(med), 4), round(max(med), 4)],
            "leader_floor_median": [
                round(min(r["leader_floor"]["median"] for r in px4), 4),
                round(max(r["leader_floor"]["median"] for r in px4), 4),
            ],
            "min_separation_m": round(min(r["min_separation_m"] for r in px4), 3),
            "hold_truth_rms_m": [
                round(min(r["hold_truth_rms_m"] for r in px4), 3),
                round(max(r["hold_truth_rms_m"] for r in px4), 3),
            ],
            "diverged_or_failed": sum(1 for r in px4 if r.get("failed")),
            "prestart_min_separation_m": round(
                min(r.get("prestart_min_separation_m") or np.inf for r in px4), 3
            ),
            "hold_est_rms_m": [
                round(min(r["hold_est_rms_m"] for r in px4), 3),
                round(max(r["hold_est_rms_m"] for r in px4), 3),
            ],
            "median_above_floor": [
                round(min(r["table_ii"]["median"] - r["leader_floor"]["median"] for r in px4), 4),
                round(max(r["table_ii"]["median"] - r["leader_floor"]["median"] for r in px4), 4),
            ],
            "median_over_start": [
                round(min(r["table_ii"]["median"] / r["e_m_start"] for r in px4), 3),
                round(max(r["table_ii"]["median"] / r["e_m_start"] for r in px4), 3),
            ],
        }
    result = {
        "scenario": args.scenario,
        "duration_s": args.duration,
        "hold_before_start_s": args.hold,
        "px4": str(args.px4),
        "cpus": os.cpu_count(),
        "runs": runs,
        "px4_summary": agg,
    }
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {dest}")
    return 0 if px4 or (args.runs == 0 and any(r.get("table_ii") for r in runs)) else 1


if __name__ == "__main__":
    sys.exit(main())
