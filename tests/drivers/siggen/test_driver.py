"""Signal generator: recorded SCPI exchanges, then the driver against its simulator over a pty."""

from __future__ import annotations

import math
import time

import pytest

from drivers.core.errors import InstrumentTimeout, ProtocolError, SCPIError
from drivers.siggen.driver import SignalGenerator
from drivers.simkit.pty import PtyPort
from drivers.siggen.sim import SimSignalGenerator

from tests.drivers.conftest import FakeClock, ScriptedTransport

OK = (b"SYST:ERR?\n", b'+0,"No error"\n')


def gen(exchanges):
    t = ScriptedTransport(exchanges)
    return SignalGenerator(t, FakeClock(), name="siggen"), t


# -- recorded exchanges ----------------------------------------------------------------------

LOAD_INF = [(b"OUTP1:LOAD INF\n", b""), OK, (b"OUTP1:LOAD?\n", b"+9.900000000000000E+37\n")]


def readback(freq: bytes, vpp: bytes, offs: bytes, out: bytes) -> list:
    return [
        (b"SOUR1:FUNC?\n", b"SIN\n"),
        (b"SOUR1:VOLT:UNIT?\n", b"VPP\n"),
        (b"SOUR1:FREQ?\n", freq + b"\n"),
        (b"SOUR1:VOLT?\n", vpp + b"\n"),
        (b"SOUR1:VOLT:OFFS?\n", offs + b"\n"),
        (b"OUTP1?\n", out + b"\n"),
        (b"OUTP1:LOAD?\n", b"+9.900000000000000E+37\n"),
    ]


def test_siggen_identify_exchange():
    g, t = gen([(b"*IDN?\n", b"Keysight Technologies,33511B,MY1,4.0\n")])
    assert g.identify() == "Keysight Technologies,33511B,MY1,4.0"
    t.done()


def test_siggen_reset_reads_error_queue_after_each_setting():
    g, t = gen([(b"*RST\n", b""), OK, (b"*CLS\n", b""), OK])
    g.reset()
    t.done()


def test_siggen_apply_sine_sends_load_inf_first_and_reads_it_back():
    """LOAD INF before any level, read back (9.9E+37 = INF); then the growing offset sets the
    amplitude first; every setting read back."""
    g, t = gen(
        [
            *LOAD_INF,
            (b"SOUR1:FUNC SIN\n", b""),
            OK,
            (b"SOUR1:VOLT:UNIT VPP\n", b""),
            OK,
            (b"SOUR1:FREQ 225\n", b""),
            OK,
            (b"SOUR1:VOLT:OFFS?\n", b"+0.000000000000000E+00\n"),
            (b"SOUR1:VOLT 4\n", b""),
            OK,
            (b"SOUR1:VOLT:OFFS 3\n", b""),
            OK,
            *readback(
                b"+2.250000000000000E+02",
                b"+4.000000000000000E+00",
                b"+3.000000000000000E+00",
                b"0",
            ),
        ]
    )
    s = g.apply_sine(225.0, 4.0, 3.0)
    t.done()
    assert (s.function, s.frequency_hz, s.vpp_v, s.offset_v, s.output_on) == (
        "SIN",
        225.0,
        4.0,
        3.0,
        False,
    )
    assert s.load_ohm == math.inf


def test_siggen_load_is_sent_once_per_connection_and_again_after_reset():
    g, t = gen(
        [
            *LOAD_INF,
            (b"OUTP1 ON\n", b""),
            OK,
            (b"OUTP1 OFF\n", b""),
            OK,
            (b"OUTP1 ON\n", b""),
            OK,  # LOAD already confirmed
            (b"*RST\n", b""),
            OK,
            (b"*CLS\n", b""),
            OK,
            *LOAD_INF,
            (b"OUTP1 ON\n", b""),
            OK,  # *RST put LOAD back to 50 Ω
        ]
    )
    g.output(True)
    g.output(False)
    g.output(True)
    g.reset()
    g.output(True)
    t.done()


def test_siggen_load_50_ohm_keyword_and_mismatched_readback():
    g, t = gen(
        [
            (b"OUTP1:LOAD 50\n", b""),
            OK,
            (b"OUTP1:LOAD?\n", b"+5.000000000000000E+01\n"),
            (b"OUTP1 ON\n", b""),
            OK,
        ]
    )
    g.load_ohm = 50.0
    g.output(True)
    t.done()
    g2, t2 = gen([*LOAD_INF[:2], (b"OUTP1:LOAD?\n", b"+5.000000000000000E+01\n")])
    with pytest.raises(ProtocolError, match="load"):
        g2.output(True)


