"""Formation controllers (pure): Super-Twisting (STA) and PD, per axis, with output clamping.

Both take the follower's bearing error ``e`` and its rate ``ε`` (docs/design.md, signs verified
in closed loop) and return the acceleration command ``u`` [m/s²; ENU] that the autopilot tracks
(gravity compensated by the autopilot):

    STA:  s = ε + k0 e;   u = ν − k1 |s|^½ sign(s);   dν/dt = −k2 sign(s)
    PD:   u = −(k0 e + k1 ε)          (the paper prints +; that sign diverges)

Time is the sensor timestamp passed in, never a clock read. The integral state ν advances by the
time between successive updates, so irregular or dropped frames are handled exactly.

Each law is written once, on a batch of agents (rows ``(n, 3)``): the companion runs a batch of
one (``update``), ``fleet lab`` all its followers in one call (``update_batch``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class AxisGains:
    """Gains of one axis group. k2 is unused by PD."""

    k0: float
    k1: float
    k2: float = 0.0


@dataclass(frozen=True)
class Gains:
    """Per-axis-group gains: horizontal (x, y) and vertical (z)."""

    xy: AxisGains
    z: AxisGains

    def per_axis(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(k0, k1, k2) each as a length-3 array ordered x, y, z."""
        k0 = np.array([self.xy.k0, self.xy.k0, self.z.k0])
        k1 = np.array([self.xy.k1, self.xy.k1, self.z.k1])
        k2 = np.array([self.xy.k2, self.xy.k2, self.z.k2])
        return k0, k1, k2


@dataclass(frozen=True)
class Limits:
    """Setpoint clamps: acceleration norm [m/s²], tilt [deg] (horizontal ≤ g·tan(tilt)) and the
    leaders' velocity norm [m/s]."""

    accel_max_m_s2: float = 6.0
    tilt_max_deg: float = 35.0
    vel_max_m_s: float = 5.0

    @functools.cached_property
    def horizontal_max_m_s2(self) -> float:
        """The horizontal acceleration the tilt limit allows, ``g·tan(tilt_max)`` [m/s²]."""
        return GRAVITY_M_S2 * math.tan(math.radians(self.tilt_max_deg))


@dataclass(frozen=True)
class ControlOutput:
    """One controller step. ``accel_m_s2`` is what is sent; ``raw_m_s2`` before the clamp."""

    t_s: float
    accel_m_s2: FloatArray
    raw_m_s2: FloatArray
    saturated: bool
    s: FloatArray | None = None
    nu: FloatArray | None = None


@dataclass(frozen=True)
class BatchOutput:
    """One controller step of a batch of ``n`` agents (rows): ``accel_m_s2`` ``(n, 3)`` is what
    is sent, ``raw_m_s2`` before the clamp, ``saturated`` ``(n,)``. A row that was not
    ``active`` (or whose input was bad) has a zero command; ``ok`` says which rows ran the law
    (STA: ``s`` is NaN and ``nu`` unchanged on the others)."""

    t_s: float
    accel_m_s2: FloatArray
    raw_m_s2: FloatArray
    saturated: NDArray[np.bool_]
    ok: NDArray[np.bool_]
    s: FloatArray | None = None
    nu: FloatArray | None = None

    def row(self, k: int) -> ControlOutput:
        """Agent ``k``'s step as a ``ControlOutput`` (``s`` None where the law did not run)."""
        s = self.s[k] if self.s is not None and bool(self.ok[k]) else None
        nu = self.nu[k] if self.nu is not None else None
        return ControlOutput(
            self.t_s, self.accel_m_s2[k], self.raw_m_s2[k], bool(self.saturated[k]), s=s, nu=nu
        )


def clamp_accel(u: FloatArray, limits: Limits) -> tuple[FloatArray, bool]:
    """Clamp a commanded acceleration [m/s²; ENU]: horizontal part to ``g·tan(tilt_max)``, then
    the norm to ``accel_max``. Returns the clamped vector and whether a clamp was active.
    Non-finite input gives a zero command (and counts as clamped)."""
    u = np.asarray(u, dtype=float)
    if u.shape != (3,):
        return np.zeros(3), True
    out, active = clamp_accel_batch(u[None, :], limits)
    return out[0], bool(active[0])


