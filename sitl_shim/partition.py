"""A shim partition: one ``sitl-shim --vehicles 1-60`` process of a fleet split over several
(pure: no sockets, no clock reads).

A partition simulates and serves MAVLink only for its own vehicles, but its bearing sensors see
every neighbour: it publishes the truth of its vehicles that a vehicle of another partition
measures (``boundary``), on ``swarm/<fleet>/shim/truth/<label>`` at the sensing rate, and reads
the other partitions' truth (``RemoteTruth``), carried forward with its velocity to the time of
each of its own frames (``sitl_shim.truth.CarriedTruth``). A neighbour whose truth is missing or
older than ``max_age_s`` is left out of the frame (no bearing) and counted.

Payload (QoS 0, not retained; docs/interfaces.md)::

    {"v":1, "part":"1-60", "seq":812, "t_s":1718000000.02,
     "truth":{"17":[x, y, z, vx, vy, vz], ...}}       [m; ENU], [m/s; ENU], 4 decimals

``t_s`` is the fleet clock (UTC: partitions are separate processes, so they share the system
clock, not a sim clock). The attitude is not sent: a bearing is rotated into the camera of the
vehicle that measures it, whose attitude is local.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from formation.errors import ConfigError
from sitl_shim.truth import CarriedTruth, Sample

FloatArray = NDArray[np.float64]
TRUTH_VERSION = 1
OPTION = "--vehicles"


@dataclass(frozen=True)
class Partition:
    """The vehicle ids one shim process owns (sorted) and its canonical label ("1-60",
    "1-5,9"), which names its truth topic, its MQTT client id and its record."""

    ids: tuple[int, ...]

    @property
    def label(self) -> str:
        return label_of(self.ids)

    def owns(self, vid: int) -> bool:
        return vid in self.ids


def label_of(ids: Iterable[int]) -> str:
    """Sorted ids as ranges: [1, 2, 3, 5] → "1-3,5"."""
    out: list[str] = []
    run: list[int] = []
    for i in sorted(ids):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [i]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


def parse_vehicles(text: str, known: Sequence[int]) -> Partition:
    """``"1-50"``, ``"1-5,9,12-14"`` → the partition of those agent ids. Errors name the option
    and the value: empty, not a number or range, a reversed range, an id the scenario does not
    have, an id listed twice."""
    t = text.strip()
    if not t:
        raise ConfigError(OPTION, "is empty: expected agent ids, e.g. 1-50 or 1-5,9")
    seen: list[int] = []
    for part in t.split(","):
        p = part.strip()
        lo_s, dash, hi_s = p.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if dash else lo
        except ValueError:
            raise ConfigError(
                OPTION, f"expected ids or ranges like 1-50 or 1-5,9, got {p!r} in {text!r}"
            ) from None
        if hi < lo:
            raise ConfigError(OPTION, f"range {p!r} in {text!r} runs backwards")
        for i in range(lo, hi + 1):
            if i in seen:
                raise ConfigError(OPTION, f"agent {i} is listed twice in {text!r}")
            seen.append(i)
    ks = set(known)
    unknown = [i for i in seen if i not in ks]
    if unknown:
        raise ConfigError(
            OPTION,
            f"{text!r} names agent ids the scenario does not have: {label_of(unknown)} "
            f"(its agents: {label_of(ks)})",
        )
    return Partition(tuple(sorted(seen)))


def boundary(own: Iterable[int], neighbours: Mapping[int, Sequence[int]]) -> tuple[int, ...]:
    """Own vehicles that some vehicle outside ``own`` measures: those whose truth to publish."""
    mine = set(own)
    out = {j for i, js in neighbours.items() if i not in mine for j in js if j in mine}
    return tuple(sorted(out))


def remote_of(own: Iterable[int], neighbours: Mapping[int, Sequence[int]]) -> tuple[int, ...]:
    """Vehicles outside ``own`` that an own vehicle measures: those whose truth to read."""
    mine = set(own)
    return tuple(sorted({j for i in mine for j in neighbours.get(i, ()) if j not in mine}))


# -- truth codec ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TruthMessage:
    part: str
    seq: int
    t_ms: int  # fleet clock [ms]
    truth: Mapping[int, tuple[float, float, float, float, float, float]]  # id → pos, vel (ENU)


class TruthPayloadError(ValueError):
    """A truth payload is malformed; the message names the field and the value."""


def encode_truth(msg: TruthMessage) -> bytes:
    doc = {
        "v": TRUTH_VERSION,
        "part": msg.part,
        "seq": msg.seq,
        "t_s": msg.t_ms / 1000.0,
        "truth": {str(i): [round(float(c), 4) for c in x] for i, x in msg.truth.items()},
    }
    return json.dumps(doc, separators=(",", ":")).encode()


def decode_truth(payload: bytes | str) -> TruthMessage:
    try:
        doc = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise TruthPayloadError(f"payload: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise TruthPayloadError(f"payload: expected an object, got {type(doc).__name__}")
    if doc.get("v") != TRUTH_VERSION:
        raise TruthPayloadError(f"v: unsupported version {doc.get('v')!r} (this reads 1)")
    part = doc.get("part")
    if not isinstance(part, str):
        raise TruthPayloadError(f"part: expected a string, got {part!r}")
    seq = doc.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise TruthPayloadError(f"seq: expected an integer, got {seq!r}")
    t = doc.get("t_s")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        raise TruthPayloadError(f"t_s: expected a finite time >= 0, got {t!r}")
    raw = doc.get("truth")
    if not isinstance(raw, dict):
        raise TruthPayloadError(f"truth: expected an object, got {raw!r}")
    truth: dict[int, tuple[float, float, float, float, float, float]] = {}
    for k, x in raw.items():
        try:
            i = int(k)
            v = tuple(float(c) for c in x)
        except (TypeError, ValueError):
            raise TruthPayloadError(f"truth.{k}: expected [x,y,z,vx,vy,vz], got {x!r}") from None
        if len(v) != 6 or not all(math.isfinite(c) for c in v):
            raise TruthPayloadError(f"truth.{k}: expected 6 finite numbers, got {x!r}")
        truth[i] = (v[0], v[1], v[2], v[3], v[4], v[5])
    return TruthMessage(part, seq, round(float(t) * 1000.0), truth)


# -- the other partitions' truth --------------------------------------------------------------


@dataclass
class RemoteStats:
    messages: int = 0
    bad: int = 0  # undecodable payloads
    old: int = 0  # samples older than the one held (reordered)
    bearings: int = 0  # published bearings to a remote neighbour
    missing: int = 0  # remote neighbours left out: never heard of
    stale: int = 0  # remote neighbours left out: truth older than max_age_s
    ages_ms: deque[float] = field(default_factory=lambda: deque(maxlen=20000))

    def summary(self) -> dict[str, float | int | None]:
        a = np.asarray(self.ages_ms, dtype=float)
        pct = (lambda q: round(float(np.percentile(a, q)), 2)) if a.size else (lambda q: None)
        return {
            "messages": self.messages,
            "bad": self.bad,
            "old": self.old,
            "bearings": self.bearings,
            "missing": self.missing,
            "stale": self.stale,
            "age_ms_p50": pct(50),
            "age_ms_p99": pct(99),
            "age_ms_max": round(float(a.max()), 2) if a.size else None,
        }


class RemoteTruth:
    """The truth of the vehicles other partitions own, as this partition's sensors need it.

    ``on_payload`` takes a truth message (samples of own vehicles are ignored: ours are
    exact); ``positions(t_ms, observers)`` gives the remote neighbours' positions at fleet
    time ``t_ms`` for a frame of ``observers``, leaving out (and counting per observer and
    neighbour) those missing or stale; ``count_bearings`` counts the remote bearings the frame
    then carried (after the sensor's dropout and range)."""

    def __init__(
        self,
        own: Iterable[int],
        neighbours: Mapping[int, Sequence[int]],
        max_age_s: float = 0.1,
    ) -> None:
        if not max_age_s > 0:
            raise ValueError(f"max_age_s: must be > 0, got {max_age_s!r}")
        self.own = frozenset(own)
        self.max_age_s = float(max_age_s)
        self.remote = frozenset(remote_of(self.own, neighbours))
        self._needs = {i: tuple(j for j in neighbours.get(i, ()) if j in self.remote) for i in own}
        self.tracker = CarriedTruth(backward=True)
        self.stats = RemoteStats()

    def on_payload(self, payload: bytes) -> None:
        try:
            msg = decode_truth(payload)
        except TruthPayloadError:
            self.stats.bad += 1
            return
        self.stats.messages += 1
        t_s = msg.t_ms / 1000.0
        for vid, x in msg.truth.items():
            if vid in self.own or vid not in self.remote:
                continue
            prev = self.tracker.sample(vid)
            if prev is not None and prev.t_s > t_s:
                self.stats.old += 1
                continue
            self.tracker.put(vid, Sample(t_s, np.array(x[:3]), np.array(x[3:])))

    def positions(self, t_ms: int, observers: Iterable[int] | None = None) -> dict[int, FloatArray]:
        """Fresh remote neighbours' positions [m; ENU] at ``t_ms`` for one frame."""
        t_s = t_ms / 1000.0
        out: dict[int, FloatArray] = {}
        left_out: set[int] = set()
        for j in self.remote:
            s = self.tracker.state(j, t_s, self.max_age_s)
            if s is None:
                left_out.add(j)
            else:
                out[j] = s.pos_enu_m
                self.stats.ages_ms.append(s.age_s * 1000.0)
        for i in self.own if observers is None else observers:
            for j in self._needs.get(i, ()):
                if j in left_out:
                    if self.tracker.known(j):
                        self.stats.stale += 1
                    else:
                        self.stats.missing += 1
        return out

    def count_bearings(self, bearings_by_observer: Iterable[Iterable[int]]) -> None:
        self.stats.bearings += sum(1 for js in bearings_by_observer for j in js if j in self.remote)
