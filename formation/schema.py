"""The scenario schema: one strict, typed description of a formation experiment (pydantic v2).

Every section is a frozen model that refuses unknown keys (``extra="forbid"``); sections with a
``kind`` are tagged unions whose variants carry only their own parameters. Numbers must be
numbers (never booleans or strings) and finite. Units are in the key names or the field
comments; positions are metres in ENU (x east, y north, z up).

This module only describes *shapes and ranges*. The checks that need several fields at once
(unique ids, roles, the graph, rigidity and Lemma 1) and the translation of pydantic's errors
into messages a user can act on live in ``formation.scenario``, which is what callers use.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
)
from pydantic_core import PydanticCustomError

from formation import trajectories as tr


def _number(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise PydanticCustomError("number", "expected a number")
    if not math.isfinite(v):
        raise PydanticCustomError("finite", "expected a finite number")
    return v


def _integer(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int):
        raise PydanticCustomError("integer", "expected an integer")
    return v


def _flag(v: Any) -> Any:
    if not isinstance(v, bool):
        raise PydanticCustomError("boolean", "expected true or false")
    return v


def _keys_as_text_early(v: Any) -> Any:
    """YAML reads ``3:`` as an int key; agent-id keys are kept as text."""
    if isinstance(v, dict):
        return {
            str(k) if isinstance(k, int) and not isinstance(k, bool) else k: x for k, x in v.items()
        }
    return v


Num = Annotated[float, BeforeValidator(_number)]
Pos = Annotated[float, BeforeValidator(_number), Field(gt=0)]
NonNeg = Annotated[float, BeforeValidator(_number), Field(ge=0)]
Int = Annotated[int, BeforeValidator(_integer)]
PosInt = Annotated[int, BeforeValidator(_integer), Field(ge=1)]
NonNegInt = Annotated[int, BeforeValidator(_integer), Field(ge=0)]
Flag = Annotated[bool, BeforeValidator(_flag)]
Vec3 = tuple[Num, Num, Num]
AgentId = Annotated[int, BeforeValidator(_integer), Field(ge=1, le=250)]
Bit = Annotated[int, BeforeValidator(_integer), Field(ge=0, le=1)]

# every MQTT topic level and PX4 parameter name we accept
TOPIC_LEVEL = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
PX4_PARAM = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")


class Spec(BaseModel):
    """Base of every section: frozen, unknown keys refused, finite numbers only."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# -- rates, dynamics, sensors -------------------------------------------------------------


class Rates(Spec):
    physics_hz: Pos = 1000.0  # in-process simulator (fleet lab) physics step
    control_hz: Pos = 50.0  # setpoint rate of the periodic drive
    sensing_hz: Pos = 50.0  # bearing frames per second


class IdealDynamics(Spec):
    """The paper's model: followers are double integrators, leaders track velocity exactly."""

    kind: Literal["ideal"] = "ideal"

    def params(self) -> dict[str, float]:
        return {}


class QuadrotorDynamics(Spec):
    """A multirotor with thrust/attitude lag, drag, limits and PX4-like loops."""

    kind: Literal["quadrotor"] = "quadrotor"
    tau_s: Pos = 0.12  # [s] time constant of the acceleration response
    drag_per_s: NonNeg = 0.15  # [1/s] linear drag per axis
    hover_bias_m_s2: Num = 0.0  # [m/s²] hover-thrust estimate error (constant vertical accel)
    vel_int_limit_m_s2: Pos = 3.0  # [m/s²] anti-windup bound of the velocity integrator

    def params(self) -> dict[str, float]:
        return self.model_dump(exclude={"kind"})


