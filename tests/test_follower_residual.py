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
