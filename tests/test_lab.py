"""Closed loop in the in-process simulator: convergence of both controllers on a small rigid
formation, the paper's Table II reproduced, and the paper's printed PD sign diverging."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import controller_for, estimator_for
from companion.follower import BearingFollower
from fleet.lab import LabResult, paper_sign_pd, simulate
from formation.scenario import Scenario, load_scenario, parse_scenario
from tests.helpers import ROOT
from tests.paper_data import reference_values

REPO = Path(__file__).resolve().parents[1]
PAPER10 = REPO / "configs" / "paper10.yaml"

SMALL: dict[str, Any] = {
    "version": 1,
    "name": "tet4",
    "duration_s": 20.0,
    "metric_window_s": [10.0, 20.0],
    "agents": [
        {
            "id": 1,
            "role": "leader",
            "initial": [0, 0, 5],
            "desired": [0, 0, 5],
            "trajectory": {"kind": "constant", "velocity": [0.05, 0, 0]},
        },
        {
            "id": 2,
            "role": "leader",
            "initial": [2, 0, 5],
            "desired": [2, 0, 5],
            # along the 1-2 baseline (as the paper's bumps): bearing g_12 stays exact, the
            # formation breathes in scale, so the followers chase a moving, accelerating target
            "trajectory": {
                "kind": "sinusoid",
                "amplitude": [0.1, 0, 0],
                "freq_hz": 0.1,
                "offset": [0.05, 0, 0],
            },
        },
        {"id": 3, "role": "follower", "initial": [1.3, 1.4, 5.2], "desired": [1, 1.5, 5]},
        {"id": 4, "role": "follower", "initial": [0.8, 0.4, 6.3], "desired": [1, 0.5, 6.5]},
        {"id": 5, "role": "follower", "initial": [2.4, 1.0, 4.4], "desired": [2.2, 1.2, 4.2]},
    ],
    "graph": {"edges": [[1, 2], [1, 3], [1, 4], [2, 3], [2, 4], [3, 4], [2, 5], [3, 5], [4, 5]]},
    "controller": {
        "kind": "sta",
        # the study gains of docs/design.md (the paper's k2 ≈ 1e-3 integrates too slowly for 20 s)
        "sta": {
            "xy": {"k0": 1.46, "k1": 6.19, "k2": 0.083},
            "z": {"k0": 4.22, "k1": 2.73, "k2": 0.136},
        },
        "pd": {"xy": {"k0": 5.12, "k1": 8.7}, "z": {"k0": 4.12, "k1": 7.7}},
    },
}


def small(**changes: Any) -> Scenario:
    raw = copy.deepcopy(SMALL)
    raw.update(changes)
    return parse_scenario(raw)


@pytest.fixture(scope="module")
def small_runs() -> dict[str, LabResult]:
    sc = small()
    return {"sta": simulate(sc, "sta"), "pd": simulate(sc, "pd")}


# measured: t_conv 1.98 / 5.16 s, max e_m 0.0014 / 0.0093, final |p - p*| 0.006 / 0.022 m
@pytest.mark.parametrize(
    ("kind", "t_conv_s", "em_max", "perr_m"), [("sta", 4.0, 0.003, 0.015), ("pd", 8.0, 0.015, 0.04)]
)
def test_small_formation_converges(
    small_runs: dict[str, LabResult], kind: str, t_conv_s: float, em_max: float, perr_m: float
) -> None:
    r = small_runs[kind]
    s = r.summary
    assert r.e_m[0] > 0.1  # starts well away from the formation
    assert not s.diverged and not r.diverged
    assert s.t_converge_s is not None and s.t_converge_s < t_conv_s
    assert s.table_ii["max"] < em_max
    assert s.pos_err_final_m < perr_m
    assert s.min_separation_m > 0.5
    assert r.stale_steps == 0
    assert r.t_s[-1] == pytest.approx(20.0)
    # the leaders flew their references (formation moved), followers kept the shape
    assert r.positions_m[-1, 0, 0] - r.positions_m[0, 0, 0] == pytest.approx(1.0, abs=1e-6)


def test_sta_tracks_the_accelerating_target_better_than_pd(
    small_runs: dict[str, LabResult],
) -> None:
    sta, pd = small_runs["sta"].summary, small_runs["pd"].summary
    assert sta.table_ii["median"] < pd.table_ii["median"] / 3  # measured 0.0007 vs 0.0064


def test_small_formation_paper_sign_pd_diverges() -> None:
    sc = small()
    r = simulate(sc, "pd", controller_factory=paper_sign_pd(sc))
    assert r.summary.diverged
    assert not np.isfinite(r.summary.table_ii["median"]) or r.summary.table_ii["median"] > 0.1


def test_sta_rejects_a_constant_disturbance_pd_does_not() -> None:
    dist = {"followers": [{"kind": "constant", "accel": [0.3, -0.2, 0.4]}]}
    sta = simulate(small(disturbances=dist), "sta").summary
    pd = simulate(small(disturbances=dist), "pd").summary
    assert not sta.diverged and not pd.diverged
    # measured: |p - p*| 0.026 m (sta) vs 0.235 m (pd); e_m median 0.0049 vs 0.070
    assert sta.pos_err_final_m < 0.05
    assert pd.pos_err_final_m > 5 * sta.pos_err_final_m  # PD has no integral action
    assert pd.table_ii["median"] > 5 * sta.table_ii["median"]


def test_noisy_bearings_kalman_beats_fd_and_runs_are_seeded() -> None:
    sensors = {"noise_deg": 0.2}
    kal = simulate(small(sensors=sensors, estimator={"kind": "kalman"}), "sta")
    fd = simulate(small(sensors=sensors, estimator={"kind": "fd"}), "sta")
    again = simulate(small(sensors=sensors, estimator={"kind": "kalman"}), "sta")
    np.testing.assert_array_equal(kal.e_m, again.e_m)  # same seed, same run
    assert kal.summary.table_ii["median"] < 0.01
    assert kal.summary.table_ii["median"] < fd.summary.table_ii["median"]


def test_dropout_and_latency_still_converge() -> None:
    r = simulate(small(sensors={"dropout": 0.2, "latency_s": 0.02}), "sta")
    assert not r.summary.diverged
    assert r.summary.table_ii["median"] < 0.005


def test_follower_core_errors_match_reference_at_paper_start() -> None:
    """The BearingFollower's e_i from one bearing frame equals the geometry (paper, t = 0)."""
    ref = reference_values()["follower_error_vectors_e_i_at_initial_positions"]
    sc = load_scenario(PAPER10)
    p0 = sc.initial_positions()
    for fid in sc.follower_ids:
        f = BearingFollower(
            fid,
            sc.desired_bearings_of(fid),
            controller_for(sc),
            estimator_for(sc),
        )
        frame = {}
        for j in sc.neighbours(fid):
            d = p0[sc.row(j)] - p0[sc.row(fid)]
            frame[j] = d / np.linalg.norm(d)
        step = f.update(0.0, frame)
        assert step.healthy
        np.testing.assert_allclose(step.e, ref[str(fid)], atol=1e-6, err_msg=f"follower {fid}")


