"""Flow meter: recorded Modbus RTU exchanges (frames and CRCs written out by hand), then the driver
against pymodbus's RTU server over a pty."""
from __future__ import annotations

import math
import time

import pytest

from drivers.errors import ChecksumError, InstrumentTimeout, ModbusError, ProtocolError
from drivers.flowmeter import FlowMeter
from drivers.sim.flowmeter_sim import SimFlowMeter

from .conftest import FakeClock, FakePlant, ScriptedTransport

H = bytes.fromhex
READ_POLL = H("01 03 00 00 00 05 85 c9")                                  # regs 0..4, device 1
REPLY_BIG = H("01 03 0a 3f 99 99 9a 41 78 00 00 00 01 4f fb")            # 1.2 L/min, 15.5 L, valid
REPLY_LITTLE = H("01 03 0a 99 9a 3f 99 00 00 41 78 00 01 3f fa")         # same, low word first
REPLY_SENSOR_FAULT = H("01 03 0a 3f 99 99 9a 41 78 00 00 00 03 ce 3a")   # status 0x0003
REPLY_EXC_DEVICE_FAILURE = H("01 83 04 40 f3")
REPLY_SHORT = H("01 03 08 3f 99 99 9a 41 78 00 00 0e 7a")                # 4 registers, not 5
READ_CHECK, CHECK_BIG = H("01 03 00 06 00 02 24 0a"), H("01 03 04 44 9a 50 00 f2 ec")
READ_ID = H("01 03 00 10 00 08 45 c9")
REPLY_ID = H("01 03 10 43 4f 52 49 4f 4c 49 53 2d 53 49 4d 20 30 31 20 f2 11")


def meter(exchanges, word_order="big"):
    t = ScriptedTransport(exchanges)
    return FlowMeter(t, FakeClock(), word_order=word_order, timeout_s=0.05), t


# -- recorded exchanges ----------------------------------------------------------------------

def test_flowmeter_read_exchange_big_word_order():
    f, t = meter([(READ_POLL, REPLY_BIG)])
    r = f.read()
    t.done()
    assert r.valid and r.status == 1
    # float32 of 1.2 is 1.2000000476837158: rel 1e-7 is float32 resolution
    assert r.flow_lpm == pytest.approx(1.2, rel=1e-7)
    assert r.flow_m3s == pytest.approx(1.2 / 60_000, rel=1e-7)
    assert r.total_l == 15.5 and r.volume_m3 == pytest.approx(0.0155, rel=1e-12)
    assert r.t_s == pytest.approx(0.0005, abs=1e-12)     # FakeClock midpoint; abs = float rounding


def test_flowmeter_read_exchange_little_word_order():
    f, t = meter([(READ_POLL, REPLY_LITTLE)], word_order="little")
    r = f.read()
    assert r.flow_lpm == pytest.approx(1.2, rel=1e-7) and r.total_l == 15.5


def test_flowmeter_identify_checks_word_order():
    f, t = meter([(READ_CHECK, CHECK_BIG), (READ_ID, REPLY_ID)])
    assert f.identify() == "CORIOLIS-SIM 01"
    t.done()


def test_flowmeter_wrong_word_order_caught_by_identify():
    f, t = meter([(READ_CHECK, CHECK_BIG)], word_order="little")
    with pytest.raises(ProtocolError, match="1234.5"):
        f.identify()


def test_flowmeter_sensor_fault_status_flags_reading_invalid():
    f, t = meter([(READ_POLL, REPLY_SENSOR_FAULT)])
    r = f.read()
    assert not r.valid and r.status == 3
    assert math.isnan(r.flow_lpm) and math.isnan(r.total_l)   # never a plausible wrong number


def test_flowmeter_modbus_exception_raises_modbus_error():
    f, t = meter([(READ_POLL, REPLY_EXC_DEVICE_FAILURE)])
    with pytest.raises(ModbusError, match="device failure") as e:
        f.read()
    assert e.value.exception_code == 4


def test_flowmeter_no_reply_raises_timeout():
    f, t = meter([(READ_POLL, b"")])
    with pytest.raises(InstrumentTimeout, match="read flow"):
        f.read()


def test_flowmeter_bad_crc_raises_checksum_error():
    bad = REPLY_BIG[:-1] + bytes((REPLY_BIG[-1] ^ 0x01,))
    f, t = meter([(READ_POLL, bad)])
    with pytest.raises(ChecksumError, match="CRC"):
        f.read()


def test_flowmeter_wrong_register_count_raises_protocol_error():
    f, t = meter([(READ_POLL, REPLY_SHORT)])
    with pytest.raises(ProtocolError, match="expected 5"):
        f.read()


# -- against pymodbus's server over a pty ----------------------------------------------------

@pytest.fixture(params=["big", "little"])
def sim_meter(request, wall_clock):
    plant = FakePlant()
    sim = SimFlowMeter(plant, wall_clock, word_order=request.param, seed=3)
    with sim:
        # 0.3 s: well above the 2–4 ms exchange, and above the ~90 ms seen on this shared 2-core
        # machine under load, so only injected faults time out
        f = FlowMeter.open(sim.path, wall_clock, word_order=request.param, timeout_s=0.3)
        yield sim, f, plant
        f.close()


