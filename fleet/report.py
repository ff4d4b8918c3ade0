"""``fleet report DIR``: metrics, plots and a one-page report of a ``fleet run`` directory.

Inputs (see docs/interfaces.md): ``DIR/scenario.yaml`` (the scenario as flown), and per
controller ``DIR/<ctrl>/truth.npz`` (the shim's ground truth; without it, the records of shim
partitions ``truth.<ids>.npz``, merged by ``sitl_shim.record.merge_partitions``),
``DIR/<ctrl>/companion-<id>.npz``
(flight records) and ``DIR/<ctrl>/run.json`` (the launcher's outcome, with ``t0_s``).

Formation time is shim time minus ``t0_s`` (from run.json, else from the companions' records);
the metrics are ``fleet.metrics.summarize`` over formation time in ``[0, duration]``, exactly
as ``fleet lab`` computes them. A flight that did not reach its duration (interrupted, crashed,
partial: ``fleet.outcome``) says so everywhere, and its metrics cover the flown part only: the
Table II window is clipped to what was flown, or reported as not reached (no Table II numbers).
Outputs: ``DIR/summary.json`` (``{"sta": Summary, "pd": Summary, "flights": {...}, "complete",
"lab": {...}, "median_rel_diff": {...}, "stack": {...}}``, non-finite numbers as null),
``DIR/plots/*.png`` and ``DIR/report.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.record import load_record, segment_paths
from fleet.metrics import (
    PAPER_TABLE_II,
    Summary,
    converged_text,
    e_m_series,
    leader_floor,
    summarize,
    table_ii,
)
from fleet.outcome import FlightStatus, flight_status, flown_window
from formation.errors import ConfigError
from formation.scenario import Scenario, load_scenario
from formation.schema import GustDisturbance, SinusoidDisturbance, StepDisturbance
from sitl_shim.record import merge_partitions, partition_records

FloatArray = NDArray[np.float64]
CONTROLLERS = ("sta", "pd")
T0_TOLERANCE_S = 1e-3


class ReportError(ConfigError):
    """A run directory cannot be reported (missing or malformed file); names the file."""


class NoFormationData(ReportError):
    """A flight directory holds no formation time (no t0, or no ground truth after it)."""


@dataclass
class StackRun:
    """One controller's flight as series in formation time (rows in scenario agent order)."""

    controller: str
    t0_s: float
    t_s: FloatArray  # formation time (T,)
    pos_m: FloatArray  # (T, n, 3) ENU
    u_m_s2: FloatArray  # (T, n_f, 3) follower acceleration commands (0 where none)
    e_m: FloatArray  # (T,)
    summary: Summary
    diagnostics: dict[str, Any]
    status: FlightStatus
    window_s: tuple[float, float] | None  # the metric window flown (None: not reached)
    floor: FloatArray | None = None  # e_m the leaders' true geometry allows (T,)
    autopilot: str = "sitl-shim"  # who flew the vehicles: sitl-shim or px4-sih
    flight_epoch_s: float = 0.0  # the sim time the shim's disturbances took as flight time 0


def _load_npz(path: Path) -> dict[str, Any]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ReportError(str(path), f"cannot read NPZ: {exc}") from None


def _meta(d: dict[str, Any], path: Path) -> dict[str, Any]:
    if "meta_json" not in d:
        return {}
    try:
        m = json.loads(str(d["meta_json"]))
    except ValueError:
        raise ReportError(f"{path}:meta_json", "is not valid JSON") from None
    return m if isinstance(m, dict) else {}


def _need(d: dict[str, Any], key: str, path: Path, ndim: int) -> np.ndarray:
    if key not in d:
        raise ReportError(str(path), f"missing array {key!r}")
    a = np.asarray(d[key])
    if a.ndim != ndim:
        raise ReportError(f"{path}:{key}", f"expected {ndim} dimensions, got shape {a.shape}")
    return a


def has_truth(run_dir: Path) -> bool:
    """``truth.npz``, or the records of shim partitions (``truth.<ids>.npz``)."""
    return (run_dir / "truth.npz").exists() or bool(partition_records(run_dir))


def _load_truth(run_dir: Path) -> tuple[dict[str, Any], Path]:
    tp = run_dir / "truth.npz"
    parts = [] if tp.exists() else partition_records(run_dir)
    if not parts:
        return _load_npz(tp), tp
    try:
        return merge_partitions([_load_npz(p) for p in parts]), parts[0]
    except ValueError as exc:
        raise ReportError(", ".join(str(p) for p in parts), str(exc)) from None


Record = tuple[dict[str, Any], dict[str, Any]]  # (arrays, meta)