class Px4SihDynamics(Spec):
    """PX4 v1.16 SIH's measured response to offboard setpoints (``sitl_shim.px4_sih``): SIH's
    drag, PX4's attitude/thrust lag, and the attitude and hover-thrust errors of its estimate
    that make zero-acceleration OFFBOARD drift. The defaults are fitted to the committed
    recording by ``tools/px4/fit_profile.py``; the errors are seeded per vehicle (``seed`` and
    the agent id)."""

    kind: Literal["px4_sih"] = "px4_sih"
    tau_xy_s: Pos = 0.17  # [s] lag of the horizontal acceleration (attitude) response
    # [s] dead time before it: PX4's tilt starts to move that long after the setpoint. Rough
    # commands tell a delay and a lag apart, a step hardly does (docs/px4-observations.md (p))
    delay_xy_s: Annotated[float, BeforeValidator(_number), Field(ge=0, le=0.5)] = 0.0
    tau_z_s: Pos = 0.075  # [s] lag of the vertical acceleration (thrust) response
    drag_per_s: NonNeg = 0.996  # [1/s] linear drag per axis (SIH_KDV / mass)
    tilt_error_sd_m_s2: NonNeg = 0.196  # [m/s²] g·tilt error of the attitude estimate: wander
    tilt_error_tau_s: Pos = 3.17  # [s] its 1/e correlation time
    tilt_bias_sd_m_s2: NonNeg = 0.256  # [m/s²] its per-boot bias, sd per horizontal axis
    yaw_error_sd_deg: NonNeg = 17.4  # [deg] per-boot heading error of the estimate, sd
    hover_bias_m_s2: Num = -0.056  # [m/s²] vertical acceleration error (hover thrust), mean
    hover_bias_sd_m_s2: NonNeg = 0.026  # [m/s²] its per-boot sd
    vel_int_limit_m_s2: Pos = 3.0  # [m/s²] anti-windup bound of the velocity integrator

    def params(self) -> dict[str, float]:
        return self.model_dump(exclude={"kind"})


Dynamics = Annotated[
    IdealDynamics | QuadrotorDynamics | Px4SihDynamics, Field(discriminator="kind")
]

NonNegVec3 = tuple[NonNeg, NonNeg, NonNeg]
PosVec3 = tuple[Pos, Pos, Pos]


class NoEstimateNoise(Spec):
    """Reported positions and velocities are the ground truth (the paper's setting)."""

    kind: Literal["none"] = "none"


class EkfEstimateNoise(Spec):
    """Reported position/velocity (LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT) carry an
    EKF-like error: per ENU axis a Gauss–Markov process (sd, 1/e time) seeded per vehicle;
    the autopilot's own position/velocity loops run on that estimate, as PX4's do. Bearing
    sensors keep using the truth. Defaults: PX4 v1.16 SIH's EKF2, measured in 60 s of hover
    (docs/px4-observations.md (k))."""

    kind: Literal["ekf"] = "ekf"
    pos_sd_m: NonNegVec3 = (0.26, 0.13, 0.38)  # [m; E, N, U]
    pos_tau_s: PosVec3 = (3.9, 2.9, 6.7)  # [s]
    pos_bias_sd_m: NonNegVec3 = (0.0, 0.0, 0.0)  # [m] an extra constant per boot
    vel_sd_m_s: NonNegVec3 = (0.36, 0.17, 0.18)  # [m/s; E, N, U]
    vel_tau_s: PosVec3 = (3.4, 2.9, 5.9)  # [s]

    def params(self) -> dict[str, Any]:
        return self.model_dump(exclude={"kind"})


