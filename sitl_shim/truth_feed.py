"""The MQTT reader of the other partitions' truth (``sitl-shim --vehicles``): a paho client on its
own network thread, handing each payload to the shim's event loop.

Why not the shim's aiomqtt connection: aiomqtt reads one MQTT packet per readiness callback
(paho ``loop_read()``), i.e. per turn of the event loop, and a partition's loop turns slowly
when its physics keeps it busy; measured on a loaded machine, the truth read that way fell
seconds behind the broker (and went stale) while a subscriber on its own thread got the same
messages within 0.1-0.5 s. paho's thread reads every packet as it comes; the event loop gets all
that arrived since its last turn in one go (``call_soon_threadsafe``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import Callable
from typing import Any

import paho.mqtt.client as paho

from formation.mqtt import BrokerSpec

log = logging.getLogger("sitl_shim")


class TruthFeed:
    """Subscribe to ``topic`` (QoS 0; again on every reconnection) and call
    ``on_message(topic, payload)`` in ``loop``. ``start`` / ``stop``; never blocks the loop."""

    def __init__(
        self,
        spec: BrokerSpec,
        identifier: str,
        topic: str,
        on_message: Callable[[str, bytes], None],
        loop: asyncio.AbstractEventLoop,
    ) -> None:
        self.spec, self.topic, self.on_message, self.loop = spec, topic, on_message, loop
        self.stats = {"connects": 0, "messages": 0}
        c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=identifier)
        if spec.auth.username is not None:
            c.username_pw_set(spec.auth.username, spec.auth.password)
        ctx = spec.ssl_context()
        if ctx is not None:
            c.tls_set_context(ctx)
        c.reconnect_delay_set(1, 2)  # [s]
        c.on_connect = self._on_connect
        c.on_message = self._on_message
        self._c = c

    def _on_connect(self, c: paho.Client, u: Any, flags: Any, rc: Any, props: Any) -> None:
        if rc.is_failure:
            log.error("MQTT truth feed: connection refused by %s: %s", self.spec.describe(), rc)
            return
        self.stats["connects"] += 1
        sock = c.socket()  # Nagle off, as on every client of ours (formation.mqtt.no_delay)
        if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c.subscribe(self.topic, qos=0)

    def _on_message(self, c: paho.Client, u: Any, m: paho.MQTTMessage) -> None:
        self.stats["messages"] += 1
        with contextlib.suppress(RuntimeError):  # the loop is closed: the shim is stopping
            self.loop.call_soon_threadsafe(self.on_message, str(m.topic), bytes(m.payload))

    def start(self) -> None:
        self._c.connect_async(self.spec.host, self.spec.port, keepalive=5)
        self._c.loop_start()

    def stop(self) -> None:
        self._c.disconnect()
        self._c.loop_stop()
