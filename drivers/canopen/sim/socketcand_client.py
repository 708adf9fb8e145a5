"""One socketcand client connection of the simulated bus: its reader (commands), its writer
(frames) and its BCM send jobs."""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import TYPE_CHECKING

import can

from drivers.canopen.sim.hub_port import _JOIN_S, Port
from drivers.canopen.sim.socketcand_text import _HOLD, _MAX_ELEMENT, _UNKNOWN, parse_send
from drivers.core.threads import name_this_thread

if TYPE_CHECKING:
    from drivers.canopen.sim.socketcand import SocketcandServer

log = logging.getLogger(__name__)


# Linux delays ACKs (up to ~40 ms) and python-can's client leaves Nagle on unless tcp_tune=True:
# its second small send then waits for the server's ACK. socketcand sets TCP_QUICKACK after every
# read for this; so do we (Linux only; the option is one-shot, so it is set again each time).
_QUICKACK: int | None = getattr(socket, "TCP_QUICKACK", None)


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

    ``batch_s`` (the server's ``job_batch_s``): a job faster than that wakes once per ``batch_s``
    and carries the slots passed since, each as above (its slot's stamp, in order, the hub's
    arbitration against its slots unchanged: ``_set_due`` after each): what a late wake-up does,
    on purpose. The server's writer sends a client's frames in segments of ``TX_COALESCE_S``
    anyway, so a client sees the same stamps in the same segments; the bench's process saves a
    thread wake-up per slot (~40 us of CPU each on this machine: 0.04 of a core at 1 kHz).
    """

    MAX_CATCH_UP_S = 0.25
    EDGES_S = (0.0, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2)

    def __init__(
        self, port: Port, msg: can.Message, interval_s: float, name: str, batch_s: float = 0.0
    ) -> None:
        self.port, self.msg, self.interval_s = port, msg, interval_s
        # slots per wake-up: 1 unless the interval is shorter than the batch
        self.per_wake = max(1, int(batch_s / interval_s + 1e-9)) if interval_s > 0 else 1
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
            # wake at the last slot of the next batch (slot k itself when a batch is one slot)
            if self._stop.wait(mono0 + (k + self.per_wake - 1) * T - time.monotonic()):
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
                    self.port,
                    msg,
                    secs + usecs * 1e-6,
                    f"{self.name}-job-{msg.arbitration_id:X}",
                    self.server.job_batch_s,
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
