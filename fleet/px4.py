"""Start and stop real PX4 v1.16 SITL+SIH instances from tests and tools, and talk to them.

Dependency-free (stdlib + pymavlink). Two parts:

- ``Px4Sih``: a context manager that claims a free instance number (its port block checked
  free, a lock file held so concurrent users of this module never collide), starts
  ``px4-sih -i N -w WORKDIR`` with a fresh work dir and the given environment (home,
  ``PX4_PARAM_*``),
  waits for "Ready for takeoff!" in PX4's console output, and stops PX4 by its PID (SIGTERM,
  then SIGKILL) on exit.
- ``Px4Link``: one UDP MAVLink 2 endpoint (pymavlink as a codec, our own sequence numbers)
  that either sends to a PX4 port ("udpout": PX4 answers the first peer that writes to it) or
  binds a port PX4 sends to (the SIH truth link). Every received message is stamped with the
  host's monotonic clock.

Example::

    from fleet.px4 import Px4Sih, Px4Link
    with Px4Sih(params={"COM_OF_LOSS_T": 1.0}) as px4:
        link = px4.onboard_link()
        hb = link.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout_s=5.0)

Port block of instance N (as measured on this build, see docs/px4-observations.md):

    PX4 binds 127.0.0.1: 14580+N (onboard), 18570+N (GCS), 14280+N (payload), 13030+N
    (gimbal), 19450+N (SIH display); PX4 sends to 14540+N (14549 for N > 9), 14550, 14030+N,
    13280+N, 19410+N.

Note that 19410+N is instance N-40's SIH display port; ``Px4Sih`` checks both ends.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mav2

READY_LINE = "Ready for takeoff"
LOCALHOST = "127.0.0.1"


def default_px4_dir() -> Path:
    """``$PX4_SIH_DIR``, else ``../shared/px4`` beside the repository (or beside the folder of
    git worktrees it is in): the PX4 SITL build folder with ``px4-sih``, ``bin/px4``, ``etc/``."""
    env = os.environ.get("PX4_SIH_DIR")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[1]
    for cand in (repo.parent / "shared" / "px4", repo.parent.parent / "shared" / "px4"):
        if (cand / "px4-sih").exists():
            return cand
    return repo.parent / "shared" / "px4"


@dataclass(frozen=True)
class Px4Ports:
    """UDP ports of PX4 SITL instance ``n`` (local = PX4 binds, remote = PX4 sends to)."""

    n: int

    @property
    def sysid(self) -> int:
        return self.n + 1

    @property
    def onboard_local(self) -> int:
        return 14580 + self.n

    @property
    def onboard_remote(self) -> int:
        return 14540 + self.n if self.n <= 9 else 14549

    @property
    def gcs_local(self) -> int:
        return 18570 + self.n

    @property
    def payload_local(self) -> int:
        return 14280 + self.n

    @property
    def gimbal_local(self) -> int:
        return 13030 + self.n

    @property
    def sih_local(self) -> int:
        return 19450 + self.n

    @property
    def sih_remote(self) -> int:
        return 19410 + self.n

    def px4_binds(self) -> tuple[int, ...]:
        return (
            self.onboard_local,
            self.gcs_local,
            self.payload_local,
            self.gimbal_local,
            self.sih_local,
        )


def udp_port_free(port: int, host: str = LOCALHOST) -> bool:
    """True if a UDP socket could bind ``host:port`` a moment ago (no SO_REUSEADDR)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def px4_socket_live(n: int) -> bool:
    """True if a PX4 process serves ``/tmp/px4-sock-N``. PX4 leaves the file behind when it
    exits, so existence alone means nothing: a stale file refuses connections."""
    path = f"/tmp/px4-sock-{n}"
    if not os.path.exists(path):
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        try:
            s.connect(path)
        except OSError:
            return False
    return True


def instance_busy(n: int, extra_ports: Iterable[int] = (), check_remote: bool = True) -> str:
    """Why instance ``n`` cannot be used now ("" if it can): see ``instance_free``."""
    p = Px4Ports(n)
    if px4_socket_live(n):
        return f"a PX4 serves /tmp/px4-sock-{n}"
    ports = [*p.px4_binds(), p.sih_remote, *extra_ports]
    if check_remote:
        ports.append(p.onboard_remote)
    busy = [q for q in ports if not udp_port_free(q)]
    return f"UDP {busy} in use" if busy else ""


