"""The simulated flow meter as a Modbus RTU slave (INSTRUMENTS.md §6–§7): against a plain pymodbus
client at the Promass factory settings, and against raw RTU frames written on the pty."""

from __future__ import annotations

import math
import struct
import time

import pytest
import serial
from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ModbusException

from drivers.core.clock import WallClock
from drivers.flowmeter.sim import SimFlowMeter

from tests.drivers.conftest import FakePlant

H = bytes.fromhex
QUIET_S = 0.15  # the simulator replies ~4 ms after a frame: 150 ms of silence is "no reply"


def crc(frame: bytes) -> bytes:
    """CRC-16/MODBUS appended low byte first (written here independently of the simulator)."""
    reg = 0xFFFF
    for byte in frame:
        reg ^= byte
        for _ in range(8):
            reg = (reg >> 1) ^ 0xA001 if reg & 1 else reg >> 1
    return frame + reg.to_bytes(2, "little")


@pytest.fixture
def sim():
    with SimFlowMeter(FakePlant(), WallClock(), seed=1, noise_lpm=0.0) as s:
        yield s
        assert s.error is None


@pytest.fixture
def line(sim):
    port = serial.Serial(sim.path, baudrate=19200, parity="E", timeout=0.01)
    yield port
    port.close()


def exchange(port: serial.Serial, frame: bytes, wait_s: float = QUIET_S) -> bytes:
    """Write one frame; return everything that arrives until the line is quiet for 30 ms
    (or nothing within `wait_s`)."""
    port.reset_input_buffer()
    port.write(frame)
    got = bytearray()
    deadline = time.monotonic() + wait_s
    last = None
    while time.monotonic() < deadline:
        chunk = port.read(256)
        if chunk:
            got += chunk
            last = time.monotonic()
        elif last is not None and time.monotonic() - last > 0.03:
            break
    return bytes(got)


def read_frame(unit: int, fc: int, start: int, qty: int) -> bytes:
    return crc(bytes((unit, fc)) + struct.pack(">HH", start, qty))


# -- a plain pymodbus master at the factory settings -----------------------------------------


@pytest.fixture
def client(sim):
    c = ModbusSerialClient(sim.path, baudrate=19200, parity="E", stopbits=1, timeout=0.3, retries=0)
    # A Linux pty has no parity: it drops PARENB, so the port opens once with parity E, but any
    # later re-configuration changes nothing and tcsetattr fails (EINVAL). pymodbus's connect()
    # re-configures at <= 19200 baud (inter_byte_timeout), so hand it the port opened with the
    # same settings instead (what a connect() would open, minus that second tcsetattr).
    c.socket = serial.serial_for_url(
        sim.path, baudrate=19200, parity="E", stopbits=1, bytesize=8, timeout=0.3, write_timeout=0.3
    )
    yield c
    c.close()


def test_pymodbus_client_reads_flow_in_1032_and_big_endian_is_wrong(client):
    rr = client.read_holding_registers(2008, count=2, device_id=247)  # E+H register 2009
    assert not rr.isError()
    wire = b"".join(r.to_bytes(2, "big") for r in rr.registers)
    # 1-0-3-2: wire B A D C -> A B C D
    value = struct.unpack(">f", bytes((wire[1], wire[0], wire[3], wire[2])))[0]
    assert value == pytest.approx(1.2, rel=1e-6)  # L/min, FakePlant
    wrong = struct.unpack(">f", wire)[0]
    assert wrong != pytest.approx(1.2, rel=0.1)


def test_pymodbus_client_fc03_and_fc04_identical(client):
    # (the totaliser 2609 grows between two reads: it is compared in the driver's tests)
    for start, qty in ((2006, 4), (2016, 2), (6858, 1), (4910, 9)):
        a = client.read_holding_registers(start, count=qty, device_id=247)
        b = client.read_input_registers(start, count=qty, device_id=247)
        assert not a.isError() and a.registers == b.registers
    status = client.read_holding_registers(6858, count=1, device_id=247).registers
    assert status == [1]
    config = client.read_holding_registers(4910, count=9, device_id=247).registers
    assert (
        config[0] == 247 and config[2] == 4 and config[4] == 0 and config[5] == 3
    )  # 19200 8E1 1-0-3-2


def test_pymodbus_client_other_unit_id_times_out(client):
    with pytest.raises(ModbusException):
        client.read_holding_registers(6858, count=1, device_id=1)
    assert client.read_holding_registers(6858, count=1, device_id=247).registers == [1]


def test_sensor_fault_nan_and_status(client, sim):
    sim.set_sensor_fault(True)
    regs = client.read_holding_registers(2008, count=2, device_id=247).registers
    wire = b"".join(r.to_bytes(2, "big") for r in regs)
    assert math.isnan(struct.unpack(">f", bytes((wire[1], wire[0], wire[3], wire[2])))[0])
    assert client.read_holding_registers(6858, count=1, device_id=247).registers != [1]
    sim.set_sensor_fault(False)
    assert client.read_holding_registers(6858, count=1, device_id=247).registers == [1]


