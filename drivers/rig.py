"""The rig: every instrument of a rig file, connected, acquiring, and brought to a safe state.

This is the one factory that builds a rig from a rig file; nothing else names a concrete simulated
instrument. On the simulated rig (`simulated: true`, the built-in default) it also builds the plant
and puts a simulated instrument at the far end of each real transport: a pseudo-terminal pair for
the generator, the amplifier and the flow meter, python-can's virtual bus for the CANopen sensors.
The drivers are the same either way.

Acquisition (after `start()`), all in this process (the virtual CAN bus does not cross processes):
- the CAN master's SYNC (the rig clock) and its PDO collector: p_ch, p_h, p_l, p_acc [Pa],
  x_L [m], v_L [m/s] at the SYNC rate;
- a thread reading the amplifier's monitor stream: i_coil [A], u_coil [V] at `monitor_hz`;
- a thread polling the flow meter at `poll_hz`: flow [m^3/s], volume [m^3];
- on the simulated rig, the plant's thread (real time) or on-demand computation (virtual clock).
`read_blocks()` hands out everything that arrived since the last call.

The amplifier answers requests between its stream's frames, so `drive_on`/`safe_state` command
it while the stream runs (taking the port from the reader thread under a lock; the frames read
meanwhile are kept): i_coil/u_coil have no gap when the drive is switched.

On a virtual clock (`--fast`) the amplifier reader and the flow-meter poller hold the clock at the
rig time they must act at (drivers/clock.py), so every instrument is read at the rig time it would
be read in real time however slowly the machine runs the threads.
"""
from __future__ import annotations

import contextlib
import gc
import sys
import threading
import time
from pathlib import Path
from queue import Empty, SimpleQueue

import numpy as np

from .blocks import Block
from .clock import VirtualClock, WallClock
from .errors import InstrumentError, InstrumentFault
from .rigfile import RigConfig, RigFileError, load_rig

CAN_CHANNELS = {"p_ch": "Pa", "p_h": "Pa", "p_l": "Pa", "p_acc": "Pa", "x_L": "m", "v_L": "m/s"}
AMP_CHANNELS = {"i_coil": "A", "u_coil": "V"}
FLOW_CHANNELS = {"flow": "m^3/s", "volume": "m^3"}
SWITCH_INTERVAL_S = 0.0005      # the GIL hand-over interval while acquiring in real time
# requests spread over the coil-current stream's 50 ms calibration: the lower bound on the
# stream's start is the best of 9 (with START_STREAM's), so one exchange the host slowed is harmless
STREAM_TIMING_REQUESTS = 8


