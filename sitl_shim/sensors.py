"""Bearing sensors (pure): what each vehicle's camera pipeline would publish, and its payload.

``BearingSensors.measure(t_ms, positions)`` takes one frame per vehicle at sim time ``t_ms``
[ms] from true ENU positions: for each graph neighbour ``j`` of vehicle ``i`` the unit bearing
``g_ij = (p_j − p_i)/|p_j − p_i|``, perturbed by seeded angular noise
(``sitl_shim.bearing_noise.perturb``, 1-σ ``noise_deg`` per tangent axis), removed with
probability ``dropout`` (independently per bearing and frame) or when farther than
``max_range_m``. A frame becomes publishable ``latency_s`` later (``due(now_ms)``) and keeps its
measurement time stamp. Every vehicle has its own random stream, seeded from the scenario seed
and its id, so runs are reproducible whatever the publication order.

Body frames (``sensors.frame: body``): the same world bearing ``g`` (noise, dropout and range as
above) is published in the vehicle's camera frame, from its true attitude ``R`` (body FRD → NED,
given per frame) and camera mounting ``M`` (``v_frd = M v_cam``, ``Scenario.camera_mount_of``):

    b = Mᵀ Rᵀ E NED_FROM_ENU g,    E = R_est Rᵀ

so that a companion rotating ``b`` with the attitude its autopilot reports (the truth, here) gets
``ENU_FROM_NED E NED_FROM_ENU g``: exactly what it would get from an honest ``b`` and an
attitude estimate ``R_est`` wrong by ``sensors.attitude_bias_deg`` plus white noise of 1-σ
``attitude_noise_deg`` in each Euler angle (roll, pitch, yaw; drawn per vehicle and frame from
a stream of its own, so the bearing streams stay those of the ENU frames). Without error
``b = Mᵀ Rᵀ NED_FROM_ENU g``. The error is put here, not in the autopilot's reported attitude,
because a real PX4 (``sitl_shim.external``) reports its own estimate, which the shim cannot
change.

Payload (``swarm/<fleet>/<id>/bearings``, QoS 0, JSON, docs/interfaces.md)::

    {"v":1, "id":3, "seq":812, "t_s":16.24, "frame":"ENU", "bearings":{"4":[gx,gy,gz], ...}}

(``"frame":"body"`` for body frames.)
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.rotations import (
    NED_FROM_ENU,
    dcm_from_euler_deg,
    perturbed_attitude,
)
from formation.schema import Sensors as SensorSpec
from sitl_shim.bearing_noise import perturb

FloatArray = NDArray[np.float64]
PAYLOAD_VERSION = 1


@dataclass(frozen=True)
class BearingFrame:
    """One vehicle's bearings at one measurement time (sim clock)."""

    id: int
    seq: int
    t_ms: int  # measurement time [ms]
    publish_ms: int  # measurement time + latency [ms]
    bearings: Mapping[int, tuple[float, float, float]]  # neighbour id -> unit vector [frame]
    frame: str = "ENU"  # or "body": the vehicle's camera frame

    @property
    def t_s(self) -> float:
        return self.t_ms / 1000.0


