"""The shim process's asyncio wiring: N emulated PX4 vehicles, their UDP MAVLink endpoints, the
bearing sensors on MQTT, the clock (realtime or lockstep) and the ground-truth record.

Everything that decides lives in pure cores (``vehicle.Vehicle``, ``sensors.BearingSensors``,
``clock.SimClock``, ``record.GroundTruth``); this module only moves bytes and time between
them. One event loop, one thread: physics steps run in batches between socket callbacks, so a
message is always handled at a well-defined sim time.

Per sim tick (1 ms): bearing frames are measured at ``rates.sensing_hz`` (and the record gets
a row), frames whose latency has elapsed are published, ``shim/status`` at ~2 Hz, then every
vehicle steps its physics and emits its due telemetry. In lockstep the loop holds after
publishing a frame until every armed OFFBOARD vehicle has answered it (``clock.SimClock``).

A partition (``ShimOptions.vehicles``, ``sitl-shim --vehicles``) runs only its own agents; at
each frame it publishes its boundary vehicles' truth and measures with the other partitions'
truth, read by a client of its own (``sitl_shim.partition``, ``sitl_shim.truth_feed``).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import aiomqtt
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from formation.errors import ConfigError
from formation.mqtt import (
    BrokerSpec,
    is_refusal,
    no_delay,
    publish_batch,
    raise_if_cancelling,
    refusal_text,
)
from formation.rotations import dcm_from_euler
from formation.scenario import Agent, Scenario
from sitl_shim.clock import SimClock, missing_answers
from sitl_shim.disturbances import disturbances_for
from sitl_shim.partition import Partition, RemoteTruth, TruthMessage, boundary, encode_truth
from sitl_shim.record import GroundTruth, write_npz_atomic
from sitl_shim.sensors import BearingSensors, encode_frame
from sitl_shim.signing import SignatureCheck
from sitl_shim.truth_feed import TruthFeed
from sitl_shim.udp import MavlinkCodec, MavlinkUdpEndpoint

log = logging.getLogger("sitl_shim")

PHYSICS_DT_S = 0.001
REMOTE_TO_LOCAL_OFFSET = 40  # PX4 SITL: sends from 14580+i to 14540+i


def local_offset(max_instance: int) -> int:
    """How far above ``base_port`` the vehicles' own (local) ports start: PX4 SITL's 40 for up
    to 40 vehicles (instances 0..39), else just above the remote block (instance 40's remote
    port would be instance 0's local one), so ``base+i`` and ``base+offset+i`` never meet."""
    return max(REMOTE_TO_LOCAL_OFFSET, max_instance + 1)


class VehicleLike(Protocol):
    """What the server uses of ``sitl_shim.vehicle.Vehicle`` (the per-vehicle pure core)."""

    sysid: int

    def handle(self, msg: Any, now_s: float) -> list[Any]: ...
    def step(self, now_s: float, dt_s: float) -> None: ...
    def telemetry_due(self, now_s: float) -> list[Any]: ...
    def snapshot(self) -> Any: ...
    def build(self, msg_id: int, now_s: float) -> Any: ...
    def gate_state(self) -> tuple[bool, int | None]: ...


VehicleFactory = Callable[[Scenario, Agent], VehicleLike]


def default_vehicle_factory(
    world: Scenario, agent: Agent, flight_epoch_s: float = 0.0
) -> VehicleLike:
    """Build ``sitl_shim.vehicle.Vehicle`` for one agent of the world; its disturbances run on
    flight time, 0 at sim time ``flight_epoch_s``."""
    from sitl_shim.estimate import estimate_params_of
    from sitl_shim.px4_sih import Px4SihParams
    from sitl_shim.quadrotor import QuadrotorParams
    from sitl_shim.vehicle import Vehicle

    kwargs: dict[str, Any] = {
        "airborne": world.airborne,
        "dynamics": world.dynamics.kind,
        "disturbance": disturbances_for(world, agent.id, flight_epoch_s),
        "seed": (world.seed,),
        "boot_offset_s": world.autopilot_clocks.offsets(world.ids, world.seed)[agent.id],
    }
    if world.dynamics.kind == "quadrotor":
        kwargs["quad_params"] = QuadrotorParams(**world.dynamics.params())
    elif world.dynamics.kind == "px4_sih":
        kwargs["sih_params"] = Px4SihParams(**world.dynamics.params())
    est = estimate_params_of(world.estimate_noise)
    if est is not None:
        kwargs["estimate"] = est
    if world.px4_params:
        kwargs["params"] = dict(world.px4_params)
    v: VehicleLike = Vehicle(agent.instance, np.array(agent.initial_m, dtype=float), **kwargs)
    return v


@dataclass(frozen=True)
class ShimOptions:
    """How to run a world. Ports: vehicle instance i binds ``base_port+40+i`` and streams to
    ``base_port+i`` on ``host`` (beyond 40 vehicles the local block moves up: ``local_offset``)."""

    broker_host: str = "127.0.0.1"
    broker_port: int = 1883
    broker: BrokerSpec | None = None  # TLS and credentials; None: mqtt://broker_host:broker_port
    signing_keys: Mapping[int, bytes] | None = None  # vehicle id → MAVLink 2 key: only
    # correctly signed messages are accepted (sitl_shim.signing); None: no signing
    mqtt: bool = True
    lockstep: bool = False
    speed: float = 1.0
    lockstep_timeout_s: float = 0.5
    record_path: Path | None = None
    record_every_s: float = 10.0  # wall clock
    base_port: int = 14540
    host: str = "127.0.0.1"  # bind address of the vehicles' ports (and their first peer)
    follow_peer: bool = False  # stream to the last valid sender, as PX4's UDP link does
    duration_s: float | None = None  # sim time; None: until stopped
    # the sim time of the formation's start: the scenario's disturbance times are flight times
    # (``fleet run`` in lockstep passes its fixed t0; 0: the sim clock itself)
    flight_epoch_s: float = 0.0
    clock: str = "sim"  # the fleet clock of bearing frames and shim/status: "sim" or "utc"
    # (the system's UTC clock at each frame; realtime only)
    status_hz: float = 2.0  # sim time
    physics_hz: float = 250.0  # vehicle dynamics step (sim time; ticks stay 1 ms). The ideal
    # model is exact for any step (setpoints are held between frames, and a step always ends on a
    # sensor frame); the quadrotor's 0.12 s lag is well resolved at 4 ms.
    # lockstep: while the gate holds a frame, step each vehicle to the next fleet-wide event (the
    # next frame, status or publication) as soon as its own answer is in, so that its physics
    # and telemetry overlap the other companions' work; the same calls, so the same flight
    pipeline: bool = True
    max_batch_ticks: int = 50  # physics ticks between two looks at the sockets ...
    max_batch_wall_s: float = 0.002  # ... or this much wall time (asyncio reads one datagram
    # per socket per loop iteration, so the loop must come round often)
    vehicles: tuple[int, ...] | None = None  # a partition (sitl-shim --vehicles): simulate
    # only these agents; their neighbours' truth comes from the other partitions over MQTT
    # (sitl_shim.partition); None: every agent of the world
    truth_max_age_s: float = 0.1  # a remote neighbour's truth older than this gives no bearing


@dataclass
class ShimSummary:
    sim_t_s: float = 0.0
    wall_s: float = 0.0
    frames: int = 0
    lockstep_gates: int = 0
    lockstep_timeouts: int = 0
    mqtt: dict[str, int] = field(default_factory=dict)
    udp: dict[int, dict[str, int]] = field(default_factory=dict)


class MqttPublisher:
    """Fire-and-forget QoS-0 publisher that survives broker loss.

    ``publish`` never blocks: while disconnected (or if the queue is full) messages are dropped
    and counted in ``stats["dropped"]``; ``run`` reconnects with a bounded backoff.
    """

    def __init__(
        self,
        host: str,
        port: int,
        identifier: str,
        max_queue: int = 10000,
        spec: BrokerSpec | None = None,
    ) -> None:
        self.spec = spec or BrokerSpec(host, port)
        self.host = self.spec.host
        self.port = self.spec.port
        self.identifier = identifier
        self.connected = False
        self._q: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue(max_queue)
        self.stats = {"published": 0, "dropped": 0, "connects": 0, "errors": 0}
        self._task: asyncio.Task[None] | None = None

    def publish(self, topic: str, payload: bytes) -> bool:
        if not self.connected:
            self.stats["dropped"] += 1
            return False
        try:
            self._q.put_nowait((topic, payload))
        except asyncio.QueueFull:
            self.stats["dropped"] += 1
            return False
        return True

    def pending(self) -> int:
        return self._q.qsize()

    async def close(self, drain_s: float = 0.5, timeout_s: float = 3.0) -> bool:
        """Give queued messages ``drain_s`` to leave, then cancel the task ``start`` made,
        waiting at most ``timeout_s`` for it to end: False (logged) if it did not."""
        task = self._task
        if task is None:
            return True
        deadline = time.monotonic() + drain_s
        while self.connected and self.pending() and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=timeout_s)
        if not done:
            log.warning("MQTT publisher did not stop within %.0f s of its cancellation", timeout_s)
            return False
        with contextlib.suppress(asyncio.CancelledError, Exception):
            task.result()
        return True

    def start(self) -> asyncio.Task[None]:
        """``run`` as a task of the running loop, which ``close`` stops."""
        self._task = asyncio.create_task(self.run(), name=f"mqtt-{self.identifier}")
        return self._task

    def _drop_queued(self) -> None:
        while not self._q.empty():
            self._q.get_nowait()
            self.stats["dropped"] += 1

    async def run(self) -> None:
        """Connect, publish, reconnect; runs until cancelled."""
        backoff_s = 0.1
        while True:
            raise_if_cancelling()  # a cancellation an aiomqtt wait swallowed (formation.mqtt)
            try:
                async with aiomqtt.Client(
                    **self.spec.client_kwargs(),
                    identifier=self.identifier,
                    keepalive=5,
                    timeout=2.0,
                ) as client:
                    no_delay(client)  # each frame leaves at once (formation.mqtt.no_delay)
                    # a batch holds one frame per vehicle: not a "concerning" backlog
                    client.pending_calls_threshold = 1000
                    self.connected = True
                    self.stats["connects"] += 1
                    backoff_s = 0.1
                    log.info("MQTT connected to %s", self.spec.describe())
                    while True:
                        batch = [await self._q.get()]
                        while not self._q.empty():
                            batch.append(self._q.get_nowait())
                        # one await per batch, not per message (aiomqtt waits for paho's
                        # write callback, which costs event-loop turns the physics needs),
                        # and the batch in as few TCP segments as fit (formation.mqtt)
                        try:
                            await publish_batch(client, batch)
                        except aiomqtt.MqttError:
                            self.stats["dropped"] += len(batch)
                            raise
                        self.stats["published"] += len(batch)
            except aiomqtt.MqttError as exc:
                if is_refusal(exc):
                    if self.stats["errors"] % 10 == 0:
                        log.error("MQTT: %s", refusal_text(exc, self.spec))
                    backoff_s = 2.0
                elif self.connected or self.stats["errors"] == 0:
                    log.warning("MQTT broker %s lost or unreachable: %s", self.spec.url, exc)
                self.stats["errors"] += 1
            finally:
                self.connected = False
                self._drop_queued()
            await asyncio.sleep(backoff_s)
            backoff_s = min(2.0, backoff_s * 2)