def test_siggen_apply_sine_shrinking_offset_sets_offset_first():
    g, t = gen(
        [
            *LOAD_INF,
            (b"SOUR1:FUNC SIN\n", b""),
            OK,
            (b"SOUR1:VOLT:UNIT VPP\n", b""),
            OK,
            (b"SOUR1:FREQ 100.5\n", b""),
            OK,
            (b"SOUR1:VOLT:OFFS?\n", b"+5.000000000000000E+00\n"),
            (b"SOUR1:VOLT:OFFS 1\n", b""),
            OK,
            (b"SOUR1:VOLT 10\n", b""),
            OK,
            *readback(
                b"+1.005000000000000E+02",
                b"+1.000000000000000E+01",
                b"+1.000000000000000E+00",
                b"1",
            ),
        ]
    )
    s = g.apply_sine(100.5, 10.0, 1.0)
    t.done()
    assert s.output_on and s.offset_v == 1.0


@pytest.mark.parametrize(
    "args, match",
    [
        ((30e6, 1.0, 0.0), r"SOUR1:FREQ: 3e\+07 is outside \[1e-06, 2e\+07\]"),
        ((225.0, 25.0, 0.0), r"SOUR1:VOLT: 25 is outside"),
        ((225.0, 1.0, -11.0), r"SOUR1:VOLT:OFFS: -11 is outside"),
        ((225.0, 8.0, 7.0), r"output window"),  # 7 + 4 > 10 V
    ],
)
def test_siggen_range_check_refuses_before_sending(args, match):
    g, t = gen([])  # any write would fail the script
    with pytest.raises(ValueError, match=match):
        g.apply_sine(*args)
    assert bytes(t.written) == b""


def test_siggen_ranges_follow_the_load():
    g, t = gen([])
    g.load_ohm = 50.0  # into 50 Ω: 10 Vpp and ±5 V at most
    with pytest.raises(ValueError, match="SOUR1:VOLT: 12 is outside"):
        g.apply_sine(225.0, 12.0, 0.0)
    with pytest.raises(ValueError, match=r"OUTP1:LOAD: 0.5 is outside \[1, 10000\] or INF"):
        SignalGenerator(t, FakeClock(), load_ohm=0.5)
    assert bytes(t.written) == b""


def test_siggen_read_settings_is_stamped_at_the_midpoint():
    g, t = gen(
        [
            (b"SOUR1:FUNC?\n", b"SIN\n"),
            (b"SOUR1:VOLT:UNIT?\n", b"VPP\n"),
            (b"SOUR1:FREQ?\n", b"+1E+03\n"),
            (b"SOUR1:VOLT?\n", b"+1E-01\n"),
            (b"SOUR1:VOLT:OFFS?\n", b"+0E+00\n"),
            (b"OUTP1?\n", b"0\n"),
            (b"OUTP1:LOAD?\n", b"+5E+01\n"),
        ]
    )
    s = g.read_settings()
    assert s.load_ohm == 50.0
    # FakeClock: first now() 0.0, second 0.001 -> midpoint 0.0005; abs=1e-12 only absorbs the
    # float rounding of 0.001 / 2
    assert s.t_s == pytest.approx(0.0005, abs=1e-12)


def test_siggen_scpi_error_raises_with_code_and_message_and_drains_queue():
    g, t = gen(
        [
            (b"SOUR1:FREQ 30000000\n", b""),
            (b"SYST:ERR?\n", b'-222,"Data out of range"\n'),
            (b"SYST:ERR?\n", b'-350,"Queue overflow"\n'),
            (b"SYST:ERR?\n", b'+0,"No error"\n'),
        ]
    )
    with pytest.raises(SCPIError) as e:
        g.write("SOUR1:FREQ 30000000")
    t.done()
    assert (e.value.code, e.value.message) == (-222, "Data out of range")
    assert "SOUR1:FREQ 30000000" in str(e.value) and "siggen" in str(e.value)


def test_siggen_timeout_when_no_reply():
    g, t = gen([(b"*IDN?\n", b"")])
    with pytest.raises(InstrumentTimeout, match=r"\*IDN\?"):
        g.identify()


def test_siggen_timeout_on_partial_line():
    g, t = gen([(b"OUTP1?\n", b"1")])  # terminator never arrives
    with pytest.raises(InstrumentTimeout):
        g.query("OUTP1?")


