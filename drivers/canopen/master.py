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
import time
from typing import TYPE_CHECKING, Callable, Sequence

import can
import canopen
import numpy as np

from drivers.core.blocks import Block
from drivers.core.errors import InstrumentError, InstrumentFault, SensorSilent

if TYPE_CHECKING:
    from drivers.core.clock import RigClock
from drivers.canopen.network import DEFAULT_BITRATE, LOAD_LIMIT, check_bus_load
from drivers.canopen.sync import SYNC_COB_ID, SyncProducer, SyncRecord, TimeBase, _LATE_LABELS
from drivers.canopen.master_types import (
    CanEvent,
    CanStats,
    NodeCounts,
    SyncCounts,
    SyncSensor,
    VIRTUAL_HEARTBEAT_FLOOR_S,
    _Track,
)
from drivers.canopen.master_rx import MasterReceive

EMCY_COB_BASE = 0x80  # EMCY COB-ID = 0x80 + node id (CiA 301 default, 0x1014)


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
        # the receive path (master_rx.py), a part given the state it writes: the SYNC record and
        # the tracks; faults() and stats() read them and its counters
        self.rx = MasterReceive(clock, self.sync, self.timebase, self.log, self._tracks, grace_s)
        self._k_start = 0
        self._subscribed = False
        self.load: float | None = None
        for tr in self._tracks.values():
            tr.sensor.node.nmt.add_heartbeat_callback(self.rx.heartbeat_cb(tr))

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
            self.network.subscribe(SYNC_COB_ID, self.rx.sync_cb)
            for tr in self._tracks.values():
                self.network.subscribe(EMCY_COB_BASE + tr.sensor.node_id, self.rx.emcy_cb(tr))
            self._subscribed = True

    def _subscribe_pdos(self) -> None:
        """The TPDOs as commissioned (raw subscription: ~2 us per frame instead of ~14 us through
        canopen's PDO callbacks)."""
        for tr in self._tracks.values():
            s = tr.sensor
            for cb in list(self.network.subscribers.get(s.cob_id, [])):
                self.network.unsubscribe(s.cob_id, cb)
            self.network.subscribe(s.cob_id, self.rx.pdo_cb(tr))

    def _wait_heartbeats(self, ok: Callable[[_Track], bool], what: str) -> None:
        bad = self.rx.wait_heartbeats(ok, self.connect_timeout_s)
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

    def _bus_seen(self, now: float) -> float:
        """Up to when the bus is known to have carried frames: while the SYNC runs in real time,
        the latest SYNC's receipt, else now. A heartbeat is lost when it is older than its
        consumer time at that instant: a node silent while the bus carries the others' frames.
        A stall of the whole path (this host's receiving, its adapter, a starved simulated
        bench: every node late at once) is no node's fault; the rig's sensor timeout judges
        it, on the wall clock."""
        seen = self.rx.last_sync_wall_s
        if self.clock.virtual or seen is None or not self.sync.running:
            return now
        return min(now, seen)

    # ------------------------------------------------------------ running
    def start(self) -> None:
        self._k_start = self.rx.k + 1
        self.sync.start()

    def stop(self) -> None:
        self.sync.stop()

    def close(self) -> None:
        """Stop the SYNC and put the nodes back to pre-operational (they stop sending PDOs)."""
        self.stop()
        for s in self.sensors:
            with contextlib.suppress(Exception):  # bus already gone
                s.node.nmt.state = "PRE-OPERATIONAL"

    # ------------------------------------------------------------ receiving (the part's)
    def read_blocks(self) -> list[Block]:
        """One block per channel with every SYNC that became final since the last call
        (``MasterReceive.read_blocks``)."""
        return self.rx.read_blocks()

    def take_events(self) -> list[CanEvent]:
        """The events received since the last call."""
        return self.rx.take_events()

    def quanta(self) -> dict[str, tuple[float, float]]:
        """channel -> (scale, offset): its values are integer counts x scale + offset."""
        return {c: q for s in self.sensors for c, q in s.quanta().items()}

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
        seen = self._bus_seen(now)
        K = self.rx.k
        for tr in self._tracks.values():
            s = tr.sensor
            consumer_s = self._consumer_s(s)
            hb_s = self._heartbeat_consumer_s(s)
            ch = s.channels[0][0]
            if tr.hb_last is None or seen - tr.hb_last > hb_s:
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
        with self.rx.lock:
            for tr in self._tracks.values():
                tr.faults.clear()

    def stats(self) -> CanStats:
        with self.rx.lock:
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
            received = self.rx.k + 1 - self._k_start
        sp = self.sync
        slots = max(received - 1, 0) + self.rx.slots_missed
        return CanStats(
            sync=SyncCounts(
                sent=sp.sent,
                received=received,
                on_time=sp.on_time,
                skipped=sp.skipped,
                skips=list(sp.skips),
                # as seen on the bus, whoever timed the SYNC (a BCM job, the kernel)
                bus_slots=slots + 1 if received else 0,
                bus_on_time=self.rx.bus_on_time,
                bus_slots_missed=self.rx.slots_missed,
                bus_on_time_fraction=(self.rx.bus_on_time / (slots + 1) if received else None),
                bus_late_ms_hist=dict(zip(_LATE_LABELS, self.rx.late_hist.tolist())),
                bus_gap_max_s=self.rx.gap_max_s,
                reply_timeouts=sp.reply_timeouts,
                late_max_s=sp.late_max_s,
                rate_hz=sp.rate_hz,
                timer=sp.timer,
                timebase=self.timebase.mode,
                timebase_offset_s=self.timebase.offset_s,
            ),
            bus_load=self.load,
            events_dropped=self.rx.events_dropped,
            nodes=per,
        )
