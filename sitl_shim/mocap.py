"""Motion-capture positioning for real PX4 vehicles: SIH's truth, with a mocap system's noise,
sent to each PX4's EKF2 as external vision (MAVLink ``ODOMETRY``).

A formation lab often flies indoors under motion capture instead of GPS. The scenario's
``mocap`` section asks ``fleet run --autopilot px4-sih`` for that: the shim (``--px4-instances``)
sends every vehicle's truth sample from its SIH display link back to it as ``ODOMETRY``
(position and velocity in the scenario's frame as NED, attitude, ``MAV_ESTIMATOR_TYPE_VISION``)
with white noise of ``noise_m`` / ``noise_m_s`` per axis. ``configs/conditions/px4-sih-mocap.yaml``
sets the EKF2 parameters that make PX4 use it instead of GPS, baro and magnetometer.

Measured on PX4 v1.16 SIH (docs/px4-observations.md (q)):

- PX4 hands ``ODOMETRY`` with ``MAV_ESTIMATOR_TYPE_MOCAP`` to its mocap topic, which EKF2 does
  not read; ``VISION`` goes to EKF2. It is accepted on the SIH display link, with
  ``time_usec`` 0 (stamped on arrival).
- The EKF needs its global origin before the first vision sample: ``SET_GPS_GLOBAL_ORIGIN``
  after it shifts the local frame so that the global position stays where it was (lat/lon 0:
  the local position jumped 5,000 km). EKF2 also keeps its height when the origin comes, so an
  origin altitude other than the one the vision heights count from becomes a height bias
  (488 m). Hence the frame: the scenario's origin, its floor at ``alt_m`` 0, sent as the origin
  three times (0.5 s apart) before the first sample.

``MocapFeed`` is pure (samples and times in, messages out); ``sitl_shim.external`` sends them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

FloatArray = NDArray[np.float64]

#: below this rate of vision samples a vehicle is reported (EKF2 refused to arm on ten PX4s at
#: 8 Hz with EKF2_EVP_NOISE 0.01 m: "horizontal position unstable"; five at 45 Hz flew)
MIN_VISION_HZ = 20.0
ORIGIN_REPEATS = 3
ORIGIN_SPACING_S = 0.5
#: how long after the first origin message the vision samples start [s]
VISION_AFTER_S = ORIGIN_REPEATS * ORIGIN_SPACING_S
_NAN4 = [math.nan] * 4
_NO_COV = [math.nan] + [0.0] * 20  # "unknown": EKF2 takes its EKF2_EV*_NOISE parameters


class MocapFeed:
    """What to send each vehicle's PX4 for its truth samples: its global origin (the
    scenario's, ``lat_deg``/``lon_deg``/``alt_m``) until ``VISION_AFTER_S`` after the first
    sample, then one ``ODOMETRY`` per new sample. ``sysids``: vehicle id → PX4 system id;
    ``seed``: the noise (one stream per vehicle)."""

    def __init__(
        self,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        sysids: dict[int, int],
        noise_m: float,
        noise_m_s: float,
        seed: int = 0,
    ) -> None:
        self.origin = (round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_m * 1000.0))
        self.sysids = dict(sysids)
        self.noise_m, self.noise_m_s = float(noise_m), float(noise_m_s)
        self._rng = {v: np.random.default_rng([abs(int(seed)), v, 0x30CA]) for v in sysids}
        self._first: dict[int, float] = {}
        self._origins_sent: dict[int, int] = {}
        self._last_t: dict[int, float] = {}
        self._sent: dict[int, int] = {v: 0 for v in sysids}
        self._window: tuple[float, dict[int, int]] | None = None
        self.stats = {"vision": 0, "origin": 0, "slow_reports": 0}

    def slow(self, now_s: float, min_hz: float = MIN_VISION_HZ) -> dict[int, float]:
        """{vehicle: vision samples per second} of the vehicles whose vision, since the previous
        call, came slower than ``min_hz`` (only once it had started; the first call starts the
        window and reports nothing)."""
        prev, self._window = self._window, (now_s, dict(self._sent))
        if prev is None or now_s <= prev[0]:
            return {}
        t0, counts = prev
        out: dict[int, float] = {}
        for v, n in self._sent.items():
            started = self._first.get(v)
            if started is None or t0 < started + VISION_AFTER_S:
                continue
            hz = (n - counts.get(v, 0)) / (now_s - t0)
            if hz < min_hz:
                out[v] = hz
        if out:
            self.stats["slow_reports"] += 1
        return out

    def messages(
        self,
        vid: int,
        now_s: float,
        sample_t_s: float,
        pos_enu_m: Iterable[float],
        vel_enu_m_s: Iterable[float],
        quat_wxyz: Iterable[float],
    ) -> list[Any]:
        """The messages for vehicle ``vid`` at ``now_s``, given its latest truth sample
        (stamped ``sample_t_s``; a sample already sent is not sent again)."""
        first = self._first.setdefault(vid, now_s)
        out: list[Any] = []
        k = self._origins_sent.get(vid, 0)
        if k < ORIGIN_REPEATS and now_s >= first + k * ORIGIN_SPACING_S:
            lat, lon, alt = self.origin
            out.append(
                mavlink.MAVLink_set_gps_global_origin_message(self.sysids[vid], lat, lon, alt, 0)
            )
            self._origins_sent[vid] = k + 1
            self.stats["origin"] += 1
        if now_s < first + VISION_AFTER_S or self._last_t.get(vid) == sample_t_s:
            return out
        self._last_t[vid] = sample_t_s
        rng = self._rng[vid]
        e, n, u = (float(x) for x in pos_enu_m)
        ve, vn, vu = (float(x) for x in vel_enu_m_s)
        p = np.array([n, e, -u]) + rng.normal(0.0, self.noise_m, 3) if self.noise_m else [n, e, -u]
        v = (
            np.array([vn, ve, -vu]) + rng.normal(0.0, self.noise_m_s, 3)
            if self.noise_m_s
            else [vn, ve, -vu]
        )
        q = [float(x) for x in quat_wxyz]
        out.append(
            mavlink.MAVLink_odometry_message(
                0,  # stamped by PX4 on arrival
                mavlink.MAV_FRAME_LOCAL_NED,
                mavlink.MAV_FRAME_LOCAL_NED,
                float(p[0]),
                float(p[1]),
                float(p[2]),
                q if all(math.isfinite(x) for x in q) else _NAN4,
                float(v[0]),
                float(v[1]),
                float(v[2]),
                math.nan,
                math.nan,
                math.nan,
                _NO_COV,
                _NO_COV,
                0,
                mavlink.MAV_ESTIMATOR_TYPE_VISION,
                100,
            )
        )
        self.stats["vision"] += 1
        self._sent[vid] = self._sent.get(vid, 0) + 1
        return out
