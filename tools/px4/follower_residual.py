#!/usr/bin/env python3
"""How much of each follower's true acceleration in a flown formation the shim's ``px4_sih``
plant model does not explain: the disturbance an acceleration-controlled follower really met.

For every follower of a ``fleet run`` directory (shim or ``--autopilot px4-sih``), over the
formation from t0 + 5 s: the companion's acceleration commands (its record, held between
frames) through the profile's first-order lag ``--tau`` minus the drag ``--drag`` times the
true velocity predict the true velocity change over each ``--window`` s; the rest, divided by the
window, is the unexplained acceleration. Its RMS per horizontal axis (E, N) is printed per run:
median and range over the followers. On the shim's ``px4_sih`` it is the profile's own tilt
error (~0.1 m/s² per axis); on PX4 it is whatever PX4 did that the profile does not model.

    tools/px4/follower_residual.py out/RUN [out/RUN2 ...] [--tau 0.175] [--drag 0.985]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
DT_S = 0.02


def _find(run: Path, name: str) -> Path:
    hits = sorted(run.rglob(name))
    if not hits:
        raise SystemExit(f"{run}: no {name} (not a fleet run directory?)")
    return hits[0]


def follower_residuals(
    run: Path, tau_s: float = 0.175, drag_per_s: float = 0.985, window_s: float = 0.5
) -> dict[int, list[float]]:
    """{follower id: [E, N] RMS of the unexplained acceleration, m/s²} of one run."""
    truth = np.load(_find(run, "truth.npz"), allow_pickle=True)
    meta = json.loads((_find(run, "run.json")).read_text())
    t0 = float(meta["t0_s"])
    t = np.asarray(truth["t_s"], dtype=float)
    ids = [int(i) for i in truth["ids"]]
    sc = json.loads(str(truth["meta_json"])) if "meta_json" in truth else {}
    roles = sc.get("roles") or {}
    out: dict[int, list[float]] = {}
    n = max(1, round(window_s / DT_S))
    lag = 1.0 - np.exp(-DT_S / tau_s)
    for v in ids:
        if roles and roles.get(str(v)) != "follower":
            continue
        rec = run.rglob(f"companion-{v}.npz")
        path = next(rec, None)
        if path is None:
            continue
        c = np.load(path, allow_pickle=True)
        tc, ac = np.asarray(c["t_s"], float), np.asarray(c["accel_cmd_enu"], float)[:, :2]
        ok = np.isfinite(ac).all(axis=1)
        tc, ac = tc[ok], ac[ok]
        m = (t >= t0 + 5.0) & np.isfinite(t)
        if m.sum() < 100 or len(tc) < 100:
            continue
        tt, vel = t[m], np.asarray(truth["vel_enu_m_s"], float)[m, ids.index(v), :2]
        g = np.arange(tt[0], tt[-1], DT_S)
        vg = np.stack([np.interp(g, tt, vel[:, i]) for i in range(2)], axis=1)
        cg = ac[np.clip(np.searchsorted(tc, g, side="right") - 1, 0, len(tc) - 1)]
        h = np.zeros_like(cg)
        h[0] = cg[0]
        for k in range(1, len(g)):
            h[k] = h[k - 1] + lag * (cg[k] - h[k - 1])
        pred = np.cumsum(h - drag_per_s * vg, axis=0) * DT_S
        r = ((vg[n:] - vg[:-n]) - (pred[n:] - pred[:-n])) / window_s
        out[v] = [float(x) for x in np.sqrt(np.mean(r**2, axis=0))]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("runs", nargs="+", type=Path, help="fleet run --out directories")
    ap.add_argument("--tau", type=float, default=0.175, help="the plant's lag [s] (profile's)")
    ap.add_argument("--drag", type=float, default=0.985, help="the plant's drag [1/s]")
    ap.add_argument("--window", type=float, default=0.5, help="velocity-change window [s]")
    args = ap.parse_args(argv)
    for run in args.runs:
        res = follower_residuals(run, args.tau, args.drag, args.window)
        if not res:
            print(f"{run}: no follower with a formation record", file=sys.stderr)
            continue
        a = np.array(list(res.values()))
        med, lo, hi = np.median(a, axis=0), a.min(axis=0), a.max(axis=0)
        print(
            f"{run}: {len(res)} followers, unexplained acceleration RMS E {med[0]:.3f} "
            f"({lo[0]:.3f}–{hi[0]:.3f}), N {med[1]:.3f} ({lo[1]:.3f}–{hi[1]:.3f}) m/s²"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
