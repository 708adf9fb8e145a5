"""A generic CiA 301 node engine for simulated CANopen devices.

One :class:`Node` is one object dictionary plus the behaviour CiA 301 gives it: NMT state machine,
boot-up and heartbeat, an SDO server, TPDOs (communication and mapping parameters with their
write rules), a SYNC consumer, an EMCY producer and store/restore. The product profiles in
`drivers.canopen.sim.products` are subclasses that add their own objects and hooks. A :class:`NodeSet`
puts several nodes on one :class:`Wire`, routes received frames to them, samples the plant once per
SYNC for all of them and owns the wall-clock timer thread (heartbeats, event timers, EMCY inhibit,
delayed SDO replies). The object dictionary and the CiA 301 constants (COB-IDs, abort codes, NMT)
are in `drivers.canopen.sim.od`.

This engine is written from CiA 301 (as summarised in ../shared/INSTRUMENTS.md §0) and, where that
leaves a choice, from how CANopenNode (301/CO_*.c) behaves; it was not fitted to any driver.

Units: times in the object dictionary as CiA 301 defines them (0x1017 and 0x18xx:05 in ms,
0x18xx:03 and 0x1015 in 100 µs, 0x1006/0x1007 in µs); times in Python in seconds. Scheduling uses
`time.monotonic()`; a frame's `timestamp` is bus time on the `time.time()` base, so the SYNC window
is measured as ``time.time() - sync.timestamp``.

Behaviour in brief (what a test against a node can rely on):

* Power-on and NMT reset node: every object back to its power-on value (the stored value if
  ``save`` was written to 0x1010:01, else the default), boot-up frame 0x700+id ``[0x00]``, then
  PRE-OPERATIONAL (OPERATIONAL where the product starts so). Reset communication does the same for
  0x1000-0x1FFF only. Either reset clears the error register, the error history and every active
  error condition; a product re-reports a persisting fault in its `on_boot`.
* Heartbeat 0x1017 [ms]: ``[state]`` on 0x700+id from the timer thread; a write takes effect at
  once (the first heartbeat right after the write). [A, as CANopenNode] a heartbeat is also sent
  at once on every NMT state change while the heartbeat is on.
* SDO server on 0x600+id -> 0x580+id: expedited and segmented upload/download; block transfer is
  not supported (abort 0x05040001). Requests with DLC != 8 are ignored (as CANopenNode). No SDO
  answer in STOPPED. Abort codes: see :class:`Abort`.
* SYNC consumer (COB-ID 0x1005, default 0x080): with 0x1019 = 0 a SYNC must have DLC 0, with
  0x1019 in 2..240 DLC 1 (the counter); otherwise EMCY 0x8240 (error register bit 4, [A]
  manufacturer byte 0 = the DLC received) and no PDO for that SYNC. [A] The condition is reset
  (EMCY 0x0000) by the next correctly sized SYNC; CANopenNode keeps it latched until a reset.
* TPDOs (only in OPERATIONAL), transmission types:
  0 = acyclic synchronous: [A] sampled at every SYNC and sent only if the payload differs from the
  last one sent; 1..240 = every n-th SYNC, [A] the first on the n-th SYNC after the PDO became
  valid (or the node became OPERATIONAL, or 0x18xx:02 was written), or, if 0x1019 != 0 and
  0x18xx:06 != 0, first on the SYNC whose counter equals 0x18xx:06 (CANopenNode's rule);
  254/255 = event driven: the event timer 0x18xx:05 [ms] (first frame at once when the PDO starts
  with a timer, as CANopenNode; [A] none with event timer 0), plus product-defined events;
  0x18xx:03 inhibit time [100 µs] applies to event driven PDOs only. 241..253 are refused
  (0x06090030; [A] RTR-only types 252/253 not supported, remote frames are ignored).
  DLC = sum of the mapped lengths; an empty mapping sends nothing.
  A synchronous TPDO is sampled at the SYNC's receive time (``rig_time(sync)``) and sent with
  ``unless_sync_after=sync_count``; one not ready within the 0x1007 window [µs] is not sent.
* PDO parameter write rules (CiA 301 / CANopenNode): 0x18xx:01 bits 11-28 must be zero for 11-bit
  IDs and the CAN-ID cannot change while the PDO is valid (0x06090030); :03 and :06 only while not
  valid (0x06090030); mapping 0x1Axx only while the PDO is not valid (0x06010000), entries only
  while :00 = 0 (0x06010000); an entry must name an existing (0x06020000 / 0x06090011), mappable
  object with its exact bit length (0x06040041; byte-aligned types only); :00 > 8 or a total above
  64 bit -> 0x06040042. [A] A PDO may be made valid with an empty mapping (it then sends nothing;
  CANopenNode refuses that).
* EMCY (COB-ID 0x1014, bit 31 = not valid; inhibit 0x1015 [100 µs], frames inside the inhibit time
  are queued): ``code UINT16 LE, error register 0x1001, 5 manufacturer bytes``. Error conditions
  are kept by name (`set_error` / `clear_error`): each new condition sends its code, each cleared
  one sends 0x0000 with the remaining register (as CANopenNode). 0x1001 bit 0 (generic) is set
  while any condition is active. 0x1003 keeps the newest codes first; writing 0 to :00 clears it.
* Store/restore: ``save`` (0x65766173) to 0x1010:01 copies the storable objects to non-volatile
  memory (survives resets and NMT), ``load`` (0x64616F6C) to 0x1011:01 forgets them so that the
  next reset brings the defaults back; a wrong signature aborts 0x08000020. Reading either :01
  gives 1 (saves/restores on command). A product can delay the ``save`` reply (`store_delay_s`).
* 0x1005 bit 30 (SYNC producer) is refused (0x06090030): [A] these nodes never produce SYNC.
  0x1006 is stored only ([A] no SYNC timeout supervision). Writing 0x1019 while 0x1006 != 0 ->
  0x08000022 (as CANopenNode). LSS (CiA 305), RPDOs, node guarding and TIME are not modelled.

Fault injection (the rig's and tests'): `silence` / `resume` ([A] a silenced node behaves as if
unplugged: it sends nothing and ignores what it receives, so it keeps its state), `stick` (every
TPDO repeats the payload it had when stuck), `bad_frames(dlc)` (TPDOs cut/padded to `dlc` bytes),
`emcy(code, register, data)` (one EMCY frame; 0x1001 takes `register`).

Transport: a :class:`Wire` carries frames out; frames come in through `NodeSet.on_frame(msg,
sync_count)`. A :class:`Hub` (drivers/canopen/sim/hub.py's CanHub) gives the set a port of its own;
:class:`BusWire` adapts any python-can bus (e.g. the virtual one) to the same seam.

Threads and cost: frames are handled in the thread that delivers them (the hub port's or the
notifier's), timers in one thread per set; one lock per set guards every node. Per SYNC a set
samples the plant once (lazily: only if some TPDO is due) and packs precomputed structs: six
nodes with seven type-1 TPDOs cost ~40 µs per SYNC through a null wire, ~15-20 % of one core at
1 kHz over the hub including its delivery (measured on the 2-core development machine).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Protocol, runtime_checkable, Self

import can

from drivers.canopen.sim.od import (
    Abort,
    EMCY_BASE,
    EMCY_NO_ERROR,
    EMCY_SYNC_LENGTH,
    ERR_COMMUNICATION,
    ERR_GENERIC,
    FRAME_29BIT,
    HEARTBEAT_BASE,
    MAX_MAPPED,
    MAX_PDO_BITS,
    NMT_COB_ID,
    NmtCommand,
    NmtState,
    ObjectDictionary,
    OdEntry,
    PDO_NOT_VALID,
    SDO_RX_BASE,
    SDO_TX_BASE,
    SIGNATURE_LOAD,
    SIGNATURE_SAVE,
    SYNC_COB_ID,
    SdoAbort,
    Value,
)
from drivers.core.threads import name_this_thread
from drivers.simkit.injection import scheduled_count

log = logging.getLogger(__name__)

INF = math.inf


def _worth_logging(count: int) -> bool:
    """Log the 1st, 2nd, 4th, 8th ... occurrence of a repeating failure (at 1 kHz a failure
    logged every time would flood the log)."""
    return count & (count - 1) == 0


# ---------------------------------------------------------------------------------- transport
class Wire(Protocol):
    """Where a node set's frames go. `unless_sync_after=n`: refuse (return False) if more than n
    SYNCs have been carried on the bus, i.e. a newer SYNC closed the window being answered."""

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool: ...


FrameSink = Callable[[can.Message, int], None]


@runtime_checkable
class Hub(Protocol):
    """A simulated bus that gives each attached party a port (drivers/canopen/sim/hub.py's CanHub):
    `attach(name, deliver, inline=True)` returns a :class:`Wire` and calls
    `deliver(msg, sync_count)` for every frame the other ports send, in the sender's thread (a
    node reacts to a frame as it is on the wire)."""

    def attach(self, name: str, deliver: FrameSink, *, inline: bool = False) -> Wire: ...


@runtime_checkable
class BurstWire(Protocol):
    """A wire that also carries several 11-bit frames back to back, all or none (the hub's port:
    drivers/canopen/sim/hub.py's `Port.send_burst`)."""

    def send_burst(
        self, frames: Sequence[tuple[int, bytes]], *, unless_sync_after: int | None = None
    ) -> bool: ...


@runtime_checkable
class ConnectableWire(Protocol):
    """A wire that delivers received frames itself once told where (e.g. :class:`BusWire`)."""

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool: ...

    def connect(self, on_frame: FrameSink) -> None: ...

    def disconnect(self) -> None: ...


class BusWire:
    """A :class:`Wire` over any python-can bus: a `can.Notifier` delivers every received frame to
    `on_frame(msg, sync_count)`; the SYNCs (11-bit ID `sync_cob_id`, data frames) are counted
    here, on receipt. `send` refuses a frame when `unless_sync_after` is below that count; it
    cannot know of a SYNC still queued in the bus, so on this adapter a late reply is only caught
    when it is sent from another thread than the receiving one. `poll_s`: the notifier's receive
    timeout [s] (how long `disconnect` may take). The caller owns (and shuts down) the bus."""

    def __init__(
        self, bus: can.BusABC, *, sync_cob_id: int = SYNC_COB_ID, poll_s: float = 0.05
    ) -> None:
        self.bus = bus
        self.sync_cob_id = sync_cob_id
        self.poll_s = poll_s
        self._count = 0
        self._lock = threading.Lock()
        self._sink: FrameSink | None = None
        self._notifier: can.Notifier | None = None
        self.send_errors = 0
        self.sink_errors = 0

    @property
    def sync_count(self) -> int:
        """SYNCs received so far."""
        return self._count

    def connect(self, on_frame: FrameSink) -> None:
        if self._notifier is not None:
            raise RuntimeError("BusWire already connected")
        self._sink = on_frame
        self._notifier = can.Notifier(self.bus, [self._receive], timeout=self.poll_s)

    def disconnect(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=max(1.0, 4 * self.poll_s))
            self._notifier = None
        self._sink = None

    def _receive(self, msg: can.Message) -> None:
        if (
            msg.arbitration_id == self.sync_cob_id
            and not msg.is_extended_id
            and not msg.is_remote_frame
            and not msg.is_error_frame
        ):
            with self._lock:
                self._count += 1
        sink = self._sink
        if sink is None:
            return
        try:
            sink(msg, self._count)
        except Exception:
            self.sink_errors += 1
            if _worth_logging(self.sink_errors):
                log.exception(
                    "node set failed on frame 0x%X (%d times)", msg.arbitration_id, self.sink_errors
                )

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool:
        with self._lock:
            if unless_sync_after is not None and self._count > unless_sync_after:
                return False
            try:
                self.bus.send(msg)
            except can.CanError:
                self.send_errors += 1
                return False
        return True


# ---------------------------------------------------------------------------------- node parts
@dataclass(slots=True)
class NodeStats:
    """Counters of one node (since construction)."""

    tpdo_sent: int = 0
    dropped_window: int = 0  # synchronous TPDO not ready within the 0x1007 window
    dropped_late: int = 0  # refused by the wire: a newer SYNC was already on the bus
    tx_refused: int = 0  # other frames the wire refused
    syncs: int = 0  # SYNCs seen in PRE-OPERATIONAL/OPERATIONAL
    sync_errors: int = 0  # SYNCs with the wrong DLC for 0x1019
    sdo_requests: int = 0
    sdo_aborts: int = 0
    emcy_sent: int = 0
    heartbeats: int = 0
    sample_errors: int = 0  # the plant sampler raised: no TPDO

    def copy(self) -> NodeStats:
        return NodeStats(**{f.name: getattr(self, f.name) for f in fields(self)})


class Tpdo:
    """Run-time view of one TPDO: its parameters decoded from the object dictionary (rebuilt on
    every write to them) and its transmission state."""

    __slots__ = (
        "number",
        "comm_index",
        "map_index",
        "_comm",
        "_map",
        "_od",
        "valid",
        "can_id",
        "extended",
        "ttype",
        "inhibit_s",
        "event_s",
        "start_value",
        "objects",
        "packer",
        "dlc",
        "countdown",
        "next_event",
        "last_tx",
        "last_payload",
        "stuck",
    )

    def __init__(self, od: ObjectDictionary, comm_index: int) -> None:
        self.number = comm_index - 0x1800 + 1
        self.comm_index = comm_index
        self.map_index = comm_index + 0x200
        self._od = od
        self._comm = {s: od.get(comm_index, s) for s in range(1, 7)}
        self._map = [od.get(self.map_index, s) for s in range(MAX_MAPPED + 1)]
        self.objects: tuple[OdEntry, ...] = ()
        self.packer: struct.Struct | None = None
        self.dlc = 0
        self.valid = False
        self.can_id = 0
        self.extended = False
        self.ttype = 255
        self.inhibit_s = 0.0
        self.event_s = 0.0
        self.start_value = 0
        self.stuck: bytes | None = None
        self.restart(time.monotonic())
        self.configure()

    def _int(self, sub: int, default: int = 0) -> int:
        e = self._comm.get(sub)
        return default if e is None else e.as_int

    @property
    def map_count(self) -> int:
        e = self._map[0]
        return 0 if e is None else e.as_int

    def mapping(self) -> list[int]:
        """0x1Axx:01..n as written (n = sub 0)."""
        return [e.as_int for e in self._map[1 : self.map_count + 1] if e is not None]

    def configure(self) -> None:
        """Decode the parameters from the object dictionary."""
        cob = self._int(1, PDO_NOT_VALID)
        self.valid = not cob & PDO_NOT_VALID
        self.extended = bool(cob & FRAME_29BIT)
        self.can_id = cob & (0x1FFFFFFF if self.extended else 0x7FF)
        self.ttype = self._int(2, 255)
        self.inhibit_s = self._int(3) * 100e-6
        self.event_s = self._int(5) * 1e-3
        self.start_value = self._int(6)
        objs: list[OdEntry] = []
        fmt = "<"
        for m in self.mapping():
            e = self._od.get(m >> 16, (m >> 8) & 0xFF)
            if e is None or e.dtype.pdo_bits != (m & 0xFF):
                objs = []
                fmt = "<"
                break
            objs.append(e)
            fmt += e.dtype.struct_char or ""
        self.objects = tuple(objs)
        self.packer = struct.Struct(fmt) if objs else None
        self.dlc = self.packer.size if self.packer else 0

    @property
    def synchronous(self) -> bool:
        return self.ttype <= 240

    def restart(self, now: float) -> None:
        """Forget the transmission state (PDO (re)started): the SYNC count begins anew, a PDO
        with an event timer sends at once."""
        self.countdown = -1
        self.next_event = now if self.event_s > 0 else INF
        self.last_tx = -INF
        self.last_payload: bytes | None = None

    def sync_tick(self, counter: int, overflow: int) -> bool:
        """One SYNC for a synchronous PDO: is it due? (type 0: always a candidate)."""
        n = self.ttype
        if n == 0:
            return True
        cd = self.countdown
        if cd < 0:
            if overflow and self.start_value:
                if counter != self.start_value:
                    return False
                self.countdown = n
                return True
            cd = n
        cd -= 1
        if cd <= 0:
            self.countdown = n
            return True
        self.countdown = cd
        return False

    def pack(self) -> bytes | None:
        p = self.packer
        if p is None:
            return None
        return p.pack(*[e.value for e in self.objects])


class NodeHost(Protocol):
    """What a node needs from the node set it sits in."""

    def transmit(self, msg: can.Message, unless_sync_after: int | None) -> bool: ...

    def schedule(self, at: float, action: Callable[[], None]) -> None: ...

    def wake(self) -> None: ...

    def routes_changed(self) -> None: ...

    def tick_sample(self) -> Mapping[str, float]: ...

    def sample_for(self, msg: can.Message) -> Mapping[str, float]: ...


@dataclass(slots=True)
class _Transfer:
    """An SDO segmented transfer in progress."""

    entry: OdEntry
    download: bool
    toggle: int = 0
    size: int | None = None
    data: bytearray = field(default_factory=bytearray)
    pos: int = 0


# ---------------------------------------------------------------------------------------- node
class Node:
    """One simulated CANopen device: object dictionary + CiA 301 behaviour.

    Product subclasses override the hooks: `refresh` (plant sample -> process objects),
    `check_write` / `after_write` (product write rules), `storable`, `starts_operational`,
    `on_boot`, `on_reset`, `product_deadline` / `product_timer` (own timed events), and list
    their process objects in `process_keys` (an SDO read of one refreshes it from the plant).

    All state is guarded by the node set's lock (one per set); public methods take it.
    """

    #: plant keys this node reads (for lookup by channel)
    channels: tuple[str, ...] = ()

    def __init__(
        self,
        node_id: int,
        od: ObjectDictionary,
        *,
        name: str = "",
        auto_operational: bool = False,
        heartbeat_on_state_change: bool = True,
        store_delay_s: float = 0.0,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node-ID {node_id} outside 1..127")
        self.node_id = node_id
        self.od = od
        self.name = name or f"node 0x{node_id:02X}"
        self.auto_operational = auto_operational
        self.heartbeat_on_state_change = heartbeat_on_state_change
        self.store_delay_s = store_delay_s
        self.process_keys: frozenset[tuple[int, int]] = frozenset()
        self.state = NmtState.INITIALISING
        self.stats = NodeStats()
        self._lock: threading.RLock = threading.RLock()
        self._host: NodeHost | None = None
        self._stored: dict[tuple[int, int], Value] = {}
        self._tpdos: dict[int, Tpdo] = {
            idx: Tpdo(od, idx)
            for idx in range(0x1800, 0x1A00)
            if od.has_index(idx) and od.has_index(idx + 0x200)
        }
        self._sync_pdos: tuple[Tpdo, ...] = ()
        self._event_pdos: tuple[Tpdo, ...] = ()
        self._e1001 = od.get(0x1001)
        self._e1005 = od.get(0x1005)
        self._e1007 = od.get(0x1007)
        self._e1014 = od.get(0x1014)
        self._e1015 = od.get(0x1015)
        self._e1017 = od.get(0x1017)
        self._e1019 = od.get(0x1019)
        self._history_len = sum(1 for s in range(1, 255) if (0x1003, s) in od)
        self._history: list[int] = []
        self._conditions: dict[str, tuple[int, int]] = {}  # name -> (EMCY code, register bits)
        self._emcy_queue: deque[bytes] = deque()
        self._emcy_ready = -INF
        self._hb_period = 0.0
        self._next_hb = INF
        self._deadline = INF
        self._sdo: _Transfer | None = None
        self._silent = False
        self._stick_next = False
        self._sticking = False
        self._bad_dlc: int | None = None

    # ------------------------------------------------------------------ hooks for products
    def refresh(self, sample: Mapping[str, float]) -> None:
        """Update the process objects from one plant sample (SI units, keys of the plant)."""

    def check_write(self, entry: OdEntry, value: Value) -> None:
        """Product write rules, checked before the generic CiA 301 ones; raise SdoAbort."""

    def after_write(self, entry: OdEntry, value: Value) -> None:
        """Called after a value was stored by SDO."""

    def storable(self, entry: OdEntry) -> bool:
        """Whether `save` keeps this entry (default: every rw/wo parameter except the
        store/restore commands and the error history)."""
        return (
            entry.access.writable
            and entry.index not in (0x1003, 0x1010, 0x1011)
            and entry.key not in self.process_keys
        )

    def starts_operational(self) -> bool:
        """Whether the node enters OPERATIONAL by itself after boot-up."""
        return self.auto_operational

    def on_boot(self) -> None:
        """Called after every boot-up (power-on, reset node, reset communication)."""

    def on_reset(self, application: bool) -> None:
        """Called after the values were reset (application = reset node / power-on)."""

    def product_deadline(self) -> float:
        """Next time [s, monotonic] the product wants `product_timer` called (INF: never)."""
        return INF

    def product_timer(self, now: float, ensure_refreshed: Callable[[], None]) -> Sequence[Tpdo]:
        """Product-timed work; returns event-driven TPDOs to send now. Call
        `ensure_refreshed()` before reading process objects (one plant sample per tick)."""
        return ()

    # ------------------------------------------------------------------ public API
    @property
    def error_register(self) -> int:
        return self._e1001.as_int if self._e1001 is not None else 0

    @property
    def sync_cob_id(self) -> int:
        return (self._e1005.as_int & 0x7FF) if self._e1005 is not None else SYNC_COB_ID

    def tpdo(self, number: int) -> Tpdo:
        """TPDO `number` (1-based)."""
        return self._tpdos[0x1800 + number - 1]

    @property
    def tpdos(self) -> tuple[Tpdo, ...]:
        return tuple(self._tpdos.values())

    def value(self, index: int, sub: int = 0) -> Value:
        with self._lock:
            return self.od.value(index, sub)

    def set_value(self, index: int, sub: int, value: Value) -> None:
        """Set an object's current value locally (the device's own application, not SDO)."""
        with self._lock:
            self.od[(index, sub)].value = value
            self._after_local_change(self.od[(index, sub)])

    def power_on(self) -> None:
        """Power-on: values from non-volatile memory or defaults, boot-up, PRE-OPERATIONAL."""
        with self._lock:
            self._reset(application=True)

    def silence(self) -> None:
        """Unplug: no frames out (heartbeat, PDO, SDO, EMCY), nothing processed in."""
        with self._lock:
            self._silent = True

    def resume(self) -> None:
        """Undo `silence`, `stick` and `bad_frames`."""
        with self._lock:
            self._silent = False
            self._stick_next = False
            self._sticking = False
            self._bad_dlc = None
            for p in self._tpdos.values():
                p.stuck = None

    def stick(self) -> None:
        """From the next TPDO on, every TPDO repeats the payload it had then."""
        with self._lock:
            self._stick_next = True

    def bad_frames(self, dlc: int | None) -> None:
        """TPDOs cut or zero-padded to `dlc` bytes (None: normal)."""
        with self._lock:
            self._bad_dlc = dlc

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """One fault of the rig file's schedule (drivers.bench.rigfile.CAN_FAULTS): "silent",
        "resume", "stuck", "bad_frames" (DLC `value`), "emcy" (error code `value`)."""
        if fault == "silent":
            self.silence()
        elif fault == "resume":
            self.resume()
        elif fault == "stuck":
            self.stick()
        elif fault == "bad_frames":
            self.bad_frames(scheduled_count(fault, value))
        elif fault == "emcy":
            code = scheduled_count(fault, value)
            self.set_error(f"scheduled 0x{code:04X}", code, 0x01)
        else:
            raise ValueError(fault)

    def emcy(self, code: int, register: int, data: bytes = b"") -> None:
        """Send one EMCY frame (fault injection); 0x1001 takes `register`."""
        with self._lock:
            if self._e1001 is not None:
                self._e1001.value = register & 0xFF
            if code:
                self._push_history(code)
            self._emit_emcy(code, register, data)

    def set_error(self, name: str, code: int, register_bits: int, data: bytes = b"") -> None:
        """Raise error condition `name` (no-op if active): EMCY `code`, register bits set."""
        with self._lock:
            if name in self._conditions:
                return
            self._conditions[name] = (code, register_bits)
            self._update_register()
            self._push_history(code)
            self._emit_emcy(code, self.error_register, data)

    def clear_error(self, name: str) -> None:
        """Clear condition `name` (no-op if not active): EMCY 0x0000 with the remaining register."""
        with self._lock:
            if self._conditions.pop(name, None) is None:
                return
            self._update_register()
            self._emit_emcy(EMCY_NO_ERROR, self.error_register, b"")

    def has_error(self, name: str) -> bool:
        return name in self._conditions

    # ------------------------------------------------------------------ attach / send
    def _attach(self, host: NodeHost, lock: threading.RLock) -> None:
        self._host = host
        self._lock = lock

    def _send(
        self,
        cob_id: int,
        data: bytes,
        *,
        extended: bool = False,
        unless_sync_after: int | None = None,
    ) -> bool:
        if self._silent or self._host is None:
            return False
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=extended)
        return self._host.transmit(msg, unless_sync_after)

    def _send_heartbeat(self) -> None:
        if self._send(HEARTBEAT_BASE + self.node_id, bytes((self.state,))):
            self.stats.heartbeats += 1

    # ------------------------------------------------------------------ NMT
    def on_nmt(self, msg: can.Message) -> None:
        """NMT frame [cmd, node] (node 0 = all)."""
        if self._silent or msg.dlc != 2 or self.state is NmtState.INITIALISING:
            return
        cmd, target = msg.data[0], msg.data[1]
        if target not in (0, self.node_id):
            return
        if cmd == NmtCommand.START:
            self._set_state(NmtState.OPERATIONAL)
        elif cmd == NmtCommand.STOP:
            self._set_state(NmtState.STOPPED)
        elif cmd == NmtCommand.PRE_OPERATIONAL:
            self._set_state(NmtState.PRE_OPERATIONAL)
        elif cmd == NmtCommand.RESET_NODE:
            self._reset(application=True)
        elif cmd == NmtCommand.RESET_COMMUNICATION:
            self._reset(application=False)

    def _set_state(self, new: NmtState) -> None:
        if new is self.state:
            return
        self.state = new
        now = time.monotonic()
        if new is NmtState.OPERATIONAL:
            for p in self._tpdos.values():
                p.restart(now)
        else:
            self._sdo = None if new is NmtState.STOPPED else self._sdo
        self._rebuild_pdo_lists()
        if self._hb_period > 0 and self.heartbeat_on_state_change:
            self._send_heartbeat()
            self._next_hb = now + self._hb_period
        self._plan()

    def _reset(self, application: bool) -> None:
        """Reset node (application) or reset communication, then boot."""
        self._sdo = None
        for e in self.od:
            if application or 0x1000 <= e.index <= 0x1FFF:
                e.value = self._stored.get(e.key, e.default)
        self._conditions.clear()
        self._history.clear()
        self._sync_history_entries()
        if self._e1001 is not None:
            self._e1001.value = 0
        self._emcy_queue.clear()
        self._emcy_ready = -INF
        now = time.monotonic()
        for p in self._tpdos.values():
            p.configure()
            p.stuck = None
            p.restart(now)
        self.on_reset(application)
        # boot: INITIALISING -> boot-up frame -> PRE-OPERATIONAL (or OPERATIONAL)
        self.state = NmtState.INITIALISING
        self._send(HEARTBEAT_BASE + self.node_id, b"\x00")
        self.state = NmtState.OPERATIONAL if self.starts_operational() else NmtState.PRE_OPERATIONAL
        self._hb_period = self._heartbeat_s()
        self._next_hb = now + self._hb_period if self._hb_period > 0 else INF
        self._rebuild_pdo_lists()
        if self._host is not None:
            self._host.routes_changed()
        self.on_boot()
        self._plan()

    def _heartbeat_s(self) -> float:
        return self._e1017.as_int * 1e-3 if self._e1017 is not None else 0.0

    # ------------------------------------------------------------------ EMCY
    def _update_register(self) -> None:
        reg = 0
        for _, bits in self._conditions.values():
            reg |= bits
        if self._conditions:
            reg |= ERR_GENERIC
        if self._e1001 is not None:
            self._e1001.value = reg

    def _push_history(self, code: int) -> None:
        if not self._history_len or not code:
            return
        self._history.insert(0, code & 0xFFFF)
        del self._history[self._history_len :]
        self._sync_history_entries()

    def _sync_history_entries(self) -> None:
        if not self._history_len:
            return
        self.od[(0x1003, 0)].value = len(self._history)
        for i in range(1, self._history_len + 1):
            self.od[(0x1003, i)].value = self._history[i - 1] if i <= len(self._history) else 0

    def _emit_emcy(self, code: int, register: int, data: bytes) -> None:
        payload = struct.pack("<HB", code & 0xFFFF, register & 0xFF) + (bytes(data) + bytes(5))[:5]
        now = time.monotonic()
        if self._emcy_queue or now < self._emcy_ready:
            self._emcy_queue.append(payload)
            if len(self._emcy_queue) == 1 and self._host is not None:
                self._host.schedule(self._emcy_ready, self._flush_emcy)
            return
        self._send_emcy(payload, now)

    def _send_emcy(self, payload: bytes, now: float) -> None:
        cob = self._e1014.as_int if self._e1014 is not None else EMCY_BASE + self.node_id
        if cob & PDO_NOT_VALID:
            return
        if self._send(cob & 0x7FF, payload):
            self.stats.emcy_sent += 1
        inhibit = self._e1015.as_int * 100e-6 if self._e1015 is not None else 0.0
        self._emcy_ready = now + inhibit

    def _flush_emcy(self) -> None:
        now = time.monotonic()
        while self._emcy_queue and now >= self._emcy_ready:
            self._send_emcy(self._emcy_queue.popleft(), now)
        if self._emcy_queue and self._host is not None:
            self._host.schedule(self._emcy_ready, self._flush_emcy)

    # ------------------------------------------------------------------ PDO bookkeeping
    def _rebuild_pdo_lists(self) -> None:
        if self.state is NmtState.OPERATIONAL:
            valid = [p for p in self._tpdos.values() if p.valid and p.packer is not None]
        else:
            valid = []
        self._sync_pdos = tuple(p for p in valid if p.synchronous)
        self._event_pdos = tuple(p for p in valid if not p.synchronous)

    def _plan(self) -> None:
        d = self._next_hb if self._hb_period > 0 else INF
        for p in self._event_pdos:
            d = min(d, p.next_event)
        pd = self.product_deadline()
        self._deadline = min(d, pd)
        if self._host is not None:
            self._host.wake()

    def _payload(self, pdo: Tpdo) -> bytes | None:
        """Pack a TPDO, applying `stick` and `bad_frames`; None if nothing to send."""
        try:
            payload = pdo.pack()
        except (struct.error, OverflowError):  # a value outside its type
            self.stats.sample_errors += 1
            return None
        if payload is None:
            return None
        if pdo.ttype == 0 and payload == pdo.last_payload:
            return None
        pdo.last_payload = payload
        if self._stick_next:
            for p in self._tpdos.values():
                p.stuck = None
            self._stick_next = False
            self._sticking = True
        if self._sticking:
            if pdo.stuck is None:
                pdo.stuck = payload
            payload = pdo.stuck
        if self._bad_dlc is not None:
            payload = (payload + bytes(8))[: self._bad_dlc]
        return payload

    # ------------------------------------------------------------------ SYNC
    def sync_due(self, msg: can.Message) -> list[Tpdo] | None:
        """A SYNC arrived: check its length against 0x1019 and return the synchronous TPDOs due
        (None if none). Fast path: called for every SYNC."""
        if self._silent:
            return None
        state = self.state
        if state is not NmtState.OPERATIONAL and state is not NmtState.PRE_OPERATIONAL:
            return None
        self.stats.syncs += 1
        e = self._e1019
        overflow = e.as_int if e is not None else 0
        dlc = msg.dlc
        if (dlc != 0) if overflow == 0 else (dlc != 1):
            self.stats.sync_errors += 1
            self.set_error("sync length", EMCY_SYNC_LENGTH, ERR_COMMUNICATION, bytes((dlc,)))
            return None
        if self._conditions and "sync length" in self._conditions:
            self.clear_error("sync length")
        if not self._sync_pdos:
            return None
        counter = msg.data[0] if overflow else 0
        due: list[Tpdo] | None = None
        for p in self._sync_pdos:
            if p.sync_tick(counter, overflow):
                if due is None:
                    due = [p]
                else:
                    due.append(p)
        return due

    def sync_frames(
        self, due: Sequence[Tpdo], sample: Mapping[str, float], sync: can.Message, sync_count: int
    ) -> list[tuple[int, bytes]]:
        """:meth:`send_sync`'s frames, for the node set to send in one burst with the other nodes'
        (:meth:`count_burst` then counts them): the due 11-bit TPDOs as (COB-ID, payload); a
        29-bit one is sent here and now, as `send_sync` sends it."""
        if not self._refreshed(sample):
            return []
        out: list[tuple[int, bytes]] = []
        for p, payload in self._in_window(due, sync):
            if not p.extended:
                out.append((p.can_id, payload))
            elif self._send(p.can_id, payload, extended=True, unless_sync_after=sync_count):
                self.stats.tpdo_sent += 1
            elif not self._silent:
                self.stats.dropped_late += 1
        return out

    def _refreshed(self, sample: Mapping[str, float]) -> bool:
        """The node's process values refreshed from `sample`; False (counted, logged now and
        then) if that failed: the node sends nothing on this SYNC."""
        try:
            self.refresh(sample)
        except Exception:
            self.stats.sample_errors += 1
            if _worth_logging(self.stats.sample_errors):
                log.exception("%s: refresh failed (%d times)", self.name, self.stats.sample_errors)
            return False
        return True

    def _in_window(self, due: Sequence[Tpdo], sync: can.Message) -> Iterator[tuple[Tpdo, bytes]]:
        """The due TPDOs with their payloads, those past the synchronous window (0x1007) after
        the SYNC counted as dropped and left out."""
        w = self._e1007
        window = w.as_int * 1e-6 if w is not None else 0.0
        for p in due:
            payload = self._payload(p)
            if payload is None:
                continue
            if window and time.time() - sync.timestamp > window:
                self.stats.dropped_window += 1
                continue
            yield p, payload

    def count_burst(self, frames: int, sent: bool) -> None:
        """`frames` TPDOs of :meth:`sync_frames` sent (or refused: a newer SYNC was on the bus)."""
        if sent:
            self.stats.tpdo_sent += frames
        elif not self._silent:
            self.stats.dropped_late += frames

    def send_sync(
        self, due: Sequence[Tpdo], sample: Mapping[str, float], sync: can.Message, sync_count: int
    ) -> None:
        """Send the due synchronous TPDOs with the process values of `sample` (taken at the
        SYNC's receive time), each refused by the wire if a newer SYNC is on the bus."""
        if not self._refreshed(sample):
            return
        for p, payload in self._in_window(due, sync):
            if self._send(p.can_id, payload, extended=p.extended, unless_sync_after=sync_count):
                self.stats.tpdo_sent += 1
            elif not self._silent:
                self.stats.dropped_late += 1

    # ------------------------------------------------------------------ timers
    def _on_timer(self, now: float) -> None:
        """Timer thread: heartbeat, event timers, product events."""
        if self._hb_period > 0 and now >= self._next_hb:
            self._send_heartbeat()
            nxt = self._next_hb + self._hb_period
            self._next_hb = nxt if nxt > now else now + self._hb_period
        due: list[Tpdo] = []
        for p in self._event_pdos:
            if p.next_event <= now:
                due.append(p)
                if p.event_s > 0:
                    nxt = p.next_event + p.event_s
                    p.next_event = nxt if nxt > now else now + p.event_s
                else:
                    p.next_event = INF
        refreshed = False

        def ensure_refreshed() -> None:
            nonlocal refreshed
            if not refreshed:
                refreshed = True
                assert self._host is not None
                self.refresh(self._host.tick_sample())

        try:
            for p in self.product_timer(now, ensure_refreshed):
                if p not in due and p in self._event_pdos:
                    due.append(p)
            if due:
                ensure_refreshed()
        except Exception:
            self.stats.sample_errors += 1
            if _worth_logging(self.stats.sample_errors):
                log.exception("%s: sampling failed (%d times)", self.name, self.stats.sample_errors)
            due = []
        for p in due:
            ready = p.last_tx + p.inhibit_s
            if now < ready:  # inside the inhibit time: later
                p.next_event = min(p.next_event, ready)
                continue
            payload = self._payload(p)
            if payload is None:
                continue
            p.last_tx = now
            if self._send(p.can_id, payload, extended=p.extended):
                self.stats.tpdo_sent += 1
            elif not self._silent:
                self.stats.tx_refused += 1
        self._plan()

    # ------------------------------------------------------------------ SDO server
    def on_sdo(self, msg: can.Message, sample: Callable[[], Mapping[str, float]]) -> None:
        """An SDO request (0x600+id). `sample()` gives the plant at the request's time."""
        if self._silent:
            return
        if self.state is not NmtState.PRE_OPERATIONAL and self.state is not NmtState.OPERATIONAL:
            return
        data = bytes(msg.data)
        if len(data) != 8:
            return
        self.stats.sdo_requests += 1
        cs = data[0] >> 5
        if cs == 4:  # abort from the client
            self._sdo = None
            return
        index, sub = struct.unpack_from("<HB", data, 1)
        delay = 0.0
        try:
            if cs == 1:
                reply, delay = self._sdo_initiate_download(data, index, sub)
            elif cs == 0:
                reply, delay = self._sdo_download_segment(data)
            elif cs == 2:
                reply = self._sdo_initiate_upload(index, sub, sample)
            elif cs == 3:
                reply = self._sdo_upload_segment(data)
            else:  # block transfer and reserved
                raise SdoAbort(Abort.COMMAND)
        except SdoAbort as a:
            t = self._sdo
            if cs in (0, 3) and t is not None:
                index, sub = t.entry.index, t.entry.sub
            elif cs in (0, 3):
                index, sub = 0, 0
            self._sdo = None
            self.stats.sdo_aborts += 1
            reply = struct.pack("<BHBI", 0x80, index, sub, a.code)
            delay = 0.0
        cob = SDO_TX_BASE + self.node_id
        if delay > 0 and self._host is not None:

            def answer() -> None:
                self._send(cob, reply)

            self._host.schedule(time.monotonic() + delay, answer)
        else:
            self._send(cob, reply)

    def _sdo_initiate_download(self, data: bytes, index: int, sub: int) -> tuple[bytes, float]:
        self._sdo = None
        entry = self.od.find(index, sub)
        if not entry.access.writable:
            raise SdoAbort(Abort.READ_ONLY)
        expedited, size_given = data[0] & 0x02, data[0] & 0x01
        ok = struct.pack("<BHB4x", 0x60, index, sub)
        if expedited:
            if size_given:
                payload = data[4 : 8 - ((data[0] >> 2) & 0x03)]
            else:  # size not indicated: the type's size
                n = entry.dtype.size
                payload = data[4 : 4 + n] if n is not None and n <= 4 else data[4:8]
            return ok, self._download(entry, payload)
        size = struct.unpack_from("<I", data, 4)[0] if size_given else None
        n = entry.dtype.size
        if size is not None and n is not None and size != n:
            raise SdoAbort(Abort.LENGTH)
        self._sdo = _Transfer(entry, download=True, size=size)
        return ok, 0.0

    def _sdo_download_segment(self, data: bytes) -> tuple[bytes, float]:
        t = self._sdo
        if t is None or not t.download:
            raise SdoAbort(Abort.COMMAND)
        toggle = data[0] & 0x10
        if toggle != t.toggle:
            raise SdoAbort(Abort.TOGGLE)
        unused = (data[0] >> 1) & 0x07
        t.data += data[1 : 8 - unused]
        if t.size is not None and len(t.data) > t.size:
            raise SdoAbort(Abort.LENGTH)
        t.toggle ^= 0x10
        reply = bytes((0x20 | toggle,)) + bytes(7)
        delay = 0.0
        if data[0] & 0x01:  # last segment
            if t.size is not None and len(t.data) != t.size:
                raise SdoAbort(Abort.LENGTH)
            delay = self._download(t.entry, bytes(t.data))
            self._sdo = None
        return reply, delay

    def _sdo_initiate_upload(
        self, index: int, sub: int, sample: Callable[[], Mapping[str, float]]
    ) -> bytes:
        self._sdo = None
        entry = self.od.find(index, sub)
        if not entry.access.readable:
            raise SdoAbort(Abort.WRITE_ONLY)
        raw = self._upload(entry, sample)
        n = len(raw)
        if 0 < n <= 4:
            return struct.pack("<BHB", 0x43 | ((4 - n) << 2), index, sub) + raw + bytes(4 - n)
        self._sdo = _Transfer(entry, download=False, size=n, data=bytearray(raw))
        return struct.pack("<BHBI", 0x41, index, sub, n)

    def _sdo_upload_segment(self, data: bytes) -> bytes:
        t = self._sdo
        if t is None or t.download:
            raise SdoAbort(Abort.COMMAND)
        toggle = data[0] & 0x10
        if toggle != t.toggle:
            raise SdoAbort(Abort.TOGGLE)
        chunk = bytes(t.data[t.pos : t.pos + 7])
        t.pos += len(chunk)
        last = t.pos >= len(t.data)
        t.toggle ^= 0x10
        if last:
            self._sdo = None
        return (
            bytes((toggle | ((7 - len(chunk)) << 1) | int(last),)) + chunk + bytes(7 - len(chunk))
        )

    def _upload(self, entry: OdEntry, sample: Callable[[], Mapping[str, float]]) -> bytes:
        idx, sub = entry.index, entry.sub
        if idx in (0x1010, 0x1011) and sub >= 1:
            return entry.encode(1)  # bit 0: on command
        if idx == 0x1003 and sub >= 1 and sub > len(self._history):
            raise SdoAbort(Abort.NO_DATA)
        if entry.key in self.process_keys:
            try:
                self.refresh(sample())
            except Exception:  # noqa: BLE001 - the plant failed
                self.stats.sample_errors += 1
                raise SdoAbort(Abort.HARDWARE) from None
        return entry.encode()

    def _download(self, entry: OdEntry, payload: bytes) -> float:
        """Check and store one SDO download; returns the reply delay [s]."""
        n = entry.dtype.size
        if n is not None and len(payload) != n:
            raise SdoAbort(Abort.LENGTH)
        value = entry.decode(payload)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if (entry.low is not None and value < entry.low) or (
                entry.high is not None and value > entry.high
            ):
                raise SdoAbort(Abort.VALUE)
        if entry.index in (0x1010, 0x1011) and entry.sub >= 1:
            return self._store_command(entry, int(value))
        self.check_write(entry, value)
        self._check_write_cia301(entry, value)
        entry.value = value
        self._after_write_cia301(entry)
        self.after_write(entry, value)
        return 0.0

    def _store_command(self, entry: OdEntry, signature: int) -> float:
        sub = entry.sub
        lo, hi = {1: (0x0000, 0xFFFF), 2: (0x1000, 0x1FFF), 3: (0x6000, 0x9FFF)}.get(
            sub, (0x2000, 0x5FFF)
        )
        chosen = [e for e in self.od if lo <= e.index <= hi and self.storable(e)]
        if entry.index == 0x1010:
            if signature != SIGNATURE_SAVE:
                raise SdoAbort(Abort.CANNOT_STORE)
            for e in chosen:
                self._stored[e.key] = e.value
            return self.store_delay_s
        if signature != SIGNATURE_LOAD:
            raise SdoAbort(Abort.CANNOT_STORE)
        for e in chosen:
            self._stored.pop(e.key, None)
        return 0.0

    def _check_write_cia301(self, entry: OdEntry, value: Value) -> None:
        idx, sub = entry.index, entry.sub
        v = int(value) if isinstance(value, (int, bool)) else 0
        if idx == 0x1003:
            if v != 0:
                raise SdoAbort(Abort.VALUE)
        elif idx == 0x1005:
            if v & ~0x7FF:
                raise SdoAbort(Abort.VALUE)  # no SYNC production, 11-bit only
        elif idx == 0x1014:
            if v & 0x7FFFF800:
                raise SdoAbort(Abort.VALUE)
            cur = entry.as_int
            if not cur & PDO_NOT_VALID and not v & PDO_NOT_VALID and (v & 0x7FF) != (cur & 0x7FF):
                raise SdoAbort(Abort.VALUE)
        elif idx == 0x1019:
            if v == 1 or v > 240:
                raise SdoAbort(Abort.VALUE)
            p = self.od.get(0x1006)
            if p is not None and p.value:
                raise SdoAbort(Abort.DEVICE_STATE)
        elif 0x1800 <= idx <= 0x19FF:
            pdo = self._tpdos.get(idx)
            if pdo is None:
                return
            if sub == 1:
                ext = bool(v & FRAME_29BIT)
                if not ext and v & 0x1FFFF800:
                    raise SdoAbort(Abort.VALUE)
                new_valid = not v & PDO_NOT_VALID
                new_id = v & (0x1FFFFFFF if ext else 0x7FF)
                if pdo.valid and new_valid and (new_id != pdo.can_id or ext != pdo.extended):
                    raise SdoAbort(Abort.VALUE)
            elif sub == 2:
                if 241 <= v <= 253:
                    raise SdoAbort(Abort.VALUE)
            elif sub == 3:
                if pdo.valid:
                    raise SdoAbort(Abort.VALUE)
            elif sub == 6 and (pdo.valid or v > 240):
                raise SdoAbort(Abort.VALUE)
        elif 0x1A00 <= idx <= 0x1BFF:
            pdo = self._tpdos.get(idx - 0x200)
            if pdo is None:
                return
            if pdo.valid:
                raise SdoAbort(Abort.UNSUPPORTED)
            if sub == 0:
                if v > MAX_MAPPED:
                    raise SdoAbort(Abort.PDO_LENGTH)
                bits = 0
                for s in range(1, v + 1):
                    e = self.od.get(idx, s)
                    if e is None:
                        raise SdoAbort(Abort.PDO_LENGTH)
                    m = e.as_int
                    if m == 0:
                        raise SdoAbort(Abort.NOT_MAPPABLE)
                    self._mappable(m)
                    bits += m & 0xFF
                if bits > MAX_PDO_BITS:
                    raise SdoAbort(Abort.PDO_LENGTH)
            else:
                if pdo.map_count != 0:
                    raise SdoAbort(Abort.UNSUPPORTED)
                if v:
                    self._mappable(v)

    def _mappable(self, m: int) -> OdEntry:
        """Check one mapping entry: object exists, is mappable, length = its type's bits."""
        e = self.od.find(m >> 16, (m >> 8) & 0xFF)
        if not e.pdo_mappable or not e.access.readable or e.dtype.pdo_bits != (m & 0xFF):
            raise SdoAbort(Abort.NOT_MAPPABLE)
        return e

    def _after_write_cia301(self, entry: OdEntry) -> None:
        self._after_local_change(entry)

    def _after_local_change(self, entry: OdEntry) -> None:
        idx, sub = entry.index, entry.sub
        now = time.monotonic()
        if 0x1800 <= idx <= 0x1BFF:
            pdo = self._tpdos.get(idx if idx < 0x1A00 else idx - 0x200)
            if pdo is not None:
                was_valid, was_type, was_event = pdo.valid, pdo.ttype, pdo.event_s
                pdo.configure()
                if (pdo.valid and not was_valid) or pdo.ttype != was_type:
                    pdo.restart(now)
                elif pdo.event_s != was_event:
                    pdo.next_event = now + pdo.event_s if pdo.event_s > 0 else INF
                self._rebuild_pdo_lists()
        elif idx == 0x1017:
            self._hb_period = self._heartbeat_s()
            self._next_hb = now if self._hb_period > 0 else INF
        elif idx == 0x1003 and sub == 0:
            self._history.clear()
            self._sync_history_entries()
        elif idx == 0x1005 and self._host is not None:
            self._host.routes_changed()
        self._plan()


# ------------------------------------------------------------------------------------ node set
class NodeSet:
    """Nodes on one wire: routes frames, samples the plant once per SYNC, runs the timers.

    `wire`: a :class:`Wire`; or a :class:`Hub`, to which `start` attaches a port named
    `port_name` (closed again by `close`); or a function that is given this set's frame sink
    (`on_frame`) and returns the wire (e.g. ``lambda sink: hub.attach("sim", sink)``); a wire with
    `connect` / `disconnect` (:class:`BusWire`) is connected in `start` and disconnected in
    `close`. A plain Wire must get its received frames to `on_frame` by the caller's means.
    `sampler(t)`: the plant's values at rig time t [s] (keys as in drivers/simkit/plant.py, SI);
    `rig_time(msg)`: rig time [s] of a frame's bus timestamp. Event-driven TPDOs sample at
    ``rig_time(can.Message(timestamp=time.time()))``; an SDO read of a process object at the
    request's rig time.
    """

    def __init__(
        self,
        wire: Wire | Hub | Callable[[FrameSink], Wire],
        nodes: Iterable[Node],
        sampler: Callable[[float], Mapping[str, float]],
        rig_time: Callable[[can.Message], float],
        *,
        port_name: str = "can-nodes",
    ) -> None:
        self._nodes: tuple[Node, ...] = tuple(nodes)
        self._by_id: dict[int, Node] = {}
        self._by_name: dict[str, Node] = {}
        for n in self._nodes:
            if n.node_id in self._by_id:
                raise ValueError(f"node-ID 0x{n.node_id:02X} used twice")
            self._by_id[n.node_id] = n
        for n in self._nodes:  # names first, channels may not shadow
            self._by_name[n.name] = n
        for n in self._nodes:
            for ch in n.channels:
                self._by_name.setdefault(ch, n)
        self._wire_arg = wire
        self.port_name = port_name
        self._wire: Wire | None = None
        self._connected: ConnectableWire | None = None
        self._attached: Wire | None = None
        self._burst: BurstWire | None = None  # the wire, if it carries a SYNC's answers at once
        self._sampler = sampler
        self._rig_time = rig_time
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._sdo_routes: dict[int, Node] = {SDO_RX_BASE + n.node_id: n for n in self._nodes}
        self._sync_routes: dict[int, tuple[Node, ...]] = {}
        self._tick: Mapping[str, float] | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        self._started = False
        self.sync_samples = 0  # plant samples taken for SYNCs
        self.sampler_errors = 0
        self.timer_errors = 0
        for n in self._nodes:
            n._attach(self, self._lock)
        self._rebuild_routes()

    # ------------------------------------------------------------------ lookup
    @property
    def nodes(self) -> tuple[Node, ...]:
        return self._nodes

    def node(self, node_id: int) -> Node:
        return self._by_id[node_id]

    def __getitem__(self, name: str) -> Node:
        """Node by its name or by a plant channel it reads."""
        return self._by_name[name]

    def __iter__(self) -> Iterator[Node]:
        return iter(self._nodes)

    def stats(self) -> dict[str, NodeStats]:
        """Snapshot of every node's counters, by node name."""
        with self._lock:
            return {n.name: n.stats.copy() for n in self._nodes}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Connect the wire, power on every node (boot-up, PRE-OPERATIONAL), start the timers."""
        if self._started:
            raise RuntimeError("NodeSet already started")
        self._started = True
        w = self._wire_arg
        if isinstance(w, ConnectableWire):
            self._wire = w
            w.connect(self.on_frame)
            self._connected = w
        elif isinstance(w, Hub):
            self._wire = self._attached = w.attach(self.port_name, self.on_frame, inline=True)
        elif hasattr(w, "send"):
            self._wire = w  # type: ignore[assignment]
        else:
            self._wire = w(self.on_frame)  # type: ignore[operator]
        self._burst = self._wire if isinstance(self._wire, BurstWire) else None
        with self._lock:
            for n in self._nodes:
                n.power_on()
        self._thread = threading.Thread(target=self._run, name="cia301-timers", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the timer thread (promptly) and disconnect a wire connected by `start`."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._connected is not None:
            self._connected.disconnect()
            self._connected = None
        if self._attached is not None:
            close = getattr(self._attached, "close", None)
            if callable(close):
                close()
            self._attached = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ host interface
    def transmit(self, msg: can.Message, unless_sync_after: int | None) -> bool:
        w = self._wire
        if w is None or self._closed:
            return False
        try:
            return w.send(msg, unless_sync_after=unless_sync_after)
        except can.CanError:
            return False

    def schedule(self, at: float, action: Callable[[], None]) -> None:
        """Run `action` (under the lock) at monotonic time `at` [s] in the timer thread."""
        with self._cv:
            heapq.heappush(self._heap, (at, next(self._seq), action))
            self._cv.notify_all()

    def wake(self) -> None:
        """A node's deadline may have moved earlier: let the timer thread look again."""
        with self._cv:
            self._cv.notify_all()

    def routes_changed(self) -> None:
        """A node's SYNC COB-ID (0x1005) may have changed."""
        self._rebuild_routes()

    def tick_sample(self) -> Mapping[str, float]:
        if self._tick is None:
            self._tick = self._sampler(self._rig_time(can.Message(timestamp=time.time())))
        return self._tick

    def sample_for(self, msg: can.Message) -> Mapping[str, float]:
        return self._sampler(self._rig_time(msg))

    def _rebuild_routes(self) -> None:
        routes: dict[int, list[Node]] = {}
        for n in self._nodes:
            routes.setdefault(n.sync_cob_id, []).append(n)
        self._sync_routes = {k: tuple(v) for k, v in routes.items()}

    # ------------------------------------------------------------------ frames in
    def on_frame(self, msg: can.Message, sync_count: int) -> None:
        """A frame carried on the bus; `sync_count` = SYNCs carried up to and including it."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cid = msg.arbitration_id
        with self._lock:
            if self._closed:
                return
            if msg.is_extended_id:
                return
            sync_nodes = self._sync_routes.get(cid)
            if sync_nodes is not None:
                self._on_sync(msg, sync_count, sync_nodes)
                return
            if cid == NMT_COB_ID:
                for n in self._nodes:
                    n.on_nmt(msg)
                return
            node = self._sdo_routes.get(cid)
            if node is not None:
                node.on_sdo(msg, lambda: self.sample_for(msg))

    def _on_sync(self, msg: can.Message, sync_count: int, nodes: tuple[Node, ...]) -> None:
        """Every due node's TPDOs from one plant sample; on a wire that carries bursts (the
        hub's port) all of them in one, in node order, as they would have gone one by one."""
        sample: Mapping[str, float] | None = None
        burst = self._burst if not self._closed else None
        frames: list[tuple[int, bytes]] = []
        counted: list[tuple[Node, int]] = []
        for n in nodes:
            due = n.sync_due(msg)
            if not due:
                continue
            if sample is None:
                try:
                    sample = self._sampler(self._rig_time(msg))
                except Exception:
                    self.sampler_errors += 1
                    if _worth_logging(self.sampler_errors):
                        log.exception(
                            "sampler failed for SYNC %d (%d times)", sync_count, self.sampler_errors
                        )
                    for m in nodes:
                        m.stats.sample_errors += 1
                    return
                self.sync_samples += 1
            if burst is None:
                n.send_sync(due, sample, msg, sync_count)
                continue
            got = n.sync_frames(due, sample, msg, sync_count)
            if got:
                frames += got
                counted.append((n, len(got)))
        if frames:
            assert burst is not None
            try:
                sent = burst.send_burst(frames, unless_sync_after=sync_count)
            except can.CanError:
                sent = False
            for n, k in counted:
                n.count_burst(k, sent)

    # ------------------------------------------------------------------ timer thread
    def _run(self) -> None:
        name_this_thread("can-nodes")
        with self._cv:
            while not self._closed:
                now = time.monotonic()
                deadline = INF
                for n in self._nodes:
                    deadline = min(deadline, n._deadline)
                if self._heap and self._heap[0][0] < deadline:
                    deadline = self._heap[0][0]
                if deadline > now:
                    self._cv.wait(min(deadline - now, 0.25))
                    continue
                self._tick = None
                while self._heap and self._heap[0][0] <= now:
                    _, _, action = heapq.heappop(self._heap)
                    try:
                        action()
                    except Exception:
                        self.timer_errors += 1
                        if _worth_logging(self.timer_errors):
                            log.exception("scheduled action failed (%d times)", self.timer_errors)
                for n in self._nodes:
                    if n._deadline <= now:
                        try:
                            n._on_timer(now)
                        except Exception:
                            self.timer_errors += 1
                            if _worth_logging(self.timer_errors):
                                log.exception(
                                    "%s: timer failed (%d times)", n.name, self.timer_errors
                                )
                            n._deadline = now + 0.01
                self._tick = None
