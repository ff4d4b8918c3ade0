#!/usr/bin/env python3
"""Fit the shim's ``px4_sih`` dynamics profile to a recording of real PX4 SIH responses.

Reads ``tests/data/px4/responses-v1.16.0.npz`` (``tools/px4/record_responses.py``) and fits, in
this order (each from the part of the recording that shows it best):

  drag_per_s          truth obeys v̇ = c·g·tilt_true − k·v on every horizontal axis of every
                      segment: least squares over all of them (50 Hz, 0.2 s smoothing)
  tau_xy_s            the estimated attitude's g·tilt following the 1 m/s² north step (on and
                      off): the first-order lag that fits both edges of all runs best; or, with
  delay_xy_s          --replay REC, a lag and a dead time: the pair of a grid under which a
                      follower's formation commands flown open loop on PX4 leave the least
                      true acceleration unexplained (tools/px4/follower_residual.py); a step
                      hardly tells the two apart, rough commands do
  tau_z_s             truth v_up in the 1 m/s² up step, simulated from each run's initial
                      velocity with that run's hover bias: the lag that fits best
  tilt_bias_sd_m_s2   estimated − true g·tilt (N, E) averaged per run over all its segments: the
                      per-boot bias; its rms over runs and axes
  tilt_error_*        the same minus that bias in the 60 s hover (--wander zero_accel: in the 30 s
                      of zero acceleration): sd and 1/e time
  yaw_error_sd_deg    estimated − true heading, mean per run (60 s hover): rms over runs
  hover_bias_*        the true vertical acceleration left over in 30 s of zero acceleration,
                      (Δv + k·Δz)/T per run: mean and sd

and the ``estimate_noise: {kind: ekf}`` parameters (PX4's position and velocity estimate −
truth in the 60 s hover: sd and 1/e time per ENU axis, means over runs),
then flies the fitted profile (``sitl_shim.px4_sih.Px4SihModel``, many seeds) through the same
experiments and prints its numbers beside the recording's.

examples:
  tools/px4/fit_profile.py                      # fit, compare, print
  tools/px4/fit_profile.py --json out/fit.json  # also write the numbers
  tools/px4/fit_profile.py --wander zero_accel \
      --recording tests/data/px4/responses-v1.16.0-sih-ekf.npz \
      --replay tests/data/px4/responses-v1.16.0-sih-ekf-replay.npz
                      # PX4 with conditions/px4-sih-ekf.yaml's EKF2 (px4-sih-ekf-profile.yaml)
  tools/px4/fit_profile.py --wander zero_accel \
      --recording tests/data/px4/responses-v1.16.0-sih-ekf.npz \
      --profile configs/conditions/px4-sih-ekf-profile.yaml \
      --hold tests/data/px4/responses-v1.16.0-sih-ekf.npz \
      --hold tests/data/px4/responses-v1.16.0-sih-ekf-firm.npz [--fit-ins]
                      # and the profile's position holds beside PX4's, with PX4's default and
                      # the formation's (px4-sih.yaml) position gains; --fit-ins fits the
                      # estimate_noise {kind: ins} of px4-sih-ekf-profile.yaml to them

The position hold (``fly_hold``): PX4's position loop closed on the estimate, as the shim
closes it. Its numbers per axis (HOLD_KEYS): truth − setpoint, estimate − setpoint, estimate −
truth, velocity error, and the correlation of estimate − setpoint with estimate − truth. That
correlation is negative on PX4 (−0.3 … −0.7): the vehicle's attitude errors move the truth,
and the estimate misses the motion until the GPS shows it, which ``estimate_noise {kind:
ins}`` models (``sitl_shim.estimate.InsEstimate``). An error process independent of the
vehicle (``kind: ekf``) makes it positive and the truth hold too tight.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from formation.scenario import load_yaml
from formation.schema import KINDS, Px4SihDynamics
from sitl_shim.estimate import (
    EstimateErrorParams,
    InsEstimateParams,
    estimate_params_of,
    make_estimate,
    reference_on_estimate,
)
from sitl_shim.px4_sih import Px4SihModel, Px4SihParams
from sitl_shim.quadrotor import Limits, Reference
from tools.px4.record_responses import _corr_time, _nearest, _seg, _tilt_acc_ne, _yaw, load

FloatArray = NDArray[np.float64]
ROOT = Path(__file__).resolve().parents[2]
RECORDING = ROOT / "tests" / "data" / "px4" / "responses-v1.16.0.npz"
_ZERO3 = np.zeros(3)
SEGMENTS = ("ekf_hover", "pos_hold", "accel_north", "accel_up", "zero_accel", "pos_vel_line")


def _segment(run_meta: dict[str, Any], name: str) -> dict[str, Any]:
    return next(s for s in run_meta["segments"] if s["name"] == name)


def _grid(
    d: dict[str, NDArray[Any]], t0: float, t1: float, dt: float = 0.02
) -> tuple[FloatArray, FloatArray]:
    """Truth (10 columns) resampled on a regular grid in [t0, t1]."""
    tt, tr = d["truth_t"], d["truth"].astype(np.float64)
    tg = np.arange(t0, t1, dt)
    cols = [np.interp(tg, tt, tr[:, i]) for i in range(6)]
    q = _nearest(tg, tt, tr[:, 6:10])
    return tg, np.column_stack([*cols, q])


def _smooth(x: FloatArray, n: int = 10) -> FloatArray:
    w = np.ones(n) / n
    return np.column_stack([np.convolve(x[:, i], w, "same") for i in range(x.shape[1])])


def fit_drag(meta: dict[str, Any], runs: list[dict[str, NDArray[Any]]]) -> dict[str, float]:
    """Least squares of v̇ = c·g·tilt − k·v + b over every segment (horizontal axes)."""
    rows_a, rows_y = [], []
    for rm, d in zip(meta["runs"], runs, strict=True):
        for name in SEGMENTS:
            s = _segment(rm, name)
            tg, tr = _grid(d, s["t_start"] + 0.2, s["t_end"] - 0.2)
            v = _smooth(tr[:, 3:6])
            a_thr = _smooth(_tilt_acc_ne(tr[:, 6:10]))  # (N, E)
            vdot = np.gradient(v, tg[1] - tg[0], axis=0)
            k = slice(20, -20)
            for iv, ia in ((1, 0), (0, 1)):  # north, east
                rows_a.append(np.column_stack([a_thr[k, ia], -v[k, iv], np.ones(len(v[k]))]))
                rows_y.append(vdot[k, iv])
    coef, *_ = np.linalg.lstsq(np.vstack(rows_a), np.concatenate(rows_y), rcond=None)
    return {"thrust_gain": float(coef[0]), "drag_per_s": float(coef[1])}


def first_order_lag(u: FloatArray, x0: float, tau: float, dt: float) -> FloatArray:
    """``u`` (1-D, step ``dt``) through x' = (u − x)/τ from ``x0``, discretised exactly."""
    a = 1.0 - math.exp(-dt / tau)
    out = np.empty_like(u)
    x = x0
    for i, ui in enumerate(u):
        x += a * (ui - x)
        out[i] = x
    return out


