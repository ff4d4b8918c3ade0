"""Regressions of the control under real conditions (docs/control.md): configs/paper10-camera.yaml
(the recommended gains and input-aware estimator on the PX4-fitted plant, the disturbance suite,
0.2° bearings at 50 Hz) keeps its figures; the STA beats the PD under the disturbance suite.
The full 100 s, 3-seed check is slow; the CI version flies 30 s of one seed."""

from __future__ import annotations

import pytest

from fleet.lab import simulate
from formation.scenario import load_scenario
from tests.helpers import ROOT

CAMERA = ROOT / "configs" / "paper10-camera.yaml"
NOISELESS = ["sensors.noise_deg=0"]

# measured median 0.0060 / 0.0060 / 0.0060 (0.00597-0.00600), max 0.0112-0.0130 on seeds 1-3
# (benchmarks/results/control.json); the full run's bounds are issue 10's goal itself (median
# <= 0.0060, max <= 0.020 on each seed), which the recommended set meets by 0.1 %: a change that
# loses it fails here. The short run's bounds leave ~10 %.
FULL_MEDIAN_MAX, FULL_MAX_MAX = 0.0060, 0.020
SHORT_MEDIAN_MAX, SHORT_MAX_MAX = 0.0066, 0.0109


def test_paper10_camera_short() -> None:
    """30 s, seed 1 (window [15, 30] s): the recommended set holds the formation under noise,
    lag and the disturbance suite, with its separation (measured median 0.0060, max 0.0099,
    0.672 m)."""
    s = simulate(load_scenario(CAMERA, ["duration_s=30", "metric_window_s=[15,30]"])).summary
    assert not s.failed, s.verdict()
    assert s.table_ii["median"] < SHORT_MEDIAN_MAX, s.table_ii
    assert s.table_ii["max"] < SHORT_MAX_MAX, s.table_ii
    assert s.min_separation_m >= 0.5


@pytest.mark.slow
def test_table_i_gains_fail_there() -> None:
    """The paper's Table I gains under the same conditions (30 s): median 0.069."""
    short = ["duration_s=30", "metric_window_s=[15,30]"]
    table_i = [
        "controller.sta={xy: {k0: 0.15, k1: 0.9, k2: 0.0015}, z: {k0: 0.8, k1: 1.0, k2: 0.0012}}"
    ]
    s = simulate(load_scenario(CAMERA, short)).summary
    t1 = simulate(load_scenario(CAMERA, [*short, *table_i])).summary
    assert t1.table_ii["median"] > 5 * s.table_ii["median"], (t1.table_ii, s.table_ii)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_paper10_camera_full(seed: int) -> None:
    s = simulate(load_scenario(CAMERA, [f"seed={seed}"])).summary
    assert not s.failed, s.verdict()
    assert s.table_ii["median"] <= FULL_MEDIAN_MAX, s.table_ii
    assert s.table_ii["max"] <= FULL_MAX_MAX, s.table_ii
    assert s.min_separation_m >= 0.5


@pytest.mark.slow
def test_sta_beats_pd_under_the_disturbance_suite_noiseless() -> None:
    sc = load_scenario(CAMERA, NOISELESS)
    sta = simulate(sc, "sta").summary
    pd = simulate(sc, "pd").summary
    assert not sta.failed
    assert sta.table_ii["median"] * 2 <= pd.table_ii["median"], (sta.table_ii, pd.table_ii)
