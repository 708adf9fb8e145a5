"""The CAN side of the rig: network setup, the SYNC master (the rig clock), bus load, and the
collector that turns SYNC-driven TPDOs into sample blocks.

One clock (DESIGN.md)
---------------------
The rig clock is defined by this module's SYNC master. SYNC k is scheduled at ``t0 + k*T``
(T = 1/rate, absolute times, so there is no drift). Immediately before SYNC k goes on the bus the
master records, under the lock of a shared :class:`SyncLog`, the triple
``(k, t_k, wall_k)``: ``t_k`` is the rig-clock time of the SYNC (exactly ``t0 + k*T`` on a
virtual clock; in real time the clock's reading at the send, i.e. ``t0 + k*T`` plus the scheduling
lateness, reported as ``late_max_s``), ``wall_k`` is ``time.time()``, the time base of the CAN
interface's receive timestamps. Sample k of every SYNC-driven sensor is stamped ``t_k``.

*Which SYNC does a TPDO answer?* The TPDO carries no counter. A received TPDO is attributed to the
latest SYNC whose ``wall_k`` precedes the frame's receive timestamp (CiA 301's synchronous window:
a synchronous PDO belongs to the SYNC before it). On real hardware the nodes answer within
microseconds and the interface time-stamps on reception, so this is exact. The simulated nodes
(drivers/sim/can_sim.py) keep it exact too: they send under the same SyncLog lock and drop a
reply whose SYNC is no longer the latest (its window has closed), so a late simulation shows up
as a *missing* sample, never as a value stamped with the wrong SYNC.

The SYNC frame carries the CiA 301 SYNC counter (1..overflow, default 240) so that the simulated
nodes can map the frame they receive back to k (and thus to ``t_k``) through the shared SyncLog.

Modes
-----
* Real time (WallClock): one scheduling thread sleeps until ``t0 + k*T`` and sends. After a late
  wake-up it catches up without a burst: consecutive SYNCs are at least ``min_gap`` x T apart
  (default 0.2 T; the hold below already gives every node time to answer one SYNC before the
  next), so a stall of S seconds is made up within about 1.25 S and no sample is lost (T/2,
  tried first, was too slow: with the 0.13 ms wake-up latency and a 0.3 ms mean reply time a
  catching-up loop took 1.2 ms per SYNC, so it fell further behind until it skipped); each SYNC is stamped with the time it
  was really sent, so the stamps stay true while the spacing is uneven. Only a stall longer than
  ``max_late_s`` (default 0.25 s) skips slots (counted in ``skipped``): the samples then are
  missing, not crowded in. (Skipping after 10 ms instead was tried first: on this 2-core machine
  a process that shares one GIL among the drivers, the simulated instruments and the plant stalls
  that long a few times a second, and every stall lost 10+ samples per channel.) A SYNC
  whose predecessor is still unanswered by some node is held up to ``hold_s`` (default 50 ms)
  for the reply (real nodes answer within microseconds, so this only absorbs the simulation's
  latency: a 4 ms hold, tried first, expired several times a second and lost those samples;
  20 ms, with the simulated rig in its own process, still expired in some live runs, each time
  losing ~6 SYNCs' replies); a node that let a hold expire is not held for again until it answers. Every hold and
  every late send is recorded in t_k, so the stamps stay true.
* Virtual clock (``--fast``): the thread calls ``before_sync(t_k)`` (the simulated rig passes
  ``CanSimulation.plant_at``, the plant's cached ``sample``, so the plant has reached ``t_k``), advances the clock to ``t_k``, sends SYNC k, and
  waits until every node whose heartbeat is current has answered it (or ``reply_timeout_s`` of wall
  time, default 0.25 s: long enough that a simulated node starved by a loaded machine still
  answers, so fast mode loses nothing). A silent node is waited for only until its heartbeat
  consumer time runs out.

Wiring (the rig factory does this; only it names the simulation)::

    log = SyncLog()
    sim = CanSimulation(plant, log, clock, channel="meha")          # simulated rig only
    net = open_network("meha", "virtual", 1_000_000)
    can = CanMaster(net, clock, rig_sensors(net), log=log,
                    before_sync=sim.plant_at if clock.virtual else None)
    sim.boot(); can.connect(); can.start()
    ... blocks = can.read_blocks(); can.check() ...                 # every ~10-100 ms
    can.close(); sim.close(); net.disconnect()

Bus load
--------
A CAN 2.0A (11-bit identifier) data frame with n data bytes has 34 + 8n bits that are subject to
bit stuffing (SOF, identifier, RTR, IDE, r0, DLC, data, CRC), and 13 that are not (CRC delimiter,
ACK slot and delimiter, 7 bits EOF, 3 bits intermission). Worst-case stuffing adds one bit per 4
after the first: floor((34 + 8n - 1)/4). Hence (Davis et al., Real-Time Systems 35, 2007)::

    bits(n) = 8n + 47 + floor((33 + 8n)/4) = 55 + 10n      (n = 0..8; 135 bits for 8 bytes)

and the load is ``sum(rate_i * bits(n_i)) / bitrate``. The rig's frames per second: the SYNC
(1 byte with the counter) at the SYNC rate, one TPDO1 per node per SYNC, one 1-byte heartbeat per
node per producer period. Above 80 % :class:`BusLoadError` refuses to connect and says what to
change (SDO traffic is only at configuration time and not counted).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Hashable, Iterable, Protocol, Sequence

import canopen
import numpy as np

from drivers.blocks import Block
from drivers.errors import InstrumentError, InstrumentFault, ProtocolError, SensorSilent

SYNC_COB_ID = 0x80
DEFAULT_BITRATE = 1_000_000
LOAD_LIMIT = 0.80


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


def rig_frames(sync_hz: float, pdo_bytes: Sequence[int], heartbeat_s: Sequence[float],
               sync_counter: bool = True) -> list[tuple[float, int]]:
    """The steady-state frames of a SYNC-driven CANopen network (see the module docstring)."""
    frames = [(sync_hz, 1 if sync_counter else 0)]
    frames += [(sync_hz, n) for n in pdo_bytes]
    frames += [(1.0 / p, 1) for p in heartbeat_s if p > 0]
    return frames


def check_bus_load(bitrate: float, sync_hz: float, pdo_bytes: Sequence[int],
                   heartbeat_s: Sequence[float], limit: float = LOAD_LIMIT,
                   sync_counter: bool = True) -> float:
    """Return the bus load of the rig's CAN traffic; raise BusLoadError above `limit`."""
    frames = rig_frames(sync_hz, pdo_bytes, heartbeat_s, sync_counter)
    load = bus_load(bitrate, frames)
    if load > limit:
        per_sync = frame_bits(1 if sync_counter else 0) + sum(frame_bits(n) for n in pdo_bytes)
        fixed = sum(r * frame_bits(n) for r, n in frames[1 + len(pdo_bytes):])
        max_sync = max(0.0, (limit * bitrate - fixed) / per_sync)
        min_bitrate = sum(r * frame_bits(n) for r, n in frames) / limit
        raise BusLoadError(load, limit, (
            f"bus load {load:.1%} exceeds the {limit:.0%} limit: {len(pdo_bytes)} nodes at "
            f"{sync_hz:g} Hz SYNC on {bitrate / 1e3:g} kbit/s ({per_sync} bits per SYNC cycle, "
            f"worst-case stuffing). Lower the SYNC rate to at most {math.floor(max_sync):d} Hz, "
            f"use fewer nodes, or raise the bitrate to at least {min_bitrate / 1e3:.0f} kbit/s"))
    return load


