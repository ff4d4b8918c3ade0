"""Bearing-rate estimators (pure, one per neighbour, driven by sensor timestamps).

Contract (``RateEstimator``): ``update(t_s, g)`` takes a unit bearing measured at sensor time
``t_s`` and returns False (leaving the state unchanged) for a sample that is out of order,
duplicated or not finite; ``bearing``/``rate`` give the current estimates [1, 1/s], ``t_s`` the
time of the last accepted sample. Samples may come at irregular times and may be missing.

Implementations:
- ``FiniteDifference``: backward difference of successive samples (exact for noiseless data at
  the sample rate; amplifies noise).
- ``LevantDifferentiator``: first-order robust exact differentiator (Levant 1998/2003), per
  axis, integrated with bounded sub-steps over each sample interval; good with fast sampling.
- ``KalmanRate``: constant-rate Kalman filter per axis, bearing renormalised and rate kept in
  the tangent plane.
- ``InputKalman``: the input-aware filter: the follower's own commanded acceleration, passed
  through a first-order model of the autopilot's lag, is a known input of the bearing's second
  derivative (``g̈ = −P_g a_i / d + …``, with a prior distance ``d``), and a slowly varying
  acceleration term absorbs the rest (the neighbour's acceleration, disturbances, a hover-thrust
  error). Best at camera rates with noise.

Known input (every estimator has it; only ``InputKalman`` uses it): ``known_input(t_s, a)``
tells the estimator that the follower commands acceleration ``a`` [m/s²; ENU] from sensor time
``t_s`` on (held until the next one). Times must not decrease; a command at the same time
replaces the previous one.

Batches (``RateEstimators``): a follower's neighbours, or all followers' edges in ``fleet lab``,
as one object with array state (``bearings``/``rates`` ``(n, 3)``, ``times`` ``(n,)``, NaN
before the first sample) and ``update_many``/``known_input_many``. ``FiniteDifference`` is
written on a batch (one estimator is a batch of one); the other kinds are batched as a list of
single estimators (``EstimatorList``). ``estimator_batch`` builds the batch of a factory.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from formation.errors import ConfigError

FloatArray = NDArray[np.float64]


class RateEstimator(Protocol):
    @property
    def bearing(self) -> FloatArray: ...

    @property
    def rate(self) -> FloatArray: ...

    @property
    def t_s(self) -> float | None: ...

    def update(self, t_s: float, g: FloatArray) -> bool: ...

    def known_input(self, t_s: float, accel_m_s2: FloatArray) -> bool: ...

    def reset(self) -> None: ...


_all = np.logical_and.reduce


class RateEstimators(Protocol):
    """A batch of ``n`` estimators (edges), each as ``RateEstimator`` describes one;
    ``uses_input``: whether ``known_input_many`` does anything."""

    n: int
    uses_input: bool

    @property
    def bearings(self) -> FloatArray: ...

    @property
    def rates(self) -> FloatArray: ...

    @property
    def times(self) -> FloatArray: ...

    def update_many(
        self, t_s: float, g: FloatArray, idx: NDArray[np.intp] | None = None
    ) -> NDArray[np.bool_]: ...

    def known_input_many(self, t_s: float, accel_m_s2: FloatArray) -> None: ...

    def edge(self, i: int) -> RateEstimator: ...

    def reset(self) -> None: ...


class _NoInput:
    """For estimators that do not use the follower's own acceleration."""

    uses_input = False

    def known_input(self, t_s: float, accel_m_s2: FloatArray) -> bool:
        return True

    def known_input_many(self, t_s: float, accel_m_s2: FloatArray) -> None:
        pass


def _valid(t_s: float, g: FloatArray, t_prev: float | None) -> bool:
    if not math.isfinite(t_s) or g.shape != (3,):
        return False
    x, y, z = g.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return False
    return t_prev is None or t_s > t_prev


def _tangent(g: FloatArray, v: FloatArray) -> FloatArray:
    return np.asarray(v - g * float(g @ v), dtype=float)


