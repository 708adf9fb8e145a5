"""A simulated CAN wire that anyone can join: in-process ports, a python-can bus, a socketcand server.

There is no vcan on the rig's development machines, and python-can's ``virtual`` interface does
not cross processes. This module gives one simulated bus with three ways in:

* :class:`CanHub` — the wire. A frame sent by one attached :class:`Port` is stamped with the hub's
  bus time (``time.time()``, host wall clock in seconds, as python-can's socketcan and socketcand
  interfaces give; forced non-decreasing so that a clock step back cannot reorder stamps) and
  queued to every *other* port. Every port sees the same total order (the bus order), because
  stamping and queueing happen under one hub lock. Queues are unbounded: a slow consumer shows as
  latency (``stats()`` reports the depth), never as loss. The hub counts SYNC frames (standard id
  ``sync_cob_id``); every delivered frame carries the SYNC count up to and including itself, and
  :meth:`Port.send` can refuse a reply whose SYNC window has closed (``unless_sync_after``).
* :class:`HubBus` — a ``can.BusABC`` over a port, for in-process python-can / canopen users.
* :class:`SocketcandServer` — a TCP server speaking the socketcand protocol (raw mode), so any
  process joins with ``can.Bus(interface="socketcand", channel=..., host=..., port=...)``.

The socketcand protocol (linux-can/socketcand, doc/protocol.md; behaviour checked in src/state_*.c)
-------------------------------------------------------------------------------------------------
ASCII over one TCP connection; every element is ``< ... >``. The server greets ``< hi >``; the
client opens a bus with ``< open NAME >`` (``< ok >``, or an error and the connection closes),
which puts it in BCM mode; ``< rawmode >`` (``< ok >``) switches to raw mode, where every frame
on the bus is sent to the client as ``< frame ID SEC.USEC DATA >`` (ID 3 upper-case hex digits
for an 11-bit id, 8 for a 29-bit id; DATA contiguous upper-case hex, two digits a byte) and the
client sends with ``< send ID LEN B0 B1 ... >`` (bytes unpadded hex with spaces; an 8-digit ID
means a 29-bit id). ``< echo >`` is answered with ``< echo >``. Unknown commands get
``< error unknown command >`` (socketcand's wording). Each socketcand client has its own raw
socket, so a client does not receive its own frames; here each client has its own hub port.

Implemented: the greeting, ``open`` (only the bus name given to the server; otherwise
``< error could not open bus >`` and the connection closes, as socketcand does), ``rawmode``,
``bcmmode`` (back to BCM mode: frames stop), ``echo`` in BCM and raw mode, ``send`` in BCM and raw
mode, and BCM mode's cyclic send jobs ``< add secs usecs id len data... >``, ``< update id len
data... >``, ``< delete id >`` (timed by this server's thread, see ``_CyclicJob``; socketcand hands
them to the kernel's broadcast manager: either way the rig's SYNC is timed off the rig's process).
Not implemented (answered ``< error unknown command >``): the BCM receive filters (``filter``,
``muxfilter``, ``subscribe``, ``unsubscribe``), control and ISO-TP modes, bit-timing and
control-mode configuration, the UDP discovery beacon, error frames.

Choices where the protocol document is silent (or where socketcand's source behaves oddly):

* Each reply is sent on its own, and no frame is sent before the ``< ok >`` of ``rawmode``:
  python-can's client reads the handshake with one ``recv(256)`` each and compares exactly.
  The client's port starts listening when ``< rawmode >`` is read, *before* the ack is sent
  (socketcand binds its raw socket just after acknowledging): so once a python-can client's
  constructor has returned, every frame any other port sends reaches it. Frames carried while
  the client was in BCM mode (after ``open``, before ``rawmode``) are not for it.
* After the ``rawmode`` ack, frames are held back ``handshake_gap`` seconds (default 0.05 s, not
  dropped: they stay queued) so that the first frame cannot land in the same ``recv(256)`` as the
  ``< ok >`` if the client is slow to read; that would make python-can's handshake fail.
  socketcand itself has this race.
* Timestamps: the hub's stamp, rounded to the microsecond, as ``SEC.USEC`` (six digits). A
  DLC-0 frame keeps an empty DATA field (``< frame 080 1.000000  >``, two spaces), exactly what
  socketcand prints and what python-can's parser (split on the first three spaces) needs.
* ``send`` parsing: ID of 1-3 hex digits is an 11-bit id (must be <= 7FF), 8 hex digits a 29-bit
  id (<= 1FFFFFFF), other lengths are refused; LEN is one decimal digit 0-8 (socketcand reads it
  with ``%hhu``; for 0-8 decimal and hex agree); each byte 1-2 hex digits, exactly LEN of them;
  hex in any case. A malformed ``send`` is ignored without a reply and logged, as socketcand does.
* Words are split on any whitespace (socketcand compares some commands byte-exactly); command
  words are lower case, as in socketcand.
* Garbage closes that client only: any non-whitespace byte outside ``< ... >``, non-ASCII bytes,
  or an element longer than 4096 characters without its ``>``. (socketcand skips garbage before a
  ``<`` in the same read but drops the connection when a read holds no ``<`` at all.)
* Remote (RTR) frames carried by the hub are not sent to socketcand clients (socketcand's raw mode
  leaves them as a TODO); error frames cannot be put on the hub.
* ``< error unknown command >`` is sent in every mode for unknown commands (socketcand's NO_BUS
  state follows it with a stray ``< ok >``; not copied).
"""

