"""Vehicle motion models behind one contract (pure; time passed in).

A model has ``pos_enu_m``, ``vel_enu_m_s``, ``acc_enu_m_s2`` [ENU], ``roll_rad``, ``pitch_rad``
and ``step(ref, dist_enu_m_s2, dt_s, lim)``, where ``ref`` is the flight controller's reference
(per axis: a position, else a velocity, else an acceleration; NaN = not commanded) and ``lim``
the PX4 limits/gains read from parameters.

``IdealModel`` is the paper's: an acceleration axis is an exact double integrator
``p̈ = a_cmd + Δ``; a velocity axis is ``ṗ = v_cmd`` exactly; a position axis is a first-order
P loop ``ṗ = v_ff + k (p_sp − p)`` (solved exactly, speed-limited). Disturbances act on
acceleration axes only.

``QuadrotorModel`` is a multirotor under PX4's position/velocity controllers: position P loop →
velocity PI loop (with acceleration feed-forward) → acceleration setpoint, limited in vertical
acceleration (MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX) and tilt (MPC_TILTMAX_AIR, vertical thrust has
priority), tracked through a first-order lag; plus linear drag, a hover-thrust estimate error
(a constant vertical acceleration offset) and the disturbance. Roll and pitch follow the
direction of the achieved thrust. Nothing compensates the offset under acceleration-only
control (as on PX4); the velocity loop's integrator does under velocity/position control.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from sitl_shim.dynamics import double_integrator_step

FloatArray = NDArray[np.float64]
G_M_S2 = 9.80665
_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters of the ``quadrotor`` model."""

    tau_s: float = 0.12  # [s] time constant of the acceleration (thrust/attitude) response
    drag_per_s: float = 0.15  # [1/s] linear drag: a_drag = -drag_per_s * v (per axis)
    hover_bias_m_s2: float = 0.0  # [m/s²] hover-thrust estimate error: constant vertical accel
    vel_int_limit_m_s2: float = 3.0  # [m/s²] anti-windup bound of the velocity integrator

    def __post_init__(self) -> None:
        for name in ("tau_s", "drag_per_s", "hover_bias_m_s2", "vel_int_limit_m_s2"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"QuadrotorParams.{name}: expected a finite number, got {v!r}")
        if self.tau_s <= 0:
            raise ValueError(f"QuadrotorParams.tau_s: expected > 0, got {self.tau_s!r}")
        if self.drag_per_s < 0:
            raise ValueError(f"QuadrotorParams.drag_per_s: expected ≥ 0, got {self.drag_per_s!r}")


@dataclass(frozen=True)
class Limits:
    """PX4 controller limits and gains (from MPC_* parameters), SI units."""

    acc_up_max_m_s2: float = 4.0  # MPC_ACC_UP_MAX
    acc_down_max_m_s2: float = 3.0  # MPC_ACC_DOWN_MAX
    tilt_max_rad: float = math.radians(45.0)  # MPC_TILTMAX_AIR
    xy_vel_max_m_s: float = 12.0  # MPC_XY_VEL_MAX
    z_vel_up_max_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    z_vel_dn_max_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    xy_p_per_s: float = 0.95  # MPC_XY_P
    z_p_per_s: float = 1.0  # MPC_Z_P
    xy_vel_p_per_s: float = 1.8  # MPC_XY_VEL_P_ACC
    xy_vel_i_per_s2: float = 0.4  # MPC_XY_VEL_I_ACC
    z_vel_p_per_s: float = 4.0  # MPC_Z_VEL_P_ACC
    z_vel_i_per_s2: float = 2.0  # MPC_Z_VEL_I_ACC

    @property
    def tan_tilt_max(self) -> float:
        return math.tan(self.tilt_max_rad)


def limits_from_params(get: Callable[[str], float]) -> Limits:
    """PX4's controller limits and gains from its MPC_* parameters (``get``: a parameter's
    value by name, e.g. ``sitl_shim.px4_params.ParamStore.get``)."""
    return Limits(
        acc_up_max_m_s2=get("MPC_ACC_UP_MAX"),
        acc_down_max_m_s2=get("MPC_ACC_DOWN_MAX"),
        tilt_max_rad=math.radians(get("MPC_TILTMAX_AIR")),
        xy_vel_max_m_s=get("MPC_XY_VEL_MAX"),
        z_vel_up_max_m_s=get("MPC_Z_VEL_MAX_UP"),
        z_vel_dn_max_m_s=get("MPC_Z_VEL_MAX_DN"),
        xy_p_per_s=get("MPC_XY_P"),
        z_p_per_s=get("MPC_Z_P"),
        xy_vel_p_per_s=get("MPC_XY_VEL_P_ACC"),
        xy_vel_i_per_s2=get("MPC_XY_VEL_I_ACC"),
        z_vel_p_per_s=get("MPC_Z_VEL_P_ACC"),
        z_vel_i_per_s2=get("MPC_Z_VEL_I_ACC"),
    )


