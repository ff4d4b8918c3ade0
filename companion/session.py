"""The offboard session of one vehicle as a pure state machine: events in, actions out.

Nothing here reads a clock or touches a socket: ``handle(event, now_s)`` and ``tick(now_s)``
take the local monotonic time and return a list of actions for the I/O shell to carry out
(send a MAVLink command, publish an ack, log, exit). What the shell streams as setpoints is
given by ``session.output``: NONE; HOLD = position setpoints at the point held (never zero
acceleration, which drifts metres on a real PX4); FORM_UP = the approach to the scenario's
initial position; FORMATION = the control law.

Rules (PX4 behaviour, docs/design.md):
- The mode and arming state are ALWAYS taken from the autopilot's HEARTBEAT (custom_mode,
  base_mode), never from COMMAND_ACK (PX4 ACKs mode requests that do not take effect).
  One request is outstanding at a time, one of four typed kinds (``Request``: a mode, arm,
  takeoff, land); it is retried every ``retry_s`` up to ``max_attempts`` times, then given up.
- Setpoints stream before OFFBOARD is requested (PX4 refuses OFFBOARD without them).
- Leaving OFFBOARD (or being disarmed) without our request — a pilot, a failsafe — is
  respected: phase ``external``, the outstanding request dropped, no re-entry unless a fleet
  command (``start``) asks.
- The first OFFBOARD entry goes through ``form_up``: the shell flies the vehicle to its
  initial position (position setpoints at a bounded speed) and reports ``Arrived`` when it is
  settled there; then ``ready`` (holding it) until the fleet's ``start``. No arrival within
  ``form_up_timeout_s`` → Hold.
- Stale bearings (no frame for ``bearing_timeout_s``, or a neighbour missing in the follower
  core): position hold at once (the core does that), Hold requested after
  ``hold_after_s``; OFFBOARD re-requested once bearings are fresh for ``fresh_for_s``.
- ``external`` streams nothing, so that PX4 cannot return to OFFBOARD by itself when a
  failsafe clears.
- Autopilot lost (no heartbeat nor any other message for ``heartbeat_timeout_s``): stop
  commanding (output NONE), log. Requests are given up only after ``max_attempts`` AND two
  heartbeats seen since (a lockstep sim may heartbeat slower than the wall clock), or after
  3·``max_attempts`` in any case.
- Autopilot rebooted (its time_boot_ms went back by more than a second; the core detects
  it): it is disarmed in Hold, so phase ``external`` — no request, no re-entry of OFFBOARD
  unless a fleet ``start`` asks.
- Takeoff (with --takeoff) must complete within ``takeoff_timeout_s``; the handover on
  shutdown (Hold or Land, ``exit_action``) within ``exit_timeout_s`` when we were flying the
  vehicle; then ``done``.

Transitions. ``TRANSITIONS`` maps (phase, trigger) to rows tried in order: the first row whose
guard holds (in brackets: a field of ``Facts``, read when the trigger fires) picks the
destination, and the row's effect runs (its request, its timer). A pair not in the table is
refused — ``IllegalTransition``, state unchanged; a fleet command is acknowledged as refused.
Below is ``describe_transitions()``; a test keeps the two equal.

    heartbeat     wait_autopilot → external [armed_no_join] | preflight
    preflight_ok  preflight → streaming
    streamed      streaming → takeoff [takeoff] | switching
    airborne      takeoff → switching
    confirmed     switching → formation [resuming] | form_up [not formed_up] |
                    formation [start_queued] | ready
    arrived       form_up → formation [start_queued] | ready
    start         ready → formation
                  hold, external → switching
    stale         formation → stale_hold
    fresh         stale_hold → switching
    failed        takeoff, switching → hold
    timeout       takeoff → hold
                  exiting → done
                  form_up → hold
    mode_lost     takeoff, switching, ready, formation, stale_hold, hold, landing, form_up →
                    external
    hold          preflight → hold
                  streaming, takeoff, switching, ready, formation, stale_hold, external, form_up
                    → hold [armed] | hold
    land          preflight, streaming, takeoff, switching, ready, formation, stale_hold, hold,
                    external, form_up → landing [armed] | landed
    landed        landing → landed
    link_lost     preflight, streaming, takeoff, switching, ready, formation, stale_hold, hold,
                    landing, landed, external, form_up → link_lost
                  exiting → done
    link_back     link_lost → external [flown] | preflight
    shutdown      wait_autopilot, preflight, streaming, landed, external, link_lost → done
                  takeoff, switching, ready, formation, stale_hold, hold, landing, form_up →
                    done [disarmed] | done [in_exit_mode] | exiting
    exit_done     exiting → done
    rebooted      preflight, streaming, takeoff, switching, ready, formation, stale_hold, hold,
                    landing, landed, external, link_lost, form_up → external
                  exiting → done

A start before ``ready`` (form-up included) is queued (``start_queued``), not a transition; a
repeated start, hold or land is acknowledged without one.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import assert_never

from companion.mavlink_codec import (
    MAV_CMD_NAV_TAKEOFF,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_UNDEFINED,
    MAV_RESULT_ACCEPTED,
    MODE_HOLD,
    MODE_LAND,
    MODE_OFFBOARD,
    MODE_TAKEOFF,
    is_armed,
    mode_name,
)
from companion.payloads import FleetCommand


class Phase(enum.IntEnum):
    WAIT_AUTOPILOT = 0
    PREFLIGHT = 1
    STREAMING = 2
    TAKEOFF = 3
    SWITCHING = 4
    READY = 5
    FORMATION = 6
    STALE_HOLD = 7
    HOLD = 8
    LANDING = 9
    LANDED = 10
    EXTERNAL = 11
    LINK_LOST = 12
    EXITING = 13
    DONE = 14
    FORM_UP = 15  # after the first OFFBOARD entry: fly to the scenario's initial position

    @property
    def label(self) -> str:
        return self.name.lower()


PHASE_NAMES = {int(p): p.label for p in Phase}


class Output(enum.Enum):
    """What the shell streams: nothing; position setpoints at the point it holds (never zero
    acceleration: on PX4 that drifts metres); the form-up approach to the initial position;
    or the formation law (followers' STA/PD acceleration, leaders' reference position with
    velocity feed-forward)."""

    NONE = "none"
    HOLD = "hold"
    FORM_UP = "form_up"
    FORMATION = "formation"


class Trigger(enum.Enum):
    HEARTBEAT = "heartbeat"
    PREFLIGHT_OK = "preflight_ok"
    STREAMED = "streamed"
    AIRBORNE = "airborne"
    CONFIRMED = "confirmed"
    ARRIVED = "arrived"
    START = "start"
    STALE = "stale"
    FRESH = "fresh"
    FAILED = "failed"
    TIMEOUT = "timeout"
    MODE_LOST = "mode_lost"
    HOLD = "hold"
    LAND = "land"
    LANDED = "landed"
    LINK_LOST = "link_lost"
    LINK_BACK = "link_back"
    SHUTDOWN = "shutdown"
    EXIT_DONE = "exit_done"
    REBOOTED = "rebooted"


P = Phase
T = Trigger

# EXTERNAL streams nothing: with a setpoint stream PX4 would return to OFFBOARD by itself
# once a failsafe clears (its selected mode stays OFFBOARD), which is re-entry without `start`.
OUTPUT: dict[Phase, Output] = {
    P.WAIT_AUTOPILOT: Output.NONE,
    P.PREFLIGHT: Output.NONE,
    P.LINK_LOST: Output.NONE,
    P.DONE: Output.NONE,
    P.LANDED: Output.NONE,
    P.EXTERNAL: Output.NONE,
    P.FORMATION: Output.FORMATION,
    P.FORM_UP: Output.FORM_UP,
    **{
        p: Output.HOLD
        for p in (
            P.STREAMING,
            P.TAKEOFF,
            P.SWITCHING,
            P.READY,
            P.STALE_HOLD,
            P.HOLD,
            P.LANDING,
            P.EXITING,
        )
    },
}


@dataclass(frozen=True)
class Facts:
    """What a guard may look at, read from the session when a trigger fires."""

    armed: bool = False  # from the last heartbeat
    takeoff: bool = False  # config: take off (AUTO.TAKEOFF) before OFFBOARD
    start_queued: bool = False  # a fleet start waits for OFFBOARD
    resuming: bool = False  # back to formation after a stale hold
    flown: bool = False  # we have flown the vehicle since boot
    in_exit_mode: bool = False  # the autopilot already flies the exit mode (Hold or Land)
    formed_up: bool = False  # the form-up to the initial position was flown since boot
    join_armed: bool = True  # config: take over a vehicle that is armed when first heard


@dataclass(frozen=True)
class Guard:
    name: str  # as the table's documentation shows it; "" for a row that always applies
    test: Callable[[Facts], bool]

    def __call__(self, facts: Facts) -> bool:
        return self.test(facts)


ALWAYS = Guard("", lambda f: True)
ARMED = Guard("armed", lambda f: f.armed)
DISARMED = Guard("disarmed", lambda f: not f.armed)
TAKEOFF_FIRST = Guard("takeoff", lambda f: f.takeoff)
RESUMING = Guard("resuming", lambda f: f.resuming)
START_QUEUED = Guard("start_queued", lambda f: f.start_queued)
FLOWN = Guard("flown", lambda f: f.flown)
IN_EXIT_MODE = Guard("in_exit_mode", lambda f: f.in_exit_mode)
NOT_FORMED_UP = Guard("not formed_up", lambda f: not f.formed_up)
ARMED_NO_JOIN = Guard("armed_no_join", lambda f: f.armed and not f.join_armed)


class IllegalTransition(Exception):
    """A trigger that the table does not allow from the current phase."""


# -- events ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Heartbeat:
    custom_mode: int
    base_mode: int
    system_status: int


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True)
class BearingsSeen:
    """A bearing frame was accepted. ``fresh``: every neighbour has a recent sample."""

    fresh: bool


@dataclass(frozen=True)
class SetpointSent:
    pass


@dataclass(frozen=True)
class AutopilotAlive:
    """Some message (not a heartbeat) came from the autopilot: the link is alive. In lockstep
    the sim clock can run far slower than the wall clock, and the 1 Hz (sim) heartbeat with it,
    while telemetry still flows."""


@dataclass(frozen=True)
class LandedState:
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE): PX4 streams it at 5 Hz."""

    landed_state: int


