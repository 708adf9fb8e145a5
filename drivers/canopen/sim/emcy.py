"""A simulated node's EMCY producer (CiA 301): error conditions by name, the error register 0x1001,
the history 0x1003, the inhibit queue."""

from __future__ import annotations

import struct
import time
from typing import TYPE_CHECKING

from drivers.canopen.sim.od import EMCY_BASE, EMCY_NO_ERROR, ERR_GENERIC, PDO_NOT_VALID

if TYPE_CHECKING:
    import threading
    from collections import deque

    from drivers.canopen.sim.cia301 import NodeHost
    from drivers.canopen.sim.od import ObjectDictionary, OdEntry
    from drivers.canopen.sim.tpdo import NodeStats


class EmcyProducer:
    """The EMCY producer of a :class:`~drivers.canopen.sim.cia301.Node` (mixed into it)."""

    if TYPE_CHECKING:  # what the mixin uses of the node it is mixed into (cia301.Node)
        _conditions: dict[str, tuple[int, int]]
        _e1001: OdEntry | None
        _e1014: OdEntry | None
        _e1015: OdEntry | None
        _emcy_queue: deque[bytes]
        _emcy_ready: float
        _history: list[int]
        _history_len: int
        _host: NodeHost | None
        _lock: threading.RLock

        def _send(
            self,
            cob_id: int,
            data: bytes,
            *,
            extended: bool = False,
            unless_sync_after: int | None = None,
        ) -> bool: ...
        @property
        def error_register(self) -> int: ...

        node_id: int
        od: ObjectDictionary
        stats: NodeStats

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