@dataclass(frozen=True)
class Reference:
    """What the flight controller tracks, ENU, per axis (NaN = not commanded). An axis with a
    position is position-controlled (velocity and acceleration are feed-forward), else with a
    velocity velocity-controlled, else with an acceleration acceleration-controlled; an axis with
    nothing holds zero velocity. ``vel_up_max_m_s``/``vel_dn_max_m_s`` optionally tighten the
    vertical speed limits (takeoff and landing speeds)."""

    pos_m: FloatArray = field(default_factory=lambda: np.array(_NAN3))
    vel_m_s: FloatArray = field(default_factory=lambda: np.array(_NAN3))
    acc_m_s2: FloatArray = field(default_factory=lambda: np.array(_NAN3))
    vel_up_max_m_s: float = math.inf
    vel_dn_max_m_s: float = math.inf
    motors_off: bool = False


class Model(Protocol):
    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    acc_enu_m_s2: FloatArray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    #: believed − true thrust acceleration of the last step [ENU], which an inertial estimate
    #: cannot see (``sitl_shim.estimate.InsEstimate``); zero without attitude errors
    missed_acc_enu_m_s2: tuple[float, float, float]

    def step(self, ref: Reference, dist_enu_m_s2: FloatArray, dt_s: float, lim: Limits) -> None: ...


def _vel_limits(ref: Reference, lim: Limits) -> tuple[float, float, float]:
    return (
        lim.xy_vel_max_m_s,
        min(lim.z_vel_up_max_m_s, ref.vel_up_max_m_s),
        min(lim.z_vel_dn_max_m_s, ref.vel_dn_max_m_s),
    )


def _clamp_vel(v: FloatArray, xy_max: float, up_max: float, dn_max: float) -> FloatArray:
    out = np.array(v, dtype=float)
    n = math.hypot(out[0], out[1])
    if n > xy_max > 0:
        out[:2] *= xy_max / n
    elif xy_max <= 0:
        out[:2] = 0.0
    out[2] = min(max(out[2], -dn_max), up_max)
    return out


def attitude_from_thrust(acc_enu_m_s2: FloatArray, yaw_rad: float) -> tuple[float, float]:
    """(roll, pitch) [rad; FRD body, NED yaw] that point the thrust along ``acc + g ẑ``."""
    a_n, a_e, a_up = float(acc_enu_m_s2[1]), float(acc_enu_m_s2[0]), float(acc_enu_m_s2[2])
    f_up = G_M_S2 + a_up
    f_fwd = a_n * math.cos(yaw_rad) + a_e * math.sin(yaw_rad)
    f_right = -a_n * math.sin(yaw_rad) + a_e * math.cos(yaw_rad)
    pitch = math.atan2(-f_fwd, f_up)
    roll = math.atan2(f_right, math.hypot(f_fwd, f_up))
    return roll, pitch


def _limit_accel_list(a: list[float], lim: Limits) -> list[float]:
    """``limit_accel`` on three floats (the hot path)."""
    az = min(max(a[2], -lim.acc_down_max_m_s2), lim.acc_up_max_m_s2)
    h_max = max(G_M_S2 + az, 0.0) * lim.tan_tilt_max
    h = math.hypot(a[0], a[1])
    ax, ay = a[0], a[1]
    if h > h_max:
        k = h_max / h if h > 0 else 0.0
        ax, ay = ax * k, ay * k
    return [ax, ay, az]


def limit_accel(a_enu_m_s2: FloatArray, lim: Limits) -> FloatArray:
    """PX4's priority: vertical acceleration in [-MPC_ACC_DOWN_MAX, MPC_ACC_UP_MAX], then the
    horizontal part scaled so that the tilt stays within MPC_TILTMAX_AIR."""
    a = np.array(a_enu_m_s2, dtype=float)
    a[2] = min(max(a[2], -lim.acc_down_max_m_s2), lim.acc_up_max_m_s2)
    h_max = max(G_M_S2 + a[2], 0.0) * math.tan(lim.tilt_max_rad)
    h = math.hypot(a[0], a[1])
    if h > h_max:
        a[:2] *= h_max / h if h > 0 else 0.0
    return a