def fit_tau_xy(meta: dict[str, Any], runs: list[dict[str, NDArray[Any]]]) -> float:
    """The first-order lag from the north acceleration setpoint to the estimated g·tilt."""
    dt = 0.004
    cases: list[tuple[FloatArray, FloatArray, float]] = []
    for rm, d in zip(meta["runs"], runs, strict=True):
        s = _segment(rm, "accel_north")
        t_on, t_off = s["t_start"], s["phases"][1]["t"]
        ta, qa = _seg(d, "est_att", t_on - 1.0, t_off + 1.5)
        g_n = _tilt_acc_ne(qa.astype(np.float64))[:, 0]
        for t_edge, level in ((t_on, 1.0), (t_off, 0.0)):
            m = (ta >= t_edge - 0.3) & (ta < t_edge)
            x0 = float(g_n[m].mean())  # the tilt before the edge
            tg = np.arange(t_edge, t_edge + 0.8, dt)
            cases.append((np.full(len(tg), level), np.interp(tg, ta, g_n), x0))
    taus = np.arange(0.03, 0.40, 0.005)
    cost = [
        sum(float(np.sum((first_order_lag(u, x0, tau, dt) - y) ** 2)) for u, y, x0 in cases)
        for tau in taus
    ]
    return float(taus[int(np.argmin(cost))])


def fit_hover_bias(
    meta: dict[str, Any], runs: list[dict[str, NDArray[Any]]], drag: float
) -> list[float]:
    """Per run: the true vertical acceleration left in 30 s of zero acceleration."""
    out = []
    for rm, d in zip(meta["runs"], runs, strict=True):
        s = _segment(rm, "zero_accel")
        t0, T = s["t_start"], min(30.0, s["t_end"] - s["t_start"])
        tt, tr = d["truth_t"], d["truth"].astype(np.float64)

        def at(t: float, i: int, t0: float = t0, tt: Any = tt, tr: Any = tr) -> float:
            return float(np.interp(t0 + t, tt, tr[:, i]))

        out.append(((at(T, 5) - at(0, 5)) + drag * (at(T, 2) - at(0, 2))) / T)
    return out