def companion_records(run_dir: Path, sc: Scenario) -> dict[int, Record]:
    """Readable companion records by agent id: (arrays, meta). Unreadable ones are skipped."""
    out = {}
    for vid in sc.ids:
        p = run_dir / f"companion-{vid}.npz"
        if not p.exists():
            if segment_paths(p):  # a companion that did not exit cleanly: its segments
                try:
                    out[vid] = load_record(p)
                except (OSError, ValueError, KeyError) as exc:
                    print(f"fleet report: skipping {p}'s segments: {exc}", file=sys.stderr)
            continue
        try:
            d = _load_npz(p)
            out[vid] = (d, _meta(d, p))
        except ReportError as exc:
            print(f"fleet report: skipping {exc}", file=sys.stderr)
    return out


def read_run_json(run_dir: Path) -> dict[str, Any] | None:
    """The launcher's ``run.json`` of a flight directory (None if there is none)."""
    rj = run_dir / "run.json"
    if not rj.exists():
        return None
    try:
        run = json.loads(rj.read_text())
    except ValueError:
        raise ReportError(str(rj), "is not valid JSON") from None
    if not isinstance(run, dict):
        raise ReportError(str(rj), "is not a JSON object")
    return run


def find_t0(run_dir: Path, records: dict[int, Record]) -> float:
    """``t0_s`` of a flight: run.json if it has one, else the companions' records (must agree)."""
    run = read_run_json(run_dir)
    t0 = run.get("t0_s") if run else None
    if isinstance(t0, int | float) and math.isfinite(t0):
        return float(t0)
    t0s = [
        float(m["t0_s"])
        for _, m in records.values()
        if isinstance(m.get("t0_s"), int | float) and math.isfinite(m["t0_s"])
    ]
    if not t0s:
        raise NoFormationData(str(run_dir), "no t0_s in run.json nor in any companion record")
    if max(t0s) - min(t0s) > T0_TOLERANCE_S:
        raise ReportError(str(run_dir), f"companion records disagree on t0_s: {sorted(set(t0s))}")
    return t0s[0]


def load_stack_run(
    run_dir: Path, sc: Scenario, controller: str, duration_s: float | None = None
) -> StackRun:
    """Read one controller's directory and compute its summary (the ``fleet lab`` metrics) over
    the metric window as flown (clipped when the flight stopped early)."""
    truth, tp = _load_truth(run_dir)
    t_abs = _need(truth, "t_s", tp, 1).astype(float)
    ids = [int(i) for i in _need(truth, "ids", tp, 1)]
    pos_all = _need(truth, "pos_enu_m", tp, 3).astype(float)
    if pos_all.shape != (len(t_abs), len(ids), 3):
        raise ReportError(
            f"{tp}:pos_enu_m",
            f"shape {pos_all.shape} does not match t_s ({len(t_abs)}) and ids ({len(ids)})",
        )
    missing = [i for i in sc.ids if i not in ids]
    if missing:
        raise ReportError(
            f"{tp}:ids", f"agents {missing} of the scenario are not recorded (ids {ids})"
        )
    rows = [ids.index(i) for i in sc.ids]
    frows = [ids.index(i) for i in sc.follower_ids]
    if "cmd_accel_enu_m_s2" in truth:
        cmd = np.asarray(truth["cmd_accel_enu_m_s2"], dtype=float)[:, frows, :]
    else:
        cmd = np.full((len(t_abs), len(frows), 3), np.nan)
    records = companion_records(run_dir, sc)
    t0 = find_t0(run_dir, records)
    dur = float(duration_s if duration_s is not None else sc.duration_s)
    order = np.argsort(t_abs, kind="stable")
    t_f = t_abs[order] - t0
    keep = (t_f >= -1e-9) & (t_f <= dur + 1e-9)
    run = read_run_json(run_dir)
    if not (run and run.get("ok") is True) and "custom_mode" in truth:
        # stopped early: the formation flight ended when the vehicles left OFFBOARD (the hold
        # that followed the interrupt or crash is not formation flight)
        end = _offboard_end(np.asarray(truth["custom_mode"])[order], t_f, keep)
        if end is not None:
            keep &= t_f <= end + 1e-9
    if int(np.sum(keep)) < 2:
        raise NoFormationData(
            str(tp),
            f"fewer than 2 ground-truth rows in formation time [0, {dur:g}]"
            f" s (t0_s {t0:g}, shim t_s {t_abs.min() if t_abs.size else '-'}"
            f"..{t_abs.max() if t_abs.size else '-'})",
        )
    t_f = t_f[keep]
    pos = pos_all[order][keep][:, rows, :]
    cmd_k = cmd[order][keep]
    if not np.isfinite(cmd_k).any() and records:  # real PX4: the companions' own commands
        cmd_k = _commands_from_records(records, sc, t_f + t0)
    u = np.nan_to_num(cmd_k, nan=0.0)
    desired = sc.desired_positions()
    edges = sc.row_edges()
    leaders = [sc.row(i) for i in sc.leader_ids]
    followers = [sc.row(i) for i in sc.follower_ids]
    status = flight_status(run, float(t_f[-1]), dur)
    window = flown_window(sc.metric_window_s, status)
    floor = (
        leader_floor(pos, desired, edges, leaders, followers) if np.all(np.isfinite(pos)) else None
    )
    window_used = window or sc.metric_window_s
    floor_window_median = (
        float(table_ii(t_f, floor, window_used)["median"]) if floor is not None else 0.0
    )
    summ = summarize(
        controller,
        t_f,
        pos,
        u,
        desired,
        edges,
        leaders,
        followers,
        window_used,
        safety_radius_m=sc.safety.min_separation_m,
        floor_median=floor_window_median,
    )
    em = (
        e_m_series(pos, edges, sc.desired_edge_bearings(), len(followers))
        if np.all(np.isfinite(pos))
        else np.full(len(t_f), np.nan)
    )
    diag = _diagnostics(truth, tp, records, t0, t_f, dur)
    diag["hold"] = hold_before_start(truth, records, sc, t0)
    meta = _meta(truth, tp) if "meta_json" in truth else {}
    autopilot = "px4-sih" if meta.get("external") == "px4-sih" else "sitl-shim"
    epoch = meta.get("flight_epoch_s", 0.0)  # records before it: the sim clock itself
    epoch = float(epoch) if isinstance(epoch, int | float) and math.isfinite(epoch) else 0.0
    return StackRun(
        controller, t0, t_f, pos, u, em, summ, diag, status, window, floor, autopilot, epoch
    )


