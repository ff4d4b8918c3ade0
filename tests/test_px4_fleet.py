"""The product against the real PX4 v1.16 SITL + SIH binary (``PX4_SIH_DIR``, default
``../shared/px4``; skipped, with that reason, only where it is missing).

0. In CI: a short 5-vehicle formation flown to convergence on five PX4s
   (``configs/small5-px4-wide.yaml``: small5-px4 spread out for GPS-grade estimates, PX4's EKF2
   told SIH's IMU noise), booted 2 s apart, 10 s held, 30 s of formation (~100 s of wall time).
1. Slow tests, small5-px4 with PX4's default EKF2: a 5-vehicle fleet through ``fleet run
   --autopilot px4-sih``, every PX4 booted 2 s after the previous one (separate boot clocks),
   takeoff to the scenario's altitude, form-up, 20 s held at the initial positions before the
   start, the formation flown on the UTC fleet clock, and at the end SIGTERM → Hold confirmed;
   every PX4 stopped.
2. One vehicle, one companion, bearings published by the test: OFFBOARD confirmed from the
   heartbeat, a foreign system's traffic dropped and counted, and after a SIGKILL of the
   companion PX4's own offboard-loss failsafe.

The fleet run goes into a private network namespace when ``unshare -n`` works (root), so that
no other process on the machine can sit on PX4's shared remote port 14549."""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from companion.record import load_record
from fleet.px4 import (
    DEFAULT_ORIGIN,
    FLEET_PARAMS,
    Px4Link,
    Px4Sih,
    Px4StartError,
    default_px4_dir,
    home_of,
    netns_prefix,
)
from tests.helpers import ROOT

pytestmark = pytest.mark.integration

PX4_DIR = default_px4_dir()
BIN = Path(sys.executable).parent
NEEDS_PX4 = pytest.mark.skipif(
    not (PX4_DIR / "px4-sih").exists(),
    reason=f"no PX4 SITL build at {PX4_DIR} (set PX4_SIH_DIR to one with px4-sih, bin/, etc/)",
)
POSCTL, HOLD, LAND, OFFBOARD = 0x00030000, 0x03040000, 0x06040000, 0x00060000


@pytest.fixture(scope="module")
def px4_fleet_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    out = tmp_path_factory.mktemp("px4fleet") / "run"
    cmd = [
        *netns_prefix(),
        str(BIN / "fleet"),
        "run",
        str(ROOT / "configs" / "small5-px4.yaml"),
        "--autopilot",
        "px4-sih",
        "--px4",
        str(PX4_DIR),
        "--controller",
        "sta",
        "--duration",
        "30",
        "--set",
        "metric_window_s=[15, 30]",
        "--hold-before-start",
        "20",
        "--px4-boot-stagger",
        "2",
        "--no-lab",
        "--out",
        str(out),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    yield out, r.stderr + f"\nexit {r.returncode}"


@pytest.fixture(scope="module")
def px4_ci_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str, int]]:
    out = tmp_path_factory.mktemp("px4ci") / "run"
    yield fly_px4_fleet(out, ROOT / "configs" / CI_SCENARIO)