def fit_tau_z(
    meta: dict[str, Any], runs: list[dict[str, NDArray[Any]]], drag: float, bias: list[float]
) -> float:
    """The vertical thrust lag: truth v_up in the 1 m/s² up step, simulated per run from its
    initial velocity with its own hover bias."""
    dt = 0.004
    cases = []
    for (rm, d), b in zip(zip(meta["runs"], runs, strict=True), bias, strict=True):
        s = _segment(rm, "accel_up")
        t0, t_sw = s["t_start"], s["phases"][1]["t"]
        tg = np.arange(0.0, 3.0, dt)
        y = np.interp(t0 + tg, d["truth_t"], d["truth"][:, 5].astype(np.float64))
        u = np.where(tg < t_sw - t0, 1.0, 0.0)
        cases.append((u, y, float(y[0]), b))
    taus = np.arange(0.02, 0.40, 0.005)

    def cost(tau: float) -> float:
        c = 0.0
        for u, y, v0, b in cases:
            thr = first_order_lag(u, 0.0, tau, dt)
            v = np.empty_like(u)
            x = v0
            for i, ti in enumerate(thr):
                x += (ti + b - drag * x) * dt
                v[i] = x
            c += float(np.sum((v - y) ** 2))
        return c

    costs = [cost(t) for t in taus]
    return float(taus[int(np.argmin(costs))])


def fit_attitude_errors(
    meta: dict[str, Any], runs: list[dict[str, NDArray[Any]]], wander: str = "ekf_hover"
) -> dict[str, Any]:
    """Tilt error: per-boot bias (pooled over a run's segments) and the wander around it (in
    the ``wander`` segment: the 60 s hover, or the 30 s of zero acceleration); heading error
    per boot (60 s hover)."""
    biases, sds, taus, yaw = [], [], [], []
    for rm, d in zip(meta["runs"], runs, strict=True):
        tt, tr = d["truth_t"], d["truth"].astype(np.float64)
        per_seg = []
        for name in SEGMENTS:
            s = _segment(rm, name)
            ta, qa = _seg(d, "est_att", s["t_start"], s["t_end"])
            qa = qa.astype(np.float64)
            err = _tilt_acc_ne(qa) - _tilt_acc_ne(_nearest(ta, tt, tr[:, 6:10]))
            per_seg.append(err)
        bias = np.concatenate(per_seg).mean(axis=0)
        biases.append(bias)
        s = _segment(rm, wander)
        # zero acceleration: from 0.5 s in (its start still carries the hold's last tilt)
        skip = 0.5 if wander == "zero_accel" else 0.0
        ta, qa = _seg(d, "est_att", s["t_start"] + skip, s["t_end"])
        qa = qa.astype(np.float64)
        qt = _nearest(ta, tt, tr[:, 6:10])
        err = _tilt_acc_ne(qa) - _tilt_acc_ne(qt) - bias
        dta = float(np.median(np.diff(ta)))
        sds.append(err.std(axis=0))
        taus.append([_corr_time(err[:, i], dta) for i in range(2)])
        s = _segment(rm, "ekf_hover")
        ta, qa = _seg(d, "est_att", s["t_start"], s["t_end"])
        qa = qa.astype(np.float64)
        qt = _nearest(ta, tt, tr[:, 6:10])
        ye = np.degrees(np.angle(np.exp(1j * (_yaw(qa) - _yaw(qt)))))
        yaw.append(float(ye.mean()))
    b = np.asarray(biases)
    return {
        "tilt_bias_sd_m_s2": float(np.sqrt(np.mean(b**2))),
        "tilt_error_sd_m_s2": float(np.sqrt(np.mean(np.asarray(sds) ** 2))),
        "tilt_error_tau_s": float(np.mean(taus)),
        "yaw_error_sd_deg": float(np.sqrt(np.mean(np.asarray(yaw) ** 2))),
        "tilt_bias_per_run_ne": [[float(x) for x in r] for r in b],
        "yaw_error_per_run_deg": yaw,
    }


