"""A python-can bus on a port of the simulated CAN hub."""

from __future__ import annotations

import itertools

import can

from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_port import Port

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
        **kwargs: object,
    ) -> None:
        """listen=False: a bus that only sends (the rig's SYNC bus): the hub queues nothing for
        it (a listening port nobody reads holds every frame of the bus: ~110 MB a minute)."""
        self._port = hub.attach(name or f"hubbus-{next(_hubbus_ids)}")
        if not listen:
            self._port._set_listening(False)
        self.channel = hub.name
        self.channel_info = f"CanHub {hub.name!r}, in-process port {self._port.name!r}"
        super().__init__(channel=hub.name, can_filters=can_filters, **kwargs)

    @property
    def port(self) -> Port:
        """The hub port (e.g. for ``send(..., unless_sync_after=k)``)."""
        return self._port

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the hub (never blocks; ``timeout`` is ignored)."""
        self._port.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        got = self._port.recv(timeout)
        if got is None and self._port.closed:
            # BusABC.recv(None) would otherwise spin on a closed port (hub closed under the bus)
            raise can.CanOperationError(f"{self.channel_info}: port closed")
        return (None if got is None else got[0]), False

    def shutdown(self) -> None:
        """Stop periodic tasks and detach from the hub (idempotent)."""
        super().shutdown()
        self._port.close()
