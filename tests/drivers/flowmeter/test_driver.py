"""Flow meter driver: recorded Modbus RTU exchanges (frames written out from the Modbus spec and the
E+H / Siemens maps, CRCs from a small CRC function of this file), then the driver against the
simulated meter over a pty at the Promass factory settings."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time

import pytest

from drivers.core.errors import ChecksumError, InstrumentTimeout, ModbusError, ProtocolError
from drivers.flowmeter.driver import FlowMeter
from drivers.flowmeter.registers import (
    PROMASS_83,
    SITRANS_F_MASS_6000,
    Quantity,
    bytes_to_registers,
    registers_to_bytes,
)
from drivers.flowmeter.sim import SimFlowMeter

from tests.drivers.conftest import FakeClock, FakePlant, ScriptedTransport

H = bytes.fromhex


def crc(frame: bytes) -> bytes:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF), appended low byte first."""
    reg = 0xFFFF
    for byte in frame:
        reg ^= byte
        for _ in range(8):
            lsb = reg & 1
            reg >>= 1
            if lsb:
                reg ^= 0xA001
    return frame + bytes((reg & 0xFF, reg >> 8))


def test_crc_helper_matches_the_spec_example():
    # the Modbus over serial line guide's example request: 02 07 -> CRC 41 12
    assert crc(H("02 07")) == H("02 07 41 12")


# E+H Promass 83 at factory settings: address 247 (F7), FC 03; E+H register 2009 -> PDU 2008 (07 D8),
# totaliser 2610 -> 2609 (0A 31), system condition 6859 -> 6858 (1A CA)
REQ_FLOW = crc(H("F7 03 07 D8 00 02"))
REQ_TOTAL = crc(H("F7 03 0A 31 00 02"))
REQ_STATUS = crc(H("F7 03 1A CA 00 01"))
REQ_MASS = crc(H("F7 03 07 D6 00 02"))  # E+H "register 2007" -> PDU 2006
STATUS_OK = crc(H("F7 03 02 00 01"))

# 1.5 L/min = float 3F C0 00 00 (A B C D), 12.345 L = 41 45 85 1F, in each byte order. E+H
# number the bytes 3 (A, sign and exponent) down to 0 (D), listed in the order they are sent
# (INSTRUMENTS.md §6): 3-2-1-0 = A B C D, 1-0-3-2 (factory) = C D A B, 2-3-0-1 = B A D C,
# 0-1-2-3 = D C B A. An INTEGER goes MSB first under 1-0-3-2 and 3-2-1-0, LSB first otherwise.
WIRE = {
    "3-2-1-0": ("3F C0 00 00", "41 45 85 1F"),
    "1-0-3-2": ("00 00 3F C0", "85 1F 41 45"),
    "2-3-0-1": ("C0 3F 00 00", "45 41 1F 85"),
    "0-1-2-3": ("00 00 C0 3F", "1F 85 45 41"),
}
STATUS_1 = {"3-2-1-0": "00 01", "1-0-3-2": "00 01", "2-3-0-1": "01 00", "0-1-2-3": "01 00"}


def reply(payload_hex: str, unit: int = 0xF7, fc: int = 3) -> bytes:
    payload = H(payload_hex)
    return crc(bytes((unit, fc, len(payload))) + payload)


def promass_exchanges(
    order: str = "1-0-3-2", status: str | None = None
) -> list[tuple[bytes, bytes]]:
    flow, total = WIRE[order]
    status = STATUS_1[order] if status is None else status
    return [(REQ_FLOW, reply(flow)), (REQ_TOTAL, reply(total)), (REQ_STATUS, reply(status))]


def meter(exchanges, **kw):
    t = ScriptedTransport(exchanges)
    return FlowMeter(t, FakeClock(), timeout_s=0.05, **kw), t


# -- recorded exchanges ----------------------------------------------------------------------


