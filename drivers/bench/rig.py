"""The rig: every instrument of a rig file, connected, acquiring, and brought to a safe state.

This is the one factory that builds a rig from a rig file; nothing else names a concrete simulated
instrument. On the simulated rig (`simulated: true`, the built-in default) it also builds the plant
and puts a simulated instrument at the far end of each real transport: a pseudo-terminal pair for
the generator, the amplifier and the flow meter, and the simulated CAN bench (drivers/canopen/sim/hub.py:
in its own process it is served as socketcand on 127.0.0.1, which the master joins as any
python-can client would). The drivers are the same either way.

Acquisition (after `start()`):
- the CAN master's SYNC (the rig clock) and its PDO collector: p_ch, p_h, p_l, p_acc [Pa],
  x_L [m], v_L [m/s], and from the CiA 401 module sampling the amplifier's monitor outputs
  i_coil [A], u_coil [V], all on the same SYNC;
- a thread polling the flow meter at `poll_hz`: flow [m^3/s], volume [m^3];
- on the simulated rig, the plant's thread (real time) or on-demand computation (virtual clock).
`read_blocks()` hands out everything that arrived since the last call.

On a virtual clock (`--fast`) the flow-meter poller holds the clock at the
rig time they must act at (drivers/core/clock.py), so every instrument is read at the rig time it would
be read in real time however slowly the machine runs the threads.
"""

from __future__ import annotations

import contextlib
import gc
import sys
import threading
from pathlib import Path
from queue import Empty


from drivers.core.blocks import Block
from drivers.core.clock import VirtualClock, WallClock
from drivers.core.errors import InstrumentError, InstrumentFault
from typing import TYPE_CHECKING, Callable, Literal

from drivers.channels import CAN_CHANNELS, FLOW_CHANNELS
from drivers.bench.rigfile import RigConfig, RigFileError, load_rig

from drivers.bench.riglike import RigEvent

if TYPE_CHECKING:
    from drivers.amplifier.driver import Amplifier
    from drivers.bench.faults import FaultLog
    from drivers.bench.riglike import AcquisitionStats, AppliedDrive, SafeStateReport
    from drivers.bench.simhost import SimHost
    from drivers.bench.status import RigStatus
    from drivers.canopen.master import CanMaster
    from drivers.core.instrument import Instrument, Row
    from drivers.flowmeter.driver import FlowMeter
    from drivers.siggen.driver import SignalGenerator
from drivers.bench.rig_open import RigOpener, SimulatedPlant
from drivers.bench.rig_pollers import RigPollers
from drivers.bench.rig_status import RigReporter

ClockMode = Literal["wall", "paced", "fast"]


SWITCH_INTERVAL_S = 0.0005  # the GIL hand-over interval while acquiring in real time