def fly_px4_fleet(out: Path, scenario: Path, *extra: str) -> tuple[Path, str, int]:
    """``fleet run SCENARIO --autopilot px4-sih`` as CI flies it (STA, PX4s booted 2 s apart,
    10 s held, in a private network namespace where the machine allows one) with ``extra``
    arguments → (out, its stderr, its exit code)."""
    cmd = [*netns_prefix(), str(BIN / "fleet"), "run", str(scenario), *extra]
    cmd += ["--autopilot", "px4-sih", "--px4", str(PX4_DIR), "--controller", "sta"]
    cmd += ["--hold-before-start", "10", "--px4-boot-stagger", "2", "--no-lab", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    return out, r.stderr, r.returncode


CI_SCENARIO = "small5-px4-wide.yaml"


@NEEDS_PX4
def test_a_short_px4_formation_flies_to_convergence(px4_ci_run: tuple[Path, str, int]) -> None:
    """Five real PX4s (booted 2 s apart) take off, form up, hold 10 s, fly 30 s of formation on
    the fleet's clock and converge; nobody comes within the 0.5 m safety radius at any time in
    the air; at the end Hold is confirmed and every PX4 is stopped.

    The configuration is not PX4's stock EKF: ``conditions/px4-sih-ekf.yaml`` sets EKF2_ACC_NOISE
    1.0 and EKF2_GYR_NOISE 0.1 (SIH's IMU noise is larger than EKF2's defaults assume; the
    sensors themselves are PX4's defaults), which takes the EKF's per-boot error from 0.06-0.40 m
    sd to 0.03-0.15 m; and the formation is small5's at 1.5x spacing. The default-EKF small5-px4
    runs are the slow tests below. The tolerances come from the boots measured below the test."""
    out, full_log, rc = px4_ci_run
    log = full_log[-4000:]
    run = json.loads((out / "sta" / "run.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert run["ok"] and rc == 0, log
    assert summary["autopilot"] == "px4-sih" and summary["complete"], log
    # the safety radius holds in the air before the start (takeoff, form-up, hold) and in the
    # formation: nothing in `failed`, and both minima checked by number
    assert not summary["failed"], (summary["failed"], _stalled_s(out))
    s, floor = summary["sta"], summary["leader_floor"]["sta"]
    hold = summary["stack"]["sta"]["hold"]
    assert s["min_separation_m"] >= 0.5 and hold["min_separation_m"] >= 0.5, (s, hold)
    truth = np.load(out / "sta" / "truth.npz")
    ids, tt = list(truth["ids"]), truth["t_s"]
    initial_z = {1: 4.0, 2: 4.0, 3: 4.3, 4: 3.4, 5: 2.2}
    for vid in (1, 2, 3, 4, 5):
        cols, meta = load_record(out / "sta" / f"companion-{vid}.npz")
        names = {int(k): v for k, v in meta["phase_names"].items()}
        phases = [names[int(p)] for p in cols["phase"]]
        for want in ("takeoff", "form_up", "ready", "formation"):
            assert want in phases, (vid, sorted(set(phases)))
        # asked PX4 for only the telemetry it reads, as on a vehicle, and PX4 accepted each
        streams = meta["streams"]
        assert streams["acked"] and set(streams["acked"]) == set(streams["asked_hz"]), streams
        assert set(streams["acked"].values()) == {0}, streams  # MAV_RESULT_ACCEPTED
        # took off to the scenario's altitude: in `ready`, SIH's truth within 0.5 m of it
        ready = np.array([p == "ready" for p in phases])
        in_ready = (tt >= cols["t_s"][ready][0]) & (tt <= cols["t_s"][ready][-1])
        z = float(np.median(truth["pos_enu_m"][in_ready, ids.index(vid), 2]))
        assert abs(z - initial_z[vid]) < 0.5, (vid, z)
        text = (out / "sta" / "logs" / f"companion-{vid}.log").read_text()
        assert "mode confirmed by the heartbeat (mode OFFBOARD" in text
        held = "mode confirmed by the heartbeat (mode AUTO.LOITER" in text
        assert held or "AUTO.LOITER confirmed" in text, text[-2000:]
    # held at the initial positions: the issue's 0.3 m in PX4's estimate, 0.5 m in SIH's truth
    assert hold["held_s"] >= 8.0 and hold["est_rms_m"] <= 0.3, hold
    for vid, h in hold["vehicles"].items():
        assert h["truth_rms_m"] <= 0.5, (vid, h)
    # started together on the fleet's clock although every PX4 has its own boot clock: within
    # one control period (20 ms) of each other. The first formation sample is 5-26 ms after t0,
    # once 195 ms for all five alike (the shared bearing stream stalled at a load of 16)
    lag = hold["start_lag_s"]
    assert lag[1] - lag[0] <= 0.02 + 1e-9 and 0.0 <= lag[0] <= 0.5, hold
    # converged: e_m fell from its start to within E_M_ABOVE_FLOOR of the leader floor (the
    # e_m the leaders' true geometry allows), and below E_M_SHARE of where it started
    em0 = _e_m_at_start(out)
    med = s["table_ii"]["median"]
    why = (s["table_ii"], floor, em0, _stalled_s(out))
    assert med <= floor["median"] + E_M_ABOVE_FLOOR, why
    assert med <= E_M_SHARE * em0, why
    assert not s["diverged"], why
    # every PX4 this run started is stopped (others' PX4s may run on a shared machine)
    assert_px4s_stopped(full_log, 5)


# Twelve boots of this test's configuration in a row with the file's gains since 2026-12-17
# (benchmarks/results/px4-small5-px4-wide.json, quiet machine, load average 1.3-6.3), min .. max:
# e_m median over [15, 30] s 0.027 .. 0.042, leader floor 0.014 .. 0.032, so 0.010 .. 0.017 above
# it; e_m median / e_m at the start 0.14 .. 0.24; min separation 1.79 m in the formation and
# 1.18 m in the air before it; the hold: 0.15 .. 0.16 m RMS by the estimate (fleet), at most
# 0.32 m RMS in truth (any vehicle); every boot started all five in the same control period;
# 74 .. 78 s of wall time per run. With small5-px4's gains before, twelve boots that the machine
# kept up with (px4-small5-px4-wide-small5-gains.json, load average 4-20): e_m median 0.037 ..
# 0.084, 0.015 .. 0.056 above the floor, 0.13 .. 0.41 of the start, 79 .. 121 s per run; a 13th
# boot, at a load of 20-25 (other jobs), stalled the bearing stream 4.6 s and diverged (e_m
# 0.29): this test needs a machine that is not overloaded, and its failure message says how long
# the stream stalled. The bounds below leave room for a loaded CI machine.
E_M_ABOVE_FLOOR = 0.1
E_M_SHARE = 0.6


def _stalled_s(out: Path) -> str:
    """For a failure message: how long the bearing stream stalled (gaps > 0.1 s) in the
    formation. 0.5-1.9 s of 30 s in the boots that converged; an overloaded machine (load average
    20-25 on 2 cores) stalled it 4.6 s in 21 gaps and that boot diverged (e_m 0.29)."""
    truth = np.load(out / "sta" / "truth.npz")
    t0 = float(json.loads((out / "sta" / "run.json").read_text())["t0_s"])
    t = np.asarray(truth["t_s"], dtype=float) - t0
    dt = np.diff(np.sort(t[(t >= 0.0) & (t <= 30.0)]))
    return f"bearing stream stalled {dt[dt > 0.1].sum():.2f} s in {int((dt > 0.1).sum())} gaps"


def _e_m_at_start(out: Path) -> float:
    """Median e_m over the first second of the formation (SIH truth)."""
    from fleet.metrics import e_m_series
    from formation.scenario import load_scenario

    sc = load_scenario(out / "scenario.yaml")
    truth = np.load(out / "sta" / "truth.npz")
    t0 = float(json.loads((out / "sta" / "run.json").read_text())["t0_s"])
    ids = [int(i) for i in truth["ids"]]
    t = np.asarray(truth["t_s"], dtype=float) - t0
    pos = np.asarray(truth["pos_enu_m"], dtype=float)[:, [ids.index(i) for i in sc.ids]]
    em = e_m_series(pos, sc.row_edges(), sc.desired_edge_bearings(), len(sc.follower_ids))
    return float(np.median(em[(t >= 0.0) & (t <= 1.0)]))


# The two small5 tests below are slow (make test-all), not in CI: they fly small5-px4 with
# PX4's default EKF2, which over-trusts SIH's noisy IMU and dead-reckons a new error every boot
# (docs/px4-observations.md (n)); in 3 of 8 fleet runs one such draw broke a bound (a vehicle's
# estimate hold 0.31 m; a height 0.64 m off; two vehicles 0.46 m apart), and of 4 boots since
# 3 failed (all "diverged"; 0.33 m close in the hold, vehicles 1 and 5 of small5-px4's 1.36 m,
# now a failure of the run; 0.38 m close in the formation). The CI test above flies the
# configuration that passed every boot (benchmarks/results/px4-small5-px4-*.json).
@NEEDS_PX4
@pytest.mark.slow
def test_a_px4_fleet_takes_off_forms_up_holds_and_starts_together(
    px4_fleet_run: tuple[Path, str],
) -> None:
    out, log = px4_fleet_run
    run = json.loads((out / "sta" / "run.json").read_text())
    assert run["ok"], log[-3000:]
    sc_ids = (1, 2, 3, 4, 5)
    initial = {1: (1.0, 0.0, 3.0), 2: (-1.0, 0.0, 3.0), 3: (0.3, 1.8, 3.2)}
    initial |= {4: (-0.3, -1.2, 2.6), 5: (0.4, 0.2, 1.8)}
    truth = np.load(out / "sta" / "truth.npz")
    ids = list(truth["ids"])
    instances = json.loads(str(truth["meta_json"]))["instances"]
    hold = json.loads((out / "summary.json").read_text())["stack"]["sta"]["hold"]
    for vid in sc_ids:
        cols, meta = load_record(out / "sta" / f"companion-{vid}.npz")
        names = {int(k): v for k, v in meta["phase_names"].items()}
        phases = [names[int(p)] for p in cols["phase"]]
        for want in ("takeoff", "form_up", "ready", "formation"):
            assert want in phases, (vid, sorted(set(phases)))
        # held at the initial position in `ready` (20 s): PX4's estimate and SIH's truth
        h = hold["vehicles"][str(vid)]
        assert h["held_s"] >= 18.0
        # PX4 holding its own estimate: 0.19-0.31 m RMS per vehicle seen (the estimate itself
        # jumps as GPS is fused); the fleet within the 0.3 m, any vehicle within 0.4 m
        assert h["est_rms_m"] <= 0.4, (vid, h)
        # truth: PX4's own EKF error on simulated GPS (a new draw every boot: 0.45-0.94 m RMS
        # per vehicle and 0.51-0.76 m for the fleet seen) is what is left once it holds its
        # estimate, outside anything the companion sees; a zero-acceleration hold drifted
        # metres (issue 8), and this bound catches that
        assert h["truth_rms_m"] <= 1.5, (vid, h)
        # the takeoff climbed to the scenario's altitude (truth, within PX4's height error)
        ready = np.array([p == "ready" for p in phases])
        tt = truth["t_s"]
        in_ready = (tt >= cols["t_s"][ready][0]) & (tt <= cols["t_s"][ready][-1])
        z = truth["pos_enu_m"][in_ready, ids.index(vid), 2]
        assert abs(float(np.median(z)) - initial[vid][2]) < 0.5
        # PX4 instance N has sysid N+1 (not the agent id): the companion locked onto that one
        assert meta["autopilot_sysid"] == instances[str(vid)] + 1
    assert hold["truth_rms_m"] <= 1.0 and hold["est_rms_m"] <= 0.3, hold
    # booted 2 s apart, each PX4 on its own clock: the fleet's clock starts them together,
    # within a control period of t0
    assert 0.0 <= hold["start_lag_s"][0] <= hold["start_lag_s"][1] <= 0.02 + 1e-9, hold
    # OFFBOARD from the heartbeat, and at the end SIGTERM → Hold confirmed by every companion
    for vid in sc_ids:
        text = (out / "sta" / "logs" / f"companion-{vid}.log").read_text()
        assert "mode confirmed by the heartbeat (mode OFFBOARD" in text
        # Hold from the fleet's `hold` at the end, or from SIGTERM if that came first
        held = "mode confirmed by the heartbeat (mode AUTO.LOITER" in text
        assert held or "AUTO.LOITER confirmed" in text, text[-2000:]
    # every PX4 stopped by its PID (others' PX4s may run on a shared machine)
    assert_px4s_stopped(log, 5)


@NEEDS_PX4
@pytest.mark.slow
def test_the_px4_formation_converges_to_the_leader_floor(px4_fleet_run: tuple[Path, str]) -> None:
    """On PX4 the leaders fly on their EKF estimate (simulated GPS): their true geometry bends,
    and the e_m it allows (the leader floor) is what the followers can reach."""
    out, _ = px4_fleet_run
    summary = json.loads((out / "summary.json").read_text())
    s = summary["sta"]
    floor = summary["leader_floor"]["sta"]
    assert summary["autopilot"] == "px4-sih"
    assert s["min_separation_m"] >= 0.5
    assert s["table_ii"]["median"] <= floor["median"] + 0.12, (s["table_ii"], floor)
    # the floor is a new draw every boot (0.055-0.14 seen), so e_m is judged against it above,
    # not against a fixed number; positions are scored against the scenario's geometry, which
    # the leaders' EKF error shifts (up to ~1 m up): 1.25 m seen; diverged is metres more
    assert s["pos_err_final_m"] < 2.0


@NEEDS_PX4
@pytest.mark.slow
def test_paper10_flies_on_ten_px4s(tmp_path: Path) -> None:
    """The paper's formation on 10 real PX4 instances (~1 core of PX4s, ~2 min) as README
    measures it: ``configs/paper10-px4-wide.yaml`` (paper10-px4 with EKF2 told SIH's IMU noise
    and the lower layer starting 1.5 m lower), the companions in one host process, 20 s held:
    every flight completes, nobody comes within 0.5 m before the start or in the formation, and
    e_m stays within 0.1 of the leader floor (measured 0.025-0.032 above it in 2 of 3 boots; the
    third diverged, README "Flying real PX4")."""
    out = tmp_path / "run"
    cmd = [
        *netns_prefix(),
        str(BIN / "fleet"),
        "run",
        str(ROOT / "configs" / "paper10-px4-wide.yaml"),
    ]
    cmd += ["--autopilot", "px4-sih", "--px4", str(PX4_DIR), "--controller", "sta"]
    cmd += ["--companions-per-process", "10", "--hold-before-start", "20"]
    cmd += ["--duration", "40", "--set", "metric_window_s=[20, 40]", "--no-lab", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1200, stdin=subprocess.DEVNULL)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"], r.stderr[-3000:]
    s, floor = summary["sta"], summary["leader_floor"]["sta"]
    assert s["min_separation_m"] >= 0.5, s
    assert summary["stack"]["sta"]["hold"]["min_separation_m"] >= 0.5, summary["stack"]
    assert s["table_ii"]["median"] <= floor["median"] + 0.1, (s["table_ii"], floor)
    assert not summary["failed"], summary["failed"]


def _px4_pids(fleet_log: str) -> list[int]:
    """The PX4 processes a `fleet run --autopilot px4-sih` started, from the line it prints
    ("... (PX4 1:40 (pid 25204), 2:41 (pid 25528), ...)")."""
    return [int(m) for m in re.findall(r"(?:\(PX4 |, )\d+:\d+ \(pid (\d+)\)", fleet_log)]


def assert_px4s_stopped(fleet_log: str, n: int) -> None:
    """The ``n`` PX4s a fleet run started (by the PIDs it printed) are all gone; others' PX4s
    may run on a shared machine."""
    pids = _px4_pids(fleet_log)
    assert len(pids) == n, fleet_log[:3000]
    assert not [pid for pid in pids if _is_px4(Path(f"/proc/{pid}"))], pids


def _is_px4(p: Path) -> bool:
    try:
        return (p / "cmdline").read_bytes().split(b"\0")[0].endswith(b"/px4")
    except OSError:
        return False


# -- one vehicle: OFFBOARD, foreign traffic, SIGKILL → PX4's failsafe --------------------------

TRI = """\
version: 1
name: px4one
fleet: {fleet}
duration_s: 60.0
spawn: ground
origin: {{lat_deg: {lat}, lon_deg: {lon}, alt_m: {alt}}}
agents:
  - {{id: 1, role: leader, initial: [0.0, 0.0, 2.5], desired: [0.0, 0.0, 3.0],
      trajectory: {{kind: constant, velocity: [0.0, 0.0, 0.0]}}}}
  - {{id: 2, role: leader, initial: [4.0, 0.0, 2.5], desired: [2.0, 0.0, 3.0],
      trajectory: {{kind: constant, velocity: [0.0, 0.0, 0.0]}}}}
  - {{id: 3, role: follower, initial: [2.0, 3.0, 2.5], desired: [1.0, 1.5, 3.0]}}
graph: {{edges: [[1, 2], [1, 3], [2, 3]]}}
controller:
  sta: {{xy: {{k0: 0.6, k1: 1.0, k2: 0.01}}, z: {{k0: 0.8, k1: 1.0, k2: 0.01}}}}
  pd: {{xy: {{k0: 5.12, k1: 8.7}}, z: {{k0: 4.12, k1: 7.7}}}}
companion: {{record_every_s: 0.5}}
"""


async def _bearings(port: int, fleet: str, stop: asyncio.Event) -> None:
    """Vehicle 1's neighbours, seen where the scenario puts them, stamped on the UTC clock."""
    seq = 0
    async with aiomqtt.Client("127.0.0.1", port) as c:
        while not stop.is_set():
            seq += 1
            doc = {
                "v": 1,
                "id": 1,
                "seq": seq,
                "t_s": time.time(),
                "frame": "ENU",
                "bearings": {"2": [1.0, 0.0, 0.0], "3": [0.5547, 0.83205, 0.0]},
            }
            await c.publish(f"swarm/{fleet}/1/bearings", json.dumps(doc))
            await asyncio.sleep(0.02)


@NEEDS_PX4
async def test_one_px4_offboard_foreign_traffic_and_sigkill_failsafe(
    mosquitto: tuple[str, int], tmp_path: Path
) -> None:
    _, port = mosquitto
    fleet = "px4one"
    try:
        px4 = Px4Sih(
            px4_dir=PX4_DIR,
            home=home_of(DEFAULT_ORIGIN, 0.0, 0.0),  # type: ignore[arg-type]
            params=FLEET_PARAMS,
            ready_timeout_s=90.0,
        )
        px4.start()
    except Px4StartError as exc:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"no PX4 instance could be started here: {exc}")
    sc_path = tmp_path / "one.yaml"
    lat, lon, alt = DEFAULT_ORIGIN
    sc_path.write_text(TRI.format(fleet=fleet, lat=lat, lon=lon, alt=alt))
    record = tmp_path / "c1.npz"
    stop = asyncio.Event()
    feeder = asyncio.create_task(_bearings(port, fleet, stop))
    log_path = tmp_path / "companion.log"
    comp = subprocess.Popen(
        [
            str(BIN / "companion"),
            "--id",
            "1",
            "--scenario",
            str(sc_path),
            "--broker",
            f"mqtt://127.0.0.1:{port}",
            "--mavlink",
            f"udpout://127.0.0.1:{px4.ports.onboard_local}",
            "--autopilot-sysid",
            str(px4.ports.sysid),
            "--clock",
            "utc",
            "--takeoff",
            "--record",
            str(record),
        ],
        stdout=log_path.open("wb"),
        stderr=subprocess.STDOUT,
    )
    sih: Px4Link | None = None
    try:
        status: dict[str, Any] = {}
        async with aiomqtt.Client("127.0.0.1", port) as c:
            await c.subscribe(f"swarm/{fleet}/1/status")
            deadline = time.monotonic() + 120.0
            async for m in c.messages:
                if m.payload:
                    status = json.loads(m.payload)  # type: ignore[arg-type]
                if status.get("phase") == "ready" or time.monotonic() > deadline:
                    break
            assert status.get("phase") == "ready", (status, log_path.read_text()[-3000:])
            assert status["mode"] == "OFFBOARD" and status["armed"] is True
            await c.publish(
                f"swarm/{fleet}/cmd",
                json.dumps({"v": 1, "cmd_id": "s", "cmd": "start", "t0_s": time.time() + 0.5}),
            )
        # a foreign system talks to the companion's port: dropped and counted, never obeyed
        local = re.search(r" from 127\.0\.0\.1:(\d+) ", log_path.read_text())
        assert local is not None
        rogue = mav2.MAVLink(None, srcSystem=200, srcComponent=1)
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(50):
                s.sendto(
                    rogue.heartbeat_encode(2, 12, 157, POSCTL, 4).pack(rogue),
                    ("127.0.0.1", int(local.group(1))),
                )
                s.sendto(
                    rogue.local_position_ned_encode(0, 9.0, 9.0, -9.0, 0, 0, 0).pack(rogue),
                    ("127.0.0.1", int(local.group(1))),
                )
        deadline = time.monotonic() + 10.0  # the record is saved every 0.5 s
        counted = 0
        while time.monotonic() < deadline and counted < 100:
            await asyncio.sleep(0.1)
            with contextlib_suppress():
                counted = load_record(record)[1]["codec"]["foreign_from"].get("200/1", 0)
        assert counted == 100, counted
        text = log_path.read_text()
        assert "mode confirmed by the heartbeat (mode OFFBOARD" in text
        assert "phase ready → formation" in text and "external" not in text.split("formation")[-1]
        # SIGKILL: no handover; PX4's own offboard-loss failsafe takes over (COM_OBL_RC_ACT 0:
        # Position mode, system_status CRITICAL) about COM_OF_LOSS_T (1 s) later
        sih = px4.sih_link()
        comp.kill()
        t_kill = time.monotonic()
        hb = await asyncio.to_thread(
            sih.wait_for,
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode in (POSCTL, LAND, HOLD),
            10.0,
        )
        assert hb is not None, "PX4 showed no failsafe mode within 10 s of the SIGKILL"
        assert hb.system_status == 5  # MAV_STATE_CRITICAL
        assert 0.8 <= time.monotonic() - t_kill <= 4.0
    finally:
        stop.set()
        feeder.cancel()
        with contextlib_suppress():
            await feeder
        if comp.poll() is None:
            comp.kill()
        comp.wait(10)
        if sih is not None:
            sih.close()
        await asyncio.to_thread(px4.stop)
    assert px4.proc is not None and px4.proc.poll() is not None  # stopped by its PID


def contextlib_suppress() -> Any:
    import contextlib

    return contextlib.suppress(asyncio.CancelledError, Exception)


def test_home_offsets_place_each_vehicle_below_its_initial_position() -> None:
    lat, lon, alt = home_of(DEFAULT_ORIGIN, 3.0, 5.0)
    north = math.radians(lat - DEFAULT_ORIGIN[0]) * 6_371_000.0
    east = (
        math.radians(lon - DEFAULT_ORIGIN[1])
        * 6_371_000.0
        * math.cos(math.radians(DEFAULT_ORIGIN[0]))
    )
    assert (east, north, alt) == pytest.approx((3.0, 5.0, DEFAULT_ORIGIN[2]), abs=1e-6)


def test_sigterm_of_fleet_stops_px4_children_too() -> None:
    """PX4 children get the parent-death signal: a killed `fleet` leaves no PX4 flying."""
    from fleet.px4 import set_parent_death_signal

    code = (
        "import subprocess, sys, time\n"
        "from fleet.px4 import set_parent_death_signal\n"
        "p = subprocess.Popen(['sleep', '30'], preexec_fn=set_parent_death_signal)\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(30)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    parent.send_signal(signal.SIGKILL)
    parent.wait(5)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and Path(f"/proc/{child}").exists():
        state = Path(f"/proc/{child}/stat").read_text().split()[2]
        if state == "Z":
            break
        time.sleep(0.05)
    alive = Path(f"/proc/{child}").exists() and Path(f"/proc/{child}/stat").read_text().split()[
        2
    ] not in ("Z", "X")
    assert not alive
    assert set_parent_death_signal is not None