@dataclass(frozen=True)
class Arrived:
    """The shell saw the vehicle settled at its form-up target (position estimate)."""


@dataclass(frozen=True)
class AutopilotRebooted:
    """The autopilot restarted (its time_boot_ms went back): it is disarmed in Hold now, and
    whatever we were doing with it is over."""

    detail: str


@dataclass(frozen=True)
class Command:
    command: FleetCommand


@dataclass(frozen=True)
class Shutdown:
    reason: str = "signal"


Event = (
    Heartbeat
    | CommandAck
    | BearingsSeen
    | SetpointSent
    | Command
    | Shutdown
    | AutopilotAlive
    | Arrived
    | AutopilotRebooted
    | LandedState
)

# -- actions -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RequestMode:
    custom_mode: int

    @property
    def main(self) -> int:
        return (self.custom_mode >> 16) & 0xFF

    @property
    def sub(self) -> int:
        return (self.custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class RequestArm:
    pass


@dataclass(frozen=True)
class RequestTakeoff:
    pass


@dataclass(frozen=True)
class RequestLand:
    pass


@dataclass(frozen=True)
class Ack:
    cmd_id: str
    ok: bool
    detail: str


@dataclass(frozen=True)
class Log:
    level: int
    text: str


@dataclass(frozen=True)
class PhaseChanged:
    old: Phase
    new: Phase
    reason: str


@dataclass(frozen=True)
class Exit:
    ok: bool
    detail: str


Action = RequestMode | RequestArm | RequestTakeoff | RequestLand | Ack | Log | PhaseChanged | Exit


@dataclass(frozen=True)
class SessionConfig:
    """Timings [s] (local monotonic clock) and behaviour of the session."""

    role: str = "follower"
    takeoff: bool = False
    exit_action: str = "hold"
    join_armed: bool = True  # False: a vehicle armed when first heard is not taken over
    heartbeat_timeout_s: float = 3.0
    retry_s: float = 1.0
    max_attempts: int = 5
    stream_setpoints_min: int = 10
    bearing_timeout_s: float = 1.0
    hold_after_s: float = 0.5
    fresh_for_s: float = 0.5
    exit_timeout_s: float = 5.0
    takeoff_timeout_s: float = 60.0
    form_up_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if self.role not in ("leader", "follower"):
            raise ValueError(f"role must be 'leader' or 'follower', got {self.role!r}")
        if self.exit_action not in ("hold", "land"):
            raise ValueError(f"exit_action must be 'hold' or 'land', got {self.exit_action!r}")
        for name in (
            "heartbeat_timeout_s",
            "retry_s",
            "bearing_timeout_s",
            "exit_timeout_s",
            "takeoff_timeout_s",
            "form_up_timeout_s",
        ):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"{name} must be > 0, got {v!r}")
        for name in ("hold_after_s", "fresh_for_s"):
            v = getattr(self, name)
            if not v >= 0:
                raise ValueError(f"{name} must be ≥ 0, got {v!r}")
        if self.max_attempts < 1 or self.stream_setpoints_min < 0:
            raise ValueError(
                f"max_attempts must be ≥ 1 and stream_setpoints_min ≥ 0, got "
                f"{self.max_attempts!r}, {self.stream_setpoints_min!r}"
            )


