"""Slowly varying random errors (pure; seeded; time passed in): the EKF-like estimate error a
shim vehicle reports, and the processes the ``px4_sih`` dynamics use for its attitude errors.

``GaussMarkov``: per axis a Gauss–Markov process of stationary sd ``sd`` whose autocorrelation
falls to 1/e after ``tau_s``, plus a constant per-boot ``bias`` drawn once from
N(mean, bias_sd²); it starts in its stationary distribution. ``order=1``: an Ornstein–Uhlenbeck
process, stepped exactly (``x ← x·e^(−dt/τ) + σ·√(1 − e^(−2dt/τ))·w``; autocorrelation
e^(−t/τ), rough at short lags). ``order=2``: that process smoothed by a second first-order lag
of the same time constant τ₀ = τ/2.146 (autocorrelation (1 + t/τ₀)·e^(−t/τ₀), smooth), which
is the shape PX4's EKF position and velocity errors have (measured at 0.1/0.32/1/2/4 s: E
0.997/0.987/0.91/0.73/0.31 against 0.999/0.986/0.89/0.70/0.35 for τ = 3.9 s; a first-order
process would give 0.975/0.92/0.77/0.60/0.36). The attitude errors of ``px4_sih`` fit order 1.
Normal draws come in blocks, so a step costs a few multiplications; steps shorter than
``MIN_STEP_S`` are accumulated (the value is held meanwhile: these processes change over
seconds, and the shim steps its vehicles every few milliseconds). ``mirror=True`` negates
every draw (the antithetic twin of the same seed: a pair averages the errors out exactly).

``EstimateError``: what PX4's EKF2 on SIH was measured to report (docs/px4-observations.md (k),
60 s of OFFBOARD hover, estimate − truth): position errors with sd 0.26 / 0.13 / 0.38 m
(E / N / U) and 1/e times 3.9 / 2.9 / 6.7 s; velocity errors with sd 0.36 / 0.17 / 0.18 m/s
and 1/e times 3.4 / 2.9 / 5.9 s. The per-run means PX4 showed (±0.05 m horizontally,
−0.25 … +0.11 m vertically over 60 s) are what such slow processes give over 60 s by
themselves (sd·√(2τ/T) = 0.10 / 0.04 / 0.18 m), so no separate per-boot bias by default.
The estimate's velocity is not the derivative of its position (their errors correlate 0.18 on
PX4): the two are independent processes here. No white part (PX4's
errors have an autocorrelation of 0.97 at 0.32 s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.schema import EkfEstimateNoise, InsEstimateNoise, NoEstimateNoise
from sitl_shim.quadrotor import Reference

FloatArray = NDArray[np.float64]
_BLOCK = 512
ONE_OVER_E_ORDER2 = 2.1462  # u at which (1 + u)·e^(−u) = 1/e
MIN_STEP_S = 0.01


class GaussMarkov:
    """Independent first-order Gauss–Markov processes, one per axis (see module docstring)."""

    def __init__(
        self,
        sd: Sequence[float],
        tau_s: Sequence[float],
        rng: np.random.Generator,
        bias_sd: Sequence[float] | None = None,
        bias_mean: Sequence[float] | None = None,
        mirror: bool = False,
        order: int = 1,
    ) -> None:
        self.sd = np.asarray(sd, dtype=float)
        self.tau_s = np.asarray(tau_s, dtype=float)
        n = len(self.sd)
        if self.tau_s.shape != (n,) or np.any(self.tau_s <= 0) or np.any(self.sd < 0):
            raise ValueError(f"GaussMarkov: sd ≥ 0 and tau_s > 0 per axis, got {sd}, {tau_s}")
        if order not in (1, 2):
            raise ValueError(f"GaussMarkov: order 1 or 2, got {order!r}")
        self.order = order
        self._rng = rng
        self._sign = -1.0 if mirror else 1.0
        mean = np.zeros(n) if bias_mean is None else np.asarray(bias_mean, dtype=float)
        bsd = np.zeros(n) if bias_sd is None else np.asarray(bias_sd, dtype=float)
        self.bias = mean + self._sign * bsd * rng.standard_normal(n)
        # order 2: the driving process x (sd·√2, time constant τ₀) and its lagged output y
        self._tau0 = self.tau_s if order == 1 else self.tau_s / ONE_OVER_E_ORDER2
        self._sd_x = self.sd if order == 1 else self.sd * math.sqrt(2.0)
        self.x = self._sign * self._sd_x * rng.standard_normal(n)
        # stationary joint draw: corr(x, y) = 1/√2, var(y) = var(x)/2
        self.y = 0.5 * self.x + self._sign * 0.5 * self._sd_x * rng.standard_normal(n)
        self._w = np.empty((0, n))
        self._k = 0
        self._dt = math.nan
        self._a = np.ones(n)
        self._b = np.zeros(n)
        self._pending_s = 0.0
        self._value = (self.x if order == 1 else self.y) + self.bias

    @property
    def value(self) -> FloatArray:
        """The current error (process + bias); do not modify it."""
        return self._value

    def step(self, dt_s: float) -> FloatArray:
        """Advance by ``dt_s`` and return the new value."""
        if dt_s <= 0 or not math.isfinite(dt_s):
            return self._value
        self._pending_s += dt_s
        if self._pending_s < MIN_STEP_S:
            return self._value
        dt_s, self._pending_s = self._pending_s, 0.0
        if dt_s != self._dt:
            self._dt = dt_s
            self._a = np.exp(-dt_s / self._tau0)
            self._b = self._sd_x * np.sqrt(1.0 - self._a * self._a)
        if self._k >= len(self._w):
            self._w = self._sign * self._rng.standard_normal((_BLOCK, len(self.sd)))
            self._k = 0
        x0 = self.x
        self.x = x0 * self._a + self._b * self._w[self._k]
        self._k += 1
        if self.order == 2:
            self.y = self.y * self._a + (1.0 - self._a) * x0
        self._value = (self.x if self.order == 1 else self.y) + self.bias
        return self._value


@dataclass(frozen=True)
class EstimateErrorParams:
    """EKF-like position/velocity estimate error, ENU per axis (defaults: measured on PX4 SIH)."""

    pos_sd_m: tuple[float, float, float] = (0.26, 0.13, 0.38)
    pos_tau_s: tuple[float, float, float] = (3.9, 2.9, 6.7)
    pos_bias_sd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_sd_m_s: tuple[float, float, float] = (0.36, 0.17, 0.18)
    vel_tau_s: tuple[float, float, float] = (3.4, 2.9, 5.9)


class EstimateError:
    """The error a vehicle's position/velocity estimate carries (ENU), seeded per vehicle."""

    def __init__(self, params: EstimateErrorParams, rng: np.random.Generator) -> None:
        self.params = params
        self.pos = GaussMarkov(
            params.pos_sd_m, params.pos_tau_s, rng, params.pos_bias_sd_m, order=2
        )
        self.vel = GaussMarkov(params.vel_sd_m_s, params.vel_tau_s, rng, order=2)

    def step(self, dt_s: float, missed_acc_enu_m_s2: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Advance by ``dt_s`` (the error is independent of the vehicle: ``missed_acc_enu_m_s2``
        is ignored; see ``InsEstimate`` for an error that is not)."""
        self.pos.step(dt_s)
        self.vel.step(dt_s)

    @property
    def pos_enu_m(self) -> FloatArray:
        return self.pos.value

    @property
    def vel_enu_m_s(self) -> FloatArray:
        return self.vel.value


def steady_state_gain(
    acc_noise_m_s2: float,
    pos_noise_m: float,
    vel_noise_m_s: float,
    meas_dt_s: float,
    pred_dt_s: float = 0.01,
) -> tuple[float, float, float, float]:
    """The steady-state Kalman gain ``(k_pp, k_pv, k_vp, k_vv)`` of a one-axis position and
    velocity filter that predicts every ``pred_dt_s`` with white acceleration noise of sd
    ``acc_noise_m_s2`` (EKF2_ACC_NOISE's meaning: velocity variance (σ·dt)² per prediction)
    and fuses a position and a velocity measurement of sd ``pos_noise_m`` / ``vel_noise_m_s``
    every ``meas_dt_s``: correction = K · (estimate − measurement),
    K = [[k_pp, k_pv], [k_vp, k_vv]]."""
    n = max(1, round(meas_dt_s / pred_dt_s))
    # the n predictions between two fixes at once: F^n, and Σ_j F^j Q F^jᵀ (j = 0 … n−1)
    f = np.array([[1.0, n * pred_dt_s], [0.0, 1.0]])
    s1, s2 = n * (n - 1) / 2, (n - 1) * n * (2 * n - 1) / 6
    q = (acc_noise_m_s2 * pred_dt_s) ** 2 * np.array(
        [[pred_dt_s**2 * s2, pred_dt_s * s1], [pred_dt_s * s1, float(n)]]
    )
    r = np.diag([pos_noise_m**2, vel_noise_m_s**2])
    p = np.diag([pos_noise_m**2, vel_noise_m_s**2])
    k = np.zeros((2, 2))
    for _ in range(10000):
        p = f @ p @ f.T + q
        k_new = p @ np.linalg.inv(p + r)
        p = (np.eye(2) - k_new) @ p
        done = np.allclose(k_new, k, rtol=1e-10, atol=1e-14)
        k = k_new
        if done:
            break
    return float(k[0, 0]), float(k[0, 1]), float(k[1, 0]), float(k[1, 1])


_INS = InsEstimateNoise()  # the defaults live in the scenario schema, documented there


@dataclass(frozen=True)
class InsEstimateParams:
    """A GPS-aided inertial estimate's error (the scenario's ``estimate_noise: {kind: ins}``,
    ``formation.schema.InsEstimateNoise``, documents every field), ENU per axis."""

    gps_hz: float = _INS.gps_hz
    gps_pos_sd_m: tuple[float, float, float] = _INS.gps_pos_sd_m
    gps_vel_sd_m_s: tuple[float, float, float] = _INS.gps_vel_sd_m_s
    imu_vrw_m_s: tuple[float, float, float] = _INS.imu_vrw_m_s
    acc_error_sd_m_s2: tuple[float, float, float] = _INS.acc_error_sd_m_s2
    acc_error_tau_s: tuple[float, float, float] = _INS.acc_error_tau_s
    filter_acc_noise_m_s2: tuple[float, float, float] = _INS.filter_acc_noise_m_s2
    filter_pos_noise_m: tuple[float, float, float] = _INS.filter_pos_noise_m
    filter_vel_noise_m_s: tuple[float, float, float] = _INS.filter_vel_noise_m_s
    output_tau_s: float = _INS.output_tau_s


class InsEstimate:
    """The error (estimate − truth, ENU) of a GPS-aided inertial estimate, seeded per vehicle.

    Per axis it dead-reckons what the estimator's inertial prediction gets wrong, then fuses a
    simulated GPS fix (truth + white noise) every 1/gps_hz s of its own time with a steady-state
    Kalman gain (``steady_state_gain`` of the filter's assumed noises):

    - ``missed``: the acceleration the vehicle really had minus the one the estimator believes,
      passed in per step (``px4_sih``: what its attitude errors do to the thrust, which the
      accelerometer cannot tell apart: ``Px4SihModel.missed_acc_enu_m_s2``);
    - the accelerometer's white noise (``imu_vrw_m_s``: velocity random walk, m/s per √s);
    - an accelerometer-bias estimate error (Gauss–Markov, ``acc_error_*``).

    So a true motion the estimator misses shows in the estimate only as the GPS corrects it,
    and the position loop, closed on the estimate, does not see it meanwhile: PX4's truth then
    wanders further from a held point than its estimate does (their errors anti-correlate),
    which an error process independent of the vehicle cannot give. What it reports is EKF2's
    output predictor: the same inertial prediction, pulled towards the filter's corrected
    state with the time constant ``output_tau_s`` (EKF2_TAU_POS / EKF2_TAU_VEL, 0.25 s), so
    the fixes do not make it jump. Starts at zero error (a converged filter). Predictions are
    accumulated to ``MIN_STEP_S``."""

    def __init__(self, params: InsEstimateParams, rng: np.random.Generator) -> None:
        self.params = params
        p = params
        if not (math.isfinite(p.gps_hz) and p.gps_hz > 0):
            raise ValueError(f"InsEstimate: gps_hz > 0, got {p.gps_hz!r}")
        if not (math.isfinite(p.output_tau_s) and p.output_tau_s > 0):
            raise ValueError(f"InsEstimate: output_tau_s > 0, got {p.output_tau_s!r}")
        self._gps_dt = 1.0 / p.gps_hz
        self._k = [
            steady_state_gain(
                p.filter_acc_noise_m_s2[i],
                p.filter_pos_noise_m[i],
                p.filter_vel_noise_m_s[i],
                self._gps_dt,
            )
            for i in range(3)
        ]
        self._rng = rng
        self.acc_error = GaussMarkov(p.acc_error_sd_m_s2, p.acc_error_tau_s, rng)
        self._vrw = [float(x) for x in p.imu_vrw_m_s]
        self._gp = [float(x) for x in p.gps_pos_sd_m]
        self._gv = [float(x) for x in p.gps_vel_sd_m_s]
        self._ep = [0.0, 0.0, 0.0]  # the filter's error (corrected at every fix)
        self._ev = [0.0, 0.0, 0.0]
        self._op = [0.0, 0.0, 0.0]  # the output predictor's: what is reported
        self._ov = [0.0, 0.0, 0.0]
        self._out_dt = math.nan
        self._out_a = 0.0
        self._acc_dt = [0.0, 0.0, 0.0]  # missed acceleration integrated over the pending time
        self._pending_s = 0.0
        self._t_s = 0.0
        self._next_fix_s = self._gps_dt
        self._w = np.empty((0, 9))
        self._wi = 0
        self.pos_enu_m = np.zeros(3)
        self.vel_enu_m_s = np.zeros(3)

    def _normals(self) -> list[float]:
        if self._wi >= len(self._w):
            self._w = self._rng.standard_normal((_BLOCK, 9))
            self._wi = 0
        w = self._w[self._wi].tolist()
        self._wi += 1
        return w

    def step(self, dt_s: float, missed_acc_enu_m_s2: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Advance by ``dt_s`` during which the vehicle's true acceleration differed from the
        estimator's belief by ``−missed_acc_enu_m_s2`` (believed − true)."""
        if dt_s <= 0 or not math.isfinite(dt_s):
            return
        for i in range(3):
            self._acc_dt[i] += float(missed_acc_enu_m_s2[i]) * dt_s
        self._pending_s += dt_s
        if self._pending_s < MIN_STEP_S:
            return
        dt, self._pending_s = self._pending_s, 0.0
        b = self.acc_error.step(dt).tolist()
        w = self._normals()
        sq = math.sqrt(dt)
        ep, ev, op, ov = self._ep, self._ev, self._op, self._ov
        if dt != self._out_dt:
            self._out_dt, self._out_a = dt, 1.0 - math.exp(-dt / self.params.output_tau_s)
        a = self._out_a
        for i in range(3):
            dv = self._acc_dt[i] + b[i] * dt + self._vrw[i] * sq * w[i]
            ep[i] += (ev[i] + 0.5 * dv) * dt
            ev[i] += dv
            op[i] += (ov[i] + 0.5 * dv) * dt
            ov[i] += dv
            op[i] += a * (ep[i] - op[i])
            ov[i] += a * (ev[i] - ov[i])
            self._acc_dt[i] = 0.0
        self._t_s += dt
        while self._t_s >= self._next_fix_s - 1e-9:
            self._next_fix_s += self._gps_dt
            for i in range(3):
                yp = ep[i] - self._gp[i] * w[3 + i]
                yv = ev[i] - self._gv[i] * w[6 + i]
                kpp, kpv, kvp, kvv = self._k[i]
                ep[i] -= kpp * yp + kpv * yv
                ev[i] -= kvp * yp + kvv * yv
            w = self._normals()
        self.pos_enu_m = np.array(op)
        self.vel_enu_m_s = np.array(ov)


def make_estimate(
    params: EstimateErrorParams | InsEstimateParams, seed: Sequence[int], sysid: int
) -> EstimateError | InsEstimate:
    """A vehicle's estimate error, seeded by the scenario ``seed`` and its MAVLink ``sysid``
    (the shim's vehicles and ``fleet lab`` draw the same errors for the same agent)."""
    rng = np.random.default_rng([*map(abs, seed), sysid, 0xE5])
    if isinstance(params, InsEstimateParams):
        return InsEstimate(params, rng)
    return EstimateError(params, rng)


def estimate_params_of(
    spec: NoEstimateNoise | EkfEstimateNoise | InsEstimateNoise,
) -> EstimateErrorParams | InsEstimateParams | None:
    """The scenario's ``estimate_noise`` section as the core's parameters (None: no error)."""
    if spec.kind == "ekf":
        return EstimateErrorParams(**spec.params())
    if spec.kind == "ins":
        return InsEstimateParams(**spec.params())
    return None


def reference_on_estimate(
    ref: Reference, e_p: FloatArray, e_v: FloatArray, vel_loop: bool = True
) -> Reference:
    """The reference the truth follows when the autopilot's loops close on an estimate wrong by
    ``e_p`` / ``e_v`` (estimate − truth): position targets shifted by −e_p and velocity targets
    (and, with a velocity loop under the position loop, the feed-forward of position axes) by
    −e_v. Exact for these linear loops: k(p_sp − p̂) = k((p_sp − e) − p). Acceleration-only
    axes and a motors-off reference are left alone."""
    if ref.motors_off:
        return ref
    pos = [0.0, 0.0, 0.0]
    vel = [0.0, 0.0, 0.0]
    for i in range(3):
        p_i, v_i = float(ref.pos_m[i]), float(ref.vel_m_s[i])
        pos[i] = p_i - float(e_p[i])  # NaN stays NaN
        if math.isfinite(p_i):
            vel[i] = ((v_i if math.isfinite(v_i) else 0.0) - float(e_v[i])) if vel_loop else v_i
        else:
            vel[i] = v_i - float(e_v[i])  # a velocity axis (NaN stays NaN)
    return Reference(
        np.array(pos), np.array(vel), ref.acc_m_s2, ref.vel_up_max_m_s, ref.vel_dn_max_m_s
    )
