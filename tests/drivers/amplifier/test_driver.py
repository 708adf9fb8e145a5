"""HUBERT A1230 driver: recorded exchanges (bytes written out by hand from the manual's frame
rules and its example ``04 01 02 01`` → ``03 01 02``, ``03 01 06`` temperature query), then the
driver against the simulator over a pseudo-terminal.

No timing tolerance is involved in the scripted tests (the scripted transport answers at once).
The pty tests use a 0.2 s read timeout: a request/response on a pty takes ~0.1 ms, so 0.2 s is
three orders of magnitude of margin; the split-frame test waits for the amplifier's 500 ms timer
once (real time, ~0.6 s).
"""

from __future__ import annotations

import inspect
import time

import pytest

from drivers.amplifier.driver import Amplifier, AmplifierState, FrameDropped, UnknownCommand
from drivers.amplifier.protocol import COMMANDS, DEFAULT_TIMEOUT_S
from drivers.core.clock import WallClock
from drivers.core.errors import InstrumentFault, InstrumentTimeout, ProtocolError
from drivers.amplifier.sim import SimAmplifier
from drivers.simkit.pty import PtyPort

from tests.drivers.conftest import FakeClock, ScriptedTransport

H = bytes.fromhex
# queries (3-byte request, 4-byte reply: length, address, command, data)
STATUS, ERRORS, TEMP, INTERLOCK = H("03 01 01"), H("03 01 09"), H("03 01 06"), H("03 01 56")
TYPE, FIRMWARE, HARDWARE = H("03 01 14"), H("03 01 15"), H("03 01 17")
NO_ERRORS, INTERLOCK_OFF = H("04 01 09 00"), H("04 01 56 00")
# status bytes: b0 ready, b3 output, b4 50 Ω, b5 100 kΩ, b6/b7 supplies high
ST_IDLE = H("04 01 01 c1")  # ready, both supplies high, relays open (0x0C start)
ST_ON_100K = H("04 01 01 e9")  # + output + 100 kΩ
ST_50 = H("04 01 01 d1")  # ready + 50 Ω
ST_100K = H("04 01 01 e1")
# sets (4-byte request, 3-byte mirrored reply)
OUT_ON, OUT_ON_OK = H("04 01 04 01"), H("03 01 04")
OUT_OFF, OUT_OFF_OK = H("04 01 04 00"), H("03 01 04")
IN50_ON, IN50_ON_OK = H("04 01 02 01"), H("03 01 02")  # the manual's example
IN50_OFF, IN50_OFF_OK = H("04 01 02 00"), H("03 01 02")
IN100K_ON, IN100K_ON_OK = H("04 01 03 01"), H("03 01 03")
IN100K_OFF, IN100K_OFF_OK = H("04 01 03 00"), H("03 01 03")


def amp(exchanges, address: int = 1):
    t = ScriptedTransport(exchanges)
    return Amplifier(t, FakeClock(), name="amplifier", address=address), t


# -- the command table -----------------------------------------------------------------------


def test_command_table_matches_the_manual_and_never_sets_the_hardware_revision():
    codes = {c.code for c in COMMANDS.values()}
    assert codes == {
        0x01,
        0x02,
        0x03,
        0x04,
        0x05,
        0x06,
        0x08,
        0x09,
        0x10,
        0x11,
        0x12,
        0x13,
        0x14,
        0x15,
        0x17,
        0x53,
        0x54,
        0x55,
        0x56,
    }
    assert 0x16 not in codes
    assert COMMANDS["input_50"].request_length == 4 and COMMANDS["input_50"].reply_length == 3
    assert COMMANDS["temperature"].request_length == 3 and COMMANDS["temperature"].reply_length == 4


def test_open_defaults_are_9600_baud_address_1():
    sig = inspect.signature(Amplifier.open)
    assert sig.parameters["baudrate"].default == 9600
    assert sig.parameters["address"].default == 1
    assert sig.parameters["timeout_s"].default == DEFAULT_TIMEOUT_S > 0.5  # sees a 0xFD in one read


