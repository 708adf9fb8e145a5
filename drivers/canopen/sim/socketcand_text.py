"""The socketcand protocol's frame text (raw mode): a frame as the server prints it, a send command
parsed."""

from __future__ import annotations

from binascii import hexlify
from collections.abc import Sequence

import can

# ---------------------------------------------------------------------------------- socketcand
_MAX_ELEMENT = 4096  # longest "< ... >" accepted (characters)


_UNKNOWN = "< error unknown command >"


_HOLD = float("inf")  # _frames_from while the rawmode ack is being sent


_HEX = frozenset("0123456789abcdefABCDEF")


def frame_bytes(arb: int, extended: bool, stamp_s: float, data: bytes) -> bytes:
    """A frame as socketcand prints a received frame in raw mode (ASCII bytes)."""
    sec, usec = divmod(round(stamp_s * 1e6), 1_000_000)
    return (_EXT_LINE if extended else _STD_LINE) % (arb, sec, usec, hexlify(data).upper())


_STD_LINE = b"< frame %03X %d.%06d %s >"


_EXT_LINE = b"< frame %08X %d.%06d %s >"


_STD_LINES: dict[int, bytes] = {}  # n -> _STD_LINE n times (burst_bytes' format)


def burst_bytes(frames: Sequence[tuple[int, bytes]], stamps: Sequence[float]) -> bytes:
    """Several 11-bit data frames ``(arbitration id, data)`` with their stamps as socketcand
    prints them: each one's :func:`frame_bytes`, back to back, made in one formatting."""
    args: list[int | bytes] = []
    for (arb, data), stamp_s in zip(frames, stamps, strict=True):
        sec, usec = divmod(round(stamp_s * 1e6), 1_000_000)
        args += (arb, sec, usec, hexlify(data).upper())
    n = len(stamps)
    fmt = _STD_LINES.get(n)
    if fmt is None:
        fmt = _STD_LINES.setdefault(n, _STD_LINE * n)
    return fmt % tuple(args)


def frame_line(msg: can.Message) -> str:
    """``msg`` as socketcand prints a received frame in raw mode."""
    data = bytes(msg.data[: msg.dlc])
    return frame_bytes(msg.arbitration_id, bool(msg.is_extended_id), msg.timestamp, data).decode()


def parse_send(tokens: list[str]) -> can.Message | None:
    """The frame of a ``< send ID LEN B0 ... >`` command split in words, or None if malformed."""
    if len(tokens) < 3:
        return None
    ident, length, body = tokens[1], tokens[2], tokens[3:]
    if not ident or not set(ident) <= _HEX or len(ident) not in (1, 2, 3, 8):
        return None
    arb, ext = int(ident, 16), len(ident) == 8
    if arb > (0x1FFFFFFF if ext else 0x7FF):
        return None
    if len(length) != 1 or not "0" <= length <= "8" or len(body) != int(length):
        return None
    if any(not 1 <= len(b) <= 2 or not set(b) <= _HEX for b in body):
        return None
    return can.Message(
        arbitration_id=arb, is_extended_id=ext, data=bytes(int(b, 16) for b in body), check=False
    )
