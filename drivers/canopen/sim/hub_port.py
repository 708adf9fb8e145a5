"""One attachment to the simulated CAN hub: a port's queue, its delivery thread or inline delivery,
its counters."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import can

from drivers.core.threads import name_this_thread

if TYPE_CHECKING:
    from drivers.canopen.sim.hub import CanHub

log = logging.getLogger(__name__)

Deliver = Callable[[can.Message, int], None]
#: an inline port's delivery without a can.Message: (arbitration id, data, bus stamp) of a data
#: frame (extended and remote frames go to its Deliver)
DeliverRaw = Callable[[int, bytes, float], None]
_JOIN_S = 0.5  # how long close() waits for each thread (s); they stop in ~ms


# ---------------------------------------------------------------------------------------- hub
class Port:
    """One node's attachment to a :class:`CanHub`. Create with :meth:`CanHub.attach`."""

    def __init__(
        self,
        hub: CanHub,
        name: str,
        deliver: Deliver | None,
        inline: bool = False,
        wire_bytes: int | None = None,
        raw: DeliverRaw | None = None,
    ) -> None:
        self.name = name
        self._hub = hub
        self._deliver = deliver
        self.inline = inline and deliver is not None
        #: an inline port's standard data frames, without a can.Message (its user may switch it
        #: off: None, e.g. when it is given filters)
        self.raw = raw if self.inline else None
        self._mutex = threading.Lock()  # the condition's lock, held bare on the wire-text path
        self._cv = threading.Condition(self._mutex)
        self._text_waiters = 0  # threads waiting in take_lines (nobody: no notify to make)
        self._q: deque[tuple[can.Message, int]] = deque()
        self._closed = False
        self._listening = True  # False: the hub skips this port (socketcand BCM mode)
        self.sent = 0  # frames this port put on the wire
        self.dropped_by_window = 0  # replies refused by unless_sync_after
        self.delivered = 0  # frames handed to the consumer (callback or recv)
        self.queued_max = 0  # high-water mark of the queue (frames)
        # a wire port (CanHub.attach_wire): frames queue as socketcand text, bounded in bytes
        self.wire = wire_bytes is not None
        self.wire_limit_bytes = int(wire_bytes or 0)
        self._lines: list[bytes] = []  # one frame's text each, or a burst's (several frames)
        self._line_frames = 0  # frames in _lines
        self._line_bytes = 0  # bytes in _lines
        self.queued_bytes_max = 0  # high-water mark of the wire queue (bytes)
        self.dropped = 0  # frames dropped for this port alone: its wire queue was full
        self._thread: threading.Thread | None = None
        if deliver is not None and not self.inline:
            self._thread = threading.Thread(
                target=self._run, name=f"canhub-{hub.name}-{name}", daemon=True
            )

    # -- sending
    def send(
        self, msg: can.Message, *, unless_sync_after: int | None = None, at: float | None = None
    ) -> bool:
        """Put ``msg`` on the wire (stamps ``msg.timestamp``, s). False if ``unless_sync_after``
        is given and a later SYNC is already on the hub (the frame is then not sent).
        ``at``: the bus time (host wall clock, s) the frame went out, for a sender timed by a
        clock of its own (a cyclic job: see ``_CyclicJob``); never earlier than the frame
        before it on the bus."""
        return self._hub._carry(self, msg, unless_sync_after, at)

    def send_burst(
        self, frames: Sequence[tuple[int, bytes]], *, unless_sync_after: int | None = None
    ) -> bool:
        """Put several 11-bit data frames ``(arbitration id, data)`` on the wire back to back,
        in order, as :meth:`send` would one after the other, in one hold of the hub's lock (the
        simulated nodes' answers to one SYNC): all or none, False if ``unless_sync_after`` is
        given and a later SYNC is already on the hub."""
        return self._hub._carry_burst(self, frames, unless_sync_after)

    # -- receiving (ports without a callback)
    def recv(self, timeout: float | None) -> tuple[can.Message, int] | None:
        """Next frame from the other ports and the hub's SYNC count at it; None on timeout (s)
        or once the port is closed. ``timeout=None`` waits until a frame comes or the port closes."""
        self._no_callback()
        with self._cv:
            if not self._q and not self._closed:
                self._cv.wait_for(lambda: self._q or self._closed, timeout)
            if self._closed or not self._q:
                return None
            self.delivered += 1
            return self._q.popleft()

    def recv_batch(self, timeout: float | None) -> list[tuple[can.Message, int]]:
        """Every queued frame at once (after waiting up to ``timeout`` s for the first); an empty
        list on timeout or once the port is closed."""
        self._no_callback()
        with self._cv:
            if not self._q and not self._closed:
                self._cv.wait_for(lambda: self._q or self._closed, timeout)
            if self._closed:
                return []
            out = list(self._q)
            self._q.clear()
            self.delivered += len(out)
            return out

    def take_lines(self, timeout: float | None) -> tuple[bytes, int]:
        """A wire port's queued frames as one block of socketcand text and their number (after
        waiting up to ``timeout`` s for the first); ``(b"", 0)`` on timeout or once closed."""
        with self._cv:
            if not self._lines and not self._closed:
                self._text_waiters += 1
                try:
                    self._cv.wait_for(lambda: self._lines or self._closed, timeout)
                finally:
                    self._text_waiters -= 1
            if self._closed:
                return b"", 0
            lines, self._lines, self._line_bytes = self._lines, [], 0
            n, self._line_frames = self._line_frames, 0
            self.delivered += n
        return b"".join(lines), n

    @property
    def queued(self) -> int:
        """Frames waiting in this port's queue now."""
        return self._line_frames if self.wire else len(self._q)

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting in a wire port's queue now."""
        return self._line_bytes

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Detach from the hub and stop the delivery thread (idempotent)."""
        self._hub._detach(self)
        self._stop()
        self._join(time.monotonic() + _JOIN_S)

    # -- internals
    def _no_callback(self) -> None:
        if self._deliver is not None:
            raise RuntimeError(f"port {self.name!r} delivers by callback; recv() is not for it")
        if self.wire:
            raise RuntimeError(f"port {self.name!r} queues text; take_lines() reads it")

    def _deliver_fields(
        self, arb: int, ext: bool, rtr: bool, dlc: int, data: bytes, stamp: float, count: int
    ) -> None:
        """An inline port's delivery, in the hub's sending thread (`inline` means a callback): a
        standard data frame to `raw` if it has one, else a can.Message to its callback."""
        raw = self.raw
        if raw is not None and not (ext or rtr):
            raw(arb, data, stamp)
            return
        deliver = self._deliver
        assert deliver is not None, self.name
        deliver(
            can.Message(
                timestamp=stamp,
                arbitration_id=arb,
                is_extended_id=ext,
                is_remote_frame=rtr,
                dlc=dlc,
                data=data,
                is_rx=True,
                channel=self._hub.name,
                check=False,
            ),
            count,
        )

    def _put(self, item: tuple[can.Message, int]) -> None:
        """Called by the hub under its lock."""
        with self._cv:
            q = self._q
            q.append(item)
            self.queued_max = max(self.queued_max, len(q))
            self._cv.notify()

    def _put_lines(self, lines: Sequence[bytes]) -> None:
        """:meth:`_put_line` for several frames' text, in one hold of the port's lock."""
        with self._mutex:
            n = self._line_bytes
            k = self._line_frames
            for line in lines:
                if n + len(line) > self.wire_limit_bytes:
                    self.dropped += 1
                    continue
                n += len(line)
                k += 1
                self._lines.append(line)
            self._queued(n, k)

    def _put_burst(self, block: bytes, frames: int, lines: Callable[[], Sequence[bytes]]) -> None:
        """A burst's text (`frames` frames' :meth:`_put_line` text back to back) queued as one
        block if all of it fits under the limit; else :meth:`_put_lines` of its `lines()`, frame
        by frame (those that fit). Called by the hub under its lock."""
        with self._mutex:
            n = self._line_bytes + len(block)
            if n <= self.wire_limit_bytes:
                self._lines.append(block)
                self._queued(n, self._line_frames + frames)
                return
        self._put_lines(lines())

    def _queued(self, n_bytes: int, n_frames: int) -> None:
        """Under the port's lock: the wire queue now holds `n_bytes` bytes of `n_frames` frames."""
        self._line_bytes = n_bytes
        self._line_frames = n_frames
        if n_bytes > self.queued_bytes_max:
            self.queued_bytes_max = n_bytes
        if n_frames > self.queued_max:
            self.queued_max = n_frames
        if self._text_waiters:
            self._cv.notify()

    def _put_line(self, line: bytes) -> None:
        """Called by the hub under its lock: queue a frame's text, or drop it for this port
        alone if the queue would pass its limit (the writer is behind: a slow reader)."""
        self._put_lines((line,))

    def _set_listening(self, on: bool) -> None:
        """Start or stop receiving frames; stopping also empties the queue."""
        with self._hub._lock:
            self._listening = on
            if not on:
                with self._cv:
                    self._q.clear()
                    self._lines, self._line_bytes, self._line_frames = [], 0, 0

    def _stop(self) -> None:
        with self._cv:
            self._closed = True
            self._q.clear()
            self._lines, self._line_bytes, self._line_frames = [], 0, 0
            self._cv.notify_all()

    def _join(self, deadline: float) -> None:
        t = self._thread
        if t is not None and t.is_alive() and t is not threading.current_thread():
            t.join(max(0.0, deadline - time.monotonic()))

    def _run(self) -> None:
        name_this_thread("canhub-deliver")
        deliver = self._deliver
        assert deliver is not None
        cv, q = self._cv, self._q
        while True:
            with cv:
                while not q and not self._closed:
                    cv.wait()
                if self._closed:
                    return
                msg, count = q.popleft()
                self.delivered += 1
            try:
                deliver(msg, count)
            except Exception:  # a faulty consumer must not stop delivery
                log.exception(
                    "canhub %s: deliver callback of port %r failed", self._hub.name, self.name
                )