def instance_free(n: int, extra_ports: Iterable[int] = (), check_remote: bool = True) -> bool:
    """No live PX4 on instance ``n`` and every port of its block (plus ``extra_ports``) free.

    ``check_remote``: also require that nobody listens on the port PX4's onboard link streams
    to from boot (14540+N, or 14549 shared by every N > 9): a process there that answers the
    sender (any ``udpin`` companion) becomes PX4's onboard partner for good and locks us out."""
    return not instance_busy(n, extra_ports, check_remote)


class FileLock:
    """An exclusive, non-blocking flock on ``path`` (created if missing); the kernel releases it
    when the process dies. ``release`` is idempotent."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def try_acquire(self) -> bool:
        fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES):
                return False
            raise
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def param_text(value: float | int | str) -> str:
    """A parameter value as ``param set`` takes it: a whole number without its ``.0`` (PX4
    parses an INT32 parameter as an integer, and scenario files read numbers as floats)."""
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


class _Claim(FileLock):
    """An exclusive flock on /tmp/px4sih-claim-N.lock, held while we own instance N."""

    def __init__(self, n: int) -> None:
        super().__init__(Path(tempfile.gettempdir()) / f"px4sih-claim-{n}.lock")
        self.n = n


class Px4StartError(RuntimeError):
    """PX4 did not come up (exited, or not ready within the timeout); carries its log tail."""


class Px4Sih:
    """One real PX4 SITL+SIH instance, alive inside ``with``.

    ``instance``: a fixed number, or None to pick the first free one in ``instances``.
    ``home``: (lat_deg, lon_deg, alt_m) → PX4_HOME_LAT/LON/ALT. ``params``: name → value, passed
    as ``PX4_PARAM_<name>``. ``workdir``: None for a fresh temporary folder (removed on exit
    unless ``keep_workdir``). ``ready_timeout_s``: how long to wait for "Ready for takeoff!"
    (None: do not wait). The console output goes to ``workdir/console.log``."""

    def __init__(
        self,
        instance: int | None = None,
        *,
        instances: Iterable[int] = (*range(40, 100), *range(10, 40), *range(10)),
        px4_dir: Path | str | None = None,
        home: tuple[float, float, float] | None = None,
        params: Mapping[str, float | int | str] | None = None,
        env: Mapping[str, str] | None = None,
        workdir: Path | str | None = None,
        keep_workdir: bool = False,
        ready_timeout_s: float | None = 60.0,
        extra_ports: Iterable[int] = (),
        check_remote: bool = True,
    ) -> None:
        self.px4_dir = Path(px4_dir) if px4_dir is not None else default_px4_dir()
        self._candidates = list(instances) if instance is None else [instance]
        self.home = home
        self.params = dict(params or {})
        self.extra_env = dict(env or {})
        self._workdir_arg = Path(workdir) if workdir is not None else None
        self.keep_workdir = keep_workdir
        self.ready_timeout_s = ready_timeout_s
        self.extra_ports = tuple(extra_ports)
        self.check_remote = check_remote
        self.n: int = -1
        self.workdir: Path | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self.t_start: float = math.nan  # host monotonic time of the start
        self.t_ready: float = math.nan
        self._claim: _Claim | None = None
        self._tmp_created = False
        self._log: Any = None

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def ports(self) -> Px4Ports:
        return Px4Ports(self.n)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    @property
    def console_path(self) -> Path:
        assert self.workdir is not None
        return self.workdir / "console.log"

    def __enter__(self) -> Px4Sih:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _pick(self) -> None:
        why: dict[int, str] = {}
        for n in self._candidates:
            claim = _Claim(n)
            if not claim.try_acquire():
                why[n] = "claimed by another user of px4sih"
                continue
            reason = instance_busy(n, self.extra_ports, self.check_remote)
            if not reason:
                self.n, self._claim = n, claim
                return
            why[n] = reason
            claim.release()
        sample = "; ".join(f"{n}: {r}" for n, r in list(why.items())[:3])
        raise Px4StartError(f"no free PX4 instance among {len(why)} candidates ({sample}, ...)")

    def environment(self) -> dict[str, str]:
        env = dict(os.environ)
        for k in [k for k in env if k.startswith("PX4_PARAM_")]:
            del env[k]
        if self.home is not None:
            lat, lon, alt = self.home
            env |= {"PX4_HOME_LAT": repr(lat), "PX4_HOME_LON": repr(lon), "PX4_HOME_ALT": repr(alt)}
        for name, value in self.params.items():
            env[f"PX4_PARAM_{name}"] = param_text(value)
        env |= self.extra_env
        return env

    def start(self) -> None:
        self._pick()
        try:
            if self._workdir_arg is None:
                self.workdir = Path(tempfile.mkdtemp(prefix=f"px4sih-{self.n}-"))
                self._tmp_created = True
            else:
                self.workdir = self._workdir_arg
                self.workdir.mkdir(parents=True, exist_ok=True)
            self._log = self.console_path.open("wb")
            self.t_start = time.monotonic()
            self.proc = subprocess.Popen(
                [str(self.px4_dir / "px4-sih"), "-i", str(self.n), "-w", str(self.workdir)],
                stdin=subprocess.DEVNULL,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                env=self.environment(),
                start_new_session=True,  # a Ctrl-C in the terminal is ours to forward, not PX4's
                preexec_fn=set_parent_death_signal,
            )
            if self.ready_timeout_s is not None:
                self.wait_console(READY_LINE, self.ready_timeout_s)
                self.t_ready = time.monotonic()
        except BaseException:
            self.stop()
            raise

    def console(self) -> str:
        try:
            return self.console_path.read_text(errors="replace")
        except (OSError, AssertionError):
            return ""

    def wait_console(self, text: str, timeout_s: float) -> float:
        """Wait until ``text`` appears in PX4's console output; returns the seconds waited."""
        t0 = time.monotonic()
        while True:
            if text in self.console():
                return time.monotonic() - t0
            if self.proc is not None and self.proc.poll() is not None:
                raise Px4StartError(
                    f"PX4 instance {self.n} exited ({self.proc.returncode}) before {text!r}:\n"
                    + self.console()[-2000:]
                )
            if time.monotonic() - t0 > timeout_s:
                raise Px4StartError(
                    f"PX4 instance {self.n}: no {text!r} within {timeout_s} s:\n"
                    + self.console()[-2000:]
                )
            time.sleep(0.05)

    def stop(self, term_timeout_s: float = 5.0) -> int | None:
        """SIGTERM the PX4 process (by PID), SIGKILL it after ``term_timeout_s``; idempotent.
        Returns its exit code (None if it never started)."""
        rc: int | None = None
        if self.proc is not None:
            if self.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.proc.pid, signal.SIGTERM)
                try:
                    self.proc.wait(term_timeout_s)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(5.0)
            rc = self.proc.returncode
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._tmp_created and not self.keep_workdir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
            self._tmp_created = False
        if self._claim is not None:
            self._claim.release()
            self._claim = None
        return rc

    # -- links -------------------------------------------------------------------------------
    def onboard_link(self, **kw: Any) -> Px4Link:
        """A link that sends to PX4's onboard port 14580+N from an ephemeral port; PX4 streams
        back to it after our first datagram (sends one HEARTBEAT at once)."""
        link = Px4Link(remote=(LOCALHOST, self.ports.onboard_local), **kw)
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        return link

    def sih_link(self, **kw: Any) -> Px4Link:
        """A link bound to 19410+N, where PX4 sends HIL_STATE_QUATERNION (SIH ground truth)."""
        return Px4Link(
            local_port=self.ports.sih_remote, remote=(LOCALHOST, self.ports.sih_local), **kw
        )


