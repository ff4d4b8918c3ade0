"""Bearing-rate estimators against an analytic rotating bearing, with and without noise, with
irregular sampling and dropped samples; refusal of bad samples; the RateEstimator contract; the
input-aware filter against a follower that accelerates through a known lag (its known input),
with dropouts, latency and out-of-order frames."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

from companion.estimators import (
    EstimatorList,
    FiniteDifference,
    InputKalman,
    KalmanRate,
    LevantDifferentiator,
    RateEstimator,
    estimator_factory,
)
from formation.errors import ConfigError
from sitl_shim.bearing_noise import perturb

OMEGA_RAD_S = 0.5
TILT_RAD = 0.4
RATE_NORM = OMEGA_RAD_S * math.cos(TILT_RAD)  # |ġ| = 0.46 1/s
ACCEL_NORM = OMEGA_RAD_S**2 * math.cos(TILT_RAD)  # |g̈| = 0.23 1/s²

IMPLEMENTATIONS: dict[str, Callable[[], RateEstimator]] = {
    "fd": FiniteDifference,
    "levant": LevantDifferentiator,
    "kalman": KalmanRate,
    "input_kalman": InputKalman,
}


def signal(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A unit bearing on a cone rotating about z at OMEGA, and its exact rate."""
    a = OMEGA_RAD_S * t_s
    c = math.cos(TILT_RAD)
    g = np.array([math.cos(a) * c, math.sin(a) * c, math.sin(TILT_RAD)])
    rate = OMEGA_RAD_S * np.array([-math.sin(a) * c, math.cos(a) * c, 0.0])
    return g, rate


def run(
    est: RateEstimator,
    times: np.ndarray,
    noise_deg: float = 0.0,
    seed: int = 0,
    settle_s: float = 5.0,
) -> np.ndarray:
    """Feed the analytic signal at ``times``; return |rate error| after ``settle_s``."""
    rng = np.random.default_rng(seed)
    errs = []
    for t in times:
        g, rate = signal(float(t))
        if noise_deg:
            g = perturb(g, noise_deg, rng)
        assert est.update(float(t), g)
        if t > settle_s:
            errs.append(float(np.linalg.norm(est.rate - rate)))
    return np.array(errs)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


def irregular_times(seed: int, t_end_s: float = 10.0, drop: float = 0.2) -> np.ndarray:
    """Sample intervals uniform in [10, 30] ms, and a fraction ``drop`` of samples lost."""
    rng = np.random.default_rng(seed)
    dts = rng.uniform(0.01, 0.03, size=int(t_end_s / 0.01))
    t = np.cumsum(dts)
    t = t[t < t_end_s]
    return t[rng.random(t.size) >= drop]


# -- analytic signals ------------------------------------------------------------------------


def test_fd_noiseless_error_is_the_analytic_half_step_lag() -> None:
    for hz in (50.0, 1000.0):
        dt = 1.0 / hz
        errs = run(FiniteDifference(), np.arange(0.0, 8.0, dt))
        # backward difference = rate at the mid-interval: error ≈ |g̈|·dt/2
        assert errs.max() == pytest.approx(ACCEL_NORM * dt / 2, rel=0.05)


def test_fd_irregular_and_dropped_samples() -> None:
    times = irregular_times(1)
    est = FiniteDifference()
    est.update(float(times[0]), signal(float(times[0]))[0])
    for t_prev, t in itertools.pairwise(times):
        est.update(float(t), signal(float(t))[0])
        dt = float(t - t_prev)
        # the difference over each actual interval: lag ≈ |g̈|·dt/2 (the time base is used)
        err = float(np.linalg.norm(est.rate - signal(float(t))[1]))
        assert err == pytest.approx(ACCEL_NORM * dt / 2, rel=0.05, abs=1e-5)
        assert np.linalg.norm(est.rate - signal(float(t) - dt / 2)[1]) < 1e-4