def _commands_from_records(
    records: dict[int, Record], sc: Scenario, t_abs: FloatArray
) -> FloatArray:
    """Followers' acceleration setpoints from their flight records, at the truth's times
    (sample and hold of the last one sent; NaN before the first)."""
    out = np.full((len(t_abs), len(sc.follower_ids), 3), np.nan)
    for k, fid in enumerate(sc.follower_ids):
        rec = records.get(fid)
        if rec is None or "accel_cmd_enu" not in rec[0]:
            continue
        t = np.asarray(rec[0]["t_s"], dtype=float)
        a = np.asarray(rec[0]["accel_cmd_enu"], dtype=float)
        ok = np.isfinite(a).all(axis=1)
        if not ok.any():
            continue
        t, a = t[ok], a[ok]
        idx = np.searchsorted(t, t_abs, side="right") - 1
        have = idx >= 0
        out[have, k, :] = a[idx[have]]
    return out


OFFBOARD_MAIN_MODE = 6  # PX4 custom_mode = main << 16 | sub << 24


def _offboard_end(custom_mode: np.ndarray, t_f: FloatArray, keep: np.ndarray) -> float | None:
    """Formation time of the last kept row with every vehicle in OFFBOARD (None: no such row,
    e.g. a record without modes)."""
    cm = np.asarray(custom_mode, dtype=np.int64)
    if cm.ndim != 2 or cm.shape[0] != t_f.shape[0]:
        return None
    all_offboard = np.all(((cm >> 16) & 0xFF) == OFFBOARD_MAIN_MODE, axis=1) & keep
    idx = np.nonzero(all_offboard)[0]
    return float(t_f[idx[-1]]) if idx.size else None


def _diagnostics(
    truth: dict[str, Any],
    tp: Path,
    records: dict[int, Record],
    t0: float,
    t_f: FloatArray,
    dur: float,
) -> dict[str, Any]:
    meta = _meta(truth, tp)
    dt = np.diff(t_f)
    rejected: Counter[str] = Counter()
    comp: dict[str, Any] = {}
    ages: list[FloatArray] = []
    for vid, (d, m) in records.items():
        t = np.asarray(d.get("t_s", np.zeros(0)), dtype=float) - t0
        sel = (t >= 0) & (t <= dur + 1e-9)
        n = int(np.sum(sel))
        age = np.asarray(d.get("age_ms", np.zeros(0)), dtype=float)
        if age.shape == t.shape:
            ages.append(age[sel & np.isfinite(age)])
        info: dict[str, Any] = {"frames": n, "role": m.get("role")}
        for key in ("saturated", "healthy"):
            if key in d and np.asarray(d[key]).shape[:1] == t.shape and n:
                info[f"{key}_frac"] = round(float(np.mean(np.asarray(d[key], dtype=bool)[sel])), 4)
        rej = m.get("rejected")
        if isinstance(rej, dict):
            for k, c in rej.items():
                if isinstance(c, int | float):
                    rejected[str(k)] += int(c)
        comp[str(vid)] = info
    return {
        "t0_s": t0,
        "rows": len(t_f),
        "frame_dt_s": float(np.median(dt)) if dt.size else None,
        "flown_s": float(t_f[-1]) if len(t_f) else 0.0,
        "lockstep": meta.get("lockstep"),
        "lockstep_timeouts": meta.get("lockstep_timeouts"),
        "dynamics": meta.get("dynamics"),
        "companions": comp,
        "rejected": dict(rejected),
        "frame_age_ms": _age_stats(np.concatenate(ages) if ages else np.zeros(0)),
    }


