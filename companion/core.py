"""The companion's decisions for one vehicle, as a pure core: no sockets, no asyncio, no clock
reads.

``CompanionCore`` takes MAVLink bytes, MQTT payloads and ticks with the local monotonic time
``now_s`` and returns an ``Outbox`` of MAVLink bytes and MQTT publications. It wires the pure
parts together: ``MavlinkCodec``, ``BearingValidator``, ``OffboardSession``,
``TimesyncEstimator``, the follower core (``BearingFollower`` with the scenario's controller and
estimator) or the leader's reference trajectory, and the ``FlightRecord``. The asyncio shell that
feeds it is ``companion.app``.

Bearing frames in the body frame (``"frame": "body"``) are rotated into ENU with the
autopilot's ``ATTITUDE_QUATERNION`` interpolated to the frame's capture time
(``companion.attitude``); each sample's ``time_boot_ms`` is put on the fleet clock when it
arrives (sim: as it is; utc: TIMESYNC to the local clock, bounded by the receipt time, then
the shell's UTC offset). Frames without a fresh attitude are refused (``stale_attitude``). A
body frame that the next attitude sample should already cover (``AttitudeHistory.should_wait``)
waits for it, at most ``ATTITUDE_WAIT_S`` of local time, and frames after it wait in order.

Drives: ``event`` sends one setpoint per accepted bearing frame stamped ``time_boot_ms =
round(t_s·1000)`` (the shim's lockstep waits for it); between frames a keep-alive repeats the
last setpoint (or a zero one when bearings are stale) every ``keepalive_s`` so PX4's offboard
signal stays valid during Hold/resume. ``periodic`` sends at ``rates.control_hz`` on the
autopilot clock (TIMESYNC, else the latest autopilot time_boot_ms) from the latest estimates.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.attitude import (
    ATTITUDE_MAX_LATENCY_S,
    ATTITUDE_WAIT_S,
    AttitudeHistory,
    ap_to_fleet_s,
)
from companion.config import CompanionConfig, controller_for, follower_for, limits_of
from companion.controllers import clamp_velocity
from companion.errors import PayloadError
from companion.follower import BearingFollower, FollowerStep
from companion.mavlink_codec import (
    MAV_AUTOPILOT_PX4,
    MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    MavlinkCodec,
    MavlinkSigning,
    ned_to_enu,
)
from companion.payloads import (
    BearingValidator,
    Telemetry,
    Topics,
    command_id_of,
    encode_ack,
    encode_offline,
    encode_status,
    parse_command,
    peek_frame,
)
from companion.record import FlightRecord
from companion.session import (
    PHASE_NAMES,
    Ack,
    Arrived,
    AutopilotAlive,
    AutopilotRebooted,
    BearingsSeen,
    Command,
    CommandAck,
    Exit,
    Heartbeat,
    LandedState,
    Log,
    OffboardSession,
    Output,
    Phase,
    PhaseChanged,
    RequestArm,
    RequestLand,
    RequestMode,
    RequestTakeoff,
    SetpointSent,
    Shutdown,
)
from companion.session import Action as SessionAction
from companion.streams import StreamPlan, StreamRequest, stream_rates
from companion.timesync import TimesyncEstimator
from formation.rotations import dcm_from_euler_deg
from formation.scenario import Scenario

FloatArray = NDArray[np.float64]
log = logging.getLogger("companion")

ZERO3 = np.zeros(3)
REBOOT_JUMP_MS = 1000  # time_boot_ms this far backwards: the autopilot restarted


def _is_body(payload: bytes | str) -> bool:
    if ("body" not in payload) if isinstance(payload, str) else (b"body" not in payload):
        return False
    pk = peek_frame(payload)
    return pk is not None and pk[0] == "body"


class Publication(NamedTuple):
    """One MQTT message to publish. QoS 1 for what must arrive (status, command acks: the
    ground station acts on them), QoS 0 for what the next one replaces (telemetry)."""

    topic: str
    payload: bytes
    retain: bool = False
    qos: int = 0


@dataclass
class Outbox:
    """What the shell must send: MAVLink bytes, MQTT ``Publication``s, an exit.
    ``autopilot``: our autopilot (system and component) spoke in the bytes just received, so
    the shell may take their sender as the autopilot's address."""

    mavlink: list[bytes] = field(default_factory=list)
    mqtt: list[Publication] = field(default_factory=list)
    exit: Exit | None = None
    setpoint: bool = False  # a setpoint is among the MAVLink bytes
    autopilot: bool = False

    def merge(self, other: Outbox) -> Outbox:
        self.mavlink += other.mavlink
        self.mqtt += other.mqtt
        self.exit = self.exit or other.exit
        self.setpoint = self.setpoint or other.setpoint
        self.autopilot = self.autopilot or other.autopilot
        return self


@dataclass(frozen=True)
class _Setpoint:
    """One setpoint: ``accel`` [m/s²] (followers in formation), ``velocity`` [m/s] (a hold
    without a position estimate), or ``position`` [m, the autopilot's local ENU frame] with an
    optional velocity feed-forward ``vel`` (holds, form-up, leaders' reference)."""

    kind: str  # "accel" | "velocity" | "position"
    boot_ms: int
    accel: FloatArray | None = None
    vel: FloatArray | None = None
    pos: FloatArray | None = None


