"""The simulated 33500B against an independent client: pyvisa (pyvisa-py backend) over the LAN
raw-socket server, speaking a standard 33500B session in short and long forms."""

from __future__ import annotations

import threading

import numpy as np
import pytest

pyvisa = pytest.importorskip("pyvisa")

from drivers.siggen.sim import SimSignalGenerator  # noqa: E402 - after the skip
from drivers.siggen.sim_tcp import ScpiTcpServer  # noqa: E402


class RecordingPlant:
    """Records what the generator delivers to the amplifier input."""

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def set_generator(
        self, *, frequency_hz: float, vpp_v: float, offset_v: float, output_on: bool, waveform=None
    ) -> None:
        self.calls.append(
            dict(
                frequency_hz=frequency_hz,
                vpp_v=vpp_v,
                offset_v=offset_v,
                output_on=output_on,
                waveform=waveform,
            )
        )


@pytest.fixture
def visa():
    plant = RecordingPlant()
    sim = SimSignalGenerator(plant)
    server = ScpiTcpServer(sim)
    rm = pyvisa.ResourceManager("@py")
    inst = rm.open_resource(
        server.resource, read_termination="\n", write_termination="\n", timeout=2000
    )  # ms; the exchange takes < 1 ms
    yield inst, sim, plant
    inst.close()
    rm.close()
    server.close()


def errors(inst) -> list[str]:
    out = []
    for _ in range(25):
        e = inst.query("SYST:ERR?")
        out.append(e)
        if e == '+0,"No error"':
            return out
    raise AssertionError(out)


def test_standard_session_short_and_long_forms(visa):
    inst, sim, plant = visa
    assert inst.query("*IDN?").startswith("Keysight Technologies,33511B")
    inst.write("*RST")
    inst.write("*CLS")
    inst.write("OUTP:LOAD INF")
    inst.write("FREQ 225")
    inst.write("VOLT 6")
    inst.write("VOLT:OFFS 3")
    inst.write("OUTP ON")
    assert inst.query("SOURce1:FREQuency?") == "+2.250000000000000E+02"
    assert inst.query("sour:volt?") == "+6.000000000000000E+00"
    assert inst.query("SOURCE1:VOLTAGE:OFFSET?") == "+3.000000000000000E+00"
    assert inst.query("OUTPut1?") == "1"
    inst.write("APPL:SIN 225,6,3")
    assert (
        inst.query("APPL?")
        == '"SIN +2.250000000000000E+02,+6.000000000000000E+00,+3.000000000000000E+00"'
    )
    assert inst.query("*OPC?") == "1"
    assert inst.query("*ESR?") == "+0"
    assert inst.query("*STB?") == "+0"
    assert inst.query("SYST:ERR?") == '+0,"No error"'
    assert inst.query("SYSTem:ERRor?") == '+0,"No error"'


def test_compound_commands_units_and_min_max(visa):
    inst, sim, plant = visa
    inst.write("OUTP:LOAD INF;:FREQ 1KHZ;VOLT 500MV;VOLT:OFFS -250MV;UNIT VPP")
    assert (
        inst.query("FREQ?;VOLT?;VOLT:OFFS?")
        == "+1.000000000000000E+03;+5.000000000000000E-01;-2.500000000000000E-01"
    )
    inst.write("SOUR1:VOLT 6VPP;:SOUR1:VOLT:UNIT VPP;OFFS 1V")  # OFFS relative to SOUR1:VOLT
    assert inst.query("VOLT:OFFS?") == "+1.000000000000000E+00"
    inst.write("FREQ MAX")
    assert inst.query("FREQ?") == "+2.000000000000000E+07"
    inst.write("FREQuency MINimum")
    assert inst.query("FREQ?") == "+1.000000000000000E-06"
    assert inst.query("FREQ? MAX") == "+2.000000000000000E+07"
    inst.write("OUTP:LOAD DEF")
    assert inst.query("OUTP:LOAD?") == "+5.000000000000000E+01"
    # LOAD? is relative to the OUTP path of the command before it
    assert inst.query("OUTP:LOAD MAX;LOAD?") == "+1.000000000000000E+04"
    inst.write("OUTP:LOAD 1KOHM")
    assert inst.query("OUTPut1:LOAD?") == "+1.000000000000000E+03"
    assert errors(inst) == ['+0,"No error"']


def test_unknown_command_queues_113_and_sets_esr_command_error(visa):
    inst, sim, plant = visa
    inst.write("SOUR1:BOGUS 1")
    assert inst.query("*STB?") == "+4"  # bit 2: queue not empty
    assert inst.query("*ESR?") == "+32"  # command error
    assert inst.query("*ESR?") == "+0"  # read clears
    assert errors(inst) == ['-113,"Undefined header"', '+0,"No error"']
    inst.write("FREQ abc")
    inst.write("FREQ 5 PARSEC")
    assert errors(inst) == ['-104,"Data type error"', '-131,"Invalid suffix"', '+0,"No error"']


