"""The rig's two instrument threads on the rig clock (a part of drivers/bench/rig.py's Rig): the
amplifier's fault state every AMP_POLL_S (it reports faults only when asked) and the flow
meter's readings at its poll rate, as blocks.

On a virtual clock each holds the clock at its next read (``clock.hold``): the clock may reach
that instant but not pass it unread, so in ``--fast`` every instrument is read at the rig time it
would be in real time, however late a busy machine wakes the thread (an interlock opened in the
commissioning probe was once seen 0.1 s of rig time late, after the probe had judged its data).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from queue import SimpleQueue
from typing import TYPE_CHECKING

import numpy as np

from drivers.channels import FLOW_CHANNELS
from drivers.core.blocks import Block
from drivers.core.errors import InstrumentError

if TYPE_CHECKING:
    from drivers.amplifier.driver import Amplifier
    from drivers.core.clock import RigClock
    from drivers.flowmeter.driver import FlowMeter

AMP_POLL_S = 0.2  # how often (rig time) the amplifier's fault state is read
FLOW_ERRORS_TO_FAULT = 5  # failed flow meter reads in a row that make a rig fault


class RigPollers:
    """`start()` the two threads, `stop()` them (joined). A fault (the amplifier's, or the flow
    meter lost) goes to `on_fault`; while `safing` is set the amplifier is left alone (the safe
    state talks to it); `amp_lock` is the amplifier's one line. The flow readings, calibrated by
    `calibrated(channel, value)`, are put on `blocks`; `stats` (the rig's) counts the flow
    meter's polls and errors."""

    def __init__(
        self,
        clock: RigClock,
        amplifier: Amplifier,
        amp_lock: threading.Lock,
        flowmeter: FlowMeter,
        poll_hz: float,
        calibrated: Callable[[str, float], float],
        on_fault: Callable[[InstrumentError], None],
        safing: threading.Event,
        stats: dict[str, int],
    ) -> None:
        self.clock, self.amplifier, self.amp_lock = clock, amplifier, amp_lock
        self.flowmeter, self.period_s, self.calibrated = flowmeter, 1.0 / poll_hz, calibrated
        self.on_fault, self.safing = on_fault, safing
        self.blocks: SimpleQueue[Block] = SimpleQueue()
        self.stats = stats
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        for target, name in ((self._flow, "flow-poll"), (self._amp, "amp-poll")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, join_s: float = 2.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=join_s)

    def _wait_rig_time(self, t: float) -> bool:
        """Wait until rig time t (False if stopping). On a virtual clock, whoever owns the clock
        moves it: wait to be woken when it passes t rather than moving it ourselves."""
        if self.clock.virtual:
            return self.clock.wait_until(t, self._stop) and not self._stop.is_set()
        while self.clock.now() < t:
            if self._stop.wait(min(0.05, max(0.0, t - self.clock.now()))):
                return False
        return not self._stop.is_set()

    # ------------------------------------------------------------------ the amplifier
    def _amp(self) -> None:
        try:
            self._poll_amp()
        finally:
            self.clock.release("amp-poll")

    def _poll_amp(self) -> None:
        t_next = self.clock.now()
        while True:
            self.clock.hold("amp-poll", t_next)  # virtual time: not past t_next unread
            if not self._wait_rig_time(t_next):
                return
            t_next += AMP_POLL_S
            if self.safing.is_set():
                continue
            try:
                with self.amp_lock:
                    self.amplifier.check_faults()
            except InstrumentError as e:
                self.on_fault(e)
                return

    # ------------------------------------------------------------------ the flow meter
    def _flow(self) -> None:
        try:
            self._poll_flow()
        finally:
            self.clock.release("flowmeter")

    def _poll_flow(self) -> None:
        t_next = self.clock.now()
        errors_in_row = 0
        while True:
            self.clock.hold("flowmeter", t_next)  # virtual time: not past t_next unpolled
            if not self._wait_rig_time(t_next):
                break
            t_next += self.period_s
            # polling now: the clock may go on while the requests travel (the reading is
            # stamped at their midpoint), only not past the next poll
            self.clock.hold("flowmeter", t_next)
            try:
                r = self.flowmeter.read()
                errors_in_row = 0
                ok = bool(r.valid)
                vals = (
                    (self.calibrated("flow", r.flow_m3s), self.calibrated("volume", r.volume_m3))
                    if ok
                    else (np.nan, np.nan)
                )
                t = r.t_s
            except InstrumentError as e:
                self.stats["flow_errors"] += 1
                errors_in_row += 1
                if errors_in_row >= FLOW_ERRORS_TO_FAULT:
                    self.on_fault(e)
                ok, vals, t = False, (np.nan, np.nan), self.clock.now()
            self.stats["flow_polls"] += 1
            for (ch, units), v in zip(FLOW_CHANNELS.items(), vals):
                self.blocks.put(Block(ch, np.array([t]), np.array([v]), np.array([ok]), units))
