"""`fleet tune`: the robust objective and its hard separation constraint, the parameter space,
a deterministic result for a fixed seed (a tiny budget), and an overlay the other commands
accept."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from fleet.cli import main as fleet_main
from fleet.tune import PENALTY, Weights, overlay_text, param_space, score, tune
from formation.errors import ConfigError
from formation.scenario import load_scenario
from tests.helpers import SMALL5

SHORT = ["duration_s=4", "metric_window_s=[2,4]"]  # small5 in ~0.5 s a run


def run(median: float, mx: float, sep: float, u: float = 0.1, tv: float = 2.0) -> dict[str, Any]:
    return {
        "table_ii": {"min": 0.0, "median": median, "max": mx},
        "min_separation_m": sep,
        "u_rms": u,
        "tv_per_s": tv,
        "diverged": False,
    }


def test_objective_is_robust_and_separation_is_a_hard_constraint() -> None:
    w = Weights(max=0.25, effort=1e-3, tv=1e-5)
    s = score([run(0.004, 0.01, 0.8), run(0.006, 0.02, 0.7), run(0.005, 0.012, 0.9)], w, 0.5)
    assert s.feasible
    assert s.median == 0.005 and s.max == 0.02 and s.min_sep_m == 0.7
    assert s.j == pytest.approx(0.005 + 0.25 * 0.02 + 1e-3 * 0.1 + 1e-5 * 2.0)
    # one seed closer than the safety radius: infeasible, worse than any feasible candidate
    close = score([run(0.001, 0.002, 0.8), run(0.001, 0.002, 0.49)], w, 0.5)
    assert not close.feasible and close.j > PENALTY > s.j
    # the worse the violation, the worse the score
    closer = score([run(0.001, 0.002, 0.8), run(0.001, 0.002, 0.2)], w, 0.5)
    assert closer.j > close.j
    diverged = score([{**run(0.001, 0.002, 0.8), "diverged": True}], w, 0.5)
    assert not diverged.feasible
    nan = score([run(float("nan"), 0.002, 0.8)], w, 0.5)
    assert not nan.feasible


def test_parameter_space_refuses_what_it_cannot_tune() -> None:
    sc = load_scenario(SMALL5)
    space = param_space(sc, ["controller.sta.xy.k1", "controller.sta.z.k2"])
    assert [p.scale for p in space] == ["log", "log"]
    assert space[0].from_x(space[0].to_x(1.0)) == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="cannot tune 'noise_deg'"):
        param_space(sc, ["sensors.noise_deg"])
    with pytest.raises(ConfigError, match="not a numeric field"):
        param_space(sc, ["estimator.q"])  # small5 flies fd: it has no q


def test_tune_is_deterministic_and_its_overlay_is_accepted(tmp_path: Path) -> None:
    sc = load_scenario(SMALL5, SHORT)
    params = ["controller.sta.xy.k1", "controller.sta.z.k1"]
    kw: dict[str, Any] = {"params": params, "n_seeds": 2, "budget_runs": 10, "seed": 3}
    a = tune(sc, **kw)
    b = tune(sc, **kw)
    assert a.best == b.best and a.after == b.after and a.history == b.history
    assert a.runs == 10 and a.evaluations == 5  # the start and 4 candidates, 2 seeds each
    assert a.after.j <= a.before.j
    c = tune(sc, **{**kw, "seed": 4})
    assert c.history != a.history  # the optimiser's seed matters
    # the overlay: YAML with the table in its header, accepted by --conditions
    path = tmp_path / "tuned.yaml"
    path.write_text(overlay_text(a, "test"))
    text = path.read_text()
    assert "| before |" in text and "| after |" in text
    tuned = load_scenario(SMALL5, SHORT, conditions=[path])
    assert tuned.controller.sta.xy.k1 == pytest.approx(a.best["controller.sta.xy.k1"], rel=1e-5)
    assert yaml.safe_load(text) == a.overlay


def test_tune_command_writes_the_overlay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.yaml"
    args = ["tune", str(SMALL5), *[x for s in SHORT for x in ("--set", s)]]
    args += ["--params", "controller.sta.xy.k0", "--budget", "4", "--seeds", "1", "--quiet"]
    assert fleet_main([*args, "--out", str(out)]) == 0
    assert "overlay written to" in capsys.readouterr().out
    assert fleet_main(["lab", str(SMALL5), "--quiet", "--conditions", str(out), *args[2:6]]) == 0
    assert fleet_main([*args[:-1], "--budget", "1", "--out", str(out)]) == 2  # < 2 candidates


def test_the_overlay_carries_the_estimator_that_was_tuned(tmp_path: Path) -> None:
    """An estimator set for the tune (here input_kalman with a dead time and a lag, over small5's
    fd) is in the overlay whole: applied to the file alone it flies that estimator with the
    tuned q, not input_kalman's defaults (input_delay_s 0)."""
    est = "estimator={kind: input_kalman, tau_s: 0.02, drag_per_s: 0.5, input_delay_s: 0.2}"
    sc = load_scenario(SMALL5, [*SHORT, est])
    a = tune(sc, params=["estimator.q"], n_seeds=1, budget_runs=3, seed=3)
    assert a.overlay["estimator"]["input_delay_s"] == 0.2
    path = tmp_path / "tuned.yaml"
    path.write_text(overlay_text(a, "test"))
    tuned = load_scenario(SMALL5, SHORT, conditions=[path])
    assert tuned.estimator == sc.estimator.model_copy(update={"q": a.overlay["estimator"]["q"]})
    assert tuned.estimator.q == pytest.approx(a.best["estimator.q"], rel=1e-5)
    # over a file with the same kind and values of its own, those are replaced (distance_m: the
    # tuned estimator had the default, None: the desired distances)
    own = tmp_path / "own.yaml"
    own.write_text(yaml.safe_dump({"estimator": {"kind": "input_kalman", "distance_m": 5.0}}))
    assert load_scenario(SMALL5, SHORT, conditions=[own]).estimator.distance_m == 5.0
    assert load_scenario(SMALL5, SHORT, conditions=[own, path]).estimator == tuned.estimator
