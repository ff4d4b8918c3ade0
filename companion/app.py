"""The companion process's asyncio shell: it runs a ``companion.core.CompanionCore`` against a
MAVLink stream and an MQTT broker, and does nothing the core could decide.

Tasks: the MAVLink stream reader, a ticker, the MQTT client (aiomqtt 2.x, reconnecting with
back-off while the control loop's safety behaviour goes on), the periodic record save, and
signal handling (SIGTERM/SIGINT → Hold or Land confirmed, then exit with the record flushed and
the retained status "offline").
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config import CompanionConfig
from companion.core import CompanionCore, Outbox, Publication
from companion.mavlink_codec import MavlinkSigning
from companion.signing import TimestampFile
from companion.transport import LinkError, MavlinkStream, open_stream
from formation.mqtt import (
    BrokerSpec,
    direct_messages,
    is_refusal,
    no_delay,
    raise_if_cancelling,
    refusal_text,
)
from formation.scenario import Scenario

log = logging.getLogger("companion")

BrokerAddress = BrokerSpec  # the broker and how to log in (formation.mqtt)
REFUSED_RETRY_S = 10.0  # retry period after the broker refused our credentials
STOP_TASKS_TIMEOUT_S = 3.0  # on exit: how long cancelled tasks may take before the record is saved


class CompanionApp:
    """Runs a ``CompanionCore`` against a MAVLink stream and an MQTT broker."""

    def __init__(
        self,
        core: CompanionCore,
        link: MavlinkStream,
        broker: BrokerAddress | None,
        record_path: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        reopen: Callable[[], Any] | None = None,
        utc: Callable[[], float] = time.time,
        timestamp_file: TimestampFile | None = None,
        status_file: Path | None = None,
    ) -> None:
        self.core = core
        self.timestamp_file = timestamp_file
        self.status_file = status_file
        self._next_status_write = -math.inf
        self.link = link
        self.broker = broker
        self.record_path = record_path
        self.clock = clock
        self.utc = utc
        core.fleet_offset_s = utc() - clock()
        self._reopen = reopen
        self._mqtt_q: asyncio.Queue[Publication] = asyncio.Queue(2000)
        self.mqtt_connected = asyncio.Event()
        self.mqtt_dropped = 0
        self.mqtt_connects = 0
        self._stop = asyncio.Event()
        self._exit = asyncio.Event()
        self._signals = 0
        self._stuck = False  # a task outlived its cancellation on exit
        self.latencies_ms: list[float] = []
        self._record_started = False
        # the first periodic record save comes this much later than record_every_s: a host of
        # several companions (companion.host) spreads their saves over the period
        self.record_phase_s = 0.0

    # -- plumbing --------------------------------------------------------------------------
    async def _dispatch(self, out: Outbox) -> None:
        self._dispatch_now(out)

    def _dispatch_now(self, out: Outbox) -> None:
        """Send the outbox: MAVLink to the link (``send`` never blocks), MQTT to the publisher's
        queue; what the MQTT read callback uses (``_on_message``), where nothing may wait."""
        for b in out.mavlink:
            try:
                self.link.send(b)
            except LinkError as exc:
                log.error("MAVLink write failed: %s", exc)
                break
        for item in out.mqtt:
            if not self.mqtt_connected.is_set():
                self.mqtt_dropped += 1
                continue
            if self._mqtt_q.full():
                self.mqtt_dropped += 1
                continue
            self._mqtt_q.put_nowait(item)
        if out.exit is not None:
            self._exit.set()

    async def _mavlink_reader(self) -> None:
        while True:
            try:
                data = await self.link.read()
            except LinkError as exc:
                log.error("MAVLink link lost: %s", exc)
                await asyncio.sleep(1.0)
                if self._reopen is not None:
                    try:
                        self.link = await self._reopen()
                        log.info("MAVLink link reopened")
                    except LinkError as exc2:
                        log.error("cannot reopen the MAVLink link: %s", exc2)
                continue
            try:
                out = self.core.on_mavlink(data, self.clock())
            except Exception:
                log.exception("error handling MAVLink data (ignored)")
                continue
            if out.autopilot:
                self.link.confirm_peer()
            await self._dispatch(out)

    async def _ticker(self, period_s: float) -> None:
        nxt = self.clock()
        while True:
            # the fleet's utc clock, as an offset of the local one (NTP may step or slew it)
            self.core.fleet_offset_s = self.utc() - self.clock()
            try:
                out = self.core.tick(self.clock())
            except Exception:
                log.exception("error in the control tick (ignored)")
                out = Outbox()
            await self._dispatch(out)
            self._keep_signing_reserve()
            self._write_status_file()
            nxt += period_s
            delay = nxt - self.clock()
            if delay < -period_s:  # fell behind: do not try to catch up
                nxt = self.clock()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def _keep_signing_reserve(self, final: bool = False) -> None:
        """Reserve signing timestamps on disk before the codec uses them (companion.signing)."""
        ts = self.core.codec.signing_timestamp
        f = self.timestamp_file
        if f is None or ts is None or not (final or f.needs_reserve(ts)):
            return
        try:
            f.reserve(ts)
        except OSError as exc:
            log.error("cannot store the signing timestamp in %s: %s", f.path, exc)

    def _write_status_file(self) -> None:
        """The status as JSON, about once a second, for a container healthcheck
        (``python -m companion.health FILE``); written atomically."""
        if self.status_file is None or self.clock() < self._next_status_write:
            return
        self._next_status_write = self.clock() + 1.0
        tmp = self.status_file.with_name(self.status_file.name + ".tmp")
        try:
            tmp.write_bytes(self.core.status_payload())
            os.replace(tmp, self.status_file)
        except OSError as exc:
            log.error("cannot write the status file %s: %s", self.status_file, exc)
            self.status_file = None

    async def _record_saver(self) -> None:
        await asyncio.sleep(self.record_phase_s)
        while True:
            await asyncio.sleep(self.core.cfg.record_every_s)
            await self.save_record()

    async def save_record(self, final: bool = False) -> None:
        """Periodic: the rows since the last save, as one segment (companion.record), so that
        a save costs the same however long the flight; ``final``: the complete record file.
        The file writes run in a thread; the loop only copies the new rows."""
        if self.record_path is None:
            return
        from companion.record import clear_record, finish_record, write_segment

        rec = self.core.record
        self.core.refresh_meta()
        try:
            if not self._record_started:  # a previous flight's record under this path
                kept = await asyncio.to_thread(clear_record, self.record_path)
                self._record_started = True
                if kept is not None:
                    log.warning("the unfinished record of a previous flight was kept as %s", kept)
            if final:
                await asyncio.to_thread(finish_record, self.record_path, rec.snapshot())
                return
            seg = rec.segment()
            if seg is not None:
                row0, end, arrays = seg
                await asyncio.to_thread(write_segment, self.record_path, row0, arrays)
                rec.mark_saved(end)
        except OSError as exc:
            log.error("cannot write the flight record %s: %s", self.record_path, exc)

    async def _mqtt(self) -> None:
        import aiomqtt

        assert self.broker is not None
        core = self.core
        t = core.topics
        backoff = 0.2
        while True:
            raise_if_cancelling()  # a cancellation an aiomqtt wait swallowed (formation.mqtt)
            try:
                async with aiomqtt.Client(
                    **self.broker.client_kwargs(),
                    identifier=f"companion-{core.sc.fleet}-{core.cfg.agent_id}",
                    will=aiomqtt.Will(t.status, core.offline_payload(), qos=1, retain=True),
                    keepalive=5,
                    timeout=5.0,
                ) as client:
                    no_delay(client)  # acks and statuses leave at once (formation.mqtt)
                    # bearings and commands handled as paho decodes them, in arrival order
                    direct_messages(
                        client,
                        {
                            t.bearings: self._on_bearings,
                            t.cmd_fleet: self._on_command,
                            t.cmd_own: self._on_command,
                        },
                        log,
                    )
                    await client.subscribe([(t.bearings, 0), (t.cmd_fleet, 1), (t.cmd_own, 1)])
                    await client.publish(t.status, core.status_payload(), qos=1, retain=True)
                    self.mqtt_connects += 1
                    log.info("MQTT connected to %s", self.broker.describe())
                    backoff = 0.2
                    self.mqtt_connected.set()
                    raise_if_cancelling()
                    pub = asyncio.create_task(self._publisher(client))
                    try:
                        await self._receive(client)
                    finally:
                        self.mqtt_connected.clear()
                        pub.cancel()
                        with contextlib.suppress(asyncio.CancelledError, Exception):
                            await pub
            except aiomqtt.MqttError as exc:
                if is_refusal(exc):
                    # retrying fast will not fix credentials; the control loop goes on
                    backoff = REFUSED_RETRY_S
                    log.error(
                        "MQTT: %s; retrying in %.0f s", refusal_text(exc, self.broker), backoff
                    )
                else:
                    log.warning(
                        "MQTT broker lost or unreachable (%s); retrying in %.1f s", exc, backoff
                    )
            self.mqtt_connected.clear()
            while not self._mqtt_q.empty():
                self._mqtt_q.get_nowait()
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, 2.0) if backoff < REFUSED_RETRY_S else backoff

    async def _receive(self, client: Any) -> None:
        """Until the connection ends: the messages ``direct_messages`` did not take (all of
        them if it could not attach to the client), by the same handlers."""
        core = self.core
        bearings, cmds = core.topics.bearings, (core.topics.cmd_fleet, core.topics.cmd_own)
        async for msg in client.messages:
            topic = msg.topic.value
            payload = msg.payload if isinstance(msg.payload, bytes | str) else b""
            if topic == bearings:
                self._on_bearings(payload)
            elif topic in cmds:
                self._on_command(payload)

    def _on_bearings(self, payload: bytes | str) -> None:
        """A bearing frame: the core's answer is sent before this returns (the setpoint's
        latency, frame in → setpoint handed to the link, goes to the record)."""
        t_in = time.perf_counter()
        core = self.core
        try:
            out = core.on_bearings(payload, self.clock())
        except Exception:
            log.exception("error handling %s (ignored)", core.topics.bearings)
            return
        self._dispatch_now(out)
        if out.setpoint:
            ms = (time.perf_counter() - t_in) * 1e3
            core.loop_ms = ms
            core.record.update_last(latency_ms=ms)
            if len(self.latencies_ms) < 100_000:
                self.latencies_ms.append(ms)

    def _on_command(self, payload: bytes | str) -> None:
        try:
            out = self.core.on_command(payload, self.clock())
        except Exception:
            log.exception("error handling a command (ignored)")
            return
        self._dispatch_now(out)

    async def _publisher(self, client: Any) -> None:
        import aiomqtt

        while True:
            p = await self._mqtt_q.get()
            try:
                # QoS 1 (status, acks) waits for the broker's PUBACK, bounded by the client's
                # timeout; a broken connection also ends _receive, which reconnects
                await client.publish(p.topic, p.payload, qos=p.qos, retain=p.retain)
            except aiomqtt.MqttError as exc:
                self.mqtt_dropped += 1
                log.warning("MQTT publish to %s failed: %s", p.topic, exc)
            raise_if_cancelling()  # a cancellation the publish's wait swallowed

    @property
    def stuck(self) -> bool:
        """A task did not stop within ``STOP_TASKS_TIMEOUT_S`` of its cancellation on exit."""
        return self._stuck

    # -- lifecycle -------------------------------------------------------------------------
    def request_stop(self, reason: str = "signal") -> None:
        """First call: start the handover (Hold/Land) and exit; second call: exit now."""
        self._signals += 1
        if self._signals == 1:
            log.info("%s: handing the vehicle over before exit", reason)
            self._stop.set()
        else:
            log.warning("second %s: exiting now", reason)
            self._exit.set()

    async def run(self, install_signals: bool = True) -> int:
        loop = asyncio.get_running_loop()
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
        # periodic drive: the control rate; event drive: only keep-alives, retries, telemetry
        periodic = self.core.cfg.drive == "periodic"
        period = 1.0 / self.core.sc.rates.control_hz if periodic else 0.05
        # everything built so far (the scenario, numpy, pymavlink's tables, the core) lives as
        # long as the process: frozen out of the collector's sight, a full collection takes
        # microseconds instead of 13-24 ms (52 000 objects, measured on the 2-core machine)
        gc.collect()
        gc.freeze()
        tasks = [
            asyncio.create_task(self._mavlink_reader(), name="mavlink"),
            asyncio.create_task(self._ticker(period), name="tick"),
            asyncio.create_task(self._record_saver(), name="record"),
        ]
        if self.broker is not None:
            tasks.append(asyncio.create_task(self._mqtt(), name="mqtt"))
        try:
            stop_w = asyncio.create_task(self._stop.wait())
            exit_w = asyncio.create_task(self._exit.wait())
            await asyncio.wait([stop_w, exit_w], return_when=asyncio.FIRST_COMPLETED)
            if not self._exit.is_set():
                await self._dispatch(self.core.shutdown(self.clock()))
                limit = self.core.cfg.session.exit_timeout_s + 1.0
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._exit.wait(), limit)
            stop_w.cancel()
            exit_w.cancel()
        finally:
            await self._goodbye()
            for tk in tasks:
                tk.cancel()
            # bounded: a task that does not finish on cancellation (seen once on a loaded
            # machine: the process outlived the launcher's 10 s grace and was SIGKILLed before
            # its record was saved) must not keep the record from being written
            _, stuck = await asyncio.wait(tasks, timeout=STOP_TASKS_TIMEOUT_S)
            self._stuck = bool(stuck)
            if stuck:
                log.warning(
                    "exit: %s did not stop within %.0f s; saving the record anyway",
                    ", ".join(sorted(t.get_name() for t in stuck)),
                    STOP_TASKS_TIMEOUT_S,
                )
            await self.save_record(final=True)
            self._keep_signing_reserve(final=True)
            with contextlib.suppress(Exception):
                await self.link.aclose()
            if install_signals:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)
        ex = self.core.exit
        if ex is not None:
            (log.info if ex.ok else log.error)("exit: %s", ex.detail)
        code = 0 if ex is not None and ex.ok else 1
        if self._stuck and install_signals:  # asyncio.run would wait for the stuck task forever
            for h in logging.getLogger().handlers:
                h.flush()
            os._exit(code)
        return code

    async def _goodbye(self) -> None:
        """Publish the final status and "offline" (retained) if connected, bounded."""
        if not self.mqtt_connected.is_set():
            return
        core = self.core
        deadline = self.clock() + 1.0
        await self._dispatch(
            Outbox(
                mqtt=[
                    Publication(core.topics.status, core.status_payload(), True, 1),
                    Publication(core.topics.status, core.offline_payload(), True, 1),
                ]
            )
        )
        while not self._mqtt_q.empty() and self.clock() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.05)


async def open_companion(
    sc: Scenario,
    cfg: CompanionConfig,
    mavlink_url: str,
    broker: BrokerAddress | None,
    record_path: Path | None = None,
    signing: tuple[MavlinkSigning, TimestampFile] | None = None,
    status_file: Path | None = None,
) -> CompanionApp:
    """Open the link and build the companion (``LinkError`` if the link cannot be opened)."""
    link = await open_stream(mavlink_url)
    local = link.get_extra_info("local")
    log.info(
        "companion %d (%s, %s, drive %s, %s clock) on %s from %s (autopilot sysid %d), broker %s, "
        "fleet %s",
        cfg.agent_id,
        sc.agent(cfg.agent_id).role,
        cfg.controller or sc.controller.kind,
        cfg.drive,
        cfg.clock,
        mavlink_url,
        f"{local[0]}:{local[1]}" if isinstance(local, tuple) else local,
        cfg.sysid,
        broker.describe() if broker else "none",
        sc.fleet,
    )
    if signing is not None:
        log.info("MAVLink 2 signing on (timestamps reserved in %s)", signing[1].path)
    return CompanionApp(
        CompanionCore(
            sc,
            cfg,
            datagram=not mavlink_url.startswith("serial:"),
            signing=None if signing is None else signing[0],
        ),
        link,
        broker,
        record_path,
        reopen=lambda: open_stream(mavlink_url),
        timestamp_file=None if signing is None else signing[1],
        status_file=status_file,
    )


async def run_companion(
    sc: Scenario,
    cfg: CompanionConfig,
    mavlink_url: str,
    broker: BrokerAddress | None,
    record_path: Path | None = None,
    signing: tuple[MavlinkSigning, TimestampFile] | None = None,
    status_file: Path | None = None,
) -> int:
    """Open the link and run until signalled (the CLI's body)."""
    app = await open_companion(sc, cfg, mavlink_url, broker, record_path, signing, status_file)
    return await app.run()


__all__ = ["BrokerAddress", "CompanionApp", "open_companion", "run_companion"]
