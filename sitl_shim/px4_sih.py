"""``px4_sih``: a multirotor that responds to offboard setpoints the way PX4 v1.16 SIH was
recorded to (pure; seeded; time passed in). Calibrated by ``tools/px4/fit_profile.py`` on
``tests/data/px4/responses-v1.16.0.npz``; the fitted numbers are the defaults of
``Px4SihParams`` and of the scenario's ``dynamics: {kind: px4_sih}``.

What the recording shows, and how the model reproduces it (docs/px4-observations.md (k)):

- **SIH's physics is a drag-dominated point mass**: over every segment of every run, truth obeys
  ``v̇ = g·tilt − k·v`` per horizontal axis with k = 1.00 /s (SIH_KDV 1 N/(m/s) on 1 kg) and
  the thrust vector's tilt read from the true attitude (regression slope 0.95–1.01); vertically
  the same drag. So 3 s of 1 m/s² reaches at most 0.95 m/s, and a velocity decays with τ = 1 s.
- **PX4 flies the acceleration setpoint exactly — in its estimated frame**: the estimated
  attitude follows the commanded tilt after ~0.06 s of delay with a ~0.2 s rise and 10 %
  overshoot, here a first-order lag (``tau_xy_s`` 0.17 s); the vertical thrust ``tau_z_s``.
- **The estimated frame is wrong**: estimated minus true g·tilt has a per-boot bias (the same in
  segments of a run: −0.32 … +0.39 m/s² per axis, ``tilt_bias_sd_m_s2``) and a slow wander
  (sd ~0.19 m/s², 1/e ~3.2 s, ``tilt_error_*``); the estimated heading is off by 8–26° per boot
  (``yaw_error_sd_deg``), which rotates every horizontal acceleration; the hover-thrust estimate
  leaves a small vertical acceleration error (−0.06 ± 0.03 m/s², ``hover_bias_*``). Under
  acceleration-only control nothing corrects these: zero acceleration drifts 5–16 m in 30 s.
  Under velocity/position control PX4's velocity loop integrates them away, as here.

Not modelled: after the 3 s north step, PX4's estimated-minus-true tilt moved by a further
+0.25 m/s² north (all 4 runs, sd 0.06) and +0.4 m/s² east over the next 6 s — an EKF response
to the manoeuvre itself. It is why PX4's velocity 3–6 s after that step is 0.17–0.29 m/s
below this profile's (tests/test_px4_sih_profile.py states the comparison).

The position/velocity cascade is ``QuadrotorModel``'s (PX4's MPC_* gains and limits); the
vehicle closes it on its position *estimate* when estimate noise is on (``sitl_shim.vehicle``).
Roll and pitch follow the true thrust direction (what a camera on the airframe sees).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from formation.schema import Px4SihDynamics
from sitl_shim.estimate import GaussMarkov
from sitl_shim.quadrotor import (
    G_M_S2,
    FloatArray,
    Limits,
    QuadrotorModel,
    QuadrotorParams,
    Reference,
    attitude_from_thrust,
)

_FIT = Px4SihDynamics()  # the fitted defaults live in the scenario schema, documented there


@dataclass(frozen=True)
class Px4SihParams:
    """The ``px4_sih`` profile (defaults: fitted to PX4 v1.16 SIH, tools/px4/fit_profile.py;
    their meaning: ``formation.schema.Px4SihDynamics``)."""

    tau_xy_s: float = _FIT.tau_xy_s
    delay_xy_s: float = _FIT.delay_xy_s
    tau_z_s: float = _FIT.tau_z_s
    drag_per_s: float = _FIT.drag_per_s
    tilt_error_sd_m_s2: float = _FIT.tilt_error_sd_m_s2
    tilt_error_tau_s: float = _FIT.tilt_error_tau_s
    tilt_bias_sd_m_s2: float = _FIT.tilt_bias_sd_m_s2
    yaw_error_sd_deg: float = _FIT.yaw_error_sd_deg
    hover_bias_m_s2: float = _FIT.hover_bias_m_s2
    hover_bias_sd_m_s2: float = _FIT.hover_bias_sd_m_s2
    vel_int_limit_m_s2: float = _FIT.vel_int_limit_m_s2

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"Px4SihParams.{f.name}: expected a finite number, got {v!r}")
        for name in ("tau_xy_s", "tau_z_s", "tilt_error_tau_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Px4SihParams.{name}: expected > 0")
        names = ("drag_per_s", "tilt_error_sd_m_s2", "tilt_bias_sd_m_s2", "yaw_error_sd_deg")
        for name in (*names, "delay_xy_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"Px4SihParams.{name}: expected ≥ 0")
        if self.hover_bias_sd_m_s2 < 0:
            raise ValueError("Px4SihParams.hover_bias_sd_m_s2: expected ≥ 0")

    @property
    def noiseless(self) -> Px4SihParams:
        """The same profile without its random errors (the deterministic mean response)."""
        return Px4SihParams(
            tau_xy_s=self.tau_xy_s,
            delay_xy_s=self.delay_xy_s,
            tau_z_s=self.tau_z_s,
            drag_per_s=self.drag_per_s,
            tilt_error_sd_m_s2=0.0,
            tilt_bias_sd_m_s2=0.0,
            yaw_error_sd_deg=0.0,
            hover_bias_m_s2=self.hover_bias_m_s2,
            hover_bias_sd_m_s2=0.0,
            vel_int_limit_m_s2=self.vel_int_limit_m_s2,
        )


class Px4SihModel(QuadrotorModel):
    """A PX4 SIH vehicle's response (see the module docstring). ``seed``: its random errors
    (one stream per vehicle: the scenario seed and the agent id); ``mirror``: the same errors
    negated (an antithetic twin, for mean responses)."""

    def __init__(
        self,
        pos_enu_m: FloatArray,
        params: Px4SihParams | None = None,
        yaw_rad: float = 0.0,
        seed: int | tuple[int, ...] = 0,
        mirror: bool = False,
    ) -> None:
        self.sih = params or Px4SihParams()
        p = self.sih
        super().__init__(
            pos_enu_m,
            QuadrotorParams(
                tau_s=p.tau_xy_s, drag_per_s=p.drag_per_s, vel_int_limit_m_s2=p.vel_int_limit_m_s2
            ),
            yaw_rad,
        )
        key = [abs(int(s)) for s in (seed if isinstance(seed, tuple) else (seed,))]
        rng = np.random.default_rng([*key, 0x5117])
        sd, tau, bsd = p.tilt_error_sd_m_s2, p.tilt_error_tau_s, p.tilt_bias_sd_m_s2
        sign = -1.0 if mirror else 1.0
        self.tilt_error = GaussMarkov((sd, sd), (tau, tau), rng, bias_sd=(bsd, bsd), mirror=mirror)
        self.yaw_error_rad = sign * math.radians(p.yaw_error_sd_deg) * float(rng.standard_normal())
        self.hover_bias_m_s2 = p.hover_bias_m_s2 + sign * p.hover_bias_sd_m_s2 * float(
            rng.standard_normal()
        )
        self._c, self._s = math.cos(self.yaw_error_rad), math.sin(self.yaw_error_rad)
        self._alpha_dt = math.nan
        self._alpha = np.zeros(3)
        self._alpha_l = (0.0, 0.0, 0.0)
        # the horizontal commands of the last delay_xy_s: (time, east, north), oldest first
        self._t_s = 0.0
        self._pending: deque[tuple[float, float, float]] = deque()
        self._held_xy: tuple[float, float] | None = None
        #: believed − true thrust acceleration of the last step [ENU]: what the attitude errors
        #: do, which the accelerometer cannot tell apart (``sitl_shim.estimate.InsEstimate``)
        self.missed_acc_enu_m_s2 = (0.0, 0.0, 0.0)

    def _delayed_xy(self, a0: float, a1: float, dt_s: float) -> tuple[float, float]:
        """The horizontal command of ``delay_xy_s`` ago (held between steps; before the first
        is that old, the thrust the vehicle started with)."""
        self._t_s += dt_s
        q = self._pending
        q.append((self._t_s, a0, a1))
        due = self._t_s - self.sih.delay_xy_s + 1e-9
        while q and q[0][0] <= due:
            _, b0, b1 = q.popleft()
            self._held_xy = (b0, b1)
        if self._held_xy is None:
            h = self.thrust_acc_enu_m_s2
            self._held_xy = (float(h[0]), float(h[1]))
        return self._held_xy

    def true_accel_from_thrust(self, thrust_enu_m_s2: FloatArray) -> FloatArray:
        """What the commanded (estimated-frame) thrust acceleration does in the true frame:
        rotated by the heading error, less the tilt error, plus the hover-thrust error."""
        ax, ay = float(thrust_enu_m_s2[0]), float(thrust_enu_m_s2[1])
        e = self.tilt_error.value
        return np.array(
            [
                self._c * ax - self._s * ay - e[0],
                self._s * ax + self._c * ay - e[1],
                float(thrust_enu_m_s2[2]) + self.hover_bias_m_s2,
            ]
        )

    def step(self, ref: Reference, dist_enu_m_s2: FloatArray, dt_s: float, lim: Limits) -> None:
        p = self.sih
        self.tilt_error.step(dt_s)
        if ref.motors_off:
            self._pending.clear()
            self._held_xy = None
            self.cmd_acc_enu_m_s2 = np.array([0.0, 0.0, -G_M_S2])
            self.thrust_acc_enu_m_s2 = self.cmd_acc_enu_m_s2.copy()
            a = self.cmd_acc_enu_m_s2 - p.drag_per_s * self.vel_enu_m_s
            true_thrust = self.thrust_acc_enu_m_s2
            self.missed_acc_enu_m_s2 = (0.0, 0.0, 0.0)
        else:
            a_cmd = self._accel_setpoint(ref, dt_s, lim)
            self.cmd_acc_enu_m_s2 = np.array(a_cmd)
            if dt_s != self._alpha_dt:
                a_xy = 1.0 - math.exp(-dt_s / p.tau_xy_s)
                a_z = 1.0 - math.exp(-dt_s / p.tau_z_s)
                self._alpha, self._alpha_dt = np.array([a_xy, a_xy, a_z]), dt_s
                self._alpha_l = (a_xy, a_xy, a_z)
            c0, c1 = self._delayed_xy(a_cmd[0], a_cmd[1], dt_s) if p.delay_xy_s else a_cmd[:2]
            # per axis on floats, unrolled: the operations of the array form, bit for bit
            l0, l1, l2 = self._alpha_l
            h0, h1, h2 = self.thrust_acc_enu_m_s2.tolist()
            h0 = h0 + l0 * (c0 - h0)
            h1 = h1 + l1 * (c1 - h1)
            h2 = h2 + l2 * (a_cmd[2] - h2)
            self.thrust_acc_enu_m_s2 = np.array((h0, h1, h2))
            e0, e1 = self.tilt_error.value.tolist()
            c, s = self._c, self._s
            g0 = c * h0 - s * h1 - e0
            g1 = s * h0 + c * h1 - e1
            g2 = h2 + self.hover_bias_m_s2
            self.missed_acc_enu_m_s2 = (h0 - g0, h1 - g1, 0.0)
            d0, d1, d2 = np.asarray(dist_enu_m_s2, dtype=float).tolist()
            p0, p1, p2 = self.pos_enu_m.tolist()
            u0, u1, u2 = self.vel_enu_m_s.tolist()
            k = p.drag_per_s
            f0, f1, f2 = g0 + d0 - k * u0, g1 + d1 - k * u1, g2 + d2 - k * u2
            w0, w1, w2 = u0 + f0 * dt_s, u1 + f1 * dt_s, u2 + f2 * dt_s
            self.pos_enu_m = np.array(
                (
                    p0 + 0.5 * (u0 + w0) * dt_s,
                    p1 + 0.5 * (u1 + w1) * dt_s,
                    p2 + 0.5 * (u2 + w2) * dt_s,
                )
            )
            self.vel_enu_m_s = np.array((w0, w1, w2))
            self.acc_enu_m_s2 = np.array((f0, f1, f2))
            self.roll_rad, self.pitch_rad = attitude_from_thrust((g0, g1, g2), self.yaw_rad)  # type: ignore[arg-type]
            return
        v1 = self.vel_enu_m_s + a * dt_s
        self.pos_enu_m = self.pos_enu_m + 0.5 * (self.vel_enu_m_s + v1) * dt_s
        self.vel_enu_m_s = v1
        self.acc_enu_m_s2 = a
        self.roll_rad, self.pitch_rad = attitude_from_thrust(true_thrust, self.yaw_rad)
