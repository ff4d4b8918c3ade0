"""One vehicle's MAVLink 2 endpoint on UDP, as PX4 SITL's onboard link: bound to
``127.0.0.1:local_port`` (14580+i), streaming to ``remote`` (14540+i) from boot without waiting
for a peer. The first address that sends a valid message (with signing keys: a correctly signed
one) becomes the link's **partner, for good**: from then on everything — streams and the replies
to anyone's requests — goes to it only, as PX4 v1.16 does (docs/px4-observations.md (a)): a
second peer's messages are still executed, but it receives nothing, and the partner is kept
when it falls silent or its socket closes. ``follow_peer`` (not PX4's behaviour) makes the
partner whoever last sent a valid message instead, for companions that may come back from a
new address.

``MavlinkCodec`` is the sans-I/O part: a pymavlink ``MAVLink`` object used as a codec (own
sequence number per vehicle, robust parsing; a datagram that is one good frame of a hot type
is decoded by ``sitl_shim.mavlink_fast.decode_single`` into the same message). Each datagram
is parsed on its own: bytes left over from a truncated frame are dropped with the datagram
instead of swallowing the next one.
Garbage never raises: bad frames, unknown message ids and handler errors are counted in
``stats``. ``MavlinkUdpEndpoint`` is the thin asyncio transport around it.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import socket
import time
from collections.abc import Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.mavlink_fast import FRAMER_OF, decode_single
from sitl_shim.signing import SignatureCheck

log = logging.getLogger("sitl_shim.udp")

Address = tuple[str, int]
Handler = Callable[[Any, Address], Iterable[Any]]  # message, sender -> replies


class PortInUseError(OSError):
    """The local UDP port a vehicle binds is taken (another sitl-shim or PX4 SITL?)."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__(errno.EADDRINUSE, f"UDP {host}:{port} is already in use")
        self.host = host
        self.port = port


class MavlinkCodec:
    """Encode our messages as ``sysid``/compid 1 and decode datagrams into messages."""

    def __init__(self, sysid: int, compid: int = 1, signing: SignatureCheck | None = None) -> None:
        self.sysid = sysid
        self.compid = compid
        self.signing = signing
        self._tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = self._new_rx()
        self.stats = {
            "rx_bytes": 0,
            "rx_msgs": 0,
            "rx_bad": 0,
            "rx_unknown": 0,
            "tx_msgs": 0,
            "tx_errors": 0,
            "rx_rejected": 0,
        }

    @staticmethod
    def _new_rx() -> Any:
        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True
        return rx

    def encode(self, msg: Any) -> bytes | None:
        """Frame ``msg`` with our ids and the next sequence number; None (counted) if the
        message cannot be packed (e.g. a value out of its field's range). The telemetry
        types go through ``sitl_shim.mavlink_fast`` (the same bytes, a fraction of the CPU)."""
        tx = self._tx
        framer = FRAMER_OF.get(type(msg))
        try:
            if framer is not None and not tx.signing.sign_outgoing:
                buf = framer.frame(msg, tx.seq, tx.srcSystem, tx.srcComponent)
            else:
                buf = bytes(msg.pack(tx))
        except Exception as exc:  # struct.error, TypeError, ... from a bad field value
            self.stats["tx_errors"] += 1
            log.debug("cannot pack %s: %s", getattr(msg, "name", msg), exc)
            return None
        tx.seq = (tx.seq + 1) % 256
        self.stats["tx_msgs"] += 1
        return buf

    def decode(self, data: bytes, now_unix_s: float = 0.0) -> list[Any]:
        """Messages of known ids found in one datagram (bad data and unknown ids counted).
        With ``signing``, messages without a valid signature are dropped and counted
        (``rx_rejected``; by reason in ``signing.rejected``); ``now_unix_s`` is our clock."""
        self.stats["rx_bytes"] += len(data)
        if self._rx.buf_len() > 0:  # a truncated frame from the last datagram
            self._rx = self._new_rx()
        if self.signing is None:
            # the common case, one good frame of a hot type: pymavlink's message at a fraction
            # of its CPU (sitl_shim.mavlink_fast); anything else is pymavlink's below
            m = decode_single(data)
            if m is not None:
                self.stats["rx_msgs"] += 1
                return [m]
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # robust parsing should not raise; never let it escape anyway
            self.stats["rx_bad"] += 1
            self._rx = self._new_rx()
            return []
        out = []
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                self.stats["rx_bad"] += 1
            elif self.signing is not None and (
                self.signing.verdict(bytes(m.get_msgbuf()), now_unix_s) is not None
            ):
                self.stats["rx_rejected"] += 1
            elif isinstance(m, mavlink.MAVLink_unknown):
                self.stats["rx_unknown"] += 1
            else:
                out.append(m)
        self.stats["rx_msgs"] += len(out)
        return out