@dataclass
class Received:
    """One message as received: host monotonic time [s], the message, the sender's address."""

    t: float
    msg: Any
    addr: tuple[str, int]


class Px4Link:
    """A UDP MAVLink 2 endpoint. ``remote``: where ``send`` goes (None: reply to the last
    sender). ``local_port``: 0 for an ephemeral port. ``keep``: keep every message in
    ``self.log`` (a list of ``Received``). ``on_message``: called with each ``Received``."""

    def __init__(
        self,
        remote: tuple[str, int] | None = None,
        local_port: int = 0,
        sysid: int = 255,
        compid: int = 191,
        keep: bool = True,
        on_message: Callable[[Received], None] | None = None,
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOCALHOST, local_port))
        self.sock.setblocking(False)
        self.remote = remote
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mav2.MAVLink(None)
        self._rx.robust_parsing = True
        self._seq = 0
        self.keep = keep
        self.on_message = on_message
        self.log: list[Received] = []
        self.bad = 0
        self.last_addr: tuple[str, int] | None = None

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Px4Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def pack(self, msg: Any) -> bytes:
        self.mav.seq = self._seq
        self._seq = (self._seq + 1) % 256
        return bytes(msg.pack(self.mav))

    def send(self, msg: Any, to: tuple[str, int] | None = None) -> float:
        """Pack and send one message; returns the host monotonic send time."""
        dest = to or self.remote or self.last_addr
        if dest is None:
            raise RuntimeError("Px4Link.send: no remote and nothing received yet")
        self.sock.sendto(self.pack(msg), dest)
        return time.monotonic()

    def send_raw(self, data: bytes, to: tuple[str, int] | None = None) -> float:
        dest = to or self.remote or self.last_addr
        assert dest is not None
        self.sock.sendto(data, dest)
        return time.monotonic()

    def command_long(self, target: int, command: int, *params: float, compid: int = 1) -> float:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        return self.send(self.mav.command_long_encode(target, compid, command, 0, *p))

    def drain(self) -> list[Received]:
        """Decode every datagram already queued (never blocks)."""
        out: list[Received] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return out
            t = time.monotonic()
            self.last_addr = addr
            try:
                msgs = self._rx.parse_buffer(data) or []
            except Exception:
                self.bad += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                r = Received(t, m, addr)
                out.append(r)
                if self.keep:
                    self.log.append(r)
                if self.on_message is not None:
                    self.on_message(r)

    def poll(self, timeout_s: float = 0.0) -> list[Received]:
        """Everything that arrives within ``timeout_s`` (at least what is already queued)."""
        out = self.drain()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return out
            r, _, _ = select.select([self.sock], [], [], left)
            if r:
                out += self.drain()

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float) -> Any | None:
        """The first message received from now on that satisfies ``pred``, or None."""
        deadline = time.monotonic() + timeout_s
        while True:
            for r in self.poll(0.0):
                if pred(r.msg):
                    return r.msg
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            select.select([self.sock], [], [], min(left, 0.05))