def test_read_at_promass_factory_settings():
    f, t = meter(promass_exchanges())
    r = f.read()
    t.done()
    assert r.valid and r.status == 1
    assert r.flow_lpm == pytest.approx(1.5, rel=1e-12)  # 1.5 is exact in float32
    assert r.flow_m3s == pytest.approx(1.5 / 60_000, rel=1e-12)
    assert r.total_l == pytest.approx(12.345, rel=1e-7)  # float32 resolution
    assert r.volume_m3 == pytest.approx(0.012345, rel=1e-7)
    assert r.t_s == pytest.approx(0.0005, abs=1e-12)  # FakeClock midpoint
    assert f.device_id == 247 and f.byte_order == "1-0-3-2" and f.parity == "E"


@pytest.mark.parametrize("order", list(WIRE))
def test_each_byte_order_decodes_the_known_floats(order):
    f, t = meter(promass_exchanges(order), byte_order=order)
    r = f.read()
    t.done()
    assert r.flow_lpm == pytest.approx(1.5, rel=1e-12)
    assert r.total_l == pytest.approx(12.345, rel=1e-7)
    assert r.valid and r.status == 1  # the INTEGER in the same order


@pytest.mark.parametrize(
    "order,regs,value",
    [
        ("1-0-3-2", [0x0000, 0x41C8], 25.0),  # INSTRUMENTS.md §6's worked example
        ("1-0-3-2", [0x0000, 0x4220], 40.0),  # 40 °C, which B A D C decoding reads as 1.2e-41
        ("3-2-1-0", [0x4220, 0x0000], 40.0),
        ("2-3-0-1", [0x2042, 0x0000], 40.0),
        ("0-1-2-3", [0x0000, 0x2042], 40.0),
    ],
)
def test_worked_examples_decode_to_e_h_table(order, regs, value):
    wire = b"".join(r.to_bytes(2, "big") for r in regs)
    f, t = meter([(crc(H("F7 03 07 E0 00 02")), reply(wire.hex()))], byte_order=order)
    assert f.read_quantity("temperature") == value  # E+H 2017 -> PDU 2016; exact in float32
    t.done()


@pytest.mark.parametrize("order", list(WIRE))
def test_byte_order_helpers_against_the_table(order):
    regs = bytes_to_registers(H("3F C0 00 00"), order)
    assert b"".join(x.to_bytes(2, "big") for x in regs) == H(WIRE[order][0])
    assert registers_to_bytes(regs, order) == H("3F C0 00 00")


def test_factory_registers_decoded_big_endian_are_wrong():
    f, _t = meter(promass_exchanges("1-0-3-2"), byte_order="3-2-1-0")
    r = f.read()
    assert r.flow_lpm != pytest.approx(1.5, rel=1e-3)


@pytest.mark.parametrize("word_order,order", [("big", "3-2-1-0"), ("little", "1-0-3-2")])
def test_legacy_word_order_maps_to_a_byte_order(word_order, order):
    f, _t = meter(promass_exchanges(order), word_order=word_order)
    assert f.byte_order == order
    assert f.read().flow_lpm == 1.5


def test_contradicting_or_unknown_settings_are_refused():
    with pytest.raises(ValueError):
        meter([], word_order="big", byte_order="1-0-3-2")
    with pytest.raises(ValueError):
        meter([], byte_order="1-2-3-4")
    with pytest.raises(ValueError):
        meter([], parity="X")
    with pytest.raises(ValueError):
        meter([], device_id=248)


def test_identify_reads_the_status_once_and_demands_no_check_value():
    f, t = meter([(REQ_STATUS, STATUS_OK)])
    ident = f.identify()
    t.done()  # exactly one request, nothing else
    assert "247" in ident and "PROMASS_83" in ident


def test_identify_reads_an_identity_where_the_map_has_one():
    m = dataclasses.replace(PROMASS_83, identity=Quantity(100, "string", n_registers=4))
    f, t = meter([(crc(H("F7 03 00 64 00 04")), reply("50 52 4F 4D 41 53 53 20"))], register_map=m)
    assert f.identify() == "PROMASS"
    t.done()


def test_non_ok_status_flags_the_reading_invalid():
    f, _t = meter(promass_exchanges(status="00 02"))
    r = f.read()
    assert not r.valid and r.status == 2
    assert math.isnan(r.flow_lpm) and math.isnan(r.total_l) and math.isnan(r.volume_m3)