Request = RequestMode | RequestArm | RequestTakeoff | RequestLand
"""The four kinds of request the session makes of the autopilot (each also an action)."""


def request_kind(r: Request) -> str:
    """How logs name a request: mode, arm, takeoff or land."""
    match r:
        case RequestMode():
            return "mode"
        case RequestArm():
            return "arm"
        case RequestTakeoff():
            return "takeoff"
        case RequestLand():
            return "land"
    assert_never(r)


def request_confirmed(r: Request, custom_mode: int | None, armed: bool) -> bool:
    """Whether a heartbeat with this mode and arming state confirms the request."""
    match r:
        case RequestMode():
            return custom_mode == r.custom_mode
        case RequestArm():
            return armed
        case RequestTakeoff():
            return custom_mode == MODE_TAKEOFF
        case RequestLand():
            return custom_mode == MODE_LAND
    assert_never(r)


@dataclass
class _Pending:
    """The outstanding request, confirmed from the heartbeat."""

    request: Request
    sent_s: float
    attempts: int = 1
    heartbeats: int = 0  # heartbeats seen since the first attempt

    def __post_init__(self) -> None:
        if not isinstance(self.request, Request):
            raise TypeError(f"not a request: {self.request!r}")


@dataclass
class _Vehicle:
    custom_mode: int | None = None
    base_mode: int = 0
    system_status: int = 0
    last_hb_s: float | None = None
    last_msg_s: float | None = None  # any message from the autopilot

    def last_heard_s(self) -> float | None:
        times = [t for t in (self.last_hb_s, self.last_msg_s) if t is not None]
        return max(times) if times else None

    @property
    def armed(self) -> bool:
        return is_armed(self.base_mode)


@dataclass
class _Bearings:
    last_frame_s: float | None = None
    fresh: bool = False
    stale_since_s: float | None = None
    fresh_since_s: float | None = None


Effect = Callable[["OffboardSession", float], list[Action]]


@dataclass(frozen=True)
class Row:
    """One row of the table: when ``when`` holds, go to ``to``, then run
    ``then(session, now_s)`` (the row's request or timer)."""

    to: Phase
    why: str  # the reason logged (after the trigger's own); a hold/land/shutdown reports it
    when: Guard = ALWAYS
    then: Effect | None = None


_FLOWN_BY_US = frozenset({P.TAKEOFF, P.SWITCHING, P.FORM_UP, P.READY, P.FORMATION})
_QUEUES_START = (P.WAIT_AUTOPILOT, P.PREFLIGHT, P.STREAMING, P.TAKEOFF, P.SWITCHING, P.FORM_UP)


