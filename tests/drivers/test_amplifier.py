"""Power amplifier: recorded binary exchanges (hex written out, CRCs checked independently with
binascii.crc_hqx), then the driver against its simulator over a pty."""
from __future__ import annotations

import binascii
import time

import numpy as np
import pytest

from drivers.amplifier import Amplifier, crc16_ccitt, encode_frame
from drivers.errors import ChecksumError, InstrumentFault, InstrumentTimeout, ProtocolError
from drivers.sim.amplifier_sim import SimAmplifier
from drivers.sim.pty import PtyPort

from .conftest import FakeClock, ScriptedTransport

H = bytes.fromhex
IDENTIFY = H("02 01 00 2e 3e 03")
ENABLE, ENABLE_OK = H("02 10 00 1e 7c 03"), H("02 90 01 01 97 b5 03")
NAK_FAULT = H("02 7f 02 10 05 2f ed 03")
READ_FAULT, FAULT_OVERTEMP = H("02 40 00 10 c3 03"), H("02 c0 01 04 99 de 03")
SET_GAIN_125, GAIN_125 = H("02 20 04 00 00 a0 3f 68 dc 03"), H("02 a0 04 00 00 a0 3f bc fc 03")
READ_MON = H("02 30 00 18 9a 03")
MON_OK = H("02 b0 09 00 00 c0 3f 00 00 10 c0 00 4e 41 03")          # 1.5 A, -2.25 V, no fault
MON_OVERTEMP = H("02 b0 09 00 00 c0 3f 00 00 10 c0 04 0e c5 03")
GET_STATE, STATE_ON = H("02 12 00 78 1e 03"), H("02 92 06 01 00 00 80 3f 00 b4 d9 03")
START_1K, START_1K_OK = H("02 60 02 e8 03 1a 0a 03"), H("02 e0 02 e8 03 c7 32 03")
STOP, STOP_OK = H("02 61 00 25 14 03"), H("02 e1 00 3e 8c 03")
STREAM = [H("02 70 09 00 00 00 00 24 fa 00 00 00 3c c7 03"),    # k=0: -1.5 A, 0 V
          H("02 70 09 01 00 00 00 0c fe 96 00 00 dd 15 03"),    # k=1: -0.5 A, 1.5 V
          H("02 70 09 02 00 00 00 f4 01 2c 01 00 8c 86 03"),    # k=2: 0.5 A, 3.0 V
          H("02 70 09 03 00 00 00 dc 05 c2 01 00 1c fd 03")]    # k=3: 1.5 A, 4.5 V
STREAM_K5 = H("02 70 09 05 00 00 00 c4 09 00 00 00 74 96 03")   # k=5: 2.5 A
STREAM_FAULT = H("02 70 09 01 00 00 00 00 00 00 00 04 e1 34 03")


def amp(exchanges):
    t = ScriptedTransport(exchanges)
    return Amplifier(t, FakeClock(), name="amplifier"), t


def test_amplifier_crc_is_ccitt_false():
    assert crc16_ccitt(b"123456789") == 0x29B1          # the catalogued check value
    for frame in [IDENTIFY, ENABLE_OK, MON_OK, *STREAM]:  # every literal above is self-consistent
        assert binascii.crc_hqx(frame[1:-3], 0xFFFF) == int.from_bytes(frame[-3:-1], "big")
    assert encode_frame(0x30) == READ_MON


# -- recorded exchanges ----------------------------------------------------------------------

def test_amplifier_identify_exchange():
    a, t = amp([(IDENTIFY, H("02 81 0c") + b"HUBERT A1230" + H("27 a6 03"))])
    assert a.identify() == "HUBERT A1230"
    t.done()


def test_amplifier_enable_set_gain_state_exchange():
    a, t = amp([(ENABLE, ENABLE_OK), (SET_GAIN_125, GAIN_125), (GET_STATE, STATE_ON)])
    a.enable()
    assert a.set_gain(1.25) == 1.25
    s = a.read_state()
    t.done()
    assert (s.enabled, s.gain, s.faults) == (True, 1.0, ())