# -- the paper's experiment (each full run ≈ 5 s; run once per module) ----------------------


@pytest.fixture(scope="module")
def paper_runs() -> dict[str, LabResult]:
    sc = load_scenario(PAPER10)
    return {
        "sta": simulate(sc, "sta"),
        "pd": simulate(sc, "pd"),
        "pd_paper_sign": simulate(sc, "pd", controller_factory=paper_sign_pd(sc)),
    }


def test_paper_sta_table_ii(paper_runs: dict[str, LabResult]) -> None:
    s = paper_runs["sta"].summary
    assert not s.diverged
    assert 0.0031 <= s.table_ii["median"] <= 0.0041  # the paper: 0.0036; measured 0.00361
    assert s.table_ii["min"] < s.table_ii["median"] < s.table_ii["max"]
    assert s.window_s == [15.0, 100.0]
    assert paper_runs["sta"].t_s[-1] == pytest.approx(100.0)


def test_paper_pd_corrected_sign_converges(paper_runs: dict[str, LabResult]) -> None:
    s = paper_runs["pd"].summary
    assert not s.diverged
    assert s.table_ii["median"] <= 0.0045  # measured 0.00316
    assert s.t_converge_s is not None and s.t_converge_s < 15.0


def test_paper_printed_pd_sign_diverges(paper_runs: dict[str, LabResult]) -> None:
    r = paper_runs["pd_paper_sign"]
    assert r.diverged and r.summary.diverged
    assert r.t_s[-1] < 100.0  # stopped early
    assert float(np.nanmax(r.e_m)) > 1.0


