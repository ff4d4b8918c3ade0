#!/usr/bin/env python3
"""Record real PX4 v1.16 SIH responses to offboard setpoints: ground truth and PX4's estimate.

Each run starts a fresh PX4 SIH instance, arms in Hold, takes off (NAV_TAKEOFF), streams a
position setpoint at 50 Hz before entering OFFBOARD, climbs to --alt, and then flies these
segments (setpoints at 50 Hz, LOCAL_NED):

  ekf_hover     position hold (3576) for 60 s: EKF estimate error (estimate - truth)
  pos_hold      position hold (3576) for 30 s: truth and estimate error vs the setpoint
  accel_north   acceleration only (3135): 1 m/s^2 north for 3 s, then 0 for 6 s
  accel_up      acceleration only (3135): 1 m/s^2 up for 1 s, then 0 for 3 s
  zero_accel    acceleration only (3135): 0 for 30 s (drift)
  pos_vel_line  position + velocity (3520) along a line north at 0.1 m/s for 20 s
  vel_only      velocity only (3527): 0.1 m/s north for 20 s
  accel_replay  acceleration only (3135): a formation follower's own commands, open loop, one
                segment per --replay RUN:ID (the companion record of a fleet run), --replay-s
                long from 5 s into its formation (tools/px4/follower_residual.py --recording
                compares what PX4 did with them to what the profile does)

Every segment starts after at least --settle s of position hold at its start point and carries a
--preroll s of that hold in the recording. Recorded at the rate PX4 sends them: SIH truth
(HIL_STATE_QUATERNION on the SIH display link, asked for at --truth-hz), LOCAL_POSITION_NED and
ATTITUDE_QUATERNION (onboard link, PX4's default 30 / 50 Hz), ATTITUDE_TARGET thrust, heartbeat
modes and the setpoints we sent. All times are PX4 boot seconds (the time_boot_ms / time_usec
of the messages; our own sends are mapped to that clock). Frames: ENU metres; truth about the SIH
start point (SIH_LOC_LAT0/LON0/H0), the estimate in PX4's local frame, whose origin (EKF
origin, GPS_GLOBAL_ORIGIN) is ``origin_enu`` in that truth frame: truth in PX4's local frame =
truth - origin_enu. Quaternions are (w, x, y, z), body FRD to NED, as MAVLink sends them.

Output: one compressed .npz; its ``meta`` entry is JSON (PX4 version, date, machine load,
parameters, segments with start/end times and setpoints, per-run summaries). ``--summary FILE``
prints the step-response numbers of an existing recording.

examples:
  tools/px4/record_responses.py --runs 4 --out tests/data/px4/responses-v1.16.0.npz
  tools/px4/record_responses.py --runs 1 --segments accel_north,accel_up --out /tmp/a.npz
  tools/px4/record_responses.py --netns --runs 4     # own network namespace (needs root)
  tools/px4/record_responses.py --summary tests/data/px4/responses-v1.16.0.npz
  tools/px4/record_responses.py --runs 1 --segments accel_replay --replay out/RUN:5 \
      --replay out/RUN:7 --conditions configs/conditions/px4-sih-ekf.yaml --out /tmp/r.npz
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import math
import os
import platform
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fleet.px4 import (
    Px4Sih,
    Received,
    default_px4_dir,
    exit_on_sigterm,
    reexec_in_private_netns,
)
from formation.scenario import load_yaml
from tools.px4.flight import (
    MASK_ACCEL,
    MASK_POS,
    MASK_POS_VEL,
    MASK_VEL,
    Flight,
    llh_to_enu,
)

SEGMENTS = (
    "ekf_hover",
    "pos_hold",
    "accel_north",
    "accel_up",
    "zero_accel",
    "pos_vel_line",
    "vel_only",
    "accel_replay",
)
#: what a recording flies unless told: every segment but accel_replay, which needs --replay
DEFAULT_SEGMENTS = tuple(s for s in SEGMENTS if s != "accel_replay")
SETPOINT_HZ = 50.0
Vec3 = tuple[float, float, float]
FORMAT_VERSION = 1


def loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def ned(v: tuple[float, float, float]) -> tuple[float, float, float]:
    """ENU ↔ NED (the same swap both ways)."""
    return (v[1], v[0], -v[2])


class Recorder:
    """Collects one run's streams (PX4 boot time) from a Flight's callbacks."""

    def __init__(self, f: Flight) -> None:
        self.f = f
        self.truth: list[tuple[float, ...]] = []
        self.est_pos: list[tuple[float, ...]] = []
        self.est_att: list[tuple[float, ...]] = []
        self.thrust: list[tuple[float, ...]] = []
        self.modes: list[tuple[float, int, int, int]] = []
        self.sp: list[tuple[float, ...]] = []
        self._att: deque[tuple[float, float]] = deque(maxlen=40)  # (host t, boot s) of ATTITUDE
        self._last_mode: tuple[int, int, int] | None = None

    def boot_at(self, host_t: float) -> float:
        """PX4 boot time at host time ``host_t``: ATTITUDE (100 Hz) receipt times against their
        time_boot_ms, the least delayed of the last 0.25 s (PX4's clock may run a few % slow
        under load, so the window is short)."""
        if not self._att:
            return math.nan
        latest = self._att[-1][0]
        off = min(h - b for h, b in self._att if latest - h < 0.25)
        return host_t - off

    def boot_now(self) -> float:
        return self.boot_at(time.monotonic())

    def on_message(self, link: str, r: Received) -> None:
        m, kind = r.msg, r.msg.get_type()
        if kind == "HIL_STATE_QUATERNION" and link == "sih":
            # time_usec is 0 on this build: stamp with the receipt time on PX4's clock
            e = llh_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, self.f.ref)
            q = m.attitude_quaternion
            self.truth.append(
                (
                    self.boot_at(r.t),
                    *e,
                    m.vy * 0.01,
                    m.vx * 0.01,
                    -m.vz * 0.01,
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                )
            )
        elif link != "onboard":
            return
        elif kind == "ATTITUDE":
            self._att.append((r.t, m.time_boot_ms * 1e-3))
        elif kind == "LOCAL_POSITION_NED":
            self.est_pos.append((m.time_boot_ms * 1e-3, m.y, m.x, -m.z, m.vy, m.vx, -m.vz))
        elif kind == "ATTITUDE_QUATERNION":
            self.est_att.append((m.time_boot_ms * 1e-3, m.q1, m.q2, m.q3, m.q4))
        elif kind == "ATTITUDE_TARGET":
            self.thrust.append((m.time_boot_ms * 1e-3, m.thrust))
        elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            key = (m.custom_mode, m.base_mode, m.system_status)
            if key != self._last_mode:
                self._last_mode = key
                self.modes.append((self.boot_now(), *key))

    def setpoint(
        self,
        type_mask: int,
        pos: Vec3 = (0.0, 0.0, 0.0),
        vel: Vec3 = (0.0, 0.0, 0.0),
        acc: Vec3 = (0.0, 0.0, 0.0),
    ) -> Any:
        """A LOCAL_NED setpoint from ENU vectors, logged with its boot send time."""
        self.sp.append((self.boot_now(), type_mask, *pos, *vel, *acc))
        return self.f.setpoint(type_mask, pos_ned=ned(pos), vel_ned=ned(vel), acc_ned=ned(acc))


def est_enu(f: Flight) -> tuple[float, float, float]:
    p = f.state.lpn
    return (p.y, p.x, -p.z)


def fly_run(
    args: argparse.Namespace, run: int, log: Callable[[str], None]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    params: dict[str, Any] = {"COM_OBL_RC_ACT": 5}  # a lost stream ends in Hold, not a landing
    params.update(args.param)
    load0 = loadavg()
    with Px4Sih(px4_dir=args.px4, params=params, instances=range(40, 100)) as px4:
        f = Flight(px4, out=None)
        rec = Recorder(f)
        f.user_cb = rec.on_message
        f.connect()
        # the origin of PX4's local frame, in the truth frame
        got: list[Any] = []
        prev = f.user_cb

        def grab(link: str, r: Received) -> None:
            prev(link, r)
            if r.msg.get_type() == "GPS_GLOBAL_ORIGIN":
                got.append(r.msg)

        f.user_cb = grab
        f.command(512, 49)
        f.wait(lambda: bool(got), 3.0)
        f.user_cb = rec.on_message
        o = got[0]
        origin_enu = llh_to_enu(o.latitude * 1e-7, o.longitude * 1e-7, o.altitude * 1e-3, f.ref)
        # truth rate on the SIH display link
        msg = f.sih.mav.command_long_encode(
            f.target, 1, 511, 0, 115, 1e6 / args.truth_hz, 0, 0, 0, 0, 0
        )
        f.sih.send(msg)
        log(
            f"run {run}: PX4 instance {px4.n}, loadavg {load0}, origin_enu "
            f"({origin_enu[0]:+.2f}, {origin_enu[1]:+.2f}, {origin_enu[2]:+.2f})"
        )
        f.pump(1.0)
        f.takeoff_and_offboard()
        hold = est_enu(f)
        target = (hold[0], hold[1], args.alt)

        def stream_hold(p: tuple[float, float, float]) -> None:
            f.stream(lambda t: rec.setpoint(MASK_POS, pos=p), SETPOINT_HZ)

        stream_hold(target)
        f.wait(lambda: abs(est_enu(f)[2] - args.alt) < 0.3, 30.0)
        f.pump(args.settle)
        segments: list[dict[str, Any]] = []
        for name, replay in plan_segments(args):
            if f.state.mode != "OFFBOARD":
                log(f"run {run}: mode {f.state.mode} before {name}: re-entering OFFBOARD")
                f.set_mode(6, 0)
                f.pump(2.0)
            here = est_enu(f)
            start = (here[0], here[1], args.alt)  # back to the working altitude
            stream_hold(start)
            f.pump(args.settle)
            settled = wait_still(f, args.still_m_s, 0.5, 15.0)
            t0 = rec.boot_now()
            t_pre = t0 - args.preroll
            t = f.state.truth
            seg: dict[str, Any] = {
                "name": name,
                "run": run,
                "t_preroll": t_pre,
                "t_start": t0,
                "start_enu": start,
                "settled": settled,
                "truth_v_enu_at_start": [t.vy * 0.01, t.vx * 0.01, -t.vz * 0.01],
                "phases": [],
            }
            if replay is not None:
                seg["replay"] = {"source": replay.source, "id": replay.vid, "t0_s": replay.t0_s}
            fly_segment(f, rec, name, start, seg, args, replay)
            seg["t_end"] = rec.boot_now()
            seg["mode_at_end"] = f.state.mode
            segments.append(seg)
            e = f.truth_enu() or (math.nan, math.nan, math.nan)
            log(
                f"run {run}: {name} done ({seg['t_end'] - t0:.1f} s), mode {f.state.mode}, truth "
                f"({e[0]:+.1f}, {e[1]:+.1f}, {e[2]:+.1f})"
            )
        f.stream(None)
        t_stop = time.monotonic()
        f.close()
    arrays = to_arrays(rec, segments, args.preroll)
    meta = {
        "run": run,
        "instance": px4.n,
        "loadavg_start": load0,
        "loadavg_end": loadavg(),
        "params_env": params,
        "sih_ref_lat_lon_alt": f.ref,
        "origin_enu": origin_enu,
        "gps_global_origin": [o.latitude, o.longitude, o.altitude],
        "segments": segments,
        "wall_s": t_stop - px4.t_start,
    }
    return arrays, meta


def held(t_s: np.ndarray, at: Any) -> Any:
    """Index (or indices) of the sample of increasing ``t_s`` in force at ``at``: a stream held
    between its samples, the first before it starts and the last after it ends."""
    return np.clip(np.searchsorted(t_s, at, side="right") - 1, 0, len(t_s) - 1)


class Replay:
    """A follower's acceleration commands from a fleet run (its companion record): ENU
    m/s², held between frames, from ``t0_s`` (5 s into the formation) for ``duration_s``."""

    def __init__(self, spec: str, duration_s: float) -> None:
        run, sep, vid = spec.rpartition(":")
        if not sep or not vid.isdigit():
            raise ValueError(f"--replay: expected RUN_DIR:ID, got {spec!r}")
        self.source, self.vid = run, int(vid)
        recs = sorted(Path(run).rglob(f"companion-{self.vid}.npz"))
        metas = sorted(Path(run).rglob("run.json"))
        if not recs or not metas:
            raise ValueError(f"--replay: {run} has no companion-{self.vid}.npz and run.json")
        c = np.load(recs[0], allow_pickle=True)
        t, a = np.asarray(c["t_s"], float), np.asarray(c["accel_cmd_enu"], float)
        self.t0_s = float(json.loads(metas[0].read_text())["t0_s"]) + 5.0
        keep = (t >= self.t0_s) & (t <= self.t0_s + duration_s) & np.isfinite(a).all(axis=1)
        if keep.sum() < 50:
            raise ValueError(f"--replay: {recs[0]} has no {duration_s:g} s of formation commands")
        self.t_s, self.acc = t[keep] - self.t0_s, a[keep]
        self.duration_s = min(duration_s, float(self.t_s[-1]))

    def at(self, s: float) -> Vec3:
        a = self.acc[int(held(self.t_s, s))]
        return (float(a[0]), float(a[1]), float(a[2]))


def plan_segments(args: argparse.Namespace) -> list[tuple[str, Replay | None]]:
    """The segments in order, ``accel_replay`` once per --replay."""
    out: list[tuple[str, Replay | None]] = []
    for name in args.segments:
        if name == "accel_replay":
            out += [(name, r) for r in args.replays]
        else:
            out.append((name, None))
    return out


def wait_still(f: Flight, v_max: float, hold_s: float, timeout_s: float) -> bool:
    """Pump until the truth speed stayed below ``v_max`` for ``hold_s`` (host s); False on
    timeout (the segment then starts anyway, marked unsettled)."""
    t_ok: float | None = None
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        f.pump(0.02)
        t = f.state.truth
        speed = math.sqrt(t.vx**2 + t.vy**2 + t.vz**2) * 0.01
        now = time.monotonic()
        if speed >= v_max:
            t_ok = None
        elif t_ok is None:
            t_ok = now
        elif now - t_ok >= hold_s:
            return True
    return False


def fly_segment(
    f: Flight,
    rec: Recorder,
    name: str,
    start: tuple[float, float, float],
    seg: dict[str, Any],
    args: argparse.Namespace,
    replay: Replay | None = None,
) -> None:
    def phase(label: str, fn: Callable[[float], Any], dur: float, **info: Any) -> None:
        t_start = rec.boot_now()
        seg["phases"].append({"label": label, "t": t_start, "duration_s": dur, **info})
        f.stream(fn, SETPOINT_HZ)
        while rec.boot_now() - t_start < dur:  # durations on PX4's clock
            f.pump(0.02)
            e = f.truth_enu()
            if e is not None and e[2] < args.min_alt:  # about to hit the ground: abort
                seg["aborted"] = f"truth altitude {e[2]:.2f} m < {args.min_alt} m"
                f.stream(lambda t: rec.setpoint(MASK_POS, pos=start), SETPOINT_HZ)
                return

    zero = (0.0, 0.0, 0.0)
    if name in ("ekf_hover", "pos_hold"):
        dur = 60.0 if name == "ekf_hover" else 30.0
        phase(
            "hold",
            lambda t: rec.setpoint(MASK_POS, pos=start),
            dur,
            type_mask=MASK_POS,
            pos_enu=start,
        )
    elif name == "accel_north":
        a = (0.0, 1.0, 0.0)
        phase(
            "accel", lambda t: rec.setpoint(MASK_ACCEL, acc=a), 3.0, type_mask=MASK_ACCEL, acc_enu=a
        )
        if "aborted" not in seg:
            phase(
                "zero",
                lambda t: rec.setpoint(MASK_ACCEL, acc=zero),
                6.0,
                type_mask=MASK_ACCEL,
                acc_enu=zero,
            )
    elif name == "accel_up":
        a = (0.0, 0.0, 1.0)
        phase(
            "accel", lambda t: rec.setpoint(MASK_ACCEL, acc=a), 1.0, type_mask=MASK_ACCEL, acc_enu=a
        )
        if "aborted" not in seg:
            phase(
                "zero",
                lambda t: rec.setpoint(MASK_ACCEL, acc=zero),
                3.0,
                type_mask=MASK_ACCEL,
                acc_enu=zero,
            )
    elif name == "zero_accel":
        phase(
            "zero",
            lambda t: rec.setpoint(MASK_ACCEL, acc=zero),
            30.0,
            type_mask=MASK_ACCEL,
            acc_enu=zero,
        )
    elif name == "pos_vel_line":
        v = (0.0, 0.1, 0.0)
        t_boot0 = rec.boot_now()

        def line(t: float) -> Any:
            s = rec.boot_now() - t_boot0
            p = (start[0] + v[0] * s, start[1] + v[1] * s, start[2] + v[2] * s)
            return rec.setpoint(MASK_POS_VEL, pos=p, vel=v)

        phase("line", line, 20.0, type_mask=MASK_POS_VEL, vel_enu=v, pos0_enu=start)
    elif name == "vel_only":
        v = (0.0, 0.1, 0.0)
        phase("vel", lambda t: rec.setpoint(MASK_VEL, vel=v), 20.0, type_mask=MASK_VEL, vel_enu=v)
    elif name == "accel_replay" and replay is not None:
        t_boot0 = rec.boot_now()
        phase(
            "replay",
            lambda t: rec.setpoint(MASK_ACCEL, acc=replay.at(rec.boot_now() - t_boot0)),
            replay.duration_s,
            type_mask=MASK_ACCEL,
        )
    else:
        raise ValueError(f"unknown segment {name!r}")


def to_arrays(
    rec: Recorder, segments: list[dict[str, Any]], preroll: float
) -> dict[str, np.ndarray]:
    """The run's streams, kept only inside segments (preroll .. end + 0.5 s), as float32."""
    spans = [(s["t_preroll"] - 0.1, s["t_end"] + 0.5) for s in segments]

    def keep(rows: list[tuple[float, ...]], width: int) -> np.ndarray:
        a = np.asarray(rows, dtype=np.float64).reshape(-1, width)
        if not len(a):
            return a.astype(np.float32)
        m = np.zeros(len(a), dtype=bool)
        for lo, hi in spans:
            m |= (a[:, 0] >= lo) & (a[:, 0] <= hi)
        return a[m]

    sp = keep(rec.sp, 11)
    if len(sp) > 2:  # piecewise-constant streams: keep only the rows where the setpoint changes
        same = np.all(sp[1:, 1:] == sp[:-1, 1:], axis=1)
        m = np.ones(len(sp), dtype=bool)
        m[1:-1] = ~(same[:-1] & same[1:])
        sp = sp[m]
    out = {
        "truth": keep(rec.truth, 11),
        "est_pos": keep(rec.est_pos, 7),
        "est_att": keep(rec.est_att, 5),
        "thrust": keep(rec.thrust, 2),
        "setpoints": sp,
        "modes": np.asarray(rec.modes, dtype=np.float64).reshape(-1, 4),
    }
    res: dict[str, np.ndarray] = {}
    for k, a in out.items():
        if k == "modes":
            res[k] = a
            continue
        res[k + "_t"] = a[:, 0].astype(np.float64)
        res[k] = a[:, 1:].astype(np.float32)
    res["truth_t"] = monotone_stamps(res["truth_t"], 0.004)
    res["setpoints_t"] = monotone_stamps(res["setpoints_t"], 0.0)
    return quantize(res)