def poll_links(links: Iterable[Px4Link], timeout_s: float) -> None:
    """Wait up to ``timeout_s`` for any of ``links`` to become readable, then drain all of them
    (each link's ``on_message``/``log`` sees the messages)."""
    ls = list(links)
    if timeout_s > 0:
        select.select([link.sock for link in ls], [], [], timeout_s)
    for link in ls:
        link.drain()


def netns_prefix() -> list[str]:
    """A command prefix that runs a program in a private network namespace with its own
    loopback up (``unshare -n``), or [] where this machine does not allow one (not root)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return []
    r = subprocess.run(
        ["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, timeout=10
    )
    if r.returncode != 0:
        return []
    return ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"']


NETNS_ENV = "PX4SIH_NETNS"


def reexec_in_private_netns(argv: list[str] | None = None) -> None:
    """Re-run this Python program inside a private network namespace with only its own
    loopback (``unshare -n``; needs root or CAP_SYS_ADMIN), once. PX4's onboard link streams
    from boot to 14540+N (14549 for every N > 9) and its GCS link to 14550: on a shared machine
    those ports may belong to someone else's companion, which then answers and captures the
    link (and gets our PX4's traffic). Inside the namespace every port is ours. The
    /tmp/px4-sock-N file is not namespaced: instance numbers must still be unique."""
    if os.environ.get(NETNS_ENV):
        return
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        raise RuntimeError("--netns needs unshare(1) and ip(8)")
    args = [sys.executable, *(sys.argv if argv is None else argv)]
    os.environ[NETNS_ENV] = "1"
    os.execvp(
        "unshare", ["unshare", "-n", "--", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *args]
    )


def exit_on_sigterm() -> None:
    """Make SIGTERM unwind like Ctrl-C (``SystemExit``), so ``with Px4Sih()`` blocks stop their
    PX4 before a script exits; for scripts' ``main``, not for libraries."""

    def handler(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


# -- a fleet of PX4 instances for `fleet run --autopilot px4-sih` -----------------------------

EARTH_R_M = 6_371_000.0
DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (lat, lon, alt AMSL)
FLEET_PARAMS: dict[str, float | int | str] = {"SDLOG_MODE": -1}  # no ULog files per flight


def home_of(origin: tuple[float, float, float], east_m: float, north_m: float) -> tuple[float, ...]:
    """The geodetic point ``east_m``/``north_m`` from ``origin`` (flat earth): where to boot a
    vehicle so that it stands below its initial position. PX4 keeps the home as float32
    latitude/longitude, so it lands within ~0.2 m north / ~0.04 m east of this."""
    lat0, lon0, alt0 = origin
    lat = lat0 + math.degrees(north_m / EARTH_R_M)
    lon = lon0 + math.degrees(east_m / (EARTH_R_M * math.cos(math.radians(lat0))))
    return (lat, lon, alt0)


def set_parent_death_signal() -> None:
    """In a child before exec: SIGTERM it when its parent dies (Linux), so a killed ``fleet``
    does not leave PX4 instances flying."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