def test_amplifier_read_monitors_exchange_and_stamp():
    a, t = amp([(READ_MON, MON_OK)])
    m = a.read_monitors()
    t.done()
    assert (m.current_a, m.voltage_v) == (1.5, -2.25)
    assert m.t_s == pytest.approx(0.0005, abs=1e-12)   # FakeClock midpoint; abs = float rounding


def test_amplifier_fault_bit_in_monitor_reply_raises_instrument_fault():
    a, t = amp([(READ_MON, MON_OVERTEMP)])
    with pytest.raises(InstrumentFault) as e:
        a.read_monitors()
    assert e.value.faults == ("over_temperature",)
    assert "over_temperature" in str(e.value)


def test_amplifier_enable_refused_names_the_fault():
    a, t = amp([(ENABLE, NAK_FAULT), (READ_FAULT, FAULT_OVERTEMP)])
    with pytest.raises(InstrumentFault, match="over_temperature"):
        a.enable()
    t.done()


def test_amplifier_bad_checksum_raises_checksum_error():
    bad = MON_OK[:-3] + bytes((MON_OK[-3] ^ 0x01,)) + MON_OK[-2:]
    a, t = amp([(READ_MON, bad)])
    with pytest.raises(ChecksumError, match="CRC"):
        a.read_monitors()


def test_amplifier_garbage_before_frame_raises_protocol_error():
    a, t = amp([(READ_MON, b"\xaa\x55\x13" + MON_OK)])
    with pytest.raises(ProtocolError, match="STX"):
        a.read_monitors()


def test_amplifier_missing_etx_raises_protocol_error():
    a, t = amp([(READ_MON, MON_OK[:-1] + b"\x55")])
    with pytest.raises(ProtocolError, match="ETX"):
        a.read_monitors()


def test_amplifier_no_reply_raises_timeout():
    a, t = amp([(READ_MON, b"")])
    with pytest.raises(InstrumentTimeout):
        a.read_monitors()


def test_amplifier_truncated_reply_raises_timeout():
    a, t = amp([(READ_MON, MON_OK[:7])])
    with pytest.raises(InstrumentTimeout, match="incomplete"):
        a.read_monitors()


def test_amplifier_wrong_reply_command_raises_protocol_error():
    a, t = amp([(READ_MON, GAIN_125)])
    with pytest.raises(ProtocolError, match="expected 0xB0"):
        a.read_monitors()


def test_amplifier_stream_exchange_stamps_and_counter_gap():
    # k=4 never arrives: the driver must return it NaN/invalid, not interpolate
    a, t = amp([(START_1K, START_1K_OK + b"".join(STREAM) + STREAM_K5), (STOP, STOP_OK)])
    t0 = a.start_stream(1000, calibrate_s=0.004)   # calibrate on frames 0..3
    # FakeClock ticks 1 ms per now(): t_send 0, t_ack 1 ms, frames read at 2 ms onwards; frame
    # k read at (2 + j) ms gives the upper bound (2 + j - k) ms, and frames 0..3 arrive in one
    # chunk: upper = min(t_ack, 2 - 3 ms) = -1 ms, below the lower bound t_send = 0. Bounds that
    # cross are counted and the lower one is kept: t_start = t_send = 0
    assert t0 == 0.0 and a.t_start_bounds_crossed == 1
    b = a.read_stream(6)
    np.testing.assert_array_equal(b.counter, np.arange(6))
    np.testing.assert_allclose(b.t_s, t0 + np.arange(6) / 1000, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.valid, [True, True, True, True, False, True])
    np.testing.assert_allclose(b.current_a[[0, 1, 2, 3, 5]], [-1.5, -0.5, 0.5, 1.5, 2.5], atol=1e-12)
    assert np.isnan(b.current_a[4]) and b.lost == 1
    a.stop_stream()
    t.done()