class InsEstimateNoise(Spec):
    """Reported position/velocity carry the error of a GPS-aided inertial estimate, as PX4's
    EKF2 makes it (``sitl_shim.estimate.InsEstimate``), seeded per vehicle: per ENU axis the
    estimator dead-reckons what its inertial prediction gets wrong and fuses a simulated GPS
    fix every 1/gps_hz s with the steady-state gain of a filter that assumes ``filter_*``.
    What it gets wrong: with ``px4_sih`` dynamics the acceleration its attitude errors give the
    vehicle (so a drift they cause is not in the estimate until the GPS shows it, and the
    position loop, closed on the estimate, cannot hold it), the accelerometer's white noise and
    an accelerometer-bias error. Unlike ``ekf`` the error thus depends on the vehicle. Defaults:
    PX4 v1.16 SIH's sensors (docs/px4-observations.md (n)) and EKF2's own noise settings;
    ``configs/conditions/px4-sih-ekf-profile.yaml`` fits what is not known."""

    kind: Literal["ins"] = "ins"
    gps_hz: Pos = 8.0  # [Hz] fix rate (SIH's simulated GPS)
    gps_pos_sd_m: NonNegVec3 = (0.135, 0.2, 0.5)  # [m; E, N, U] its white position noise
    gps_vel_sd_m_s: NonNegVec3 = (0.077, 0.06, 0.158)  # [m/s] its white velocity noise
    imu_vrw_m_s: NonNegVec3 = (0.1075, 0.032, 0.0885)  # [m/s per √s] accelerometer noise
    #   (SIH: sd 1.7 / 0.5 / 1.4 m/s² per sample at 250 Hz, body y / x / z at heading north)
    acc_error_sd_m_s2: NonNegVec3 = (0.0, 0.0, 0.0)  # [m/s²] accelerometer-bias estimate error
    acc_error_tau_s: PosVec3 = (1.0, 1.0, 1.0)  # [s] its 1/e time
    filter_acc_noise_m_s2: PosVec3 = (1.0, 1.0, 1.0)  # [m/s²] assumed (EKF2_ACC_NOISE)
    filter_pos_noise_m: PosVec3 = (0.9, 0.9, 0.9)  # [m] assumed fix noise (SIH's eph 0.9 m)
    filter_vel_noise_m_s: PosVec3 = (0.4, 0.4, 0.4)  # [m/s] assumed (SIH's speed accuracy)
    output_tau_s: Pos = 0.25  # [s] the reported estimate follows the filter's (EKF2_TAU_POS)

    def params(self) -> dict[str, Any]:
        return self.model_dump(exclude={"kind"})


EstimateNoise = Annotated[
    NoEstimateNoise | EkfEstimateNoise | InsEstimateNoise, Field(discriminator="kind")
]


class AutopilotClocks(Spec):
    """Each autopilot's boot clock (``time_boot_ms``). By default every shim vehicle shares the
    shim's sim clock. Real autopilots booted at different times: ``boot_spread_s`` gives each
    vehicle a boot-clock offset drawn (seeded) from [0, boot_spread_s] s, ``boot_offsets_s``
    sets it per agent id (its time_boot_ms at the shim's t = 0, in seconds). Realtime only (the
    lockstep gate compares setpoint stamps with the sim clock); with offsets, companions must
    use ``--clock utc`` and the shim ``--clock utc``."""

    boot_spread_s: NonNeg = 0.0
    boot_offsets_s: Annotated[dict[str, NonNeg], BeforeValidator(_keys_as_text_early)] = Field(
        default_factory=dict
    )

    def offsets(self, ids: Sequence[int], seed: int) -> dict[int, float]:
        """Each agent's boot-clock offset [s] (0 for all by default)."""
        import random

        rng = random.Random(f"boot-clocks/{seed}")
        out = {i: rng.uniform(0.0, self.boot_spread_s) if self.boot_spread_s else 0.0 for i in ids}
        for k, v in self.boot_offsets_s.items():
            out[int(k)] = float(v)
        return out


class Sensors(Spec):
    """Bearing sensor model (the shim's cameras; the lab uses the same numbers)."""

    noise_deg: NonNeg = 0.0  # 1-σ angular noise per tangent axis [deg]
    latency_s: NonNeg = 0.0  # publication delay after the measurement [s]
    dropout: Annotated[float, BeforeValidator(_number), Field(ge=0, lt=1)] = 0.0  # per bearing
    max_range_m: Pos | None = None  # None: unlimited
    # the frame bearing payloads are in: "ENU" (world) or "body" (the measuring vehicle's
    # camera, fixed to its FRD body; the companion turns them into ENU with its autopilot's
    # attitude, docs/interfaces.md)
    frame: Literal["ENU", "body"] = "ENU"
    # the camera's (roll, pitch, yaw) [deg] in the body FRD frame, PX4's Z-Y-X Euler angles:
    # v_frd = R(mount) v_cam; zero: the camera's axes are FRD. An agent's own
    # `camera_mount_rpy_deg` overrides it
    camera_mount_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    # body frames only: every autopilot's attitude estimate wrong by this (roll, pitch, yaw)
    # bias [deg] plus white noise of 1-σ `attitude_noise_deg` per angle and frame
    attitude_bias_deg: Vec3 = (0.0, 0.0, 0.0)
    attitude_noise_deg: NonNeg = 0.0