class FiniteDifference(_NoInput):
    """``ġ_k ≈ (g_k − g_{k−1}) / (t_k − t_{k−1})``; zero rate until two samples arrived.

    ``max_gap_s``: a gap longer than this restarts the difference (a rate across a long dropout
    would be a stale average). A batch of ``n`` edges (``RateEstimators``); with ``n = 1`` it
    is also one ``RateEstimator`` (``update``, ``bearing``, ``rate``, ``t_s``)."""

    def __init__(self, max_gap_s: float = 0.5, n: int = 1) -> None:
        if not max_gap_s > 0 or not math.isfinite(max_gap_s):
            raise ConfigError(
                "estimator", f"fd max_gap_s must be a finite number > 0, got {max_gap_s!r}"
            )
        self.max_gap_s = max_gap_s
        self.n = int(n)
        self.reset()

    def reset(self) -> None:
        # never written in place: a row handed out (``bearing``, ``edge(i).rate``) stays valid
        self._g = np.zeros((self.n, 3))
        self._rate = np.zeros((self.n, 3))
        self._t = np.full(self.n, np.nan)

    @property
    def bearings(self) -> FloatArray:
        return self._g

    @property
    def rates(self) -> FloatArray:
        return self._rate

    @property
    def times(self) -> FloatArray:
        return self._t

    def edge(self, i: int) -> RateEstimator:
        return _EdgeView(self, i)

    def update_many(
        self, t_s: float, g: FloatArray, idx: NDArray[np.intp] | None = None
    ) -> NDArray[np.bool_]:
        """Samples ``g`` ``(k, 3)`` of edges ``idx`` (distinct; None: all ``n`` in order), all
        measured at ``t_s``. Returns which were accepted (finite, newer than the edge's last)."""
        g = np.asarray(g, dtype=float)
        if idx is not None:
            idx = np.asarray(idx, dtype=np.intp)
            if len(set(idx.tolist())) != len(idx):
                raise ValueError("update_many: an edge appears twice")
        t_prev = self._t if idx is None else self._t[idx]
        if g.shape != (len(t_prev), 3):
            raise ValueError(f"g must have shape ({len(t_prev)}, 3), got {g.shape}")
        ok = _all(np.isfinite(g), axis=1) & ~(t_prev >= t_s)  # NaN (no sample yet): newer
        if not math.isfinite(t_s):
            ok[:] = False
        every = bool(_all(ok))
        gap = t_s - t_prev
        near = (gap <= self.max_gap_s)[:, None]  # NaN: False
        g_prev = self._g if idx is None else self._g[idx]
        if every:  # finite samples, gaps > 0 or NaN: nothing to warn about
            rate = np.where(near, (g - g_prev) / gap[:, None], 0.0)
        else:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                rate = np.where(near, (g - g_prev) / gap[:, None], 0.0)
        if idx is None and every:
            self._g, self._rate, self._t = g.copy(), rate, np.full(self.n, float(t_s))
            return ok
        rows = (np.arange(self.n) if idx is None else np.asarray(idx))[ok]
        g_new, r_new, t_new = self._g.copy(), self._rate.copy(), self._t.copy()
        g_new[rows] = g[ok]
        r_new[rows] = rate[ok]
        t_new[rows] = t_s
        self._g, self._rate, self._t = g_new, r_new, t_new
        return ok

    # one estimator (a batch of one)
    @property
    def bearing(self) -> FloatArray:
        return self._g[0]

    @property
    def rate(self) -> FloatArray:
        return self._rate[0]

    @property
    def t_s(self) -> float | None:
        t = float(self._t[0])
        return None if math.isnan(t) else t

    def update(self, t_s: float, g: FloatArray) -> bool:
        if self.n != 1:
            raise ValueError(f"update is for one edge; this batch has {self.n}")
        g = np.asarray(g, dtype=float)
        if g.shape != (3,):
            return False
        return bool(self.update_many(t_s, g[None, :])[0])


class _EdgeView:
    """Edge ``i`` of a batch as one ``RateEstimator`` (reads and updates go to the batch)."""

    def __init__(self, batch: RateEstimators, i: int) -> None:
        self._batch = batch
        self._i = i

    @property
    def bearing(self) -> FloatArray:
        return self._batch.bearings[self._i]

    @property
    def rate(self) -> FloatArray:
        return self._batch.rates[self._i]

    @property
    def t_s(self) -> float | None:
        t = float(self._batch.times[self._i])
        return None if math.isnan(t) else t

    def update(self, t_s: float, g: FloatArray) -> bool:
        g = np.asarray(g, dtype=float)
        if g.shape != (3,):
            return False
        idx = np.array([self._i], dtype=np.intp)
        return bool(self._batch.update_many(t_s, g[None, :], idx)[0])

    def known_input(self, t_s: float, accel_m_s2: FloatArray) -> bool:
        if isinstance(self._batch, _NoInput):  # the batched kinds (fd) use no input
            return True
        raise NotImplementedError("a batch with inputs takes them for all its edges")

    def reset(self) -> None:
        raise NotImplementedError("reset the batch, not one edge")


class EstimatorList:
    """A batch of single estimators (the kinds not written on batches), one per edge, made by
    ``makers`` (``reset`` makes them again)."""

    def __init__(self, makers: Sequence[Callable[[], RateEstimator]]) -> None:
        self._makers = list(makers)
        self.n = len(self._makers)
        self.reset()

    def reset(self) -> None:
        self.items = [make() for make in self._makers]
        self.uses_input = not all(isinstance(e, _NoInput) for e in self.items)
        # InputKalman keeps its estimates as floats: the rows are built from them directly
        self._floats = all(isinstance(e, InputKalman) for e in self.items)

    @property
    def bearings(self) -> FloatArray:
        if self._floats:
            rows = [e.estimate()[0] for e in self.items]  # type: ignore[attr-defined]
            return np.array(rows, dtype=float).reshape(self.n, 3)
        return np.array([e.bearing for e in self.items], dtype=float).reshape(self.n, 3)

    @property
    def rates(self) -> FloatArray:
        if self._floats:
            rows = [e.estimate()[1] for e in self.items]  # type: ignore[attr-defined]
            return np.array(rows, dtype=float).reshape(self.n, 3)
        return np.array([e.rate for e in self.items], dtype=float).reshape(self.n, 3)

    @property
    def times(self) -> FloatArray:
        return np.array([math.nan if e.t_s is None else e.t_s for e in self.items], dtype=float)

    def edge(self, i: int) -> RateEstimator:
        return self.items[i]

    def update_many(
        self, t_s: float, g: FloatArray, idx: NDArray[np.intp] | None = None
    ) -> NDArray[np.bool_]:
        rows = range(self.n) if idx is None else [int(i) for i in idx]
        g = np.asarray(g, dtype=float)
        if g.shape != (len(rows), 3):
            raise ValueError(f"g must have shape ({len(rows)}, 3), got {g.shape}")
        items = self.items
        gl = g.tolist()  # rows of floats (the same values; cheaper to take apart than arrays)
        return np.array([items[i].update(t_s, gi) for i, gi in zip(rows, gl, strict=True)], bool)

    def known_input_many(self, t_s: float, accel_m_s2: FloatArray) -> None:
        """Edge ``i``'s follower commands ``accel_m_s2[i]`` from ``t_s`` on."""
        rows = accel_m_s2.tolist() if isinstance(accel_m_s2, np.ndarray) else accel_m_s2
        for est, a in zip(self.items, rows, strict=True):
            est.known_input(t_s, a)


