"""asyncio MAVLink transports behind one tiny stream interface (like httpcore's backends).

``MavlinkStream``: ``read(timeout_s)`` → bytes (a datagram or a serial chunk), ``write(data)``
(and ``send(data)``, the same without a coroutine: every transport here queues the bytes with
the kernel or the event loop and returns), ``aclose()``, ``get_extra_info(name)``.
Implementations, opened by ``open_stream(url)``:

- ``udpin://HOST:PORT``  bind HOST:PORT and learn the autopilot's address from the first
  datagram in which the core found our autopilot (``confirm_peer()``; PX4 SITL's onboard link
  sends from 14580+i to 14540+i, or to 14549 for every instance above 9); a foreign sender
  that talks first is never taken for it. Writes before that are dropped and counted.
- ``udpout://HOST:PORT`` send to HOST:PORT from an ephemeral port; replies come back there.
  PX4's onboard link streams to the first peer that sends to its port 14580+i and keeps it.
- ``serial:///dev/ttyACM0:921600`` a serial port at a baud rate, via pyserial-asyncio
  (``pip install pyserial-asyncio``; a clear ``LinkError`` when it is missing).
- ``MemoryStream.pair()`` two connected in-memory ends, for tests.

Foreign errors (``OSError``, serial exceptions) are mapped at this edge into ``LinkError``.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import urlsplit

from formation.errors import FormationError

log = logging.getLogger("companion.transport")

QUEUE_MAX = 1024


class LinkError(FormationError, OSError):
    """The MAVLink link cannot be opened or was lost."""


class MavlinkStream(Protocol):
    async def read(self, timeout_s: float | None = None) -> bytes:
        """Next chunk of bytes; ``TimeoutError`` after ``timeout_s``; ``LinkError`` if closed."""
        ...

    async def write(self, data: bytes) -> None: ...

    def send(self, data: bytes) -> None:
        """``write`` without a coroutine (never blocks: queued for the kernel or the loop)."""
        ...

    async def aclose(self) -> None: ...

    def get_extra_info(self, name: str) -> Any:
        """``"kind"``, ``"local"``, ``"peer"`` (None before learnt), ``"dropped"``."""
        ...

    def confirm_peer(self) -> None:
        """The last chunk read came from our autopilot: send to where it came from."""
        ...


@dataclass(frozen=True)
class LinkUrl:
    kind: str  # udpin | udpout | serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"


def parse_link_url(url: str) -> LinkUrl:
    """``udpin://H:P``, ``udpout://H:P`` or ``serial:///dev/X:BAUD``; errors name the URL."""
    if url.startswith("serial://"):
        rest = url[len("serial://") :]
        dev, sep, baud_s = rest.rpartition(":")
        if not sep or not dev:
            raise ValueError(f"--mavlink {url!r}: expected serial:///dev/ttyACM0:921600")
        try:
            baud = int(baud_s)
        except ValueError:
            raise ValueError(f"--mavlink {url!r}: baud {baud_s!r} is not an integer") from None
        if baud <= 0:
            raise ValueError(f"--mavlink {url!r}: baud must be > 0, got {baud}")
        return LinkUrl("serial", device=dev, baud=baud)
    parts = urlsplit(url)
    if parts.scheme not in ("udpin", "udpout"):
        raise ValueError(
            f"--mavlink {url!r}: scheme must be udpin, udpout or serial "
            "(e.g. udpin://127.0.0.1:14540)"
        )
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ValueError(f"--mavlink {url!r}: expected {parts.scheme}://HOST:PORT")
    return LinkUrl(parts.scheme, host=parts.hostname, port=port)