@dataclass
class OffboardSession:
    config: SessionConfig = field(default_factory=SessionConfig)

    def __post_init__(self) -> None:
        self.phase = Phase.WAIT_AUTOPILOT
        self.vehicle = _Vehicle()
        self.bearings = _Bearings()
        self.t0_s: float | None = None  # formation t = 0 (sensor clock), set by `start`
        self._start_pending = False
        self._resume = False
        self._flown = False
        self._request: _Pending | None = None
        self._setpoints_streamed = 0
        self._deadline_s: float | None = None  # of the phase (takeoff, exiting): its timeout
        self._takeoff_seen = False
        self._takeoff_accepted = False  # PX4 ACKed our NAV_TAKEOFF as accepted (this takeoff)
        self._landed_state = MAV_LANDED_STATE_UNDEFINED
        self._formed_up = False
        self._switch_from_s = -1.0
        self.history: list[tuple[float, Phase]] = [(0.0, self.phase)]

    # -- views -----------------------------------------------------------------------------
    @property
    def output(self) -> Output:
        return OUTPUT[self.phase]

    @property
    def mode(self) -> str:
        return mode_name(self.vehicle.custom_mode)

    @property
    def armed(self) -> bool:
        return self.vehicle.armed

    @property
    def stale(self) -> bool:
        return self.bearings.stale_since_s is not None

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    @property
    def request(self) -> Request | None:
        """The outstanding request, if any."""
        return None if self._request is None else self._request.request

    @property
    def facts(self) -> Facts:
        return Facts(
            armed=self.vehicle.armed,
            takeoff=self.config.takeoff,
            start_queued=self._start_pending,
            resuming=self._resume,
            flown=self._flown,
            in_exit_mode=self.vehicle.custom_mode == self._exit_mode,
            formed_up=self._formed_up,
            join_armed=self.config.join_armed,
        )

    # -- the table -------------------------------------------------------------------------
    def next_phase(self, trigger: Trigger) -> Phase | None:
        """Where ``trigger`` would lead now; None if the table refuses it."""
        row = transition(self.phase, trigger, self.facts)
        return None if row is None else row.to

    def can(self, trigger: Trigger, to: Phase) -> bool:
        """Whether some row of (phase, trigger) leads to ``to``, whatever the guards."""
        return any(r.to is to for r in TRANSITIONS.get((self.phase, trigger), ()))

    def _fire(self, trigger: Trigger, now_s: float, because: str = "") -> list[Action]:
        row = transition(self.phase, trigger, self.facts)
        if row is None:
            raise IllegalTransition(f"{trigger.value} is refused in phase {self.phase.label}")
        return self._take(row, now_s, because)

    def _take(self, row: Row, now_s: float, because: str = "") -> list[Action]:
        """Enter the row's phase (chosen by ``transition``) and run its effect."""
        old, to = self.phase, row.to
        self.phase = to
        self.history.append((now_s, to))
        self._deadline_s = None
        if to in _FLOWN_BY_US:
            self._flown = True
        reason = f"{because}: {row.why}" if because else row.why
        lvl = logging.WARNING if to in (P.EXTERNAL, P.LINK_LOST, P.STALE_HOLD) else logging.INFO
        out: list[Action] = [
            PhaseChanged(old, to, reason),
            Log(lvl, f"phase {old.label} → {to.label}: {reason}"),
        ]
        if row.then is not None:
            out += row.then(self, now_s)
        return out

    # -- effects of the rows ---------------------------------------------------------------
    def _drop_request(self, now_s: float) -> list[Action]:
        self._request = None
        return []

    def _stand_down(self, now_s: float) -> list[Action]:
        """Forget a queued start or resume and the outstanding request."""
        self._start_pending = self._resume = False
        self._request = None
        return []

    def _reset_stream(self, now_s: float) -> list[Action]:
        self._setpoints_streamed = 0
        return []

    def _begin_takeoff(self, now_s: float) -> list[Action]:
        self._deadline_s = now_s + self.config.takeoff_timeout_s
        self._takeoff_seen = False
        self._takeoff_accepted = False
        return self._send(RequestTakeoff() if self.vehicle.armed else RequestArm(), now_s)

    def _begin_switch(self, now_s: float) -> list[Action]:
        """OFFBOARD is always requested on entry, and only a heartbeat received afterwards
        can confirm it: the last one seen may predate a Hold that is still on its way."""
        self._switch_from_s = now_s
        return self._send(RequestMode(MODE_OFFBOARD), now_s)

    def _resume_switch(self, now_s: float) -> list[Action]:
        self._resume = True
        return self._begin_switch(now_s)

    def _reenter_switch(self, now_s: float) -> list[Action]:
        self._start_pending = True
        return self._begin_switch(now_s)

    def _request_hold(self, now_s: float) -> list[Action]:
        return self._send(RequestMode(MODE_HOLD), now_s)

    def _hold_vehicle(self, now_s: float) -> list[Action]:
        self._stand_down(now_s)
        return self._request_hold(now_s)

    def _land_vehicle(self, now_s: float) -> list[Action]:
        self._stand_down(now_s)
        return self._send(RequestLand(), now_s)

    def _begin_form_up(self, now_s: float) -> list[Action]:
        self._deadline_s = now_s + self.config.form_up_timeout_s
        return self._stand_down_keep_start(now_s)

    def _stand_down_keep_start(self, now_s: float) -> list[Action]:
        """OFFBOARD confirmed: drop the request and a resume, keep a queued start."""
        self._resume = False
        self._request = None
        return []

    def _formed(self, now_s: float) -> list[Action]:
        self._formed_up = True
        return self._stand_down(now_s)

    def _begin_exit(self, now_s: float) -> list[Action]:
        self._deadline_s = now_s + self.config.exit_timeout_s
        land = self.config.exit_action == "land"
        return self._send(RequestLand() if land else RequestMode(MODE_HOLD), now_s)

    # -- requests --------------------------------------------------------------------------
    @property
    def _exit_mode(self) -> int:
        return MODE_LAND if self.config.exit_action == "land" else MODE_HOLD

    def _send(self, request: Request, now_s: float) -> list[Action]:
        self._request = _Pending(request, now_s)
        return [request]

    # -- events ----------------------------------------------------------------------------
    def handle(self, event: Event, now_s: float) -> list[Action]:
        if isinstance(event, Heartbeat):
            return self._on_heartbeat(event, now_s)
        if isinstance(event, BearingsSeen):
            self.bearings.last_frame_s = now_s
            self.bearings.fresh = event.fresh
            return self._update_staleness(now_s)
        if isinstance(event, AutopilotAlive):
            self.vehicle.last_msg_s = now_s
            return []
        if isinstance(event, Arrived):
            if self.phase is P.FORM_UP:
                return self._fire(T.ARRIVED, now_s)
            return []
        if isinstance(event, SetpointSent):
            self._setpoints_streamed += 1
            if (
                self.phase is P.STREAMING
                and self._setpoints_streamed >= self.config.stream_setpoints_min
            ):
                return self._fire(T.STREAMED, now_s)
            return []
        if isinstance(event, Command):
            return self._on_command(event.command, now_s)
        if isinstance(event, Shutdown):
            return self._on_shutdown(event.reason, now_s)
        if isinstance(event, CommandAck):
            return self._on_ack(event, now_s)
        if isinstance(event, LandedState):
            self._landed_state = event.landed_state
            return []
        if isinstance(event, AutopilotRebooted):
            if self.next_phase(T.REBOOTED) is None:
                return []
            out = self._fire(T.REBOOTED, now_s, event.detail)
            if self.phase is P.DONE:
                out.append(Exit(True, f"{event.detail} during the exit: nothing to hand over"))
            return out
        return []

    def tick(self, now_s: float) -> list[Action]:
        """Timeouts and retries; call a few times per second at least."""
        out: list[Action] = []
        heard = self.vehicle.last_heard_s()
        if (
            heard is not None
            and now_s - heard > self.config.heartbeat_timeout_s
            and self.next_phase(T.LINK_LOST) is not None
        ):
            out += self._fire(
                T.LINK_LOST, now_s, f"nothing from the autopilot for {now_s - heard:.1f} s"
            )
            if self.phase is P.DONE:
                out.append(
                    Exit(False, "autopilot heartbeat lost before the exit mode was confirmed")
                )
            return out
        out += self._update_staleness(now_s)
        out += self._check_preflight(now_s)
        out += self._retry(now_s)
        if self._deadline_s is not None and now_s > self._deadline_s:
            out += self._fire(T.TIMEOUT, now_s)
            if self.phase is P.DONE:
                out.append(
                    Exit(
                        False,
                        f"{self.config.exit_action} not confirmed within "
                        f"{self.config.exit_timeout_s} s (mode {self.mode})",
                    )
                )
        return out

    def _retry(self, now_s: float) -> list[Action]:
        p = self._request
        if p is None or now_s - p.sent_s < self.config.retry_s:
            return []
        kind = request_kind(p.request)
        if p.attempts >= self.config.max_attempts and (
            p.heartbeats >= 2 or p.attempts >= 3 * self.config.max_attempts
        ):
            self._request = None
            what = mode_name(p.request.custom_mode) if isinstance(p.request, RequestMode) else kind
            out: list[Action] = [
                Log(
                    logging.ERROR,
                    f"{what} not confirmed by the heartbeat after "
                    f"{p.attempts} attempts (mode {self.mode}, armed {self.armed})",
                )
            ]
            if self.next_phase(T.FAILED) is not None:
                out += self._fire(T.FAILED, now_s, f"{what} request failed")
            return out
        p.attempts += 1
        p.sent_s = now_s
        return [Log(logging.INFO, f"retrying {kind} (attempt {p.attempts})"), p.request]

    def _check_preflight(self, now_s: float) -> list[Action]:
        if self.phase is not P.PREFLIGHT:
            return []
        if self.vehicle.system_status not in (3, 4):  # MAV_STATE_STANDBY, MAV_STATE_ACTIVE
            return []
        if not self.bearings.fresh or self.stale or self.bearings.last_frame_s is None:
            return []
        return self._fire(T.PREFLIGHT_OK, now_s)

    def _switch_step(self, now_s: float) -> list[Action]:
        """The next request of the switching phase, or the confirmation."""
        v = self.vehicle
        if v.custom_mode != MODE_OFFBOARD or (v.last_hb_s or -1.0) <= self._switch_from_s:
            if self.request != RequestMode(MODE_OFFBOARD):
                return self._send(RequestMode(MODE_OFFBOARD), now_s)
            return []
        if not v.armed:
            if not isinstance(self.request, RequestArm):
                return self._send(RequestArm(), now_s)
            return []
        return self._fire(T.CONFIRMED, now_s)

    def _on_ack(self, ack: CommandAck, now_s: float) -> list[Action]:
        out: list[Action] = [Log(logging.DEBUG, f"COMMAND_ACK {ack.command} result {ack.result}")]
        if (
            self.phase is P.TAKEOFF
            and ack.command == MAV_CMD_NAV_TAKEOFF
            and ack.result == MAV_RESULT_ACCEPTED
            and isinstance(self.request, RequestTakeoff)
        ):
            # accepted: PX4 is taking off; asking again would only be denied or restart it
            self._takeoff_accepted = True
            self._request = None
            out.append(Log(logging.INFO, "takeoff accepted by the autopilot (COMMAND_ACK)"))
        return out

    def _takeoff_step(self, now_s: float) -> list[Action]:
        v = self.vehicle
        if v.custom_mode == MODE_TAKEOFF:
            self._takeoff_seen = True
            return []
        # PX4 flies AUTO.TAKEOFF and then goes to Hold. A short climb can fall between two 1 Hz
        # heartbeats (a loaded machine: seen on PX4 SITL): an accepted NAV_TAKEOFF followed by
        # Hold while the land detector says in air is the same completed takeoff.
        done = self._takeoff_seen or (
            self._takeoff_accepted and self._landed_state == MAV_LANDED_STATE_IN_AIR
        )
        if done and v.custom_mode == MODE_HOLD and v.armed:
            return self._fire(T.AIRBORNE, now_s)
        if self._request is None and v.armed and not self._takeoff_accepted:
            return self._send(RequestTakeoff(), now_s)
        return []

    def _mode_lost(self, prev_mode: int | None, asked: Request | None) -> str | None:
        """Why the heartbeat shows someone else flying the vehicle in this phase (None: it
        does not). ``asked``: the request outstanding before this heartbeat."""
        v = self.vehicle
        mode = v.custom_mode
        match self.phase:
            case P.SWITCHING:
                # a mode that is neither where we came from nor where we go: someone else acts
                if isinstance(asked, RequestMode) and mode not in (
                    prev_mode,
                    MODE_OFFBOARD,
                    MODE_HOLD,
                ):
                    return f"mode changed to {self.mode} while switching"
            case P.TAKEOFF:
                # after AUTO.TAKEOFF, PX4 itself goes to Hold (armed): anything else is not us
                if (
                    self._takeoff_seen
                    and mode != MODE_TAKEOFF
                    and not (mode == MODE_HOLD and v.armed)
                ):
                    return f"mode changed to {self.mode} during takeoff"
            case P.FORM_UP | P.READY | P.FORMATION:
                if mode != MODE_OFFBOARD:
                    return f"mode changed to {self.mode} outside our control"
                if not v.armed:
                    return "disarmed outside our control"
            case P.STALE_HOLD:
                if mode not in (MODE_OFFBOARD, MODE_HOLD) or not v.armed:
                    return f"mode changed to {self.mode} during stale hold"
            case P.HOLD:
                if (
                    self._request is None
                    and prev_mode == MODE_HOLD
                    and mode != MODE_HOLD
                    and v.armed
                ):
                    return f"mode changed to {self.mode} while holding"
            case P.LANDING:
                if prev_mode == MODE_LAND and mode != MODE_LAND and v.armed:
                    return f"mode changed to {self.mode} while landing"
        return None

    def _on_heartbeat(self, hb: Heartbeat, now_s: float) -> list[Action]:
        v = self.vehicle
        prev_mode, prev_armed = v.custom_mode, v.armed
        v.custom_mode, v.base_mode, v.system_status = hb.custom_mode, hb.base_mode, hb.system_status
        v.last_hb_s = now_s
        if self._request is not None:
            self._request.heartbeats += 1
        out: list[Action] = []
        if prev_mode != hb.custom_mode or prev_armed != v.armed:
            out.append(
                Log(logging.INFO, f"autopilot mode {mode_name(hb.custom_mode)}, armed {v.armed}")
            )
        ph = self.phase
        if ph is P.WAIT_AUTOPILOT:
            return out + self._fire(T.HEARTBEAT, now_s)
        if ph is P.LINK_LOST:
            return out + self._fire(T.LINK_BACK, now_s)
        asked = self.request
        if asked is not None and request_confirmed(asked, v.custom_mode, v.armed):
            self._request = None
            out.append(
                Log(
                    logging.INFO,
                    f"{request_kind(asked)} confirmed by the heartbeat "
                    f"(mode {self.mode}, armed {v.armed})",
                )
            )
        lost = self._mode_lost(prev_mode, asked)
        if lost is not None:
            return out + self._fire(T.MODE_LOST, now_s, lost)
        if ph is P.SWITCHING:
            return out + self._switch_step(now_s)
        if ph is P.TAKEOFF:
            return out + self._takeoff_step(now_s)
        if ph is P.LANDING and not v.armed:
            return out + self._fire(T.LANDED, now_s)
        if ph is P.EXITING and (hb.custom_mode == self._exit_mode or not v.armed):
            out += self._fire(T.EXIT_DONE, now_s, f"{mode_name(self._exit_mode)} confirmed")
            return [*out, Exit(True, f"{self.mode} confirmed from the heartbeat")]
        return out

    def _update_staleness(self, now_s: float) -> list[Action]:
        b = self.bearings
        cfg = self.config
        stale_now = (
            b.last_frame_s is None or now_s - b.last_frame_s > cfg.bearing_timeout_s or not b.fresh
        )
        out: list[Action] = []
        if stale_now:
            b.fresh_since_s = None
            if b.stale_since_s is None:
                b.stale_since_s = now_s
                if self.phase in (P.FORMATION, P.STALE_HOLD):
                    out.append(Log(logging.WARNING, "bearings stale: holding position"))
        else:
            if b.stale_since_s is not None and self.phase in (P.FORMATION, P.STALE_HOLD):
                out.append(Log(logging.INFO, "bearings fresh again"))
            b.stale_since_s = None
            if b.fresh_since_s is None:
                b.fresh_since_s = now_s
        if cfg.role != "follower":
            return out
        if (
            b.stale_since_s is not None
            and now_s - b.stale_since_s >= cfg.hold_after_s
            and self.next_phase(T.STALE) is not None
        ):
            out += self._fire(T.STALE, now_s, f"bearings stale for {now_s - b.stale_since_s:.2f} s")
        elif (
            b.fresh_since_s is not None
            and now_s - b.fresh_since_s >= cfg.fresh_for_s
            and self.next_phase(T.FRESH) is not None
        ):
            out += self._fire(T.FRESH, now_s)
        return out

    def _on_command(self, c: FleetCommand, now_s: float) -> list[Action]:
        ph = self.phase
        if c.cmd == "start":
            assert c.t0_s is not None
            if ph in (P.FORMATION, P.STALE_HOLD):
                return [Ack(c.cmd_id, True, f"already in formation (t0_s={self.t0_s})")]
            if ph in _QUEUES_START:
                self.t0_s = c.t0_s
                self._start_pending = True
                return [
                    Ack(c.cmd_id, True, f"queued until ready (phase {ph.label}), t0_s={c.t0_s}")
                ]
            row = transition(ph, T.START, self.facts)
            if row is None:
                return [Ack(c.cmd_id, False, f"cannot start in phase {ph.label}")]
            self.t0_s = c.t0_s
            out = self._take(row, now_s, f"start, t0_s={c.t0_s}")
            if self.phase is P.FORMATION:
                return [*out, Ack(c.cmd_id, True, f"formation from t0_s={c.t0_s}")]
            return [*out, Ack(c.cmd_id, True, f"re-entering OFFBOARD, t0_s={c.t0_s}")]
        if c.cmd in ("hold", "land"):
            if ph is P.HOLD and c.cmd == "hold":
                return [Ack(c.cmd_id, True, "already holding")]
            if ph is P.LANDING and c.cmd == "land":
                return [Ack(c.cmd_id, True, "already landing")]
            if ph is P.LANDED and c.cmd == "land":
                return [Ack(c.cmd_id, True, "already landed")]
            row = transition(ph, T.HOLD if c.cmd == "hold" else T.LAND, self.facts)
            if row is None:
                return [Ack(c.cmd_id, False, f"cannot {c.cmd} in phase {ph.label}")]
            out = self._take(row, now_s, f"fleet command {c.cmd}")
            return [*out, Ack(c.cmd_id, True, row.why)]
        # set-controller is carried out by the shell; the session only acknowledges it
        return [Ack(c.cmd_id, True, f"controller {c.controller}")]

    def _on_shutdown(self, reason: str, now_s: float) -> list[Action]:
        row = transition(self.phase, T.SHUTDOWN, self.facts)
        if row is None:  # exiting or done already
            return []
        out = self._take(row, now_s, reason)
        if self.phase is P.DONE:
            out.append(Exit(True, f"{row.why} (mode {self.mode}, armed {self.armed})"))
        return out