def test_amplifier_stream_corrupt_frame_and_garbage_become_invalid_samples():
    corrupt = STREAM[1][:5] + bytes((STREAM[1][5] ^ 0xFF,)) + STREAM[1][6:]
    a, t = amp([(START_1K, START_1K_OK + STREAM[0] + corrupt + b"\x13\x37" + STREAM[2] + STREAM[3])])
    a.start_stream(1000, calibrate_s=0.001)
    b = a.read_stream(4)
    np.testing.assert_array_equal(b.valid, [True, False, True, True])
    assert a.corrupt_frames >= 1


def test_amplifier_stream_gap_across_block_boundary_keeps_the_frame():
    a, t = amp([(START_1K, START_1K_OK + STREAM[0] + STREAM_K5)])
    a.start_stream(1000, calibrate_s=0.001)
    b1 = a.read_stream(3)
    np.testing.assert_array_equal(b1.valid, [True, False, False])
    b2 = a.read_stream(3)
    np.testing.assert_array_equal(b2.counter, [3, 4, 5])
    np.testing.assert_array_equal(b2.valid, [False, False, True])
    assert b2.current_a[2] == pytest.approx(2.5, abs=1e-12)


def test_amplifier_stream_fault_byte_raises():
    a, t = amp([(START_1K, START_1K_OK + STREAM[0] + STREAM_FAULT)])
    a.start_stream(1000, calibrate_s=0.001)
    with pytest.raises(InstrumentFault, match="over_temperature"):
        a.read_stream(2)


def test_amplifier_stream_silence_raises_timeout():
    a, t = amp([(START_1K, START_1K_OK + STREAM[0])])
    a.start_stream(1000, calibrate_s=0.001)
    with pytest.raises(InstrumentTimeout):
        a.read_stream(2)


def test_amplifier_stream_silent_during_calibration_raises_timeout():
    a, t = amp([(START_1K, START_1K_OK + STREAM[0])])
    with pytest.raises(InstrumentTimeout):
        a.start_stream(1000, calibrate_s=0.004)


def test_amplifier_commands_while_streaming_keep_the_stream_frames():
    # the reply arrives between STREAM frames: those read while waiting for it are kept
    a, t = amp([(START_1K, START_1K_OK + STREAM[0]),
                (READ_MON, STREAM[1] + MON_OK + STREAM[2]), (STOP, STOP_OK)])
    a.start_stream(1000, calibrate_s=0.001)
    m = a.read_monitors()
    assert m.current_a == 1.5 and m.voltage_v == -2.25
    b = a.read_stream(3)
    np.testing.assert_array_equal(b.counter, [0, 1, 2])
    assert b.valid.all()
    np.testing.assert_allclose(b.current_a, [-1.5, -0.5, 0.5], atol=1e-12)
    with pytest.raises(RuntimeError, match="already running"):
        a.start_stream(1000)
    a.stop_stream()
    t.done()


# -- against the simulator over a pty --------------------------------------------------------

@pytest.fixture
def sim_amp(fake_plant, wall_clock):
    sim = SimAmplifier(fake_plant, wall_clock, seed=1)
    with PtyPort(sim, name="amplifier") as port:
        a = Amplifier.open(port.path, wall_clock, timeout_s=0.3)   # ≫ the ~0.1 ms exchange
        yield sim, a, fake_plant
        a.transport.close()


def test_amplifier_sim_enable_gain_monitors(sim_amp):
    sim, a, plant = sim_amp
    assert a.identify().startswith("HUBERT")
    a.set_gain(0.5)
    a.enable()
    assert plant.amp == dict(enabled=True, gain=0.5)
    plant.set_generator(frequency_hz=0.0, vpp_v=1.0, offset_v=0.0, output_on=True)  # i = 0 exactly
    m = a.read_monitors()
    # noise sigma 2 mA: 5 sigma bound
    assert abs(m.current_a) < 0.01
    a.standby()
    assert plant.amp["enabled"] is False


