"""Ground-truth record of a shim run (docs/interfaces.md, "Files").

``GroundTruth`` accumulates one row per sensor frame from the vehicles' snapshots (pure);
``write_npz_atomic`` writes the columnar NPZ to a temporary file in the same directory and
renames it over the target, so a reader never sees a half-written file (the periodic saves of a
running shim are uncompressed, the final one compressed: ``np.load`` reads both). Arrays::

    t_s (T,)  ids (n,)  pos_enu_m, vel_enu_m_s, acc_enu_m_s2, cmd_accel_enu_m_s2 (NaN when the
    setpoint is not an acceleration), cmd_vel_enu_m_s, dist_enu_m_s2 (T, n, 3)
    custom_mode (T, n) uint32   armed (T, n) bool   meta_json (str)
    t_fleet_s (T,)  only when the rows were stamped on a fleet clock other than the sim's
                    (``sitl-shim --clock utc``: the UTC time of each row's frame)
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

VEC_FIELDS = (
    "pos_enu_m",
    "vel_enu_m_s",
    "acc_enu_m_s2",
    "cmd_accel_enu_m_s2",
    "cmd_vel_enu_m_s",
    "dist_enu_m_s2",
)


class StateLike(Protocol):
    """What the record reads of ``sitl_shim.vehicle.VehicleState``."""

    @property
    def pos_enu_m(self) -> Any: ...
    @property
    def vel_enu_m_s(self) -> Any: ...
    @property
    def acc_enu_m_s2(self) -> Any: ...
    @property
    def cmd_accel_enu_m_s2(self) -> Any: ...
    @property
    def cmd_vel_enu_m_s(self) -> Any: ...
    @property
    def dist_enu_m_s2(self) -> Any: ...
    @property
    def custom_mode(self) -> int: ...
    @property
    def armed(self) -> bool: ...


def _vec(x: Any) -> NDArray[np.float64]:
    try:
        a = np.asarray(x, dtype=float).reshape(3)
    except (TypeError, ValueError):
        a = np.full(3, np.nan)
    return a


class GroundTruth:
    def __init__(self, ids: Sequence[int], meta: Mapping[str, Any] | None = None) -> None:
        self.ids = tuple(int(i) for i in ids)
        self.meta: dict[str, Any] = dict(meta or {})
        self._t: list[float] = []
        self._vec: dict[str, list[NDArray[np.float64]]] = {k: [] for k in VEC_FIELDS}
        # the rows of the earlier ``arrays()`` calls, stacked: each call stacks only the rows
        # since the last one (the periodic saves stacked the whole flight on the event loop)
        self._stacked: dict[str, NDArray[Any]] = {}
        self._mode: list[list[int]] = []
        self._armed: list[list[bool]] = []
        self._t_fleet: list[float] = []

    def __len__(self) -> int:
        return len(self._t)

    def append(
        self, t_s: float, states: Sequence[StateLike], t_fleet_s: float | None = None
    ) -> None:
        """One row: ``states`` in the order of ``ids``; ``t_fleet_s`` its fleet-clock time
        when that is not the sim clock (give it for every row or for none)."""
        if len(states) != len(self.ids):
            raise ValueError(f"states: expected {len(self.ids)} snapshots, got {len(states)}")
        if t_fleet_s is not None:
            self._t_fleet.append(float(t_fleet_s))
        self._t.append(float(t_s))
        n = len(states)
        for k in VEC_FIELDS:
            try:  # every vehicle's a 3-vector: one conversion for the row
                row = np.array([getattr(s, k) for s in states], dtype=float)
            except (TypeError, ValueError):
                row = None
            if row is None or row.shape != (n, 3):
                row = np.stack([_vec(getattr(s, k)) for s in states])
            self._vec[k].append(row)
        self._mode.append([int(s.custom_mode) & 0xFFFFFFFF for s in states])
        self._armed.append([bool(s.armed) for s in states])

    def arrays(self) -> dict[str, NDArray[Any]]:
        n = len(self.ids)
        out: dict[str, NDArray[Any]] = {
            "t_s": np.asarray(self._t, dtype=float),
            "ids": np.asarray(self.ids, dtype=np.int64),
        }
        for k in VEC_FIELDS:
            rows = self._vec[k]
            done = self._stacked.get(k)
            if rows:
                new = np.stack(rows)
                done = new if done is None else np.concatenate([done, new])
                self._stacked[k] = done
                rows.clear()
            out[k] = _frozen(done) if done is not None else np.zeros((0, n, 3))
        for key, rows2, dtype in (
            ("custom_mode", self._mode, np.uint32),
            ("armed", self._armed, bool),
        ):
            done = self._stacked.get(key)
            if rows2 or done is None:
                new = np.asarray(rows2, dtype=dtype).reshape(-1, n)
                done = new if done is None else np.concatenate([done, new])
                self._stacked[key] = done
                rows2.clear()
            out[key] = _frozen(done)
        if self._t_fleet:
            out["t_fleet_s"] = np.asarray(self._t_fleet, dtype=float)
        out["meta_json"] = np.asarray(json.dumps(self.meta, sort_keys=True))
        return out


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    """A read-only view (the record's own stacked rows are handed out without a copy)."""
    v = a.view()
    v.flags.writeable = False
    return v


def _create_temp(directory: Path, prefix: str) -> tuple[int, str]:
    """A new temporary file ``<prefix><random>.tmp`` in ``directory``, created with mode 0666
    minus the umask (the record ends up 0644 under the usual umask 022, readable by the tools
    that read it; ``tempfile.mkstemp`` would make it 0600)."""
    for _ in range(100):
        tmp = str(directory / f"{prefix}{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name in {directory}")


def write_npz_atomic(
    path: str | Path, arrays: Mapping[str, NDArray[Any]], compress: bool = True
) -> None:
    """Write ``arrays`` as an NPZ at exactly ``path`` (no suffix added), atomically; compressed
    unless ``compress`` is False (the periodic saves during a flight: compressing the whole
    record again every 10 s took a twentieth of the shim's samples at 30 vehicles, on a
    machine whose 2 cores the flight fills; the final save compresses)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(p.parent, f".{p.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            if compress:
                np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
            else:
                np.savez(f, **arrays)  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_npz(path: str | Path) -> dict[str, Any]:
    """Load a record back: arrays plus ``meta`` (the decoded ``meta_json``)."""
    with np.load(Path(path), allow_pickle=False) as z:
        out: dict[str, Any] = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out["meta_json"]))
    return out


def partition_records(directory: str | Path, name: str = "truth.npz") -> list[Path]:
    """The records partitions wrote for ``directory/name`` (``truth.<ids>.npz``, sorted)."""
    p = Path(directory) / name
    stem, suffix = p.stem, p.suffix
    return sorted(x for x in p.parent.glob(f"{stem}.*{suffix}") if x.name != p.name)


def merge_partitions(records: Sequence[Mapping[str, Any]]) -> dict[str, NDArray[Any]]:
    """The records of several shim partitions (``read_npz`` dicts, ``sitl-shim --vehicles``) as
    one record of all their vehicles (sorted by id), on the fleet clock they share.

    Partitions are separate processes: their rows are taken at nearby but different UTC times
    (``t_fleet_s``). The merged rows are the first record's, within the span every record
    covers; the other records' vectors are interpolated linearly to those times (per vehicle
    and axis), their ``custom_mode``/``armed`` held from the row before. In the merged record
    ``t_s`` and ``t_fleet_s`` are both the fleet clock (each partition's sim clock is its own),
    and ``meta_json`` holds the first record's meta plus ``partitions`` (each one's meta)."""
    if not records:
        raise ValueError("records: nothing to merge")
    for n, r in enumerate(records):
        if "t_fleet_s" not in r:
            raise ValueError(
                f"records[{n}]: no t_fleet_s: only partitions on the UTC clock can be merged"
            )
    ids = [int(i) for r in records for i in np.asarray(r["ids"])]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"records: vehicles {dup} are in more than one record")
    ts = [np.asarray(r["t_fleet_s"], dtype=np.float64) for r in records]
    lo = max(float(t.min()) for t in ts if t.size) if all(t.size for t in ts) else 0.0
    hi = min(float(t.max()) for t in ts if t.size) if all(t.size for t in ts) else -1.0
    grid = ts[0][(ts[0] >= lo) & (ts[0] <= hi)]
    cols: dict[str, list[NDArray[Any]]] = {k: [] for k in (*VEC_FIELDS, "custom_mode", "armed")}
    for r, t in zip(records, ts, strict=True):
        order = np.argsort(t, kind="stable")
        t = t[order]
        prev = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, max(len(t) - 1, 0))
        for k in VEC_FIELDS:
            v = np.asarray(r[k], dtype=np.float64)[order]
            out = np.empty((len(grid), v.shape[1], 3))
            for j in range(v.shape[1]):
                for a in range(3):
                    out[:, j, a] = np.interp(grid, t, v[:, j, a]) if len(t) else np.nan
            cols[k].append(out)
        for k in ("custom_mode", "armed"):
            cols[k].append(np.asarray(r[k])[order][prev])
    perm = np.argsort(ids, kind="stable")
    meta = json.loads(str(records[0]["meta_json"])) if "meta_json" in records[0] else {}
    meta["partitions"] = [
        json.loads(str(r["meta_json"])) if "meta_json" in r else {} for r in records
    ]
    meta.pop("partition", None)
    merged: dict[str, NDArray[Any]] = {
        "t_s": grid.copy(),
        "ids": np.asarray(ids, dtype=np.int64)[perm],
        "t_fleet_s": grid.copy(),
    }
    for k, parts in cols.items():
        merged[k] = np.concatenate(parts, axis=1)[:, perm]
    merged["custom_mode"] = merged["custom_mode"].astype(np.uint32)
    merged["armed"] = merged["armed"].astype(bool)
    merged["meta_json"] = np.asarray(json.dumps(meta, sort_keys=True))
    return merged