def test_4915_changes_the_encoding_live_and_writes_are_counted(client, sim):
    assert sim.writes == 0
    assert not client.write_register(4915, 0, device_id=247).isError()  # 0-1-2-3
    regs = client.read_holding_registers(2008, count=2, device_id=247).registers
    wire = b"".join(r.to_bytes(2, "big") for r in regs)
    assert struct.unpack(">f", wire)[0] == pytest.approx(1.2, rel=1e-6)
    assert sim.writes == 1
    rr = client.write_register(4918, 1, device_id=247)  # read-only
    assert rr.isError() and rr.exception_code == 2 and sim.writes == 1


# -- raw RTU frames ------------------------------------------------------------------------


def test_raw_read_answered_with_the_right_frame(line):
    r = exchange(line, read_frame(247, 3, 6858, 1))
    assert r == crc(H("F7 03 02 00 01"))


def test_other_unit_id_is_silent(line, sim):
    assert exchange(line, read_frame(1, 3, 6858, 1)) == b""
    assert exchange(line, read_frame(246, 3, 6858, 1)) == b""
    assert exchange(line, read_frame(247, 3, 6858, 1)) != b""


def test_broadcast_read_is_silent_and_broadcast_write_is_executed_silently(line, sim):
    assert exchange(line, read_frame(0, 3, 6858, 1)) == b""
    assert exchange(line, crc(H("00 06 13 33 00 00"))) == b""  # 4915 := 0
    assert sim.writes == 1 and sim.byte_order == "0-1-2-3"


@pytest.mark.parametrize("qty", [0, 126, 0xFFFF])
def test_quantity_outside_1_to_125_is_exception_03(line, qty):
    assert exchange(line, read_frame(247, 3, 2008, qty)) == crc(H("F7 83 03"))
    assert exchange(line, read_frame(247, 4, 2008, qty)) == crc(H("F7 84 03"))


def test_exception_check_order(line, sim):
    # quantity is checked before the address: 126 registers at a missing address -> 03, not 02
    assert exchange(line, read_frame(247, 3, 0, 126)) == crc(H("F7 83 03"))
    assert exchange(line, read_frame(247, 3, 0, 2)) == crc(H("F7 83 02"))
    assert exchange(line, read_frame(247, 3, 2609, 3)) == crc(H("F7 83 02"))  # runs past the end
    # a processing failure comes last: it does not pre-empt 03/02
    sim.inject_exception(4)
    assert exchange(line, read_frame(247, 3, 0, 2)) == crc(H("F7 83 02"))
    assert exchange(line, read_frame(247, 3, 6858, 1)) == crc(H("F7 83 04"))
    assert exchange(line, read_frame(247, 3, 6858, 1)) == crc(H("F7 03 02 00 01"))


def test_unknown_function_is_01_and_the_next_request_is_answered(line):
    assert exchange(line, crc(H("F7 41 00 00 00 01"))) == crc(H("F7 C1 01"))
    assert exchange(line, crc(H("F7 2B 0E 01 00"))) == crc(H("F7 AB 01"))
    assert exchange(line, read_frame(247, 3, 6858, 1)) == crc(H("F7 03 02 00 01"))


def test_bad_crc_is_silent_and_the_next_request_is_answered(line):
    good = read_frame(247, 3, 6858, 1)
    assert exchange(line, good[:-1] + bytes((good[-1] ^ 0x40,))) == b""
    assert exchange(line, good) == crc(H("F7 03 02 00 01"))


def test_fc16_quantity_limit_and_counted_write(line, sim):
    assert exchange(line, crc(H("F7 10 13 33 00 00 00"))) == crc(H("F7 90 03"))
    ok = exchange(line, crc(H("F7 10 13 33 00 01 02 00 02")))  # 4915 := 2
    assert ok == crc(H("F7 10 13 33 00 01")) and sim.byte_order == "2-3-0-1" and sim.writes == 1
    assert exchange(line, crc(H("F7 10 07 D8 00 01 02 00 00"))) == crc(
        H("F7 90 02")
    )  # measured value


def test_frame_broken_by_an_inter_character_gap_is_dropped():
    # at 1200 baud t1.5 = 13.75 ms and t3.5 = 32 ms: a 20 ms pause inside a frame aborts it
    with SimFlowMeter(FakePlant(), WallClock(), baudrate=1200, strict_gaps=True) as s:
        port = serial.Serial(s.path, timeout=0.01)
        frame = read_frame(247, 3, 6858, 1)
        port.write(frame[:4])
        time.sleep(0.02)
        port.write(frame[4:])
        assert exchange(port, b"", wait_s=0.2) == b""
        assert exchange(port, frame, wait_s=0.3) == crc(H("F7 03 02 00 01"))
        port.close()


def test_reply_delay_is_respected(line, sim):
    sim.reply_delay_s = 0.03
    t0 = time.monotonic()
    line.write(read_frame(247, 3, 6858, 1))
    first = b""
    while not first and time.monotonic() - t0 < 0.5:
        first = line.read(1)  # the port's 10 ms timeout (not re-set: see above)
    dt = time.monotonic() - t0
    assert first == b"\xf7" and dt >= 0.03
