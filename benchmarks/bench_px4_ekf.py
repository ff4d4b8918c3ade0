"""Benchmark: how far one real PX4 v1.16 SITL + SIH vehicle's EKF2 estimate is from SIH's truth
in a hover, per boot, with PX4's defaults or with EKF2 parameters set (the per-boot variation
behind the PX4 fleet tests; docs/px4-observations.md (n)).

Each boot: a fresh PX4 instance (in a private network namespace when `unshare -n` works), arm,
NAV_TAKEOFF, OFFBOARD position hold at 3 m; 5 s to settle, then 40 s recorded: the estimate
(GLOBAL_POSITION_INT, so the EKF's choice of local origin does not enter), the simulated GPS
(GPS_RAW_INT), the attitude estimate (ATTITUDE_QUATERNION) and SIH's truth
(HIL_STATE_QUATERNION), all stamped on receipt. Per boot: mean and sd of estimate − truth
(east, north, up), the same for the raw GPS with its lag-1 autocorrelation (white noise: ~0),
and the yaw error (mean, sd, mean per third of the record).

    .venv/bin/python benchmarks/bench_px4_ekf.py --boots 2 [--tag NAME] [--param NAME=VALUE ...]

Appends one JSON object per boot to benchmarks/results/px4-ekf-error.jsonl (load average before
and after included: PX4 runs in real time and the machine is shared).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fleet.px4 import (  # noqa: E402
    DEFAULT_ORIGIN,
    FLEET_PARAMS,
    NETNS_ENV,
    Px4Sih,
    Received,
    home_of,
    reexec_in_private_netns,
)
from tools.px4.flight import Flight, llh_to_enu  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "px4-ekf-error.jsonl"


def yaw_deg(w: float, x: float, y: float, z: float) -> float:
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def one_boot(params: dict[str, Any], settle_s: float = 5.0, record_s: float = 40.0) -> dict:
    rows: dict[str, list[tuple[float, ...]]] = {"est": [], "gps": [], "truth": [], "att": []}
    recording = False

    def on(link: str, r: Received) -> None:
        if not recording:
            return
        m, kind = r.msg, r.msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            rows["est"].append((r.t, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
        elif kind == "GPS_RAW_INT":
            rows["gps"].append((r.t, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
        elif kind == "HIL_STATE_QUATERNION":
            q = m.attitude_quaternion
            rows["truth"].append((r.t, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, yaw_deg(*q)))
        elif kind == "ATTITUDE_QUATERNION":
            rows["att"].append((r.t, yaw_deg(m.q1, m.q2, m.q3, m.q4)))

    load0 = [round(x, 2) for x in os.getloadavg()]
    lat, lon, alt = home_of(DEFAULT_ORIGIN, 0.0, 0.0)
    with Px4Sih(home=(lat, lon, alt), params=params, ready_timeout_s=90) as p:
        f = Flight(p, out=None, on_message=on)
        try:
            f.connect()
            f.takeoff_and_offboard(alt_m=3.0)
            f.pump(settle_s)
            recording = True
            f.pump(record_s)
        finally:
            f.close()
    res: dict[str, Any] = {"params": params, "load_before": load0}
    res["load_after"] = [round(x, 2) for x in os.getloadavg()]

    def enu(a: list[tuple[float, ...]]) -> np.ndarray:
        return np.array([llh_to_enu(r[1], r[2], r[3], DEFAULT_ORIGIN) for r in a])

    tt = np.array([r[0] for r in rows["truth"]])
    truth = enu(rows["truth"])
    for key in ("est", "gps"):
        t = np.array([r[0] for r in rows[key]])
        err = enu(rows[key]) - np.stack([np.interp(t, tt, truth[:, i]) for i in range(3)], 1)
        res[key] = {
            "n": len(t),
            "mean_enu_m": err.mean(0).round(3).tolist(),
            "sd_enu_m": err.std(0).round(3).tolist(),
        }
        if key == "gps":
            e = err[:, 0] - err[:, 0].mean()
            res[key]["lag1_autocorr_east"] = round(float(np.corrcoef(e[:-1], e[1:])[0, 1]), 3)
    ta = np.array([r[0] for r in rows["att"]])
    truth_yaw = np.array([r[4] for r in rows["truth"]])
    dy = (np.array([r[1] for r in rows["att"]]) - np.interp(ta, tt, truth_yaw) + 180) % 360 - 180
    n3 = len(dy) // 3
    res["yaw_err_deg"] = {
        "mean": round(float(dy.mean()), 2),
        "sd": round(float(dy.std()), 2),
        "thirds": [round(float(dy[i * n3 : (i + 1) * n3].mean()), 1) for i in range(3)],
    }
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boots", type=int, default=2)
    ap.add_argument("--tag", default="default", help="a name for this configuration")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    if not os.environ.get(NETNS_ENV):
        with contextlib.suppress(RuntimeError):  # no unshare(1): stay in this namespace
            reexec_in_private_netns()
    params: dict[str, Any] = dict(FLEET_PARAMS)
    for kv in args.param:
        k, v = kv.split("=", 1)
        params[k] = v
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(args.boots):
        r = {"tag": args.tag} | one_boot(params)
        print(json.dumps(r), flush=True)
        with args.out.open("a") as fh:
            fh.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