from __future__ import annotations

import itertools
import logging
from binascii import hexlify
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Self, TypedDict

import can

from drivers.core.threads import name_this_thread

log = logging.getLogger(__name__)

Deliver = Callable[[can.Message, int], None]
_JOIN_S = 0.5  # how long close() waits for each thread (s); they stop in ~ms
ARBITRATION_SLACK_S = 50e-6  # a timed frame this far past its slot counts as pending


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
    ) -> None:
        self.name = name
        self._hub = hub
        self._deliver = deliver
        self.inline = inline and deliver is not None
        self._cv = threading.Condition(threading.Lock())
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
        self._lines: list[bytes] = []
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
                self._cv.wait_for(lambda: self._lines or self._closed, timeout)
            if self._closed:
                return b"", 0
            lines, self._lines, self._line_bytes = self._lines, [], 0
            self.delivered += len(lines)
        return b"".join(lines), len(lines)

    @property
    def queued(self) -> int:
        """Frames waiting in this port's queue now."""
        return len(self._lines) if self.wire else len(self._q)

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

    def _put(self, item: tuple[can.Message, int]) -> None:
        """Called by the hub under its lock."""
        with self._cv:
            q = self._q
            q.append(item)
            self.queued_max = max(self.queued_max, len(q))
            self._cv.notify()

    def _put_lines(self, lines: Sequence[bytes]) -> None:
        """:meth:`_put_line` for several frames' text, in one hold of the port's lock."""
        with self._cv:
            n = self._line_bytes
            for line in lines:
                if n + len(line) > self.wire_limit_bytes:
                    self.dropped += 1
                    continue
                n += len(line)
                self._lines.append(line)
            self._line_bytes = n
            if n > self.queued_bytes_max:
                self.queued_bytes_max = n
            if len(self._lines) > self.queued_max:
                self.queued_max = len(self._lines)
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
                    self._lines, self._line_bytes = [], 0

    def _stop(self) -> None:
        with self._cv:
            self._closed = True
            self._q.clear()
            self._lines, self._line_bytes = [], 0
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