def test_siggen_malformed_number_raises_protocol_error():
    g, t = gen(
        [
            (b"SOUR1:FUNC?\n", b"SIN\n"),
            (b"SOUR1:VOLT:UNIT?\n", b"VPP\n"),
            (b"SOUR1:FREQ?\n", b"+2.25E+0#\n"),
        ]
    )
    with pytest.raises(ProtocolError, match="not a number"):
        g.read_settings()


def test_siggen_malformed_error_queue_entry_raises_protocol_error():
    g, t = gen([(b"OUTP1 OFF\n", b""), (b"SYST:ERR?\n", b"garbage\n")])
    with pytest.raises(ProtocolError, match="error-queue"):
        g.output(False)


def test_siggen_non_ascii_reply_raises_protocol_error():
    g, t = gen([(b"*IDN?\n", b"\xff\xfe\n")])
    with pytest.raises(ProtocolError):
        g.identify()


def test_siggen_wrong_unit_raises_protocol_error():
    g, t = gen([(b"SOUR1:FUNC?\n", b"SIN\n"), (b"SOUR1:VOLT:UNIT?\n", b"VRMS\n")])
    with pytest.raises(ProtocolError, match="VPP"):
        g.read_settings()


def test_siggen_safe_off_retries_once_then_confirms():
    g, t = gen(
        [
            (b"OUTP1 OFF\n", b""),
            (b"OUTP1?\n", b""),  # first reply lost
            (b"OUTP1 OFF\n", b""),
            (b"OUTP1?\n", b"0\n"),
        ]
    )
    g.safe_off()
    t.done()


def test_siggen_safe_off_raises_when_output_cannot_be_confirmed_off():
    g, t = gen(
        [(b"OUTP1 OFF\n", b""), (b"OUTP1?\n", b"1\n"), (b"OUTP1 OFF\n", b""), (b"OUTP1?\n", b"1\n")]
    )
    with pytest.raises(ProtocolError, match="still on"):
        g.safe_off()


# -- against the simulator over a pty --------------------------------------------------------


@pytest.fixture
def sim_gen(fake_plant, wall_clock):
    sim = SimSignalGenerator(fake_plant)
    with PtyPort(sim, name="siggen") as port:
        g = SignalGenerator.open(port.path, wall_clock, timeout_s=0.3)  # ≫ the ~0.1 ms exchange
        yield sim, g, fake_plant
        g.transport.close()


def test_siggen_sim_identify_reset_apply_and_output(sim_gen):
    sim, g, plant = sim_gen
    assert g.identify().startswith("Keysight Technologies,33511B")
    g.reset()
    s = g.apply_sine(225.0, 6.0, 2.5)
    assert (s.frequency_hz, s.vpp_v, s.offset_v, s.output_on) == (225.0, 6.0, 2.5, False)
    assert sim.state.load_ohm == math.inf and s.load_ohm == math.inf
    g.output(True)
    assert g.read_settings().output_on
    # the plant was told every change, and ends with what the instrument reads back, as
    # delivered into the amplifier's 100 kΩ input: k = 1e5 / (1e5 + 50), a 0.05 % drop;
    # rel=1e-12 only absorbs float rounding of that product
    k = 1e5 / (1e5 + 50)
    assert plant.gen["output_on"] is True and plant.gen["frequency_hz"] == 225.0
    assert plant.gen["vpp_v"] == pytest.approx(6.0 * k, rel=1e-12)
    assert plant.gen["offset_v"] == pytest.approx(2.5 * k, rel=1e-12)
    g.safe_off()
    assert plant.gen["output_on"] is False


def test_siggen_sim_settings_conflict_raises_and_leaves_state(fake_plant, wall_clock):
    sim = SimSignalGenerator(fake_plant, conflict="refuse")
    with PtyPort(sim, name="siggen") as port:
        g = SignalGenerator.open(port.path, wall_clock, timeout_s=0.3)
        g.apply_sine(225.0, 4.0, 7.0)  # 7 + 2 = 9 V: inside the ±10 V window
        with pytest.raises(SCPIError) as e:
            g.write("SOUR1:VOLT 8")  # 7 + 4 = 11 V: conflict (the driver's own
        assert e.value.code == -221  # apply_sine would refuse it before sending)
        assert e.value.message == "Settings conflict"
        s = g.read_settings()
        assert (s.vpp_v, s.offset_v) == (4.0, 7.0)  # the refused setting was not applied
        g.transport.close()


