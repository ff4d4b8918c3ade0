"""tools/px4/follower_residual.py on a synthetic run: a follower whose true motion is exactly
the profile's plant plus a known disturbance gives back that disturbance, and none without it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tools.px4.follower_residual import follower_residuals


def _run(tmp: Path, dist_e: float) -> Path:
    tau, k, dt = 0.175, 0.985, 0.004
    t = np.arange(0.0, 30.0, dt)
    cmd = np.stack([0.5 * np.sin(0.7 * t), 0.3 * np.cos(0.4 * t), 0 * t], axis=1)
    h = np.zeros(3)
    v = np.zeros(3)
    vel = np.empty((len(t), 3))
    a = 1.0 - np.exp(-dt / tau)
    for i in range(len(t)):
        vel[i] = v
        h = h + a * (cmd[i] - h)
        v = v + dt * (h - k * v + np.array([dist_e, 0.0, 0.0]))
    sta = tmp / "sta"
    sta.mkdir(parents=True)
    meta = {"roles": {"1": "leader", "2": "follower"}}
    n = len(t)
    np.savez(
        sta / "truth.npz",
        t_s=t,
        ids=np.array([1, 2]),
        vel_enu_m_s=np.stack([np.zeros((n, 3)), vel], axis=1),
        meta_json=json.dumps(meta),
    )
    (sta / "run.json").write_text(json.dumps({"t0_s": 0.0}))
    np.savez(sta / "companion-2.npz", t_s=t[::5], accel_cmd_enu=cmd[::5])
    return tmp


@pytest.mark.parametrize("dist_e", [0.0, 0.2])
def test_it_gives_back_the_disturbance_the_plant_does_not_explain(
    tmp_path: Path, dist_e: float
) -> None:
    res = follower_residuals(_run(tmp_path, dist_e))
    assert list(res) == [2]  # the leader is left out
    e, n = res[2]
    assert e == pytest.approx(dist_e, abs=0.01)
    assert n == pytest.approx(0.0, abs=0.01)


def test_a_replay_takes_the_followers_formation_commands(tmp_path: Path) -> None:
    from tools.px4.record_responses import Replay

    run = _run(tmp_path, 0.0)
    r = Replay(f"{run}:2", 10.0)
    assert r.t0_s == 5.0  # 5 s into the formation
    assert r.duration_s == pytest.approx(10.0, abs=0.03)
    for s in (0.0, 3.3, 9.9):  # the command in force then (recorded every 20 ms)
        assert r.at(s)[0] == pytest.approx(0.5 * np.sin(0.7 * (5.0 + s)), abs=0.01)
        assert r.at(s)[1] == pytest.approx(0.3 * np.cos(0.4 * (5.0 + s)), abs=0.01)
    with pytest.raises(ValueError, match=r"companion-7\.npz"):
        Replay(f"{run}:7", 10.0)
    with pytest.raises(ValueError, match="RUN_DIR:ID"):
        Replay(str(run), 10.0)


def _recording(tmp: Path, dist_e: float) -> Path:
    """A recording of one accel_replay segment whose 'PX4' is the profile's own plant (a seed
    of its own) with a constant extra east acceleration ``dist_e``."""
    from tools.px4.fit_profile import fly, profile_from_conditions

    params, _ = profile_from_conditions(Path("configs/conditions/px4-sih-ekf-profile.yaml"))
    dur, t0 = 20.0, 100.0
    ts = np.arange(0.0, dur, 0.02)
    acc = np.stack([0.5 * np.sin(0.9 * ts), 0.4 * np.cos(1.3 * ts), 0 * ts], axis=1)

    def accel(t: float) -> tuple[float, float, float]:
        k = min(int(t / 0.02), len(ts) - 1)
        return (float(acc[k, 0] + dist_e), float(acc[k, 1]), 0.0)

    got = fly(params, 77, accel, dur, (0.0, 0.0, 0.0), 0.01, list(np.arange(0.0, dur, 0.02)))
    tt = np.array(sorted(got))
    truth = np.zeros((len(tt), 10), dtype=np.float32)
    truth[:, :3] = [got[x][0] for x in sorted(got)]
    truth[:, 3:6] = [got[x][1] for x in sorted(got)]
    sp = np.zeros((len(ts), 10), dtype=np.float32)
    sp[:, 0] = 3135
    sp[:, 7:10] = acc
    seg = {
        "name": "accel_replay",
        "t_preroll": t0 - 2.0,
        "t_start": t0,
        "t_end": t0 + dur,
        "truth_v_enu_at_start": [0.0, 0.0, 0.0],
        "replay": {"source": "synthetic", "id": 5, "t0_s": 0.0},
        "phases": [],
    }
    meta = {"runs": [{"run": 0, "segments": [seg]}]}
    path = tmp / "rec.npz"
    np.savez(
        path,
        meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        r0_truth_t=tt + t0,
        r0_truth=truth,
        r0_setpoints_t=ts + t0,
        r0_setpoints=sp,
    )
    return path


@pytest.mark.parametrize("dist_e", [0.0, 0.3])
def test_a_replay_on_the_profiles_own_plant_matches_the_profile(
    tmp_path: Path, dist_e: float
) -> None:
    from tools.px4.follower_residual import replay_residuals

    (row,) = replay_residuals(
        _recording(tmp_path, dist_e), Path("configs/conditions/px4-sih-ekf-profile.yaml"), 6
    )
    assert row["source"] == "synthetic" and row["id"] == 5
    assert row["cmd_rms"][0] == pytest.approx(0.5 / np.sqrt(2), rel=0.05)
    # the profile's own tilt error on both sides; the extra 0.3 m/s² east only on "PX4"
    assert 0.05 < row["profile"][0] < 0.2 and 0.05 < row["profile"][1] < 0.2
    assert row["px4"][1] == pytest.approx(row["profile"][1], rel=0.5)
    want_e = float(np.hypot(row["profile"][0], dist_e))
    assert row["px4"][0] == pytest.approx(want_e, rel=0.5)
    if dist_e:
        assert row["px4"][0] > 1.5 * row["profile"][0]


def test_the_command_line_refuses_what_it_cannot_do(tmp_path: Path) -> None:
    from tools.px4.follower_residual import main

    with pytest.raises(SystemExit) as e:
        main(["--fit", str(_run(tmp_path, 0.0))])  # --fit without a recording
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main([])
    assert e.value.code == 2
    rec = Path("tests/data/px4/responses-v1.16.0-sih-ekf.npz")  # has no accel_replay segment
    assert main(["--recording", str(rec), "--seeds", "1"]) == 1
