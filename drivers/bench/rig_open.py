"""How the rig opens: the instruments of the rig file (or the simulated bench), the CAN master on
its bus, the first contact with each. `RigOpener` is a part the rig (drivers/bench/rig.py) owns:
given the rig file, the clock, the rig's exit stack (every transport it opens is closed there)
and the records it writes as it goes (progress lines, events for the session, identities), it
opens one instrument a call, so that the rig holds each as soon as it is open (the safe state of
a failed connect needs what had opened)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from drivers.bench.rigfile import RigFileError
from drivers.bench.riglike import RigEvent
from drivers.core.errors import InstrumentError, InstrumentFault
from drivers.core.pycan import import_python_can
from drivers.core.timings import mark

from drivers.bench.rig_can import NOTHING_FILTER, _opened, _quiet_python_can, can_sensors

if TYPE_CHECKING:
    import contextlib

    from pathlib import Path

    from drivers.amplifier.driver import Amplifier
    from drivers.bench.faults import FaultLog
    from drivers.canopen.master import CanMaster
    from drivers.flowmeter.driver import FlowMeter
    from drivers.siggen.driver import SignalGenerator
    from drivers.bench.rigfile import RigConfig
    from drivers.bench.simhost import SimHost
    from drivers.core.clock import VirtualClock, WallClock


class SimulatedPlant(Protocol):
    """What the rig asks of the simulated plant (drivers/simkit/plant.py, in this process or
    its proxy in the simulation's own): the rig names no simulator, so it types it here."""

    error: BaseException | None

    def start(self) -> None: ...
    def set_load(self, kg: float) -> None: ...
    def set_accumulator(self, pa_gauge: float) -> None: ...
    def recentre(self) -> None: ...


@dataclass(frozen=True)
class SimulatedBench:
    """The simulated rig as built (in this process or in its own): its plant, its instruments by
    name (generator, amplifier, flowmeter, can, faults; proxies when separate), its fault
    schedule, its process (None: this one), and what the drivers open on it: the pty paths,
    python-can's arguments of the simulated bus or the two in-process buses on it (the master's,
    the SYNC's), and the CAN master's `before_sync` (the plant computed up to a SYNC's time on a
    virtual clock)."""

    plant: SimulatedPlant
    instruments: dict[str, object]
    faults: FaultLog
    host: SimHost | None
    ports: dict[str, str]
    can_kwargs: dict
    buses: tuple[object, object] | None = None
    before_sync: Callable[[float], object] | None = None


class RigOpener:
    """Opens the rig's instruments, one a call, in the order `Rig._build` calls them (the
    simulation, the CAN master, generator, amplifier, flow meter), then `connect`s them."""

    def __init__(
        self,
        config: RigConfig,
        clock: WallClock | VirtualClock,
        stack: contextlib.ExitStack,
        rig_path: Path,
        *,
        progress: list[str],
        events: list[RigEvent],
        identities: dict[str, str],
    ) -> None:
        self.config, self.clock, self._stack, self.rig_path = config, clock, stack, rig_path
        self.simulated = config.simulated
        self._progress, self._events, self._identities = progress, events, identities

    # ------------------------------------------------------------------ opening
    def simulation(
        self, separate: bool, meanwhile: Callable[[], object] | None = None
    ) -> SimulatedBench:
        """The simulated bench: in its own process (drivers/bench/simhost.py) if `separate`, where
        `meanwhile()` runs while that process starts; else `meanwhile()` first, then the bench."""
        if separate:
            from drivers.bench.simhost import SimHost
            from drivers.core.clock import WallClock

            # Rig.separate_simulation: in real time only (the child starts at the clock's origin)
            assert isinstance(self.clock, WallClock)

            try:
                host = SimHost(self.config, str(self.rig_path), self.clock, meanwhile)
            except ValueError as e:  # bad simulation parameters
                raise RigFileError(str(e)) from None
            self._stack.callback(host.close)
            mark("bench_up")
            names = ("generator", "amplifier", "flowmeter", "can", "faults")
            return SimulatedBench(
                plant=host.proxy("plant"),
                instruments={n: host.proxy(n) for n in names},
                faults=host.proxy("faults"),
                host=host,
                ports=host.ports,
                can_kwargs=host.can_kwargs,
            )
        from drivers.bench.simulated import build

        if meanwhile is not None:
            meanwhile()
        try:
            sim = build(self.config, self.clock, self._stack, rig_path=str(self.rig_path))
        except ValueError as e:
            raise RigFileError(str(e)) from None
        return SimulatedBench(
            plant=sim.plant,
            instruments=dict(sim.instruments),
            faults=sim.faults,
            host=None,
            ports=sim.ports,
            can_kwargs={"interface": "simulated bus"},
            # the SYNC bus only sends: a listening port nobody reads would hold every frame
            buses=(sim.bus("rig master"), sim.bus("rig SYNC", listen=False)),
            before_sync=sim.plant_at if self.clock.virtual else None,
        )

    def ports(self, bench: SimulatedBench | None) -> dict[str, str]:
        """The serial instruments' ports: the rig file's, or the simulated bench's ptys."""
        if bench is not None:
            return dict(bench.ports)
        c = self.config
        return {
            "generator": c.generator.port,
            "amplifier": c.amplifier.port,
            "flowmeter": c.flowmeter.port,
        }

    def can_master(self, bench: SimulatedBench | None) -> CanMaster:
        """The CAN master on the rig file's bus, or on the simulated bench's."""
        c = self.config.can
        if bench is None:
            kwargs, timebase = c.python_can_kwargs(), c.resolved_timebase()
            master = self._open_can(kwargs, None, timebase, None)
        else:  # the simulated bus stamps on time.time()
            kwargs = bench.can_kwargs
            master = self._open_can(kwargs, bench.buses, "host", bench.before_sync)
        master.heartbeat_consumer_s = c.consumer_time_s()  # the rig file's, or 3 x producer
        self._progress.append(
            f"CAN bus ({kwargs.get('interface')}, {kwargs.get('channel')}): opened"
        )
        return master

    def generator(self, port: str) -> SignalGenerator:
        from drivers.siggen.driver import SignalGenerator

        g = self.config.generator
        gen = _opened(
            "signal generator",
            port,
            lambda: SignalGenerator.open(
                port, self.clock, baudrate=g.baudrate, timeout_s=g.timeout_s, load_ohm=g.load_ohm
            ),
        )
        self._stack.callback(gen.close)
        self._progress.append(f"signal generator: {port} opened")
        return gen

    def amplifier(self, port: str) -> Amplifier:
        from drivers.amplifier.driver import Amplifier

        a = self.config.amplifier
        amp = _opened(
            "power amplifier",
            port,
            lambda: Amplifier.open(
                port,
                self.clock,
                baudrate=a.baudrate,
                timeout_s=a.timeout_s,
                address=a.address,
                interlock_on_means=a.interlock_on_means,
            ),
        )
        self._stack.callback(amp.close)
        self._progress.append(f"power amplifier: {port} opened")
        return amp

    def flowmeter(self, port: str) -> FlowMeter:
        from drivers.flowmeter.driver import FlowMeter

        fm = self.config.flowmeter
        meter = _opened(
            "flow meter",
            port,
            lambda: FlowMeter.open(
                port,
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
        self._stack.callback(meter.close)
        self._progress.append(f"flow meter: {port} opened")
        return meter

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

    def _network(self, kwargs: dict):
        """The master's canopen Network on the rig file's bus (closed with the rig): on socketcand
        received in bulk (drivers/canopen/master_socketcand.py) unless the rig file says
        ``socketcand_client: python-can``; every other interface python-can's own."""
        if kwargs.get("interface") == "socketcand" and self.config.can.socketcand_client == "bulk":
            from drivers.canopen.master_socketcand import open_socketcand_network

            net, dispatch = open_socketcand_network(
                str(kwargs["channel"]), str(kwargs["host"]), int(kwargs["port"])
            )
            self._stack.callback(net.disconnect)
            self._stack.callback(dispatch.stop)  # (first: the thread stops reading, then the bus)
            return net
        from drivers.canopen.network import open_network

        net = open_network(**kwargs)
        self._stack.callback(net.disconnect)
        return net

    def _open_can(self, kwargs: dict, buses, timebase: str, before_sync) -> CanMaster:
        """The master's network and the bus its SYNC goes out on (drivers/canopen/master.py: the master
        reads its SYNC back in bus order), then the sensors of the rig file and the master."""
        can = import_python_can()  # first, before canopen: python-can without asammdf's import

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

                net = self._network(kwargs)
                sync_bus = SocketcandBcm(
                    str(kwargs["host"]), int(kwargs["port"]), str(kwargs["channel"])
                )
            elif c.resolved_echo() == "own":
                net = open_network(**{**kwargs, "receive_own_messages": True})
                sync_bus = net.bus
            else:
                net = self._network(kwargs)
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
        master = CanMaster(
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
        self._stack.callback(master.close)
        return master

    # ------------------------------------------------------------------ connecting
    def connect(
        self, generator: SignalGenerator, amplifier: Amplifier, flowmeter: FlowMeter, can: CanMaster
    ) -> None:
        """CAN commissioning (drivers/canopen/master.py), *IDN?, amplifier faults."""
        can.connect()
        for name, inst in (
            ("generator", generator),
            ("amplifier", amplifier),
            ("flowmeter", flowmeter),
        ):
            self._identities[name] = inst.identify()
        self._generator_known_state(generator)
        # the scan list (written only where the meter's differs) and the poll rate reachable
        self._identities["flowmeter polling"] = flowmeter.commission(self.config.flowmeter.poll_hz)
        for s in can.sensors:
            self._identities[f"can node 0x{s.node_id:02X} ({s.name})"] = s.KIND
        try:
            amplifier.check_faults()
        except InstrumentFault as e:
            # an open (latched) interlock alone opens the rig: the drive stays refused, and a
            # run trips at once and offers the operator its reset (rig/run/interlock.py)
            if e.faults != ("interlock_open",):
                raise
            self._progress.append("power amplifier: interlock open (the drive is refused)")

    def _generator_known_state(self, generator: SignalGenerator) -> None:
        """The generator in a known state (drivers/siggen/driver.py: stale errors read out,
        *RST, whatever is left on switched off, the rig's settings); what it found and set is
        logged, and recorded as the session's first `generator_connect` event."""
        import json
        import logging

        rep = generator.known_state()
        record = rep.as_record()
        # someone else's errors or modes are worth a warning; LOAD and FUNC are ours to set
        left = rep.stale_errors or set(rep.changed) - {"load_ohm", "function"}
        log = logging.getLogger("drivers.siggen")
        (log.warning if left else log.info)("signal generator at connect: %s", record)
        self._progress.append(
            f"signal generator: known state ({len(rep.stale_errors)} stale errors read out, "
            f"changed: {', '.join(rep.changed) or 'nothing'})"
        )
        self._events.append(RigEvent("generator_connect", json.dumps(record), rep.t_s))
