"""`fleet report` on synthetic run directories: the numbers equal `fleet lab`'s when the ground
truth is the lab's own series, formation time is shim time − t0, the files are written."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from fleet.lab import LabResult, simulate
from fleet.report import (
    ReportError,
    build_report,
    find_t0,
    load_stack_run,
    rel_diff,
    render_markdown,
    write_report,
)
from formation.errors import ConfigError
from formation.scenario import Scenario, load_scenario

SMALL5 = Path(__file__).resolve().parent.parent / "configs" / "small5.yaml"
T0 = 7.0
PRE_ROWS = 50  # ground-truth rows before t0 (boot, hover): must not count


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario(SMALL5)


@pytest.fixture(scope="module")
def lab(sc: Scenario) -> dict[str, LabResult]:
    return {k: simulate(sc, k) for k in ("sta", "pd")}


def write_truth(
    path: Path,
    sc: Scenario,
    res: LabResult,
    t0: float = T0,
    order: list[int] | None = None,
    t_end: float | None = None,
    offboard_until: float | None = None,
) -> None:
    """A shim-format truth.npz holding the lab's series, shifted by t0, with junk rows before;
    ``t_end``: only formation time up to it (the shim stopped there); ``offboard_until``: every
    vehicle in OFFBOARD from t0 up to that formation time, in Hold (AUTO.LOITER) after."""
    n = len(res.t_s) if t_end is None else int(np.sum(res.t_s <= t_end + 1e-9))
    t = res.t_s[:n] + t0
    pos = res.positions_m[:n].copy()
    dt = float(res.t_s[1] - res.t_s[0])
    t_pre = t0 - dt * np.arange(PRE_ROWS, 0, -1)
    pos_pre = np.repeat(pos[:1] + 5.0, PRE_ROWS, axis=0)  # far off: e_m would differ
    t = np.concatenate([t_pre, t])
    pos = np.concatenate([pos_pre, pos])
    cmd = np.full(pos.shape, np.nan)
    rows_f = [sc.row(i) for i in sc.follower_ids]
    cmd[PRE_ROWS:, rows_f, :] = res.accel_cmd_m_s2[:n]
    ids = np.array(sc.ids)
    if order is not None:
        ids, pos, cmd = ids[order], pos[:, order], cmd[:, order]
    z = np.zeros_like(pos)
    np.savez(
        path,
        t_s=t,
        ids=ids,
        pos_enu_m=pos,
        vel_enu_m_s=z,
        acc_enu_m_s2=z,
        cmd_accel_enu_m_s2=cmd,
        cmd_vel_enu_m_s=z,
        dist_enu_m_s2=z,
        custom_mode=_modes(t - t0, pos.shape[1], offboard_until),
        armed=np.ones(pos.shape[:2], bool),
        meta_json=json.dumps(
            {
                "scenario": sc.name,
                "fleet": sc.fleet,
                "dynamics": "ideal",
                "lockstep": True,
                "lockstep_timeouts": 3,
                "sensing_hz": 50,
            }
        ),
    )


OFFBOARD, LOITER = 0x00060000, 0x03040000


def _modes(t_f: np.ndarray, n: int, offboard_until: float | None) -> np.ndarray:
    if offboard_until is None:
        return np.zeros((len(t_f), n), np.uint32)
    on = (t_f >= -1e-9) & (t_f <= offboard_until + 1e-9)
    return np.repeat(np.where(on, OFFBOARD, LOITER).astype(np.uint32)[:, None], n, axis=1)


def write_companion(path: Path, vid: int, t0: float, n: int = 20, rejected: int = 0) -> None:
    t = t0 + np.arange(n) * 0.02
    np.savez(
        path,
        t_s=t,
        e=np.zeros((n, 3)),
        eps=np.zeros((n, 3)),
        accel_cmd_enu=np.zeros((n, 3)),
        vel_cmd_enu=np.zeros((n, 3)),
        saturated=np.arange(n) % 4 == 0,
        healthy=np.ones(n, bool),
        phase=np.zeros(n, int),
        neighbours=np.array([1, 2]),
        bearings=np.zeros((n, 2, 3)),
        meta_json=json.dumps(
            {
                "id": vid,
                "role": "follower",
                "controller": "sta",
                "t0_s": t0,
                "rejected": {"nan": rejected},
            }
        ),
    )


def make_run_dir(
    root: Path,
    sc: Scenario,
    lab: dict[str, LabResult],
    run_json: bool = True,
    companions: bool = True,
    t_end: float | None = None,
    run: dict[str, Any] | None = None,
) -> Path:
    """A `fleet run` directory in the documented format (docs/interfaces.md "Files"); with
    ``t_end`` the ground truth stops at that formation time and ``run`` is merged into
    run.json (e.g. ``{"ok": False, "reason": "interrupted"}``)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "scenario.yaml").write_text(yaml.safe_dump(dict(sc.raw), sort_keys=False))
    for k, res in lab.items():
        d = root / k
        d.mkdir()
        write_truth(d / "truth.npz", sc, res, order=[4, 2, 0, 3, 1], t_end=t_end)  # ids reordered
        if run_json:
            rj = {"v": 1, "t0_s": T0, "duration_s": 20.0, **(run or {})}
            (d / "run.json").write_text(json.dumps(rj))
        if companions:
            for vid in sc.ids:
                write_companion(d / f"companion-{vid}.npz", vid, T0, rejected=vid)
    return root