def test_siggen_sim_clipped_setting_raises_data_out_of_range(sim_gen):
    sim, g, plant = sim_gen
    g.apply_sine(225.0, 4.0, 7.0)
    with pytest.raises(SCPIError) as e:
        g.write("SOUR1:VOLT 8")  # default: clipped to fit, -222 queued
    assert e.value.code == -222
    s = g.read_settings()
    assert s.vpp_v == 6.0  # clipped: 2 · (10 − 7) V


def test_siggen_sim_queue_overflow_after_20_errors(sim_gen):
    sim, g, plant = sim_gen
    for _ in range(25):
        g._write("SOUR1:FREQ -1")  # settings without reading the queue
    entries = [g.query("SYST:ERR?") for _ in range(21)]
    assert entries[:19] == ['-222,"Data out of range"'] * 19
    assert entries[19] == '-350,"Queue overflow"'
    assert entries[20] == '+0,"No error"'


def test_siggen_sim_injected_scpi_error_is_raised_by_next_setting(sim_gen):
    sim, g, plant = sim_gen
    sim.inject_error(-310, "System error")
    with pytest.raises(SCPIError) as e:
        g.output(False)
    assert e.value.code == -310
    g.output(False)  # the queue was drained: the next setting is clean


def test_siggen_sim_dropped_reply_times_out_without_hanging(sim_gen):
    sim, g, plant = sim_gen
    sim.drop_replies(1)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout):
        g.identify()
    # 0.3 s timeout + 0.3 s drain: a hang would be unbounded; 5 s leaves a busy machine room
    assert time.monotonic() - t0 < 5.0
    assert g.identify().startswith("Keysight")


def test_siggen_sim_late_reply_is_not_taken_for_the_next_answer(sim_gen, wall_clock):
    sim, g, plant = sim_gen
    sim.delay_next_reply(0.45)  # after the 0.3 s timeout
    with pytest.raises(InstrumentTimeout):
        g.identify()
    wall_clock.sleep_until(wall_clock.now() + 0.3)  # the late reply is in by now
    assert g.query("OUTP1?") == "0"  # not the late "*IDN?" reply


def test_siggen_sim_garbage_reply_raises_protocol_error(sim_gen):
    sim, g, plant = sim_gen
    sim.garbage_reply(b"\x00\x13zz\n")
    with pytest.raises(ProtocolError):
        g.output(False)


def test_siggen_sim_unknown_command_gives_undefined_header(sim_gen):
    sim, g, plant = sim_gen
    with pytest.raises(SCPIError) as e:
        g.write("SOUR1:BOGUS 1")
    assert e.value.code == -113


# -- integration with the real plant ---------------------------------------------------------


def test_siggen_sim_drives_the_real_plant(real_plant, wall_clock):
    sim = SimSignalGenerator(real_plant)
    with PtyPort(sim, name="siggen") as port:
        g = SignalGenerator.open(port.path, wall_clock, timeout_s=0.2)
        g.reset()
        applied = g.apply_sine(225.0, 6.0, 3.0)
        g.output(True)
        inp = real_plant.inputs
        k = 1e5 / (1e5 + 50)  # delivered into the 100 kΩ input (LOAD INF)
        assert (inp.frequency_hz, inp.output_on) == (applied.frequency_hz, True)
        assert inp.vpp_v == pytest.approx(applied.vpp_v * k, rel=1e-12)  # float rounding only
        assert inp.offset_v == pytest.approx(applied.offset_v * k, rel=1e-12)
        g.safe_off()
        assert real_plant.inputs.output_on is False
        g.transport.close()


# -- over the LAN raw socket -----------------------------------------------------------------


def test_siggen_over_tcp_socket_url(fake_plant, wall_clock):
    from drivers.siggen.sim_tcp import ScpiTcpServer

    sim = SimSignalGenerator(fake_plant)
    with ScpiTcpServer(sim) as server:
        host, port = server.address
        g = SignalGenerator.open(f"socket://{host}:{port}", wall_clock, timeout_s=0.5)
        try:
            assert "33511B" in g.identify()
            s = g.apply_sine(225.0, 6.0, 3.0)
            assert (s.frequency_hz, s.vpp_v, s.offset_v, s.load_ohm) == (225.0, 6.0, 3.0, math.inf)
            g.output(True)
            assert sim.state.output_on and sim.received[0] == "*IDN?"
            assert sim.received[1] == "OUTP1:LOAD INF"  # LOAD before any level
            g.safe_off()
            assert fake_plant.gen["output_on"] is False
        finally:
            g.transport.close()


# -- known state at connect (issue 25) -------------------------------------------------------

