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
import math
import sys
import threading
from pathlib import Path
from queue import Empty, SimpleQueue

import numpy as np

from drivers.core.blocks import Block
from drivers.core.clock import VirtualClock, WallClock
from drivers.core.errors import InstrumentError, InstrumentFault
from drivers.core.instrument import Instrument, Row
from typing import TYPE_CHECKING, Literal

from drivers.channels import CAN_CHANNELS, FLOW_CHANNELS
from drivers.bench.rigfile import RigConfig, RigFileError, load_rig
from drivers.bench.status import (
    AmplifierStatus,
    CanNodeStatus,
    CanStatus,
    FlowmeterStatus,
    GeneratorStatus,
    RigStatus,
)

from drivers.bench.riglike import RigEvent

if TYPE_CHECKING:
    from drivers.bench.riglike import AcquisitionStats, AppliedDrive, SafeStateReport

ClockMode = Literal["wall", "paced", "fast"]
SWITCH_INTERVAL_S = 0.0005  # the GIL hand-over interval while acquiring in real time
AMP_POLL_S = 0.2  # how often (rig time) the amplifier's fault state is read


#: python-can filters that pass no frame of a CANopen (11-bit) network: extended frames only
NOTHING_FILTER: list[dict] = [{"can_id": 0, "can_mask": 0, "extended": True}]


def _quiet_python_can() -> None:
    """Quiet python-can's loggers of pcan and kvaser (the start of Rig._open_can)."""
    import logging

    # python-can warns that, without the `uptime` package, pcan stamps are relative to the
    # boot (the rig's time base already handles it: CanBus.resolved_timebase), and that
    # kvaser's canlib is absent (_open_can's one-line error says so): noise beside that line
    for name in ("can.pcan", "can.kvaser"):
        logging.getLogger(name).setLevel(logging.ERROR)