def fit_estimate_error(meta: dict[str, Any]) -> dict[str, list[float]]:
    """The ``estimate_noise: {kind: ekf}`` parameters: PX4's position and velocity estimate −
    truth in the 60 s hover, per ENU axis the sd and the 1/e time, each the mean over runs."""
    hover = [rm["summary"]["ekf_hover"] for rm in meta["runs"]]

    def mean(key: str, ndigits: int) -> list[float]:
        return [round(float(x), ndigits) for x in np.mean([h[key] for h in hover], axis=0)]

    return {
        "pos_sd_m": mean("ekf_pos_err_sd_enu", 2),
        "pos_tau_s": mean("ekf_pos_err_corr_time_s", 1),
        "vel_sd_m_s": mean("ekf_vel_err_sd_enu", 2),
        "vel_tau_s": mean("ekf_vel_err_corr_time_s", 1),
    }


def fit(
    path: Path = RECORDING, wander: str = "ekf_hover", replay: Path | None = None
) -> dict[str, Any]:
    """All the fitted parameters (``params``: the ``Px4SihParams`` fields) and side numbers;
    ``wander``: the segment the tilt error's wander is fitted in (``fit_attitude_errors``);
    ``replay``: a recording of formation commands flown open loop (``accel_replay``), from
    which the horizontal lag and dead time are fitted instead of from the north step."""
    meta, runs = load(path)
    drag = fit_drag(meta, runs)
    k = drag["drag_per_s"]
    tau_xy = fit_tau_xy(meta, runs)
    delay_xy = 0.0
    replay_table: dict[str, float] = {}
    if replay is not None:
        from tools.px4.follower_residual import fit_plant

        plant, table = fit_plant(replay, drag_per_s=k)
        tau_xy, delay_xy = plant.tau_s, plant.delay_s
        replay_table = {f"{t:g}/{d:g}": round(v, 4) for (t, d), v in table.items()}
    hb = fit_hover_bias(meta, runs, k)
    tau_z = fit_tau_z(meta, runs, k, hb)
    att = fit_attitude_errors(meta, runs, wander)
    params = {
        "tau_xy_s": round(tau_xy, 3),
        "delay_xy_s": round(delay_xy, 3),
        "tau_z_s": round(tau_z, 3),
        "drag_per_s": round(k, 3),
        "tilt_error_sd_m_s2": round(att["tilt_error_sd_m_s2"], 3),
        "tilt_error_tau_s": round(att["tilt_error_tau_s"], 2),
        "tilt_bias_sd_m_s2": round(att["tilt_bias_sd_m_s2"], 3),
        "yaw_error_sd_deg": round(att["yaw_error_sd_deg"], 1),
        "hover_bias_m_s2": round(float(np.mean(hb)), 3),
        "hover_bias_sd_m_s2": round(float(np.std(hb, ddof=1)), 3),
    }
    return {
        "recording": str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path),
        "wander_segment": wander,
        "replay": None if replay is None else str(replay),
        "replay_unexplained_m_s2": replay_table,  # lag/delay → mean unexplained RMS
        "params": params,
        "estimate_noise": fit_estimate_error(meta),
        "thrust_gain": drag["thrust_gain"],
        "hover_bias_per_run_m_s2": hb,
        "tilt_bias_per_run_ne_m_s2": att["tilt_bias_per_run_ne"],
        "yaw_error_per_run_deg": att["yaw_error_per_run_deg"],
    }


# -- flying the profile through the recorded experiments ------------------------------------------

Accel = Callable[[float], tuple[float, float, float]]  # t → commanded acceleration ENU


def fly(
    params: Px4SihParams,
    seed: int,
    accel: Accel,
    duration_s: float,
    v0_enu: Sequence[float] = (0.0, 0.0, 0.0),
    dt_s: float = 0.01,
    sample_at: Sequence[float] = (),
    mirror: bool = False,
) -> dict[float, tuple[FloatArray, FloatArray]]:
    """One acceleration-only experiment from a PX4 position hold at 10 m: the vehicle starts
    at ``v0_enu`` with its hold's thrust (which balances its attitude errors), then flies
    ``accel(t)``. Returns {t: (position, velocity)} at the ``sample_at`` times (ENU)."""
    m = Px4SihModel(np.array([0.0, 0.0, 10.0]), params, seed=seed, mirror=mirror)
    # the position hold's velocity integrator had balanced the errors: true acceleration 0
    e = m.tilt_error.value
    c, s = math.cos(m.yaw_error_rad), math.sin(m.yaw_error_rad)
    m.thrust_acc_enu_m_s2 = np.array(
        [c * e[0] + s * e[1], -s * e[0] + c * e[1], -m.hover_bias_m_s2]
    )
    m.vel_enu_m_s = np.asarray(v0_enu, dtype=float).copy()
    lim = Limits()
    out: dict[float, tuple[FloatArray, FloatArray]] = {}
    todo = sorted(sample_at)
    n = round(duration_s / dt_s)
    for i in range(n + 1):
        t = i * dt_s
        while todo and t >= todo[0] - 1e-9:
            out[todo.pop(0)] = (m.pos_enu_m.copy(), m.vel_enu_m_s.copy())
        if i == n:
            break
        ref = Reference(acc_m_s2=np.asarray(accel(t), dtype=float))
        m.step(ref, np.zeros(3), dt_s, lim)
    return out


