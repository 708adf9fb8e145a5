"""The simulated 33500B's status (IEEE 488.2, as sim.py's docstring describes it): the error queue
and the standard event status register, its enable register and the service request enable, the
status byte summarising them. A part the simulator owns and hands to its command handlers."""

from __future__ import annotations

from collections import deque

from drivers.siggen.sim_scpi import _ERRORS
from drivers.siggen.sim_state import QUEUE_DEPTH


class StatusRegisters:
    """Error queue (QUEUE_DEPTH entries; one arriving when it is full replaces the newest with
    -350), *ESR bits by error class, *ESE, *SRE; `stb()` is *STB?."""

    def __init__(self) -> None:
        self.errors: deque[tuple[int, str]] = deque()
        self.esr = 0
        self.ese = 0
        self.sre = 0

    def error(self, code: int, message: str | None = None) -> None:
        """Queue an error and set its class's *ESR bit."""
        message = message if message is not None else _ERRORS.get(code, "Error")
        if len(self.errors) >= QUEUE_DEPTH:
            self.errors[-1] = (-350, "Queue overflow")
        else:
            self.errors.append((code, message))
        if -199 <= code <= -100:
            self.esr |= 32
        elif -299 <= code <= -200:
            self.esr |= 16
        elif -499 <= code <= -400:
            self.esr |= 4
        elif code != 0:
            self.esr |= 8

    def next_error(self) -> str:
        """SYST:ERR?'s reply: the oldest error, removed from the queue, or +0 "No error"."""
        if not self.errors:
            return '+0,"No error"'
        code, message = self.errors.popleft()
        return f'{code:+d},"{message}"'

    def clear(self) -> None:
        """*CLS: the queue emptied, *ESR cleared (ESE and SRE kept)."""
        self.errors.clear()
        self.esr = 0

    def take_esr(self) -> int:
        """*ESR?: read and clear."""
        esr, self.esr = self.esr, 0
        return esr

    def stb(self) -> int:
        """*STB?: bit 2 the error queue not empty, bit 5 ESR & ESE, bit 6 the master summary."""
        stb = (4 if self.errors else 0) | (32 if self.esr & self.ese else 0)
        return stb | (64 if stb & self.sre else 0)