# ------------------------------------------------------------------------------------ network
def open_network(channel: str = "meha", interface: str = "virtual",
                 bitrate: int = DEFAULT_BITRATE, *, bus=None, **kwargs) -> canopen.Network:
    """A connected canopen.Network. NOTIFIER_CYCLE is set to 0.1 s on the instance (not the
    class) so that disconnect() takes ~0.1 s instead of ~1 s. ``bus``: an open python-can bus
    to use as it is (e.g. the two-process bus of drivers/canpipe.py)."""
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.1
    if bus is None:
        net.connect(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
    else:
        net.connect()
    return net


# ------------------------------------------------------------------------------------ SYNC log
class SyncLog:
    """Ring buffer of the SYNCs sent: k -> (rig time, wall time, counter byte).

    Shared by the master (writer) and, on the simulated rig, the simulated nodes: in-process, or
    across processes (`shared()` / `attach()`: the arrays in shared memory, the lock a
    multiprocessing one) when the simulated rig runs in its own process.
    `lock` orders a SYNC's record+send against the simulated nodes' check+reply.
    """

    def __init__(self, capacity: int = 1 << 16, counter_overflow: int = 240, *,
                 _buf=None, _lock=None) -> None:
        if capacity & (capacity - 1):
            raise ValueError("capacity must be a power of two")
        if counter_overflow and not 2 <= counter_overflow <= 240:
            raise ValueError("CiA 301 SYNC counter overflow is 0 (no counter) or 2..240")
        self.capacity = capacity
        self.mask = capacity - 1
        self.counter_overflow = counter_overflow
        if _buf is None:
            self.t = np.zeros(capacity)
            self.wall = np.zeros(capacity)
            self.k = np.full(capacity, -1, np.int64)   # which SYNC occupies each slot (-1: none)
            self._latest = np.full(1, -1, np.int64)
        else:                                 # views into one shared block: t, wall, k, latest
            n = capacity
            self.t = np.ndarray((n,), np.float64, _buf, 0)
            self.wall = np.ndarray((n,), np.float64, _buf, 8 * n)
            self.k = np.ndarray((n,), np.int64, _buf, 16 * n)
            self._latest = np.ndarray((1,), np.int64, _buf, 24 * n)
        self.lock = _lock if _lock is not None else threading.Lock()
        self._shm = None

    @classmethod
    def shared(cls, ctx, capacity: int = 1 << 16, counter_overflow: int = 240) -> "SyncLog":
        """A log in shared memory, to hand to another process with `handle()` / `attach()`
        (ctx: the multiprocessing context whose processes share it)."""
        from multiprocessing import shared_memory
        shm = shared_memory.SharedMemory(create=True, size=(24 * capacity + 8))
        log = cls(capacity, counter_overflow, _buf=shm.buf, _lock=ctx.Lock())
        log.k[:] = -1
        log._latest[0] = -1
        log._shm = shm
        return log

    def handle(self) -> tuple:
        """What `attach` needs in the other process (picklable by multiprocessing at spawn)."""
        if self._shm is None:
            raise ValueError("this SyncLog is not in shared memory (make it with SyncLog.shared)")
        return (self._shm.name, self.capacity, self.counter_overflow, self.lock)

    @classmethod
    def attach(cls, handle: tuple) -> "SyncLog":
        from multiprocessing import shared_memory
        name, capacity, overflow, lock = handle
        shm = shared_memory.SharedMemory(name=name)
        log = cls(capacity, overflow, _buf=shm.buf, _lock=lock)
        log._shm = shm
        return log

    def release(self, unlink: bool = False) -> None:
        """Let go of the shared memory (the creator unlinks it); the log stays readable."""
        if self._shm is None:
            return
        shm, self._shm = self._shm, None
        # keep what was logged readable (stats after the run), in private memory
        self.t, self.wall, self.k, self._latest = (a.copy() for a in (self.t, self.wall, self.k,
                                                                        self._latest))
        try:
            shm.close()
        except BufferError:                  # a view is still held somewhere: leave it mapped
            pass
        if unlink:
            try:
                shm.unlink()
            except FileNotFoundError:
                pass

    @property
    def latest(self) -> int:
        """k of the latest SYNC recorded (-1: none yet)."""
        return int(self._latest[0])

    def counter(self, k: int) -> int | None:
        return k % self.counter_overflow + 1 if self.counter_overflow else None

    def record(self, k: int, t: float, wall: float) -> None:
        s = k & self.mask
        self.t[s] = t
        self.wall[s] = wall
        self.k[s] = k
        self._latest[0] = k                   # published last

    def time_of(self, k: int) -> float:
        if k < 0 or self.k[k & self.mask] != k:
            raise KeyError(f"SYNC {k} is not in the log (latest {self.latest})")
        return float(self.t[k & self.mask])

    def sent(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """The SYNCs among k0..k1-1 that were sent (skipped slots are not) and their rig times."""
        ks = np.arange(k0, k1, dtype=np.int64)
        slots = ks & self.mask
        ok = self.k[slots] == ks
        return ks[ok], self.t[slots[ok]]

    def k_at_wall(self, ts: float, depth: int = 64) -> int | None:
        """The latest SYNC sent at or before wall time `ts` (None: before the first / too old)."""
        k = self.latest
        stop = max(-1, k - depth)
        wall, mask, kk = self.wall, self.mask, self.k
        while k > stop:
            s = k & mask
            if wall[s] <= ts and kk[s] == k:       # (a skipped slot holds no SYNC)
                return k
            k -= 1
        return None

    def k_of_counter(self, counter: int | None) -> int | None:
        """The latest SYNC whose counter byte is `counter` (the latest SYNC if no counter)."""
        k = self.latest
        if k < 0:
            return None
        if counter is None or not self.counter_overflow:
            return k
        back = (k % self.counter_overflow + 1 - counter) % self.counter_overflow
        return k - back if k - back >= 0 else None


# ------------------------------------------------------------------------------------ SYNC master
class SyncMaster:
    """Sends SYNC (COB-ID 0x80) at `rate_hz` on the rig clock from one scheduling thread."""

    def __init__(self, network: canopen.Network, clock, rate_hz: float = 1000.0, *,
                 log: SyncLog | None = None, reply_timeout_s: float = 0.25,
                 start_delay_s: float = 0.002, max_late_s: float = 0.25,
                 min_gap: float = 0.2, hold_s: float = 0.050,
                 present: Callable[[], set] | None = None,
                 before_sync: Callable[[float], object] | None = None) -> None:
        if rate_hz <= 0:
            raise ValueError("SYNC rate must be positive")
        self.network = network
        self.clock = clock
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.log = log or SyncLog()
        self.reply_timeout_s = reply_timeout_s
        self.start_delay_s = start_delay_s
        self.min_gap_s = min_gap * self.period_s
        self.hold_s = float(hold_s)
        self.max_late_s = max(max_late_s, self.hold_s + self.period_s)
        self.present = present
        self.before_sync = before_sync
        self.t0: float | None = None
        self.sent = 0
        self.skipped = 0
        self.skips: list[tuple[float, int]] = []   # (rig time, slots) of the first long stalls
        self.reply_timeouts = 0
        self.late_max_s = 0.0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_k = 0
        # virtual-clock pacing: who must answer each SYNC
        self._cv = threading.Condition()
        self._expected: set[Hashable] = set()
        self._absent: set[Hashable] = set()
        self._replied: set[Hashable] = set()
        self._want: set[Hashable] = set()
        self._waiting_k = -1

    # -- replies (called from the master network's notifier thread)
    def expect(self, keys: Iterable[Hashable]) -> None:
        with self._cv:
            self._expected = set(keys)
            self._absent &= self._expected

    def replied(self, k: int, key: Hashable) -> None:
        with self._cv:
            self._absent.discard(key)
            if k == self._waiting_k:
                self._replied.add(key)
                if self._replied >= self._want:
                    self._cv.notify()

    def _arm(self, k: int) -> None:
        with self._cv:
            self._waiting_k = k
            self._replied = set()

    def _wait_replies(self, timeout_s: float) -> None:
        """Wait until every expected, not absent node has answered the armed SYNC."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            expected = self._expected - self._absent
            if self.present is not None:
                expected &= self.present()
            self._want = expected
            while not self._stop.is_set():
                missing = expected - self._replied
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    self.reply_timeouts += 1
                    # real time: do not hold for that node again until it answers once more
                    # (a node alive but not sending PDOs must not slow the SYNC); fast mode:
                    # keep waiting while its heartbeat is current (SYNCs there go back to back,
                    # so a slow simulated node would otherwise never catch up)
                    if self.present is None or not self.clock.virtual:
                        self._absent |= missing
                    return
                self._cv.wait(left)

    # -- thread
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        if self.running:
            return
        if self.t0 is None:
            self.t0 = self.clock.now() + self.start_delay_s
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="can-sync", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _send(self, k: int, t: float | None) -> float:
        log = self.log
        counter = log.counter(k)
        data = bytes([counter]) if counter is not None else b""
        with log.lock:
            if t is None:
                t = self.clock.now()
            log.record(k, t, time.time())
            self.network.send_message(SYNC_COB_ID, data)
        self.sent += 1
        return t

    def _run(self) -> None:
        try:
            if self.clock.virtual:
                self._run_virtual()
            else:
                self._run_wall()
        except BaseException as e:            # surfaced by CanMaster.check()
            self.error = e

    def _run_wall(self) -> None:
        T, t0, k, clock = self.period_s, self.t0, self._next_k, self.clock
        last = -math.inf
        while not self._stop.is_set():
            t_k = t0 + k * T
            dt = max(t_k, last + self.min_gap_s) - clock.now()
            if dt > 0 and self._stop.wait(dt):
                break
            if k:                              # hold briefly for late replies to the last SYNC
                self._wait_replies(self.hold_s)
            now = clock.now()
            late = now - t_k
            if late > self.max_late_s:         # a long stall: skip slots rather than crowd them
                n = int(late / T)
                k += n
                self.skipped += n
                if len(self.skips) < 20:
                    self.skips.append((round(now, 4), n))
                continue
            self.late_max_s = max(self.late_max_s, late)   # (behind: caught up at min_gap spacing)
            self._arm(k)
            last = self._send(k, None)             # the time it really went out
            k += 1
        self._next_k = k

    def _run_virtual(self) -> None:
        T, t0, k, clock = self.period_s, self.t0, self._next_k, self.clock
        while not self._stop.is_set():
            t_k = t0 + k * T
            if self.before_sync is not None:
                self.before_sync(t_k)         # e.g. the plant computes up to t_k
            clock.advance_to(t_k)
            self._arm(k)
            self._send(k, t_k)
            self._wait_replies(self.reply_timeout_s)
            k += 1
        self._next_k = k


# ------------------------------------------------------------------------------------ collector
class SyncSensor(Protocol):
    """What the collector needs from a SYNC-driven sensor driver (drivers/canopen_sensors.py)."""
    name: str
    node_id: int
    cob_id: int
    payload_bytes: int
    channels: tuple[tuple[str, str], ...]        # (channel, units)
    heartbeat_ms: int
    stuck_limit: int | None
    node: canopen.RemoteNode

    def decode(self, data: bytes) -> tuple[float, ...]: ...
    def configure(self) -> None: ...


OK, MISSING, BAD_FRAME, CONFLICT, STUCK, NOT_FINITE = 0, 1, 2, 3, 4, 5
FLAG_NAMES = {OK: "ok", MISSING: "missing", BAD_FRAME: "bad frame", CONFLICT: "two frames for one SYNC",
              STUCK: "stuck value", NOT_FINITE: "not finite"}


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
    late: int = 0
    stuck: int = 0
    missing: int = 0
    hb_last: float | None = None               # time.monotonic() of the last heartbeat
    hb_state: int | None = None
    faults: dict = field(default_factory=dict)


class CanMaster:
    """The rig's CAN master: brings the SYNC-driven sensors up, runs the SYNC, hands out blocks.

    Lifecycle: ``connect()`` (bus-load check, heartbeat check, SDO configuration, NMT start)
    -> ``start()`` (SYNC) -> ``read_blocks()`` repeatedly -> ``stop()``.

    Every SYNC k delivered by read_blocks() appears once in each channel's block, at t_k; a node
    that did not answer it, or answered with a bad frame, gives ``valid=False`` and NaN there.
    """

    def __init__(self, network: canopen.Network, clock, sensors: Sequence[SyncSensor], *,
                 sync_rate_hz: float = 1000.0, bitrate: int = DEFAULT_BITRATE,
                 load_limit: float = LOAD_LIMIT, log: SyncLog | None = None,
                 consumer_factor: float = 3.0, grace_s: float = 0.05,
                 connect_timeout_s: float = 1.0, reply_timeout_s: float = 0.25,
                 before_sync: Callable[[float], object] | None = None) -> None:
        names = [c for s in sensors for c, _ in s.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate channel names: {names}")
        self.network = network
        self.clock = clock
        self.sensors = list(sensors)
        self.bitrate = bitrate
        self.load_limit = load_limit
        self.consumer_factor = consumer_factor
        self.grace_s = grace_s
        self.connect_timeout_s = connect_timeout_s
        self.sync = SyncMaster(network, clock, sync_rate_hz, log=log, reply_timeout_s=reply_timeout_s,
                               present=self._present, before_sync=before_sync)
        self.log = self.sync.log
        cap = self.log.capacity
        self._tracks = {s.name: _Track(s, np.full(cap, -1, np.int64),
                                       np.full((cap, len(s.channels)), np.nan),
                                       np.zeros(cap, np.int8)) for s in self.sensors}
        self._lock = threading.Lock()
        self._next_k = 0                           # first SYNC not yet delivered
        self._hb_cv = threading.Condition()
        self._subscribed = False
        self.load: float | None = None
        self._k_start = 0
        for tr in self._tracks.values():
            tr.sensor.node.nmt.add_heartbeat_callback(self._heartbeat_cb(tr))

    # ------------------------------------------------------------ connect
    def frames(self) -> list[tuple[float, int]]:
        return rig_frames(self.sync.rate_hz, [s.payload_bytes for s in self.sensors],
                          [s.heartbeat_ms / 1000.0 for s in self.sensors],
                          sync_counter=bool(self.log.counter_overflow))

    def check_bus_load(self) -> float:
        self.load = check_bus_load(self.bitrate, self.sync.rate_hz,
                                   [s.payload_bytes for s in self.sensors],
                                   [s.heartbeat_ms / 1000.0 for s in self.sensors],
                                   self.load_limit, bool(self.log.counter_overflow))
        return self.load

    def connect(self) -> None:
        """Bus load check, heartbeat check (every node heard within connect_timeout_s, else
        SensorSilent naming it), SDO configuration of each node (pre-operational), NMT start,
        and a check that every node reports OPERATIONAL in its heartbeat."""
        self.check_bus_load()
        self._wait_heartbeats(lambda tr: tr.hb_last is not None, "no heartbeat")
        for s in self.sensors:
            s.node.nmt.state = "PRE-OPERATIONAL"
            s.configure()
        self.subscribe()
        t_start = time.monotonic()
        for s in self.sensors:
            s.node.nmt.state = "OPERATIONAL"
        self._wait_heartbeats(lambda tr: tr.hb_state == 5 and tr.hb_last > t_start,
                              "did not report OPERATIONAL after NMT start")
        self.sync.expect(self._tracks)

    def subscribe(self) -> None:
        """Listen for the sensors' TPDO1s (raw subscription: ~2 us per frame instead of ~14 us
        through canopen's PDO callbacks). Done by connect(); idempotent."""
        if not self._subscribed:
            for tr in self._tracks.values():
                self.network.subscribe(tr.sensor.cob_id, self._pdo_cb(tr))
            self._subscribed = True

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
            raise SensorSilent(tr.sensor.node_id, tr.sensor.channels[0][0],
                               f"{what} within {self.connect_timeout_s:g} s"
                               + (f" (also nodes {[b.sensor.node_id for b in bad[1:]]})" if bad[1:] else ""))

    def _present(self) -> set:
        """Nodes whose heartbeat is current: the SYNC master waits for their replies only."""
        now = time.monotonic()
        return {name for name, tr in self._tracks.items() if tr.hb_last is not None
                and now - tr.hb_last <= self.consumer_factor * tr.sensor.heartbeat_ms / 1000.0}

    # ------------------------------------------------------------ running
    def start(self) -> None:
        self._k_start = self.log.latest + 1
        self.sync.start()

    def stop(self) -> None:
        self.sync.stop()

    def close(self) -> None:
        """Stop the SYNC and put the nodes back to pre-operational (they stop sending PDOs)."""
        self.stop()
        for s in self.sensors:
            try:
                s.node.nmt.state = "PRE-OPERATIONAL"
            except Exception:                     # bus already gone: nothing to tell the nodes
                pass

    # ------------------------------------------------------------ callbacks (notifier thread)
    def _heartbeat_cb(self, tr: _Track):
        def cb(state: int) -> None:
            with self._hb_cv:
                tr.hb_last = time.monotonic()
                tr.hb_state = state
                self._hb_cv.notify_all()
        return cb

    def _pdo_cb(self, tr: _Track):
        log, mask, sync = self.log, self.log.mask, self.sync
        sensor = tr.sensor
        size, stuck_limit, name = sensor.payload_bytes, sensor.stuck_limit, sensor.name
        isfinite = math.isfinite

        def cb(can_id: int, data: bytearray, ts: float) -> None:
            k = log.k_at_wall(ts)
            with self._lock:
                if k is None or k < self._next_k:      # before the first SYNC, or already delivered
                    tr.late += 1
                    return
                s = k & mask
                if tr.have[s] == k:                     # a second frame for the same SYNC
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
                        f"node 0x{sensor.node_id:02X} ({name})", f"TPDO1 0x{can_id:03X}",
                        f"DLC {len(data)}, expected {size}", bytes(data))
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
                if not all(isfinite(v) for v in values):
                    tr.flag[s] = NOT_FINITE
                elif stuck_limit is not None and tr.run >= stuck_limit:
                    tr.flag[s] = STUCK
                    tr.stuck += 1
                    tr.faults["stuck"] = InstrumentFault(
                        f"node 0x{sensor.node_id:02X} ({name})", f"TPDO1 0x{can_id:03X}",
                        f"value stuck: {tr.run + 1} identical frames in a row", ("stuck",), raw)
                else:
                    tr.flag[s] = OK
            sync.replied(k, name)
        return cb

    # ------------------------------------------------------------ blocks
    def _final_k(self) -> int:
        """Latest SYNC whose samples can no longer change: every node has answered a later or
        equal SYNC, or it is older than grace_s (a node that did not answer by then never will
        be counted for it: a later frame is refused as late)."""
        K = self.log.latest
        if K < 0:
            return -1
        f = min(min(tr.last_k for tr in self._tracks.values()), K) if self._tracks else K
        cutoff = time.time() - self.grace_s
        k = K
        wall, mask = self.log.wall, self.log.mask
        while k > f and k >= self._next_k and wall[k & mask] > cutoff:
            k -= 1
        return max(f, k)

    def read_blocks(self) -> list[Block]:
        """One block per channel with every SYNC that became final since the last call (blocks
        may be empty). Samples are stamped with their SYNC's rig time."""
        with self._lock:
            k1 = self._final_k() + 1
            k0 = self._next_k
            if k1 - k0 > self.log.capacity:             # not called for too long: ring overrun
                k0 = k1 - self.log.capacity
            ks, t = self.log.sent(k0, max(k0, k1))
            slots = ks & self.log.mask
            out = []
            for tr in self._tracks.values():
                here = tr.have[slots] == ks
                ok = here & (tr.flag[slots] == OK)
                tr.missing += int(ks.size - np.count_nonzero(here))
                for i, (ch, units) in enumerate(tr.sensor.channels):
                    v = np.where(ok, tr.val[slots, i], np.nan)
                    out.append(Block(ch, t.copy(), v, ok.copy(), units))
            self._next_k = max(k0, k1)
        return out

    # ------------------------------------------------------------ health
    def faults(self) -> list[InstrumentError]:
        """Current faults: SYNC thread failure, heartbeat lost (consumer time = consumer_factor x
        the producer time), a node no longer OPERATIONAL, no TPDO for a consumer time while SYNCs
        go out, and (latched) bad frames and stuck values."""
        out: list[InstrumentError] = []
        if self.sync.error is not None:
            out.append(InstrumentError("CAN bus", "SYNC", f"SYNC master stopped: {self.sync.error!r}"))
        now = time.monotonic()
        K = self.log.latest
        for tr in self._tracks.values():
            s = tr.sensor
            consumer_s = self.consumer_factor * s.heartbeat_ms / 1000.0
            ch = s.channels[0][0]
            if tr.hb_last is None or now - tr.hb_last > consumer_s:
                age = "never" if tr.hb_last is None else f"{now - tr.hb_last:.3f} s ago"
                out.append(SensorSilent(s.node_id, ch, f"heartbeat lost (last {age}, consumer "
                                                      f"time {consumer_s:.3f} s)"))
            elif tr.hb_state != 5 and self.sync.running:
                state = canopen.nmt.NMT_STATES.get(tr.hb_state, tr.hb_state)
                out.append(InstrumentFault(f"node 0x{s.node_id:02X} ({s.name})", "heartbeat",
                                           f"not OPERATIONAL (state {state})", ("nmt",)))
            n_silent = int(math.ceil(consumer_s * self.sync.rate_hz))
            if self.sync.running and K - max(tr.last_k, self._k_start) > n_silent:
                out.append(SensorSilent(s.node_id, ch, f"no TPDO for {K - tr.last_k} SYNCs",
                                        command="TPDO1"))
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

    def stats(self) -> dict:
        with self._lock:
            per = {tr.sensor.name: dict(node_id=tr.sensor.node_id, received=tr.received,
                                        missing=tr.missing, bad_frames=tr.bad_frames,
                                        conflicts=tr.conflicts, late=tr.late, stuck=tr.stuck)
                   for tr in self._tracks.values()}
        return dict(sync=dict(sent=self.sync.sent, skipped=self.sync.skipped,
                              skips=list(self.sync.skips),
                              reply_timeouts=self.sync.reply_timeouts,
                              late_max_s=self.sync.late_max_s, rate_hz=self.sync.rate_hz),
                    bus_load=self.load, nodes=per)
