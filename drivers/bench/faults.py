"""The simulated rig's fault schedule (the rig file's `simulation.faults`): each entry fires at
its rig time on the simulated instrument it names, through that simulator's own fault injection.

The vocabulary (instrument -> fault -> value) is `drivers.bench.rigfile_sim.SIM_FAULTS`, checked when the
rig file is read; `FaultSchedule` carries it out. On a virtual clock it waits for the clock to
reach each time (woken by the clock, never polling ahead of it); in real time it sleeps until then.
What fired is kept in `fired` (rig time, instrument, fault, value), for the session's events.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.core.clock import RigClock
    from drivers.bench.rigfile_sim import Fault


def _can(n: object, fault: str, value: float | None) -> None:
    if fault == "silent":
        n.silence()  # type: ignore[attr-defined]
    elif fault == "resume":
        n.resume()  # type: ignore[attr-defined]
    elif fault == "stuck":
        n.stick()  # type: ignore[attr-defined]
    elif fault == "bad_frames":
        n.bad_frames(int(value))  # type: ignore[attr-defined,arg-type]
    elif fault == "emcy":
        n.set_error(f"scheduled 0x{int(value):04X}", int(value), 0x01)  # type: ignore[attr-defined,arg-type]
    else:
        raise ValueError(fault)


def apply(targets: Mapping[str, object], instrument: str, fault: str, value: float | None) -> None:
    """Inject one fault now (the names as in drivers.bench.rigfile_sim.SIM_FAULTS)."""
    t = targets[instrument]
    if instrument == "plant":
        t.inject_pressure_offset(fault.removeprefix("pressure_offset_"), float(value))  # type: ignore[attr-defined,arg-type]
    elif instrument == "amplifier":
        if fault == "clear":
            t.clear_faults()  # type: ignore[attr-defined]
        elif fault == "interlock_closed":
            t.close_interlock()  # type: ignore[attr-defined]
        elif fault == "drop_replies":
            t.drop_replies(int(value))  # type: ignore[attr-defined,arg-type]
        elif fault == "corrupt_reply":
            t.corrupt_next_reply("command")  # type: ignore[attr-defined]
        else:
            t.inject_fault(fault)  # type: ignore[attr-defined]
    elif instrument == "generator":
        if fault == "error":
            t.inject_error(int(value), "Scheduled fault")  # type: ignore[attr-defined,arg-type]
        else:
            t.drop_replies(int(value))  # type: ignore[attr-defined,arg-type]
    elif instrument == "flowmeter":
        if fault in ("sensor_fault", "sensor_ok"):
            t.set_sensor_fault(fault == "sensor_fault")  # type: ignore[attr-defined]
        elif fault == "exception":
            t.inject_exception(int(value), 1)  # type: ignore[attr-defined,arg-type]
        elif fault == "drop_replies":
            t.drop_replies(int(value))  # type: ignore[attr-defined,arg-type]
        else:
            t.corrupt_next_reply()  # type: ignore[attr-defined]
    else:  # a CAN sensor, by its first channel
        _can(t, fault, value)


class FaultSchedule:
    """Fires `faults` (sorted by time) on `targets` as the rig clock reaches each."""

    def __init__(
        self,
        faults: Sequence["Fault"],
        targets: Mapping[str, object],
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
        A second call does nothing."""
        self.t0_s = float(t0_s)
        if self.faults and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-faults", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        for f in self.faults:
            at = self.t0_s + f.at_s
            if self.clock.virtual:
                if not self.clock.wait_until(at, self._stop):
                    return
            else:
                while not self._stop.is_set() and self.clock.now() < at:
                    self._stop.wait(min(0.05, max(at - self.clock.now(), 0.0)))
                if self._stop.is_set():
                    return
            try:
                apply(self.targets, f.instrument, f.fault, f.value)
            except Exception as e:  # noqa: BLE001 - a fault that cannot be injected is reported
                self.errors.append(f"{f.instrument}.{f.fault} at {f.at_s:g} s: {e!r}")
                continue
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
