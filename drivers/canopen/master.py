"""The CAN side of the rig: network setup, the SYNC producer (the rig clock), bus load, EMCY,
and the collector that turns SYNC-driven TPDOs into sample blocks.

One clock, as CiA 301 has it
----------------------------
The rig's SYNC goes out on its period whatever the nodes reply (a CANopen SYNC producer does not
wait for anyone); the nodes answer within the synchronous window. Which SYNC does a TPDO answer?
The one before it **on the bus**. The master therefore reads the SYNC frames in its own receive
stream, in bus order with the TPDOs: a TPDO belongs to the latest SYNC received before it, and
once SYNC k+1 has been received every answer to SYNC k is in (so SYNC k is final). This holds
for any interface whose frames arrive in bus order — socketcan, pcan, kvaser, socketcand — and
needs no shared clock with the nodes and no counter byte.

The master sees its own SYNC in the stream in one of two ways (rig file ``can.sync_echo``):
``second_bus``: the SYNC is sent on a second bus opened on the same channel, whose frames the
network's bus receives like any other node's (socketcan, socketcand, virtual, the simulated bus);
``own``: one bus with python-can's ``receive_own_messages=True`` (pcan, kvaser: an adapter that
allows one handle per channel). The default ``auto`` takes the one the interface supports
(drivers/canopen/echo.py, with the reasons from python-can's sources).

*Rig time of SYNC k.* Real time: the SYNC frame's receive timestamp on the interface's clock,
mapped to the rig clock. The mapping is exact where the interface stamps on the host's wall clock
(socketcan, socketcand, the simulated bus; pcan with the ``uptime`` package); where it does not
(pcan without ``uptime`` stamps from boot, kvaser from its adapter clock plus an offset taken at
bus-on) ``timebase: estimate`` takes the offset as the smallest (host receive time - frame stamp)
seen over the last ``OFFSET_WINDOW_S``: a frame is never received before it is stamped, and the
smallest delay is a few tens of microseconds; the window follows a drifting adapter clock.
Virtual clock (``--fast``): the rig time at which the master sent SYNC k (the j-th SYNC echo is the
j-th SYNC sent: one sender, one bus, in order).

Modes
-----
* Real time: the SYNC is timed by python-can's ``send_periodic`` where the kernel times it
  (socketcan's broadcast manager; ``sync_timer: periodic``), or by this module's thread
  (``sync_timer: thread``, the default elsewhere; python-can's own periodic task on those
  interfaces is a Python thread too). The thread sends SYNC k at ``t0 + k*T``; after a late wake-up
  it catches up at ``min_gap`` x T spacing, and after a stall longer than ``max_late_s`` it skips the
  missed slots (counted): samples are then missing, never crowded in. It never waits for replies.
  A SYNC counts as *on time* if it left within ``ON_TIME_FRACTION`` x T of its slot.
* Virtual clock (``--fast``): lock-step, the one place it belongs: the thread calls
  ``before_sync(t_k)`` (the simulated plant computes up to t_k), advances the clock to t_k, sends
  SYNC k and waits until every node whose heartbeat is current has answered it (or
  ``reply_timeout_s`` of wall time, long enough for any stall of a busy machine: the replies of a
  simulated node come late then, never lost). A node that let one SYNC go unanswered is not
  waited for again until it answers one (a silent node costs one timeout, not one a SYNC).

Commissioning (``connect``)
---------------------------
Bus-load check (with the worst case before the mappings are known, again with them) -> per node:
NMT pre-operational, an SDO ping (0x1000: a node whose heartbeat is off at the factory still
answers), the sensor's ``commission`` (heartbeat producer 0x1017 first, the SYNC counter 0x1019
only if it differs, the TPDO switched to every-SYNC in canopen's safe order, mapping and scaling
read back) -> NMT start -> every node's heartbeat says OPERATIONAL.

EMCY
----
Every node's EMCY (COB-ID 0x80 + id) is consumed: each becomes an event (``take_events``) with
the sensor's reading of it; by the rig file's per-channel policy it flags the sensor's samples
invalid until the node's error reset (code 0x0000), only warns, or trips the run.

Bus load
--------
A CAN 2.0A (11-bit identifier) data frame with n data bytes has 34 + 8n bits that are subject to
bit stuffing (SOF, identifier, RTR, IDE, r0, DLC, data, CRC), and 13 that are not (CRC delimiter,
ACK slot and delimiter, 7 bits EOF, 3 bits intermission). Worst-case stuffing adds one bit per 4
after the first: floor((34 + 8n - 1)/4). Hence (Davis et al., Real-Time Systems 35, 2007)::

    bits(n) = 8n + 47 + floor((33 + 8n)/4) = 55 + 10n      (n = 0..8; 135 bits for 8 bytes)

and the load is ``sum(rate_i * bits(n_i)) / bitrate``. The rig's frames per second: the SYNC
(0 bytes, or 1 with the counter) at the SYNC rate, one TPDO per node per SYNC, one 1-byte
heartbeat per node per producer period. Above 80 % :class:`BusLoadError` refuses to connect and
says what to change (SDO traffic is only at configuration time and not counted).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, ClassVar, Iterable, Protocol, Sequence, TypedDict

import can
import canopen
import numpy as np

from drivers.core.blocks import Block
from drivers.core.errors import InstrumentError, InstrumentFault, ProtocolError, SensorSilent

if TYPE_CHECKING:
    from drivers.core.clock import RigClock

SYNC_COB_ID = 0x80
DEFAULT_BITRATE = 1_000_000
LOAD_LIMIT = 0.80
EMCY_COB_BASE = 0x80  # EMCY COB-ID = 0x80 + node id (CiA 301 default, 0x1014)


# ------------------------------------------------------------------------------------ bus load
class BusLoadError(InstrumentError):
    """The configured traffic would load the CAN bus above the limit."""

    def __init__(self, load: float, limit: float, detail: str) -> None:
        self.load = load
        self.limit = limit
        super().__init__("CAN bus", "connect", detail)


def frame_bits(data_bytes: int) -> int:
    """Worst-case length in bits of a CAN 2.0A data frame with `data_bytes` bytes, including
    stuff bits and the 3-bit intermission: 55 + 10 n (see the module docstring)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {data_bytes}")
    stuffed = 34 + 8 * data_bytes
    return stuffed + 13 + (stuffed - 1) // 4


