"""A simulated node's TPDOs: communication and mapping parameters packed for the SYNC, and the
node's counters."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Protocol

from drivers.canopen.sim.od import FRAME_29BIT, MAX_MAPPED, PDO_NOT_VALID, ObjectDictionary, OdEntry

INF = math.inf


# ---------------------------------------------------------------------------------- node parts
class Send(Protocol):
    """How a part of a node puts a frame on the bus: the node's own send (nothing goes out while
    the node is silenced or not on a wire; False then, or when the wire refused the frame)."""

    def __call__(
        self,
        cob_id: int,
        data: bytes,
        *,
        extended: bool = False,
        unless_sync_after: int | None = None,
    ) -> bool: ...


#: run an action at a monotonic time [s] in the node set's timer thread (under its lock)
Schedule = Callable[[float, Callable[[], None]], None]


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