def test_amplifier_sim_stream_1khz_timestamps_follow_the_plant(sim_amp, wall_clock):
    sim, a, plant = sim_amp
    plant.set_generator(frequency_hz=50.0, vpp_v=1.0, offset_v=0.0, output_on=True)
    a.enable()
    a.start_stream(1000)
    b = a.read_stream(300)
    a.stop_stream()
    assert b.valid.all() and b.lost == 0
    # Find the stamp offset d that best explains the samples as 2 A sin(2π 50 (t + d)). The
    # issue asks for sub-millisecond alignment: |d| < 0.5 ms, which a one-sample (1 ms) slip fails.
    # (Measured with the simulated rig in its own process: 0.002–0.055 ms off; the upper bound
    # alone ran 0.17–0.30 ms late.)
    offsets = np.arange(-3e-3, 3e-3, 1e-5)
    sse = [np.sum((b.current_a - 2.0 * np.sin(2 * np.pi * 50.0 * (b.t_s + d))) ** 2) for d in offsets]
    d = offsets[int(np.argmin(sse))]
    assert abs(d) < 0.5e-3, d
    assert a.read_state().enabled            # command mode works again after the stream


def test_amplifier_sim_commands_while_streaming_leave_no_gap(sim_amp):
    sim, a, plant = sim_amp
    a.start_stream(1000)
    blocks = [a.read_stream(50)]
    for cmd in (lambda: a.set_gain(0.8), a.enable, a.read_state, a.standby, a.check_faults):
        cmd()
        blocks.append(a.read_stream(50))
    a.stop_stream()
    counters = np.concatenate([b.counter for b in blocks])
    np.testing.assert_array_equal(counters, np.arange(counters.size))
    assert all(b.valid.all() for b in blocks)         # not one sample lost to the commands
    assert plant.amp["enabled"] is False and plant.amp["gain"] == pytest.approx(0.8)  # float32 on the wire


def test_amplifier_sim_start_time_lies_within_its_bounds(sim_amp):
    """The simulator, like a device, sends the frames of the samples it took before a request
    ahead of the reply (it sends its frames in 4 ms bursts, so this is not automatic): every bound
    the driver draws from a reply then holds, and the true start lies between them."""
    sim, a, plant = sim_amp
    a.start_stream(1000)
    lower0 = a.t_start_bounds_s[0]
    for _ in range(20):
        a.read_stream(7)
        a.check_faults()
    a.read_stream(7)
    lo, up = a.t_start_bounds_s
    a.stop_stream()
    assert lo <= sim._stream_t0 <= up, (lo - sim._stream_t0, up - sim._stream_t0)
    assert a.t_start_bounds_crossed == 0
    # the estimate is the middle: within half the interval (measured here ~0.4 ms wide), which
    # is the error bound the driver reports
    assert abs(a._stream_t0 - sim._stream_t0) <= 0.5 * (up - lo) + 1e-12
    assert a.stamp_error_bound_s == pytest.approx(0.5 * (up - lo), abs=1e-12)
    assert lo >= lower0


def test_amplifier_sim_dropped_stream_frames_are_flagged(sim_amp):
    sim, a, plant = sim_amp
    sim.drop_stream_frames({3, 4, 10})
    a.start_stream(1000)
    b = a.read_stream(20)
    a.stop_stream()
    assert list(np.flatnonzero(~b.valid)) == [3, 4, 10]


def test_amplifier_sim_corrupt_and_garbage_stream_frames_are_flagged(sim_amp):
    sim, a, plant = sim_amp
    sim.corrupt_stream_frames({5})
    sim.garbage_in_stream(12, b"\x02\x70\x09garbage")
    a.start_stream(1000)
    b = a.read_stream(20)
    a.stop_stream()
    assert not b.valid[5]
    assert b.valid[12]   # garbage is skipped by resynchronising on the next STX
    assert b.valid.sum() >= 18


def test_amplifier_sim_bad_checksum_reply(sim_amp):
    sim, a, plant = sim_amp
    sim.corrupt_next_reply("checksum")
    with pytest.raises(ChecksumError):
        a.read_monitors()
    a.read_monitors()                        # the link recovers


