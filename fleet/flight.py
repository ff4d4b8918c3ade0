"""One flight of one controller through the full stack (the asyncio shell around
``fleet.launch_core.LaunchCore``): the shim, one companion per vehicle, start, fly, hold, stop.

``fly_once(Flight(...), FlightOptions(...))``:

1. ``sitl-shim`` (lockstep by default) recording ``OUT/<ctrl>/truth.npz`` on a free block of
   MAVLink UDP ports (or ``Flight.base_port``),
2. one ``companion`` per vehicle recording ``OUT/<ctrl>/companion-<id>.npz``, all at once
   (``FlightOptions.stagger`` False: Mosquitto) or one at a time, each after the previous
   child's first MQTT message (the embedded amqtt broker),
3. the core decides (ready → start → progress → hold); crashes and a lost broker are fed to it,
4. finally (always): SIGTERM the companions, then the shim (it flushes its record); SIGKILL
   after ``Timeouts``. Logs go to ``OUT/<ctrl>/logs/<name>.log``; ``OUT/<ctrl>/run.json`` says
   what happened (``FlightOutcome``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from companion.record import consolidate_record
from fleet.broker import BrokerAddress
from fleet.launch_core import Finish, LaunchCore, Publish, Say, Timeouts
from fleet.outcome import FlightStatus, flight_status
from fleet.procs import Crash, Supervisor, describe_exit
from fleet.px4 import FileLock, Px4StartError
from formation.errors import ConfigError
from formation.mqtt import no_delay
from formation.scenario import Scenario


def _console(name: str, module: str) -> list[str]:
    """The command for one of our console scripts: the venv's script if present, else python."""
    exe = Path(sys.executable).parent / name
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main())"]


@dataclass
class RunPaths:
    root: Path
    controller: str

    @property
    def dir(self) -> Path:
        return self.root / self.controller

    @property
    def logs(self) -> Path:
        return self.dir / "logs"

    @property
    def truth(self) -> Path:
        return self.dir / "truth.npz"

    def companion(self, vid: int) -> Path:
        return self.dir / f"companion-{vid}.npz"

    @property
    def run_json(self) -> Path:
        return self.dir / "run.json"


@dataclass
class FlightOutcome:
    controller: str
    ok: bool
    reason: str
    t0_s: float | None
    last_sim_t_s: float | None
    wall_s: float
    crashes: list[Crash] = field(default_factory=list)
    exit_codes: dict[str, int] = field(default_factory=dict)
    shim_timeouts: int = 0
    problems: list[str] = field(default_factory=list)
    duration_s: float | None = None

    def status(self) -> FlightStatus:
        """How it ended, from the last shim time seen (the report uses the ground truth)."""
        flown = None
        if self.t0_s is not None and self.last_sim_t_s is not None:
            flown = self.last_sim_t_s - self.t0_s
            flown = flown if flown >= 0 else None
        return flight_status(self.to_dict(), flown, self.duration_s or 0.0)

    def summary_line(self) -> str:
        """E.g. "ok: flight time 10 s reached", "FAILED: interrupted at t = 13.8 s of 100 s"."""
        st = self.status()
        what = self.reason if st.complete or self.duration_s is None else st.text()
        return f"{'ok' if self.ok else 'FAILED'}: {what}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "v": 1,
            "controller": self.controller,
            "ok": self.ok,
            "reason": self.reason,
            "t0_s": self.t0_s,
            "duration_s": self.duration_s,
            "last_sim_t_s": self.last_sim_t_s,
            "wall_s": round(self.wall_s, 3),
            "lockstep_timeouts": self.shim_timeouts,
            "exit_codes": self.exit_codes,
            "crashes": [c.describe() for c in self.crashes],
            "problems": self.problems,
        }


@dataclass(frozen=True)
class Programs:
    """The command prefixes of the children (tests substitute stand-ins)."""

    shim: tuple[str, ...] = ()
    companion: tuple[str, ...] = ()
    companion_host: tuple[str, ...] = ()  # several companions per process (simulation only)

    @staticmethod
    def default() -> Programs:
        return Programs(
            tuple(_console("sitl-shim", "sitl_shim.cli")),
            tuple(_console("companion", "companion.cli")),
            tuple(_console("companion-host", "companion.host")),
        )


