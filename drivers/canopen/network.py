"""The CAN network of the rig: opening it (canopen over python-can) and its bus-load budget (frames
per SYNC against the bitrate)."""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import can
import canopen

from drivers.core.errors import InstrumentError

DEFAULT_BITRATE = 1_000_000


LOAD_LIMIT = 0.80


# ------------------------------------------------------------------------------------ bus load
class BusLoadError(InstrumentError):
    """The configured traffic would load the CAN bus above the limit."""

    def __init__(self, load: float, limit: float, detail: str) -> None:
        self.load = load
        self.limit = limit
        super().__init__("CAN bus", "connect", detail)


def frame_bits(data_bytes: int) -> int:
    """Worst-case length in bits of a CAN 2.0A data frame with `data_bytes` bytes, including
    stuff bits and the 3-bit intermission: 55 + 10 n (see the module docstring)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {data_bytes}")
    stuffed = 34 + 8 * data_bytes
    return stuffed + 13 + (stuffed - 1) // 4


def bus_load(bitrate: float, frames: Iterable[tuple[float, int]]) -> float:
    """Fraction of the bus taken by `frames`, a list of (rate_hz, data_bytes)."""
    if bitrate <= 0:
        raise ValueError("bitrate must be positive")
    return sum(rate * frame_bits(n) for rate, n in frames) / float(bitrate)


def rig_frames(
    sync_hz: float,
    pdo_bytes: Sequence[int],
    heartbeat_s: Sequence[float],
    sync_counter: bool = False,
) -> list[tuple[float, int]]:
    """The steady-state frames of a SYNC-driven CANopen network (see the module docstring)."""
    frames = [(sync_hz, 1 if sync_counter else 0)]
    frames += [(sync_hz, n) for n in pdo_bytes]
    frames += [(1.0 / p, 1) for p in heartbeat_s if p > 0]
    return frames


def check_bus_load(
    bitrate: float,
    sync_hz: float,
    pdo_bytes: Sequence[int],
    heartbeat_s: Sequence[float],
    limit: float = LOAD_LIMIT,
    sync_counter: bool = False,
) -> float:
    """Return the bus load of the rig's CAN traffic; raise BusLoadError above `limit`."""
    frames = rig_frames(sync_hz, pdo_bytes, heartbeat_s, sync_counter)
    load = bus_load(bitrate, frames)
    if load > limit:
        per_sync = frame_bits(1 if sync_counter else 0) + sum(frame_bits(n) for n in pdo_bytes)
        fixed = sum(r * frame_bits(n) for r, n in frames[1 + len(pdo_bytes) :])
        max_sync = max(0.0, (limit * bitrate - fixed) / per_sync)
        min_bitrate = sum(r * frame_bits(n) for r, n in frames) / limit
        raise BusLoadError(
            load,
            limit,
            (
                f"bus load {load:.1%} exceeds the {limit:.0%} limit: {len(pdo_bytes)} nodes at "
                f"{sync_hz:g} Hz SYNC on {bitrate / 1e3:g} kbit/s ({per_sync} bits per SYNC cycle, "
                f"worst-case stuffing). Lower the SYNC rate to at most {math.floor(max_sync):d} Hz, "
                f"use fewer nodes, or raise the bitrate to at least {min_bitrate / 1e3:.0f} kbit/s"
            ),
        )
    return load


# ------------------------------------------------------------------------------------ network
def open_network(
    channel: str | int = "meha",
    interface: str = "virtual",
    bitrate: int = DEFAULT_BITRATE,
    *,
    bus: can.BusABC | None = None,
    **kwargs: object,
) -> canopen.Network:
    """A connected canopen.Network. NOTIFIER_CYCLE is set to 0.1 s on the instance (not the
    class) so that disconnect() takes ~0.1 s instead of ~1 s. ``bus``: an open python-can bus
    to use as it is (e.g. the simulated bus's in-process end); ``kwargs``: further python-can
    options (host/port for socketcand, receive_own_messages, ...). A bus with a
    ``deliver_to(notify)`` (the simulated bus's inline end, drivers/canopen/sim/hub_bus.py) hands
    its frames to ``Network.notify`` itself: no Notifier thread then."""
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.1
    if bus is None:
        net.connect(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
    elif getattr(bus, "inline", False):
        bus.deliver_to(net.notify)  # type: ignore[attr-defined]
    else:
        net.connect()
    return net