# -- leader trajectories -------------------------------------------------------------------


class PaperTrajectory(Spec):
    """The paper's Section IV leader velocity; ``bumps`` adds leader 1's speed changes."""

    kind: Literal["paper"]
    bumps: Flag = False

    def build(self) -> tr.Trajectory:
        return tr.PaperTrajectory(bumps=self.bumps)


class ConstantTrajectory(Spec):
    kind: Literal["constant"]
    velocity: Vec3  # [m/s; ENU]

    def build(self) -> tr.Trajectory:
        return tr.ConstantTrajectory(self.velocity)


class SinusoidTrajectory(Spec):
    """``offset + amplitude · sin(2π freq_hz t + phase_rad)`` per axis [m/s; ENU]."""

    kind: Literal["sinusoid"]
    amplitude: Vec3
    freq_hz: Pos
    offset: Vec3 = (0.0, 0.0, 0.0)
    phase_rad: Num = 0.0

    def build(self) -> tr.Trajectory:
        return tr.SinusoidTrajectory(self.amplitude, self.freq_hz, self.offset, self.phase_rad)


class WaypointsTrajectory(Spec):
    """``points: [[t, dx, dy, dz], ...]``: offsets [m; ENU] from the initial position at
    increasing times t > 0 [s] (an implicit [0, 0, 0, 0] first)."""

    kind: Literal["waypoints"]
    points: Annotated[list[tuple[Num, Num, Num, Num]], Field(min_length=1)]

    @field_validator("points")
    @classmethod
    def _increasing(cls, pts: list[tuple[float, ...]]) -> list[tuple[float, ...]]:
        t_prev = 0.0
        for k, p in enumerate(pts):
            if p[0] <= t_prev:
                raise PydanticCustomError(
                    "increasing",
                    "point {k}: times must increase from 0, got t = {t} after {t_prev}",
                    {"k": k, "t": p[0], "t_prev": t_prev},
                )
            t_prev = p[0]
        return pts

    def build(self) -> tr.Trajectory:
        times = (0.0, *(p[0] for p in self.points))
        offs = ((0.0, 0.0, 0.0), *((p[1], p[2], p[3]) for p in self.points))
        return tr.WaypointTrajectory(times, offs)


Trajectory = Annotated[
    PaperTrajectory | ConstantTrajectory | SinusoidTrajectory | WaypointsTrajectory,
    Field(discriminator="kind"),
]


# -- agents and graph ----------------------------------------------------------------------


class Agent(Spec):
    id: AgentId
    role: Literal["leader", "follower"] = "follower"
    initial: Vec3  # [m; ENU] where it is at the formation's t = 0
    desired: Vec3  # [m; ENU] defines the desired bearings only (any scale/offset)
    trajectory: Trajectory | None = None  # leaders only; default {kind: paper}
    camera_mount_rpy_deg: Vec3 | None = None  # default: sensors.camera_mount_rpy_deg

    @property
    def is_leader(self) -> bool:
        return self.role == "leader"

    @property
    def initial_m(self) -> tuple[float, float, float]:
        return self.initial

    @property
    def desired_m(self) -> tuple[float, float, float]:
        return self.desired

    @property
    def instance(self) -> int:
        """PX4 SITL instance number (0-based) of this agent: id − 1 (MAVLink system id = id)."""
        return self.id - 1

    def reference(self) -> tr.Trajectory | None:
        """A leader's reference trajectory (its velocity at formation time); None for a
        follower."""
        if not self.is_leader:
            return None
        spec = self.trajectory or PaperTrajectory(kind="paper")
        return spec.build()


class Graph(Spec):
    """The undirected sensing graph: ``adjacency`` (n×n, rows in agent order) or ``edges``
    (``[[i, j], ...]`` agent ids) — exactly one of them."""

    adjacency: list[list[Bit]] | None = None
    edges: list[tuple[AgentId, AgentId]] | None = None


