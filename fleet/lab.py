"""``fleet lab``: the in-process simulator (no network). Physics at a fixed step, sensing and
control at their configured rates with zero-order hold, bearing noise, latency, dropout and
disturbances as configured. The follower law is the one the companion runs (``BearingFollower``
is a ``FollowerGroup`` of one); the lab runs all followers as one group, each step's bearings of
every edge as one array.

Body-frame bearings (``sensors.frame: body``): a camera frame rotated back with the true attitude
is the ENU frame, so the lab keeps ENU bearings and applies only what the body-frame path adds,
the attitude-estimate error, as the shim's sensors do (``sitl_shim.sensors``): each follower's
world bearings are rotated by ``ENU_FROM_NED R_est Rᵀ NED_FROM_ENU``, with ``R`` its true attitude
(the tilt of the commanded acceleration for ideal dynamics, as the shim's ideal model; the
quadrotor model's own) and ``R_est`` wrong by ``attitude_bias_deg`` plus ``attitude_noise_deg``
noise per Euler angle and frame. Timing errors of the attitude (interpolation, TIMESYNC) are not
modelled.

PX4's loops (lagged dynamics: ``quadrotor``, ``px4_sih``): the leaders' position and velocity
loops use the scenario's ``px4_params`` (MPC_* gains and limits, PX4's defaults otherwise), and
with ``estimate_noise`` they close on the autopilot's estimate as the shim's vehicles do
(``sitl_shim.estimate.reference_on_estimate``; the same per-vehicle seeds, and with ``kind:
ins`` the estimate misses what the ``px4_sih`` attitude errors do). The followers fly
acceleration only, which no estimate enters. With ``ideal`` dynamics the leaders fly their
reference exactly (the estimate is not modelled). The lab starts at the formation's t0: it has
no take-off, form-up or hold before it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.config import controller_for, follower_group_for, gains_of, limits_of
from companion.controllers import Controller, PDController, clamp_velocity
from fleet.metrics import Summary, e_m_series, summarize
from formation.rotations import ENU_FROM_NED, NED_FROM_ENU, dcm_from_euler, perturbed_attitude
from formation.scenario import Scenario
from formation.trajectories import Trajectory, velocities
from sitl_shim.bearing_noise import perturb
from sitl_shim.disturbances import Disturbance, disturbances_for
from sitl_shim.dynamics import double_integrator_step
from sitl_shim.estimate import (
    EstimateError,
    InsEstimate,
    estimate_params_of,
    make_estimate,
    reference_on_estimate,
)
from sitl_shim.px4_params import ParamStore
from sitl_shim.px4_sih import Px4SihModel, Px4SihParams
from sitl_shim.quadrotor import (
    QuadrotorModel,
    QuadrotorParams,
    QuadrotorStack,
    Reference,
    attitude_from_thrust,
    limits_from_params,
)

FloatArray = NDArray[np.float64]
DIVERGED_M = 1.0e3  # any agent this far from the start: stop, the run diverged


@dataclass
class LabResult:
    """A simulated run as data: series at the control rate and the summary."""

    scenario: Scenario
    controller: str
    t_s: FloatArray
    positions_m: FloatArray  # (T, n, 3)
    accel_cmd_m_s2: FloatArray  # (T, n_f, 3) follower commands actually sent
    e_m: FloatArray
    saturated_steps: int
    stale_steps: int
    diverged: bool
    summary: Summary = field(init=False)

    def __post_init__(self) -> None:
        sc = self.scenario
        self.summary = summarize(
            self.controller,
            self.t_s,
            self.positions_m,
            self.accel_cmd_m_s2,
            sc.desired_positions(),
            sc.row_edges(),
            [sc.row(i) for i in sc.leader_ids],
            [sc.row(i) for i in sc.follower_ids],
            sc.metric_window_s,
            diverged=self.diverged,
            safety_radius_m=sc.safety.min_separation_m,
        )


def simulate(
    sc: Scenario,
    controller: str | None = None,
    controller_factory: Callable[[], Controller] | None = None,
    progress: Callable[[float], None] | None = None,
) -> LabResult:
    """Fly scenario ``sc`` in process. ``controller`` picks sta|pd (default: the scenario's);
    ``controller_factory`` overrides it (tests use it for the paper's printed PD sign)."""
    kind = controller or sc.controller.kind
    rates = sc.rates
    dt = 1.0 / rates.physics_hz
    n_steps = int(round(sc.duration_s * rates.physics_hz))
    k_sense = max(1, int(round(rates.physics_hz / rates.sensing_hz)))
    k_ctrl = max(1, int(round(rates.physics_hz / rates.control_hz)))
    rng = np.random.default_rng(sc.seed)
    noise_deg = sc.sensors.noise_deg
    latency_s = sc.sensors.latency_s
    dropout = sc.sensors.dropout
    max_range_m = sc.sensors.max_range_m if sc.sensors.max_range_m is not None else math.inf
    se = sc.sensors
    att_bias = np.radians(np.asarray(se.attitude_bias_deg, dtype=float))
    att_noise = math.radians(se.attitude_noise_deg)
    att_error = se.frame == "body" and (bool(np.any(att_bias != 0.0)) or att_noise > 0)
    att_rng = np.random.default_rng([abs(sc.seed), 0xA77])

    rows_l = [sc.row(i) for i in sc.leader_ids]
    rows_f = [sc.row(i) for i in sc.follower_ids]
    # the followers as one batch: every edge's bearing in one array, one controller call
    ctrl = controller_factory() if controller_factory else controller_for(sc, kind)
    group = follower_group_for(sc, sc.follower_ids, ctrl.with_agents(len(sc.follower_ids)))
    nbr_rows = [[sc.row(j) for j in nb] for nb in group.neighbours]
    leader_traj = [sc.agent(i).reference() for i in sc.leader_ids]
    dists: list[tuple[int, Disturbance]] = []
    for fid in sc.follower_ids:
        d = disturbances_for(sc, fid)
        if d is not None:
            dists.append((sc.row(fid), d))

    p = sc.initial_positions()
    p0 = p.copy()
    v = np.zeros_like(p)
    u_hold = np.zeros((len(rows_f), 3))
    # (sensor time, bearings, their edges or None for all)
    pending: deque[tuple[float, FloatArray, NDArray[np.intp] | None]] = deque()

    n_ctrl = n_steps // k_ctrl + 1
    t_log = np.empty(n_ctrl)
    pos_log = np.empty((n_ctrl, sc.n, 3))
    u_log = np.empty((n_ctrl, len(rows_f), 3))
    n_log = 0
    saturated = 0
    stale_steps = 0
    diverged = False
    fl = np.array(rows_f)
    dist_k = [(rows_f.index(r), d) for r, d in dists]
    report_every = max(1, n_steps // 20)
    lat_steps = int(math.ceil(latency_s * rates.physics_hz - 1e-9)) if latency_s > 0 else 0

    quads = None
    stack = None  # the followers, stepped together (acceleration-only references)
    if sc.dynamics.kind == "quadrotor":
        quad_params = QuadrotorParams(**sc.dynamics.params())
        quads = {r: QuadrotorModel(p[r], quad_params) for r in rows_l}
        stack = QuadrotorStack(p[fl], quad_params)
    sih_models = None  # px4_sih: every agent its own model (its own random errors), one by one
    if sc.dynamics.kind == "px4_sih":  # the same per-vehicle errors as the shim's vehicles
        sih = Px4SihParams(**sc.dynamics.params())
        sih_models = [
            Px4SihModel(p[r], sih, seed=(sc.seed, sc.agents[r].instance + 1)) for r in range(sc.n)
        ]
    f_index = {r: k for k, r in enumerate(rows_f)}
    dist_by_row = dict(dists)
    l_index = {r: k for k, r in enumerate(rows_l)}
    # PX4's position and velocity loops (the leaders'), with the scenario's px4_params
    quad_limits = limits_from_params(ParamStore(dict(sc.px4_params)).get)
    # the leaders fly their reference on their autopilot's estimate, as the shim's vehicles do
    # (estimate_noise; the followers fly acceleration only, which no estimate enters)
    est_params = estimate_params_of(sc.estimate_noise) if sc.dynamics.kind != "ideal" else None
    leader_est: dict[int, EstimateError | InsEstimate] = {}
    if est_params is not None:
        leader_est = {
            r: make_estimate(est_params, (sc.seed,), sc.agents[r].instance + 1) for r in rows_l
        }

    def on_estimate(
        r: int, ref: Reference, dt_s: float, missed: tuple[float, float, float]
    ) -> Reference:
        est = leader_est.get(r)
        if est is None:
            return ref
        est.step(dt_s, missed)
        return reference_on_estimate(ref, est.pos_enu_m, est.vel_enu_m_s)

    # every sensed pair (follower k, neighbour j), follower by follower, neighbours in order:
    # the group's edges
    pair_i = np.array([rows_f[k] for k, nb in enumerate(group.neighbours) for _ in nb], int)
    pair_j = np.array([rj for rs in nbr_rows for rj in rs], dtype=int)
    bounds = np.cumsum([0] + [len(nb) for nb in group.neighbours]).tolist()
    n_f = len(rows_f)
    leader_vel = [
        _LeaderVelocities(traj, dt, sc.controller.limits.vel_max_m_s) for traj in leader_traj
    ]

    ctrl_limits = limits_of(sc)

    def leader_ref(r: int, traj: Trajectory, t_s: float) -> Reference:
        """What a leader's companion sends (companion.core): the reference position from where
        the formation started, with the clamped reference velocity as feed-forward."""
        vel, _ = clamp_velocity(traj.velocity(t_s), ctrl_limits)
        return Reference(pos_m=p0[r] + traj.displacement(t_s), vel_m_s=vel)

    step = 0
    while True:
        t = step * dt
        if step % k_sense == 0:
            d_all = p[pair_j] - p[pair_i]
            # |d| with each pair's BLAS dot (as ``d @ d`` pair by pair), in one call
            dist_all = np.sqrt(np.matmul(d_all[:, None, :], d_all[:, :, None])[:, 0, 0])
            skip = (dist_all <= 1e-9) | (dist_all > max_range_m)
            any_skip = bool(np.logical_or.reduce(skip))
            if any_skip:  # a coincident pair (or NaN) divides by zero: skipped below
                with np.errstate(divide="ignore", invalid="ignore"):
                    g_all = d_all / dist_all[:, None]
            else:
                g_all = d_all / dist_all[:, None]
            every = not dropout and not any_skip
            idx: NDArray[np.intp] | None = None
            if every:
                g_frame = g_all
                if noise_deg > 0:  # one draw for the frame: the stream of bearing by bearing
                    g_frame = perturb(g_all, noise_deg, rng)
            else:
                keep = []
                rows = []
                for e in range(len(pair_i)):
                    if skip[e]:
                        continue
                    if dropout and rng.random() < dropout:
                        continue
                    g = g_all[e]
                    keep.append(e)
                    rows.append(perturb(g, noise_deg, rng) if noise_deg > 0 and dropout else g)
                idx = np.array(keep, dtype=np.intp)
                g_frame = np.array(rows, dtype=float).reshape(len(keep), 3)
                if noise_deg > 0 and not dropout and keep:
                    g_frame = perturb(g_frame, noise_deg, rng)
            if att_error:
                g_frame = g_frame.copy()
                for k in range(n_f):
                    if sih_models is not None:
                        q_ = sih_models[rows_f[k]]
                        r_true = dcm_from_euler(q_.roll_rad, q_.pitch_rad, q_.yaw_rad)
                    elif stack is not None:  # the quadrotor followers (yaw 0, as the lab's models)
                        thrust = stack.thrust_acc_enu_m_s2[k]
                        r_true = dcm_from_euler(*attitude_from_thrust(thrust, 0.0), 0.0)
                    else:
                        r_true = dcm_from_euler(*attitude_from_thrust(u_hold[k], 0.0), 0.0)
                    err = att_bias + (att_rng.normal(0.0, att_noise, 3) if att_noise > 0 else 0.0)
                    e_enu = ENU_FROM_NED @ perturbed_attitude(r_true, err) @ r_true.T @ NED_FROM_ENU
                    a, b = bounds[k], bounds[k + 1]
                    sel = range(a, b) if idx is None else np.nonzero((idx >= a) & (idx < b))[0]
                    for r_ in sel:
                        g_frame[r_] = e_enu @ g_frame[r_]
            if idx is None or len(idx):
                pending.append((t, g_frame, idx))
        while pending and pending[0][0] + latency_s <= t + 1e-12:
            t_meas, g_frame, idx = pending.popleft()
            group.observe(t_meas, g_frame, idx)
        if step % k_ctrl == 0:
            gstep = group.command(t)
            u_hold[:] = gstep.accel_m_s2
            saturated += int(np.count_nonzero(gstep.output.saturated))
            stale_steps += n_f - int(np.count_nonzero(gstep.healthy))
            t_log[n_log] = t
            pos_log[n_log] = p
            u_log[n_log] = u_hold
            n_log += 1
            if progress and step % report_every < k_ctrl:
                progress(t)
            if not float(np.max(np.abs(p - p0))) <= DIVERGED_M:  # also NaN or inf
                diverged = True
                break
        if step >= n_steps:
            break
        # physics up to the next sensing/control/delivery event, the command held (ZOH)
        nxt = min(
            (step // k_sense + 1) * k_sense,
            (step // k_ctrl + 1) * k_ctrl,
            n_steps,
        )
        if pending and lat_steps:
            nxt = min(nxt, max(step + 1, int(round(pending[0][0] * rates.physics_hz)) + lat_steps))
        n_sub = nxt - step
        if sih_models is not None:  # the shim's px4_sih model, every agent, every physics step
            for s_ in range(n_sub):
                ts = (step + s_) * dt
                for r, sm in enumerate(sih_models):
                    fk = f_index.get(r)
                    if fk is None:
                        traj = leader_traj[l_index[r]]
                        assert traj is not None
                        ref = leader_ref(r, traj, ts + 0.5 * dt)
                        ref = on_estimate(r, ref, dt, sm.missed_acc_enu_m_s2)
                        d_r = np.zeros(3)
                    else:
                        ref = Reference(acc_m_s2=u_hold[fk].copy())
                        d_r = (
                            dist_by_row[r].accel(ts, sm.pos_enu_m)
                            if r in dist_by_row
                            else np.zeros(3)
                        )
                    sm.step(ref, d_r, dt, quad_limits)
            for r, sm in enumerate(sih_models):
                p[r] = sm.pos_enu_m
                v[r] = sm.vel_enu_m_s
            step = nxt
            continue
        if quads is not None and stack is not None:  # the shim's quadrotor model
            zero3 = np.zeros(3)
            d_f = np.zeros((len(rows_f), 3))
            for s_ in range(n_sub):
                ts = (step + s_) * dt
                for r, model in quads.items():  # leaders: PX4-like position/velocity loop
                    traj = leader_traj[l_index[r]]
                    assert traj is not None
                    ref = on_estimate(
                        r, leader_ref(r, traj, ts + 0.5 * dt), dt, model.missed_acc_enu_m_s2
                    )
                    model.step(ref, zero3, dt, quad_limits)
                for fk, d in dist_k:
                    d_f[fk] = d.accel(ts, stack.pos_enu_m[fk])
                stack.step(u_hold, d_f, dt, quad_limits)
            for r, model in quads.items():
                p[r] = model.pos_enu_m
                v[r] = model.vel_enu_m_s
            p[fl] = stack.pos_enu_m
            v[fl] = stack.vel_enu_m_s
            step = nxt
            continue
        # leaders: velocity-commanded, midpoint rule at the physics step
        for r, lv in zip(rows_l, leader_vel, strict=True):
            vr = lv.between(step, nxt)
            p[r] += vr.sum(axis=0) * dt
            v[r] = vr[-1]
        pf, vf = p[fl], v[fl]
        if dist_k:
            for s_ in range(n_sub):
                acc = u_hold.copy()
                ts = (step + s_) * dt
                for k, d in dist_k:
                    acc[k] += d.accel(ts, pf[k])
                pf, vf = double_integrator_step(pf, vf, acc, dt)
        else:  # exact over the whole held interval
            pf, vf = double_integrator_step(pf, vf, u_hold, n_sub * dt)
        p[fl] = pf
        v[fl] = vf
        step = nxt

    t_log = t_log[:n_log]
    pos_log = pos_log[:n_log]
    u_log = u_log[:n_log]
    em = (
        e_m_series(pos_log, sc.row_edges(), sc.desired_edge_bearings(), len(rows_f))
        if np.all(np.isfinite(pos_log))
        else np.full(n_log, np.nan)
    )
    return LabResult(sc, kind, t_log, pos_log, u_log, em, saturated, stale_steps, diverged)


class _LeaderVelocities:
    """A leader's reference velocity at the midpoints of physics steps, clamped to ``vel_max``
    as the companion clamps its setpoints, computed a block of steps at a time: step k's
    value is ``v_r((k + ½)·dt)`` whatever block it was computed in."""

    BLOCK = 4096

    def __init__(self, traj: Trajectory | None, dt_s: float, vel_max_m_s: float) -> None:
        assert traj is not None
        self.traj = traj
        self.dt_s = dt_s
        self.vel_max_m_s = vel_max_m_s
        self._start = 0
        self._v = np.empty((0, 3))

    def between(self, step: int, stop: int) -> FloatArray:
        """Velocities of steps ``step .. stop - 1``, shape ``(stop - step, 3)``."""
        if step < self._start or stop > self._start + len(self._v):
            n = max(self.BLOCK, stop - step)
            t_mid = (np.arange(step, step + n, dtype=np.float64) + 0.5) * self.dt_s
            vr = velocities(self.traj, t_mid)
            n_vr = np.linalg.norm(vr, axis=1, keepdims=True)
            vmax = self.vel_max_m_s
            if float(n_vr.max()) > vmax:  # a step below the limit is multiplied by 1.0
                vr = vr * np.minimum(1.0, vmax / np.maximum(n_vr, 1e-12))
            self._start, self._v = step, vr
        return self._v[step - self._start : stop - self._start]


def paper_sign_pd(sc: Scenario) -> Callable[[], Controller]:
    """Factory of the PD with the paper's printed (diverging) sign, for tests and ``--pd-sign``."""
    return lambda: PDController(gains_of(sc, "pd"), limits_of(sc), paper_sign=True)