def test_flowmeter_sim_identify_and_poll_at_20hz(sim_meter, wall_clock):
    sim, f, plant = sim_meter
    assert f.identify() == "CORIOLIS-SIM 01"
    readings = []
    t_next = wall_clock.now()
    for _ in range(10):
        t_next += 0.05
        readings.append(f.read())
        wall_clock.sleep_until(t_next)
    assert all(r.valid for r in readings)
    for r in readings:
        # plant flow 1.2 L/min; meter noise sigma 0.005 L/min: 5 sigma bound
        assert r.flow_lpm == pytest.approx(1.2, abs=0.025)
        # totaliser = 2e-5 m³/s · t: the meter read the plant within t_s ± uncertainty_s (half
        # the exchange); float32 keeps 2^-24 relative, 1e-6 L covers it at these totals
        tol_l = FakePlant.FLOW_M3S * 1e3 * r.uncertainty_s + 1e-6
        assert r.total_l == pytest.approx(FakePlant.FLOW_M3S * 1e3 * r.t_s, abs=tol_l)
        assert 0 < r.uncertainty_s < 0.3
    ts = [r.t_s for r in readings]
    assert all(b > a for a, b in zip(ts, ts[1:]))


def test_flowmeter_sim_injected_modbus_exception(sim_meter):
    sim, f, plant = sim_meter
    sim.inject_exception(4)
    with pytest.raises(ModbusError) as e:
        f.read()
    assert e.value.exception_code == 4
    assert f.read().valid


def test_flowmeter_sim_dropped_reply_times_out(sim_meter):
    sim, f, plant = sim_meter
    sim.drop_replies(1)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout):
        f.read()
    assert time.monotonic() - t0 < 1.5     # 0.3 s timeout + 0.3 s drain; room for a loaded machine
    assert f.read().valid


def test_flowmeter_sim_late_reply_is_not_taken_for_the_next_answer(sim_meter):
    sim, f, plant = sim_meter
    first = f.read()
    sim.delay_next_reply(0.45)              # after the 0.3 s timeout
    with pytest.raises(InstrumentTimeout):
        f.read()
    r = f.read()
    # a stale reply would carry a totaliser ≥ 450 ms old: 9e-3 L behind this reading's stamp,
    # far outside the uncertainty bound used in the 20 Hz test
    tol_l = FakePlant.FLOW_M3S * 1e3 * r.uncertainty_s + 1e-6
    assert r.total_l == pytest.approx(FakePlant.FLOW_M3S * 1e3 * r.t_s, abs=tol_l)
    assert r.t_s > first.t_s + 0.45


def test_flowmeter_sim_bad_crc_reply(sim_meter):
    sim, f, plant = sim_meter
    sim.corrupt_next_reply()
    with pytest.raises(ChecksumError):
        f.read()
    assert f.read().valid


def test_flowmeter_sim_sensor_fault_flags_invalid(sim_meter):
    sim, f, plant = sim_meter
    sim.set_sensor_fault(True)
    r = f.read()
    assert not r.valid and math.isnan(r.flow_lpm)
    sim.set_sensor_fault(False)
    assert f.read().valid


def test_flowmeter_sim_mismatched_word_order_is_caught(wall_clock):
    with SimFlowMeter(FakePlant(), wall_clock, word_order="little") as sim:
        f = FlowMeter.open(sim.path, wall_clock, word_order="big", timeout_s=0.3)
        with pytest.raises(ProtocolError, match="word order"):
            f.identify()
        f.close()


# -- integration with the real plant ---------------------------------------------------------

def test_flowmeter_sim_reads_the_real_plant(real_plant, wall_clock):
    import numpy as np
    real_plant.set_amplifier(enabled=True, gain=1.0)
    real_plant.set_generator(frequency_hz=225.0, vpp_v=6.0, offset_v=3.0, output_on=True)
    wall_clock.sleep_until(wall_clock.now() + 0.1)
    with SimFlowMeter(real_plant, wall_clock, seed=4) as sim:
        f = FlowMeter.open(sim.path, wall_clock, timeout_s=0.3)
        assert f.identify() == "CORIOLIS-SIM 01"
        readings = [f.read() for _ in range(8)]
        f.close()
    flow_checked = 0
    for r in readings:
        assert r.valid
        # the meter reads the plant at its own "now", within t_s ± uncertainty_s: the totaliser
        # may differ by |flow|max · uncertainty_s, plus float32 rounding
        u = r.uncertainty_s
        window = real_plant.samples(np.linspace(r.t_s - u, r.t_s + u, 21))
        tol_l = np.max(np.abs(window["flow"])) * u * 1e3 + 1e-6 * abs(r.total_l) + 1e-9
        assert r.total_l == pytest.approx(real_plant.sample(r.t_s)["volume"] * 1e3, abs=tol_l)
        # the flow register is the plant's mean flow over the 50 ms damping window, plus noise
        # (sigma 0.005 L/min: 0.025 is 5 sigma). Our window is on another 1 ms grid and ends at
        # the stamp, the meter's at its own "now" (t_s ± u): with the flow pulsing at 225 Hz
        # (0.5–1.9 L/min) that shifts the mean by up to u/50 ms of the peak: 5 % of the mean
        # covers u up to ~2.5 ms; readings with a longer exchange (an overloaded host) are
        # checked against the totaliser only.
        if u > 0.0025:
            continue
        mean = np.mean(real_plant.samples(np.linspace(r.t_s - 0.05, r.t_s, 51))["flow"]) * 6e4
        assert r.flow_lpm == pytest.approx(mean, abs=0.05 * abs(mean) + 0.025)
        flow_checked += 1
    assert flow_checked >= 1


def test_flowmeter_poll_flags_a_failed_request_invalid_and_carries_on(sim_meter, wall_clock):
    sim, f, plant = sim_meter
    sim.drop_replies(1)
    rs = f.poll(20.0, 3)
    assert [r.valid for r in rs] == [False, True, True]
    assert math.isnan(rs[0].flow_lpm) and "no reply" in rs[0].error
    assert rs[0].t_s < rs[1].t_s < rs[2].t_s
