"""The companion core against the shim's PX4-like vehicle core, exchanging MAVLink bytes in
memory (no sockets, no clock): boot → OFFBOARD → formation → land; stale bearings → Hold →
resume; malformed payloads leave the setpoints untouched; the setpoint equals the formation
core's own computation."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from companion.config import CompanionConfig, companion_config, controller_for, estimator_for
from companion.core import CompanionCore, Outbox
from companion.follower import BearingFollower
from companion.mavlink_codec import MODE_HOLD, MODE_OFFBOARD
from companion.payloads import encode_bearings, encode_command
from companion.record import load_record
from companion.session import Phase
from formation.scenario import Scenario, load_scenario
from sitl_shim.udp import MavlinkCodec as ShimCodec
from sitl_shim.vehicle import Vehicle

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper10.yaml"
DT = 0.001


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario(PAPER)


class Pair:
    """One companion core wired to one shim vehicle; the other agents hover where they
    started. Time is the sim time for both (the test's clock)."""

    def __init__(self, sc: Scenario, agent_id: int, cfg: CompanionConfig | None = None) -> None:
        self.sc = sc
        self.id = agent_id
        a = sc.agent(agent_id)
        self.core = CompanionCore(sc, cfg or companion_config(sc, agent_id, clock="sim"))
        self.veh = Vehicle(agent_id - 1, np.array(a.initial_m), airborne=True)
        self.shim = ShimCodec(agent_id)
        self.t = 0.0
        self.k = 0
        self.others = {j: np.array(sc.agent(j).initial_m) for j in sc.ids if j != agent_id}
        self.frames = True
        self.sent: list[Any] = []  # setpoint messages the vehicle received
        self.shim_in: list[Any] = []  # every message the vehicle received
        self.seq = 0

    def deliver(self, out: Outbox) -> None:
        for b in out.mavlink:
            for msg in self.shim.decode(b):
                self.shim_in.append(msg)
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    self.sent.append(msg)
                for r in self.veh.handle(msg, self.t):
                    self.deliver(self.core.on_mavlink(self.shim.encode(r) or b"", self.t))

    def frame_payload(self) -> bytes:
        p = self.veh.snapshot().pos_enu_m
        bearings = {}
        for j in self.sc.neighbours(self.id):
            d = self.others[j] - p
            bearings[j] = d / np.linalg.norm(d)
        self.seq += 1
        return encode_bearings(self.id, self.seq, round(self.t, 3), bearings)

    def run(self, seconds: float, until: Any = None) -> None:
        n = int(round(seconds / DT))
        for _ in range(n):
            self.k += 1
            self.t = self.k * DT
            self.veh.step(self.t, DT)
            for m in self.veh.telemetry_due(self.t):
                self.deliver(self.core.on_mavlink(self.shim.encode(m) or b"", self.t))
            if self.k % 20 == 0:
                if self.frames:
                    self.deliver(self.core.on_bearings(self.frame_payload(), self.t))
                self.deliver(self.core.tick(self.t))
            if until is not None and until():
                return

    def command(self, cmd: str, **kw: Any) -> list[dict[str, Any]]:
        out = self.core.on_command(encode_command(f"c{self.k}", cmd, **kw), self.t)
        self.deliver(out)
        return [json.loads(m.payload) for m in out.mqtt if m.topic.endswith("/cmd/ack")]


def test_acks_and_status_are_qos_1_telemetry_qos_0(sc: Scenario) -> None:
    """A lost ack makes the ground station hold a flying fleet (and a lost status hides a
    phase change): both must arrive, QoS 1. Telemetry is replaced 5 times a second: QoS 0."""
    core = CompanionCore(sc, companion_config(sc, 3, clock="sim"))
    outs = [
        core.on_command(encode_command("c1", "hold"), 1.0),  # refused: nothing to hold yet
        core.on_command(b'{"v": 1, "cmd_id": "c2", "cmd": "jump"}', 1.1),  # malformed
        core.tick(1.2),
    ]
    pubs = [m for out in outs for m in out.mqtt]
    acks = [m for m in pubs if m.topic.endswith("/cmd/ack")]
    assert [json.loads(m.payload)["cmd_id"] for m in acks] == ["c1", "c2"]
    assert all(m.qos == 1 and not m.retain for m in acks)
    status = [m for m in pubs if m.topic.endswith("/status")]
    assert status and all(m.qos == 1 and m.retain for m in status)
    tel = [m for m in pubs if m.topic.endswith("/telemetry")]
    assert tel and all(m.qos == 0 and not m.retain for m in tel)


def test_boot_to_ready_to_formation_to_landed(sc: Scenario) -> None:
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    assert p.core.session.phase is Phase.READY, p.core.session.history
    assert p.veh.snapshot().custom_mode == MODE_OFFBOARD and p.veh.snapshot().armed
    assert p.t < 3.0  # heartbeat at 1 Hz, streaming 10 setpoints, one mode switch
    ack = p.command("start", t0_s=p.t + 0.5)
    assert ack[0]["ok"] and p.core.session.phase is Phase.FORMATION
    p.run(3.0)
    sp = p.sent[-1]
    assert sp.type_mask == 3135 and sp.coordinate_frame == 1
    assert sp.time_boot_ms == round(p.core.last_frame_t_s * 1000)
    # the vehicle flies the commanded acceleration (ENU → NED once)
    st = p.veh.snapshot()
    assert st.in_offboard
    np.testing.assert_allclose(st.cmd_accel_enu_m_s2, p.core.last_sp.accel, atol=1e-6)
    np.testing.assert_allclose(
        [sp.afx, sp.afy, sp.afz],
        [st.cmd_accel_enu_m_s2[1], st.cmd_accel_enu_m_s2[0], -st.cmd_accel_enu_m_s2[2]],
        atol=1e-6,
    )
    assert np.linalg.norm(p.core.last_sp.accel) > 0.01  # it is really steering
    ack = p.command("land")
    assert ack[0]["ok"] and p.core.session.phase is Phase.LANDING
    p.run(30.0, until=lambda: p.core.session.phase is Phase.LANDED)
    assert p.core.session.phase is Phase.LANDED
    assert not p.veh.snapshot().armed and p.veh.snapshot().pos_enu_m[2] < 0.05


def test_setpoints_equal_the_formation_core_on_the_same_frames(sc: Scenario) -> None:
    """Cross-check: the companion's accelerations are BearingFollower's, frame by frame."""
    p = Pair(sc, 4)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    t0 = p.t + 0.2
    p.command("start", t0_s=t0)
    ref = BearingFollower(
        4,
        sc.desired_bearings_of(4),
        controller_for(sc),
        estimator_for(sc),
    )
    frames: list[tuple[float, dict[int, np.ndarray]]] = []
    orig = p.frame_payload

    def tap() -> bytes:
        b = orig()
        d = json.loads(b)
        frames.append((d["t_s"], {int(j): np.array(g) for j, g in d["bearings"].items()}))
        return b

    p.frame_payload = tap  # type: ignore[method-assign]
    n0 = len(p.sent)
    p.run(2.0)
    sent = p.sent[n0:]
    assert len(sent) >= 99
    got, want = [], []
    for (t, g), m in zip(frames, sent, strict=False):
        assert m.time_boot_ms == round(t * 1000)
        ref.observe(t, g)
        u = ref.command(t).accel_m_s2 if t >= t0 else np.zeros(3)
        want.append(u)
        got.append([m.afy, m.afx, -m.afz])  # NED → ENU
    np.testing.assert_allclose(np.array(got), np.array(want), atol=1e-5)  # float32 on the wire


def test_stale_bearings_then_hold_then_resume(sc: Scenario) -> None:
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.command("start", t0_s=p.t)
    p.run(1.0)
    p.frames = False
    t_stop = p.t
    where = p.veh.snapshot().pos_enu_m
    p.run(3.0, until=lambda: p.veh.snapshot().custom_mode == MODE_HOLD)
    assert p.core.session.phase is Phase.STALE_HOLD
    held_after = p.t - t_stop
    assert 1.4 <= held_after <= 2.0  # bearing timeout 1.0 s + hold_after 0.5 s
    # while stale, the keep-alive held the position where the bearings stopped (never zero
    # acceleration, which drifts on PX4), so no offboard-loss failsafe and no coasting
    sp = p.core.last_sp
    assert sp is not None and sp.kind == "position" and p.sent[-1].type_mask == 3576
    held = sp.pos + p.core.offset_enu
    assert np.linalg.norm(held - where) < 0.3  # the last command ran ≤ stale_after_s + 0.25 s
    np.testing.assert_allclose(p.veh.snapshot().pos_enu_m, held, atol=0.02)
    p.frames = True
    p.run(5.0, until=lambda: p.core.session.phase is Phase.FORMATION)
    assert p.core.session.phase is Phase.FORMATION
    p.run(1.5, until=lambda: p.veh.snapshot().custom_mode == MODE_OFFBOARD)
    assert p.veh.snapshot().custom_mode == MODE_OFFBOARD


def test_malformed_bearings_are_counted_and_do_not_change_the_setpoint(sc: Scenario) -> None:
    bad = [
        b"{oops",
        json.dumps({"v": 2}).encode(),
        encode_bearings(3, 1, 99.0, {2: [1.0, 0.0]}),  # wrong length
        b'{"v":1,"id":3,"seq":1,"t_s":99.0,"bearings":{"2":[NaN,0,1]}}',
        encode_bearings(3, 1, 99.0, {2: [2.0, 0.0, 0.0]}),  # non-unit
        encode_bearings(3, 1, 99.0, {5: [1.0, 0.0, 0.0]}),  # 5 is not a neighbour of 3
        encode_bearings(3, 1, 0.0, {2: [1.0, 0.0, 0.0]}),  # out of order (older)
        encode_bearings(4, 1, 99.0, {2: [1.0, 0.0, 0.0]}),  # wrong id
    ]
    clean, dirty = Pair(sc, 3), Pair(sc, 3)
    for q in (clean, dirty):
        q.run(10.0, until=lambda q=q: q.core.session.phase is Phase.READY)
    assert clean.t == dirty.t
    for q in (clean, dirty):
        q.command("start", t0_s=q.t)
    orig = dirty.frame_payload

    def with_garbage() -> bytes:
        good = orig()
        for b in bad:
            out = dirty.core.on_bearings(b, dirty.t)
            assert out.mavlink == [] and out.mqtt == []
        return good

    dirty.frame_payload = with_garbage  # type: ignore[method-assign]
    n0c, n0d = len(clean.sent), len(dirty.sent)
    clean.run(1.0)
    dirty.run(1.0)
    a = [(m.time_boot_ms, m.afx, m.afy, m.afz) for m in clean.sent[n0c:]]
    b = [(m.time_boot_ms, m.afx, m.afy, m.afz) for m in dirty.sent[n0d:]]
    assert a == b and len(a) == 50
    rej = dict(dirty.core.validator.rejected)
    assert rej == {
        "bad_json": 50,
        "wrong_version": 50,
        "wrong_length": 50,
        "nan": 50,
        "non_unit": 50,
        "unknown_neighbour": 50,
        "out_of_order": 50,
        "wrong_id": 50,
    }
    tel = json.loads(dirty.core.telemetry().encode())
    assert tel["rejected"]["nan"] == 50


def test_leader_flies_its_reference_position_with_velocity_feed_forward(sc: Scenario) -> None:
    """Before t0 a leader holds its initial position; from t0 it tracks p0 + ∫v_r as position
    setpoints with v_r as feed-forward (type_mask 3520), so that the autopilot's position loop
    corrects whatever its velocity tracking drifts."""
    p = Pair(sc, 1)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    t0 = p.t + 1.0
    p.command("start", t0_s=t0)
    p.run(0.5)
    m = p.sent[-1]
    home = np.array([1.0, 1.0, 0.0])  # leader 1 starts at (1, 1, 5): its local origin
    assert m.type_mask == 3576
    np.testing.assert_allclose([m.y, m.x, -m.z], np.array([1.0, 1.0, 5.0]) - home, atol=1e-6)
    p.run(2.0)
    m = p.sent[-1]
    t = m.time_boot_ms / 1000.0
    ref = sc.agent(1).reference()
    assert ref is not None and m.type_mask == 3520
    v = ref.velocity(t - t0)
    np.testing.assert_allclose([m.vy, m.vx, -m.vz], v, atol=1e-6)
    want = np.array([1.0, 1.0, 5.0]) - home + ref.displacement(t - t0)
    np.testing.assert_allclose([m.y, m.x, -m.z], want, atol=1e-5)
    np.testing.assert_allclose(p.veh.snapshot().vel_enu_m_s, v, atol=0.02)
    np.testing.assert_allclose(p.veh.snapshot().pos_enu_m, want + home, atol=0.01)


def test_pilot_mode_change_is_respected(sc: Scenario) -> None:
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.command("start", t0_s=p.t)
    p.run(0.5)
    ap = mav2.MAVLink(None, srcSystem=255, srcComponent=190)  # a ground station
    p.veh.handle(ap.command_long_encode(3, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0), p.t)
    p.run(2.0)
    assert p.core.session.phase is Phase.EXTERNAL
    n = len([m for m in p.sent])
    p.run(3.0)
    assert p.veh.snapshot().custom_mode == MODE_HOLD  # not fought
    assert len(p.sent) == n  # and nothing streamed: PX4 cannot slip back into OFFBOARD


def test_record_has_the_contract_columns(sc: Scenario, tmp_path: Path) -> None:
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.run(0.3)
    p.command("start", t0_s=p.t)
    p.run(1.0)
    p.core.on_bearings(b"garbage", p.t)
    p.core.refresh_meta()
    p.core.record.save(tmp_path / "r.npz")
    cols, meta = load_record(tmp_path / "r.npz")
    T = len(cols["t_s"])
    assert T == len(p.core.record) >= 50
    k = len(sc.neighbours(3))
    for name, shape in (
        ("e", (T, 3)),
        ("eps", (T, 3)),
        ("accel_cmd_enu", (T, 3)),
        ("vel_cmd_enu", (T, 3)),
        ("saturated", (T,)),
        ("healthy", (T,)),
        ("phase", (T,)),
        ("neighbours", (k,)),
        ("bearings", (T, k, 3)),
    ):
        assert cols[name].shape == shape, name
    assert list(cols["neighbours"]) == list(sc.neighbours(3))
    assert np.all(np.diff(cols["t_s"]) > 0)
    assert meta["rejected"] == {"bad_json": 1} and meta["role"] == "follower"
    assert meta["phase_names"][str(int(Phase.FORMATION))] == "formation"
    f = cols["phase"] == int(Phase.FORMATION)
    assert f.sum() >= 45 and np.all(np.isfinite(cols["accel_cmd_enu"][f]))
    assert np.all(np.isnan(cols["vel_cmd_enu"][f])) and np.all(np.isnan(cols["pos_cmd_enu"][f]))
    r = cols["phase"] == int(Phase.READY)  # holding the initial position, in the scenario frame
    assert r.sum() >= 1
    np.testing.assert_allclose(cols["pos_cmd_enu"][r], [sc.agent(3).initial_m] * r.sum())
    np.testing.assert_allclose(cols["pos_est_enu"][r], [sc.agent(3).initial_m] * r.sum(), atol=0.2)
    np.testing.assert_allclose(np.linalg.norm(cols["bearings"][-1], axis=1), 1.0, atol=1e-9)


def test_the_record_keeps_the_rates_the_command_used() -> None:
    """``rates`` in the record are the estimates the command read, so ``eps = −Σ_j w_j ġ_j``
    holds row by row, also for ``input_kalman`` with a lead (paper10-camera), whose prediction
    changes once the new command is noted (recorded after it, the rates were up to 0.005 off)."""
    sc = load_scenario(ROOT / "configs" / "paper10-camera.yaml")
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.command("start", t0_s=p.t + 0.2)
    p.run(3.0)
    cols = p.core.record.arrays()
    nb = list(cols["neighbours"])
    leaders = {a.id for a in sc.agents if a.role == "leader"}
    w = np.array([sc.controller.leader_weight if j in leaders else 1.0 for j in nb])
    f = (cols["phase"] == int(Phase.FORMATION)) & cols["healthy"]
    f &= np.isfinite(cols["rates"]).all(axis=(1, 2)) & np.isfinite(cols["eps"]).all(axis=1)
    assert f.sum() >= 100 and w.max() > 1.0  # a weighted leader edge is among them
    want = -(cols["rates"][f] * w[None, :, None]).sum(axis=1)
    np.testing.assert_allclose(cols["eps"][f], want, rtol=1e-12, atol=1e-15)
    assert np.abs(cols["eps"][f]).max() > 1e-3  # the vehicle moved: the rates are not all 0


def test_periodic_drive_stamps_setpoints_with_the_synced_autopilot_clock(sc: Scenario) -> None:
    cfg = companion_config(sc, 3, drive="periodic", clock="sim")
    p = Pair(sc, 3, cfg)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    assert p.core.session.phase is Phase.READY
    assert p.core.timesync.synced  # the vehicle answered our TIMESYNC
    offset_ns = p.core.timesync.offset_ns
    assert offset_ns is not None and abs(offset_ns) < 1e6  # same clock in this test
    p.command("start", t0_s=p.t)
    n0 = len(p.sent)
    p.run(2.0)
    sent = p.sent[n0:]
    assert 95 <= len(sent) <= 105  # control_hz = 50
    stamps = np.array([m.time_boot_ms for m in sent], dtype=float)
    assert np.all(np.diff(stamps) > 0)
    np.testing.assert_allclose(np.diff(stamps), 20.0, atol=2.0)
    assert abs(stamps[-1] - p.t * 1000.0) <= 21.0
    assert p.core.session.phase is Phase.FORMATION
    assert np.linalg.norm([sent[-1].afx, sent[-1].afy, sent[-1].afz]) > 0.0


def test_set_controller_switches_the_law(sc: Scenario) -> None:
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    ack = p.command("set-controller", controller="pd")
    assert ack[0]["ok"] and p.core.controller_kind == "pd"
    assert p.core.follower is not None and p.core.follower.controller.kind == "pd"
    assert json.loads(p.core.status_payload())["controller"] == "pd"


def test_a_failing_record_write_keeps_the_previous_file(sc: Scenario, tmp_path: Path) -> None:
    p = Pair(sc, 3)
    p.run(1.0)
    path = tmp_path / "r.npz"
    p.core.record.save(path)
    before = path.read_bytes()

    class Boom:
        def __array__(self, *a: Any, **k: Any) -> Any:
            raise RuntimeError("disk on fire")

    snap = p.core.record.snapshot()
    snap["t_s"] = Boom()  # type: ignore[assignment]
    from companion.record import write_npz_atomic

    with pytest.raises(RuntimeError):
        write_npz_atomic(path, snap)
    assert path.read_bytes() == before
    assert [f.name for f in tmp_path.iterdir()] == ["r.npz"]  # no temporary left behind


def test_takeoff_from_the_ground_then_offboard(sc: Scenario) -> None:
    """--takeoff against a vehicle spawned on the ground: arm, NAV_TAKEOFF, Hold, OFFBOARD."""
    cfg = companion_config(sc, 3, takeoff=True, clock="sim")
    p = Pair(sc, 3, cfg)
    p.veh = Vehicle(2, np.array(sc.agent(3).initial_m), airborne=False)
    assert not p.veh.snapshot().armed
    seen: list[Phase] = []

    def ready() -> bool:
        ph = p.core.session.phase
        if not seen or seen[-1] is not ph:
            seen.append(ph)
        return ph is Phase.READY

    p.run(40.0, until=ready)
    assert p.core.session.phase is Phase.READY, (seen, p.veh.snapshot())
    assert Phase.TAKEOFF in seen and seen.index(Phase.TAKEOFF) < seen.index(Phase.SWITCHING)
    st = p.veh.snapshot()
    assert st.armed and st.custom_mode == MODE_OFFBOARD and st.pos_enu_m[2] > 2.0


def test_a_sensor_clock_restart_resets_the_estimators(sc: Scenario) -> None:
    p = Pair(sc, 3)
    p.run(3.0)
    assert p.core.follower is not None
    est = p.core.follower.estimators[2]
    assert est.t_s is not None and est.t_s > 2.0
    g = {2: [1.0, 0.0, 0.0], 4: [0.0, 1.0, 0.0], 8: [0.0, 0.0, 1.0]}
    for k in range(25):
        p.core.on_bearings(encode_bearings(3, k, 0.02 * (k + 1), g), p.t)
    assert p.core.validator.restarts == 1
    assert p.core.follower.estimators[2].t_s == 0.5  # the new timeline is being followed


def test_with_a_geodetic_origin_the_local_frame_is_placed_by_the_ekf_origin(sc: Scenario) -> None:
    """With the scenario's origin the companion asks the autopilot where its local origin is
    (GPS_GLOBAL_ORIGIN) and places its frame from it: the form-up then holds the initial
    position in the scenario frame, whatever the vehicle's home."""
    from sitl_shim.vehicle import HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG

    sco = load_scenario(
        PAPER,
        [f"origin={{lat_deg: {HOME_LAT_DEG}, lon_deg: {HOME_LON_DEG}, alt_m: {HOME_ALT_M}}}"],
    )
    p = Pair(sco, 3)
    assert p.core.offset_enu is None and p.core.target_local is None
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    assert p.core.session.phase is Phase.READY, p.core.session.history
    x0, y0, _ = sco.agent(3).initial_m
    assert p.core.offset_enu is not None
    np.testing.assert_allclose(p.core.offset_enu, [x0, y0, 0.0], atol=0.02)
    requested = [m for m in p.shim_in if m.get_type() == "COMMAND_LONG" and m.command == 512]
    assert requested and requested[0].param1 == 49
    p.run(1.0)
    np.testing.assert_allclose(p.veh.snapshot().pos_enu_m, sco.agent(3).initial_m, atol=0.03)


class LaggingPair(Pair):
    """A pair on the utc fleet clock whose bearing frames arrive ``lag`` seconds after their
    stamp (a backlog in the camera pipeline or the broker)."""

    lag = 0.0

    def frame_payload(self) -> bytes:
        p = self.veh.snapshot().pos_enu_m
        bearings = {
            j: (q - p) / np.linalg.norm(q - p)
            for j, q in self.others.items()
            if j in self.sc.neighbours(self.id)
        }
        self.seq += 1
        return encode_bearings(self.id, self.seq, round(self.t - self.lag, 3), bearings)


def test_frames_older_than_max_frame_age_are_refused_and_the_follower_holds(sc: Scenario) -> None:
    """utc clock: a frame that arrives more than companion.max_frame_age_s (0.25 s) after its
    stamp is refused as "old" and counted; with every frame late the follower holds position
    (STALE_HOLD, a position setpoint where it was), and resumes when frames are fresh again.
    The record keeps every accepted frame's age."""
    p = LaggingPair(sc, 3, companion_config(sc, 3, clock="utc"))
    p.lag = 0.1
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.command("start", t0_s=p.t)
    p.run(1.0)
    assert p.core.session.phase is Phase.FORMATION
    assert p.core.validator.rejected["old"] == 0
    age = p.core.record.arrays()["age_ms"]
    np.testing.assert_allclose(age[np.isfinite(age)], 100.0, atol=1.5)
    p.lag = 0.3  # the pipeline falls behind
    where = p.veh.snapshot().pos_enu_m
    p.run(3.0, until=lambda: p.core.session.phase is Phase.STALE_HOLD)
    assert p.core.session.phase is Phase.STALE_HOLD
    assert p.core.validator.rejected["old"] >= 40  # every frame since, at 50 Hz
    sp = p.core.last_sp
    assert sp is not None and sp.kind == "position"
    assert np.linalg.norm(sp.pos + p.core.offset_enu - where) < 0.3
    tel = json.loads(p.core.telemetry().encode())
    assert tel["rejected"]["old"] == p.core.validator.rejected["old"]
    p.lag = 0.05
    p.run(5.0, until=lambda: p.core.session.phase is Phase.FORMATION)
    assert p.core.session.phase is Phase.FORMATION


def test_the_sim_clock_never_refuses_a_frame_as_old(sc: Scenario) -> None:
    """Lockstep frames cannot be late (the simulation waits for their answer); on the sim
    clock the age check is off and the record's age column is NaN."""
    p = LaggingPair(sc, 3)
    p.lag = 1.0
    p.run(3.0)
    assert p.core.validator.rejected["old"] == 0
    assert len(p.core.record) > 100
    assert np.isnan(p.core.record.arrays()["age_ms"]).all()


def test_max_frame_age_must_exceed_the_sensor_latency() -> None:
    from formation.errors import ConfigError

    s = load_scenario(PAPER, ["sensors.latency_s=0.3"])
    with pytest.raises(ConfigError, match=r"companion\.max_frame_age_s.*sensors\.latency_s 0\.3"):
        companion_config(s, 3, clock="utc")
    companion_config(s, 3, clock="sim")  # lockstep frames are never refused as old
    companion_config(
        load_scenario(PAPER, ["sensors.latency_s=0.3", "companion.max_frame_age_s=0.5"]), 3
    )


@pytest.mark.parametrize("off_m", [0.05, 0.6])
def test_a_leader_s_reference_starts_at_its_initial_position_when_it_holds_near_it(
    sc: Scenario, off_m: float
) -> None:
    """A real autopilot holds a few centimetres off its point: the reference starts at the
    initial position itself (the scenario's leader geometry), not where the hold happened to
    be when ``start`` came. Pushed farther (0.6 m, beyond the form-up tolerance) it still
    starts there: ``ready`` commanded that point all along, so the setpoint does not jump."""
    p = Pair(sc, 1)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    home = np.array([1.0, 1.0, 0.0])
    initial = np.array([1.0, 1.0, 5.0])
    p.veh.model.pos_enu_m = p.veh.model.pos_enu_m + np.array([0.0, off_m, 0.0])
    p.run(0.05)  # the displaced estimate reaches the companion
    t0 = p.t + 0.5
    p.command("start", t0_s=t0)
    p.run(1.0)
    m = p.sent[-1]
    assert m.type_mask == 3520
    t = m.time_boot_ms / 1000.0
    ref = sc.agent(1).reference()
    assert ref is not None
    want = initial - home + ref.displacement(t - t0)
    np.testing.assert_allclose([m.y, m.x, -m.z], want, atol=0.002)


def test_a_leader_restarted_with_its_old_t0_goes_on_from_where_it_holds(sc: Scenario) -> None:
    """``hold`` then ``start`` with the t0 of the first start (tau 23 s on): the reference
    is anchored where the leader holds, so its setpoint does not jump to p0 + displacement
    (1.7 m here, flown at full speed) and moves on at the reference's velocity."""
    p = Pair(sc, 1)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    t0 = p.t
    p.command("start", t0_s=t0)
    p.run(20.0)
    p.command("hold")
    p.run(3.0)
    assert p.core.session.phase is Phase.HOLD
    held = p.veh.snapshot().pos_enu_m - p.core.offset_enu
    n = len(p.sent)
    p.command("start", t0_s=t0)
    p.run(5.0, until=lambda: p.core.session.phase is Phase.FORMATION)
    assert p.core.session.phase is Phase.FORMATION
    p.run(0.1)
    ref = sc.agent(1).reference()
    assert ref is not None
    first = [m for m in p.sent[n:] if m.type_mask == 3520]
    assert first, "no position + velocity setpoint after the restart"
    m0 = first[0]
    np.testing.assert_allclose([m0.y, m0.x, -m0.z], held, atol=0.01)
    p.run(2.0)
    m = p.sent[-1]
    moved = ref.displacement(m.time_boot_ms / 1e3 - t0) - ref.displacement(
        m0.time_boot_ms / 1e3 - t0
    )
    np.testing.assert_allclose(
        np.array([m.y, m.x, -m.z]) - [m0.y, m0.x, -m0.z], moved, atol=0.002
    )


def test_between_start_and_t0_the_initial_position_stays_held(sc: Scenario) -> None:
    """``start`` before t0 changes the phase, not the point: the setpoints until t0 are the
    initial position ``ready`` held, not the estimate of the moment (a few cm off on PX4),
    also through a frame gap shorter than the bearing timeout."""
    p = Pair(sc, 3)
    p.run(10.0, until=lambda: p.core.session.phase is Phase.READY)
    p.veh.model.pos_enu_m = p.veh.model.pos_enu_m + np.array([0.08, 0.0, 0.0])
    p.run(0.05)
    t0 = p.t + 2.0
    p.command("start", t0_s=t0)
    n = len(p.sent)
    p.run(0.5)
    p.frames = False  # a frame gap before t0 (keep-alive setpoints past stale_after_s)
    p.run(0.8)
    p.frames = True
    p.run(0.5)
    assert p.core.session.phase is Phase.FORMATION
    before = [m for m in p.sent[n:] if m.time_boot_ms / 1e3 < t0]
    assert len(before) > 30
    target = np.array(sc.agent(3).initial_m) - p.core.offset_enu
    for m in before:
        assert m.type_mask == 3576
        np.testing.assert_allclose([m.y, m.x, -m.z], target, atol=1e-4)