def test_stack_metrics_equal_lab_metrics(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, lab)
    out = build_report(run, lab=True, plots=False)
    for k in ("sta", "pd"):
        want = lab[k].summary.to_dict()
        got = out[k]
        assert set(got) == set(want)  # the Summary schema
        for stat in ("min", "median", "max"):
            assert got["table_ii"][stat] == pytest.approx(want["table_ii"][stat], rel=1e-9)
        for key in ("pos_err_final_m", "u_rms", "tv_per_s", "min_separation_m"):
            assert got[key] == pytest.approx(want[key], rel=1e-9), key
        assert got["t_converge_s"] == pytest.approx(want["t_converge_s"])
        assert got["window_s"] == [10.0, 20.0]
        assert out["median_rel_diff"][k] == pytest.approx(0.0, abs=1e-9)
        assert out["lab"][k]["table_ii"] == pytest.approx(want["table_ii"])
        st = out["stack"][k]
        assert st["t0_s"] == T0 and st["lockstep_timeouts"] == 3
        assert st["frame_dt_s"] == pytest.approx(0.02)
        assert st["rejected"] == {"nan": sum(sc.ids)}
        assert st["companions"]["3"]["saturated_frac"] == pytest.approx(0.25)
    assert "paper" not in out  # only for paper10


def test_formation_time_is_shim_time_minus_t0(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]})
    r = load_stack_run(run / "sta", sc, "sta")
    assert r.t_s[0] == pytest.approx(0.0) and r.t_s[-1] == pytest.approx(20.0)
    assert len(r.t_s) == len(lab["sta"].t_s)  # the PRE_ROWS before t0 are dropped
    np.testing.assert_allclose(r.pos_m, lab["sta"].positions_m)  # rows back in scenario order
    # a shorter flight (duration 12 s) is cropped: the final position error changes
    short = load_stack_run(run / "sta", sc, "sta", duration_s=12.0)
    assert short.t_s[-1] == pytest.approx(12.0)
    k = int(np.argmin(np.abs(lab["sta"].t_s - 12.0)))
    assert short.summary.table_ii["max"] == pytest.approx(
        float(np.max(lab["sta"].e_m[(lab["sta"].t_s >= 10.0 - 1e-9)][: k - 500 + 1])), rel=1e-9
    )


def test_t0_from_companion_records_and_disagreement(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]}, run_json=False)
    out = build_report(run, lab=False, plots=False)
    assert out["sta"]["table_ii"]["median"] == pytest.approx(
        lab["sta"].summary.table_ii["median"], rel=1e-9
    )
    write_companion(run / "sta" / "companion-4.npz", 4, T0 + 0.5)
    with pytest.raises(ReportError, match="disagree on t0_s"):
        build_report(run, lab=False, plots=False)
    for p in (run / "sta").glob("companion-*.npz"):
        p.unlink()
    with pytest.raises(ReportError, match="no t0_s"):
        find_t0(run / "sta", {})


def test_bad_run_dirs_name_the_file(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    with pytest.raises(ReportError, match=r"scenario\.yaml"):
        build_report(tmp_path)
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]})
    (run / "sta" / "truth.npz").write_bytes(b"not an npz")
    with pytest.raises(ReportError, match=r"truth\.npz"):
        build_report(run, lab=False, plots=False)
    d = dict(np.load(run.parent / "run" / "sta" / "companion-3.npz"))
    np.savez(
        run / "sta" / "truth.npz",
        t_s=d["t_s"],
        ids=np.array([1, 2, 3]),
        pos_enu_m=np.zeros((len(d["t_s"]), 3, 3)),
    )
    with pytest.raises(ReportError, match=r"ids.*\[4, 5\]"):
        build_report(run, lab=False, plots=False)
    assert issubclass(ReportError, ConfigError)


