"""CANopen sensor drivers: against recorded frames, and against the simulated nodes on the
virtual bus (drivers/canopen_sensors.py, drivers/canbus.py, drivers/sim/can_sim.py)."""
from __future__ import annotations

import contextlib
import itertools
import math
import queue
import struct
import time

import can
import canopen
import numpy as np
import pytest

from drivers.canbus import CanMaster, SyncLog, open_network
from drivers.canopen_sensors import PositionSensor, PressureTransducer, rig_sensors
from drivers.clock import VirtualClock, WallClock
from drivers.errors import InstrumentFault, InstrumentTimeout, ProtocolError, SensorSilent
from drivers.sim.can_sim import CanSimulation, Sensing

_chan = itertools.count()
F32_REL = 2.0 ** -24          # float32 round-to-nearest: relative error <= half an ulp


def wait_until(pred, timeout_s=3.0, step_s=0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


# ============================================================================ recorded frames
class ScriptedBus(can.BusABC):
    """A fake CAN interface: records every frame sent and answers expedited SDO requests for one
    node from a dict of object values (bytes), like a recorded exchange with the device."""

    def __init__(self, node_id, values, aborts=(), mute=False):
        super().__init__(channel="scripted")
        self.node_id, self.values, self.aborts, self.mute = node_id, dict(values), dict(aborts), mute
        self.sent: list[tuple[int, bytes]] = []
        self._rx: queue.Queue = queue.Queue()

    def send(self, msg, timeout=None):
        data = bytes(msg.data)
        self.sent.append((msg.arbitration_id, data))
        if msg.arbitration_id != 0x600 + self.node_id or self.mute:
            return
        cmd, index, sub = data[0], data[1] | data[2] << 8, data[3]
        head = data[1:4]
        if (index, sub) in self.aborts:
            reply = bytes([0x80]) + head + struct.pack("<L", self.aborts[(index, sub)])
        elif cmd == 0x40:                                   # upload request
            v = self.values[(index, sub)]
            reply = bytes([0x43 | (4 - len(v)) << 2]) + head + v.ljust(4, b"\0")
        elif cmd & 0xE3 == 0x23:                            # expedited download with size
            n = 4 - (cmd >> 2 & 3)
            self.values[(index, sub)] = data[4:4 + n]
            reply = bytes([0x60]) + head + bytes(4)
        else:
            reply = bytes([0x80]) + head + struct.pack("<L", 0x05040001)
        self._rx.put(can.Message(arbitration_id=0x580 + self.node_id, data=reply,
                                 is_extended_id=False, timestamp=time.time()))

    def _recv_internal(self, timeout):
        try:
            return self._rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def sdo_writes(self):
        out = []
        for cid, d in self.sent:
            if cid == 0x600 + self.node_id and d[0] & 0xE3 == 0x23:
                out.append((d[1] | d[2] << 8, d[3], d[4:4 + 4 - (d[0] >> 2 & 3)]))
        return out


def _factory_values(node_id, mapping, extra):
    v = {(0x1017, 0): struct.pack("<H", 0), (0x1800, 1): struct.pack("<L", 0x180 + node_id),
         (0x1800, 2): b"\xfe", (0x1A00, 0): bytes([len(mapping)])}
    for i, e in enumerate(mapping, 1):
        v[(0x1A00, i)] = struct.pack("<L", e)
    v.update(extra)
    return v


@contextlib.contextmanager
def scripted(node_id, values, **kw):
    bus = ScriptedBus(node_id, values, **kw)
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.05
    net.connect()
    try:
        yield net, bus
    finally:
        net.disconnect()


def test_pressure_sdo_configuration_frames():
    vals = _factory_values(0x12, [0x20900020], {(0x6131, 1): struct.pack("<L", 0x004E0000)})
    with scripted(0x12, vals) as (net, bus):
        s = PressureTransducer(net, 0x12, "p_h", heartbeat_ms=100)
        s.configure()
        writes = bus.sdo_writes()
        frames = [d for cid, d in bus.sent if cid == 0x612]
    # the exact request frames of the important writes (CiA 301 expedited download)
    assert bytes.fromhex("2b 17 10 00 64 00 00 00") in frames           # heartbeat 100 ms
    assert bytes.fromhex("2f 00 18 02 01 00 00 00") in frames           # TPDO1 type 1 (SYNC)
    assert bytes.fromhex("23 00 1a 01 20 01 30 61") in frames           # map 0x6130:1, 32 bit
    # order: disable the PDO, map with sub 0 = 0, set the count, re-enable
    seq = [(i, sub, int.from_bytes(d, "little")) for i, sub, d in writes]
    i_dis = seq.index((0x1800, 1, 0x80000192))
    i_n0 = seq.index((0x1A00, 0, 0))
    i_map = seq.index((0x1A00, 1, 0x61300120))
    i_n1 = seq.index((0x1A00, 0, 1))
    i_en = seq.index((0x1800, 1, 0x192))
    assert i_dis < i_n0 < i_map < i_n1 < i_en
    assert s.unit == "bar" and s.decode(struct.pack("<f", 2.5)) == (2.5e5,)


def test_position_sdo_configuration_reads_steps():
    vals = _factory_values(0x20, [0x60200120], {(0x6005, 1): struct.pack("<L", 100),
                                                (0x6005, 2): struct.pack("<L", 10)})
    with scripted(0x20, vals) as (net, bus):
        s = PositionSensor(net, 0x20)
        s.configure()
        seq = [(i, sub, int.from_bytes(d, "little")) for i, sub, d in bus.sdo_writes()]
    assert (0x1A00, 1, 0x60200120) in seq and (0x1A00, 2, 0x60300110) in seq
    assert (0x1A00, 0, 2) in seq
    assert s.position_step_m == pytest.approx(1e-7) and s.velocity_step_m_s == pytest.approx(1e-4)
    # <int32 position counts><int16 speed counts>
    x, v = s.decode(struct.pack("<ih", -123456, 250))
    assert x == pytest.approx(-0.0123456) and v == pytest.approx(0.025)


def test_sdo_errors_are_typed():
    vals = _factory_values(0x11, [0x61300120], {(0x6131, 1): struct.pack("<L", 0x00AA0000)})
    with scripted(0x11, vals) as (net, bus):
        with pytest.raises(ProtocolError, match="unsupported physical unit 0x00AA0000"):
            PressureTransducer(net, 0x11, "p_ch").configure()
    with scripted(0x11, vals, aborts={(0x1017, 0): 0x06010002}) as (net, bus):
        with pytest.raises(ProtocolError, match="SDO aborted"):
            PressureTransducer(net, 0x11, "p_ch").configure()
    with scripted(0x11, vals, mute=True) as (net, bus):
        t = time.monotonic()
        with pytest.raises(InstrumentTimeout, match="no SDO response"):
            PressureTransducer(net, 0x11, "p_ch", sdo_timeout_s=0.05).configure()
        assert time.monotonic() - t < 2.0


def test_decode_rejects_wrong_length():
    net = canopen.Network()
    s = PressureTransducer(net, 0x11, "p_ch")
    s.set_unit(0x00220000)
    assert s.decode(struct.pack("<f", 1234.5)) == (1234.5,)
    for bad in (b"", b"\x00\x01\x02", bytes(5), bytes(8)):
        with pytest.raises(ProtocolError, match="DLC"):
            s.decode(bad)


def _recorded_master():
    """A master on an unconnected network, fed frames through canopen's listener as the
    Notifier would, with SYNCs recorded by hand in the log."""
    net = canopen.Network()
    p = PressureTransducer(net, 0x12, "p_h", stuck_limit=3)
    p.set_unit(0x004E0000)
    x = PositionSensor(net, 0x20)
    x.set_steps(100, 10)
    log = SyncLog(capacity=64)
    m = CanMaster(net, VirtualClock(), [p, x], log=log, grace_s=0.0)
    m.subscribe()
    listener = net.listeners[0]

    def frame(cob_id, data, ts):
        listener.on_message_received(can.Message(arbitration_id=cob_id, data=data,
                                                 is_extended_id=False, timestamp=ts))
    return m, log, frame


def test_collector_recorded_frames_good_and_malformed():
    m, log, frame = _recorded_master()
    w0 = 1000.0
    frame(0x192, struct.pack("<f", 9.0), w0 - 1.0)                      # before any SYNC: late
    for k in range(8):
        log.record(k, 0.5 + k * 1e-3, w0 + k * 1e-3)
        ts = w0 + k * 1e-3 + 2e-4                                      # replies 0.2 ms after SYNC
        pressure = {0: struct.pack("<f", 1.5), 1: struct.pack("<f", 1.25),
                    2: b"\x00\x00\xc0",                                # DLC 3: bad frame
                    3: struct.pack("<f", math.nan),                    # not a number
                    4: struct.pack("<f", 1.0), 5: struct.pack("<f", 1.0),
                    6: struct.pack("<f", 1.0), 7: struct.pack("<f", 1.0)}[k]
        frame(0x192, pressure, ts)
        if k == 1:
            frame(0x192, struct.pack("<f", 7.0), ts + 1e-5)             # a second frame for SYNC 1
        if k != 5:                                                      # position misses SYNC 5
            frame(0x1A0, struct.pack("<ih", 1000 + k, -3), ts)
    blocks = {b.channel: b for b in m.read_blocks()}
    p, x, v = blocks["p_h"], blocks["x_L"], blocks["v_L"]
    np.testing.assert_array_equal(p.t_s, 0.5 + np.arange(8) * 1e-3)   # stamped with the SYNC
    assert p.units == "Pa" and x.units == "m" and v.units == "m/s"
    assert list(p.valid) == [True, False, False, False, True, True, True, False]
    assert p.value[0] == 1.5e5 and p.value[4] == 1.0e5
    assert np.isnan(p.value[~p.valid]).all()                        # never an old value
    # the 4th identical frame in a row (run >= stuck_limit 3) is flagged stuck
    assert list(x.valid) == [True] * 5 + [False] + [True] * 2
    assert x.value[7] == pytest.approx(1007 * 1e-7) and v.value[0] == pytest.approx(-3e-4)
    st = m.stats()["nodes"]
    assert st["p_h"]["bad_frames"] == 1 and st["p_h"]["conflicts"] == 1 and st["p_h"]["late"] == 1
    assert st["p_h"]["stuck"] == 1 and st["x_L"]["missing"] == 1
    kinds = {type(f) for f in m.faults()}
    assert ProtocolError in kinds and InstrumentFault in kinds
    # a frame for an already delivered SYNC is refused, not written back
    frame(0x1A0, struct.pack("<ih", 1, 1), w0 + 5e-3 + 3e-4)
    assert m.stats()["nodes"]["x_L"]["late"] == 1
    assert all(len(b) == 0 for b in m.read_blocks())


# ============================================================================ simulated nodes
class FakePlant:
    """Same interface as drivers/sim/plant.Plant; values are known functions of t, so a decoded
    value tells at which rig time it was sampled."""

    def __init__(self):
        self.asked: list[float] = []

    @staticmethod
    def truth(t):
        t = np.asarray(t, dtype=float)
        w = 2 * np.pi * 5.0
        return {"p_ch": 1e5 + 1e6 * t, "p_h": 2e6 + 1e5 * np.sin(2 * np.pi * 50 * t),
                "p_l": 3e5 + 0 * t, "p_acc": 4e5 - 1e4 * t, "x_L": 1e-3 * np.sin(w * t),
                "v_L": 1e-3 * w * np.cos(w * t), "i": 0 * t, "U": 0 * t, "flow": 0 * t,
                "volume": 0 * t}

    def sample(self, t):
        self.asked.append(t)
        return {k: float(v) for k, v in self.truth(t).items()}

    def samples(self, t):
        return self.truth(t)


# noiseless sensors: a constant true value then repeats bit for bit, which is exactly what the
# stuck-value detector looks for, so tests with EXACT switch it off (stuck_limit=None)
EXACT = {c: Sensing() for c in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L")}


@contextlib.contextmanager
def can_rig(virtual=False, plant=None, sensing=None, connect=True, extra_nodes=(), clock=None, **kw):
    ch = f"test-can-{next(_chan)}"
    clock = clock or (VirtualClock() if virtual else WallClock())
    plant = plant or FakePlant()
    log = SyncLog()
    sim = CanSimulation(plant, log, clock, channel=ch, sensing=sensing, seed=1)
    net = open_network(ch)
    sensors = rig_sensors(net, **kw)
    for nid, name in extra_nodes:
        sensors.append(PressureTransducer(net, nid, name))
    master = CanMaster(net, clock, sensors, log=log, connect_timeout_s=0.5,
                       before_sync=sim.plant_at if clock.virtual else None)
    try:
        sim.boot()
        if connect:
            master.connect()
        yield master, sim, plant, clock
    finally:
        master.close()
        sim.close()
        net.disconnect()


def _collect(master, n_syncs, timeout_s=10.0):
    """Run the SYNC until n_syncs went out, then gather every block."""
    master.start()
    assert wait_until(lambda: master.sync.sent >= n_syncs, timeout_s)
    master.stop()
    time.sleep(0.06)                       # > grace_s: the last SYNCs become final
    parts: dict = {}
    for b in master.read_blocks():
        parts.setdefault(b.channel, []).append(b)
    from drivers.blocks import Block
    return {c: Block.concat(bs) for c, bs in parts.items()}


def test_sim_values_and_timestamps_virtual_clock():
    with can_rig(virtual=True, sensing={**EXACT, "p_h": Sensing(quantum=100.0)},
                 stuck_limit=None) as (m, sim, plant, clock):
        blocks = _collect(m, 600)
        n = m.sync.sent
        ks, t_sync = m.log.sent(0, n)
        truth = plant.truth(blocks["p_ch"].t_s)
        for c, b in blocks.items():
            assert b.valid.all(), c
            np.testing.assert_array_equal(b.t_s, t_sync)             # one sample per SYNC, at t_k
        # on the virtual clock t_k is exactly t0 + k T
        np.testing.assert_allclose(t_sync, m.sync.t0 + ks * 1e-3, rtol=0, atol=1e-12)
        # tolerances: pressures travel as float32 in bar -> relative error <= 2^-24 (half ulp);
        # p_h is also rounded to its 100 Pa quantum (<= 50 Pa). p_ch ramps at 1e6 Pa/s, so
        # a sample taken even 1 us away from its stamp would miss by 1 Pa >> 2^-24 * 1.6e5 Pa.
        for c in ("p_ch", "p_l", "p_acc"):
            np.testing.assert_allclose(blocks[c].value, truth[c], rtol=F32_REL * 1.01, atol=0)
        assert np.abs(blocks["p_h"].value - truth["p_h"]).max() <= 50.0 + 2.2e6 * F32_REL
        # position: counts of 0.1 um (<= 0.05 um), speed: counts of 0.1 mm/s (<= 0.05 mm/s)
        assert np.abs(blocks["x_L"].value - truth["x_L"]).max() <= 0.5e-7 + 1e-15
        assert np.abs(blocks["v_L"].value - truth["v_L"]).max() <= 0.5e-4 + 1e-15
        assert m.faults() == []


def test_sim_1khz_real_time_no_loss():
    with can_rig(virtual=False, sensing=EXACT, stuck_limit=None) as (m, sim, plant, clock):
        blocks = _collect(m, 1500)
        st = m.stats()
        n = m.sync.sent
        ks, t_sync = m.log.sent(0, m.log.latest + 1)
        assert ks.size == n
        for c, b in blocks.items():
            assert len(b) == n, c
            assert b.valid.all(), (c, st)                           # zero frames lost
        np.testing.assert_array_equal(blocks["x_L"].t_s, t_sync)
        truth = plant.truth(blocks["p_ch"].t_s)                     # sampled at the stamped time
        np.testing.assert_allclose(blocks["p_ch"].value, truth["p_ch"], rtol=F32_REL * 1.01)
        assert all(v["missing"] == 0 and v["late"] == 0 for v in st["nodes"].values())
        # the rig clock: SYNC k at t0 + k T plus the scheduling lateness, never early. A stall of
        # the whole process is caught up; only one over max_late_s (0.25 s, possible when other
        # processes load this 2-core machine) skips slots, which send no SYNC and lose no sample.
        late = t_sync - (m.sync.t0 + ks * 1e-3)
        assert late.min() >= 0 and np.median(late) < 1e-3
        assert st["sync"]["skipped"] < 0.2 * n, st["sync"]


def test_sim_noise_is_seeded_and_plausible():
    def run():
        with can_rig(virtual=True, sensing={"p_l": Sensing(sigma=500.0, offset=1000.0)}) as r:
            return _collect(r[0], 400)["p_l"].value
    a, b = run(), run()
    n = min(a.size, b.size)
    np.testing.assert_array_equal(a[:n], b[:n])                            # same seed, same noise
    assert abs(a.mean() - (3e5 + 1000.0)) < 4 * 500.0 / math.sqrt(a.size) + 100
    assert 400.0 < a.std() < 600.0


def test_absent_node_at_connect_names_the_node():
    t = time.monotonic()
    with pytest.raises(SensorSilent) as e:
        with can_rig(extra_nodes=[(0x15, "p_extra")]):
            pass
    assert e.value.node_id == 0x15 and e.value.channel == "p_extra"
    assert "no heartbeat" in str(e.value) and time.monotonic() - t < 3.0


def test_fault_silent_node_heartbeat_lost():
    # virtual clock: deterministic SYNC-side, while heartbeats (and their loss) run on wall time
    with can_rig(virtual=True, heartbeat_ms=50) as (m, sim, plant, clock):   # consumer 150 ms
        m.start()
        assert wait_until(lambda: m.sync.sent > 100)
        m.read_blocks()
        sim.nodes["p_l"].silence()
        assert wait_until(lambda: any(isinstance(f, SensorSilent) for f in m.faults()), 2.0)
        with pytest.raises(SensorSilent) as e:
            m.check()
        assert e.value.node_id == 0x13 and e.value.channel == "p_l"
        got: dict = {}

        def enough():
            for b in m.read_blocks():
                got.setdefault(b.channel, []).append(b)
            return sum(len(b) for b in got.get("p_l", [])) >= 60
        assert wait_until(enough, 3.0)
        m.stop()
        from drivers.blocks import Block
        blocks = {c: Block.concat(bs) for c, bs in got.items()}
        assert not blocks["p_l"].valid[-50:].any()                  # flagged, never held
        assert np.isnan(blocks["p_l"].value[-50:]).all()
        assert blocks["p_h"].valid[-50:].all()


def test_fault_silent_node_does_not_stall_fast_mode():
    with can_rig(virtual=True) as (m, sim, plant, clock):
        sim.nodes["x_L"].silence()
        m.start()
        assert wait_until(lambda: m.sync.sent > 1000, 5.0)         # fast mode keeps going
        m.stop()
        assert m.sync.reply_timeouts <= 20       # only until its heartbeat consumer time ran out
        time.sleep(0.06)
        blocks = {b.channel: b for b in m.read_blocks()}
        assert not blocks["x_L"].valid.any() and blocks["p_ch"].valid.all()


def test_fault_stuck_value_is_flagged():
    with can_rig(virtual=True, stuck_limit=20) as (m, sim, plant, clock):   # noisy: no repeats
        m.start()
        assert wait_until(lambda: m.sync.sent > 100)
        sim.nodes["p_h"].stick()
        assert wait_until(lambda: m.sync.sent > 300)
        m.stop()
        time.sleep(0.06)
        blocks = {b.channel: b for b in m.read_blocks()}
        p = blocks["p_h"]
        assert not p.valid[-100:].any()
        assert blocks["p_ch"].valid.all() and blocks["x_L"].valid.all()
        faults = [f for f in m.faults() if isinstance(f, InstrumentFault)]
        assert faults and "stuck" in str(faults[0]) and "0x12" in str(faults[0])


@pytest.mark.parametrize("dlc", [3, 8])
def test_fault_bad_frames_are_flagged(dlc):
    with can_rig(virtual=True) as (m, sim, plant, clock):
        sim.nodes["x_L"].bad_frames(dlc)
        m.start()
        assert wait_until(lambda: m.sync.sent > 100)
        m.stop()
        time.sleep(0.06)
        blocks = {b.channel: b for b in m.read_blocks()}
        assert not blocks["x_L"].valid.any() and not blocks["v_L"].valid.any()
        assert blocks["p_acc"].valid.all()
        errs = [f for f in m.faults() if isinstance(f, ProtocolError)]
        assert errs and f"DLC {dlc}, expected 6" in str(errs[0])
        assert m.stats()["nodes"]["x_L"]["bad_frames"] == m.sync.sent


def test_sim_enforces_cia301_mapping_rules():
    with can_rig(connect=False) as (m, sim, plant, clock):
        s = m.sensors[2]                                            # p_l, node 0x13
        assert wait_until(lambda: s.node.nmt.state == "PRE-OPERATIONAL", 1.0)
        with pytest.raises(ProtocolError, match="SDO aborted"):
            s.sdo_write(0x1A00, 1, 0x61300120)                     # PDO valid: refused
        s.configure()
        assert s.read_now()["p_l"] == pytest.approx(3e5, abs=2e3)   # live reading by SDO
        ident = s.identity()
        assert ident["node_id"] == 0x13 and "pressure" in ident["name"]


def test_integration_with_real_plant():
    plant_mod = pytest.importorskip("drivers.sim.plant")
    clock = VirtualClock()
    try:
        plant = plant_mod.Plant(clock=clock)
    except Exception as e:                                         # pragma: no cover
        pytest.skip(f"plant not usable yet: {e!r}")
    with can_rig(clock=clock, plant=plant, sensing=EXACT, stuck_limit=None) as (m, sim, _, _):
        blocks = _collect(m, 200, timeout_s=30.0)
        t = blocks["p_h"].t_s
        truth = plant.samples(t)
        # same tolerances as with the fake plant (float32 bar; 0.1 um; 0.1 mm/s)
        for c in ("p_ch", "p_h", "p_l", "p_acc"):
            assert blocks[c].valid.all(), c
            np.testing.assert_allclose(blocks[c].value, truth[c], rtol=F32_REL * 1.01, atol=1e-6)
        assert blocks["x_L"].valid.all()
        assert np.abs(blocks["x_L"].value - truth["x_L"]).max() <= 0.5e-7 + 1e-12
        v = np.clip(truth["v_L"], -3.2768, 3.2767)
        assert np.abs(blocks["v_L"].value - v).max() <= 0.5e-4 + 1e-12


def test_node_leaving_operational_is_a_fault_and_does_not_slow_the_sync():
    with can_rig(heartbeat_ms=50) as (m, sim, plant, clock):
        m.start()
        assert wait_until(lambda: m.sync.sent > 50)
        m.sensors[-1].node.nmt.state = "PRE-OPERATIONAL"        # x_L: heartbeat on, PDOs off
        n0, t0 = m.sync.sent, time.monotonic()
        assert wait_until(lambda: any("not OPERATIONAL" in str(f) for f in m.faults()), 1.0)
        time.sleep(0.4)
        rate = (m.sync.sent - n0) / (time.monotonic() - t0)
        faults = m.faults()
        m.stop()
        assert rate > 700, rate                                   # one 4 ms hold, then 1 kHz
        f = [f for f in faults if isinstance(f, InstrumentFault)][0]
        assert "0x20" in str(f) and "PRE-OPERATIONAL" in str(f)
        # no TPDO for longer than the consumer time (150 SYNCs) while SYNCs go out
        assert any(isinstance(f, SensorSilent) and f.channel == "x_L" for f in faults)