def test_amplifier_sim_garbage_reply(sim_amp):
    sim, a, plant = sim_amp
    sim.corrupt_next_reply("garbage")
    with pytest.raises(ProtocolError):
        a.get_gain()
    assert a.get_gain() == 1.0


def test_amplifier_sim_dropped_reply_times_out(sim_amp):
    sim, a, plant = sim_amp
    sim.drop_replies(1)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout):
        a.identify()
    assert time.monotonic() - t0 < 1.5      # 0.3 s timeout + 0.3 s drain; room for load


def test_amplifier_sim_late_reply_is_not_taken_for_the_next_answer(sim_amp, wall_clock):
    sim, a, plant = sim_amp
    a.set_gain(0.75)
    sim.delay_next_reply(0.45)               # after the 0.3 s timeout
    with pytest.raises(InstrumentTimeout):
        a.get_gain()
    wall_clock.sleep_until(wall_clock.now() + 0.3)    # the late GET_GAIN reply is in by now
    assert a.read_faults() == ()             # a stale reply would be a ProtocolError here
    assert a.get_gain() == 0.75


def test_amplifier_sim_over_temperature_fault(sim_amp):
    sim, a, plant = sim_amp
    a.enable()
    sim.inject_fault("over_temperature")
    assert plant.amp["enabled"] is False     # the fault forced standby
    with pytest.raises(InstrumentFault) as e:
        a.read_monitors()
    assert e.value.faults == ("over_temperature",)
    with pytest.raises(InstrumentFault, match="over_temperature"):
        a.enable()
    assert a.clear_faults() == ()
    a.enable()


def test_amplifier_sim_fault_during_stream_raises(sim_amp):
    sim, a, plant = sim_amp
    a.start_stream(1000)
    a.read_stream(5)
    sim.inject_fault("short_circuit")
    with pytest.raises(InstrumentFault, match="short_circuit"):
        a.read_stream(200)
    a.safe_off()


def test_amplifier_sim_interlock_set_and_reset(sim_amp):
    sim, a, plant = sim_amp
    a.enable()
    assert a.set_interlock() == ("interlock",)
    assert plant.amp["enabled"] is False
    assert a.clear_faults() == ("interlock",)  # stays while the interlock is set
    assert a.reset_interlock() == ()
    a.enable()
    assert plant.amp["enabled"] is True


def test_amplifier_sim_gain_out_of_range_is_nak(sim_amp):
    sim, a, plant = sim_amp
    with pytest.raises(ProtocolError, match="out of range"):
        a.set_gain(5.0)


# -- integration with the real plant ---------------------------------------------------------

def test_amplifier_sim_streams_the_real_plants_coil_current(real_plant, wall_clock):
    real_plant.set_generator(frequency_hz=225.0, vpp_v=6.0, offset_v=3.0, output_on=True)
    sim = SimAmplifier(real_plant, wall_clock, seed=2)
    with PtyPort(sim, name="amplifier") as port:
        a = Amplifier.open(port.path, wall_clock, timeout_s=0.3)
        a.set_gain(1.0)
        a.enable()
        assert real_plant.inputs.amp_enabled
        wall_clock.sleep_until(wall_clock.now() + 0.1)     # let the current build up
        a.start_stream(1000)
        a.read_stream(200)        # the first block, while t_start may still be refined
        b = a.read_stream(200)
        a.safe_off()
        a.transport.close()
    assert b.valid.all()
    # As with the fake plant: the stamp offset d that best matches the plant's own "i" must be
    # sub-millisecond (a one-sample slip is 1 ms); at 225 Hz a 20 µs grid resolves it.
    offsets = np.arange(-2e-3, 2e-3, 2e-5)
    sse = [np.sum((b.current_a - real_plant.samples(b.t_s + d)["i"]) ** 2) for d in offsets]
    d = offsets[int(np.argmin(sse))]
    assert abs(d) < 0.5e-3, d
    assert np.ptp(b.current_a) > 1.0          # the drive really reached the coil (≈ 4 A p-p)