def _age_stats(age_ms: FloatArray) -> dict[str, float] | None:
    """p50 / p99 / max of the bearing frames' age on arrival (utc clock; None on the sim
    clock, where the records carry no age)."""
    if not age_ms.size:
        return None
    p50, p99 = np.percentile(age_ms, [50, 99])
    return {
        "p50": round(float(p50), 1),
        "p99": round(float(p99), 1),
        "max": round(float(age_ms.max()), 1),
    }


def hold_before_start(
    truth: dict[str, Any], records: dict[int, Record], sc: Scenario, t0: float
) -> dict[str, Any] | None:
    """How well each vehicle held its initial position while ``ready`` (before the start):
    the autopilot's estimate and the ground truth as RMS distances to the scenario's initial
    position, how long it held, and when it started relative to ``t0``. None: no record shows
    a ``ready`` phase (a flight without a form-up)."""
    t_truth = np.asarray(truth["t_s"], dtype=float)
    ids = [int(i) for i in truth["ids"]]
    pos = np.asarray(truth["pos_enu_m"], dtype=float)
    rms = lambda x: float(np.sqrt(np.mean(x * x))) if x.size else math.nan  # noqa: E731
    per: dict[str, dict[str, float | None]] = {}
    for vid, (d, m) in sorted(records.items()):
        names = {int(k): str(v) for k, v in (m.get("phase_names") or {}).items()}
        if "phase" not in d or "t_s" not in d or vid not in ids or not names:
            continue
        phase = np.array([names.get(int(p), "") for p in np.asarray(d["phase"])])
        t = np.asarray(d["t_s"], dtype=float)
        ready = phase == "ready"
        if int(np.sum(ready)) < 2:
            continue
        target = sc.initial_positions()[sc.row(vid)]
        t_a, t_b = float(t[ready][0]), float(t[ready][-1])
        est = np.asarray(d.get("pos_est_enu", np.full((len(t), 3), np.nan)), dtype=float)[ready]
        est = est[np.all(np.isfinite(est), axis=1)]
        sel = (t_truth >= t_a) & (t_truth <= t_b)
        tru = pos[sel, ids.index(vid)]
        started = (phase == "formation") & (t >= t0 - 1e-9)
        per[str(vid)] = {
            "held_s": t_b - t_a,
            "est_rms_m": rms(np.linalg.norm(est - target, axis=1)),
            "truth_rms_m": rms(np.linalg.norm(tru - target, axis=1)),
            "start_lag_s": float(t[started][0] - t0) if started.any() else None,
        }
    if not per:
        return None
    lags = [v["start_lag_s"] for v in per.values() if v["start_lag_s"] is not None]
    mean = lambda k: float(np.nanmean([v[k] for v in per.values()]))  # noqa: E731
    rows = [ids.index(i) for i in sc.ids if i in ids]
    sep, pair, t_sep = prestart_separation(t_truth, pos[:, rows, :], t0)
    return {
        "vehicles": per,
        "held_s": min(float(v["held_s"] or 0.0) for v in per.values()),
        "est_rms_m": mean("est_rms_m"),
        "truth_rms_m": mean("truth_rms_m"),
        "start_lag_s": [min(lags), max(lags)] if lags else None,
        "min_separation_m": sep if math.isfinite(sep) else None,
        "min_separation_ids": None if pair is None else [sc.ids[pair[0]], sc.ids[pair[1]]],
        "min_separation_t_s": t_sep,
    }


#: a vehicle counts as airborne above this height [m] in the scenario frame (ground ≈ 0)
AIRBORNE_Z_M = 0.5


def prestart_separation(
    t_s: FloatArray, pos: FloatArray, t0: float
) -> tuple[float, tuple[int, int] | None, float | None]:
    """The smallest true distance between two vehicles that are both airborne (above
    ``AIRBORNE_Z_M``) before the start ``t0`` (takeoff, form-up, the hold in ``ready``): the
    metres, the pair (columns of ``pos``), and when (seconds relative to ``t0``, negative).
    (inf, None, None) when no two vehicles were airborne together before the start."""
    before = np.asarray(t_s, dtype=float) < t0
    p = np.asarray(pos, dtype=float)[before]
    best, pair, when = math.inf, None, None
    for a in range(p.shape[1]):
        for b in range(a + 1, p.shape[1]):
            d = np.linalg.norm(p[:, a] - p[:, b], axis=1)
            ok = np.isfinite(d) & (p[:, a, 2] > AIRBORNE_Z_M) & (p[:, b, 2] > AIRBORNE_Z_M)
            if ok.any():
                k = int(np.argmin(np.where(ok, d, np.inf)))
                if d[k] < best:
                    best, pair, when = float(d[k]), (a, b), float(t_s[before][k] - t0)
    return best, pair, when


