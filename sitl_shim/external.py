"""The shim's sensors for vehicles that are not the shim's: real PX4 SITL instances with SIH.

When a fleet flies real PX4 (``fleet run --autopilot px4-sih``), the autopilots simulate their
own physics and the companions talk MAVLink to them; what is left for us is what the shim's
world does for its own vehicles: bearing sensors (with the scenario's noise, latency, dropout
and range, by the same ``BearingSensors``), the ground-truth record and ``shim/status``.

The truth comes from each instance's SIH display link: PX4 instance N sends
``HIL_STATE_QUATERNION`` (position lat/lon/alt, velocity, attitude) and ``HEARTBEAT`` from UDP
19450+N to 19410+N. ``HIL_STATE_QUATERNION.time_usec`` is always 0 on PX4 v1.16, so a sample
is stamped when it arrives (loopback: a millisecond); between samples the position is carried
forward with the sample's velocity. We ask the link for 50 Hz (SET_MESSAGE_INTERVAL to
19450+N; PX4 honours it there) instead of its default 25 Hz.

Body-frame bearings (``sensors.frame: body``) use the SIH truth attitude
(``attitude_quaternion``, body FRD → NED), carried forward like the position, with the
sample's body rates; the companion rotates them back with PX4's own estimate
(ATTITUDE_QUATERNION), so PX4's EKF attitude error comes on top of the scenario's
``attitude_bias_deg``/``attitude_noise_deg``.

With the scenario's ``mocap`` section the truth also goes back to each PX4 as external
vision (``sitl_shim.mocap``): its EKF2 then positions the vehicle as motion capture would.

Time is the fleet's UTC clock: frames, the record and ``shim/status`` are stamped with the
system time (``time.time()``), as the companions' ``--clock utc`` expects. Positions are the
scenario's ENU frame about its geodetic ``origin`` (flat earth).

``TruthTracker`` is the pure part (messages and times in, states out); ``run_external`` is
the asyncio shell.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from formation.mqtt import BrokerSpec
from formation.rotations import dcm_from_quat
from formation.scenario import Scenario
from sitl_shim.mocap import MocapFeed
from sitl_shim.px4_modes import custom_mode_name
from sitl_shim.record import GroundTruth, write_npz_atomic
from sitl_shim.sensors import BearingSensors, encode_frame
from sitl_shim.server import MqttPublisher
from sitl_shim.truth import CarriedTruth, Sample, TruthState
from sitl_shim.udp import MavlinkCodec

log = logging.getLogger("sitl_shim.external")

FloatArray = NDArray[np.float64]
EARTH_R_M = 6_371_000.0
DISPLAY_LOCAL = 19450  # PX4 instance N binds 19450+N ...
DISPLAY_REMOTE = 19410  # ... and sends to 19410+N
TRUTH_INTERVAL_US = 20_000  # ask for HIL_STATE_QUATERNION at 50 Hz


SMOOTH_TAU_S = 0.1  # see TruthTracker: how long a quantised position sample counts


class TruthTracker(CarriedTruth):
    """The latest truth of every vehicle from its SIH display link (pure; times passed in).

    HIL_STATE_QUATERNION carries the position as 1e-7° of latitude/longitude (1.1 cm north,
    0.75 cm east) and 1 mm of altitude: steps that, 2 m away, are 5 mrad of bearing, which a
    finite difference at 50 Hz turns into 0.25 rad/s of rate noise no camera has. Its velocity
    (1 cm/s) is the finer signal, so the position is a complementary filter: the previous one
    carried forward with the sample's velocity, pulled towards the quantised sample with time
    constant ``SMOOTH_TAU_S`` (it converges to the truth within the quantisation step; it
    never lags a steady motion, which the velocity carries)."""

    def __init__(self, origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float) -> None:
        super().__init__()
        self.lat0, self.lon0, self.alt0 = origin_lat_deg, origin_lon_deg, origin_alt_m
        self._cos0 = math.cos(math.radians(origin_lat_deg))
        self.stats = {"samples": 0, "heartbeats": 0, "rejected": 0}

    def enu_of(self, lat_deg: float, lon_deg: float, alt_m: float) -> FloatArray:
        north = math.radians(lat_deg - self.lat0) * EARTH_R_M
        east = math.radians(lon_deg - self.lon0) * EARTH_R_M * self._cos0
        return np.array([east, north, alt_m - self.alt0])

    def on_message(self, vid: int, msg: Any, t_s: float) -> None:
        """A message from vehicle ``vid``'s display link, received at fleet time ``t_s``."""
        kind = msg.get_type()
        if kind == "HIL_STATE_QUATERNION":
            pos = self.enu_of(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            vel = np.array([msg.vy, msg.vx, -msg.vz], dtype=float) / 100.0  # NED cm/s → ENU
            q = tuple(float(x) for x in msg.attitude_quaternion)
            w = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
            if not np.isfinite(w).all():
                w = np.zeros(3)
            if not (np.isfinite(pos).all() and np.isfinite(vel).all() and np.isfinite(q).all()):
                self.stats["rejected"] += 1
                return
            prev = self.sample(vid)
            if prev is not None and 0.0 < t_s - prev.t_s < 0.5:
                dt = t_s - prev.t_s
                pred = prev.pos + 0.5 * (prev.vel + vel) * dt
                a = dt / (SMOOTH_TAU_S + dt)
                pos = pred + a * (pos - pred)
            self.put(vid, Sample(t_s, pos, vel, (q[0], q[1], q[2], q[3]), w))
            self.stats["samples"] += 1
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            armed = bool(int(msg.base_mode) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.put_mode(vid, int(msg.custom_mode), armed)
            self.stats["heartbeats"] += 1


@dataclass(frozen=True)
class ExternalOptions:
    """How to watch a fleet of PX4 SITL instances: vehicle id → PX4 instance number."""

    instances: Mapping[int, int]
    broker: BrokerSpec = field(default_factory=lambda: BrokerSpec("127.0.0.1", 1883))
    record_path: Path | None = None
    record_every_s: float = 10.0
    status_hz: float = 2.0
    host: str = "127.0.0.1"
    duration_s: float | None = None


def _same(proto: _Display) -> _Display:
    return proto


class _Display(asyncio.DatagramProtocol):
    def __init__(self, vid: int, codec: MavlinkCodec, tracker: TruthTracker) -> None:
        self.vid, self.codec, self.tracker = vid, codec, tracker
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        t = time.time()
        for m in self.codec.decode(data):
            self.tracker.on_message(self.vid, m, t)


async def run_external(
    world: Scenario, options: ExternalOptions, stop: asyncio.Event | None = None
) -> dict[str, Any]:
    """Sensors, record and status for ``world`` flown by real PX4 instances, until ``stop``."""
    stop = stop or asyncio.Event()
    o = world.origin
    if o is None:
        raise ValueError("external vehicles need the scenario's geodetic origin (origin:)")
    tracker = TruthTracker(o.lat_deg, o.lon_deg, o.alt_m)
    ids = world.ids
    sensors = BearingSensors(
        world.sensors,
        {i: world.neighbours(i) for i in ids},
        seed=world.seed,
        mounts_rpy_deg={i: world.camera_mount_of(i) for i in ids},
    )
    meta = {
        "scenario": world.name,
        "fleet": world.fleet,
        "dynamics": "px4-sih",
        "external": "px4-sih",
        "instances": {str(k): v for k, v in options.instances.items()},
        "clock": "utc",
        "lockstep": False,
        "lockstep_timeouts": 0,
        "sensing_hz": world.rates.sensing_hz,
        "spawn": "ground",
        "seed": world.seed,
        "roles": {str(a.id): a.role for a in world.agents},
        "sensors": world.sensors.model_dump(),
        "origin": o.model_dump(),
        "mocap": None if world.mocap is None else world.mocap.model_dump(),
    }
    record = GroundTruth(ids, meta)
    b = options.broker
    mqtt = MqttPublisher(b.host, b.port, f"sitl-shim-px4-{world.fleet}", spec=b)
    loop = asyncio.get_running_loop()
    links: dict[int, tuple[asyncio.DatagramTransport, MavlinkCodec]] = {}
    feed = (
        None
        if world.mocap is None
        else MocapFeed(
            o.lat_deg,
            o.lon_deg,
            o.alt_m,
            {v: i + 1 for v, i in options.instances.items()},
            world.mocap.noise_m,
            world.mocap.noise_m_s,
            seed=world.seed,
        )
    )
    # the feed speaks as a vision system (sysid 255, MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    vision = MavlinkCodec(255, mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    mqtt.start()
    frames = 0
    try:
        for vid, inst in options.instances.items():
            codec = MavlinkCodec(0)  # we only decode here, and ask for the truth rate
            proto = _Display(vid, codec, tracker)
            t, _ = await loop.create_datagram_endpoint(
                functools.partial(_same, proto), local_addr=(options.host, DISPLAY_REMOTE + inst)
            )
            links[vid] = (t, codec)
        log.info(
            "watching %d PX4 instances (%s) on their SIH display links; fleet %s, %g Hz frames",
            len(links),
            ", ".join(f"{v}:{i}" for v, i in options.instances.items()),
            world.fleet,
            world.rates.sensing_hz,
        )
        period = 1.0 / world.rates.sensing_hz
        k = math.ceil(time.time() / period)
        next_status = next_write = next_rate_ask = next_rate_check = time.time()
        end = None if options.duration_s is None else time.time() + options.duration_s
        status_period = 1.0 / options.status_hz
        while not stop.is_set():
            t_frame = k * period
            delay = t_frame - time.time()
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), delay)
                if stop.is_set():
                    break
            now = time.time()
            if end is not None and now >= end:
                break
            if now >= next_rate_ask:  # until every link streams truth: ask for 50 Hz
                next_rate_ask = now + 2.0
                for vid, (tr, codec) in links.items():
                    if tracker.known(vid) and tracker.state(vid, now, 0.1) is not None:
                        continue
                    msg = mavlink.MAVLink_command_long_message(
                        options.instances[vid] + 1,
                        1,
                        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        0,
                        float(mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION),
                        float(TRUTH_INTERVAL_US),
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                    buf = codec.encode(msg)
                    if buf is not None:
                        tr.sendto(buf, (options.host, DISPLAY_LOCAL + options.instances[vid]))
            if feed is not None:
                for vid, (tr, _) in links.items():
                    smp = tracker.sample(vid)
                    if smp is None:
                        continue
                    for m in feed.messages(vid, now, smp.t_s, smp.pos, smp.vel, smp.quat):
                        buf = vision.encode(m)
                        if buf is not None:
                            tr.sendto(buf, (options.host, DISPLAY_LOCAL + options.instances[vid]))
            if feed is not None and now >= next_rate_check:
                next_rate_check = now + 5.0
                slow = feed.slow(now)
                if slow:
                    log.warning(
                        "motion capture reaches PX4 at %s Hz (vehicle: vision samples per "
                        "second, over 5 s); EKF2 wants ~50 Hz and may refuse to arm "
                        "('horizontal position unstable'): the machine may be overloaded",
                        ", ".join(f"{v}: {hz:.0f}" for v, hz in sorted(slow.items())),
                    )
            states = {i: tracker.state(i, t_frame) for i in ids}
            if all(s is not None for s in states.values()):
                snaps = [s for s in states.values() if s is not None]
                t_ms = round(t_frame * 1000.0)
                sensors.measure(
                    t_ms,
                    {i: s.pos_enu_m for i, s in states.items() if s is not None},
                    {i: dcm_from_quat(s.quat_wxyz) for i, s in states.items() if s is not None}
                    if sensors.body
                    else None,
                )
                record.append(t_frame, snaps)
                frames += 1
            for fr in sensors.due(round(now * 1000.0)):
                mqtt.publish(f"swarm/{world.fleet}/{fr.id}/bearings", encode_frame(fr))
            if now >= next_status:
                next_status = now + status_period
                mqtt.publish(f"swarm/{world.fleet}/shim/status", _status(now, states))
            if options.record_path is not None and now >= next_write:
                next_write = now + options.record_every_s
                arrays = record.arrays()
                await asyncio.to_thread(write_npz_atomic, options.record_path, arrays, False)
            k = max(k + 1, math.floor(time.time() / period))  # never try to catch up
    finally:
        if options.record_path is not None:
            record.meta["mqtt_dropped"] = mqtt.stats["dropped"]
            write_npz_atomic(options.record_path, record.arrays())
        for tr, _ in links.values():
            tr.close()
        await mqtt.close()  # queued frames get a moment to leave
    out = {"frames": frames, "truth": dict(tracker.stats), "mqtt": dict(mqtt.stats)}
    if feed is not None:
        out["mocap"] = dict(feed.stats)
    return out


def _status(t_s: float, states: Mapping[int, TruthState | None]) -> bytes:
    vehicles: dict[str, Any] = {}
    for i, s in states.items():
        if s is None:
            continue
        vehicles[str(i)] = {
            "mode": custom_mode_name(s.custom_mode),
            "armed": s.armed,
            "pos": [round(float(x), 4) for x in s.pos_enu_m],
        }
    doc = {"v": 1, "t_s": t_s, "lockstep": False, "timeouts": 0, "vehicles": vehicles}
    return json.dumps(doc, separators=(",", ":")).encode()
