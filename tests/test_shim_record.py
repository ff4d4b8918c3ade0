"""Ground-truth record (pure accumulation + atomic NPZ)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from sitl_shim.record import GroundTruth, read_npz, write_npz_atomic


@dataclass(frozen=True)
class _S:
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray
    cmd_accel_enu_m_s2: np.ndarray
    cmd_vel_enu_m_s: np.ndarray
    dist_enu_m_s2: np.ndarray
    custom_mode: int
    armed: bool


def _state(k: float, mode: int, armed: bool) -> _S:
    v = np.array([k, 2 * k, 3 * k])
    return _S(v, v + 1, v + 2, np.full(3, np.nan), v + 4, v + 5, mode, armed)


def test_columns_shapes_dtypes_and_meta(tmp_path: Path) -> None:
    gt = GroundTruth([3, 7], {"scenario": "x", "lockstep": True})
    for t in range(4):
        gt.append(t * 0.02, [_state(t, 0x00060000, True), _state(-t, 0x03040000, False)])
    p = tmp_path / "sub" / "truth.npz"
    write_npz_atomic(p, gt.arrays())
    assert os.listdir(p.parent) == ["truth.npz"]  # no temporary left behind
    r = read_npz(p)
    np.testing.assert_allclose(r["t_s"], [0.0, 0.02, 0.04, 0.06])
    assert list(r["ids"]) == [3, 7]
    assert r["pos_enu_m"].shape == (4, 2, 3)
    np.testing.assert_allclose(r["pos_enu_m"][2, 1], [-2, -4, -6])
    np.testing.assert_allclose(r["dist_enu_m_s2"][3, 0], [8, 11, 14])
    assert np.isnan(r["cmd_accel_enu_m_s2"]).all()
    assert r["custom_mode"].dtype == np.uint32 and r["custom_mode"][0, 0] == 0x00060000
    assert r["armed"].dtype == bool and r["armed"][:, 0].all() and not r["armed"][:, 1].any()
    assert r["meta"] == {"scenario": "x", "lockstep": True}


def test_empty_record_is_well_formed(tmp_path: Path) -> None:
    p = tmp_path / "empty"
    write_npz_atomic(p, GroundTruth([1, 2, 3]).arrays())
    r = read_npz(p)  # written at exactly the given path
    assert r["pos_enu_m"].shape == (0, 3, 3) and r["custom_mode"].shape == (0, 3)


def test_rewrite_replaces_atomically(tmp_path: Path) -> None:
    p = tmp_path / "t.npz"
    gt = GroundTruth([1])
    gt.append(0.0, [_state(0, 0, False)])
    write_npz_atomic(p, gt.arrays())
    gt.append(0.02, [_state(1, 0, False)])
    write_npz_atomic(p, gt.arrays())
    assert read_npz(p)["t_s"].shape == (2,)


def test_wrong_row_width_is_refused() -> None:
    with pytest.raises(ValueError, match="states"):
        GroundTruth([1, 2]).append(0.0, [_state(0, 0, False)])


def _reference(rows: list[list[_S]], n: int) -> dict[str, np.ndarray]:
    """The columns built the plain way: every row converted vehicle by vehicle."""

    def vec(x: object) -> np.ndarray:
        try:
            return np.asarray(x, dtype=float).reshape(3)
        except (TypeError, ValueError):
            return np.full(3, np.nan)

    out = {
        k: np.array([[vec(getattr(s, k)) for s in r] for r in rows]).reshape(-1, n, 3)
        for k in ("pos_enu_m", "vel_enu_m_s", "acc_enu_m_s2", "cmd_accel_enu_m_s2")
    }
    out["custom_mode"] = np.array([[s.custom_mode for s in r] for r in rows])
    return out


def test_saves_during_the_flight_give_the_same_columns_bit_for_bit(tmp_path: Path) -> None:
    """``arrays()`` stacks only the rows since its last call; a vehicle whose vector is not a
    3-vector (None, the wrong length) gets NaN in that row, as before; the arrays handed out
    are read-only (the record's own) and compressed and plain saves read back the same."""
    rng = np.random.default_rng(3)

    def state(k: int) -> _S:
        v = rng.normal(size=3)
        cmd = None if k % 3 == 0 else (v if k % 5 else np.zeros(2))
        return _S(v, v * 2, v * 3, cmd, v + 4, v - 5, k % 7, bool(k % 2))  # type: ignore[arg-type]

    gt = GroundTruth([1, 2, 4])
    rows: list[list[_S]] = []
    snaps = []
    for t in range(25):
        row = [state(3 * t + j) for j in range(3)]
        rows.append(row)
        gt.append(t * 0.02, row)
        if t in (0, 9, 10, 24):
            snaps.append((t + 1, gt.arrays()))
    for n_rows, arr in snaps:
        ref = _reference(rows[:n_rows], 3)
        for k, v in ref.items():
            np.testing.assert_array_equal(arr[k], v)
            assert arr[k].shape[0] == n_rows
    last = snaps[-1][1]
    assert np.isnan(last["cmd_accel_enu_m_s2"][0, 0]).all()  # None
    assert np.isnan(last["cmd_accel_enu_m_s2"][1, 2]).all()  # 2 components
    with pytest.raises(ValueError):
        last["pos_enu_m"][0, 0, 0] = 1.0
    write_npz_atomic(tmp_path / "a.npz", last)
    write_npz_atomic(tmp_path / "b.npz", last, compress=False)
    a, b = read_npz(tmp_path / "a.npz"), read_npz(tmp_path / "b.npz")
    for k in last:
        np.testing.assert_array_equal(a[k], b[k])
    assert (tmp_path / "b.npz").stat().st_size > (tmp_path / "a.npz").stat().st_size
