"""The CAN master (drivers/canopen/master.py) with the rig's sensor drivers against the simulated products
at their factory defaults (drivers/canopen/sim/products.py) on the simulated bus: commissioning,
every channel on the SYNC, EMCY policies, faults, SYNC counter, and interface time bases.

The sampler is a closed form of t, so each sample can be checked against the value at its
stamp; the products' own quantisation sets the tolerances.
"""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

from drivers.core.blocks import Block
from drivers.canopen.master import CanMaster
from drivers.canopen.network import open_network
from drivers.core.clock import VirtualClock, WallClock
from drivers.core.errors import InstrumentFault, SensorSilent
from drivers.bench.rig_can import can_sensors
from drivers.bench.rigfile import load_rig
from drivers.bench.simulated import frame_rig_time
from drivers.canopen.sim.products import Sensing
from drivers.canopen.sim.rig_nodes import RIG_NODE_IDS, build_rig_nodes
from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_bus import HubBus

F = 50.0  # Hz of the closed-form signals


def truth(t: float) -> dict[str, float]:
    w = 2 * math.pi * F * t
    return {
        "p_ch": 2e5 + 1e5 * math.sin(w),
        "p_h": 3e5 + 1e5 * math.cos(w),
        "p_l": 1.5e5 + 5e4 * math.sin(w),
        "p_acc": 4e5 + 1e3 * math.sin(w),
        "x_L": 0.01 * math.sin(w),
        "v_L": 0.01 * 2 * math.pi * F * math.cos(w),
        "i": 2.0 * math.sin(w),
        "U": 20.0 * math.cos(w),
    }