def test_fd_long_gap_restarts_the_difference() -> None:
    est = FiniteDifference(max_gap_s=0.5)
    est.update(0.0, signal(0.0)[0])
    est.update(0.02, signal(0.02)[0])
    assert np.linalg.norm(est.rate) == pytest.approx(RATE_NORM, rel=0.02)
    est.update(1.0, signal(1.0)[0])  # 0.98 s gap
    np.testing.assert_array_equal(est.rate, np.zeros(3))
    est.update(1.02, signal(1.02)[0])
    assert np.linalg.norm(est.rate - signal(1.01)[1]) < 1e-3


def test_fd_amplifies_noise() -> None:
    errs = run(FiniteDifference(), np.arange(0.0, 10.0, 0.02), noise_deg=0.2)
    # white angular noise σ over dt: rate noise ≈ sqrt(2)·σ/dt per tangent axis ≈ 0.35
    sigma = math.radians(0.2)
    assert rms(errs) == pytest.approx(math.sqrt(2) * sigma * math.sqrt(2) / 0.02, rel=0.3)


def test_levant_fast_sampling_noiseless_and_noisy() -> None:
    times = np.arange(0.0, 10.0, 1e-3)
    clean = run(LevantDifferentiator(), times)
    assert clean.max() < 0.03 * RATE_NORM * 2  # < 0.028 1/s, measured 0.013
    noisy = run(LevantDifferentiator(), times, noise_deg=0.2)
    fd_noisy = run(FiniteDifference(), times, noise_deg=0.2)
    assert rms(noisy) < 0.05
    assert rms(noisy) < rms(fd_noisy) / 50


def test_levant_irregular_sampling_converges() -> None:
    errs = run(LevantDifferentiator(), irregular_times(2))
    assert rms(errs) < 0.2 * RATE_NORM  # poor at camera rates (docs/design.md), but bounded


def test_kalman_noiseless_tracks_rate() -> None:
    errs = run(KalmanRate(), np.arange(0.0, 10.0, 0.02))
    assert errs.max() < 0.02 * RATE_NORM * 1.5  # measured 0.005
    errs = run(KalmanRate(), irregular_times(3))
    assert errs.max() < 0.015


def test_kalman_beats_fd_with_noise_at_camera_rate() -> None:
    times = np.arange(0.0, 10.0, 0.02)
    kal = np.concatenate([run(KalmanRate(), times, noise_deg=0.2, seed=s) for s in range(3)])
    fd = np.concatenate([run(FiniteDifference(), times, noise_deg=0.2, seed=s) for s in range(3)])
    assert rms(kal) < 0.08  # measured ≈ 0.04
    assert rms(kal) < rms(fd) / 5


def test_kalman_predicts_across_a_dropout() -> None:
    est = KalmanRate()
    for t in np.arange(0.0, 6.0, 0.02):
        est.update(float(t), signal(float(t))[0])
    est.update(6.3, signal(6.3)[0])  # 0.32 s without samples
    assert np.linalg.norm(est.rate - signal(6.3)[1]) < 0.05 * RATE_NORM * 2


@pytest.mark.parametrize("kind", list(IMPLEMENTATIONS))
def test_estimated_bearing_is_unit_and_close(kind: str) -> None:
    est = IMPLEMENTATIONS[kind]()
    rng = np.random.default_rng(4)
    for t in np.arange(0.0, 6.0, 0.01):
        est.update(float(t), perturb(signal(float(t))[0], 0.2, rng))
    g_true = signal(float(est.t_s or 0.0))[0]
    assert np.linalg.norm(est.bearing) == pytest.approx(1.0, abs=1e-3)
    assert np.linalg.norm(est.bearing - g_true) < 3 * math.radians(0.2)


# -- refusal of bad samples and the contract ------------------------------------------------


def _state(est: RateEstimator) -> tuple[np.ndarray, np.ndarray, float | None]:
    return est.bearing.copy(), est.rate.copy(), est.t_s