class CanHub:
    """An in-process simulated CAN wire (classic CAN). Thread-safe."""

    def __init__(self, *, sync_cob_id: int = 0x80, name: str = "meha") -> None:
        self.name = name
        self.sync_cob_id = sync_cob_id
        # per thread: the bus time of the frame an inline port is reacting to (its answers are
        # stamped a microsecond after it, whenever the simulation gets to carry them)
        self._answering = threading.local()
        self._lock = threading.Lock()
        self._ports: list[Port] = []
        self._frames = 0
        self._syncs = 0
        self._last_stamp = 0.0
        # arbitration against timed senders (see _CyclicJob): the wall time each one's next frame
        # is due, and the frames of other senders held back while one is overdue
        self._due: dict[int, float] = {}
        # (sender, frame, unless_sync_after, wall time it was handed in)
        self._held: list[tuple[Port, can.Message, int | None, float]] = []
        self.held_frames = 0
        self._closed = False

    def attach(self, name: str, deliver: Deliver | None = None, *, inline: bool = False) -> Port:
        """A new port. With ``deliver(msg, sync_count)`` frames are handed to it in bus order from
        the port's own daemon thread; without, they queue for :meth:`Port.recv`.

        ``inline=True``: ``deliver`` is called in the sending thread, right after the frame is
        carried (outside the hub's lock) — a node that reacts to a frame the moment it is on the
        wire, as a CAN controller does, with no thread wake-up between; what it sends meanwhile
        is stamped a microsecond after that frame (real nodes answer within microseconds; the
        simulation's own delay in computing the answer is not the bus's). The simulated nodes
        attach so: on a busy machine a delivery thread's wake-up alone took up to 3 ms, past the
        next SYNC. Frames from different senders may then reach the port in another order than
        the hub's; each still carries its own SYNC count."""
        return self._attach(Port(self, name, deliver, inline))

    def attach_wire(self, name: str, limit_bytes: int) -> Port:
        """A new port whose frames queue as socketcand ``< frame ... >`` text (each frame's text
        is made once, for every wire port), at most ``limit_bytes`` of it: a frame that would
        pass the limit is dropped for this port alone and counted (``Port.dropped``), so a
        reader that cannot keep up never holds up the bus or the other ports. Read with
        :meth:`Port.take_lines`. Remote frames are not queued (socketcand's raw mode does
        not send them)."""
        if limit_bytes < 1:
            raise ValueError(f"limit_bytes {limit_bytes}: at least 1")
        return self._attach(Port(self, name, None, wire_bytes=limit_bytes))

    def _attach(self, port: Port) -> Port:
        name = port.name
        with self._lock:
            if self._closed:
                raise can.CanOperationError(f"canhub {self.name!r} is closed")
            if any(p.name == name for p in self._ports):
                raise ValueError(f"canhub {self.name!r} already has a port named {name!r}")
            self._ports.append(port)
        if port._thread is not None:
            port._thread.start()
        return port

    @property
    def sync_count(self) -> int:
        """SYNC frames carried so far."""
        return self._syncs

    @property
    def frames(self) -> int:
        """Frames carried so far."""
        return self._frames

    def stats(self) -> dict[str, object]:
        """Frames and SYNCs carried; per attached port: sent, delivered, queued now, queued max
        (frames), dropped by window (replies refused by ``unless_sync_after``); a wire port also
        its frames dropped (queue full), bytes queued now and at most, and its limit."""
        with self._lock:
            ports = {
                p.name: {
                    "sent": p.sent,
                    "delivered": p.delivered,
                    "queued": p.queued,
                    "queued_max": p.queued_max,
                    "dropped_by_window": p.dropped_by_window,
                    **(
                        {
                            "dropped": p.dropped,
                            "queued_bytes": p.queued_bytes,
                            "queued_bytes_max": p.queued_bytes_max,
                            "queue_limit_bytes": p.wire_limit_bytes,
                        }
                        if p.wire
                        else {}
                    ),
                }
                for p in self._ports
            }
            return {
                "name": self.name,
                "frames": self._frames,
                "sync_count": self._syncs,
                "held_frames": self.held_frames,
                "ports": ports,
            }

    def close(self) -> None:
        """Detach every port and stop their threads (within ~0.5 s; idempotent)."""
        with self._lock:
            self._closed = True
            ports, self._ports = self._ports, []
        for p in ports:
            p._stop()
        deadline = time.monotonic() + _JOIN_S
        for p in ports:
            p._join(deadline)

    # -- internals
    def _set_due(self, key: int, wall_t: float | None) -> None:
        """A timed sender's next frame is due at wall_t (None: it has stopped). A frame held
        behind the timed frames goes out once every timed sender has carried its slots from
        before the frame was handed in (the slots a real bus would have sent first), even while
        a sender is still behind on later slots: a timed sender that stays late (a starved
        thread) must not hold the others' frames (heartbeats, SDO answers) for as long."""
        with self._lock:
            if wall_t is None:
                self._due.pop(key, None)
            else:
                self._due[key] = wall_t
            if not self._held:
                return
            first_due = min(self._due.values()) if self._due else float("inf")
            n = 0
            while n < len(self._held) and self._held[n][3] <= first_due + ARBITRATION_SLACK_S:
                n += 1
            if n == 0:
                return
            held, self._held = self._held[:n], self._held[n:]
        for src, msg, usa, _ in held:
            try:
                self._carry(src, msg, usa, released=True)
            except can.CanOperationError:  # its port has gone meanwhile
                pass

    def _detach(self, port: Port) -> None:
        with self._lock:
            if port in self._ports:
                self._ports.remove(port)

    def _carry(
        self,
        src: Port,
        msg: can.Message,
        unless_sync_after: int | None,
        at: float | None = None,
        released: bool = False,
    ) -> bool:
        ext = bool(msg.is_extended_id)
        arb = msg.arbitration_id
        rtr = bool(msg.is_remote_frame)
        data = bytes(msg.data or b"")
        dlc = msg.dlc
        if msg.is_fd or msg.is_error_frame:
            raise can.CanOperationError("canhub carries classic CAN data/remote frames only")
        if not 0 <= arb <= (0x1FFFFFFF if ext else 0x7FF):
            raise can.CanOperationError(
                f"arbitration id {arb:#x} out of range ({'29' if ext else '11'}-bit)"
            )
        if not 0 <= dlc <= 8 or len(data) > 8 or (not rtr and len(data) != dlc) or (rtr and data):
            raise can.CanOperationError(f"bad frame: dlc {dlc}, {len(data)} data bytes")
        is_sync = arb == self.sync_cob_id and not ext
        with self._lock:
            if src._closed or src not in self._ports:
                raise can.CanOperationError(
                    f"port {src.name!r} is not attached to canhub {self.name!r}"
                )
            now_wall = time.time()
            if (
                at is None
                and not released
                and self._due
                and getattr(self._answering, "at", None) is None
                and now_wall > min(self._due.values()) + ARBITRATION_SLACK_S
            ):
                # a timed frame (the SYNC, id 0x080) has been pending since its slot: on a bus
                # it wins arbitration over this one, which goes out after it (in the transmit
                # buffer meanwhile: accepted now, carried once the slots before it are: _set_due)
                self._held.append((src, msg, unless_sync_after, now_wall))
                self.held_frames += 1
                return True
            if unless_sync_after is not None and self._syncs > unless_sync_after:
                src.dropped_by_window += 1
                return False
            # bus order is carrying order: a stamp never goes back (a wall-clock step, or a timed
            # sender's frame carried after a later one)
            if at is None:
                at = getattr(self._answering, "at", None)
                if at is not None:  # an inline node answering a frame: within
                    at += 1e-6  # microseconds of it, as a CAN controller does
                    self._answering.at = at
            stamp = max(time.time() if at is None else at, self._last_stamp)
            self._last_stamp = stamp
            msg.timestamp = stamp
            self._frames += 1
            if is_sync:
                self._syncs += 1
            count = self._syncs
            src.sent += 1
            now: list[Port] = []
            line: bytes | None = None
            for p in self._ports:
                if p is not src and p._listening:
                    if p.wire:
                        if not rtr:
                            if line is None:  # the frame's text, made once for every client
                                line = frame_bytes(arb, ext, stamp, data)
                            p._put_line(line)
                        continue
                    if p.inline:
                        now.append(p)
                        continue
                    p._put(
                        (
                            can.Message(
                                timestamp=stamp,
                                arbitration_id=arb,
                                is_extended_id=ext,
                                is_remote_frame=rtr,
                                dlc=dlc,
                                data=data,
                                is_rx=True,
                                channel=self.name,
                                check=False,
                            ),
                            count,
                        )
                    )
        if not now:
            return True
        tls = self._answering
        outer = getattr(tls, "at", None)
        tls.at = stamp  # what the inline nodes send meanwhile is their answer
        try:
            for p in now:
                if p._closed:
                    continue
                p.delivered += 1
                try:
                    p._deliver(
                        can.Message(
                            timestamp=stamp,
                            arbitration_id=arb,  # type: ignore[misc]
                            is_extended_id=ext,
                            is_remote_frame=rtr,
                            dlc=dlc,
                            data=data,
                            is_rx=True,
                            channel=self.name,
                            check=False,
                        ),
                        count,
                    )
                except Exception:  # a faulty consumer must not stop the bus
                    log.exception("canhub %s: inline deliver of port %r failed", self.name, p.name)
        finally:
            tls.at = outer
        return True

    def _carry_burst(
        self, src: Port, frames: Sequence[tuple[int, bytes]], unless_sync_after: int | None
    ) -> bool:
        """Port.send_burst: as many `_carry` calls, with one hold of the lock and one queueing per
        wire port. A burst that would be held behind an overdue timed frame, or that holds a
        SYNC, is carried frame by frame instead (the same rules, frame by frame)."""
        for arb, data in frames:
            if not 0 <= arb <= 0x7FF or len(data) > 8:
                raise can.CanOperationError(f"bad frame: id {arb:#x}, {len(data)} data bytes")
        if not frames:
            return True
        tls = self._answering
        with self._lock:
            if src._closed or src not in self._ports:
                raise can.CanOperationError(
                    f"port {src.name!r} is not attached to canhub {self.name!r}"
                )
            at = getattr(tls, "at", None)
            one_by_one = any(arb == self.sync_cob_id for arb, _ in frames) or (
                at is None
                and self._due
                and time.time() > min(self._due.values()) + ARBITRATION_SLACK_S
            )
            if not one_by_one:
                if unless_sync_after is not None and self._syncs > unless_sync_after:
                    src.dropped_by_window += len(frames)
                    return False
                stamps = []
                last = self._last_stamp
                for _ in frames:
                    if at is not None:
                        at += 1e-6  # an inline node's answers: a microsecond apart, as in _carry
                    last = max(time.time() if at is None else at, last)
                    stamps.append(last)
                if at is not None:
                    tls.at = at
                self._last_stamp = last
                self._frames += len(frames)
                src.sent += len(frames)
                count = self._syncs
                now = self._queue_burst(src, frames, stamps, count)
        if one_by_one:
            ok = True
            for arb, data in frames:
                msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False, check=False)
                ok = self._carry(src, msg, unless_sync_after) and ok
            return ok
        if now:
            self._deliver_burst(now, frames, stamps, count)
        return True

    def _queue_burst(
        self, src: Port, frames: Sequence[tuple[int, bytes]], stamps: list[float], count: int
    ) -> list[Port]:
        """Under the lock: a burst's frames to every other listening port; the inline ones are
        returned (delivered after the lock, in the sending thread)."""
        now: list[Port] = []
        lines: list[bytes] | None = None
        for p in self._ports:
            if p is src or not p._listening:
                continue
            if p.wire:
                if lines is None:
                    lines = [
                        frame_bytes(arb, False, st, data) for (arb, data), st in zip(frames, stamps)
                    ]
                p._put_lines(lines)
            elif p.inline:
                now.append(p)
            else:
                for (arb, data), st in zip(frames, stamps):
                    p._put((self._message(arb, data, st), count))
        return now

    def _deliver_burst(
        self,
        ports: list[Port],
        frames: Sequence[tuple[int, bytes]],
        stamps: list[float],
        count: int,
    ) -> None:
        tls = self._answering
        outer = getattr(tls, "at", None)
        try:
            for (arb, data), st in zip(frames, stamps):
                tls.at = st  # what the inline nodes send meanwhile is their answer to it
                for p in ports:
                    if p._closed:
                        continue
                    p.delivered += 1
                    try:
                        p._deliver(self._message(arb, data, st), count)  # type: ignore[misc]
                    except Exception:  # a faulty consumer must not stop the bus
                        log.exception(
                            "canhub %s: inline deliver of port %r failed", self.name, p.name
                        )
        finally:
            tls.at = outer

    def _message(self, arb: int, data: bytes, stamp: float) -> can.Message:
        return can.Message(
            timestamp=stamp,
            arbitration_id=arb,
            is_extended_id=False,
            dlc=len(data),
            data=data,
            is_rx=True,
            channel=self.name,
            check=False,
        )