def test_rel_diff() -> None:
    assert rel_diff(1.05, 1.0) == pytest.approx(0.05)
    assert rel_diff(1.0, 0.0) is None
    assert rel_diff(float("nan"), 1.0) is None


def test_write_report_files_and_page(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, lab)
    md = write_report(run, lab=True)
    summary = json.loads((run / "summary.json").read_text())
    assert set(summary) >= {"sta", "pd", "lab", "median_rel_diff", "stack", "plots"}
    for rel in summary["plots"].values():
        p = run / rel
        assert p.stat().st_size > 10_000 and p.read_bytes()[:4] == b"\x89PNG"
    assert {Path(r).name for r in summary["plots"].values()} == {
        "e_m.png",
        "trajectories_sta.png",
        "positions_sta.png",
        "controls_sta.png",
        "trajectories_pd.png",
        "positions_pd.png",
        "controls_pd.png",
    }
    text = md.read_text()
    assert "| STA | **stack** |" in text and "| PD | lab (in-process) |" in text
    assert "(plots/e_m.png)" in text and "+0.0 %" in text
    assert "### Fig. 3: bearing error e_m(t), stack and lab\n" in text
    shutil.copytree(run / "plots", tmp_path.parent / "last_report_plots", dirs_exist_ok=True)


def test_paper_row_only_for_paper10(sc: Scenario) -> None:
    base = {
        "scenario": "paper10",
        "sta": {
            "table_ii": {"min": 0.001, "median": 0.002, "max": 0.003},
            "window_s": [15.0, 100.0],
            "t_converge_s": None,
            "pos_err_final_m": 0.1,
            "u_rms": 0.2,
            "tv_per_s": 0.3,
            "min_separation_m": 0.4,
            "diverged": False,
        },
        "paper": {"sta": {"min": 0.0014, "median": 0.0036, "max": 0.0070}},
    }
    text = render_markdown(base)
    assert "| STA | paper | 15–100 | 0.0014 | 0.0036 | 0.0070 | |" in text
    assert "| STA | **stack** | 15–100 | 0.0010 | 0.0020 | 0.0030 | – |" in text
    assert "did not converge (e_m < 0.01 not reached)" in text  # t_converge_s None
    assert "Not a complete run" not in text


# -- interrupted, crashed and partial flights ---------------------------------------------------

INTERRUPTED = {"ok": False, "reason": "interrupted"}


def test_interrupted_before_the_window_says_so_and_shows_no_table_ii(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult], capsys: pytest.CaptureFixture[str]
) -> None:
    # regression: stopped at 6 s of 20 s (window [10, 20]), the report said "diverged | True"
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]}, t_end=6.0, run=INTERRUPTED)
    md = write_report(run, lab=True)
    summary = json.loads((run / "summary.json").read_text())  # strict JSON: NaN written as null
    f = summary["flights"]["sta"]
    assert f["status"] == "interrupted" and not f["complete"] and not summary["complete"]
    assert f["text"] == "interrupted at t = 6.0 s of 20 s"
    assert f["flown_s"] == pytest.approx(6.0) and f["duration_s"] == 20.0
    assert f["window_s"] == [10.0, 20.0] and f["metric_window_s"] is None
    assert not f["window_reached"]
    assert summary["sta"]["table_ii"] == {"min": None, "median": None, "max": None}
    assert summary["sta"]["diverged"] is False  # cut short is not diverged
    assert summary["lab"]["sta"]["diverged"] is False  # the lab flew the same 6 s
    assert summary["median_rel_diff"]["sta"] is None
    text = md.read_text()
    assert "**Not a complete run: STA interrupted at t = 6.0 s of 20 s.**" in text
    assert "Table II window [10, 20] s not reached: no e_m statistics" in text
    assert "No flight reached the Table II window: no Table II numbers." in text
    assert "| STA | **stack** |" not in text and "| STA | lab" not in text
    assert "| STA | interrupted at t = 6.0 s of 20 s |" in text  # the flights table
    assert text.count("| False (False) |") == 1  # the diverged cell: stack (lab)
    # the terminal says the same
    from fleet.cli import main

    assert main(["report", str(run), "--no-lab"]) == 0
    out = capsys.readouterr().out
    assert "STA: interrupted at t = 6.0 s of 20 s; Table II window [10, 20] s not reached" in out
    assert "median" not in out


