"""The simulated meter's Modbus function codes as a part on their own (drivers/flowmeter/
sim_functions.py): given a MeterSettings, a register image and a lock, no meter and no pty; the
frames are made here by hand (the CRC written independently of the simulator)."""

from __future__ import annotations

import threading

from drivers.flowmeter.sim_functions import MeterSettings, ModbusFunctions

H = bytes.fromhex


def crc(frame: bytes) -> bytes:
    """CRC-16/MODBUS appended low byte first."""
    reg = 0xFFFF
    for byte in frame:
        reg ^= byte
        for _ in range(8):
            reg = (reg >> 1) ^ 0xA001 if reg & 1 else reg >> 1
    return frame + reg.to_bytes(2, "little")


def part(image: dict[int, int]) -> tuple[ModbusFunctions, MeterSettings, list[str]]:
    settings = MeterSettings(
        device_id=247,
        byte_order="1-0-3-2",
        baudrate=19200,
        parity="E",
        reply_delay_s=0.01,
        is_promass=True,
        pdu_offset=-1,  # E+H's register n at PDU n - 1
    )
    scans: list[str] = []
    fns = ModbusFunctions(
        settings, lambda: dict(image), threading.Lock(), lambda: scans.append("scan")
    )
    return fns, settings, scans


def test_a_write_changes_the_settings_it_was_given_and_is_counted():
    # register 4910 (the address) at PDU 4909; an INTEGER under 1-0-3-2 goes MSB first
    fns, settings, _ = part({4909: 247})
    request = crc(H("F7 06 13 2D 00 0C"))  # 0x132D = 4909: write 12
    assert fns.handle_frame(request) == request  # FC 06 echoes the request
    assert settings.device_id == 12
    assert (fns.requests, fns.writes, fns.write_requests) == (1, 1, 1)
    assert fns.handle_frame(crc(H("F7 03 13 2D 00 01"))) is None  # 247 is no longer ours
    assert fns.handle_frame(crc(H("0C 03 13 2D 00 01"))) == crc(H("0C 03 02 00 F7"))
    assert fns.requests == 2  # the frame to 247 was not addressed to us


def test_a_read_of_the_scan_buffer_is_reported_and_an_injected_exception_taken_once():
    # the scan data area: registers 5051.. at PDU 5050 (0x13BA)
    fns, _, scans = part({5050: 0x1234, 5051: 0x5678, 2008: 1})
    assert fns.handle_frame(crc(H("F7 03 13 BA 00 02"))) == crc(H("F7 03 04 12 34 56 78"))
    assert scans == ["scan"]
    assert fns.handle_frame(crc(H("F7 03 07 D8 00 01"))) == crc(H("F7 03 02 00 01"))
    assert scans == ["scan"]  # a direct access (PDU 2008) is not from the buffer
    fns.inject_exception(4, 1)
    assert fns.handle_frame(crc(H("F7 03 07 D8 00 01"))) == crc(H("F7 83 04"))
    assert fns.handle_frame(crc(H("F7 03 07 D8 00 01"))) == crc(H("F7 03 02 00 01"))
