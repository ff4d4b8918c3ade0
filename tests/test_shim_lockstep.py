"""Lockstep over real sockets: the sim holds at each bearing frame until every armed OFFBOARD
vehicle has answered it with a setpoint stamped with the frame's time; a silent vehicle costs a
counted timeout per frame until its offboard-loss failsafe takes it out of OFFBOARD."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any

import aiomqtt
import pytest

from sitl_shim.server import ShimOptions
from tests.helpers import until
from tests.shim_support import MavClient, free_udp_base_port, running_shim, small_world

pytestmark = pytest.mark.integration

OFFBOARD = 0x00060000


class Responder:
    """A trivial companion for every vehicle: answers each bearing frame with a zero-velocity
    setpoint stamped with the frame's time, and notes the shim's sim time on receipt."""

    def __init__(self, shim: Any, clients: dict[int, MavClient], host: str, port: int) -> None:
        self.shim, self.clients, self.host, self.port = shim, clients, host, port
        self.answer = set(clients)
        self.held: list[tuple[float, float]] = []  # (frame t_s, shim t_s on receipt)
        self.ready = asyncio.Event()
        self.task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        async with aiomqtt.Client(self.host, self.port) as c:
            await c.subscribe(f"swarm/{self.shim.world.fleet}/+/bearings")
            self.ready.set()
            async for m in c.messages:
                doc = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                self.held.append((doc["t_s"], self.shim.t_s))
                if doc["id"] in self.answer:
                    self.clients[doc["id"]].setpoint(round(doc["t_s"] * 1000), type_mask=3527)

    async def close(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task


async def test_lockstep_gates_on_answers_and_counts_timeouts(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    world = small_world(3, ("fleet=tlock", "px4_params={COM_OF_LOSS_T: 0.2}"))
    base = free_udp_base_port(3)
    opts = ShimOptions(
        broker_host=host,
        broker_port=port,
        base_port=base,
        lockstep=True,
        speed=0.25,
        lockstep_timeout_s=0.3,
    )
    async with running_shim(world, opts) as shim:
        clients = {i + 1: await MavClient.open(i, base) for i in range(3)}
        resp = Responder(shim, clients, host, port)
        try:
            await asyncio.wait_for(resp.ready.wait(), 5.0)
            # 1. nobody in OFFBOARD: paced at --speed (sim seconds per wall second, so this
            # one rate needs the wall clock; the window is a span of sim time)
            t0, s0 = time.monotonic(), shim.t_s
            await until(lambda: shim.t_s >= s0 + 0.15, 5.0, "0.15 s of sim time")
            rate = (shim.t_s - s0) / (time.monotonic() - t0)
            assert rate == pytest.approx(0.25, abs=0.08)
            assert shim.clock.gates == 0

            # 2. all in OFFBOARD (the answers are the setpoint stream): held at every frame
            for c in clients.values():
                assert await c.command(176, 1, 6, 0) == 0
            for c in clients.values():
                await c.wait_for(
                    lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == OFFBOARD, 10.0
                )
            wakes = 0
            set_wake = shim._wake.set

            def counted_set() -> None:
                nonlocal wakes
                wakes += 1
                set_wake()

            shim._wake.set = counted_set  # type: ignore[method-assign]
            n0, g0 = len(resp.held), shim.clock.gates
            t0, s0 = time.monotonic(), shim.t_s
            await until(lambda: len(resp.held) >= n0 + 3 * 25, 10.0, "25 frames answered")
            # the held loop is woken once per frame, by its last answer (not by every message)
            assert 0 < wakes <= shim.clock.gates - g0 + 1
            # free-running between answered frames: paced, 25 frames (0.5 s of sim) would
            # take 2 s of wall time
            rate = (shim.t_s - s0) / (time.monotonic() - t0)
            assert rate > 0.5
            held = resp.held[n0:]
            # each frame arrives while the sim is held at its time
            assert all(abs(sim_t - frame_t) < 1e-9 for frame_t, sim_t in held)
            assert shim.clock.timeouts == 0 and shim.clock.gates - g0 >= 24

            # 3. vehicle 3 goes silent: one timeout per frame until COM_OF_LOSS_T (0.2 s = 10
            # frames) of sim time, then its failsafe leaves OFFBOARD and nobody waits for it
            resp.answer.discard(3)
            n0_timeouts = shim.clock.timeouts
            await clients[3].wait_for(
                lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode != OFFBOARD, 10.0
            )
            n_timeouts = shim.clock.timeouts
            assert 8 <= n_timeouts - n0_timeouts <= 12
            # no more: 0.5 s of sim time passes answered (another timeout would cost 0.3 s of
            # wall time per 20 ms of sim, and this wait would time out)
            s1 = shim.t_s
            await until(lambda: shim.t_s >= s1 + 0.5, 5.0, "0.5 s of sim time, unheld")
            assert shim.clock.timeouts == n_timeouts
            assert shim.vehicles[1].snapshot().in_offboard
        finally:
            await resp.close()
            for c in clients.values():
                c.close()