def clamp_accel_batch(u: FloatArray, limits: Limits) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``clamp_accel`` on the rows of ``u`` ``(n, 3)``: the clamped rows (a new array) and which
    rows a clamp changed (a non-finite row is zero and counts as clamped)."""
    return _clamp_rows(np.array(u, dtype=float), limits)


_any = np.logical_or.reduce
_all = np.logical_and.reduce


def _clamp_rows(
    u: FloatArray, limits: Limits, finite: bool = False
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``clamp_accel_batch`` scaling ``u`` in place (``finite``: every row is known finite)."""
    bad = None
    if not finite:
        bad = ~_all(np.isfinite(u), axis=1)
        if _any(bad):
            u[bad] = 0.0
    h_max = limits.horizontal_max_m_s2
    h = np.hypot(u[:, 0], u[:, 1])
    tilt = h > h_max
    if _any(tilt):
        u[tilt, :2] *= (h_max / h[tilt])[:, None]
    a_max = limits.accel_max_m_s2
    nrm = np.sqrt(np.add.reduce(u * u, axis=1))
    big = nrm > a_max
    if _any(big):
        u[big] *= (a_max / nrm[big])[:, None]
    active = tilt | big
    return u, active if bad is None else active | bad


def clamp_velocity(v: FloatArray, limits: Limits) -> tuple[FloatArray, bool]:
    """Clamp a leader's velocity setpoint [m/s; ENU] to the norm ``vel_max_m_s``. Non-finite
    input gives zero (and counts as clamped)."""
    v = np.asarray(v, dtype=float)
    if v.shape != (3,) or not np.isfinite(v).all():
        return np.zeros(3), True
    n = float(np.linalg.norm(v))
    if n > limits.vel_max_m_s:
        return v * (limits.vel_max_m_s / n), True
    return v.copy(), False


class Controller(Protocol):
    """Contract of a formation controller of ``n_agents`` agents (one law, any batch size):
    ``update(t_s, e, eps)`` → ControlOutput for a single agent; ``update_batch(t_s, e, eps,
    active)`` on rows ``(n_agents, 3)``; ``with_agents(n)`` a fresh controller of the same law,
    gains and limits for ``n`` agents."""

    kind: str
    n_agents: int

    def update(self, t_s: float, e: FloatArray, eps: FloatArray) -> ControlOutput: ...

    def update_batch(
        self,
        t_s: float,
        e: FloatArray,
        eps: FloatArray,
        active: NDArray[np.bool_] | None = None,
    ) -> BatchOutput: ...

    def with_agents(self, n: int) -> Controller: ...

    def reset(self) -> None: ...


def _finite(x: FloatArray, y: FloatArray | None = None) -> bool:
    """Every element of ``x`` (and ``y``) is finite (a finite sum cannot hide an inf or a NaN;
    a sum that overflows says no, and the caller takes the path that checks row by row)."""
    total = float(np.add.reduce(x, axis=None))
    if y is not None:
        total += float(np.add.reduce(y, axis=None))
    return math.isfinite(total)


@functools.lru_cache(maxsize=64)
def _ones(n: int) -> NDArray[np.bool_]:
    """``n`` True, read-only (``BatchOutput.ok`` when every row ran the law)."""
    out = np.ones(n, dtype=bool)
    out.flags.writeable = False
    return out


def _all_rows(x: FloatArray) -> NDArray[np.bool_]:
    """Which rows of ``x`` ``(n, 3)`` are finite."""
    return np.asarray(_all(np.isfinite(x), axis=1), dtype=bool)


def _rows(e: FloatArray, eps: FloatArray, n: int) -> tuple[FloatArray, FloatArray]:
    """``e``, ``eps`` as float arrays of shape ``(n, 3)`` (ValueError otherwise)."""
    e = np.asarray(e, dtype=float)
    eps = np.asarray(eps, dtype=float)
    if e.shape != (n, 3) or eps.shape != (n, 3):
        raise ValueError(f"e and eps must have shape ({n}, 3), got {e.shape} and {eps.shape}")
    return e, eps


def _single(e: FloatArray, eps: FloatArray) -> tuple[FloatArray, FloatArray]:
    """One agent's ``e``, ``eps`` as rows ``(1, 3)``; shapes that do not broadcast to
    ``(3,)`` raise as numpy does, other non-(3,) shapes give a NaN row (a bad input)."""
    e = np.asarray(e, dtype=float)
    eps = np.asarray(eps, dtype=float)
    if e.shape != (3,) or eps.shape != (3,):
        np.broadcast_shapes(e.shape, eps.shape, (3,))  # raises on shape errors
        return np.full((1, 3), np.nan), np.full((1, 3), np.nan)
    return e[None, :], eps[None, :]


