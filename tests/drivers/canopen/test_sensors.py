"""drivers/canopen/sensors.py against recorded exchanges: the scripted peer of drivers/canopen/sim/scripted.py
holds each product's factory defaults as its manual gives them (INSTRUMENTS.md §3–§5) and answers a
real canopen master over python-can's virtual bus. Values the manuals do not give are [A] in the
presets' docstrings."""

from __future__ import annotations

import itertools
import math
import struct
import time
from collections.abc import Iterator

import canopen
import numpy as np
import pytest

from drivers.canopen.sim import scripted as M
from drivers.canopen.sim import scripted_presets as P
from drivers.canopen.current_monitor import CurrentMonitor
from drivers.canopen.position import PositionSensor
from drivers.canopen.pressure import PressureTransducer
from drivers.canopen.sensor_types import Calibration, EmcyEvent, SdoAbort
from drivers.canopen.codes import EMCY_COB_BASE, emcy_meaning, unit_name
from drivers.core.errors import InstrumentTimeout, ProtocolError

_chan = itertools.count()
SDO_S = 0.2  # SDO timeout for the scripted peer (answers in < 1 ms)


@pytest.fixture
def bus() -> Iterator[tuple[canopen.Network, M.CanopenMock]]:
    channel = f"co-sensors-{next(_chan)}"
    mock = M.CanopenMock(channel)
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel)
    yield net, mock
    net.disconnect()
    mock.close()


def writes(mock: M.CanopenMock, node_id: int) -> list[tuple[int, int, int]]:
    return [(w.index, w.subindex, w.value) for w in mock.writes_to(node_id) if w.abort is None]