def bus_load(bitrate: float, frames: Iterable[tuple[float, int]]) -> float:
    """Fraction of the bus taken by `frames`, a list of (rate_hz, data_bytes)."""
    if bitrate <= 0:
        raise ValueError("bitrate must be positive")
    return sum(rate * frame_bits(n) for rate, n in frames) / float(bitrate)


def rig_frames(
    sync_hz: float,
    pdo_bytes: Sequence[int],
    heartbeat_s: Sequence[float],
    sync_counter: bool = False,
) -> list[tuple[float, int]]:
    """The steady-state frames of a SYNC-driven CANopen network (see the module docstring)."""
    frames = [(sync_hz, 1 if sync_counter else 0)]
    frames += [(sync_hz, n) for n in pdo_bytes]
    frames += [(1.0 / p, 1) for p in heartbeat_s if p > 0]
    return frames


def check_bus_load(
    bitrate: float,
    sync_hz: float,
    pdo_bytes: Sequence[int],
    heartbeat_s: Sequence[float],
    limit: float = LOAD_LIMIT,
    sync_counter: bool = False,
) -> float:
    """Return the bus load of the rig's CAN traffic; raise BusLoadError above `limit`."""
    frames = rig_frames(sync_hz, pdo_bytes, heartbeat_s, sync_counter)
    load = bus_load(bitrate, frames)
    if load > limit:
        per_sync = frame_bits(1 if sync_counter else 0) + sum(frame_bits(n) for n in pdo_bytes)
        fixed = sum(r * frame_bits(n) for r, n in frames[1 + len(pdo_bytes) :])
        max_sync = max(0.0, (limit * bitrate - fixed) / per_sync)
        min_bitrate = sum(r * frame_bits(n) for r, n in frames) / limit
        raise BusLoadError(
            load,
            limit,
            (
                f"bus load {load:.1%} exceeds the {limit:.0%} limit: {len(pdo_bytes)} nodes at "
                f"{sync_hz:g} Hz SYNC on {bitrate / 1e3:g} kbit/s ({per_sync} bits per SYNC cycle, "
                f"worst-case stuffing). Lower the SYNC rate to at most {math.floor(max_sync):d} Hz, "
                f"use fewer nodes, or raise the bitrate to at least {min_bitrate / 1e3:.0f} kbit/s"
            ),
        )
    return load