class CompanionCore:
    """Everything the companion decides, fed with bytes/payloads and the local time."""

    def __init__(
        self,
        sc: Scenario,
        cfg: CompanionConfig,
        datagram: bool = True,
        signing: MavlinkSigning | None = None,
    ) -> None:
        self.sc = sc
        self.cfg = cfg
        aid = cfg.agent_id
        self.agent = sc.agent(aid)
        self.role = self.agent.role
        self.topics = Topics.of(sc.fleet, aid)
        self.neighbours = sc.neighbours(aid)
        sysid = cfg.sysid
        self.codec = MavlinkCodec(
            sysid=sysid, target_system=sysid, datagram=datagram, signing=signing
        )
        self.validator = BearingValidator(aid, self.neighbours)
        self.attitude = AttitudeHistory(
            dcm_from_euler_deg(sc.camera_mount_of(aid)), cfg.attitude_max_age_s
        )
        self._pending: deque[tuple[bytes | str, float]] = deque()  # (frame, local arrival)
        # utc clock: attitude receipt − TIMESYNC capture time (samples, late > 20 ms, early < 0)
        self._att_clock: dict[str, float] = {
            "samples": 0,
            "late": 0,
            "early": 0,
            "lag_max_s": -math.inf,
            "lag_min_s": math.inf,
        }
        self.session = OffboardSession(cfg.session)
        # the telemetry we read, asked for once the autopilot is seen (companion.streams)
        self.streams: StreamPlan | None = (
            StreamPlan(
                stream_rates(sc.sensors.frame == "body"),
                cfg.session.retry_s,
                cfg.session.max_attempts,
            )
            if cfg.request_streams
            else None
        )
        self.timesync = TimesyncEstimator()
        self.controller_kind = cfg.controller or sc.controller.kind
        self.follower: BearingFollower | None = None
        self._reference = self.agent.reference()
        self._limits = limits_of(sc)
        self._last_seen: dict[int, float] = {}
        if self.role == "follower":
            self.follower = follower_for(
                sc, aid, controller_for(sc, self.controller_kind), cfg.stale_after_s
            )
        # the autopilot's local frame: scenario ENU = local ENU + offset. With the scenario's
        # geodetic origin the offset comes from the autopilot's EKF origin (GPS_GLOBAL_ORIGIN);
        # without it, the local origin is the ground point below the agent's initial position
        x0, y0, _ = self.agent.initial
        self.initial_enu = np.array(self.agent.initial, dtype=float)
        self.offset_enu: FloatArray | None = np.array([x0, y0, 0.0]) if sc.origin is None else None
        self._next_origin_req_s = -math.inf
        self.pos_local: FloatArray | None = None  # latest LOCAL_POSITION_NED, as ENU
        self.vel_local: FloatArray | None = None
        self._pos_at_s = -math.inf  # local time it arrived
        self.home_alt_amsl_m: float | None = None
        self.fleet_offset_s = 0.0  # utc clock: fleet time = now_s + this (set by the shell)
        self._hold: FloatArray | None = None  # the point held (local ENU)
        self._hold_key: object = None  # what the hold point was captured for
        self._form_up: tuple[FloatArray, float] | None = None  # (start, fleet time) of it
        self._settled_since: float | None = None
        self._leader_p0: FloatArray | None = None  # where a leader's reference starts
        self._answered: float | None = None  # the frame time the last setpoint answered
        self._last_frame_local_s: float | None = None
        self.record = FlightRecord(aid, self.neighbours, self._meta())
        self.last_frame_t_s: float | None = None
        self.last_step: FollowerStep | None = None
        self.last_sp: _Setpoint | None = None
        self._last_sp_sent_s: float | None = None
        self._alive_s = -math.inf
        self._ap_boot: tuple[float, float] | None = None  # (autopilot time [s], local now)
        # the latest time_boot_ms of the autopilot, per message type
        self._ap_latest_ms: dict[str, int] = {}
        self.autopilot_reboots = 0
        self._next_hb_s = -math.inf
        self._next_ts_s = -math.inf
        self._next_tel_s = -math.inf
        self._next_ctrl_s = -math.inf
        self._next_status_s = -math.inf
        self._status_key: tuple[Any, ...] | None = None
        self.loop_ms: float | None = None
        self.sent_setpoints = 0
        self._reject_logged: dict[str, int] = {}
        self.exit: Exit | None = None

    # -- small helpers -----------------------------------------------------------------------
    def _meta(self) -> dict[str, Any]:
        return {
            "id": self.cfg.agent_id,
            "role": self.role,
            "controller": self.controller_kind,
            "t0_s": self.session.t0_s,
            "rejected": dict(self.validator.rejected),
            "frames": dict(self.validator.frames),
            "attitude": dict(self.attitude.stats),
            "attitude_clock": {
                k: (v if math.isfinite(v) else None) for k, v in self._att_clock.items()
            },
            "phase_names": PHASE_NAMES,
            "drive": self.cfg.drive,
            "scenario": self.sc.name,
            "fleet": self.sc.fleet,
            "estimator": self.sc.estimator.kind,
            "neighbours": list(self.neighbours),
            "clock": self.cfg.clock,
            "autopilot_sysid": self.cfg.sysid,
            "local_offset_enu": None
            if self.offset_enu is None
            else [float(x) for x in self.offset_enu],
            "streams": None if self.streams is None else self._streams_meta(self.streams),
        }

    @staticmethod
    def _streams_meta(p: StreamPlan) -> dict[str, Any]:
        """Rates asked for (Hz, None = the autopilot's default) and the acks' MAV_RESULTs."""
        return {
            "asked_hz": {str(k): v for k, v in p.rates.items()},
            "acked": {str(k): v for k, v in p.acked.items()},
            "given_up": list(p.given_up),
        }

    def refresh_meta(self) -> None:
        self.record.meta.update(self._meta())
        self.record.meta["codec"] = vars(self.codec.stats).copy()
        self.record.meta["setpoints_sent"] = self.sent_setpoints

    def autopilot_time_s(self, now_s: float) -> float | None:
        """The autopilot's clock [s] now: TIMESYNC if synced, else the latest time_boot_ms
        advanced by the local time since it arrived."""
        t = self.timesync.remote_s(now_s)
        if t is not None:
            return t
        if self._ap_boot is not None:
            return self._ap_boot[0] + (now_s - self._ap_boot[1])
        return None

    def fleet_now(self, now_s: float) -> float | None:
        """The fleet's clock now: the system clock (utc) or the simulation's, which is the
        autopilots' clock (sim)."""
        if self.cfg.clock == "utc":
            return now_s + self.fleet_offset_s
        return self.autopilot_time_s(now_s)

    def _stamp(self, t_s: float, now_s: float) -> int:
        """``time_boot_ms`` of a setpoint answering fleet time ``t_s``: the frame's own time
        on the sim clock (the lockstep gate waits for it); else the autopilot's clock now."""
        if self.cfg.clock == "sim":
            return max(0, int(round(t_s * 1000.0)))
        t_ap = self.autopilot_time_s(now_s)
        return 0 if t_ap is None else max(0, int(t_ap * 1000.0)) & 0xFFFFFFFF

    @property
    def target_local(self) -> FloatArray | None:
        """The initial position in the autopilot's local frame (None: frame not known yet)."""
        return None if self.offset_enu is None else self.initial_enu - self.offset_enu

    def position_scenario(self) -> FloatArray | None:
        """The autopilot's position estimate in the scenario frame, None when unknown."""
        if self.pos_local is None or self.offset_enu is None:
            return None
        return self.pos_local + self.offset_enu

    def _on_origin(self, m: Any) -> None:
        """GPS_GLOBAL_ORIGIN: where the EKF's local origin is; with the scenario's geodetic
        origin that places the local frame in the scenario's (flat earth, metres)."""
        o = self.sc.origin
        if o is None:
            return
        lat, lon, alt = m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)):
            return
        r = 6_371_000.0
        north = math.radians(lat - o.lat_deg) * r
        east = math.radians(lon - o.lon_deg) * r * math.cos(math.radians(o.lat_deg))
        new = np.array([east, north, alt - o.alt_m])
        if self.offset_enu is None or np.linalg.norm(new - self.offset_enu) > 0.01:
            log.info("autopilot's local origin at %s m in the scenario frame", np.round(new, 3))
        self.offset_enu = new

    def _position_fresh(self, now_s: float) -> FloatArray | None:
        if self.pos_local is None or now_s - self._pos_at_s > self.cfg.position_timeout_s:
            return None
        return self.pos_local

    def _stale(self, t_s: float) -> tuple[int, ...]:
        """Neighbours without a sample newer than ``stale_after_s`` at sensor time ``t_s``."""
        lim = self.cfg.stale_after_s
        if self.follower is not None:
            last = {j: e.t_s for j, e in self.follower.estimators.items()}
        else:
            last = {j: self._last_seen.get(j) for j in self.neighbours}
        return tuple(j for j, tj in last.items() if tj is None or t_s - tj > lim)

    # -- session actions -------------------------------------------------------------------
    def _apply(self, actions: list[SessionAction], now_s: float) -> Outbox:
        out = Outbox()
        c = self.codec
        for a in actions:
            if isinstance(a, RequestMode):
                log.info("requesting mode main=%d sub=%d", a.main, a.sub)
                out.mavlink.append(c.set_mode(a.main, a.sub))
            elif isinstance(a, RequestArm):
                log.info("requesting arm")
                out.mavlink.append(c.arm(True))
            elif isinstance(a, RequestTakeoff):
                alt = math.nan  # climb to the initial altitude (AMSL), else PX4's default
                z0 = float(self.initial_enu[2])
                if self.sc.origin is not None:
                    alt = self.sc.origin.alt_m + z0
                elif self.home_alt_amsl_m is not None:
                    alt = self.home_alt_amsl_m + z0
                log.info("requesting takeoff to %s m AMSL", "default" if math.isnan(alt) else alt)
                out.mavlink.append(c.takeoff(alt))
            elif isinstance(a, RequestLand):
                log.info("requesting land")
                out.mavlink.append(c.land())
            elif isinstance(a, Ack):
                ack = encode_ack(a.cmd_id, self.cfg.agent_id, a.ok, a.detail)
                out.mqtt.append(Publication(self.topics.ack, ack, qos=1))
            elif isinstance(a, Log):
                log.log(a.level, a.text)
            elif isinstance(a, PhaseChanged):
                self.record.meta["t0_s"] = self.session.t0_s
                out.merge(self._status(now_s, force=True))
            elif isinstance(a, Exit):
                self.exit = a
                out.exit = a
        return out

    def _ask_stream(self, req: StreamRequest | None, out: Outbox) -> None:
        if req is None:
            return
        if req.attempt == 1:
            log.debug("asking for message %d every %g us", req.msg_id, req.interval_us)
        elif req.attempt == self.cfg.session.max_attempts:
            log.warning(
                "no COMMAND_ACK to SET_MESSAGE_INTERVAL(%d): last attempt (#%d)",
                req.msg_id,
                req.attempt,
            )
        out.mavlink.append(self.codec.set_message_interval(req.msg_id, req.interval_us))

    # -- inputs ----------------------------------------------------------------------------
    def on_mavlink(self, data: bytes, now_s: float) -> Outbox:
        """Bytes from the link. Only our autopilot's messages get here (the codec drops and
        counts every other system and component); a heartbeat must also say PX4."""
        self.codec.advance(now_s)
        out = Outbox()
        for m in self.codec.receive(data):
            out.autopilot = True
            kind = m.get_type()
            if kind == "HEARTBEAT":
                if m.autopilot != MAV_AUTOPILOT_PX4:
                    self.codec.stats.foreign += 1
                    continue  # our system and component, but not a PX4 autopilot
                hb = Heartbeat(int(m.custom_mode), int(m.base_mode), int(m.system_status))
                out.merge(self._apply(self.session.handle(hb, now_s), now_s))
                out.merge(self._status(now_s))
                if self.streams is not None and not self.streams.started:
                    self.streams.restart()
                    self._ask_stream(self.streams.due(now_s), out)
            elif kind == "COMMAND_ACK":
                out.merge(
                    self._apply(self.session.handle(CommandAck(m.command, m.result), now_s), now_s)
                )
                if self.streams is not None:
                    self._ask_stream(self.streams.on_ack(m.command, m.result, now_s), out)
            elif kind == "EXTENDED_SYS_STATE":
                self.session.handle(LandedState(int(m.landed_state)), now_s)
            elif kind == "TIMESYNC":
                reply = self.timesync.handle(int(m.tc1), int(m.ts1), int(now_s * 1e9))
                if reply is not None:
                    out.mavlink.append(self.codec.timesync(*reply))
            else:
                tb = getattr(m, "time_boot_ms", None)
                if isinstance(tb, int) and m.get_srcComponent() == 1:
                    out.merge(self._check_reboot(kind, tb, now_s))
                    self._ap_boot = (tb / 1000.0, now_s)
                if kind == "ATTITUDE_QUATERNION" and isinstance(tb, int):
                    self._on_attitude(m, tb, now_s)
                    if self._pending:
                        out.merge(self._flush_frames(now_s))
                elif kind == "LOCAL_POSITION_NED":
                    out.merge(self._on_position(m, now_s))
                elif kind == "GPS_GLOBAL_ORIGIN":
                    self._on_origin(m)
                elif kind == "GLOBAL_POSITION_INT":
                    alt = (int(m.alt) - int(m.relative_alt)) / 1000.0
                    if math.isfinite(alt):
                        self.home_alt_amsl_m = alt
            if now_s - self._alive_s >= 0.1:
                self._alive_s = now_s
                self.session.handle(AutopilotAlive(), now_s)
        return out

    def _on_attitude(self, m: Any, time_boot_ms: int, now_s: float) -> None:
        """ATTITUDE_QUATERNION (body FRD → NED) into the history, at its fleet capture time."""
        off = self.timesync.offset_ns
        if off is not None and self.cfg.clock == "utc":  # how far receipt is from capture
            lag = now_s - (time_boot_ms / 1000.0 - off * 1e-9)
            c = self._att_clock
            c["samples"] += 1
            c["late"] += lag > ATTITUDE_MAX_LATENCY_S
            c["early"] += lag < 0.0
            c["lag_max_s"] = max(c["lag_max_s"], lag)
            c["lag_min_s"] = min(c["lag_min_s"], lag)
        t = ap_to_fleet_s(
            time_boot_ms / 1000.0,
            now_s,
            self.cfg.clock,
            None if off is None else off * 1e-9,
            self.fleet_offset_s,
        )
        self.attitude.add(t, (m.q1, m.q2, m.q3, m.q4))

    def _on_position(self, m: Any, now_s: float) -> Outbox:
        p = np.array(ned_to_enu((m.x, m.y, m.z)), dtype=float)
        v = np.array(ned_to_enu((m.vx, m.vy, m.vz)), dtype=float)
        if not (np.isfinite(p).all() and np.isfinite(v).all()):
            return Outbox()
        self.pos_local, self.vel_local, self._pos_at_s = p, v, now_s
        if self.session.phase is not Phase.FORM_UP:
            self._settled_since = None
            return Outbox()
        t = self.fleet_now(now_s)
        target = self.target_local
        if target is None:
            return Outbox()
        near = float(np.linalg.norm(p - target)) <= self.cfg.form_up_tolerance_m
        if t is None or not near or float(np.linalg.norm(v)) > 0.3:
            self._settled_since = None
            return Outbox()
        if self._settled_since is None:
            self._settled_since = t
        if t - self._settled_since < self.cfg.form_up_settle_s:
            return Outbox()
        self._settled_since = None
        log.info("arrived at the initial position (estimate %s)", np.round(p - target, 3))
        return self._apply(self.session.handle(Arrived(), now_s), now_s)

    def _check_reboot(self, kind: str, time_boot_ms: int, now_s: float) -> Outbox:
        """The autopilot's clock going back by more than ``REBOOT_JUMP_MS`` within one message
        type: it restarted (a late UDP datagram is a few ms old, never seconds). Per type,
        because PX4 stamps some messages with their data's time, not the send time: on ten
        loaded PX4 v1.16 instances one arrived stamped 2.4 s before the newest other message,
        and a fleet-wide comparison took that for a reboot during takeoff."""
        last = self._ap_latest_ms.get(kind)
        if last is None or time_boot_ms >= last - REBOOT_JUMP_MS:
            self._ap_latest_ms[kind] = time_boot_ms if last is None else max(last, time_boot_ms)
            return Outbox()
        self._ap_latest_ms = {kind: time_boot_ms}  # every type starts again from the new boot
        self.autopilot_reboots += 1
        self.timesync = TimesyncEstimator()  # its offset was to the old boot's clock
        self.attitude.clear()
        if self.streams is not None and self.streams.started:  # it forgot the rates asked
            self.streams.restart()
        detail = (
            f"autopilot rebooted ({kind}.time_boot_ms {last} → {time_boot_ms}, "
            f"reboot #{self.autopilot_reboots})"
        )
        log.error("%s: stopped commanding; only a fleet start flies it again", detail)
        out = self._apply(self.session.handle(AutopilotRebooted(detail), now_s), now_s)
        return out.merge(self._status(now_s, force=True))

    def on_bearings(self, payload: bytes | str, now_s: float) -> Outbox:
        """A bearing frame payload: validate, observe, and in event drive answer it (a body
        frame the next attitude sample should cover first waits for it: ``_flush_frames``)."""
        self.codec.advance(now_s)
        if self._attitude_off() and _is_body(payload):
            assert self.streams is not None
            log.warning("a body-frame bearing frame: asking the autopilot for its attitude")
            self.streams.ask(MAVLINK_MSG_ID_ATTITUDE_QUATERNION, None)
        if self._pending or self._must_wait(payload):
            if not self._pending:
                self.attitude.stats["waited"] += 1
            self._pending.append((payload, now_s))
            return Outbox()
        return self._frame(payload, now_s)

    def _frame_age(self, t_s: float, now_s: float) -> float | None:
        """How old a frame stamped ``t_s`` is on arrival [s], on the utc fleet clock; None on
        the sim clock (a lockstep frame cannot be late: the simulation waits for its answer,
        and the autopilot-time estimate there runs ahead of or behind a faster or slower
        simulation)."""
        if self.cfg.clock != "utc":
            return None
        return now_s + self.fleet_offset_s - t_s

    def _attitude_off(self) -> bool:
        """We asked the autopilot not to send ATTITUDE_QUATERNION (ENU bearings expected)."""
        p = self.streams
        return p is not None and p.rates.get(MAVLINK_MSG_ID_ATTITUDE_QUATERNION, None) == 0.0

    def _must_wait(self, payload: bytes | str) -> bool:
        if len(self.attitude) == 0 or (
            "body" not in payload if isinstance(payload, str) else b"body" not in payload
        ):
            return False  # no attitude to wait for, or plainly not a body frame
        pk = peek_frame(payload)
        return pk is not None and pk[0] == "body" and self.attitude.should_wait(pk[1])

    def _flush_frames(self, now_s: float) -> Outbox:
        """The waiting frames, in order, whose attitude came or whose wait is over."""
        out = Outbox()
        while self._pending:
            payload, t_in = self._pending[0]
            if now_s - t_in < ATTITUDE_WAIT_S and self._must_wait(payload):
                break
            self._pending.popleft()
            out.merge(self._frame(payload, now_s))
        return out

    def _frame(self, payload: bytes | str, now_s: float) -> Outbox:
        try:
            frame = self.validator.parse(payload, self.attitude)
        except PayloadError as exc:
            n = self._reject_logged.get(exc.reason, 0) + 1
            self._reject_logged[exc.reason] = n
            if n <= 5 or n % 100 == 0:
                log.warning("bearing frame rejected [%s] (#%d): %s", exc.reason, n, exc)
            return Outbox()
        t = frame.t_s
        age = self._frame_age(t, now_s)
        if age is not None and age > self.cfg.max_frame_age_s:
            # seconds-old bearings steer a vehicle into where its neighbours were: refused, so
            # that the follower holds once every neighbour's last fresh sample is stale
            n = self.validator.rejected["old"] + 1
            self.validator.rejected["old"] = n
            if n <= 5 or n % 100 == 0:
                log.warning(
                    "bearing frame rejected [old] (#%d): t_s %.3f is %.3f s old on the fleet "
                    "clock (companion.max_frame_age_s %g)",
                    n,
                    t,
                    age,
                    self.cfg.max_frame_age_s,
                )
            return Outbox()
        if frame.restarted:
            log.warning("the sensor clock restarted (t_s %.3f): estimators reset", t)
            self._last_seen.clear()
            if self.follower is not None:
                self.follower.reset()
        self.last_frame_t_s = t
        self._last_frame_local_s = now_s
        rejected: tuple[int, ...] = ()
        if self.follower is not None:
            rejected = self.follower.observe(t, frame.bearings)
        else:
            for j in frame.bearings:
                self._last_seen[j] = t
        stale = self._stale(t)
        out = self._apply(self.session.handle(BearingsSeen(fresh=not stale), now_s), now_s)
        step: FollowerStep | None = None
        if self.cfg.drive == "event" and self.session.output is not Output.NONE:
            sp, step = self._command(t, now_s, rejected)
            out.merge(self._send_setpoint(sp, now_s))
            self._answered = t
        self._record_row(frame.bearings, t, step, age)
        return out

    def _command(
        self, t_s: float, now_s: float, rejected: tuple[int, ...] = ()
    ) -> tuple[_Setpoint, FollowerStep | None]:
        """The setpoint for fleet time ``t_s`` in the session's current output."""
        s = self.session
        boot_ms = self._stamp(t_s, now_s)
        output = s.output
        if output is not Output.FORMATION:
            self._leader_p0 = None
        if output is Output.FORM_UP:
            return self._form_up_sp(t_s, now_s, boot_ms), None
        if not self._formation_active(t_s):
            if self.follower is not None:  # held by the autopilot's position loop: ~0 accel
                self.follower.note_command(t_s, ZERO3)
            return self._hold_sp(now_s, boot_ms), None
        assert s.t0_s is not None
        if self.follower is not None:
            step = self.follower.command(t_s, rejected)
            self.last_step = step
            if not step.healthy:  # a neighbour unseen: hold where we are, never coast
                return self._hold_sp(now_s, boot_ms, key="unhealthy"), step
            self._hold_key = None
            return _Setpoint("accel", boot_ms, accel=np.asarray(step.accel_m_s2, dtype=float)), step
        traj = self._reference
        assert traj is not None
        tau = t_s - s.t0_s
        v, _ = clamp_velocity(traj.velocity(tau), self._limits)
        if self._leader_p0 is None:
            self._leader_p0 = self._leader_anchor(traj.displacement(tau), now_s)
        if self._leader_p0 is None:  # no position estimate: the reference velocity alone
            return _Setpoint("velocity", boot_ms, vel=v), None
        pos = self._leader_p0 + traj.displacement(tau)
        return _Setpoint("position", boot_ms, vel=v, pos=pos), None

    def _formation_active(self, t_s: float) -> bool:
        """The control law runs at fleet time ``t_s``: in ``formation`` and t0 reached."""
        s = self.session
        return s.output is Output.FORMATION and s.t0_s is not None and t_s >= s.t0_s

    def _leader_anchor(self, moved: FloatArray, now_s: float) -> FloatArray | None:
        """The anchor p0 of a leader's reference p0 + displacement(tau) (local frame), fixed
        when the reference takes over, ``moved`` = the displacement at that tau. The initial
        position when the scenario's reference is then within the form-up tolerance of the
        point held, so that the leaders' geometry is the scenario's and not their hold errors
        (on PX4 those put the two leaders of small5-px4-wide 2-6 cm off each other for the
        whole flight); else (a start late after t0, a restart after a hold elsewhere) the
        anchor that puts the reference at the point held, so that the setpoint never jumps
        and the leader goes on from there at the reference's velocity."""
        here = self._hold if self._hold is not None else self._position_fresh(now_s)
        if here is None:
            return None
        target = self.target_local
        tol = self.cfg.form_up_tolerance_m
        if target is not None and float(np.linalg.norm(target + moved - here)) <= tol:
            return target.copy()
        return np.asarray(here - moved, dtype=float)

    def _hold_sp(self, now_s: float, boot_ms: int, key: object = None) -> _Setpoint:
        """Position setpoint at the point held. While OFFBOARD is not ours yet (streaming,
        takeoff, switching) the point follows the estimate, so that the switch is seamless;
        ``ready`` holds the initial position, and so does ``formation`` until t0 after it;
        any other hold captures the estimate once on entry. Without a fresh estimate: zero
        velocity (PX4 holds that reasonably well)."""
        phase = self.session.phase
        key = key if key is not None else phase
        here = self._position_fresh(now_s)
        if phase in (Phase.STREAMING, Phase.TAKEOFF, Phase.SWITCHING):
            self._hold, self._hold_key = (None if here is None else here.copy()), None
        elif phase is Phase.READY and self.target_local is not None:
            self._hold, self._hold_key = self.target_local.copy(), key
        elif key is Phase.FORMATION and self._hold_key is Phase.READY and self._hold is not None:
            pass  # started, t0 not reached: still the initial position ``ready`` held
        elif self._hold_key != key or self._hold is None:
            if here is not None:
                self._hold, self._hold_key = here.copy(), key
            elif self._hold_key != key:
                self._hold = None
        if self._hold is None:
            return _Setpoint("velocity", boot_ms, vel=ZERO3)
        return _Setpoint("position", boot_ms, pos=self._hold.copy())

    def _form_up_sp(self, t_s: float, now_s: float, boot_ms: int) -> _Setpoint:
        """A point moving at ``form_up_speed_m_s`` from where the form-up began to the initial
        position, with its velocity as feed-forward; the target itself once reached."""
        if self._form_up is None:
            start = self._position_fresh(now_s)
            if start is None:
                start = self._hold
            if start is None:
                return _Setpoint("velocity", boot_ms, vel=ZERO3)
            self._form_up = (start.copy(), t_s)
            self._hold = None
        start, t_begin = self._form_up
        target = self.target_local
        if target is None:  # the frame is not placed yet (GPS_GLOBAL_ORIGIN awaited): stay
            return _Setpoint("position", boot_ms, pos=start.copy())
        d = target - start
        dist = float(np.linalg.norm(d))
        travelled = self.cfg.form_up_speed_m_s * max(0.0, t_s - t_begin)
        if dist <= 1e-9 or travelled >= dist:
            return _Setpoint("position", boot_ms, vel=ZERO3, pos=target.copy())
        u = d / dist
        return _Setpoint(
            "position", boot_ms, vel=u * self.cfg.form_up_speed_m_s, pos=start + u * travelled
        )

    def _send_setpoint(self, sp: _Setpoint, now_s: float) -> Outbox:
        out = Outbox()
        if self.session.phase is not Phase.FORM_UP:
            self._form_up = None
        if sp.kind == "accel":
            assert sp.accel is not None
            out.mavlink.append(self.codec.accel_setpoint(sp.boot_ms, sp.accel))
        elif sp.kind == "position":
            assert sp.pos is not None
            out.mavlink.append(self.codec.position_setpoint(sp.boot_ms, sp.pos, sp.vel))
        else:
            assert sp.vel is not None
            out.mavlink.append(self.codec.velocity_setpoint(sp.boot_ms, sp.vel))
        out.setpoint = True
        self.last_sp = sp
        self._last_sp_sent_s = now_s
        self.sent_setpoints += 1
        out.merge(self._apply(self.session.handle(SetpointSent(), now_s), now_s))
        return out

    def _record_row(
        self,
        bearings: Mapping[int, FloatArray],
        t_s: float,
        step: FollowerStep | None,
        age_s: float | None = None,
    ) -> None:
        sp = self.last_sp
        if sp is not None and self.cfg.drive == "event" and self._answered != t_s:
            sp = None  # no setpoint answered this frame
        rates = {}
        if self.follower is not None:  # the estimates of the neighbours sampled in this frame
            est = self.follower.group.estimators
            # the rates the command read (a second prediction after the new command would cost
            # an input-aware filter its work again and record what no command used)
            rows = step.rates if step is not None and step.rates is not None else est.rates
            times = est.times.tolist()
            nb = self.follower.neighbours
            rates = {j: rows[i] for i, j in enumerate(nb) if times[i] == t_s}
        self.record.append(
            t_s,
            int(self.session.phase),
            e=None if step is None else step.e,
            eps=None if step is None else step.eps,
            accel_cmd_enu=None if sp is None else sp.accel,
            vel_cmd_enu=None if sp is None else sp.vel,
            pos_cmd_enu=None
            if sp is None or sp.pos is None or self.offset_enu is None
            else sp.pos + self.offset_enu,
            pos_est_enu=self.position_scenario(),
            saturated=bool(step.output.saturated) if step is not None else False,
            healthy=step.healthy if step is not None else not self._stale(t_s),
            bearings=bearings,
            rates=rates,
            nu=step.output.nu if step is not None else None,
            age_ms=None if age_s is None else age_s * 1e3,
        )

    def on_command(self, payload: bytes | str, now_s: float) -> Outbox:
        self.codec.advance(now_s)
        try:
            cmd = parse_command(payload)
        except PayloadError as exc:
            log.warning("fleet command rejected [%s]: %s", exc.reason, exc)
            cid = command_id_of(payload)
            out = Outbox()
            if cid is not None:
                ack = encode_ack(cid, self.cfg.agent_id, False, str(exc))
                out.mqtt.append(Publication(self.topics.ack, ack, qos=1))
            return out
        log.info("fleet command %s (%s)", cmd.cmd, cmd.cmd_id)
        if cmd.cmd == "set-controller":
            assert cmd.controller is not None
            if self.follower is not None:
                self.follower.set_controller(controller_for(self.sc, cmd.controller))
            self.controller_kind = cmd.controller
            self.record.meta["controller"] = cmd.controller
        before = self.session.phase
        out = self._apply(self.session.handle(Command(cmd), now_s), now_s)
        if (
            cmd.cmd == "start"
            and before not in (Phase.FORMATION, Phase.STALE_HOLD)
            and self.follower is not None
        ):
            self.follower.controller.reset()  # the integral state starts at t0
        return out.merge(self._status(now_s, force=True))

    def shutdown(self, now_s: float, reason: str = "signal") -> Outbox:
        self.codec.advance(now_s)
        return self._apply(self.session.handle(Shutdown(reason), now_s), now_s)

    # -- time --------------------------------------------------------------------------------
    def tick(self, now_s: float) -> Outbox:
        self.codec.advance(now_s)
        out = self._apply(self.session.tick(now_s), now_s)
        if self._pending:
            out.merge(self._flush_frames(now_s))
        c = self.codec
        if now_s >= self._next_hb_s:
            self._next_hb_s = now_s + self.cfg.heartbeat_period_s
            out.mavlink.append(c.heartbeat())
        if (
            self.sc.origin is not None
            and self.offset_enu is None
            and self.session.vehicle.last_hb_s is not None
            and now_s >= self._next_origin_req_s
        ):
            self._next_origin_req_s = now_s + self.cfg.session.retry_s
            out.mavlink.append(c.request_message(MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
        if self.streams is not None and self.streams.started:
            self._ask_stream(self.streams.due(now_s), out)
        if now_s >= self._next_ts_s and self.session.vehicle.last_hb_s is not None:
            self._next_ts_s = now_s + self.cfg.timesync_period_s
            out.mavlink.append(c.timesync(*self.timesync.request(int(now_s * 1e9))))
        output = self.session.output
        if self.cfg.drive == "periodic":
            if now_s >= self._next_ctrl_s:
                self._next_ctrl_s = max(self._next_ctrl_s + 1.0 / self.sc.rates.control_hz, now_s)
                t_fleet = self.fleet_now(now_s)
                if output is not Output.NONE and t_fleet is not None:
                    sp, _ = self._command(t_fleet, now_s)
                    out.merge(self._send_setpoint(sp, now_s))
        elif (
            output is not Output.NONE
            and self._last_sp_sent_s is not None
            and now_s - self._last_sp_sent_s >= self.cfg.keepalive_s
        ):
            out.merge(self._keepalive(now_s))
        if now_s >= self._next_tel_s:
            self._next_tel_s = now_s + 1.0 / self.cfg.telemetry_hz
            out.mqtt.append(Publication(self.topics.telemetry, self.telemetry().encode()))
        out.merge(self._status(now_s))
        return out

    def _keepalive(self, now_s: float) -> Outbox:
        """Between frames: repeat the last formation setpoint (same stamp, so it answers no
        new lockstep frame) while frames are recent (``stale_after_s``); else, and outside
        the formation, the hold / form-up setpoint of the current phase."""
        last = self.last_sp
        if last is None:
            return Outbox()
        recent = (
            self._last_frame_local_s is not None
            and now_s - self._last_frame_local_s <= self.cfg.stale_after_s
        )
        if self.session.output is Output.FORMATION and not self.session.stale and recent:
            return self._send_setpoint(last, now_s)
        t = self.last_frame_t_s if self.last_frame_t_s is not None else 0.0
        if self.session.output is Output.FORM_UP:
            sp = self._form_up_sp(t, now_s, last.boot_ms)
        else:
            # after t0 a frame gap is a neighbour unseen; before it, the phase's own hold
            sp = self._hold_sp(
                now_s, last.boot_ms, key="unhealthy" if self._formation_active(t) else None
            )
        return self._send_setpoint(sp, now_s)

    # -- MQTT outputs ------------------------------------------------------------------------
    def status_payload(self) -> bytes:
        s = self.session
        return encode_status(
            self.cfg.agent_id,
            s.phase.label,
            s.mode,
            s.armed,
            self.role,
            self.controller_kind,
            self.last_frame_t_s,
            self.autopilot_reboots,
        )

    def _status(self, now_s: float, force: bool = False) -> Outbox:
        s = self.session
        key = (s.phase, s.mode, s.armed, self.controller_kind)
        out = Outbox()
        if force or key != self._status_key or now_s >= self._next_status_s:
            self._status_key = key
            self._next_status_s = now_s + 1.0
            out.mqtt.append(Publication(self.topics.status, self.status_payload(), True, 1))
        return out

    def telemetry(self) -> Telemetry:
        s = self.session
        step = self.last_step if s.output is Output.FORMATION else None
        sp = self.last_sp
        return Telemetry(
            agent_id=self.cfg.agent_id,
            t_s=self.last_frame_t_s,
            phase=s.phase.label,
            mode=s.mode,
            e=None if step is None else step.e,
            accel_cmd=None if sp is None else sp.accel,
            vel_cmd=None if sp is None else sp.vel,
            saturated=bool(step.output.saturated) if step is not None else False,
            healthy=not s.stale,
            stale=self._stale(self.last_frame_t_s)
            if self.last_frame_t_s is not None
            else self.neighbours,
            loop_ms=self.loop_ms,
            rejected=dict(self.validator.rejected),
            autopilot_reboots=self.autopilot_reboots,
        )

    def offline_payload(self) -> bytes:
        return encode_offline(self.cfg.agent_id)
