"""Simulation host mode: several companions in one ``companion-host`` process
(``fleet run --companions-per-process N``), the same companion code as one process per vehicle.

Unit: how vehicles are grouped into processes and how the host's command line is split.
Integration: a host process with two companions signalled (both records saved, log lines
named); small5 flown in host mode and one process per vehicle (the same summary quality);
Ctrl-C in host mode (held, stopped, nothing left behind)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.host import split_groups
from fleet.flight import host_argv, process_groups, process_name
from tests.helpers import SMALL5, free_udp_port, wait_until
from tests.test_fleet_e2e import FLEET, ROOT, _fleet, _procs_mentioning

HOST = [sys.executable, "-c", "import sys; from companion.host import main; sys.exit(main())"]


def test_process_groups_are_even_and_in_id_order() -> None:
    ids = list(range(1, 31))
    assert process_groups(ids, 1) == [[i] for i in ids]
    g = process_groups(ids, 16)
    assert [len(x) for x in g] == [15, 15] and [i for x in g for i in x] == ids
    assert [len(x) for x in process_groups(ids, 30)] == [30]
    assert [len(x) for x in process_groups(ids, 100)] == [30]
    assert [len(x) for x in process_groups(list(range(1, 11)), 4)] == [4, 3, 3]
    with pytest.raises(ValueError):
        process_groups(ids, 0)
    assert process_name([3], hosted=False) == "companion-3"
    assert process_name([1, 2, 3], hosted=True) == "companions-1-3"


def test_host_command_line_round_trips() -> None:
    groups = [["--id", "1", "--scenario", "s.yaml"], ["--id", "2", "--scenario", "s.yaml"]]
    argv = host_argv(groups, prog=["companion-host"])
    assert argv == ["companion-host", "--", *groups[0], "--", *groups[1]]
    assert split_groups(argv[1:]) == ([], groups)
    assert split_groups(["-v", "--", "--id", "1", "--"]) == (["-v"], [["--id", "1"]])


def test_host_usage_errors_name_the_companion(tmp_path: Path) -> None:
    r = subprocess.run([*HOST], capture_output=True, text=True, timeout=30, check=False)
    assert r.returncode == 2 and "no companion given" in r.stderr
    bad = ["--", "--id", "1", "--scenario", str(SMALL5), "--", "--id", "2", "--scenario", "nope"]
    r = subprocess.run([*HOST, *bad], capture_output=True, text=True, timeout=30, check=False)
    assert r.returncode == 2 and "in companion 2" in r.stderr, r.stderr
    twice = ["--", "--id", "1", "--scenario", str(SMALL5)] * 2
    r = subprocess.run([*HOST, *twice], capture_output=True, text=True, timeout=30, check=False)
    assert r.returncode == 2 and "agent 1 given twice" in r.stderr, r.stderr


@pytest.mark.integration
def test_host_signal_stops_every_companion_and_saves_each_record(
    tmp_path: Path, mosquitto: tuple[str, int]
) -> None:
    host, port = mosquitto
    groups = []
    for vid in (1, 3):
        groups.append(
            [
                "--id",
                str(vid),
                "--scenario",
                str(SMALL5),
                "--mavlink",
                f"udpin://127.0.0.1:{free_udp_port()}",  # no autopilot there
                "--broker",
                f"mqtt://{host}:{port}",
                "--record",
                str(tmp_path / f"companion-{vid}.npz"),
                "--set",
                f"fleet=host-{port}",
            ]
        )
    log = tmp_path / "host.log"
    with log.open("wb") as f:
        p = subprocess.Popen(host_argv(groups, HOST), stderr=f, cwd=ROOT)
    try:
        assert wait_until(lambda: "2 companions running" in log.read_text(), 30.0), log.read_text()
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
    text = log.read_text()
    assert rc == 0, text  # nothing to hand over: no autopilot was ever seen
    for vid in (1, 3):
        assert f"companion[{vid}] INFO MQTT connected" in text, text
        rec = np.load(tmp_path / f"companion-{vid}.npz")
        assert json.loads(str(rec["meta_json"]))["id"] == vid


def _median(out: Path) -> float:
    s = json.loads((out / "summary.json").read_text())
    assert not s["sta"]["diverged"]
    return float(s["sta"]["table_ii"]["median"])


@pytest.mark.integration
def test_host_mode_flies_small5_like_one_process_per_vehicle(tmp_path: Path) -> None:
    common = ["configs/small5.yaml", "--controller", "sta", "--duration", "8", "--no-lab"]
    common += ["--set", "metric_window_s=[4,8]"]
    medians = {}
    for mode, extra in (("process", []), ("host", ["--companions-per-process", "3"])):
        out = tmp_path / mode
        r = _fleet(["run", *common, "--out", str(out), *extra], timeout_s=180)
        assert r.returncode == 0, r.stderr[-3000:]
        assert _procs_mentioning(str(out)) == []
        run = json.loads((out / "sta" / "run.json").read_text())
        assert run["ok"] and run["lockstep_timeouts"] == 0, run
        medians[mode] = _median(out)
        for vid in (1, 2, 3, 4, 5):
            assert (out / "sta" / f"companion-{vid}.npz").exists()
        logs = sorted(p.name for p in (out / "sta" / "logs").iterdir())
        if mode == "host":
            assert logs == ["companions-1-3.log", "companions-4-5.log", "shim.log"], logs
            assert "5 companions started in 2 processes" in r.stderr
            assert set(run["exit_codes"]) == {"companions-1-3", "companions-4-5", "shim"}, run
    # not identical: the wait for 'ready' runs in real time, so t0 and the state at t0 differ
    # from run to run (in either mode); the formation error must be as good
    print(f"small5 STA median e_m over [4, 8] s: {medians}")
    assert medians["host"] < 0.01 and medians["process"] < 0.01, medians
    assert medians["host"] == pytest.approx(medians["process"], rel=0.1), medians


@pytest.mark.integration
def test_ctrl_c_in_host_mode_holds_and_stops_everything(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = subprocess.Popen(
        [
            *FLEET,
            "run",
            "configs/small5.yaml",
            "--controller",
            "sta",
            "--out",
            str(out),
            "--no-report",
            "--companions-per-process",
            "5",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        started = False
        assert p.stderr is not None
        while time.monotonic() < deadline and not started:
            line = p.stderr.readline()
            started = "start, t0" in line
            if not line and p.poll() is not None:
                break
        assert started, "the flight never started"
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
    assert p.returncode == 130, err[-2000:]
    assert _procs_mentioning(str(out)) == []
    run = json.loads((out / "sta" / "run.json").read_text())
    assert not run["ok"] and run["reason"] == "interrupted"
    assert run["exit_codes"]["companions-1-5"] == 0, run  # every companion confirmed its Hold
    log = (out / "sta" / "logs" / "companions-1-5.log").read_text()
    for vid in (1, 2, 3, 4, 5):
        assert (out / "sta" / f"companion-{vid}.npz").exists()
        assert f"companion[{vid}] INFO exit:" in log, log[-2000:]


def test_ring30_is_the_generator_output_and_rigid() -> None:
    from formation.scenario import load_scenario, load_yaml
    from tools.stacked_rings import ring_raw, ring_yaml

    path = ROOT / "configs" / "ring30.yaml"
    assert path.read_text() == ring_yaml(3)  # regenerate: python -m tools.stacked_rings 3
    sc = load_scenario(path)  # validated: bearing rigid, B_ff nonsingular
    assert sc.n == 30 and sc.leader_ids == (1, 26)
    # two rings reproduce ring20's places and graph
    ref, two = load_yaml(ROOT / "configs" / "ring20.yaml"), ring_raw(2)
    assert sorted(map(tuple, two["graph"]["edges"])) == sorted(map(tuple, ref["graph"]["edges"]))
    assert [a["desired"] for a in two["agents"]] == [a["desired"] for a in ref["agents"]]
