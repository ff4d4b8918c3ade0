"""Controllers: the STA and PD laws per axis, ν integration with irregular dt, clamps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.controllers import (
    GRAVITY_M_S2,
    AxisGains,
    Gains,
    Limits,
    PDController,
    STAController,
    clamp_accel,
    make_controller,
)

GAINS = Gains(xy=AxisGains(k0=0.5, k1=2.0, k2=0.3), z=AxisGains(k0=1.5, k1=4.0, k2=0.7))
WIDE = Limits(accel_max_m_s2=1e6, tilt_max_deg=89.9)
K0 = np.array([0.5, 0.5, 1.5])
K1 = np.array([2.0, 2.0, 4.0])
K2 = np.array([0.3, 0.3, 0.7])


def test_sta_first_step_formula_per_axis() -> None:
    c = STAController(GAINS, WIDE)
    e = np.array([0.2, -0.1, 0.05])
    eps = np.array([0.1, 0.3, -0.2])
    out = c.update(0.0, e, eps)
    s = eps + K0 * e  # [0.2, 0.25, -0.125]
    assert out.s is not None
    np.testing.assert_allclose(out.s, s)
    expected = -K1 * np.sqrt(np.abs(s)) * np.sign(s)  # ν = 0 on the first step
    np.testing.assert_allclose(out.accel_m_s2, expected, rtol=1e-12)
    np.testing.assert_allclose(
        out.accel_m_s2, [-2 * math.sqrt(0.2), -2 * 0.5, 4 * math.sqrt(0.125)]
    )
    assert not out.saturated


def test_sta_sign_opposes_sliding_variable() -> None:
    c = STAController(GAINS, WIDE)
    out = c.update(0.0, np.array([1.0, -1.0, 0.0]), np.zeros(3))
    assert out.accel_m_s2[0] < 0 < out.accel_m_s2[1]
    assert out.accel_m_s2[2] == 0.0


def test_sta_nu_integrates_with_irregular_dt() -> None:
    c = STAController(GAINS, WIDE)
    e = np.array([0.1, -0.2, 0.3])  # sign(s) = (+, −, +) with eps = 0
    times = [0.0, 0.013, 0.04, 0.041, 0.1, 0.35]
    for t in times:
        out = c.update(t, e, np.zeros(3))
    total = times[-1] - times[0]
    nu = -K2 * np.sign(K0 * e) * total
    assert out.nu is not None
    np.testing.assert_allclose(out.nu, nu, rtol=1e-12)
    s = K0 * e
    np.testing.assert_allclose(
        out.accel_m_s2, nu - K1 * np.sqrt(np.abs(s)) * np.sign(s), rtol=1e-12
    )


def test_sta_nu_uses_current_sign_and_holds_across_sign_change() -> None:
    c = STAController(GAINS, WIDE)
    c.update(0.0, np.array([1.0, 1.0, 1.0]), np.zeros(3))
    c.update(0.5, np.array([1.0, 1.0, 1.0]), np.zeros(3))  # ν = −k2·0.5
    out = c.update(0.7, np.array([-1.0, 1.0, -1.0]), np.zeros(3))  # ν += +k2·0.2 on x, z
    assert out.nu is not None
    np.testing.assert_allclose(out.nu, K2 * np.array([-0.5 + 0.2, -0.7, -0.5 + 0.2]), rtol=1e-12)


def test_sta_out_of_order_or_repeated_time_does_not_integrate() -> None:
    c = STAController(GAINS, WIDE)
    e = np.ones(3)
    c.update(1.0, e, np.zeros(3))
    c.update(2.0, e, np.zeros(3))
    nu = c.nu.copy()
    c.update(2.0, e, np.zeros(3))  # duplicate
    c.update(1.5, e, np.zeros(3))  # out of order
    np.testing.assert_allclose(c.nu, nu)
    c.update(2.5, e, np.zeros(3))
    np.testing.assert_allclose(c.nu, nu - K2 * 0.5)


def test_sta_reset_clears_integral() -> None:
    c = STAController(GAINS, WIDE)
    c.update(0.0, np.ones(3), np.zeros(3))
    c.update(1.0, np.ones(3), np.zeros(3))
    c.reset()
    np.testing.assert_array_equal(c.nu, np.zeros(3))
    out = c.update(5.0, np.ones(3), np.zeros(3))
    assert out.nu is not None
    np.testing.assert_allclose(out.nu, 0.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_sta_nonfinite_input_gives_zero_and_keeps_state(bad: float) -> None:
    c = STAController(GAINS, WIDE)
    c.update(0.0, np.ones(3), np.zeros(3))
    c.update(1.0, np.ones(3), np.zeros(3))
    nu = c.nu.copy()
    out = c.update(1.02, np.array([bad, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_array_equal(out.accel_m_s2, np.zeros(3))
    assert out.saturated
    np.testing.assert_array_equal(c.nu, nu)
    # the controller recovers on the next finite sample (regression: ν was poisoned by NaN)
    out = c.update(1.04, np.ones(3), np.zeros(3))
    assert np.all(np.isfinite(out.accel_m_s2)) and np.any(out.accel_m_s2 != 0)


def test_pd_corrected_sign_formula() -> None:
    c = PDController(GAINS, WIDE)
    e = np.array([0.2, -0.1, 0.05])
    eps = np.array([0.1, 0.3, -0.2])
    out = c.update(0.0, e, eps)
    np.testing.assert_allclose(out.accel_m_s2, -(K0 * e + K1 * eps), rtol=1e-12)
    np.testing.assert_allclose(out.accel_m_s2, [-0.3, -0.55, 0.725], rtol=1e-12)


def test_pd_paper_sign_is_the_opposite() -> None:
    e = np.array([0.2, -0.1, 0.05])
    eps = np.array([0.1, 0.3, -0.2])
    a = PDController(GAINS, WIDE).update(0.0, e, eps).accel_m_s2
    b = PDController(GAINS, WIDE, paper_sign=True).update(0.0, e, eps).accel_m_s2
    np.testing.assert_allclose(b, -a)


def test_pd_nonfinite_input_gives_zero() -> None:
    out = PDController(GAINS, WIDE).update(0.0, np.array([0.0, np.nan, 0.0]), np.zeros(3))
    np.testing.assert_array_equal(out.accel_m_s2, np.zeros(3))
    assert out.saturated


def test_clamp_tilt_only() -> None:
    lim = Limits(accel_max_m_s2=100.0, tilt_max_deg=35.0)
    h_max = GRAVITY_M_S2 * math.tan(math.radians(35.0))  # 6.8666 m/s²
    u, active = clamp_accel(np.array([6.0, 8.0, 1.0]), lim)
    assert active
    assert math.hypot(u[0], u[1]) == pytest.approx(h_max, rel=1e-12)
    np.testing.assert_allclose(u[:2] / np.linalg.norm(u[:2]), [0.6, 0.8])  # direction kept
    assert u[2] == 1.0


def test_clamp_norm_only() -> None:
    lim = Limits(accel_max_m_s2=6.0, tilt_max_deg=35.0)
    u, active = clamp_accel(np.array([0.0, 3.0, -8.0]), lim)
    assert active
    assert np.linalg.norm(u) == pytest.approx(6.0, rel=1e-12)
    np.testing.assert_allclose(u / 6.0, np.array([0.0, 3.0, -8.0]) / math.sqrt(73.0))


def test_clamp_both_and_inactive() -> None:
    lim = Limits(accel_max_m_s2=6.0, tilt_max_deg=35.0)
    u, active = clamp_accel(np.array([20.0, 0.0, 0.0]), lim)
    assert active
    np.testing.assert_allclose(u, [6.0, 0.0, 0.0], rtol=1e-12)
    u, active = clamp_accel(np.array([1.0, -2.0, 0.5]), lim)
    assert not active
    np.testing.assert_array_equal(u, [1.0, -2.0, 0.5])


def test_clamp_nonfinite_or_bad_shape_is_zero() -> None:
    for bad in (np.array([np.inf, 0, 0]), np.array([0, 0, np.nan]), np.zeros(2)):
        u, active = clamp_accel(bad, Limits())
        np.testing.assert_array_equal(u, np.zeros(3))
        assert active


def test_controller_reports_saturation() -> None:
    c = PDController(GAINS, Limits(accel_max_m_s2=1.0, tilt_max_deg=35.0))
    out = c.update(0.0, np.array([10.0, 0.0, 0.0]), np.zeros(3))
    assert out.saturated
    np.testing.assert_allclose(out.raw_m_s2, [-5.0, 0.0, 0.0])
    np.testing.assert_allclose(out.accel_m_s2, [-1.0, 0.0, 0.0])


def test_make_controller_kinds() -> None:
    assert isinstance(make_controller("sta", GAINS, Limits()), STAController)
    assert isinstance(make_controller("pd", GAINS, Limits()), PDController)
    with pytest.raises(ValueError, match="'lqr'"):
        make_controller("lqr", GAINS, Limits())


def test_the_control_core_does_not_depend_on_the_config_parser() -> None:
    """Gains and Limits live with the controllers; the pure core imports no scenario code."""
    import ast
    import inspect

    import companion.controllers as mod

    tree = ast.parse(inspect.getsource(mod))
    imported = {(n.module or "") for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    assert not {m for m in imported if m.startswith(("formation", "yaml", "pydantic"))}


def test_leader_velocity_setpoints_are_clamped_in_norm() -> None:
    from companion.controllers import clamp_velocity

    lim = Limits(vel_max_m_s=2.0)
    v, clamped = clamp_velocity(np.array([3.0, 4.0, 0.0]), lim)
    assert clamped
    np.testing.assert_allclose(v, [1.2, 1.6, 0.0])
    v, clamped = clamp_velocity(np.array([0.1, 0.0, 0.048]), lim)
    assert not clamped
    np.testing.assert_allclose(v, [0.1, 0.0, 0.048])
    v, clamped = clamp_velocity(np.array([np.nan, 0.0, 0.0]), lim)
    assert clamped
    np.testing.assert_array_equal(v, np.zeros(3))


def test_sta_one_agent_scalar_path_gives_the_array_paths_bits() -> None:
    """A companion's STA (one agent) runs in scalar arithmetic; it must give exactly the bits
    of the array law: random gains, limits (tilt and norm clamps active), irregular, repeated
    and backwards times, ±0, and non-finite inputs (which the array path takes)."""

    class ArrayPath(STAController):
        def _update_one(self, *args: object) -> None:  # type: ignore[override]
            return None

    rng = np.random.default_rng(7)

    def bits(x: object) -> bytes | None:
        return None if x is None else np.asarray(x).tobytes()

    for _ in range(300):
        gains = Gains(AxisGains(*rng.uniform(0.01, 3, 3)), AxisGains(*rng.uniform(0.01, 3, 3)))
        limits = Limits(
            accel_max_m_s2=float(rng.choice([6.0, 0.5, 100.0])),
            tilt_max_deg=float(rng.choice([35.0, 5.0, 80.0])),
        )
        fast, ref = STAController(gains, limits), ArrayPath(gains, limits)
        t = float(rng.uniform(0, 5))
        for _ in range(30):
            t += float(rng.choice([0.02, 0.02, 0.013, 0.0, -0.01, 0.5]))
            scale = 10.0 ** rng.integers(-6, 3)
            e, eps = rng.normal(size=(1, 3)) * scale, rng.normal(size=(1, 3)) * scale
            r = rng.random()
            if r < 0.1:
                e[0, rng.integers(3)], eps[0, rng.integers(3)] = 0.0, -0.0
            elif r < 0.12:
                e[0, 0] = np.inf
            elif r < 0.14:
                e[0, 2] = eps[0, 2] = 1e308  # finite, but s overflows
            with np.errstate(all="ignore"):
                a, b = fast.update_batch(t, e, eps), ref.update_batch(t, e, eps)
            for f in ("accel_m_s2", "raw_m_s2", "saturated", "ok", "s", "nu"):
                assert bits(getattr(a, f)) == bits(getattr(b, f)), f
            assert bits(fast._nu) == bits(ref._nu) and bits(fast._t_prev) == bits(ref._t_prev)
