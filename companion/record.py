"""The companion's flight record (docs/interfaces.md): one row per accepted bearing frame,
columnar, saved as NPZ atomically (temporary file + ``os.replace``), so a reader never sees a
half-written file.

During the flight the record is saved in segments: each periodic save writes only the rows
since the previous one, as ``<record>.parts/<first row>.npz`` (atomic, with the meta of that
moment), so a save costs the same at the first minute as at the end of an hour-long flight
(rewriting the whole file every 10 s stalled the control loop for tens of ms after half an hour
and wrote megabytes a second). On exit the complete record is written to ``<record>`` itself
and the segments are removed. After a crash the segments hold every row up to the last
periodic save: ``load_record`` reads them when ``<record>`` is missing, and
``consolidate_record`` turns them into the one file.

Columns: ``t_s (T,)`` frame times [s, fleet clock], ``e (T,3)``, ``eps (T,3)``,
``accel_cmd_enu (T,3)`` [m/s²] (NaN when not an acceleration setpoint), ``vel_cmd_enu (T,3)``
[m/s] (a velocity setpoint or a position setpoint's feed-forward, else NaN), ``pos_cmd_enu
(T,3)`` [m] (a position setpoint, in the scenario frame, else NaN), ``pos_est_enu (T,3)`` [m]
(the autopilot's position estimate in the scenario frame, NaN when none), ``saturated (T,)``,
``healthy (T,)``, ``phase (T,)`` int (names in meta), ``neighbours (k,)``, ``bearings
(T,k,3)`` (NaN when missing), and beyond the contract: ``rates (T,k,3)`` estimated bearing
rates [1/s], ``nu (T,3)`` the STA integral state (NaN for PD/leaders), ``latency_ms (T,)``
frame-in → setpoint-out inside the process (NaN when no setpoint was sent for the frame),
``age_ms (T,)`` how old the frame was when it arrived, on the utc fleet clock (NaN on the sim
clock).
``meta_json``: id, role, controller, t0_s, rejected counts by reason, phase names, and
whatever the caller adds.

Only validated frames become rows, and every value is coerced to a finite float or NaN: a bad
message cannot corrupt the file.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_CHUNK = 1024


_NAN3 = np.full(3, np.nan)


def _vec3(v: Sequence[float] | FloatArray | None) -> FloatArray:
    """A length-3 float vector, or NaN×3 for None or a wrong shape (never raises)."""
    if v is None:
        return _NAN3
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return _NAN3
    return a if a.shape == (3,) else _NAN3


class FlightRecord:
    def __init__(self, agent_id: int, neighbours: Sequence[int], meta: Mapping[str, Any]) -> None:
        self.agent_id = agent_id
        self.neighbours = tuple(int(j) for j in neighbours)
        self._col = {j: k for k, j in enumerate(self.neighbours)}
        self.meta: dict[str, Any] = {"id": agent_id, **dict(meta)}
        k = len(self.neighbours)
        self._n = 0
        self._saved = 0  # rows already in a saved segment
        self._cap = 0
        self._arr: dict[str, np.ndarray] = {}
        self._shapes: dict[str, tuple[tuple[int, ...], Any, Any]] = {
            "t_s": ((), np.float64, np.nan),
            "e": ((3,), np.float64, np.nan),
            "eps": ((3,), np.float64, np.nan),
            "accel_cmd_enu": ((3,), np.float64, np.nan),
            "vel_cmd_enu": ((3,), np.float64, np.nan),
            "pos_cmd_enu": ((3,), np.float64, np.nan),
            "pos_est_enu": ((3,), np.float64, np.nan),
            "saturated": ((), np.bool_, False),
            "healthy": ((), np.bool_, False),
            "phase": ((), np.int16, -1),
            "bearings": ((k, 3), np.float64, np.nan),
            "rates": ((k, 3), np.float64, np.nan),
            "nu": ((3,), np.float64, np.nan),
            "latency_ms": ((), np.float64, np.nan),
            "age_ms": ((), np.float64, np.nan),
        }
        self._grow()

    def __len__(self) -> int:
        return self._n

    def _grow(self) -> None:
        cap = max(_CHUNK, self._cap * 2)
        for name, (shape, dtype, fill) in self._shapes.items():
            a = np.full((cap, *shape), fill, dtype=dtype)
            if self._cap:
                a[: self._n] = self._arr[name][: self._n]
            self._arr[name] = a
        self._cap = cap

    def append(
        self,
        t_s: float,
        phase: int,
        *,
        e: Sequence[float] | FloatArray | None = None,
        eps: Sequence[float] | FloatArray | None = None,
        accel_cmd_enu: Sequence[float] | FloatArray | None = None,
        vel_cmd_enu: Sequence[float] | FloatArray | None = None,
        pos_cmd_enu: Sequence[float] | FloatArray | None = None,
        pos_est_enu: Sequence[float] | FloatArray | None = None,
        saturated: bool = False,
        healthy: bool = False,
        bearings: Mapping[int, Sequence[float] | FloatArray] | None = None,
        rates: Mapping[int, Sequence[float] | FloatArray] | None = None,
        nu: Sequence[float] | FloatArray | None = None,
        latency_ms: float | None = None,
        age_ms: float | None = None,
    ) -> None:
        """Add one row (a frame). Unknown neighbours and malformed vectors become NaN."""
        if self._n == self._cap:
            self._grow()
        i = self._n
        a = self._arr
        a["t_s"][i] = float(t_s)
        a["phase"][i] = int(phase)
        a["e"][i] = _vec3(e)
        a["eps"][i] = _vec3(eps)
        a["accel_cmd_enu"][i] = _vec3(accel_cmd_enu)
        a["vel_cmd_enu"][i] = _vec3(vel_cmd_enu)
        a["pos_cmd_enu"][i] = _vec3(pos_cmd_enu)
        a["pos_est_enu"][i] = _vec3(pos_est_enu)
        a["saturated"][i] = bool(saturated)
        a["healthy"][i] = bool(healthy)
        a["nu"][i] = _vec3(nu)
        a["latency_ms"][i] = np.nan if latency_ms is None else float(latency_ms)
        a["age_ms"][i] = np.nan if age_ms is None else float(age_ms)
        for name, src in (("bearings", bearings), ("rates", rates)):
            for j, g in (src or {}).items():
                k = self._col.get(int(j))
                if k is not None:
                    a[name][i, k] = _vec3(g)
        self._n += 1

    def update_last(
        self,
        *,
        accel_cmd_enu: Sequence[float] | FloatArray | None = None,
        vel_cmd_enu: Sequence[float] | FloatArray | None = None,
        latency_ms: float | None = None,
    ) -> None:
        """Fill the command columns of the last row (the setpoint sent for that frame)."""
        if not self._n:
            return
        i = self._n - 1
        if accel_cmd_enu is not None:
            self._arr["accel_cmd_enu"][i] = _vec3(accel_cmd_enu)
        if vel_cmd_enu is not None:
            self._arr["vel_cmd_enu"][i] = _vec3(vel_cmd_enu)
        if latency_ms is not None:
            self._arr["latency_ms"][i] = float(latency_ms)

    def arrays(self) -> dict[str, np.ndarray]:
        """A copy of the columns (the NPZ content, without meta)."""
        out = {name: a[: self._n].copy() for name, a in self._arr.items()}
        out["neighbours"] = np.array(self.neighbours, dtype=np.int64)
        return out

    def snapshot(self) -> dict[str, np.ndarray]:
        out = self.arrays()
        out["meta_json"] = np.array(json.dumps(self.meta, default=_jsonable))
        return out

    def segment(self) -> tuple[int, int, dict[str, np.ndarray]] | None:
        """(first row, end row, arrays) of the rows not saved yet, with the meta now; None if
        there are none. The last row is left for the next segment (``update_last`` may still
        fill it). Call ``mark_saved(end)`` once the segment is on disk."""
        a, b = self._saved, self._n - 1
        if b <= a:
            return None
        out = {name: arr[a:b].copy() for name, arr in self._arr.items()}
        out["neighbours"] = np.array(self.neighbours, dtype=np.int64)
        out["row0"] = np.array(a, dtype=np.int64)
        out["meta_json"] = np.array(json.dumps(self.meta, default=_jsonable))
        return a, b, out

    def mark_saved(self, end: int) -> None:
        self._saved = max(self._saved, min(end, self._n))

    def save(self, path: str | Path) -> None:
        """Write the record atomically."""
        write_npz_atomic(path, self.snapshot())


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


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


def write_npz_atomic(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """``np.savez`` to a temporary file in the same directory, then ``os.replace``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(p.parent, p.name + ".")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def parts_dir(path: str | Path) -> Path:
    """Where the segments of the record at ``path`` are saved during the flight."""
    p = Path(path)
    return p.with_name(p.name + ".parts")