@pytest.mark.parametrize("kind", list(IMPLEMENTATIONS))
def test_bad_samples_are_refused_without_state_change(kind: str) -> None:
    est = IMPLEMENTATIONS[kind]()
    for t in (0.0, 0.02, 0.04, 0.06):
        assert est.update(t, signal(t)[0])
    before = _state(est)
    g_ok = signal(0.08)[0]
    bad = [
        (0.06, g_ok),  # duplicate time
        (0.05, g_ok),  # out of order
        (math.nan, g_ok),
        (math.inf, g_ok),
        (0.08, np.array([np.nan, 0.0, 1.0])),
        (0.08, np.array([np.inf, 0.0, 0.0])),
        (0.08, np.array([1.0, 0.0])),  # wrong shape
    ]
    for t, g in bad:
        assert est.update(t, g) is False, (t, g)
        after = _state(est)
        np.testing.assert_array_equal(after[0], before[0])
        np.testing.assert_array_equal(after[1], before[1])
        assert after[2] == before[2]
    assert est.update(0.08, g_ok)  # and it still works


@pytest.mark.parametrize("kind", list(IMPLEMENTATIONS))
def test_rate_estimator_contract(kind: str) -> None:
    """Every implementation: starts empty, first sample sets the bearing with zero rate,
    t_s follows accepted samples, outputs are (3,) finite arrays, reset empties it, and the
    factory builds the same kind."""
    make = estimator_factory(kind)
    for est in (IMPLEMENTATIONS[kind](), make()):
        assert type(est) is type(IMPLEMENTATIONS[kind]())
        assert est.t_s is None
        g0 = signal(1.0)[0]
        assert est.update(1.0, g0)
        assert est.t_s == 1.0
        np.testing.assert_allclose(est.bearing, g0, atol=1e-9)
        np.testing.assert_allclose(est.rate, 0.0, atol=1e-12)
        for t in np.arange(1.02, 3.0, 0.02):
            assert est.update(float(t), signal(float(t))[0])
            assert est.bearing.shape == (3,) and est.rate.shape == (3,)
            assert np.all(np.isfinite(est.bearing)) and np.all(np.isfinite(est.rate))
        assert est.t_s == pytest.approx(2.98)
        # the rate lies (nearly) in the tangent plane of the bearing
        assert abs(float(est.bearing @ est.rate)) < 0.02
        est.reset()
        assert est.t_s is None
        assert est.update(0.5, g0)  # after reset an earlier time is accepted again


def test_factory_rejects_unknown_kind_and_bad_params() -> None:
    with pytest.raises(ConfigError) as info:
        estimator_factory("ukf")
    assert info.value.field == "estimator.kind" and "'ukf'" in str(info.value)
    with pytest.raises(ConfigError, match="bad parameters for 'fd'"):
        estimator_factory("fd", {"window": 3})
    with pytest.raises(ConfigError, match="lipschitz=-1"):
        estimator_factory("levant", {"lipschitz": -1.0})
    with pytest.raises(ConfigError, match="sigma=0"):
        estimator_factory("kalman", {"sigma": 0.0})
    with pytest.raises(ConfigError, match="max_gap_s"):
        estimator_factory("fd", {"max_gap_s": 0.0})
    est = estimator_factory("kalman", {"q": 0.1, "sigma": 0.001})()
    assert isinstance(est, KalmanRate) and est.q == 0.1


# -- the input-aware filter: a follower that accelerates through a known lag -------------------

TAU_S = 0.2  # the autopilot's lag in these tests
NEIGHBOUR_M = np.array([2.0, 0.5, 0.3])  # a fixed neighbour, ~2.1 m away


def command(t_s: float) -> np.ndarray:
    """The follower's commanded acceleration [m/s²]: smooth parts and steps whose velocity has
    zero mean (the follower stays within a few cm: the prior distance stays right)."""
    return np.array(
        [
            0.3 * math.cos(2.3 * t_s),
            0.3 * math.cos(3.1 * t_s) + 0.2 * (1.0 if math.cos(6.0 * t_s) > 0 else -1.0),
            0.2 * math.cos(4.1 * t_s),
        ]
    )


