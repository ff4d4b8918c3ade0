"""`fleet run` end to end: the real broker (embedded), sitl-shim and companions over real
sockets, then the report. Small scenario (integration), the paper's (slow)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
FLEET = [sys.executable, "-c", "import sys; from fleet.cli import main; sys.exit(main())"]


def _procs_mentioning(text: str) -> list[int]:
    """Live processes whose command line mentions ``text`` (our run directory)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if text in cmd and state != "Z":
            out.append(int(d.name))
    return out


def _fleet(args: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FLEET, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, check=False
    )


@pytest.mark.integration
def test_small5_both_controllers_through_the_stack(tmp_path: Path) -> None:
    out = tmp_path / "run"
    t0 = time.monotonic()
    r = _fleet(
        [
            "run",
            "configs/small5.yaml",
            "--controller",
            "both",
            "--duration",
            "10",
            "--set",
            "metric_window_s=[5,10]",
            "--out",
            str(out),
        ],
        timeout_s=240,
    )
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    assert _procs_mentioning(str(out)) == []
    assert (out / "report.md").exists() and str(out / "report.md") in r.stdout
    s = json.loads((out / "summary.json").read_text())
    for k in ("sta", "pd"):
        run = json.loads((out / k / "run.json").read_text())
        assert run["ok"] and run["t0_s"] > 0, run
        assert s[k]["table_ii"]["median"] < 0.01, s[k]
        assert not s[k]["diverged"]
        assert s["stack"][k]["flown_s"] == pytest.approx(10.0, abs=0.05)
        assert s["stack"][k]["frame_dt_s"] == pytest.approx(0.02, abs=1e-3)
        assert abs(s["median_rel_diff"][k]) < 0.25, s["median_rel_diff"]
        for vid in (1, 2, 3, 4, 5):
            assert (out / k / f"companion-{vid}.npz").exists()
    print(f"small5 both: {wall:.1f} s wall; median rel diff {s['median_rel_diff']}")


@pytest.mark.integration
async def test_a_lockstep_rerun_is_bit_identical(
    tmp_path: Path, mosquitto: tuple[str, int]
) -> None:
    """Lockstep is for reproducible numbers: the same flight flown twice is the same to the last
    bit from the fixed start on (ground truth and every companion's record), and the shim's
    pipelined lockstep (each vehicle stepped as soon as its own answer is in) flies exactly what
    stepping the fleet together does: the second flight runs ``sitl-shim --no-pipeline``.
    Before the fixed start, t0 followed the sim time the fleet happened to be ready at (5.0 /
    7.5 s in two runs), which shifted every stamp's rounding and moved e_m's minimum by 3 %."""
    from fleet.broker import BrokerAddress
    from fleet.flight import Flight, FlightOptions, RunPaths, fly_once, write_effective_scenario
    from formation.scenario import load_scenario

    sc = load_scenario(ROOT / "configs" / "paper10.yaml")
    runs = []
    for name, shim_extra in (("a", ()), ("b", ("--no-pipeline",))):
        out = tmp_path / name
        flight = Flight(
            sc,
            write_effective_scenario(sc, out),
            RunPaths(out, "sta"),
            BrokerAddress(*mosquitto),
            duration_s=8.0,
            start_at_s=15.0,
        )
        lines: list[str] = []
        opts = FlightOptions(shim_extra=shim_extra, stagger=False)
        res = await fly_once(flight, opts, log=lines.append)
        assert res.ok, (res.reason, res.problems, lines[-20:])
        assert res.t0_s == 15.0, lines  # ready well before 15 s of sim time
        assert res.shim_timeouts == 0
        runs.append(out / "sta")
    ta, tb = (np.load(d / "truth.npz") for d in runs)
    meta = json.loads(str(ta["meta_json"]))
    assert meta["flight_epoch_s"] == 15.0  # the disturbances' time base is the same t0
    # the flight, t0 to t0 + 8 s (the hold after it ends on the wall clock)
    a_rows, b_rows = ((t["t_s"] >= 15.0) & (t["t_s"] <= 23.0) for t in (ta, tb))
    assert a_rows.sum() == b_rows.sum() == 8 * 50 + 1
    for key in ("t_s", "pos_enu_m", "vel_enu_m_s", "cmd_accel_enu_m_s2"):
        np.testing.assert_array_equal(ta[key][a_rows], tb[key][b_rows], err_msg=key)
    moved = np.abs(ta["pos_enu_m"][a_rows][-1] - ta["pos_enu_m"][a_rows][0]).max()
    assert moved > 0.1  # the formation flew (not two identical holds)
    for vid in range(3, 11):
        ca, cb = (np.load(d / f"companion-{vid}.npz") for d in runs)
        fa, fb = ((c["t_s"] >= 15.0) & (c["t_s"] <= 23.0) for c in (ca, cb))
        assert fa.sum() == fb.sum() >= 8 * 50
        for key in ("t_s", "e", "eps", "accel_cmd_enu", "bearings", "rates"):
            np.testing.assert_array_equal(ca[key][fa], cb[key][fb], err_msg=f"{vid} {key}")


@pytest.mark.integration
def test_ctrl_c_holds_stops_everything_and_reports(tmp_path: Path) -> None:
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
            "--no-lab",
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
        time.sleep(0.5)  # let it fly a moment (bounded; the condition was observed above)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
    assert p.returncode == 130, err[-2000:]
    assert "interrupted" in err
    assert _procs_mentioning(str(out)) == []
    run = json.loads((out / "sta" / "run.json").read_text())
    assert not run["ok"] and run["reason"] == "interrupted"
    # the terminal, report.md and summary.json say it was interrupted, never "diverged"
    assert "fleet: STA FAILED: interrupted " in err, err[-2000:]
    s = json.loads((out / "summary.json").read_text())
    f = s["flights"]["sta"]
    assert f["status"] == "interrupted" and not s["complete"]
    assert f["text"].startswith("interrupted "), f
    if "sta" in s:  # the formation had started: its metrics cover the flown part only
        assert f["text"].startswith("interrupted at t = ") and f["text"].endswith(" of 20 s")
        assert not s["sta"]["diverged"] and not f["window_reached"]  # stopped long before 10 s
    text = (out / "report.md").read_text()
    assert "**Not a complete run: STA interrupted " in text


@pytest.mark.slow
@pytest.mark.integration
def test_paper10_both_within_5_percent_of_lab(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    t0 = time.monotonic()
    r = _fleet(
        ["run", "configs/paper10.yaml", "--controller", "both", "--out", str(out)], timeout_s=900
    )
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    for k in ("sta", "pd"):
        assert abs(s["median_rel_diff"][k]) < 0.05, (k, s[k]["table_ii"], s["lab"][k]["table_ii"])
    assert wall < 600, wall
    assert _procs_mentioning(str(out)) == []