def segment_paths(path: str | Path) -> list[Path]:
    """The saved segments of the record at ``path``, in row order (none: empty)."""
    d = parts_dir(path)
    if not d.is_dir():
        return []
    return sorted(q for q in d.iterdir() if q.suffix == ".npz" and q.stem.isdigit())


def write_segment(path: str | Path, row0: int, arrays: Mapping[str, np.ndarray]) -> Path:
    """One segment (rows from ``row0``) of the record at ``path``, atomically."""
    q = parts_dir(path) / f"{row0:010d}.npz"
    write_npz_atomic(q, arrays)
    return q


def clear_record(path: str | Path) -> Path | None:
    """Make room for a new flight's record under ``path``: a previous complete record is
    replaced (as a rewrite always did), but the segments of a flight that did not finish (a
    crash, and a restart under the same path) are kept, joined into ``<name>.crashed-<k>.npz``
    (the first free k), which is returned."""
    p = Path(path)
    kept = None
    if segment_paths(p):
        if not p.exists():
            for k in range(1, 10_000):
                kept = p.with_name(f"{p.stem}.crashed-{k}{p.suffix}")
                if not kept.exists():
                    break
            cols, meta = _join_segments(p)
            meta_json = np.array(json.dumps(meta, default=_jsonable))
            assert kept is not None
            write_npz_atomic(kept, {**cols, "meta_json": meta_json})
        for q in segment_paths(p):
            q.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        parts_dir(p).rmdir()
    p.unlink(missing_ok=True)
    return kept


