"""The launcher's decisions for one flight (pure): ``LaunchCore`` is fed MQTT messages and
wall-clock time and returns actions (``Publish``, ``Say``, ``Finish``); it never awaits, reads a
clock or touches a socket. ``fleet.flight.fly_once`` is the asyncio shell around it.

Stages: ``WAIT_READY`` (every companion's retained status says phase ``ready``, within
``Timeouts.ready_s``) → ``FLYING`` (``start`` with ``t0_s`` = latest shim sim time +
``START_DELAY_S``, or ``start_at_s`` if that is later: lockstep flights start at a fixed sim
time so that a rerun is bit-identical; progress every ``PROGRESS_EVERY_SIM_S`` of sim time; ends
at ``t0 + duration``, on a refused or unacknowledged start, a stalled shim, an interrupt or a
failure) → ``HOLDING`` (``hold`` until every vehicle acknowledged, or ``Timeouts.hold_s``) →
``DONE`` (``Finish``).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from fleet.metrics import e_m_series
from formation.scenario import Scenario

START_DELAY_S = 1.0  # t0 = latest shim sim time + this
# lockstep's default earliest t0 [sim s]: ten paper10 companions are ready at 4-7 s of sim time
# through Mosquitto; started one at a time (the embedded broker) each process adds ~2 s
LOCKSTEP_START_AT_S = 10.0
STAGGER_START_S = 2.0
PROGRESS_EVERY_SIM_S = 5.0


class Stage(Enum):
    WAIT_READY = "wait-ready"
    FLYING = "flying"
    HOLDING = "holding"
    DONE = "done"


@dataclass(frozen=True)
class Publish:
    topic: str
    payload: dict[str, Any]
    retain: bool = False


@dataclass(frozen=True)
class Say:
    """A progress/diagnostic line for the user."""

    text: str


@dataclass(frozen=True)
class Finish:
    ok: bool
    reason: str


Action = Publish | Say | Finish


@dataclass(frozen=True)
class Timeouts:
    """Wall-clock bounds of a run [s]."""

    ready_s: float = 60.0  # start of the core → every companion "ready"
    ack_s: float = 10.0  # command → every companion acknowledged
    stall_s: float = 30.0  # no shim sim-time progress while flying
    hold_s: float = 5.0  # hold acks before we stop anyway
    hold_resend_s: float = 1.0  # the same hold again to whoever has not acknowledged it yet
    stop_companions_s: float = 10.0  # SIGTERM → SIGKILL (they confirm Hold before exiting)
    stop_shim_s: float = 15.0  # SIGTERM → SIGKILL (it writes its record)


@dataclass
class VehicleView:
    state: str = "unknown"
    phase: str = "unknown"
    mode: str = "?"
    armed: bool = False


def _finite_vec3(x: Any) -> np.ndarray | None:
    if not isinstance(x, list | tuple) or len(x) != 3:
        return None
    try:
        v = np.array([float(c) for c in x])
    except (TypeError, ValueError):
        return None
    return v if np.all(np.isfinite(v)) else None


class LaunchCore:
    """The launcher's decisions for one flight. ``on_message(topic, payload, now_s)`` feeds MQTT
    messages (topics under ``swarm/<fleet>/``), ``tick(now_s)`` returns actions. ``now_s`` is
    wall-clock (monotonic) time; flight time comes from the shim's ``shim/status``."""

    def __init__(
        self,
        sc: Scenario,
        duration_s: float,
        timeouts: Timeouts = Timeouts(),
        now_s: float = 0.0,
        start_delay_s: float = START_DELAY_S,
        hold_before_start_s: float = 0.0,
        start_at_s: float | None = None,
    ) -> None:
        self.sc = sc
        # the earliest t0 on the sim clock (lockstep): a fixed t0 makes a rerun of the flight
        # bit-identical, whichever sim time the fleet happened to be ready at
        self.start_at_s = start_at_s
        self.hold_before_start_s = hold_before_start_s  # sim time every vehicle holds in ready
        self._all_ready_sim: float | None = None
        self.prefix = f"swarm/{sc.fleet}/"
        self.duration_s = float(duration_s)
        self.timeouts = timeouts
        self.start_delay_s = start_delay_s
        self.vehicles: dict[int, VehicleView] = {i: VehicleView() for i in sc.ids}
        self.shim_t_s: float | None = None
        self.shim_pos: dict[int, np.ndarray] = {}
        self.shim_timeouts = 0
        self.stage = Stage.WAIT_READY
        self.t0_s: float | None = None
        self.acks: dict[str, dict[int, bool]] = {}
        self.ack_details: dict[str, dict[int, str]] = {}
        self._cmd_seq = 0
        self._stage_since = now_s
        self._cmd_sent: dict[str, float] = {}
        self._last_progress_sim = -math.inf
        self._last_sim_change = now_s
        self._hold_cmd: str | None = None
        self._hold_pub: Publish | None = None
        self._hold_why = ""
        self._hold_ok = False
        self._start_cmd: str | None = None
        self._interrupted: str | None = None
        self._failure: str | None = None
        self.finish: Finish | None = None
        self.ignored = Counter[str]()
        self._g_star = sc.desired_edge_bearings()
        self._edges = sc.row_edges()

    # -- inputs ------------------------------------------------------------------------------
    def on_message(self, topic: str, payload: bytes, now_s: float) -> None:
        if not topic.startswith(self.prefix):
            return
        rest = topic[len(self.prefix) :].split("/")
        if not payload:  # a cleared retained message: forget what we knew
            if len(rest) == 2 and rest[1] == "status" and rest[0].isdigit():
                vid = int(rest[0])
                if vid in self.vehicles:
                    self.vehicles[vid] = VehicleView()
            return
        try:
            msg = json.loads(payload)
        except (ValueError, UnicodeDecodeError):
            self.ignored["bad-json"] += 1
            return
        if not isinstance(msg, dict) or msg.get("v") != 1:
            self.ignored["bad-version"] += 1
            return
        if rest == ["shim", "status"]:
            self._on_shim_status(msg, now_s)
            return
        try:
            vid = int(rest[0])
        except ValueError:
            return
        if vid not in self.vehicles:
            self.ignored["unknown-id"] += 1
            return
        if rest[1:] == ["status"]:
            v = self.vehicles[vid]
            v.state = str(msg.get("state", v.state))
            v.phase = str(msg.get("phase", v.phase)) if v.state != "offline" else "offline"
            v.mode = str(msg.get("mode", v.mode))
            v.armed = bool(msg.get("armed", v.armed))
        elif rest[1:] == ["cmd", "ack"]:
            cid = msg.get("cmd_id")
            if isinstance(cid, str) and cid in self.acks:
                self.acks[cid][vid] = bool(msg.get("ok", False))
                self.ack_details[cid][vid] = str(msg.get("detail", ""))

    def _on_shim_status(self, msg: dict[str, Any], now_s: float) -> None:
        t = msg.get("t_s")
        if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
            if self.shim_t_s is None or t > self.shim_t_s:
                self._last_sim_change = now_s
            self.shim_t_s = float(t)
        to = msg.get("timeouts")
        if isinstance(to, int) and not isinstance(to, bool):
            self.shim_timeouts = to
        veh = msg.get("vehicles")
        if isinstance(veh, dict):
            for k, v in veh.items():
                try:
                    vid = int(k)
                except ValueError:
                    continue
                if vid in self.vehicles and isinstance(v, dict):
                    p = _finite_vec3(v.get("pos"))
                    if p is not None:
                        self.shim_pos[vid] = p

    def interrupt(self, reason: str) -> None:
        """Ctrl-C / SIGTERM: hold the fleet and finish (not ok)."""
        self._interrupted = reason

    def fail(self, reason: str) -> None:
        """An outside failure (a crashed child): hold what still runs and finish (not ok)."""
        if self._failure is None:
            self._failure = reason

    # -- derived views -----------------------------------------------------------------------
    def phase_counts(self) -> dict[str, int]:
        return dict(Counter(v.phase for v in self.vehicles.values()))

    def e_m_now(self) -> float | None:
        """The formation's e_m from the shim's ground truth positions (None until all known)."""
        if len(self.shim_pos) < len(self.vehicles):
            return None
        pos = np.array([self.shim_pos[i] for i in self.sc.ids])[None, :, :]
        try:
            return float(e_m_series(pos, self._edges, self._g_star, len(self.sc.follower_ids))[0])
        except (ValueError, FloatingPointError):
            return None

    def flight_time_s(self) -> float | None:
        if self.t0_s is None or self.shim_t_s is None:
            return None
        return self.shim_t_s - self.t0_s

    def progress_line(self) -> str:
        pc = " ".join(f"{k}:{n}" for k, n in sorted(self.phase_counts().items()))
        em = self.e_m_now()
        tf = self.flight_time_s()
        if self.shim_t_s is None:
            sim = "    -  "
        elif self.shim_t_s > 1e8:  # the UTC fleet clock (real PX4): the time of day
            import datetime

            utc = datetime.datetime.fromtimestamp(self.shim_t_s, datetime.UTC)
            sim = utc.strftime("%H:%M:%S.%f")[:-4] + " UTC"
        else:
            sim = f"{self.shim_t_s:7.2f}"
        flight = f"{tf:7.2f}/{self.duration_s:g}" if tf is not None else "   -   "
        em_s = f"{em:.4f}" if em is not None else "-"
        return (
            f"sim t {sim}{'' if sim.endswith('UTC') else ' s'}  flight t {flight} s  "
            f"e_m {em_s}  phases [{pc}]  "
            f"lockstep timeouts {self.shim_timeouts}"
        )

    # -- decisions ---------------------------------------------------------------------------
    def _command(self, cmd: str, now_s: float, **extra: Any) -> Publish:
        self._cmd_seq += 1
        cid = f"fleet-{cmd}-{self._cmd_seq}"
        self.acks[cid] = {}
        self.ack_details[cid] = {}
        self._cmd_sent[cid] = now_s
        return Publish(self.prefix + "cmd", {"v": 1, "cmd_id": cid, "cmd": cmd, **extra})

    def _missing_acks(self, cid: str) -> list[int]:
        got = self.acks.get(cid, {})
        return [i for i in self.sc.ids if i not in got]

    def _enter(self, stage: Stage, now_s: float) -> None:
        self.stage = stage
        self._stage_since = now_s

    def _finish(self, ok: bool, reason: str, now_s: float) -> list[Action]:
        self.finish = Finish(ok, reason)
        self._enter(Stage.DONE, now_s)
        return [self.finish]

    def _begin_hold(self, now_s: float, why: str, ok: bool = False) -> list[Action]:
        """Hold the fleet; the run finishes (``ok`` or not) once every hold is acknowledged."""
        pub = self._command("hold", now_s)
        self._hold_cmd = pub.payload["cmd_id"]
        self._hold_pub = pub
        self._enter(Stage.HOLDING, now_s)
        self._hold_why = why
        self._hold_ok = ok
        return [Say(f"{why}: holding the fleet"), pub]

    def tick(self, now_s: float) -> list[Action]:
        if self.stage is Stage.DONE:
            return []
        out: list[Action] = []
        if self.stage in (Stage.WAIT_READY, Stage.FLYING) and (self._interrupted or self._failure):
            why = self._interrupted or self._failure or ""
            if self.stage is Stage.WAIT_READY:
                return out + self._finish(False, why, now_s)
            return out + self._begin_hold(now_s, why)

        if self.stage is Stage.WAIT_READY:
            ready = all(v.phase == "ready" for v in self.vehicles.values())
            if not ready or self.shim_t_s is None:
                self._all_ready_sim = None
            elif self._all_ready_sim is None:
                self._all_ready_sim = self.shim_t_s
                if self.hold_before_start_s > 0:
                    out.append(
                        Say(
                            f"all {len(self.vehicles)} companions ready: holding "
                            f"{self.hold_before_start_s:g} s before the start"
                        )
                    )
            held = (
                self._all_ready_sim is not None
                and self.shim_t_s is not None
                and self.shim_t_s - self._all_ready_sim >= self.hold_before_start_s
            )
            if ready and held and self.shim_t_s is not None:
                soonest = round(self.shim_t_s + self.start_delay_s, 3)
                at = self.start_at_s
                self.t0_s = soonest if at is None else max(at, soonest)
                pub = self._command("start", now_s, t0_s=self.t0_s)
                self._start_cmd = pub.payload["cmd_id"]
                self._enter(Stage.FLYING, now_s)
                self._last_sim_change = now_s
                out.append(
                    Say(
                        f"all {len(self.vehicles)} companions ready at sim t "
                        f"{self.shim_t_s:.2f} s: start, t0 = {self.t0_s:.2f} s"
                    )
                )
                if at is not None and soonest > at:
                    out.append(
                        Say(
                            f"t0 is later than the start at {at:g} s asked for (the fleet was "
                            "ready late): a rerun may start elsewhere and differ in the last "
                            "digits; raise --start-at for bit-identical reruns"
                        )
                    )
                out.append(pub)
                return out
            if now_s - self._stage_since > self.timeouts.ready_s:
                waiting = sorted(i for i, v in self.vehicles.items() if v.phase != "ready")
                detail = ", ".join(f"{i}:{self.vehicles[i].phase}" for i in waiting)
                if self.shim_t_s is None:
                    detail += "; no shim/status received"
                return self._finish(
                    False, f"not ready within {self.timeouts.ready_s:g} s: {detail}", now_s
                )
            return out

        if self.stage is Stage.FLYING:
            assert self.t0_s is not None and self._start_cmd is not None
            missing = self._missing_acks(self._start_cmd)
            nacked = [i for i, ok in self.acks[self._start_cmd].items() if not ok]
            if nacked:
                det = self.ack_details[self._start_cmd]
                why = "start refused by " + ", ".join(f"{i} ({det.get(i, '')})" for i in nacked)
                return out + self._begin_hold(now_s, why)
            if missing and now_s - self._cmd_sent[self._start_cmd] > self.timeouts.ack_s:
                return out + self._begin_hold(
                    now_s, f"start not acknowledged within {self.timeouts.ack_s:g} s by {missing}"
                )
            if now_s - self._last_sim_change > self.timeouts.stall_s:
                return out + self._begin_hold(
                    now_s,
                    f"shim sim time stalled at {self.shim_t_s} s for {self.timeouts.stall_s:g} s",
                )
            sim = self.shim_t_s
            if sim is not None and sim - self._last_progress_sim >= PROGRESS_EVERY_SIM_S:
                self._last_progress_sim = sim
                out.append(Say(self.progress_line()))
            if sim is not None and sim >= self.t0_s + self.duration_s:
                out.append(Say(self.progress_line()))
                return out + self._begin_hold(
                    now_s, f"flight time {self.duration_s:g} s reached", ok=True
                )
            return out

        # HOLDING
        assert self._hold_cmd is not None
        missing = self._missing_acks(self._hold_cmd)
        done = not missing or now_s - self._stage_since > self.timeouts.hold_s
        if not done:
            # Commands are QoS 1 on clean sessions: a companion that was off the broker when the
            # hold went out never gets it. The same command (same cmd_id: a companion already
            # holding acknowledges it again) goes out until every vehicle has answered.
            if (
                self._hold_pub is not None
                and now_s - self._cmd_sent[self._hold_cmd] >= self.timeouts.hold_resend_s
            ):
                self._cmd_sent[self._hold_cmd] = now_s
                out.append(self._hold_pub)
            return out
        if missing:
            out.append(Say(f"hold not acknowledged by {missing} within {self.timeouts.hold_s:g} s"))
        failed = self._interrupted or self._failure
        if failed:
            return out + self._finish(False, failed, now_s)
        return out + self._finish(self._hold_ok, self._hold_why, now_s)