class BearingSensors:
    """The bearing sensors of a whole fleet (one model, one random stream per vehicle)."""

    def __init__(
        self,
        spec: SensorSpec,
        neighbours: Mapping[int, Sequence[int]],
        seed: int = 0,
        mounts_rpy_deg: Mapping[int, Sequence[float]] | None = None,
    ) -> None:
        self.spec = spec
        self.neighbours = {int(i): tuple(int(j) for j in js) for i, js in neighbours.items()}
        self._rng = {i: np.random.default_rng([abs(int(seed)), i, 0xBEA]) for i in self.neighbours}
        self._att_rng = {
            i: np.random.default_rng([abs(int(seed)), i, 0xA77]) for i in self.neighbours
        }
        mounts = mounts_rpy_deg or {}
        default = spec.camera_mount_rpy_deg
        self.mount = {i: dcm_from_euler_deg(mounts.get(i, default)) for i in self.neighbours}
        self.body = spec.frame == "body"
        self._seq = dict.fromkeys(self.neighbours, 0)
        self._pending: deque[BearingFrame] = deque()
        self.latency_ms = round(spec.latency_s * 1000.0)
        self.stats = {
            "frames": 0,
            "bearings": 0,
            "dropped": 0,
            "out_of_range": 0,
            "no_attitude": 0,
        }

    def camera_from_enu(self, i: int, r_ned_frd: FloatArray) -> FloatArray:
        """The matrix taking a world ENU bearing of vehicle ``i`` with true attitude
        ``r_ned_frd`` to the bearing its camera publishes (the attitude-estimate error drawn
        here: one draw per call)."""
        spec = self.spec
        r = np.asarray(r_ned_frd, dtype=float)
        err = np.radians(np.asarray(spec.attitude_bias_deg, dtype=float))
        if spec.attitude_noise_deg > 0:
            err = err + self._att_rng[i].normal(0.0, np.radians(spec.attitude_noise_deg), 3)
        to_body = r.T
        if np.any(err != 0.0):
            to_body = r.T @ perturbed_attitude(r, err) @ r.T
        m: FloatArray = self.mount[i].T @ to_body @ NED_FROM_ENU
        return m

    def measure(
        self,
        t_ms: int,
        pos_enu_m: Mapping[int, FloatArray],
        attitude_ned_frd: Mapping[int, FloatArray] | None = None,
    ) -> list[BearingFrame]:
        """Take one frame per vehicle at ``t_ms`` from true positions [m; ENU] (and, for body
        frames, true attitudes: body FRD → NED matrices); frames are also queued for ``due``.
        A vehicle whose position (or attitude) is missing or non-finite gives no frame."""
        frames: list[BearingFrame] = []
        # which positions are usable, once per vehicle (not once per vehicle and neighbour)
        finite = {k: _all_finite(p) for k, p in pos_enu_m.items()}
        for i, js in self.neighbours.items():
            p_i = pos_enu_m.get(i)
            if p_i is None or not finite[i]:
                continue
            p_i = np.asarray(p_i, dtype=float)
            rot: FloatArray | None = None
            if self.body:
                att = None if attitude_ned_frd is None else attitude_ned_frd.get(i)
                if att is None or not np.all(np.isfinite(att)):
                    self.stats["no_attitude"] += 1
                    continue
                rot = self.camera_from_enu(i, att)
            rng = self._rng[i]
            vis: list[int] = []
            vecs: list[FloatArray] = []
            for j in js:
                p_j = pos_enu_m.get(j)
                if p_j is None or not finite[j]:
                    continue
                d = np.asarray(p_j, dtype=float) - p_i
                r = math.sqrt(float(d.dot(d)))  # = np.linalg.norm(d), without its dispatch
                if r < 1e-9:
                    continue
                if self.spec.max_range_m is not None and r > self.spec.max_range_m:
                    self.stats["out_of_range"] += 1
                    continue
                vis.append(j)
                vecs.append(d / r)
            # draw dropout for every candidate, then noise, so that streams stay aligned
            keep = rng.random(len(vis)) >= self.spec.dropout if vis else np.zeros(0, dtype=bool)
            bearings: dict[int, tuple[float, float, float]] = {}
            if vis:
                g = perturb(np.array(vecs), self.spec.noise_deg, rng)
                if rot is not None:
                    g = g @ rot.T
                for k, j in enumerate(vis):
                    if keep[k]:
                        bearings[j] = (float(g[k, 0]), float(g[k, 1]), float(g[k, 2]))
                    else:
                        self.stats["dropped"] += 1
            self._seq[i] += 1
            fr = BearingFrame(
                i,
                self._seq[i],
                t_ms,
                t_ms + self.latency_ms,
                bearings,
                "body" if self.body else "ENU",
            )
            self.stats["frames"] += 1
            self.stats["bearings"] += len(bearings)
            frames.append(fr)
            self._pending.append(fr)
        return frames

    def due(self, now_ms: int) -> list[BearingFrame]:
        """Pop the queued frames whose publication time has come (in measurement order)."""
        out: list[BearingFrame] = []
        while self._pending and self._pending[0].publish_ms <= now_ms:
            out.append(self._pending.popleft())
        return out

    def next_publish_ms(self) -> int | None:
        return self._pending[0].publish_ms if self._pending else None


# ---------------------------------------------------------------------------------------
# payload