def north_step(t: float) -> tuple[float, float, float]:
    return (0.0, 1.0, 0.0) if t < 3.0 else (0.0, 0.0, 0.0)


def up_step(t: float) -> tuple[float, float, float]:
    return (0.0, 0.0, 1.0) if t < 1.0 else (0.0, 0.0, 0.0)


def zero(t: float) -> tuple[float, float, float]:
    return (0.0, 0.0, 0.0)


def recorded_initial_velocities(path: Path = RECORDING) -> dict[str, list[list[float]]]:
    """Each run's truth velocity (ENU) at the start of accel_north, accel_up, zero_accel."""
    meta, runs = load(path)
    out: dict[str, list[list[float]]] = {}
    for name in ("accel_north", "accel_up", "zero_accel"):
        rows = []
        for rm, d in zip(meta["runs"], runs, strict=True):
            t0 = _segment(rm, name)["t_start"]
            tr = d["truth"].astype(np.float64)
            rows.append([float(np.interp(t0, d["truth_t"], tr[:, 3 + i])) for i in range(3)])
        out[name] = rows
    return out


def profile_numbers(
    params: Px4SihParams,
    seeds: int = 64,
    v0: dict[str, list[list[float]]] | None = None,
    experiments: Sequence[str] = ("north", "up", "zero"),
) -> dict[str, dict[str, float]]:
    """The recorded experiments flown by the profile: mean and sd over ``seeds`` vehicles in
    antithetic pairs (a seed and its mirror: their random errors cancel in the mean, so the
    mean is the profile's mean response to within the heading error's cos δ, not a sample of
    it), each pair started from one of the recorded runs' initial velocities in turn."""
    v0 = v0 or recorded_initial_velocities()
    res: dict[str, list[float]] = {k: [] for k in ("v_north_3s", "v_north_6s", "v_north_9s")}
    res |= {k: [] for k in ("v_up_1s", "v_up_2s", "drift_h_30s", "drift_up_30s", "v_east_3s")}
    for k in range(seeds):
        seed, mirror, run = 1000 + k // 2, bool(k % 2), (k // 2) % 4
        if "north" in experiments:
            r = fly(
                params,
                seed,
                north_step,
                9.0,
                v0["accel_north"][run],
                sample_at=(0, 3, 6, 9),
                mirror=mirror,
            )
            res["v_north_3s"].append(float(r[3][1][1]))
            res["v_north_6s"].append(float(r[6][1][1]))
            res["v_north_9s"].append(float(r[9][1][1]))
            res["v_east_3s"].append(float(r[3][1][0]))
        if "up" in experiments:
            r = fly(
                params, seed, up_step, 2.0, v0["accel_up"][run], sample_at=(1, 2), mirror=mirror
            )
            res["v_up_1s"].append(float(r[1][1][2]))
            res["v_up_2s"].append(float(r[2][1][2]))
        if "zero" in experiments:
            r = fly(
                params,
                seed,
                zero,
                30.0,
                v0["zero_accel"][run],
                dt_s=0.02,
                sample_at=(0, 30),
                mirror=mirror,
            )
            d = r[30][0] - r[0][0]
            res["drift_h_30s"].append(float(math.hypot(d[0], d[1])))
            res["drift_up_30s"].append(float(d[2]))
    return {
        k: {"mean": float(np.mean(v)), "sd": float(np.std(v, ddof=1)), "n": len(v)}
        for k, v in res.items()
        if v
    }


# -- the position hold: truth, estimate and their errors, closed on the estimate -----------------

#: per ENU axis, over a position hold: RMS of truth − setpoint, estimate − setpoint, estimate −
#: truth (position) and of the velocity estimate − truth, and the correlation of (estimate −
#: setpoint) with (estimate − truth): negative on PX4, where the truth moves in ways the
#: estimate misses (its attitude errors), positive for an error independent of the vehicle
HOLD_KEYS = ("truth_vs_sp", "est_vs_sp", "est_minus_truth", "vel_err", "corr_est_sp_err")
HOLD_GAINS = ("MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_Z_P")


