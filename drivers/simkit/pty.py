"""A simulated serial instrument on a real pseudo-terminal.

`PtyPort(instrument)` opens an `os.openpty()` pair, puts the slave side in raw mode, and runs the
instrument on the master fd in a daemon thread. The driver opens `port.path` (the slave side)
with pyserial exactly as it would open /dev/ttyUSB0. The baud rate is ignored by a pty (no line
timing), so request/response takes ~100 µs.

The instrument is any object with

    receive(data: bytes) -> bytes          # bytes the host wrote; returns the reply (may be b"")
    tick() -> tuple[bytes, float | None]   # unsolicited output (e.g. a monitor stream) and the
                                           # number of seconds until it wants the next tick
                                           # (None: only when bytes arrive)

`tick` is optional; so is `attach(port)`, called once at start so that the instrument can
`port.send(data)` later from any thread (a delayed reply, the Modbus relay). Output is buffered and written non-blocking: if the host does not read, at most
`max_out_buffer` bytes are kept and the rest is dropped, as a UART's receiver would overrun —
the loss shows up in the driver (e.g. as a gap in a stream's sample counter), not as a hang.

`stop()` wakes the thread through a pipe, joins it and closes every fd; it takes well under 10 ms.
"""

from __future__ import annotations

import os
import select
import threading
import tty
from typing import Protocol


def call_later(delay_s: float, fn, args: tuple) -> None:
    """Call fn(*args) after delay_s in a daemon timer thread (for a simulator's late reply)."""
    timer = threading.Timer(delay_s, fn, args)
    timer.daemon = True
    timer.start()


class ReplyPort(Protocol):
    """Where a simulator sends what leaves later than its reply (`PtyPort.send`, a TCP server's)."""

    def send(self, data: bytes) -> None: ...


class SerialInstrument(Protocol):
    def receive(self, data: bytes) -> bytes: ...


class PtyPort:
    """A pty pair with `instrument` answering on the master side. Use as a context manager."""

    def __init__(
        self, instrument: SerialInstrument, *, name: str = "sim", max_out_buffer: int = 1 << 20
    ) -> None:
        self.instrument = instrument
        self.name = name
        self.max_out_buffer = max_out_buffer
        self.dropped_bytes = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._out = bytearray()
        self._lock = threading.Lock()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"pty-{name}", daemon=True)
        self.error: BaseException | None = None

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> "PtyPort":
        attach = getattr(self.instrument, "attach", None)
        if attach is not None:
            attach(self)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._stopping:
            return
        self._stopping = True
        self._wake()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "PtyPort":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- output -----------------------------------------------------------------------------
    def send(self, data: bytes) -> None:
        """Queue bytes for the host (thread-safe)."""
        if not data:
            return
        with self._lock:
            room = self.max_out_buffer - len(self._out)
            if len(data) > room:
                self.dropped_bytes += len(data) - max(room, 0)
                data = data[: max(room, 0)]
            self._out += data
        if threading.current_thread() is not self._thread:  # its own thread flushes anyway
            self._wake()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass

    def _flush(self) -> None:
        with self._lock:
            if not self._out:
                return
            try:
                n = os.write(self._master, self._out)
            except BlockingIOError:
                return
            del self._out[:n]

    # -- the instrument thread --------------------------------------------------------------
    def _run(self) -> None:
        tick = getattr(self.instrument, "tick", None)
        timeout: float | None = None
        try:
            while not self._stopping:
                wlist = [self._master] if self._out else []
                r, w, _ = select.select([self._master, self._wake_r], wlist, [], timeout)
                if self._stopping:
                    break
                if self._wake_r in r:
                    try:
                        while os.read(self._wake_r, 4096):
                            pass
                    except BlockingIOError:
                        pass
                if self._master in r:
                    try:
                        data = os.read(self._master, 65536)
                    except BlockingIOError:
                        data = b""
                    if data:
                        self.send(self.instrument.receive(data))
                if tick is not None:
                    out, timeout = tick()
                    self.send(out)
                self._flush()
        except BaseException as exc:  # noqa: BLE001 - kept for the test to inspect
            if not self._stopping:
                self.error = exc