def wait_for(pred, timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def up(sensor, **kw):
    sensor.ping()
    sensor.commission(**kw)
    return sensor


# ============================================================================ CiA 404 pressure
def test_danfoss_dst_p92c_manual_frame(bus):
    """§4 [DAN]: TPDO1 DLC 5, 0x91300120 + 0x61500108; `A0 86 01 00 00` = 100000, status 0.
    My reading of the example: it fixes only the INT32 (100000, little-endian) and the valid status
    byte; the physical value needs 0x6131/0x6132 from the device, which the example does not give.
    With 0x6132 = 3 and bar ([A] preset values) it is 100.000 bar = 1e7 Pa."""
    net, mock = bus
    node = mock.add(P.danfoss_dst_p92c(0x11, pressure=100000, digits=3, unit=M.BAR))
    p = up(PressureTransducer(net, 0x11, "p_ch", sdo_timeout_s=SDO_S))
    assert p.channels == (("p_ch", "Pa"),)
    assert (p.cob_id, p.payload_bytes) == (0x191, 5)
    assert [str(e) for e in p.tpdo.entries] == ["0x9130:01/32", "0x6150:01/8"]
    frame = node.tpdo_payload(1)
    assert frame == bytes.fromhex("A0 86 01 00 00")  # the manual's own frame
    assert p.decode(frame) == pytest.approx((1e7,))
    node.set(0x6150, 1, 0x01)  # status != 0: value invalid
    assert math.isnan(p.decode(node.tpdo_payload(1))[0])
    # heartbeat first, then the §0 order; no mapping write (nothing to remap)
    assert writes(mock, 0x11) == [
        (0x1017, 0, 100),
        (0x1800, 1, 0x80000191),
        (0x1800, 2, 1),
        (0x1800, 5, 0),
        (0x1800, 1, 0x191),
    ]
    assert node.get(0x1800, 2) == 1 and node.get(0x1800, 5) == 0


def test_wika_default_int32_dlc4(bus):
    """§4 [WIKA5]: default 0x2090:00 INT32, DLC 4 ([A] scaled like 0x9130 by 0x6132/0x6131)."""
    net, mock = bus
    node = mock.add(P.wika_d20_9(0x12, pressure=123456, digits=3))
    p = up(PressureTransducer(net, 0x12, "p_h", sdo_timeout_s=SDO_S))
    assert (p.cob_id, p.payload_bytes) == (0x192, 4)
    assert [str(e) for e in p.tpdo.entries] == ["0x2090:00/32"]
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((123.456e5,))
    assert p.decode(struct.pack("<i", -1000)) == pytest.approx((-1e5,))
    assert not any(i == 0x1A00 for i, _, _ in writes(mock, 0x12))


def test_wika_remap_real32_follows_canopen_save_order(bus):
    """remap="real32" in PRE-OP: the writes follow canopen's PdoMap.save() order (§0), only what must
    change, and a REAL32 frame decodes; canopen's own save() on a twin node writes a superset."""
    net, mock = bus
    node = mock.add(P.wika_d20_9(0x12))
    p = up(PressureTransducer(net, 0x12, "p_h", remap="real32", sdo_timeout_s=SDO_S))
    mine = writes(mock, 0x12)
    assert mine == [
        (0x1017, 0, 100),
        (0x1800, 1, 0x80000192),
        (0x1800, 2, 1),
        (0x1800, 5, 0),
        (0x1A00, 0, 0),
        (0x1A00, 1, 0x61300120),
        (0x1A00, 0, 1),
        (0x1800, 1, 0x192),
    ]
    assert p.payload_bytes == 4 and [str(e) for e in p.tpdo.entries] == ["0x6130:01/32"]
    assert p.decode(struct.pack("<f", 2.5)) == pytest.approx((2.5e5,))
    node.set(0x6130, 1, 61.25)
    assert node.tpdo_payload(1) == struct.pack("<f", 61.25)
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((61.25e5,))
    assert p.read_now() == {"p_h": pytest.approx(61.25e5)}

    # canopen's own save() on an identical node: my sequence is an ordered subsequence of its one
    mock.add(P.wika_d20_9(0x13))
    twin = canopen.RemoteNode(0x13, p.node.object_dictionary)
    net.add_node(twin)
    pdo = twin.tpdo[1]
    pdo.read()
    pdo.clear()
    pdo.add_variable(0x6130, 1, 32)
    pdo.trans_type, pdo.event_timer = 1, 0
    pdo.save()

    def norm(ws, nid):  # COB-IDs relative to the node id
        return [(i, s, v - nid if 0x1800 <= i <= 0x19FF and s == 1 else v) for i, s, v in ws]

    theirs = norm(writes(mock, 0x13), 0x13)
    assert (0x1800, 3, 0) in theirs  # canopen also rewrites the inhibit time
    it = iter(theirs)
    assert all(w in it for w in norm(mine[1:], 0x12)), (mine, theirs)


def test_wika_remap_outside_preop_is_refused_and_restored(bus):
    """§4 [WIKA-TOC]: mapping changes only in PRE-OP (abort 0x08000022): ProtocolError with the code,
    and the TPDO is left valid with its old mapping."""
    net, mock = bus
    node = mock.add(P.wika_d20_9(0x12))
    node.state = M.OPERATIONAL
    p = PressureTransducer(net, 0x12, "p_h", remap="real32", sdo_timeout_s=SDO_S)
    p.ping()
    with pytest.raises(SdoAbort) as ei:
        p.commission()
    assert ei.value.code == 0x08000022 and (ei.value.index, ei.value.subindex) == (0x1A00, 0)
    text = str(ei.value)
    assert (
        "0x08000022" in text
        and "node 0x12" in text
        and "0x1A00:00" in text
        and "device state" in text
    )
    assert (
        node.get(0x1800, 1) == 0x192
        and node.get(0x1A00, 0) == 1
        and node.get(0x1A00, 1) == 0x20900020
    )


def test_jumo_fixed_mapping(bus):
    """§4 [JUMO17]: fixed 0x9130 + 0x6150 mapping. Plain commissioning writes no mapping; with
    remap="real32" the count write aborts 0x06010002 and commissioning still succeeds, decoding the
    mapping it read. Status b0 sensor faulty / b1 overrange → NaN."""
    net, mock = bus
    node = mock.add(P.jumo_cantrans_p(124, pressure=25000, digits=2))
    p = up(PressureTransducer(net, 124, "p_l", sdo_timeout_s=SDO_S))
    assert not any(i == 0x1A00 for i, _, _ in writes(mock, 124))
    assert (p.cob_id, p.payload_bytes) == (0x180 + 124, 5)
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((250e5,))


def test_jumo_remap_refused_count_write(bus):
    """remap="real32" on the fixed mapping: abort 0x06010002 on the count write only; kept mapping."""
    net, mock = bus
    node = mock.add(P.jumo_cantrans_p(124, pressure=-1234, digits=2))
    p = up(PressureTransducer(net, 124, "p_l", remap="real32", sdo_timeout_s=SDO_S))
    aborted = [w for w in mock.writes_to(124) if w.abort is not None]
    assert [(w.index, w.subindex, w.abort) for w in aborted] == [(0x1A00, 0, 0x06010002)]
    assert p.remap_refused and "0x06010002" in p.remap_refused
    assert [str(e) for e in p.tpdo.entries] == ["0x9130:01/32", "0x6150:01/8"]
    assert node.get(0x1800, 1) == 0x180 + 124 and node.get(0x1800, 2) == 1  # still switched, valid
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((-12.34e5,))
    # b0 sensor faulty: invalid (NaN); b1 overrange / b2 underrange: out of range (±inf)
    for bit, want in ((0x01, None), (0x02, math.inf), (0x04, -math.inf)):
        node.set(0x6150, 1, bit)
        got = p.decode(node.tpdo_payload(1))[0]
        assert math.isnan(got) if want is None else got == want
    assert p.identity()["remap_refused"] == p.remap_refused


# --------------------------------------------------------------- out of range (issue 26)
@pytest.mark.parametrize("product", ["danfoss", "jumo"])
def test_status_over_and_under_range_is_out_of_range_not_invalid(bus, product):
    """§4: 0x6150 b1 overrange / b2 underrange (JUMO [C], Danfoss [A] the same layout): the sample
    decodes as +inf / -inf (out of range), and `reported` is the reading the frame carries; b0
    sensor faulty, or b0 with b1, stays invalid (NaN). No rig-file range is needed for it."""
    net, mock = bus
    make, nid = (P.danfoss_dst_p92c, 0x11) if product == "danfoss" else (P.jumo_cantrans_p, 124)
    node = mock.add(make(nid, pressure=120000, digits=3, unit=M.BAR))  # 120 bar
    p = up(PressureTransducer(net, nid, "p_h", sdo_timeout_s=SDO_S))
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((120e5,))
    node.set(0x6150, 1, 0x02)
    frame = node.tpdo_payload(1)
    assert p.decode(frame) == (math.inf,)
    assert p.reported(frame) == pytest.approx((120e5,))
    node.set(0x9130, 1, -2000)
    node.set(0x6150, 1, 0x04)
    frame = node.tpdo_payload(1)
    assert p.decode(frame) == (-math.inf,) and p.reported(frame) == pytest.approx((-2e5,))
    for status in (0x01, 0x03, 0x08):
        node.set(0x6150, 1, status)
        assert math.isnan(p.decode(node.tpdo_payload(1))[0])


def test_danfoss_value_beyond_the_rig_file_range_without_its_flag(bus):
    """A value beyond `range_pa` is out of range even when the status says valid (compared before
    calibration); inside the range it decodes as before, the ends included."""
    net, mock = bus
    node = mock.add(P.danfoss_dst_p92c(0x11, pressure=100000, digits=3, unit=M.BAR))
    p = up(
        PressureTransducer(
            net,
            0x11,
            "p_h",
            range_pa=(-1e5, 100e5),
            calibration={"p_h": Calibration(1.0, 5e5)},  # range before calibration: 100 + 5 bar in
            sdo_timeout_s=SDO_S,
        )
    )
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((100e5 + 5e5,))  # at the end: in
    node.set(0x9130, 1, 100001)
    frame = node.tpdo_payload(1)
    assert p.decode(frame) == (math.inf,) and p.reported(frame) == pytest.approx((100.001e5 + 5e5,))
    node.set(0x9130, 1, -1001)
    assert p.decode(node.tpdo_payload(1)) == (-math.inf,)


@pytest.mark.parametrize("remap", ["none", "real32"])
def test_wika_beyond_the_range_both_mappings(bus, remap):
    """WIKA D-20-9 has no status object (§4: faults by EMCY): its range is the rig file's. Both
    mappings (0x2090 INT32, 0x6130 REAL32): beyond the range ±inf with the reading reported; no
    range given: the value as it comes."""
    net, mock = bus
    node = mock.add(P.wika_d20_9(0x13, pressure=105000, digits=3))  # 105 bar
    p = up(
        PressureTransducer(
            net, 0x13, "p_l", remap=remap, range_pa=(-1e5, 100e5), sdo_timeout_s=SDO_S
        )
    )
    if remap == "real32":
        node.set(0x6130, 1, 105.0)
    frame = node.tpdo_payload(1)
    assert p.decode(frame) == (math.inf,) and p.reported(frame) == pytest.approx((105e5,))
    if remap == "real32":
        node.set(0x6130, 1, -1.5)
        assert p.decode(node.tpdo_payload(1)) == (-math.inf,)
        node.set(0x6130, 1, math.inf)  # a REAL32 +inf is over range, NaN invalid
        assert p.decode(node.tpdo_payload(1)) == (math.inf,)
        node.set(0x6130, 1, math.nan)
        assert math.isnan(p.decode(node.tpdo_payload(1))[0])
    else:
        node.set(0x2090, 0, -1500)
        assert p.decode(node.tpdo_payload(1)) == (-math.inf,)
    mock.add(P.wika_d20_9(0x14, pressure=105000, digits=3))
    q = up(PressureTransducer(net, 0x14, "p_acc", sdo_timeout_s=SDO_S))
    assert q.decode(mock.nodes[0x14].tpdo_payload(1)) == pytest.approx((105e5,))


def test_pressure_units_and_calibration(bus):
    net, mock = bus
    mock.add(P.danfoss_dst_p92c(0x11, pressure=1000, digits=0, unit=M.MBAR))
    p = up(
        PressureTransducer(
            net, 0x11, "p_ch", calibration={"p_ch": Calibration(2.0, -1000.0)}, sdo_timeout_s=SDO_S
        )
    )
    assert (
        unit_name(M.MBAR) == "mbar"
        and unit_name(M.PASCAL) == "Pa"
        and unit_name(0x034E0000) == "kbar"
    )
    assert p.decode(bytes.fromhex("E8 03 00 00 00")) == pytest.approx((2 * 1e5 - 1000.0,))
    assert p.read_now() == {"p_ch": pytest.approx(2 * 1e5 - 1000.0)}
    mock.add(P.danfoss_dst_p92c(0x15, unit=0x002D0000))  # °C: not a pressure
    with pytest.raises(ProtocolError, match=r"0x002D0000.*not a pressure unit"):
        up(PressureTransducer(net, 0x15, "p_acc", sdo_timeout_s=SDO_S))
    with pytest.raises(ValueError, match="unknown channel"):
        PressureTransducer(net, 0x16, "p_x", calibration={"p_y": Calibration()})


# ============================================================================ CiA 406 position
def test_temposonics_e_defaults(bus):
    """§5 [TS-E32/33/36]: TPDO1 0x40000180+id, type 254, 1 ms timer, 7-byte mapping, heartbeat off.
    Commissioning writes the heartbeat first, then type 1 / timer 0 in the §0 order keeping bit 30;
    steps: 0x6005:01 = 1000 × 0.001 µm = 1 µm per count, 0x6005:02 = 100 × 0.01 mm/s = 1 mm/s."""
    net, mock = bus
    node = mock.add(P.temposonics_e(0x20, position=123456, velocity=-250))
    x = PositionSensor(net, 0x20, sdo_timeout_s=SDO_S)
    x.ping()
    pdo = x.node.tpdo[1]
    x.pdos.read_tpdos()  # what the node ships
    assert (pdo.trans_type, pdo.event_timer, pdo.cob_id, pdo.rtr_allowed) == (254, 1, 0x1A0, False)
    x.commission()
    assert writes(mock, 0x20) == [
        (0x1017, 0, 100),
        (0x1800, 1, 0xC00001A0),
        (0x1800, 2, 1),
        (0x1800, 5, 0),
        (0x1800, 1, 0x400001A0),
    ]
    assert node.get(0x1017, 0) == 100
    assert x.channels == (("x_L", "m"), ("v_L", "m/s"))
    assert (x.cob_id, x.payload_bytes) == (0x1A0, 7)
    frame = node.tpdo_payload(1)
    assert len(frame) == 7
    assert x.decode(frame) == pytest.approx((0.123456, -0.25))
    assert x.decode(struct.pack("<ihB", -2000, 32767, 0)) == pytest.approx((-0.002, 32.767))
    node.set(0x6400, 1, 0x01)  # work area: out of range
    assert all(math.isnan(v) for v in x.decode(node.tpdo_payload(1)))
    node.set(0x6400, 1, 0x06)  # work-area limits only
    assert x.decode(node.tpdo_payload(1)) == pytest.approx((0.123456, -0.25))
    assert x.read_now() == {"x_L": pytest.approx(0.123456), "v_L": pytest.approx(-0.25)}
    ident = x.identity()
    assert str(ident["vendor_name"]).startswith("MTS")
    assert ident["device_name"] == "Temposonics E-Series CANopen"  # segmented upload
    assert ident["position_step_nm"] == 1000
    assert ident["mapping"] == ["0x6020:01/32", "0x6030:01/16", "0x6400:01/8"]


def test_temposonics_emcy(bus):
    """§5: the power-on EMCY is harmless; magnet missing → position invalid (effect flag), 0x0000
    clears; EMCY frames are 8 bytes at 0x80+id."""
    net, mock = bus
    node = mock.add(P.temposonics_e(0x20, position=5000, velocity=10))
    x = PositionSensor(net, 0x20, sdo_timeout_s=SDO_S)
    events: list[EmcyEvent] = []
    x.node.emcy.add_callback(lambda e: events.append(x.on_emcy(e.code, e.register, e.data)))
    assert x.emcy_cob_id == EMCY_COB_BASE + 0x20 == 0xA0
    mock.send_emcy(0x20, 0x5000, 0x00, b"\x01\x02")  # power-on, content [A]
    assert wait_for(lambda: len(events) == 1)
    assert events[0].effect == "ignore" and "power-on" in events[0].meaning
    up(x)
    frame = node.tpdo_payload(1)
    assert x.decode(frame) == pytest.approx((0.005, 0.01))
    mock.send_emcy(0x20, 0xFF00, 0x81)
    assert wait_for(lambda: len(events) == 2)
    assert (
        events[1].effect == "flag" and "magnet" in events[1].meaning and events[1].register == 0x81
    )
    assert all(math.isnan(v) for v in x.decode(frame))
    mock.send_emcy(0x20, 0x0000, 0x00)
    assert wait_for(lambda: len(events) == 3)
    assert events[2].effect == "clear" and events[2].meaning.startswith("error reset")
    assert x.decode(frame) == pytest.approx((0.005, 0.01))
    mock.send_emcy(0x20, 0x8130, 0x11)  # heartbeat error: policy
    assert wait_for(lambda: len(events) == 4)
    assert events[3].effect == "flag" and "heartbeat" in events[3].meaning
    assert x.decode(frame) == pytest.approx((0.005, 0.01))
    # policies: magnet missing is at least "flag"; other codes take the policy as given
    mock.add(P.temposonics_e(0x21))
    mock.add(P.temposonics_e(0x22))
    warn = up(PositionSensor(net, 0x21, emcy_policy="warn", sdo_timeout_s=SDO_S))
    assert warn.on_emcy(0xFF00, 0x81, bytes(5)).effect == "flag"
    assert warn.on_emcy(0x3100, 0x05, bytes(5)).effect == "warn"
    assert warn.on_emcy(0x3100, 0x05, bytes(5)).meaning == "main voltage"
    trip = up(PositionSensor(net, 0x22, emcy_policy="trip", sdo_timeout_s=SDO_S))
    assert trip.on_emcy(0xFF00, 0x81, bytes(5)).effect == "trip"
    p = PressureTransducer(net, 0x23, "p", sdo_timeout_s=SDO_S)
    assert p.on_emcy(0x8240, 0x11, bytes(5)) == EmcyEvent(
        0x23, 0x8240, 0x11, bytes(5), "unexpected SYNC data length", "flag"
    )


def test_temposonics_magnet_missing_at_commissioning(bus):
    """0x6503 bit 0 (missing magnet, §5) read at commissioning → position invalid until 0x0000."""
    net, mock = bus
    node = mock.add(P.temposonics_e(0x20, position=1000))
    node.set(0x6503, 0, 0x0001)
    x = up(PositionSensor(net, 0x20, channels=("x_L",), sdo_timeout_s=SDO_S))
    assert x.channels == (("x_L", "m"),)
    assert math.isnan(x.decode(node.tpdo_payload(1))[0])
    assert math.isnan(x.read_now()["x_L"])
    assert x.on_emcy(0, 0, bytes(5)).effect == "clear"
    assert x.decode(node.tpdo_payload(1)) == pytest.approx((0.001,))


# ============================================================================ CiA 401 analog in
def test_esd_ai420_tpdo2_int32(bus):
    """§3 [ESD-AI46/83]: TPDO1 unused, TPDO2 = 0x280+id with ch1–2 as INT32 0x6402: TPDO2 is found
    and switched, TPDO1 is not touched."""
    net, mock = bus
    node = mock.add(P.esd_cbx_ai420(0x30, counts=(262144, -131072, 7, 8)))
    c = up(
        CurrentMonitor(
            net,
            0x30,
            volts_per_count=10 / 2**19,
            amps_per_volt=2.0,
            volts_per_volt=10.0,
            calibration={"u_coil": Calibration(1.0, 0.5)},
            sdo_timeout_s=SDO_S,
        )
    )
    assert (c.tpdo.number, c.cob_id, c.payload_bytes) == (2, 0x2B0, 8)
    assert writes(mock, 0x30) == [
        (0x1017, 0, 100),
        (0x1801, 1, 0x800002B0),
        (0x1801, 2, 1),
        (0x1801, 1, 0x2B0),
    ]
    frame = node.tpdo_payload(2)
    assert frame == struct.pack("<ii", 262144, -131072)
    assert c.decode(frame) == pytest.approx((5.0 * 2.0, -2.5 * 10.0 + 0.5))
    assert c.channels == (("i_coil", "A"), ("u_coil", "V"))
    assert c.read_now() == {"i_coil": pytest.approx(10.0), "u_coil": pytest.approx(-24.5)}


def test_wago_6401_int16_tpdo1(bus):
    """§3 [WAGO129]: 0x6401 16-bit inputs on TPDO1 ([A] four of them, 8 bytes); inputs 3 and 4 used,
    decoded signed."""
    net, mock = bus
    node = mock.add(P.wago_750(0x31, counts=(1, 2, 16384, -8192)))
    c = up(
        CurrentMonitor(
            net,
            0x31,
            inputs=(3, 4),
            volts_per_count=10 / 32767,
            amps_per_volt=1.0,
            volts_per_volt=20.0,
            sdo_timeout_s=SDO_S,
        )
    )
    assert (c.tpdo.number, c.cob_id, c.payload_bytes) == (1, 0x1B1, 8)
    assert c.decode(node.tpdo_payload(1)) == pytest.approx(
        (16384 * 10 / 32767, -8192 * 10 / 32767 * 20)
    )


def test_unknown_mapped_objects_are_skipped(bus):
    """A manufacturer object the master's dictionary lacks (canopen drops it from its map) and a
    CiA 301 dummy entry: the raw entries are read and the inputs decode at the right offsets."""
    net, mock = bus
    node = mock.add(P.wago_750(0x32, counts=(-300, 400, 0, 0), prefix=[0x21000108, 0x00050008]))
    node.set(0x2100, 1, 0xAA)
    c = up(
        CurrentMonitor(
            net,
            0x32,
            volts_per_count=1.0,
            amps_per_volt=1.0,
            volts_per_volt=1.0,
            sdo_timeout_s=SDO_S,
        )
    )
    assert [str(e) for e in c.tpdo.entries] == [
        "0x2100:01/8",
        "0x0005:00/8",
        "0x6401:01/16",
        "0x6401:02/16",
    ]
    assert c.payload_bytes == 6
    assert node.tpdo_payload(1) == bytes([0xAA, 0]) + struct.pack("<hh", -300, 400)
    assert c.decode(node.tpdo_payload(1)) == (-300.0, 400.0)


# ============================================================================ bring-up rules
def test_sync_counter_written_only_when_it_differs(bus):
    net, mock = bus
    mock.add(P.temposonics_e(0x20))
    up(PositionSensor(net, 0x20, sdo_timeout_s=SDO_S), sync_counter=0)
    assert (0x1019, 0, 0) not in writes(mock, 0x20)
    mock.add(P.temposonics_e(0x24))
    up(PositionSensor(net, 0x24, heartbeat_ms=50, sdo_timeout_s=SDO_S), sync_counter=16)
    w = writes(mock, 0x24)
    assert w[:3] == [(0x1017, 0, 50), (0x1019, 0, 16), (0x1800, 1, 0xC00001A4)]
    with pytest.raises(SdoAbort, match="0x06090030"):  # §0: 1 is invalid
        up(PositionSensor(net, 0x24, sdo_timeout_s=SDO_S), sync_counter=1)


def test_sync_window_and_missing_sync_counter(bus):
    net, mock = bus
    node = mock.add(P.esd_cbx_ai420(0x30))
    node.objects[(0x1007, 0)] = M.u32(0)
    up(
        CurrentMonitor(
            net, 0x30, volts_per_count=1, amps_per_volt=1, volts_per_volt=1, sdo_timeout_s=SDO_S
        ),
        sync_window_us=800,
    )
    assert writes(mock, 0x30)[:2] == [(0x1017, 0, 100), (0x1007, 0, 800)]
    plain = mock.add(P.esd_cbx_ai420(0x33))
    del plain.objects[(0x1019, 0)]  # no 0x1007, no 0x1019
    up(
        CurrentMonitor(
            net, 0x33, volts_per_count=1, amps_per_volt=1, volts_per_volt=1, sdo_timeout_s=SDO_S
        ),
        sync_window_us=800,
    )
    assert not any(i in (0x1007, 0x1019) for i, _, _ in writes(mock, 0x33))
    with pytest.raises(ProtocolError, match="no SYNC counter object"):
        up(
            CurrentMonitor(
                net, 0x33, volts_per_count=1, amps_per_volt=1, volts_per_volt=1, sdo_timeout_s=SDO_S
            ),
            sync_counter=8,
        )


def test_recommissioning_writes_nothing_new(bus):
    """Already type 1 / timer 0 / valid: the second commissioning writes only the heartbeat."""
    net, mock = bus
    mock.add(P.temposonics_e(0x20))
    x = up(PositionSensor(net, 0x20, sdo_timeout_s=SDO_S))
    n = len(mock.writes_to(0x20))
    x.commission()
    assert writes(mock, 0x20)[n:] == [(0x1017, 0, 100)]


def test_switch_not_applied_is_detected(bus):
    """A node that acknowledges the type write but keeps type 254: the read-back check catches it."""
    net, mock = bus
    node = mock.add(P.danfoss_dst_p92c(0x11))
    node.ignored.add((0x1800, 2))
    with pytest.raises(ProtocolError, match="transmission type 254, valid; wanted type 1"):
        up(PressureTransducer(net, 0x11, "p_ch", sdo_timeout_s=SDO_S))


def test_sdo_abort_is_protocol_error_with_code(bus):
    net, mock = bus
    node = mock.add(P.danfoss_dst_p92c(0x11))
    node.objects[(0x1017, 0)].access = "ro"
    p = PressureTransducer(net, 0x11, "p_ch", sdo_timeout_s=SDO_S)
    p.ping()
    with pytest.raises(ProtocolError) as ei:
        p.commission()
    assert isinstance(ei.value, SdoAbort) and ei.value.code == 0x06010002
    msg = str(ei.value)
    assert "node 0x11" in msg and "0x1017:00" in msg and "0x06010002" in msg and "read-only" in msg


def test_no_answer_is_timeout_naming_the_node(bus):
    net, mock = bus
    p = PressureTransducer(net, 0x33, "p_acc", sdo_timeout_s=0.03)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout, match=r"node 0x33.*did not answer 2 SDO"):
        p.ping(attempts=2)
    # a bad input is refused, never a hang: two 30 ms attempts return well within 5 s even on a
    # loaded machine (the bound is a hang detector, not a speed target)
    assert time.monotonic() - t0 < 5.0
    node = mock.add(P.danfoss_dst_p92c(0x34))
    mock.mute.add(0x34)
    q = PressureTransducer(net, 0x34, "p_acc", sdo_timeout_s=0.03)
    with pytest.raises(InstrumentTimeout, match="0x34"):
        q.ping(attempts=1)
    mock.mute.clear()
    assert q.ping() == 0x194 and node.get(0x1000, 0) == 0x194