def rel_diff(stack: float, lab: float) -> float | None:
    """(stack − lab) / lab, None when undefined."""
    if not (math.isfinite(stack) and math.isfinite(lab)) or lab == 0:
        return None
    return (stack - lab) / lab


def build_report(run_dir: str | Path, lab: bool = True, plots: bool = True) -> dict[str, Any]:
    """Compute the summary (and draw the plots into ``run_dir/plots``) of a run directory.

    Returns the summary.json mapping; does not write it (``write_report`` does)."""
    root = Path(run_dir)
    scp = root / "scenario.yaml"
    if not scp.exists():
        raise ReportError(str(scp), "missing: not a `fleet run` directory")
    sc = load_scenario(scp)
    runs: dict[str, StackRun] = {}
    flights: dict[str, dict[str, Any]] = {}
    requested = [float(w) for w in sc.metric_window_s]
    for kind in CONTROLLERS:
        d = root / kind
        if not has_truth(d):
            continue
        dur = _run_duration(d) or sc.duration_s
        try:
            r = load_stack_run(d, sc, kind, dur)
        except NoFormationData:
            run = read_run_json(d)
            if run is None or run.get("ok") is True:
                raise
            st = flight_status(run, None, dur)  # stopped before the formation started
            flights[kind] = {**st.to_dict(), "window_s": requested, "metric_window_s": None}
            flights[kind]["window_reached"] = False
            continue
        runs[kind] = r
        flights[kind] = {
            **r.status.to_dict(),
            "window_s": requested,
            "metric_window_s": list(r.window_s) if r.window_s else None,
            "window_reached": r.window_s is not None,
        }
    if not flights:
        raise ReportError(str(root), "no <controller>/truth.npz in the run directory")
    out: dict[str, Any] = {k: r.summary.to_dict() for k, r in runs.items()}
    out["scenario"] = sc.name
    out["flights"] = flights
    out["complete"] = all(f["complete"] for f in flights.values())
    out["safety_radius_m"] = sc.safety.min_separation_m
    out["failed"] = {k: r.summary.verdict() for k, r in runs.items() if r.summary.failed}
    for k, r in runs.items():  # the safety radius holds before the start too
        h = r.diagnostics.get("hold") or {}
        sep = h.get("min_separation_m")
        if sep is not None and sep < sc.safety.min_separation_m:
            a, b = h["min_separation_ids"]
            why = (
                f"min separation {sep:.3f} m < safety radius {sc.safety.min_separation_m:g} m "
                f"before the start (vehicles {a} and {b}, {h['min_separation_t_s']:.1f} s)"
            )
            prev = out["failed"].get(k)
            out["failed"][k] = f"{prev}, {why}" if prev else f"FAILED: {why}"
    out["stack"] = {k: r.diagnostics for k, r in runs.items()}
    out["autopilot"] = next((r.autopilot for r in runs.values()), "sitl-shim")
    out["leader_floor"] = {
        k: table_ii(r.t_s, r.floor, r.window_s)
        for k, r in runs.items()
        if r.floor is not None and r.window_s is not None
    }
    lab_results: dict[str, Any] = {}
    if lab:
        from fleet.lab import simulate

        for kind, r in runs.items():
            lab_results[kind] = simulate(_as_flown(sc, r), kind)
        out["lab"] = {k: res.summary.to_dict() for k, res in lab_results.items()}
        out["median_rel_diff"] = {
            k: rel_diff(runs[k].summary.table_ii["median"], res.summary.table_ii["median"])
            for k, res in lab_results.items()
        }
    if sc.name == "paper10" and tuple(sc.metric_window_s) == (15.0, 100.0):
        out["paper"] = {k: PAPER_TABLE_II[k] for k in runs}
    if plots and runs:
        out["plots"] = _draw(root / "plots", sc, runs, lab_results)
    return out


def _run_duration(d: Path) -> float | None:
    """The flight duration the launcher used, if it recorded one."""
    rj = d / "run.json"
    if rj.exists():
        try:
            v = json.loads(rj.read_text()).get("duration_s")
        except ValueError:
            return None
        if isinstance(v, int | float) and v > 0:
            return float(v)
    return None


