"""``fleet run``: fly a scenario through the full stack and report how it flew (the command
line: arguments, the broker, one flight per controller, the report).

Per controller (``--controller both``: STA, then PD, each with a fresh shim and companions):

1. broker (embedded amqtt child on a free loopback port, once for the whole run; or ``--broker``),
2. ``fleet.flight.fly_once``: ``sitl-shim`` and one ``companion`` per vehicle, wait until every
   companion is ``ready``, ``start`` with ``t0_s`` = latest shim sim time + 1 s, progress every
   ~5 sim-seconds,
3. at ``t0 + duration`` (or Ctrl-C, or a crash): ``hold``, then stop the companions, the shim,
   finally the broker. Logs go to ``OUT/<ctrl>/logs/<name>.log``; ``OUT/<ctrl>/run.json`` says
   what happened,
4. ``fleet report OUT`` (unless ``--no-report``).

The decisions live in ``fleet.launch_core.LaunchCore`` (pure); ``fleet.flight`` is the asyncio
shell around it; this module is the command.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

from fleet.broker import (
    BROKER_KINDS,
    BrokerStartError,
    EmbeddedBroker,
    start_local_broker,
)
from fleet.flight import (
    Flight,
    FlightOptions,
    FlightOutcome,
    RunPaths,
    check_base_port,
    expected_stop,
    fly_once,
    write_effective_scenario,
)
from fleet.launch_core import LOCKSTEP_START_AT_S, STAGGER_START_S, Timeouts
from fleet.procs import describe_exit
from formation.errors import ConfigError
from formation.mqtt import broker_spec
from formation.scenario import Scenario, load_scenario


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    from fleet.cli import add_conditions_arg

    parser.add_argument("scenario", help="scenario YAML file (e.g. configs/paper10.yaml)")
    add_conditions_arg(parser)
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field; repeatable",
    )
    parser.add_argument(
        "--controller",
        choices=["sta", "pd", "both"],
        default=None,
        help="controller to fly (default: the scenario's); both = STA then PD",
    )
    parser.add_argument(
        "--out", metavar="DIR", default=None, help="run directory (default out/<scenario name>)"
    )
    parser.add_argument(
        "--broker",
        metavar="URL",
        default=None,
        help="external broker mqtt://host:port (default: one of our own, see --local-broker)",
    )
    parser.add_argument(
        "--local-broker",
        choices=BROKER_KINDS,
        default="auto",
        help="without --broker, the broker fleet run starts on a free loopback port: auto "
        "(default: Mosquitto when installed, else the embedded amqtt one, which needs no "
        "set-up), mosquitto, or embedded",
    )
    parser.add_argument(
        "--autopilot",
        choices=["shim", "px4-sih"],
        default="shim",
        help="who flies the vehicles: the emulated PX4s of sitl-shim (default), or one real PX4 "
        "SITL+SIH instance per agent (in real time; with takeoff and form-up)",
    )
    parser.add_argument(
        "--px4",
        metavar="DIR",
        default=None,
        help="PX4 SITL build folder with px4-sih, bin/px4 and etc/ (default: $PX4_SIH_DIR, else "
        "../shared/px4 beside the repository)",
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--lockstep",
        dest="lockstep",
        action="store_true",
        default=None,
        help="the shim waits for every setpoint (default; reproducible)",
    )
    mode.add_argument(
        "--realtime", dest="lockstep", action="store_false", help="the shim runs on the wall clock"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="flight time after t0 [s] (default: the scenario's duration_s)",
    )
    parser.add_argument(
        "--ready-timeout",
        type=float,
        default=None,
        metavar="S",
        help="wall-clock wait for every companion to be ready (default 60; 180 with PX4, "
        "which boots, takes off and forms up first)",
    )
    parser.add_argument(
        "--base-port",
        type=int,
        default=None,
        metavar="PORT",
        help="MAVLink UDP base port (companion i on PORT+i, shim on PORT+40+i, PORT+N+i for "
        "N > 40 vehicles; default: 24540, or the next free and silent block, in steps of 100; "
        "PX4 SITL uses 14540)",
    )
    parser.add_argument(
        "--secrets",
        metavar="DIR",
        default=None,
        help="a `fleet secrets` directory: every process logs in to the broker as its own "
        "user (ground, shim, vehicle<k>) and MAVLink is signed with its keys",
    )
    parser.add_argument(
        "--sign",
        action="store_true",
        help="sign MAVLink with fresh per-vehicle keys (written to OUT/secrets; the shim "
        "accepts only signed messages)",
    )
    parser.add_argument(
        "--mqtt-ca", metavar="FILE", default=None, help="CA of an mqtts:// --broker"
    )
    parser.add_argument(
        "--hold-before-start",
        type=float,
        default=0.0,
        metavar="S",
        help="once every companion is ready, hold the initial positions S seconds (sim time) "
        "before the start (default 0)",
    )
    parser.add_argument(
        "--start-at",
        type=float,
        default=None,
        metavar="S",
        help="lockstep: the formation starts at sim time S, or as soon as the fleet is ready "
        "if that is later (default 10 s, plus 2 s per companion process started one at a time "
        "on the embedded broker: ten companions are ready at 4-7 s through Mosquitto, 17-22 s "
        "through the embedded broker). A fixed start makes a rerun bit-identical; a start that "
        "follows readiness (0) shifts every time stamp and changes the last digits",
    )
    parser.add_argument(
        "--px4-boot-stagger",
        type=float,
        default=0.0,
        metavar="S",
        help="with --autopilot px4-sih: boot the instances S seconds apart, so that each has its "
        "own boot clock (the fleet's UTC clock must still start them together; default 0)",
    )
    parser.add_argument(
        "--companions-per-process",
        type=int,
        default=1,
        metavar="N",
        help="simulation only: run up to N companions in one process (companion-host: the same "
        "companion code, each with its own MAVLink port, MQTT session and record) to fly more "
        "vehicles on one computer; default 1, one companion process per vehicle as on vehicles",
    )
    parser.add_argument(
        "--keep-streams",
        action="store_true",
        help="the companions leave the autopilot's telemetry rates alone instead of asking for "
        "only what they read (companion --keep-streams; PX4 streams ~340 messages a second on "
        "its onboard link, the companion reads ~50)",
    )
    parser.add_argument("--no-report", action="store_true", help="do not build the report")
    parser.add_argument(
        "--no-lab", action="store_true", help="report without the in-process lab comparison"
    )


def run_command(args: argparse.Namespace) -> int:
    px4_dir: Path | None = None
    if args.autopilot == "px4-sih":
        from fleet.px4 import DEFAULT_ORIGIN, default_px4_dir

        px4_dir = Path(args.px4) if args.px4 else default_px4_dir()
        if not (px4_dir / "px4-sih").exists():
            raise ConfigError(
                "--px4", f"{str(px4_dir)!r} has no px4-sih (a PX4 SITL build folder is needed)"
            )
        if args.lockstep:
            raise ConfigError("--lockstep", "real PX4 flies in real time: leave it out")
        args.lockstep = False
        if args.base_port is not None:
            raise ConfigError("--base-port", "PX4 instances pick their own free ports")
        if (
            "origin"
            not in load_scenario(args.scenario, args.overrides, conditions=args.conditions).raw
        ):
            # the geodetic frame PX4 lives in: its default home as the scenario's origin
            lat, lon, alt = DEFAULT_ORIGIN
            args.overrides = [
                *args.overrides,
                f"origin={{lat_deg: {lat}, lon_deg: {lon}, alt_m: {alt}}}",
            ]
    elif args.px4:
        raise ConfigError("--px4", "only with --autopilot px4-sih")
    if args.companions_per_process < 1:
        raise ConfigError(
            "--companions-per-process", f"must be >= 1, got {args.companions_per_process}"
        )
    if args.lockstep is None:
        args.lockstep = True
    start_at: float | None = None
    if args.start_at is not None:
        if not args.lockstep:
            raise ConfigError(
                "--start-at", "only in lockstep: in real time the start follows readiness"
            )
        if not (args.start_at >= 0 and math.isfinite(args.start_at)):
            raise ConfigError("--start-at", f"must be a sim time >= 0 s, got {args.start_at!r}")
        start_at = float(args.start_at)
    sc = load_scenario(args.scenario, args.overrides, conditions=args.conditions)
    duration = float(args.duration) if args.duration is not None else sc.duration_s
    if not duration > 0 or not math.isfinite(duration):
        raise ConfigError("--duration", f"must be > 0, got {args.duration!r}")
    if args.base_port is not None:
        check_base_port(args.base_port, sc.ids)  # before anything starts
    kinds = ["sta", "pd"] if args.controller == "both" else [args.controller or sc.controller.kind]
    out_dir = Path(args.out) if args.out else Path("out") / sc.name
    scenario_path = write_effective_scenario(sc, out_dir).resolve()
    ready_s = args.ready_timeout if args.ready_timeout is not None else (180.0 if px4_dir else 60.0)
    timeouts = Timeouts(ready_s=float(ready_s))
    security = _security(args, sc, out_dir)
    return asyncio.run(
        _run_all(
            sc,
            scenario_path,
            out_dir,
            kinds,
            args.broker,
            args.lockstep,
            duration,
            timeouts,
            report=not args.no_report,
            lab=not args.no_lab,
            base_port=args.base_port,
            px4_dir=px4_dir,
            security=security,
            hold_before_start_s=float(args.hold_before_start),
            px4_boot_stagger_s=float(args.px4_boot_stagger),
            start_at_s=start_at,
            local_broker=str(args.local_broker),
            companions_per_process=int(args.companions_per_process),
            keep_streams=bool(args.keep_streams),
        )
    )


@dataclass(frozen=True)
class Security:
    """Per-process MQTT logins and MAVLink keys of a flight (from ``fleet secrets``)."""

    ground: Path | None = None  # the launcher's own credentials
    shim: tuple[str, ...] = ()
    companion: dict[int, tuple[str, ...]] = field(default_factory=dict)
    ca: Path | None = None


def _security(args: argparse.Namespace, sc: Scenario, out_dir: Path) -> Security:
    from fleet.secrets import GROUND_USER, SHIM_USER, FleetSecrets, make_fleet_secrets, vehicle_user

    ca = Path(args.mqtt_ca) if getattr(args, "mqtt_ca", None) else None
    ca_args = ("--mqtt-ca", str(ca)) if ca is not None else ()
    if getattr(args, "secrets", None):
        fs = FleetSecrets(Path(args.secrets))
        for name in [GROUND_USER, SHIM_USER, *(vehicle_user(k) for k in sc.ids)]:
            if not fs.credentials(name).is_file():
                raise ConfigError("--secrets", f"{fs.credentials(name)} is missing")
        mqtt_of: dict[int, tuple[str, ...]] = {
            k: ("--mqtt-credentials", str(fs.credentials(vehicle_user(k)))) for k in sc.ids
        }
        shim: tuple[str, ...] = ("--mqtt-credentials", str(fs.credentials(SHIM_USER)))
        ground: Path | None = fs.credentials(GROUND_USER)
    elif getattr(args, "sign", False):
        fs = make_fleet_secrets(sc, out_dir / "secrets")
        mqtt_of, shim, ground = {k: () for k in sc.ids}, (), None
    else:
        return Security(ca=ca, shim=ca_args, companion={k: ca_args for k in sc.ids})
    signed = all(fs.key(k).is_file() for k in sc.ids)
    comp = {
        k: (*mqtt_of[k], *ca_args, *(("--mavlink-key", str(fs.key(k))) if signed else ()))
        for k in sc.ids
    }
    shim = (*shim, *ca_args, *(("--mavlink-key", str(fs.keys_dir)) if signed else ()))
    return Security(ground, shim, comp, ca)


def separation_failures(
    sc: Scenario, out_dir: Path, outcomes: list[FlightOutcome], from_report: bool
) -> list[str]:
    """ "STA FAILED: min separation ... < safety radius ..." per flight that came closer than
    ``safety.min_separation_m``: from summary.json when the report was written, else computed
    from the ground truth."""
    import json

    from fleet.report import ReportError, failure_lines, load_stack_run

    summ = out_dir / "summary.json"
    if from_report and summ.exists():
        data = json.loads(summ.read_text())
        return [ln for ln in failure_lines(data) if "separation" in ln]
    out = []
    for o in outcomes:
        d = RunPaths(out_dir, o.controller).dir
        if not (d / "truth.npz").exists():
            continue
        try:
            s = load_stack_run(d, sc, o.controller, o.duration_s).summary
        except ReportError:
            continue
        if not s.separation_ok:
            out.append(f"{o.controller.upper()} {s.verdict()}")
    return out


async def _run_all(
    sc: Scenario,
    scenario_path: Path,
    out_dir: Path,
    kinds: list[str],
    broker_url: str | None,
    lockstep: bool,
    duration_s: float,
    timeouts: Timeouts,
    report: bool,
    lab: bool,
    base_port: int | None = None,
    px4_dir: Path | None = None,
    security: Security | None = None,
    hold_before_start_s: float = 0.0,
    px4_boot_stagger_s: float = 0.0,
    start_at_s: float | None = None,
    local_broker: str = "auto",
    companions_per_process: int = 1,
    keep_streams: bool = False,
) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    embedded: EmbeddedBroker | None = None
    outcomes: list[FlightOutcome] = []
    try:
        sec = security or Security()
        if broker_url:
            addr = broker_spec(broker_url, credentials=sec.ground, ca_file=sec.ca)
            print(f"fleet: using the broker at {addr.describe()}", file=sys.stderr)
        else:
            try:
                embedded = await asyncio.to_thread(
                    start_local_broker, local_broker, None, out_dir / "logs" / "broker.log"
                )
            except BrokerStartError as exc:
                print(f"fleet: {exc}", file=sys.stderr)
                return 1
            addr = embedded.address
            print(
                f"fleet: {'Mosquitto' if embedded.kind == 'mosquitto' else 'embedded'} broker "
                f"at {addr.url} (pid {embedded.proc.pid})",
                file=sys.stderr,
            )
        # our Mosquitto takes every client at once; the embedded amqtt broker and a broker we
        # do not know get them one at a time
        stagger = embedded is None or embedded.kind != "mosquitto"
        if lockstep and start_at_s is None:
            procs = -(-sc.n // companions_per_process)
            start_at_s = LOCKSTEP_START_AT_S + (STAGGER_START_S * procs if stagger else 0.0)
        for kind in kinds:
            if stop.is_set():
                print(f"fleet: {kind.upper()} not flown (interrupted)", file=sys.stderr)
                continue
            paths = RunPaths(out_dir, kind)
            who = "shim" if px4_dir is None else "real PX4 SITL+SIH"
            print(
                f"fleet: flying {sc.name} with {kind.upper()} for {duration_s:g} s on {who} "
                f"({'lockstep' if lockstep else 'real time'}) → {paths.dir}",
                file=sys.stderr,
            )
            res = await fly_once(
                Flight(
                    sc,
                    scenario_path,
                    paths,
                    addr,
                    duration_s,
                    lockstep,
                    base_port,
                    px4_dir,
                    hold_before_start_s,
                    px4_boot_stagger_s,
                    start_at_s,
                ),
                FlightOptions(
                    timeouts,
                    shim_extra=sec.shim,
                    companion_extra_of=sec.companion,
                    companion_extra=("--keep-streams",) if keep_streams else (),
                    companions_per_process=companions_per_process,
                    stagger=stagger,
                ),
                stop_event=stop,
            )
            outcomes.append(res)
            print(
                f"fleet: {kind.upper()} {res.summary_line()} ({res.wall_s:.1f} s wall)",
                file=sys.stderr,
            )
            for p in res.problems:
                print(f"fleet:   problem: {p}", file=sys.stderr)
            if embedded is not None and embedded.proc.poll() is not None:
                rc = embedded.proc.returncode
                print(f"fleet: the broker died ({describe_exit(rc)})", file=sys.stderr)
                break
    finally:
        if embedded is not None:
            rc = await asyncio.to_thread(embedded.stop, 5.0)
            if not expected_stop(rc):
                print(f"fleet: broker ended with {describe_exit(rc)}", file=sys.stderr)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    ok = bool(outcomes) and all(o.ok for o in outcomes) and len(outcomes) == len(kinds)
    if report and any(RunPaths(out_dir, o.controller).truth.exists() for o in outcomes):
        from fleet.report import write_report

        try:
            md = await asyncio.to_thread(write_report, out_dir, lab)
            print(f"fleet: report written to {md}", file=sys.stderr)
            print(str(md))
        except Exception as exc:  # the report must not hide the flight's outcome
            print(f"fleet: report failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            ok = False
    failures = await asyncio.to_thread(separation_failures, sc, out_dir, outcomes, report)
    for line in failures:
        print(f"fleet: {line}", file=sys.stderr)
    ok = ok and not failures
    if stop.is_set():
        return 130
    return 0 if ok else 1
