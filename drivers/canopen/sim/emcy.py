"""A simulated node's EMCY producer (CiA 301): error conditions by name, the error register 0x1001,
the history 0x1003, the inhibit queue."""

from __future__ import annotations

import struct
import time
from collections import deque

from drivers.canopen.sim.od import (
    EMCY_BASE,
    EMCY_NO_ERROR,
    ERR_GENERIC,
    PDO_NOT_VALID,
    ObjectDictionary,
)
from drivers.canopen.sim.tpdo import INF, NodeStats, Schedule, Send


class EmcyProducer:
    """The EMCY producer a :class:`~drivers.canopen.sim.cia301.Node` owns: its error objects
    (0x1001, 0x1003, 0x1014, 0x1015) in `od`, frames out through `send`, frames held back by the
    inhibit time sent later through `schedule`. The node holds its lock around every call."""

    def __init__(
        self,
        od: ObjectDictionary,
        node_id: int,
        *,
        send: Send,
        schedule: Schedule,
        stats: NodeStats,
    ) -> None:
        self._od = od
        self._node_id = node_id
        self._send = send
        self._schedule = schedule
        self._stats = stats
        self._e1001 = od.get(0x1001)
        self._e1014 = od.get(0x1014)
        self._e1015 = od.get(0x1015)
        self._history_len = sum(1 for s in range(1, 255) if (0x1003, s) in od)
        self._history: list[int] = []
        self._conditions: dict[str, tuple[int, int]] = {}  # name -> (EMCY code, register bits)
        self._queue: deque[bytes] = deque()
        self._ready = -INF

    @property
    def error_register(self) -> int:
        return self._e1001.as_int if self._e1001 is not None else 0

    @property
    def active(self) -> bool:
        """Whether any error condition is active."""
        return bool(self._conditions)

    def active_codes(self) -> tuple[int, ...]:
        """The EMCY codes of the active conditions, oldest first."""
        return tuple(code for code, _ in self._conditions.values())

    def emcy(self, code: int, register: int, data: bytes = b"") -> None:
        """Send one EMCY frame (fault injection); 0x1001 takes `register`."""
        if self._e1001 is not None:
            self._e1001.value = register & 0xFF
        if code:
            self._push_history(code)
        self.emit(code, register, data)

    def set_error(self, name: str, code: int, register_bits: int, data: bytes = b"") -> None:
        """Raise error condition `name` (no-op if active): EMCY `code`, register bits set."""
        if name in self._conditions:
            return
        self._conditions[name] = (code, register_bits)
        self._update_register()
        self._push_history(code)
        self.emit(code, self.error_register, data)

    def clear_error(self, name: str) -> None:
        """Clear condition `name` (no-op if not active): EMCY 0x0000 with the remaining register."""
        if self._conditions.pop(name, None) is None:
            return
        self._update_register()
        self.emit(EMCY_NO_ERROR, self.error_register, b"")

    def has_error(self, name: str) -> bool:
        return name in self._conditions

    def reset(self) -> None:
        """Reset node / communication: no condition, empty history, register 0, queue dropped."""
        self._conditions.clear()
        self.clear_history()
        if self._e1001 is not None:
            self._e1001.value = 0
        self._queue.clear()
        self._ready = -INF

    def clear_history(self) -> None:
        """Forget the error history (0 written to 0x1003:00, or a reset)."""
        self._history.clear()
        self._sync_history_entries()

    def emit(self, code: int, register: int, data: bytes) -> None:
        """One EMCY frame now, or queued behind the inhibit time 0x1015."""
        payload = struct.pack("<HB", code & 0xFFFF, register & 0xFF) + (bytes(data) + bytes(5))[:5]
        now = time.monotonic()
        if self._queue or now < self._ready:
            self._queue.append(payload)
            if len(self._queue) == 1:
                self._schedule(self._ready, self._flush)
            return
        self._send_now(payload, now)

    # ------------------------------------------------------------------ internals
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
        self._od[(0x1003, 0)].value = len(self._history)
        for i in range(1, self._history_len + 1):
            self._od[(0x1003, i)].value = self._history[i - 1] if i <= len(self._history) else 0

    def _send_now(self, payload: bytes, now: float) -> None:
        cob = self._e1014.as_int if self._e1014 is not None else EMCY_BASE + self._node_id
        if cob & PDO_NOT_VALID:
            return
        if self._send(cob & 0x7FF, payload):
            self._stats.emcy_sent += 1
        inhibit = self._e1015.as_int * 100e-6 if self._e1015 is not None else 0.0
        self._ready = now + inhibit

    def _flush(self) -> None:
        now = time.monotonic()
        while self._queue and now >= self._ready:
            self._send_now(self._queue.popleft(), now)
        if self._queue:
            self._schedule(self._ready, self._flush)
