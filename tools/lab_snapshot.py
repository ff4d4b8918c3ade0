"""Save or compare ``fleet lab`` results, to show that a change (a speed-up) leaves them alone.

    python tools/lab_snapshot.py save DIR     # run the cases, write DIR/<case>.npz
    python tools/lab_snapshot.py cmp DIR      # run them again, print the largest differences

Run ``save`` on the code before the change (e.g. a checkout of main on PYTHONPATH), ``cmp`` on
the code after it. Cases: paper10 (STA, PD, the paper's PD sign), noise with dropout, noise with
latency, the input-aware estimator, paper10-camera (quadrotor, disturbances), body-frame
attitude errors, small5. Prints per case the largest |difference| of the e_m series, positions
and commands, and the Table II figures and convergence time before and after.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["duration_s=30", "metric_window_s=[15,30]"]
CASES: dict[str, tuple[str, str, list[str]]] = {
    "paper10_sta": ("paper10.yaml", "sta", []),
    "paper10_pd": ("paper10.yaml", "pd", []),
    "paper10_pd_paper_sign": ("paper10.yaml", "pd-paper", []),
    "noise_dropout": ("paper10.yaml", "sta", ["sensors.noise_deg=0.2", "sensors.dropout=0.1"]),
    "noise_latency": ("paper10.yaml", "pd", ["sensors.noise_deg=0.2", "sensors.latency_s=0.03"]),
    "input_kalman": (
        "paper10.yaml",
        "sta",
        ["estimator.kind=input_kalman", "sensors.noise_deg=0.2"],
    ),
    "camera": ("paper10-camera.yaml", "sta", []),
    "body_frame": (
        "paper10.yaml",
        "sta",
        [
            "sensors.frame=body",
            "sensors.attitude_bias_deg=[1.0,0.5,0.0]",
            "sensors.attitude_noise_deg=0.1",
        ],
    ),
    "small5": ("small5.yaml", "pd", []),
}


def _run(name: str) -> dict[str, np.ndarray]:
    from fleet.lab import paper_sign_pd, simulate
    from formation.scenario import load_scenario

    cfg, kind, sets = CASES[name]
    full = name.startswith("paper10_") or name == "small5"
    sc = load_scenario(ROOT / "configs" / cfg, sets if full else [*sets, *SHORT])
    if kind == "pd-paper":
        r = simulate(sc, "pd", controller_factory=paper_sign_pd(sc))
    else:
        r = simulate(sc, kind)
    s = r.summary
    conv = np.nan if s.t_converge_s is None else s.t_converge_s
    return {
        "e_m": r.e_m,
        "pos": r.positions_m,
        "u": r.accel_cmd_m_s2,
        "table": np.array([s.table_ii["min"], s.table_ii["median"], s.table_ii["max"], conv]),
        "counts": np.array([r.saturated_steps, r.stale_steps, int(r.diverged)]),
    }


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v.tolist()) + "]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("mode", choices=["save", "cmp"])
    ap.add_argument("dir", type=Path)
    ap.add_argument("cases", nargs="*", default=list(CASES))
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    worst = 0.0
    for name in args.cases:
        got = _run(name)
        path = args.dir / f"{name}.npz"
        if args.mode == "save":
            np.savez(path, **got)  # type: ignore[arg-type]
            print(f"{name:22s} saved: Table II min/median/max, t_conv {_fmt(got['table'])}")
            continue
        ref = np.load(path)
        diffs = []
        for key in ("e_m", "pos", "u"):
            a, b = got[key], ref[key]
            if a.shape != b.shape:
                print(f"{name:22s} {key}: shape {a.shape} != {b.shape}")
                worst = np.inf
                continue
            d = float(np.nanmax(np.abs(a - b))) if a.size else 0.0
            diffs.append(f"{key} {d:.1e}")
            worst = max(worst, d) if key == "e_m" else worst
        same_counts = np.array_equal(got["counts"], ref["counts"])
        d_table = float(np.nanmax(np.abs(got["table"] - ref["table"])))
        print(
            f"{name:22s} max|diff| {', '.join(diffs)}; counts {'same' if same_counts else 'DIFFER'}"
            f"\n{'':22s} Table II min/median/max, t_conv: {_fmt(ref['table'])} -> "
            f"{_fmt(got['table'])} (max|diff| {d_table:.1e})"
        )
        if not same_counts:
            worst = np.inf
    if args.mode == "cmp":
        print(f"largest e_m difference: {worst:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
