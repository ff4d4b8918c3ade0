"""Two `fleet run`s started together on one machine choose different UDP blocks.

``find_base_port`` sees a block as free until the flight's processes have bound it, so two runs
started in the same moment chose the same block and one crashed ("Address already in use";
seen in this project whenever two sessions flew at once). ``PortChoiceLock`` serialises the
choice until the block is bound."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fleet.flight import PortChoiceLock, choose_block, release_when_bound

ROOT = Path(__file__).resolve().parents[1]
FLEET = [sys.executable, "-c", "import sys; from fleet.cli import main; sys.exit(main())"]


def test_a_held_lock_makes_the_next_run_wait_and_then_gives_way(tmp_path: Path) -> None:
    path = tmp_path / "ports.lock"

    async def scenario() -> tuple[bool, bool, float, bool]:
        a, b, c = PortChoiceLock(path), PortChoiceLock(path), PortChoiceLock(path)
        assert await a.acquire(wait_s=1.0)
        # another holder: a short wait gives up (the run then chooses without the lock)
        t0 = time.monotonic()
        gave_up = not await b.acquire(wait_s=0.3)
        waited = time.monotonic() - t0

        async def release_later() -> None:
            await asyncio.sleep(0.2)
            a.release()

        task = asyncio.create_task(release_later())
        got = await c.acquire(wait_s=5.0)  # the event loop runs meanwhile: async wait
        await task
        c.release()
        c.release()  # idempotent
        return gave_up, got, waited, not a.held

    gave_up, got, waited, released = asyncio.run(scenario())
    assert gave_up and 0.3 <= waited < 1.0
    assert got and released


def _two_runs_choose(path: Path, lock: bool) -> list[int]:
    """Two runs in the same moment: each chooses a block, its processes bind it 0.3 s later
    (a shim and companions start), then it releases the lock once the block is bound."""

    class NoLock(PortChoiceLock):
        async def acquire(self, wait_s: float = 30.0) -> bool:
            return True

    async def one_run(bases: list[int], held: list[socket.socket]) -> None:
        lk = PortChoiceLock(path) if lock else NoLock(path)
        base, ports = await choose_block([1, 2, 3], lk, lambda t: None)
        bases.append(base)
        await asyncio.sleep(0.3)  # the processes start and bind their ports
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            with contextlib.suppress(OSError):  # the other run has it: the crash of old
                s.bind(("127.0.0.1", p))
            held.append(s)
        await release_when_bound(lk, ports, lambda: False, timeout_s=2.0)

    async def both() -> list[int]:
        bases: list[int] = []
        held: list[socket.socket] = []
        try:
            await asyncio.gather(one_run(bases, held), one_run(bases, held))
        finally:
            for s in held:
                s.close()
        return bases

    return asyncio.run(both())


def test_two_runs_choosing_together_get_different_blocks_only_with_the_lock(
    tmp_path: Path,
) -> None:
    with_lock = _two_runs_choose(tmp_path / "ports.lock", lock=True)
    assert with_lock[0] != with_lock[1], with_lock
    without = _two_runs_choose(tmp_path / "ports.lock", lock=False)
    assert without[0] == without[1], without  # the race the lock closes


@pytest.mark.integration
def test_two_fleet_runs_started_together_both_fly(tmp_path: Path) -> None:
    procs = []
    for k in (1, 2):
        out = tmp_path / f"run{k}"
        cmd = [*FLEET, "run", "configs/small5.yaml", "--controller", "sta", "--no-lab"]
        cmd += ["--duration", "5", "--set", "metric_window_s=[2,5]", "--no-report"]
        cmd += ["--set", f"fleet=portchoice{k}", "--out", str(out)]
        procs.append(
            subprocess.Popen(
                cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        )
    results = [p.communicate(timeout=240) for p in procs]
    bases = []
    for k, (p, (_, err)) in enumerate(zip(procs, results, strict=True), start=1):
        assert p.returncode == 0, err[-3000:]
        assert "Address already in use" not in err and "already in use" not in err, err[-3000:]
        run = json.loads((tmp_path / f"run{k}" / "sta" / "run.json").read_text())
        assert run["ok"], run
        bases += [
            int(line.split("MAVLink base port ")[1].split(")")[0])
            for line in err.splitlines()
            if "MAVLink base port " in line
        ]
    assert len(bases) == 2 and bases[0] != bases[1], bases
