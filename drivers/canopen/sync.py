"""The SYNC producer (the rig clock on the bus): the thread or socketcand BCM timer, the record of
SYNCs sent, the time base."""

from __future__ import annotations

import math
import threading
import time
from typing import TYPE_CHECKING, Callable, Iterable, Protocol

import can
import numpy as np

from drivers.core.errors import InstrumentError

if TYPE_CHECKING:
    from drivers.core.clock import RigClock


SYNC_COB_ID = 0x80


# ------------------------------------------------------------------------------------ SYNC record
class SyncRecord:
    """The SYNCs seen on the bus, k = 0, 1, ... in bus order, and their rig times.

    A ring of ``capacity`` entries (65 s at 1 kHz by default), written by the master's receive
    thread only; readers take the arrays under the master's lock.
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        if capacity & (capacity - 1):
            raise ValueError("capacity must be a power of two")
        self.capacity = capacity
        self.mask = capacity - 1
        self.t = np.zeros(capacity)  # rig time of SYNC k [s]
        self.k = np.full(capacity, -1, np.int64)  # which SYNC occupies each slot (-1: none)
        self.latest = -1

    def record(self, k: int, t: float) -> None:
        s = k & self.mask
        self.t[s], self.k[s] = t, k
        self.latest = k

    def sent(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """The SYNCs among k0..k1-1 still in the ring, and their rig times."""
        ks = np.arange(k0, k1, dtype=np.int64)
        slots = ks & self.mask
        ok = self.k[slots] == ks
        return ks[ok], self.t[slots[ok]]


class TimeBase:
    """Interface timestamp -> rig time (see the module docstring, 'Rig time of SYNC k').

    ``host``: the interface stamps on the host's wall clock (``time.time()``); ``estimate``: its
    offset to the host clock is the smallest observed (host receive time - stamp) over the last
    ``window_s``.
    """

    def __init__(self, clock: "RigClock", mode: str = "host", window_s: float = 10.0) -> None:
        if mode not in ("host", "estimate"):
            raise ValueError(f"timebase must be 'host' or 'estimate', not {mode!r}")
        self.clock, self.mode, self.window_s = clock, mode, window_s
        self.wall_to_rig = clock.wall_offset() if hasattr(clock, "wall_offset") else 0.0
        self._best = math.inf  # min(host - stamp) in the current window
        self._prev_best = math.inf
        self._window_end = time.monotonic() + window_s
        self.offset_s = 0.0  # stamp + offset_s = host wall time

    def observe(self, stamp: float) -> None:
        """Called for every received frame (estimate mode only does anything)."""
        if self.mode != "estimate":
            return
        d = time.time() - stamp
        if d < self._best:
            self._best = d
        now = time.monotonic()
        if now > self._window_end:
            self._prev_best, self._best = self._best, math.inf
            self._window_end = now + self.window_s
        self.offset_s = min(self._best, self._prev_best)

    def rig_time(self, stamp: float) -> float:
        return stamp + self.offset_s + self.wall_to_rig


# ------------------------------------------------------------------------------------ socketcand BCM
class _CyclicTask(Protocol):
    """A SYNC sent by someone else's timer: python-can's periodic task or a socketcand BCM."""

    def stop(self) -> None: ...


class SocketcandBcm:
    """A socketcand server's broadcast manager, for a SYNC timed off this process.

    socketcand's BCM mode (linux-can/socketcand doc/protocol.md) takes cyclic send jobs:
    ``< add secs usecs can_id can_dlc data... >`` starts one (the server's kernel broadcast
    manager times it), ``< delete can_id >`` ends it, and closing the connection ends its jobs.
    No reply on success. python-can's socketcand interface speaks raw mode only, so this is its own
    small TCP client: greeting ``< hi >``, ``< open BUS >`` -> ``< ok >``, then the job commands.
    """

    def __init__(self, host: str, port: int, channel: str, timeout_s: float = 5.0) -> None:
        import socket

        self.where = f"socketcand {host}:{port} bus {channel!r}"
        try:
            self.sock = socket.create_connection((host, int(port)), timeout=timeout_s)
            self._expect("< hi >")
            self.sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect("< ok >")
        except OSError as e:
            raise InstrumentError(
                f"CAN bus ({self.where})", "open BCM", f"cannot connect: {e}"
            ) from None
        self._job: int | None = None

    def _expect(self, text: str) -> None:
        got = b""
        while not got.rstrip().endswith(b">"):
            chunk = self.sock.recv(256)
            if not chunk:
                break
            got += chunk
        if got.decode("ascii", "replace").strip() != text:
            raise InstrumentError(
                f"CAN bus ({self.where})", "open BCM", f"expected {text!r}, got {got!r}"
            )

    def add_cyclic(self, cob_id: int, data: bytes, period_s: float) -> None:
        us = int(round(period_s * 1e6))
        body = " ".join(f"{b:x}" for b in data)
        cmd = f"< add {us // 1_000_000} {us % 1_000_000} {cob_id:03X} {len(data)}{' ' + body if body else ''} >"
        self.sock.sendall(cmd.encode("ascii"))
        self._job = cob_id

    def stop(self) -> None:
        """End the job and the connection (idempotent)."""
        try:
            if self._job is not None:
                self.sock.sendall(f"< delete {self._job:03X} >".encode("ascii"))
                self._job = None
        except OSError:
            pass
        finally:
            self.sock.close()

    def shutdown(self) -> None:
        self.stop()


# ------------------------------------------------------------------------------------ SYNC producer
ON_TIME_FRACTION = 0.5  # a SYNC left within this fraction of a period of its slot: on time


_LATE_EDGES_S = np.array([0.0, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2])


_LATE_LABELS = ("<0.1", "0.1-0.2", "0.2-0.5", "0.5-1", "1-2", "2-5", "5-10", ">=10")


class SyncProducer:
    """Sends SYNC (COB-ID 0x80, DLC 0, or 1 with the CiA 301 counter) at ``rate_hz`` on ``bus``.

    Real time: on its period, never waiting for replies (see the module docstring, 'Modes');
    ``timer='periodic'`` hands the timing to python-can's ``send_periodic`` (kernel-timed on
    socketcan). Virtual clock: lock-step with the nodes' replies.
    """

    def __init__(
        self,
        bus: can.BusABC,
        clock: "RigClock",
        rate_hz: float = 1000.0,
        *,
        counter_overflow: int = 0,
        timer: str = "thread",
        start_delay_s: float = 0.002,
        max_late_s: float = 0.25,
        min_gap: float = 0.2,
        reply_timeout_s: float = 1.0,
        present: Callable[[], set[str]] | None = None,
        before_sync: Callable[[float], object] | None = None,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("SYNC rate must be positive")
        if counter_overflow and not 2 <= counter_overflow <= 240:
            raise ValueError("CiA 301 SYNC counter overflow (0x1019) is 0 (no counter) or 2..240")
        if timer not in ("thread", "periodic", "bcm"):
            raise ValueError(f"sync timer must be 'thread', 'periodic' or 'bcm', not {timer!r}")
        if timer != "thread" and (counter_overflow or clock.virtual):
            raise ValueError(
                f"sync timer {timer!r} sends one fixed frame in real time: "
                "no SYNC counter, no virtual clock"
            )
        if timer == "bcm" and not isinstance(bus, SocketcandBcm):
            raise ValueError("sync timer 'bcm' needs a socketcand server's BCM connection")
        self.bus, self.clock = bus, clock
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.counter_overflow = counter_overflow
        self.timer = timer
        self.start_delay_s = start_delay_s
        self.max_late_s = max(max_late_s, 2 * self.period_s)
        self.min_gap_s = min_gap * self.period_s
        self.reply_timeout_s = reply_timeout_s
        self.present = present
        self.before_sync = before_sync
        self.t0: float | None = None
        self.sent = 0
        self.on_time = 0
        self.skipped = 0
        self.skips: list[tuple[float, int]] = []  # (rig time, slots) of the first long stalls
        self.reply_timeouts = 0
        self.late_max_s = 0.0
        self._sent_t = np.zeros(1 << 16)  # virtual clock: rig time of SYNC j sent (ring)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._task: _CyclicTask | None = None
        self._next_k = 0
        # virtual clock: who must answer the SYNC in flight
        self._cv = threading.Condition()
        self._expected: set[str] = set()
        self._replied: set[str] = set()
        self._unanswered: set[str] = set()  # missed a SYNC: not waited for until they answer
        self._waiting_k = -1
        self.answered_k = -1  # the last SYNC whose replies are all in (or timed out)

    def sent_time(self, j: int) -> float | None:
        """Virtual clock: the rig time of the j-th SYNC sent (None if not sent or overwritten)."""
        if 0 <= j < self.sent and self.sent - j <= self._sent_t.size:
            return float(self._sent_t[j & (self._sent_t.size - 1)])
        return None

    # -- replies (virtual clock; called from the master's receive thread)
    def expect(self, keys: Iterable[str]) -> None:
        with self._cv:
            self._expected = set(keys)

    def replied(self, k: int, key: str) -> None:
        with self._cv:
            self._unanswered.discard(key)
            if k == self._waiting_k:
                self._replied.add(key)
                self._cv.notify()

    # -- thread
    @property
    def running(self) -> bool:
        if self._task is not None:
            return True
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        if self.running:
            return
        if self.t0 is None:
            self.t0 = self.clock.now() + self.start_delay_s
        self._stop.clear()
        if self.timer == "periodic":
            msg = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
            self._task = self.bus.send_periodic(msg, self.period_s)
            return
        if self.timer == "bcm":
            assert isinstance(self.bus, SocketcandBcm)
            self.bus.add_cyclic(SYNC_COB_ID, b"", self.period_s)
            self._task = self.bus
            return
        self._thread = threading.Thread(target=self._run, name="can-sync", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._task is not None:
            try:
                self._task.stop()
            except (can.CanError, OSError):
                pass
            self._task = None
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _send(self, k: int) -> None:
        data = bytes([k % self.counter_overflow + 1]) if self.counter_overflow else b""
        self.bus.send(can.Message(arbitration_id=SYNC_COB_ID, data=data, is_extended_id=False))
        self.sent += 1

    def _run(self) -> None:
        try:
            if self.clock.virtual:
                self._run_virtual()
            else:
                self._run_wall()
        except BaseException as e:  # noqa: BLE001 - surfaced by CanMaster.check()
            self.error = e

    def _run_wall(self) -> None:
        T, t0, k, clock = self.period_s, self.t0, self._next_k, self.clock
        assert t0 is not None
        last = -math.inf
        on_time_s = ON_TIME_FRACTION * T
        while not self._stop.is_set():
            t_k = t0 + k * T
            dt = max(t_k, last + self.min_gap_s) - clock.now()
            if dt > 0 and self._stop.wait(dt):
                break
            now = clock.now()
            late = now - t_k
            if late > self.max_late_s:  # a long stall: skip slots rather than crowd them
                n = int(late / T)
                k += n
                self.skipped += n
                if len(self.skips) < 20:
                    self.skips.append((round(now, 4), n))
                continue
            self._send(k)
            last = clock.now()
            self.late_max_s = max(self.late_max_s, late)
            if late <= on_time_s:
                self.on_time += 1
            k += 1
        self._next_k = k

    def _run_virtual(self) -> None:
        T, t0, k, clock = self.period_s, self.t0, self._next_k, self.clock
        assert t0 is not None
        if not clock.virtual:
            raise TypeError("the SYNC's virtual-time loop needs a VirtualClock")
        while not self._stop.is_set():
            t_k = t0 + k * T
            if self.before_sync is not None:
                self.before_sync(t_k)  # e.g. the plant computes up to t_k
            clock.advance_to(t_k)
            with self._cv:
                self._waiting_k = self.sent
                self._replied = set()
            self._sent_t[self.sent & (self._sent_t.size - 1)] = t_k
            self._send(k)
            self.on_time += 1
            self._wait_replies()
            self.answered_k = self._waiting_k
            k += 1
        self._next_k = k

    def _wait_replies(self) -> None:
        """Wait until every expected node with a current heartbeat has answered the SYNC in flight."""
        deadline = time.monotonic() + self.reply_timeout_s
        with self._cv:
            want = self._expected - self._unanswered
            if want <= self._replied:  # all in (the inline bus: before _send returned): whoever
                return  # is present among them, nothing to wait for
            if self.present is not None:
                want &= self.present()
            while not self._stop.is_set() and not want <= self._replied:
                left = deadline - time.monotonic()
                if left <= 0:
                    self.reply_timeouts += 1
                    self._unanswered |= want - self._replied
                    return
                self._cv.wait(left)
