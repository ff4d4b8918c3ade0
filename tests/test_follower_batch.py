"""The batched control core: a batch of agents computes what the agents compute one by one.

``fleet lab`` runs all followers as one ``FollowerGroup`` (one controller call, one estimator
batch over every edge); the companion runs a ``BearingFollower`` (a group of one). These tests
feed both the same inputs, with irregular times, missing and bad samples and unhealthy
followers, and require the same numbers (to 1e-12; in practice bit for bit)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.config import controller_for, follower_for, follower_group_for
from companion.controllers import (
    AxisGains,
    Gains,
    Limits,
    PDController,
    STAController,
    clamp_accel,
    clamp_accel_batch,
    make_controller,
)
from companion.estimators import (
    EstimatorList,
    FiniteDifference,
    InputKalman,
    estimator_batch,
    estimator_factory,
)
from companion.follower import BearingFollower, FollowerGroup
from formation.scenario import Scenario, load_scenario
from tests.helpers import ROOT

GAINS = Gains(xy=AxisGains(k0=0.5, k1=2.0, k2=0.3), z=AxisGains(k0=1.5, k1=4.0, k2=0.7))
LIMITS = Limits(accel_max_m_s2=1.5, tilt_max_deg=30.0)  # small: clamps are often active
TOL = 1e-12
PAPER10 = ROOT / "configs" / "paper10.yaml"
FloatArray = NDArray[np.float64]


def _times(rng: np.random.Generator, n: int) -> list[float]:
    """Increasing times with irregular steps, a repeated time and one going back."""
    t = np.cumsum(rng.uniform(0.005, 0.05, n)).tolist()
    t[5] = t[4]  # duplicate
    t[9] = t[8] - 0.01  # out of order
    return t


@pytest.mark.parametrize("kind", ["sta", "pd"])
def test_controller_batch_equals_agents_one_by_one(kind: str) -> None:
    rng = np.random.default_rng(7)
    n = 5
    batch = make_controller(kind, GAINS, LIMITS).with_agents(n)
    single = [make_controller(kind, GAINS, LIMITS) for _ in range(n)]
    assert batch.n_agents == n and all(c.n_agents == 1 for c in single)
    n_sat = n_bad = 0
    for step, t in enumerate(_times(rng, 60)):
        e = rng.normal(0.0, 0.4, (n, 3))
        eps = rng.normal(0.0, 0.4, (n, 3))
        if step % 7 == 3:
            e[1, 2] = math.nan  # a bad row
        if step % 11 == 5:
            eps[3, 0] = math.inf
        active = rng.random(n) > 0.2
        out = batch.update_batch(t, e, eps, active)
        for k in range(n):
            if not active[k]:  # an inactive agent: zero command, not saturated, state kept
                np.testing.assert_array_equal(out.accel_m_s2[k], 0.0)
                assert not out.saturated[k]
                continue
            ref = single[k].update(t, e[k], eps[k])
            np.testing.assert_allclose(out.accel_m_s2[k], ref.accel_m_s2, rtol=0, atol=TOL)
            assert bool(out.saturated[k]) == ref.saturated
            n_sat += ref.saturated
            if not np.isfinite(e[k]).all() or not np.isfinite(eps[k]).all():
                n_bad += 1
                np.testing.assert_array_equal(out.accel_m_s2[k], 0.0)
            row = out.row(k)
            if kind == "sta":
                assert (row.s is None) == (ref.s is None)
                assert row.nu is not None and ref.nu is not None
                np.testing.assert_allclose(row.nu, ref.nu, rtol=0, atol=TOL)
    assert n_sat > 10 and n_bad >= 2  # the clamps and the bad-input path were exercised
    if kind == "sta":
        nu = np.array([c.nu for c in single])
        np.testing.assert_allclose(batch.nu, nu, rtol=0, atol=TOL)  # type: ignore[attr-defined]
        assert np.abs(nu).max() > 0.01


def test_sta_inactive_agent_keeps_its_own_time() -> None:
    """An agent left out of a step does not integrate ν over the step it missed: its dt runs
    from its own last update."""
    c = STAController(GAINS, Limits(accel_max_m_s2=1e6, tilt_max_deg=89.9), n_agents=2)
    e = np.ones((2, 3))
    z = np.zeros((2, 3))
    c.update_batch(0.0, e, z)
    c.update_batch(1.0, e, z, np.array([True, False]))
    c.update_batch(1.5, e, z)
    k2 = np.array([0.3, 0.3, 0.7])
    np.testing.assert_allclose(c.nu[0], -k2 * 1.5, rtol=1e-12)
    np.testing.assert_allclose(c.nu[1], -k2 * 1.5, rtol=1e-12)  # one step of 1.5 s
    c.update_batch(2.0, e, z, np.array([False, True]))
    np.testing.assert_allclose(c.nu[0], -k2 * 1.5, rtol=1e-12)
    np.testing.assert_allclose(c.nu[1], -k2 * 2.0, rtol=1e-12)


def test_controllers_refuse_a_batch_of_the_wrong_size() -> None:
    c = PDController(GAINS, LIMITS, n_agents=3)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        c.update_batch(0.0, np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="one agent"):
        c.update(0.0, np.zeros(3), np.zeros(3))
    assert c.with_agents(1).update(0.0, np.ones(3), np.zeros(3)).saturated


def test_clamp_batch_equals_clamp_row_by_row() -> None:
    rng = np.random.default_rng(3)
    u = rng.normal(0.0, 4.0, (200, 3))
    u[7] = [math.nan, 0.0, 0.0]
    out, active = clamp_accel_batch(u, LIMITS)
    assert 20 < int(active.sum()) < 200
    for k in range(len(u)):
        ref, act = clamp_accel(u[k], LIMITS)
        np.testing.assert_allclose(out[k], ref, rtol=0, atol=TOL)
        assert bool(active[k]) == act
    assert np.isfinite(u).sum() == 599  # the input is not modified


def test_finite_difference_batch_equals_edges_one_by_one() -> None:
    rng = np.random.default_rng(11)
    m = 6
    batch = FiniteDifference(max_gap_s=0.1, n=m)
    single = [FiniteDifference(max_gap_s=0.1) for _ in range(m)]
    accepted = rejected = 0
    for t in _times(rng, 80):
        idx = np.flatnonzero(rng.random(m) > 0.3)  # some edges missing from the frame
        g = rng.normal(size=(len(idx), 3))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        if len(idx) > 1 and rng.random() < 0.1:
            g[1, 0] = math.nan
        ok = batch.update_many(t, g, idx)
        for r, i in enumerate(idx):
            assert bool(ok[r]) == single[i].update(t, g[r])
            accepted += int(ok[r])
            rejected += int(not ok[r])
        for i in range(m):
            np.testing.assert_array_equal(batch.rates[i], single[i].rate)
            np.testing.assert_array_equal(batch.bearings[i], single[i].bearing)
            view = batch.edge(i)
            assert view.t_s == single[i].t_s
    assert accepted > 200 and rejected > 10
    assert np.abs(batch.rates).max() > 1.0  # rates computed, not only restarts after gaps


def test_finite_difference_rows_handed_out_stay_valid() -> None:
    fd = FiniteDifference(n=2)
    fd.update_many(0.0, np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    g0, r0 = fd.edge(0).bearing, fd.rates[1]
    fd.update_many(0.1, np.array([[0, 0, 1.0], [0, 0, 1.0]]))
    np.testing.assert_array_equal(g0, [1.0, 0, 0])
    np.testing.assert_array_equal(r0, 0.0)
    np.testing.assert_allclose(fd.rates[1], [0, -10.0, 10.0])
    with pytest.raises(ValueError, match="twice"):
        fd.update_many(0.2, np.zeros((2, 3)), np.array([0, 0]))


def test_estimator_batch_kinds() -> None:
    fd = estimator_batch(estimator_factory("fd", {"max_gap_s": 0.2}), None, 4)
    assert isinstance(fd, FiniteDifference) and fd.n == 4 and fd.max_gap_s == 0.2
    make = estimator_factory("input_kalman", {"tau_s": 0.1})
    ik = estimator_batch(make, [2.0, 4.0], 2)
    assert isinstance(ik, EstimatorList)
    first = ik.edge(1)
    assert isinstance(first, InputKalman) and first.distance_m == 4.0
    ik.known_input_many(0.0, np.ones((2, 3)))
    ik.reset()  # new estimators: no state and no commands kept
    assert ik.edge(1) is not first and not ik.edge(1)._inputs  # type: ignore[attr-defined]


def _frames(
    sc: Scenario, n_frames: int, seed: int
) -> Iterator[tuple[float, dict[int, dict[int, FloatArray]]]]:
    """Bearing frames of the agents moving on random walks, with neighbours missing."""
    rng = np.random.default_rng(seed)
    p = sc.initial_positions()
    for k in range(n_frames):
        p = p + rng.normal(0.0, 0.02, p.shape)
        t = 0.02 * (k + 1)
        frame = {}
        for fid in sc.follower_ids:
            bearings = {}
            for j in sc.neighbours(fid):
                if rng.random() < 0.05 or (fid == 5 and 40 <= k < 100):  # 5 loses all: stale
                    continue
                d = p[sc.row(j)] - p[sc.row(fid)]
                bearings[j] = d / np.linalg.norm(d)
            frame[fid] = bearings
        yield t, frame


@pytest.mark.parametrize(
    ("kind", "overrides"),
    [
        ("sta", []),
        ("pd", []),
        ("sta", ["estimator.kind=input_kalman"]),
        ("sta", ["estimator.kind=kalman"]),
        ("sta", ["estimator.kind=input_kalman", "controller.leader_weight=2.5"]),
    ],
)
def test_group_equals_followers_one_by_one(kind: str, overrides: list[str]) -> None:
    """``fleet lab``'s group of all followers and the companion's one-by-one followers give the
    same commands, errors and health on the same frames (stale neighbours included)."""
    sc = load_scenario(PAPER10, overrides)
    ids = sc.follower_ids
    group = follower_group_for(sc, ids, controller_for(sc, kind).with_agents(len(ids)))
    ones = [follower_for(sc, fid, controller_for(sc, kind), stale_after_s=0.5) for fid in ids]
    assert isinstance(group, FollowerGroup) and all(isinstance(f, BearingFollower) for f in ones)
    edges = [(k, j) for k, nb in enumerate(group.neighbours) for j in nb]
    col = {kj: e for e, kj in enumerate(edges)}
    got: list[FloatArray] = []
    want: list[FloatArray] = []
    for t, frame in _frames(sc, 120, seed=5):
        idx = [col[(k, j)] for k, fid in enumerate(ids) for j in frame[fid]]
        g = np.array([g for fid in ids for g in frame[fid].values()])
        order = np.argsort(idx)
        group.observe(t, g[order], np.array(idx, dtype=np.intp)[order])
        step = group.command(t)
        got.append(
            np.hstack([step.accel_m_s2, step.e, step.eps, step.healthy[:, None]]).astype(float)
        )
        rows = []
        for k, f in enumerate(ones):
            assert f.observe(t, frame[ids[k]]) == ()
            ref = f.command(t)
            rows.append([*ref.accel_m_s2, *ref.e, *ref.eps, float(ref.healthy)])
            assert bool(step.output.saturated[k]) == ref.output.saturated
        want.append(np.array(rows))
    a, b = np.array(got), np.array(want)
    np.testing.assert_allclose(a, b, rtol=0, atol=TOL)
    assert (b[:, :, 9] == 0).sum() >= 20  # follower 5 went stale and came back
    assert np.abs(b[:, :, :3]).max() > 1e-3


def test_bearing_follower_refuses_unknown_bad_and_old_samples() -> None:
    sc = load_scenario(PAPER10)
    f = follower_for(sc, 3, controller_for(sc))
    nb = f.neighbours
    tilted = np.array([0.8, 0.6, 0.0])
    assert f.observe(0.98, {j: tilted for j in nb}) == ()
    g = {j: np.array([1.0, 0.0, 0.0]) for j in nb}
    assert f.observe(1.0, g) == ()
    assert np.abs(f.estimators[nb[0]].rate).max() > 1.0
    bad = {99: np.ones(3), nb[0]: np.zeros(2), nb[1]: np.array([0.0, math.nan, 1.0])}
    bad[nb[2]] = np.array([0.0, 1.0, 0.0])
    assert f.observe(1.0, bad) == (99, nb[0], nb[1], nb[2])  # nb[2]: not newer; in frame order
    assert f.estimators[nb[0]].t_s == 1.0
    assert f.observe(1.02, {nb[2]: np.array([0.0, 1.0, 0.0])}) == ()
    assert f.estimators[nb[2]].t_s == 1.02
    np.testing.assert_allclose(f.estimators[nb[2]].rate, [-50.0, 50.0, 0.0])
    step = f.command(1.51)  # the others are 0.51 s old: stale
    assert not step.healthy and step.stale == (nb[0], nb[1])
    np.testing.assert_array_equal(step.accel_m_s2, 0.0)
    # a stale neighbour counts as at its desired bearing, at rest: e and ε are nb[2]'s alone
    g_star = sc.desired_bearings_of(3)[nb[2]]
    np.testing.assert_allclose(step.e, -(np.array([0.0, 1.0, 0.0]) - g_star), atol=1e-15)
    np.testing.assert_allclose(step.eps, [50.0, -50.0, 0.0], atol=1e-9)
    f.reset()
    assert all(e.t_s is None for e in f.estimators.values())