class LevantDifferentiator(_NoInput):
    """Robust exact differentiator, per axis:

        ż0 = −λ1 L^½ |z0 − f|^½ sign(z0 − f) + z1,    ż1 = −λ0 L sign(z0 − f)

    with ``L`` a bound on |f̈| [1/s²] and (λ0, λ1) = (1.1, 1.5). Between samples the measurement
    is held and the equations are integrated with sub-steps of at most ``max_step_s``."""

    def __init__(
        self, lipschitz: float = 2.0, lam0: float = 1.1, lam1: float = 1.5, max_step_s: float = 1e-3
    ) -> None:
        if lipschitz <= 0 or lam0 <= 0 or lam1 <= 0 or max_step_s <= 0:
            raise ConfigError(
                "estimator",
                f"levant parameters must be > 0, got lipschitz={lipschitz!r}, lam0={lam0!r}, "
                f"lam1={lam1!r}, max_step_s={max_step_s!r}",
            )
        self.L = lipschitz
        self.lam0 = lam0
        self.lam1 = lam1
        self.max_step_s = max_step_s
        self.reset()

    def reset(self) -> None:
        self._z0 = np.zeros(3)
        self._z1 = np.zeros(3)
        self._t: float | None = None

    @property
    def bearing(self) -> FloatArray:
        n = float(np.linalg.norm(self._z0))
        return self._z0 / n if n > 0 else self._z0

    @property
    def rate(self) -> FloatArray:
        return _tangent(self.bearing, self._z1)

    @property
    def t_s(self) -> float | None:
        return self._t

    def update(self, t_s: float, g: FloatArray) -> bool:
        g = np.asarray(g, dtype=float)
        if not _valid(t_s, g, self._t):
            return False
        if self._t is None:
            self._z0 = g.copy()
            self._z1 = np.zeros(3)
        else:
            dt = t_s - self._t
            n = max(1, int(math.ceil(dt / self.max_step_s)))
            h = dt / n
            sq = math.sqrt(self.L)
            for _ in range(n):
                d = self._z0 - g
                sgn = np.sign(d)
                self._z0 = self._z0 + h * (-self.lam1 * sq * np.sqrt(np.abs(d)) * sgn + self._z1)
                self._z1 = self._z1 + h * (-self.lam0 * self.L * sgn)
        self._t = t_s
        return True


class KalmanRate(_NoInput):
    """Constant-rate Kalman filter on each bearing component: state (g, ġ), white
    rate-acceleration process noise ``q`` [1/s³ spectral density], measurement noise
    ``sigma`` [rad] (bearing components). Irregular sample intervals enter the transition."""

    def __init__(self, q: float = 0.05, sigma: float = 0.0035) -> None:
        if q <= 0 or sigma <= 0:
            raise ConfigError(
                "estimator", f"kalman q and sigma must be > 0, got q={q!r}, sigma={sigma!r}"
            )
        self.q = q
        self.r = sigma * sigma
        self.reset()

    def reset(self) -> None:
        self._x = np.zeros((3, 2))  # per axis: [g, gdot]
        self._p = np.array([np.eye(2) for _ in range(3)])
        self._t: float | None = None

    @property
    def bearing(self) -> FloatArray:
        g = self._x[:, 0]
        n = float(np.linalg.norm(g))
        return g / n if n > 0 else g

    @property
    def rate(self) -> FloatArray:
        return _tangent(self.bearing, self._x[:, 1])

    @property
    def t_s(self) -> float | None:
        return self._t

    def update(self, t_s: float, g: FloatArray) -> bool:
        g = np.asarray(g, dtype=float)
        if not _valid(t_s, g, self._t):
            return False
        if self._t is None:
            self._x[:, 0] = g
            self._x[:, 1] = 0.0
            self._p[:] = np.array([[self.r, 0.0], [0.0, 1.0]])
            self._t = t_s
            return True
        dt = t_s - self._t
        f = np.array([[1.0, dt], [0.0, 1.0]])
        qm = self.q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        x = self._x @ f.T
        p = f @ self._p @ f.T + qm  # broadcast over axes
        s = p[:, 0, 0] + self.r
        k = p[:, :, 0] / s[:, None]
        innov = g - x[:, 0]
        x = x + k * innov[:, None]
        p = p - k[:, :, None] * p[:, 0, :][:, None, :]
        # renormalise the bearing and keep the rate tangent
        gn = x[:, 0] / max(float(np.linalg.norm(x[:, 0])), 1e-12)
        x[:, 0] = gn
        x[:, 1] = _tangent(gn, x[:, 1])
        self._x = x
        self._p = p
        self._t = t_s
        return True


