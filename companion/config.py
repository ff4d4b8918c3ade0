"""The companion's configuration: what one vehicle's process needs from the scenario, and its
command-line options, as plain objects for the pure cores (pure; no I/O).

The scenario schema (``formation.schema``) describes the file; this module turns the parts that
concern the companion into the companion's own value objects: the controller's ``Gains`` and
``Limits`` (which live with the controllers), an estimator factory, the session's timings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.controllers import AxisGains, Controller, Gains, Limits, make_controller
from companion.estimators import EstimatorFactory, estimator_factory
from companion.follower import BearingFollower, FollowerGroup
from companion.session import SessionConfig
from formation.errors import ConfigError
from formation.scenario import Scenario

SESSION_TIMINGS = (
    "heartbeat_timeout_s",
    "retry_s",
    "max_attempts",
    "stream_setpoints_min",
    "bearing_timeout_s",
    "hold_after_s",
    "fresh_for_s",
    "exit_timeout_s",
    "takeoff_timeout_s",
    "form_up_timeout_s",
)
CLOCKS = ("utc", "sim")


def gains_of(sc: Scenario, kind: str) -> Gains:
    """The scenario's gains of controller ``kind`` (sta | pd)."""
    g = sc.controller.sta if kind == "sta" else sc.controller.pd
    return Gains(
        xy=AxisGains(g.xy.k0, g.xy.k1, getattr(g.xy, "k2", 0.0)),
        z=AxisGains(g.z.k0, g.z.k1, getattr(g.z, "k2", 0.0)),
    )


def limits_of(sc: Scenario) -> Limits:
    lim = sc.controller.limits
    return Limits(lim.accel_max_m_s2, lim.tilt_max_deg, lim.vel_max_m_s)


def controller_for(sc: Scenario, kind: str | None = None) -> Controller:
    """A fresh controller of ``kind`` (default: the scenario's) with the scenario's gains."""
    k = kind or sc.controller.kind
    return make_controller(k, gains_of(sc, k), limits_of(sc))


def estimator_params(sc: Scenario) -> dict[str, float | None]:
    """The estimator's parameters with the scenario's defaults filled in: an ``input_kalman``
    without its own ``tau_s`` / ``drag_per_s`` takes the lag and drag of the scenario's
    dynamics (0 for ``ideal``)."""
    params: dict[str, float | None] = dict(sc.estimator.params)
    if sc.estimator.kind == "input_kalman":
        for k in ("tau_s", "drag_per_s"):
            if params.get(k) is None:
                params[k] = float(getattr(sc.dynamics, k, 0.0))
    return params


def estimator_for(sc: Scenario) -> EstimatorFactory:
    """A constructor of one neighbour's bearing-rate estimator, as the scenario configures."""
    return estimator_factory(sc.estimator.kind, estimator_params(sc))


def desired_distances_of(sc: Scenario, agent_id: int) -> dict[int, float]:
    """|p*_j − p*_i| [m] from the scenario's desired positions, per neighbour j (the prior
    distance of the estimators that use one)."""
    p_i = np.array(sc.agent(agent_id).desired, dtype=float)
    return {
        j: float(np.linalg.norm(np.array(sc.agent(j).desired, dtype=float) - p_i))
        for j in sc.neighbours(agent_id)
    }


def edge_weights_of(sc: Scenario, agent_id: int) -> dict[int, float]:
    """Each neighbour's weight in follower ``agent_id``'s sums: ``controller.leader_weight``
    for a leader, 1 otherwise."""
    lw = float(sc.controller.leader_weight)
    leaders = set(sc.leader_ids)
    return {j: (lw if j in leaders else 1.0) for j in sc.neighbours(agent_id)}


def follower_group_for(
    sc: Scenario, agent_ids: Sequence[int], controller: Controller, stale_after_s: float = 0.5
) -> FollowerGroup:
    """Followers ``agent_ids`` as one batch (``fleet lab``), each as ``follower_for`` builds it;
    ``controller`` has ``len(agent_ids)`` agents."""
    return FollowerGroup(
        agent_ids,
        [sc.desired_bearings_of(a) for a in agent_ids],
        controller,
        estimator_for(sc),
        stale_after_s=stale_after_s,
        distances_m=[desired_distances_of(sc, a) for a in agent_ids],
        weights=[edge_weights_of(sc, a) for a in agent_ids],
    )


def follower_for(
    sc: Scenario, agent_id: int, controller: Controller, stale_after_s: float = 0.5
) -> BearingFollower:
    """Follower ``agent_id``'s control core as the scenario configures it (the companion and
    the lab build it here, so both fly the same thing)."""
    return BearingFollower(
        agent_id,
        sc.desired_bearings_of(agent_id),
        controller,
        estimator_for(sc),
        stale_after_s=stale_after_s,
        distances_m=desired_distances_of(sc, agent_id),
        weights=edge_weights_of(sc, agent_id),
    )


