"""Shared fixtures: a real Mosquitto broker on a free loopback port (session scoped)."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import free_tcp_port, wait_tcp

MOSQUITTO_CANDIDATES = ("/usr/sbin/mosquitto", "/usr/bin/mosquitto")


def _mosquitto_binary() -> str | None:
    for p in MOSQUITTO_CANDIDATES:
        if Path(p).exists():
            return p
    return shutil.which("mosquitto")


@pytest.fixture(scope="session")
def mosquitto(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, int]]:
    """(host, port) of a Mosquitto broker listening on 127.0.0.1, anonymous access."""
    binary = _mosquitto_binary()
    if binary is None:
        if os.environ.get("CI"):  # CI must exercise the broker, never skip it
            pytest.fail("mosquitto is not installed: .ci/run installs it with `make mosquitto`")
        pytest.skip("mosquitto is not installed (make mosquitto)")
    port = free_tcp_port()
    d = tmp_path_factory.mktemp("mosquitto")
    conf = d / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    log = (d / "mosquitto.log").open("wb")
    proc = subprocess.Popen([binary, "-c", str(conf)], stdout=log, stderr=subprocess.STDOUT)
    try:
        if not wait_tcp("127.0.0.1", port, timeout_s=10.0):
            raise RuntimeError(f"mosquitto did not listen on 127.0.0.1:{port} within 10 s")
        yield ("127.0.0.1", port)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
        log.close()
