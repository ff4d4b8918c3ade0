"""Benchmark: PX4 scenarios flown on the shim with a PX4-calibrated profile, several seeds, in
lockstep, with the figures README's "The shim beside PX4" table quotes beside the PX4 runs of
the same files (benchmarks/bench_px4.py).

Each run is ``fleet run SCENARIO --controller sta --no-lab --duration D --hold-before-start H
--set metric_window_s=[W, D] --set seed=S --conditions PROFILE``, flown as bench_px4.py flies
the PX4 runs (the same D, H and window), and summarised by bench_px4.summarise (e_m, leader
floor, hold in estimate and truth, separations).

    .venv/bin/python benchmarks/bench_shim_profile.py \\
        [--profile configs/conditions/px4-sih-ekf-profile.yaml] [--seeds 1-6 (the default)] \\
        [--flight paper10-px4-wide:40:20:20 --flight small5-px4-wide:30:10:15]

Writes benchmarks/results/shim-px4-sih-ekf-profile.json (--json). Lockstep, but a seed does
not rerun bit for bit: with lagged dynamics the take-off and the hold before the start depend on
the wall clock (the tick a vehicle enters OFFBOARD), and t0 follows the fleet's readiness plus
the hold. Two runs of paper10-px4-wide seeds 1-4 gave e_m medians 0.0393 / 0.0389, 0.0413 /
0.0414, 0.0546 / 0.0510 and 0.0479 / 0.0483, so read the figures as a spread over seeds and
reruns, as the PX4 boots are.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_px4 import FLEET, summarise  # noqa: E402

DEFAULT_FLIGHTS = ("paper10-px4-wide:40:20:20", "small5-px4-wide:30:10:15")


def seeds_arg(text: str) -> list[int]:
    """``1-6`` or ``1,3,5``."""
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-", 1))
            return list(range(a, b + 1))
        return [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds: {text!r} is not like 1-6 or 1,3,5") from None


def flight_arg(text: str) -> tuple[str, float, float, float]:
    """``NAME:DURATION:HOLD:WINDOW_START`` (configs/NAME.yaml)."""
    try:
        name, d, h, w = text.split(":")
        return name, float(d), float(h), float(w)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--flight: {text!r} is not NAME:DURATION:HOLD:WINDOW_START"
        ) from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--profile", type=Path, default=Path("configs/conditions/px4-sih-ekf-profile.yaml")
    )
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("1-6"))
    ap.add_argument(
        "--flight",
        type=flight_arg,
        action="append",
        default=None,
        help=f"NAME:DURATION:HOLD:WINDOW_START, repeatable (default {' '.join(DEFAULT_FLIGHTS)})",
    )
    ap.add_argument(
        "--json", type=Path, default=ROOT / "benchmarks/results/shim-px4-sih-ekf-profile.json"
    )
    args = ap.parse_args(argv)
    flights = args.flight or [flight_arg(f) for f in DEFAULT_FLIGHTS]
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-shim-profile-") as tmp:
        for name, dur, hold, w0 in flights:
            for seed in args.seeds:
                out = Path(tmp) / f"{name}-s{seed}"
                cmd = [*FLEET, "run", f"configs/{name}.yaml", "--controller", "sta", "--no-lab"]
                cmd += ["--duration", f"{dur:g}", "--hold-before-start", f"{hold:g}"]
                cmd += ["--set", f"metric_window_s=[{w0:g}, {dur:g}]", "--set", f"seed={seed}"]
                cmd += ["--conditions", str(args.profile), "--out", str(out)]
                print(f"== {name} seed {seed}", flush=True)
                t0 = time.perf_counter()
                proc = subprocess.run(
                    cmd,
                    cwd=ROOT,
                    capture_output=True,
                    text=True,
                    timeout=1800,
                    stdin=subprocess.DEVNULL,
                )
                r: dict[str, Any] = {"scenario": name, "seed": seed, "exit_code": proc.returncode}
                r["wall_s"] = round(time.perf_counter() - t0, 1)
                if (out / "summary.json").exists():
                    r |= summarise(out)
                else:
                    r["error"] = proc.stderr[-2000:]
                t = r.get("table_ii") or {}
                print(
                    f"   rc {proc.returncode}, e_m median {t.get('median', float('nan')):.4f}, "
                    f"hold truth {r.get('hold_truth_rms_m') or float('nan'):.3f} m",
                    flush=True,
                )
                runs.append(r)
    summary: dict[str, Any] = {}
    for name, *_ in flights:
        ok = [r for r in runs if r["scenario"] == name and r.get("table_ii")]
        if not ok:
            continue
        med = [r["table_ii"]["median"] for r in ok]
        summary[name] = {
            "seeds": len(ok),
            "median_e_m": [round(min(med), 4), round(max(med), 4)],
            "median_e_m_mean": round(sum(med) / len(med), 4),
            "leader_floor_median": [
                round(min(r["leader_floor"]["median"] for r in ok), 4),
                round(max(r["leader_floor"]["median"] for r in ok), 4),
            ],
            "hold_truth_rms_m": [
                round(min(r["hold_truth_rms_m"] for r in ok), 3),
                round(max(r["hold_truth_rms_m"] for r in ok), 3),
            ],
            "hold_est_rms_m": [
                round(min(r["hold_est_rms_m"] for r in ok), 3),
                round(max(r["hold_est_rms_m"] for r in ok), 3),
            ],
            "min_separation_m": round(min(r["min_separation_m"] for r in ok), 3),
        }
    doc = {
        "what": f"PX4 scenarios on the shim with {args.profile} (lockstep, STA), beside the PX4 "
        "runs of the same files (benchmarks/bench_px4.py)",
        "command": " ".join(sys.argv),
        "date": datetime.date.today().isoformat(),
        "cpus": os.cpu_count(),
        "summary": summary,
        "runs": runs,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(doc, indent=1))
    print(json.dumps(summary, indent=1))
    return 0 if all(r.get("table_ii") for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
