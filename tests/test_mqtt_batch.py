"""``formation.mqtt.publish_batch`` over a real Mosquitto: every message of a batch arrives,
in order, and the socket is left uncorked (else a message published alone afterwards would wait
for the kernel's 200 ms cork limit); the batch's packets are the bytes paho builds for each."""

from __future__ import annotations

import asyncio
import socket

import aiomqtt
import paho.mqtt.client as paho_mqtt
import pytest

from formation.mqtt import _packets_supported, no_delay, publish_batch, publish_packets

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
        # the pinned aiomqtt / paho have what the one-packet path uses (else it falls back)
        assert _packets_supported(pub, pub._client, paho_mqtt)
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


def _paho_packets(batch: list[tuple[str, bytes]]) -> bytes:
    """What paho-mqtt itself queues for each QoS-0 publish of ``batch`` (MQTT 3.1.1)."""
    c = paho_mqtt.Client(paho_mqtt.CallbackAPIVersion.VERSION2, protocol=paho_mqtt.MQTTv311)
    c._sock = object()  # type: ignore[assignment]  # "connected": paho queues, never sends
    for topic, payload in batch:
        assert c.publish(topic, payload, qos=0).rc == paho_mqtt.MQTT_ERR_SUCCESS
    out = b"".join(bytes(p["packet"]) for p in c._out_packet)
    c._sock = None  # nothing to close
    return out


def test_batch_packets_are_the_bytes_paho_builds() -> None:
    """Payload sizes around the remaining length's 1-, 2- and 3-byte boundaries (127, 16383),
    an empty payload, a 3-digit id and a long topic."""
    batch = [(f"swarm/fleet-a/{i}/bearings", b"x" * n) for i, n in enumerate((0, 1, 90, 120))]
    batch += [("swarm/f/123/bearings", b"y" * n) for n in (125, 126, 127, 16350, 16360, 16400)]
    batch += [("t/" + "z" * 300, b'{"id":1}')]
    assert publish_packets(batch) == _paho_packets(batch)
    for bad in ("", "a/+/b", "a/#"):
        with pytest.raises(ValueError):
            publish_packets([(bad, b"x")])