# ------------------------------------------------------------------------------------ network
def open_network(
    channel: str | int = "meha",
    interface: str = "virtual",
    bitrate: int = DEFAULT_BITRATE,
    *,
    bus: can.BusABC | None = None,
    **kwargs: object,
) -> canopen.Network:
    """A connected canopen.Network. NOTIFIER_CYCLE is set to 0.1 s on the instance (not the
    class) so that disconnect() takes ~0.1 s instead of ~1 s. ``bus``: an open python-can bus
    to use as it is (e.g. the simulated bus's in-process end); ``kwargs``: further python-can
    options (host/port for socketcand, receive_own_messages, ...)."""
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.1
    if bus is None:
        net.connect(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
    else:
        net.connect()
    return net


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
            if self.present is not None:
                want &= self.present()
            while not self._stop.is_set() and not want <= self._replied:
                left = deadline - time.monotonic()
                if left <= 0:
                    self.reply_timeouts += 1
                    self._unanswered |= want - self._replied
                    return
                self._cv.wait(left)


# ------------------------------------------------------------------------------------ collector
def _range_flags(here: np.ndarray, flag: np.ndarray) -> np.ndarray | None:
    """Block.out_of_range of a sensor's samples (+1 over, -1 under, 0 else); None if none is."""
    over, under = here & (flag == OVER_RANGE), here & (flag == UNDER_RANGE)
    if not (over.any() or under.any()):
        return None
    return over.astype(np.int8) - under.astype(np.int8)


class SyncSensor(Protocol):
    """What the master needs from a SYNC-driven sensor driver (drivers/canopen/sensors.py)."""

    KIND: ClassVar[str]  # what it is, for the commissioning log
    name: str
    node_id: int
    node: canopen.RemoteNode
    channels: tuple[tuple[str, str], ...]  # (channel, SI units)
    heartbeat_ms: int
    stuck_limit: int | None
    cob_id: int  # after commission()
    payload_bytes: int  # after commission()

    def ping(self, attempts: int = 3) -> int: ...
    def commission(self, *, sync_counter: int = 0, sync_window_us: int = 0) -> None: ...
    def decode(self, data: bytes) -> tuple[float, ...]: ...
    def reported(self, data: bytes) -> tuple[float, ...]: ...  # where decode gave ±inf
    def on_emcy(self, code: int, register: int, data: bytes) -> "EmcyEventLike": ...
    def read_now(self) -> dict[str, float]: ...
    def quanta(self) -> dict[str, tuple[float, float]]: ...  # channel -> (scale, offset) of counts


class EmcyEventLike(Protocol):
    node_id: int
    code: int
    register: int
    data: bytes
    meaning: str
    effect: str


@dataclass(frozen=True)
class CanEvent:
    """Something a node said that the session must keep (an EMCY, read by its sensor driver)."""

    kind: str  # "emcy"
    t_s: float  # rig time it was received
    node_id: int
    channel: str
    message: str
    effect: str  # flag | warn | trip | clear | ignore


VIRTUAL_HEARTBEAT_FLOOR_S = 2.0  # see CanMaster.heartbeat_floor_s
OK, MISSING, BAD_FRAME, CONFLICT, STUCK, NOT_FINITE, FLAGGED = 0, 1, 2, 3, 4, 5, 6
OVER_RANGE, UNDER_RANGE = 7, 8  # decode gave +inf / -inf: the sensor's reading is out of range
FLAG_NAMES = {
    OK: "ok",
    MISSING: "missing",
    BAD_FRAME: "bad frame",
    CONFLICT: "two frames for one SYNC",
    STUCK: "stuck value",
    NOT_FINITE: "not valid",
    FLAGGED: "flagged by EMCY",
    OVER_RANGE: "over range",
    UNDER_RANGE: "under range",
}
MAX_EVENTS = 10_000


@dataclass
class _Track:
    """Per-sensor reception state (ring indexed by SYNC k)."""

    sensor: SyncSensor
    have: np.ndarray
    val: np.ndarray
    flag: np.ndarray
    last_k: int = -1
    last_raw: bytes = b""
    run: int = 0
    received: int = 0
    bad_frames: int = 0
    conflicts: int = 0
    early: int = 0
    stuck: int = 0
    missing: int = 0
    invalid: int = 0
    emcy: int = 0
    flagged_by: int | None = None  # EMCY code that flags the samples invalid
    hb_last: float | None = None  # time.monotonic() of the last heartbeat
    hb_state: int | None = None
    faults: dict[str, InstrumentError] = field(default_factory=dict)


class NodeCounts(TypedDict):
    """One node's counts in `CanMaster.stats()`."""

    node_id: int
    received: int
    missing: int
    bad_frames: int
    conflicts: int
    early: int
    stuck: int
    invalid: int
    emcy: int


class SyncCounts(TypedDict):
    """The SYNC's counts in `CanMaster.stats()`: the producer's, and as the bus carried it."""

    sent: int
    received: int
    on_time: int
    skipped: int
    skips: list[tuple[float, int]]
    bus_slots: int
    bus_on_time: int
    bus_slots_missed: int
    bus_on_time_fraction: float | None
    bus_late_ms_hist: dict[str, int]
    bus_gap_max_s: float
    reply_timeouts: int
    late_max_s: float
    rate_hz: float
    timer: str
    timebase: str
    timebase_offset_s: float


class CanStats(TypedDict):
    """`CanMaster.stats()`."""

    sync: SyncCounts
    bus_load: float | None  # None before the load was checked (connect)
    events_dropped: int
    nodes: dict[str, NodeCounts]


class CanMaster:
    """The rig's CAN master: commissions the SYNC-driven sensors, runs the SYNC, hands out blocks.

    Lifecycle: ``connect()`` -> ``start()`` (SYNC) -> ``read_blocks()`` repeatedly -> ``close()``.
    Every SYNC k delivered by read_blocks() appears once in each channel's block, at t_k; a node
    that did not answer it, answered with a bad frame, or is flagged by an EMCY gives
    ``valid=False`` and NaN there. A reading the sensor's ``decode`` says is out of range (±inf)
    is not valid either, and is marked in the block's ``out_of_range`` (+1/-1) with the
    sensor's ``reported`` reading (an EMCY's flag does not hide it: out of range is checked first).

    ``sync_bus``: the bus the SYNC is sent on — a second bus on the same channel (its frames
    reach ``network``'s bus as any node's do), or ``network.bus`` itself when that was opened with
    ``receive_own_messages=True``.
    """

    def __init__(
        self,
        network: canopen.Network,
        clock: "RigClock",
        sensors: Sequence[SyncSensor],
        *,
        sync_bus: can.BusABC,
        sync_rate_hz: float = 1000.0,
        bitrate: int = DEFAULT_BITRATE,
        load_limit: float = LOAD_LIMIT,
        sync_counter: int = 0,
        sync_window_us: int = 0,
        sync_timer: str = "thread",
        timebase: str = "host",
        consumer_factor: float = 3.0,
        heartbeat_consumer_s: float | None = None,
        grace_s: float = 0.05,
        connect_timeout_s: float = 2.0,
        reply_timeout_s: float = 1.0,
        before_sync: Callable[[float], object] | None = None,
        capacity: int = 1 << 16,
    ) -> None:
        names = [c for s in sensors for c, _ in s.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate channel names: {names}")
        ids = [s.node_id for s in sensors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"two sensors with one node id: {ids}")
        self.network = network
        self.clock = clock
        self.sensors = list(sensors)
        self.bitrate = bitrate
        self.load_limit = load_limit
        self.sync_counter = int(sync_counter)
        self.sync_window_us = int(sync_window_us)
        self.consumer_factor = consumer_factor
        # the heartbeat consumer time (s) of every node; None: consumer_factor x its producer
        # time (the rig file's can.heartbeat_consumer_ms; set before connect)
        self.heartbeat_consumer_s = heartbeat_consumer_s
        self.commissioned: list[str] = []  # what connect() got done, for a failed connect's record
        # on a virtual clock the nodes are simulated in this busy process, their heartbeats timed
        # by a wall-clock thread that a starved machine delays: a heartbeat counts as lost only
        # after this much wall time (a silent node is caught by its TPDOs, counted in SYNCs)
        self.heartbeat_floor_s = VIRTUAL_HEARTBEAT_FLOOR_S if clock.virtual else 0.0
        self.grace_s = grace_s
        self.connect_timeout_s = connect_timeout_s
        self.sync = SyncProducer(
            sync_bus,
            clock,
            sync_rate_hz,
            counter_overflow=self.sync_counter,
            timer=sync_timer,
            reply_timeout_s=reply_timeout_s,
            present=self._present,
            before_sync=before_sync,
        )
        self.timebase = TimeBase(clock, timebase)
        self.log = SyncRecord(capacity)
        self._tracks = {
            s.name: _Track(
                s,
                np.full(capacity, -1, np.int64),
                np.full((capacity, len(s.channels)), np.nan),
                np.zeros(capacity, np.int8),
            )
            for s in self.sensors
        }
        self._lock = threading.Lock()
        self._k = -1  # the latest SYNC received
        self._k_wall = 0.0  # time.monotonic() when it was received
        # the SYNC as the bus carried it, whoever timed it (see _sync_cb): slots, and how late
        self._prev_stamp: float | None = None
        self._slot = -1  # slot index of the latest SYNC
        self._base = math.inf  # min(stamp - slot T): the schedule's origin
        self.bus_on_time = 0
        self.slots_missed = 0
        self.gap_max_s = 0.0
        self.late_hist = np.zeros(8, np.int64)  # SYNCs late by [0, .1, .2, .5, 1, 2, 5, 10+) ms
        self._next_k = 0  # first SYNC not yet delivered
        self._k_start = 0
        self._hb_cv = threading.Condition()
        self._subscribed = False
        self._events: list[CanEvent] = []
        self._events_dropped = 0
        self.load: float | None = None
        for tr in self._tracks.values():
            tr.sensor.node.nmt.add_heartbeat_callback(self._heartbeat_cb(tr))

    # ------------------------------------------------------------ connect
    def _payloads(self, commissioned: bool) -> list[int]:
        return [s.payload_bytes if commissioned else 1 for s in self.sensors]

    def check_bus_load(self, commissioned: bool = True) -> float:
        self.load = check_bus_load(
            self.bitrate,
            self.sync.rate_hz,
            self._payloads(commissioned),
            [s.heartbeat_ms / 1000.0 for s in self.sensors],
            self.load_limit,
            bool(self.sync_counter),
        )
        return self.load

    def connect(self) -> None:
        """Commission every node (see the module docstring) and start them. Raises SensorSilent
        naming a node that does not answer, ProtocolError for one that answers wrongly."""
        self.check_bus_load(commissioned=False)  # the least it can be (1-byte TPDOs): refuse
        #                                             the hopeless before touching the bus
        self.subscribe()
        for s in self.sensors:
            s.node.nmt.state = "PRE-OPERATIONAL"
        for s in self.sensors:
            try:
                s.ping()
            except InstrumentError as e:
                raise SensorSilent(
                    s.node_id,
                    s.channels[0][0],
                    f"no SDO answer to a ping ({e.detail})",
                    command="SDO 0x1000",
                ) from None
            s.commission(sync_counter=self.sync_counter, sync_window_us=self.sync_window_us)
            self.commissioned.append(
                f"CAN node 0x{s.node_id:02X} ({s.name}): {s.KIND}, commissioned"
            )
        self.check_bus_load()
        self._subscribe_pdos()
        t_start = time.monotonic()
        for s in self.sensors:
            s.node.nmt.state = "OPERATIONAL"
        self._wait_heartbeats(
            lambda tr: tr.hb_state == 5 and tr.hb_last is not None and tr.hb_last > t_start,
            "no heartbeat saying OPERATIONAL after NMT start",
        )
        self.sync.expect(self._tracks)

    def subscribe(self) -> None:
        """Listen for SYNC and the nodes' EMCYs (idempotent; connect() does it)."""
        if not self._subscribed:
            self.network.subscribe(SYNC_COB_ID, self._sync_cb)
            for tr in self._tracks.values():
                self.network.subscribe(EMCY_COB_BASE + tr.sensor.node_id, self._emcy_cb(tr))
            self._subscribed = True

    def _subscribe_pdos(self) -> None:
        """The TPDOs as commissioned (raw subscription: ~2 us per frame instead of ~14 us through
        canopen's PDO callbacks)."""
        for tr in self._tracks.values():
            s = tr.sensor
            for cb in list(self.network.subscribers.get(s.cob_id, [])):
                self.network.unsubscribe(s.cob_id, cb)
            self.network.subscribe(s.cob_id, self._pdo_cb(tr))

    def _wait_heartbeats(self, ok: Callable[[_Track], bool], what: str) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        with self._hb_cv:
            while True:
                bad = [tr for tr in self._tracks.values() if not ok(tr)]
                left = deadline - time.monotonic()
                if not bad or left <= 0:
                    break
                self._hb_cv.wait(min(left, 0.05))
        if bad:
            tr = bad[0]
            raise SensorSilent(
                tr.sensor.node_id,
                tr.sensor.channels[0][0],
                f"{what} within {self.connect_timeout_s:g} s"
                + (f" (also nodes {[hex(b.sensor.node_id) for b in bad[1:]]})" if bad[1:] else ""),
            )

    def _present(self) -> set[str]:
        """Nodes whose heartbeat is current (the virtual clock waits for their replies only)."""
        now = time.monotonic()
        return {
            name
            for name, tr in self._tracks.items()
            if tr.hb_last is not None and now - tr.hb_last <= self._heartbeat_consumer_s(tr.sensor)
        }

    def _consumer_s(self, s: SyncSensor) -> float:
        """The consumer time (s) of `s`: a heartbeat older, or no TPDO for as long, is a fault."""
        if self.heartbeat_consumer_s is not None:
            return self.heartbeat_consumer_s
        return self.consumer_factor * s.heartbeat_ms / 1000.0

    def _heartbeat_consumer_s(self, s: SyncSensor) -> float:
        return max(self._consumer_s(s), self.heartbeat_floor_s)

    # ------------------------------------------------------------ running
    def start(self) -> None:
        self._k_start = self._k + 1
        self.sync.start()

    def stop(self) -> None:
        self.sync.stop()

    def close(self) -> None:
        """Stop the SYNC and put the nodes back to pre-operational (they stop sending PDOs)."""
        self.stop()
        for s in self.sensors:
            with contextlib.suppress(Exception):  # bus already gone
                s.node.nmt.state = "PRE-OPERATIONAL"

    # ------------------------------------------------------------ callbacks (receive thread)
    def _heartbeat_cb(self, tr: _Track) -> Callable[[int], None]:
        def cb(state: int) -> None:
            with self._hb_cv:
                tr.hb_last = time.monotonic()
                tr.hb_state = state
                self._hb_cv.notify_all()

        return cb

    def _sync_cb(self, can_id: int, data: bytearray, ts: float) -> None:
        tb = self.timebase
        tb.observe(ts)
        if not self.clock.virtual:
            self._schedule(ts)
        else:  # lock-step: each SYNC at its slot by construction
            self._slot += 1
            self.bus_on_time += 1
        with self._lock:
            k = self._k + 1
            if self.clock.virtual:
                t_sent = self.sync.sent_time(k)
                t = t_sent if t_sent is not None else self.clock.now()
            else:
                t = tb.rig_time(ts)
            self.log.record(k, t)
            self._k = k
            self._k_wall = time.monotonic()

    def _schedule(self, ts: float) -> None:
        """How late this SYNC is against the producer's schedule, as seen on the bus.

        Each SYNC takes the earliest free slot it is less than a period late for (slots passed
        over were missed); the schedule's origin is the smallest stamp - slot x T seen, i.e. the
        earliest any SYNC came relative to its slot. A SYNC is on time within
        ON_TIME_FRACTION of a period of its slot. (A producer whose period differs from ours by
        a fraction f drifts by f x T per slot: the rig writes the period, so f is the oscillator's.)
        """
        T = self.sync.period_s
        prev = self._prev_stamp
        if prev is None:
            self._slot = 0
            self._base = ts
        else:
            self.gap_max_s = max(self.gap_max_s, ts - prev)
            # the earliest slot it can be: a timer never fires early, so a SYNC less than a
            # period behind a free slot is that slot's, late (1 % of T for the stamps' rounding)
            slot = max(self._slot + 1, int(math.floor((ts - self._base) / T + 0.01)))
            self.slots_missed += slot - self._slot - 1
            self._slot = slot
        self._prev_stamp = ts
        rel = ts - self._slot * T
        if rel < self._base:
            self._base = rel
        late = rel - self._base
        if late <= ON_TIME_FRACTION * T:
            self.bus_on_time += 1
        self.late_hist[int(np.searchsorted(_LATE_EDGES_S, late, side="right")) - 1] += 1

    def _pdo_cb(self, tr: _Track) -> Callable[[int, bytearray, float], None]:
        mask, sync = self.log.mask, self.sync
        sensor = tr.sensor
        size, stuck_limit, name = sensor.payload_bytes, sensor.stuck_limit, sensor.name
        isfinite, inf = math.isfinite, math.inf

        def cb(can_id: int, data: bytearray, ts: float) -> None:
            with self._lock:
                k = self._k
                if k < self._next_k:  # before the first SYNC, or delivered
                    tr.early += 1
                    return
                s = k & mask
                if tr.have[s] == k:  # a second frame for the same SYNC
                    tr.conflicts += 1
                    tr.flag[s] = CONFLICT
                    return
                tr.have[s] = k
                tr.last_k = k
                tr.received += 1
                if len(data) != size:
                    tr.bad_frames += 1
                    tr.flag[s] = BAD_FRAME
                    tr.faults["bad_frame"] = ProtocolError(
                        f"node 0x{sensor.node_id:02X} ({name})",
                        f"TPDO 0x{can_id:03X}",
                        f"DLC {len(data)}, expected {size}",
                        bytes(data),
                    )
                    sync.replied(k, name)
                    return
                raw = bytes(data)
                if raw == tr.last_raw:
                    tr.run += 1
                else:
                    tr.run = 0
                    tr.last_raw = raw
                values = sensor.decode(raw)
                tr.val[s] = values
                finite = all(isfinite(v) for v in values)
                if not finite and (inf in values or -inf in values):
                    # out of range (rig/run/overrange.py trips on it): first, whatever an EMCY says
                    tr.flag[s] = OVER_RANGE if inf in values else UNDER_RANGE
                    tr.val[s] = sensor.reported(raw)
                    tr.invalid += 1
                elif tr.flagged_by is not None:
                    tr.flag[s] = FLAGGED
                elif not finite:
                    tr.flag[s] = NOT_FINITE
                    tr.invalid += 1
                elif stuck_limit is not None and tr.run >= stuck_limit:
                    tr.flag[s] = STUCK
                    tr.stuck += 1
                    tr.faults["stuck"] = InstrumentFault(
                        f"node 0x{sensor.node_id:02X} ({name})",
                        f"TPDO 0x{can_id:03X}",
                        f"value stuck: {tr.run + 1} identical frames in a row",
                        ("stuck",),
                        raw,
                    )
                else:
                    tr.flag[s] = OK
            sync.replied(k, name)

        return cb

    def _emcy_cb(self, tr: _Track) -> Callable[[int, bytearray, float], None]:
        sensor = tr.sensor

        def cb(can_id: int, data: bytearray, ts: float) -> None:
            if len(data) != 8:  # CiA 301: an EMCY has 8 bytes
                msg = f"EMCY with {len(data)} bytes (8 expected): {bytes(data).hex(' ')}"
                self._event(
                    CanEvent("emcy", self.clock.now(), sensor.node_id, sensor.name, msg, "warn")
                )
                return
            code = data[0] | data[1] << 8
            ev = sensor.on_emcy(code, data[2], bytes(data[3:8]))
            with self._lock:
                tr.emcy += 1
                if ev.effect == "flag":
                    tr.flagged_by = code
                elif ev.effect == "clear":
                    tr.flagged_by = None
                    tr.faults.pop("emcy", None)
                elif ev.effect == "trip":
                    tr.faults["emcy"] = InstrumentFault(
                        f"node 0x{sensor.node_id:02X} ({sensor.name})",
                        "EMCY",
                        f"EMCY 0x{code:04X} ({ev.meaning}), error register 0x{data[2]:02X}",
                        ("emcy",),
                        bytes(data),
                    )
            text = (
                f"node 0x{sensor.node_id:02X} ({sensor.name}): EMCY 0x{code:04X} {ev.meaning} "
                f"(error register 0x{data[2]:02X}, data {bytes(data[3:8]).hex(' ')}) -> {ev.effect}"
            )
            self._event(
                CanEvent("emcy", self.clock.now(), sensor.node_id, sensor.name, text, ev.effect)
            )

        return cb

    def _event(self, ev: CanEvent) -> None:
        with self._lock:
            if len(self._events) < MAX_EVENTS:
                self._events.append(ev)
            else:
                self._events_dropped += 1

    def take_events(self) -> list[CanEvent]:
        """The events received since the last call."""
        with self._lock:
            out, self._events = self._events, []
        return out

    # ------------------------------------------------------------ blocks
    def _final_k(self) -> int:
        """Latest SYNC whose samples can no longer change: every SYNC before the latest one
        received (its answers came before the next SYNC on the bus), and the latest one once
        grace_s has passed since it was received. On a virtual clock (lock-step) the latest
        one once the producer has every reply to it: a busy machine may deliver them late, and a
        wall-time grace would then count them missing and drop them when they came."""
        k = self._k
        if k < 0:
            return k
        if self.clock.virtual:
            return k if self.sync.answered_k >= k else k - 1
        if time.monotonic() - self._k_wall < self.grace_s:
            k -= 1
        return k

    def quanta(self) -> dict[str, tuple[float, float]]:
        """channel -> (scale, offset): its values are integer counts x scale + offset."""
        return {c: q for s in self.sensors for c, q in s.quanta().items()}

    def read_blocks(self) -> list[Block]:
        """One block per channel with every SYNC that became final since the last call (blocks
        may be empty). Samples are stamped with their SYNC's rig time."""
        with self._lock:
            k1 = self._final_k() + 1
            k0 = self._next_k
            if k1 - k0 > self.log.capacity:  # not called for too long: ring overrun
                k0 = k1 - self.log.capacity
            ks, t = self.log.sent(k0, max(k0, k1))
            slots = ks & self.log.mask
            out = []
            for tr in self._tracks.values():
                here = tr.have[slots] == ks
                flag = tr.flag[slots]
                ok = here & (flag == OK)
                tr.missing += int(ks.size - np.count_nonzero(here))
                rng = _range_flags(here, flag)
                for i, (ch, units) in enumerate(tr.sensor.channels):
                    v = np.where(ok, tr.val[slots, i], np.nan)
                    rep = None if rng is None else np.where(rng != 0, tr.val[slots, i], np.nan)
                    out.append(Block(ch, t.copy(), v, ok.copy(), units, rng, rep))
            self._next_k = max(k0, k1)
        return out

    # ------------------------------------------------------------ health
    def faults(self) -> list[InstrumentError]:
        """Current faults: SYNC producer failure, heartbeat lost (consumer time: heartbeat_consumer_s,
        or consumer_factor x the producer time), a node no longer OPERATIONAL, no TPDO for a consumer time while SYNCs
        go out, and (latched) bad frames, stuck values and EMCYs whose policy is to trip."""
        out: list[InstrumentError] = []
        if self.sync.error is not None:
            out.append(
                InstrumentError("CAN bus", "SYNC", f"SYNC producer stopped: {self.sync.error!r}")
            )
        now = time.monotonic()
        K = self._k
        for tr in self._tracks.values():
            s = tr.sensor
            consumer_s = self._consumer_s(s)
            hb_s = self._heartbeat_consumer_s(s)
            ch = s.channels[0][0]
            if tr.hb_last is None or now - tr.hb_last > hb_s:
                age = "never" if tr.hb_last is None else f"{now - tr.hb_last:.3f} s ago"
                out.append(
                    SensorSilent(
                        s.node_id, ch, f"heartbeat lost (last {age}, consumer time {hb_s:.3f} s)"
                    )
                )
            elif tr.hb_state != 5 and self.sync.running:
                state = (
                    None
                    if tr.hb_state is None
                    else canopen.nmt.NMT_STATES.get(tr.hb_state, tr.hb_state)
                )
                out.append(
                    InstrumentFault(
                        f"node 0x{s.node_id:02X} ({s.name})",
                        "heartbeat",
                        f"not OPERATIONAL (state {state})",
                        ("nmt",),
                    )
                )
            n_silent = int(math.ceil(consumer_s * self.sync.rate_hz))
            if self.sync.running and K - max(tr.last_k, self._k_start) > n_silent:
                out.append(
                    SensorSilent(
                        s.node_id, ch, f"no TPDO for {K - tr.last_k} SYNCs", command="TPDO"
                    )
                )
            out.extend(tr.faults.values())
        return out

    def check(self) -> None:
        """Raise the first current fault (SensorSilent before the others)."""
        faults = self.faults()
        faults.sort(key=lambda e: not isinstance(e, SensorSilent))
        if faults:
            raise faults[0]

    def clear_faults(self) -> None:
        with self._lock:
            for tr in self._tracks.values():
                tr.faults.clear()

    def stats(self) -> CanStats:
        with self._lock:
            per = {
                tr.sensor.name: NodeCounts(
                    node_id=tr.sensor.node_id,
                    received=tr.received,
                    missing=tr.missing,
                    bad_frames=tr.bad_frames,
                    conflicts=tr.conflicts,
                    early=tr.early,
                    stuck=tr.stuck,
                    invalid=tr.invalid,
                    emcy=tr.emcy,
                )
                for tr in self._tracks.values()
            }
            received = self._k + 1 - self._k_start
        sp = self.sync
        slots = max(received - 1, 0) + self.slots_missed
        return CanStats(
            sync=SyncCounts(
                sent=sp.sent,
                received=received,
                on_time=sp.on_time,
                skipped=sp.skipped,
                skips=list(sp.skips),
                # as seen on the bus, whoever timed the SYNC (a BCM job, the kernel)
                bus_slots=slots + 1 if received else 0,
                bus_on_time=self.bus_on_time,
                bus_slots_missed=self.slots_missed,
                bus_on_time_fraction=(self.bus_on_time / (slots + 1) if received else None),
                bus_late_ms_hist=dict(zip(_LATE_LABELS, self.late_hist.tolist())),
                bus_gap_max_s=self.gap_max_s,
                reply_timeouts=sp.reply_timeouts,
                late_max_s=sp.late_max_s,
                rate_hz=sp.rate_hz,
                timer=sp.timer,
                timebase=self.timebase.mode,
                timebase_offset_s=self.timebase.offset_s,
            ),
            bus_load=self.load,
            events_dropped=self._events_dropped,
            nodes=per,
        )