class IdealModel:
    """The paper's model (see module docstring)."""

    missed_acc_enu_m_s2 = (0.0, 0.0, 0.0)  # no attitude errors: an estimate misses nothing

    def __init__(self, pos_enu_m: FloatArray, yaw_rad: float = 0.0) -> None:
        self.pos_enu_m = np.array(pos_enu_m, dtype=float)
        self.vel_enu_m_s = np.zeros(3)
        self.acc_enu_m_s2 = np.zeros(3)
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.yaw_rad = yaw_rad
        self._decay_key: tuple[tuple[float, float, float], float] | None = None
        self._decay_val: list[float] = []

    def step(self, ref: Reference, dist_enu_m_s2: FloatArray, dt_s: float, lim: Limits) -> None:
        p0, v0 = self.pos_enu_m, self.vel_enu_m_s
        if ref.motors_off:
            a = np.array([0.0, 0.0, -G_M_S2])
            self.pos_enu_m, self.vel_enu_m_s = double_integrator_step(p0, v0, a, dt_s)
            self.acc_enu_m_s2 = a
            self.roll_rad = self.pitch_rad = 0.0
            return
        rp, rv, ra = ref.pos_m, ref.vel_m_s, ref.acc_m_s2
        if not (math.isfinite(rp[0]) or math.isfinite(rp[1]) or math.isfinite(rp[2])):
            self._step_no_position(rv, ra, dist_enu_m_s2, dt_s)
            return
        self._step_position(ref, dist_enu_m_s2, dt_s, lim)

    def _decay(self, k: tuple[float, float, float], dt_s: float) -> list[float]:
        """``np.exp(-k·dt)`` per axis, cached (numpy's exp: its last bit can differ from
        ``math.exp``, and the results stay those of the array version)."""
        key = (k, dt_s)
        if self._decay_key != key:
            self._decay_key = key
            self._decay_val = np.exp(-np.array(k) * dt_s).tolist()
        return self._decay_val

    def _step_position(
        self, ref: Reference, dist_enu_m_s2: FloatArray, dt_s: float, lim: Limits
    ) -> None:
        """A reference with position axes (Hold, takeoff, landing, position setpoints), per
        axis in scalar arithmetic, the same operations as the array form in
        ``tests/test_quadrotor.py`` (``ideal_step_reference``), which checks them bit for bit."""
        isf = math.isfinite
        p0, v0 = self.pos_enu_m.tolist(), self.vel_enu_m_s.tolist()
        rp, rv, ra = ref.pos_m.tolist(), ref.vel_m_s.tolist(), ref.acc_m_s2.tolist()
        d = np.asarray(dist_enu_m_s2, dtype=float).tolist()
        xy_max, up_max, dn_max = _vel_limits(ref, lim)
        k = (lim.xy_p_per_s, lim.xy_p_per_s, lim.z_p_per_s)
        p1, v1, a1 = p0[:], v0[:], [0.0, 0.0, 0.0]
        pos_ax = [False, False, False]
        acc_ax = [False, False, False]
        v_ff, p_sp, v_des = [0.0, 0.0, 0.0], p0[:], [0.0, 0.0, 0.0]
        for i in (0, 1, 2):
            rpi, rvi = rp[i], rv[i]
            v_ff[i] = rvi if isf(rvi) else 0.0
            if isf(rpi):  # position axis: below
                pos_ax[i] = True
                p_sp[i] = rpi
                v_des[i] = v_ff[i] + k[i] * (rpi - p0[i])
            elif isf(rvi):  # velocity axis: ṗ = v exactly
                p1[i], v1[i] = p0[i] + rvi * dt_s, rvi
            elif isf(ra[i]):  # acceleration axis: exact double integrator with Δ
                acc_ax[i] = True
                a = ra[i] + d[i]
                p1[i] = p0[i] + v0[i] * dt_s + 0.5 * a * dt_s * dt_s
                v1[i] = v0[i] + a * dt_s
                a1[i] = a
            else:  # uncommanded: zero velocity
                p1[i], v1[i] = p0[i] + 0.0 * dt_s, 0.0
        # position axes: exact first-order P loop, speed-limited (_clamp_vel)
        lx, ly, lz = v_des
        n = math.hypot(lx, ly)
        if n > xy_max > 0:
            f = xy_max / n
            lx, ly = lx * f, ly * f
        elif xy_max <= 0:
            lx = ly = 0.0
        lz = min(max(lz, -dn_max), up_max)
        v_lim = (lx, ly, lz)
        # NaN never compares true: the speed-limited branch, as np.max would give NaN
        exact = (
            abs(lx - v_des[0]) <= 1e-9 and abs(ly - v_des[1]) <= 1e-9 and abs(lz - v_des[2]) <= 1e-9
        )
        decay = self._decay(k, dt_s) if exact else None
        for i in (0, 1, 2):
            if pos_ax[i]:
                if decay is None:
                    p1[i], v1[i] = p0[i] + v_lim[i] * dt_s, v_lim[i]
                else:
                    if k[i] > 0:
                        pstar = p_sp[i] + v_ff[i] / k[i]
                        pp = pstar + (p0[i] - pstar) * decay[i]
                    else:
                        pp = p0[i] + v_ff[i] * dt_s
                    p1[i], v1[i] = pp, v_ff[i] + k[i] * (p_sp[i] - pp)
            if not acc_ax[i]:
                a1[i] = (v1[i] - v0[i]) / dt_s if dt_s > 0 else 0.0
        self.pos_enu_m = np.array(p1)
        self.vel_enu_m_s = np.array(v1)
        self.acc_enu_m_s2 = np.array(a1)
        thrust = (a1[0] - d[0], a1[1] - d[1], a1[2] - d[2])
        self.roll_rad, self.pitch_rad = attitude_from_thrust(thrust, self.yaw_rad)  # type: ignore[arg-type]

    def _step_no_position(
        self, rv: FloatArray, ra: FloatArray, dist: FloatArray, dt_s: float
    ) -> None:
        """The same laws as ``step`` for a reference without position axes (the formation's
        acceleration and velocity setpoints), in scalar arithmetic: the hot path of the shim."""
        p0, v0 = self.pos_enu_m, self.vel_enu_m_s
        p1 = [0.0, 0.0, 0.0]
        v1 = [0.0, 0.0, 0.0]
        a1 = [0.0, 0.0, 0.0]
        thrust = [0.0, 0.0, 0.0]
        for i in range(3):
            pi, vi = float(p0[i]), float(v0[i])
            if math.isfinite(rv[i]):  # velocity axis: ṗ = v exactly
                vc = float(rv[i])
                p1[i], v1[i] = pi + vc * dt_s, vc
                a1[i] = (vc - vi) / dt_s if dt_s > 0 else 0.0
                thrust[i] = a1[i] - float(dist[i])
            elif math.isfinite(ra[i]):  # acceleration axis: exact double integrator with Δ
                ai = float(ra[i]) + float(dist[i])
                p1[i] = pi + vi * dt_s + 0.5 * ai * dt_s * dt_s
                v1[i] = vi + ai * dt_s
                a1[i] = ai
                thrust[i] = float(ra[i])
            else:  # uncommanded axis: zero velocity
                p1[i], v1[i] = pi, 0.0
                a1[i] = -vi / dt_s if dt_s > 0 else 0.0
                thrust[i] = a1[i] - float(dist[i])
        self.pos_enu_m = np.array(p1)
        self.vel_enu_m_s = np.array(v1)
        self.acc_enu_m_s2 = np.array(a1)
        self.roll_rad, self.pitch_rad = attitude_from_thrust(np.array(thrust), self.yaw_rad)