# -- controller and estimator --------------------------------------------------------------


class StaAxisGains(Spec):
    k0: Pos
    k1: Pos
    k2: Pos


class PdAxisGains(Spec):
    k0: Pos
    k1: Pos


class StaGains(Spec):
    xy: StaAxisGains  # horizontal axes
    z: StaAxisGains  # vertical axis


class PdGains(Spec):
    xy: PdAxisGains
    z: PdAxisGains


class Limits(Spec):
    accel_max_m_s2: Pos = 6.0  # acceleration setpoint norm clamp
    tilt_max_deg: Annotated[float, BeforeValidator(_number), Field(gt=0, lt=90)] = 35.0
    vel_max_m_s: Pos = 5.0  # leaders' velocity setpoint norm clamp


class Controller(Spec):
    kind: Literal["sta", "pd"] = "sta"
    sta: StaGains
    pd: PdGains
    limits: Limits = Limits()
    # weight of a follower's edges to leaders in e and ε (1: the paper's sums; docs/control.md)
    leader_weight: Pos = 1.0


class FdEstimator(Spec):
    """Finite differences of successive samples."""

    kind: Literal["fd"] = "fd"
    max_gap_s: Pos = 0.5  # a longer gap restarts the difference

    @property
    def params(self) -> dict[str, float]:
        return self.model_dump(exclude={"kind"})


class LevantEstimator(Spec):
    """Levant's robust exact differentiator, per axis."""

    kind: Literal["levant"] = "levant"
    lipschitz: Pos = 2.0
    lam0: Pos = 1.1
    lam1: Pos = 1.5
    max_step_s: Pos = 1e-3

    @property
    def params(self) -> dict[str, float]:
        return self.model_dump(exclude={"kind"})


class KalmanEstimator(Spec):
    """Constant-rate Kalman filter per neighbour."""

    kind: Literal["kalman"] = "kalman"
    q: Pos = 0.05  # process noise of the rate [1/s³]
    sigma: Pos = 0.0035  # measurement noise of a bearing component [1]

    @property
    def params(self) -> dict[str, float]:
        return self.model_dump(exclude={"kind"})


class InputKalmanEstimator(Spec):
    """Input-aware Kalman filter per neighbour: the follower's own commanded acceleration,
    through the autopilot's lag, is a known input (docs/control.md)."""

    kind: Literal["input_kalman"] = "input_kalman"
    q: Pos = 0.002  # white bearing acceleration the input does not explain [1/s³]
    q_bias: NonNeg = 0.01  # drift of the slowly varying bearing acceleration [1/s⁵]
    sigma: Pos = 0.0035  # measurement noise of a bearing component [1]
    tau_s: NonNeg | None = None  # autopilot lag [s]; default: dynamics.tau_s (ideal: 0)
    drag_per_s: NonNeg | None = None  # linear drag [1/s]; default: dynamics.drag_per_s (ideal: 0)
    distance_m: Pos | None = None  # prior distance to every neighbour; default: the desired ones
    input_delay_s: NonNeg = 0.0  # setpoints take effect this long after the frame's time [s]
    max_gap_s: Pos = 1.0  # a longer gap restarts the filter
    lead_s: NonNeg = 0.0  # report bearing and rate this far ahead (through the lag) [s]
    q_jerk: NonNeg = 0.0  # rate of change of that acceleration (4th state) [1/s⁷]; 0: none

    @property
    def params(self) -> dict[str, float | None]:
        return self.model_dump(exclude={"kind"})


Estimator = Annotated[
    FdEstimator | LevantEstimator | KalmanEstimator | InputKalmanEstimator,
    Field(discriminator="kind"),
]


# -- disturbances --------------------------------------------------------------------------


class ConstantDisturbance(Spec):
    kind: Literal["constant"]
    accel: Vec3  # [m/s²; ENU]


class StepDisturbance(Spec):
    kind: Literal["step"]
    t0_s: Num
    accel: Vec3


class SinusoidDisturbance(Spec):
    kind: Literal["sinusoid"]
    amplitude: Vec3
    freq_hz: Pos
    phase_rad: Num = 0.0
    offset: Vec3 = (0.0, 0.0, 0.0)