# ---------------------------------------------------------------------------------- python-can
_hubbus_ids = itertools.count(1)


class HubBus(can.BusABC):
    """A python-can bus on a :class:`CanHub` port (no echo of its own frames)."""

    def __init__(
        self,
        hub: CanHub,
        name: str | None = None,
        *,
        can_filters: can.typechecking.CanFilters | None = None,
        listen: bool = True,
        **kwargs: object,
    ) -> None:
        """listen=False: a bus that only sends (the rig's SYNC bus): the hub queues nothing for
        it (a listening port nobody reads holds every frame of the bus: ~110 MB a minute)."""
        self._port = hub.attach(name or f"hubbus-{next(_hubbus_ids)}")
        if not listen:
            self._port._set_listening(False)
        self.channel = hub.name
        self.channel_info = f"CanHub {hub.name!r}, in-process port {self._port.name!r}"
        super().__init__(channel=hub.name, can_filters=can_filters, **kwargs)

    @property
    def port(self) -> Port:
        """The hub port (e.g. for ``send(..., unless_sync_after=k)``)."""
        return self._port

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the hub (never blocks; ``timeout`` is ignored)."""
        self._port.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        got = self._port.recv(timeout)
        if got is None and self._port.closed:
            # BusABC.recv(None) would otherwise spin on a closed port (hub closed under the bus)
            raise can.CanOperationError(f"{self.channel_info}: port closed")
        return (None if got is None else got[0]), False

    def shutdown(self) -> None:
        """Stop periodic tasks and detach from the hub (idempotent)."""
        super().shutdown()
        self._port.close()


# ---------------------------------------------------------------------------------- socketcand
_MAX_ELEMENT = 4096  # longest "< ... >" accepted (characters)
_UNKNOWN = "< error unknown command >"
_HOLD = float("inf")  # _frames_from while the rawmode ack is being sent
_HEX = frozenset("0123456789abcdefABCDEF")
# Linux delays ACKs (up to ~40 ms) and python-can's client leaves Nagle on unless tcp_tune=True:
# its second small send then waits for the server's ACK. socketcand sets TCP_QUICKACK after every
# read for this; so do we (Linux only; the option is one-shot, so it is set again each time).
_QUICKACK: int | None = getattr(socket, "TCP_QUICKACK", None)


def frame_bytes(arb: int, extended: bool, stamp_s: float, data: bytes) -> bytes:
    """A frame as socketcand prints a received frame in raw mode (ASCII bytes)."""
    sec, usec = divmod(round(stamp_s * 1e6), 1_000_000)
    return (_EXT_LINE if extended else _STD_LINE) % (arb, sec, usec, hexlify(data).upper())


_STD_LINE = b"< frame %03X %d.%06d %s >"
_EXT_LINE = b"< frame %08X %d.%06d %s >"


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


class _CyclicJob:
    """A BCM-mode send job (``< add secs usecs can_id can_dlc data... >``): the frame sent every
    interval, as socketcand's kernel broadcast manager sends it.

    The kernel's hrtimer puts the frame on the wire at t0 + k T within microseconds; this
    simulation's timer is a Python thread in a busy process, whose wake-ups are measured 0.1 ms
    late in the median and 1-3 ms late at worst on a 2-core machine (benchmarks/acquisition.py
    prints the figures). So each frame is carried with its slot's time as its bus stamp (``at``),
    as the kernel would have sent it, and a thread woken past later slots carries their frames
    too, in order, each with its own slot's stamp (the simulated nodes answer each at once, see
    CanHub.attach(inline=True), and sample at its stamp): the late thread is the simulation's own
    latency, not the bus's. A stall of more than ``MAX_CATCH_UP_S`` skips the slots before it
    (counted: a simulation that far behind is not a bus to be trusted). How late the thread
    carried its frames is kept (``late_hist``) and reported by the server's ``stats()``.
    ``update`` changes the frame, not the timer; ``delete`` or the client's disconnect ends it.
    """

    MAX_CATCH_UP_S = 0.25
    EDGES_S = (0.0, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2)

    def __init__(self, port: Port, msg: can.Message, interval_s: float, name: str) -> None:
        self.port, self.msg, self.interval_s = port, msg, interval_s
        self.sent = self.skipped = 0
        self.late_hist = [0] * len(self.EDGES_S)  # carried late by [edge_i, edge_i+1) s
        self.late_max_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _carry(self, k: int, mono0: float, wall0: float) -> bool:
        T = self.interval_s
        late = time.monotonic() - (mono0 + k * T)
        self.late_max_s = max(self.late_max_s, late)
        i = 0
        while i + 1 < len(self.EDGES_S) and late >= self.EDGES_S[i + 1]:
            i += 1
        self.late_hist[i] += 1
        try:
            self.port.send(self.msg, at=wall0 + k * T)
        except can.CanOperationError:  # port detached: the client is gone
            return False
        self.sent += 1
        if T > 0 and not self._stop.is_set():  # (a stopped job's slot must not stay due)
            self.port._hub._set_due(id(self), wall0 + (k + 1) * T)
        return True

    def _run(self) -> None:
        name_this_thread("socketcand-job")
        try:
            self._timed()
        finally:  # however it ends (its client gone): nothing of it is pending any more
            self._stop.set()
            self.port._hub._set_due(id(self), None)

    def _timed(self) -> None:
        T = self.interval_s
        mono0, wall0 = time.monotonic(), time.time()
        k = 0
        while True:
            if not self._carry(k, mono0, wall0) or T <= 0:  # an interval of 0: sent once (BCM)
                return
            k += 1
            now = time.monotonic()
            if now - (mono0 + k * T) > self.MAX_CATCH_UP_S:  # a long stall: skip to now
                n = int((now - mono0) / T)
                self.skipped += n - k
                k = n
            while mono0 + k * T <= time.monotonic():  # slots passed meanwhile: carry them
                if not self._carry(k, mono0, wall0):
                    return
                k += 1
            if self._stop.wait(mono0 + k * T - time.monotonic()):
                return

    def stats(self) -> dict[str, object]:
        labels = [f">={e * 1e3:g} ms" for e in self.EDGES_S]
        return {
            "sent": self.sent,
            "skipped": self.skipped,
            "late_max_s": self.late_max_s,
            "carried_late": dict(zip(labels, self.late_hist)),
        }

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(_JOIN_S)
        self.port._hub._set_due(id(self), None)  # nothing pending any more: let go


TX_COALESCE_S = 0.005  # socketcand server: frames gathered this long per write (see _write_loop)
# each client's send queue: ~30,000 frames, ~4 s of the rig's ~7,000 frames/s, beyond what the
# kernel's socket buffers hold; a client further behind has frames dropped for it
CLIENT_QUEUE_BYTES = 1 << 20


class _Client:
    """One socketcand connection: a reader thread (commands) and, once a bus is open, a writer
    thread (frames from its hub port, batched)."""

    NO_BUS, BCM, RAW = "NO_BUS", "BCM", "RAW"

    def __init__(
        self, server: SocketcandServer, sock: socket.socket, peer: tuple[str, int]
    ) -> None:
        self.server = server
        self.sock = sock
        self.peer = peer
        self.name = f"socketcand:{peer[0]}:{peer[1]}"
        self.mode = self.NO_BUS
        self.port: Port | None = None
        self.malformed = 0
        self.jobs: dict[tuple[int, bool], _CyclicJob] = {}  # BCM send jobs by (id, extended)
        self._send_lock = threading.Lock()
        self._down = threading.Event()
        self._frames_from = _HOLD  # time.monotonic() before which frames are held back
        self._drop_logged = False
        self.reader = threading.Thread(target=self._read_loop, name=f"{self.name}-rx", daemon=True)
        self.writer: threading.Thread | None = None

    # -- lifecycle
    def start(self) -> None:
        self.reader.start()

    def shutdown(self) -> None:
        """Wake both threads (idempotent, any thread). The reader closes the socket on its way out."""
        if self._down.is_set():
            return
        self._down.set()
        for job in list(self.jobs.values()):  # socketcand: jobs end with their socket
            job.stop()
        if self.port is not None:
            self.port.close()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def join(self, deadline: float) -> None:
        if self.reader.is_alive() and self.reader is not threading.current_thread():
            self.reader.join(max(0.0, deadline - time.monotonic()))

    # -- output
    def _reply(self, text: str) -> bool:
        try:
            with self._send_lock:
                self.sock.sendall(text.encode("ascii"))
            return True
        except OSError:
            return False

    def _write_loop(self) -> None:
        """Send the port's queued frames, all of them in one ``sendall``, then let more gather.
        A client that reads slowly blocks only this thread: meanwhile the hub keeps queueing
        its frames, and drops them for it alone once its queue is full (``Port.dropped``)."""
        name_this_thread("socketcand-tx")
        port = self.port
        assert port is not None
        try:
            while not self._down.is_set():
                block, _ = port.take_lines(None)
                if not block:
                    break
                while (wait := self._frames_from - time.monotonic()) > 0:
                    if self._down.wait(min(wait, 0.005)):  # 5 ms polls only while the ack is sent
                        return
                with self._send_lock:
                    self.sock.sendall(block)
                if port.dropped and not self._drop_logged:
                    self._drop_logged = True
                    log.warning(
                        "%s: reads too slowly: its send queue (%d bytes) is full; frames are "
                        "dropped for it alone (counted)",
                        self.name,
                        port.wire_limit_bytes,
                    )
                # let a few SYNC periods' frames gather before the next write: one segment
                # of ~5 ms of frames instead of one per SYNC cuts the wake-ups on both sides
                # (a frame's stamp travels in its text, so it does not move)
                if self._down.wait(TX_COALESCE_S):
                    return
        except OSError:
            pass
        finally:
            self.shutdown()

    # -- input
    def _read_loop(self) -> None:
        name_this_thread("socketcand-rx")
        pending = ""
        try:
            if not self._reply("< hi >"):
                return
            while not self._down.is_set():
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                if _QUICKACK is not None:  # ack at once: the client's Nagle waits for it
                    self.sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
                try:
                    pending += chunk.decode("ascii")
                except UnicodeDecodeError:
                    log.warning("%s: non-ASCII bytes: closing the connection", self.name)
                    break
                pending, ok = self._consume(pending)
                if not ok:
                    break
        except OSError:
            pass
        finally:
            self.shutdown()
            if self.writer is not None and self.writer is not threading.current_thread():
                self.writer.join(_JOIN_S)
            try:
                self.sock.close()
            except OSError:
                pass
            self.server._forget(self)

    def stats(self) -> dict[str, object]:
        """This connection's frames: sent to it, dropped for it (its queue full), queued."""
        p = self.port
        if p is None:
            return {"mode": self.mode}
        return {
            "mode": self.mode,
            "frames_sent": p.delivered,
            "frames_dropped": p.dropped,
            "queued_bytes": p.queued_bytes,
            "queued_frames": p.queued,
            "queued_bytes_max": p.queued_bytes_max,
            "queue_limit_bytes": p.wire_limit_bytes,
            "frames_received": p.sent,
        }

    def _consume(self, pending: str) -> tuple[str, bool]:
        """Handle every complete element in ``pending``; the rest, and False to hang up."""
        while True:
            start = pending.find("<")
            head = pending if start < 0 else pending[:start]
            if head and not head.isspace():
                log.warning("%s: garbage %r: closing the connection", self.name, head[:40])
                return "", False
            if start < 0:
                return "", True
            stop = pending.find(">", start)
            if stop < 0:
                rest = pending[start:]
                if len(rest) > _MAX_ELEMENT:
                    log.warning("%s: element over %d characters: closing", self.name, _MAX_ELEMENT)
                    return "", False
                return rest, True
            element, pending = pending[start : stop + 1], pending[stop + 1 :]
            if not self._command(element):
                return "", False

    def _command(self, element: str) -> bool:
        """Execute one ``< ... >`` element; False to hang up."""
        tokens = element[1:-1].split()
        cmd = tokens[0] if tokens else ""
        if self.mode == self.NO_BUS:
            if cmd == "open" and len(tokens) == 2:
                return self._open(tokens[1])
            return self._reply(_UNKNOWN)
        if cmd == "send":
            msg = parse_send(tokens)
            if msg is None:
                self.malformed += 1
                log.warning("%s: malformed send command %r ignored", self.name, element)
                return True
            assert self.port is not None
            try:
                self.port.send(msg)
            except can.CanOperationError:  # hub closed or port detached
                return False
            return True
        if cmd == "echo" and len(tokens) == 1:
            return self._reply("< echo >")
        if cmd in ("add", "update", "delete") and self.mode == self.BCM:
            return self._job(cmd, tokens, element)
        if cmd == "rawmode" and len(tokens) == 1 and self.mode == self.BCM:
            assert self.port is not None
            self._frames_from = _HOLD  # queue from now on, send after the ack
            self.port._set_listening(True)
            self.mode = self.RAW
            if not self._reply("< ok >"):
                return False
            self._frames_from = time.monotonic() + self.server.handshake_gap
            return True
        if cmd == "bcmmode" and len(tokens) == 1 and self.mode == self.RAW:
            assert self.port is not None
            self.port._set_listening(False)
            self.mode = self.BCM
            return self._reply("< ok >")
        return self._reply(_UNKNOWN)

    def _job(self, cmd: str, tokens: list[str], element: str) -> bool:
        """BCM send jobs: ``< add S US ID LEN B... >``, ``< update ID LEN B... >``,
        ``< delete ID >``. No reply on success, as socketcand; a malformed one is logged and
        ignored (socketcand prints a syntax error and carries on)."""
        assert self.port is not None
        try:
            if cmd == "add":
                secs, usecs = int(tokens[1]), int(tokens[2])
                if secs < 0 or usecs < 0:
                    raise ValueError("negative interval")
                msg = parse_send(["send", *tokens[3:]])
                if msg is None:
                    raise ValueError("bad frame")
                key = (msg.arbitration_id, msg.is_extended_id)
                if key in self.jobs:
                    self.jobs.pop(key).stop()
                self.jobs[key] = _CyclicJob(
                    self.port, msg, secs + usecs * 1e-6, f"{self.name}-job-{msg.arbitration_id:X}"
                )
            elif cmd == "update":
                msg = parse_send(["send", *tokens[1:]])
                if msg is None:
                    raise ValueError("bad frame")
                job = self.jobs.get((msg.arbitration_id, msg.is_extended_id))
                if job is None:
                    raise ValueError("no such job")
                job.msg = msg
            else:
                if len(tokens) != 2 or len(tokens[1]) not in (1, 2, 3, 8):
                    raise ValueError("bad id")
                key = (int(tokens[1], 16), len(tokens[1]) == 8)
                job = self.jobs.pop(key, None)
                if job is None:
                    raise ValueError("no such job")
                job.stop()
        except (ValueError, IndexError) as e:
            self.malformed += 1
            log.warning("%s: %s command %r ignored (%s)", self.name, cmd, element, e)
        return True

    def _open(self, bus: str) -> bool:
        if bus != self.server.bus_name:
            log.info("%s: asked for unknown bus %r", self.name, bus)
            self._reply("< error could not open bus >")
            return False
        try:
            port = self.server.hub.attach_wire(self.name, self.server.client_queue_bytes)
        except (can.CanOperationError, ValueError):
            self._reply("< error could not open bus >")
            return False
        port._set_listening(False)  # BCM mode without subscriptions: no frames
        self.port = port
        self.mode = self.BCM
        if self._down.is_set():  # closed meanwhile
            port.close()
            return False
        self.writer = threading.Thread(target=self._write_loop, name=f"{self.name}-tx", daemon=True)
        self.writer.start()
        return self._reply("< ok >")