def test_out_of_range_is_clipped_with_222(visa):
    inst, sim, plant = visa
    inst.write("FREQ 30E6")
    assert inst.query("FREQ?") == "+2.000000000000000E+07"  # clipped to the limit
    assert inst.query("*ESR?") == "+16"  # execution error
    assert errors(inst) == ['-222,"Data out of range"', '+0,"No error"']
    inst.write("OUTP:LOAD INF;:VOLT 4;VOLT:OFFS 9")  # 9 + 2 > 10 V: offset clipped
    assert inst.query("VOLT:OFFS?") == "+8.000000000000000E+00"
    assert errors(inst) == ['-222,"Data out of range"', '+0,"No error"']


def test_error_queue_overflow(visa):
    inst, sim, plant = visa
    for _ in range(22):
        inst.write("NOPE")
    e = errors(inst)
    assert e[:19] == ['-113,"Undefined header"'] * 19 and e[19] == '-350,"Queue overflow"'
    assert len(e) == 21


def sync(inst) -> None:
    """A write returns before the server has run it: *OPC? orders the check after it."""
    assert inst.query("*OPC?") == "1"


def test_load_semantics_at_the_plant(visa):
    inst, sim, plant = visa
    # delivered = Vemf · R / (R + 50), R = 100 kΩ: k = 0.9995; rel=1e-12 is float rounding
    k = 1e5 / (1e5 + 50)
    inst.write("*RST;OUTP:LOAD 50;:VOLT 1;OUTP ON")
    sync(inst)
    assert plant.calls[-1]["vpp_v"] == pytest.approx(2.0 * k, rel=1e-12)  # ≈ 2 Vpp: doubled
    inst.write("OUTP:LOAD INF")  # bookkeeping only: output unchanged, query x2
    assert inst.query("VOLT?") == "+2.000000000000000E+00"
    assert plant.calls[-1]["vpp_v"] == pytest.approx(2.0 * k, rel=1e-12)
    inst.write("VOLT 1")
    sync(inst)
    assert plant.calls[-1]["vpp_v"] == pytest.approx(1.0 * k, rel=1e-12)  # ≈ 1 Vpp
    assert inst.query("OUTP:LOAD?") == "+9.900000000000000E+37"
    sim.set_input_ohm(50.0)  # the amplifier's 50 Ω input relay: halved
    assert plant.calls[-1]["vpp_v"] == pytest.approx(0.5, rel=1e-12)
    assert errors(inst) == ['+0,"No error"']


def test_rst_defaults(visa):
    inst, sim, plant = visa
    inst.write("FUNC SQU;:FREQ 5;:OUTP ON;:OUTP:LOAD INF")
    inst.write("*RST")
    assert (
        inst.query("FUNC?;FREQ?;VOLT?;VOLT:OFFS?")
        == "SIN;+1.000000000000000E+03;+1.000000000000000E-01;+0.000000000000000E+00"
    )
    assert inst.query("OUTP?;:OUTP:LOAD?;:VOLT:UNIT?") == "0;+5.000000000000000E+01;VPP"


def test_server_serves_sequential_clients_and_closes_its_thread():
    sim = SimSignalGenerator(None)
    before = {t.name for t in threading.enumerate()}
    with ScpiTcpServer(sim) as server:
        rm = pyvisa.ResourceManager("@py")
        for i in range(3):
            inst = rm.open_resource(
                server.resource, read_termination="\n", write_termination="\n", timeout=2000
            )
            inst.write(f"FREQ {100 + i}")
            assert float(inst.query("FREQ?")) == 100 + i
            inst.close()
        rm.close()
    assert "scpi-tcp" not in {t.name for t in threading.enumerate()} - before


# -- burst, modulation, sweep, voltage limits (sim_modes.py) ---------------------------------


