"""What the CAN master works with and reports: the sensor seam it decodes through, its events, per-
node tracks and counters."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Protocol, TypedDict

import canopen
import numpy as np

from drivers.core.errors import InstrumentError

OK, MISSING, BAD_FRAME, CONFLICT, STUCK, NOT_FINITE, FLAGGED = 0, 1, 2, 3, 4, 5, 6
OVER_RANGE, UNDER_RANGE = 7, 8  # decode gave +inf / -inf: the sensor's reading is out of range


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
    # values received, not yet in `val` (slot, values): put there by read_blocks, under the lock
    pend_s: list[int] = field(default_factory=list)
    pend_v: list[tuple[float, ...]] = field(default_factory=list)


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
