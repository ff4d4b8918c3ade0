"""The companion's flight record saved in segments during the flight (companion.record): every
row reaches the disk exactly once, a crash leaves every row up to the last periodic save
readable, the exit writes the one complete file and removes the segments, and a new flight
under the same path never mixes with the previous one's rows."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.app import CompanionApp
from companion.config import companion_config
from companion.core import CompanionCore
from companion.record import (
    FlightRecord,
    consolidate_record,
    finish_record,
    load_record,
    parts_dir,
    segment_paths,
    write_segment,
)
from companion.transport import open_stream
from formation.scenario import load_scenario
from tests.helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[1]


def _rows(rec: FlightRecord, a: int, b: int) -> None:
    for i in range(a, b):
        rec.append(0.02 * i, 3, e=[i, 0, 0], bearings={1: [1.0, 0.0, 0.0]})


def test_segments_hold_every_row_once_and_the_late_fill_of_the_last_row() -> None:
    rec = FlightRecord(3, [1, 2], {"role": "follower"})
    assert rec.segment() is None
    _rows(rec, 0, 5)
    seg = rec.segment()
    assert seg is not None
    a, b, arrays = seg
    assert (a, b) == (0, 4)  # the last row may still get its setpoint and latency
    assert np.array_equal(arrays["t_s"], 0.02 * np.arange(4))
    assert int(arrays["row0"]) == 0 and json.loads(str(arrays["meta_json"]))["role"] == "follower"
    assert rec.segment() is not None  # not marked saved: offered again
    rec.mark_saved(b)
    rec.update_last(latency_ms=7.5)  # row 4, after the segment
    _rows(rec, 5, 7)
    seg2 = rec.segment()
    assert seg2 is not None and seg2[:2] == (4, 6)
    assert seg2[2]["latency_ms"][0] == 7.5


def test_a_crash_leaves_the_saved_segments_readable_and_consolidation_joins_them(
    tmp_path: Path,
) -> None:
    p = tmp_path / "companion-3.npz"
    rec = FlightRecord(3, [1, 2], {"role": "follower"})
    for a, b in ((0, 700), (700, 1500), (1500, 1501)):
        _rows(rec, a, b)
        rec.meta["rejected"] = {"stale": b}
        seg = rec.segment()
        if seg is not None:
            write_segment(p, seg[0], seg[2])
            rec.mark_saved(seg[1])
    # "crash": no final file, three segments on disk (rows 0-698, 699-1498, 1499)
    assert not p.exists() and len(segment_paths(p)) == 3
    cols, meta = load_record(p)
    assert np.array_equal(cols["t_s"], 0.02 * np.arange(1500))  # all but the unsaved last
    assert np.array_equal(cols["e"][:, 0], np.arange(1500.0))
    assert cols["bearings"].shape == (1500, 2, 3) and list(cols["neighbours"]) == [1, 2]
    assert meta["rejected"] == {"stale": 1501} and "segments" in meta["record"]  # the last
    assert consolidate_record(p)
    assert p.exists() and not parts_dir(p).exists()
    cols2, _ = load_record(p)
    assert np.array_equal(cols2["t_s"], cols["t_s"])
    assert not consolidate_record(p)  # nothing left to do


def test_the_final_file_wins_over_segments_left_by_a_crash_while_finishing(
    tmp_path: Path,
) -> None:
    p = tmp_path / "r.npz"
    rec = FlightRecord(3, [1], {})
    _rows(rec, 0, 10)
    seg = rec.segment()
    assert seg is not None
    write_segment(p, seg[0], seg[2])
    finish_record(p, rec.snapshot())
    assert not parts_dir(p).exists()
    assert len(load_record(p)[0]["t_s"]) == 10
    write_segment(p, 0, seg[2])  # as if removing the segments had been interrupted
    assert len(load_record(p)[0]["t_s"]) == 10 and "record" not in load_record(p)[1]


async def test_the_app_saves_segments_then_the_complete_file(tmp_path: Path) -> None:
    sc = load_scenario(ROOT / "configs" / "small5.yaml")
    p = tmp_path / "c3.npz"
    # a previous flight's record and segments under the same path
    old = FlightRecord(3, [1], {"old": True})
    _rows(old, 0, 50)
    finish_record(p, old.snapshot())
    seg = old.segment()
    assert seg is not None
    write_segment(p, 0, seg[2])
    link = await open_stream(f"udpin://127.0.0.1:{free_udp_port()}")
    try:
        app = CompanionApp(CompanionCore(sc, companion_config(sc, 3)), link, None, p)
        rec = app.core.record
        _rows(rec, 0, 20)
        await app.save_record()
        assert not p.exists()  # the old flight's file is gone with its segments
        assert len(segment_paths(p)) == 1
        assert np.array_equal(load_record(p)[0]["t_s"], 0.02 * np.arange(19))
        _rows(rec, 20, 30)
        await app.save_record()
        assert len(segment_paths(p)) == 2
        assert np.array_equal(load_record(p)[0]["t_s"], 0.02 * np.arange(29))
        await app.save_record(final=True)
    finally:
        await link.aclose()
    assert not parts_dir(p).exists()
    cols, meta = load_record(p)
    assert np.array_equal(cols["t_s"], 0.02 * np.arange(30)) and "old" not in meta
    assert sorted(q.name for q in tmp_path.iterdir()) == ["c3.npz"]  # the old one replaced


async def test_a_restart_keeps_the_unfinished_record_of_the_crashed_flight(
    tmp_path: Path,
) -> None:
    sc = load_scenario(ROOT / "configs" / "small5.yaml")
    p = tmp_path / "vehicle3.npz"
    for k in (1, 2):  # two crashed flights, each leaving segments only
        old = FlightRecord(3, [1], {"flight": k})
        _rows(old, 0, 10 * k + 1)
        seg = old.segment()
        assert seg is not None
        write_segment(p, 0, seg[2])
        link = await open_stream(f"udpin://127.0.0.1:{free_udp_port()}")
        try:
            app = CompanionApp(CompanionCore(sc, companion_config(sc, 3)), link, None, p)
            _rows(app.core.record, 0, 3)
            await app.save_record()
        finally:
            await link.aclose()
        kept = tmp_path / f"vehicle3.crashed-{k}.npz"
        cols, meta = load_record(kept)
        assert len(cols["t_s"]) == 10 * k and meta["flight"] == k
        assert np.array_equal(load_record(p)[0]["t_s"], 0.02 * np.arange(2))  # the new one's
        for q in segment_paths(p):  # as if this flight crashed too
            q.unlink()


@pytest.mark.integration
def test_a_killed_companion_leaves_its_record_in_segments(tmp_path: Path) -> None:
    """The process, SIGKILLed after a few periodic saves: the segments are on disk and read."""
    p = tmp_path / "c3.npz"
    code = f"""
import asyncio, os, signal
from pathlib import Path
from companion.app import CompanionApp
from companion.config import companion_config
from companion.core import CompanionCore
from companion.transport import open_stream
from formation.scenario import load_scenario
sc = load_scenario({str(ROOT / "configs" / "small5.yaml")!r})
async def main():
    link = await open_stream("udpin://127.0.0.1:{free_udp_port()}")
    app = CompanionApp(CompanionCore(sc, companion_config(sc, 3)), link, None, Path({str(p)!r}))
    for k in range(3):
        for i in range(100 * k, 100 * k + 100):
            app.core.record.append(0.02 * i, 3)
        await app.save_record()
    os.kill(os.getpid(), signal.SIGKILL)
asyncio.run(main())
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=60)
    assert r.returncode == -signal.SIGKILL
    assert not p.exists() and len(segment_paths(p)) == 3
    cols, _ = load_record(p)
    assert np.array_equal(cols["t_s"], 0.02 * np.arange(299))