def finish_record(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """The complete record to ``path`` (atomic), then its segments removed (the file holds
    every row they held). A crash in between leaves both: ``load_record`` reads the file."""
    write_npz_atomic(path, arrays)
    for q in segment_paths(path):
        q.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        parts_dir(path).rmdir()


def _read_npz(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as z:
        cols = {k: z[k] for k in z.files if k != "meta_json"}
        meta = json.loads(str(z["meta_json"])) if "meta_json" in z.files else {}
    return cols, meta


def _join_segments(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The rows of every segment in order (a segment that starts before the rows gathered so
    far ends is cut to the new rows), the meta of the last one."""
    cols: dict[str, list[np.ndarray]] = {}
    meta: dict[str, Any] = {}
    neighbours = np.zeros(0, dtype=np.int64)
    n = 0
    for q in segment_paths(path):
        c, meta = _read_npz(q)
        row0 = int(c.pop("row0", n))
        neighbours = c.pop("neighbours", neighbours)
        rows = len(c["t_s"])
        skip = max(0, n - row0)
        if skip >= rows:
            continue  # rows another segment already gave
        for k, v in c.items():
            cols.setdefault(k, []).append(v[skip:])
        n += rows - skip
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["neighbours"] = neighbours
    meta = {**meta, "record": "segments: the companion did not finish the record"}
    return out, meta


def load_record(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(columns, meta) of a saved flight record: the file, or, when there is none (the companion
    did not exit cleanly), its segments joined."""
    p = Path(path)
    if not p.exists() and segment_paths(p):
        return _join_segments(p)
    return _read_npz(p)


def consolidate_record(path: str | Path) -> bool:
    """Turn the segments of a record left by a crash into the record file (atomic); False if
    there was nothing to do (the file exists, or there are no segments)."""
    p = Path(path)
    if p.exists() or not segment_paths(p):
        return False
    cols, meta = _join_segments(p)
    finish_record(p, {**cols, "meta_json": np.array(json.dumps(meta, default=_jsonable))})
    return True