# -- recorded exchanges ----------------------------------------------------------------------


def test_identify_from_type_firmware_hardware():
    a, t = amp(
        [(TYPE, H("04 01 14 10")), (FIRMWARE, H("04 01 15 12")), (HARDWARE, H("04 01 17 21"))]
    )
    ident = a.identify()
    assert "A1230" in ident and "hardware 2.1" in ident and "firmware 1.2" in ident
    t.done()


def test_identify_refuses_another_amplifier_type():
    a, t = amp([(TYPE, H("04 01 14 07"))])
    with pytest.raises(ProtocolError, match="type 0x07"):
        a.identify()
    t.done()


def test_manual_example_50_ohm_input_and_temperature_query():
    a, t = amp([(IN50_ON, IN50_ON_OK), (TEMP, H("04 01 06 2a"))])
    assert a.request("input_50", 1) == b""
    assert a.temperature_c() == 42
    t.done()


def test_enable_checks_errors_and_interlock_then_reads_back_the_output_relay():
    a, t = amp(
        [(ERRORS, NO_ERRORS), (INTERLOCK, INTERLOCK_OFF), (OUT_ON, OUT_ON_OK), (STATUS, ST_ON_100K)]
    )
    a.enable()
    t.done()


def test_enable_is_refused_while_an_error_bit_is_set():
    a, t = amp([(ERRORS, H("04 01 09 20"))])  # b5 heat-sink overtemp
    with pytest.raises(InstrumentFault) as e:
        a.enable()
    assert e.value.faults == ("heatsink_overtemp",)
    t.done()  # no 0x04 was written


def test_enable_is_refused_while_the_interlock_is_open():
    a, t = amp([(ERRORS, NO_ERRORS), (INTERLOCK, H("04 01 56 01"))])
    with pytest.raises(InstrumentFault) as e:
        a.enable()
    assert e.value.faults == ("interlock_open",)
    t.done()


def amp_reading(exchanges, on_means):
    t = ScriptedTransport(exchanges)
    return Amplifier(t, FakeClock(), interlock_on_means=on_means), t


@pytest.mark.parametrize(
    "on_means, closed, opened",
    [("loop_open", "00", "01"), ("loop_closed", "01", "00")],  # 0x56's answer: loop closed, open
)
def test_both_readings_of_0x56_refuse_an_open_loop_and_allow_a_closed_one(on_means, closed, opened):
    """The manual's "0 off / 1 on" does not say which is the open loop [A]: the rig file's
    interlock_on_means picks the reading, and enable() follows it either way."""
    a, t = amp_reading([(ERRORS, NO_ERRORS), (INTERLOCK, H(f"04 01 56 {opened}"))], on_means)
    with pytest.raises(InstrumentFault) as e:
        a.enable()
    assert e.value.faults == ("interlock_open",)
    t.done()  # no 0x04 was written
    ok = [(ERRORS, NO_ERRORS), (INTERLOCK, H(f"04 01 56 {closed}"))]
    a, t = amp_reading(ok + [(OUT_ON, OUT_ON_OK), (STATUS, ST_ON_100K)], on_means)
    a.enable()
    t.done()
    a, t = amp_reading([(INTERLOCK, H(f"04 01 56 {opened}"))], on_means)
    assert a.interlock_open()


def test_an_interlock_answer_other_than_0_or_1_is_never_taken_for_a_closed_loop():
    for on_means in ("loop_open", "loop_closed"):
        a, t = amp_reading([(ERRORS, NO_ERRORS), (INTERLOCK, H("04 01 56 02"))], on_means)
        with pytest.raises(ProtocolError, match="0x56"):
            a.enable()
        t.done()
    with pytest.raises(ValueError, match="loop_open"):
        Amplifier(ScriptedTransport([]), FakeClock(), interlock_on_means="closed")  # type: ignore[arg-type]


