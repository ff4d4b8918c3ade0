"""``sitl-shim``: a fleet of emulated PX4 flight controllers with bearing sensors."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from formation.errors import ConfigError
from formation.mqtt import add_broker_arguments, broker_from_args
from formation.scenario import Scenario, load_scenario
from formation.schema import TOPIC_LEVEL
from formation.signing import read_key
from sitl_shim.external import ExternalOptions, run_external
from sitl_shim.partition import parse_vehicles
from sitl_shim.server import Shim, ShimOptions, local_offset
from sitl_shim.udp import PortInUseError

log = logging.getLogger("sitl_shim")

DESCRIPTION = """\
Simulate the fleet of a scenario file as PX4 flight controllers (one process, N vehicles).

Each agent id k of the scenario becomes PX4 SITL instance i = k-1 with MAVLink system id k:
it binds UDP 127.0.0.1:(base+40+i) and streams MAVLink 2 to 127.0.0.1:(base+i) without
waiting for anyone (default base 14540: sends from 14580+i to 14540+i, like PX4 SITL; with more
than 40 vehicles it binds base+N+i for N vehicles, where PX4's layout would overlap), and it
answers every message to whoever sent it. Vehicles boot in Hold (AUTO.LOITER), disarmed on the
ground below their initial positions, or hovering at them with `spawn: airborne`.

Bearing sensors publish, for EVERY vehicle, one JSON frame per sensing period on
swarm/<fleet>/<id>/bearings (unit vectors to its graph neighbours, ENU, stamped with the
sensor time in the shim's sim clock); swarm/<fleet>/shim/status carries ground truth at ~2 Hz.

Time: --realtime (default) follows the wall clock times --speed. --lockstep holds the sim after
each bearing frame until every armed OFFBOARD vehicle has sent a setpoint whose time_boot_ms is
at least that frame's time (or --lockstep-timeout of wall time passed: counted, logged and
recorded); with no vehicle in OFFBOARD it runs like --realtime.

Clocks: every vehicle's time_boot_ms is the sim clock by default, and so are the stamps of
bearing frames and shim/status (--clock sim: companions run with --clock sim). Like real
autopilots booted at different times, the scenario's autopilot_clocks (boot_spread_s,
boot_offsets_s) give each vehicle its own boot clock; then use --clock utc, which stamps
frames and shim/status with this computer's UTC clock — the fleet clock of companions run
with --clock utc, which map each autopilot's clock by TIMESYNC (realtime, --speed 1 only).

Partitions: --vehicles 1-60 simulates only those agents (their ports as above, so partitions on
one machine never collide), and measures their bearings to every neighbour: each partition
publishes the truth of its vehicles that others measure on swarm/<fleet>/shim/truth/<ids> at the
sensing rate and reads the others', carried forward with its velocity; a neighbour whose truth
is missing or older than --truth-max-age gives no bearing (counted in shim/status "remote").
Partitions need --clock utc (a clock separate processes share) and cannot run --lockstep.
"""

EPILOG = """\
examples:
  sitl-shim configs/paper10.yaml                       # 10 vehicles, real time
  sitl-shim configs/paper10.yaml --lockstep --record out/truth.npz --duration 100
  sitl-shim configs/paper10.yaml --set spawn=ground --set sensors.noise_deg=0.2
  mosquitto_sub -t 'swarm/paper10/3/bearings'           # watch vehicle 3's sensor
  sitl-shim big.yaml --clock utc --vehicles 1-60 --record out/truth.npz   # two partitions
  sitl-shim big.yaml --clock utc --vehicles 61-120 --record out/truth.npz # (truth.61-120.npz)