def _hold_stats(tv: FloatArray, e: FloatArray, ev: FloatArray) -> dict[str, list[float]]:
    c = tv + e

    def rms(a: FloatArray) -> list[float]:
        return [float(x) for x in np.sqrt(np.mean(a**2, axis=0))]

    corr = np.mean((c - c.mean(0)) * (e - e.mean(0)), axis=0) / (c.std(0) * e.std(0))
    return {
        "truth_vs_sp": rms(tv),
        "est_vs_sp": rms(c),
        "est_minus_truth": rms(e),
        "vel_err": rms(ev),
        "corr_est_sp_err": [float(x) for x in corr],
    }


def _mean_sd(rows: list[dict[str, list[float]]]) -> dict[str, dict[str, list[float]]]:
    return {
        k: {
            "mean": np.mean([r[k] for r in rows], axis=0).tolist(),
            "sd": np.std([r[k] for r in rows], axis=0, ddof=1).tolist(),
        }
        for k in HOLD_KEYS
    }


def recorded_hold(
    path: Path, segment: str = "ekf_hover", skip_s: float = 5.0
) -> tuple[dict[str, dict[str, list[float]]], Limits]:
    """The recording's position hold (``segment``, its first ``skip_s`` left out): HOLD_KEYS
    per ENU axis, mean and sd over its runs; and the PX4 position gains it was flown with."""
    meta, runs = load(path)
    rows = []
    for rm, d in zip(meta["runs"], runs, strict=True):
        s = _segment(rm, segment)
        te, est = _seg(d, "est_pos", s["t_start"] + skip_s, s["t_end"])
        tt, tr = _seg(d, "truth", s["t_start"], s["t_end"] + 1.0)
        truth = np.stack([np.interp(te, tt, tr[:, i]) for i in range(6)], axis=1)
        truth[:, :3] -= np.asarray(rm["origin_enu"])  # into PX4's local frame
        sp = np.asarray(s["start_enu"])
        rows.append(
            _hold_stats(truth[:, :3] - sp, est[:, :3] - truth[:, :3], est[:, 3:6] - truth[:, 3:6])
        )
    env = meta["runs"][0].get("params_env", {})
    d0 = Limits()
    lim = Limits(
        xy_p_per_s=float(env.get("MPC_XY_P", d0.xy_p_per_s)),
        xy_vel_p_per_s=float(env.get("MPC_XY_VEL_P_ACC", d0.xy_vel_p_per_s)),
        xy_vel_i_per_s2=float(env.get("MPC_XY_VEL_I_ACC", d0.xy_vel_i_per_s2)),
        z_p_per_s=float(env.get("MPC_Z_P", d0.z_p_per_s)),
    )
    return _mean_sd(rows), lim


def fly_hold(
    params: Px4SihParams,
    estimate: EstimateErrorParams | InsEstimateParams,
    lim: Limits,
    seed: int,
    duration_s: float = 60.0,
    settle_s: float = 10.0,
    dt_s: float = 0.004,
) -> dict[str, list[float]]:
    """One profile vehicle holding a point at 10 m for ``duration_s`` after ``settle_s``,
    PX4's position loop closed on its estimate as the shim closes it (``Vehicle._on_estimate``:
    the setpoint shifted by −error, the velocity target by −velocity error); HOLD_KEYS."""
    m = Px4SihModel(np.array([0.0, 0.0, 10.0]), params, seed=(1, seed))
    est = make_estimate(estimate, (1,), seed)  # as a shim vehicle of sysid ``seed`` seeds it
    sp = np.array([0.0, 0.0, 10.0])
    hold = Reference(pos_m=sp)
    rows = []
    every = max(1, round(0.032 / dt_s))  # PX4's estimate rate in the recording (~30 Hz)
    for i in range(round((settle_s + duration_s) / dt_s)):
        est.step(dt_s, m.missed_acc_enu_m_s2)
        m.step(reference_on_estimate(hold, est.pos_enu_m, est.vel_enu_m_s), _ZERO3, dt_s, lim)
        if i % every == 0 and i * dt_s >= settle_s:
            rows.append(np.concatenate([m.pos_enu_m - sp, est.pos_enu_m, est.vel_enu_m_s]))
    r = np.array(rows)
    return _hold_stats(r[:, :3], r[:, 3:6], r[:, 6:9])


