"""``companion-host``: several companions in one process, for simulation only.

    companion-host [-v] -- COMPANION_ARGS [-- COMPANION_ARGS ...]

Each group after a ``--`` is exactly one ``companion`` command line (``companion --help``), parsed
by the same ``companion.cli.parse_companion`` and run by the same ``companion.app.CompanionApp``
around the same ``CompanionCore``: each keeps its own MAVLink endpoint, MQTT session (client id,
last will), record file and session state machine; only the event loop and the interpreter are
shared. That is what a simulation of many vehicles on one computer saves: one Python process
(~50 MB, an event loop, its wakeups) per vehicle. A vehicle still runs one ``companion`` process
(`fleet run` does so by default; ``--companions-per-process N`` groups them).

Start: the companions are opened in order, each after the previous one's MQTT session is up (or
5 s), as the launcher staggers processes. SIGTERM/SIGINT: every companion hands its vehicle over
(Hold or Land confirmed) and saves its record, as one process per vehicle would; a second signal
exits now. One companion ending on its own (an error) ends the host: the others are stopped the
same way and the exit status is 1, so that a launcher sees the crash. Exit status: 0 when every
companion confirmed its handover, 1 otherwise, 2 on a usage or configuration error (naming the
group). Log lines say which companion wrote them (``companion[3]``).
"""

from __future__ import annotations

import asyncio
import contextvars
import gc
import logging
import os
import signal
import sys
from collections.abc import Sequence

from companion.app import CompanionApp, open_companion
from companion.cli import CompanionLaunch, parse_companion
from companion.transport import LinkError
from formation.errors import ConfigError

log = logging.getLogger("companion.host")

AGENT: contextvars.ContextVar[str] = contextvars.ContextVar("companion_agent", default="host")
CONNECT_STAGGER_S = 5.0  # wait this long for a companion's MQTT session before the next one

USAGE = "usage: companion-host [-v] -- COMPANION_ARGS [-- COMPANION_ARGS ...]"


class _AgentFilter(logging.Filter):
    """Tags every record with the companion whose task wrote it (a context variable)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.agent = AGENT.get()
        return True


def split_groups(argv: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """``[host options] -- group -- group ...`` → (host options, groups); empty groups dropped."""
    head: list[str] = []
    groups: list[list[str]] = []
    cur: list[str] | None = None
    for a in argv:
        if a == "--":
            if cur:
                groups.append(cur)
            cur = []
        elif cur is None:
            head.append(a)
        else:
            cur.append(a)
    if cur:
        groups.append(cur)
    return head, groups


async def run_host(
    launches: Sequence[CompanionLaunch],
    install_signals: bool = True,
    stagger_s: float = CONNECT_STAGGER_S,
) -> int:
    """Run every companion of ``launches`` on this event loop until signalled (or until one
    ends on its own: then all). 0 if every companion confirmed its handover, else 1."""
    loop = asyncio.get_running_loop()
    apps: list[CompanionApp] = []
    tasks: dict[asyncio.Task[int], int] = {}
    stopping = False

    def stop_all(reason: str) -> None:
        nonlocal stopping
        stopping = True
        for app in apps:
            app.request_stop(reason)

    if install_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop_all, signal.Signals(sig).name)
    failed = False
    try:
        for la in launches:
            if stopping:
                break
            token = AGENT.set(str(la.cfg.agent_id))
            try:  # the companion's tasks inherit this context: their log lines name it
                try:
                    app = await open_companion(
                        la.sc,
                        la.cfg,
                        la.mavlink_url,
                        la.broker,
                        la.record,
                        la.signing,
                        la.status_file,
                    )
                except LinkError as exc:
                    log.error("companion %d: %s", la.cfg.agent_id, exc)
                    failed = True
                    stop_all("start failed")
                    break
                # the periodic record saves one after another, not all in the same moment (10
                # at once held the loop past the shim's 0.5 s lockstep timeout on a loaded machine)
                app.record_phase_s = len(apps) * la.cfg.record_every_s / len(launches)
                apps.append(app)
                task = asyncio.create_task(
                    app.run(install_signals=False), name=f"companion-{la.cfg.agent_id}"
                )
                tasks[task] = la.cfg.agent_id
            finally:
                AGENT.reset(token)
            # one MQTT session connecting at a time, as the launcher starts processes
            conn = asyncio.create_task(app.mqtt_connected.wait())
            await asyncio.wait({conn, task}, timeout=stagger_s, return_when="FIRST_COMPLETED")
            conn.cancel()
        # what start-up made (modules, scenarios, cores) lives as long as the process: out of
        # the collector's way, so that a full collection scans what the flight allocates only
        # (one heap holds every companion's objects here, and a long pause holds the lockstep)
        gc.freeze()
        log.info("%d companions running in process %d", len(apps), os.getpid())
        pending = set(tasks)
        while pending:
            done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            if not stopping:
                who = ", ".join(str(tasks[t]) for t in done)
                log.error("companion %s ended on its own: stopping the other companions", who)
                failed = True
                stop_all("a companion ended")
    finally:
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
    codes = {}
    for t, vid in tasks.items():
        err = t.exception() if not t.cancelled() else None
        if err is not None:
            log.error("companion %d failed: %r", vid, err)
        codes[vid] = 1 if t.cancelled() or err is not None else t.result()
    code = 1 if failed or any(c != 0 for c in codes.values()) else 0
    if any(app.stuck for app in apps):  # asyncio.run would wait for a stuck task forever
        for h in logging.getLogger().handlers:
            h.flush()
        os._exit(code)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    head, groups = split_groups(sys.argv[1:] if argv is None else argv)
    if any(h in ("-h", "--help") for h in head):
        print(USAGE + "\n\n" + (__doc__ or "").split("\n\n", 2)[2])
        return 0
    unknown = [h for h in head if h not in ("-v", "--verbose")]
    if unknown or not groups:
        print(USAGE, file=sys.stderr)
        why = f"unknown option {unknown[0]}" if unknown else "no companion given"
        print(f"companion-host: error: {why}", file=sys.stderr)
        return 2
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_AgentFilter())
    handler.setFormatter(
        logging.Formatter("%(asctime)s companion[%(agent)s] %(levelname)s %(message)s")
    )
    logging.basicConfig(level=logging.INFO, handlers=[handler])
    launches: list[CompanionLaunch] = []
    ids: set[int] = set()
    for k, g in enumerate(groups, 1):
        try:
            la = parse_companion(g)
        except ConfigError as exc:
            print(f"companion-host: error in companion {k} ({' '.join(g)}): {exc}", file=sys.stderr)
            return 2
        except SystemExit as exc:  # argparse has printed why
            print(f"companion-host: in companion {k}: {' '.join(g)}", file=sys.stderr)
            return int(exc.code) if isinstance(exc.code, int) else 2
        if la.cfg.agent_id in ids:
            print(f"companion-host: error: agent {la.cfg.agent_id} given twice", file=sys.stderr)
            return 2
        ids.add(la.cfg.agent_id)
        launches.append(la)
    if head or any(la.verbose for la in launches):
        logging.getLogger().setLevel(logging.DEBUG)
    try:
        return asyncio.run(run_host(launches))
    except KeyboardInterrupt:
        return 1


if __name__ == "__main__":
    sys.exit(main())
