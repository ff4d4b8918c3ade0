"""One emulated PX4 flight controller as seen over MAVLink (pure: messages in, messages out;
time is passed in, no sockets, no clock reads).

``Vehicle.handle(msg, now_s)`` takes any pymavlink message object (unknown or bad data
included, never raises) and returns the replies; ``step(now_s, dt_s)`` advances the commander
timers and the physics; ``telemetry_due(now_s)`` returns the streams whose interval elapsed, at
PX4's onboard-link default rates (changeable with SET_MESSAGE_INTERVAL); ``snapshot()`` is the
ground truth (ENU, SI).

Frames: the vehicle state is ENU [m, m/s, m/s²] in the scenario's frame; MAVLink is NED,
converted here only (``ned = (y_enu, x_enu, -z_enu)``). As on PX4, MAVLink positions
(LOCAL_POSITION_NED, ODOMETRY, position setpoints) are in the vehicle's local frame, whose
origin is its home: the ground point below its initial position (where it booted).
GLOBAL_POSITION_INT places the scenario origin at PX4 SITL's default home. Yaw is NED (0 =
north, positive towards east).

The vehicle's own clock: ``time_boot_ms = round((now_s − boot_s) * 1000)`` (likewise
``time_usec``, TIMESYNC), counted from its last boot at sim time ``boot_s``. By default every
vehicle of a shim shares the sim clock (``boot_s`` 0); like a real fleet's autopilots, each may
have booted ``boot_offset_s`` before the shim's t = 0 (``boot_s = −boot_offset_s``); a reboot
restarts it from 0.

Estimate: with ``estimate`` (``EstimateErrorParams``: an error process of its own;
``InsEstimateParams``: a GPS-aided inertial estimate that misses what the ``px4_sih`` attitude
errors do to the vehicle) the reported position and velocity (LOCAL_POSITION_NED, ODOMETRY,
GLOBAL_POSITION_INT) are the truth plus a slowly varying EKF-like error
(``sitl_shim.estimate``), and — as on PX4 — the autopilot's own position and
velocity loops (OFFBOARD setpoints, Hold, takeoff, landing) run on that estimate, so the
truth wanders by the error. ``snapshot()`` (the record, the bearing sensors) stays the truth.

Dynamics: ``ideal`` (the paper's), ``quadrotor``, or ``px4_sih`` (``sitl_shim.px4_sih``: PX4
v1.16 SIH's measured response; ``sih_params``, its errors seeded by ``seed``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.dialects.v20.common import MAVLink_message

from formation.errors import ConfigError
from sitl_shim import px4_modes
from sitl_shim.commander import (
    AutoDisarm,
    CommanderState,
    Ev,
    Event,
    Facts,
    Result,
    arming_allowed,
    failsafe_wants_disarm,
    failsafe_wants_terminate,
    nav_state,
    transition,
)
from sitl_shim.disturbances import Disturbance
from sitl_shim.estimate import (
    EstimateError,
    EstimateErrorParams,
    InsEstimate,
    InsEstimateParams,
    make_estimate,
    reference_on_estimate,
)
from sitl_shim.px4_modes import NavState
from sitl_shim.px4_params import ParamStore
from sitl_shim.px4_sih import Px4SihModel, Px4SihParams
from sitl_shim.quadrotor import (
    G_M_S2,
    IdealModel,
    Limits,
    Model,
    QuadrotorModel,
    QuadrotorParams,
    Reference,
    limits_from_params,
)

FloatArray = NDArray[np.float64]
_Vec3 = tuple[float, float, float]

COMPID = 1
FORCE_MAGIC = 21196
DYNAMICS = ("ideal", "quadrotor", "px4_sih")
# Takeoff and landing as measured on PX4 v1.16 SIH (truth on its SIH link, default parameters;
# docs/px4-observations.md): after NAV_TAKEOFF the vehicle leaves the ground ~3.6 s later (motor
# spool-up and PX4's takeoff ramp), climbs at up to ~0.8 m/s (MPC_TKO_SPEED 1.5 is not reached),
# and AUTO.TAKEOFF ends ~0.55 m below the target; AUTO.LAND descends at MPC_LAND_SPEED, slows
# to ~0.3 m/s for the last ~0.6 m, and the land detector reports landed ~3–5 s after touchdown.
LAND_DETECT_S = 4.0  # [s] on the ground this long → landed
LAND_CRAWL_ALT_M = 0.6  # [m] height below which AUTO.LAND descends at LAND_CRAWL_M_S
LAND_CRAWL_M_S = 0.3  # [m/s] (MPC_LAND_CRWL)
TAKEOFF_ACCEPT_M = 0.55  # [m] AUTO.TAKEOFF is complete this far below its target
TAKEOFF_MIN_M = 0.5  # [m] the lowest takeoff target above home
TAKEOFF_START_S = 3.6  # [s] after the command the climb starts ...
TAKEOFF_RAMP_S = 1.0  # [s] ... its rate ramping up in this time ...
TAKEOFF_CLIMB_M_S = 0.8  # [m/s] ... to this (or MPC_TKO_SPEED if lower)
RTL_ACCEPT_M = 0.3  # [m] horizontal distance to home at which RTL starts descending
RTL_CRUISE_M_S = 5.0  # [m/s] MPC_XY_CRUISE
LIMIT_POS_M = 1e5
LIMIT_VEL_M_S = 100.0
LIMIT_ACC_M_S2 = 100.0
LIMIT_YAW_RATE_RAD_S = 100.0

# SET_POSITION_TARGET type_mask bits
_X, _Y, _Z, _VX, _VY, _VZ, _AX, _AY, _AZ = (1 << i for i in range(9))
_FORCE, _YAW_IGN, _YAW_RATE_IGN = 512, 1024, 2048
FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED  # 1
FRAME_BODY_NED = mavlink2.MAV_FRAME_BODY_NED  # 8

# default stream rates of PX4's onboard link [Hz]
DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink2.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink2.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}

# PX4 SITL's default home (Zurich), for GLOBAL_POSITION_INT / HOME_POSITION
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0
_M_PER_DEG_LAT = 111_320.0
_M_PER_DEG_LON = _M_PER_DEG_LAT * math.cos(math.radians(HOME_LAT_DEG))


# manual modes: without RC (the shim has none) PX4 descends and lands in them
MANUAL_MODES = (NavState.POSCTL, NavState.ALTCTL, NavState.MANUAL, NavState.STAB, NavState.ACRO)


def enu_to_ned(v: FloatArray) -> FloatArray:
    return np.array([v[1], v[0], -v[2]], dtype=float)


def ned_to_enu(v: FloatArray) -> FloatArray:
    return np.array([v[1], v[0], -v[2]], dtype=float)


_NAN3 = (math.nan, math.nan, math.nan)
_ZERO3 = np.zeros(3)  # shared: no disturbance (read-only)
_ZERO3.flags.writeable = False


def _nan3() -> FloatArray:
    return np.array(_NAN3)


@dataclass(frozen=True)
class VehicleState:
    """Ground truth of one vehicle (ENU, SI units)."""

    t_s: float
    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    acc_enu_m_s2: FloatArray
    cmd_accel_enu_m_s2: FloatArray  # NaN×3 when the active setpoint is not acceleration
    cmd_vel_enu_m_s: FloatArray  # NaN×3 when no velocity setpoint
    dist_enu_m_s2: FloatArray
    custom_mode: int
    mode_name: str
    armed: bool
    landed: bool
    in_offboard: bool
    last_setpoint_time_boot_ms: int | None
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Setpoint:
    """A validated offboard setpoint, ENU (NaN = ignored axis); yaw NED [rad] or None."""

    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    acc_enu_m_s2: FloatArray
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    time_boot_ms: int
    type_mask: int
    frame: int

    @property
    def is_accel_only(self) -> bool:
        return bool(
            np.isfinite(self.acc_enu_m_s2).any()
            and not np.isfinite(self.pos_enu_m).any()
            and not np.isfinite(self.vel_enu_m_s).any()
        )


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class Vehicle:
    """One PX4-like vehicle: commander, parameters, offboard setpoints, dynamics, telemetry."""

    def __init__(
        self,
        instance: int,
        initial_enu_m: Any,
        *,
        airborne: bool,
        dynamics: str = "ideal",
        quad_params: QuadrotorParams | None = None,
        disturbance: Disturbance | None = None,
        params: Mapping[str, float] | None = None,
        yaw_rad: float = 0.0,
        sih_params: Px4SihParams | None = None,
        estimate: EstimateErrorParams | InsEstimateParams | None = None,
        seed: tuple[int, ...] = (0,),
        boot_offset_s: float = 0.0,
    ) -> None:
        if isinstance(instance, bool) or not isinstance(instance, int) or not 0 <= instance < 250:
            raise ConfigError("instance", f"expected an integer in [0, 250), got {instance!r}")
        try:
            p0 = np.array(initial_enu_m, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise ConfigError(
                "initial_enu_m", f"expected 3 numbers, got {initial_enu_m!r}"
            ) from None
        if not np.isfinite(p0).all():
            raise ConfigError("initial_enu_m", f"expected finite numbers, got {initial_enu_m!r}")
        if dynamics not in DYNAMICS:
            raise ConfigError("dynamics", f"expected one of {DYNAMICS}, got {dynamics!r}")
        if not (math.isfinite(boot_offset_s) and boot_offset_s >= 0):
            raise ConfigError("boot_offset_s", f"expected a number ≥ 0, got {boot_offset_s!r}")
        self.boot_offset_s = float(boot_offset_s)
        self.instance = instance
        self.sysid = instance + 1
        self.compid = COMPID
        merged = {"MAV_SYS_ID": float(self.sysid), **dict(params or {})}
        self._boot_params = merged
        self.params = ParamStore(merged)
        self.boot_s = -self.boot_offset_s  # sim time of the last boot: time_boot_ms counts from it
        self.reboots = 0
        self.dynamics = dynamics
        self.disturbance = disturbance
        self.stats: dict[str, int] = {}
        start = p0.copy() if airborne else np.array([p0[0], p0[1], 0.0])
        self.home_enu_m = np.array([p0[0], p0[1], 0.0])
        self.model: Model
        if dynamics == "ideal":
            self.model = IdealModel(start, yaw_rad)
        elif dynamics == "px4_sih":
            self.model = Px4SihModel(start, sih_params, yaw_rad, seed=(*seed, self.sysid))
        else:
            self.model = QuadrotorModel(start, quad_params, yaw_rad)
        self.estimate: EstimateError | InsEstimate | None = (
            None if estimate is None else make_estimate(estimate, seed, self.sysid)
        )
        self.cmdr = CommanderState(armed=airborne)
        self.autodisarm = AutoDisarm(flown=airborne)
        self.landed = not airborne
        self._ground_since_s: float | None = None if airborne else 0.0
        self.setpoint: Setpoint | None = None
        self._sp_times: deque[float] = deque(maxlen=2)
        self.t_s = 0.0
        self._nav_key: tuple[CommanderState, bool, bool, int] | None = None
        self._ref_key: Setpoint | tuple[float, ...] | None = None  # _reference's cache
        self._ref_val: Reference | None = None
        self.nav = nav_state(self.cmdr, self._facts(0.0))
        self._hold_enu_m = start.copy()
        self._land_xy_m = start[:2].copy()
        self._takeoff_alt_m = start[2]
        self._takeoff_amsl_m: float | None = None  # NAV_TAKEOFF param7 of the pending takeoff
        self._takeoff_t0_s = 0.0
        self._sp_ever = False  # a valid setpoint arrived since boot (OFFBOARD's base_mode)
        self._last_ref: Reference | None = None
        self._limits_cache: tuple[int, Limits] | None = None
        self._rtl_descending = False
        self._dist = np.zeros(3)
        self._yaw_target: float | None = None
        self._intervals_s: dict[int, float] = {k: 1.0 / v for k, v in DEFAULT_RATES_HZ.items()}
        self._next_due_s: dict[int, float] = {k: 0.0 for k in DEFAULT_RATES_HZ}
        self._next_any_s = 0.0  # the earliest next_due of an enabled stream (_reschedule)
        self._prev_att = (0.0, 0.0, yaw_rad)
        self._rates = (0.0, 0.0, 0.0)

    # -- facts and mode ----------------------------------------------------------------------

    def _count(self, key: str) -> None:
        self.stats[key] = self.stats.get(key, 0) + 1

    def stream_ok(self, now_s: float) -> bool:
        """The offboard signal is valid: the last setpoint is at most COM_OF_LOSS_T old (what
        PX4 checks: a 1.5 Hz stream keeps OFFBOARD, a single setpoint makes the signal)."""
        return not self.offboard_lost(now_s)

    def offboard_lost(self, now_s: float) -> bool:
        if not self._sp_times:
            return True
        return now_s - self._sp_times[-1] > self.params.get("COM_OF_LOSS_T")

    def _facts(self, now_s: float) -> Facts:
        return Facts(
            landed=self.landed,
            offboard_stream=self.stream_ok(now_s),
            offboard_lost=self.offboard_lost(now_s),
            obl_action=int(self.params.get("COM_OBL_RC_ACT")),
        )

    def _event(self, kind: Ev, now_s: float, mode: NavState | None = None) -> Result:
        self.cmdr, result, _ = transition(self.cmdr, Event(kind, mode), self._facts(now_s))
        self._update_nav(now_s)
        return result

    def _update_nav(self, now_s: float) -> None:
        lost = self.offboard_lost(now_s)
        key = (self.cmdr, self.landed, lost, int(self.params.get("COM_OBL_RC_ACT")))
        if key == self._nav_key:  # the same inputs left everything as it was last time
            return
        facts = Facts(
            landed=key[1], offboard_stream=not lost, offboard_lost=lost, obl_action=key[3]
        )
        nav_before = self.nav
        if failsafe_wants_disarm(self.cmdr, facts):
            self.cmdr, _, _ = transition(self.cmdr, Event(Ev.FORCE_DISARM), facts)
            self._count("failsafe_disarm")
        if failsafe_wants_terminate(self.cmdr, facts) and not self.cmdr.terminated:
            self.cmdr = CommanderState(
                armed=self.cmdr.armed,
                intended=NavState.TERMINATION,
                after_disarm=NavState.TERMINATION,
                terminated=True,
            )
            self._count("failsafe_terminate")
        nav = nav_state(self.cmdr, facts)
        if nav != self.nav:
            self._enter(nav)
            if self.cmdr.armed and nav != self.cmdr.intended:
                self._count("failsafe")
        self.nav = nav
        # a pure function of these inputs: with them unchanged, the next call does nothing too
        self._nav_key = key if (self.cmdr is key[0] and nav == nav_before) else None

    def _enter(self, nav: NavState) -> None:
        p = self.estimated_state()[0]  # PX4 captures its estimate
        if nav == NavState.AUTO_LOITER:
            self._hold_enu_m = p.copy()
        elif nav in (NavState.AUTO_LAND, NavState.DESCEND):
            self._land_xy_m = p[:2].copy()
        elif nav == NavState.AUTO_TAKEOFF:
            self._land_xy_m = p[:2].copy()
            alt = self._takeoff_amsl_m
            rel = alt - HOME_ALT_M if alt is not None else self.params.get("MIS_TAKEOFF_ALT")
            # a target below TAKEOFF_MIN_M (param7 under the home altitude, e.g. 0) still lifts
            # off and ends once airborne: PX4 was measured to end such a takeoff at ~0.45 m
            self._takeoff_alt_m = max(p[2], self.home_enu_m[2] + max(rel, TAKEOFF_MIN_M))
            self._takeoff_t0_s = self.t_s
        elif nav in MANUAL_MODES:
            self._land_xy_m = p[:2].copy()
        elif nav == NavState.AUTO_RTL:
            self._rtl_descending = False
            self._hold_enu_m = p.copy()
        if isinstance(self.model, QuadrotorModel) and nav != NavState.OFFBOARD:
            self.model.reset_integrator()

    # -- MAVLink in ----------------------------------------------------------------------------

    def handle(self, msg: Any, now_s: float) -> list[MAVLink_message]:
        """Replies to one received message; never raises (errors are counted in ``stats``)."""
        try:
            return self._handle(msg, float(now_s))
        except Exception:  # bad input must never stop the shim
            self._count("handler_error")
            return []

    def _handle(self, msg: Any, now_s: float) -> list[MAVLink_message]:
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            self._count("bad_data" if mtype == "BAD_DATA" else "unknown_msg")
            return []
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(msg, now_s)
            return []
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            return self._handle_command(msg, now_s)
        if mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            tgt = int(msg.target_system)
            if tgt not in (0, self.sysid):
                self._count("wrong_target")
                return []
            return list(self.params.handle(msg, self.stats))
        if mtype == "TIMESYNC":
            if int(msg.tc1) == 0:
                boot_ns = round((now_s - self.boot_s) * 1e9)
                return [mavlink2.MAVLink_timesync_message(boot_ns, int(msg.ts1))]
            return []
        if mtype in ("HEARTBEAT", "SYSTEM_TIME", "COMMAND_ACK"):
            return []
        self._count("unhandled_msg")
        return []

    def _ack(self, msg: Any, command: int, result: Result) -> MAVLink_message:
        return mavlink2.MAVLink_command_ack_message(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _handle_command(self, msg: Any, now_s: float) -> list[MAVLink_message]:
        tgt_sys, tgt_comp = int(msg.target_system), int(msg.target_component)
        if tgt_sys not in (0, self.sysid) or tgt_comp not in (0, self.compid):
            self._count("wrong_target")
            return []
        cmd = int(msg.command)
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if msg.get_type() == "COMMAND_LONG":
            p += [float(msg.param5), float(msg.param6), float(msg.param7)]
        else:
            p += [float(msg.x), float(msg.y), float(msg.z)]
        self._count(f"cmd_{cmd}")
        if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            return [self._ack(msg, cmd, self._cmd_arm(p, now_s))]
        if cmd == mavlink2.MAV_CMD_DO_SET_MODE:
            result = self._cmd_set_mode(p, now_s)
            if result == Result.DENIED:  # malformed (non-finite) request
                return [self._ack(msg, cmd, result)]
            # PX4 v1.16 ACKs every DO_SET_MODE twice, ACCEPTED first and then the commander's
            # verdict (in the air, OFFBOARD without a stream: ACCEPTED, TEMPORARILY_REJECTED)
            return [self._ack(msg, cmd, Result.ACCEPTED), self._ack(msg, cmd, result)]
        if cmd == mavlink2.MAV_CMD_NAV_TAKEOFF:
            # param7: the target altitude AMSL (NaN: MIS_TAKEOFF_ALT above home), as PX4
            self._takeoff_amsl_m = p[6] if _finite(p[6]) else None
            return [self._ack(msg, cmd, self._event(Ev.SET_MODE, now_s, NavState.AUTO_TAKEOFF))]
        if cmd == mavlink2.MAV_CMD_NAV_LAND:
            return [self._ack(msg, cmd, self._event(Ev.SET_MODE, now_s, NavState.AUTO_LAND))]
        if cmd == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return [self._ack(msg, cmd, self._event(Ev.SET_MODE, now_s, NavState.AUTO_RTL))]
        if cmd == mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            return self._cmd_reboot(msg, cmd, p, now_s)
        if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return [self._ack(msg, cmd, self._cmd_set_interval(p, now_s))]
        if cmd == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._cmd_get_interval(msg, p)
        if cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return self._cmd_request_message(msg, cmd, p[0], now_s)
        if cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._cmd_request_message(
                msg, cmd, float(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION), now_s
            )
        if cmd == mavlink2.MAV_CMD_GET_HOME_POSITION:
            return self._cmd_request_message(
                msg, cmd, float(mavlink2.MAVLINK_MSG_ID_HOME_POSITION), now_s
            )
        self._count("cmd_unsupported")
        return [self._ack(msg, cmd, Result.UNSUPPORTED)]

    def _cmd_arm(self, p: list[float], now_s: float) -> Result:
        if not _finite(p[0]):
            self._count("cmd_non_finite")
            return Result.DENIED
        action = round(p[0])
        if action not in (0, 1):
            return Result.UNSUPPORTED  # PX4: "Unsupported ARM_DISARM param"
        forced = _finite(p[1]) and round(p[1]) == FORCE_MAGIC
        if action == 1:
            return self._event(Ev.ARM, now_s)  # checks run even when forced (from MAVLink)
        return self._event(Ev.FORCE_DISARM if forced else Ev.DISARM, now_s)

    def _cmd_set_mode(self, p: list[float], now_s: float) -> Result:
        if not _finite(p[0], p[1], p[2]):
            self._count("cmd_non_finite")
            return Result.DENIED
        base, main, sub = int(p[0]) & 0xFF, int(p[1]) & 0xFF, int(p[2]) & 0xFF
        target = px4_modes.nav_state_from_set_mode(base, main, sub)
        if (
            target is None
            and base & px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            and main == px4_modes.MAIN_AUTO
        ):
            return Result.TEMPORARILY_REJECTED  # "Unsupported auto mode"
        return self._event(Ev.SET_MODE, now_s, target)

    def _cmd_reboot(
        self, msg: Any, cmd: int, p: list[float], now_s: float
    ) -> list[MAVLink_message]:
        """PREFLIGHT_REBOOT_SHUTDOWN as PX4 v1.16 SITL answers it (observed, docs/design.md):
        param1 0 does nothing (ACCEPTED); 1 (reboot) and 3 (to bootloader) are DENIED, armed
        and disarmed alike, and nothing restarts; anything else is UNSUPPORTED here. A reboot
        is the test hook ``reboot(now_s)`` (a brown-out or a watchdog reset)."""
        action = round(p[0]) if _finite(p[0]) else -1
        if action == 0:
            return [self._ack(msg, cmd, Result.ACCEPTED)]
        if action in (1, 3):
            return [self._ack(msg, cmd, Result.DENIED)]
        return [self._ack(msg, cmd, Result.UNSUPPORTED)]

    def reboot(self, now_s: float) -> None:
        """The autopilot restarts at sim time ``now_s`` (a commanded reboot, or — as a test
        hook — a brown-out or watchdog reset in flight): ``time_boot_ms`` counts from 0 again,
        disarmed (in the air: motors off, it falls), Hold selected, parameters back to their
        boot values, no setpoint, default stream rates."""
        self.reboots += 1
        self._count("reboot")
        self.boot_s = float(now_s)
        self.params = ParamStore(self._boot_params)
        self.cmdr = CommanderState(armed=False)
        self.autodisarm = AutoDisarm(flown=False)
        self.setpoint = None
        self._sp_times.clear()
        self._sp_ever = False
        self._limits_cache = None
        self._intervals_s = {k: 1.0 / v for k, v in DEFAULT_RATES_HZ.items()}
        self._next_due_s = {k: now_s for k in DEFAULT_RATES_HZ}
        self._reschedule()
        self._yaw_target = None
        self._update_nav(now_s)

    def _cmd_set_interval(self, p: list[float], now_s: float) -> Result:
        if not _finite(p[0], p[1]):
            self._count("cmd_non_finite")
            return Result.DENIED
        msg_id, interval_us = int(round(p[0])), p[1]
        if msg_id not in DEFAULT_RATES_HZ:
            return Result.FAILED  # PX4: no such stream
        if interval_us < 0:
            self._intervals_s[msg_id] = math.inf
        elif interval_us == 0:
            self._intervals_s[msg_id] = 1.0 / DEFAULT_RATES_HZ[msg_id]
        else:
            self._intervals_s[msg_id] = max(interval_us * 1e-6, 1e-3)
        self._next_due_s[msg_id] = now_s
        self._reschedule()
        return Result.ACCEPTED

    def _cmd_get_interval(self, msg: Any, p: list[float]) -> list[MAVLink_message]:
        cmd = mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL
        if not _finite(p[0]) or int(round(p[0])) not in DEFAULT_RATES_HZ:
            return [self._ack(msg, cmd, Result.FAILED)]
        mid = int(round(p[0]))
        iv = self._intervals_s[mid]
        us = -1 if math.isinf(iv) else round(iv * 1e6)
        return [
            mavlink2.MAVLink_message_interval_message(mid, us),
            self._ack(msg, cmd, Result.ACCEPTED),
        ]

    def _cmd_request_message(
        self, msg: Any, cmd: int, msg_id_f: float, now_s: float
    ) -> list[MAVLink_message]:
        if not _finite(msg_id_f):
            self._count("cmd_non_finite")
            return [self._ack(msg, cmd, Result.DENIED)]
        built = self.build(int(round(msg_id_f)), now_s)
        if built is None:
            return [self._ack(msg, cmd, Result.DENIED)]
        return [built, self._ack(msg, cmd, Result.ACCEPTED)]

    def _handle_setpoint(self, msg: Any, now_s: float) -> None:
        if int(msg.target_system) not in (0, self.sysid) or int(msg.target_component) not in (
            0,
            self.compid,
        ):
            self._count("sp_wrong_target")
            return
        sp = self._parse_setpoint(msg)
        if sp is None:
            return
        self.setpoint = sp
        self._sp_ever = True
        self._sp_times.append(now_s)
        self._count("sp_accepted")
        self._update_nav(now_s)

    def _reject(self, reason: str) -> None:
        self._count(f"sp_rejected_{reason}")

    def _parse_setpoint(self, msg: Any) -> Setpoint | None:
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            self._reject("frame")
            return None
        pos_used = [not mask & b for b in (_X, _Y, _Z)]
        vel_used = [not mask & b for b in (_VX, _VY, _VZ)]
        acc_used = [not mask & b for b in (_AX, _AY, _AZ)]
        yaw_used, yaw_rate_used = not mask & _YAW_IGN, not mask & _YAW_RATE_IGN
        if mask & _FORCE and any(acc_used):
            self._reject("force")  # PX4 checks FORCE only when acceleration is used
            return None
        if frame == FRAME_BODY_NED and any(pos_used):
            self._reject("body_position")  # "invalid, missing position, velocity or accel"
            return None
        if not any(pos_used + vel_used + acc_used):
            self._reject("empty")
            return None
        raw_p = [float(msg.x), float(msg.y), float(msg.z)]
        raw_v = [float(msg.vx), float(msg.vy), float(msg.vz)]
        raw_a = [float(msg.afx), float(msg.afy), float(msg.afz)]
        for used, vals, lim in (
            (pos_used, raw_p, LIMIT_POS_M),
            (vel_used, raw_v, LIMIT_VEL_M_S),
            (acc_used, raw_a, LIMIT_ACC_M_S2),
        ):
            for u, x in zip(used, vals, strict=True):
                if u and not math.isfinite(x):
                    self._reject("non_finite")
                    return None
                if u and abs(x) > lim:
                    self._reject("absurd")
                    return None
        yaw = float(msg.yaw) if yaw_used else None
        yaw_rate = float(msg.yaw_rate) if yaw_rate_used else None
        if yaw is not None and (not math.isfinite(yaw) or abs(yaw) > 4 * math.pi):
            self._reject("non_finite" if not math.isfinite(yaw) else "absurd")
            return None
        if yaw_rate is not None and (
            not math.isfinite(yaw_rate) or abs(yaw_rate) > LIMIT_YAW_RATE_RAD_S
        ):
            self._reject("non_finite" if not math.isfinite(yaw_rate) else "absurd")
            return None
        p_ned = np.array([x if u else math.nan for u, x in zip(pos_used, raw_p, strict=True)])
        v_ned = np.array([x if u else math.nan for u, x in zip(vel_used, raw_v, strict=True)])
        a_ned = np.array([x if u else math.nan for u, x in zip(acc_used, raw_a, strict=True)])
        if frame == FRAME_BODY_NED:
            # MAV_FRAME_BODY_NED: velocity/acceleration rotated by yaw only (as PX4)
            if vel_used[0] != vel_used[1] or acc_used[0] != acc_used[1]:
                self._reject("body_partial_xy")
                return None
            c, s = math.cos(self.model.yaw_rad), math.sin(self.model.yaw_rad)
            for vec in (v_ned, a_ned):
                if np.isfinite(vec[0]):
                    vec[0], vec[1] = c * vec[0] - s * vec[1], s * vec[0] + c * vec[1]
        tbm = int(msg.time_boot_ms)
        return Setpoint(
            ned_to_enu(p_ned), ned_to_enu(v_ned), ned_to_enu(a_ned), yaw, yaw_rate, tbm, mask, frame
        )

    # -- physics -------------------------------------------------------------------------------

    def _limits(self) -> Limits:
        if self._limits_cache is not None and self._limits_cache[0] == self.params.version:
            return self._limits_cache[1]
        lim = limits_from_params(self.params.get)
        self._limits_cache = (self.params.version, lim)
        return lim

    def _reference(self) -> Reference | None:
        """What the flight controller tracks in the current mode (on its estimate, see
        ``_on_estimate``); None = stay on the ground."""
        nav = self.nav
        motors_on = self.cmdr.armed and nav != NavState.TERMINATION
        if not motors_on:
            return None if self.landed else Reference(motors_off=True)
        if nav == NavState.OFFBOARD and self.setpoint is not None:
            sp = self.setpoint  # its position is in the local frame (origin: home)
            if self._ref_key is not sp:  # one Reference per setpoint (nothing mutates either)
                ref = Reference(sp.pos_enu_m + self.home_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2)
                self._ref_key, self._ref_val = sp, ref
            assert self._ref_val is not None
            return self._ref_val
        if self.landed and nav != NavState.AUTO_TAKEOFF:
            return None  # Hold/Land/RTL on the ground: idle
        if nav == NavState.AUTO_TAKEOFF:
            tgt = np.array([self._land_xy_m[0], self._land_xy_m[1], self._takeoff_alt_m])
            # motors spool up, then the climb rate ramps up
            ramp = (self.t_s - self._takeoff_t0_s - TAKEOFF_START_S) / TAKEOFF_RAMP_S
            v_max = min(TAKEOFF_CLIMB_M_S, self.params.get("MPC_TKO_SPEED"))
            v_up = v_max * min(max(ramp, 0.0), 1.0)
            if self.landed and v_up <= 0.0:
                return None
            return Reference(tgt, vel_up_max_m_s=v_up)
        if nav in (NavState.AUTO_LAND, NavState.DESCEND, *MANUAL_MODES) or (
            nav == NavState.AUTO_RTL and self._rtl_descending
        ):
            # a manual mode without RC (the offboard-loss failsafe's Position mode) descends
            xy = self._land_xy_m if nav != NavState.AUTO_RTL else self.home_enu_m[:2]
            v_dn = self.params.get("MPC_LAND_SPEED")
            p = self.estimated_state()[0]
            if nav == NavState.AUTO_LAND and p[2] - self.home_enu_m[2] < LAND_CRAWL_ALT_M:
                v_dn = min(v_dn, LAND_CRAWL_M_S)
            return Reference(
                np.array([xy[0], xy[1], math.nan]), np.array([math.nan, math.nan, -v_dn])
            )
        if nav == NavState.AUTO_RTL:
            p = self.estimated_state()[0]
            d = self.home_enu_m[:2] - p[:2]
            dist = float(np.hypot(*d))
            if dist <= RTL_ACCEPT_M:
                self._rtl_descending = True
                self._land_xy_m = self.home_enu_m[:2].copy()
                return self._reference()
            v_xy = d / dist * min(RTL_CRUISE_M_S, dist * self.params.get("MPC_XY_P"))
            return Reference(
                np.array([math.nan, math.nan, self._hold_enu_m[2]]),
                np.array([v_xy[0], v_xy[1], math.nan]),
            )
        # AUTO_LOITER and anything else: hold the captured position
        hold = tuple(self._hold_enu_m.tolist())
        key = self._ref_key
        if not (isinstance(key, tuple) and key == hold):  # (changes in place at takeoff's end)
            self._ref_key, self._ref_val = hold, Reference(self._hold_enu_m.copy())
        assert self._ref_val is not None
        return self._ref_val

    def _update_yaw(self, dt_s: float) -> None:
        sp = self.setpoint
        if self.nav != NavState.OFFBOARD or sp is None:
            return
        m = self.model
        rate_max = math.radians(self.params.get("MPC_YAWRAUTO_MAX"))
        if sp.yaw_rad is not None:
            err = (sp.yaw_rad - m.yaw_rad + math.pi) % (2 * math.pi) - math.pi
            if self.dynamics == "ideal":
                m.yaw_rad = sp.yaw_rad
            else:
                step = max(-rate_max * dt_s, min(rate_max * dt_s, err))
                m.yaw_rad += step
        elif sp.yaw_rate_rad_s is not None:
            m.yaw_rad += sp.yaw_rate_rad_s * dt_s
        m.yaw_rad = (m.yaw_rad + math.pi) % (2 * math.pi) - math.pi

    def step(self, now_s: float, dt_s: float) -> None:
        """Advance commander timers and physics by ``dt_s`` to ``now_s``. Never raises."""
        try:
            self._step(float(now_s), float(dt_s))
        except Exception:
            self._count("step_error")

    def _step(self, now_s: float, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0 and math.isfinite(now_s)):
            self._count("bad_dt")
            return
        self.t_s = now_s
        self._update_nav(now_s)
        m = self.model
        if self.estimate is not None:
            self.estimate.step(dt_s, m.missed_acc_enu_m_s2)
        ref = self._reference()
        self._last_ref = ref
        if ref is not None:
            ref = self._on_estimate(ref)
        if ref is None:
            m.vel_enu_m_s = np.zeros(3)
            m.acc_enu_m_s2 = np.zeros(3)
            m.roll_rad = m.pitch_rad = 0.0
            self._dist = np.zeros(3)
        else:
            dist = _ZERO3
            if (
                self.disturbance is not None
                and (not self.landed or m.pos_enu_m[2] > 0)  # in flight
                and not ref.motors_off
            ):
                d = np.asarray(self.disturbance.accel(now_s, m.pos_enu_m), dtype=float)
                ok = d.shape == (3,) and all(map(math.isfinite, d.tolist()))  # (not np: faster)
                dist = d if ok else np.zeros(3)
            self._dist = dist
            if self.nav == NavState.OFFBOARD:
                self._update_yaw(dt_s)
            m.step(ref, dist, dt_s, self._limits())
            if m.pos_enu_m[2] <= 0.0:  # ground contact
                m.pos_enu_m = np.array([m.pos_enu_m[0], m.pos_enu_m[1], 0.0])
                if m.vel_enu_m_s[2] <= 0.0:
                    m.vel_enu_m_s = np.zeros(3)
                    m.acc_enu_m_s2 = np.zeros(3)
                    self._dist = np.zeros(3)
        self._land_detector(now_s)
        if self.nav == NavState.AUTO_TAKEOFF and (
            self.estimated_state()[0][2] >= self._takeoff_alt_m - TAKEOFF_ACCEPT_M
            and not self.landed
        ):
            self._event(Ev.TAKEOFF_DONE, now_s)
            self._hold_enu_m[2] = self._takeoff_alt_m
        if self.autodisarm.update(
            now_s,
            self.cmdr.armed,
            self.landed,
            self.params.get("COM_DISARM_LAND"),
            self.params.get("COM_DISARM_PRFLT"),
        ):
            self._event(Ev.AUTO_DISARM, now_s)
            self._count("auto_disarm")
        att = (m.roll_rad, m.pitch_rad, m.yaw_rad)
        r0, p0, y0 = self._prev_att
        pi, tau = math.pi, 2 * math.pi
        self._rates = (
            ((att[0] - r0 + pi) % tau - pi) / dt_s,
            ((att[1] - p0 + pi) % tau - pi) / dt_s,
            ((att[2] - y0 + pi) % tau - pi) / dt_s,
        )
        self._prev_att = att

    def _land_detector(self, now_s: float) -> None:
        m = self.model
        on_ground = m.pos_enu_m[2] <= 0.01 and abs(m.vel_enu_m_s[2]) <= 0.1
        if not on_ground:
            self._ground_since_s = None
            self.landed = False
            return
        if self._ground_since_s is None:
            self._ground_since_s = now_s
        if now_s - self._ground_since_s >= LAND_DETECT_S:
            self.landed = True

    # -- state out -----------------------------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return px4_modes.custom_mode_of(self.nav)

    def gate_state(self) -> tuple[bool, int | None]:
        """What the lockstep gate needs, without building a snapshot: (armed and in OFFBOARD,
        time_boot_ms of the active setpoint)."""
        sp = self.setpoint
        return (
            self.nav == NavState.OFFBOARD and self.cmdr.armed,
            None if sp is None else sp.time_boot_ms,
        )

    def snapshot(self) -> VehicleState:
        m = self.model
        sp = self.setpoint
        in_off = self.nav == NavState.OFFBOARD and self.cmdr.armed
        cmd_acc, cmd_vel = _nan3(), _nan3()
        if in_off and sp is not None:
            if sp.is_accel_only:
                cmd_acc = sp.acc_enu_m_s2.copy()
            if np.isfinite(sp.vel_enu_m_s).any():
                cmd_vel = sp.vel_enu_m_s.copy()
        return VehicleState(
            t_s=self.t_s,
            pos_enu_m=m.pos_enu_m.copy(),
            vel_enu_m_s=m.vel_enu_m_s.copy(),
            acc_enu_m_s2=m.acc_enu_m_s2.copy(),
            cmd_accel_enu_m_s2=cmd_acc,
            cmd_vel_enu_m_s=cmd_vel,
            dist_enu_m_s2=self._dist.copy(),
            custom_mode=self.custom_mode,
            mode_name=px4_modes.mode_name(self.nav),
            armed=self.cmdr.armed,
            landed=self.landed,
            in_offboard=in_off,
            last_setpoint_time_boot_ms=None if sp is None else sp.time_boot_ms,
            roll_rad=m.roll_rad,
            pitch_rad=m.pitch_rad,
            yaw_rad=m.yaw_rad,
        )

    # -- telemetry -----------------------------------------------------------------------------

    def telemetry_due(self, now_s: float) -> list[MAVLink_message]:
        """Messages whose stream interval elapsed at ``now_s`` (at most one per stream)."""
        if now_s < self._next_any_s:  # the common case: called every 1 ms tick
            return []
        out: list[MAVLink_message] = []
        due = self._next_due_s
        first = math.inf  # the next due time of an enabled stream (what _reschedule computes)
        try:
            for mid, iv in self._intervals_s.items():
                if math.isinf(iv):
                    continue
                t = due[mid]
                if now_s >= t:
                    nxt = t + iv
                    t = due[mid] = nxt if nxt > now_s else now_s + iv
                    msg = self.build(mid, now_s)
                    if msg is not None:
                        out.append(msg)
                if t < first:
                    first = t
        except Exception:
            self._count("telemetry_error")
            self._reschedule()
            return out
        self._next_any_s = first
        return out

    def _reschedule(self) -> None:
        """``_next_any_s``: when ``telemetry_due`` next has anything to send."""
        due = self._next_due_s
        self._next_any_s = min(
            (due[mid] for mid, iv in self._intervals_s.items() if not math.isinf(iv)),
            default=math.inf,
        )

    def _base_mode(self) -> int:
        """PX4's base_mode: CUSTOM_MODE_ENABLED plus the flags of its control mode (measured:
        Hold 29, OFFBOARD 17 — only 1 before any setpoint arrived since boot, POSCTL 81),
        plus SAFETY_ARMED (128)."""
        b = px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        stab = px4_modes.MAV_MODE_FLAG_STABILIZE_ENABLED
        info = px4_modes.MODES[self.nav]
        if info.main == px4_modes.MAIN_AUTO:
            b |= (
                px4_modes.MAV_MODE_FLAG_AUTO_ENABLED | px4_modes.MAV_MODE_FLAG_GUIDED_ENABLED | stab
            )
        elif info.main == px4_modes.MAIN_OFFBOARD:
            b |= stab if self._sp_ever else 0
        elif info.main in (px4_modes.MAIN_POSCTL, px4_modes.MAIN_ALTCTL, px4_modes.MAIN_STABILIZED):
            b |= px4_modes.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | stab
        else:
            b |= px4_modes.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.cmdr.armed:
            b |= px4_modes.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def system_status(self, now_s: float) -> int:
        """HEARTBEAT.system_status as PX4 reports it: armed → ACTIVE, CRITICAL while a failsafe
        flies another mode than the selected one; disarmed → STANDBY when it could arm now,
        else UNINIT (e.g. OFFBOARD selected without a setpoint stream, or Land)."""
        if self.cmdr.armed:
            failsafe = self.nav != self.cmdr.intended
            return mavlink2.MAV_STATE_CRITICAL if failsafe else mavlink2.MAV_STATE_ACTIVE
        ok = arming_allowed(self.cmdr, self._facts(now_s))
        return mavlink2.MAV_STATE_STANDBY if ok else mavlink2.MAV_STATE_UNINIT

    def _quat(self) -> list[float]:
        r, p, y = self.model.roll_rad, self.model.pitch_rad, self.model.yaw_rad
        cr, sr = math.cos(r / 2), math.sin(r / 2)
        cp, sp = math.cos(p / 2), math.sin(p / 2)
        cy, sy = math.cos(y / 2), math.sin(y / 2)
        return [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]

    def build(self, msg_id: int, now_s: float) -> MAVLink_message | None:
        """One telemetry message by id, stamped at ``now_s``; None when the id is unknown."""
        m = self.model
        boot_s = now_s - self.boot_s
        tbm = round(boot_s * 1000) & 0xFFFFFFFF
        tus = round(boot_s * 1e6)
        rr, pr, yr = self._rates
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            return mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR,
                mavlink2.MAV_AUTOPILOT_PX4,
                self._base_mode(),
                self.custom_mode,
                self.system_status(now_s),
                3,
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE:
            return mavlink2.MAVLink_attitude_message(
                tbm, m.roll_rad, m.pitch_rad, m.yaw_rad, rr, pr, yr
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = self._quat()
            return mavlink2.MAVLink_attitude_quaternion_message(
                tbm, q[0], q[1], q[2], q[3], rr, pr, yr, [0.0, 0.0, 0.0, 0.0]
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU:
            # specific force in body FRD (yaw-rotated only; small-angle approximation)
            acc = m.acc_enu_m_s2.tolist()
            f_ned = (acc[1], acc[0], -acc[2] - G_M_S2)
            c, s = math.cos(m.yaw_rad), math.sin(m.yaw_rad)
            fx, fy = c * f_ned[0] + s * f_ned[1], -s * f_ned[0] + c * f_ned[1]
            return mavlink2.MAVLink_highres_imu_message(
                tus,
                fx,
                fy,
                f_ned[2],
                rr,
                pr,
                yr,
                0.2,
                0.0,
                0.4,
                1013.25,
                0.0,
                HOME_ALT_M + float(m.pos_enu_m[2]),
                25.0,
                0x1FFF,
                0,
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            _, p_ned, v_ned = self._estimate_ned()
            return mavlink2.MAVLink_local_position_ned_message(tbm, *p_ned, *v_ned)
        if msg_id == mavlink2.MAVLINK_MSG_ID_ODOMETRY:
            _, p_ned, v_ned = self._estimate_ned()
            nan21 = [math.nan] * 21
            # PX4: pose in LOCAL_FRD… reported as MAV_FRAME_LOCAL_NED, velocity in BODY_FRD
            c, s = math.cos(m.yaw_rad), math.sin(m.yaw_rad)
            vb = [c * v_ned[0] + s * v_ned[1], -s * v_ned[0] + c * v_ned[1], v_ned[2]]
            return mavlink2.MAVLink_odometry_message(
                tus,
                mavlink2.MAV_FRAME_LOCAL_NED,
                mavlink2.MAV_FRAME_BODY_FRD,
                *p_ned,
                self._quat(),
                *vb,
                rr,
                pr,
                yr,
                nan21,
                nan21,
                0,
                mavlink2.MAV_ESTIMATOR_TYPE_VIO,
                100,
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = 0x3FFFFF & ~(0x200000)
            return mavlink2.MAVLink_sys_status_message(
                sensors, sensors, sensors, 150, 16200, 1000, 95, 0, 0, 0, 0, 0, 0
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed_state = self._landed_state()
            return mavlink2.MAVLink_extended_sys_state_message(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, landed_state
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return self._target_echo(tbm)
        if msg_id == mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mavlink2.MAVLink_system_time_message(0, tbm)
        if msg_id == mavlink2.MAVLINK_MSG_ID_TIMESYNC:
            return mavlink2.MAVLink_timesync_message(0, round((now_s - self.boot_s) * 1e9))
        if msg_id == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            p_est, _, v_ned = self._estimate_ned()
            lat, lon = self._latlon(p_est)
            return mavlink2.MAVLink_global_position_int_message(
                tbm,
                lat,
                lon,
                round((HOME_ALT_M + p_est[2]) * 1000),
                round((p_est[2] - float(self.home_enu_m[2])) * 1000),
                *(round(x * 100) for x in v_ned),
                round(math.degrees(m.yaw_rad) % 360 * 100),
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:  # the local frame's origin
            lat, lon = self._latlon(self.home_enu_m)
            return mavlink2.MAVLink_gps_global_origin_message(
                lat, lon, round(HOME_ALT_M * 1000), tus
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon = self._latlon(self.home_enu_m)
            h = np.zeros(3)  # home is the local frame's origin
            return mavlink2.MAVLink_home_position_message(
                lat, lon, round(HOME_ALT_M * 1000), *h, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, tus
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            )
            version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0 official
            return mavlink2.MAVLink_autopilot_version_message(
                caps,
                version,
                version,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                1000 + self.sysid,
                [0] * 18,
            )
        return None

    def _estimate_ned(self) -> tuple[list[float], _Vec3, _Vec3]:
        """(position [ENU, scenario frame], position [NED, local frame: origin at home],
        velocity [NED]) as the autopilot estimates them (floats: telemetry's hot path)."""
        p_arr, v_arr = self.estimated_state()
        p, v, h = p_arr.tolist(), v_arr.tolist(), self.home_enu_m.tolist()
        return p, (p[1] - h[1], p[0] - h[0], -(p[2] - h[2])), (v[1], v[0], -v[2])

    def estimated_state(self) -> tuple[FloatArray, FloatArray]:
        """(position, velocity) as the autopilot estimates them [ENU, scenario frame]: the
        truth, plus the estimate error when there is one."""
        m = self.model
        if self.estimate is None:
            return m.pos_enu_m, m.vel_enu_m_s
        return m.pos_enu_m + self.estimate.pos_enu_m, m.vel_enu_m_s + self.estimate.vel_enu_m_s

    def _on_estimate(self, ref: Reference) -> Reference:
        """The reference the truth follows when the loops close on the estimate
        (``sitl_shim.estimate.reference_on_estimate``)."""
        est = self.estimate
        if est is None:
            return ref
        return reference_on_estimate(
            ref, est.pos_enu_m, est.vel_enu_m_s, vel_loop=self.dynamics != "ideal"
        )

    def _target_echo(self, tbm: int) -> MAVLink_message:
        """POSITION_TARGET_LOCAL_NED as PX4 sends it (~10 Hz, in every mode): an echo of what its
        position controller tracks, in frame 1 — type_mask 0 under position control, 7 for
        velocity only, 63 for acceleration only; unused fields NaN. Not an acknowledgement."""
        ref = self._last_ref
        if ref is None or ref.motors_off:
            pos = self.model.pos_enu_m if ref is None else self._hold_enu_m
            ref = Reference(np.array(pos, dtype=float), np.zeros(3), np.zeros(3))
        p_ned = enu_to_ned(ref.pos_m - self.home_enu_m)
        v_ned, a_ned = enu_to_ned(ref.vel_m_s), enu_to_ned(ref.acc_m_s2)
        if np.isfinite(p_ned).any():
            mask = 0
        elif np.isfinite(v_ned).any():
            mask, p_ned = 0b111, _nan3()
        else:
            mask, p_ned, v_ned = 0b111111, _nan3(), _nan3()
        yaw = self.setpoint.yaw_rad if self.setpoint is not None else None
        return mavlink2.MAVLink_position_target_local_ned_message(
            tbm,
            FRAME_LOCAL_NED,
            mask,
            *p_ned,
            *v_ned,
            *a_ned,
            self.model.yaw_rad if yaw is None else yaw,
            math.nan,
        )

    def _landed_state(self) -> int:
        if self.landed:
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self.nav == NavState.AUTO_TAKEOFF:
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        if self.nav in (NavState.AUTO_LAND, NavState.DESCEND, *MANUAL_MODES) or (
            self.nav == NavState.AUTO_RTL and self._rtl_descending
        ):
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    @staticmethod
    def _latlon(p_enu: Any) -> tuple[int, int]:
        lat = HOME_LAT_DEG + float(p_enu[1]) / _M_PER_DEG_LAT
        lon = HOME_LON_DEG + float(p_enu[0]) / _M_PER_DEG_LON
        return round(lat * 1e7), round(lon * 1e7)