class Rig:
    """A connected rig. Use `Rig.open(...)` as a context manager. It owns two parts: its opener
    (drivers/bench/rig_open.py: builds and connects the instruments) and, once they are open,
    its reporter (drivers/bench/rig_status.py: what it reports about them)."""

    # the instruments, each set as soon as it is open (`_build`): absent before
    generator: SignalGenerator
    amplifier: Amplifier
    flowmeter: FlowMeter
    can: CanMaster
    _reporter: RigReporter

    def __init__(
        self,
        config: RigConfig,
        rig_text: str,
        rig_path: Path,
        *,
        fast: bool = False,
        paced: bool = False,
    ):
        if (fast or paced) and not config.simulated:
            raise RigFileError(
                f"{rig_path}: {'--fast' if fast else 'a paced clock'} (virtual time) "
                f"needs a simulated rig; this rig file describes real hardware "
                f"(simulated: false)"
            )
        if fast and paced:
            raise ValueError("fast and paced exclude each other")
        self.config, self.rig_text, self.rig_path = config, rig_text, rig_path
        self.simulated = config.simulated
        # virtual time: as fast as the plant computes (fast), or never ahead of the wall (paced)
        self.clock = VirtualClock(paced=paced) if fast or paced else WallClock()
        self.mode: ClockMode = "fast" if fast else "paced" if paced else "wall"
        self.channels = {
            **{
                ch: u
                for ch, u in CAN_CHANNELS.items()
                if config.current_monitor is not None or not ch.endswith("_coil")
            },
            **FLOW_CHANNELS,
        }
        self.plant: SimulatedPlant | None = None
        self.sim: dict[str, object] = {}
        self._fault_log: FaultLog | None = None  # the simulation's fault schedule (sim["faults"])
        # the simulated rig in its own process (drivers/bench/simhost.py): in real time, unless the
        # rig file says `simulation: {process: inline}`; on a virtual clock always in this one
        self.separate_simulation = bool(
            self.simulated
            and not self.clock.virtual
            and config.simulation is not None
            and config.simulation.process == "separate"
        )
        self._host: SimHost | None = None
        self._switch_interval: float | None = None
        self._stack = contextlib.ExitStack()
        self._pollers: RigPollers | None = None  # the amplifier's and flow meter's threads
        self._faults: list[InstrumentError] = []
        self._amp_lock = threading.Lock()
        self._safing = threading.Event()  # set during the safe state: the poller keeps off
        self._started = False
        self._closed = False
        self.stats = {"flow_polls": 0, "flow_errors": 0}
        self._progress: list[str] = []
        self._connect_events: list[RigEvent] = []  # what connecting found: to the session
        self._identities: dict[str, str] = {}
        self._opener = RigOpener(
            config,
            self.clock,
            self._stack,
            rig_path,
            progress=self._progress,
            events=self._connect_events,
            identities=self._identities,
        )

    # ------------------------------------------------------------------ building
    @classmethod
    def open(
        cls,
        rig_file: str | Path | None = None,
        *,
        fast: bool = False,
        paced: bool = False,
        safe_if_failed: bool = True,
        meanwhile: Callable[[], object] | None = None,
    ) -> "Rig":
        """Build and connect the rig of `rig_file` (None: the built-in simulated rig). A simulated
        rig runs on the wall clock (real time, the simulation in its own process: what a real
        rig's acquisition meets), or on a virtual clock: `paced` (never ahead of the wall; on a
        machine too busy for real time it runs slower and says so: no sample can be lost) or
        `fast` (as fast as the plant computes). A connect that fails (or is interrupted) after
        the generator or the amplifier was opened puts those in their safe state (unless
        `safe_if_failed` is False: a command that only looks, `rig devices`) and says so.
        `meanwhile()`, if given, runs once before the instruments open: while the simulated
        bench's process starts, if it has one (a caller's own set-up, e.g. the model loaded)."""
        config, text, path = load_rig(rig_file)
        rig = cls(config, text, path, fast=fast, paced=paced)
        try:
            rig._build(meanwhile)
            rig._connect()
        except BaseException as e:  # (a signal's, too): what connected to its safe state
            from drivers.bench.safe_state import after_failed_connect

            try:
                said = after_failed_connect(rig, e) if safe_if_failed else ()
                if isinstance(e, InstrumentError):  # what the failed connect got done, on record
                    e.identified = tuple(rig.progress()) + said
            finally:
                rig.close()  # (a signal's exception during the safe state: closed all the same)
            raise
        return rig

    def progress(self) -> list[str]:
        """What connecting has opened and identified so far (for the record of a failed one)."""
        out = list(self._progress)
        can = getattr(self, "can", None)
        if can is not None:
            out += can.commissioned
        out += [f"{k}: {v}" for k, v in self._identities.items() if not k.startswith("can node")]
        return out

    def _build(self, meanwhile: Callable[[], object] | None = None) -> None:
        """The instruments opened in order by the opener, each kept here as soon as it is open
        (a failed connect's safe state needs what had opened), then the reporter given them;
        `meanwhile()` first (on the simulated bench: while its process starts)."""
        o = self._opener
        if not self.simulated and meanwhile is not None:
            meanwhile()
        bench = o.simulation(self.separate_simulation, meanwhile) if self.simulated else None
        if bench is not None:
            self._host, self.plant, self.sim = bench.host, bench.plant, bench.instruments
            self._fault_log = bench.faults
        ports = o.ports(bench)
        self.can = o.can_master(bench)
        self.generator = o.generator(ports["generator"])
        self.amplifier = o.amplifier(ports["amplifier"])
        self.flowmeter = o.flowmeter(ports["flowmeter"])
        self._reporter = RigReporter(
            self.config,
            self.generator,
            self.amplifier,
            self.flowmeter,
            self.can,
            stats=self.stats,
            amp_lock=self._amp_lock,
            identities=self._identities,
        )
        self._pollers = RigPollers(
            self.clock,
            self.amplifier,
            self._amp_lock,
            self.flowmeter,
            self.config.flowmeter.poll_hz,
            self._calibrated,
            self._fault,
            self._safing,
            self.stats,
        )

    def _connect(self) -> None:
        """CAN commissioning, *IDN?, the generator's known state, amplifier faults (the opener's)."""
        self._opener.connect(self.generator, self.amplifier, self.flowmeter, self.can)

    def identities(self) -> dict[str, str]:
        return dict(self._identities)

    def quanta(self) -> dict[str, tuple[float, float]]:
        """channel -> (scale, offset) of the channels whose values are integer counts x scale +
        offset (the CAN sensors' INT16/INT32 once commissioned): the session stores the counts."""
        can = getattr(self, "can", None)
        return can.quanta() if can is not None else {}

    # ------------------------------------------------------------ what it reports
    def acquisition_stats(self) -> AcquisitionStats:
        """What acquisition delivered and lost so far (for the session's record)."""
        return self._reporter.acquisition_stats()

    def instruments(self) -> dict[str, Instrument]:
        """Every instrument by name: generator, amplifier, flow meter, then the CAN sensors."""
        return self._reporter.instruments()

    def describe(self) -> dict[str, list[Row]]:
        """Each instrument's rows (name, value, units), by name."""
        return self._reporter.describe()

    def status(self) -> RigStatus:
        """Identity, state and a few live readings with units (for `rig devices`)."""
        return self._reporter.status()

    # --------------------------------------------------------------- acquisition
    def start(self) -> None:
        """Start acquiring: plant (real time), SYNC, flow polling."""
        if self._started:
            return
        self._started = True
        # everything built so far lives as long as the rig: move it out of the cyclic garbage
        # collector's reach, so that full collections (which hold the GIL while they walk every
        # object) have less to walk while the SYNC thread keeps time
        gc.collect()
        gc.freeze()
        if not self.clock.virtual:
            # the SYNC thread and the CAN receive thread must get the GIL within a fraction of the
            # 1 ms SYNC period while the runner writes HDF5 and the stream converts arrays:
            # hand the GIL over every 0.5 ms instead of Python's 5 ms (restored by close())
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        if self.plant is not None and self._host is None:
            self.plant.start()  # (in its own process it runs from the start)
        self._arm_faults()
        self.can.start()
        assert self._pollers is not None  # (built with the instruments)
        self._pollers.start()

    def _arm_faults(self) -> None:
        """The simulated rig's fault schedule counts from now, the run's start, on every clock."""
        sim = self.config.simulation
        faults = self._fault_log if sim is not None and sim.faults else None
        if faults is not None:
            t0 = self.clock.now()
            faults.start(t0)
            self._connect_events.append(
                RigEvent("fault_schedule", f"armed: at_s counts from rig time {t0:.4f} s", t0)
            )

    def _fault(self, e: InstrumentError) -> None:
        self._faults.append(e)

    def _calibrated(self, channel: str, value: float) -> float:
        """The rig file's calibration of a channel read here (CAN sensors apply their own)."""
        cal = self.config.calibration.get(channel)
        return value if cal is None else cal.scale * value + cal.offset

    def read_blocks(self) -> list[Block]:
        """Every block that arrived since the last call (CAN, flow meter)."""
        out = list(self.can.read_blocks()) if self._started else []
        flow = self._pollers.blocks if self._pollers is not None else None
        while flow is not None:
            try:
                out.append(flow.get_nowait())
            except Empty:
                break
        return [b for b in out if len(b)]

    def check(self, *, fresh: bool = False) -> None:
        """Raise the first fault seen: an instrument thread's error or a CAN sensor's.
        ``fresh``: first read the amplifier's fault state now (it reports faults only when asked;
        its poller reads them every AMP_POLL_S, drivers/bench/rig_pollers.py), e.g. at the end of a window whose data are only
        a verdict on the sensors if the drive stayed on throughout (the commissioning probe)."""
        if fresh and not self._faults and not self._safing.is_set():
            try:
                with self._amp_lock:
                    self.amplifier.check_faults()
            except InstrumentError as e:
                self._fault(e)
        if self._faults:
            raise self._faults[0]
        self.can.check()
        if self._host is not None:
            err = self._host.check()
            if err is not None:
                raise InstrumentFault("plant", "simulate", err)
        elif self.plant is not None and self.plant.error is not None:
            raise InstrumentFault(
                "plant", "simulate", f"the simulated plant failed: {self.plant.error!r}"
            )

    # ------------------------------------------------------------------ drive
    def apply_drive(self, frequency_hz: float, vpp_v: float, offset_v: float) -> "AppliedDrive":
        """Set the generator's sine and read back what it applied."""
        from drivers.bench.riglike import AppliedDrive

        s = self.generator.apply_sine(frequency_hz, vpp_v, offset_v)
        return AppliedDrive(
            frequency_hz=s.frequency_hz,
            vpp_v=s.vpp_v,
            offset_v=s.offset_v,
            output_on=s.output_on,
            t_s=s.t_s,
            gain=self.config.amplifier.gain,
        )

    def drive_on(self) -> None:
        """The amplifier's input relay (the rig file's), its output relay on (refused while it
        reports a fault or an open interlock), then the generator's output on."""
        with self._amp_lock:
            self.amplifier.check_faults()
            self.amplifier.select_input(self.config.amplifier.input)
            self.amplifier.enable()
        self.generator.output(True)

    def drive_off(self) -> None:
        """Generator output off, then amplifier standby: the drive stopped for an operator's
        action in the middle of a run (raises if either fails; safe_state() never does)."""
        self.generator.output(False)
        with self._amp_lock:
            self.amplifier.standby()

    def safe_state(self) -> "SafeStateReport":
        """Generator output off and amplifier standby, each confirmed by its read-back, at once
        and independently (drivers/bench/safe_state.py: each in its own thread, retried within
        its own budget, every attempt logged), so that neither waits on the other. Only the
        parts connected so far (a failed connect). Never raises. The amplifier poller is kept
        off the amplifier's port meanwhile."""
        from drivers.bench.safe_state import SafePart, run_parts

        parts = []
        gen, amp = getattr(self, "generator", None), getattr(self, "amplifier", None)
        if gen is not None:  # OUTP OFF, read back (one retry inside)
            parts.append(SafePart("generator", gen.safe_off, requests=lambda: gen.retries))
        if amp is not None:  # output relay off, status read back; the port drained between
            parts.append(
                SafePart("amplifier", self._standby_once, amp.drain, requests=lambda: amp.retries)
            )
        self._safing.set()
        try:
            return run_parts(
                parts, what={"generator": "generator output off", "amplifier": "amplifier standby"}
            )
        finally:
            self._safing.clear()

    def _standby_once(self) -> None:
        """One standby attempt, the amplifier poller's lock taken (or not, after a while)."""
        got = self._amp_lock.acquire(timeout=2.0 * self.config.amplifier.timeout_s)
        try:
            self.amplifier.standby()
        finally:
            if got:
                self._amp_lock.release()

    # ---------------------------------------------- what a person does on a real rig
    def _sim_only(self, what: str):
        if self.plant is None:
            raise NotImplementedError(f"{what} is done by the operator on a real rig")
        return self.plant

    def set_load(self, kg: float) -> None:
        self._sim_only("changing the load").set_load(kg)

    def set_accumulator(self, pa: float) -> None:
        self._sim_only("recharging the accumulator").set_accumulator(pa)

    def recentre(self) -> None:
        if self.plant is not None:
            self.plant.recentre()

    def reset_interlock(self) -> bool:
        """The operator's reset of the amplifier's latched interlock trip, sent once; -> whether
        the interlock reads closed afterwards. Never called on the rig's own account: only
        rig/run/interlock.py, after the operator's yes."""
        with self._amp_lock:
            self.amplifier.reset_interlock()
            return not self.amplifier.interlock_open()

    def take_events(self) -> list[RigEvent]:
        """What the instruments said since the last call that the session keeps, e.g. every
        EMCY of a CAN node (with the effect the rig file gives its code)."""
        n = len(self._connect_events)  # (the list the opener writes: taken from, not replaced;
        out = self._connect_events[:n]  # one appended meanwhile stays for the next call)
        del self._connect_events[:n]
        out += [RigEvent(e.kind, e.message, e.t_s, e.effect) for e in self.can.take_events()]
        sim = self.config.simulation
        faults = self._fault_log if sim is not None and sim.faults else None
        if faults is not None:  # the simulated rig's fault schedule
            for t, inst, fault, value in faults.take():
                text = f"simulation: {inst}: {fault}" + ("" if value is None else f" ({value:g})")
                out.append(RigEvent("fault_injected", text, t))
        return out

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Stop acquisition and close every transport (idempotent; never raises)."""
        if self._closed:
            return
        self._closed = True
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
        if self._pollers is not None:
            self._pollers.stop()
        with contextlib.suppress(Exception):
            if getattr(self, "can", None) is not None:
                self.can.stop()
        with contextlib.suppress(Exception):
            self._stack.close()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