class InputKalman:
    """Input-aware Kalman filter of one neighbour's bearing (state per axis: g, ġ, β).

    Model (ENU, per axis, one shared covariance since every axis sees the same times)::

        g̈ = −ρ P_g â_i(t) + β + w,      β̇ = w_β,      ρ = 1 / distance_m

    ``â_i`` is the follower's own acceleration as the autopilot achieves it: its commanded
    acceleration (``known_input``) through a first-order lag ``tau_s``, less the linear drag
    ``drag_per_s`` of the velocity those commands gave (so a steady command that holds off a
    constant disturbance is not mistaken for motion), integrated exactly over
    each held command between samples (so irregular frames, dropouts and commands that change
    between two frames are handled exactly; ``input_delay_s`` shifts the commands later, for a
    pipeline whose setpoints take effect after the frame's sensor time). ``β`` is a slowly
    varying bearing acceleration: the neighbour's own acceleration, disturbances and a
    hover-thrust error, which the known input cannot explain. ``w`` (density ``q`` [1/s³]) and
    ``w_β`` (density ``q_bias`` [1/s⁵]) are white; ``sigma`` [rad] is the measurement noise of a
    bearing component. With ``q_jerk > 0`` β has a rate of its own (a fourth state ``β̇``,
    driven by white noise of density ``q_jerk`` [1/s⁷]; ``β̇ = w_β`` becomes ``β̇ = j + w_β``,
    ``j̇ = w_j``): a neighbour whose acceleration keeps changing (a leader's wobble) is followed
    with less lag at the same noise; ``q_jerk = 0`` is the three-state filter exactly. Without
    a distance (``distance_m=None``) the input is not used and the filter is a
    constant-acceleration (or constant-jerk) one. The bearing is renormalised and ġ, β kept in its
    tangent plane after each update; a gap longer than ``max_gap_s`` restarts the filter.

    Written in scalar arithmetic (one call per neighbour and frame is the hot path of the
    companion and of ``fleet lab``/``fleet tune``)."""

    def __init__(
        self,
        q: float = 0.002,
        q_bias: float = 0.01,
        sigma: float = 0.0035,
        tau_s: float = 0.0,
        drag_per_s: float = 0.0,
        distance_m: float | None = None,
        input_delay_s: float = 0.0,
        max_gap_s: float = 1.0,
        lead_s: float = 0.0,
        q_jerk: float = 0.0,
    ) -> None:
        checks = (
            ("q", q, q > 0),
            ("q_bias", q_bias, q_bias >= 0),
            ("sigma", sigma, sigma > 0),
            ("tau_s", tau_s, tau_s >= 0),
            ("drag_per_s", drag_per_s, drag_per_s >= 0),
            ("distance_m", distance_m, distance_m is None or distance_m > 0),
            ("input_delay_s", input_delay_s, input_delay_s >= 0),
            ("max_gap_s", max_gap_s, max_gap_s > 0),
            ("lead_s", lead_s, lead_s >= 0),
            ("q_jerk", q_jerk, q_jerk >= 0),
        )
        bad = [
            f"{k}={v!r}"
            for k, v, ok in checks
            if not ok or (v is not None and not math.isfinite(v))
        ]
        if bad:
            raise ConfigError(
                "estimator",
                "input_kalman needs q, sigma, max_gap_s, distance_m > 0 and q_bias, q_jerk, "
                f"tau_s, drag_per_s, input_delay_s, lead_s >= 0 (all finite), got {', '.join(bad)}",
            )
        self.q = float(q)
        self.q_bias = float(q_bias)
        self.r = float(sigma) ** 2
        self.tau_s = float(tau_s)
        self.drag_per_s = float(drag_per_s)
        self.distance_m = distance_m
        self.rho = 0.0 if distance_m is None else 1.0 / float(distance_m)
        self.input_delay_s = float(input_delay_s)
        self.max_gap_s = float(max_gap_s)
        self.lead_s = float(lead_s)
        self.q_jerk = float(q_jerk)
        # (effective time, ax, ay, az), ascending; the first entry is in effect at self._t
        self._inputs: list[tuple[float, float, float, float]] = []
        self.reset()

    def reset(self) -> None:
        self._g = [0.0, 0.0, 0.0]
        self._r = [0.0, 0.0, 0.0]  # ġ
        self._b = [0.0, 0.0, 0.0]  # β
        self._j = [0.0, 0.0, 0.0]  # β̇ (q_jerk > 0 only)
        self._p: tuple[float, ...] = (0.0,) * 6  # p00, p01, p02, p11, p12, p22
        # q_jerk > 0: the 4 × 4 covariance of (g, ġ, β, β̇), upper triangle row by row
        self._p4: tuple[float, ...] = (0.0,) * 10
        self._a = (0.0, 0.0, 0.0)  # modelled achieved acceleration at self._t
        self._vu: Sequence[float] = (0.0, 0.0, 0.0)  # the velocity the commands explain, at self._t
        self._t: float | None = None
        self._ahead_key: object = None
        self._ahead_val: tuple[list[float], list[float]] = ([], [])

    @property
    def bearing(self) -> FloatArray:
        """The bearing estimate (at the last sample time + ``lead_s``)."""
        return np.array(self._ahead()[0] if self.lead_s > 0 else self._g)

    @property
    def rate(self) -> FloatArray:
        """The bearing-rate estimate [1/s] (at the last sample time + ``lead_s``)."""
        return np.array(self._ahead()[1] if self.lead_s > 0 else self._r)

    def estimate(self) -> tuple[Sequence[float], Sequence[float]]:
        """(``bearing``, ``rate``) as floats (read only)."""
        return self._ahead() if self.lead_s > 0 else (self._g, self._r)

    def _ahead(self) -> tuple[list[float], list[float]]:
        """``_predicted``, computed once per change of state or input."""
        key = (self._t, len(self._inputs), self._inputs[-1] if self._inputs else None)
        if self._ahead_key != key:
            self._ahead_key = key
            self._ahead_val = self._predicted()
        return self._ahead_val

    @property
    def accel(self) -> FloatArray:
        """The slowly varying bearing acceleration β [1/s²] (what the input does not explain)."""
        return np.array(self._b)

    @property
    def t_s(self) -> float | None:
        return self._t

    def known_input(self, t_s: float, accel_m_s2: FloatArray) -> bool:
        try:
            ax, ay, az = (float(c) for c in accel_m_s2)
        except (TypeError, ValueError):
            return False
        if not (math.isfinite(t_s) and math.isfinite(ax + ay + az)):
            return False
        te = t_s + self.input_delay_s
        inputs = self._inputs
        if inputs and te < inputs[-1][0]:
            return False
        if inputs and te == inputs[-1][0]:
            inputs[-1] = (te, ax, ay, az)
        else:
            inputs.append((te, ax, ay, az))
        return True

    def _command_at(self, t_s: float) -> tuple[float, float, float]:
        u = (0.0, 0.0, 0.0)
        for tc, ux, uy, uz in self._inputs:
            if tc > t_s:
                break
            u = (ux, uy, uz)
        return u

    def _integrate(self, t0: float, t1: float) -> _Motion:
        """The own motion the commands explain over [t0, t1], from the modelled state at t0:
        ``dp`` = ∫ (v_u(t) − v_u(t0)) dt [m] and ``dv`` = v_u(t1) − v_u(t0) [m/s], where
        ``a`` follows the commands through the lag and ``v̇_u = a − drag·v_u``; also the
        modelled acceleration and v_u at t1 and the index of the first command not yet in
        effect. Exact for commands held between their times.

        A pure function of (t0, t1, the commands, the modelled state, tau, drag): every
        neighbour of a follower has the same commands and state, so it is computed once per
        frame and looked up (by the arguments' bit patterns) for the others."""
        args = (t0, t1, self.tau_s, self.drag_per_s, *self._a, *self._vu)
        for c in self._inputs:
            args += c
        key = _pack(len(args), args)
        hit = _MOTION.get(key)
        if hit is None:
            hit = _remember(
                _MOTION,
                key,
                _integrate(self._inputs, self._a, self._vu, t0, t1, self.tau_s, self.drag_per_s),
            )
        return hit

    def _input_effect(self, t0: float, t1: float) -> tuple[Sequence[float], Sequence[float]]:
        """``_integrate``, advancing the modelled state to t1 and forgetting the commands
        that can no longer matter."""
        dp, dv, self._a, self._vu, k = self._integrate(t0, t1)
        if k > 1:
            del self._inputs[: k - 1]
        return dp, dv

    def _predicted(self) -> tuple[list[float], list[float]]:
        """(bearing, rate) ``lead_s`` after the last sample: constant β plus the effect of the
        commands already given (what the autopilot's lag has not yet delivered)."""
        g, r, b = self._g, self._r, self._b
        lead = self.lead_s
        if lead <= 0 or self._t is None:
            return g, r
        (dp0, dp1, dp2), (dv0, dv1, dv2), _, _, _ = self._integrate(self._t, self._t + lead)
        rho = self.rho
        # per component as written once for c in 0..2 (unrolled: the same operations)
        g0, g1, g2 = g
        r0, r1, r2 = r
        b0, b1, b2 = b
        gd = g0 * dp0 + g1 * dp1 + g2 * dp2
        gv = g0 * dv0 + g1 * dv1 + g2 * dv2
        h2 = 0.5 * lead * lead
        x0 = g0 + lead * r0 + h2 * b0 - rho * (dp0 - g0 * gd)
        x1 = g1 + lead * r1 + h2 * b1 - rho * (dp1 - g1 * gd)
        x2 = g2 + lead * r2 + h2 * b2 - rho * (dp2 - g2 * gd)
        y0 = r0 + lead * b0 - rho * (dv0 - g0 * gv)
        y1 = r1 + lead * b1 - rho * (dv1 - g1 * gv)
        y2 = r2 + lead * b2 - rho * (dv2 - g2 * gv)
        if self.q_jerk > 0:
            (j0, j1, j2), h3 = self._j, lead * h2 / 3.0
            x0, x1, x2 = x0 + h3 * j0, x1 + h3 * j1, x2 + h3 * j2
            y0, y1, y2 = y0 + h2 * j0, y1 + h2 * j1, y2 + h2 * j2
        n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) or 1.0
        x0, x1, x2 = x0 / n, x1 / n, x2 / n
        dr = x0 * y0 + x1 * y1 + x2 * y2
        return [x0, x1, x2], [y0 - x0 * dr, y1 - x1 * dr, y2 - x2 * dr]

    def update(self, t_s: float, g: FloatArray) -> bool:
        try:
            gx, gy, gz = (float(c) for c in g)
        except (TypeError, ValueError):
            return False
        if not (math.isfinite(t_s) and math.isfinite(gx + gy + gz)):
            return False
        if self._t is not None and not t_s > self._t:
            return False
        if self._t is None or t_s - self._t > self.max_gap_s:
            n = math.sqrt(gx * gx + gy * gy + gz * gz) or 1.0
            self._g = [gx / n, gy / n, gz / n]
            self._r = [0.0, 0.0, 0.0]
            self._b = [0.0, 0.0, 0.0]
            self._j = [0.0, 0.0, 0.0]
            self._p = (self.r, 0.0, 0.0, 0.25, 0.0, 0.01)
            self._p4 = (self.r, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.01, 0.0, 0.01)
            self._a = self._command_at(t_s)  # the lag state is unknown: assume settled
            self._vu = [0.0, 0.0, 0.0]  # the rate state holds the velocity from here on
            self._input_effect(t_s, t_s)  # forget the commands before t_s
            self._t = t_s
            return True
        h = t_s - self._t
        (dp0, dp1, dp2), (dv0, dv1, dv2) = self._input_effect(self._t, t_s)
        # per component as written once for c in 0..2 (unrolled: the same operations)
        g0, g1, g2 = self._g
        r0, r1, r2 = self._r
        b0, b1, b2 = self._b
        h2 = 0.5 * h * h
        rho = self.rho
        if rho:  # the known input, through the tangent projector of the current bearing
            gd = g0 * dp0 + g1 * dp1 + g2 * dp2
            gv = g0 * dv0 + g1 * dv1 + g2 * dv2
            ip0, ip1, ip2 = rho * (dp0 - g0 * gd), rho * (dp1 - g1 * gd), rho * (dp2 - g2 * gd)
            iv0, iv1, iv2 = rho * (dv0 - g0 * gv), rho * (dv1 - g1 * gv), rho * (dv2 - g2 * gv)
        else:
            ip0 = ip1 = ip2 = iv0 = iv1 = iv2 = 0.0
        gp0 = g0 + h * r0 + h2 * b0 - ip0
        gp1 = g1 + h * r1 + h2 * b1 - ip1
        gp2 = g2 + h * r2 + h2 * b2 - ip2
        rp0 = r0 + h * b0 - iv0
        rp1 = r1 + h * b1 - iv1
        rp2 = r2 + h * b2 - iv2
        if self.q_jerk > 0:
            self._correct_jerk(h, (gx, gy, gz), (gp0, gp1, gp2), (rp0, rp1, rp2))
            self._t = t_s
            return True
        key = _pack(10, (*self._p, h, self.q, self.q_bias, self.r))
        cov = _COV3.get(key)
        if cov is None:
            cov = _remember(_COV3, key, _cov3(self._p, h, self.q, self.q_bias, self.r))
        self._p, (k0, k1, k2) = cov
        i0, i1, i2 = gx - gp0, gy - gp1, gz - gp2  # the innovation
        n0, n1, n2 = gp0 + k0 * i0, gp1 + k0 * i1, gp2 + k0 * i2
        n = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) or 1.0
        n0, n1, n2 = n0 / n, n1 / n, n2 / n
        x0, x1, x2 = rp0 + k1 * i0, rp1 + k1 * i1, rp2 + k1 * i2
        y0, y1, y2 = b0 + k2 * i0, b1 + k2 * i1, b2 + k2 * i2
        dr = n0 * x0 + n1 * x1 + n2 * x2
        db = n0 * y0 + n1 * y1 + n2 * y2
        self._g = [n0, n1, n2]
        self._r = [x0 - n0 * dr, x1 - n1 * dr, x2 - n2 * dr]
        self._b = [y0 - n0 * db, y1 - n1 * db, y2 - n2 * db]
        self._t = t_s
        return True

    def _correct_jerk(self, h: float, meas: _Vec3, gp: _Vec3, rp: _Vec3) -> None:
        """The update of the four-state filter (``q_jerk > 0``) over ``h``: ``gp``, ``rp`` are
        the predicted bearing and rate without β̇'s part, which is added here."""
        j0, j1, j2 = self._j
        b0, b1, b2 = self._b
        h2 = 0.5 * h * h
        h3 = h * h2 / 3.0
        # per component as written once for c in 0..2 (unrolled: the same operations)
        g0, g1, g2 = gp[0] + h3 * j0, gp[1] + h3 * j1, gp[2] + h3 * j2
        r0, r1, r2 = rp[0] + h2 * j0, rp[1] + h2 * j1, rp[2] + h2 * j2
        c0, c1, c2 = b0 + h * j0, b1 + h * j1, b2 + h * j2
        key = _pack(15, (*self._p4, h, self.q, self.q_bias, self.q_jerk, self.r))
        cov = _COV4.get(key)
        if cov is None:
            cov4 = _cov4(self._p4, h, self.q, self.q_bias, self.q_jerk, self.r)
            cov = _remember(_COV4, key, cov4)
        self._p4, (k0, k1, k2, k3) = cov
        i0, i1, i2 = meas[0] - g0, meas[1] - g1, meas[2] - g2  # the innovation
        n0, n1, n2 = g0 + k0 * i0, g1 + k0 * i1, g2 + k0 * i2
        n = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) or 1.0
        n0, n1, n2 = n0 / n, n1 / n, n2 / n
        # rate, β and β̇ corrected, each kept in the tangent plane of the new bearing
        x0, x1, x2 = r0 + k1 * i0, r1 + k1 * i1, r2 + k1 * i2
        d = n0 * x0 + n1 * x1 + n2 * x2
        self._r = [x0 - n0 * d, x1 - n1 * d, x2 - n2 * d]
        x0, x1, x2 = c0 + k2 * i0, c1 + k2 * i1, c2 + k2 * i2
        d = n0 * x0 + n1 * x1 + n2 * x2
        self._b = [x0 - n0 * d, x1 - n1 * d, x2 - n2 * d]
        x0, x1, x2 = j0 + k3 * i0, j1 + k3 * i1, j2 + k3 * i2
        d = n0 * x0 + n1 * x1 + n2 * x2
        self._j = [x0 - n0 * d, x1 - n1 * d, x2 - n2 * d]
        self._g = [n0, n1, n2]