class ScriptedClock:
    """Returns the given rig times from successive now() calls (a real clock's readings)."""
    virtual = False

    def __init__(self, times):
        self.times = list(times)

    def now(self):
        return self.times.pop(0)


def test_amplifier_stream_start_time_is_bounded_by_frame_arrivals():
    # t_send 0, a slow acknowledgement at 10 ms, frames 0..3 all read at 10.5 ms: frame 3 was
    # sampled at t_start + 3 ms <= 10.5 ms, so t_start lies in [0, 7.5 ms]; its middle is taken
    t = ScriptedTransport([(START_1K, START_1K_OK + b"".join(STREAM))])
    a = Amplifier(t, ScriptedClock([0.0, 0.010, 0.0105]))
    t0 = a.start_stream(1000, calibrate_s=0.004)
    assert a.t_start_bounds_s == pytest.approx((0.0, 0.0075), abs=1e-12)  # abs: float rounding
    assert t0 == pytest.approx(0.00375, abs=1e-12)
    b = a.read_stream(4)
    np.testing.assert_allclose(b.t_s, 0.00375 + np.arange(4) / 1000, rtol=0, atol=1e-12)


def test_amplifier_stream_start_time_on_a_virtual_clock_is_the_arrival_bound():
    # the same exchange on a virtual clock (--fast): it moves in whole steps and waits for the
    # instruments, so the arrival bound is exact there and a request may straddle a step; the
    # middle of [0, 7.5 ms] would be 3.75 ms off in the case the arrival bound is exact
    class VirtualScriptedClock(ScriptedClock):
        virtual = True

    t = ScriptedTransport([(START_1K, START_1K_OK + b"".join(STREAM))])
    a = Amplifier(t, VirtualScriptedClock([0.0, 0.010, 0.0105]))
    assert a.start_stream(1000, calibrate_s=0.004) == pytest.approx(0.0075, abs=1e-12)
    assert a.stamp_error_bound_s == pytest.approx(0.0075, abs=1e-12)     # all of [0, 7.5 ms]


def test_amplifier_monitor_block_as_acquisition_blocks():
    a, t = amp([(START_1K, START_1K_OK + STREAM[0] + STREAM[1] + STREAM[3])])
    a.start_stream(1000, calibrate_s=0.001)
    i_block, u_block = a.read_stream(4).as_blocks()
    assert (i_block.channel, i_block.units, u_block.channel, u_block.units) == ("i", "A", "U", "V")
    assert i_block.n_invalid == 1 and np.isnan(i_block.value[2])
    np.testing.assert_allclose(u_block.value[[0, 1, 3]], [0.0, 1.5, 4.5], atol=1e-12)


def test_amplifier_sim_stream_on_a_virtual_clock(fake_plant):
    """--fast mode: the rig clock is virtual, advanced in 1 ms steps by its owner (here a
    thread standing in for the SYNC master); the stream follows it, faster than real time."""
    import threading

    from drivers.clock import VirtualClock

    clock = VirtualClock()
    fake_plant.set_generator(frequency_hz=50.0, vpp_v=1.0, offset_v=0.0, output_on=True)
    sim = SimAmplifier(fake_plant, clock, current_noise_a=0.0)
    stop = threading.Event()

    def advance():
        while not stop.wait(2e-4):
            clock.advance_to(clock.now() + 1e-3)

    with PtyPort(sim, name="amplifier") as port:
        a = Amplifier.open(port.path, clock, timeout_s=0.5)
        a.enable()
        ticker = threading.Thread(target=advance, daemon=True)
        ticker.start()
        try:
            t0 = a.start_stream(1000)
            b = a.read_stream(300)
            a.stop_stream()
        finally:
            stop.set()
            ticker.join()
        a.transport.close()
    assert b.valid.all()
    # time on this clock is known to one 1 ms step at best; the bound finds the step exactly
    # when a frame is read within the step it was due, which 50 calibration frames give
    assert 0.0 <= t0 - sim._stream_t0 <= 1e-3 + 1e-12
    # no noise: the values differ from the truth at the stamps by half the 1 mA LSB plus the
    # stamp error times the largest slope (2·2π·50 A/s); 1e-9 absorbs float rounding
    truth = 2.0 * np.sin(2 * np.pi * 50.0 * b.t_s)
    bound = 0.5e-3 + 2 * 2 * np.pi * 50.0 * (t0 - sim._stream_t0) + 1e-9
    assert np.max(np.abs(b.current_a - truth)) <= bound