def test_nan_value_flags_the_reading_invalid():
    nan_1032 = "00 00 7F C0"  # quiet NaN 7F C0 00 00 in 1-0-3-2
    ex = [
        (REQ_FLOW, reply(nan_1032)),
        (REQ_TOTAL, reply(WIRE["1-0-3-2"][1])),
        (REQ_STATUS, STATUS_OK),
    ]
    f, _t = meter(ex)
    r = f.read()
    assert not r.valid and r.status == 1 and math.isnan(r.flow_m3s) and math.isnan(r.total_l)


def test_exception_reply_raises_modbus_error_with_its_code():
    f, _t = meter([(REQ_FLOW, crc(H("F7 83 02")))])
    with pytest.raises(ModbusError, match="illegal data address") as e:
        f.read()
    assert e.value.exception_code == 2


def test_no_reply_raises_timeout():
    f, _t = meter([(REQ_FLOW, b"")])
    with pytest.raises(InstrumentTimeout, match="read flow"):
        f.read()


def test_bad_crc_raises_checksum_error():
    good = reply(WIRE["1-0-3-2"][0])
    f, _t = meter([(REQ_FLOW, good[:-1] + bytes((good[-1] ^ 0x01,)))])
    with pytest.raises(ChecksumError, match="CRC"):
        f.read()


def test_wrong_register_count_raises_protocol_error():
    f, _t = meter([(REQ_FLOW, reply("C0 3F"))])
    with pytest.raises(ProtocolError, match="expected 2"):
        f.read()


def test_function_code_04_map():
    m = dataclasses.replace(PROMASS_83, function_code=4)
    ex = [
        (crc(H("F7 04 07 D8 00 02")), reply(WIRE["1-0-3-2"][0], fc=4)),
        (crc(H("F7 04 0A 31 00 02")), reply(WIRE["1-0-3-2"][1], fc=4)),
        (crc(H("F7 04 1A CA 00 01")), reply("00 01", fc=4)),
    ]
    f, t = meter(ex, register_map=m)
    assert f.read().flow_lpm == 1.5
    t.done()


def test_shifted_map_probes_the_other_numbering():
    m = PROMASS_83.shifted(+1)
    ex = [
        (crc(H("F7 03 07 D9 00 02")), reply(WIRE["1-0-3-2"][0])),
        (crc(H("F7 03 0A 32 00 02")), reply(WIRE["1-0-3-2"][1])),
        (crc(H("F7 03 1A CB 00 01")), STATUS_OK),
    ]
    f, t = meter(ex, register_map=m)
    assert f.read().valid
    t.done()


def test_mass_flow_at_pdu_2006_in_si():
    f, _t = meter([(REQ_MASS, reply("00 00 3F C0"))])  # 1.5 kg/h
    assert f.read_quantity("mass_flow") == pytest.approx(1.5 / 3600, rel=1e-12)


def test_sitrans_preset_float64_totaliser_in_si():
    # address 1, FC 03: volume flow 3002 (0B BA) m³/s float, totaliser 1 at 3014 (0B C6) double;
    # no status register: validity from NaN only
    ex = [
        (crc(H("01 03 0B BA 00 02")), reply("37 D1 B7 17", unit=1)),  # 2.5e-5 m³/s
        (crc(H("01 03 0B C6 00 04")), reply("3F 89 48 55 DA 27 28 63", unit=1)),
    ]  # 0.012345 m³
    f, t = meter(ex, register_map=SITRANS_F_MASS_6000)
    r = f.read()
    t.done()
    assert r.valid and f.device_id == 1
    assert r.flow_m3s == pytest.approx(2.5e-5, rel=1e-7) and r.flow_lpm == pytest.approx(
        1.5, rel=1e-7
    )
    assert r.volume_m3 == 0.012345 and r.total_l == pytest.approx(12.345, rel=1e-15)