def test_interrupted_inside_the_window_clips_it_to_the_flown_part(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult], capsys: pytest.CaptureFixture[str]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]}, t_end=14.0, run=INTERRUPTED)
    out = build_report(run, lab=True, plots=False)
    f = out["flights"]["sta"]
    assert f["text"] == "interrupted at t = 14.0 s of 20 s"
    assert f["metric_window_s"] == [10.0, 14.0] and f["window_reached"]
    assert out["sta"]["window_s"] == [10.0, 14.0]
    r = lab["sta"]
    w = r.e_m[(r.t_s >= 10.0 - 1e-9) & (r.t_s <= 14.0 + 1e-9)]
    assert out["sta"]["table_ii"]["median"] == pytest.approx(float(np.median(w)), rel=1e-9)
    assert out["sta"]["table_ii"]["max"] == pytest.approx(float(np.max(w)), rel=1e-9)
    # the lab flew the same 14 s over the same window: the comparison is like for like
    assert out["lab"]["sta"]["window_s"] == [10.0, 14.0]
    assert out["median_rel_diff"]["sta"] == pytest.approx(0.0, abs=1e-9)
    assert not out["sta"]["diverged"]
    text = render_markdown(out)
    assert "STA: interrupted at t = 14.0 s of 20 s; metrics over the flown part, Table II " in text
    assert "clipped to [10, 14] s (of [10, 20] s)" in text
    assert "| STA | **stack** | 10–14 |" in text


def test_crashed_and_never_started_flights_are_reported_beside_a_complete_one(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    crash = {"ok": False, "reason": "companion-4 exit 7", "crashes": ["companion-4: exit 7"]}
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]}, t_end=12.0, run=crash)
    # PD: interrupted while waiting for "ready": a shim record, no t0 anywhere
    d = run / "pd"
    d.mkdir()
    write_truth(d / "truth.npz", sc, lab["pd"], t0=1e6)
    (d / "run.json").write_text(
        json.dumps({"v": 1, "ok": False, "reason": "interrupted", "t0_s": None, "duration_s": 20})
    )
    md = write_report(run, lab=False)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["flights"]["sta"]["text"] == "crashed at t = 12.0 s of 20 s (companion-4 exit 7)"
    assert summary["flights"]["pd"]["text"] == "interrupted before the formation started (no t0)"
    assert "pd" not in summary and "sta" in summary
    text = md.read_text()
    assert "PD: interrupted before the formation started (no t0): nothing to report" in text
    assert "| PD | interrupted before the formation started (no t0) |" in text


def test_a_complete_run_says_nothing_about_interruption(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]}, run={"ok": True})
    out = build_report(run, lab=False, plots=False)
    assert out["complete"] and out["flights"]["sta"]["status"] == "complete"
    assert out["flights"]["sta"]["metric_window_s"] == [10.0, 20.0]
    text = render_markdown(out)
    assert "Not a complete run" not in text and "clipped" not in text
    assert "| STA | complete: 20 s flown |" in text