_Vec3 = tuple[float, float, float]
# (dp, dv, a at t1, v_u at t1, index of the first command not yet in effect)
_Motion = tuple[tuple[float, ...], tuple[float, ...], _Vec3, tuple[float, ...], int]
_MEMO_MAX = 256
_MOTION: dict[bytes, _Motion] = {}
_COV3: dict[bytes, tuple[tuple[float, ...], tuple[float, float, float]]] = {}
_COV4: dict[bytes, tuple[tuple[float, ...], tuple[float, ...]]] = {}
_PACKERS: dict[int, Callable[..., bytes]] = {}


_T = TypeVar("_T")


def _remember(memo: dict[bytes, _T], key: bytes, value: _T) -> _T:
    """Store ``value`` under ``key`` in one of the memos, which are emptied when full (the
    entries that repeat are those of the current frame)."""
    if len(memo) >= _MEMO_MAX:
        memo.clear()
    memo[key] = value
    return value


def _pack(n: int, args: tuple[float, ...]) -> bytes:
    """The bit patterns of ``n`` floats (a memo key: -0.0 and 0.0 differ, a NaN is itself)."""
    pk = _PACKERS.get(n)
    if pk is None:
        pk = _PACKERS[n] = struct.Struct(f"{n}d").pack
    return pk(*args)