def test_identify_read_and_poll_never_write():
    f, t = meter([(REQ_STATUS, STATUS_OK)] + promass_exchanges() * 2)
    f.identify()
    f.read()
    f.poll(1000.0, 1)
    t.done()
    # every frame written was a read (FC 03): 8 bytes each, function byte 03
    frames = [bytes(t.written[i : i + 8]) for i in range(0, len(t.written), 8)]
    assert len(t.written) == 8 * len(frames) and all(fr[1] == 3 for fr in frames)


def test_poll_turns_a_failed_request_into_an_invalid_reading():
    f, _t = meter([(REQ_FLOW, b"")] + promass_exchanges())
    rs = f.poll(1000.0, 2)
    assert [r.valid for r in rs] == [False, True]
    assert math.isnan(rs[0].flow_lpm) and "no reply" in (rs[0].error or "")


# -- against the simulated meter over a pty, factory settings --------------------------------


@pytest.fixture
def sim_meter(wall_clock):
    plant = FakePlant()
    with SimFlowMeter(plant, wall_clock, seed=3) as sim:
        # 0.3 s: far above the ~5 ms exchange, and above the ~90 ms seen on this shared machine
        # under load, so only injected faults time out
        f = FlowMeter.open(sim.path, wall_clock, timeout_s=0.3)
        yield sim, f, plant
        f.close()
        assert sim.writes == 0 and sim.error is None


def test_sim_factory_settings_identify_and_poll_at_20hz(sim_meter, wall_clock):
    _sim, f, _plant = sim_meter
    assert f.transport.parity == "E" and f.transport.baudrate == 19200
    assert f.identify() == "Modbus flow meter at address 247 (preset PROMASS_83, status 1)"
    readings = []
    t_next = wall_clock.now()
    for _ in range(10):
        t_next += 0.05
        readings.append(f.read())
        wall_clock.sleep_until(t_next)
    for r in readings:
        assert r.valid and r.status == 1
        assert r.flow_lpm == pytest.approx(1.2, abs=0.025)  # noise sigma 0.005: 5 sigma
        tol_l = FakePlant.FLOW_M3S * 1e3 * r.uncertainty_s + 1e-6
        assert r.total_l == pytest.approx(FakePlant.FLOW_M3S * 1e3 * r.t_s, abs=tol_l)
    ts = [r.t_s for r in readings]
    assert all(b > a for a, b in itertools.pairwise(ts))


def test_sim_wrong_byte_order_gives_wrong_values(sim_meter, wall_clock):
    _sim, f, _plant = sim_meter
    g = FlowMeter(f.transport, wall_clock, byte_order="0-1-2-3", timeout_s=0.3)
    r = g.read()
    assert not (r.valid and r.flow_lpm == pytest.approx(1.2, abs=0.1))


def test_sim_injected_modbus_exception(sim_meter):
    sim, f, _plant = sim_meter
    sim.inject_exception(4)
    with pytest.raises(ModbusError) as e:
        f.read()
    assert e.value.exception_code == 4
    assert f.read().valid


def test_sim_dropped_reply_times_out(sim_meter):
    sim, f, _plant = sim_meter
    sim.drop_replies(1)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout):
        f.read()
    # 0.3 s timeout + 0.3 s drain: a hang would be unbounded; 5 s leaves a busy machine room
    assert time.monotonic() - t0 < 5.0
    assert f.read().valid


def test_sim_late_reply_is_not_taken_for_the_next_answer(sim_meter):
    sim, f, _plant = sim_meter
    first = f.read()
    sim.delay_next_reply(0.45)
    with pytest.raises(InstrumentTimeout):
        f.read()
    r = f.read()
    assert r.valid
    tol_l = FakePlant.FLOW_M3S * 1e3 * r.uncertainty_s + 1e-6
    assert r.total_l == pytest.approx(FakePlant.FLOW_M3S * 1e3 * r.t_s, abs=tol_l)
    assert r.t_s > first.t_s + 0.45


def test_sim_bad_crc_reply(sim_meter):
    sim, f, _plant = sim_meter
    sim.corrupt_next_reply()
    with pytest.raises(ChecksumError):
        f.read()
    assert f.read().valid