@dataclass(frozen=True)
class CompanionConfig:
    """Per-process options (CLI) and timings; the scenario gives the rest."""

    agent_id: int
    drive: str = "event"
    controller: str | None = None  # default: the scenario's
    session: SessionConfig = field(default_factory=SessionConfig)
    keepalive_s: float = 0.25
    telemetry_hz: float = 5.0
    stale_after_s: float = 0.5
    record_every_s: float = 10.0
    heartbeat_period_s: float = 1.0
    timesync_period_s: float = 1.0
    # the fleet's clock, on which bearing frames and `start` are stamped: "utc" (the system
    # clock, NTP/PTP/GPS-synchronised across the fleet) or "sim" (a lockstep simulation's clock,
    # which is also every simulated autopilot's time_boot_ms)
    clock: str = "utc"
    autopilot_sysid: int | None = None  # MAVLink system id of our autopilot (default: agent id)
    form_up_speed_m_s: float = 1.0
    form_up_tolerance_m: float = 0.3
    form_up_settle_s: float = 1.0
    position_timeout_s: float = 0.5
    attitude_max_age_s: float = 0.1  # body frames: see companion.attitude
    # utc clock: a frame older than this when it arrives is refused ("old"); see
    # CompanionCore._frame (the sim clock cannot be late: lockstep waits for every answer)
    max_frame_age_s: float = 0.25
    # ask the autopilot for only the telemetry we read (companion.streams); False: leave its
    # stream rates alone (another reader on the same link)
    request_streams: bool = True

    @property
    def sysid(self) -> int:
        return self.agent_id if self.autopilot_sysid is None else self.autopilot_sysid

    def __post_init__(self) -> None:
        if self.drive not in ("event", "periodic"):
            raise ConfigError("--drive", f"must be 'event' or 'periodic', got {self.drive!r}")
        if self.clock not in CLOCKS:
            raise ConfigError("--clock", f"must be one of {CLOCKS}, got {self.clock!r}")
        if self.autopilot_sysid is not None and not 1 <= self.autopilot_sysid <= 255:
            raise ConfigError(
                "--autopilot-sysid", f"must be in 1..255, got {self.autopilot_sysid!r}"
            )
        if self.controller not in (None, "sta", "pd"):
            raise ConfigError("--controller", f"must be 'sta' or 'pd', got {self.controller!r}")
        for name in ("keepalive_s", "telemetry_hz", "stale_after_s", "record_every_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"companion.{name}", f"must be a number > 0, got {v!r}")


def companion_config(
    sc: Scenario,
    agent_id: int,
    *,
    drive: str = "event",
    controller: str | None = None,
    takeoff: bool = False,
    exit_action: str = "hold",
    clock: str = "utc",
    autopilot_sysid: int | None = None,
    join_armed: bool = True,
    request_streams: bool = True,
) -> CompanionConfig:
    """The config of agent ``agent_id``: CLI options plus the scenario's ``companion:`` timings
    (``--set companion.bearing_timeout_s=1.0``)."""
    if agent_id not in sc.ids:
        raise ConfigError(
            "--id", f"agent {agent_id} is not in scenario {sc.name!r} (agent ids {list(sc.ids)})"
        )
    t = sc.companion
    try:
        sess = SessionConfig(
            role=sc.agent(agent_id).role,
            takeoff=takeoff,
            exit_action=exit_action,
            join_armed=join_armed,
            **{k: getattr(t, k) for k in SESSION_TIMINGS},
        )
    except ValueError as exc:
        raise ConfigError("companion", str(exc)) from None
    if clock == "utc" and sc.sensors.latency_s >= t.max_frame_age_s:
        raise ConfigError(
            "companion.max_frame_age_s",
            f"{t.max_frame_age_s:g} s is not above sensors.latency_s {sc.sensors.latency_s:g} s: "
            "every bearing frame would arrive too old and be refused",
        )
    return CompanionConfig(
        agent_id,
        drive,
        controller,
        sess,
        keepalive_s=t.keepalive_s,
        telemetry_hz=t.telemetry_hz,
        stale_after_s=t.stale_after_s,
        record_every_s=t.record_every_s,
        clock=clock,
        autopilot_sysid=autopilot_sysid,
        form_up_speed_m_s=t.form_up_speed_m_s,
        form_up_tolerance_m=t.form_up_tolerance_m,
        form_up_settle_s=t.form_up_settle_s,
        position_timeout_s=t.position_timeout_s,
        attitude_max_age_s=t.attitude_max_age_s,
        max_frame_age_s=t.max_frame_age_s,
        request_streams=request_streams,
    )