class QuadrotorModel:
    """A multirotor under PX4-like position/velocity control (see module docstring)."""

    missed_acc_enu_m_s2 = (0.0, 0.0, 0.0)  # no attitude errors (``Px4SihModel`` has them)

    def __init__(
        self, pos_enu_m: FloatArray, params: QuadrotorParams | None = None, yaw_rad: float = 0.0
    ) -> None:
        self.params = params or QuadrotorParams()
        self.pos_enu_m = np.array(pos_enu_m, dtype=float)
        self.vel_enu_m_s = np.zeros(3)
        self.acc_enu_m_s2 = np.zeros(3)
        self.thrust_acc_enu_m_s2 = np.zeros(3)  # achieved (lagged) acceleration from thrust
        self.cmd_acc_enu_m_s2 = np.zeros(3)  # limited acceleration setpoint
        self.vel_int_m_s2 = np.zeros(3)
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.yaw_rad = yaw_rad
        self._gains_of: Limits | None = None
        self._gains: tuple[tuple[float, float, float], ...] = ()

    def reset_integrator(self) -> None:
        self.vel_int_m_s2[:] = 0.0

    def accel_setpoint(self, ref: Reference, dt_s: float, lim: Limits) -> FloatArray:
        """PX4-like cascade: position P → velocity PI (+ feed-forward) → limited acceleration."""
        return np.array(self._accel_setpoint(ref, dt_s, lim))

    def _accel_setpoint(self, ref: Reference, dt_s: float, lim: Limits) -> list[float]:
        """``accel_setpoint`` in scalar arithmetic (every vehicle, every physics step)."""
        p, v = self.pos_enu_m.tolist(), self.vel_enu_m_s.tolist()
        xy_max, up_max, dn_max = _vel_limits(ref, lim)
        rp, rv, ra = ref.pos_m.tolist(), ref.vel_m_s.tolist(), ref.acc_m_s2.tolist()
        if self._gains_of is not lim:  # Limits are frozen: their gains per axis, once
            self._gains_of = lim
            self._gains = (
                (lim.xy_p_per_s, lim.xy_p_per_s, lim.z_p_per_s),
                (lim.xy_vel_p_per_s, lim.xy_vel_p_per_s, lim.z_vel_p_per_s),
                (lim.xy_vel_i_per_s2, lim.xy_vel_i_per_s2, lim.z_vel_i_per_s2),
            )
        kp, kv, ki = self._gains
        lim_i = self.params.vel_int_limit_m_s2
        isf = math.isfinite
        kind: list[int] = []  # 0 position, 1 velocity (or nothing: hold 0), 2 acceleration
        v_des: list[float] = []
        a_ff: list[float] = []
        for pi, vi, ai, pp, kpi in zip(rp, rv, ra, p, kp, strict=True):
            vff = vi if isf(vi) else 0.0
            a_ff.append(ai if isf(ai) else 0.0)
            if isf(pi):
                kind.append(0)
                v_des.append(vff + kpi * (pi - pp))
            elif isf(vi):
                kind.append(1)
                v_des.append(vff)
            else:  # acceleration, or nothing commanded: hold zero velocity
                kind.append(2 if isf(ai) else 1)
                v_des.append(0.0)
        # speed limits (horizontal norm, vertical up/down)
        n = math.hypot(v_des[0], v_des[1])
        if n > xy_max > 0:
            v_des[0] *= xy_max / n
            v_des[1] *= xy_max / n
        elif xy_max <= 0:
            v_des[0] = v_des[1] = 0.0
        v_des[2] = min(max(v_des[2], -dn_max), up_max)
        vint = self.vel_int_m_s2.tolist()
        a = [0.0, 0.0, 0.0]
        for i in (0, 1, 2):
            if kind[i] == 2:
                vint[i] = 0.0
                a[i] = a_ff[i]
                continue
            err = v_des[i] - v[i]
            vi_new = vint[i] + ki[i] * err * dt_s
            w = min(max(vi_new, -lim_i), lim_i)
            vint[i] = w
            a[i] = a_ff[i] + kv[i] * err + w
        self.vel_int_m_s2[:] = vint
        return _limit_accel_list(a, lim)

    def step(self, ref: Reference, dist_enu_m_s2: FloatArray, dt_s: float, lim: Limits) -> None:
        qp = self.params
        if ref.motors_off:
            self.cmd_acc_enu_m_s2 = np.array([0.0, 0.0, -G_M_S2])
            self.thrust_acc_enu_m_s2 = self.cmd_acc_enu_m_s2.copy()
            a = self.cmd_acc_enu_m_s2 - qp.drag_per_s * self.vel_enu_m_s
        else:
            a_cmd = self._accel_setpoint(ref, dt_s, lim)
            self.cmd_acc_enu_m_s2 = np.array(a_cmd)
            alpha = 1.0 - math.exp(-dt_s / qp.tau_s)
            th = self.thrust_acc_enu_m_s2.tolist()
            th = [th[i] + alpha * (a_cmd[i] - th[i]) for i in range(3)]
            self.thrust_acc_enu_m_s2 = np.array(th)
            bias = (0.0, 0.0, qp.hover_bias_m_s2)
            d = np.asarray(dist_enu_m_s2, dtype=float).tolist()
            v0 = self.vel_enu_m_s.tolist()
            acc = [th[i] + bias[i] + d[i] - qp.drag_per_s * v0[i] for i in range(3)]
            self._integrate(acc, dt_s)
            self.roll_rad, self.pitch_rad = attitude_from_thrust(
                self.thrust_acc_enu_m_s2, self.yaw_rad
            )
            return
        v1 = self.vel_enu_m_s + a * dt_s
        self.pos_enu_m = self.pos_enu_m + 0.5 * (self.vel_enu_m_s + v1) * dt_s
        self.vel_enu_m_s = v1
        self.acc_enu_m_s2 = a
        self.roll_rad, self.pitch_rad = attitude_from_thrust(self.thrust_acc_enu_m_s2, self.yaw_rad)

    def _integrate(self, acc: list[float], dt_s: float) -> None:
        """Trapezoidal position, Euler velocity, per axis on floats (the array form's
        operations: ``v1 = v + a·dt``, ``p + 0.5·(v + v1)·dt``)."""
        p, v = self.pos_enu_m.tolist(), self.vel_enu_m_s.tolist()
        v1 = [v[i] + acc[i] * dt_s for i in range(3)]
        self.pos_enu_m = np.array([p[i] + 0.5 * (v[i] + v1[i]) * dt_s for i in range(3)])
        self.vel_enu_m_s = np.array(v1)
        self.acc_enu_m_s2 = np.array(acc)