The record (--record, NPZ) is rewritten atomically every 10 s and on exit (also on SIGINT and
SIGTERM): t_s, ids, pos/vel/acc, commands, disturbances, custom_mode, armed, meta_json.
A partition writes its own vehicles to PATH with its ids before the suffix (truth.1-60.npz);
`fleet report` merges the truth.*.npz of a run directory that has no truth.npz.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-shim",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", type=Path, help="scenario YAML (the same file the companion reads)")
    add_broker_arguments(p, "mqtt://127.0.0.1:1883")
    p.add_argument("--no-mqtt", action="store_true", help="run without a broker (no sensors)")
    t = p.add_mutually_exclusive_group()
    t.add_argument(
        "--lockstep",
        action="store_true",
        help="advance past a bearing frame only once OFFBOARD vehicles answered it",
    )
    t.add_argument("--realtime", action="store_true", help="follow the wall clock (default)")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="sim seconds per wall second when paced by the clock (default 1)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="wall seconds to wait for the answers to a frame (default 0.5)",
    )
    p.add_argument(
        "--physics-hz",
        type=float,
        default=250.0,
        metavar="HZ",
        help="vehicle dynamics step rate in sim time (default 250; steps always end on sensor "
        "frames, and the ideal model is exact for any step)",
    )
    p.add_argument("--record", type=Path, metavar="PATH", help="ground-truth NPZ to write")
    p.add_argument(
        "--base-port",
        type=int,
        default=14540,
        help="remote port of instance 0; instance i streams from base+40+i to base+i "
        "(from base+N+i for N > 40 vehicles)",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds of sim time (default: run until interrupted)",
    )
    p.add_argument(
        "--no-pipeline",
        action="store_true",
        help="lockstep: step every vehicle only once the whole fleet has answered a frame "
        "(default: each as soon as its own answer is in, which overlaps the shim's physics "
        "with the companions' work and flies the same flight)",
    )
    p.add_argument(
        "--flight-epoch",
        type=float,
        default=0.0,
        metavar="S",
        help="the sim time of the formation's start: the scenario's disturbance times "
        "(a step's or gust's t0_s, a sinusoid's phase) count from it, as in fleet lab "
        "(default 0; fleet run in lockstep passes its t0)",
    )
    p.add_argument(
        "--clock",
        choices=("sim", "utc"),
        default="sim",
        help="the fleet clock that stamps bearing frames and shim/status: the sim clock "
        "(default) or the system's UTC clock (realtime, --speed 1 only)",
    )
    p.add_argument("--fleet", help="MQTT fleet name (default: the scenario's `fleet`)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set sensors.noise_deg=0.2 (repeatable)",
    )
    p.add_argument(
        "--px4-instances",
        metavar="ID:N,...",
        help="the vehicles are real PX4 SITL+SIH instances (vehicle ID is instance N): no "
        "emulated vehicles; the bearing sensors, the record and shim/status come from each "
        "instance's SIH truth (display link 19450+N -> 19410+N), on the UTC fleet clock. Needs "
        "the scenario's `origin`. What `fleet run --autopilot px4-sih` starts",
    )
    p.add_argument(
        "--bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="address the vehicles' UDP ports bind (default %(default)s; 0.0.0.0 in a "
        "container that companions reach over a network)",
    )
    p.add_argument(
        "--follow-peer",
        action="store_true",
        help="stream each vehicle's telemetry to whoever last sent it a valid (with "
        "--mavlink-key: correctly signed) message. Without it, as PX4 v1.16's onboard link "
        "does, the first peer that sends one gets everything, for good (a companion on another "
        "host with --mavlink udpout://SHIM:PORT works either way; one that restarts from a new "
        "port needs --follow-peer, or a fixed local port)",
    )
    p.add_argument(
        "--mavlink-key",
        type=Path,
        metavar="PATH",
        help="accept only MAVLink 2 messages signed with this key (a 32-byte key file for "
        "every vehicle, or a directory of vehicle<id>.key files as `fleet secrets` writes); "
        "the rest are dropped and counted (shim/status signing_rejected)",
    )
    p.add_argument(
        "--vehicles",
        metavar="IDS",
        help="run a partition: only these agent ids (e.g. 1-60, or 1-5,9), sharing ground "
        "truth with the partitions that run the others over MQTT (needs --clock utc)",
    )
    p.add_argument(
        "--truth-max-age",
        type=float,
        default=0.1,
        metavar="S",
        help="with --vehicles: another partition's truth older than S seconds gives no "
        "bearing (default 0.1)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def partition_record_path(path: Path, label: str) -> Path:
    """``out/truth.npz`` for partition ``1-60`` → ``out/truth.1-60.npz``."""
    return path.with_name(f"{path.stem}.{label}{path.suffix}")


def parse_instances(text: str, world: Scenario) -> dict[int, int]:
    """``1:40,2:41`` → {1: 40, 2: 41}, every scenario agent once."""
    out: dict[int, int] = {}
    for part in text.split(","):
        vid, sep, n = part.partition(":")
        try:
            out[int(vid)] = int(n)
        except ValueError:
            raise ConfigError("--px4-instances", f"expected ID:N pairs, got {part!r}") from None
        if not sep or not 0 <= int(n) <= 254:
            raise ConfigError("--px4-instances", f"expected ID:N with N in 0..254, got {part!r}")
    if sorted(out) != sorted(world.ids):
        raise ConfigError(
            "--px4-instances",
            f"must name every agent once (agent ids {list(world.ids)}), got {text!r}",
        )
    return out


async def _amain_external(world: Scenario, options: ExternalOptions) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    summary = await run_external(world, options, stop)
    log.info("stopped: %s", summary)
    return 0


def options_from_args(args: argparse.Namespace, world: Scenario) -> ShimOptions:
    if not args.speed > 0:
        raise ConfigError("--speed", f"must be > 0, got {args.speed!r}")
    if not args.lockstep_timeout > 0:
        raise ConfigError("--lockstep-timeout", f"must be > 0, got {args.lockstep_timeout!r}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", f"must be > 0, got {args.duration!r}")
    n_top = max(a.instance for a in world.agents)
    top = args.base_port + local_offset(n_top) + n_top
    if args.base_port < 1024 or top > 65535:
        raise ConfigError("--base-port", f"ports {args.base_port}..{top} are out of 1024..65535")
    if not 1.0 <= args.physics_hz <= 1000.0:
        raise ConfigError("--physics-hz", f"must be in [1, 1000], got {args.physics_hz!r}")
    broker = broker_from_args(args)
    broker.ssl_context()  # a bad certificate file is a usage error, now
    keys = signing_keys(args.mavlink_key, world) if args.mavlink_key is not None else None
    part = None if args.vehicles is None else parse_vehicles(args.vehicles, world.ids)
    if not (args.flight_epoch >= 0 and math.isfinite(args.flight_epoch)):
        raise ConfigError("--flight-epoch", f"must be a sim time >= 0 s, got {args.flight_epoch!r}")
    if not args.truth_max_age > 0:
        raise ConfigError("--truth-max-age", f"must be > 0, got {args.truth_max_age!r}")
    # lockstep and the clock are checked by Shim (sitl_shim.server._check_partition)
    record = args.record
    if part is not None and record is not None:
        record = partition_record_path(record, part.label)
    return ShimOptions(
        signing_keys=keys,
        physics_hz=float(args.physics_hz),
        broker_host=broker.host,
        broker_port=broker.port,
        broker=broker,
        mqtt=not args.no_mqtt,
        lockstep=bool(args.lockstep),
        speed=float(args.speed),
        lockstep_timeout_s=float(args.lockstep_timeout),
        record_path=record,
        base_port=int(args.base_port),
        duration_s=args.duration,
        flight_epoch_s=float(args.flight_epoch),
        pipeline=not args.no_pipeline,
        clock=str(args.clock),
        host=args.bind,
        follow_peer=bool(args.follow_peer),
        vehicles=None if part is None else part.ids,
        truth_max_age_s=float(args.truth_max_age),
    )


def signing_keys(path: Path, world: Scenario) -> dict[int, bytes]:
    """Vehicle id → key: one file for all, or ``vehicle<id>.key`` files in a directory."""
    if path.is_dir():
        missing = [i for i in world.ids if not (path / f"vehicle{i}.key").is_file()]
        if missing:
            names = ", ".join(f"vehicle{i}.key" for i in missing)
            raise ConfigError("--mavlink-key", f"{path} has no {names}")
        return {i: read_key(path / f"vehicle{i}.key") for i in world.ids}
    key = read_key(path)
    return {i: key for i in world.ids}


async def _amain(world: Scenario, options: ShimOptions) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    shim = Shim(world, options)
    summary = await shim.run(stop)
    log.info(
        "stopped at t=%.3f s after %.1f s wall: %d frames, %d lockstep gates, %d timeouts, MQTT %s",
        summary.sim_t_s,
        summary.wall_s,
        summary.frames,
        summary.lockstep_gates,
        summary.lockstep_timeouts,
        summary.mqtt,
    )
    return 0


def port_busy_message(exc: PortInUseError, world: Scenario, options: ShimOptions) -> str:
    """Which port is taken, which block the shim needs, and what to do about it."""
    top = max(a.instance for a in world.agents)
    b = options.base_port
    off = local_offset(top)
    local = f"{b + off}..{b + off + top}"
    return (
        f"UDP port {exc.port} ({exc.host}) is already in use: with --base-port {b} the "
        f"vehicles bind {local} and stream to {b}..{b + top}. Another sitl-shim or PX4 SITL "
        f"may be running on this machine: stop it, or choose a free block with --base-port "
        f"(e.g. --base-port {b + 100})."
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s sitl-shim %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        if args.fleet is not None and not TOPIC_LEVEL.match(args.fleet):
            raise ConfigError("--fleet", f"must be an MQTT topic level, got {args.fleet!r}")
        overrides = [*args.set, *([f"fleet={args.fleet}"] if args.fleet else [])]
        world = load_scenario(args.scenario, overrides)
        if args.px4_instances:
            if args.lockstep:
                raise ConfigError("--px4-instances", "real PX4 runs in real time: no --lockstep")
            if args.vehicles:
                raise ConfigError("--vehicles", "partitions are of emulated vehicles, not PX4's")
            if world.origin is None:
                raise ConfigError("origin", "external PX4 vehicles need the scenario's origin")
            broker = broker_from_args(args)
            broker.ssl_context()
            ext = ExternalOptions(
                parse_instances(args.px4_instances, world),
                broker=broker,
                record_path=args.record,
                duration_s=args.duration,
            )
            return asyncio.run(_amain_external(world, ext))
        options = options_from_args(args, world)
    except ConfigError as exc:
        print(f"sitl-shim: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"sitl-shim: error: {exc}", file=sys.stderr)
        return 1
    try:
        return asyncio.run(_amain(world, options))
    except ConfigError as exc:
        print(f"sitl-shim: error: {exc}", file=sys.stderr)
        return 2
    except PortInUseError as exc:
        print(f"sitl-shim: error: {port_busy_message(exc, world, options)}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"sitl-shim: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
