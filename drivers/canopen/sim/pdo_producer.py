"""A simulated node's SYNC consumer and TPDO producer (CiA 301): which TPDOs a SYNC or a timer
sends, and their payloads."""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Protocol

import can

from drivers.canopen.sim.od import EMCY_SYNC_LENGTH, ERR_COMMUNICATION, ObjectDictionary
from drivers.canopen.sim.tpdo import INF, NodeStats, Send, Tpdo
from drivers.canopen.sim.wire import _worth_logging

log = logging.getLogger(__name__)

#: a product's own timed work: (now, ensure_refreshed) -> event-driven TPDOs to send now
ProductTimer = Callable[[float, Callable[[], None]], Sequence[Tpdo]]


class PdoApplication(Protocol):
    """What the PDO producer asks of the device it sends for (its node)."""

    @property
    def silent(self) -> bool:
        """Unplugged (fault injection): a refused frame is then not counted as dropped."""
        ...

    def refresh(self, sample: Mapping[str, float]) -> None:
        """The process objects from one plant sample (SI units)."""

    def set_error(self, name: str, code: int, register_bits: int, data: bytes = b"") -> None: ...

    def clear_error(self, name: str) -> None: ...

    def has_error(self, name: str) -> bool: ...


class PdoProducer:
    """The SYNC consumer and TPDO producer a :class:`~drivers.canopen.sim.cia301.Node` owns: its
    TPDOs (`tpdos`, by 0x18xx index, the node's table), which of them a SYNC or a timer sends and
    their payloads (with the `stick` / `bad_frames` faults), frames out through `send`; an
    event-driven TPDO refreshes the process objects from `tick_sample()`. The SYNC length rule
    (0x1019) raises and clears the node's "sync length" error. The node checks its NMT state
    and holds its lock around every call."""

    def __init__(
        self,
        od: ObjectDictionary,
        tpdos: Mapping[int, Tpdo],
        app: PdoApplication,
        *,
        name: str,
        send: Send,
        tick_sample: Callable[[], Mapping[str, float]],
        stats: NodeStats,
    ) -> None:
        self._tpdos = tpdos
        self._app = app
        self._name = name
        self._send = send
        self._tick_sample = tick_sample
        self._stats = stats
        self._e1007 = od.get(0x1007)
        self._e1019 = od.get(0x1019)
        self._sync_pdos: tuple[Tpdo, ...] = ()
        self._event_pdos: tuple[Tpdo, ...] = ()
        # the synchronous TPDOs are all of type 1 (every SYNC): with 0x1019 = 0 each is due at
        # every SYNC, no countdown to run (decided when the set changes, not per SYNC)
        self._every_sync = False
        self._length_error = False  # "sync length" may be active (set here; a reset clears it)
        self._stick_next = False
        self._sticking = False
        self._bad_dlc: int | None = None

    # ------------------------------------------------------------------ PDO bookkeeping
    @property
    def event_pdos(self) -> tuple[Tpdo, ...]:
        """The valid, mapped event-driven TPDOs (none unless OPERATIONAL)."""
        return self._event_pdos

    def rebuild(self, operational: bool) -> None:
        """Which TPDOs a SYNC or a timer may send (none unless `operational`)."""
        valid = (
            [p for p in self._tpdos.values() if p.valid and p.packer is not None]
            if operational
            else []
        )
        self._sync_pdos = tuple(p for p in valid if p.synchronous)
        self._event_pdos = tuple(p for p in valid if not p.synchronous)
        self._every_sync = all(p.ttype == 1 for p in self._sync_pdos)

    def restart(self, now: float) -> None:
        """Every TPDO (re)started (the node entered OPERATIONAL)."""
        for p in self._tpdos.values():
            p.restart(now)

    def reset(self, now: float) -> None:
        """Reset node / communication: parameters decoded anew, no stuck payload, restarted."""
        for p in self._tpdos.values():
            p.configure()
            p.stuck = None
            p.restart(now)

    def parameters_changed(self, index: int, now: float) -> None:
        """0x18xx or 0x1Axx `index` was written: decode that TPDO again, restart it if it became
        valid or changed type, move its event timer if that changed."""
        pdo = self._tpdos.get(index if index < 0x1A00 else index - 0x200)
        if pdo is None:
            return
        was_valid, was_type, was_event = pdo.valid, pdo.ttype, pdo.event_s
        pdo.configure()
        if (pdo.valid and not was_valid) or pdo.ttype != was_type:
            pdo.restart(now)
        elif pdo.event_s != was_event:
            pdo.next_event = now + pdo.event_s if pdo.event_s > 0 else INF

    def next_event(self) -> float:
        """The earliest event timer of the event-driven TPDOs [s, monotonic] (INF: none)."""
        d = INF
        for p in self._event_pdos:
            d = min(d, p.next_event)
        return d

    # ------------------------------------------------------------------ faults
    def stick(self) -> None:
        """From the next TPDO on, every TPDO repeats the payload it had then."""
        self._stick_next = True

    def bad_frames(self, dlc: int | None) -> None:
        """TPDOs cut or zero-padded to `dlc` bytes (None: normal)."""
        self._bad_dlc = dlc

    def clear_faults(self) -> None:
        """Undo `stick` and `bad_frames`."""
        self._stick_next = False
        self._sticking = False
        self._bad_dlc = None
        for p in self._tpdos.values():
            p.stuck = None

    def _payload(self, pdo: Tpdo) -> bytes | None:
        """Pack a TPDO, applying `stick` and `bad_frames`; None if nothing to send."""
        try:
            payload = pdo.pack()
        except (struct.error, OverflowError):  # a value outside its type
            self._stats.sample_errors += 1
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
    def sync_due(self, msg: can.Message) -> Sequence[Tpdo] | None:
        """A SYNC arrived (the node PRE-OPERATIONAL or OPERATIONAL): check its length against
        0x1019 and return the synchronous TPDOs due (None if none). Fast path: every SYNC."""
        self._stats.syncs += 1
        e = self._e1019
        overflow = int(e.value) if e is not None else 0
        dlc = msg.dlc
        if (dlc != 0) if overflow == 0 else (dlc != 1):
            self._stats.sync_errors += 1
            self._length_error = True
            self._app.set_error("sync length", EMCY_SYNC_LENGTH, ERR_COMMUNICATION, bytes((dlc,)))
            return None
        if self._length_error:
            self._length_error = False
            if self._app.has_error("sync length"):
                self._app.clear_error("sync length")
        pdos = self._sync_pdos
        if not pdos:
            return None
        if self._every_sync and not overflow:  # type 1, no counter: every one, as sync_tick says
            for p in pdos:
                p.countdown = 1
            return pdos
        counter = msg.data[0] if overflow else 0
        due: list[Tpdo] | None = None
        for p in pdos:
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
        w = self._e1007
        if self._stick_next or self._sticking or self._bad_dlc is not None or (w and w.value):
            return self._faulty_frames(due, sample, sync, sync_count)
        # no window, no fault (the per-SYNC path): _refreshed, then _payload's packing, inline
        try:
            self._app.refresh(sample)
        except Exception:  # noqa: BLE001 - counted and logged (log.exception) there
            self._refresh_failed()
            return []
        out: list[tuple[int, bytes]] = []
        for p in due:
            packer = p.packer
            if packer is None:
                continue
            try:
                payload = packer.pack(*[e.value for e in p.objects])
            except (struct.error, OverflowError):  # a value outside its type
                self._stats.sample_errors += 1
                continue
            if p.ttype == 0 and payload == p.last_payload:
                continue
            p.last_payload = payload
            self._emit(p, payload, out, sync_count)
        return out

    def _faulty_frames(
        self, due: Sequence[Tpdo], sample: Mapping[str, float], sync: can.Message, sync_count: int
    ) -> list[tuple[int, bytes]]:
        """:meth:`sync_frames` with a fault (stick, bad frames) or the SYNC window set."""
        if not self._refreshed(sample):
            return []
        out: list[tuple[int, bytes]] = []
        for p, payload in self._in_window(due, sync):
            self._emit(p, payload, out, sync_count)
        return out

    def _emit(self, p: Tpdo, payload: bytes, out: list[tuple[int, bytes]], sync_count: int) -> None:
        """A TPDO's frame: an 11-bit one into the SYNC's burst (`out`), an extended one sent on
        its own (counted sent, or dropped late)."""
        if not p.extended:
            out.append((p.can_id, payload))
        elif self._send(p.can_id, payload, extended=True, unless_sync_after=sync_count):
            self._stats.tpdo_sent += 1
        elif not self._app.silent:
            self._stats.dropped_late += 1

    def _refreshed(self, sample: Mapping[str, float]) -> bool:
        """The node's process values refreshed from `sample`; False (counted, logged now and
        then) if that failed: the node sends nothing on this SYNC."""
        try:
            self._app.refresh(sample)
        except Exception:  # noqa: BLE001 - counted and logged (log.exception) there
            self._refresh_failed()
            return False
        return True

    def _refresh_failed(self) -> None:
        """In the except clause of a failed refresh: counted, logged now and then."""
        self._stats.sample_errors += 1
        if _worth_logging(self._stats.sample_errors):
            log.exception("%s: refresh failed (%d times)", self._name, self._stats.sample_errors)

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
                self._stats.dropped_window += 1
                continue
            yield p, payload

    def count_burst(self, frames: int, sent: bool) -> None:
        """`frames` TPDOs of :meth:`sync_frames` sent (or refused: a newer SYNC was on the bus)."""
        if sent:
            self._stats.tpdo_sent += frames
        elif not self._app.silent:
            self._stats.dropped_late += frames

    def send_sync(
        self, due: Sequence[Tpdo], sample: Mapping[str, float], sync: can.Message, sync_count: int
    ) -> None:
        """Send the due synchronous TPDOs with the process values of `sample` (taken at the
        SYNC's receive time), each refused by the wire if a newer SYNC is on the bus."""
        if not self._refreshed(sample):
            return
        for p, payload in self._in_window(due, sync):
            if self._send(p.can_id, payload, extended=p.extended, unless_sync_after=sync_count):
                self._stats.tpdo_sent += 1
            elif not self._app.silent:
                self._stats.dropped_late += 1

    # ------------------------------------------------------------------ timers
    def on_timer(self, now: float, product_timer: ProductTimer) -> None:
        """Timer thread: the event-driven TPDOs whose event timer ran out, and those the
        product's `product_timer` names, each sent unless inside its inhibit time."""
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
                self._app.refresh(self._tick_sample())

        try:
            for p in product_timer(now, ensure_refreshed):
                if p not in due and p in self._event_pdos:
                    due.append(p)
            if due:
                ensure_refreshed()
        except Exception:
            self._stats.sample_errors += 1
            if _worth_logging(self._stats.sample_errors):
                log.exception(
                    "%s: sampling failed (%d times)", self._name, self._stats.sample_errors
                )
            due = []
        for p in due:
            self._send_event(p, now)

    def _send_event(self, p: Tpdo, now: float) -> None:
        ready = p.last_tx + p.inhibit_s
        if now < ready:  # inside the inhibit time: later
            p.next_event = min(p.next_event, ready)
            return
        payload = self._payload(p)
        if payload is None:
            return
        p.last_tx = now
        if self._send(p.can_id, payload, extended=p.extended):
            self._stats.tpdo_sent += 1
        elif not self._app.silent:
            self._stats.tx_refused += 1