def hold_numbers(
    params: Px4SihParams,
    estimate: EstimateErrorParams | InsEstimateParams,
    lim: Limits,
    seeds: int = 8,
) -> dict[str, dict[str, list[float]]]:
    """``fly_hold`` over ``seeds`` vehicles: HOLD_KEYS per ENU axis, mean and sd."""
    return _mean_sd([fly_hold(params, estimate, lim, k) for k in range(seeds)])


def profile_from_conditions(
    path: Path,
) -> tuple[Px4SihParams, EstimateErrorParams | InsEstimateParams]:
    """The ``px4_sih`` dynamics and the estimate of a condition preset (profile) file."""
    doc = load_yaml(path)
    dyn = Px4SihDynamics(**{k: v for k, v in doc["dynamics"].items() if k != "kind"})
    en = dict(doc.get("estimate_noise") or {"kind": "ekf"})
    est = estimate_params_of(KINDS["estimate_noise"][en.pop("kind")](**en))  # type: ignore[arg-type]
    if est is None:
        raise ValueError(f"{path}: estimate_noise kind none has nothing to fly on")
    return Px4SihParams(**dyn.params()), est


def fit_ins(
    recordings: Sequence[Path],
    params: Px4SihParams,
    seeds: int = 8,
    filter_acc: Sequence[float] = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0),
    acc_error_sd: Sequence[float] = (0.0, 0.1, 0.2, 0.3),
    acc_error_tau: Sequence[float] = (1.0, 5.0),
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The ``estimate_noise: {kind: ins}`` parameters that PX4's position holds in
    ``recordings`` show best, per ENU axis over a grid of (filter_acc_noise, acc_error sd,
    acc_error tau): the least sum of squared log ratios of the flown to the recorded
    truth − setpoint, estimate − setpoint, estimate − truth and velocity errors (HOLD_KEYS
    but the correlation, which is the check), each recording's hold flown with its own PX4
    gains. The axes barely interact (only through the heading error), so one flight per grid
    point serves all three. Slow: a few minutes."""
    targets = [recorded_hold(p) for p in recordings]
    keys = ("truth_vs_sp", "est_vs_sp", "est_minus_truth", "vel_err")
    best: list[tuple[float, tuple[float, float, float]]] = [(math.inf, (0.0, 0.0, 1.0))] * 3
    for q in filter_acc:
        for sd in acc_error_sd:
            for tau in acc_error_tau if sd > 0 else acc_error_tau[:1]:
                ep = InsEstimateParams(
                    filter_acc_noise_m_s2=(q, q, q),
                    acc_error_sd_m_s2=(sd, sd, sd),
                    acc_error_tau_s=(tau, tau, tau),
                )
                cost = np.zeros(3)
                for rec, lim in targets:
                    flown = hold_numbers(params, ep, lim, seeds)
                    for k in keys:
                        ratio = np.asarray(flown[k]["mean"]) / np.asarray(rec[k]["mean"])
                        cost += np.log(ratio) ** 2
                for i in range(3):
                    if cost[i] < best[i][0]:
                        best[i] = (float(cost[i]), (q, sd, tau))
                if progress:
                    c = np.round(cost, 3).tolist()
                    progress(f"filter_acc {q} acc_error {sd}/{tau} s: cost E/N/U {c}")
    return {
        "filter_acc_noise_m_s2": [b[1][0] for b in best],
        "acc_error_sd_m_s2": [b[1][1] for b in best],
        "acc_error_tau_s": [b[1][2] for b in best],
        "cost": [b[0] for b in best],
    }


RECORDED_KEYS = {
    "v_north_3s": ("accel_north", "v_north_3s"),
    "v_north_6s": ("accel_north", "v_north_6s"),
    "v_north_9s": ("accel_north", "v_north_9s"),
    "v_up_1s": ("accel_up", "v_up_1s"),
    "v_up_2s": ("accel_up", "v_up_2s"),
    "drift_h_30s": ("zero_accel", "drift_h_30s"),
}


def recorded_numbers(path: Path = RECORDING) -> dict[str, dict[str, float]]:
    """The recording's numbers for the same quantities (mean, sd over its runs)."""
    meta, _ = load(path)
    out = {k: dict(meta["summary"][seg][key]) for k, (seg, key) in RECORDED_KEYS.items()}
    dz = meta["summary"]["zero_accel"]["drift_enu_30s"]
    out["drift_up_30s"] = {k: dz[k][2] for k in ("mean", "sd", "min", "max")}
    ve = meta["summary"]["accel_north"]["v_enu_3s"]
    out["v_east_3s"] = {k: ve[k][0] for k in ("mean", "sd", "min", "max")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--recording", type=Path, default=RECORDING)
    ap.add_argument("--seeds", type=int, default=64, help="vehicles flown per experiment")
    ap.add_argument(
        "--wander",
        choices=("ekf_hover", "zero_accel"),
        default="ekf_hover",
        help="segment the tilt error's wander is fitted in: the 60 s position hold (the default "
        "profile's) or the 30 s of zero acceleration, which is how followers fly",
    )
    ap.add_argument(
        "--replay",
        type=Path,
        default=None,
        metavar="RECORDING",
        help="fit the horizontal lag and dead time to this recording's accel_replay segments "
        "(formation commands flown open loop: tools/px4/record_responses.py --replay)",
    )
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    ap.add_argument(
        "--hold",
        type=Path,
        action="append",
        default=[],
        metavar="RECORDING",
        help="also fly the position hold of this recording (repeatable; its own PX4 gains) with "
        "--profile's dynamics and estimate and print both",
    )
    ap.add_argument(
        "--profile",
        type=Path,
        default=None,
        help="the condition preset whose profile --hold flies (default: the fitted dynamics "
        "with the fitted ekf estimate noise)",
    )
    ap.add_argument(
        "--fit-ins",
        action="store_true",
        help="fit estimate_noise {kind: ins} to the --hold recordings' holds (a grid, minutes)",
    )
    args = ap.parse_args(argv)
    if args.fit_ins and not args.hold:
        ap.error("--fit-ins needs at least one --hold RECORDING")
    f = fit(args.recording, args.wander, args.replay)
    params = Px4SihParams(**f["params"])
    ours = profile_numbers(params, args.seeds, recorded_initial_velocities(args.recording))
    rec = recorded_numbers(args.recording)
    print(f"fitted on {f['recording']}:")
    for k, v in f["params"].items():
        print(f"  {k:22s} {v}")
    print(f"  (thrust gain {f['thrust_gain']:.3f}: 1 = truth accelerates by g·tilt)")
    print("estimate_noise (kind ekf), E / N / U:")
    for k, v in f["estimate_noise"].items():
        print(f"  {k:22s} {v}")
    print(f"\n{'quantity':14s} {'PX4 mean ± sd (4 runs)':>26s}   {'profile mean ± sd':>22s}")
    for k in rec:
        r, o = rec[k], ours[k]
        print(
            f"{k:14s} {r['mean']:+9.3f} ± {r['sd']:.3f}          {o['mean']:+9.3f} ± {o['sd']:.3f}"
        )
    holds: dict[str, Any] = {}
    if args.hold:
        if args.profile is not None:
            dyn, est = profile_from_conditions(args.profile)
        else:
            dyn, est = (
                params,
                EstimateErrorParams(**{k: tuple(v) for k, v in f["estimate_noise"].items()}),
            )
        if args.fit_ins:
            print("\nfitting estimate_noise {kind: ins} to the holds (grid) ...", flush=True)
            ins = fit_ins(args.hold, dyn, progress=lambda m: print("  " + m, flush=True))
            print("estimate_noise (kind ins), E / N / U:")
            for k, v in ins.items():
                print(f"  {k:22s} {v}")
            holds["fit_ins"] = ins
            est = InsEstimateParams(
                filter_acc_noise_m_s2=tuple(ins["filter_acc_noise_m_s2"]),
                acc_error_sd_m_s2=tuple(ins["acc_error_sd_m_s2"]),
                acc_error_tau_s=tuple(ins["acc_error_tau_s"]),
            )
        for path in args.hold:
            rh, lim = recorded_hold(path)
            oh = hold_numbers(dyn, est, lim)
            holds[str(path)] = {"recorded": rh, "profile": oh}
            print(
                f"\nposition hold of {path.name} (MPC_XY_P {lim.xy_p_per_s}, MPC_XY_VEL_P_ACC "
                f"{lim.xy_vel_p_per_s}, MPC_Z_P {lim.z_p_per_s}), E / N / U, PX4 | profile:"
            )
            for k in HOLD_KEYS:
                pm, om = rh[k]["mean"], oh[k]["mean"]
                print(
                    f"  {k:16s} {' '.join(f'{x:+.3f}' for x in pm)}  |  "
                    + " ".join(f"{x:+.3f}" for x in om)
                )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"fit": f, "profile": ours, "recorded": rec, "holds": holds}
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