def _as_flown(sc: Scenario, r: StackRun) -> Scenario:
    """The scenario with the flown duration and metric window, so the lab flies the same span
    and its metrics cover the same window, and with its disturbances as the shim applied them:
    on flight time from its ``--flight-epoch`` (``fleet run`` in lockstep passes its fixed t0),
    so when t0 came later than that epoch (a fleet ready late, a realtime run: epoch 0), a step
    at ``t0_s`` came at formation time ``t0_s − (t0 − epoch)`` and a sinusoid with its phase
    advanced by ``2π f (t0 − epoch)`` (``random`` kinds cannot be shifted and are flown as
    they are)."""
    flown = float(r.diagnostics.get("flown_s") or sc.duration_s)
    duration = sc.duration_s if flown >= sc.duration_s - 0.5 else max(flown, 1e-3)
    w0, w1 = r.window_s or sc.metric_window_s
    window = (float(w0), float(w1))
    update: dict[str, Any] = {}
    if duration != sc.duration_s or window != tuple(sc.metric_window_s):
        update = {"duration_s": duration, "metric_window_s": window}
    lead = r.t0_s - r.flight_epoch_s
    if sc.disturbances and lead:
        update["disturbances"] = {
            k: [on_shim_clock(d, lead) for d in specs] for k, specs in sc.disturbances.items()
        }
    return sc.model_copy(update=update) if update else sc


def on_shim_clock(spec: Any, t0_s: float) -> Any:
    """A disturbance spec as a function of formation time when the shim applies it at
    formation time + ``t0_s``."""
    if isinstance(spec, StepDisturbance | GustDisturbance):
        return spec.model_copy(update={"t0_s": spec.t0_s - t0_s})
    if isinstance(spec, SinusoidDisturbance):
        return spec.model_copy(
            update={"phase_rad": spec.phase_rad + 2.0 * math.pi * spec.freq_hz * t0_s}
        )
    return spec


def _draw(
    pdir: Path, sc: Scenario, runs: dict[str, StackRun], lab_results: dict[str, Any]
) -> dict[str, str]:
    from fleet import plots
    from fleet.report_plots import plot_em_compare

    made = {
        "e_m": plot_em_compare(
            {k: (r.t_s, r.e_m) for k, r in runs.items()},
            {k: (res.t_s, res.e_m) for k, res in lab_results.items()},
            pdir / "e_m.png",
            sc.metric_window_s,
            stops={
                k: (float(r.t_s[-1]), r.status.text())
                for k, r in runs.items()
                if not r.status.complete
            },
        )
    }
    for k, r in runs.items():
        t = k.upper() + " (stack)"
        made[f"trajectories_{k}"] = plots.plot_trajectories_3d(
            r.t_s, r.pos_m, sc, pdir / f"trajectories_{k}.png", t
        )
        made[f"positions_{k}"] = plots.plot_positions(
            r.t_s, r.pos_m, sc, pdir / f"positions_{k}.png", t
        )
        made[f"controls_{k}"] = plots.plot_controls(
            r.t_s, r.u_m_s2, sc, pdir / f"controls_{k}.png", t
        )
    return {name: str(p.relative_to(pdir.parent)) for name, p in made.items()}


# -- the page ---------------------------------------------------------------------------------