def fly_follower(
    frame_times: np.ndarray,
    control_dt_s: float = 0.02,
    t_end_s: float = 12.0,
    latency_s: float = 0.0,
    noise_deg: float = 0.0,
    seed: int = 0,
    drag_per_s: float = 0.0,
) -> tuple[list[tuple[float, float, np.ndarray]], list[tuple[float, np.ndarray]], np.ndarray]:
    """Simulate a follower under ``command`` (zero-order hold at ``control_dt_s``, first-order
    lag TAU_S, fine steps) relative to NEIGHBOUR_M. Returns the bearing frames as (delivery
    time, sensor time, g), the commands as (time, u), and the exact rate at each frame."""
    rng = np.random.default_rng(seed)
    h = 0.0005
    p = np.zeros(3)
    v = np.zeros(3)
    a = np.zeros(3)
    frames, cmds, rates = [], [], []
    fi = 0
    n = int(round(t_end_s / h))
    alpha = 1.0 - math.exp(-h / TAU_S)
    u = np.zeros(3)
    next_cmd = 0.0
    for k in range(n + 1):
        t = k * h
        while fi < len(frame_times) and frame_times[fi] <= t + 1e-12:
            d = NEIGHBOUR_M - p
            dist = float(np.linalg.norm(d))
            g = d / dist
            rates.append((-v - g * float(g @ -v)) / dist)
            gm = perturb(g, noise_deg, rng) if noise_deg else g
            frames.append((float(frame_times[fi]) + latency_s, float(frame_times[fi]), gm))
            fi += 1
        if t >= next_cmd - 1e-12:
            u = command(t)
            cmds.append((t, u.copy()))
            next_cmd += control_dt_s
        a = a + alpha * (u - a)
        acc = a - drag_per_s * v
        p = p + v * h + 0.5 * acc * h * h
        v = v + acc * h
    return frames, cmds, np.array(rates)


def feed(
    est: RateEstimator,
    frames: list[tuple[float, float, np.ndarray]],
    cmds: list[tuple[float, np.ndarray]],
) -> list[np.ndarray]:
    """Deliver frames and commands in time order (a frame at its delivery time, its sensor
    time stamped); return the rate estimate after each frame."""
    events = [(t_d, 0, (t_s, g)) for t_d, t_s, g in frames] + [(t, 1, u) for t, u in cmds]
    events.sort(key=lambda e: (e[0], e[1]))
    out = []
    for _, kind, item in events:
        if kind == 0:
            t_s, g = item
            est.update(t_s, g)
            out.append(est.rate.copy())
        else:
            est.known_input(_, item)
    return out


def rate_rms(est: RateEstimator, frames: list, cmds: list, exact: np.ndarray, settle_s=2.0):
    got = np.array(feed(est, frames, cmds))
    keep = np.array([t_s for _, t_s, _ in frames]) > settle_s
    return rms(np.linalg.norm(got[keep] - exact[keep], axis=1))


def _dist0() -> float:
    return float(np.linalg.norm(NEIGHBOUR_M))


def test_input_kalman_uses_the_known_input_exactly() -> None:
    """Noiseless frames at 50 Hz, commands at 50 Hz: with the input through the right lag and
    the prior distance, a filter that trusts its model (tiny q) tracks the rate to a few % of
    its size (what is left is the distance changing by a few cm), which the constant-rate
    filter with the same q cannot (measured 5.5 % vs 120 %)."""
    frames, cmds, exact = fly_follower(np.arange(0.0, 4.0, 0.02), t_end_s=4.0)
    ik = InputKalman(q=1e-6, q_bias=1e-8, tau_s=TAU_S, distance_m=_dist0())
    kal = KalmanRate(q=1e-6)
    size = rms(np.linalg.norm(exact, axis=1))
    e_ik = rate_rms(ik, frames, cmds, exact, settle_s=0.5)
    e_kal = rate_rms(kal, frames, cmds, exact, settle_s=0.5)
    assert e_ik < 0.08 * size, (e_ik, size)
    assert e_kal > 10 * e_ik, (e_kal, e_ik)