def test_sim_sensor_fault_nan_and_status(sim_meter):
    sim, f, _plant = sim_meter
    sim.set_sensor_fault(True)
    r = f.read()
    assert not r.valid and r.status != 1 and math.isnan(r.flow_lpm) and math.isnan(r.total_l)
    sim.set_sensor_fault(False)
    assert f.read().valid


def test_sim_poll_flags_a_failed_request_and_carries_on(sim_meter):
    sim, f, _plant = sim_meter
    sim.drop_replies(1)
    rs = f.poll(20.0, 3)
    assert [r.valid for r in rs] == [False, True, True]
    assert rs[0].t_s < rs[1].t_s < rs[2].t_s


def test_sim_sitrans_preset_end_to_end(wall_clock):
    with SimFlowMeter(FakePlant(), wall_clock, register_map=SITRANS_F_MASS_6000, seed=1) as sim:
        f = FlowMeter.open(sim.path, wall_clock, register_map=SITRANS_F_MASS_6000, timeout_s=0.3)
        assert "address 1" in f.identify()
        assert "none for this map" in f.commission(15.0) and not f.scan_list_in_use
        before = sim.requests
        r = f.read()
        assert r.valid and r.flow_lpm == pytest.approx(1.2, abs=0.025)
        assert sim.requests - before == 2  # per-quantity reads: flow, float64 totaliser
        assert f.read_quantity("mass_flow") == pytest.approx(850 * r.flow_m3s, rel=0.05)
        f.close()
        assert sim.writes == 0


def test_legacy_rig_settings_agree_between_driver_and_sim(wall_clock):
    # what drivers/bench/rig.py and drivers/bench/simulated.py pass today: device 1, word order "big", 115200
    with SimFlowMeter(FakePlant(), wall_clock, device_id=1, word_order="big", seed=2) as sim:
        f = FlowMeter.open(
            sim.path, wall_clock, baudrate=115200, timeout_s=0.3, device_id=1, word_order="big"
        )
        assert f.read().flow_lpm == pytest.approx(1.2, abs=0.025)
        f.close()


def test_sim_reads_the_real_plant(real_plant, wall_clock):
    import numpy as np

    real_plant.set_amplifier(enabled=True, gain=1.0)
    real_plant.set_generator(frequency_hz=225.0, vpp_v=6.0, offset_v=3.0, output_on=True)
    wall_clock.sleep_until(wall_clock.now() + 0.1)
    with SimFlowMeter(real_plant, wall_clock, seed=4) as sim:
        f = FlowMeter.open(sim.path, wall_clock, timeout_s=0.3)
        readings = [f.read() for _ in range(6)]
        f.close()
    for r in readings:
        assert r.valid
        # three requests: the totaliser was read within t_s ± uncertainty_s
        u = r.uncertainty_s
        window = real_plant.samples(np.linspace(r.t_s - u, r.t_s + u, 21))
        tol_l = np.max(np.abs(window["flow"])) * u * 1e3 + 1e-6 * abs(r.total_l) + 1e-9
        assert r.total_l == pytest.approx(real_plant.sample(r.t_s)["volume"] * 1e3, abs=tol_l)
        # damped flow: within the plant's range over the last 50 ms plus noise
        w = real_plant.samples(np.linspace(r.t_s - 0.06, r.t_s + u, 61))["flow"] * 6e4
        assert w.min() - 0.03 <= r.flow_lpm <= w.max() + 0.03


def rig_file_meter(**fields):
    from drivers.bench.rigfile_serial import FlowMeter as FlowMeterConfig

    return FlowMeterConfig(port="x", **fields).register_map()