# -- the table ---------------------------------------------------------------------------

_S = OffboardSession
_LIVE = tuple(p for p in Phase if p not in (P.WAIT_AUTOPILOT, P.LINK_LOST, P.EXITING, P.DONE))
_FLYING = (
    P.STREAMING,
    P.TAKEOFF,
    P.SWITCHING,
    P.FORM_UP,
    P.READY,
    P.FORMATION,
    P.STALE_HOLD,
    P.HOLD,
    P.EXTERNAL,
)
# the phases in which we fly the vehicle: leaving its mode is someone else's doing, and a
# shutdown hands the vehicle over
_OURS = (
    P.TAKEOFF,
    P.SWITCHING,
    P.FORM_UP,
    P.READY,
    P.FORMATION,
    P.STALE_HOLD,
    P.HOLD,
    P.LANDING,
)
_NOT_FLYING = "not flying: will not enter OFFBOARD until start"


def _table(
    *entries: tuple[Trigger, Iterable[Phase], tuple[Row, ...]],
) -> dict[tuple[Phase, Trigger], tuple[Row, ...]]:
    """(trigger, sources, rows) entries as a lookup; a (phase, trigger) given twice is a
    mistake, not an override."""
    table: dict[tuple[Phase, Trigger], tuple[Row, ...]] = {}
    for trigger, sources, rows in entries:
        for p in sources:
            if (p, trigger) in table:
                raise ValueError(f"({p.label}, {trigger.value}) is in the table twice")
            table[(p, trigger)] = rows
    return table


