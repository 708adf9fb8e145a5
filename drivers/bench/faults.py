"""The simulated rig's fault schedule (the rig file's `simulation.faults`): each entry fires at
its rig time on the simulated instrument it names, through that simulator's own fault injection.

The vocabulary (instrument -> fault -> value) is `drivers.bench.rigfile_sim.SIM_FAULTS`, checked when the
rig file is read; `FaultSchedule` carries it out. On a virtual clock it waits for the clock to
reach each time (woken by the clock, never polling ahead of it), holding the clock there until the
fault has fired; in real time it sleeps until then.
Each simulator injects through its own typed `inject_scheduled(fault, value)` (`FaultTarget`).
What fired is kept in `fired` (rig time, instrument, fault, value), for the session's events.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from drivers.core.clock import RigClock
    from drivers.bench.rigfile_sim import Fault


class FaultTarget(Protocol):
    """What the schedule calls: a simulator's typed fault injection (each simulator maps its
    part of SIM_FAULTS onto its own methods; the plant, the serial simulators, the CAN nodes)."""

    def inject_scheduled(self, fault: str, value: float | None) -> None: ...


def apply(
    targets: Mapping[str, FaultTarget], instrument: str, fault: str, value: float | None
) -> None:
    """Inject one fault now (the names as in drivers.bench.rigfile_sim.SIM_FAULTS)."""
    targets[instrument].inject_scheduled(fault, value)


class FaultLog(Protocol):
    """The schedule as its user (drivers/bench/rig.py) sees it, in this process or by proxy."""

    def start(self, t0_s: float = 0.0) -> None: ...
    def take(self) -> list[tuple[float, str, str, float | None]]: ...


class FaultSchedule:
    """Fires `faults` (sorted by time) on `targets` as the rig clock reaches each."""

    def __init__(
        self,
        faults: Sequence["Fault"],
        targets: Mapping[str, FaultTarget],
        clock: "RigClock",
        *,
        on_fire: Callable[[float, str, str, float | None], None] | None = None,
    ) -> None:
        self.faults = sorted(faults, key=lambda f: f.at_s)
        self.targets = targets
        self.clock = clock
        self.on_fire = on_fire
        self.fired: list[tuple[float, str, str, float | None]] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0_s = 0.0

    def start(self, t0_s: float = 0.0) -> None:
        """Fire each fault at rig time t0_s + at_s: the rig arms it when it starts acquiring
        (`Rig.start`, t0_s = that instant), so `at_s` counts from the run's start on every clock
        (on the wall clock rig time has run on through the connect; on a virtual one it has not).
        A second call does nothing. On a virtual clock the schedule holds the clock at each
        fault's time until it has fired (a busy machine slow to wake its thread cannot make the
        fault land later in rig time)."""
        if self._thread is not None:
            return
        self.t0_s = float(t0_s)
        if self.faults:
            self.clock.hold("sim-faults", self.t0_s + self.faults[0].at_s)
            self._thread = threading.Thread(target=self._run, name="sim-faults", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        try:
            self._fire_all()
        finally:
            self.clock.release("sim-faults")

    def _fire_all(self) -> None:
        for n, f in enumerate(self.faults):
            at = self.t0_s + f.at_s
            if self.clock.virtual:
                if not self.clock.wait_until(at, self._stop):
                    return
            else:
                while not self._stop.is_set() and self.clock.now() < at:
                    self._stop.wait(min(0.05, max(at - self.clock.now(), 0.0)))
                if self._stop.is_set():
                    return
            self._fire(f)
            if n + 1 < len(self.faults):  # the clock on to the next fault's time, not past it
                self.clock.hold("sim-faults", self.t0_s + self.faults[n + 1].at_s)

    def _fire(self, f: "Fault") -> None:
        try:
            apply(self.targets, f.instrument, f.fault, f.value)
        except Exception as e:  # noqa: BLE001 - a fault that cannot be injected is reported
            self.errors.append(f"{f.instrument}.{f.fault} at {f.at_s:g} s: {e!r}")
            return
        entry = (self.clock.now(), f.instrument, f.fault, f.value)
        self.fired.append(entry)
        if self.on_fire is not None:
            self.on_fire(*entry)

    def take(self) -> list[tuple[float, str, str, float | None]]:
        """What fired since the last call."""
        out, self.fired = self.fired, []
        return out

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