def test_input_kalman_beats_the_others_with_noise_at_camera_rate() -> None:
    """0.2° noise at 50 Hz, 12 s, 3 seeds: the input-aware filter's rate error is well below
    the constant-rate filter's at its best q and far below finite differences'."""
    err: dict[str, list[float]] = {"ik": [], "kal": [], "fd": []}
    for seed in range(3):
        frames, cmds, exact = fly_follower(np.arange(0.0, 12.0, 0.02), noise_deg=0.2, seed=seed)
        d = _dist0()
        err["ik"].append(
            rate_rms(InputKalman(q=2e-4, tau_s=TAU_S, distance_m=d), frames, cmds, exact)
        )
        err["kal"].append(min(rate_rms(KalmanRate(q=q), frames, cmds, exact) for q in (0.02, 0.2)))
        err["fd"].append(rate_rms(FiniteDifference(), frames, cmds, exact))
    ik, kal, fd = (float(np.mean(v)) for v in err.values())
    assert ik < 0.7 * kal, (ik, kal)  # measured 0.012 vs 0.022
    assert ik < fd / 10, (ik, fd)


def test_input_kalman_dropouts_irregular_frames_and_latency() -> None:
    """Irregular frames with 20 % lost, delivered 40 ms late (after the commands of that
    time): the filter integrates the commands over the real intervals, so the error stays
    near its noiseless level (measured 9 % of the rate; input_delay_s is 0: commands take
    effect when given)."""
    times = irregular_times(5, t_end_s=8.0, drop=0.2)
    frames, cmds, exact = fly_follower(times, t_end_s=8.0, latency_s=0.04)
    ik = InputKalman(q=1e-6, q_bias=1e-8, tau_s=TAU_S, distance_m=_dist0())
    size = rms(np.linalg.norm(exact, axis=1))
    assert rate_rms(ik, frames, cmds, exact, settle_s=1.0) < 0.15 * size


def test_input_kalman_refuses_out_of_order_frames_and_commands() -> None:
    ik = InputKalman(tau_s=TAU_S, distance_m=2.0)
    g = signal(0.0)[0]
    assert ik.known_input(0.0, np.array([0.1, 0.0, 0.0]))
    assert ik.update(0.0, g) and ik.update(0.02, signal(0.02)[0])
    before = (ik.bearing.copy(), ik.rate.copy(), ik.t_s)
    assert not ik.update(0.01, g)  # a late frame older than the last one: refused
    assert ik.known_input(0.02, np.array([0.2, 0.0, 0.0]))  # same time: replaces
    assert not ik.known_input(0.01, np.array([0.3, 0.0, 0.0]))  # earlier: refused
    assert not ik.known_input(0.03, np.array([np.nan, 0.0, 0.0]))
    assert not ik.known_input(0.03, np.array([1.0, 0.0]))
    np.testing.assert_array_equal(ik.bearing, before[0])
    np.testing.assert_array_equal(ik.rate, before[1])
    assert ik.t_s == before[2]


def test_input_kalman_input_delay_models_a_late_setpoint() -> None:
    """Setpoints that take effect 60 ms after the frame they answer: with input_delay_s the
    filter stays on the noiseless level; without it the error is larger (measured 0.0037 vs
    0.0092)."""
    frames, cmds, exact = fly_follower(np.arange(0.0, 6.0, 0.02), t_end_s=6.0)
    early = [(t - 0.06, u) for t, u in cmds]  # the follower "gave" them 60 ms before
    d = _dist0()
    right = rate_rms(
        InputKalman(q=1e-6, q_bias=1e-8, tau_s=TAU_S, distance_m=d, input_delay_s=0.06),
        frames,
        early,
        exact,
        settle_s=1.0,
    )
    wrong = rate_rms(
        InputKalman(q=1e-6, q_bias=1e-8, tau_s=TAU_S, distance_m=d),
        frames,
        early,
        exact,
        settle_s=1.0,
    )
    assert right < wrong / 2, (right, wrong)