def test_no_driver_or_rig_code_sends_the_interlock_reset_on_its_own():
    """0x54 is the operator's: only the driver names the command (its table in protocol.py, its
    reset_interlock in driver.py), only the rig's
    reset_interlock calls the driver's, and only rig/run/interlock.py (after the operator's
    answer) calls the rig's."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[3]
    texts = {
        f.relative_to(root).as_posix(): f.read_text(encoding="utf-8")
        for d in ("drivers", "rig")
        for f in (root / d).rglob("*.py")
    }
    naming = sorted(p for p, t in texts.items() if '"interlock_reset"' in t)
    assert naming == ["drivers/amplifier/driver.py", "drivers/amplifier/protocol.py"]
    calling = sorted(p for p, t in texts.items() if ".reset_interlock(" in t)
    assert calling == ["drivers/bench/rig.py", "rig/run/interlock.py"]


def test_enable_raises_when_the_read_back_shows_the_relay_open():
    a, t = amp(
        [
            (ERRORS, NO_ERRORS),
            (INTERLOCK, INTERLOCK_OFF),
            (OUT_ON, OUT_ON_OK),
            (STATUS, H("04 01 01 c4")),
        ]
    )  # not ready, overtemp, output open
    with pytest.raises(InstrumentFault) as e:
        a.enable()
    assert e.value.faults == ("over_temperature",)
    t.done()


def test_standby_reads_back():
    a, t = amp([(OUT_OFF, OUT_OFF_OK), (STATUS, ST_IDLE)])
    a.standby()
    t.done()
    a, t = amp([(OUT_OFF, OUT_OFF_OK), (STATUS, ST_ON_100K)])
    with pytest.raises(InstrumentFault, match="still closed"):
        a.standby()


def test_select_input_breaks_before_make_and_reads_back():
    a, t = amp([(IN100K_OFF, IN100K_OFF_OK), (IN50_ON, IN50_ON_OK), (STATUS, ST_50)])
    a.select_input("50")
    t.done()
    a, t = amp([(IN50_OFF, IN50_OFF_OK), (IN100K_ON, IN100K_ON_OK), (STATUS, ST_100K)])
    a.select_input("100k")
    t.done()
    a, t = amp([(IN50_OFF, IN50_OFF_OK), (IN100K_ON, IN100K_ON_OK), (STATUS, ST_IDLE)])
    with pytest.raises(InstrumentFault, match="did not follow"):
        a.select_input("100k")
    with pytest.raises(ValueError):
        a.select_input("1M")  # type: ignore[arg-type]


def test_check_faults_names_error_bits_status_bits_and_interlock():
    a, t = amp(
        [(ERRORS, H("04 01 09 03")), (STATUS, H("04 01 01 c2")), (INTERLOCK, H("04 01 56 01"))]
    )
    with pytest.raises(InstrumentFault) as e:
        a.check_faults()
    assert e.value.faults == (
        "short_circuit",
        "overcurrent_pos",
        "overload_shutdown",
        "interlock_open",
    )
    t.done()
    a, t = amp([(ERRORS, NO_ERRORS), (STATUS, ST_IDLE), (INTERLOCK, INTERLOCK_OFF)])
    a.check_faults()
    t.done()


def test_read_state():
    a, t = amp(
        [
            (STATUS, ST_ON_100K),
            (ERRORS, NO_ERRORS),
            (TEMP, H("04 01 06 2a")),
            (INTERLOCK, INTERLOCK_OFF),
        ]
    )
    st = a.read_state()
    assert isinstance(st, AmplifierState)
    assert (st.enabled, st.input, st.faults, st.status, st.temperature_c, st.interlock) == (
        True,
        "100k",
        (),
        0xE9,
        42,
        False,
    )
    t.done()


def test_unknown_command_bare_byte_and_frame_forms():
    for reply in (H("fe"), H("03 01 fe")):
        a, t = amp([(STATUS, reply)])
        with pytest.raises(UnknownCommand):
            a.status()
        t.done()


def test_frame_timeout_reply_is_retried_once():
    a, t = amp([(STATUS, H("fd")), (STATUS, ST_IDLE)])
    assert a.status() == 0xC1 and a.retries == 1
    t.done()
    a, t = amp([(STATUS, H("03 01 fd")), (STATUS, H("fd"))])
    with pytest.raises(FrameDropped):
        a.status()
    t.done()


def test_truncated_reply_is_retried_once_then_times_out():
    a, t = amp([(STATUS, H("04 01 01")), (STATUS, ST_IDLE)])
    assert a.status() == 0xC1
    t.done()
    a, t = amp([(STATUS, H("04 01")), (STATUS, H("04"))])
    with pytest.raises(InstrumentTimeout):
        a.status()
    t.done()


def test_silence_is_a_timeout_and_safe_off_never_raises():
    a, _ = amp([(STATUS, b"")])
    with pytest.raises(InstrumentTimeout):
        a.status()
    a, t = amp([(OUT_OFF, b""), (OUT_OFF, b"")])
    a.safe_off()
    t.done()


def test_a_reply_for_another_address_is_skipped():
    a, t = amp([(STATUS, H("04 02 01 e9") + ST_IDLE)])
    assert a.status() == 0xC1 and a.skipped_frames == 1
    t.done()
    a, t = amp([(STATUS, H("04 02 01 e9"))])  # only another amplifier answers
    with pytest.raises(InstrumentTimeout):
        a.status()


def test_mismatched_replies_are_protocol_errors():
    for reply in (H("04 01 09 00"), H("03 01 01"), H("07 01 01 00")):
        a, _ = amp([(STATUS, reply)])
        with pytest.raises(ProtocolError):
            a.status()


def test_address_2_and_broadcast_address():
    a, t = amp([(H("03 02 01"), H("04 02 01 c1"))], address=2)
    assert a.status() == 0xC1
    t.done()
    a, t = amp([(H("03 64 01"), H("04 64 01 c1")), (H("03 64 13"), H("04 07 13 07"))], address=100)
    assert a.status() == 0xC1 and a.request("address") == b"\x07"
    t.done()


# -- driver against the simulator over a pty -------------------------------------------------


@pytest.fixture
def sim_amp(fake_plant):
    sim = SimAmplifier(fake_plant, WallClock(), seed=1, gain=1.25)
    with PtyPort(sim, name="amplifier") as port:
        a = Amplifier.open(port.path, WallClock(), timeout_s=0.2)
        yield sim, a, fake_plant, port
        a.transport.close()
    assert port.error is None


def test_sim_identify_enable_select_standby(sim_amp):
    sim, a, plant, _ = sim_amp
    assert "A1230" in a.identify()
    a.check_faults()
    a.select_input("100k")
    assert sim.input_ohm == 100e3
    a.enable()
    assert sim.enabled and plant.amp == {"enabled": True, "gain": 1.25}
    st = a.read_state()
    assert st.enabled and st.input == "100k" and st.faults == () and not st.interlock
    a.select_input("50")
    assert sim.input_ohm == 50.0 and a.read_state().input == "50"
    a.standby()
    assert not sim.enabled and plant.amp["enabled"] is False


def test_sim_fault_opens_output_and_refuses_enable(sim_amp):
    sim, a, plant, _ = sim_amp
    a.select_input("100k")
    a.enable()
    sim.inject_fault("over_temperature")
    assert not sim.enabled and plant.amp["enabled"] is False
    with pytest.raises(InstrumentFault) as e:
        a.check_faults()
    assert "heatsink_overtemp" in e.value.faults and "over_temperature" in e.value.faults
    with pytest.raises(InstrumentFault):
        a.enable()
    sim.clear_faults()
    a.enable()
    assert sim.enabled


def test_sim_latching_interlock(sim_amp):
    sim, a, _, _ = sim_amp
    a.select_input("100k")
    a.enable()
    sim.trip_interlock()
    sim.close_interlock()
    assert not sim.enabled
    with pytest.raises(InstrumentFault, match="interlock"):
        a.enable()
    assert a.interlock_mode() == "latching"
    a.reset_interlock()
    a.enable()
    assert sim.enabled


@pytest.mark.parametrize("on_means", ["loop_open", "loop_closed"])
def test_sim_both_interlock_readings_refuse_an_open_loop(fake_plant, on_means):
    """The simulated amplifier answers 0x56 by its own setting (the same rig-file key); with
    either reading the driver refuses output ON while the loop is open and allows it closed."""
    sim = SimAmplifier(fake_plant, WallClock(), interlock_on_means=on_means)
    with PtyPort(sim, name="amplifier") as port:
        a = Amplifier.open(port.path, WallClock(), timeout_s=0.2, interlock_on_means=on_means)
        try:
            a.select_input("100k")
            a.enable()
            assert sim.enabled and not a.read_state().interlock
            sim.trip_interlock()
            assert a.interlock_open() and not sim.enabled
            with pytest.raises(InstrumentFault, match="interlock open"):
                a.enable()
            sim.close_interlock()
            assert a.interlock_open()  # latched
            a.reset_interlock()
            assert not a.interlock_open()
            a.enable()
            assert sim.enabled
        finally:
            a.transport.close()
    assert port.error is None


def test_sim_a_wrong_reading_still_leaves_the_output_off(fake_plant):
    """The driver reading 0x56 the wrong way round takes an open loop for a closed one: the
    amplifier keeps its relay open itself, and the status read-back refuses the enable."""
    sim = SimAmplifier(fake_plant, WallClock(), interlock_on_means="loop_closed")
    with PtyPort(sim, name="amplifier") as port:
        a = Amplifier.open(port.path, WallClock(), timeout_s=0.2, interlock_on_means="loop_open")
        try:
            a.select_input("100k")
            sim.trip_interlock()
            assert not a.interlock_open()  # wrong
            with pytest.raises(InstrumentFault, match="did not close"):
                a.enable()
            assert not sim.enabled
        finally:
            a.transport.close()


def test_sim_recovers_from_a_split_request(sim_amp):
    """The first write is split with a 0.55 s gap: the amplifier answers 0xFD, the driver
    sends the request again and gets the status."""
    sim, a, _, _ = sim_amp
    a.transport.timeout = DEFAULT_TIMEOUT_S  # > 500 ms, so the 0xFD comes in one read
    real_write = a.transport.write
    calls = []

    def split_write(data: bytes):
        calls.append(data)
        if len(calls) == 1:
            real_write(data[:2])
            a.transport.flush()
            time.sleep(0.55)
            return real_write(data[2:])
        return real_write(data)

    a.transport.write = split_write
    assert a.status() & 0xC1 == 0xC1
    assert a.retries == 1 and sim.frames_timed_out == 1 and len(calls) == 2


def test_sim_late_reply_is_not_taken_for_the_next_answer(sim_amp):
    sim, a, _, _ = sim_amp
    sim.delay_next_reply(0.3)  # > the 0.2 s read timeout
    with pytest.raises(InstrumentTimeout):
        a.temperature_c()
    assert a.status() & 0xC1 == 0xC1  # not the late 04 01 06 xx


def test_sim_dropped_and_corrupted_replies(sim_amp):
    sim, a, _, _ = sim_amp
    sim.drop_replies(1)
    with pytest.raises(InstrumentTimeout):
        a.status()
    sim.corrupt_next_reply("command")
    with pytest.raises(ProtocolError):
        a.status()
    sim.corrupt_next_reply("address")  # looks like another amplifier's answer
    with pytest.raises(InstrumentTimeout):
        a.status()
    sim.corrupt_next_reply("truncate")  # retried once
    assert a.status() & 0xC1 == 0xC1
