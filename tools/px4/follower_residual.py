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

``--recording REC`` does the same for the ``accel_replay`` segments of a
``tools/px4/record_responses.py`` recording (followers' commands flown open loop on one PX4,
without the formation's feedback or its load) and beside each flies the same commands through
``--profile``'s ``px4_sih`` plant (``--seeds`` vehicles): what PX4 does with those commands
that the plant does not, measured the same way on both.

    tools/px4/follower_residual.py --recording /tmp/replay.npz \
        --profile configs/conditions/px4-sih-ekf-profile.yaml
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # --recording's imports

FloatArray = NDArray[np.float64]
DT_S = 0.02
#: the grid of (lag, dead time) ``fit_plant`` searches [s]
GRID_TAUS_S = (0.02, 0.035, 0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2)
GRID_DELAYS_S = tuple(round(0.02 * k, 2) for k in range(11))


def _find(run: Path, name: str) -> Path:
    hits = sorted(run.rglob(name))
    if not hits:
        raise SystemExit(f"{run}: no {name} (not a fleet run directory?)")
    return hits[0]


@dataclass(frozen=True)
class Plant:
    """The plant the residual is measured against: each horizontal command ``delay_s`` later
    through a first-order lag ``tau_s``, less ``drag_per_s`` times the velocity (``px4_sih``'s
    horizontal response without its errors)."""

    tau_s: float = 0.175
    drag_per_s: float = 0.985
    delay_s: float = 0.0

    @classmethod
    def of(cls, profile: Path) -> Plant:
        """A profile's (condition preset's) ``px4_sih`` plant."""
        from tools.px4.fit_profile import profile_from_conditions

        p, _ = profile_from_conditions(profile)
        return cls(p.tau_xy_s, p.drag_per_s, p.delay_xy_s)


def unexplained_rms(
    tt: FloatArray,
    vel: FloatArray,
    tc: FloatArray,
    ac: FloatArray,
    plant: Plant = Plant(),
    window_s: float = 0.5,
) -> list[float]:
    """[E, N] RMS [m/s²] of the true acceleration that commands ``ac`` (E, N at times ``tc``,
    held between them) through ``plant``, given the true velocity ``vel`` (E, N at ``tt``),
    do not explain, over windows of ``window_s``."""
    from tools.px4.fit_profile import first_order_lag
    from tools.px4.record_responses import held

    n = max(1, round(window_s / DT_S))
    g = np.arange(tt[0], tt[-1], DT_S)
    vg = np.stack([np.interp(g, tt, vel[:, i]) for i in range(2)], axis=1)
    cg = ac[held(tc + plant.delay_s, g)]
    h = np.stack(
        [first_order_lag(cg[:, i], float(cg[0, i]), plant.tau_s, DT_S) for i in range(2)], axis=1
    )
    pred = np.cumsum(h - plant.drag_per_s * vg, axis=0) * DT_S
    r = ((vg[n:] - vg[:-n]) - (pred[n:] - pred[:-n])) / window_s
    return [float(x) for x in np.sqrt(np.mean(r**2, axis=0))]


def follower_residuals(
    run: Path, plant: Plant = Plant(), window_s: float = 0.5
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
        out[v] = unexplained_rms(tt, vel, tc, ac, plant, window_s)
    return out


@dataclass(frozen=True)
class ReplaySegment:
    """One accel_replay segment of a recording: truth time and ENU velocity, the commands'
    times and ENU accelerations (PX4 boot s), and the segment's meta."""

    run: int
    meta: dict[str, Any]
    t_truth: FloatArray
    vel: FloatArray
    t_cmd: FloatArray
    acc: FloatArray


def replay_segments(recording: Path) -> list[ReplaySegment]:
    """The recording's accel_replay segments that were flown to their end."""
    from tools.px4.record_responses import _seg, load

    meta, runs = load(recording)
    out = []
    for run_meta, d in zip(meta["runs"], runs, strict=True):
        for seg in run_meta["segments"]:
            if seg["name"] != "accel_replay" or seg.get("aborted"):
                continue
            tt, tr = _seg(d, "truth", seg["t_start"], seg["t_end"])
            ts, sp = _seg(d, "setpoints", seg["t_start"], seg["t_end"])
            # setpoint columns: type_mask, pos, vel, acc (ENU)
            vel, acc = tr[:, 3:6].astype(float), sp[:, 7:10].astype(float)
            out.append(ReplaySegment(int(run_meta["run"]), seg, tt, vel, ts, acc))
    return out


def replay_residuals(
    recording: Path,
    profile: Path,
    seeds: int = 8,
    plant: Plant | None = None,
    window_s: float = 0.5,
) -> list[dict[str, Any]]:
    """Per ``accel_replay`` segment of a recording: its source, PX4's [E, N] unexplained RMS,
    the profile's (median over ``seeds`` vehicles flown with the same commands) and the
    commands' RMS, both against ``plant`` (default: the profile's)."""
    from tools.px4.fit_profile import fly, profile_from_conditions
    from tools.px4.record_responses import held

    params, _ = profile_from_conditions(profile)
    plant = plant or Plant.of(profile)
    rows: list[dict[str, Any]] = []
    for sg in replay_segments(recording):
        t0 = float(sg.meta["t_start"])
        px4 = unexplained_rms(sg.t_truth, sg.vel[:, :2], sg.t_cmd, sg.acc[:, :2], plant, window_s)
        rel, acc = sg.t_cmd - t0, sg.acc
        dur = float(sg.t_truth[-1] - t0)
        grid = list(np.arange(0.0, dur, DT_S))

        def accel(
            t: float, rel: FloatArray = rel, acc: FloatArray = acc
        ) -> tuple[float, float, float]:
            k = int(held(rel, t))
            return (float(acc[k, 0]), float(acc[k, 1]), float(acc[k, 2]))

        prof = []
        for k in range(seeds):
            got = fly(params, 1000 + k, accel, dur, sg.meta["truth_v_enu_at_start"], 0.01, grid)
            ts_ = np.array(sorted(got))
            vel = np.array([got[x][1][:2] for x in sorted(got)])
            prof.append(unexplained_rms(ts_, vel, rel, acc[:, :2], plant, window_s))
        rep = sg.meta.get("replay") or {}
        rows.append(
            {
                "run": sg.run,
                "source": rep.get("source"),
                "id": rep.get("id"),
                "px4": px4,
                "profile": [float(x) for x in np.median(np.array(prof), axis=0)],
                "cmd_rms": [float(x) for x in np.sqrt(np.mean(acc[:, :2] ** 2, axis=0))],
            }
        )
    return rows


def fit_plant(
    recording: Path,
    taus: Sequence[float] = GRID_TAUS_S,
    delays: Sequence[float] = GRID_DELAYS_S,
    drag_per_s: float = 0.985,
    window_s: float = 0.5,
) -> tuple[Plant, dict[tuple[float, float], float]]:
    """The (lag, delay) of the grid under which PX4's replayed commands leave the least
    unexplained acceleration (mean over segments and axes), and every grid point's figure."""
    segs = replay_segments(recording)
    if not segs:
        raise SystemExit(f"{recording}: no accel_replay segment")
    table: dict[tuple[float, float], float] = {}
    for tau in taus:
        for d in delays:
            plant = Plant(tau, drag_per_s, d)
            table[(tau, d)] = float(
                np.mean(
                    [
                        unexplained_rms(
                            g.t_truth, g.vel[:, :2], g.t_cmd, g.acc[:, :2], plant, window_s
                        )
                        for g in segs
                    ]
                )
            )
    tau, d = min(table, key=lambda k: table[k])
    return Plant(tau, drag_per_s, d), table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("runs", nargs="*", type=Path, help="fleet run --out directories")
    ap.add_argument(
        "--recording", type=Path, default=None, help="a recording with accel_replay segments"
    )
    ap.add_argument(
        "--profile",
        type=Path,
        default=Path("configs/conditions/px4-sih-ekf-profile.yaml"),
        help="--recording: the profile whose plant flies the same commands",
    )
    ap.add_argument("--seeds", type=int, default=8, help="--recording: profile vehicles")
    ap.add_argument("--tau", type=float, default=None, help="the plant's lag [s] (profile's)")
    ap.add_argument("--drag", type=float, default=None, help="the plant's drag [1/s] (profile's)")
    ap.add_argument(
        "--delay", type=float, default=None, help="the plant's dead time [s] (profile's)"
    )
    ap.add_argument("--window", type=float, default=0.5, help="velocity-change window [s]")
    ap.add_argument(
        "--fit",
        action="store_true",
        help="--recording: the lag and dead time (a grid) that explain PX4's answer best",
    )
    args = ap.parse_args(argv)
    if not args.runs and args.recording is None:
        ap.error("give fleet run directories or --recording")
    if args.fit and args.recording is None:
        ap.error("--fit needs --recording (a recording with accel_replay segments)")
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    base = Plant.of(args.profile)
    plant = Plant(
        base.tau_s if args.tau is None else args.tau,
        base.drag_per_s if args.drag is None else args.drag,
        base.delay_s if args.delay is None else args.delay,
    )
    print(
        f"plant: lag {plant.tau_s:g} s, dead time {plant.delay_s:g} s, drag "
        f"{plant.drag_per_s:g} /s",
        file=sys.stderr,
    )
    if args.recording is not None and args.fit:
        taus, delays = GRID_TAUS_S, GRID_DELAYS_S
        best, table = fit_plant(args.recording, taus, delays, plant.drag_per_s, args.window)
        print("unexplained RMS [m/s²], mean of segments and axes; rows lag [s], columns delay [s]")
        print("lag   " + " ".join(f"{d:6.2f}" for d in delays))
        for tau in taus:
            print(f"{tau:5.3f} " + " ".join(f"{table[(tau, d)]:6.3f}" for d in delays))
        print(f"best: lag {best.tau_s:g} s, dead time {best.delay_s:g} s")
        return 0
    if args.recording is not None:
        rows = replay_residuals(args.recording, args.profile, args.seeds, plant, args.window)
        if not rows:
            print(f"{args.recording}: no accel_replay segment flown to its end", file=sys.stderr)
            return 1
        for r in rows:
            print(
                f"run {r['run']} {r['source']}:{r['id']}: commands RMS E {r['cmd_rms'][0]:.2f} "
                f"N {r['cmd_rms'][1]:.2f}; unexplained RMS PX4 E {r['px4'][0]:.3f} "
                f"N {r['px4'][1]:.3f}, profile E {r['profile'][0]:.3f} N {r['profile'][1]:.3f} m/s²"
            )
    for run in args.runs:
        res = follower_residuals(run, plant, args.window)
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
