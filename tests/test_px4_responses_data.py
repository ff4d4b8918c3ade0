"""tests/data/px4/responses-v1.16.0.npz: the recorded real-PX4 responses stay loadable, complete
and consistent with the analysis that summarises them (tools/px4/record_responses.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tools.px4.record_responses import DEFAULT_SEGMENTS, analyse_run, load

DATA = Path(__file__).parent / "data" / "px4" / "responses-v1.16.0.npz"

pytestmark = pytest.mark.skipif(not DATA.exists(), reason="recording not present")


@pytest.fixture(scope="module")
def rec() -> tuple[dict, list[dict[str, np.ndarray]]]:
    return load(DATA)


def test_file_is_small_and_describes_itself(rec: tuple[dict, list]) -> None:
    meta, runs = rec
    assert DATA.stat().st_size < 2.5e6
    assert meta["px4_version"].startswith("v1.16.0")
    assert meta["format_version"] == 1 and meta["columns"] and meta["frames"]
    assert len(runs) == len(meta["runs"]) >= 3
    for r in meta["runs"]:
        assert len(r["loadavg_start"]) == 3 and r["params_env"]["COM_OBL_RC_ACT"] == 5
        assert [s["name"] for s in r["segments"]] == list(DEFAULT_SEGMENTS)


def test_the_replay_recording_describes_what_it_flew() -> None:
    """responses-v1.16.0-sih-ekf-replay.npz: only accel_replay segments, each naming the
    follower and run its commands came from, flown to the end with the commands it logged."""
    meta, runs = load(DATA.with_name("responses-v1.16.0-sih-ekf-replay.npz"))
    assert meta["px4_version"].startswith("v1.16.0") and len(runs) == 2
    for r, d in zip(meta["runs"], runs, strict=True):
        assert r["params_env"]["EKF2_ACC_NOISE"] == 1.0  # conditions/px4-sih-ekf.yaml
        assert [s["name"] for s in r["segments"]] == ["accel_replay"] * 6
        for s in r["segments"]:
            assert s["replay"]["id"] in range(3, 11) and s["replay"]["source"]
            assert not s.get("aborted") and s["mode_at_end"] == "OFFBOARD"
            m = (d["setpoints_t"] >= s["t_start"]) & (d["setpoints_t"] <= s["t_end"])
            # a command per frame of the formation run (less its missing frames), as it changed
            assert m.sum() > 0.8 * 50 * (s["t_end"] - s["t_start"])
            assert np.all(d["setpoints"][m, 0] == 3135)  # acceleration only


def test_streams_have_the_rates_and_shapes_documented(rec: tuple[dict, list]) -> None:
    _, runs = rec
    for d in runs:
        for name, width in (("truth", 10), ("est_pos", 6), ("est_att", 4), ("setpoints", 10)):
            t, y = d[name + "_t"], d[name]
            assert y.shape == (len(t), width)
            assert np.all(np.diff(t) >= 0) and np.all(np.isfinite(y[:, :3]))
        # inside a segment: truth asked for at 50 Hz, the estimate at PX4's 30 Hz
        dt_truth = np.median(np.diff(d["truth_t"]))
        dt_est = np.median(np.diff(d["est_pos_t"]))
        assert 1 / dt_truth == pytest.approx(50, rel=0.1)
        assert 1 / dt_est == pytest.approx(30, rel=0.1)
        q = d["truth"][:, 6:10].astype(float)
        assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-3)


def test_stored_summary_is_what_the_analysis_computes(rec: tuple[dict, list]) -> None:
    meta, runs = rec
    for r, d in zip(meta["runs"], runs, strict=True):
        again = analyse_run(d, r)
        for seg, vals in r["summary"].items():
            for k, v in vals.items():
                if isinstance(v, float) and math.isfinite(v):
                    assert again[seg][k] == pytest.approx(v, rel=1e-9, abs=1e-12), (seg, k)


def test_responses_are_flight_data_not_noise(rec: tuple[dict, list]) -> None:
    """Loose physical bounds: 1 m/s^2 north for 3 s moves the vehicle north (drag-limited), a
    position hold stays within a metre of its setpoint by the estimate."""
    meta, _ = rec
    s = meta["summary"]
    v3 = s["accel_north"]["v_north_3s"]
    assert 0.2 < v3["mean"] < 2.0
    assert 0.1 < s["accel_up"]["v_up_1s"]["mean"] < 1.0
    assert s["pos_hold"]["est_vs_sp_h_max"]["max"] < 1.0
