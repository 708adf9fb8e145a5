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
samples the plant once (lazily: only if some TPDO is due) and packs precomputed structs: the
simulated rig's six nodes with seven type-1 TPDOs cost ~40 µs of CPU per SYNC over the hub in a
tight loop (the SYNC carried, the answers sampled, packed and carried as socketcand text), two
to three times that at 1 kHz on a loaded machine, each SYNC starting with cold caches
(benchmarks/sim_sync.py, the 2-core development machine).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import can

from drivers.canopen.sim.emcy import EmcyProducer
from drivers.canopen.sim.heartbeat import Heartbeat
from drivers.canopen.sim.od import (
    SYNC_COB_ID,
    NmtCommand,
    NmtState,
    ObjectDictionary,
    OdEntry,
    Value,
)
from drivers.canopen.sim.pdo_producer import PdoProducer
from drivers.canopen.sim.product_part import ProductPart
from drivers.canopen.sim.sdo_server import SdoServer
from drivers.canopen.sim.tpdo import INF, NodeStats, Tpdo
from drivers.simkit.injection import scheduled_count

#: the NMT states in which a node answers SDO and consumes SYNC
_COMMUNICATING = (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)


class NodeHost(Protocol):
    """What a node needs from the node set it sits in."""

    def transmit(self, msg: can.Message, unless_sync_after: int | None) -> bool: ...

    def schedule(self, at: float, action: Callable[[], None]) -> None: ...

    def wake(self) -> None: ...

    def routes_changed(self) -> None: ...

    def tick_sample(self) -> Mapping[str, float]: ...

    def sample_for(self, msg: can.Message) -> Mapping[str, float]: ...