class GustDisturbance(Spec):
    """1 − cos gust of ``duration_s`` from ``t0_s`` peaking at ``peak``."""

    kind: Literal["gust"]
    t0_s: Num
    duration_s: Pos
    peak: Vec3


class RandomDisturbance(Spec):
    """Band-limited random acceleration, RMS ``sigma`` per axis; seeded."""

    kind: Literal["random"]
    sigma: Pos
    bandwidth_hz: Pos
    seed: Int | None = None  # default: from the scenario seed and the agent id


Disturbance = Annotated[
    ConstantDisturbance
    | StepDisturbance
    | SinusoidDisturbance
    | GustDisturbance
    | RandomDisturbance,
    Field(discriminator="kind"),
]


# -- companion timings ---------------------------------------------------------------------


class CompanionTimings(Spec):
    """The companion's session timings [s, local monotonic clock unless noted]."""

    heartbeat_timeout_s: Pos = 3.0
    retry_s: Pos = 1.0
    max_attempts: PosInt = 5
    stream_setpoints_min: NonNegInt = 10
    bearing_timeout_s: Pos = 1.0
    hold_after_s: NonNeg = 0.5
    fresh_for_s: NonNeg = 0.5
    exit_timeout_s: Pos = 5.0
    takeoff_timeout_s: Pos = 60.0
    keepalive_s: Pos = 0.25
    telemetry_hz: Pos = 5.0
    stale_after_s: Pos = 0.5  # sensor time
    record_every_s: Pos = 10.0
    # form-up: after the first OFFBOARD entry, fly to the initial position, then `ready`
    form_up_speed_m_s: Pos = 1.0  # approach speed (fleet time)
    form_up_tolerance_m: Pos = 0.3  # arrived: the position estimate this close ...
    form_up_settle_s: NonNeg = 1.0  # ... and slower than 0.3 m/s for this long
    form_up_timeout_s: Pos = 60.0  # not arrived by then: Hold
    position_timeout_s: Pos = 0.5  # an older position estimate is not used (velocity hold)
    # body-frame bearings: the autopilot's attitude is interpolated between samples at most
    # 2x this far apart, or held from one at most this old (fleet time); else the frame is
    # refused (stale_attitude)
    attitude_max_age_s: Pos = 0.1
    # a bearing frame older than this on the fleet's utc clock when it reaches the companion
    # (a backlog in the camera pipeline or the broker) is refused (reason "old"): the vehicle
    # holds position once every neighbour's last fresh sample is stale_after_s old
    max_frame_age_s: Pos = 0.25


class Origin(Spec):
    """The geodetic point of the scenario frame's origin (ENU: x east, y north, z up from it).
    With it, each companion places its autopilot's local frame by the autopilot's EKF origin
    (GPS_GLOBAL_ORIGIN); without it, a vehicle's local origin is taken to be the ground point
    below its initial position (where it was placed and booted)."""

    lat_deg: Annotated[float, BeforeValidator(_number), Field(ge=-90, le=90)]
    lon_deg: Annotated[float, BeforeValidator(_number), Field(ge=-180, le=180)]
    alt_m: Num  # [m] above mean sea level (the ground, z = 0)


class Mocap(Spec):
    """Motion-capture positioning for real PX4 vehicles (``fleet run --autopilot px4-sih``):
    each vehicle's SIH truth, with this white noise per axis, sent to its EKF2 as external
    vision (``sitl_shim.mocap``). Needs the scenario's ``origin`` at ``alt_m`` 0 (the room's
    floor) and EKF2 set to use vision (``configs/conditions/px4-sih-mocap.yaml``). The shim's
    own vehicles ignore it: their estimate is ``estimate_noise``."""

    noise_m: NonNeg = 0.005  # [m] position noise, sd per axis
    noise_m_s: NonNeg = 0.02  # [m/s] velocity noise, sd per axis


# -- safety --------------------------------------------------------------------------------


class Safety(Spec):
    """What makes a run a failure whatever its formation error: agents closer than
    ``min_separation_m`` [m] at any instant (every summary flags it as FAILED)."""

    min_separation_m: NonNeg = 0.5


