"""Shared test helpers: a scripted serial transport (PyMeasure `expected_protocol` style) and a
tiny fake plant with the interface of drivers/simkit/plant.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.core.clock import WallClock


class ScriptedTransport:
    """A fake serial port: asserts the exact bytes the driver writes and returns scripted replies.

    `exchanges` is a list of (bytes_out, bytes_in). Each write must equal the next bytes_out (a
    write may be split in several calls); once it is complete, bytes_in becomes readable. A reply
    of b"" means the instrument says nothing: the next read returns short, as pyserial does on
    timeout. `done()` asserts every exchange was used.
    """

    def __init__(self, exchanges: list[tuple[bytes, bytes]], timeout: float = 0.05) -> None:
        self.exchanges = list(exchanges)
        self.timeout = timeout
        self._rx = bytearray()
        self._pending_out = b""
        self.written = bytearray()

    # pyserial-like API
    def write(self, data: bytes) -> int:
        self.written += data
        self._pending_out += bytes(data)
        assert self.exchanges, f"unexpected write {bytes(data)!r}: no exchange left"
        expected, reply = self.exchanges[0]
        assert expected.startswith(self._pending_out), (
            f"wrote {self._pending_out!r}, expected {expected!r}"
        )
        if self._pending_out == expected:
            self.exchanges.pop(0)
            self._pending_out = b""
            self._rx += reply
        return len(data)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        idx = self._rx.find(expected)
        n = len(self._rx) if idx < 0 else idx + len(expected)
        return self.read(n)

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def close(self) -> None:
        pass

    is_open = True

    def done(self) -> None:
        assert not self.exchanges, f"exchanges not used: {self.exchanges!r}"
        assert not self._pending_out, f"incomplete write {self._pending_out!r}"


class FakeClock:
    """A clock that advances by `step` on every now(): makes stamped times predictable."""

    virtual = True

    def __init__(self, step: float = 0.001) -> None:
        self.t = 0.0
        self.step = step

    def now(self) -> float:
        t = self.t
        self.t += self.step
        return t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class FakePlant:
    """Deterministic stand-in for drivers.simkit.plant.Plant: i = gain·2 A·sin(2π·f·t) when the
    amplifier is enabled and the generator on; U = 1.5 V·sin(...) likewise; flow 2e-5 m³/s
    constant (1.2 L/min) and volume = 2e-5·t."""

    FLOW_M3S = 2e-5

    def __init__(self, clock=None) -> None:
        self.generator_calls: list[dict] = []
        self.amplifier_calls: list[dict] = []
        self.gen = dict(frequency_hz=1e3, vpp_v=0.1, offset_v=0.0, output_on=False)
        self.amp = dict(enabled=False, gain=1.0)

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def set_generator(
        self, *, frequency_hz: float, vpp_v: float, offset_v: float, output_on: bool
    ) -> None:
        self.gen = dict(
            frequency_hz=frequency_hz, vpp_v=vpp_v, offset_v=offset_v, output_on=output_on
        )
        self.generator_calls.append(dict(self.gen))

    def set_amplifier(self, *, enabled: bool, gain: float) -> None:
        self.amp = dict(enabled=enabled, gain=gain)
        self.amplifier_calls.append(dict(self.amp))

    def samples(self, t: np.ndarray, keys=None) -> dict[str, np.ndarray]:
        t = np.asarray(t, dtype=float)
        on = self.amp["enabled"] and self.gen["output_on"]
        s = np.sin(2 * math.pi * self.gen["frequency_hz"] * t)
        return {
            "i": (2.0 * self.amp["gain"] * s) if on else np.zeros_like(t),
            "U": (1.5 * s) if on else np.zeros_like(t),
            "flow": np.full_like(t, self.FLOW_M3S),
            "volume": self.FLOW_M3S * t,
        }

    def sample(self, t: float) -> dict[str, float]:
        return {k: float(v[0]) for k, v in self.samples(np.array([t])).items()}


@pytest.fixture
def fake_plant() -> FakePlant:
    return FakePlant()


@pytest.fixture
def wall_clock() -> WallClock:
    return WallClock()


@pytest.fixture
def real_plant(wall_clock):
    """The real simulated plant (drivers/simkit/plant.py) in real time on a wall clock, drive on."""
    from drivers.simkit.plant import Plant

    plant = Plant(clock=wall_clock, seed=0)
    plant.start()
    yield plant
    plant.stop()
