"""Stopping an MQTT loop by cancelling it works even when Python 3.11's ``wait_for`` loses the
cancellation (CPython gh-86296): ``sitl-shim`` once ignored SIGTERM for good this way, its
publisher task back on an empty queue after a publish whose write was confirmed in the same
loop turn as the cancellation."""

from __future__ import annotations

import asyncio
import random
import sys

import pytest

from formation.mqtt import BrokerSpec, raise_if_cancelling
from sitl_shim.server import MqttPublisher


async def _loop_on_queue(q: asyncio.Queue[asyncio.Future[int]], check: bool) -> None:
    """A consumer stopped by cancellation: each item is awaited through ``wait_for`` as
    aiomqtt awaits a publish's confirmation."""
    while True:
        fut = await q.get()
        await asyncio.wait_for(fut, 2.0)
        if check:
            raise_if_cancelling()


async def _cancel_as_it_completes(check: bool) -> asyncio.Task[None]:
    loop = asyncio.get_running_loop()
    q: asyncio.Queue[asyncio.Future[int]] = asyncio.Queue()
    task = asyncio.create_task(_loop_on_queue(q, check))
    fut: asyncio.Future[int] = loop.create_future()
    q.put_nowait(fut)
    for _ in range(3):
        await asyncio.sleep(0)  # the task waits on fut now
    fut.set_result(1)  # the operation completes ...
    task.cancel()  # ... in the same turn as the stop
    await asyncio.wait({task}, timeout=1.0)
    return task


async def test_a_cancellation_wait_for_swallowed_still_stops_the_loop() -> None:
    task = await _cancel_as_it_completes(check=True)
    assert task.done() and task.cancelled()


@pytest.mark.skipif(sys.version_info >= (3, 12), reason="wait_for keeps cancellations from 3.12")
async def test_without_the_check_python_3_11_loses_that_cancellation() -> None:
    # the race the check exists for: the loop goes back to its queue and never ends
    task = await _cancel_as_it_completes(check=False)
    try:
        assert not task.done()
    finally:
        task.cancel()
        await asyncio.wait({task}, timeout=1.0)
    assert task.cancelled()


async def test_publisher_stops_when_cancelled_mid_stream(mosquitto: tuple[str, int]) -> None:
    """The shim's publisher, on a real broker, closed at random moments of a stream of frames
    (the shim's 50 Hz bearings, faster): every close ends the task, none is left behind."""
    host, port = mosquitto
    rng = random.Random(7)
    published = 0
    for k in range(40):
        pub = MqttPublisher(host, port, f"test-cancel-{k}", spec=BrokerSpec(host, port))
        task = pub.start()
        for _ in range(200):  # connected, within 2 s
            if pub.connected:
                break
            await asyncio.sleep(0.01)
        assert pub.connected, "the publisher did not connect to Mosquitto"
        for _ in range(rng.randrange(5, 40)):
            for vid in (1, 2, 3):
                pub.publish(f"swarm/tcancel/{vid}/bearings", b"x" * 200)
            await asyncio.sleep(rng.choice((0, 0, 0.0005, 0.001)))
        assert await pub.close(drain_s=0.0, timeout_s=3.0), f"close {k} did not end the task"
        assert task.cancelled()
        published += pub.stats["published"]
    assert published > 0  # the frames went out: the closes raced real writes