@pytest.mark.parametrize("kind", ["sta", "pd"])
def test_quadrotor_dynamics_still_converge(kind: str) -> None:
    """The lab with the shim's quadrotor model (lag, drag, tilt limits; PX4-like velocity loop for
    the leaders): the formation still converges, less tightly than with ideal dynamics."""
    ideal = simulate(small(), kind).summary
    quad = simulate(
        small(
            dynamics={"kind": "quadrotor", "tau_s": 0.12, "drag_per_s": 0.15},
            rates={"physics_hz": 250.0, "control_hz": 50.0, "sensing_hz": 50.0},
        ),
        kind,
    ).summary
    assert not quad.diverged
    assert quad.t_converge_s is not None and quad.t_converge_s < 12.0
    assert quad.table_ii["median"] < 0.01
    assert quad.min_separation_m > 0.5
    # lag and drag are disturbances the ideal model does not have: the result differs
    assert quad.table_ii["median"] != pytest.approx(ideal.table_ii["median"], rel=1e-3)


def test_unknown_quadrotor_parameter_is_named() -> None:
    from formation.errors import ConfigError

    with pytest.raises(ConfigError, match="tau_ms"):
        simulate(small(dynamics={"kind": "quadrotor", "tau_ms": 120}), "sta")


def _leader_error_rms(res: LabResult) -> float:
    """RMS over the leaders and the flight of truth − reference (from where they started)."""
    sc = res.scenario
    p0 = sc.initial_positions()
    errs = []
    for lid in sc.leader_ids:
        r, traj = sc.row(lid), sc.agent(lid).reference()
        assert traj is not None
        ref = np.array([p0[r] + traj.displacement(float(t)) for t in res.t_s])
        errs.append(res.positions_m[:, r, :] - ref)
    return float(np.sqrt(np.mean(np.square(errs))))


PX4_RATES = {"physics_hz": 250.0, "control_hz": 50.0, "sensing_hz": 50.0}


def test_the_leaders_fly_with_the_scenarios_px4_gains() -> None:
    """PX4's position loop of the lab's leaders takes the scenario's px4_params, as the shim's
    vehicles do: a tenth of the position gain lets them lag their reference further (1.7x)."""
    quad = {"kind": "quadrotor", "tau_s": 0.12, "drag_per_s": 0.15}
    firm = simulate(small(dynamics=quad, rates=PX4_RATES, duration_s=10.0), "sta")
    soft = simulate(
        small(dynamics=quad, rates=PX4_RATES, duration_s=10.0, px4_params={"MPC_XY_P": 0.1}),
        "sta",
    )
    assert _leader_error_rms(soft) > 1.5 * _leader_error_rms(firm)


def test_the_leaders_fly_on_their_estimate_as_on_px4() -> None:
    """With the px4-sih-ekf profile (px4_sih and the ins estimate) the lab's leaders close
    PX4's loops on an estimate that misses what their attitude errors do: they follow their
    reference decimetres off, as PX4's did on its line at 0.1 m/s (0.15 / 0.09 / 0.16 m RMS in
    truth, docs/px4-observations.md (o)); without the estimate only the attitude errors the
    loop sees remain."""
    import yaml

    prof = yaml.safe_load(
        (ROOT / "configs" / "conditions" / "px4-sih-ekf-profile.yaml").read_text()
    )
    base = {"dynamics": prof["dynamics"], "rates": PX4_RATES, "duration_s": 20.0}
    base["px4_params"] = {"MPC_XY_P": 1.5, "MPC_XY_VEL_P_ACC": 3.0, "MPC_XY_VEL_I_ACC": 1.0}
    on_est = simulate(small(**base, estimate_noise=prof["estimate_noise"]), "sta")
    on_truth = simulate(small(**base), "sta")
    assert 0.08 < _leader_error_rms(on_est) < 0.4
    assert _leader_error_rms(on_est) > 1.5 * _leader_error_rms(on_truth)
