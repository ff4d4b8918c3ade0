"""``formation.mqtt.publish_batch`` over a real Mosquitto: every message of a batch arrives,
in order, and the socket is left uncorked (else a message published alone afterwards would wait
for the kernel's 200 ms cork limit)."""

from __future__ import annotations

import asyncio
import socket

import aiomqtt
import pytest

from formation.mqtt import no_delay, publish_batch

pytestmark = pytest.mark.integration


async def test_a_batch_arrives_whole_in_order_and_leaves_the_socket_uncorked(
    mosquitto: tuple[str, int],
) -> None:
    host, port = mosquitto
    async with (
        aiomqtt.Client(host, port, identifier="batch-sub") as sub,
        aiomqtt.Client(host, port, identifier="batch-pub") as pub,
    ):
        no_delay(pub)
        await sub.subscribe("batch/#")
        batch = [(f"batch/{i % 3}", f"m{i}".encode()) for i in range(10)]
        await publish_batch(pub, batch)
        await publish_batch(pub, [])  # nothing to do
        got: list[tuple[str, bytes]] = []

        async def receive(n: int) -> None:
            async for m in sub.messages:
                assert isinstance(m.payload, bytes)
                got.append((m.topic.value, m.payload))
                if len(got) == n:
                    return

        await asyncio.wait_for(receive(10), 5.0)
        assert got == batch
        sock = pub._client.socket()
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_CORK) == 0
        await publish_batch(pub, [("batch/alone", b"x")])
        await asyncio.wait_for(receive(11), 5.0)
        assert got[-1] == ("batch/alone", b"x")
