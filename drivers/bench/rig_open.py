"""How the rig opens: the instruments of the rig file (or the simulated bench), the CAN master on
its bus, the first contact with each."""

from __future__ import annotations

from typing import TYPE_CHECKING

from drivers.bench.rigfile import RigFileError
from drivers.bench.riglike import RigEvent
from drivers.core.errors import InstrumentError, InstrumentFault

from drivers.bench.rig_can import NOTHING_FILTER, _opened, _quiet_python_can, can_sensors

if TYPE_CHECKING:
    import contextlib

    from pathlib import Path
    from typing import Any

    from drivers.amplifier.driver import Amplifier
    from drivers.bench.faults import FaultLog
    from drivers.flowmeter.driver import FlowMeter
    from drivers.siggen.driver import SignalGenerator
    from drivers.bench.rig import SimulatedPlant
    from drivers.bench.rigfile import RigConfig
    from drivers.bench.simhost import SimHost
    from drivers.core.clock import VirtualClock, WallClock


class RigOpening:
    """Opening the rig's instruments (mixed into :class:`~drivers.bench.rig.Rig`): `Rig.open` builds, then connects."""

    if TYPE_CHECKING:  # what the mixin uses of the rig it is mixed into (rig.Rig)
        config: RigConfig
        clock: WallClock | VirtualClock
        simulated: bool
        _stack: contextlib.ExitStack
        _progress: list[str]
        _connect_events: list[RigEvent]
        plant: SimulatedPlant | None
        sim: dict[str, object]
        _host: SimHost | None
        _fault_log: FaultLog | None
        separate_simulation: bool
        rig_path: Path
        generator: SignalGenerator
        amplifier: Amplifier
        flowmeter: FlowMeter
        can: Any  # CanMaster (as rig_status declares it)
        _identities: dict[str, Any]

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
            self._fault_log = host.proxy("faults")
            return host.ports, None, host.can_kwargs, None
        from drivers.bench.simulated import build

        try:
            sim = build(self.config, self.clock, self._stack, rig_path=str(self.rig_path))
        except ValueError as e:
            raise RigFileError(str(e)) from None
        self.plant = sim.plant
        self.sim = dict(sim.instruments)
        self._fault_log = sim.faults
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
