"""Vehicle dynamics (pure). States are ENU arrays [m, m/s]; they work on one vehicle ``(3,)``
or a stack ``(n, 3)`` alike.

``ideal`` is the paper's model: followers are double integrators ``p̈ = u + Δ`` (eq. 8),
leaders are velocity-commanded ``ṗ = v_r`` (eq. 7). ``quadrotor`` (sitl_shim.quadrotor) adds
the lag, limits and drag of a real multirotor.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def double_integrator_step(
    p: FloatArray, v: FloatArray, accel: FloatArray, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """Exact step of ``p̈ = accel`` with ``accel`` (command + disturbance) held over ``dt_s``."""
    p_next = p + v * dt_s + 0.5 * accel * dt_s * dt_s
    v_next = v + accel * dt_s
    return p_next, v_next


def velocity_step(p: FloatArray, v_cmd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Step of a velocity-commanded point ``ṗ = v_cmd``; returns (p, v)."""
    return p + v_cmd * dt_s, np.array(v_cmd, dtype=float, copy=True)
