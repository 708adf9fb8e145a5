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

import logging
import threading
import time
from collections.abc import Sequence

import can

from drivers.canopen.sim.socketcand_text import burst_bytes, frame_bytes
from drivers.canopen.sim.hub_port import _JOIN_S, Deliver, DeliverRaw, Port

log = logging.getLogger(__name__)

ARBITRATION_SLACK_S = 50e-6  # a timed frame this far past its slot counts as pending


def _checked_fields(msg: can.Message) -> tuple[bool, int, bool, bytes, int]:
    """(extended, arbitration id, remote, data, dlc) of a frame the hub can carry, or
    CanOperationError (the start of CanHub._carry)."""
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
    return ext, arb, rtr, data, dlc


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

    def attach(
        self,
        name: str,
        deliver: Deliver | None = None,
        *,
        inline: bool = False,
        first: bool = False,
        raw: DeliverRaw | None = None,
    ) -> Port:
        """A new port. With ``deliver(msg, sync_count)`` frames are handed to it in bus order from
        the port's own daemon thread; without, they queue for :meth:`Port.recv`.

        ``inline=True``: ``deliver`` is called in the sending thread, right after the frame is
        carried (outside the hub's lock) — a node that reacts to a frame the moment it is on the
        wire, as a CAN controller does, with no thread wake-up between; what it sends meanwhile
        is stamped a microsecond after that frame (real nodes answer within microseconds; the
        simulation's own delay in computing the answer is not the bus's). The simulated nodes
        attach so: on a busy machine a delivery thread's wake-up alone took up to 3 ms, past the
        next SYNC. Frames from different senders may then reach the port in another order than
        the hub's; each still carries its own SYNC count.

        ``first=True``: the port is handed each frame before the ports attached earlier (an
        inline listener that does not answer, such as the master's in-process bus: it sees a
        SYNC before the inline nodes' answers to it, which they send while it is delivered).
        ``raw(arb, data, stamp)``: an inline port's standard data frames, with no can.Message."""
        return self._attach(Port(self, name, deliver, inline, raw=raw), first)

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

    def _attach(self, port: Port, first: bool = False) -> Port:
        name = port.name
        with self._lock:
            if self._closed:
                raise can.CanOperationError(f"canhub {self.name!r} is closed")
            if any(p.name == name for p in self._ports):
                raise ValueError(f"canhub {self.name!r} already has a port named {name!r}")
            if first:
                self._ports.insert(0, port)
            else:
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
        ext, arb, rtr, data, dlc = _checked_fields(msg)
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
        self._deliver_inline(now, stamp, (arb, ext, rtr, dlc, data), count)
        return True

    def _deliver_inline(
        self, now: list[Port], stamp: float, fields: tuple[int, bool, bool, int, bytes], count: int
    ) -> None:
        """Hand a carried frame to the inline ports, in the carrying thread (the end of _carry)."""
        arb, ext, rtr, dlc, data = fields
        tls = self._answering
        outer = getattr(tls, "at", None)
        tls.at = stamp  # what the inline nodes send meanwhile is their answer
        try:
            for p in now:
                if p._closed:
                    continue
                p.delivered += 1
                try:
                    p._deliver_fields(arb, ext, rtr, dlc, data, stamp, count)
                except Exception:  # a faulty consumer must not stop the bus
                    log.exception("canhub %s: inline deliver of port %r failed", self.name, p.name)
        finally:
            tls.at = outer

    def _carry_burst(
        self, src: Port, frames: Sequence[tuple[int, bytes]], unless_sync_after: int | None
    ) -> bool:
        """Port.send_burst: as many `_carry` calls, with one hold of the lock and one queueing per
        wire port. A burst that would be held behind an overdue timed frame, or that holds a
        SYNC, is carried frame by frame instead (the same rules, frame by frame)."""
        sync_id = self.sync_cob_id
        has_sync = False
        for arb, data in frames:
            if not 0 <= arb <= 0x7FF or len(data) > 8:
                raise can.CanOperationError(f"bad frame: id {arb:#x}, {len(data)} data bytes")
            if arb == sync_id:
                has_sync = True
        if not frames:
            return True
        tls = self._answering
        with self._lock:
            if src._closed or src not in self._ports:
                raise can.CanOperationError(
                    f"port {src.name!r} is not attached to canhub {self.name!r}"
                )
            at = getattr(tls, "at", None)
            one_by_one = has_sync or (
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
                if at is not None:  # an inline node's answers: a microsecond apart, as in _carry
                    for _ in frames:
                        at += 1e-6
                        if at > last:
                            last = at
                        stamps.append(last)
                    tls.at = at
                else:
                    for _ in frames:
                        last = max(time.time(), last)
                        stamps.append(last)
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
        block: bytes | None = None

        def lines() -> list[bytes]:  # each frame's own text (a queue near its limit)
            return [frame_bytes(arb, False, st, data) for (arb, data), st in zip(frames, stamps)]

        for p in self._ports:
            if p is src or not p._listening:
                continue
            if p.wire:
                if block is None:  # the burst's text, made once for every client
                    block = burst_bytes(frames, stamps)
                p._put_burst(block, len(frames), lines)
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
                        p._deliver_fields(arb, False, False, len(data), data, st, count)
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