STATES = [
    b"OUTP1",
    b"SOUR1:BURS:STAT",
    b"SOUR1:AM:STAT",
    b"SOUR1:FM:STAT",
    b"SOUR1:PM:STAT",
    b"SOUR1:FSK:STAT",
    b"SOUR1:PWM:STAT",
    b"SOUR1:SWE:STAT",
    b"SOUR1:VOLT:LIM:STAT",
]


def state_reads(on: set[bytes]) -> list:
    return [(h + b"?\n", b"1\n" if h in on else b"0\n") for h in STATES]


def test_siggen_known_state_reads_the_queue_and_state_resets_and_switches_off_the_rest():
    """A generator left with an error in its queue, output on, in burst and AM, voltage limits on,
    LOAD 50 Ω and a square wave: the queue is read out, the state read, *RST *CLS, the limits
    (still on after *RST here) switched off explicitly and read back, then LOAD INF, SIN, VPP."""
    left = {b"OUTP1", b"SOUR1:BURS:STAT", b"SOUR1:AM:STAT", b"SOUR1:VOLT:LIM:STAT"}
    g, t = gen(
        [
            (b"SYST:ERR?\n", b'-113,"Undefined header"\n'),
            OK,
            *state_reads(left),
            (b"OUTP1:LOAD?\n", b"+5.000000000000000E+01\n"),
            (b"SOUR1:FUNC?\n", b"SQU\n"),
            (b"*RST\n", b""),
            (b"*CLS\n", b""),
            OK,
            *state_reads({b"SOUR1:VOLT:LIM:STAT"}),
            (b"SOUR1:VOLT:LIM:STAT OFF\n", b""),
            OK,
            (b"SOUR1:VOLT:LIM:STAT?\n", b"0\n"),
            *LOAD_INF,
            (b"SOUR1:FUNC SIN\n", b""),
            OK,
            (b"SOUR1:VOLT:UNIT VPP\n", b""),
            OK,
        ]
    )
    rep = g.known_state()
    t.done()
    assert rep.stale_errors == ((-113, "Undefined header"),)
    assert rep.changed == {
        "output": ("1", "0"),
        "burst": ("1", "0"),
        "am": ("1", "0"),
        "voltage_limit": ("1", "0"),
        "load_ohm": ("50", "INF"),
        "function": ("SQU", "SIN"),
    }
    rec = rep.as_record()
    assert rec["stale_errors"] == [[-113, "Undefined header"]]
    assert rec["changed"]["burst"] == {"found": "1", "set": "0"}  # type: ignore[index]


def test_siggen_known_state_queue_read_is_bounded():
    """An instrument whose queue never empties: 21 reads (depth 20 + 1), then *RST *CLS, and a
    queue still not empty raises (the connect fails rather than loop or carry on)."""
    never = (b"SYST:ERR?\n", b'-350,"Queue overflow"\n')
    g, t = gen(
        [
            *[never] * 21,
            *state_reads(set()),
            (b"OUTP1:LOAD?\n", b"+9.900000000000000E+37\n"),
            (b"SOUR1:FUNC?\n", b"SIN\n"),
            (b"*RST\n", b""),
            (b"*CLS\n", b""),
            never,
        ]
    )
    with pytest.raises(SCPIError, match="queue still not empty"):
        g.known_state()
    t.done()


def test_siggen_known_state_raises_when_a_mode_stays_on():
    g, t = gen(
        [
            OK,
            *state_reads(set()),
            (b"OUTP1:LOAD?\n", b"+9.900000000000000E+37\n"),
            (b"SOUR1:FUNC?\n", b"SIN\n"),
            (b"*RST\n", b""),
            (b"*CLS\n", b""),
            OK,
            (b"OUTP1?\n", b"0\n"),
            (b"SOUR1:BURS:STAT?\n", b"1\n"),
            (b"SOUR1:BURS:STAT OFF\n", b""),
            OK,
            (b"SOUR1:BURS:STAT?\n", b"1\n"),
        ]
    )
    with pytest.raises(ProtocolError, match="burst still on"):
        g.known_state()
    t.done()


def test_a_keyword_control_given_a_number_says_so():
    from drivers.siggen.driver import CONTROLS

    drv, _ = gen([])  # nothing sent: the checks come before any write
    with pytest.raises(ValueError, match=r"OUTP1: takes one of \('ON', 'OFF'\), not a number"):
        CONTROLS["output"].check(drv, 1.0)
    with pytest.raises(TypeError, match="SOUR1:FREQ: None is not a number"):
        CONTROLS["frequency"].check(drv, None)
    assert CONTROLS["frequency"].check(drv, 1e3) == "SOUR1:FREQ 1000"