def test_register_map_from_the_rig_file_addresses_types_units():
    # a meter configured in L/s (2.5e-2 L/s = 1.5 L/min) and its totaliser in m³, as a float64 at
    # PDU 4000; status dropped (validity from NaN only); the requests go where the rig file says
    m = rig_file_meter(
        registers={
            "volume_flow": {"address": 3000, "unit": "L/s"},
            "totalizer": {"address": 4000, "type": "float64", "unit": "m3"},
            "status": None,
        },
        function_code=4,
    )
    assert m.status is None and m.function_code == 4
    ex = [
        (crc(H("F7 04 0B B8 00 02")), reply("CC CD 3C CC", fc=4)),  # 0.025 in 1-0-3-2
        # 0.012345 = 3F 89 48 55 DA 27 28 63; a float64 in 1-0-3-2: its registers reversed [A]
        (crc(H("F7 04 0F A0 00 04")), reply("28 63 DA 27 48 55 3F 89", fc=4)),
    ]
    f, t = meter(ex, register_map=m)
    r = f.read()
    t.done()
    # float32 0.025 is 0.0250000004: the tolerance is float32's rounding
    assert r.valid and r.flow_lpm == pytest.approx(1.5, rel=1e-7)
    assert r.volume_m3 == 0.012345  # float64 on the wire: exact


def test_rig_file_status_values_and_identity():
    m = rig_file_meter(
        registers={"identity": {"address": 100, "type": "string", "registers": 4}}, status_ok=[1, 2]
    )
    assert m.status_ok == frozenset({1, 2})
    f, t = meter([(crc(H("F7 03 00 64 00 04")), reply("50 52 4F 4D 41 53 53 20"))], register_map=m)
    assert f.identify() == "PROMASS"
    t.done()


@pytest.mark.parametrize(
    "registers, words",
    [
        ({"volume_flow": {"address": 1, "unit": "gal/min"}}, ["volume_flow", "gal/min", "L/min"]),
        ({"totalizer": None}, ["totalizer cannot be removed"]),
        ({"flux": {"address": 1}}, ["unknown quantity 'flux'", "volume_flow"]),
        ({"status": {"address": 1, "type": "float32"}}, ["status: type must be uint16"]),
        ({"identity": {"address": 1, "type": "string"}}, ["registers: 1..125"]),
    ],
)
def test_bad_register_map_in_a_rig_file_names_the_field(tmp_path, registers, words):
    import yaml

    from drivers.bench.rigfile import RigFileError, builtin_path, load_rig

    doc = yaml.safe_load(builtin_path().read_text())
    doc["flowmeter"]["registers"] = registers
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    msg = str(e.value)
    assert str(f) in msg and "flowmeter" in msg
    for w in words:
        assert w in msg


def test_rig_file_map_against_the_simulated_promass(wall_clock):
    # the rig file spells out the Promass's own map (E+H numbers minus one) with the flow in L/min:
    # the simulator, written from the E+H map, answers it like the preset
    m = rig_file_meter(
        registers={
            "volume_flow": {"address": 2008, "unit": "L/min"},
            "totalizer": {"address": 2609, "unit": "L"},
            "status": {"address": 6858, "type": "uint16"},
        }
    )
    with SimFlowMeter(FakePlant(), wall_clock, seed=1) as sim:
        f = FlowMeter.open(sim.path, wall_clock, register_map=m, timeout_s=0.3)
        try:
            r = f.read()
        finally:
            f.close()
    assert r.valid and math.isfinite(r.flow_lpm)


# -- the scan list at connect (issue 25) -----------------------------------------------------

# E+H 5001 (scan list, PDU 5000 = 13 88), 4916 (reply delay, PDU 4915 = 13 33), 5051 (data
# area, PDU 5050 = 13 BA); the reading's register numbers 2009 (07 D9), 2610 (0A 32), 6859 (1A CB)
REQ_SCAN_LIST = crc(H("F7 03 13 88 00 10"))
SCAN_LIST_SET = reply("07 D9 0A 32 1A CB" + " 00 00" * 13)
REQ_DELAY = crc(H("F7 03 13 33 00 02"))
DELAY_10MS = reply("00 00 41 20")  # 10.0 in 1-0-3-2
REQ_SCAN_DATA = crc(H("F7 03 13 BA 00 05"))
SCAN_DATA = reply(" ".join(WIRE["1-0-3-2"]) + " 00 01")


