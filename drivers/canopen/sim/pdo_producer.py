"""A simulated node's SYNC consumer and TPDO producer (CiA 301): which TPDOs a SYNC or a timer
sends, and their payloads."""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING

import can

from drivers.canopen.sim.od import EMCY_SYNC_LENGTH, ERR_COMMUNICATION, NmtState
from drivers.canopen.sim.tpdo import INF, Tpdo
from drivers.canopen.sim.wire import _worth_logging

if TYPE_CHECKING:
    from drivers.canopen.sim.cia301 import NodeHost
    from drivers.canopen.sim.od import OdEntry
    from drivers.canopen.sim.tpdo import NodeStats


log = logging.getLogger(__name__)


class PdoProducer:
    """The SYNC consumer and TPDO producer of a :class:`~drivers.canopen.sim.cia301.Node` (mixed into it),
    and its timer (heartbeat, event timers, product events)."""

    if TYPE_CHECKING:  # what the mixin uses of the node it is mixed into (cia301.Node)
        _bad_dlc: int | None
        _conditions: dict[str, tuple[int, int]]
        _deadline: float
        _e1007: OdEntry | None
        _e1019: OdEntry | None
        _event_pdos: tuple[Tpdo, ...]
        _hb_period: float
        _host: NodeHost | None
        _next_hb: float

        def _send(
            self,
            cob_id: int,
            data: bytes,
            *,
            extended: bool = False,
            unless_sync_after: int | None = None,
        ) -> bool: ...
        def _send_heartbeat(self) -> None: ...

        _silent: bool
        _stick_next: bool
        _sticking: bool
        _sync_pdos: tuple[Tpdo, ...]
        _tpdos: dict[int, Tpdo]

        def clear_error(self, name: str) -> None: ...

        name: str

        def product_deadline(self) -> float: ...
        def product_timer(
            self, now: float, ensure_refreshed: Callable[[], None]
        ) -> Sequence[Tpdo]: ...
        def refresh(self, sample: Mapping[str, float]) -> None: ...
        def set_error(
            self, name: str, code: int, register_bits: int, data: bytes = b""
        ) -> None: ...

        state: NmtState
        stats: NodeStats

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