@dataclass(frozen=True)
class _Pipe:
    """A pipelined hold: the held tick, the event every vehicle steps to on its own, per tick
    (``now_s``, the step's ``dt_s`` or None), and the step counter at ``to_tick``."""

    from_tick: int
    to_tick: int
    steps: tuple[tuple[float, float | None], ...]
    unstepped_after: int


class Shim:
    """A running world. ``await Shim(world, options).run(stop)``; ``ready`` is set once every
    socket is bound. Read-only views (``t_s``, ``vehicles``, ``clock``) are for tests."""

    def __init__(
        self,
        world: Scenario,
        options: ShimOptions | None = None,
        vehicle_factory: VehicleFactory | None = None,
    ) -> None:
        self.world = world
        self.options = options or ShimOptions()
        o = self.options
        if o.clock not in ("sim", "utc"):
            raise ConfigError("--clock", f"expected 'sim' or 'utc', got {o.clock!r}")
        if o.clock == "utc" and o.lockstep:
            raise ConfigError(
                "--clock",
                "utc stamps frames with the wall clock: it needs --realtime, not --lockstep",
            )
        if o.clock == "utc" and o.speed != 1.0:
            raise ConfigError("--clock", f"utc needs --speed 1 (real time), got {o.speed:g}")
        self.partition = None if o.vehicles is None else Partition(tuple(sorted(o.vehicles)))
        if self.partition is not None:
            _check_partition(self.partition, world, o)
        self.boot_offsets_s = world.autopilot_clocks.offsets(world.ids, world.seed)
        if o.lockstep and any(self.boot_offsets_s.values()):
            raise ConfigError(
                "autopilot_clocks",
                "per-vehicle boot clocks need --realtime: the lockstep gate compares setpoint "
                "stamps with the shared sim clock",
            )
        self.clock = SimClock(
            lockstep=o.lockstep,
            speed=o.speed,
            timeout_s=o.lockstep_timeout_s,
            wall0_s=time.monotonic(),
        )
        factory = vehicle_factory or functools.partial(
            default_vehicle_factory, flight_epoch_s=o.flight_epoch_s
        )
        p = self.partition
        self.agents = [a for a in world.agents if p is None or p.owns(a.id)]
        self.ids = tuple(a.id for a in self.agents)
        self.vehicles: dict[int, VehicleLike] = {a.id: factory(world, a) for a in self.agents}
        graph = {i: world.neighbours(i) for i in world.ids}
        # a partition: the others' truth, and which of ours they need (sitl_shim.partition)
        self.remote = None if p is None else RemoteTruth(p.ids, graph, o.truth_max_age_s)
        self.boundary = () if p is None else boundary(p.ids, graph)
        self._truth_seq = 0
        self.sensors = BearingSensors(
            world.sensors,
            {i: world.neighbours(i) for i in self.ids},
            seed=world.seed,
            mounts_rpy_deg={i: world.camera_mount_of(i) for i in self.ids},
        )
        self.record = GroundTruth(self.ids, self._meta())
        self.endpoints: dict[int, MavlinkUdpEndpoint] = {}
        # one client id per partition: MQTT hands a reused id's session to the newcomer
        ident = f"sitl-shim-{world.fleet}" + ("" if p is None else f"-{p.label}")
        self.mqtt = MqttPublisher(o.broker_host, o.broker_port, ident, spec=o.broker)
        self.truth_feed: TruthFeed | None = None  # a partition's reader (started by run)
        self.ready = asyncio.Event()
        self._wake = asyncio.Event()  # set when the lockstep gate may open
        self._gate_waiting: set[int] = set()  # the gated vehicles it waits for, at the last look
        self._frame_index = 0
        self._next_frame_tick = 0
        self._ticks_per_step = max(1, round(1000.0 / self.options.physics_hz))
        self._unstepped_ticks = 0
        self._next_status_tick = 0
        self._events_done_tick = -1
        self._status_period_ticks = max(1, round(1000.0 / o.status_hz))
        self._last_modes: dict[int, tuple[str, bool]] = {}
        self._write_task: asyncio.Task[None] | None = None
        self._last_overrun_log = -1e9
        self._last_hb_wall: dict[int, float] = {}
        # pipelined lockstep (``ShimOptions.pipeline``): the ticks every vehicle steps through on
        # its own while the gate holds, and who is through already
        self._pipe: _Pipe | None = None
        self._ahead: set[int] = set()

    # -- views ------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.clock.t_s

    def _meta(self) -> dict[str, Any]:
        w, o = self.world, self.options
        return {
            "scenario": w.name,
            "fleet": w.fleet,
            "dynamics": w.dynamics.kind,
            "spawn": w.spawn,
            "seed": w.seed,
            "lockstep": o.lockstep,
            "flight_epoch_s": o.flight_epoch_s,  # the disturbances' flight time 0 [sim s]
            "speed": o.speed,
            "clock": o.clock,
            "estimate_noise": w.estimate_noise.kind,
            "boot_offsets_s": {str(i): t for i, t in self.boot_offsets_s.items()},
            "lockstep_timeouts": 0,
            "sensing_hz": w.rates.sensing_hz,
            "roles": {str(a.id): a.role for a in w.agents},
            "sensors": w.sensors.model_dump(),
            **({} if self.partition is None else {"partition": self.partition.label}),
        }

    # -- lifecycle --------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> ShimSummary:
        stop = stop or asyncio.Event()
        o = self.options
        wall0 = time.monotonic()
        try:
            top = max(a.instance for a in self.world.agents)  # the world's: partitions agree
            off = local_offset(top)
            for a in self.agents:
                local = (o.host, o.base_port + off + a.instance)
                remote = (o.host, o.base_port + a.instance)
                keys = o.signing_keys or {}
                check = SignatureCheck(keys[a.id]) if a.id in keys else None
                self.endpoints[a.id] = await MavlinkUdpEndpoint.open(
                    MavlinkCodec(a.id, signing=check), local, remote, self._handler(a.id)
                )
                self.endpoints[a.id].follow_peer = o.follow_peer
            if o.mqtt:
                self.mqtt.start()
                if self.remote is not None:
                    self.truth_feed = TruthFeed(
                        self.mqtt.spec,
                        f"{self.mqtt.identifier}-truth",
                        f"swarm/{self.world.fleet}/shim/truth/+",
                        self._on_truth,
                        asyncio.get_running_loop(),
                    )
                    self.truth_feed.start()
            self.clock.reanchor(time.monotonic())
            self.ready.set()
            log.info(
                "%d vehicles up (fleet %s%s, %s, %s), UDP %d..%d -> %d..%d",
                len(self.ids),
                self.world.fleet,
                "" if self.partition is None else f", partition {self.partition.label}",
                self.world.dynamics.kind,
                "lockstep" if o.lockstep else f"realtime x{o.speed:g}",
                o.base_port + off,
                o.base_port + off + top,
                o.base_port,
                o.base_port + top,
            )
            await self._loop(stop)
        finally:
            if self._write_task is not None:
                with contextlib.suppress(Exception):
                    await self._write_task
            self._write_record()
            for ep in self.endpoints.values():
                ep.close()
            if self.truth_feed is not None:
                await asyncio.to_thread(self.truth_feed.stop)
            await self.mqtt.close()  # queued frames get a moment to leave
        return self.summary(time.monotonic() - wall0)

    def summary(self, wall_s: float = 0.0) -> ShimSummary:
        return ShimSummary(
            sim_t_s=self.clock.t_s,
            wall_s=wall_s,
            frames=self._frame_index,
            lockstep_gates=self.clock.gates,
            lockstep_timeouts=self.clock.timeouts,
            mqtt=dict(self.mqtt.stats),
            udp={i: {**ep.codec.stats, **ep.stats} for i, ep in self.endpoints.items()},
        )

    # -- MAVLink in ---------------------------------------------------------------------------
    def _handler(self, vid: int) -> Callable[[Any, tuple[str, int]], list[Any]]:
        vehicle = self.vehicles[vid]

        def handle(msg: Any, addr: tuple[str, int]) -> list[Any]:
            pipe = self._pipe
            # a vehicle already stepped ahead of the held tick lives at its own time
            now_s = pipe.to_tick / 1000.0 if pipe is not None and vid in self._ahead else self.t_s
            replies = vehicle.handle(msg, now_s)
            gate = self.clock.gate
            if gate is not None and vid in self._gate_waiting:
                # wake the held loop once, on the last answer (not on every message): only a
                # message can answer, or ungate, a vehicle while the sim is held
                gated, sp_ms = vehicle.gate_state()
                if not missing_answers({vid: sp_ms}, (vid,) if gated else (), gate.frame_ms):
                    self._gate_waiting.discard(vid)
                    if pipe is not None and vid not in self._ahead:
                        self._step_ahead(vid)
                    if not self._gate_waiting:
                        self._wake.set()
            return replies

        return handle

    # -- the loop ----------------------------------------------------------------------------
    def _snapshots(self) -> dict[int, Any]:
        return {i: v.snapshot() for i, v in self.vehicles.items()}

    async def _loop(self, stop: asyncio.Event) -> None:
        o = self.options
        end_tick = None if o.duration_s is None else round(o.duration_s * 1000.0)
        last_write = time.monotonic()
        last_heartbeat_wall = last_write
        while not stop.is_set():
            wall = time.monotonic()
            if wall - last_heartbeat_wall >= 1.0:
                # The autopilot process is alive even when lockstep holds sim time (or the sim
                # runs slower than real time): a heartbeat at least once per wall second, so
                # that a companion's link-loss timeout measures the link, not the sim speed.
                last_heartbeat_wall = wall
                self._wall_heartbeats()
            if o.record_path is not None and wall - last_write >= o.record_every_s:
                last_write = wall
                self._write_record_soon()
            # which vehicles the lockstep gate waits for (realtime never gates: not needed)
            gates = {i: v.gate_state() for i, v in self.vehicles.items()} if o.lockstep else {}
            gated = [i for i, (g, _) in gates.items() if g]
            if self.clock.gate is not None:
                last_sp = {i: ms for i, (_, ms) in gates.items()}
                frame_ms = self.clock.gate.frame_ms
                missing = missing_answers(last_sp, gated, frame_ms)
                verdict = self.clock.poll(wall, missing)
                if not verdict.open:
                    self._gate_waiting = set(verdict.missing)
                    if o.pipeline and self._pipe is None:
                        self._begin_pipe(end_tick, set(verdict.missing))
                    self._wake.clear()
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), min(verdict.wait_s, 0.05))
                    continue
                if verdict.timed_out:
                    self.record.meta["lockstep_timeouts"] = self.clock.timeouts
                    log.warning(
                        "lockstep timeout #%d at t=%.3f s: no setpoint for frame %d ms from %s",
                        self.clock.timeouts,
                        self.clock.t_s,
                        frame_ms,
                        list(verdict.missing),
                    )
                if self._pipe is not None:
                    self._end_pipe()
                    await asyncio.sleep(0)
                    continue
            if end_tick is not None and self.clock.tick >= end_tick:
                self._tick_events()
                break
            overruns = self.clock.overruns
            target = self.clock.target_tick(wall, bool(gated))
            if self.clock.overruns > overruns and wall - self._last_overrun_log >= 10.0:
                self._last_overrun_log = wall
                log.warning(
                    "t=%.3f s: the simulation cannot keep %gx real time on this machine "
                    "(%d vehicles); it runs as fast as it can",
                    self.clock.t_s,
                    o.speed,
                    len(self.vehicles),
                )
            n = min(target - self.clock.tick, o.max_batch_ticks)
            if end_tick is not None:
                n = min(n, end_tick - self.clock.tick)
            if n <= 0:
                await asyncio.sleep(max(0.0005, 0.001 / o.speed))
                continue
            budget_end = time.monotonic() + o.max_batch_wall_s
            for _ in range(n):
                if self._tick_events():
                    break
                self._physics_step()
                if time.monotonic() >= budget_end:
                    break
            await asyncio.sleep(0)

    def _tick_events(self) -> bool:
        """Sensor frame, publications and status at the current tick (once per tick). True if
        the lockstep gate now holds the sim at this tick."""
        tick = self.clock.tick
        if self._events_done_tick == tick:
            return False
        self._events_done_tick = tick
        snaps: dict[int, Any] | None = None
        fleet_ms = self._fleet_ms(tick)
        if tick >= self._next_frame_tick:
            snaps = self._snapshots()
            att = (  # body frames: the true attitude (FRD → NED)
                {i: dcm_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad) for i, s in snaps.items()}
                if self.sensors.body
                else None
            )
            positions = {i: np.asarray(s.pos_enu_m) for i, s in snaps.items()}
            if self.remote is not None:
                self._publish_truth(fleet_ms, snaps)
                positions.update(self.remote.positions(fleet_ms))
            frames = self.sensors.measure(fleet_ms, positions, att)
            if self.remote is not None:
                self.remote.count_bearings(fr.bearings for fr in frames)
            t_fleet = fleet_ms / 1000.0 if self.options.clock == "utc" else None
            self.record.append(tick / 1000.0, [snaps[i] for i in self.ids], t_fleet)
            self._frame_index += 1
            self._next_frame_tick = round(self._frame_index * 1000.0 / self.world.rates.sensing_hz)
            self._log_transitions(snaps)
        published_ms = None
        for fr in self.sensors.due(fleet_ms):
            self.mqtt.publish(f"swarm/{self.world.fleet}/{fr.id}/bearings", encode_frame(fr))
            published_ms = fr.t_ms
        if tick >= self._next_status_tick:
            self._next_status_tick = tick + self._status_period_ticks
            snaps = snaps or self._snapshots()
            self.mqtt.publish(f"swarm/{self.world.fleet}/shim/status", self._status(snaps))
        if (
            published_ms is not None
            and self.clock.lockstep
            and any(v.gate_state()[0] for v in self.vehicles.values())
        ):
            self.clock.hold(published_ms, time.monotonic())
            return True
        return False

    def _on_truth(self, topic: str, payload: bytes) -> None:
        if self.remote is not None and not topic.endswith(f"/{self.partition_label}"):
            self.remote.on_payload(payload)

    @property
    def partition_label(self) -> str:
        return "" if self.partition is None else self.partition.label

    def _publish_truth(self, fleet_ms: int, snaps: Mapping[int, Any]) -> None:
        """Our vehicles that other partitions measure: position and velocity at ``fleet_ms``."""
        if not self.boundary:
            return
        self._truth_seq += 1
        truth = {}
        for i in self.boundary:
            (x, y, z), (vx, vy, vz) = snaps[i].pos_enu_m, snaps[i].vel_enu_m_s
            truth[i] = (float(x), float(y), float(z), float(vx), float(vy), float(vz))
        msg = TruthMessage(self.partition_label, self._truth_seq, fleet_ms, truth)
        topic = f"swarm/{self.world.fleet}/shim/truth/{self.partition_label}"
        self.mqtt.publish(topic, encode_truth(msg))

    def _fleet_ms(self, tick: int) -> int:
        """The fleet clock [ms] at sim tick ``tick``: the tick itself (sim), or the system's UTC
        clock now (utc: realtime, so the tick being simulated is now)."""
        if self.options.clock == "utc":
            return round(time.time() * 1000.0)
        return tick

    def _wall_heartbeats(self) -> None:
        """A heartbeat for every vehicle whose stream sent none in the last wall second (the
        sim is held or slower than real time); none extra when the sim keeps pace."""
        now_s = self.clock.t_s
        wall = time.monotonic()
        for i, v in self.vehicles.items():
            if wall - self._last_hb_wall.get(i, -1e9) < 0.95:
                continue
            hb = v.build(mavlink.MAVLINK_MSG_ID_HEARTBEAT, now_s)
            if hb is not None:
                self.endpoints[i].send([hb])
                self._last_hb_wall[i] = wall

    def _begin_pipe(self, end_tick: int | None, missing: set[int]) -> None:
        """The gate holds the frame just published: until the next fleet-wide event (a frame,
        a status, a queued publication, the end) every vehicle steps on its own. Step those
        that need no answer (or already gave it) now, the others as their answers come."""
        tick = self.clock.tick
        nxt = [self._next_frame_tick, self._next_status_tick]
        due_ms = self.sensors.next_publish_ms()
        if due_ms is not None:  # a delayed frame (sensors.latency_s): published at its tick
            nxt.append(due_ms)
        if end_tick is not None:
            nxt.append(end_tick)
        to_tick = min(nxt)
        if to_tick <= tick:
            return
        # the step rule of ``_physics_step``, worked out once for every vehicle of the hold
        steps: list[tuple[float, float | None]] = []  # (now_s, dt_s of a step or None) per tick
        unstepped = self._unstepped_ticks
        for tick1 in range(tick + 1, to_tick + 1):
            unstepped += 1
            dt_s = None
            if self._steps_at(tick1, unstepped):
                dt_s, unstepped = unstepped * PHYSICS_DT_S, 0
            steps.append((tick1 / 1000.0, dt_s))
        self._pipe = _Pipe(tick, to_tick, tuple(steps), unstepped)
        self._ahead = set()
        for vid in self.ids:
            if vid not in missing:
                self._step_ahead(vid)

    def _step_ahead(self, vid: int) -> None:
        """Vehicle ``vid`` through the pipelined ticks: exactly what ``_physics_step`` does to
        it tick by tick (the same steps, the same telemetry at the same sim times)."""
        assert self._pipe is not None
        v = self.vehicles[vid]
        for now_s, dt_s in self._pipe.steps:
            if dt_s is not None:
                v.step(now_s, dt_s)
            self._send_telemetry(vid, v.telemetry_due(now_s))
        self._ahead.add(vid)

    def _end_pipe(self) -> None:
        """The gate opened (every answer in, or its timeout): the rest step too, and the sim
        clock moves to the event the pipeline ran to."""
        pipe = self._pipe
        assert pipe is not None
        for vid in self.ids:
            if vid not in self._ahead:
                self._step_ahead(vid)
        self._unstepped_ticks = pipe.unstepped_after
        self.clock.advance(pipe.to_tick - pipe.from_tick)
        self._pipe = None
        self._ahead = set()

    def _steps_at(self, tick1: int, unstepped: int) -> bool:
        """Whether the vehicles step at ``tick1`` with ``unstepped`` ticks since their last step:
        every ``physics_hz`` period, and always at a sensor frame's tick."""
        return unstepped >= self._ticks_per_step or tick1 >= self._next_frame_tick

    def _send_telemetry(self, vid: int, msgs: list[Any]) -> None:
        if msgs:
            self.endpoints[vid].send(msgs)
            # by type: HIGHRES_IMU's field ``id`` (0) would pass for a heartbeat's msg id
            if any(isinstance(m, mavlink.MAVLink_heartbeat_message) for m in msgs):
                self._last_hb_wall[vid] = time.monotonic()

    def _physics_step(self) -> None:
        """One 1 ms tick. Vehicles step every ``physics_hz`` period and always at the tick of a
        sensor frame (so a frame sees positions at exactly its time); telemetry every tick."""
        tick1 = self.clock.tick + 1
        now_s = tick1 / 1000.0
        self._unstepped_ticks += 1
        if self._steps_at(tick1, self._unstepped_ticks):
            dt_s = self._unstepped_ticks * PHYSICS_DT_S
            self._unstepped_ticks = 0
            for v in self.vehicles.values():
                v.step(now_s, dt_s)
        self.clock.advance(1)
        for i, v in self.vehicles.items():
            self._send_telemetry(i, v.telemetry_due(now_s))

    def _status(self, snaps: Mapping[int, Any]) -> bytes:
        doc = {
            "v": 1,
            "t_s": self._fleet_ms(self.clock.tick) / 1000.0,  # the fleet clock (sim or utc)
            "clock": self.options.clock,
            "sim_t_s": self.clock.t_s,
            "lockstep": self.clock.lockstep,
            "timeouts": self.clock.timeouts,
            "mqtt_dropped": self.mqtt.stats["dropped"],
            "vehicles": {
                str(i): {
                    "mode": s.mode_name,
                    "armed": bool(s.armed),
                    "pos": [round(float(x), 4) for x in s.pos_enu_m],
                }
                for i, s in snaps.items()
            },
        }
        if self.remote is not None:  # a partition: consumers merge statuses by vehicle id
            doc["partition"] = self.partition_label
            doc["remote"] = self.remote.stats.summary()
        signing = {
            str(i): dict(ep.codec.signing.rejected)
            for i, ep in self.endpoints.items()
            if ep.codec.signing is not None
        }
        if signing:
            doc["signing_rejected"] = signing  # vehicle id → {reason: count}
        return json.dumps(doc, separators=(",", ":")).encode()

    def _log_transitions(self, snaps: Mapping[int, Any]) -> None:
        for i, s in snaps.items():
            cur = (str(s.mode_name), bool(s.armed))
            if self._last_modes.get(i) != cur:
                self._last_modes[i] = cur
                log.info(
                    "t=%.3f s vehicle %d: %s, %s",
                    self.clock.t_s,
                    i,
                    cur[0],
                    "armed" if cur[1] else "disarmed",
                )

    # -- record -----------------------------------------------------------------------------
    def _write_record(self) -> None:
        if self.options.record_path is None:
            return
        self.record.meta["lockstep_timeouts"] = self.clock.timeouts
        self.record.meta["mqtt_dropped"] = self.mqtt.stats["dropped"]
        try:
            write_npz_atomic(self.options.record_path, self.record.arrays())
        except OSError as exc:
            log.error("cannot write the record %s: %s", self.options.record_path, exc)

    def _write_record_soon(self) -> None:
        if self._write_task is not None and not self._write_task.done():
            return
        self.record.meta["lockstep_timeouts"] = self.clock.timeouts
        self.record.meta["mqtt_dropped"] = self.mqtt.stats["dropped"]
        arrays = self.record.arrays()
        path = self.options.record_path
        assert path is not None

        async def write() -> None:
            try:
                await asyncio.to_thread(write_npz_atomic, path, arrays, False)
            except OSError as exc:
                log.error("cannot write the record %s: %s", path, exc)

        self._write_task = asyncio.create_task(write())


def _check_partition(p: Partition, world: Scenario, o: ShimOptions) -> None:
    """A partition runs in real time on the UTC fleet clock, which separate processes share."""
    if not p.ids or any(i not in world.ids for i in p.ids):
        raise ConfigError("--vehicles", f"must name agents of the scenario, got {p.label!r}")
    if o.lockstep:
        raise ConfigError(
            "--vehicles",
            "a partition cannot run --lockstep: separate shim processes share no sim clock "
            "(and no lockstep gate); run each with --realtime --clock utc",
        )
    if o.clock != "utc":
        raise ConfigError(
            "--vehicles",
            "partitions stamp their truth on a clock they share: run each with --clock utc "
            "(and the companions with --clock utc)",
        )
    if o.truth_max_age_s <= 0:
        raise ConfigError("--truth-max-age", f"must be > 0, got {o.truth_max_age_s!r}")


async def run_shim(
    world: Scenario,
    options: ShimOptions | None = None,
    stop: asyncio.Event | None = None,
    vehicle_factory: VehicleFactory | None = None,
) -> ShimSummary:
    """Run a world until ``stop`` is set (or ``options.duration_s`` of sim time)."""
    return await Shim(world, options, vehicle_factory).run(stop)