def _integrate(
    inputs: Sequence[tuple[float, float, float, float]],
    a0: Sequence[float],
    vu0: Sequence[float],
    t0: float,
    t1: float,
    tau: float,
    drag: float,
) -> _Motion:
    """``InputKalman._integrate``'s arithmetic (the modelled state ``a0``, ``vu0`` at t0)."""
    n = len(inputs)
    k = 0
    u: tuple[float, ...] = (0.0, 0.0, 0.0)
    while k < n and inputs[k][0] <= t0:
        u = inputs[k][1:]
        k += 1
    a = list(a0)
    v = list(vu0)
    v0 = list(vu0)
    dp = [0.0, 0.0, 0.0]
    if tau > 0 and drag > 0 and abs(drag * tau - 1.0) < 1e-6:
        drag *= 1.0 + 1e-5  # the double pole: its neighbour, to 1e-5
    t = t0
    while t < t1:
        t_next = inputs[k][0] if k < n and inputs[k][0] < t1 else t1
        h = t_next - t
        if drag > 0:
            ed = math.exp(-drag * h)
            fd = (1.0 - ed) / drag
            gd = (h - fd) / drag
        else:
            ed, fd, gd = 1.0, h, 0.5 * h * h
        if tau > 0:
            e1 = math.exp(-h / tau)
            ft = tau * (1.0 - e1)
            if drag > 0:
                kk = 1.0 / (drag - 1.0 / tau)
                a1, a2 = kk * (e1 - ed), kk * (ft - fd)
            else:
                a1, a2 = ft, tau * (h - ft)
        else:
            e1, a1, a2 = 0.0, 0.0, 0.0
        for c in range(3):
            uc = u[c]
            d = a[c] - uc
            vc = v[c]
            dp[c] += vc * fd + uc * gd + d * a2 - v0[c] * h
            v[c] = vc * ed + uc * fd + d * a1
            a[c] = uc + d * e1
        t = t_next
        if k < n and inputs[k][0] <= t:
            u = inputs[k][1:]
            k += 1
    dv = [v[c] - v0[c] for c in range(3)]
    return (tuple(dp), tuple(dv), (a[0], a[1], a[2]), tuple(v), k)