# -- the whole file ------------------------------------------------------------------------


def _keys_as_text(v: Any) -> Any:
    """YAML reads ``3:`` as an int key; disturbance keys are agent ids or names."""
    if isinstance(v, dict):
        return {
            str(k) if isinstance(k, int) and not isinstance(k, bool) else k: x for k, x in v.items()
        }
    return v


class ScenarioSpec(Spec):
    """A scenario file as written (after ``--set`` overrides), shape-checked."""

    version: Literal[1] = 1
    name: str | None = None  # default: the file's stem
    fleet: str | None = None  # MQTT topic level; default: the name
    seed: Int = 0
    duration_s: Pos = 100.0
    metric_window_s: tuple[NonNeg, Pos] | None = None  # default [15, duration_s]
    rates: Rates = Rates()
    spawn: Literal["airborne", "ground"] = "airborne"
    dynamics: Dynamics = IdealDynamics()
    estimate_noise: EstimateNoise = NoEstimateNoise()
    autopilot_clocks: AutopilotClocks = AutopilotClocks()
    agents: Annotated[list[Agent], Field(min_length=3)]
    graph: Graph
    controller: Controller
    estimator: Estimator = FdEstimator()
    sensors: Sensors = Sensors()
    disturbances: Annotated[dict[str, list[Disturbance]], BeforeValidator(_keys_as_text)] = Field(
        default_factory=dict
    )
    companion: CompanionTimings = CompanionTimings()
    origin: Origin | None = None
    safety: Safety = Safety()
    px4_params: dict[str, Num] = Field(default_factory=dict)  # set on every shim vehicle at boot
    mocap: Mocap | None = None  # real PX4 vehicles positioned by motion capture, not GPS

    @field_validator("mocap")
    @classmethod
    def _mocap_floor(cls, v: Mocap | None, info: ValidationInfo) -> Mocap | None:
        origin = info.data.get("origin")
        if v is not None and (origin is None or origin.alt_m != 0):
            got = "no origin" if origin is None else f"origin.alt_m {origin.alt_m:g}"
            raise PydanticCustomError(
                "mocap_origin",
                "needs the scenario's origin with alt_m 0 (PX4's EKF2 turns any other origin "
                "altitude into a height bias), got {got}",
                {"got": got},
            )
        return v

    @field_validator("fleet", "name")
    @classmethod
    def _topic_level(cls, v: str | None) -> str | None:
        if v is not None and not TOPIC_LEVEL.match(v):
            raise PydanticCustomError(
                "topic", "must be 1-64 letters, digits, '_', '.' or '-' (an MQTT topic level)"
            )
        return v

    @field_validator("px4_params")
    @classmethod
    def _param_names(cls, v: dict[str, float]) -> dict[str, float]:
        for k in v:
            if not PX4_PARAM.match(k):
                raise PydanticCustomError(
                    "param_name",
                    "'{name}' is not a PX4 parameter name (1-16 of A-Z, 0-9, _)",
                    {"name": k},
                )
        return v


#: the tagged sections: field name -> {kind: variant model}
KINDS: dict[str, dict[str, type[Spec]]] = {
    "dynamics": {
        "ideal": IdealDynamics,
        "quadrotor": QuadrotorDynamics,
        "px4_sih": Px4SihDynamics,
    },
    "estimate_noise": {
        "none": NoEstimateNoise,
        "ekf": EkfEstimateNoise,
        "ins": InsEstimateNoise,
    },
    "estimator": {
        "fd": FdEstimator,
        "levant": LevantEstimator,
        "kalman": KalmanEstimator,
        "input_kalman": InputKalmanEstimator,
    },
    "trajectory": {
        "paper": PaperTrajectory,
        "constant": ConstantTrajectory,
        "sinusoid": SinusoidTrajectory,
        "waypoints": WaypointsTrajectory,
    },
    "disturbance": {
        "constant": ConstantDisturbance,
        "step": StepDisturbance,
        "sinusoid": SinusoidDisturbance,
        "gust": GustDisturbance,
        "random": RandomDisturbance,
    },
}