# ---------------------------------------------------------------------------------------- node
class Node:
    """One simulated CANopen device: object dictionary + CiA 301 behaviour.

    The node owns the NMT state machine and its parts, each given what it uses: an
    :class:`SdoServer`, an :class:`EmcyProducer`, a :class:`PdoProducer` (SYNC consumer, TPDOs)
    and a :class:`Heartbeat`; the parts call back into the node through the small Protocols of
    their modules (the product's hooks below). Product subclasses override the hooks: `refresh`
    (plant sample -> process objects), `check_write` / `after_write` (product write rules),
    `storable`, `starts_operational`, `on_boot`, `on_reset`, `product_deadline` /
    `product_timer` (own timed events), and list their process objects in `process_keys` (an
    SDO read of one refreshes it from the plant). A product made of parts adds each to its
    `parts` (`add_part`): the hooks call the parts' first (their process objects join
    `process_keys`), so a product overrides a hook only for what it adds (calling super()).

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
        self.process_keys: frozenset[tuple[int, int]] = frozenset()
        self.parts: list[ProductPart] = []
        self.state = NmtState.INITIALISING
        self.stats = NodeStats()
        self._lock: threading.RLock = threading.RLock()
        self._host: NodeHost | None = None
        self._stored: dict[tuple[int, int], Value] = {}  # non-volatile memory (0x1010 / 0x1011)
        self._tpdos: dict[int, Tpdo] = {
            idx: Tpdo(od, idx)
            for idx in range(0x1800, 0x1A00)
            if od.has_index(idx) and od.has_index(idx + 0x200)
        }
        self._e1005 = od.get(0x1005)
        self._deadline = INF
        self._silent = False
        send, stats = self._send, self.stats
        self._errors = EmcyProducer(od, node_id, send=send, schedule=self._schedule, stats=stats)
        self._heartbeat = Heartbeat(
            od, node_id, send=send, stats=stats, on_state_change=heartbeat_on_state_change
        )
        self._pdos = PdoProducer(
            od,
            self._tpdos,
            self,
            name=self.name,
            send=send,
            tick_sample=self._tick_sample,
            stats=stats,
        )
        self._sdo = SdoServer(
            od,
            node_id,
            self,
            send=send,
            schedule=self._schedule,
            stats=stats,
            tpdos=self._tpdos,
            stored=self._stored,
            store_delay_s=store_delay_s,
        )

    # ------------------------------------------------------------------ hooks for products
    def add_part(self, part: ProductPart) -> None:
        """A part that takes the hooks (see the class); its process objects are this node's."""
        self.parts.append(part)
        self.process_keys = self.process_keys | part.process_keys

    def refresh(self, sample: Mapping[str, float]) -> None:
        """Update the process objects from one plant sample (SI units, keys of the plant)."""
        for part in self.parts:
            part.refresh(sample)

    def check_write(self, entry: OdEntry, value: Value) -> None:
        """Product write rules, checked before the generic CiA 301 ones; raise SdoAbort."""
        for part in self.parts:
            part.check_write(entry, value)

    def after_write(self, entry: OdEntry, value: Value) -> None:
        """Called after a value was stored by SDO."""
        for part in self.parts:
            part.after_write(entry, value)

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
        for part in self.parts:
            part.on_boot()

    def on_reset(self, application: bool) -> None:
        """Called after the values were reset (application = reset node / power-on)."""
        for part in self.parts:
            part.on_reset(application)

    def product_deadline(self) -> float:
        """Next time [s, monotonic] the product wants `product_timer` called (INF: never)."""
        return INF

    def product_timer(self, now: float, ensure_refreshed: Callable[[], None]) -> Sequence[Tpdo]:
        """Product-timed work; returns event-driven TPDOs to send now. Call
        `ensure_refreshed()` before reading process objects (one plant sample per tick)."""
        return ()

    def written(self, entry: OdEntry, value: Value) -> None:
        """The SDO server stored a download: the CiA 301 effects, then `after_write`."""
        self._after_local_change(entry)
        self.after_write(entry, value)

    # ------------------------------------------------------------------ public API
    @property
    def error_register(self) -> int:
        return self._errors.error_register

    @property
    def sync_cob_id(self) -> int:
        return (self._e1005.as_int & 0x7FF) if self._e1005 is not None else SYNC_COB_ID

    @property
    def silent(self) -> bool:
        """Whether the node is silenced (unplugged, `silence`)."""
        return self._silent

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

    # ------------------------------------------------------------------ errors (EMCY)
    def emcy(self, code: int, register: int, data: bytes = b"") -> None:
        """Send one EMCY frame (fault injection); 0x1001 takes `register`."""
        with self._lock:
            self._errors.emcy(code, register, data)

    def set_error(self, name: str, code: int, register_bits: int, data: bytes = b"") -> None:
        """Raise error condition `name` (no-op if active): EMCY `code`, register bits set."""
        with self._lock:
            self._errors.set_error(name, code, register_bits, data)

    def clear_error(self, name: str) -> None:
        """Clear condition `name` (no-op if not active): EMCY 0x0000 with the remaining register."""
        with self._lock:
            self._errors.clear_error(name)

    def has_error(self, name: str) -> bool:
        return self._errors.has_error(name)

    # ------------------------------------------------------------------ fault injection
    def silence(self) -> None:
        """Unplug: no frames out (heartbeat, PDO, SDO, EMCY), nothing processed in."""
        with self._lock:
            self._silent = True

    def resume(self) -> None:
        """Undo `silence`, `stick` and `bad_frames`."""
        with self._lock:
            self._silent = False
            self._pdos.clear_faults()

    def stick(self) -> None:
        """From the next TPDO on, every TPDO repeats the payload it had then."""
        with self._lock:
            self._pdos.stick()

    def bad_frames(self, dlc: int | None) -> None:
        """TPDOs cut or zero-padded to `dlc` bytes (None: normal)."""
        with self._lock:
            self._pdos.bad_frames(dlc)

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """One fault of the rig file's schedule (drivers.bench.rigfile_sim.CAN_FAULTS): "silent",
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

    # ------------------------------------------------------------------ the node set's side
    def on_sdo(self, msg: can.Message, sample: Callable[[], Mapping[str, float]]) -> None:
        """An SDO request (0x600+id); none answered in STOPPED. `sample()`: the plant then."""
        if not self._silent and self.state in _COMMUNICATING:
            self._sdo.on_sdo(msg, sample)

    def sync_due(self, msg: can.Message) -> Sequence[Tpdo] | None:
        """A SYNC arrived: the synchronous TPDOs due (:meth:`PdoProducer.sync_due`)."""
        if self._silent or self.state not in _COMMUNICATING:
            return None
        return self._pdos.sync_due(msg)

    def sync_frames(
        self, due: Sequence[Tpdo], sample: Mapping[str, float], sync: can.Message, sync_count: int
    ) -> list[tuple[int, bytes]]:
        """The due TPDOs' frames for one burst (:meth:`PdoProducer.sync_frames`)."""
        return self._pdos.sync_frames(due, sample, sync, sync_count)

    def count_burst(self, frames: int, sent: bool) -> None:
        self._pdos.count_burst(frames, sent)

    def send_sync(
        self, due: Sequence[Tpdo], sample: Mapping[str, float], sync: can.Message, sync_count: int
    ) -> None:
        """Send the due synchronous TPDOs (:meth:`PdoProducer.send_sync`)."""
        self._pdos.send_sync(due, sample, sync, sync_count)

    def _attach(self, host: NodeHost, lock: threading.RLock) -> None:
        self._host = host
        self._lock = lock

    def _on_timer(self, now: float) -> None:
        """Timer thread: heartbeat, event timers, product events."""
        self._heartbeat.tick(self.state, now)
        self._pdos.on_timer(now, self.product_timer)
        self._plan()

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

    def _schedule(self, at: float, action: Callable[[], None]) -> None:
        if self._host is not None:
            self._host.schedule(at, action)

    def _tick_sample(self) -> Mapping[str, float]:
        assert self._host is not None
        return self._host.tick_sample()

    def _plan(self) -> None:
        """The node's next deadline (heartbeat, event timers, the product's) to its set."""
        d = min(self._heartbeat.deadline, self._pdos.next_event())
        self._deadline = min(d, self.product_deadline())
        if self._host is not None:
            self._host.wake()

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
            self._pdos.restart(now)
        elif new is NmtState.STOPPED:
            self._sdo.abort_transfer()
        self._pdos.rebuild(new is NmtState.OPERATIONAL)
        self._heartbeat.state_changed(new, now)
        self._plan()

    def _reset(self, application: bool) -> None:
        """Reset node (application) or reset communication, then boot."""
        self._sdo.abort_transfer()
        for e in self.od:
            if application or 0x1000 <= e.index <= 0x1FFF:
                e.value = self._stored.get(e.key, e.default)
        self._errors.reset()
        now = time.monotonic()
        self._pdos.reset(now)
        self.on_reset(application)
        # boot: INITIALISING -> boot-up frame -> PRE-OPERATIONAL (or OPERATIONAL)
        self.state = NmtState.INITIALISING
        self._heartbeat.boot(now)
        self.state = NmtState.OPERATIONAL if self.starts_operational() else NmtState.PRE_OPERATIONAL
        self._pdos.rebuild(self.state is NmtState.OPERATIONAL)
        if self._host is not None:
            self._host.routes_changed()
        self.on_boot()
        self._plan()

    def _after_local_change(self, entry: OdEntry) -> None:
        idx, sub = entry.index, entry.sub
        now = time.monotonic()
        if 0x1800 <= idx <= 0x1BFF:
            self._pdos.parameters_changed(idx, now)
            self._pdos.rebuild(self.state is NmtState.OPERATIONAL)
        elif idx == 0x1017:
            self._heartbeat.period_written(now)
        elif idx == 0x1003 and sub == 0:
            self._errors.clear_history()
        elif idx == 0x1005 and self._host is not None:
            self._host.routes_changed()
        self._plan()