class QuadrotorStack:
    """Several ``QuadrotorModel``s under acceleration-only references, stepped together: the
    same arithmetic as ``QuadrotorModel.step`` for such a reference (no velocity loop, its
    integrator at zero), on ``(n, 3)`` arrays. For simulators that step many followers at
    every physics step (``fleet lab``); attitude is not computed. ``tests/test_quadrotor.py``
    cross-checks it against the models one by one."""

    def __init__(self, pos_enu_m: FloatArray, params: QuadrotorParams | None = None) -> None:
        self.params = params or QuadrotorParams()
        self.pos_enu_m = np.array(pos_enu_m, dtype=float).reshape(-1, 3)
        self.vel_enu_m_s = np.zeros_like(self.pos_enu_m)
        self.acc_enu_m_s2 = np.zeros_like(self.pos_enu_m)
        self.thrust_acc_enu_m_s2 = np.zeros_like(self.pos_enu_m)
        self._bias = np.array([0.0, 0.0, self.params.hover_bias_m_s2])

    def step(
        self, acc_m_s2: FloatArray, dist_enu_m_s2: FloatArray, dt_s: float, lim: Limits
    ) -> None:
        """One step of ``dt_s`` with acceleration setpoints ``acc_m_s2`` (n, 3) [m/s²; ENU]
        and disturbances ``dist_enu_m_s2`` (n, 3)."""
        qp = self.params
        a_cmd = np.array(acc_m_s2, dtype=float)
        np.clip(a_cmd[:, 2], -lim.acc_down_max_m_s2, lim.acc_up_max_m_s2, out=a_cmd[:, 2])
        h_max = np.maximum(G_M_S2 + a_cmd[:, 2], 0.0) * math.tan(lim.tilt_max_rad)
        h = np.hypot(a_cmd[:, 0], a_cmd[:, 1])
        over = h > h_max
        if over.any():
            scale = np.where(over & (h > 0), h_max / np.where(h > 0, h, 1.0), 1.0)
            scale = np.where(over & (h <= 0), 0.0, scale)
            a_cmd[:, :2] *= scale[:, None]
        alpha = 1.0 - math.exp(-dt_s / qp.tau_s)
        self.thrust_acc_enu_m_s2 = self.thrust_acc_enu_m_s2 + alpha * (
            a_cmd - self.thrust_acc_enu_m_s2
        )
        a = self.thrust_acc_enu_m_s2 + self._bias + dist_enu_m_s2 - qp.drag_per_s * self.vel_enu_m_s
        v1 = self.vel_enu_m_s + a * dt_s
        self.pos_enu_m = self.pos_enu_m + 0.5 * (self.vel_enu_m_s + v1) * dt_s
        self.vel_enu_m_s = v1
        self.acc_enu_m_s2 = a