class SocketcandKwargs(TypedDict):
    """``can.Bus`` keyword arguments that join a :class:`SocketcandServer`."""

    interface: str
    channel: str
    host: str
    port: int


class SocketcandServer:
    """Serves a :class:`CanHub` over TCP in the socketcand protocol (raw mode); see the module
    docstring. Binds 127.0.0.1 unless told otherwise; ``port=0`` picks a free port (socketcand's
    own default is 29536). ``handshake_gap`` (s): how long frames are held after a client's
    ``rawmode`` ack, so that none shares a read with that ack. ``client_queue_bytes``: each
    client's send queue (frames as text, ~35 bytes each); a client that reads so slowly that
    its queue fills has frames dropped, for it alone, counted in ``stats()``."""

    def __init__(
        self,
        hub: CanHub,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        bus_name: str = "meha",
        handshake_gap: float = 0.05,
        client_queue_bytes: int = CLIENT_QUEUE_BYTES,
    ) -> None:
        if not 1 <= len(bus_name) <= 16 or any(c.isspace() or c in "<>" for c in bus_name):
            raise ValueError(f"bus name {bus_name!r}: 1-16 characters, no spaces or '<', '>'")
        self.hub = hub
        self.bus_name = bus_name
        self.handshake_gap = handshake_gap
        if client_queue_bytes < 64:
            raise ValueError(f"client_queue_bytes {client_queue_bytes}: at least 64 (one frame)")
        self.client_queue_bytes = int(client_queue_bytes)
        self.dropped_by_closed = 0  # frames dropped for clients that have disconnected since
        self._lock = threading.Lock()
        self._clients: set[_Client] = set()
        self._closed = False
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(16)
        except OSError:
            self._listener.close()
            raise
        self._wake_r, self._wake_w = socket.socketpair()
        addr = self._listener.getsockname()
        self._address: tuple[str, int] = (addr[0], addr[1])
        self._acceptor = threading.Thread(
            target=self._accept_loop, name=f"socketcand-{bus_name}-accept", daemon=True
        )
        self._acceptor.start()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        return self._address

    def stats(self) -> dict[str, object]:
        """Per client: frames sent to it and dropped for it (its send queue full), its queue;
        frames dropped for clients gone since; the BCM send jobs of every client (how late their
        thread carried each frame) and the hub's own counters."""
        with self._lock:
            clients = list(self._clients)
            dropped_by_closed = self.dropped_by_closed
        jobs = {
            f"{c.name} {cid:03X}": job.stats()
            for c in clients
            for (cid, _), job in list(c.jobs.items())
        }
        return {
            "clients": len(clients),
            "per_client": {c.name: c.stats() for c in clients},
            "frames_dropped_for_closed_clients": dropped_by_closed,
            "jobs": jobs,
            "hub": self.hub.stats(),
        }

    @property
    def client_count(self) -> int:
        """Connections open now."""
        with self._lock:
            return len(self._clients)

    def python_can_kwargs(self) -> SocketcandKwargs:
        """Keyword arguments for ``can.Bus(**...)`` (or ``canopen.Network().connect(**...)``)."""
        return {
            "interface": "socketcand",
            "channel": self.bus_name,
            "host": self._address[0],
            "port": self._address[1],
        }

    def close(self) -> None:
        """Stop listening and close every connection and its threads (idempotent, < ~0.5 s)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._acceptor.join(_JOIN_S)
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.shutdown()
        deadline = time.monotonic() + _JOIN_S
        for c in clients:
            c.join(deadline)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals
    def _accept_loop(self) -> None:
        name_this_thread("socketcand-acc")
        while True:
            try:
                ready, _, _ = select.select([self._listener, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                return
            try:
                sock, peer = self._listener.accept()
            except OSError:
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(self, sock, (peer[0], peer[1]))
            with self._lock:
                if self._closed:
                    sock.close()
                    return
                self._clients.add(client)
            client.start()

    def _forget(self, client: _Client) -> None:
        dropped = client.port.dropped if client.port is not None else 0
        with self._lock:
            self._clients.discard(client)
            self.dropped_by_closed += dropped
        if dropped:
            log.warning("%s: closed; %d frames were dropped for it", client.name, dropped)
