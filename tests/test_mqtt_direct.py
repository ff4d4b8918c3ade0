"""``formation.mqtt.direct_messages`` over a real Mosquitto: the handled topics reach their
handlers in arrival order (interleaved as published), every other topic still comes through
``client.messages``, and a handler that raises is logged without ending the connection."""

from __future__ import annotations

import asyncio
import logging

import aiomqtt
import pytest

from formation.mqtt import direct_messages

pytestmark = pytest.mark.integration


async def test_handled_topics_in_order_others_through_the_iterator_errors_contained(
    mosquitto: tuple[str, int], caplog: pytest.LogCaptureFixture
) -> None:
    host, port = mosquitto
    got: list[tuple[str, bytes]] = []

    def bearings(payload: bytes) -> None:
        if payload == b"boom":
            raise ValueError("boom")
        got.append(("b", payload))

    def cmd(payload: bytes) -> None:
        got.append(("c", payload))

    log = logging.getLogger("test.direct")
    async with (
        aiomqtt.Client(host, port, identifier="direct-sub") as sub,
        aiomqtt.Client(host, port, identifier="direct-pub") as pub,
    ):
        assert direct_messages(sub, {"d/1/bearings": bearings, "d/cmd": cmd}, log)
        await sub.subscribe([("d/#", 0)])
        sent = [("d/1/bearings", b"f0"), ("d/cmd", b"start"), ("d/1/bearings", b"boom")]
        sent += [("d/other", b"o1"), ("d/1/bearings", b"f1"), ("d/1/bearings/x", b"o2")]
        for topic, payload in sent:
            await pub.publish(topic, payload, qos=1)
        others: list[tuple[str, bytes]] = []

        async def receive() -> None:
            async for m in sub.messages:
                assert isinstance(m.payload, bytes)
                others.append((m.topic.value, m.payload))
                if len(others) == 2:
                    return

        await asyncio.wait_for(receive(), 5.0)
    # handled while paho read them: f1 was handled before o2, published after it, was queued
    assert got == [("b", b"f0"), ("c", b"start"), ("b", b"f1")]
    assert others == [("d/other", b"o1"), ("d/1/bearings/x", b"o2")]
    assert "error handling a message on d/1/bearings" in caplog.text
