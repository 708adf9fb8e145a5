"""The simulated Promass's numbers on the wire: its constants and configuration registers (from the
E+H manual), values to and from registers, the frame CRC."""

from __future__ import annotations

import struct

from drivers.flowmeter.registers import crc16_modbus

FAULT_STATUS = 2  # "not OK" system condition ([A]: the real code depends on the fault)


DENSITY_KG_M3 = 850.0  # hydraulic oil


TEMPERATURE_C = 40.0


_CODE_4915 = {0: "0-1-2-3", 1: "3-2-1-0", 2: "2-3-0-1", 3: "1-0-3-2"}


# E+H's table (INSTRUMENTS.md §6, written here from the manual, not from the driver's codec): a
# FLOAT's bytes are numbered 3 (the most significant: sign and exponent) down to 0, and the option
# lists them in the order they go on the wire. A float64 (not an E+H type; the Siemens preset's
# totaliser) extends the same pattern over bytes 7..0 [A].
_SENT_8 = {
    "3-2-1-0": (7, 6, 5, 4, 3, 2, 1, 0),
    "1-0-3-2": (1, 0, 3, 2, 5, 4, 7, 6),
    "2-3-0-1": (6, 7, 4, 5, 2, 3, 0, 1),
    "0-1-2-3": (0, 1, 2, 3, 4, 5, 6, 7),
}


# the Promass's register numbers as its manual gives them (INSTRUMENTS.md §6): measured values,
# the configuration block, the scan list and its data area (two registers a slot)
PROMASS_NUMBERS = {
    "mass_flow": 2007,
    "volume_flow": 2009,
    "temperature": 2017,
    "totalizer": 2610,
    "status": 6859,
}


_CONFIG = {
    4910: "address",
    4912: "baud",
    4913: "mode",
    4914: "parity",
    4915: "byte_order",
    4916: "delay",
    4917: "delay",
    4918: "write_protect",
}


SCAN_LIST, SCAN_DATA, SCAN_SLOTS = 5001, 5051, 16


_BAUD_CODES = {0: 1200, 1: 2400, 2: 4800, 3: 9600, 4: 19200, 5: 38400, 6: 57600, 7: 115200}


_PARITY_CODES = {"E": 0, "O": 1, "N": 2}


#: the manual's timing (s): "direct access typically 25-50 ms, auto-scan buffer 3-5 ms"; reply
#: delay 10 ms (4916, factory). The reply leaves after the longer of the delay and the access [A]
MANUAL_DIRECT_ACCESS_S = (0.025, 0.050)


MANUAL_SCAN_ACCESS_S = (0.003, 0.005)


MANUAL_REPLY_DELAY_S = 0.010


FC23_MAX = 118  # E+H: FC 23 reads and writes at most 118 registers


def _with_crc(body: bytes) -> bytes:
    return body + crc16_modbus(body).to_bytes(2, "little")


def encode_value(value: float, nbytes: int, code: str) -> list[int]:
    """A float as registers in byte-order `code` (float32: nbytes 4, float64: 8): the bytes are
    sent in the order the code lists them, byte nbytes-1 being the value's most significant."""
    be = struct.pack(">f" if nbytes == 4 else ">d", value)
    sent = [int(c) for c in code.split("-")] if nbytes == 4 else _SENT_8[code]
    wire = bytes(be[nbytes - 1 - k] for k in sent)
    return [wire[i] << 8 | wire[i + 1] for i in range(0, nbytes, 2)]


def decode_value(regs: list[int], code: str) -> float:
    """Inverse of `encode_value` (the float written to 4916)."""
    wire = b"".join(r.to_bytes(2, "big") for r in regs)
    n = len(wire)
    sent = [int(c) for c in code.split("-")] if n == 4 else _SENT_8[code]
    be = bytearray(n)
    for pos, k in enumerate(sent):
        be[n - 1 - k] = wire[pos]
    return float(struct.unpack(">f" if n == 4 else ">d", bytes(be))[0])


def integer_register(value: int, code: str) -> int:
    """An INTEGER as its register: MSB first under 1-0-3-2 and 3-2-1-0 (the manual); the two
    other orders send the lower-numbered byte first, as in their first pair [I]. Its own inverse."""
    sent = [int(c) for c in code.split("-")]
    v = value & 0xFFFF
    return ((v & 0xFF) << 8 | v >> 8) if sent[0] < sent[1] else v
