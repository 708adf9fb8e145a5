"""Simulated Coriolis flow meter: pymodbus's own RTU server on a pseudo-terminal.

The register map is the one documented in `drivers.flowmeter`. The Modbus side is pymodbus's
`ModbusSerialServer` (a `SimDevice` whose `action` fills the registers from the plant at every
request), so the framing, CRCs and exception responses are pymodbus's, not ours.

Topology: pymodbus opens a serial port by path, so it gets the slave side of one pty (A); the
driver gets the slave side of another (B); two `PtyPort` threads relay bytes between the masters
of A and B. The relay is where link faults are injected. `SimFlowMeter.path` is B's slave path.

Meter model (seeded): the flow register holds the mean of the plant's "flow" over the last
`damping_s` (the meter's damping; sampled on a 1 kHz grid), plus Gaussian noise `noise_lpm`; the
totaliser holds the plant's "volume" now. Values are converted to L/min and L and stored as
float32 in the configured word order.

Fault injection (for tests): `inject_exception(code, n)` answers the next n requests with a Modbus
exception (e.g. 4, device failure); `drop_replies(n)` loses the next n replies (host times out);
`corrupt_next_reply()` flips a bit of the next reply's CRC; `delay_next_reply(s)` delivers the
next reply s seconds late (after the host gave up on it); `set_sensor_fault(True)` sets status
bit 1 (readings flagged invalid).
"""
from __future__ import annotations

import asyncio
import threading
from typing import Any, Literal

import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.client.mixin import ModbusClientMixin

from drivers.flowmeter import (CHECK_PATTERN, L_PER_M3, LPM_PER_M3S, REG, STATUS_SENSOR_FAULT,
                               STATUS_VALID)
from drivers.sim.pty import PtyPort, call_later

N_REGISTERS = REG.identity + REG.identity_count



class _Relay:
    """Forwards bytes to another PtyPort, optionally through a fault filter."""

    def __init__(self, filt=None) -> None:
        self.peer: PtyPort | None = None
        self.filt = filt

    def receive(self, data: bytes) -> bytes:
        if self.filt is not None:
            data = self.filt(data)
        if self.peer is not None and data:
            self.peer.send(data)
        return b""


class SimFlowMeter:
    identity = "CORIOLIS-SIM 01"

    def __init__(self, plant: Any, clock: Any, *, device_id: int = 1,
                 word_order: Literal["big", "little"] = "big", seed: int = 0,
                 noise_lpm: float = 0.005, damping_s: float = 0.05) -> None:
        self.plant = plant
        self.clock = clock
        self.device_id = device_id
        self.word_order = word_order
        self.rng = np.random.default_rng(seed)
        self.noise_lpm = noise_lpm
        self.damping_s = damping_s
        self.status = STATUS_VALID
        self.requests = 0
        self._exc: list[int] = []
        self._drop = 0
        self._corrupt = 0
        self._delay: list[float] = []
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: ModbusSerialServer | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="flowmeter-sim", daemon=True)
        self._to_server = _Relay()
        self._to_host = _Relay(self._reply_filter)
        self._host_port = PtyPort(self._to_server, name="flowmeter-host")
        self._server_port = PtyPort(self._to_host, name="flowmeter-server")
        self._to_server.peer = self._server_port
        self._to_host.peer = self._host_port
        self.path = self._host_port.path
        self.error: BaseException | None = None

    # -- fault injection --------------------------------------------------------------------
    def inject_exception(self, code: int = int(ExcCodes.DEVICE_FAILURE), n: int = 1) -> None:
        with self._lock:
            self._exc += [code] * n

    def drop_replies(self, n: int = 1) -> None:
        with self._lock:
            self._drop += n

    def delay_next_reply(self, seconds: float) -> None:
        with self._lock:
            self._delay.append(seconds)

    def corrupt_next_reply(self) -> None:
        with self._lock:
            self._corrupt += 1

    def set_sensor_fault(self, on: bool) -> None:
        self.status = (self.status | STATUS_SENSOR_FAULT) if on else (self.status & ~STATUS_SENSOR_FAULT)

    def _reply_filter(self, data: bytes) -> bytes:
        with self._lock:
            if self._drop:
                self._drop -= 1
                return b""
            if self._corrupt:
                self._corrupt -= 1
                return data[:-1] + bytes((data[-1] ^ 0x01,))
            if self._delay:
                call_later(self._delay.pop(0), self._host_port.send, (data,))
                return b""
        return data

    # -- registers --------------------------------------------------------------------------
    def _floats(self, value: float) -> list[int]:
        return ModbusClientMixin.convert_to_registers(
            float(value), ModbusClientMixin.DATATYPE.FLOAT32, word_order=self.word_order)

    def _initial_registers(self) -> list[int]:
        regs = [0] * N_REGISTERS
        regs[REG.check:REG.check + 2] = self._floats(CHECK_PATTERN)
        text = self.identity.encode("ascii").ljust(2 * REG.identity_count, b" ")
        regs[REG.identity:REG.identity + REG.identity_count] = [
            int.from_bytes(text[2 * i:2 * i + 2], "big") for i in range(REG.identity_count)]
        return regs

    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      current_registers: list[int], set_values: Any) -> ExcCodes | None:
        with self._lock:
            self.requests += 1
            if self._exc:
                return ExcCodes(self._exc.pop(0))
        if set_values is not None:
            return ExcCodes.ILLEGAL_FUNCTION           # the meter's registers are read-only
        if address < REG.check:
            t = self.clock.now()
            grid = t - np.arange(0.0, max(self.damping_s, 1e-3), 1e-3)[::-1]
            grid = grid[grid >= getattr(self.plant, "t_start", -np.inf)]   # (damped since power-on)
            if not grid.size:
                grid = np.array([t])
            flow = float(np.mean(self.plant.samples(grid)["flow"])) * LPM_PER_M3S
            flow += float(self.rng.normal(0.0, self.noise_lpm))
            total = float(self.plant.sample(t)["volume"]) * L_PER_M3
            base = REG.flow_lpm - start_address
            current_registers[base:base + 2] = self._floats(flow)
            current_registers[REG.total_l - start_address:REG.total_l - start_address + 2] = self._floats(total)
            current_registers[REG.status - start_address] = self.status
        return None

    # -- life cycle -------------------------------------------------------------------------
    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)

        async def main() -> None:
            device = SimDevice(self.device_id, simdata=[SimData(
                0, values=self._initial_registers(), datatype=DataType.REGISTERS)],
                action=self._action)
            self._server = ModbusSerialServer(device, framer=FramerType.RTU,
                                              port=self._server_port.path, baudrate=115200)
            await self._server.serve_forever(background=True)
            self._ready.set()
            await self._server.serving

        try:
            loop.run_until_complete(main())
        except BaseException as exc:  # noqa: BLE001 - reported through start()
            self.error = exc
            self._ready.set()
        finally:
            loop.close()

    def start(self) -> "SimFlowMeter":
        self._host_port.start()
        self._server_port.start()
        self._thread.start()
        if not self._ready.wait(5.0) or self.error is not None:
            self.stop()
            raise RuntimeError(f"flow meter simulator did not start: {self.error!r}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._server is not None and self._thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(2.0)
            except Exception:  # noqa: BLE001 - the thread is joined regardless
                pass
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._host_port.stop()
        self._server_port.stop()

    def __enter__(self) -> "SimFlowMeter":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