#: what each channel's product resolves (its quantum) [SI]: Danfoss/WIKA 3 decimals of bar,
#: Temposonics 1 um and 0.1 mm/s steps, the AI420's 10 V / 2^19 counts at 1 V/A and 0.1 V/V
QUANTUM = {
    "p_ch": 100.0,
    "p_h": 100.0,
    "p_l": 100.0,
    "p_acc": 100.0,
    "x_L": 1e-6,
    "v_L": 1e-4,
    "i_coil": 10 / 2**19,
    "u_coil": 10 / 2**19 * 10,
}
PLANT_KEY = {"i_coil": "i", "u_coil": "U"}
NO_NOISE = {k: Sensing() for k in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i", "U")}


class Bench:
    """The simulated products on a hub, the master on two in-process buses of it."""

    def __init__(
        self,
        clock,
        *,
        nodes=RIG_NODE_IDS,
        rig_text: str | None = None,
        sampler=truth,
        master_bus=None,
        hub: CanHub | None = None,
        **master_kw,
    ) -> None:
        import tempfile
        from pathlib import Path

        self.clock = clock
        self.hub = hub if hub is not None else CanHub()
        self.nodes = build_rig_nodes(
            self.hub, sampler, frame_rig_time(clock), nodes=nodes, sensing=NO_NOISE
        )
        self.nodes.start()
        if rig_text is None:
            config = load_rig(None)[0]
        else:
            f = Path(tempfile.mkdtemp()) / "rig.yaml"
            f.write_text(rig_text)
            config = load_rig(f)[0]
        self.config = config
        self.net = open_network(bus=master_bus or HubBus(self.hub, "master"))
        self.sync_bus = HubBus(self.hub, "sync")
        self.master = CanMaster(
            self.net,
            clock,
            can_sensors(self.net, config),
            sync_bus=self.sync_bus,
            connect_timeout_s=2.0,
            **master_kw,
        )

    def collect(self, seconds: float) -> dict[str, Block]:
        parts: dict[str, list[Block]] = {}
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            for b in self.master.read_blocks():
                parts.setdefault(b.channel, []).append(b)
            time.sleep(0.01)
        return {c: Block.concat(bs) for c, bs in parts.items() if bs}

    def close(self) -> None:
        self.master.close()
        self.net.disconnect()
        self.sync_bus.shutdown()
        self.nodes.close()
        self.hub.close()


@pytest.fixture
def bench_of():
    made: list[Bench] = []

    def make(clock, **kw) -> Bench:
        b = Bench(clock, **kw)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def check_values(blocks: dict[str, Block], *, t_err_s: float = 0.0, min_valid: float = 1.0) -> None:
    """Every valid sample is the plant's value at its stamp; at least `min_valid` of them are
    valid (a sample whose TPDO came too late is flagged, never invented)."""
    for ch, b in blocks.items():
        key = PLANT_KEY.get(ch, ch)
        want = np.array([truth(t)[key] for t in b.t_s])
        # quantum of the product, plus what the signal moves in the stamp's error
        rate = max(abs(v) for v in (truth(0.0)[key], truth(0.25 / F)[key])) * 2 * math.pi * F
        tol = QUANTUM[ch] + rate * t_err_s + 1e-12
        ok = b.valid
        assert ok.mean() >= min_valid, (ch, int((~ok).sum()))
        err = np.abs(b.value[ok] - want[ok])
        assert err.max() <= tol, (ch, float(err.max()), tol)


def test_factory_default_products_commissioned_and_every_channel_on_the_sync(bench_of):
    b = bench_of(VirtualClock())
    m = b.master
    m.connect()
    # what commissioning left on the nodes: every carrier TPDO on every SYNC, heartbeat on
    for s in m.sensors:
        assert s.payload_bytes in (4, 5, 7, 8)
    assert {s.name: s.payload_bytes for s in m.sensors} == {
        "p_ch": 5,
        "p_h": 5,
        "p_l": 4,
        "p_acc": 4,
        "x_L": 7,
        "i_coil": 8,
    }
    m.start()
    blocks = b.collect(0.6)
    m.check()
    assert set(blocks) == {"p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil", "u_coil"}
    for blk in blocks.values():
        assert len(blk) > 100
        # the SYNC grid of the virtual clock: exactly one sample per ms
        np.testing.assert_allclose(np.diff(blk.t_s), 1e-3, atol=1e-9)
    check_values(blocks)
    st = m.stats()
    assert all(n["missing"] == 0 and n["bad_frames"] == 0 for n in st["nodes"].values())


def test_real_time_on_the_bus_order_every_sample_at_its_sync_time(bench_of):
    b = bench_of(WallClock())
    b.master.connect()
    b.master.start()
    blocks = b.collect(0.8)
    b.master.check()
    for blk in blocks.values():
        assert len(blk) > 400
    # the node samples at the SYNC's bus stamp mapped to the rig clock; the master stamps the
    # sample with the same SYNC's stamp: each maps it with an offset (rig - wall time) it read
    # once from tight back-to-back readings, a few us apart (50 us of slack: 5 % of a period)
    check_values(blocks, t_err_s=50e-6)
    st = b.master.stats()["sync"]
    assert st["timer"] == "thread" and st["reply_timeouts"] == 0


def test_emcy_flags_a_channel_until_the_error_reset(bench_of):
    b = bench_of(VirtualClock())
    m = b.master
    m.connect()
    m.start()
    b.collect(0.1)
    m.take_events()  # whatever came at power-on
    b.nodes["x_L"].magnet_missing(True)
    flagged = b.collect(0.2)
    ev = m.take_events()
    assert any(e.kind == "emcy" and e.node_id == 0x20 and e.effect == "flag" for e in ev), ev
    assert not flagged["x_L"].valid[-50:].any()  # flagged, not invented
    assert flagged["p_ch"].valid.all()  # the other nodes are untouched
    b.nodes["x_L"].magnet_missing(False)
    again = b.collect(0.2)
    ev = m.take_events()
    assert any(e.effect == "clear" for e in ev), ev
    assert again["x_L"].valid[-50:].all()
    m.check()  # a flag is not a trip


def test_emcy_trips_where_the_rig_file_says_so(bench_of):
    text = load_rig(None)[1].replace("  p_ch: {emcy: flag,", "  p_ch: {emcy: trip,")
    assert "p_ch: {emcy: trip," in text
    b = bench_of(VirtualClock(), rig_text=text)
    b.master.connect()
    b.master.start()
    b.collect(0.05)
    b.master.check()
    b.nodes["p_ch"].sensor_fault(True)
    b.collect(0.1)
    with pytest.raises(InstrumentFault, match=r"node 0x11 \(p_ch\): EMCY: EMCY 0x"):
        b.master.check()


def test_silent_node_is_reported_and_does_not_stall_the_virtual_clock(bench_of):
    clock = VirtualClock()
    b = bench_of(clock)
    b.master.connect()
    b.master.start()
    b.collect(0.05)
    b.nodes["p_l"].silence()
    t0 = clock.now()
    # the SYNC in flight waits for p_l once (the master's 1 s reply timeout: a busy machine's stall
    # must not lose a sample), then no more: virtual time goes on while its heartbeat is lost
    b.collect(1.0 + 0.6)
    with pytest.raises(SensorSilent, match="p_l"):
        b.master.check()
    assert clock.now() - t0 > 0.3
    assert b.master.stats()["sync"]["reply_timeouts"] == 1  # one wait for it, not one a SYNC


def test_stuck_value_and_bad_frames_are_flagged(bench_of):
    b = bench_of(VirtualClock())
    b.master.connect()
    b.master.start()
    b.nodes["p_h"].stick()
    b.nodes["x_L"].bad_frames(3)
    blocks = b.collect(1.0)
    st = b.master.stats()["nodes"]
    # p_h: stuck_frames 500 in the built-in rig file: the run of identical frames is flagged
    assert st["p_h"]["stuck"] > 0 and not blocks["p_h"].valid[-20:].any()
    assert st["x_L"]["bad_frames"] > 0 and not blocks["x_L"].valid[-20:].any()
    faults = " ".join(str(f) for f in b.master.faults())
    assert "value stuck" in faults and "DLC 3, expected 7" in faults


def test_absent_node_at_connect_names_it(bench_of):
    nodes = {k: v for k, v in RIG_NODE_IDS.items() if k != "p_l"}
    b = bench_of(VirtualClock(), nodes=nodes)
    for s in b.master.sensors:
        s.node.sdo.RESPONSE_TIMEOUT = 0.05
    with pytest.raises(SensorSilent, match=r"0x13 \(p_l\).*SDO"):
        b.master.connect()


def test_sync_counter_written_to_every_node(bench_of):
    b = bench_of(VirtualClock(), sync_counter=16)
    b.master.connect()
    b.master.start()
    blocks = b.collect(0.3)
    b.master.check()
    # every node took 0x1019 = 16 and answers the DLC-1 SYNC (a node left at 0 would send EMCY
    # 0x8240 and no PDO: missing samples)
    assert all(blk.valid.all() and len(blk) > 50 for blk in blocks.values())
    assert not [e for e in b.master.take_events() if "0x8240" in e.message]
    for s in b.master.sensors:
        assert s.sdo.read(0x1019, 0, "B") == 16


class _BootClockBus(HubBus):
    """A bus whose receive stamps count from an adapter's power-on, 1000 s behind the host
    clock (pcan without the `uptime` package; kvaser's adapter clock has an offset too)."""

    def _recv_internal(self, timeout):
        msg, filtered = super()._recv_internal(timeout)
        if msg is not None:
            msg.timestamp -= 1000.0
        return msg, filtered


def test_adapter_clock_stamps_mapped_by_the_estimated_offset(bench_of):
    hub_bench = bench_of(WallClock(), timebase="estimate", master_bus=None)
    # rebuild the master on a boot-clock bus of the same hub
    hub_bench.master.close()
    hub_bench.net.disconnect()
    net = open_network(bus=_BootClockBus(hub_bench.hub, "boot-clock master"))
    hub_bench.net = net
    hub_bench.master = CanMaster(
        net,
        hub_bench.clock,
        can_sensors(net, hub_bench.config),
        sync_bus=hub_bench.sync_bus,
        timebase="estimate",
    )
    hub_bench.master.connect()
    hub_bench.master.start()
    blocks = hub_bench.collect(0.6)
    hub_bench.master.check()
    assert hub_bench.master.timebase.offset_s == pytest.approx(1000.0, abs=0.01)
    # the offset is the smallest delay seen: up to ~0.5 ms more than the true one on a busy
    # machine early in the run (1.1 ms on the first samples once, in a fresh-clone CI run: the
    # estimate's first SYNCs; the error fell below a tenth of it within 20 samples): 2 ms allowed.
    # In real time a starved node's late answer is flagged: beside two CPU-bound processes (load
    # 6) one p_ch sample of ~600 was; 90 % valid asked for, far more than a broken mapping gives
    check_values(blocks, t_err_s=2e-3, min_valid=0.9)


def test_sync_on_the_bus_counts_slots_and_lateness():
    """The master's view of the SYNC (whoever times it): a late SYNC and a missed slot."""
    hub = CanHub()
    try:
        net = open_network(bus=HubBus(hub, "m"))
        m = CanMaster(net, WallClock(), [], sync_bus=HubBus(hub, "s"))
        T = 1e-3
        stamps = [10.0 + k * T for k in range(10)]
        stamps[4] += 0.7 * T  # late (not on time)
        del stamps[7]  # one slot missed
        for ts in stamps:
            m.rx.sync_cb(0x80, bytearray(), ts)
        st = m.stats()["sync"]
        assert st["bus_slots"] == 10 and st["bus_slots_missed"] == 1
        assert st["bus_on_time"] == 8
    finally:
        net.disconnect()
        hub.close()


def test_real_bus_kwargs_and_a_bus_that_cannot_open(tmp_path):
    from drivers.core.errors import InstrumentError
    from drivers.bench.rig import Rig

    text = load_rig(None)[1]
    f = tmp_path / "rig.yaml"
    f.write_text(
        text.replace("simulated: true", "simulated: false")
        .replace("port: sim", "port: /dev/null")
        .replace(
            "interface: socketcand, channel: meha, host: 127.0.0.1",
            "interface: socketcand, channel: meha, host: 127.0.0.1, port: 9",
        )
    )
    # a refused socketcand connection is a clear error naming the bus, not a traceback
    with pytest.raises(
        InstrumentError,
        match=r"CAN bus \(interface socketcand, channel meha, host "
        r"127.0.0.1, port 9\)",
    ):
        Rig.open(f)
    assert load_rig(None)[0].can.python_can_kwargs() == {
        "interface": "socketcand",
        "channel": "meha",
        "host": "127.0.0.1",
        "port": 29536,
    }


@pytest.mark.parametrize(
    "iface,timer,tb",
    [
        ("socketcan", "periodic", "host"),
        ("socketcand", "bcm", "host"),
        ("kvaser", "thread", "estimate"),
        ("virtual", "thread", "host"),
    ],
)
def test_sync_timer_and_timebase_by_interface(tmp_path, iface, timer, tb):
    from drivers.bench.rigfile_can import CanBus

    kw = {"host": "h"} if iface == "socketcand" else {}
    c = CanBus(interface=iface, channel="0" if iface == "kvaser" else "can0", **kw)
    assert c.resolved_timer() == timer and c.resolved_timebase() == tb
    assert CanBus(interface="socketcan", sync_counter=5).resolved_timer() == "thread"
    if iface == "kvaser":
        assert c.python_can_kwargs()["bitrate"] == 1_000_000


def test_pcan_timebase_depends_on_uptime():
    from drivers.bench.rigfile_can import CanBus

    try:
        import uptime  # noqa: F401

        want = "host"
    except ImportError:
        want = "estimate"
    assert CanBus(interface="pcan", channel="PCAN_USBBUS1").resolved_timebase() == want


def test_listener_sees_sync_from_another_bus_only():
    """python-can's virtual bus, like socketcan, hands a bus's frames to the other buses only:
    the master's SYNC must be sent on a second bus (sync_echo: second_bus) to be seen in order."""
    a = can.Bus(interface="virtual", channel="echo-test")
    b = can.Bus(interface="virtual", channel="echo-test")
    try:
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert a.recv(0.05) is None
        got = b.recv(0.5)
        assert got is not None and got.arbitration_id == 0x80 and got.dlc == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_out_of_range_readings_are_marked_with_what_the_transmitter_reported(bench_of):
    """Issue 26: a pressure beyond the transmitter's range is not 'no reading'. Danfoss (p_ch,
    p_h): its 0x6150 b1/b2 status; WIKA (p_l, p_acc): no status object, the rig file's
    range_mpa [-0.1, 10]. Each such sample: not valid (NaN), out_of_range +1/-1, reported = the
    reading on the wire. An EMCY's flag does not hide an over-range sample."""
    level = {"p_ch": -1.5e5, "p_h": 12e6, "p_l": 10.5e6, "p_acc": -2e5}

    def sampler(t: float) -> dict[str, float]:
        return {**truth(t), **level}

    b = bench_of(VirtualClock(), sampler=sampler)
    b.master.connect()
    b.master.start()
    b.nodes["p_h"].set_error("test", 0x5000, 0x01)  # flags p_h's samples (policy flag)
    blocks = b.collect(0.2)
    for ch, sign in (("p_ch", -1), ("p_h", +1), ("p_l", +1), ("p_acc", -1)):
        blk = blocks[ch]
        assert blk.out_of_range is not None and blk.reported is not None, ch
        assert not blk.valid.any() and np.isnan(blk.value).all(), ch
        assert (blk.out_of_range == sign).all(), ch
        # the product's 3 decimals of bar: one quantum
        assert np.allclose(blk.reported, level[ch], atol=100.0), ch
    assert blocks["x_L"].out_of_range is None  # the others: as before
    del level["p_h"], level["p_l"]  # back to the moving truth (a constant one sticks)
    b.nodes["p_h"].clear_error("test")
    b.collect(0.1)
    again = b.collect(0.1)
    for ch in ("p_h", "p_l"):
        assert again[ch].valid.all() and again[ch].out_of_range is None, ch