def test_amplifier_stream_start_time_refined_when_a_later_frame_proves_it_late():
    import struct

    from drivers.amplifier import STREAM_FMT

    t = ScriptedTransport([(START_1K, START_1K_OK + b"".join(STREAM))])
    # t_send 0, ack 10 ms, frames 0..3 read at 10.5 ms (t_start in [0, 7.5 ms] as above); frames
    # 4..7 then read at 11.0 ms: frame 7 sampled at t_start + 7 ms <= 11 ms, so t_start <= 4 ms
    a = Amplifier(t, ScriptedClock([0.0, 0.010, 0.0105, 0.0110]))
    assert a.start_stream(1000, calibrate_s=0.004) == pytest.approx(0.00375, abs=1e-12)
    b1 = a.read_stream(4)
    t._rx += b"".join(encode_frame(0x70, struct.pack(STREAM_FMT, k, 0, 0, 0)) for k in range(4, 8))
    b2 = a.read_stream(4)
    # the middle moves to 2 ms, but by at most half a period (0.5 ms) per block: 3.75 -> 3.25 ms
    # (abs = float rounding)
    assert a.t_start_bounds_s == pytest.approx((0.0, 0.004), abs=1e-12)
    np.testing.assert_allclose(b2.t_s, 0.00325 + np.arange(4, 8) / 1000, rtol=0, atol=1e-12)
    assert b2.t_s[0] - b1.t_s[-1] == pytest.approx(0.5e-3, abs=1e-12)   # still increasing
    assert a.t_start_corrections_s == pytest.approx(0.5e-3, abs=1e-12)


def test_amplifier_reply_in_the_stream_bounds_the_start_time_from_below():
    import struct

    from drivers.amplifier import STREAM_FMT

    def frame(k):
        return encode_frame(0x70, struct.pack(STREAM_FMT, k, 0, 0, 0))

    # t_start in [0, 7.5 ms] after the calibration (as above). READ_FAULT sent at 20 ms; its reply
    # comes after frame 16 and before frame 17, all read at 20.4 ms. Frame 17 was taken after the
    # request was sent: t_start + 17 ms > 20 ms, so t_start > 3 ms; its arrival: t_start <= 3.4 ms
    t = ScriptedTransport([(START_1K, START_1K_OK + b"".join(STREAM)),
                           (READ_FAULT, frame(16) + encode_frame(0xC0, b"\x00") + frame(17))])
    a = Amplifier(t, ScriptedClock([0.0, 0.010, 0.0105, 0.020, 0.0204]))
    a.start_stream(1000, calibrate_s=0.004)
    a.check_faults()
    assert a.t_start_bounds_s == pytest.approx((0.0, 0.0075), abs=1e-12)   # frame 17 not read yet
    b = a.read_stream(18)
    assert a.t_start_bounds_s == pytest.approx((0.003, 0.0034), abs=1e-12)
    np.testing.assert_array_equal(b.valid, [True] * 4 + [False] * 12 + [True] * 2)   # 4..15 lost
    # the middle is 3.2 ms: from 3.75 ms back by at most half a period per block, 3.25 ms
    np.testing.assert_allclose(b.t_s, 0.00325 + np.arange(18) / 1000, rtol=0, atol=1e-12)
    assert a.t_start_bounds_crossed == 0
