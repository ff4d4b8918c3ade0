"""What goes on a vehicle stays lean: the companion's install needs numpy, pyyaml, pydantic,
pymavlink, aiomqtt (and its paho-mqtt, which the shim also uses directly) and pyserial-asyncio
only; plotting (matplotlib) and the embedded broker
(amqtt) are the ``[fleet]`` extra, and importing and starting the companion loads neither."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest

from tests.helpers import SMALL5, free_udp_port

FLEET_ONLY = ("matplotlib", "amqtt")
LEAN = {"numpy", "pyyaml", "pydantic", "pymavlink", "aiomqtt", "paho-mqtt", "pyserial-asyncio"}


def _name(req: str) -> str:
    return re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0].lower()


def test_the_base_install_requires_only_the_lean_set() -> None:
    reqs = metadata.requires("bearing-formation") or []
    base = {_name(r) for r in reqs if "extra ==" not in r}
    fleet = {_name(r) for r in reqs if re.search(r"extra == .fleet.", r)}
    assert base == LEAN, base
    assert set(FLEET_ONLY) <= fleet, fleet


@pytest.mark.integration
def test_starting_the_companion_loads_neither_matplotlib_nor_amqtt(tmp_path: Path) -> None:
    """Run the real ``companion`` entry point until it is up (bound to its MAVLink port and
    trying its broker), stop it with SIGTERM and list every module it had loaded."""
    out = tmp_path / "modules.json"
    port = free_udp_port()
    code = (
        "import atexit, json, sys\n"
        f"atexit.register(lambda: open({str(out)!r}, 'w').write(json.dumps(sorted(sys.modules))))\n"
        "from companion.cli import main\n"
        "sys.exit(main())\n"
    )
    argv = [
        sys.executable,
        "-c",
        code,
        "--id",
        "3",
        "--scenario",
        str(SMALL5),
        "--mavlink",
        f"udpin://127.0.0.1:{port}",
        "--broker",
        f"mqtt://127.0.0.1:{free_udp_port()}",  # nobody there: it keeps retrying, as designed
    ]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    seen: list[str] = []
    deadline = time.monotonic() + 30.0
    try:
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            seen.append(line)
            if "MQTT broker lost or unreachable" in line:  # the asyncio shell is running
                break
        assert any("companion 3 (follower" in s for s in seen), "".join(seen)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20.0)
    loaded = json.loads(out.read_text())
    top = {m.split(".")[0] for m in loaded}
    assert "companion" in top and "pymavlink" in top and "aiomqtt" in top
    for heavy in FLEET_ONLY:
        assert heavy not in top, f"the companion loaded {heavy}"
    assert "fleet" not in top


def test_fleet_without_its_extra_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import builtins

    import fleet.cli

    real_import = builtins.__import__

    def no_matplotlib(name: str, *args: object, **kwargs: object) -> object:
        if name.split(".")[0] == "matplotlib":
            raise ModuleNotFoundError(f"No module named {name!r}", name="matplotlib")
        return real_import(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    for m in [m for m in sys.modules if m.startswith(("matplotlib", "fleet.plots", "fleet.lab"))]:
        monkeypatch.delitem(sys.modules, m)
    rc = fleet.cli.main(["lab", str(SMALL5), "--plot", str(Path("/tmp/x-plots")), "--quiet"])
    assert rc == 2
    assert "the fleet tools need the [fleet] extra" in capsys.readouterr().err