class Rig:
    """A connected rig. Use `Rig.open(...)` as a context manager."""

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
        self.plant = None
        self.sim: dict[str, object] = {}
        # the simulated rig in its own process (drivers/bench/simhost.py): in real time, unless the
        # rig file says `simulation: {process: inline}`; on a virtual clock always in this one
        self.separate_simulation = bool(
            self.simulated
            and not self.clock.virtual
            and config.simulation is not None
            and config.simulation.process == "separate"
        )
        self._host = None
        self._switch_interval: float | None = None
        self._stack = contextlib.ExitStack()
        self._queue: SimpleQueue[Block] = SimpleQueue()
        self._faults: list[InstrumentError] = []
        self._amp_lock = threading.Lock()
        self._safing = threading.Event()  # set during the safe state: the poller keeps off
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False
        self.stats = {"flow_polls": 0, "flow_errors": 0}
        self._progress: list[str] = []
        self._connect_events: list[RigEvent] = []  # what connecting found: to the session

    # ------------------------------------------------------------------ building
    @classmethod
    def open(
        cls,
        rig_file: str | Path | None = None,
        *,
        fast: bool = False,
        paced: bool = False,
        safe_if_failed: bool = True,
    ) -> "Rig":
        """Build and connect the rig of `rig_file` (None: the built-in simulated rig). A simulated
        rig runs on the wall clock (real time, the simulation in its own process: what a real
        rig's acquisition meets), or on a virtual clock: `paced` (never ahead of the wall; on a
        machine too busy for real time it runs slower and says so: no sample can be lost) or
        `fast` (as fast as the plant computes). A connect that fails (or is interrupted) after
        the generator or the amplifier was opened puts those in their safe state (unless
        `safe_if_failed` is False: a command that only looks, `rig devices`) and says so."""
        config, text, path = load_rig(rig_file)
        rig = cls(config, text, path, fast=fast, paced=paced)
        try:
            rig._build()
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
        out += [
            f"{k}: {v}"
            for k, v in getattr(self, "_identities", {}).items()
            if not k.startswith("can node")
        ]
        return out

    def _build(self) -> None:
        from drivers.amplifier.driver import Amplifier
        from drivers.flowmeter.driver import FlowMeter
        from drivers.siggen.driver import SignalGenerator

        c = self.config
        ports = {
            "generator": c.generator.port,
            "amplifier": c.amplifier.port,
            "flowmeter": c.flowmeter.port,
        }
        before_sync = None
        can_kwargs = c.can.python_can_kwargs()
        timebase = c.can.resolved_timebase()
        buses: tuple[object, object] | None = None
        if self.simulated:
            ports, before_sync, can_kwargs, buses = self._build_simulation()
            timebase = "host"  # the simulated bus stamps on time.time()
        self._open_can(can_kwargs, buses, timebase, before_sync)
        self.can.heartbeat_consumer_s = c.can.consumer_time_s()  # the rig file's, or 3 x producer
        self._progress.append(
            f"CAN bus ({can_kwargs.get('interface')}, {can_kwargs.get('channel')}): opened"
        )
        self.generator = _opened(
            "signal generator",
            ports["generator"],
            lambda: SignalGenerator.open(
                ports["generator"],
                self.clock,
                baudrate=c.generator.baudrate,
                timeout_s=c.generator.timeout_s,
                load_ohm=c.generator.load_ohm,
            ),
        )
        self._stack.callback(self.generator.close)
        self._progress.append(f"signal generator: {ports['generator']} opened")
        self.amplifier = _opened(
            "power amplifier",
            ports["amplifier"],
            lambda: Amplifier.open(
                ports["amplifier"],
                self.clock,
                baudrate=c.amplifier.baudrate,
                timeout_s=c.amplifier.timeout_s,
                address=c.amplifier.address,
                interlock_on_means=c.amplifier.interlock_on_means,
            ),
        )
        self._stack.callback(self.amplifier.close)
        self._progress.append(f"power amplifier: {ports['amplifier']} opened")
        fm = c.flowmeter
        self.flowmeter = _opened(
            "flow meter",
            ports["flowmeter"],
            lambda: FlowMeter.open(
                ports["flowmeter"],
                self.clock,
                baudrate=fm.baudrate,
                timeout_s=fm.timeout_s,
                device_id=fm.device_id,
                byte_order=fm.byte_order,
                parity=fm.parity,
                stopbits=fm.stopbits,
                register_map=fm.register_map(),
            ),
        )
        self._stack.callback(self.flowmeter.close)
        self._progress.append(f"flow meter: {ports['flowmeter']} opened")

    def _sync_timer(self, buses) -> str:
        """What times the SYNC (the start of _open_can): the master's thread, the simulated bench's
        socketcand server (BCM), or the rig file's choice."""
        c = self.config.can
        if self.clock.virtual or buses is not None:
            return "thread"  # lock-step, or the simulated bus in this process
        elif self.simulated and "sync_timer" not in c.model_fields_set:
            return "bcm"  # the simulated bench's socketcand server times it
        else:
            return c.resolved_timer()

    def _open_can(self, kwargs: dict, buses, timebase: str, before_sync) -> None:
        """The master's network and the bus its SYNC goes out on (drivers/canopen/master.py: the master
        reads its SYNC back in bus order), then the sensors of the rig file and the master."""
        import can

        from drivers.canopen.master import CanMaster
        from drivers.canopen.network import open_network

        c = self.config.can
        where = ", ".join(
            f"{k} {v}" for k, v in kwargs.items() if k in ("interface", "channel", "host", "port")
        )

        def bus_error(e: Exception) -> InstrumentError:
            return InstrumentError(f"CAN bus ({where})", "open", f"cannot open the bus: {e}")

        timer = self._sync_timer(buses)
        _quiet_python_can()
        try:
            if buses is None and kwargs.get("interface") == "socketcand":
                # python-can's client warns each time a read ends mid-frame (it keeps the part and
                # reads on: harmless, frequent on a busy bus), and retries a refused connection
                # for 10 s: quiet the one, and ask once, at once, for the other
                import logging
                import socket

                logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
                socket.create_connection(
                    (str(kwargs["host"]), int(kwargs["port"])), timeout=3.0
                ).close()
            if buses is not None:
                net = open_network(bus=buses[0])
                sync_bus = buses[1]
            elif timer == "bcm":
                from drivers.canopen.sync import SocketcandBcm

                net = open_network(**kwargs)
                self._stack.callback(net.disconnect)
                sync_bus = SocketcandBcm(
                    str(kwargs["host"]), int(kwargs["port"]), str(kwargs["channel"])
                )
            elif c.resolved_echo() == "own":
                net = open_network(**{**kwargs, "receive_own_messages": True})
                sync_bus = net.bus
            else:
                net = open_network(**kwargs)
                self._stack.callback(net.disconnect)
                # the SYNC bus only sends: a filter no frame of an 11-bit CANopen network matches
                # keeps its receive queue empty (socketcan filters in the kernel)
                sync_bus = can.Bus(**kwargs, can_filters=NOTHING_FILTER)
        except (can.CanError, OSError, ValueError, ImportError, TimeoutError) as e:
            raise bus_error(e) from None
        except InstrumentError as e:
            raise bus_error(Exception(e.detail)) from None
        except Exception as e:  # noqa: BLE001 - a vendor library absent or broken fails in its own way
            # (python-can's kvaser interface without canlib raises NameError): say which, in one line
            raise bus_error(
                Exception(f"the interface's library is missing or broken ({type(e).__name__}: {e})")
            ) from None
        if buses is not None or (timer != "bcm" and c.resolved_echo() == "own"):
            self._stack.callback(net.disconnect)
        if sync_bus is not net.bus:
            self._stack.callback(sync_bus.shutdown)
        self.can = CanMaster(
            net,
            self.clock,
            can_sensors(net, self.config),
            sync_bus=sync_bus,
            sync_rate_hz=c.sync_hz,
            bitrate=c.bitrate,
            sync_counter=c.sync_counter,
            sync_window_us=c.sync_window_us,
            sync_timer=timer,
            timebase=timebase,
            connect_timeout_s=c.heartbeat_timeout_s,
            before_sync=before_sync,
        )
        self._stack.callback(self.can.close)

    def _build_simulation(self):
        """-> (pty paths, the CAN master's before_sync, python-can kwargs of the simulated bus,
        or the two in-process buses on it)."""
        if self.separate_simulation:
            from drivers.bench.simhost import SimHost

            try:
                host = SimHost(self.config, str(self.rig_path), self.clock)
            except ValueError as e:  # bad simulation parameters
                raise RigFileError(str(e)) from None
            self._stack.callback(host.close)
            self._host = host
            self.plant = host.proxy("plant")
            self.sim = {
                n: host.proxy(n) for n in ("generator", "amplifier", "flowmeter", "can", "faults")
            }
            return host.ports, None, host.can_kwargs, None
        from drivers.bench.simulated import build

        try:
            sim = build(self.config, self.clock, self._stack, rig_path=str(self.rig_path))
        except ValueError as e:
            raise RigFileError(str(e)) from None
        self.plant = sim.plant
        self.sim = dict(sim.instruments)
        # the SYNC bus only sends: a listening port nobody reads would hold every frame of the bus
        buses = (sim.bus("rig master"), sim.bus("rig SYNC", listen=False))
        before = sim.plant_at if self.clock.virtual else None
        return sim.ports, before, {"interface": "simulated bus"}, buses

    def _connect(self) -> None:
        """CAN commissioning (drivers/canopen/master.py), *IDN?, amplifier faults."""
        self.can.connect()
        self._identities = {}
        for name, inst in (
            ("generator", self.generator),
            ("amplifier", self.amplifier),
            ("flowmeter", self.flowmeter),
        ):
            self._identities[name] = inst.identify()
        self._generator_known_state()
        # the scan list (written only where the meter's differs) and the poll rate reachable
        self._identities["flowmeter polling"] = self.flowmeter.commission(
            self.config.flowmeter.poll_hz
        )
        for s in self.can.sensors:
            self._identities[f"can node 0x{s.node_id:02X} ({s.name})"] = s.KIND
        try:
            self.amplifier.check_faults()
        except InstrumentFault as e:
            # an open (latched) interlock alone opens the rig: the drive stays refused, and a
            # run trips at once and offers the operator its reset (rig/run/interlock.py)
            if e.faults != ("interlock_open",):
                raise
            self._progress.append("power amplifier: interlock open (the drive is refused)")

    def identities(self) -> dict[str, str]:
        return dict(self._identities)

    def quanta(self) -> dict[str, tuple[float, float]]:
        """channel -> (scale, offset) of the channels whose values are integer counts x scale +
        offset (the CAN sensors' INT16/INT32 once commissioned): the session stores the counts."""
        can = getattr(self, "can", None)
        return can.quanta() if can is not None else {}

    def _generator_known_state(self) -> None:
        """The generator in a known state (drivers/siggen/driver.py: stale errors read out,
        *RST, whatever is left on switched off, the rig's settings); what it found and set is
        logged, and recorded as the session's first `generator_connect` event."""
        import json
        import logging

        rep = self.generator.known_state()
        record = rep.as_record()
        # someone else's errors or modes are worth a warning; LOAD and FUNC are ours to set
        left = rep.stale_errors or set(rep.changed) - {"load_ohm", "function"}
        log = logging.getLogger("drivers.siggen")
        (log.warning if left else log.info)("signal generator at connect: %s", record)
        self._progress.append(
            f"signal generator: known state ({len(rep.stale_errors)} stale errors read out, "
            f"changed: {', '.join(rep.changed) or 'nothing'})"
        )
        self._connect_events.append(RigEvent("generator_connect", json.dumps(record), rep.t_s))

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
        for target, name in ((self._flow_poller, "flow-poll"), (self._amp_poller, "amp-poll")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def _arm_faults(self) -> None:
        """The simulated rig's fault schedule counts from now, the run's start, on every clock."""
        sim = self.config.simulation
        faults = self.sim.get("faults") if sim is not None and sim.faults else None
        if faults is not None:
            t0 = self.clock.now()
            faults.start(t0)  # type: ignore[attr-defined]
            self._connect_events.append(
                RigEvent("fault_schedule", f"armed: at_s counts from rig time {t0:.4f} s", t0)
            )

    def _fault(self, e: InstrumentError) -> None:
        self._faults.append(e)

    def _wait_rig_time(self, t: float) -> bool:
        """Wait until rig time t (False if stopping). On a virtual clock, whoever owns the clock
        moves it: wait to be woken when it passes t rather than moving it ourselves."""
        if self.clock.virtual:
            return self.clock.wait_until(t, self._stop) and not self._stop.is_set()
        while self.clock.now() < t:
            if self._stop.wait(min(0.05, max(0.0, t - self.clock.now()))):
                return False
        return not self._stop.is_set()

    def _amp_poller(self) -> None:
        """The amplifier's faults, read every AMP_POLL_S of rig time (it reports them only when
        asked); a fault or a lost amplifier becomes a rig fault, which check() raises."""
        t_next = self.clock.now()
        while self._wait_rig_time(t_next):
            t_next += AMP_POLL_S
            if self._safing.is_set():
                continue
            try:
                with self._amp_lock:
                    self.amplifier.check_faults()
            except InstrumentError as e:
                self._fault(e)
                return

    def _calibrated(self, channel: str, value: float) -> float:
        """The rig file's calibration of a channel read here (CAN sensors apply their own)."""
        cal = self.config.calibration.get(channel)
        return value if cal is None else cal.scale * value + cal.offset

    def _flow_poller(self) -> None:
        try:
            self._poll_flow()
        finally:
            self.clock.release("flowmeter")

    def _poll_flow(self) -> None:
        period = 1.0 / self.config.flowmeter.poll_hz
        t_next = self.clock.now()
        errors_in_row = 0
        while True:
            self.clock.hold("flowmeter", t_next)  # virtual time: not past t_next unpolled
            if not self._wait_rig_time(t_next):
                break
            t_next += period
            # polling now: the clock may go on while the requests travel (the reading is
            # stamped at their midpoint), only not past the next poll
            self.clock.hold("flowmeter", t_next)
            try:
                r = self.flowmeter.read()
                errors_in_row = 0
                ok = bool(r.valid)
                vals = (
                    (self._calibrated("flow", r.flow_m3s), self._calibrated("volume", r.volume_m3))
                    if ok
                    else (np.nan, np.nan)
                )
                t = r.t_s
            except InstrumentError as e:
                self.stats["flow_errors"] += 1
                errors_in_row += 1
                if errors_in_row >= 5:
                    self._fault(e)
                ok, vals, t = False, (np.nan, np.nan), self.clock.now()
            self.stats["flow_polls"] += 1
            for (ch, units), v in zip(FLOW_CHANNELS.items(), vals):
                self._queue.put(Block(ch, np.array([t]), np.array([v]), np.array([ok]), units))

    def read_blocks(self) -> list[Block]:
        """Every block that arrived since the last call (CAN, flow meter)."""
        out = list(self.can.read_blocks()) if self._started else []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except Empty:
                break
        return [b for b in out if len(b)]

    def check(self) -> None:
        """Raise the first fault seen: an instrument thread's error or a CAN sensor's."""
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

    # ------------------------------------------------------------------ status
    def acquisition_stats(self) -> AcquisitionStats:
        """What acquisition delivered and lost so far (for the session's record)."""
        can = self.can.stats()
        sync = can["sync"]
        nodes = can["nodes"].values()
        # the SYNC as the bus carried it (whoever timed it: a BCM job, the kernel, our thread)
        return {
            "can_sync_sent": sync["received"],
            "can_sync_skipped": sync["skipped"] + sync["bus_slots_missed"],
            "can_sync_slots": sync["bus_slots"],
            "can_sync_on_time": sync["bus_on_time"],
            "can_sync_late_ms_hist": sync["bus_late_ms_hist"],
            "can_sync_producer_sent": sync["sent"],
            "can_reply_timeouts": sync["reply_timeouts"],
            "can_late_max_s": sync["late_max_s"],
            "can_sync_timer": sync["timer"],
            "can_timebase": sync["timebase"],
            "can_missing": sum(v["missing"] for v in nodes),
            "can_bad_frames": sum(v["bad_frames"] for v in nodes),
            "can_invalid": sum(v["invalid"] for v in nodes),
            "can_emcy": sum(v["emcy"] for v in nodes),
            "can_bus_load": can["bus_load"],
            "flow_polls": self.stats["flow_polls"],
            "flow_errors": self.stats["flow_errors"],
        }

    def take_events(self) -> list[RigEvent]:
        """What the instruments said since the last call that the session keeps, e.g. every
        EMCY of a CAN node (with the effect the rig file gives its code)."""
        out, self._connect_events = self._connect_events, []
        out += [RigEvent(e.kind, e.message, e.t_s, e.effect) for e in self.can.take_events()]
        sim = self.config.simulation
        faults = self.sim.get("faults") if sim is not None and sim.faults else None
        if faults is not None:  # the simulated rig's fault schedule
            for t, inst, fault, value in faults.take():  # type: ignore[attr-defined]
                text = f"simulation: {inst}: {fault}" + ("" if value is None else f" ({value:g})")
                out.append(RigEvent("fault_injected", text, t))
        return out

    def instruments(self) -> dict[str, Instrument]:
        """Every instrument by name: generator, amplifier, flow meter, then the CAN sensors."""
        return {
            "generator": self.generator,
            "amplifier": self.amplifier,
            "flowmeter": self.flowmeter,
            **{s.name: s for s in self.can.sensors},
        }

    def describe(self) -> dict[str, list[Row]]:
        """Each instrument's rows (name, value, units), by name: a loop over `instruments`
        (the amplifier's poller kept off its port meanwhile)."""
        out: dict[str, list[Row]] = {}
        for name, inst in self.instruments().items():
            with self._amp_lock if inst is self.amplifier else contextlib.nullcontext():
                out[name] = inst.describe()
        return out

    def status(self) -> RigStatus:
        """Identity, state and a few live readings with units (for `rig devices`)."""
        gen = self.generator.read_settings()
        with self._amp_lock:
            st = self.amplifier.read_state()
        flow = self.flowmeter.read()
        can = {s.name: s.read_now() for s in self.can.sensors}
        coil = can.get("i_coil", {})  # the monitor outputs, through the CiA 401 module
        return RigStatus(
            generator=GeneratorStatus(
                identity=self._identities["generator"],
                output_on=gen.output_on,
                function=gen.function,
                frequency_hz=gen.frequency_hz,
                vpp_v=gen.vpp_v,
                offset_v=gen.offset_v,
                load_ohm=gen.load_ohm,
            ),
            amplifier=AmplifierStatus(
                identity=self._identities["amplifier"],
                enabled=st.enabled,
                input=st.input,
                gain=self.config.amplifier.gain,
                faults=tuple(st.faults),
                temperature_c=float(st.temperature_c),
                current_a=coil.get("i_coil", math.nan),
                voltage_v=coil.get("u_coil", math.nan),
            ),
            flowmeter=FlowmeterStatus(
                identity=self._identities["flowmeter"],
                flow_lpm=flow.flow_lpm,
                total_l=flow.total_l,
                status=flow.status,
            ),
            can=CanStatus(
                bus_load=self.can.check_bus_load(),
                sync_hz=self.config.can.sync_hz,
                nodes={
                    f"0x{s.node_id:02X}": CanNodeStatus(
                        channels=tuple(c for c, _ in s.channels), readings=can[s.name]
                    )
                    for s in self.can.sensors
                },
            ),
        )

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Stop acquisition and close every transport (idempotent; never raises)."""
        if self._closed:
            return
        self._closed = True
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        with contextlib.suppress(Exception):
            if getattr(self, "can", None) is not None:
                self.can.stop()
        with contextlib.suppress(Exception):
            self._stack.close()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _opened(instrument: str, port: str, open_fn):
    """Open an instrument's port; a port that is absent, busy or refused is one clear error
    naming the instrument, the port and what the system said (no traceback)."""
    import serial

    try:
        return open_fn()
    except (serial.SerialException, OSError, ValueError) as e:
        raise InstrumentError(instrument, f"open {port}", f"cannot open the port: {e}") from None


def can_sensors(net, config: RigConfig) -> list:
    """The rig file's CAN sensors on `net`, with their per-channel calibration and options."""
    from drivers.canopen.current_monitor import CurrentMonitor
    from drivers.canopen.position import PositionSensor
    from drivers.canopen.pressure import PressureTransducer
    from drivers.canopen.sensor_types import Calibration

    c = config
    cal = {ch: Calibration(scale=v.scale, offset=v.offset) for ch, v in c.calibration.items()}

    def opts(channels: tuple[str, ...]) -> dict:
        first = c.channels.get(channels[0])
        stuck = [
            n
            for ch in channels
            if ch in c.channels and (n := c.channels[ch].stuck_frames) is not None
        ]
        return dict(
            heartbeat_ms=c.can.heartbeat_ms,
            stuck_limit=min(stuck) if stuck else None,
            emcy_policy=first.emcy if first is not None else "flag",
            calibration={ch: cal[ch] for ch in channels if ch in cal},
            od=c.eds.get(channels[0]),
        )

    sensors: list = [
        PressureTransducer(
            net,
            nid,
            ch,
            remap=c.pressure.remap.get(ch, "none"),
            range_pa=c.range_pa_of(ch),
            **opts((ch,)),
        )
        for ch, nid in c.pressure.nodes.items()
    ]
    sensors.append(PositionSensor(net, c.position.node_id, ("x_L", "v_L"), **opts(("x_L", "v_L"))))
    m = c.current_monitor
    if m is not None:
        sensors.append(
            CurrentMonitor(
                net,
                m.node_id,
                ("i_coil", "u_coil"),
                inputs=m.inputs,
                volts_per_count=m.volts_per_count,
                amps_per_volt=m.amps_per_volt,
                volts_per_volt=m.volts_per_volt,
                **opts(("i_coil", "u_coil")),
            )
        )
    return sensors