# Adding a phase is local: its Phase member, its OUTPUT, its entries here (rows into it and
# out of it, each with its effect), and a test's way to reach it.
TRANSITIONS = _table(
    (
        T.HEARTBEAT,
        [P.WAIT_AUTOPILOT],
        (
            # --armed-at-start wait (the systemd unit): a restart while the vehicle flies
            # never takes it over; the fleet's start does (external → switching)
            Row(
                P.EXTERNAL, "the vehicle is armed already: waiting for a fleet start", ARMED_NO_JOIN
            ),
            Row(P.PREFLIGHT, "autopilot heartbeat"),
        ),
    ),
    (
        T.PREFLIGHT_OK,
        [P.PREFLIGHT],
        (
            Row(
                P.STREAMING,
                "link healthy, bearings from every neighbour, autopilot ready",
                then=_S._reset_stream,
            ),
        ),
    ),
    (
        T.STREAMED,
        [P.STREAMING],
        (
            Row(
                P.TAKEOFF, "setpoints streaming; taking off first", TAKEOFF_FIRST, _S._begin_takeoff
            ),
            Row(P.SWITCHING, "setpoints streaming; requesting OFFBOARD", then=_S._begin_switch),
        ),
    ),
    (
        T.AIRBORNE,
        [P.TAKEOFF],
        (Row(P.SWITCHING, "takeoff complete; requesting OFFBOARD", then=_S._begin_switch),),
    ),
    (
        T.CONFIRMED,
        [P.SWITCHING],
        (
            Row(P.FORMATION, "OFFBOARD resumed", RESUMING, _S._stand_down),
            Row(
                P.FORM_UP,
                "OFFBOARD and armed; flying to the initial position",
                NOT_FORMED_UP,
                _S._begin_form_up,
            ),
            Row(
                P.FORMATION,
                "OFFBOARD and armed; the queued start begins",
                START_QUEUED,
                _S._stand_down,
            ),
            Row(P.READY, "OFFBOARD and armed (from the heartbeat)", then=_S._stand_down),
        ),
    ),
    (
        T.ARRIVED,
        [P.FORM_UP],
        (
            Row(
                P.FORMATION,
                "at the initial position; the queued start begins",
                START_QUEUED,
                _S._formed,
            ),
            Row(P.READY, "at the initial position: holding it", then=_S._formed),
        ),
    ),
    (T.START, [P.READY], (Row(P.FORMATION, "formation begins"),)),
    (
        T.START,
        [P.HOLD, P.EXTERNAL],
        (Row(P.SWITCHING, "re-entering OFFBOARD on request", then=_S._reenter_switch),),
    ),
    (T.STALE, [P.FORMATION], (Row(P.STALE_HOLD, "requesting Hold", then=_S._request_hold),)),
    (
        T.FRESH,
        [P.STALE_HOLD],
        (Row(P.SWITCHING, "bearings fresh: resuming OFFBOARD", then=_S._resume_switch),),
    ),
    (
        T.FAILED,
        [P.TAKEOFF, P.SWITCHING],
        (Row(P.HOLD, "requesting Hold", then=_S._request_hold),),
    ),
    (
        T.TIMEOUT,
        [P.TAKEOFF],
        (Row(P.HOLD, "takeoff did not complete in time", then=_S._drop_request),),
    ),
    (
        T.TIMEOUT,
        [P.FORM_UP],
        (Row(P.HOLD, "form-up did not arrive in time: requesting Hold", then=_S._hold_vehicle),),
    ),
    (
        T.TIMEOUT,
        [P.EXITING],
        (Row(P.DONE, "exit mode not confirmed in time", then=_S._drop_request),),
    ),
    (T.MODE_LOST, _OURS, (Row(P.EXTERNAL, "respected, not fought", then=_S._drop_request),)),
    (T.HOLD, [P.PREFLIGHT], (Row(P.HOLD, _NOT_FLYING, then=_S._stand_down),)),
    (
        T.HOLD,
        [p for p in _FLYING if p is not P.HOLD],
        (
            Row(P.HOLD, "Hold requested", ARMED, _S._hold_vehicle),
            Row(P.HOLD, _NOT_FLYING, then=_S._stand_down),
        ),
    ),
    (
        T.LAND,
        [P.PREFLIGHT, *_FLYING],
        (
            Row(P.LANDING, "Land requested", ARMED, _S._land_vehicle),
            Row(P.LANDED, "on the ground and disarmed already", then=_S._stand_down),
        ),
    ),
    (T.LANDED, [P.LANDING], (Row(P.LANDED, "landed and disarmed", then=_S._drop_request),)),
    (T.LINK_LOST, _LIVE, (Row(P.LINK_LOST, "stopped commanding", then=_S._drop_request),)),
    (
        T.LINK_LOST,
        [P.EXITING],
        (Row(P.DONE, "exit mode not confirmed", then=_S._drop_request),),
    ),
    (
        T.LINK_BACK,
        [P.LINK_LOST],
        (
            Row(P.EXTERNAL, "autopilot back; waiting for a fleet command", FLOWN),
            Row(P.PREFLIGHT, "autopilot back"),
        ),
    ),
    (
        T.SHUTDOWN,
        [p for p in Phase if p not in (*_OURS, P.EXITING, P.DONE)],
        (Row(P.DONE, "not flying under our control", then=_S._drop_request),),
    ),
    (
        T.SHUTDOWN,
        _OURS,
        (
            Row(P.DONE, "disarmed: nothing to hand over", DISARMED, _S._drop_request),
            Row(P.DONE, "already in the exit mode", IN_EXIT_MODE, _S._drop_request),
            Row(P.EXITING, "requesting the exit mode before exit", then=_S._begin_exit),
        ),
    ),
    (T.EXIT_DONE, [P.EXITING], (Row(P.DONE, "handed over", then=_S._drop_request),)),
    # a rebooted autopilot is disarmed in Hold: stop commanding it; like any mode change not
    # ours, only a fleet start flies it again (external → switching)
    (
        T.REBOOTED,
        [*_LIVE, P.LINK_LOST],
        (Row(P.EXTERNAL, "stopped commanding; waiting for a fleet start", then=_S._stand_down),),
    ),
    (T.REBOOTED, [P.EXITING], (Row(P.DONE, "nothing to hand over", then=_S._drop_request),)),
)