def test_commission_finds_the_scan_list_and_writes_nothing():
    f, t = meter([(REQ_SCAN_LIST, SCAN_LIST_SET), (REQ_DELAY, DELAY_10MS)])
    line = f.commission(15.0)
    t.done()
    assert f.scan_list_in_use and "as found" in line and "WARNING" not in line
    assert all(t.written[i + 1] == 3 for i in range(0, len(t.written), 8))  # reads only
    t.exchanges.append((REQ_SCAN_DATA, SCAN_DATA))  # then ONE request a reading
    r = f.read()
    t.done()
    assert r.valid and r.flow_lpm == 1.5 and r.total_l == pytest.approx(12.345, rel=1e-7)


def test_commission_writes_a_differing_scan_list_once_and_reads_it_back():
    write = crc(H("F7 10 13 88 00 03 06 07 D9 0A 32 1A CB"))
    ex = [
        (REQ_SCAN_LIST, reply(" 00 00" * 16)),
        (write, crc(H("F7 10 13 88 00 03"))),
        (crc(H("F7 03 13 88 00 03")), reply("07 D9 0A 32 1A CB")),
        (REQ_DELAY, DELAY_10MS),
    ]
    f, t = meter(ex)
    assert "written once" in f.commission(15.0) and f.scan_list_in_use
    t.done()


def test_no_scan_list_at_the_manuals_timing_warns_naming_poll_hz():
    # a write-protected meter refuses the scan list (02 here): the reading stays three direct
    # requests, each 50 ms at worst: about 5 Hz, and 15 Hz is said to be out of reach
    write = crc(H("F7 10 13 88 00 03 06 07 D9 0A 32 1A CB"))
    ex = [
        (REQ_SCAN_LIST, reply(" 00 00" * 16)),
        (write, crc(H("F7 90 02"))),
        (REQ_DELAY, DELAY_10MS),
    ]
    f, t = meter(ex)
    line = f.commission(15.0)
    t.done()
    assert not f.scan_list_in_use and "scan list not used" in line
    assert "WARNING: poll_hz 15 is not reachable" in line
    assert f.reachable_hz is not None and 4.0 < f.reachable_hz < 6.0  # 3 x (50 + 13.7) ms
    assert f"about {f.reachable_hz:.1f} Hz" in line
    t.exchanges += promass_exchanges()
    assert f.read().valid
    t.done()


def test_manual_timing_with_the_scan_list_reaches_15_hz():
    f, t = meter([(REQ_SCAN_LIST, SCAN_LIST_SET), (REQ_DELAY, DELAY_10MS)])
    f.commission(15.0)
    # one request: 8 + 15 bytes and 2 x t3.5 at 11 bits / 19200 baud, then max(10, 5) ms
    assert f.reachable_hz == pytest.approx(1 / ((8 + 15 + 7) * 11 / 19200 + 0.010), rel=1e-9)
    assert f.reachable_hz > 15.0


def test_sitrans_has_no_scan_list_and_writes_nothing():
    f, t = meter([], register_map=SITRANS_F_MASS_6000)
    line = f.commission(15.0)
    t.done()  # no request at all: no scan list, no reply delay register
    assert not f.scan_list_in_use and "none for this map" in line and "WARNING" not in line


def test_sim_repeated_connects_write_the_scan_list_once(wall_clock):
    # EEPROM-backed: written at the first connect only, never again, never while polling
    with SimFlowMeter(FakePlant(), wall_clock, seed=5) as sim:
        f = FlowMeter.open(sim.path, wall_clock, timeout_s=0.3, parity="N")
        try:
            for _ in range(3):  # three connects to the same meter
                g = FlowMeter(f.transport, wall_clock, timeout_s=0.3)
                g.commission(15.0)
                assert g.scan_list_in_use
            assert sim.write_requests == 1 and sim.writes == 3
            before = sim.requests
            rs = [g.read() for _ in range(5)]
            assert sim.requests - before == 5  # one request a reading
            assert sim.write_requests == 1
        finally:
            f.close()
    for r in rs:
        assert r.valid and r.flow_lpm == pytest.approx(1.2, abs=0.025)  # noise 0.005: 5 sigma
        tol_l = FakePlant.FLOW_M3S * 1e3 * r.uncertainty_s + 1e-6
        assert r.total_l == pytest.approx(FakePlant.FLOW_M3S * 1e3 * r.t_s, abs=tol_l)
