"""The simulated CANopen products (drivers/canopen/sim/products.py) at their factory defaults, tested
from outside with canopen's RemoteNode and python-can on the virtual bus. Each tester object
dictionary is written here from the products' manual facts (../shared/INSTRUMENTS.md §3-§5), and
factory TPDO frames are decoded by hand from the manuals' layouts, not through the simulator's
own tables.

Tolerances: samplers are noise-free (Sensing() = exact) unless a test says otherwise, so values
are compared to their encoding's resolution; timed behaviour (1 kHz stream, EMCY repeat, save
latency) is checked on bus timestamps with margins of a timer thread's wake-up jitter.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Mapping
from itertools import pairwise

import canopen
import canopen.objectdictionary as cod
import pytest
from canopen.sdo import SdoAbortedError

from drivers.canopen.sim.products import Sensing
from drivers.canopen.sim.rig_nodes import RIG_NODE_IDS, build_rig_nodes
from drivers.canopen.sim.esd_ai import EsdCbxAi420
from drivers.canopen.sim.temposonics import TemposonicsE
from drivers.canopen.sim.pressure_nodes import DanfossDSTP92C, JumoCANtransP, WikaD209
from tests.drivers.canopen.test_cia301 import (
    Bench,
    ClientOD,
    bench_factory,
    sends_per_sync,
    to_sync_type,
)

__all__ = ["bench_factory"]  # the fixture, re-used from the engine's tests

U8, U16, U32, I16, I32, F32 = (
    cod.UNSIGNED8,
    cod.UNSIGNED16,
    cod.UNSIGNED32,
    cod.INTEGER16,
    cod.INTEGER32,
    cod.REAL32,
)
PA_PER_BAR = 1e5
UNIT_PA = 0x00220000


def const(**values: float) -> Callable[[float], Mapping[str, float]]:
    return lambda t: dict(values)


# ------------------------------------------------------------------------ client ODs (manuals)
def cia404_od(
    *,
    integer: tuple[int, int],
    status: bool,
    fixed: bool = False,
    extra: Callable[[ClientOD], object] | None = None,
) -> cod.ObjectDictionary:
    c = ClientOD().communication(
        tpdos=1, mapping_access="ro" if fixed else "rw", map_capacity=2 if fixed else 4
    )
    c.array1(0x6130, "AI input PV", F32, "ro", pdo=True)
    if integer == (0x9130, 1):
        c.array1(0x9130, "AI input PV integer", I32, "ro", pdo=True)
    else:
        c.var(integer[0], "process value as integer", I32, "ro", pdo=True)
    c.array1(0x6131, "AI physical unit", U32, "rw").array1(0x6132, "AI decimal digits", U8, "rw")
    if status:
        c.array1(0x6150, "AI status", U8, "ro", pdo=True)
    if extra is not None:
        extra(c)
    return c.od


def danfoss_od() -> cod.ObjectDictionary:
    return cia404_od(integer=(0x9130, 1), status=True)


def wika_od() -> cod.ObjectDictionary:
    return cia404_od(
        integer=(0x2090, 0),
        status=False,
        extra=lambda c: c.var(0x2330, "auto-operational", U8, "rw"),
    )


def jumo_od() -> cod.ObjectDictionary:
    return cia404_od(
        integer=(0x9130, 1),
        status=True,
        fixed=True,
        extra=lambda c: c.var(0x2002, "EMCY repeat time", U16, "rw"),
    )


def temposonics_od() -> cod.ObjectDictionary:
    c = ClientOD().communication(tpdos=4)
    c.record(
        0x6005,
        "measuring step",
        [
            (0, "n", U8, "ro", False),
            (1, "position step", U32, "rw", False),
            (2, "velocity step", U32, "rw", False),
        ],
    )
    c.array1(0x6020, "position", I32, "ro", pdo=True, n=4)
    c.array1(0x6030, "velocity", I16, "ro", pdo=True, n=4)
    c.array1(0x6400, "work area state", U8, "ro", pdo=True, n=4)
    c.var(0x6200, "cyclic timer", U16).var(0x6503, "alarms", U16, "ro", pdo=True)
    c.var(0x6504, "supported alarms", U16, "ro")
    return c.od


def ai420_od() -> cod.ObjectDictionary:
    c = ClientOD().communication(tpdos=4)
    c.array1(0x6402, "analog input 32 bit", I32, "ro", pdo=True, n=4)
    c.array1(0x6421, "interrupt trigger", U8, "rw", n=4)
    c.var(0x6423, "global interrupt enable", cod.BOOLEAN, "rw")
    c.array1(0x6426, "interrupt delta", U32, "rw", n=4)
    return c.od


def boot(b: Bench, node_id: int) -> None:
    b.rec.wait(0x700 + node_id, pred=lambda m: bytes(m.data) == b"\x00")


def mapping(tp: canopen.pdo.PdoMap) -> list[tuple[int, int, int]]:
    return [(v.index, v.subindex, v.length) for v in tp.map]


# ===================================================================================== Danfoss
def test_danfoss_factory_defaults_and_frame(bench_factory: Callable[..., Bench]) -> None:
    dev = DanfossDSTP92C(0x11, "p_ch")
    b = bench_factory([dev], const(p_ch=1.234e5), start=False)
    node = b.add(0x11, danfoss_od())
    b.start()
    boot(b, 0x11)
    assert node.sdo[0x1000].raw & 0xFFFF == 0x0194
    assert node.sdo[0x1018][0].raw == 4
    node.tpdo.read()
    tp = node.tpdo[1]
    assert tp.cob_id == 0x191 and tp.enabled
    assert [node.sdo[0x1A00][i].raw for i in (1, 2, 3, 4)] == [0x91300120, 0x61500108, 0, 0]
    assert mapping(tp) == [(0x9130, 1, 32), (0x6150, 1, 8)]
    unit, digits = node.sdo[0x6131][1].raw, node.sdo[0x6132][1].raw
    assert (unit, digits) == (0x004E0000, 3)  # bar, 3 decimals
    node.nmt.state = "OPERATIONAL"
    f = b.rec.wait(0x191)[0]
    assert f.dlc == 5
    raw, status = struct.unpack("<iB", f.data)  # manual: INT32 LE + status byte
    assert raw / 10**digits == pytest.approx(1.234, abs=1e-9) and status == 0
    assert node.sdo[0x6130][1].raw == pytest.approx(1.234, rel=1e-6)  # REAL32 in bar


def test_danfoss_status_faults_and_emcy(bench_factory: Callable[..., Bench]) -> None:
    level = {"p_ch": 1e5}
    dev = DanfossDSTP92C(0x11, "p_ch")
    b = bench_factory([dev], lambda t: dict(level), start=False)
    node = b.add(0x11, danfoss_od())
    b.start()
    to_sync_type(node)
    node.nmt.state = "OPERATIONAL"

    def status() -> int:
        start = b.rec.mark()
        b.net.sync.transmit()
        return struct.unpack("<iB", b.rec.wait(0x191, since=start)[0].data)[1]

    assert status() == 0
    level["p_ch"] = 50e5  # above the 40 bar range
    assert status() == 0x02
    level["p_ch"] = -2e5
    assert status() == 0x04
    level["p_ch"] = 1e5
    dev.sensor_fault(True)
    assert node.emcy.wait(0x5000, timeout=1.0) is not None
    assert status() & 0x01
    dev.sensor_fault(False)
    assert node.emcy.wait(0x0000, timeout=1.0) is not None
    assert status() == 0


def test_danfoss_sync_values_sampled_at_sync_time(bench_factory: Callable[..., Bench]) -> None:
    # p(t) = 1e6 Pa per s of rig time; with unit Pa and 0 decimals one count = 1 Pa = 1 µs
    dev = DanfossDSTP92C(0x11, "p_ch", range_pa=(-1e12, 1e12))
    b = bench_factory([dev], lambda t: {"p_ch": 1e6 * t}, start=False)
    node = b.add(0x11, danfoss_od())
    b.start()
    node.sdo[0x6131][1].raw = UNIT_PA
    node.sdo[0x6132][1].raw = 0
    to_sync_type(node)
    node.nmt.state = "OPERATIONAL"
    for _ in range(5):
        start = b.rec.mark()
        before = time.time()
        b.net.sync.transmit()
        after = time.time()
        f = b.rec.wait(0x191, since=start)[0]
        t_sample = b.t0 + struct.unpack("<iB", f.data)[0] * 1e-6
        assert before - 2e-6 <= t_sample <= after + 2e-6


# ======================================================================================== WIKA
def test_wika_factory_mapping_and_frame(bench_factory: Callable[..., Bench]) -> None:
    dev = WikaD209(0x13, "p_l")
    b = bench_factory([dev], const(p_l=2.5e5), start=False)
    node = b.add(0x13, wika_od())
    b.start()
    boot(b, 0x13)
    assert node.sdo[0x1018][1].raw == 0x47
    node.tpdo.read()
    assert node.tpdo[1].cob_id == 0x193
    assert mapping(node.tpdo[1]) == [(0x2090, 0, 32)]
    node.nmt.state = "OPERATIONAL"
    f = b.rec.wait(0x193)[0]
    assert f.dlc == 4
    assert struct.unpack("<i", f.data)[0] == 2500  # 2.500 bar with 3 decimals


def test_wika_mapping_only_in_preoperational(bench_factory: Callable[..., Bench]) -> None:
    dev = WikaD209(0x13, "p_l")
    b = bench_factory([dev], const(p_l=2.5e5), start=False)
    node = b.add(0x13, wika_od())
    b.start()
    node.nmt.state = "OPERATIONAL"
    tp = node.tpdo[1]
    tp.read()
    tp.clear()
    tp.add_variable(0x6130, 1)
    with pytest.raises(SdoAbortedError) as e:
        tp.save()
    assert e.value.code == 0x08000022
    node.nmt.state = "PRE-OPERATIONAL"
    tp.save()  # the same in PRE-OPERATIONAL: accepted
    start = b.rec.mark()
    node.nmt.state = "OPERATIONAL"
    f = b.rec.wait(0x193, since=start)[0]
    assert f.dlc == 4 and struct.unpack("<f", f.data)[0] == pytest.approx(2.5, rel=1e-6)
    node.nmt.state = "PRE-OPERATIONAL"
    tp.clear()
    tp.save()  # 0x1A00:00 = 0: no PDO data
    start = b.rec.mark()
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.3)  # 3 event-timer periods
    assert b.rec.of(0x193, since=start) == []


def test_wika_save_load_and_reset(bench_factory: Callable[..., Bench]) -> None:
    dev = WikaD209(0x13, "p_l")
    b = bench_factory([dev], const(p_l=2.5e5), start=False)
    node = b.add(0x13, wika_od())
    b.start()
    hb = 0x713
    tp = node.tpdo[1]
    tp.read()
    tp.clear()
    tp.add_variable(0x6130, 1)
    tp.save()
    node.sdo[0x1017].raw = 40
    node.store()
    node.sdo[0x1017].raw = 0
    start = b.rec.mark()
    node.nmt.state = "RESET"
    frames = b.rec.wait(hb, n=3, since=start)
    assert [bytes(f.data) for f in frames] == [b"\x00", b"\x7f", b"\x7f"]  # boot-up, PRE-OP
    # the stored 40 ms, not the 0 written after the store (no heartbeat) nor a default: the
    # timer keeps its schedule, so on a busy machine one late beat shortens the next gap
    # (seen: 37 ms) and lengthens its own: 20..200 ms tells 40 ms from anything else
    assert 0.02 < frames[2].timestamp - frames[1].timestamp < 0.2
    node.tpdo.read()
    assert mapping(node.tpdo[1]) == [(0x6130, 1, 32)]
    node.restore()  # `load`: factory values after reset
    node.tpdo.read()
    assert mapping(node.tpdo[1]) == [(0x6130, 1, 32)]  # not before the reset
    start = b.rec.mark()
    node.nmt.state = "RESET"
    boot(b, 0x13)
    node.tpdo.read()
    assert mapping(node.tpdo[1]) == [(0x2090, 0, 32)]
    assert node.sdo[0x1017].raw == 0


def test_wika_auto_operational(bench_factory: Callable[..., Bench]) -> None:
    dev = WikaD209(0x13, "p_l")
    b = bench_factory([dev], const(p_l=1e5), start=False)
    node = b.add(0x13, wika_od())
    b.start()
    node.sdo[0x2330].raw = 1
    node.store()
    start = b.rec.mark()
    node.nmt.state = "RESET"
    assert b.rec.wait(0x193, since=start)[0].dlc == 4  # PDOs without an NMT start


# ======================================================================================== JUMO
def test_jumo_fixed_mapping(bench_factory: Callable[..., Bench]) -> None:
    dev = JumoCANtransP(124, "p_ch")
    b = bench_factory([dev], const(p_ch=3e5), start=False)
    node = b.add(124, jumo_od())
    b.start()
    for sub, value in ((0, b"\x00"), (1, b"\x20\x01\x30\x91"), (2, b"\x08\x01\x50\x61")):
        with pytest.raises(SdoAbortedError) as e:
            node.sdo.download(0x1A00, sub, value)
        assert e.value.code == 0x06010002
    node.tpdo.read()
    assert mapping(node.tpdo[1]) == [(0x9130, 1, 32), (0x6150, 1, 8)]
    to_sync_type(node)  # canopen tolerates exactly 0x06010002
    node.nmt.state = "OPERATIONAL"
    assert sends_per_sync(b, node, 0x1FC, [None]) == [True]
    f = b.rec.of(0x1FC)[-1]
    assert f.dlc == 5 and struct.unpack("<iB", f.data) == (3000, 0)


def test_beyond_the_range_what_each_product_sends(bench_factory: Callable[..., Bench]) -> None:
    """Issue 26, decoded by hand from the manuals' layouts: JUMO (0x6150 b1 overrange / b2
    underrange [C]) sends the status with the value it measured; the WIKA D-20-9 has no status
    object (its manual gives none, nor an over-range EMCY) and sends the value as it is [A]
    (the driver judges it by the rig file's range). Ranges: the simulated rig's -1..100 bar."""
    level = {"p_ch": 120e5, "p_l": 120e5}
    rng = (-1e5, 100e5)
    jumo, wika = JumoCANtransP(124, "p_ch", range_pa=rng), WikaD209(0x13, "p_l", range_pa=rng)
    b = bench_factory([jumo, wika], lambda t: dict(level), start=False)
    nj, nw = b.add(124, jumo_od()), b.add(0x13, wika_od())
    b.start()
    for node in (nj, nw):
        to_sync_type(node)
        node.nmt.state = "OPERATIONAL"

    def frames() -> tuple[tuple[int, int], int]:
        start = b.rec.mark()
        b.net.sync.transmit()
        fj = b.rec.wait(0x1FC, since=start)[0]
        fw = b.rec.wait(0x193, since=start)[0]
        return struct.unpack("<iB", fj.data), struct.unpack("<i", fw.data)[0]

    assert frames() == ((120000, 0x02), 120000)  # 3 decimals of bar ([A] both)
    level.update(p_ch=-1.5e5, p_l=-1.5e5)
    assert frames() == ((-1500, 0x04), -1500)
    level.update(p_ch=5e5, p_l=5e5)
    assert frames() == ((5000, 0), 5000)


def test_jumo_status_and_emcy_repeat(bench_factory: Callable[..., Bench]) -> None:
    dev = JumoCANtransP(124, "p_ch")
    b = bench_factory([dev], const(p_ch=3e5), start=False)
    node = b.add(124, jumo_od())
    b.start()
    assert node.sdo[0x2002].raw == 1000
    node.sdo[0x2002].raw = 40  # repeat every 40 ms
    to_sync_type(node)
    node.nmt.state = "OPERATIONAL"
    start = b.rec.mark()
    dev.sensor_fault(True)
    frames = b.rec.wait(0xFC, n=4, since=start, pred=lambda m: m.data[:2] == b"\x00\x50")
    gaps = [f2.timestamp - f1.timestamp for f1, f2 in pairwise(frames)]
    # the node repeats on a 40 ms grid (a late wake-up does not shift the next: 28.9 ms once
    # followed a late one at load), so each gap carries two threads' lateness and the mean of
    # the three only a third of it: the mean within 35-55 ms, and no gap a burst (< 15 ms) or
    # a repeat left out (~80 ms)
    assert 0.035 < sum(gaps) / len(gaps) < 0.055 and all(0.015 < g < 0.075 for g in gaps), gaps
    sends_per_sync(b, node, 0x1FC, [None])
    assert b.rec.of(0x1FC)[-1].data[4] & 0x01  # status b0: sensor faulty
    dev.sensor_fault(False)
    assert node.emcy.wait(0x0000, timeout=1.0) is not None
    time.sleep(0.05)
    start = b.rec.mark()
    time.sleep(0.12)  # 3 repeat periods: no more EMCY
    assert b.rec.of(0xFC, since=start) == []


# ================================================================================ Temposonics
def test_temposonics_factory_stream(bench_factory: Callable[..., Bench]) -> None:
    dev = TemposonicsE(0x20)
    b = bench_factory([dev], const(x_L=12.345e-3, v_L=-0.0123), start=False)
    node = b.add(0x20, temposonics_od())
    b.start()
    boot(b, 0x20)
    power_on = b.rec.wait(0xA0)[0]  # one EMCY after boot-up
    assert power_on.dlc == 8
    assert node.sdo[0x1800][1].raw == 0x400001A0
    assert node.sdo[0x1800][2].raw == 254 and node.sdo[0x1800][5].raw == 1
    node.tpdo.read()
    assert mapping(node.tpdo[1]) == [(0x6020, 1, 32), (0x6030, 1, 16), (0x6400, 1, 8)]
    assert not any(node.tpdo[n].enabled for n in (2, 3, 4))
    assert node.sdo[0x6504].raw == 0x0001 and node.sdo[0x6503].raw == 0
    pos_step_nm, vel_step = node.sdo[0x6005][1].raw, node.sdo[0x6005][2].raw  # 0.001 µm, 0.01 mm/s
    assert node.sdo[0x1017].raw == 0
    node.nmt.state = "OPERATIONAL"
    # (the timeout only bounds a failure: 200 frames of a 1 ms stream took over 2 s once, in
    # the fast lane at load 10; the wait returns at the 200th)
    frames = b.rec.wait(0x1A0, n=200, timeout=10.0)
    assert {f.dlc for f in frames} == {7}
    pos, vel, area = struct.unpack("<ihB", frames[-1].data)
    assert pos * pos_step_nm * 1e-9 == pytest.approx(12.345e-3, abs=pos_step_nm * 0.5e-9)
    assert vel * vel_step * 1e-5 == pytest.approx(-0.0123, abs=vel_step * 0.5e-5)
    assert area == 0
    gaps = sorted(f2.timestamp - f1.timestamp for f1, f2 in pairwise(frames))
    # the 1 ms event timer: the median gap is the period; 0.5-2 ms allows a wall-clock timer
    # thread on a loaded 2-core machine its late wake-ups (not a latency target: a shape check
    # that tells a 1 ms timer from a 10 ms or a 0.1 ms one)
    assert 0.0005 < gaps[len(gaps) // 2] < 0.002


def test_temposonics_heartbeat_off_then_on(bench_factory: Callable[..., Bench]) -> None:
    dev = TemposonicsE(0x20)
    b = bench_factory([dev], const(x_L=0.0, v_L=0.0), start=False)
    node = b.add(0x20, temposonics_od())
    b.start()
    time.sleep(0.2)
    assert [bytes(f.data) for f in b.rec.of(0x720)] == [b"\x00"]  # boot-up only
    node.sdo[0x1017].raw = 20
    node.nmt.wait_for_heartbeat(timeout=1.0)
    assert node.nmt.state == "PRE-OPERATIONAL"


def test_temposonics_magnet_missing(bench_factory: Callable[..., Bench]) -> None:
    level = {"x_L": 5e-3, "v_L": 0.01}
    dev = TemposonicsE(0x20)
    b = bench_factory([dev], lambda t: dict(level), start=False)
    node = b.add(0x20, temposonics_od())
    b.start()
    boot(b, 0x20)
    to_sync_type(node)  # the driver's way: SYNC before start
    node.nmt.state = "OPERATIONAL"
    sends_per_sync(b, node, 0x1A0, [None])
    node.emcy.reset()
    dev.magnet_missing(True)
    err = node.emcy.wait(0x5000, timeout=1.0)
    assert err is not None and err.register == 0x81
    assert node.sdo[0x6503].raw & 0x0001
    level["x_L"] = 9e-3
    sends_per_sync(b, node, 0x1A0, [None])
    pos, vel, _ = struct.unpack("<ihB", b.rec.of(0x1A0)[-1].data)
    assert pos == 5000 and vel == 0  # held at the last valid 5 mm, 1 µm steps
    dev.magnet_missing(False)
    assert node.emcy.wait(0x0000, timeout=1.0) is not None
    assert not node.emcy.active
    assert node.sdo[0x6503].raw == 0
    sends_per_sync(b, node, 0x1A0, [None])
    assert struct.unpack("<ihB", b.rec.of(0x1A0)[-1].data)[0] == 9000


def test_temposonics_save_takes_20ms(bench_factory: Callable[..., Bench]) -> None:
    dev = TemposonicsE(0x20)
    b = bench_factory([dev], const(x_L=0.0, v_L=0.0), start=False)
    node = b.add(0x20, temposonics_od())
    b.start()
    t = time.perf_counter()
    node.store()
    assert time.perf_counter() - t >= 0.020


# ================================================================================== esd AI420
def test_ai420_factory_pdos_and_interrupt_enable(bench_factory: Callable[..., Bench]) -> None:
    dev = EsdCbxAi420(0x30)
    b = bench_factory([dev], const(i=2.5, U=-30.0), start=False)
    node = b.add(0x30, ai420_od())
    b.start()
    assert node.sdo[0x1000].raw & 0xFFFF == 0x0191
    node.tpdo.read()
    assert not node.tpdo[1].enabled
    assert node.tpdo[2].cob_id == 0x2B0 and node.tpdo[3].cob_id == 0x3B0
    assert mapping(node.tpdo[2]) == [(0x6402, 1, 32), (0x6402, 2, 32)]
    assert mapping(node.tpdo[3]) == [(0x6402, 3, 32), (0x6402, 4, 32)]
    assert [node.sdo[0x6421][i].raw for i in (1, 2, 3, 4)] == [7] * 4
    assert node.sdo[0x6423].raw is False and node.sdo[0x6426][1].raw == 0
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.1)  # 10 conversions: nothing with 0x6423 FALSE
    assert b.rec.of(0x2B0) == []
    node.sdo[0x6423].raw = True
    frames = b.rec.wait(0x2B0, n=3, timeout=1.0)
    c1, c2 = struct.unpack("<ii", frames[-1].data)
    volts_per_count = 10.0 / 2**19
    assert c1 * volts_per_count == pytest.approx(2.5 * 1.0, abs=volts_per_count)  # 1 V/A
    assert c2 * volts_per_count == pytest.approx(-30.0 * 0.1, abs=volts_per_count)  # 0.1 V/V


def test_ai420_sync_type1(bench_factory: Callable[..., Bench]) -> None:
    dev = EsdCbxAi420(0x30, current_monitor_v_per_a=0.5)
    b = bench_factory([dev], const(i=4.0, U=10.0), start=False)
    node = b.add(0x30, ai420_od())
    b.start()
    to_sync_type(node, 2)
    to_sync_type(node, 3)
    node.nmt.state = "OPERATIONAL"
    assert sends_per_sync(b, node, 0x2B0, [None, None]) == [True, True]
    assert len(b.rec.of(0x3B0)) == 2
    c1, _ = struct.unpack("<ii", b.rec.of(0x2B0)[-1].data)
    assert c1 == round(4.0 * 0.5 * 2**19 / 10.0)


# ============================================================================ the rig's set
def test_rig_nodes_all_answer_one_sync_with_one_sample(bench_factory: Callable[..., Bench]) -> None:
    calls: list[float] = []

    def sampler(t: float) -> dict[str, float]:
        calls.append(t)
        return {
            "p_ch": 1e5,
            "p_h": 2e5,
            "p_l": 3e5,
            "p_acc": 4e5,
            "x_L": 1e-3,
            "v_L": 0.0,
            "i": 1.0,
            "U": 2.0,
        }

    channel_od = {
        "p_ch": danfoss_od,
        "p_h": danfoss_od,
        "p_l": wika_od,
        "p_acc": wika_od,
        "x_L": temposonics_od,
        "i_coil": ai420_od,
    }
    b = bench_factory([], sampler, start=False)
    b.ns = build_rig_nodes(
        b.wire,
        sampler,
        lambda m: m.timestamp - b.t0,
        seed=1,
        sensing={k: Sensing() for k in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i", "U")},
    )
    ns = b.ns
    assert ns["p_ch"].node_id == 0x11 and ns["v_L"] is ns["x_L"] and ns["i"] is ns.node(0x30)
    assert isinstance(ns["p_h"], DanfossDSTP92C) and isinstance(ns["p_acc"], WikaD209)
    nodes = {name: b.add(nid, channel_od[name]()) for name, nid in RIG_NODE_IDS.items()}
    b.start()
    for nid in RIG_NODE_IDS.values():
        boot(b, nid)
    for name, node in nodes.items():
        for n in (2, 3) if name == "i_coil" else (1,):
            to_sync_type(node, n)
    b.net.nmt.state = "OPERATIONAL"  # broadcast start
    calls.clear()
    tpdo_ids = [0x191, 0x192, 0x193, 0x194, 0x1A0, 0x2B0, 0x3B0]
    for _ in range(3):
        start = b.rec.mark()
        b.net.sync.transmit()
        for cid in tpdo_ids:
            b.rec.wait(cid, since=start)
    assert len(calls) == 3  # the plant sampled once per SYNC
    b.barrier(nodes["p_ch"])
    assert all(len(b.rec.of(cid)) == 3 for cid in tpdo_ids)
    assert all(s.dropped_late == 0 and s.dropped_window == 0 for s in ns.stats().values())