def test_modes_scpi_short_and_long_forms_exclusive_and_reset(visa):
    inst, sim, plant = visa
    inst.write("SOURce1:BURSt:NCYCles 3;INTernal:PERiod 20 MS;:BURS:STAT ON")
    assert inst.query("BURS:STAT?;NCYC?;INT:PER?") == (
        "1;+3.000000000000000E+00;+2.000000000000000E-02"
    )
    inst.write("AM:STAT ON")  # one of burst, sweep, modulation at a time: burst goes off
    assert inst.query("BURS:STAT?;:AM:STAT?;:AM:DEPT?") == "0;1;+1.000000000000000E+02"
    inst.write("AM:DEPTh 150")  # 0..120 %: clipped, -222
    assert inst.query("AM:DEPT?") == "+1.200000000000000E+02"
    inst.write("PWM:STAT ON")  # a pulse only: -221
    inst.write("SWEEP:STATE ON;:FREQ:STAR 10;STOP 20")
    assert inst.query("SWE:STAT?;:AM:STAT?;:FREQ:STAR?;STOP?") == (
        "1;0;+1.000000000000000E+01;+2.000000000000000E+01"
    )
    inst.write("VOLT:LIM:HIGH 1;LOW -1;STAT ON")
    inst.write("OUTP:LOAD INF")  # refused while the limits are on (INSTRUMENTS.md §1)
    assert inst.query("OUTP:LOAD?") == "+5.000000000000000E+01"
    assert errors(inst) == [
        '-222,"Data out of range"',
        '-221,"Settings conflict"',
        '-221,"Settings conflict"',
        '+0,"No error"',
    ]
    inst.write("*RST")
    assert inst.query("BURS:STAT?;:AM:STAT?;:SWE:STAT?;:VOLT:LIM:STAT?") == "0;0;0;0"


def test_mode_effects_on_the_delivered_waveform(visa):
    """Burst: the sine for N cycles of each period, the offset between; AM: the envelope
    (1 + d m(t))/2; limits: clipped. The plant gets the waveform, as delivered (k)."""
    inst, sim, plant = visa
    k = 1e5 / (1e5 + 50)  # the 100 kΩ input's divider
    inst.write("*RST;OUTP:LOAD INF;:FREQ 100;VOLT 2;OUTP ON")
    sync(inst)
    assert plant.calls[-1]["waveform"] is None  # a plain sine: frequency, Vpp, offset
    inst.write("BURS:NCYC 2;INT:PER 0.1;:BURS:STAT ON")
    sync(inst)
    w = plant.calls[-1]["waveform"]
    t = np.linspace(0.0, 0.1, 100_001)[:-1]
    v = w(t)
    assert np.max(np.abs(v[t < 0.02])) == pytest.approx(k, rel=1e-6)  # 2 cycles of 10 ms
    assert np.all(v[t >= 0.02] == 0.0)  # then the offset (0 V) to the next burst
    inst.write("AM:DEPT 50;INT:FREQ 5;:AM:STAT ON")
    sync(inst)
    w = plant.calls[-1]["waveform"]
    # the carrier's peaks nearest the modulation's (t = 50 ms, 150 ms) are 2.5 ms off it: the
    # envelope there differs from 0.75 / 0.25 by 0.25 (1 - cos(2 pi 5 Hz 2.5 ms)) < 0.008
    near = lambda t0: np.max(w(np.linspace(t0 - 0.005, t0 + 0.005, 2001)))  # noqa: E731
    assert near(0.05) == pytest.approx(0.75 * k, abs=0.008)
    assert near(0.15) == pytest.approx(0.25 * k, abs=0.008)
    inst.write("AM:STAT OFF;:VOLT:LIM:HIGH 0.5;LOW -0.25;STAT ON")
    sync(inst)
    v = plant.calls[-1]["waveform"](t)
    assert (v.max(), v.min()) == pytest.approx((0.5 * k, -0.25 * k), rel=1e-12)
    assert errors(inst) == ['+0,"No error"']


def test_definite_length_block_with_a_line_feed_inside(visa):
    """pyvisa's own IEEE 488.2 block (#2<len>...): DAC counts whose bytes include LF (0x0A) are
    data, not the end of the message; an indefinite block (#0) runs to the message's LF; a block
    split over two TCP writes is one message."""
    inst, sim, plant = visa
    counts = [0, 10, 2570, -10, 32767, -32767, 100, 10]  # 10 = 0x000A, 2570 = 0x0A0A
    inst.write_binary_values("DATA:ARB:DAC MYARB,", counts, datatype="h", is_big_endian=True)
    assert inst.query("DATA:VOL:CAT?") == '"MYARB"'
    assert sim.arbs["MYARB"] == pytest.approx([c / 32767 for c in counts], rel=1e-12)
    inst.write_raw(b"DATA:ARB HALF,#0" + np.full(8, 0.5, ">f4").tobytes() + b"\n")
    inst.write_raw(b"DATA:ARB:DAC SPLIT,#216" + np.arange(8, dtype=">i2").tobytes()[:5])
    inst.write_raw(np.arange(8, dtype=">i2").tobytes()[5:] + b"\n")
    assert inst.query("DATA:VOL:CAT?") == '"MYARB","HALF","SPLIT"'
    assert sim.arbs["HALF"] == [0.5] * 8
    assert errors(inst) == ['+0,"No error"']