def transition(phase: Phase, trigger: Trigger, facts: Facts) -> Row | None:
    """The row the table takes for ``trigger`` in ``phase``: the first whose guard holds.
    None: refused (the pair is not in the table, or no guard holds)."""
    for row in TRANSITIONS.get((phase, trigger), ()):
        if row.when(facts):
            return row
    return None


def describe_transitions(width: int = 92) -> str:
    """The table as the module's documentation shows it: per trigger, the sources that share
    rows, then ``to [guard] | …`` in the order the rows are tried."""
    lines: list[str] = []
    for trigger in Trigger:
        groups: list[tuple[tuple[Row, ...], list[Phase]]] = []
        for p in Phase:
            rows = TRANSITIONS.get((p, trigger))
            if rows is None:
                continue
            same = next((g for g in groups if g[0] == rows), None)
            if same is None:
                groups.append((rows, [p]))
            else:
                same[1].append(p)
        for i, (rows, sources) in enumerate(groups):
            words = [f"{p.label}," for p in sources]
            words[-1] = words[-1].rstrip(",")
            words.append("→")
            for k, r in enumerate(rows):
                words += ["|"] if k else []
                words.append(f"{r.to.label} [{r.when.name}]" if r.when.name else r.to.label)
            line = f"{trigger.value if i == 0 else '':<13}"
            for w in words:  # greedy wrap that keeps "to [guard]" whole
                if len(line) + 1 + len(w) > width:
                    lines.append(line)
                    line = " " * 15
                line += " " + w
            lines.append(line)
    return "\n".join(lines)
