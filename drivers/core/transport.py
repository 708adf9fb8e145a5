"""Serial transports: what a serial driver needs, and a small factory to open one.

A driver is given a transport; it never opens ports itself. Anything with this shape works: a
pyserial `Serial` (a real port, a pty's slave path, or any pyserial URL such as
``socket://host:port``), or the scripted fake transport of the tests.
"""

from __future__ import annotations

from typing import Protocol

import serial


class Transport(Protocol):
    timeout: float | None

    def write(self, data: bytes) -> int | None: ...
    def read(self, size: int = 1) -> bytes: ...
    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


def open_serial(
    port: str, *, baudrate: int = 115200, timeout_s: float = 0.2, **kwargs
) -> serial.Serial:
    """Open a serial port by name or pyserial URL, with a read timeout (never blocking forever).

    pyserial's `read(n)` and `read_until()` apply `timeout` to the whole call, so every read a
    driver makes returns within `timeout_s`.
    """
    if timeout_s is None or timeout_s <= 0:
        raise ValueError("a serial transport needs a finite, positive read timeout")
    return serial.serial_for_url(
        port, baudrate=baudrate, timeout=timeout_s, write_timeout=timeout_s, **kwargs
    )


def drain(transport: Transport, max_bytes: int = 1 << 16) -> bytes:
    """After a timeout: read until the line has been quiet for one read timeout, and return what
    was discarded. A reply that arrives late (after the driver gave up on it) must not be taken
    as the answer to the next request; this closes that window for replies up to one timeout
    late. Bounded by `max_bytes`, so a talking instrument cannot keep it reading forever."""
    got = bytearray()
    while len(got) < max_bytes:
        chunk = transport.read(max(int(getattr(transport, "in_waiting", 0) or 0), 1))
        if not chunk:
            break
        got += chunk
    return bytes(got)