def _f(x: Any, nd: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def _flight(summary: dict[str, Any], k: str) -> dict[str, Any]:
    """The ``flights`` entry of controller ``k``; a summary without one (older) was complete."""
    f = summary.get("flights", {}).get(k)
    if f:
        return dict(f)
    w = summary.get(k, {}).get("window_s")
    return {
        "status": "complete",
        "complete": True,
        "text": "",
        "window_s": w,
        "metric_window_s": w,
        "window_reached": True,
    }


def _window(w: Any) -> str:
    return f"[{w[0]:g}, {w[1]:g}] s"


def flight_notes(summary: dict[str, Any]) -> list[str]:
    """One line per flight that did not complete or whose metric window differs from the
    scenario's: what it covers (shared by report.md and the terminal)."""
    out = []
    for k in CONTROLLERS:
        if k not in summary.get("flights", {}):
            continue
        f = _flight(summary, k)
        head = f"{k.upper()}: {f['text']}"
        if k not in summary:
            out.append(f"{head}: nothing to report")
        elif not f["window_reached"]:
            out.append(
                f"{head}; Table II window {_window(f['window_s'])} not reached: no e_m statistics"
            )
        elif list(f["metric_window_s"]) != list(f["window_s"]):
            out.append(
                f"{head}; metrics over the flown part, Table II window clipped to "
                f"{_window(f['metric_window_s'])} (of {_window(f['window_s'])})"
            )
        elif not f["complete"]:
            out.append(head)
    return out


def failure_lines(summary: dict[str, Any]) -> list[str]:
    """ "STA FAILED: min separation 0.310 m < safety radius 0.5 m" per failed controller (the
    report, the JSON's ``failed`` and the terminal say the same)."""
    return [f"{k.upper()} {v}" for k, v in summary.get("failed", {}).items()]


def _sep_cell(s: dict[str, Any], lab: dict[str, Any] | None) -> str:
    v = _f(s["min_separation_m"], 3)
    if s.get("separation_ok") is False:
        v += f" **FAILED** (< {s.get('safety_radius_m', 0.5):g})"
    return f"{v} ({_f(lab['min_separation_m'], 3)})" if lab else v


def render_markdown(summary: dict[str, Any]) -> str:
    """The one-page report (pure: from the summary mapping)."""
    flown = [k for k in CONTROLLERS if k in summary]
    listed = [k for k in CONTROLLERS if k in summary or k in summary.get("flights", {})]
    flights = {k: _flight(summary, k) for k in listed}
    reached = [k for k in flown if flights[k]["window_reached"]]
    lines = [f"# Fleet run report: {summary.get('scenario', '?')}", ""]
    for line in failure_lines(summary):
        lines += [f"**{line}.**", ""]
    incomplete = [k for k in listed if not flights[k]["complete"]]
    if incomplete:
        what = "; ".join(f"{k.upper()} {flights[k]['text']}" for k in incomplete)
        lines += [f"**Not a complete run: {what}.** Metrics cover the flown part only.", ""]
    w = next((flights[k]["window_s"] for k in listed if flights[k].get("window_s")), None)
    wtext = f", Table II window t ∈ [{w[0]:g}, {w[1]:g}] s" if w else ""
    who = (
        "real PX4 SITL+SIH instances (bearings from their SIH ground truth)"
        if summary.get("autopilot") == "px4-sih"
        else "sitl-shim"
    )
    lines.append(
        f"Flown through the full stack (MQTT bearings → companion → MAVLink → {who}). "
        f"Metrics over formation time{wtext}."
    )
    notes = flight_notes(summary)
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    lines += ["", "## Table II: e_m over the window", ""]
    if reached:
        lines += [
            "| controller | source | window [s] | min | median | max | median vs lab |",
            "|---|---|---|---:|---:|---:|---:|",
        ]
    else:
        lines.append("No flight reached the Table II window: no Table II numbers.")
    for k in reached:
        mw = flights[k]["metric_window_s"]
        ws = f"{mw[0]:g}–{mw[1]:g}"
        if "paper" in summary and k in summary["paper"]:
            p = summary["paper"][k]
            lines.append(
                f"| {k.upper()} | paper | 15–100 | {_f(p['min'])} | {_f(p['median'])} |"
                f" {_f(p['max'])} | |"
            )
        if "lab" in summary and k in summary["lab"]:
            t = summary["lab"][k]["table_ii"]
            lines.append(
                f"| {k.upper()} | lab (in-process) | {ws} | {_f(t['min'])} | {_f(t['median'])} |"
                f" {_f(t['max'])} | |"
            )
        t = summary[k]["table_ii"]
        rd = summary.get("median_rel_diff", {}).get(k)
        rds = f"{rd * 100:+.1f} %" if isinstance(rd, float) else "–"
        lines.append(
            f"| {k.upper()} | **stack** | {ws} | {_f(t['min'])} | {_f(t['median'])} | "
            f"{_f(t['max'])} | {rds} |"
        )
        fl = summary.get("leader_floor", {}).get(k)
        if fl is not None and math.isfinite(fl.get("median", math.nan)) and fl["max"] > 1e-4:
            lines.append(
                f"| {k.upper()} | leader floor (e_m the true leader geometry allows) | {ws} | "
                f"{_f(fl['min'])} | {_f(fl['median'])} | {_f(fl['max'])} | |"
            )
    if flown:
        lines += [
            "",
            "## Other metrics (stack; lab in parentheses)",
            "",
            "| controller | converged (e_m<0.01) | final position error [m] | u_rms [m/s²] "
            "| TV [m/s²/s] | min separation [m] | diverged |",
            "|---|---:|---:|---:|---:|---:|---|",
        ]
    for k in flown:
        s = summary[k]
        lab = summary.get("lab", {}).get(k)

        def cell(
            key: str, nd: int = 4, s: dict[str, Any] = s, lab: dict[str, Any] | None = lab
        ) -> str:
            v = _f(s[key], nd)
            return f"{v} ({_f(lab[key], nd)})" if lab else v

        conv = converged_text(s["t_converge_s"], phrase=False)
        if lab:
            lab_t = lab["t_converge_s"]
            known = lab_t is not None and math.isfinite(lab_t)
            conv += f" ({converged_text(lab_t, phrase=False) if known else 'did not converge'})"
        lines.append(
            f"| {k.upper()} | {conv} | {cell('pos_err_final_m')} | "
            f"{cell('u_rms')} | {cell('tv_per_s', 3)} | {_sep_cell(s, lab)} | "
            f"{cell('diverged')} |"
        )
    st = summary.get("stack", {})
    if listed and (st or summary.get("flights")):
        lines += [
            "",
            "## The flights",
            "",
            "| controller | status | t0 [s] | flown [s] | rows | frame dt [s] | lockstep | "
            "lockstep timeouts | dynamics | rejected bearings | frame age p50 / p99 / max [ms] |",
            "|---|---|---:|---:|---:|---:|---|---:|---|---|---:|",
        ]
        for k in listed:
            d = st.get(k, {})
            rej = ", ".join(f"{r}: {c}" for r, c in sorted(d.get("rejected", {}).items())) or "0"
            status = flights[k]["text"] or flights[k]["status"]
            fa = d.get("frame_age_ms")
            age = f"{fa['p50']:g} / {fa['p99']:g} / {fa['max']:g}" if fa else "– (sim clock)"
            lines.append(
                f"| {k.upper()} | {status} | {_f(d.get('t0_s'), 2)} | {_f(d.get('flown_s'), 2)} |"
                f" {_f(d.get('rows'))} | {_f(d.get('frame_dt_s'), 4)} | {_f(d.get('lockstep'))} |"
                f" {_f(d.get('lockstep_timeouts'))} | {_f(d.get('dynamics'))} | {rej} | {age} |"
            )
    held = [(k, st[k]["hold"]) for k in listed if st.get(k, {}).get("hold")]
    if held:
        lines += [
            "",
            "## Before the start: held at the initial positions",
            "",
            "| controller | held [s] | estimate RMS [m] | truth RMS [m] | start after t0 [s] "
            "| min separation [m] |",
            "|---|---:|---:|---:|---|---:|",
        ]
        for k, h in held:
            lag = h.get("start_lag_s")
            lag_s = f"{lag[0]:.3f} .. {lag[1]:.3f}" if lag else "–"
            sep = h.get("min_separation_m")
            sep_s = _f(sep, 3)
            if sep is not None and sep < summary.get("safety_radius_m", 0.5):
                sep_s += " **FAILED**"
            lines.append(
                f"| {k.upper()} | {_f(h['held_s'], 1)} | {_f(h['est_rms_m'], 3)} | "
                f"{_f(h['truth_rms_m'], 3)} | {lag_s} | {sep_s} |"
            )
        lines += [
            "",
            "RMS distance to the scenario's initial position while `ready`, mean over the "
            "vehicles: the autopilot's own estimate, and the ground truth. Min separation: the "
            "closest two airborne vehicles came in the truth before the start (takeoff, "
            "form-up, the hold).",
        ]
    plots = summary.get("plots", {})
    if plots:
        lines += ["", "## Plots", ""]
        captions = {
            "e_m": "Fig. 3: bearing error e_m(t), stack and lab",
            "trajectories": "Fig. 4: 3-D trajectories, zoom on the end",
            "positions": "Fig. 5: positions over time",
            "controls": "Fig. 6: follower control inputs",
        }
        for name, rel in plots.items():
            base, _, kind = ("e_m", "", "") if name == "e_m" else name.partition("_")
            cap = captions.get(base, name) + (f" ({kind.upper()})" if kind else "")
            lines += [f"### {cap}", "", f"![{cap}]({rel})", ""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(run_dir: str | Path, lab: bool = True) -> Path:
    """build_report + write summary.json and report.md. Returns the report's path."""
    root = Path(run_dir)
    summary = build_report(root, lab=lab)
    text = json.dumps(_finite_or_none(summary), indent=2, default=_json_default, allow_nan=False)
    (root / "summary.json").write_text(text + "\n")
    md = root / "report.md"
    md.write_text(render_markdown(summary))
    return md


def _finite_or_none(x: Any) -> Any:
    """The mapping with every NaN/inf number replaced by None (summary.json is strict JSON)."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float | np.floating) and not math.isfinite(float(x)):
        return None
    return x


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """``fleet report``'s arguments (its description and examples are in fleet.cli)."""
    parser.add_argument("dir", help="a `fleet run` output directory (holds scenario.yaml)")
    parser.add_argument(
        "--no-lab", action="store_true", help="skip the in-process lab comparison (faster)"
    )


def report_command(args: argparse.Namespace) -> int:
    try:
        md = write_report(args.dir, lab=not args.no_lab)
    except ReportError as exc:
        print(f"fleet report: {exc}", file=sys.stderr)
        return 2
    summary = json.loads((Path(args.dir) / "summary.json").read_text())
    for line in flight_notes(summary):
        print(line)
    for line in failure_lines(summary):
        print(line)
    for k in CONTROLLERS:
        if k in summary and _flight(summary, k)["window_reached"]:
            t = summary[k]["table_ii"]
            w = _window(_flight(summary, k)["metric_window_s"])
            rd = summary.get("median_rel_diff", {}).get(k)
            extra = f", median vs lab {rd * 100:+.1f} %" if isinstance(rd, float) else ""
            print(
                f"{k.upper()}: e_m over {w} min {_f(t['min'])} median {_f(t['median'])} max "
                f"{_f(t['max'])}{extra}; {converged_text(summary[k]['t_converge_s'])}"
            )
    print(f"report: {md}")
    print(f"summary: {Path(args.dir) / 'summary.json'}")
    return 0