def test_wrong_device_type(bus):
    net, mock = bus
    mock.add(P.temposonics_e(0x20))
    p = PressureTransducer(net, 0x20, "p_ch", sdo_timeout_s=SDO_S)
    assert p.ping() == 0x196
    with pytest.raises(ProtocolError, match=r"profile 0x0196 .*expected 0x0194.*node 0x20"):
        p.commission()
    assert mock.writes_to(0x20) == []  # nothing written


def test_wrong_dlc_and_uncommissioned(bus):
    net, mock = bus
    mock.add(P.danfoss_dst_p92c(0x11))
    p = PressureTransducer(net, 0x11, "p_ch", sdo_timeout_s=SDO_S)
    with pytest.raises(ProtocolError, match="not commissioned"):
        p.decode(bytes(5))
    up(p)
    with pytest.raises(ProtocolError, match=r"TPDO1 0x191.*DLC 4, the mapping read back gives 5"):
        p.decode(bytes(4))
    with pytest.raises(ProtocolError, match="DLC 6"):
        p.decode(bytes(6))


def test_no_carrier_tpdo(bus):
    net, mock = bus
    node = mock.add(P.esd_cbx_ai420(0x30))
    with pytest.raises(ProtocolError, match=r"no TPDO maps inputs \(5, 6\).*TPDO2: 0x6402:01/32"):
        up(
            CurrentMonitor(
                net,
                0x30,
                inputs=(5, 6),
                volts_per_count=1,
                amps_per_volt=1,
                volts_per_volt=1,
                sdo_timeout_s=SDO_S,
            )
        )
    assert node.get(0x1801, 1) == 0x2B0


