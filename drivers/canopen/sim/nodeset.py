"""A set of simulated CiA 301 nodes on one wire: frame routing, one plant sample per SYNC, the
timer thread."""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Self

import can

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.od import NMT_COB_ID, SDO_RX_BASE
from drivers.canopen.sim.pdo_producer import PdoProducer
from drivers.canopen.sim.tpdo import INF, NodeStats
from drivers.canopen.sim.wire import (
    BurstWire,
    ConnectableWire,
    FrameSink,
    Hub,
    Wire,
    _worth_logging,
)
from drivers.core.threads import name_this_thread

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------ node set
class NodeSet:
    """Nodes on one wire: routes frames, samples the plant once per SYNC, runs the timers.

    `wire`: a :class:`Wire`; or a :class:`Hub`, to which `start` attaches a port named
    `port_name` (closed again by `close`); or a function that is given this set's frame sink
    (`on_frame`) and returns the wire (e.g. ``lambda sink: hub.attach("sim", sink)``); a wire with
    `connect` / `disconnect` (:class:`BusWire`) is connected in `start` and disconnected in
    `close`. A plain Wire must get its received frames to `on_frame` by the caller's means.
    `sampler(t)`: the plant's values at rig time t [s] (keys as in drivers/simkit/plant.py, SI);
    `rig_time(msg)`: rig time [s] of a frame's bus timestamp. Event-driven TPDOs sample at
    ``rig_time(can.Message(timestamp=time.time()))``; an SDO read of a process object at the
    request's rig time.
    """

    def __init__(
        self,
        wire: Wire | Hub | Callable[[FrameSink], Wire],
        nodes: Iterable[Node],
        sampler: Callable[[float], Mapping[str, float]],
        rig_time: Callable[[can.Message], float],
        *,
        port_name: str = "can-nodes",
    ) -> None:
        self._nodes: tuple[Node, ...] = tuple(nodes)
        self._by_id: dict[int, Node] = {}
        self._by_name: dict[str, Node] = {}
        for n in self._nodes:
            if n.node_id in self._by_id:
                raise ValueError(f"node-ID 0x{n.node_id:02X} used twice")
            self._by_id[n.node_id] = n
        for n in self._nodes:  # names first, channels may not shadow
            self._by_name[n.name] = n
        for n in self._nodes:
            for ch in n.channels:
                self._by_name.setdefault(ch, n)
        self._wire_arg = wire
        self.port_name = port_name
        self._wire: Wire | None = None
        self._connected: ConnectableWire | None = None
        self._attached: Wire | None = None
        self._burst: BurstWire | None = None  # the wire, if it carries a SYNC's answers at once
        self._sampler = sampler
        self._rig_time = rig_time
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._sdo_routes: dict[int, Node] = {SDO_RX_BASE + n.node_id: n for n in self._nodes}
        self._sync_routes: dict[int, tuple[Node, ...]] = {}
        self._tick: Mapping[str, float] | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        self._started = False
        self.sync_samples = 0  # plant samples taken for SYNCs
        self.sampler_errors = 0
        self.timer_errors = 0
        for n in self._nodes:
            n._attach(self, self._lock)
        self._rebuild_routes()

    # ------------------------------------------------------------------ lookup
    @property
    def nodes(self) -> tuple[Node, ...]:
        return self._nodes

    def node(self, node_id: int) -> Node:
        return self._by_id[node_id]

    def __getitem__(self, name: str) -> Node:
        """Node by its name or by a plant channel it reads."""
        return self._by_name[name]

    def __iter__(self) -> Iterator[Node]:
        return iter(self._nodes)

    def stats(self) -> dict[str, NodeStats]:
        """Snapshot of every node's counters, by node name."""
        with self._lock:
            return {n.name: n.stats.copy() for n in self._nodes}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Connect the wire, power on every node (boot-up, PRE-OPERATIONAL), start the timers."""
        if self._started:
            raise RuntimeError("NodeSet already started")
        self._started = True
        w = self._wire_arg
        if isinstance(w, ConnectableWire):
            self._wire = w
            w.connect(self.on_frame)
            self._connected = w
        elif isinstance(w, Hub):
            self._wire = self._attached = w.attach(self.port_name, self.on_frame, inline=True)
        elif isinstance(w, Wire):
            self._wire = w
        else:
            self._wire = w(self.on_frame)
        self._burst = self._wire if isinstance(self._wire, BurstWire) else None
        with self._lock:
            for n in self._nodes:
                n.power_on()
        self._thread = threading.Thread(target=self._run, name="cia301-timers", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the timer thread (promptly) and disconnect a wire connected by `start`."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._connected is not None:
            self._connected.disconnect()
            self._connected = None
        if self._attached is not None:
            close = getattr(self._attached, "close", None)
            if callable(close):
                close()
            self._attached = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ host interface
    def transmit(self, msg: can.Message, unless_sync_after: int | None) -> bool:
        w = self._wire
        if w is None or self._closed:
            return False
        try:
            return w.send(msg, unless_sync_after=unless_sync_after)
        except can.CanError:
            return False

    def schedule(self, at: float, action: Callable[[], None]) -> None:
        """Run `action` (under the lock) at monotonic time `at` [s] in the timer thread."""
        with self._cv:
            heapq.heappush(self._heap, (at, next(self._seq), action))
            self._cv.notify_all()

    def wake(self) -> None:
        """A node's deadline may have moved earlier: let the timer thread look again."""
        with self._cv:
            self._cv.notify_all()

    def routes_changed(self) -> None:
        """A node's SYNC COB-ID (0x1005) may have changed."""
        self._rebuild_routes()

    def tick_sample(self) -> Mapping[str, float]:
        if self._tick is None:
            self._tick = self._sampler(self._rig_time(can.Message(timestamp=time.time())))
        return self._tick

    def sample_for(self, msg: can.Message) -> Mapping[str, float]:
        return self._sampler(self._rig_time(msg))

    def _rebuild_routes(self) -> None:
        routes: dict[int, list[Node]] = {}
        for n in self._nodes:
            routes.setdefault(n.sync_cob_id, []).append(n)
        self._sync_routes = {k: tuple(v) for k, v in routes.items()}

    # ------------------------------------------------------------------ frames in
    def on_frame(self, msg: can.Message, sync_count: int) -> None:
        """A frame carried on the bus; `sync_count` = SYNCs carried up to and including it."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cid = msg.arbitration_id
        with self._lock:
            if self._closed:
                return
            if msg.is_extended_id:
                return
            sync_nodes = self._sync_routes.get(cid)
            if sync_nodes is not None:
                self._on_sync(msg, sync_count, sync_nodes)
                self._serve_timers(time.monotonic())
                return
            if cid == NMT_COB_ID:
                for n in self._nodes:
                    n.on_nmt(msg)
                return
            node = self._sdo_routes.get(cid)
            if node is not None:
                node.on_sdo(msg, lambda: self.sample_for(msg))

    def _on_sync(self, msg: can.Message, sync_count: int, nodes: tuple[Node, ...]) -> None:
        """Every due node's TPDOs from one plant sample; on a wire that carries bursts (the
        hub's port) all of them in one, in node order, as they would have gone one by one."""
        sample: Mapping[str, float] | None = None
        burst = self._burst if not self._closed else None
        frames: list[tuple[int, bytes]] = []
        counted: list[tuple[PdoProducer, int]] = []
        for n in nodes:
            due = n.sync_due(msg)
            if not due:
                continue
            if sample is None:
                try:
                    sample = self._sampler(self._rig_time(msg))
                except Exception:
                    self.sampler_errors += 1
                    if _worth_logging(self.sampler_errors):
                        log.exception(
                            "sampler failed for SYNC %d (%d times)", sync_count, self.sampler_errors
                        )
                    for m in nodes:
                        m.stats.sample_errors += 1
                    return
                self.sync_samples += 1
            if burst is None:
                n.send_sync(due, sample, msg, sync_count)
                continue
            pdos = n._pdos  # (the node's own sync_frames / count_burst, one call less each)
            got = pdos.sync_frames(due, sample, msg, sync_count)
            if got:
                frames += got
                counted.append((pdos, len(got)))
        if frames:
            assert burst is not None
            try:
                sent = burst.send_burst(frames, unless_sync_after=sync_count)
            except can.CanError:
                sent = False
            for pdos, k in counted:
                pdos.count_burst(k, sent)

    # ------------------------------------------------------------------ timer thread
    def _serve_timers(self, now: float) -> None:
        """The nodes' timers due by `now` (heartbeat, event timers), under the lock: from the
        timer thread, and after each SYNC from the thread carrying it, so that a timer thread
        kept from the lock by SYNCs carried back to back (a starved bench catching up) delays
        no heartbeat: 0.43 s late seen at load 8, a node then lost to the rig."""
        for n in self._nodes:
            if n._deadline <= now:
                try:
                    n._on_timer(now)
                except Exception:
                    self.timer_errors += 1
                    if _worth_logging(self.timer_errors):
                        log.exception("%s: timer failed (%d times)", n.name, self.timer_errors)
                    n._deadline = now + 0.01

    def _run(self) -> None:
        name_this_thread("can-nodes")
        with self._cv:
            while not self._closed:
                now = time.monotonic()
                deadline = INF
                for n in self._nodes:
                    deadline = min(deadline, n._deadline)
                if self._heap and self._heap[0][0] < deadline:
                    deadline = self._heap[0][0]
                if deadline > now:
                    self._cv.wait(min(deadline - now, 0.25))
                    continue
                self._tick = None
                while self._heap and self._heap[0][0] <= now:
                    _, _, action = heapq.heappop(self._heap)
                    try:
                        action()
                    except Exception:
                        self.timer_errors += 1
                        if _worth_logging(self.timer_errors):
                            log.exception("scheduled action failed (%d times)", self.timer_errors)
                self._serve_timers(now)
                self._tick = None