def test_a_truncated_record_without_run_json_is_partial(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    run = make_run_dir(tmp_path / "run", sc, {"sta": lab["sta"]}, run_json=False, t_end=15.0)
    out = build_report(run, lab=False, plots=False)
    assert out["flights"]["sta"]["text"] == "partial: stopped at t = 15.0 s of 20 s"
    assert out["sta"]["window_s"] == [10.0, 15.0]


def test_the_hold_after_an_interrupt_is_not_formation_flight(
    tmp_path: Path, sc: Scenario, lab: dict[str, LabResult]
) -> None:
    # the shim kept recording for 0.7 s while the fleet held: the flight ended at 12.0 s,
    # when the vehicles left OFFBOARD
    run = make_run_dir(tmp_path / "run", sc, {}, run=INTERRUPTED)
    d = run / "sta"
    d.mkdir()
    write_truth(d / "truth.npz", sc, lab["sta"], t_end=12.7, offboard_until=12.0)
    (d / "run.json").write_text(json.dumps({"v": 1, "t0_s": T0, "duration_s": 20.0, **INTERRUPTED}))
    r = load_stack_run(d, sc, "sta", 20.0)
    assert r.t_s[-1] == pytest.approx(12.0)
    assert r.status.text() == "interrupted at t = 12.0 s of 20 s"
    assert r.window_s == (10.0, 12.0)
    # a complete flight is cut at its duration, never by the modes
    (d / "run.json").write_text(json.dumps({"v": 1, "ok": True, "t0_s": T0, "duration_s": 20.0}))
    assert load_stack_run(d, sc, "sta", 20.0).t_s[-1] == pytest.approx(12.7)


def test_the_lab_comparison_puts_disturbances_on_the_shim_clock() -> None:
    """The shim applies a disturbance at its own time (formation time + t0): the lab flies it
    shifted, so both see the same disturbance at the same formation time."""
    from fleet.report import on_shim_clock
    from formation.schema import Disturbance
    from sitl_shim.disturbances import disturbance_from_spec
    from tests.helpers import spec_of

    t0 = 12.5
    for raw in (
        {"kind": "step", "t0_s": 40.0, "accel": [0.1, 0, 0]},
        {"kind": "sinusoid", "amplitude": [0.05, 0.05, 0.05], "freq_hz": 0.2, "phase_rad": 0.3},
        {"kind": "gust", "t0_s": 30.0, "duration_s": 3.0, "peak": [0, 0.2, 0]},
        {"kind": "constant", "accel": [0, 0, -0.2]},
    ):
        spec = spec_of(Disturbance, raw)
        shim = disturbance_from_spec(spec)
        lab = disturbance_from_spec(on_shim_clock(spec, t0))
        for t in (0.0, 20.0, 27.4, 27.6, 29.0, 50.0):
            np.testing.assert_allclose(lab.accel(t, np.zeros(3)), shim.accel(t + t0, np.zeros(3)))


def test_hold_before_start_measures_estimate_and_truth_against_the_initial_position() -> None:
    from fleet.report import hold_before_start

    sc = load_scenario(SMALL5)
    t = np.arange(0.0, 10.0, 0.1)
    names = {"0": "form_up", "1": "ready", "2": "formation"}
    phase = np.where(t < 2.0, 0, np.where(t < 7.0, 1, 2))
    records = {}
    ids = list(sc.ids)
    pos = np.repeat(sc.initial_positions()[None, :, :], len(t), axis=0).copy()
    for vid in ids:
        est = np.repeat(sc.initial_positions()[sc.row(vid)][None, :], len(t), axis=0).copy()
        est[:, 0] += 0.2 if vid == 3 else 0.0  # the estimate of vehicle 3 is 0.2 m east
        records[vid] = ({"t_s": t, "phase": phase, "pos_est_enu": est}, {"phase_names": names})
    pos[:, sc.row(4), 2] += 0.5  # vehicle 4 truly holds 0.5 m high
    truth = {"t_s": t, "ids": np.array(ids), "pos_enu_m": pos}
    h = hold_before_start(truth, records, sc, t0=7.0)
    assert h is not None
    v3, v4 = h["vehicles"]["3"], h["vehicles"]["4"]
    assert v3["est_rms_m"] == pytest.approx(0.2) and v3["truth_rms_m"] == pytest.approx(0.0)
    assert v4["est_rms_m"] == pytest.approx(0.0) and v4["truth_rms_m"] == pytest.approx(0.5)
    assert h["held_s"] == pytest.approx(4.9)
    assert h["start_lag_s"] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert h["truth_rms_m"] == pytest.approx(0.1)  # 0.5 m for one vehicle of five
    # no ready phase in any record: nothing to say
    for d, _ in records.values():
        d["phase"] = np.zeros_like(phase)
    assert hold_before_start(truth, records, sc, t0=7.0) is None


def test_prestart_separation_counts_airborne_vehicles_before_the_start_only() -> None:
    """The safety radius holds in the air before the start too (takeoff, form-up, the hold):
    the closest airborne pair before t0, not pairs on the ground and not after the start."""
    from fleet.report import prestart_separation

    t = np.arange(0.0, 10.0, 0.1)
    pos = np.zeros((len(t), 4, 3))
    pos[:, 0] = [0.0, 0.0, 3.0]
    pos[:, 1] = [2.0, 0.0, 3.0]
    pos[:, 2] = [5.0, 0.0, 0.0]  # vehicles 3 and 4 stand on the ground 0.2 m apart
    pos[:, 3] = [5.2, 0.0, 0.0]
    pos[(t >= 4.0) & (t < 4.5), 1] = [0.0, 0.4, 3.0]  # vehicle 2 swings to 0.4 m of 1 at 4 s
    pos[t >= 8.0, 1] = [0.0, 0.1, 3.0]  # and to 0.1 m after the start (formation: not counted)
    sep, pair, when = prestart_separation(t, pos, t0=7.0)
    assert sep == pytest.approx(0.4) and pair == (0, 1) and when == pytest.approx(-3.0)
    # nobody airborne together before the start: nothing to say
    assert prestart_separation(t, pos[:, [0, 2, 3]], t0=7.0) == (math.inf, None, None)