class MavlinkUdpEndpoint:
    """Thin transport: datagrams in -> ``handler(msg, sender)`` -> replies to the sender.

    A non-blocking socket read with ``loop.add_reader`` that drains up to ``MAX_READ_BURST``
    datagrams per wake-up (asyncio's datagram transport reads one per loop turn, too few when
    the loop is busy with physics), with a large receive buffer."""

    MAX_READ_BURST = 512
    RCVBUF_BYTES = 1 << 20

    def __init__(
        self, codec: MavlinkCodec, sock: socket.socket, remote: Address, handler: Handler
    ) -> None:
        self.codec = codec
        self.sock = sock
        self.remote = remote
        self.handler = handler
        self.follow_peer = False
        self.closed = False
        self.partner: Address | None = None  # the first sender; then every send goes there
        self.stats = {"rx_datagrams": 0, "handler_errors": 0, "send_errors": 0, "foreign_rx": 0}

    @classmethod
    async def open(
        cls, codec: MavlinkCodec, local: Address, remote: Address, handler: Handler
    ) -> MavlinkUdpEndpoint:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cls.RCVBUF_BYTES)
            sock.bind(local)
        except OSError as exc:
            sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise PortInUseError(local[0], local[1]) from exc
            raise
        ep = cls(codec, sock, remote, handler)
        asyncio.get_running_loop().add_reader(sock.fileno(), ep._on_readable)
        return ep

    def _on_readable(self) -> None:
        for _ in range(self.MAX_READ_BURST):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNREFUSED from an earlier ICMP: not our problem
                self.stats["send_errors"] += 1
                continue
            self.datagram_received(data, addr)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.stats["rx_datagrams"] += 1
        addr = (addr[0], addr[1])
        msgs = self.codec.decode(data, time.time())
        if msgs and self.partner is None:
            # the first peer that sends a valid (with signing: correctly signed) message is the
            # partner for good, as PX4 v1.16's onboard link does
            self.partner = addr
            log.info("sysid %d: partner %s:%d", self.codec.sysid, *addr)
        elif msgs and addr != self.partner:
            if self.follow_peer:  # not PX4: it keeps its first peer
                log.info("sysid %d: streaming to %s:%d", self.codec.sysid, *addr)
                self.partner = addr
            else:
                self.stats["foreign_rx"] += 1
        for msg in msgs:
            try:
                replies = list(self.handler(msg, addr))
            except Exception:
                self.stats["handler_errors"] += 1
                if self.stats["handler_errors"] <= 5:
                    log.exception(
                        "sysid %d: handler failed on %s", self.codec.sysid, msg.get_type()
                    )
                continue
            self.send(replies)

    @property
    def destination(self) -> Address:
        """Where everything goes: the partner once there is one, else the configured remote."""
        return self.partner or self.remote

    def send(self, msgs: Iterable[Any], addr: Address | None = None) -> None:
        """Send ``msgs`` to ``addr`` (default: ``destination``); never blocks."""
        if self.closed:
            return
        dest = addr or self.destination
        for m in msgs:
            buf = self.codec.encode(m)
            if buf is None:
                continue
            try:
                self.sock.sendto(buf, dest)
            except OSError:  # buffer full, or nobody listening (ICMP): dropped, as UDP does
                self.stats["send_errors"] += 1

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
        self.sock.close()