def test_input_kalman_lead_predicts_through_the_lag() -> None:
    """lead_s: the reported rate is the rate lead_s after the frame, including what the lag
    has not yet delivered of the commands given."""
    frames, cmds, exact = fly_follower(np.arange(0.0, 6.0, 0.02), t_end_s=6.2)
    lead = 0.1
    ik = InputKalman(q=1e-6, q_bias=1e-8, tau_s=TAU_S, distance_m=_dist0(), lead_s=lead)
    got = np.array(feed(ik, frames, cmds))
    t = np.array([t_s for _, t_s, _ in frames])
    k = int(round(lead / 0.02))  # the exact rate 5 frames later
    keep = t[:-k] > 1.0
    err_ahead = rms(np.linalg.norm(got[:-k][keep] - exact[k:][keep], axis=1))
    err_now = rms(np.linalg.norm(got[:-k][keep] - exact[:-k][keep], axis=1))
    assert err_ahead < err_now / 5, (err_ahead, err_now)


def test_input_kalman_without_distance_ignores_the_input() -> None:
    ik = InputKalman(tau_s=TAU_S)  # no prior distance: a constant-acceleration filter
    ref = InputKalman(tau_s=TAU_S)
    for k, t in enumerate(np.arange(0.0, 2.0, 0.02)):
        ik.known_input(float(t), np.array([1.0, -2.0, 0.5]) * (k % 3))
        g = signal(float(t))[0]
        ik.update(float(t), g)
        ref.update(float(t), g)
    np.testing.assert_allclose(ik.rate, ref.rate, atol=1e-12)


def test_every_estimator_accepts_the_known_input_and_is_seeded_pure() -> None:
    """The contract's known_input: every kind takes it; the same inputs give the same
    outputs (no hidden randomness or clock)."""
    for kind in IMPLEMENTATIONS:
        outs = []
        for _ in range(2):
            est = estimator_factory(kind, {"tau_s": 0.1} if kind == "input_kalman" else {})(
                distance_m=2.0
            )
            for t in np.arange(0.0, 1.0, 0.02):
                assert est.known_input(float(t), np.array([0.1, 0.0, -0.1])) is True
                est.update(float(t), signal(float(t))[0])
            outs.append(np.concatenate([est.bearing, est.rate]))
        np.testing.assert_array_equal(outs[0], outs[1])


def test_input_kalman_factory_takes_the_distance_and_its_parameters() -> None:
    make = estimator_factory("input_kalman", {"q": 0.001, "tau_s": 0.3})
    est = make(distance_m=4.0)
    assert isinstance(est, InputKalman) and est.rho == 0.25 and est.tau_s == 0.3
    fixed = estimator_factory("input_kalman", {"distance_m": 2.0})(distance_m=4.0)
    assert isinstance(fixed, InputKalman) and fixed.rho == 0.5  # its own distance wins
    with pytest.raises(ConfigError, match="q=-1"):
        estimator_factory("input_kalman", {"q": -1.0})
    with pytest.raises(ConfigError, match=r"lead_s=-0\.1"):
        estimator_factory("input_kalman", {"lead_s": -0.1})


def test_input_kalman_models_the_drag_of_the_velocity_it_commands() -> None:
    """A plant with 0.75/s linear drag (the PX4 fit): the velocity a command gives decays.
    With the drag in the model the filter that trusts it tracks the rate to a few %; without
    it the error is several times larger (measured 2.6 % vs 35 % of the rate)."""
    frames, cmds, exact = fly_follower(np.arange(0.0, 6.0, 0.02), t_end_s=6.0, drag_per_s=0.75)
    size = rms(np.linalg.norm(exact, axis=1))
    d = _dist0()
    kw = {"q": 1e-6, "q_bias": 1e-8, "tau_s": TAU_S, "distance_m": d}
    with_drag = rate_rms(InputKalman(**kw, drag_per_s=0.75), frames, cmds, exact, settle_s=1.0)
    without = rate_rms(InputKalman(**kw), frames, cmds, exact, settle_s=1.0)
    assert with_drag < 0.1 * size, (with_drag, size)
    assert without > 3 * with_drag, (without, with_drag)