def monotone_stamps(t: np.ndarray, min_step_s: float) -> np.ndarray:
    """Receipt-mapped stamps made increasing: a host stall (up to ~80 ms seen) delivers several
    samples late in a burst, which then look later than the next on-time one; pull each sample
    back to at most ``min_step_s`` before its successor (delays only ever add)."""
    if len(t) < 2:
        return t
    k = np.arange(len(t)) * min_step_s
    u = np.minimum.accumulate((t - k)[::-1])[::-1]
    return u + k


# Grid steps (powers of two, so the float32 values are exact multiples and compress well),
# far below what the data can resolve: truth is degE7 / mm / cm/s and its time a few ms.
QUANT: dict[str, float | list[float]] = {
    "truth_t": 2.0**-12,  # s (truth is stamped on receipt: ms uncertain)
    "truth": [2.0**-10] * 6 + [2.0**-14] * 4,  # m, m/s, quaternion
    "est_pos": [2.0**-10] * 6,  # m, m/s
    "est_att": [2.0**-14] * 4,
    "thrust": [2.0**-14],
}


def quantize(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Round the recorded streams onto the QUANT grids (estimate times are exact ms: kept)."""
    out = dict(arrays)
    for k, step in QUANT.items():
        if k in out and len(out[k]):
            st = np.asarray(step, dtype=np.float64)
            out[k] = (np.round(out[k].astype(np.float64) / st) * st).astype(out[k].dtype)
    return out


FRAMES = (
    "ENU metres. truth: about the SIH start point (SIH_LOC_LAT0/LON0/H0, flat-earth projection); "
    "est_pos and setpoints: PX4's local frame (EKF origin = GPS_GLOBAL_ORIGIN), which sits at "
    "runs[k].origin_enu in the truth frame, so truth in PX4's frame = truth - origin_enu. "
    "Quaternions (w, x, y, z) rotate body FRD to NED. Times: PX4 boot seconds."
)
COLUMNS = {
    "truth": "east north up [m], v_east v_north v_up [m/s], qw qx qy qz (SIH truth; "
    "HIL_STATE_QUATERNION.time_usec is 0 on this build, so truth_t is the receipt time mapped "
    "to PX4's boot clock, a few ms uncertain, made increasing after host stalls)",
    "est_pos": "east north up [m], v_east v_north v_up [m/s] (LOCAL_POSITION_NED, PX4 frame)",
    "est_att": "qw qx qy qz (ATTITUDE_QUATERNION)",
    "thrust": "normalised collective thrust (ATTITUDE_TARGET)",
    "setpoints": "type_mask, pos e n u [m], vel e n u [m/s], acc e n u [m/s^2] as sent (ENU); "
    "only the rows where the setpoint changes (a constant setpoint streamed at setpoint_hz "
    "between them)",
    "modes": "boot s, custom_mode, base_mode, system_status at each HEARTBEAT change",
}


# -- analysis (used by --summary and stored in meta) ----------------------------------------------
def _interp(t: np.ndarray, tt: np.ndarray, yy: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, tt, yy[:, i]) for i in range(yy.shape[1])], axis=1)


def _seg(d: dict[str, np.ndarray], k: str, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    t, y = d[k + "_t"], d[k].astype(np.float64)
    m = (t >= lo) & (t <= hi)
    return t[m], y[m]


def _corr_time(x: np.ndarray, dt: float) -> float:
    """1/e time of the autocorrelation of ``x`` (mean removed), seconds."""
    x = x - x.mean()
    if not np.any(x):
        return math.nan
    n = len(x)
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac /= ac[0]
    below = np.nonzero(ac < math.exp(-1))[0]
    return float(below[0] * dt) if len(below) else math.inf


def analyse_run(d: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Step-response numbers of one run (truth unless named est)."""
    origin = np.asarray(meta["origin_enu"])
    out: dict[str, Any] = {}
    for s in meta["segments"]:
        name, t0, t1 = s["name"], s["t_start"], s["t_end"]
        tt, tr = _seg(d, "truth", s["t_preroll"], t1)
        te, es = _seg(d, "est_pos", s["t_preroll"], t1)
        if len(tt) < 10 or len(te) < 10:
            continue

        def v_at(t: float, i: int, t0: float = t0, tt: Any = tt, tr: Any = tr) -> float:
            return float(np.interp(t0 + t, tt, tr[:, 3 + i]))

        def p_at(t: float, i: int, t0: float = t0, tt: Any = tt, tr: Any = tr) -> float:
            return float(np.interp(t0 + t, tt, tr[:, i]))

        r: dict[str, Any] = {"aborted": s.get("aborted")}
        t_sw = s["phases"][1]["t"] - t0 if len(s["phases"]) > 1 else math.nan
        if name == "accel_north":
            r |= {
                "v_north_at_switch": v_at(t_sw, 1),
                "v_north_3s": v_at(3.0, 1),
                "v_north_6s": v_at(6.0, 1),
                "v_north_9s": v_at(9.0, 1),
                "v_north_peak": float(tr[(tt >= t0) & (tt <= t1), 4].max()),
                "d_north_9s": p_at(9.0, 1) - p_at(0.0, 1),
                "d_east_9s": p_at(9.0, 0) - p_at(0.0, 0),
                "d_up_9s": p_at(9.0, 2) - p_at(0.0, 2),
                "v_enu_0s": [v_at(0.0, i) for i in range(3)],
                "v_enu_3s": [v_at(3.0, i) for i in range(3)],
                "tilt_deg_mean_1_3s": _tilt_mean(tt, tr, t0 + 1.0, t0 + t_sw),
                "tilt_acc_est_minus_truth_ne": _tilt_diff(d, tt, tr, t0, t1),
            }
        elif name == "accel_up":
            r |= {
                "v_up_0s": v_at(0.0, 2),
                "v_up_at_switch": v_at(t_sw, 2),
                "v_up_1s": v_at(1.0, 2),
                "v_up_2s": v_at(2.0, 2),
                "v_up_4s": v_at(4.0, 2),
                "v_up_peak": float(tr[(tt >= t0) & (tt <= t1), 5].max()),
                "d_up_4s": p_at(4.0, 2) - p_at(0.0, 2),
            }
        elif name == "zero_accel":
            dur = min(30.0, t1 - t0)
            dd = [p_at(dur, i) - p_at(0.0, i) for i in range(3)]
            r |= {
                "tilt_acc_est_minus_truth_ne": _tilt_diff(d, tt, tr, t0, t1),
                "duration_s": dur,
                "drift_enu_30s": dd,
                "drift_norm_30s": float(np.linalg.norm(dd)),
                "drift_h_30s": float(np.hypot(dd[0], dd[1])),
            }
        elif name in ("pos_hold", "ekf_hover"):
            sp = np.asarray(s["start_enu"])
            m = (tt >= t0) & (tt <= t1)
            et = tr[m, :3] - origin - sp  # truth in PX4's frame minus the setpoint
            m2 = (te >= t0) & (te <= t1)
            ee = es[m2, :3] - sp
            r |= _err_stats("truth_vs_sp", et) | _err_stats("est_vs_sp", ee)
        elif name == "pos_vel_line":
            v = np.asarray(s["phases"][0]["vel_enu"])
            m = (tt >= t0) & (tt <= t1)
            ref = np.asarray(s["start_enu"]) + np.outer(tt[m] - t0, v)
            et = tr[m, :3] - origin - ref
            m2 = (te >= t0) & (te <= t1)
            ref2 = np.asarray(s["start_enu"]) + np.outer(te[m2] - t0, v)
            r |= _err_stats("truth_vs_line", et) | _err_stats("est_vs_line", es[m2, :3] - ref2)
            r["truth_v_north_mean"] = float(tr[m, 4].mean())
        elif name == "vel_only":
            m = (tt >= t0) & (tt <= t1)
            ve = tr[m, 3:6] - np.asarray(s["phases"][0]["vel_enu"])
            r |= {
                "vel_err_rms": [float(x) for x in np.sqrt((ve**2).mean(0))],
                "truth_v_north_mean": float(tr[m, 4].mean()),
                "d_enu_20s": [p_at(min(20.0, t1 - t0), i) - p_at(0.0, i) for i in range(3)],
            }
        if name == "ekf_hover":
            r |= ekf_error(d, meta, s["t_start"], s["t_end"])
        out[name] = r
    return out


def _tilt_mean(tt: np.ndarray, tr: np.ndarray, lo: float, hi: float) -> float:
    """Mean tilt [deg] of the body z axis from vertical, truth quaternions in [lo, hi]."""
    m = (tt >= lo) & (tt <= hi)
    q = tr[m, 6:10]
    if not len(q):
        return math.nan
    cz = 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    return float(np.degrees(np.arccos(np.clip(cz, -1, 1))).mean())


def _tilt_diff(
    d: dict[str, np.ndarray], tt: np.ndarray, tr: np.ndarray, lo: float, hi: float
) -> list[float]:
    """Mean estimated-minus-true g*tilt (N, E) [m/s^2] over [lo, hi]: the horizontal
    acceleration error an EKF attitude error adds under acceleration-only control."""
    ta, qa = _seg(d, "est_att", lo, hi)
    if not len(ta):
        return [math.nan, math.nan]
    ge = _tilt_acc_ne(qa) - _tilt_acc_ne(_nearest(ta, tt, tr[:, 6:10]))
    return [float(x) for x in ge.mean(0)]


def _err_stats(prefix: str, e: np.ndarray) -> dict[str, Any]:
    h = np.hypot(e[:, 0], e[:, 1])
    return {
        f"{prefix}_rms_enu": [float(x) for x in np.sqrt((e**2).mean(0))],
        f"{prefix}_mean_enu": [float(x) for x in e.mean(0)],
        f"{prefix}_h_rms": float(np.sqrt((h**2).mean())),
        f"{prefix}_h_max": float(h.max()),
        f"{prefix}_up_max_abs": float(np.abs(e[:, 2]).max()),
    }


def ekf_error(
    d: dict[str, np.ndarray], meta: dict[str, Any], t0: float, t1: float
) -> dict[str, Any]:
    """Estimate minus truth (truth interpolated to the estimate's times, both on PX4's clock)."""
    origin = np.asarray(meta["origin_enu"])
    tt, tr = _seg(d, "truth", t0 - 1, t1 + 1)
    te, es = _seg(d, "est_pos", t0, t1)
    tru = _interp(te, tt, tr[:, :6])
    tru[:, :3] -= origin
    err = es - tru
    dt = float(np.median(np.diff(te)))
    ta, qa = _seg(d, "est_att", t0, t1)
    qt = _nearest(ta, tt, tr[:, 6:10])  # no interpolation: q and -q are the same rotation
    ge = _tilt_acc_ne(qa) - _tilt_acc_ne(qt)  # estimated minus true g*tilt [m/s^2], (N, E)
    dta = float(np.median(np.diff(ta)))
    # attitude error angle (deg) and its roll/pitch/yaw parts via the relative quaternion
    w = np.abs(np.sum(qa * qt, axis=1)).clip(max=1.0)
    ang = np.degrees(2 * np.arccos(w))
    yaw_e = np.degrees(np.angle(np.exp(1j * (_yaw(qa) - _yaw(qt)))))
    return {
        "ekf_up_err_without_origin_mean": float((es[:, 2] - tru[:, 2] - origin[2]).mean()),
        "ekf_pos_err_mean_enu": [float(x) for x in err[:, :3].mean(0)],
        "ekf_pos_err_sd_enu": [float(x) for x in err[:, :3].std(0)],
        "ekf_pos_err_rms_enu": [float(x) for x in np.sqrt((err[:, :3] ** 2).mean(0))],
        "ekf_vel_err_mean_enu": [float(x) for x in err[:, 3:].mean(0)],
        "ekf_vel_err_sd_enu": [float(x) for x in err[:, 3:].std(0)],
        "ekf_pos_err_corr_time_s": [_corr_time(err[:, i], dt) for i in range(3)],
        "ekf_vel_err_corr_time_s": [_corr_time(err[:, 3 + i], dt) for i in range(3)],
        "ekf_att_err_deg_rms": float(np.sqrt((ang**2).mean())),
        "ekf_tilt_acc_err_mean_ne": [float(x) for x in ge.mean(0)],
        "ekf_tilt_acc_err_sd_ne": [float(x) for x in ge.std(0)],
        "ekf_tilt_acc_err_corr_time_s": [_corr_time(ge[:, i], dta) for i in range(2)],
        "ekf_yaw_err_deg_mean": float(yaw_e.mean()),
        "ekf_yaw_err_deg_sd": float(yaw_e.std()),
        "est_pos_dt_s": dt,
    }


def _nearest(t: np.ndarray, tt: np.ndarray, yy: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
    i -= (t - tt[i - 1]) < (tt[i] - t)
    return yy[i]


def _tilt_acc_ne(q: np.ndarray) -> np.ndarray:
    """Horizontal acceleration (N, E) [m/s^2] that thrust = g along the body -z axis gives."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    bz_n, bz_e = 2 * (x * z + w * y), 2 * (y * z - w * x)
    return -9.81 * np.stack([bz_n, bz_e], axis=1)


def _yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def combine(per_run: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, sample sd, min, max over runs of every scalar (and vector component)."""
    out: dict[str, Any] = {}
    names = sorted({k for r in per_run for k in r})
    for seg in names:
        rows = [r[seg] for r in per_run if seg in r]
        keys = sorted({k for r in rows for k in r if k != "aborted"})
        o: dict[str, Any] = {"runs": len(rows), "aborted": [r.get("aborted") for r in rows]}
        for k in keys:
            vals = [r[k] for r in rows if k in r]
            a = np.asarray(vals, dtype=float)
            o[k] = {
                "mean": _lst(a.mean(0)),
                "sd": _lst(a.std(0, ddof=1) if len(a) > 1 else a[0] * 0),
                "min": _lst(a.min(0)),
                "max": _lst(a.max(0)),
            }
        out[seg] = o
    return out


def _lst(x: Any) -> Any:
    a = np.asarray(x)
    return float(a) if a.ndim == 0 else [float(v) for v in a]


def load(path: Path) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """(meta, one dict of arrays per run) of a recording."""
    z = np.load(path)
    meta = json.loads(bytes(z["meta"]).decode())
    runs = []
    for r in meta["runs"]:
        k = r["run"]
        runs.append(
            {name[len(f"r{k}_") :]: z[name] for name in z.files if name.startswith(f"r{k}_")}
        )
    return meta, runs


def _fmt(x: Any) -> str:
    if isinstance(x, list):
        return f"[{', '.join(_fmt(y) for y in x)}]"
    return f"{x + 0.0:+.3f}"  # + 0.0: no "-0.000"


def print_summary(meta: dict[str, Any]) -> None:
    print(f"PX4 {meta['px4_version']}, recorded {meta['date']}, {len(meta['runs'])} runs")
    for seg, o in meta["summary"].items():
        print(
            f"\n[{seg}] runs {o['runs']}"
            + (f", aborted {o['aborted']}" if any(o["aborted"]) else "")
        )
        for k, v in o.items():
            if k in ("runs", "aborted"):
                continue
            print(
                f"  {k:32s} mean {_fmt(v['mean'])}  sd {_fmt(v['sd'])}  range {_fmt(v['min'])} .. "
                f"{_fmt(v['max'])}"
            )


def px4_version(px4_dir: Path) -> str:
    readme = (px4_dir / "README.md").read_text(errors="replace")
    return "v1.16.0 (tag commit 6ea3539157)" if "v1.16.0" in readme else "unknown"


def param_arg(text: str) -> tuple[str, float | int]:
    """``NAME=VALUE`` of a PX4 parameter; the value as an int when it is one, else a float."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    try:
        return name.strip(), int(value)
    except ValueError:
        pass
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a number") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--px4",
        type=Path,
        default=default_px4_dir(),
        help="PX4 SIH folder (default: $PX4_SIH_DIR or ../shared/px4)",
    )
    ap.add_argument("--out", type=Path, default=Path("tests/data/px4/responses-v1.16.0.npz"))
    ap.add_argument("--runs", type=int, default=4, help="runs (fresh PX4 instance each)")
    ap.add_argument(
        "--segments",
        default=",".join(DEFAULT_SEGMENTS),
        help=f"comma-separated subset of {','.join(SEGMENTS)} (default: all but accel_replay)",
    )
    ap.add_argument("--alt", type=float, default=10.0, help="working altitude [m] (estimate)")
    ap.add_argument("--settle", type=float, default=6.0, help="position hold before a segment [s]")
    ap.add_argument("--preroll", type=float, default=2.0, help="hold kept before t_start [s]")
    ap.add_argument(
        "--still-m-s",
        type=float,
        default=0.15,
        help="a segment starts once the truth speed stayed below this for 0.5 s (at most 15 s "
        "of waiting; a PX4 position hold moves at 0.23-0.29 m/s median, by the EKF's wander)",
    )
    ap.add_argument("--truth-hz", type=float, default=50.0, help="HIL_STATE_QUATERNION rate")
    ap.add_argument("--min-alt", type=float, default=2.0, help="abort a segment below [m] truth")
    ap.add_argument(
        "--param",
        action="append",
        type=param_arg,
        default=[],
        metavar="NAME=VALUE",
        help="a PX4 parameter set at boot, repeatable (e.g. --param EKF2_ACC_NOISE=1.0)",
    )
    ap.add_argument(
        "--conditions",
        type=Path,
        default=None,
        help="also set the px4_params of this condition file (e.g. "
        "configs/conditions/px4-sih-ekf.yaml); --param wins over it",
    )
    ap.add_argument(
        "--replay",
        action="append",
        default=[],
        metavar="RUN_DIR:ID",
        help="accel_replay: fly follower ID's commands from this fleet run, repeatable",
    )
    ap.add_argument("--replay-s", type=float, default=20.0, help="accel_replay length [s]")
    ap.add_argument("--netns", action="store_true", help="run in a private network namespace")
    ap.add_argument("--summary", type=Path, default=None, help="print the numbers of a recording")
    args = ap.parse_args(argv)
    exit_on_sigterm()
    if args.summary is not None:
        meta, _ = load(args.summary)
        print_summary(meta)
        return 0
    args.segments = [s for s in args.segments.split(",") if s]
    params: dict[str, Any] = {}
    if args.conditions is not None:
        params.update(load_yaml(args.conditions).get("px4_params") or {})
    params.update(dict(args.param))
    args.param = params
    bad = [s for s in args.segments if s not in SEGMENTS]
    if bad:
        ap.error(f"unknown segments {bad}")
    if "accel_replay" in args.segments and not args.replay:
        ap.error("accel_replay needs at least one --replay RUN_DIR:ID")
    if not args.replay_s > 0:
        ap.error(f"--replay-s must be > 0, got {args.replay_s!r}")
    try:
        args.replays = [Replay(r, args.replay_s) for r in args.replay]
    except ValueError as exc:
        ap.error(str(exc))
    if args.netns:
        reexec_in_private_netns()

    def log(s: str) -> None:
        print(f"{datetime.datetime.now():%H:%M:%S} {s}", file=sys.stderr, flush=True)

    arrays: dict[str, np.ndarray] = {}
    runs_meta: list[dict[str, Any]] = []
    per_run: list[dict[str, Any]] = []
    for k in range(args.runs):
        a, m = fly_run(args, k, log)
        for name, v in a.items():
            arrays[f"r{k}_{name}"] = v
        m["summary"] = analyse_run(a, m)
        runs_meta.append(m)
        per_run.append(m["summary"])
        log(f"run {k}: {json.dumps(m['summary'], default=float)[:600]}")
    meta = {
        "format_version": FORMAT_VERSION,
        "px4_version": px4_version(args.px4),
        "px4_dir": str(args.px4),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "args": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in vars(args).items()
            if k != "replays"  # in each replay segment's meta
        },
        "setpoint_hz": SETPOINT_HZ,
        "columns": COLUMNS,
        "quantization": {
            k: v if isinstance(v, float) else sorted(set(v)) for k, v in QUANT.items()
        },
        "frames": FRAMES,
        "runs": runs_meta,
        "summary": combine(per_run),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    args.out.write_bytes(buf.getvalue())
    log(f"wrote {args.out} ({len(buf.getvalue()) / 1e6:.2f} MB)")
    print_summary(meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
