"""The quadrotor model against analytic expectations (pure, no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim import px4_modes
from sitl_shim.quadrotor import (
    G_M_S2,
    Limits,
    QuadrotorModel,
    QuadrotorParams,
    Reference,
    attitude_from_thrust,
    limit_accel,
)
from sitl_shim.vehicle import Vehicle
from tests.helpers_mavlink import Driver, setpoint

NAN3 = np.full(3, math.nan)


def acc_ref(a: list[float]) -> Reference:
    return Reference(NAN3, NAN3, np.array(a, dtype=float))


def run(
    m: QuadrotorModel,
    ref: Reference,
    t_s: float,
    dt_s: float = 0.001,
    dist: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> None:
    for _ in range(round(t_s / dt_s)):
        m.step(ref, np.array(dist), dt_s, Limits())


def test_first_order_lag_matches_closed_form() -> None:
    tau = 0.2
    m = QuadrotorModel(np.zeros(3), QuadrotorParams(tau_s=tau, drag_per_s=0.0))
    a = 1.5
    t = 0.5
    run(m, acc_ref([a, 0.0, 0.0]), t)
    assert m.acc_enu_m_s2[0] == pytest.approx(a * (1 - math.exp(-t / tau)), rel=1e-2)
    assert m.vel_enu_m_s[0] == pytest.approx(a * (t - tau * (1 - math.exp(-t / tau))), rel=1e-2)


def test_linear_drag_terminal_velocity() -> None:
    k = 0.5
    m = QuadrotorModel(np.zeros(3), QuadrotorParams(tau_s=0.05, drag_per_s=k))
    run(m, acc_ref([0.0, 1.0, 0.0]), 12.0, dt_s=0.002)
    assert m.vel_enu_m_s[1] == pytest.approx(1.0 / k, rel=5e-3)


def test_tilt_limit_keeps_vertical_priority() -> None:
    lim = Limits(tilt_max_rad=math.radians(30.0))
    a = limit_accel(np.array([20.0, 0.0, 1.0]), lim)
    assert a[2] == pytest.approx(1.0)
    assert a[0] == pytest.approx((G_M_S2 + 1.0) * math.tan(math.radians(30.0)))
    assert math.degrees(math.atan2(a[0], G_M_S2 + a[2])) == pytest.approx(30.0)


def test_vertical_acceleration_limits() -> None:
    lim = Limits(acc_up_max_m_s2=4.0, acc_down_max_m_s2=3.0)
    assert limit_accel(np.array([0.0, 0.0, 9.0]), lim)[2] == pytest.approx(4.0)
    assert limit_accel(np.array([0.0, 0.0, -9.0]), lim)[2] == pytest.approx(-3.0)
    m = QuadrotorModel(np.zeros(3), QuadrotorParams(drag_per_s=0.0))
    run(m, acc_ref([0.0, 0.0, 50.0]), 2.0)
    assert m.acc_enu_m_s2[2] == pytest.approx(4.0, abs=1e-3)


def test_attitude_from_thrust_direction() -> None:
    roll, pitch = attitude_from_thrust(np.array([0.0, 1.0, 0.0]), 0.0)  # 1 m/s² north
    assert math.degrees(pitch) == pytest.approx(-5.82, abs=0.01) and roll == pytest.approx(0.0)
    roll, pitch = attitude_from_thrust(np.array([1.0, 0.0, 0.0]), 0.0)  # east = right
    assert math.degrees(roll) == pytest.approx(5.82, abs=0.01) and pitch == pytest.approx(0.0)
    roll, pitch = attitude_from_thrust(np.array([1.0, 0.0, 0.0]), math.pi / 2)  # facing east
    assert math.degrees(pitch) == pytest.approx(-5.82, abs=0.01)
    assert roll == pytest.approx(0.0, abs=1e-12)


def test_hover_bias_drifts_under_accel_control_and_is_trimmed_by_velocity_loop() -> None:
    bias = -0.3
    qp = QuadrotorParams(hover_bias_m_s2=bias, drag_per_s=0.0)
    m = QuadrotorModel(np.array([0.0, 0.0, 10.0]), qp)
    run(m, acc_ref([0.0, 0.0, 0.0]), 2.0)
    assert m.pos_enu_m[2] == pytest.approx(10.0 + 0.5 * bias * 4.0, abs=0.05)
    m = QuadrotorModel(np.array([0.0, 0.0, 10.0]), qp)
    run(m, Reference(NAN3, np.zeros(3), NAN3), 15.0, dt_s=0.002)
    assert abs(m.vel_enu_m_s[2]) < 1e-3
    assert m.vel_int_m_s2[2] == pytest.approx(-bias, abs=1e-2)


def test_position_loop_converges_with_constant_disturbance() -> None:
    m = QuadrotorModel(np.array([0.0, 0.0, 5.0]), QuadrotorParams())
    run(
        m,
        Reference(np.array([2.0, -1.0, 6.0]), NAN3, NAN3),
        25.0,
        dt_s=0.002,
        dist=(0.3, -0.2, 0.1),
    )
    assert m.pos_enu_m == pytest.approx([2.0, -1.0, 6.0], abs=0.02)


def test_velocity_limit_in_position_mode() -> None:
    m = QuadrotorModel(np.array([0.0, 0.0, 5.0]), QuadrotorParams())
    run(m, Reference(np.array([500.0, 0.0, 5.0]), NAN3, NAN3), 20.0, dt_s=0.002)
    assert m.vel_enu_m_s[0] == pytest.approx(12.0, abs=0.2)  # MPC_XY_VEL_MAX


def test_params_validated() -> None:
    with pytest.raises(ValueError, match="tau_s"):
        QuadrotorParams(tau_s=0.0)
    with pytest.raises(ValueError, match="drag_per_s"):
        QuadrotorParams(drag_per_s=float("nan"))


def test_quadrotor_vehicle_takeoff_hold_and_offboard_accel() -> None:
    v = Vehicle(
        0,
        [0.0, 0.0, 5.0],
        airborne=False,
        dynamics="quadrotor",
        quad_params=QuadrotorParams(hover_bias_m_s2=-0.2),
    )
    d = Driver(v, dt_s=0.004)
    nan = float("nan")  # param7 NaN: MIS_TAKEOFF_ALT
    assert d.cmd(400, 1) == 0 and d.cmd(22, 0, 0, 0, nan, nan, nan, nan) == 0
    d.run_until(lambda: v.snapshot().custom_mode == px4_modes.HOLD, 15.0)
    d.run(8.0)
    assert v.snapshot().pos_enu_m == pytest.approx([0.0, 0.0, 2.5], abs=0.2)
    d.start_stream(setpoint(d.link, 3135, acc_ned=(1.0, 0.0, 0.0)), hz=50.0)
    d.run(0.3)
    assert d.cmd(176, 1, 6, 0) == 0
    y0 = v.snapshot().pos_enu_m[1]
    d.run(2.0)
    s = v.snapshot()
    assert s.pos_enu_m[1] - y0 > 1.0  # moved north
    assert math.degrees(s.pitch_rad) == pytest.approx(-5.8, abs=0.3)


def test_stack_equals_the_models_one_by_one() -> None:
    """QuadrotorStack (the lab's followers, stepped together) is QuadrotorModel under
    acceleration-only references, to rounding: random setpoints (some beyond the vertical and
    tilt limits), disturbances, a hover bias, 2 s at 250 Hz."""
    from sitl_shim.quadrotor import QuadrotorStack

    rng = np.random.default_rng(7)
    qp = QuadrotorParams(tau_s=0.3, drag_per_s=0.7, hover_bias_m_s2=-0.2)
    p0 = rng.uniform(-3, 3, size=(5, 3)) + np.array([0, 0, 10])
    models = [QuadrotorModel(p, qp) for p in p0]
    stack = QuadrotorStack(p0, qp)
    lim = Limits()
    for k in range(500):
        u = rng.normal(0, 3.0, size=(5, 3))
        u[0] = (0.0, 0.0, 0.0)
        u[1] = (12.0, 0.0, 1.0)  # beyond the tilt limit
        u[2, 2] = -9.0  # beyond MPC_ACC_DOWN_MAX
        d = rng.normal(0, 0.2, size=(5, 3))
        for i, m in enumerate(models):
            m.step(acc_ref(list(u[i])), d[i], 0.004, lim)
        stack.step(u, d, 0.004, lim)
        if k % 50 == 0:
            np.testing.assert_allclose(stack.pos_enu_m, [m.pos_enu_m for m in models], atol=1e-9)
    np.testing.assert_allclose(stack.vel_enu_m_s, [m.vel_enu_m_s for m in models], atol=1e-9)
    np.testing.assert_allclose(
        stack.thrust_acc_enu_m_s2, [m.thrust_acc_enu_m_s2 for m in models], atol=1e-9
    )


def ideal_step_reference(
    p0: np.ndarray, v0: np.ndarray, ref: Reference, dist: np.ndarray, dt_s: float, lim: Limits
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``IdealModel.step`` for a reference with position axes, in the array form it had before
    it moved to scalar arithmetic: (p, v, a, thrust) after one step."""
    from sitl_shim.dynamics import double_integrator_step
    from sitl_shim.quadrotor import _clamp_vel, _vel_limits

    p1, v1, a1 = p0.copy(), v0.copy(), np.zeros(3)
    xy_max, up_max, dn_max = _vel_limits(ref, lim)
    pos_ax = np.isfinite(ref.pos_m)
    vel_ax = ~pos_ax & np.isfinite(ref.vel_m_s)
    acc_ax = ~pos_ax & ~vel_ax & np.isfinite(ref.acc_m_s2)
    none_ax = ~(pos_ax | vel_ax | acc_ax)
    if acc_ax.any():
        a = ref.acc_m_s2 + dist
        pa, va = double_integrator_step(p0, v0, a, dt_s)
        p1[acc_ax], v1[acc_ax], a1[acc_ax] = pa[acc_ax], va[acc_ax], a[acc_ax]
    v_cmd = np.where(vel_ax, ref.vel_m_s, 0.0)
    kin = vel_ax | none_ax
    p1[kin] = p0[kin] + v_cmd[kin] * dt_s
    v1[kin] = v_cmd[kin]
    k = np.array([lim.xy_p_per_s, lim.xy_p_per_s, lim.z_p_per_s])
    v_ff = np.where(np.isfinite(ref.vel_m_s), ref.vel_m_s, 0.0)
    p_sp = np.where(pos_ax, ref.pos_m, p0)
    v_des = np.where(pos_ax, v_ff + k * (p_sp - p0), 0.0)
    v_lim = _clamp_vel(v_des, xy_max, up_max, dn_max)
    if float(np.max(np.abs(v_lim - v_des))) <= 1e-9:
        pstar = p_sp + np.divide(v_ff, k, out=np.zeros(3), where=k > 0)
        decay = np.exp(-k * dt_s)
        pp = np.where(k > 0, pstar + (p0 - pstar) * decay, p0 + v_ff * dt_s)
        vp = v_ff + k * (p_sp - pp)
    else:
        pp = p0 + v_lim * dt_s
        vp = v_lim
    p1[pos_ax], v1[pos_ax] = pp[pos_ax], vp[pos_ax]
    a1[~acc_ax] = (v1[~acc_ax] - v0[~acc_ax]) / dt_s if dt_s > 0 else 0.0
    return p1, v1, a1, a1 - dist


def test_ideal_position_step_is_bit_identical_to_the_array_form() -> None:
    """The scalar form of the ideal model's position path (Hold, takeoff, landing, position
    setpoints) gives the array form's numbers bit for bit: mixed axes, speed limits active or
    not, vertical speed bounds, several gains and steps."""
    from sitl_shim.quadrotor import IdealModel

    rng = np.random.default_rng(5)
    for k in range(3000):
        pos = rng.uniform(-30, 30, 3)
        pos[rng.random(3) < 0.3] = math.nan
        if not np.isfinite(pos).any():
            pos[k % 3] = rng.uniform(-30, 30)
        vel = rng.uniform(-3, 3, 3)
        vel[rng.random(3) < 0.5] = math.nan
        acc = rng.uniform(-2, 2, 3)
        acc[rng.random(3) < 0.5] = math.nan
        up = math.inf if k % 3 else float(rng.uniform(0, 1.5))
        ref = Reference(pos, vel, acc, vel_up_max_m_s=up, vel_dn_max_m_s=math.inf)
        lim = Limits(xy_p_per_s=(0.95, 0.5, 2.0)[k % 3], xy_vel_max_m_s=(12.0, 2.0, 0.5)[k % 3])
        dt = (0.004, 0.001, 0.013)[k % 3]
        dist = rng.uniform(-0.5, 0.5, 3)
        m = IdealModel(rng.uniform(-30, 30, 3), float(rng.uniform(-3, 3)))
        m.vel_enu_m_s = rng.uniform(-2, 2, 3)
        p0, v0 = m.pos_enu_m.copy(), m.vel_enu_m_s.copy()
        m.step(ref, dist, dt, lim)
        p1, v1, a1, thrust = ideal_step_reference(p0, v0, ref, dist, dt, lim)
        assert m.pos_enu_m.tobytes() == p1.tobytes(), k
        assert m.vel_enu_m_s.tobytes() == v1.tobytes(), k
        assert m.acc_enu_m_s2.tobytes() == a1.tobytes(), k
        assert (m.roll_rad, m.pitch_rad) == attitude_from_thrust(thrust, m.yaw_rad), k
