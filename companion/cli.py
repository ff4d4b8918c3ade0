"""``companion``: the per-vehicle process (bearings over MQTT → setpoints over MAVLink)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from companion.app import run_companion
from companion.config import CompanionConfig, companion_config
from companion.mavlink_codec import MavlinkSigning
from companion.signing import TimestampFile, open_signing
from companion.transport import LinkError, parse_link_url
from formation.errors import ConfigError
from formation.mqtt import (
    BrokerSpec,
    add_broker_arguments,
    broker_from_args,
    credentials_too_open,
)
from formation.scenario import Scenario, load_scenario
from formation.signing import key_too_open

DESCRIPTION = """\
Fly one vehicle of a bearing-only formation: read its bearing frames from MQTT, run the
follower's STA or PD law (or, for a leader, its reference velocity) and send setpoints to the
autopilot over MAVLink 2 as an onboard computer (sysid = the vehicle's, compid 191).

The session, step by step (mode and arming always read back from the autopilot's HEARTBEAT):
  wait_autopilot → preflight (heartbeat, bearings from every neighbour, autopilot ready)
  → streaming (hold setpoints: zero acceleration / zero velocity) → switching (OFFBOARD
  requested, armed if needed; with --takeoff: arm and take off first) → ready
  → formation on the fleet's `start` command (its t0_s is the formation's t = 0)
  → hold / landing on command.
Safety: stale bearings → zero acceleration, then Hold, OFFBOARD resumed when fresh; autopilot
heartbeat lost → stop commanding; a mode change by a pilot or a failsafe is respected (phase
`external`, re-entry only on a new `start`); SIGTERM/SIGINT → Hold (or Land) confirmed, then exit.

MQTT topics (swarm/<fleet>/...): <id>/bearings in; <id>/status (retained, last will
"offline"), <id>/telemetry (~5 Hz) and <id>/cmd/ack out; cmd and <id>/cmd in.
"""

EPILOG = """\
examples:
  companion --id 3 --scenario configs/paper10.yaml            # PX4 SITL instance 2 (udp 14542)
  companion --id 1 --scenario configs/paper10.yaml --drive periodic
  companion --id 3 --scenario configs/paper10.yaml --mavlink serial:///dev/ttyACM0:921600 \\
      --broker mqtt://192.168.1.10:1883 --takeoff --exit-action land
  companion --id 3 --scenario configs/paper10.yaml --set companion.bearing_timeout_s=1.0 \\
      --record out/3.npz

  # start the formation (t0_s on the sim/autopilot clock), then land vehicle 3:
  mosquitto_pub -t swarm/paper10/cmd -m '{"v":1,"cmd_id":"c1","cmd":"start","t0_s":12.0}'
  mosquitto_pub -t swarm/paper10/3/cmd -m '{"v":1,"cmd_id":"c2","cmd":"land"}'
  mosquitto_sub -v -t 'swarm/paper10/3/#'

timings (--set companion.KEY=VALUE): heartbeat_timeout_s 3, retry_s 1, max_attempts 5,
stream_setpoints_min 10, bearing_timeout_s 1, hold_after_s 0.5, fresh_for_s 0.5,
exit_timeout_s 5, takeoff_timeout_s 60, keepalive_s 0.25, telemetry_hz 5, stale_after_s 0.5,
record_every_s 10.
exit status: 0 after a confirmed handover (or nothing to hand over), 1 if not confirmed,
2 on a usage or configuration error.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--id",
        type=int,
        required=True,
        dest="agent_id",
        help="the scenario agent id this process flies (MAVLink sysid = id)",
    )
    p.add_argument("--scenario", type=Path, required=True, help="scenario YAML (ENU metres)")
    p.add_argument(
        "--mavlink",
        metavar="URL",
        help="udpin://HOST:PORT | udpout://HOST:PORT | serial:///dev/X:BAUD "
        "(default udpin://127.0.0.1:<14540+id-1>, PX4 SITL's onboard link)",
    )
    add_broker_arguments(p, "mqtt://127.0.0.1:1883")
    p.add_argument(
        "--drive",
        choices=("event", "periodic"),
        default="event",
        help="event: one setpoint per bearing frame, stamped with its time "
        "(default; what the shim's lockstep waits for); periodic: "
        "rates.control_hz on the autopilot clock",
    )
    p.add_argument(
        "--controller", choices=("sta", "pd"), help="formation controller (default: the scenario's)"
    )
    p.add_argument(
        "--clock",
        choices=("utc", "sim"),
        default="utc",
        help="the fleet clock on which bearing frames and `start` are stamped: utc = this "
        "computer's system clock, synchronised across the fleet (NTP/PTP/GPS; default); sim = "
        "a lockstep simulation's clock, which every simulated autopilot shares "
        "(sitl-shim --lockstep)",
    )
    p.add_argument(
        "--autopilot-sysid",
        type=int,
        metavar="N",
        help="MAVLink system id of this vehicle's autopilot (default: the agent id). Only its "
        "messages are read; every other sender is dropped and counted",
    )
    p.add_argument(
        "--record",
        type=Path,
        metavar="PATH",
        help="flight record NPZ (rewritten atomically every 10 s and on exit)",
    )
    p.add_argument(
        "--takeoff",
        action="store_true",
        help="arm and take off (NAV_TAKEOFF) before switching to OFFBOARD",
    )
    p.add_argument(
        "--exit-action",
        choices=("hold", "land"),
        default="hold",
        help="mode requested and confirmed on SIGTERM/SIGINT (default %(default)s)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field (repeatable), e.g. --set fleet=f2 or "
        "--set companion.hold_after_s=1.0",
    )
    p.add_argument(
        "--armed-at-start",
        choices=("join", "wait"),
        default="join",
        help="a vehicle already armed when the companion starts: join (fly it through the "
        "usual steps to ready; default, for simulators that spawn airborne) or wait for a "
        "fleet start (phase external; what a restart on a flying vehicle needs: the systemd "
        "unit sets it)",
    )
    p.add_argument(
        "--mavlink-key",
        type=Path,
        metavar="FILE",
        default=os.environ.get("FORMATION_MAVLINK_KEY") or None,
        help="sign every MAVLink message with this 32-byte key (64 hex characters; "
        "`fleet secrets` makes them; env FORMATION_MAVLINK_KEY); the autopilot must hold "
        "the same key",
    )
    p.add_argument(
        "--mavlink-timestamp",
        type=Path,
        metavar="FILE",
        default=os.environ.get("FORMATION_MAVLINK_TIMESTAMP") or None,
        help="where the signing timestamp persists across restarts (default: FILE.timestamp "
        "beside the key; it must be writable)",
    )
    p.add_argument(
        "--status-file",
        type=Path,
        metavar="PATH",
        default=os.environ.get("FORMATION_STATUS_FILE") or None,
        help="write the status JSON here about once a second, for a healthcheck "
        "(python -m companion.health PATH; default: env FORMATION_STATUS_FILE)",
    )
    p.add_argument(
        "--keep-streams",
        action="store_true",
        help="leave the autopilot's telemetry rates alone (default: once its heartbeat is seen, "
        "ask it with MAV_CMD_SET_MESSAGE_INTERVAL to stop the streams the companion does not "
        "read, as PX4 honours on the link that asks: companion.streams)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


@dataclass(frozen=True)
class CompanionLaunch:
    """One companion as its command line asks for it: what ``run_companion`` takes."""

    sc: Scenario
    cfg: CompanionConfig
    mavlink_url: str
    broker: BrokerSpec
    record: Path | None
    signing: tuple[MavlinkSigning, TimestampFile] | None
    status_file: Path | None
    verbose: bool


def parse_companion(argv: Sequence[str] | None = None) -> CompanionLaunch:
    """The command line → a ``CompanionLaunch`` (``ConfigError`` on a usage or configuration
    error; argparse's own errors exit 2). ``companion`` and ``companion-host`` (several
    companions in one simulation process) both start companions through this."""
    args = build_parser().parse_args(argv)
    sc = load_scenario(args.scenario, args.set)
    cfg = companion_config(
        sc,
        args.agent_id,
        drive=args.drive,
        controller=args.controller,
        takeoff=args.takeoff,
        exit_action=args.exit_action,
        clock=args.clock,
        autopilot_sysid=args.autopilot_sysid,
        join_armed=args.armed_at_start == "join",
        request_streams=not args.keep_streams,
    )
    url = args.mavlink or f"udpin://127.0.0.1:{14540 + args.agent_id - 1}"
    try:
        parse_link_url(url)
    except ValueError as exc:
        raise ConfigError("--mavlink", str(exc)) from None
    broker = broker_from_args(args)
    broker.ssl_context()  # a bad certificate file is a usage error, now
    if args.mqtt_credentials is not None and credentials_too_open(args.mqtt_credentials):
        logging.getLogger("companion").warning(
            "%s is readable by other users: chmod 600 it", args.mqtt_credentials
        )
    signing = None
    if args.mavlink_key is not None:
        if key_too_open(args.mavlink_key):
            logging.getLogger("companion").warning(
                "%s is readable by other users: chmod 600 it", args.mavlink_key
            )
        signing = open_signing(args.mavlink_key, args.mavlink_timestamp)
    elif args.mavlink_timestamp is not None:
        raise ConfigError("--mavlink-timestamp", "needs --mavlink-key")
    return CompanionLaunch(
        sc, cfg, url, broker, args.record, signing, args.status_file, bool(args.verbose)
    )


def main(argv: Sequence[str] | None = None) -> int:
    args, _ = build_parser().parse_known_args(argv)  # --id and -v for the log format
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format=f"%(asctime)s companion[{args.agent_id}] %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        launch = parse_companion(argv)
    except ConfigError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(
            run_companion(
                launch.sc,
                launch.cfg,
                launch.mavlink_url,
                launch.broker,
                launch.record,
                launch.signing,
                launch.status_file,
            )
        )
    except LinkError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 1


if __name__ == "__main__":
    sys.exit(main())