def shim_argv(
    scenario_path: Path,
    broker: BrokerAddress,
    paths: RunPaths,
    lockstep: bool,
    extra: Sequence[str] = (),
    prog: Sequence[str] = (),
) -> list[str]:
    prog = prog or _console("sitl-shim", "sitl_shim.cli")
    return [
        *prog,
        str(scenario_path),
        "--broker",
        broker.url,
        "--record",
        str(paths.truth),
        "--lockstep" if lockstep else "--realtime",
        *extra,
    ]


def companion_argv(
    vid: int,
    scenario_path: Path,
    broker: BrokerAddress,
    paths: RunPaths,
    extra: Sequence[str] = (),
    prog: Sequence[str] = (),
) -> list[str]:
    prog = prog or _console("companion", "companion.cli")
    return [*prog, *companion_args(vid, scenario_path, broker, paths, extra)]


def host_argv(groups: Sequence[Sequence[str]], prog: Sequence[str] = ()) -> list[str]:
    """``companion-host -- ARGS -- ARGS ...``: one group of ``companion`` arguments each
    (``companion_args``), run as companions in one process (``companion.host``)."""
    prog = prog or _console("companion-host", "companion.host")
    return [*prog, *(a for g in groups for a in ("--", *g))]


def process_groups(ids: Sequence[int], per_process: int) -> list[list[int]]:
    """The vehicles of each companion process, in id order: one each (``per_process`` 1, what
    a vehicle runs), else up to ``per_process`` together (``companion-host``), the processes
    as even as possible (30 by 16: 15 + 15, not 16 + 14)."""
    if per_process < 1:
        raise ValueError(f"per_process: must be >= 1, got {per_process}")
    n = len(ids)
    k = -(-n // per_process)  # processes
    sizes = [n // k + (1 if j < n % k else 0) for j in range(k)]
    out, at = [], 0
    for size in sizes:
        out.append(list(ids[at : at + size]))
        at += size
    return out


def process_name(group: Sequence[int], hosted: bool) -> str:
    """``companion-3`` (its own process), ``companions-1-15`` (a ``companion-host``)."""
    if not hosted:
        return f"companion-{group[0]}"
    return f"companions-{group[0]}-{group[-1]}" if len(group) > 1 else f"companions-{group[0]}"


def companion_args(
    vid: int,
    scenario_path: Path,
    broker: BrokerAddress,
    paths: RunPaths,
    extra: Sequence[str] = (),
) -> list[str]:
    """The ``companion`` arguments of vehicle ``vid`` in a flight."""
    return [
        "--id",
        str(vid),
        "--scenario",
        str(scenario_path),
        "--broker",
        broker.url,
        "--record",
        str(paths.companion(vid)),
        "--controller",
        paths.controller,
        "--clock",
        "sim",  # the shim's clock: every shim vehicle's time_boot_ms, and the frames' stamps
        *extra,
    ]


PX4_BASE_PORT = 14540  # PX4 SITL: instance i streams from 14580+i to 14540+i (14549 above 9)
MAVLINK_BASE_PORT = 24540  # ours by default: never PX4's block unless asked (--base-port)
SHIM_LOCAL_OFFSET = 40
QUIET_LISTEN_S = 0.3  # a block must be silent this long: no PX4 or shim already streams there


def first_busy_port(ports: Sequence[int], host: str = "127.0.0.1") -> int | None:
    """The first of ``ports`` that cannot be bound on ``host`` (UDP), None if all are free."""
    import socket

    socks = []
    try:
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            try:
                s.bind((host, p))
            except OSError:
                return p
    finally:
        for s in socks:
            s.close()
    return None


def udp_ports_free(ports: Sequence[int], host: str = "127.0.0.1") -> bool:
    return first_busy_port(ports, host) is None


def first_noisy_port(
    ports: Sequence[int], listen_s: float = QUIET_LISTEN_S, host: str = "127.0.0.1"
) -> tuple[int, tuple[str, int]] | None:
    """(port, sender) of the first datagram that arrives on any of ``ports`` within
    ``listen_s`` (an autopilot already streams there: PX4 SITL sends to its remote port without
    waiting for a peer), or None when the block is silent. Ports that cannot be bound count as
    busy elsewhere (``first_busy_port``), not here."""
    import select
    import socket
    import time

    socks: list[socket.socket] = []
    try:
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            try:
                s.bind((host, p))
            except OSError:
                continue
            s.setblocking(False)
        deadline = time.monotonic() + listen_s
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select(socks, [], [], left)
            for s in ready:
                try:
                    _, addr = s.recvfrom(65535)
                except OSError:
                    continue
                return int(s.getsockname()[1]), addr
    finally:
        for s in socks:
            s.close()
    return None


def shim_local_offset(ids: Sequence[int]) -> int:
    """Where the shim's vehicle ports start above the base: 40 as PX4 SITL up to 40 vehicles,
    above the companions' block beyond (``sitl_shim.server.local_offset``)."""
    return max(SHIM_LOCAL_OFFSET, max(ids))


def mavlink_ports(base: int, ids: Sequence[int]) -> list[int]:
    """Every UDP port a flight uses: base+i (companions) and base+40+i (shim), i = id − 1
    (past 40 vehicles the shim's block moves up: ``shim_local_offset``)."""
    inst = [i - 1 for i in ids]
    off = shim_local_offset(ids)
    return [base + i for i in inst] + [base + off + i for i in inst]


def find_base_port(
    ids: Sequence[int], start: int = MAVLINK_BASE_PORT, step: int = 100, tries: int = 200
) -> int:
    """The first base port from ``start`` (24540, away from PX4 SITL's 14540 block) whose whole
    block is free and silent, so that a flight never talks to another shim or a PX4 on this
    machine."""
    for k in range(tries):
        base = start + k * step
        ports = mavlink_ports(base, ids)
        if max(ports) > 65535:
            break
        if udp_ports_free(ports) and first_noisy_port(ports) is None:
            return base
    raise ConfigError("--base-port", f"no free block of UDP ports found from {start}")


#: held by the `fleet run` that is choosing a free UDP block, until its processes have bound it
PORT_LOCK_NAME = "bearing-formation-udp-ports.lock"
PORT_LOCK_WAIT_S = 30.0  # for another run to bind its block; then choose without the lock
PORT_BIND_WAIT_S = 15.0  # for our own shim and companions to bind theirs


class PortChoiceLock:
    """Serialises the choice of a free UDP block between the `fleet run`s of one machine.

    ``find_base_port`` sees a block as free until the flight's shim and companions have bound
    it, seconds later, so two runs started together chose the same block and one of them
    crashed ("Address already in use"). A run holds this lock (``flock`` on a file in the
    temporary directory: released by the kernel if the process dies) from its choice until its
    ports are bound, so the next run's choice sees them taken. Waiting is async (the caller's
    broker session keeps running); after ``PORT_LOCK_WAIT_S`` the run goes on without it and
    says so.
    """

    def __init__(self, path: Path | None = None) -> None:
        import tempfile

        self.path = path or Path(tempfile.gettempdir()) / PORT_LOCK_NAME
        self._lock = FileLock(self.path)

    async def acquire(self, wait_s: float = PORT_LOCK_WAIT_S) -> bool:
        deadline = time.monotonic() + wait_s
        while not self._lock.try_acquire():
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.05)
        return True

    @property
    def held(self) -> bool:
        return self._lock.held

    def release(self) -> None:
        self._lock.release()


async def choose_block(
    ids: Sequence[int], lock: PortChoiceLock, say: Callable[[str], None]
) -> tuple[int, list[int]]:
    """The first free UDP block (``find_base_port``) and its ports, chosen under ``lock``,
    which the caller releases once its processes have bound them (``release_when_bound``)."""
    if not await lock.acquire():
        say(
            f"another fleet run held {lock.path} for {PORT_LOCK_WAIT_S:g} s: choosing a UDP "
            "block without it"
        )
    base = find_base_port(ids)
    return base, mavlink_ports(base, ids)


async def release_when_bound(
    lock: PortChoiceLock,
    ports: Sequence[int],
    gave_up: Callable[[], bool],
    timeout_s: float = PORT_BIND_WAIT_S,
) -> None:
    """Release ``lock`` once every port of the block is bound (by our shim and companions),
    ``gave_up()`` (a child crashed) or after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while ports and time.monotonic() < deadline and not gave_up():
        if first_free_port(ports) is None:
            break
        await asyncio.sleep(0.05)
    lock.release()


def first_free_port(ports: Sequence[int], host: str = "127.0.0.1") -> int | None:
    """The first of ``ports`` that nobody has bound on ``host`` (UDP), None if all are bound."""
    return next((p for p in ports if udp_ports_free([p], host)), None)


def check_base_port(base: int, ids: Sequence[int], host: str = "127.0.0.1") -> None:
    """Refuse a ``--base-port`` whose block is out of range or (partly) taken, naming the port
    and the way out (ConfigError on ``--base-port``)."""
    inst = [i - 1 for i in ids]
    comp = f"{base + min(inst)}..{base + max(inst)}"
    off = shim_local_offset(ids)
    shim = f"{base + off + min(inst)}..{base + off + max(inst)}"
    need = f"a flight with --base-port {base} uses UDP {comp} (companions) and {shim} (shim)"
    ports = mavlink_ports(base, ids)
    if base < 1024 or max(ports) > 65535:
        raise ConfigError("--base-port", f"{need}: out of 1024..65535")
    busy = first_busy_port(ports, host)
    if busy is not None:
        raise ConfigError(
            "--base-port",
            f"UDP port {busy} ({host}) is already in use; {need}. Another sitl-shim or PX4 "
            f"SITL may be running on this machine: stop it, choose another block (e.g. "
            f"--base-port {base + 100}), or leave --base-port out to use the next free block.",
        )
    noisy = first_noisy_port(ports, host=host)
    if noisy is not None:
        port, sender = noisy
        raise ConfigError(
            "--base-port",
            f"traffic is already arriving on UDP port {port} (from {sender[0]}:{sender[1]}); "
            f"{need}. A PX4 SITL or another shim streams there: a flight on this block would "
            "talk to it. Choose another block, or leave --base-port out.",
        )


STAGGER_TIMEOUT_S = 5.0  # wait for a child's first MQTT message before starting the next
PX4_START_DELAY_S = 3.0  # t0 = the truth tracker's latest UTC time + this, on real-PX4 runs


def expected_stop(rc: int) -> bool:
    return rc in (0, -signal.SIGTERM, -signal.SIGINT, 128 + signal.SIGTERM, 130)


async def _clear_retained(client: Any, sc: Scenario) -> None:
    for vid in sc.ids:
        await client.publish(f"swarm/{sc.fleet}/{vid}/status", b"", qos=1, retain=True)


@dataclass(frozen=True)
class Flight:
    """What to fly: one controller's flight of a scenario (the scenario file is what every child
    reads, ``paths.controller`` the controller it flies)."""

    sc: Scenario
    scenario_path: Path
    paths: RunPaths
    broker: BrokerAddress
    duration_s: float  # flight time after t0 [s]
    lockstep: bool = True
    base_port: int | None = None  # MAVLink UDP base port; None: the first free block
    px4_dir: Path | None = None  # fly real PX4 SITL+SIH instances from this build (else shim)
    hold_before_start_s: float = 0.0  # every vehicle holds its initial position this long first
    px4_boot_stagger_s: float = 0.0  # boot the PX4 instances this far apart (the fleet clock test)
    start_at_s: float | None = None  # the earliest t0 on the sim clock (lockstep: reproducible)


@dataclass(frozen=True)
class FlightOptions:
    """How to fly it: bounds, extra child arguments, the child programs (tests substitute
    stand-ins)."""

    timeouts: Timeouts = field(default_factory=Timeouts)
    shim_extra: tuple[str, ...] = ()
    companion_extra: tuple[str, ...] = ()
    companion_extra_of: Mapping[int, tuple[str, ...]] = field(default_factory=dict)  # by id
    programs: Programs | None = None  # None: Programs.default()
    # simulation only: up to this many companions share one process (``companion-host``); 1 =
    # one ``companion`` process per vehicle, as on the vehicles (default)
    companions_per_process: int = 1
    # start the shim and the companions one at a time, each after the previous one's first
    # MQTT message (the embedded amqtt broker can drop a session whose connection overlaps
    # another client's subscribe); False: all at once (Mosquitto: `fleet run` sets it)
    stagger: bool = True


async def fly_once(
    flight: Flight,
    options: FlightOptions = FlightOptions(),
    *,
    stop_event: asyncio.Event | None = None,
    log: Callable[[str], None] | None = None,
) -> FlightOutcome:
    """One flight of one controller: shim + companions, start, fly, hold, stop. Never leaves a
    child running (finally block). ``stop_event`` set: interrupt (hold, then stop); ``log``
    receives the progress lines (default: stderr)."""
    import aiomqtt

    sc, paths, broker = flight.sc, flight.paths, flight.broker
    scenario_path, lockstep, duration_s = flight.scenario_path, flight.lockstep, flight.duration_s
    timeouts, base_port = options.timeouts, flight.base_port
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    progs = options.programs or Programs.default()
    paths.logs.mkdir(parents=True, exist_ok=True)
    wall0 = time.monotonic()
    core = LaunchCore(
        sc,
        duration_s,
        timeouts,
        now_s=wall0,
        hold_before_start_s=flight.hold_before_start_s,
        start_at_s=flight.start_at_s,
    )
    sup = Supervisor()
    problems: list[str] = []
    crashes: list[Crash] = []
    exit_codes: dict[str, int] = {}
    companions: list[str] = []  # the companion processes' names, as started
    px4s: dict[int, Any] = {}
    port_lock = PortChoiceLock()
    try:
        if flight.px4_dir is not None:  # the autopilots first: they boot for ~5-10 s
            say(f"[{paths.controller}] starting {sc.n} PX4 SITL+SIH instances ...")
            px4s.update(
                await start_px4_fleet(
                    sc,
                    flight.px4_dir,
                    paths,
                    stop_event,
                    stagger_s=flight.px4_boot_stagger_s,
                    wait_ready=sc.mocap is None,
                )
            )
            core = LaunchCore(
                sc,
                duration_s,
                timeouts,
                now_s=time.monotonic(),
                hold_before_start_s=flight.hold_before_start_s,
                # the truth tracker's status comes at 2 Hz over a loaded broker: a t0 3 s ahead of
                # its latest time stays in the future for every companion (1 s was 0.14 s late
                # under a load of 10 on 2 cores)
                start_delay_s=PX4_START_DELAY_S,
            )
        ident = f"fleet-launcher-{paths.controller}-{id(core)}"
        async with aiomqtt.Client(**broker.client_kwargs(), identifier=ident) as client:
            no_delay(client)  # commands leave at once (formation.mqtt.no_delay)
            # a previous flight's retained statuses must not count as "ready": clear them first
            await _clear_retained(client, sc)
            await client.subscribe(f"swarm/{sc.fleet}/+/status", qos=1)
            await client.subscribe(f"swarm/{sc.fleet}/+/cmd/ack", qos=1)
            await client.subscribe(f"swarm/{sc.fleet}/shim/status", qos=0)

            async def reader() -> None:
                async for m in client.messages:
                    payload = m.payload if isinstance(m.payload, bytes | bytearray) else b""
                    core.on_message(str(m.topic), bytes(payload), time.monotonic())

            rtask = asyncio.create_task(reader())

            async def until(cond: Any, timeout_s: float) -> bool:
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    late = time.monotonic() - wall0 > timeouts.ready_s  # the core gives up
                    if (
                        cond()
                        or late
                        or rtask.done()
                        or (stop_event is not None and stop_event.is_set())
                    ):
                        return bool(cond())
                    await asyncio.sleep(0.02)
                return bool(cond())

            links: dict[int, list[str]] = {}
            block: list[int] = []  # the UDP ports our processes bind, for the port lock
            if flight.px4_dir is None:
                if base_port is None:
                    base, block = await choose_block(
                        sc.ids, port_lock, lambda t: say(f"[{paths.controller}] {t}")
                    )
                else:
                    base = base_port
                shim_args = [*options.shim_extra, "--base-port", str(base)]
                if lockstep and flight.start_at_s is not None:  # disturbances on flight time
                    shim_args += ["--flight-epoch", f"{flight.start_at_s:g}"]
                links = {v: ["--mavlink", f"udpin://127.0.0.1:{base + v - 1}"] for v in sc.ids}
                what = f"MAVLink base port {base}"
            else:
                shim_args = [
                    *options.shim_extra,
                    "--px4-instances",
                    ",".join(f"{v}:{p.n}" for v, p in px4s.items()),
                ]
                links = {v: px4_companion_args(p) for v, p in px4s.items()}
                what = "PX4 " + ", ".join(f"{v}:{p.n} (pid {p.pid})" for v, p in px4s.items())
            shim = sup.spawn(
                "shim",
                shim_argv(scenario_path, broker, paths, lockstep, shim_args, progs.shim),
                paths.logs / "shim.log",
            )
            say(f"[{paths.controller}] shim pid {shim.pid} ({what}), log {shim.log_path}")
            if px4s and sc.mocap is not None:  # EKF2 aligns once the shim's vision comes
                await wait_px4_ready(px4s)
                say(f"[{paths.controller}] {len(px4s)} PX4s ready on motion capture")
            # one client connecting at a time: amqtt 0.12 can drop a session whose connection
            # overlaps another client's subscribe ("dictionary changed size during iteration")
            if options.stagger:
                await until(
                    lambda: core.shim_t_s is not None or shim.returncode is not None,
                    STAGGER_TIMEOUT_S,
                )
            comp_extra = list(options.companion_extra)
            hosted = options.companions_per_process > 1
            for group in process_groups(sc.ids, options.companions_per_process):
                name = process_name(group, hosted)
                argvs = [
                    companion_args(
                        vid,
                        scenario_path,
                        broker,
                        paths,
                        [*links[vid], *options.companion_extra_of.get(vid, ()), *comp_extra],
                    )
                    for vid in group
                ]
                if hosted:
                    argv = host_argv(argvs, progs.companion_host)
                else:
                    prog = progs.companion or _console("companion", "companion.cli")
                    argv = [*prog, *argvs[0]]
                child = sup.spawn(name, argv, paths.logs / f"{name}.log")
                companions.append(name)
                if not options.stagger:
                    continue
                await until(
                    lambda g=group, c=child: (
                        all(core.vehicles[v].state != "unknown" for v in g)
                        or c.returncode is not None
                    ),
                    STAGGER_TIMEOUT_S * len(group),
                )
            # the next run may choose once our block is bound (or a child crashed)
            await release_when_bound(port_lock, block, lambda: bool(sup.crashed()))
            k = len(companions)
            what = f" in {k} process{'es' if k > 1 else ''}" if k != sc.n else ""
            say(f"[{paths.controller}] {sc.n} companions started{what}; waiting for 'ready'")

            try:
                while core.finish is None:
                    now = time.monotonic()
                    if stop_event is not None and stop_event.is_set():
                        core.interrupt("interrupted")
                    new = [c for c in sup.crashed() if c.name not in {x.name for x in crashes}]
                    for c in new:
                        crashes.append(c)
                        say(f"[{paths.controller}] CRASH: {c.describe()}")
                        core.fail(f"{c.name} {describe_exit(c.returncode)}")
                        sup.get(c.name).stopping = True  # reported once
                    if rtask.done():
                        exc = rtask.exception()
                        core.fail(f"lost the broker: {exc}")
                        # no more messages can arrive: finish without waiting for acks
                        core.timeouts = Timeouts(
                            0, 0, 0, 0, timeouts.stop_companions_s, timeouts.stop_shim_s
                        )
                    for act in core.tick(now):
                        if isinstance(act, Say):
                            say(f"[{paths.controller}] {act.text}")
                        elif isinstance(act, Publish) and not rtask.done():
                            with contextlib.suppress(aiomqtt.MqttError):
                                await client.publish(
                                    act.topic, json.dumps(act.payload), qos=1, retain=act.retain
                                )
                    await asyncio.sleep(0.05)
            finally:
                rtask.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await rtask
    except aiomqtt.MqttError as exc:
        core.fail(f"broker {broker.url}: {exc}")
        problems.append(f"MQTT: {exc}")
    except Px4StartError as exc:
        core.fail(f"PX4 did not start: {exc}")
        problems.append(f"PX4: {exc}")
        say(f"[{paths.controller}] PX4 did not start: {exc}")
    finally:
        port_lock.release()  # idempotent: normally released once the block was bound
        # companions first (they request Hold and confirm it while the shim still runs),
        # then the shim (SIGTERM: it writes its record)
        exit_codes.update(
            sup.stop(
                [c for c in companions if _known(sup, c)], timeout_s=timeouts.stop_companions_s
            )
        )
        exit_codes.update(
            sup.stop([c for c in ("shim",) if _known(sup, c)], timeout_s=timeouts.stop_shim_s)
        )
        exit_codes.update(sup.stop_all(timeout_s=3.0))
        for vid, p in px4s.items():  # last: every PX4 we started, by its PID
            rc = await asyncio.to_thread(p.stop)
            if rc is not None:
                exit_codes[f"px4-{vid}"] = rc
    for name, rc in exit_codes.items():
        if not expected_stop(rc) and name not in {c.name for c in crashes}:
            problems.append(f"{name} ended with {describe_exit(rc)}")
    for vid in sc.ids:  # a companion that did not exit cleanly left its record in segments
        with contextlib.suppress(OSError, ValueError, KeyError):
            if consolidate_record(paths.companion(vid)):
                say(f"[{paths.controller}] companion {vid}: record joined from its segments")
    if not paths.truth.exists():
        problems.append(f"no ground truth written at {paths.truth}")
    fin = core.finish or Finish(False, core._failure or "aborted")
    ok = fin.ok and not crashes and not any("no ground truth" in p for p in problems)
    out = FlightOutcome(
        paths.controller,
        ok,
        fin.reason,
        core.t0_s,
        core.shim_t_s,
        time.monotonic() - wall0,
        crashes,
        exit_codes,
        core.shim_timeouts,
        problems,
        duration_s,
    )
    paths.run_json.write_text(json.dumps(out.to_dict(), indent=2) + "\n")
    return out


async def start_px4_fleet(
    sc: Scenario,
    px4_dir: Path,
    paths: RunPaths,
    stop_event: asyncio.Event | None = None,
    stagger_s: float = 0.0,
    wait_ready: bool = True,
) -> dict[int, Any]:
    """One real PX4 SITL+SIH instance per agent, each booted below its initial position (home
    offset from the scenario's origin), with the scenario's ``px4_params``; on free instance
    numbers and ports. Returns them ready ("Ready for takeoff"; ``wait_ready`` False: booted,
    for PX4s that get ready only once the shim feeds them motion capture); on any failure every
    one started is stopped before the error propagates."""
    from fleet.px4 import DEFAULT_ORIGIN, FLEET_PARAMS, Px4Sih, home_of

    o = sc.origin
    origin = (o.lat_deg, o.lon_deg, o.alt_m) if o is not None else DEFAULT_ORIGIN
    started: dict[int, Any] = {}
    try:
        for a in sc.agents:
            x, y, _ = a.initial_m
            p = Px4Sih(
                px4_dir=px4_dir,
                home=home_of(origin, x, y),  # type: ignore[arg-type]
                params={**FLEET_PARAMS, **sc.px4_params},
                workdir=paths.dir / f"px4-{a.id}",
                keep_workdir=True,
                ready_timeout_s=None,
            )
            if started and stagger_s > 0:  # separate boot clocks, seconds apart
                await asyncio.sleep(stagger_s)
            p.start()
            started[a.id] = p
        await wait_px4_ready(started, None if wait_ready else BOOTED_LINE)
        return started
    except BaseException:
        for p in started.values():
            await asyncio.to_thread(p.stop)
        raise


BOOTED_LINE = "Startup script returned successfully"


async def wait_px4_ready(px4s: dict[int, Any], line: str | None = None) -> None:
    """Until every PX4 of ``px4s`` printed ``line`` (default: "Ready for takeoff"; 90 s each,
    else ``Px4StartError``)."""
    from fleet.px4 import READY_LINE

    want = READY_LINE if line is None else line
    await asyncio.gather(*(asyncio.to_thread(p.wait_console, want, 90.0) for p in px4s.values()))


def px4_companion_args(p: Any) -> list[str]:
    """How a companion reaches PX4 instance ``p``: it sends first to PX4's onboard port
    14580+N (PX4 then streams only to it; above instance 9 PX4's own remote port is the
    shared 14549), locks onto sysid N+1, takes off and flies on the UTC fleet clock. It asks
    PX4 for only the telemetry it reads, as on a vehicle (``fleet run --keep-streams``: leave
    PX4's ~340 messages a second)."""
    return [
        "--mavlink",
        f"udpout://127.0.0.1:{p.ports.onboard_local}",
        "--autopilot-sysid",
        str(p.ports.sysid),
        "--clock",
        "utc",
        "--takeoff",
    ]


def _known(sup: Supervisor, name: str) -> bool:
    return any(c.name == name for c in sup.children)


def write_effective_scenario(sc: Scenario, out_dir: Path) -> Path:
    """The scenario as flown (overrides applied) → OUT/scenario.yaml, given to every child."""
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / "scenario.yaml"
    p.write_text(
        "# the scenario as flown by `fleet run` (overrides applied)\n"
        + yaml.safe_dump(dict(sc.raw), sort_keys=False)
    )
    return p
