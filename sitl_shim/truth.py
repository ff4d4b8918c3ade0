"""Ground truth of vehicles the process does not simulate, carried forward between samples
(pure: times are passed in, on the fleet clock).

Two sources feed it: a real PX4's SIH display link (``sitl_shim.external.TruthTracker``, which
decodes HIL_STATE_QUATERNION and smooths its quantised position before ``put``) and the other
shim partitions' truth over MQTT (``sitl_shim.partition.RemoteTruth``). Either way a vehicle's
state at fleet time ``t`` is its last sample carried forward with the sample's velocity (and
body rates), and no state at all when the sample is older than ``max_age_s``: a stale
neighbour gives no bearing, never one from a wrong position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from formation.rotations import quat_from_rotvec, quat_multiply

FloatArray = NDArray[np.float64]
NAN3 = np.full(3, math.nan)
IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TruthState:
    """One vehicle's ground truth as the record and the sensors read it (ENU, SI)."""

    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    quat_wxyz: tuple[float, float, float, float]
    custom_mode: int
    armed: bool
    age_s: float  # since the sample it comes from (negative: the sample is newer than t)
    acc_enu_m_s2: FloatArray = field(default_factory=lambda: NAN3.copy())
    cmd_accel_enu_m_s2: FloatArray = field(default_factory=lambda: NAN3.copy())
    cmd_vel_enu_m_s: FloatArray = field(default_factory=lambda: NAN3.copy())
    dist_enu_m_s2: FloatArray = field(default_factory=lambda: NAN3.copy())


@dataclass
class Sample:
    t_s: float  # fleet clock
    pos: FloatArray  # [m; ENU]
    vel: FloatArray  # [m/s; ENU]
    quat: tuple[float, float, float, float] = IDENTITY_Q  # body FRD → NED
    rates: FloatArray = field(default_factory=lambda: np.zeros(3))  # body FRD [rad/s]


class CarriedTruth:
    """The latest sample of every vehicle, and its state at a later (or, with
    ``backward``, slightly earlier) fleet time."""

    def __init__(self, backward: bool = False) -> None:
        # backward: a sample newer than the asked time is carried back with its velocity
        # (partitions: another process may publish its truth at t+2 ms before this one
        # measures at t); without it (SIH) such a sample is used as it is
        self.backward = backward
        self._samples: dict[int, Sample] = {}
        self._mode: dict[int, tuple[int, bool]] = {}

    def put(self, vid: int, sample: Sample) -> None:
        self._samples[vid] = sample

    def put_mode(self, vid: int, custom_mode: int, armed: bool) -> None:
        self._mode[vid] = (int(custom_mode), bool(armed))

    def sample(self, vid: int) -> Sample | None:
        return self._samples.get(vid)

    def known(self, vid: int) -> bool:
        return vid in self._samples

    def state(self, vid: int, t_s: float, max_age_s: float = 0.5) -> TruthState | None:
        """Truth of ``vid`` at fleet time ``t_s`` (the last sample carried forward with its
        velocity and body rates); None when there is none or it is older than ``max_age_s``
        (with ``backward``: also when it is more than ``max_age_s`` newer)."""
        s = self._samples.get(vid)
        if s is None:
            return None
        age = t_s - s.t_s
        if age > max_age_s or (self.backward and -age > max_age_s):
            return None
        dt = age if self.backward else max(0.0, age)
        mode, armed = self._mode.get(vid, (0, False))
        q = s.quat
        if dt != 0.0 and np.any(s.rates != 0.0):
            qa = quat_multiply(np.array(s.quat), quat_from_rotvec(s.rates * dt))
            q = (float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3]))
        return TruthState(s.pos + s.vel * dt, s.vel.copy(), q, mode, armed, age)