def _wobble(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A neighbour 2.1 m away wobbling by 0.042 m per axis at 2 rad/s (a leader's wobble in
    paper10's flights) seen by a follower at rest: its bearing and exact rate."""
    a, w = 0.042, 2.0
    ph = (0.0, 0.3, 1.0)
    p = np.array([2.0, 0.5, 0.3]) + a * np.array([math.sin(w * t_s + f) for f in ph])
    v = a * w * np.array([math.cos(w * t_s + f) for f in ph])
    d = float(np.linalg.norm(p))
    g = p / d
    return g, (v - g * float(g @ v)) / d


def _wobble_error(est: InputKalman, noise_deg: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    errs = []
    for t in np.arange(0.0, 20.0, 0.02):
        g, rate = _wobble(float(t))
        assert est.update(float(t), perturb(g, noise_deg, rng) if noise_deg else g)
        if t > 5.0:
            errs.append(float(np.linalg.norm(est.rate - rate)))
    return rms(np.array(errs))


def test_input_kalman_jerk_state_follows_a_wobbling_neighbour_with_less_noise() -> None:
    """A neighbour whose acceleration keeps turning (a 2 rad/s wobble), 0.2° at 50 Hz: the
    four-state filter (q_jerk) follows it with less lag than the three-state one at a q_bias
    of the same bandwidth and with less noise (measured rms rate error noiseless 0.0013 vs
    0.0015, noisy 0.031 vs 0.036 1/s); q_jerk = 0 is the three-state filter exactly."""
    d = float(np.linalg.norm([2.0, 0.5, 0.3]))

    def three() -> InputKalman:
        return InputKalman(q=0.001, q_bias=1.0, distance_m=d)

    def four() -> InputKalman:
        return InputKalman(q=0.001, q_bias=0.03, q_jerk=4.0, distance_m=d)

    lag3, lag4 = _wobble_error(three(), 0.0, 0), _wobble_error(four(), 0.0, 0)
    noisy3 = float(np.mean([_wobble_error(three(), 0.2, s) for s in range(3)]))
    noisy4 = float(np.mean([_wobble_error(four(), 0.2, s) for s in range(3)]))
    assert lag4 < lag3, (lag4, lag3)
    assert noisy4 < 0.88 * noisy3, (noisy4, noisy3)
    zero = InputKalman(q=0.001, q_bias=1.0, q_jerk=0.0, distance_m=d)
    assert _wobble_error(zero, 0.2, 1) == _wobble_error(three(), 0.2, 1)


def test_input_kalman_jerk_state_matches_a_matrix_kalman_filter() -> None:
    """The four-state filter's scalar update against the textbook matrix form (F P Fᵀ + Q with
    Q from the continuous white-noise densities, the tangent projections as the filter does
    them), with a known input through a lag and irregular frames: the same estimates to 1e-9."""
    q, qb, qj, r, tau, d = 0.002, 0.1, 5.0, 0.0035**2, 0.2, 2.0
    ik = InputKalman(q=q, q_bias=qb, q_jerk=qj, tau_s=tau, distance_m=d)
    # the reference: the same input model, borrowed from a three-state twin fed the same
    twin = InputKalman(q=q, q_bias=qb, tau_s=tau, distance_m=d)
    rng = np.random.default_rng(4)
    times = np.cumsum(rng.uniform(0.01, 0.04, 120))
    x = np.zeros((3, 4))
    p = np.zeros((4, 4))
    t_prev = None
    for k, t in enumerate(times):
        u = np.array([0.5 * math.sin(0.7 * t), 0.2, -0.1 * k % 3])
        for est in (ik, twin):
            assert est.known_input(float(t) - 0.005, u)
        g = perturb(signal(float(t))[0], 0.2, rng)
        if t_prev is None:
            x[:, 0] = g / np.linalg.norm(g)
            p = np.diag([r, 0.25, 0.01, 0.01])
            ik.update(float(t), g)
            twin.update(float(t), g)
            t_prev = t
            continue
        h = float(t - t_prev)
        dp, dv = twin._input_effect(twin._t, float(t))  # the own motion over the interval
        twin._t = float(t)
        g0 = x[:, 0]
        dp, dv = np.array(dp), np.array(dv)
        f = np.array(
            [[1, h, h * h / 2, h**3 / 6], [0, 1, h, h * h / 2], [0, 0, 1, h], [0, 0, 0, 1]]
        )
        qm = np.zeros((4, 4))
        for m_, dens in ((1, q), (2, qb), (3, qj)):
            for i in range(m_ + 1):
                for j in range(m_ + 1):
                    e = 2 * m_ - i - j + 1
                    qm[i, j] += dens * h**e / (math.factorial(m_ - i) * math.factorial(m_ - j) * e)
        xp = x @ f.T
        xp[:, 0] -= (dp - g0 * (g0 @ dp)) / d
        xp[:, 1] -= (dv - g0 * (g0 @ dv)) / d
        pp = f @ p @ f.T + qm
        gain = pp[:, 0] / (pp[0, 0] + r)
        p = pp - np.outer(gain, pp[0, :])
        x = xp + np.outer(g - xp[:, 0], gain)
        x[:, 0] /= np.linalg.norm(x[:, 0])
        for c in (1, 2, 3):
            x[:, c] -= x[:, 0] * (x[:, 0] @ x[:, c])
        assert ik.update(float(t), g)
        t_prev = t
        np.testing.assert_allclose(ik.bearing, x[:, 0], atol=1e-9)
        np.testing.assert_allclose(ik.rate, x[:, 1], atol=1e-9)
        np.testing.assert_allclose(ik.accel, x[:, 2], atol=1e-9)


@pytest.mark.parametrize("q_jerk", [0.0, 5.9])
def test_input_kalman_memo_gives_the_bits_computed_afresh(
    q_jerk: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The covariance and own-motion memos (shared by every InputKalman, keyed by bit
    patterns) return exactly what the arithmetic gives: two followers with different noises,
    lags and distances updated in turn, against the same run with the memos emptied before
    every lookup. Irregular frames, a gap that restarts, missing samples, ±0 commands."""
    import companion.estimators as est

    def run() -> list[bytes]:
        kw = [
            dict(q=0.002, q_bias=0.01, tau_s=0.1, drag_per_s=0.3, lead_s=0.05, q_jerk=q_jerk),
            dict(q=0.0013, q_bias=0.4, sigma=0.002, tau_s=0.25, input_delay_s=0.02, q_jerk=q_jerk),
        ]
        groups = [
            EstimatorList(
                [lambda k=k, d=d: InputKalman(**k, distance_m=d) for d in (1.5, 3.0, None)]
            )
            for k in kw
        ]
        rng = np.random.default_rng(3)
        out: list[bytes] = []
        t = 1.0
        for step in range(300):
            t += (0.02, 0.02, 0.013, 0.041, 1.5 if step == 150 else 0.02)[step % 5]
            for gi, grp in enumerate(groups):
                g = rng.normal(size=(3, 3))
                g /= np.linalg.norm(g, axis=1)[:, None]
                idx = None if step % 7 else np.array([0, 2], dtype=np.intp)
                grp.update_many(t, g if idx is None else g[idx], idx)
                out += [grp.bearings.tobytes(), grp.rates.tobytes()]
                u = rng.normal(size=3) if step % 4 else (-1.0) ** gi * np.zeros(3)
                grp.known_input_many(t, np.tile(u, (3, 1)))
                out += [grp.rates.tobytes()]
        return out

    class Forgetful(dict[bytes, object]):
        def get(self, key: object, default: object = None) -> object:
            return None

    memoised = run()
    assert est._COV4 if q_jerk else est._COV3  # the memo was used
    for name in ("_MOTION", "_COV3", "_COV4"):  # every lookup misses: computed afresh
        monkeypatch.setattr(est, name, Forgetful())
    assert run() == memoised