class _OneAgentUpdate:
    """``update`` (one agent) in terms of the batch law ``update_batch``: one way in for both
    controllers."""

    n_agents: int

    def update_batch(
        self,
        t_s: float,
        e: FloatArray,
        eps: FloatArray,
        active: NDArray[np.bool_] | None = None,
    ) -> BatchOutput:
        raise NotImplementedError

    def update(self, t_s: float, e: FloatArray, eps: FloatArray) -> ControlOutput:
        if self.n_agents != 1:
            raise ValueError(f"update is for one agent; this controller has {self.n_agents}")
        e2, eps2 = _single(e, eps)
        return self.update_batch(t_s, e2, eps2).row(0)


class STAController(_OneAgentUpdate):
    """The paper's bearing-only Super-Twisting controller (eq. 14), per axis, on a batch of
    ``n_agents`` agents (rows; the companion runs a batch of one, ``fleet lab`` all its
    followers in one call). Each agent has its own integral state ν and time of its last
    update; a row that is not active, or whose input is not finite, leaves both unchanged and
    gets a zero command."""

    kind = "sta"

    def __init__(self, gains: Gains, limits: Limits, n_agents: int = 1) -> None:
        self.gains = gains
        self.k0, self.k1, self.k2 = gains.per_axis()
        self._k = (self.k0.tolist(), self.k1.tolist(), self.k2.tolist())
        self.limits = limits
        self.n_agents = int(n_agents)
        self.reset()

    def with_agents(self, n: int) -> STAController:
        return STAController(self.gains, self.limits, n)

    def reset(self) -> None:
        self._nu = np.zeros((self.n_agents, 3))
        self._t_prev = np.full(self.n_agents, np.nan)  # NaN: no update yet

    @property
    def nu(self) -> FloatArray:
        """The integral state ν [m/s²; ENU] (a copy): ``(3,)`` for one agent, else ``(n, 3)``."""
        return self._nu[0].copy() if self.n_agents == 1 else self._nu.copy()

    def update_batch(
        self,
        t_s: float,
        e: FloatArray,
        eps: FloatArray,
        active: NDArray[np.bool_] | None = None,
    ) -> BatchOutput:
        e, eps = _rows(e, eps, self.n_agents)
        n = self.n_agents
        if n == 1 and active is None:
            one = self._update_one(t_s, e, eps)
            if one is not None:
                return one
        ok: NDArray[np.bool_] | None = None  # None: every row runs the law
        if active is None and math.isfinite(t_s) and _finite(e, eps):
            s = eps + self.k0 * e
        else:
            with np.errstate(invalid="ignore", over="ignore"):  # bad rows found, not warned
                s = eps + self.k0 * e
            ok = _all_rows(s) if math.isfinite(t_s) else np.zeros(n, dtype=bool)
            if active is not None:
                ok = ok & active
            if _all(ok):
                ok = None
        t_prev = self._t_prev
        # dν = −k2 sign(s) dt with dt since the agent's last update: none on its first, nor on
        # a time that does not advance; the time kept is the latest seen
        adv = t_prev < t_s  # NaN (no update yet): False
        if ok is not None:
            adv &= ok
        sg = np.sign(s)
        nu = self._nu
        if _any(adv):
            step = nu - self.k2 * sg * (t_s - t_prev)[:, None]
            nu = step if _all(adv) else np.where(adv[:, None], step, nu)
        raw = nu - self.k1 * np.sqrt(np.abs(s)) * sg
        new_t = np.fmax(t_prev, t_s)  # fmax(NaN, t) = t
        if ok is not None:
            raw = np.where(ok[:, None], raw, np.nan)
            s = np.where(ok[:, None], s, np.nan)
            new_t = np.where(ok, new_t, t_prev)
        nu.flags.writeable = False  # handed out (``BatchOutput.nu``): never written in place
        self._nu = nu
        self._t_prev = new_t
        # bad rows: NaN raw → zero, saturated
        u, sat = _clamp_rows(raw.copy(), self.limits, ok is None and _finite(raw))
        if active is not None and ok is not None:
            sat &= active  # an inactive row is not a saturated one
        if ok is None:
            ok = _ones(n)
        return BatchOutput(t_s, u, raw, sat, ok, s=s, nu=nu)

    def _update_one(self, t_s: float, e: FloatArray, eps: FloatArray) -> BatchOutput | None:
        """``update_batch`` for one agent with finite input and output, in scalar arithmetic
        (a companion's every frame): the array path's operations, element by element in the
        same order (numpy's ``sign`` gives +0.0 for ±0; the clamp's norm sums x², y², z² in
        that order; the horizontal norm is numpy's ``hypot``); None, with nothing changed,
        for anything else (the array path then handles it)."""
        if not math.isfinite(t_s):
            return None
        (e0, e1, e2), (p0, p1, p2) = e[0].tolist(), eps[0].tolist()
        if not math.isfinite(e0 + e1 + e2 + p0 + p1 + p2):
            return None  # a non-finite element, or a sum that overflows: the array path
        (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = self._k
        s0, s1, s2 = p0 + k00 * e0, p1 + k01 * e1, p2 + k02 * e2
        g0 = 1.0 if s0 > 0 else -1.0 if s0 < 0 else 0.0  # s finite (checked below): no NaN
        g1 = 1.0 if s1 > 0 else -1.0 if s1 < 0 else 0.0
        g2 = 1.0 if s2 > 0 else -1.0 if s2 < 0 else 0.0
        t_prev = self._t_prev
        nu = self._nu
        n0, n1, n2 = nu[0].tolist()
        tp = float(t_prev[0])
        adv = tp < t_s  # NaN (no update yet): False
        if adv:
            dt = t_s - tp
            n0, n1, n2 = n0 - k20 * g0 * dt, n1 - k21 * g1 * dt, n2 - k22 * g2 * dt
        r0 = n0 - k10 * math.sqrt(abs(s0)) * g0
        r1 = n1 - k11 * math.sqrt(abs(s1)) * g1
        r2 = n2 - k12 * math.sqrt(abs(s2)) * g2
        if not math.isfinite(s0 + s1 + s2 + r0 + r1 + r2):
            return None
        # the clamp (_clamp_rows on a finite row)
        lim = self.limits
        u0, u1, u2 = r0, r1, r2
        h_max = lim.horizontal_max_m_s2
        h = float(np.hypot(u0, u1))
        tilt = h > h_max
        if tilt:
            f = h_max / h
            u0, u1 = u0 * f, u1 * f
        a_max = lim.accel_max_m_s2
        nrm = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        big = nrm > a_max
        if big:
            f = a_max / nrm
            u0, u1, u2 = u0 * f, u1 * f, u2 * f
        if adv:
            nu = np.array([[n0, n1, n2]])
        nu.flags.writeable = False  # handed out (``BatchOutput.nu``): never written in place
        self._nu = nu
        self._t_prev = np.fmax(t_prev, t_s)  # fmax(NaN, t) = t
        return BatchOutput(
            t_s,
            np.array([[u0, u1, u2]]),
            np.array([[r0, r1, r2]]),
            np.array([tilt or big]),
            _ones(1),
            s=np.array([[s0, s1, s2]]),
            nu=nu,
        )


class PDController(_OneAgentUpdate):
    """Bearing-only PD: ``u = −(k0 e + k1 ε)``, per axis, on a batch of ``n_agents`` agents.
    ``paper_sign=True`` uses the paper's printed ``u = +(k0 e + k1 ε)``, kept only to
    demonstrate that it diverges."""

    kind = "pd"

    def __init__(
        self, gains: Gains, limits: Limits, paper_sign: bool = False, n_agents: int = 1
    ) -> None:
        self.gains = gains
        self.k0, self.k1, _ = gains.per_axis()
        self.limits = limits
        self.paper_sign = paper_sign
        self.sign = 1.0 if paper_sign else -1.0
        self.n_agents = int(n_agents)

    def with_agents(self, n: int) -> PDController:
        return PDController(self.gains, self.limits, self.paper_sign, n)

    def reset(self) -> None:
        pass

    def update_batch(
        self,
        t_s: float,
        e: FloatArray,
        eps: FloatArray,
        active: NDArray[np.bool_] | None = None,
    ) -> BatchOutput:
        e, eps = _rows(e, eps, self.n_agents)
        if _finite(e, eps):
            raw = self.sign * (self.k0 * e + self.k1 * eps)
            ok = _ones(self.n_agents)
            clean = True
        else:
            with np.errstate(invalid="ignore", over="ignore"):  # bad rows found, not warned
                raw = self.sign * (self.k0 * e + self.k1 * eps)
            ok = _all_rows(raw)
            clean = False
        if active is not None and not _all(active):
            ok = ok & active
            raw = np.where(active[:, None], raw, 0.0)
        # non-finite rows: zero, saturated
        u, sat = _clamp_rows(raw.copy(), self.limits, clean and _finite(raw))
        return BatchOutput(t_s, u, raw, sat, ok)


def make_controller(kind: str, gains: Gains, limits: Limits) -> Controller:
    """The controller of ``kind`` (sta | pd) with these gains and limits."""
    if kind == "sta":
        return STAController(gains, limits)
    if kind == "pd":
        return PDController(gains, limits)
    raise ValueError(f"unknown controller kind {kind!r} (sta, pd)")