def _cov3(
    p: tuple[float, ...], h: float, q: float, qb: float, r: float
) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """The three-state filter's covariance update over ``h`` (a pure function of the
    covariance, the interval and the noises: the same for every neighbour of a follower, which
    are sampled together): the new covariance and the gains (k0, k1, k2)."""
    h2 = 0.5 * h * h
    # covariance: F P Fᵀ + Q, F = [[1, h, h²/2], [0, 1, h], [0, 0, 1]]
    p00, p01, p02, p11, p12, p22 = p
    a0 = p00 + h * p01 + h2 * p02
    a1 = p01 + h * p11 + h2 * p12
    a2 = p02 + h * p12 + h2 * p22
    b1 = p11 + h * p12
    b2 = p12 + h * p22
    m00 = a0 + h * a1 + h2 * a2
    m01 = a1 + h * a2
    m02 = a2
    m11 = b1 + h * b2
    m12 = b2
    m22 = p22
    h3 = h * h * h
    m00 += q * h3 / 3.0 + qb * h3 * h * h / 20.0
    m01 += q * h * h / 2.0 + qb * h3 * h / 8.0
    m02 += qb * h3 / 6.0
    m11 += q * h + qb * h3 / 3.0
    m12 += qb * h * h / 2.0
    m22 += qb * h
    s = m00 + r
    k0, k1, k2 = m00 / s, m01 / s, m02 / s
    p_new = (
        m00 - k0 * m00,
        m01 - k0 * m01,
        m02 - k0 * m02,
        m11 - k1 * m01,
        m12 - k1 * m02,
        m22 - k2 * m02,
    )
    return p_new, (k0, k1, k2)


