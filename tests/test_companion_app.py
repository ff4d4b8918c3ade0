"""The companion's asyncio shell (``CompanionApp``) in this process against a real Mosquitto and a
real UDP socket: what reaches the broker, with which MQTT QoS. Every wait is for an observable
condition with a timeout."""

from __future__ import annotations

import asyncio
import contextlib
import json
from pathlib import Path

import aiomqtt
import pytest

from companion.app import CompanionApp
from companion.config import companion_config
from companion.core import CompanionCore
from companion.transport import open_stream
from formation.mqtt import BrokerSpec
from formation.scenario import load_scenario
from tests.helpers import free_udp_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]


async def test_command_acks_and_status_reach_the_ground_at_qos_1(
    mosquitto: tuple[str, int], tmp_path: Path
) -> None:
    """The broker delivers at min(publish QoS, subscription QoS): a ground station that
    subscribes at QoS 1 gets QoS 1 acks only if the companion published them at QoS 1 (a lost
    `start` or `hold` ack makes the launcher hold or abort the fleet)."""
    host, port = mosquitto
    sc = load_scenario(ROOT / "configs" / "small5.yaml")
    fleet = sc.fleet + "-qos"
    sc = load_scenario(ROOT / "configs" / "small5.yaml", [f"fleet={fleet}"])
    link = await open_stream(f"udpin://127.0.0.1:{free_udp_port()}")
    app = CompanionApp(
        CompanionCore(sc, companion_config(sc, 3, clock="sim")),
        link,
        BrokerSpec(host, port),
        record_path=tmp_path / "c3.npz",
    )
    run = asyncio.create_task(app.run(install_signals=False))
    got: list[tuple[str, int, dict[str, object]]] = []
    try:
        async with aiomqtt.Client(host, port, identifier="qos-ground") as c:
            await c.subscribe(f"swarm/{fleet}/3/cmd/ack", qos=1)
            await c.subscribe(f"swarm/{fleet}/3/status", qos=1)

            async def first(topic_end: str, cmd: bytes | None = None) -> None:
                if cmd is not None:
                    await c.publish(f"swarm/{fleet}/cmd", cmd, qos=1)
                async for m in c.messages:
                    got.append((m.topic.value, m.qos, json.loads(m.payload)))
                    if m.topic.value.endswith(topic_end):
                        return

            await asyncio.wait_for(first("/status"), 10.0)  # retained, once connected
            await asyncio.wait_for(app.mqtt_connected.wait(), 10.0)
            cmd = json.dumps({"v": 1, "cmd_id": "q1", "cmd": "hold"}).encode()
            await asyncio.wait_for(first("/cmd/ack", cmd), 10.0)
    finally:
        app.request_stop("test")
        app.request_stop("test")  # no autopilot to hand over to: exit now
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait_for(run, 15.0)
    acks = [(q, d) for t, q, d in got if t.endswith("/cmd/ack")]
    assert [d["cmd_id"] for _, d in acks] == ["q1"]
    assert [q for q, _ in acks] == [1]
    assert all(q == 1 for t, q, _ in got if t.endswith("/status"))


async def test_no_delay_turns_nagle_off_on_a_connected_client(mosquitto: tuple[str, int]) -> None:
    """paho-mqtt leaves Nagle's algorithm on; the companion, the shim's publisher and the
    launcher turn it off (a frame held behind an unacknowledged one waited up to 40 ms)."""
    import socket

    from formation.mqtt import no_delay

    host, port = mosquitto
    assert not no_delay(aiomqtt.Client(host, port))  # not connected: nothing to set
    async with aiomqtt.Client(host, port, identifier="nodelay") as c:
        sock = c._client.socket()
        assert sock is not None
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 0  # paho's default
        assert no_delay(c)
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
