"""A simulated node's heartbeat producer (CiA 301): the boot-up frame and ``[state]`` on 0x700+id
every 0x1017 [ms]."""

from __future__ import annotations

from drivers.canopen.sim.od import HEARTBEAT_BASE, NmtState, ObjectDictionary
from drivers.canopen.sim.tpdo import INF, NodeStats, Send


class Heartbeat:
    """The heartbeat producer a :class:`~drivers.canopen.sim.cia301.Node` owns: its period from
    0x1017 in `od`, frames out through `send`; with `on_state_change` [A, as CANopenNode] a
    heartbeat also goes at once on every NMT state change while the heartbeat is on. Times [s]
    are monotonic."""

    def __init__(
        self,
        od: ObjectDictionary,
        node_id: int,
        *,
        send: Send,
        stats: NodeStats,
        on_state_change: bool = True,
    ) -> None:
        self._e1017 = od.get(0x1017)
        self._cob = HEARTBEAT_BASE + node_id
        self._send = send
        self._stats = stats
        self._on_state_change = on_state_change
        self._period = 0.0
        self._next = INF

    @property
    def deadline(self) -> float:
        """When the next heartbeat is due (INF: heartbeat off)."""
        return self._next if self._period > 0 else INF

    def boot(self, now: float) -> None:
        """The boot-up frame ``[0x00]``; the heartbeat then runs at the period 0x1017 holds."""
        self._send(self._cob, b"\x00")
        self._period = self._period_s()
        self._next = now + self._period if self._period > 0 else INF

    def period_written(self, now: float) -> None:
        """0x1017 changed: the new period at once (the first heartbeat now)."""
        self._period = self._period_s()
        self._next = now if self._period > 0 else INF

    def state_changed(self, state: NmtState, now: float) -> None:
        if self._period > 0 and self._on_state_change:
            self._beat(state)
            self._next = now + self._period

    def tick(self, state: NmtState, now: float) -> None:
        """Timer thread: the heartbeat if it is due."""
        if self._period > 0 and now >= self._next:
            self._beat(state)
            nxt = self._next + self._period
            self._next = nxt if nxt > now else now + self._period

    def _beat(self, state: NmtState) -> None:
        if self._send(self._cob, bytes((state,))):
            self._stats.heartbeats += 1

    def _period_s(self) -> float:
        return self._e1017.as_int * 1e-3 if self._e1017 is not None else 0.0