def _cov4(
    p4: tuple[float, ...], h: float, q: float, q_bias: float, q_jerk: float, r: float
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The four-state filter's covariance update over ``h`` (``q_jerk > 0``; a pure function,
    as ``_cov3``): the new covariance (upper triangle row by row) and the gains."""
    h2 = 0.5 * h * h
    h3 = h * h2 / 3.0
    # covariance: F P Fᵀ + Q, F the constant-jerk chain [[1, h, h²/2, h³/6], …]
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = p4
    f = (h, h2, h3)  # F[i][i+1], F[i][i+2], F[i][i+3]
    # A = F P (rows), then M = A Fᵀ; P symmetric
    p = ((p00, p01, p02, p03), (p01, p11, p12, p13), (p02, p12, p22, p23), (p03, p13, p23, p33))
    a = [
        [p[0][k] + f[0] * p[1][k] + f[1] * p[2][k] + f[2] * p[3][k] for k in range(4)],
        [p[1][k] + f[0] * p[2][k] + f[1] * p[3][k] for k in range(4)],
        [p[2][k] + f[0] * p[3][k] for k in range(4)],
        list(p[3]),
    ]

    def m(i: int, j: int) -> float:
        row = a[i]
        if j == 0:
            return row[0] + f[0] * row[1] + f[1] * row[2] + f[2] * row[3]
        if j == 1:
            return row[1] + f[0] * row[2] + f[1] * row[3]
        if j == 2:
            return row[2] + f[0] * row[3]
        return row[3]

    mm = [[m(i, j) for j in range(4)] for i in range(4)]
    # white noise q on ġ's derivative, q_bias on β's, q_jerk on β̇'s: Q_ij of noise entering
    # the chain at state k is q h^(2k−i−j+1) / ((k−i)! (k−j)! (2k−i−j+1))
    for k, dens in ((1, q), (2, q_bias), (3, q_jerk)):
        if dens == 0.0:
            continue
        for i in range(k + 1):
            for j in range(i, k + 1):
                e = 2 * k - i - j + 1
                v = dens * h**e / (_FACT[k - i] * _FACT[k - j] * e)
                mm[i][j] += v
                if j != i:
                    mm[j][i] += v
    s = mm[0][0] + r
    kg = tuple(mm[i][0] / s for i in range(4))
    p_new = tuple(mm[i][j] - kg[i] * mm[0][j] for i in range(4) for j in range(i, 4))
    return p_new, kg


_FACT = (1.0, 1.0, 2.0, 6.0)


class EstimatorFactory(Protocol):
    """Builds one neighbour's estimator; ``distance_m`` is the prior distance to it (the
    desired one), used by the kinds that need it (``input_kalman`` without its own)."""

    def __call__(self, distance_m: float | None = None) -> RateEstimator: ...


def estimator_batch(
    factory: Callable[..., RateEstimator], distances_m: Sequence[float | None] | None, n: int
) -> RateEstimators:
    """The batch of ``n`` edges that ``factory`` builds one by one (``distances_m``: each
    edge's prior distance, or None to call ``factory()``): the kind's own batch where it has
    one (``estimator_factory``'s factories say so), else an ``EstimatorList``."""
    batch = getattr(factory, "batch", None)
    if batch is not None:
        out: RateEstimators = batch(n)
        return out
    if distances_m is None:
        return EstimatorList([factory] * n)
    return EstimatorList([functools.partial(factory, distance_m=d) for d in distances_m])


def estimator_factory(
    kind: str, params: Mapping[str, float | None] | None = None
) -> EstimatorFactory:
    """A constructor of one neighbour's estimator of ``kind`` (``make()`` or
    ``make(distance_m=d)``)."""
    p = dict(params or {})
    try:
        if kind == "input_kalman":
            InputKalman(**p)  # type: ignore[arg-type]
            fixed = p.get("distance_m")

            def make_input(distance_m: float | None = None) -> RateEstimator:
                d = fixed if fixed is not None else distance_m
                return InputKalman(**{**p, "distance_m": d})  # type: ignore[arg-type]

            return make_input
        cls: type[FiniteDifference | LevantDifferentiator | KalmanRate] | None = {
            "fd": FiniteDifference,
            "levant": LevantDifferentiator,
            "kalman": KalmanRate,
        }.get(kind)
        if cls is not None:
            cls(**p)  # type: ignore[arg-type]

            def make(distance_m: float | None = None, cls: Any = cls) -> RateEstimator:
                return cls(**p)

            if cls is FiniteDifference:  # written on batches: n edges as one object
                make.batch = lambda n: FiniteDifference(**p, n=n)  # type: ignore[attr-defined,arg-type]
            return make
    except TypeError as exc:
        raise ConfigError("estimator", f"bad parameters for {kind!r}: {exc}") from None
    raise ConfigError(
        "estimator.kind", f"unknown estimator {kind!r} (fd, levant, kalman, input_kalman)"
    )