def test_emcy_tables():
    assert emcy_meaning(0x8240) == "unexpected SYNC data length"
    assert emcy_meaning(0x0000) == "error reset / no error"
    assert emcy_meaning(0x4210) == "device temperature"
    assert emcy_meaning(0x2345) == "current, device output side"
    assert emcy_meaning(0x8F00) == "monitoring"


def test_dictionary_from_eds_file(bus, tmp_path):
    """od= an EDS/DCF path: canopen.import_od, completed with the objects the master needs."""
    from drivers.canopen.master_od import build_od

    net, mock = bus
    path = tmp_path / "dst_p92c.eds"
    od = build_od(None, 0x11)
    del od[0x6150]  # an EDS without the status object
    canopen.export_od(od, str(path))
    node = mock.add(P.danfoss_dst_p92c(0x11))
    p = up(PressureTransducer(net, 0x11, "p_ch", od=str(path), sdo_timeout_s=SDO_S))
    assert 0x6150 in p.node.object_dictionary
    assert p.decode(node.tpdo_payload(1)) == pytest.approx((1e7,))


# ============================================================================ counts (sessions)
def _decodes_as_counts(sensor, frames_counts):
    """Each frame's decoded values are count x scale + offset of its counts, bit for bit, with
    the sensor's quanta() (what the session stores: rig/session/counts.py)."""
    q = sensor.quanta()
    names = [c for c, _u in sensor.channels]
    for frame, counts in frames_counts:
        got = sensor.decode(frame)
        for name, value, count in zip(names, got, counts):
            scale, offset = q[name]
            want = float(np.float64(count) * scale + offset)  # the session reader's formula
            assert struct.pack("<d", value) == struct.pack("<d", want), (name, count)


