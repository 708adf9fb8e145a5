"""The CAN master's receive path: SYNCs into slots, TPDOs decoded into each sensor's track, EMCYs
into events, heartbeats into the tracks, blocks handed out.

A part (issue 30): :class:`~drivers.canopen.master.CanMaster` owns one, constructed with what it
reads (the clock, the time base, the SYNC producer through the small :class:`SyncSide` protocol,
the grace time) and the state it writes (the SYNC record, the per-node tracks); the counters,
the events and the lock that guards them are its own, and the master reads them for its faults and
statistics.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from drivers.core.blocks import Block
from drivers.core.errors import InstrumentFault, ProtocolError

if TYPE_CHECKING:
    from drivers.core.clock import RigClock
from drivers.canopen.master_types import (
    BAD_FRAME,
    CONFLICT,
    FLAGGED,
    MAX_EVENTS,
    NOT_FINITE,
    OK,
    OVER_RANGE,
    STUCK,
    UNDER_RANGE,
    CanEvent,
    _range_flags,
    _Track,
)
from drivers.canopen.sync import _LATE_EDGES_S, ON_TIME_FRACTION, SyncRecord, TimeBase


_LATE_EDGES = tuple(float(e) for e in _LATE_EDGES_S)


class SyncSide(Protocol):
    """What the receive path asks of the SYNC producer (drivers.canopen.sync.SyncProducer)."""

    period_s: float  # the SYNC period
    answered_k: int  # virtual clock: the latest SYNC whose replies are all in

    def sent_time(self, j: int) -> float | None: ...  # virtual clock: rig time SYNC j was sent
    def replied(self, k: int, key: str) -> None: ...  # node `key` answered SYNC k


class MasterReceive:
    """The receive path of :class:`~drivers.canopen.master.CanMaster` (a part it owns): the
    callbacks canopen calls for SYNC, TPDO, EMCY and heartbeat frames, and read_blocks/take_events.

    ``k`` is the latest SYNC received (-1: none yet); ``lock`` guards it, the tracks' rings and
    counters, and the events.
    """

    def __init__(
        self,
        clock: RigClock,
        sync: SyncSide,
        timebase: TimeBase,
        log: SyncRecord,
        tracks: dict[str, _Track],
        grace_s: float,
    ) -> None:
        self.clock, self.sync, self.timebase, self.log = clock, sync, timebase, log
        self.tracks = tracks
        self.grace_s = grace_s
        self.lock = threading.Lock()
        self.k = -1  # the latest SYNC received
        self._k_wall = 0.0  # time.monotonic() when it was received
        # the SYNC as the bus carried it, whoever timed it (see sync_cb): slots, and how late
        self._prev_stamp: float | None = None
        self._slot = -1  # slot index of the latest SYNC
        self._base = math.inf  # min(stamp - slot T): the schedule's origin
        self.bus_on_time = 0
        self.slots_missed = 0
        self.gap_max_s = 0.0
        self.late_hist = np.zeros(8, np.int64)  # SYNCs late by [0, .1, .2, .5, 1, 2, 5, 10+) ms
        self._next_k = 0  # first SYNC not yet delivered
        self._events: list[CanEvent] = []
        self.events_dropped = 0
        self._hb_cv = threading.Condition()  # notified on every heartbeat (wait_heartbeats)

    def sync_cb(self, can_id: int, data: bytearray, ts: float) -> None:
        tb = self.timebase
        tb.observe(ts)
        if not self.clock.virtual:
            self._schedule(ts)
        else:  # lock-step: each SYNC at its slot by construction
            self._slot += 1
            self.bus_on_time += 1
        with self.lock:
            k = self.k + 1
            if self.clock.virtual:
                t_sent = self.sync.sent_time(k)
                t = t_sent if t_sent is not None else self.clock.now()
            else:
                t = tb.rig_time(ts)
            self.log.record(k, t)
            self.k = k
            self._k_wall = time.monotonic()

    @property
    def last_sync_wall_s(self) -> float | None:
        """time.monotonic() when the latest SYNC was received (None before the first)."""
        return self._k_wall if self.k >= 0 else None

    def _schedule(self, ts: float) -> None:
        """How late this SYNC is against the producer's schedule, as seen on the bus.

        Each SYNC takes the earliest free slot it is less than a period late for (slots passed
        over were missed); the schedule's origin is the smallest stamp - slot x T seen, i.e. the
        earliest any SYNC came relative to its slot. A SYNC is on time within
        ON_TIME_FRACTION of a period of its slot. (A producer whose period differs from ours by
        a fraction f drifts by f x T per slot: the rig writes the period, so f is the oscillator's.)
        """
        T = self.sync.period_s
        prev = self._prev_stamp
        if prev is None:
            self._slot = 0
            self._base = ts
        else:
            self.gap_max_s = max(self.gap_max_s, ts - prev)
            # the earliest slot it can be: a timer never fires early, so a SYNC less than a
            # period behind a free slot is that slot's, late (1 % of T for the stamps' rounding)
            slot = max(self._slot + 1, int(math.floor((ts - self._base) / T + 0.01)))
            self.slots_missed += slot - self._slot - 1
            self._slot = slot
        self._prev_stamp = ts
        rel = ts - self._slot * T
        if rel < self._base:
            self._base = rel
        late = rel - self._base
        if late <= ON_TIME_FRACTION * T:
            self.bus_on_time += 1
        # (bisect on a tuple: numpy's searchsorted on one number cost ~3 us of each SYNC)
        self.late_hist[bisect.bisect_right(_LATE_EDGES, late) - 1] += 1

    def pdo_cb(self, tr: _Track) -> Callable[[int, bytearray, float], None]:
        mask, sync = self.log.mask, self.sync
        sensor = tr.sensor
        size, stuck_limit, name = sensor.payload_bytes, sensor.stuck_limit, sensor.name
        isfinite, inf = math.isfinite, math.inf
        # only the virtual clock's lock-step waits for replies (SyncProducer._wait_replies); in
        # real time telling the producer cost a lock and a set operation of every TPDO
        replied = sync.replied if self.clock.virtual else None

        def cb(can_id: int, data: bytearray, ts: float) -> None:
            with self.lock:
                k = self.k
                if k < self._next_k:  # before the first SYNC, or delivered
                    tr.early += 1
                    return
                s = k & mask
                if tr.last_k == k:  # a second frame for the same SYNC (k never goes back)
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
                        f"node 0x{sensor.node_id:02X} ({name})",
                        f"TPDO 0x{can_id:03X}",
                        f"DLC {len(data)}, expected {size}",
                        bytes(data),
                    )
                    if replied is not None:
                        replied(k, name)
                    return
                raw = bytes(data)
                if raw == tr.last_raw:
                    tr.run += 1
                else:
                    tr.run = 0
                    tr.last_raw = raw
                values = sensor.decode(raw)
                finite = all(map(isfinite, values))
                if not finite and (inf in values or -inf in values):
                    # out of range (rig/run/overrange.py trips on it): first, whatever an EMCY says
                    tr.flag[s] = OVER_RANGE if inf in values else UNDER_RANGE
                    values = sensor.reported(raw)
                    tr.invalid += 1
                elif tr.flagged_by is not None:
                    tr.flag[s] = FLAGGED
                elif not finite:
                    tr.flag[s] = NOT_FINITE
                    tr.invalid += 1
                elif stuck_limit is not None and tr.run >= stuck_limit:
                    tr.flag[s] = STUCK
                    tr.stuck += 1
                    tr.faults["stuck"] = InstrumentFault(
                        f"node 0x{sensor.node_id:02X} ({name})",
                        f"TPDO 0x{can_id:03X}",
                        f"value stuck: {tr.run + 1} identical frames in a row",
                        ("stuck",),
                        raw,
                    )
                else:
                    tr.flag[s] = OK
                # the values into the ring by read_blocks, all of a call's at once (a numpy row
                # set from a tuple cost ~0.75 us of every TPDO, a list append ~0.04)
                tr.pend_s.append(s)
                tr.pend_v.append(values)
            if replied is not None:
                replied(k, name)

        return cb

    def emcy_cb(self, tr: _Track) -> Callable[[int, bytearray, float], None]:
        sensor = tr.sensor

        def cb(can_id: int, data: bytearray, ts: float) -> None:
            if len(data) != 8:  # CiA 301: an EMCY has 8 bytes
                msg = f"EMCY with {len(data)} bytes (8 expected): {bytes(data).hex(' ')}"
                self._event(
                    CanEvent("emcy", self.clock.now(), sensor.node_id, sensor.name, msg, "warn")
                )
                return
            code = data[0] | data[1] << 8
            ev = sensor.on_emcy(code, data[2], bytes(data[3:8]))
            with self.lock:
                tr.emcy += 1
                if ev.effect == "flag":
                    tr.flagged_by = code
                elif ev.effect == "clear":
                    tr.flagged_by = None
                    tr.faults.pop("emcy", None)
                elif ev.effect == "trip":
                    tr.faults["emcy"] = InstrumentFault(
                        f"node 0x{sensor.node_id:02X} ({sensor.name})",
                        "EMCY",
                        f"EMCY 0x{code:04X} ({ev.meaning}), error register 0x{data[2]:02X}",
                        ("emcy",),
                        bytes(data),
                    )
            text = (
                f"node 0x{sensor.node_id:02X} ({sensor.name}): EMCY 0x{code:04X} {ev.meaning} "
                f"(error register 0x{data[2]:02X}, data {bytes(data[3:8]).hex(' ')}) -> {ev.effect}"
            )
            self._event(
                CanEvent("emcy", self.clock.now(), sensor.node_id, sensor.name, text, ev.effect)
            )

        return cb

    def heartbeat_cb(self, tr: _Track) -> Callable[[int], None]:
        def cb(state: int) -> None:
            with self._hb_cv:
                tr.hb_last = time.monotonic()
                tr.hb_state = state
                self._hb_cv.notify_all()

        return cb

    def wait_heartbeats(self, ok: Callable[[_Track], bool], timeout_s: float) -> list[_Track]:
        """Wait up to ``timeout_s`` until ``ok`` holds for every track; the tracks it does not
        hold for then (empty: all did)."""
        deadline = time.monotonic() + timeout_s
        with self._hb_cv:
            while True:
                bad = [tr for tr in self.tracks.values() if not ok(tr)]
                left = deadline - time.monotonic()
                if not bad or left <= 0:
                    return bad
                self._hb_cv.wait(min(left, 0.05))

    def _event(self, ev: CanEvent) -> None:
        with self.lock:
            if len(self._events) < MAX_EVENTS:
                self._events.append(ev)
            else:
                self.events_dropped += 1

    def take_events(self) -> list[CanEvent]:
        """The events received since the last call."""
        with self.lock:
            out, self._events = self._events, []
        return out

    # ------------------------------------------------------------ blocks
    def _final_k(self) -> int:
        """Latest SYNC whose samples can no longer change: every SYNC before the latest one
        received (its answers came before the next SYNC on the bus), and the latest one once
        grace_s has passed since it was received. On a virtual clock (lock-step) the latest
        one once the producer has every reply to it: a busy machine may deliver them late, and a
        wall-time grace would then count them missing and drop them when they came."""
        k = self.k
        if k < 0:
            return k
        if self.clock.virtual:
            return k if self.sync.answered_k >= k else k - 1
        if time.monotonic() - self._k_wall < self.grace_s:
            k -= 1
        return k

    def read_blocks(self) -> list[Block]:
        """One block per channel with every SYNC that became final since the last call (blocks
        may be empty). Samples are stamped with their SYNC's rig time."""
        with self.lock:
            k1 = self._final_k() + 1
            k0 = self._next_k
            if k1 - k0 > self.log.capacity:  # not called for too long: ring overrun
                k0 = k1 - self.log.capacity
            ks, t = self.log.sent(k0, max(k0, k1))
            slots = ks & self.log.mask
            out = []
            for tr in self.tracks.values():
                if tr.pend_s:  # the values the callback kept (pdo_cb)
                    tr.val[tr.pend_s] = tr.pend_v
                    tr.pend_s.clear()
                    tr.pend_v.clear()
                here = tr.have[slots] == ks
                flag = tr.flag[slots]
                ok = here & (flag == OK)
                tr.missing += int(ks.size - np.count_nonzero(here))
                rng = _range_flags(here, flag)
                for i, (ch, units) in enumerate(tr.sensor.channels):
                    v = np.where(ok, tr.val[slots, i], np.nan)
                    rep = None if rng is None else np.where(rng != 0, tr.val[slots, i], np.nan)
                    out.append(Block(ch, t.copy(), v, ok.copy(), units, rng, rep))
            self._next_k = max(k0, k1)
        return out