class Rig:
    """A connected rig. Use `Rig.open(...)` as a context manager."""

    def __init__(self, config: RigConfig, rig_text: str, rig_path: Path, *, fast: bool = False):
        if fast and not config.simulated:
            raise RigFileError(f"{rig_path}: --fast (virtual time) needs a simulated rig; "
                               f"this rig file describes real hardware (simulated: false)")
        self.config, self.rig_text, self.rig_path = config, rig_text, rig_path
        self.simulated = config.simulated
        self.clock = VirtualClock() if fast else WallClock()
        self.channels = {**CAN_CHANNELS, **AMP_CHANNELS, **FLOW_CHANNELS}
        self.plant = None
        self.sim: dict[str, object] = {}
        # the simulated rig in its own process (drivers/sim/host.py): in real time, unless the
        # rig file says `simulation: {process: inline}`; on a virtual clock always in this one
        self.separate_simulation = bool(
            self.simulated and not fast and config.simulation.process == "separate")
        self._host = None
        self._switch_interval: float | None = None
        self._stack = contextlib.ExitStack()
        self._queue: SimpleQueue[Block] = SimpleQueue()
        self._faults: list[InstrumentError] = []
        self._amp_lock = threading.Lock()
        self._streaming = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False
        self.stats = {"amp_blocks": 0, "amp_lost": 0, "flow_polls": 0, "flow_errors": 0}

    # ------------------------------------------------------------------ building
    @classmethod
    def open(cls, rig_file: str | Path | None = None, *, fast: bool = False) -> "Rig":
        config, text, path = load_rig(rig_file)
        rig = cls(config, text, path, fast=fast)
        try:
            rig._build()
            rig._connect()
        except BaseException:
            rig.close()
            raise
        return rig

    def _build(self) -> None:
        from .amplifier import Amplifier
        from .canbus import CanMaster, SyncLog, open_network
        from .canopen_sensors import rig_sensors
        from .flowmeter import FlowMeter
        from .siggen import SignalGenerator
        c = self.config
        ports = {"generator": c.generator.port, "amplifier": c.amplifier.port,
                 "flowmeter": c.flowmeter.port}
        before_sync = can_bus = None
        if self.separate_simulation:
            import multiprocessing as mp
            log = SyncLog.shared(mp.get_context("spawn"))
            self._stack.callback(log.release, unlink=True)
        else:
            log = SyncLog()
        if self.simulated:
            ports, before_sync, can_bus = self._build_simulation(log)
        net = open_network(c.can.channel, interface=c.can.interface, bitrate=c.can.bitrate,
                           bus=can_bus)
        self._stack.callback(net.disconnect)
        sensors = rig_sensors(net, pressure_nodes=dict(c.pressure.nodes),
                              position_node=c.position.node_id, heartbeat_ms=c.can.heartbeat_ms)
        self.can = CanMaster(net, self.clock, sensors, sync_rate_hz=c.can.sync_hz,
                             bitrate=c.can.bitrate, log=log,
                             connect_timeout_s=c.can.heartbeat_timeout_s, before_sync=before_sync)
        self._stack.callback(self.can.close)
        self.generator = SignalGenerator.open(ports["generator"], self.clock,
                                              baudrate=c.generator.baudrate,
                                              timeout_s=c.generator.timeout_s)
        self._stack.callback(self.generator.transport.close)
        self.amplifier = Amplifier.open(ports["amplifier"], self.clock,
                                        baudrate=c.amplifier.baudrate,
                                        timeout_s=c.amplifier.timeout_s)
        self._stack.callback(self.amplifier.transport.close)
        self.flowmeter = FlowMeter.open(ports["flowmeter"], self.clock,
                                        baudrate=c.flowmeter.baudrate,
                                        timeout_s=c.flowmeter.timeout_s,
                                        device_id=c.flowmeter.device_id,
                                        word_order=c.flowmeter.word_order)
        self._stack.callback(self.flowmeter.close)

    def _build_simulation(self, log):
        """-> (pty paths, the CAN master's before_sync, the CAN bus to use or None)."""
        if self.separate_simulation:
            from .sim.host import SimHost
            try:
                host = SimHost(self.config, str(self.rig_path), self.clock, log)
            except ValueError as e:                      # bad simulation parameters
                raise RigFileError(str(e)) from None
            self._stack.callback(host.close)
            self._host = host
            self.plant = host.proxy("plant")
            self.sim = {n: host.proxy(n) for n in ("generator", "amplifier", "flowmeter", "can")}
            return host.ports, None, host.can_bus
        from .sim.build import build
        try:
            sim = build(self.config, self.clock, log, self._stack, rig_path=str(self.rig_path))
        except ValueError as e:
            raise RigFileError(str(e)) from None
        self.plant = sim.plant
        self.sim = dict(sim.instruments)
        return sim.ports, (sim.plant_at if self.clock.virtual else None), None

    def _connect(self) -> None:
        """NMT start, heartbeat check and bus load (CAN master), *IDN?, amplifier faults."""
        self.can.connect()
        self._identities = {"generator": self.generator.identify(),
                            "amplifier": self.amplifier.identify(),
                            "flowmeter": self.flowmeter.identify()}
        for s in self.can.sensors:
            self._identities[f"can node 0x{s.node_id:02X} ({s.name})"] = s.KIND
        self.amplifier.check_faults()

    def identities(self) -> dict[str, str]:
        return dict(self._identities)

    # --------------------------------------------------------------- acquisition
    def start(self) -> None:
        """Start acquiring: plant (real time), SYNC, amplifier monitor stream, flow polling."""
        if self._started:
            return
        self._started = True
        # everything built so far lives as long as the rig: move it out of the cyclic garbage
        # collector's reach, so that full collections (which hold the GIL while they walk every
        # object) have less to walk while the SYNC thread keeps time
        gc.collect()
        gc.freeze()
        if not self.clock.virtual:
            # the SYNC master and the CAN notifier must get the GIL within a fraction of the
            # 1 ms SYNC period while the runner writes HDF5 and the stream converts arrays:
            # hand the GIL over every 0.5 ms instead of Python's 5 ms (restored by close())
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        if self.plant is not None and self._host is None:
            self.plant.start()                  # (in its own process it runs from the start)
        self.can.start()
        self._start_stream()
        for target, name in ((self._amp_reader, "amp-stream"), (self._flow_poller, "flow-poll")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def _start_stream(self) -> None:
        with self._amp_lock:
            self.amplifier.start_stream(self.config.amplifier.monitor_hz,
                                        requests=STREAM_TIMING_REQUESTS)
            self._streaming.set()

    def _stop_stream(self) -> None:
        self._streaming.clear()
        with self._amp_lock:
            self.amplifier.stop_stream()

    def _fault(self, e: InstrumentError) -> None:
        self._faults.append(e)

    def _amp_reader(self) -> None:
        # blocks of 5 ms in real time (how late the coil current may be behind the CAN channels,
        # which the runner waits for at the end of every measurement); 20 ms in virtual time,
        # where every block is a hold of the clock
        block_s = 0.02 if self.clock.virtual else 0.005
        n = max(1, int(self.config.amplifier.monitor_hz * block_s))
        try:
            while not self._stop.is_set():
                if not self._streaming.wait(0.05):
                    self.clock.release("amplifier")
                    continue
                if self.clock.virtual:
                    # virtual time moves only as fast as the SYNC master moves it (a silent CAN
                    # node holds it): ask only for samples whose rig time has passed, so a stalled
                    # clock is not mistaken for a silent amplifier; and hold the clock there until
                    # they are read, so a busy machine cannot leave the stream behind
                    t_due = self._amp_due(n)
                    if t_due is not None:
                        self.clock.hold("amplifier", t_due)
                        if not self._wait_rig_time(t_due):
                            break
                self._read_amp_block(n)
        finally:
            self.clock.release("amplifier")

    def _amp_due(self, n: int) -> float | None:
        """Rig time by which the stream's next n samples are all due (None: not streaming)."""
        amp = self.amplifier
        rate = getattr(amp, "_stream_rate_hz", None)
        return amp._stream_t0 + (amp._next_k + n) / rate if rate else None

    def _read_amp_block(self, n: int) -> None:
        if not self._amp_lock.acquire(blocking=False):
            # someone commands the amplifier (e.g. a stream restart, which itself waits for
            # virtual time to pass): do not hold the clock while waiting for it
            self.clock.release("amplifier")
            self._amp_lock.acquire()
        try:
            if not self._streaming.is_set():
                return
            if self.clock.virtual:
                due = self._amp_due(n)
                if due is not None and due > self.clock.now():
                    return              # the stream was restarted meanwhile: wait for it again
            try:
                # silent as long as the rig's limit for a lost sensor allows, not just one
                # read timeout: a busy machine may delay a frame by a few 100 ms
                blk = self.amplifier.read_stream(n, silence_s=self.config.limits.sensor_timeout_s)
            except InstrumentError as e:
                self._fault(e)
                self._streaming.clear()
                return
        finally:
            self._amp_lock.release()
        self.stats["amp_blocks"] += 1
        self.stats["amp_lost"] += blk.lost
        for b in blk.as_blocks("i_coil", "u_coil"):
            self._queue.put(b)

    def _wait_rig_time(self, t: float) -> bool:
        """Wait until rig time t (False if stopping). On a virtual clock, whoever owns the clock
        moves it: wait to be woken when it passes t rather than moving it ourselves."""
        if self.clock.virtual:
            return self.clock.wait_until(t, self._stop) and not self._stop.is_set()
        while self.clock.now() < t:
            if self._stop.wait(min(0.05, max(0.0, t - self.clock.now()))):
                return False
        return not self._stop.is_set()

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
            self.clock.hold("flowmeter", t_next)        # virtual time: not past t_next unpolled
            if not self._wait_rig_time(t_next):
                break
            t_next += period
            try:
                r = self.flowmeter.read()
                errors_in_row = 0
                ok = bool(r.valid)
                vals = (r.flow_m3s, r.volume_m3) if ok else (np.nan, np.nan)
                t = r.t_s
            except InstrumentError as e:
                self.stats["flow_errors"] += 1
                errors_in_row += 1
                if errors_in_row >= 5:
                    self._fault(e)
                ok, vals, t = False, (np.nan, np.nan), self.clock.now()
            self.stats["flow_polls"] += 1
            for (ch, units), v in zip(FLOW_CHANNELS.items(), vals):
                self._queue.put(Block(ch, [t], [v], [ok], units))

    def read_blocks(self) -> list[Block]:
        """Every block that arrived since the last call (CAN, amplifier stream, flow meter)."""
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
            raise InstrumentFault("plant", "simulate", f"the simulated plant failed: {self.plant.error!r}")

    # ------------------------------------------------------------------ drive
    def apply_drive(self, frequency_hz: float, vpp_v: float, offset_v: float) -> dict:
        """Set the generator's sine and read back what it applied."""
        s = self.generator.apply_sine(frequency_hz, vpp_v, offset_v)
        amp = self.sim.get("amplifier")
        return {"frequency_hz": s.frequency_hz, "vpp_v": s.vpp_v, "offset_v": s.offset_v,
                "output_on": s.output_on, "t_s": s.t_s,
                "gain": amp.gain if amp is not None else self.config.amplifier.gain}

    def drive_on(self) -> None:
        """Amplifier enabled (at the rig file's gain), then the generator's output on. The
        monitor stream keeps running (the amplifier answers between its frames)."""
        with self._amp_lock:
            self.amplifier.check_faults()
            self.amplifier.set_gain(self.config.amplifier.gain)
            self.amplifier.enable()
        self.generator.output(True)

    def safe_state(self) -> list[str]:
        """Generator output off, then amplifier standby. Each is tried even if another fails;
        returns the errors as text and never raises."""
        errors: list[str] = []
        try:
            self.generator.output(False)
        except Exception as e:                      # noqa: BLE001 - report, carry on
            errors.append(f"generator output off failed: {e}")
            try:
                self.generator.safe_off()
            except Exception:                        # noqa: BLE001
                pass
        try:
            with self._amp_lock:                    # (the monitor stream keeps running)
                self.amplifier.standby()
        except Exception as e:                      # noqa: BLE001
            errors.append(f"amplifier standby failed: {e}")
        return errors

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

    # ------------------------------------------------------------------ status
    def acquisition_stats(self) -> dict:
        """What acquisition delivered and lost so far (for the session's record)."""
        can = self.can.stats()
        sync = can["sync"]
        amp = self.amplifier
        return {"can_sync_sent": sync["sent"], "can_sync_skipped": sync["skipped"],
                "can_reply_timeouts": sync["reply_timeouts"], "can_late_max_s": sync["late_max_s"],
                "can_missing": sum(v["missing"] for v in can["nodes"].values()),
                "can_bad_frames": sum(v["bad_frames"] for v in can["nodes"].values()),
                "amp_blocks": self.stats["amp_blocks"], "amp_lost": self.stats["amp_lost"],
                # the coil-current stamps are off by at most this (drivers/amplifier.py)
                "amp_stamp_uncertainty_s": amp.stamp_error_bound_s,
                "amp_t_start_corrections_s": amp.t_start_corrections_s,
                "amp_t_start_bounds_crossed": amp.t_start_bounds_crossed,
                "flow_polls": self.stats["flow_polls"], "flow_errors": self.stats["flow_errors"]}

    def status(self) -> dict:
        """Identity, state and a few live readings with units (for `rig devices`)."""
        gen = self.generator.read_settings()
        with self._amp_lock:
            streaming = self._streaming.is_set()
            if streaming:
                self._streaming.clear()
                self.amplifier.stop_stream()
            st = self.amplifier.read_state()
            mon = self.amplifier.read_monitors()
            if streaming:
                self.amplifier.start_stream(self.config.amplifier.monitor_hz,
                                            requests=STREAM_TIMING_REQUESTS)
                self._streaming.set()
        flow = self.flowmeter.read()
        can = {s.name: s.read_now() for s in self.can.sensors}
        return {"generator": {"identity": self._identities["generator"],
                              "output_on": gen.output_on, "function": gen.function,
                              "frequency_hz": gen.frequency_hz, "vpp_v": gen.vpp_v,
                              "offset_v": gen.offset_v},
                "amplifier": {"identity": self._identities["amplifier"], "enabled": st.enabled,
                              "gain": st.gain, "faults": list(st.faults),
                              "current_a": mon.current_a, "voltage_v": mon.voltage_v},
                "flowmeter": {"identity": self._identities["flowmeter"], "flow_lpm": flow.flow_lpm,
                              "total_l": flow.total_l, "status": flow.status},
                "can": {"bus_load": self.can.check_bus_load(), "sync_hz": self.config.can.sync_hz,
                        "nodes": {f"0x{s.node_id:02X}": {"channels": [c for c, _ in s.channels],
                                                          "readings": can[s.name]}
                                  for s in self.can.sensors}}}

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
        self._streaming.clear()
        for t in self._threads:
            t.join(timeout=2.0)
        with contextlib.suppress(Exception):
            if getattr(self, "amplifier", None) is not None:
                with self._amp_lock:
                    self.amplifier.stop_stream()
        with contextlib.suppress(Exception):
            if getattr(self, "can", None) is not None:
                self.can.stop()
        with contextlib.suppress(Exception):
            self._stack.close()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
