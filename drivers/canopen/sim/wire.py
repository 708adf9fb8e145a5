"""The wires a simulated node set sends on: the Wire seam, the hub port and any python-can bus."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import can

from drivers.canopen.sim.od import SYNC_COB_ID

log = logging.getLogger(__name__)


def _worth_logging(count: int) -> bool:
    """Log the 1st, 2nd, 4th, 8th ... occurrence of a repeating failure (at 1 kHz a failure
    logged every time would flood the log)."""
    return count & (count - 1) == 0


# ---------------------------------------------------------------------------------- transport
@runtime_checkable
class Wire(Protocol):
    """Where a node set's frames go. `unless_sync_after=n`: refuse (return False) if more than n
    SYNCs have been carried on the bus, i.e. a newer SYNC closed the window being answered."""

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool: ...


FrameSink = Callable[[can.Message, int], None]


@runtime_checkable
class Hub(Protocol):
    """A simulated bus that gives each attached party a port (drivers/canopen/sim/hub.py's CanHub):
    `attach(name, deliver, inline=True)` returns a :class:`Wire` and calls
    `deliver(msg, sync_count)` for every frame the other ports send, in the sender's thread (a
    node reacts to a frame as it is on the wire)."""

    def attach(self, name: str, deliver: FrameSink, *, inline: bool = False) -> Wire: ...


@runtime_checkable
class BurstWire(Protocol):
    """A wire that also carries several 11-bit frames back to back, all or none (the hub's port:
    drivers/canopen/sim/hub.py's `Port.send_burst`)."""

    def send_burst(
        self, frames: Sequence[tuple[int, bytes]], *, unless_sync_after: int | None = None
    ) -> bool: ...


@runtime_checkable
class ConnectableWire(Protocol):
    """A wire that delivers received frames itself once told where (e.g. :class:`BusWire`)."""

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool: ...

    def connect(self, on_frame: FrameSink) -> None: ...

    def disconnect(self) -> None: ...


class BusWire:
    """A :class:`Wire` over any python-can bus: a `can.Notifier` delivers every received frame to
    `on_frame(msg, sync_count)`; the SYNCs (11-bit ID `sync_cob_id`, data frames) are counted
    here, on receipt. `send` refuses a frame when `unless_sync_after` is below that count; it
    cannot know of a SYNC still queued in the bus, so on this adapter a late reply is only caught
    when it is sent from another thread than the receiving one. `poll_s`: the notifier's receive
    timeout [s] (how long `disconnect` may take). The caller owns (and shuts down) the bus."""

    def __init__(
        self, bus: can.BusABC, *, sync_cob_id: int = SYNC_COB_ID, poll_s: float = 0.05
    ) -> None:
        self.bus = bus
        self.sync_cob_id = sync_cob_id
        self.poll_s = poll_s
        self._count = 0
        self._lock = threading.Lock()
        self._sink: FrameSink | None = None
        self._notifier: can.Notifier | None = None
        self.send_errors = 0
        self.sink_errors = 0

    @property
    def sync_count(self) -> int:
        """SYNCs received so far."""
        return self._count

    def connect(self, on_frame: FrameSink) -> None:
        if self._notifier is not None:
            raise RuntimeError("BusWire already connected")
        self._sink = on_frame
        self._notifier = can.Notifier(self.bus, [self._receive], timeout=self.poll_s)

    def disconnect(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=max(1.0, 4 * self.poll_s))
            self._notifier = None
        self._sink = None

    def _receive(self, msg: can.Message) -> None:
        if (
            msg.arbitration_id == self.sync_cob_id
            and not msg.is_extended_id
            and not msg.is_remote_frame
            and not msg.is_error_frame
        ):
            with self._lock:
                self._count += 1
        sink = self._sink
        if sink is None:
            return
        try:
            sink(msg, self._count)
        except Exception:
            self.sink_errors += 1
            if _worth_logging(self.sink_errors):
                log.exception(
                    "node set failed on frame 0x%X (%d times)", msg.arbitration_id, self.sink_errors
                )

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool:
        with self._lock:
            if unless_sync_after is not None and self._count > unless_sync_after:
                return False
            try:
                self.bus.send(msg)
            except can.CanError:
                self.send_errors += 1
                return False
        return True
