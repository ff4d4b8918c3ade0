"""Shim partitions (``sitl-shim --vehicles``): the pure parts (ids, truth codec, the other
partitions' truth carried forward) and two partitions over a real Mosquitto, whose vehicles
measure bearings to each other."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest

from formation.errors import ConfigError
from sitl_shim.cli import main as shim_main
from sitl_shim.cli import partition_record_path
from sitl_shim.partition import (
    RemoteTruth,
    TruthMessage,
    TruthPayloadError,
    boundary,
    decode_truth,
    encode_truth,
    label_of,
    parse_vehicles,
    remote_of,
)
from sitl_shim.sensors import decode_frame
from sitl_shim.server import Shim, ShimOptions
from tests.helpers import until
from tests.shim_support import PAPER, free_udp_base_port, running_shim, small_world

IDS = tuple(range(1, 11))
MAX_AGE_S = 1.0


# -- --vehicles --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "ids", "label"),
    [
        ("1-5", (1, 2, 3, 4, 5), "1-5"),
        ("3", (3,), "3"),
        (" 7-8, 1-2 ,5", (1, 2, 5, 7, 8), "1-2,5,7-8"),
        ("1-10", IDS, "1-10"),
    ],
)
def test_vehicles_ranges_and_commas(text: str, ids: tuple[int, ...], label: str) -> None:
    p = parse_vehicles(text, IDS)
    assert p.ids == ids
    assert p.label == label


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "is empty"),
        ("  ", "is empty"),
        ("1-", r"expected ids or ranges like 1-50 or 1-5,9, got '1-' in '1-'"),
        ("a", "got 'a'"),
        ("1,,2", "got ''"),
        ("5-2", "range '5-2' in '5-2' runs backwards"),
        ("1-3,3", "agent 3 is listed twice in '1-3,3'"),
        ("1-4,2-6", "agent 2 is listed twice"),
        ("9-12", r"names agent ids the scenario does not have: 11-12 \(its agents: 1-10\)"),
        ("0", "does not have: 0"),
    ],
)
def test_bad_vehicles_name_the_option_and_value(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as exc:
        parse_vehicles(text, IDS)
    assert exc.value.field == "--vehicles"


def test_cli_refuses_bad_vehicles_lockstep_and_the_sim_clock(
    capsys: pytest.CaptureFixture[str],
) -> None:
    base = ["--no-mqtt", "--duration", "0.1"]
    cases = [
        (["--vehicles", "1-3,2", "--clock", "utc"], "--vehicles: agent 2 is listed twice"),
        (["--vehicles", "11", "--clock", "utc"], "does not have: 11"),
        (["--vehicles", "", "--clock", "utc"], "--vehicles: is empty"),
        (["--vehicles", "1-5", "--lockstep"], "--vehicles: a partition cannot run --lockstep"),
        (["--vehicles", "1-5"], "--vehicles: partitions stamp their truth on a clock"),
        (["--vehicles", "1-5", "--clock", "utc", "--truth-max-age", "0"], "--truth-max-age"),
    ]
    for extra, want in cases:
        assert shim_main([str(PAPER), *base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert "sitl-shim: error: " in err and want in err, (extra, err)


def test_a_partition_names_its_record_and_its_graph_edges() -> None:
    assert partition_record_path(Path("out/truth.npz"), "1-60") == Path("out/truth.1-60.npz")
    assert label_of([5, 1, 2, 3, 9, 10]) == "1-3,5,9-10"
    graph = {1: (2, 3), 2: (1,), 3: (1, 4), 4: (3,)}
    assert boundary((1, 2), graph) == (1,)  # 3 measures 1; nobody outside measures 2
    assert remote_of((1, 2), graph) == (3,)
    assert boundary((3, 4), graph) == (3,)
    assert remote_of((3, 4), graph) == (1,)


# -- truth codec and the remote tracker ---------------------------------------------------------


def test_truth_payload_round_trips_and_rejects_nonsense() -> None:
    msg = TruthMessage("1-60", 7, 1_718_000_000_020, {17: (1.0, -2.5, 5.0, 0.1, 0.0, -0.2)})
    raw = encode_truth(msg)
    assert decode_truth(raw) == msg
    doc = json.loads(raw)
    assert doc == {
        "v": 1,
        "part": "1-60",
        "seq": 7,
        "t_s": 1718000000.02,
        "truth": {"17": [1.0, -2.5, 5.0, 0.1, 0.0, -0.2]},
    }
    bad = [
        b"{",
        b"[]",
        b'{"v":2}',
        json.dumps({**doc, "part": 3}).encode(),
        json.dumps({**doc, "seq": 1.5}).encode(),
        json.dumps({**doc, "t_s": -1}).encode(),
        json.dumps({**doc, "truth": {"17": [1, 2, 3]}}).encode(),
        json.dumps({**doc, "truth": {"x": [1, 2, 3, 4, 5, 6]}}).encode(),
        b'{"v":1,"part":"a","seq":1,"t_s":1,"truth":{"1":[1,2,3,4,5,NaN]}}',
    ]
    for b in bad:
        with pytest.raises(TruthPayloadError):
            decode_truth(b)


def _truth(t_ms: int, truth: dict[int, tuple[float, ...]], part: str = "3-4") -> bytes:
    return encode_truth(TruthMessage(part, 1, t_ms, truth))  # type: ignore[arg-type]


def test_remote_truth_is_carried_with_its_velocity_and_dropped_when_stale() -> None:
    graph = {1: (2, 3), 2: (1, 4), 3: (1,), 4: (2,)}
    rt = RemoteTruth((1, 2), graph, max_age_s=0.1)
    assert rt.remote == {3, 4}
    rt.on_payload(_truth(10_000, {3: (1.0, 2.0, 3.0, 1.0, -2.0, 0.5), 1: (9, 9, 9, 0, 0, 0)}))
    p = rt.positions(10_040)  # 40 ms later: carried forward
    np.testing.assert_allclose(p[3], [1.04, 1.92, 3.02], atol=1e-12)
    assert 4 not in p and 1 not in p  # never heard of 4; our own 1 is not taken from others
    assert rt.stats.missing == 1 and rt.stats.stale == 0  # 2 → 4 left out
    p = rt.positions(9_990)  # a sample newer than the frame: carried back
    np.testing.assert_allclose(p[3], [0.99, 2.02, 2.995], atol=1e-12)
    assert rt.positions(10_101) == {}  # 101 ms old: stale, no bearing from a guessed position
    assert rt.stats.stale == 1 and rt.stats.missing == 3
    rt.on_payload(_truth(9_000, {3: (0, 0, 0, 0, 0, 0)}))  # reordered: older than held
    assert rt.stats.old == 1
    rt.on_payload(b"garbage")
    assert rt.stats.bad == 1
    rt.count_bearings([[2, 3], [1]])
    assert rt.stats.bearings == 1
    s = rt.stats.summary()
    assert s["age_ms_p50"] == pytest.approx(15.0) and s["age_ms_max"] == pytest.approx(40.0)


def test_a_partition_runs_only_its_vehicles_on_the_world_port_layout() -> None:
    world = small_world(4)
    shim = Shim(world, ShimOptions(mqtt=False, clock="utc", vehicles=(3, 4)))
    assert shim.ids == (3, 4) and set(shim.vehicles) == {3, 4}
    assert shim.remote is not None and shim.remote.remote == {1, 2}
    assert shim.boundary == (3, 4)  # complete graph: 1 and 2 measure both
    assert shim.mqtt.identifier == f"sitl-shim-{world.fleet}-3-4"
    with pytest.raises(ConfigError, match="--vehicles: a partition cannot run --lockstep"):
        Shim(world, ShimOptions(mqtt=False, lockstep=True, vehicles=(1,)))


# -- two partitions over Mosquitto -----------------------------------------------------------


@pytest.mark.integration
async def test_two_partitions_measure_bearings_across(mosquitto: tuple[str, int]) -> None:
    """Vehicle 1 (partition A) gets frames with bearings to 3 and 4 (partition B) that match the
    geometry (noise 0); with B stopped those bearings vanish and are counted, never guessed."""
    from tests.test_shim_mqtt import Collector

    host, port = mosquitto
    world = small_world(4, ("fleet=tpart1", "sensors.noise_deg=0", "sensors.dropout=0"))
    base = free_udp_base_port(4)

    def opts(ids: tuple[int, ...]) -> ShimOptions:
        # hovering vehicles: a remote truth 1 s old is still exact (and a loaded CI machine can
        # hold one event loop with two shims for more than the default 0.1 s)
        return ShimOptions(
            broker_host=host,
            broker_port=port,
            base_port=base,
            clock="utc",
            vehicles=ids,
            truth_max_age_s=MAX_AGE_S,
        )

    col = await asyncio.to_thread(Collector, host, port, "swarm/tpart1/#")
    try:
        async with running_shim(world, opts((1, 2))) as a:
            # B not started yet: 1 measures 2 only, and 3 and 4 are counted as missing
            await col.until(lambda m: sum(t.endswith("/1/bearings") for t, _ in m) >= 10, 5.0)
            alone = [decode_frame(p) for t, p in col.msgs if t.endswith("/1/bearings")]
            assert len(alone) >= 10 and all(set(f.bearings) == {2} for f in alone)
            assert a.remote is not None and a.remote.stats.missing >= 2 * 10
            assert a.remote.stats.stale == 0 and a.remote.stats.bearings == 0
            col.msgs.clear()
            async with running_shim(world, opts((3, 4))) as b:

                def with_remote(msgs: list[tuple[str, bytes]]) -> bool:
                    return (
                        sum(1 for t, p in msgs if t.endswith("/1/bearings") and b'"3"' in p) >= 20
                    )

                await col.until(with_remote, 10.0)
                truth = {
                    **{i: np.asarray(v.snapshot().pos_enu_m) for i, v in a.vehicles.items()},
                    **{i: np.asarray(v.snapshot().pos_enu_m) for i, v in b.vehicles.items()},
                }
                assert b.remote is not None and b.remote.stats.bearings > 0  # B sees A too
            msgs = list(col.msgs)
            # B gone: once its last truth is MAX_AGE_S old, 3 and 4 are left out and counted
            rs = a.remote.stats
            stale0 = rs.stale
            await until(lambda: rs.stale - stale0 >= 2 * 10, 10.0 + MAX_AGE_S, "stale truth")
            col.msgs.clear()
            n0 = rs.bearings

            def later(m: list[tuple[str, bytes]]) -> bool:
                n = sum(1 for t, _ in m if t.endswith("/1/bearings"))
                return n >= 10 and any(b'"partition":"1-2"' in p for _, p in m)

            await col.until(later, 10.0)
            after_stop = [decode_frame(p) for t, p in col.msgs if t.endswith("/1/bearings")]
            statuses = [json.loads(p) for t, p in col.msgs if t.endswith("/shim/status")]
    finally:
        col.close()
    frames = [decode_frame(p) for t, p in msgs if t.endswith("/1/bearings")]
    cross = [f for f in frames if 3 in f.bearings]
    assert len(cross) >= 20
    for f in cross:
        assert set(f.bearings) == {2, 3, 4}
        for j in (3, 4):
            d = truth[j] - truth[1]
            want = d / np.linalg.norm(d)
            err = math.acos(float(np.clip(np.dot(f.bearings[j], want), -1.0, 1.0)))
            assert err < 1e-3, (j, f.bearings[j], want)  # hovering; truth rounded to 0.1 mm
    # truth topics: one per partition, only the vehicles the other side measures
    truth_topics = {t for t, _ in msgs if "/shim/truth/" in t}
    assert truth_topics == {"swarm/tpart1/shim/truth/1-2", "swarm/tpart1/shim/truth/3-4"}
    # B gone: 1's frames keep 2 and lose 3 and 4 (no bearing from a guessed position)
    assert len(after_stop) >= 10 and all(set(f.bearings) == {2} for f in after_stop)
    assert rs.bearings == n0
    mine = [s for s in statuses if s.get("partition") == "1-2"]
    assert mine and set(mine[-1]["vehicles"]) == {"1", "2"}
    assert mine[-1]["remote"]["stale"] + mine[-1]["remote"]["missing"] > 0


# -- records ---------------------------------------------------------------------------------


class _State:
    def __init__(self, pos: tuple[float, float, float], mode: int = 0) -> None:
        self.pos_enu_m = pos
        self.vel_enu_m_s = (1.0, 0.0, 0.0)
        self.acc_enu_m_s2 = self.cmd_accel_enu_m_s2 = (0.0, 0.0, 0.0)
        self.cmd_vel_enu_m_s = self.dist_enu_m_s2 = (0.0, 0.0, 0.0)
        self.custom_mode = mode
        self.armed = True


def test_partition_records_merge_on_the_fleet_clock(tmp_path: Path) -> None:
    """Two partitions' rows 5 ms apart on UTC: the merged record has both vehicles on the first
    one's rows, the second's positions interpolated, modes held; fleet report reads it."""
    from fleet.report import _load_truth, has_truth
    from sitl_shim.record import GroundTruth, merge_partitions, read_npz, write_npz_atomic

    a = GroundTruth((3, 1), {"partition": "1,3"})
    b = GroundTruth((2,), {"partition": "2"})
    for k in range(5):
        t = 1000.0 + 0.02 * k
        a.append(0.02 * k, [_State((t, 0, 0)), _State((-t, 0, 0))], t)  # x = fleet time
        b.append(7.0 + 0.02 * k, [_State((2 * (t + 0.005), 0, 0), mode=k)], t + 0.005)
    m = merge_partitions([a.arrays(), b.arrays()])
    assert m["ids"].tolist() == [1, 2, 3]
    tf = m["t_fleet_s"]
    np.testing.assert_allclose(tf, 1000.0 + 0.02 * np.arange(1, 5))  # within b's span
    np.testing.assert_allclose(m["t_s"], tf)
    np.testing.assert_allclose(m["pos_enu_m"][:, 0, 0], -tf)
    np.testing.assert_allclose(m["pos_enu_m"][:, 1, 0], 2 * tf, atol=1e-9)  # interpolated
    np.testing.assert_allclose(m["pos_enu_m"][:, 2, 0], tf)
    assert m["custom_mode"][:, 1].tolist() == [0, 1, 2, 3]  # held from the row before
    assert [p["partition"] for p in json.loads(str(m["meta_json"]))["partitions"]] == ["1,3", "2"]
    with pytest.raises(ValueError, match="more than one record"):
        merge_partitions([a.arrays(), a.arrays()])
    no_fleet = GroundTruth((4,))
    no_fleet.append(0.0, [_State((0, 0, 0))])
    with pytest.raises(ValueError, match="only partitions on the UTC clock"):
        merge_partitions([a.arrays(), no_fleet.arrays()])
    # as fleet report finds them: truth.<ids>.npz beside a missing truth.npz
    write_npz_atomic(tmp_path / "truth.1,3.npz", a.arrays())
    write_npz_atomic(tmp_path / "truth.2.npz", b.arrays())
    assert has_truth(tmp_path)
    got, _ = _load_truth(tmp_path)
    np.testing.assert_allclose(got["pos_enu_m"], m["pos_enu_m"])
    assert read_npz(tmp_path / "truth.2.npz")["ids"].tolist() == [2]


def test_the_launcher_merges_two_partitions_statuses() -> None:
    """fleet's LaunchCore sees every vehicle when two partitions publish shim/status."""
    from fleet.launch_core import LaunchCore, Timeouts
    from formation.scenario import load_scenario

    sc = load_scenario(PAPER.parent / "small5.yaml")
    core = LaunchCore(sc, 10.0, Timeouts(), now_s=0.0)
    pos = sc.desired_positions()
    for part in ((1, 2), (3, 4, 5)):
        assert core.e_m_now() is None  # not every vehicle known yet
        veh = {str(i): {"mode": "HOLD", "armed": True, "pos": list(pos[i - 1])} for i in part}
        doc = {"v": 1, "t_s": 1.7e9, "partition": label_of(part), "vehicles": veh}
        core.on_message(f"swarm/{sc.fleet}/shim/status", json.dumps(doc).encode(), 1.0)
    assert set(core.shim_pos) == {1, 2, 3, 4, 5}
    assert core.e_m_now() == pytest.approx(0.0, abs=1e-6)


def test_partitioned_sensors_draw_the_bearings_one_shim_draws() -> None:
    """Each vehicle's noise stream is its own (seed, id): split over two partitions, with every
    remote neighbour known, the frames are the whole fleet's, bit for bit."""
    from sitl_shim.sensors import BearingSensors

    world = small_world(6, ("sensors.noise_deg=0.5", "sensors.dropout=0.2"))
    graph = {i: world.neighbours(i) for i in world.ids}
    rng = np.random.default_rng(3)
    pos = [{i: rng.uniform(-5, 5, 3) for i in world.ids} for _ in range(20)]
    whole = BearingSensors(world.sensors, graph, seed=world.seed)
    parts = [
        BearingSensors(world.sensors, {i: graph[i] for i in ids}, seed=world.seed)
        for ids in ((1, 2, 3), (4, 5, 6))
    ]
    for k, p in enumerate(pos):
        want = {f.id: f.bearings for f in whole.measure(20 * k, p)}
        got = {f.id: f.bearings for s in parts for f in s.measure(20 * k, p)}
        assert got == want
