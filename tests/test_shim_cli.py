"""The ``sitl-shim`` process: options, errors, and the ground-truth record flushed on SIGTERM
and SIGINT."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from sitl_shim.cli import build_parser, main
from sitl_shim.record import read_npz
from tests.shim_support import PAPER, free_udp_base_port

HOLD = 0x03040000


def _scenario(tmp_path: Path) -> Path:
    raw = yaml.safe_load(PAPER.read_text())
    raw["agents"] = raw["agents"][:3]
    raw["graph"] = {"edges": [[1, 2], [1, 3], [2, 3]]}
    raw["fleet"] = "tcli"
    p = tmp_path / "three.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_help_teaches_the_layout(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    out = capsys.readouterr().out
    for needle in ("14580+i", "--lockstep", "swarm/<fleet>/<id>/bearings", "--record", "SIGTERM"):
        assert needle in out


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--speed", "0"], "--speed"),
        (["--set", "spawn=upside-down"], "spawn"),
        (["--broker", "http://x"], "--broker"),
        (["--base-port", "80"], "--base-port"),
        (["--fleet", "a/b"], "--fleet"),
        (["--flight-epoch", "-1"], "--flight-epoch"),
        (["--flight-epoch", "nan"], "--flight-epoch"),
    ],
)
def test_bad_options_exit_2_naming_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], field: str
) -> None:
    assert main([str(_scenario(tmp_path)), *args]) == 2
    assert field in capsys.readouterr().err


def _first(sock: socket.socket, pred: Callable[[Any], bool], timeout_s: float) -> Any:
    """The first message received on ``sock`` that satisfies ``pred`` (None after timeout_s)."""
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data, _ = sock.recvfrom(4096)
        except TimeoutError:
            break
        for m in rx.parse_buffer(data) or []:
            if pred(m):
                return m
    return None


@pytest.mark.integration
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_record_is_flushed_on_signal(
    tmp_path: Path, mosquitto: tuple[str, int], sig: signal.Signals
) -> None:
    host, port = mosquitto
    base = free_udp_base_port(3)
    rec = tmp_path / "out" / "truth.npz"
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", base))  # where vehicle 1 streams
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl_shim.cli",
            str(_scenario(tmp_path)),
            "--realtime",
            "--speed",
            "2",
            "--record",
            str(rec),
            "--base-port",
            str(base),
            "--broker",
            f"mqtt://{host}:{port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        hb = _first(sock, lambda m: m.get_type() == "HEARTBEAT", timeout_s=10.0)
        assert hb is not None, "no heartbeat from the shim process"
        # 0.5 s of sim time (26 frames), seen in vehicle 1's telemetry
        att = _first(
            sock, lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms >= 500, timeout_s=10.0
        )
        assert att is not None, "the shim's sim time did not reach 0.5 s"
        proc.send_signal(sig)
        # what is asserted is the flush, not its speed: under a load of two lockstep fleets
        # beside it, SIGINT's shutdown once took more than 10 s
        _, err = proc.communicate(timeout=30.0)
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode == 0, err.decode()
    assert b"stopped at t=" in err
    r = read_npz(rec)
    T = r["t_s"].shape[0]
    assert T >= 25  # frames at 0, 20, …, 480 ms at least
    np.testing.assert_allclose(np.diff(r["t_s"]), 0.02, atol=1e-9)  # one row per frame
    assert list(r["ids"]) == [1, 2, 3]
    for k in (
        "pos_enu_m",
        "vel_enu_m_s",
        "acc_enu_m_s2",
        "cmd_accel_enu_m_s2",
        "cmd_vel_enu_m_s",
        "dist_enu_m_s2",
    ):
        assert r[k].shape == (T, 3, 3), k
    np.testing.assert_allclose(r["pos_enu_m"][-1, 0], [1.0, 1.0, 5.0], atol=1e-6)  # hovering
    assert (r["custom_mode"] == HOLD).all() and r["armed"].all()
    assert np.isnan(r["cmd_accel_enu_m_s2"]).all()
    meta = r["meta"]
    assert meta["fleet"] == "tcli" and meta["dynamics"] == "ideal"
    assert meta["lockstep"] is False and meta["lockstep_timeouts"] == 0
    assert meta["sensing_hz"] == 50.0 and meta["scenario"]
    assert not list(rec.parent.glob(".*tmp"))  # no temporary left behind


@pytest.mark.integration
async def test_record_is_rewritten_periodically_while_running(tmp_path: Path) -> None:
    import asyncio

    from sitl_shim.server import ShimOptions
    from tests.shim_support import running_shim, small_world

    rec = tmp_path / "truth.npz"
    opts = ShimOptions(
        mqtt=False, base_port=free_udp_base_port(3), record_path=rec, record_every_s=0.3
    )
    async with running_shim(small_world(3), opts):
        for _ in range(100):  # wait (bounded) for the first periodic write
            if rec.exists():
                break
            await asyncio.sleep(0.05)
        assert rec.exists()
        rows_running = read_npz(rec)["t_s"].shape[0]
        assert rows_running >= 1
    rows_final = read_npz(rec)["t_s"].shape[0]
    assert rows_final > rows_running


def test_help_examples_are_real_command_lines() -> None:
    import shlex

    text = build_parser().format_help()
    examples = [ln.split("#")[0].strip() for ln in text.splitlines()]
    examples = [ln for ln in examples if ln.startswith("sitl-shim ")]
    assert len(examples) >= 2, text
    for ex in examples:
        build_parser().parse_args(shlex.split(ex)[1:])  # every example parses


def test_busy_port_names_the_port_and_the_way_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = free_udp_base_port(3)
    taken = base + 40 + 1  # vehicle 2's local port (instance 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", taken))
        rc = main(
            [str(_scenario(tmp_path)), "--no-mqtt", "--base-port", str(base), "--duration", "1"]
        )
    err = capsys.readouterr().err
    assert rc == 1
    assert f"UDP port {taken} (127.0.0.1) is already in use" in err
    assert f"bind {base + 40}..{base + 42}" in err
    assert "Another sitl-shim or PX4 SITL" in err and "--base-port" in err
    assert "Errno" not in err