def test_quanta_give_the_decoded_values_back_bit_for_bit(bus):
    net, mock = bus
    mock.add(P.danfoss_dst_p92c(0x11, pressure=1000, digits=3, unit=M.MBAR))
    p = up(
        PressureTransducer(
            net, 0x11, "p_ch", calibration={"p_ch": Calibration(1.0013, -12.5)}, sdo_timeout_s=SDO_S
        )
    )
    pv = [(struct.pack("<iB", n, 0), (n,)) for n in (0, 1, -1, 1000, 123457, -98765, 2**31 - 1)]
    _decodes_as_counts(p, pv)
    mock.add(P.temposonics_e(0x20, position=123456, velocity=-250))
    x = up(PositionSensor(net, 0x20, sdo_timeout_s=SDO_S))
    fr = [
        (struct.pack("<ihB", a, b, 0), (a, b)) for a, b in ((123456, -250), (-2000, 32767), (7, -7))
    ]
    _decodes_as_counts(x, fr)
    mock.add(P.esd_cbx_ai420(0x30, counts=(262144, -131072, 7, 8)))
    c = up(
        CurrentMonitor(
            net,
            0x30,
            volts_per_count=10 / 2**19,
            amps_per_volt=2.0,
            volts_per_volt=10.0,
            calibration={"u_coil": Calibration(1.0, 0.5)},
            sdo_timeout_s=SDO_S,
        )
    )
    _decodes_as_counts(
        c, [(struct.pack("<ii", a, b), (a, b)) for a, b in ((262144, -131072), (1, -1))]
    )
    assert set(p.quanta()) == {"p_ch"} and set(x.quanta()) == {"x_L", "v_L"}


def test_a_real32_pressure_has_no_quantum(bus):
    net, mock = bus
    mock.add(P.wika_d20_9(0x12))
    p = up(PressureTransducer(net, 0x12, "p_h", remap="real32", sdo_timeout_s=SDO_S))
    assert p.quanta() == {}  # a REAL32 is no count: the session stores it as float32