class _DatagramQueue(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[tuple[bytes, tuple[str, int]]] = asyncio.Queue(QUEUE_MAX)
        self.dropped = 0
        self.error: Exception | None = None
        self.closed = asyncio.Event()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.queue.full():  # keep the newest: drop the oldest
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait((data, addr))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and the like: the peer is not there (yet); keep going
        log.debug("udp error: %s", exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self.error = exc
        self.closed.set()


class UdpStream:
    """``udpin`` (peer learnt from the first packet) or ``udpout`` (fixed peer)."""

    def __init__(
        self,
        transport: asyncio.DatagramTransport,
        proto: _DatagramQueue,
        kind: str,
        peer: tuple[str, int] | None,
    ) -> None:
        self._t = transport
        self._p = proto
        self.kind = kind
        self.peer = peer
        self.unsent = 0
        self._last_addr: tuple[str, int] | None = None

    @classmethod
    async def open(cls, url: LinkUrl) -> UdpStream:
        loop = asyncio.get_running_loop()
        try:
            if url.kind == "udpin":
                t, p = await loop.create_datagram_endpoint(
                    _DatagramQueue, local_addr=(url.host, url.port)
                )
                return cls(t, p, "udpin", None)
            # resolve the name once (a container's service name, say), not on every send
            infos = await loop.getaddrinfo(url.host, url.port, family=socket.AF_INET)
            peer = (str(infos[0][4][0]), int(infos[0][4][1]))
            t, p = await loop.create_datagram_endpoint(
                _DatagramQueue, local_addr=("127.0.0.1" if peer[0] == "127.0.0.1" else "0.0.0.0", 0)
            )
            return cls(t, p, "udpout", peer)
        except OSError as exc:
            raise LinkError(f"cannot open {url}: {exc.strerror or exc}") from None

    async def read(self, timeout_s: float | None = None) -> bytes:
        if self._p.closed.is_set() and self._p.queue.empty():
            raise LinkError(f"{self.kind} socket closed")
        data, addr = await asyncio.wait_for(self._p.queue.get(), timeout_s)
        self._last_addr = addr
        return data

    def confirm_peer(self) -> None:
        addr = self._last_addr
        if self.kind != "udpin" or addr is None or addr == self.peer:
            return
        if self.peer is not None:
            log.warning("autopilot address changed %s → %s", self.peer, addr)
        else:
            log.info("autopilot found at %s:%d", *addr)
        self.peer = addr

    async def write(self, data: bytes) -> None:
        self.send(data)

    def send(self, data: bytes) -> None:
        if self._p.closed.is_set():
            raise LinkError(f"{self.kind} socket closed")
        if self.peer is None:
            self.unsent += 1
            return
        self._t.sendto(data, self.peer)

    async def aclose(self) -> None:
        self._t.close()

    def get_extra_info(self, name: str) -> Any:
        if name == "kind":
            return self.kind
        if name == "peer":
            return self.peer
        if name == "local":
            return self._t.get_extra_info("sockname")
        if name == "dropped":
            return self._p.dropped
        return None


class SerialStream:
    """A serial port through pyserial-asyncio (a real Pixhawk at 921600 baud)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, url: LinkUrl):
        self._r = reader
        self._w = writer
        self.url = url

    @classmethod
    async def open(cls, url: LinkUrl) -> SerialStream:
        try:
            import serial_asyncio
        except ImportError:
            raise LinkError(
                f"{url}: serial links need pyserial-asyncio (pip install pyserial-asyncio)"
            ) from None
        try:
            r, w = await serial_asyncio.open_serial_connection(url=url.device, baudrate=url.baud)
        except Exception as exc:  # serial.SerialException is an OSError subclass, but be safe
            raise LinkError(f"cannot open {url}: {exc}") from None
        return cls(r, w, url)

    async def read(self, timeout_s: float | None = None) -> bytes:
        try:
            data = await asyncio.wait_for(self._r.read(4096), timeout_s)
        except OSError as exc:
            raise LinkError(f"{self.url}: {exc}") from None
        if not data:
            raise LinkError(f"{self.url}: port closed")
        return data

    async def write(self, data: bytes) -> None:
        self.send(data)

    def send(self, data: bytes) -> None:
        try:
            self._w.write(data)
        except OSError as exc:
            raise LinkError(f"{self.url}: {exc}") from None

    async def aclose(self) -> None:
        self._w.close()

    def get_extra_info(self, name: str) -> Any:
        return {"kind": "serial", "peer": self.url.device, "local": None, "dropped": 0}.get(name)

    def confirm_peer(self) -> None:
        pass


class MemoryStream:
    """One end of an in-memory byte pipe (tests): what one end writes, the other reads."""

    def __init__(self, inbox: asyncio.Queue[bytes], outbox: asyncio.Queue[bytes]) -> None:
        self._in = inbox
        self._out = outbox
        self.closed = False

    @classmethod
    def pair(cls) -> tuple[MemoryStream, MemoryStream]:
        a: asyncio.Queue[bytes] = asyncio.Queue()
        b: asyncio.Queue[bytes] = asyncio.Queue()
        return cls(a, b), cls(b, a)

    async def read(self, timeout_s: float | None = None) -> bytes:
        if self.closed:
            raise LinkError("memory stream closed")
        return await asyncio.wait_for(self._in.get(), timeout_s)

    async def write(self, data: bytes) -> None:
        self.send(data)

    def send(self, data: bytes) -> None:
        if self.closed:
            raise LinkError("memory stream closed")
        self._out.put_nowait(bytes(data))

    async def aclose(self) -> None:
        self.closed = True

    def get_extra_info(self, name: str) -> Any:
        return {"kind": "memory", "peer": "memory", "local": "memory", "dropped": 0}.get(name)

    def confirm_peer(self) -> None:
        pass


async def open_stream(url: str | LinkUrl) -> MavlinkStream:
    """Open the MAVLink stream of ``url`` (see the module docstring)."""
    u = parse_link_url(url) if isinstance(url, str) else url
    if u.kind == "serial":
        return await SerialStream.open(u)
    return await UdpStream.open(u)