def _all_finite(p: Any) -> bool:
    try:
        return all(math.isfinite(x) for x in np.asarray(p, dtype=float).reshape(-1).tolist())
    except (TypeError, ValueError):
        return False


def encode_frame(frame: BearingFrame) -> bytes:
    """The versioned JSON payload of a frame (docs/interfaces.md): the bytes of
    ``encode_frame_json``, written directly (every vehicle, every frame); non-finite
    components or unusual ids and frame names go through ``json``."""
    f = frame
    try:
        items = [(j, round(g[0], 9), round(g[1], 9), round(g[2], 9)) for j, g in f.bearings.items()]
        plain = (
            type(f.id) is int
            and type(f.seq) is int
            and type(f.t_ms) is int
            and f.frame in ("ENU", "body")
            and all(type(j) is int and _finite3(x, y, z) for j, x, y, z in items)
        )
    except (TypeError, IndexError):
        plain = False
    if not plain:
        return encode_frame_json(frame)
    # json writes ints as str(), floats as float.__repr__, keys as strings
    body = ",".join(f'"{j}":[{x!r},{y!r},{z!r}]' for j, x, y, z in items)
    return (
        f'{{"v":{PAYLOAD_VERSION},"id":{f.id},"seq":{f.seq},"t_s":{f.t_ms / 1000.0!r},'
        f'"frame":"{f.frame}","bearings":{{{body}}}}}'
    ).encode()


def _finite3(x: Any, y: Any, z: Any) -> bool:
    return (
        type(x) is float
        and type(y) is float
        and type(z) is float
        and math.isfinite(x)
        and math.isfinite(y)
        and math.isfinite(z)
    )


def encode_frame_json(frame: BearingFrame) -> bytes:
    """``encode_frame`` through ``json`` (the reference form)."""
    doc = {
        "v": PAYLOAD_VERSION,
        "id": frame.id,
        "seq": frame.seq,
        "t_s": frame.t_ms / 1000.0,
        "frame": frame.frame,
        "bearings": {str(j): [round(c, 9) for c in g] for j, g in frame.bearings.items()},
    }
    return json.dumps(doc, separators=(",", ":")).encode()


class PayloadError(ValueError):
    """A bearings payload is malformed; the message names the field and the value."""


def decode_frame(payload: bytes | str) -> BearingFrame:
    """Parse and validate a bearings payload (the inverse of ``encode_frame``; for tests and
    tools — the companion has its own reader). ``publish_ms`` is set to ``t_ms``."""
    try:
        doc: Any = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise PayloadError(f"payload: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise PayloadError(f"payload: expected an object, got {doc!r}")
    if doc.get("v") != PAYLOAD_VERSION:
        raise PayloadError(f"v: unsupported version {doc.get('v')!r} (this reads 1)")
    if doc.get("frame") not in ("ENU", "body"):
        raise PayloadError(f"frame: expected 'ENU' or 'body', got {doc.get('frame')!r}")
    for k in ("id", "seq"):
        if isinstance(doc.get(k), bool) or not isinstance(doc.get(k), int):
            raise PayloadError(f"{k}: expected an integer, got {doc.get(k)!r}")
    t = doc.get("t_s")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        raise PayloadError(f"t_s: expected a finite time >= 0, got {t!r}")
    raw = doc.get("bearings")
    if not isinstance(raw, dict):
        raise PayloadError(f"bearings: expected an object, got {raw!r}")
    bearings: dict[int, tuple[float, float, float]] = {}
    for key, g in raw.items():
        try:
            j = int(key)
            vec = tuple(float(c) for c in g)
        except (TypeError, ValueError):
            raise PayloadError(f"bearings.{key}: expected [gx, gy, gz], got {g!r}") from None
        if len(vec) != 3 or not all(math.isfinite(c) for c in vec):
            raise PayloadError(f"bearings.{key}: expected 3 finite numbers, got {g!r}")
        if abs(math.sqrt(sum(c * c for c in vec)) - 1.0) > 1e-3:
            raise PayloadError(f"bearings.{key}: not a unit vector: {g!r}")
        bearings[j] = (vec[0], vec[1], vec[2])
    t_ms = round(float(t) * 1000.0)
    return BearingFrame(doc["id"], doc["seq"], t_ms, t_ms, bearings, str(doc["frame"]))
