"""A python-can bus on a port of the simulated CAN hub."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable

import can

from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_port import Port

#: what an inline bus hands each frame to: (arbitration id, data, bus stamp), canopen's
#: ``Network.notify``
Notify = Callable[[int, bytearray, float], None]

# ---------------------------------------------------------------------------------- python-can
_hubbus_ids = itertools.count(1)


class HubBus(can.BusABC):
    """A python-can bus on a :class:`CanHub` port (no echo of its own frames)."""

    def __init__(
        self,
        hub: CanHub,
        name: str | None = None,
        *,
        can_filters: can.typechecking.CanFilters | None = None,
        listen: bool = True,
        inline: bool = False,
        **kwargs: object,
    ) -> None:
        """listen=False: a bus that only sends (the rig's SYNC bus): the hub queues nothing for
        it (a listening port nobody reads holds every frame of the bus: ~110 MB a minute).

        inline=True: no queue and no receiving thread: each data frame that passes the filters
        is handed, in the thread that carried it, to the callback given to :meth:`deliver_to`
        (canopen's ``Network.notify``; frames before it are kept and handed over then), before
        the inline nodes see it (``CanHub.attach(first=True)``). On a virtual clock the master's
        bus is so: a SYNC's replies then reach the master in the SYNC's own thread, with no
        queue, no thread wake-up and no hand-over of the GIL between (issue 29). ``recv`` then
        only waits (nothing comes through it)."""
        self._notify: Notify | None = None
        self._early: list[can.Message] = []  # frames before deliver_to
        self._early_lock = threading.Lock()
        self._quiet = threading.Event()  # set at shutdown: an inline bus's recv returns
        if inline:
            self._port = hub.attach(
                name or f"hubbus-{next(_hubbus_ids)}",
                self._arrived,
                inline=True,
                first=True,
                raw=self._arrived_raw,
            )
        else:
            self._port = hub.attach(name or f"hubbus-{next(_hubbus_ids)}")
        self.inline = inline
        if not listen:
            self._port._set_listening(False)
        self.channel = hub.name
        self.channel_info = f"CanHub {hub.name!r}, in-process port {self._port.name!r}"
        super().__init__(channel=hub.name, can_filters=can_filters, **kwargs)

    @property
    def port(self) -> Port:
        """The hub port (e.g. for ``send(..., unless_sync_after=k)``)."""
        return self._port

    def deliver_to(self, notify: Notify) -> None:
        """An inline bus: hand every frame to `notify` from now on (the frames that came before,
        first, in their order)."""
        if not self.inline:
            raise RuntimeError(f"{self.channel_info}: not an inline bus (recv() reads it)")
        with self._early_lock:
            early, self._early = self._early, []
            for msg in early:
                self._hand(notify, msg)
            self._notify = notify

    def _arrived(self, msg: can.Message, count: int) -> None:
        """An inline port's delivery (the carrying thread): filtered, to the callback."""
        if self._filters is not None and not self._matches_filters(msg):
            return
        notify = self._notify
        if notify is None:
            with self._early_lock:
                notify = self._notify
                if notify is None:
                    self._early.append(msg)
                    return
        self._hand(notify, msg)

    def _arrived_raw(self, arb: int, data: bytes, stamp: float) -> None:
        """A standard data frame, without a can.Message (CanHub.attach's `raw`): as `_arrived`
        gives it, with its data a bytearray as python-can's; with filters, through `_arrived`."""
        notify = self._notify
        if notify is None or self._filters is not None:
            self._arrived(_rx_message(arb, data, stamp, self.channel), 0)
            return
        notify(arb, bytearray(data), stamp)

    @staticmethod
    def _hand(notify: Notify, msg: can.Message) -> None:
        # as canopen's MessageListener: no error or remote frames
        if not (msg.is_error_frame or msg.is_remote_frame):
            notify(msg.arbitration_id, msg.data, msg.timestamp)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the hub (never blocks; ``timeout`` is ignored)."""
        self._port.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.inline:  # frames go to deliver_to's callback
            if self._quiet.wait(timeout) or self._port.closed:
                raise can.CanOperationError(f"{self.channel_info}: port closed")
            return None, False
        got = self._port.recv(timeout)
        if got is None and self._port.closed:
            # BusABC.recv(None) would otherwise spin on a closed port (hub closed under the bus)
            raise can.CanOperationError(f"{self.channel_info}: port closed")
        return (None if got is None else got[0]), False

    def shutdown(self) -> None:
        """Stop periodic tasks and detach from the hub (idempotent)."""
        self._quiet.set()
        super().shutdown()
        self._port.close()


def _rx_message(arb: int, data: bytes, stamp: float, channel: str) -> can.Message:
    """A received standard data frame as python-can gives it."""
    return can.Message(
        timestamp=stamp,
        arbitration_id=arb,
        is_extended_id=False,
        dlc=len(data),
        data=data,
        is_rx=True,
        channel=channel,
        check=False,
    )
