"""Edge weights in the follower's sums (``controller.leader_weight``): e and ε weigh each edge,
the equilibrium stays, and the scenario's weight reaches every follower as the companion and
the lab build them."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import controller_for, edge_weights_of, follower_for
from companion.controllers import AxisGains, Gains, Limits, STAController
from companion.estimators import estimator_factory
from companion.follower import BearingFollower
from formation.scenario import ScenarioError, load_scenario
from tests.helpers import ROOT

PAPER10 = ROOT / "configs" / "paper10.yaml"
GAINS = Gains(xy=AxisGains(1.0, 2.0, 0.1), z=AxisGains(1.0, 2.0, 0.1))


def _unit(v: list[float]) -> np.ndarray:
    a = np.array(v, dtype=float)
    return a / np.linalg.norm(a)


def _follower(weights: dict[int, float] | None) -> BearingFollower:
    desired = {1: _unit([1, 0, 0]), 2: _unit([0, 1, 0]), 3: _unit([0, 0, 1])}
    return BearingFollower(
        7, desired, STAController(GAINS, Limits()), estimator_factory("fd"), weights=weights
    )


def test_weights_scale_each_edge_of_e_and_eps() -> None:
    w = {1: 3.0, 2: 1.0, 3: 0.5}
    g0 = {1: _unit([1, 0.1, 0]), 2: _unit([0.05, 1, 0]), 3: _unit([0, 0.02, 1])}
    g1 = {1: _unit([1, 0.12, 0]), 2: _unit([0.04, 1, 0]), 3: _unit([0, 0.05, 1])}
    plain, weighted = _follower(None), _follower(w)
    for f in (plain, weighted):
        f.update(0.0, g0)
    a, b = plain.update(0.02, g1), weighted.update(0.02, g1)
    desired = {1: _unit([1, 0, 0]), 2: _unit([0, 1, 0]), 3: _unit([0, 0, 1])}
    e_want = -sum(w[j] * (g1[j] - desired[j]) for j in w)
    eps_want = -sum(w[j] * (g1[j] - g0[j]) / 0.02 for j in w)
    np.testing.assert_allclose(b.e, e_want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.eps, eps_want, rtol=0, atol=1e-9)
    # unweighted: the paper's sums; all-ones weights are the same follower
    np.testing.assert_allclose(a.e, -sum(g1[j] - desired[j] for j in w), rtol=0, atol=1e-12)
    ones = _follower({1: 1.0, 2: 1.0, 3: 1.0})
    assert ones.group.weights is None and plain.group.weights is None
    # at the desired bearings the weighted errors vanish too (the equilibrium stays)
    at = _follower(w)
    at.update(0.0, desired)
    step = at.update(0.02, desired)
    assert float(np.abs(step.e).max()) < 1e-15 and float(np.abs(step.eps).max()) < 1e-12


def test_weights_must_be_positive() -> None:
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="weights"):
            _follower({1: bad})
    with pytest.raises(ScenarioError, match="leader_weight"):
        load_scenario(PAPER10, ["controller.leader_weight=0"])


def test_leader_weight_reaches_the_followers_of_a_scenario() -> None:
    sc = load_scenario(PAPER10, ["controller.leader_weight=2.5"])
    fid = sc.follower_ids[0]
    w = edge_weights_of(sc, fid)
    assert {j for j, x in w.items() if x == 2.5} == set(sc.neighbours(fid)) & set(sc.leader_ids)
    assert all(x == 1.0 for j, x in w.items() if j not in sc.leader_ids)
    f = follower_for(sc, fid, controller_for(sc))
    assert f.group.weights is not None
    want = [2.5 if j in sc.leader_ids else 1.0 for j in f.neighbours]
    np.testing.assert_array_equal(f.group.weights[:, 0], want)
    default = follower_for(load_scenario(PAPER10), fid, controller_for(sc))
    assert default.group.weights is None
