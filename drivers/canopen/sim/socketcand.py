"""The simulated bus served over TCP in the socketcand protocol (raw and BCM modes)."""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from types import TracebackType
from typing import Self, TypedDict

from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_port import _JOIN_S
from drivers.canopen.sim.socketcand_client import TX_COALESCE_S, _Client
from drivers.core.threads import name_this_thread

log = logging.getLogger(__name__)


# each client's send queue: ~30,000 frames, ~4 s of the rig's ~7,000 frames/s, beyond what the
# kernel's socket buffers hold; a client further behind has frames dropped for it
CLIENT_QUEUE_BYTES = 1 << 20


class SocketcandKwargs(TypedDict):
    """``can.Bus`` keyword arguments that join a :class:`SocketcandServer`."""

    interface: str
    channel: str
    host: str
    port: int


class SocketcandServer:
    """Serves a :class:`CanHub` over TCP in the socketcand protocol (raw mode); see the module
    docstring. Binds 127.0.0.1 unless told otherwise; ``port=0`` picks a free port (socketcand's
    own default is 29536). ``handshake_gap`` (s): how long frames are held after a client's
    ``rawmode`` ack, so that none shares a read with that ack. ``client_queue_bytes``: each
    client's send queue (frames as text, ~35 bytes each); a client that reads so slowly that
    its queue fills has frames dropped, for it alone, counted in ``stats()``. ``job_batch_s``:
    a BCM send job faster than this carries its slots in batches of it (see ``_CyclicJob``; 0:
    one wake-up per slot); the default is the writer's own segment, ``TX_COALESCE_S``."""

    def __init__(
        self,
        hub: CanHub,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        bus_name: str = "meha",
        handshake_gap: float = 0.05,
        client_queue_bytes: int = CLIENT_QUEUE_BYTES,
        job_batch_s: float = TX_COALESCE_S,
    ) -> None:
        if not 1 <= len(bus_name) <= 16 or any(c.isspace() or c in "<>" for c in bus_name):
            raise ValueError(f"bus name {bus_name!r}: 1-16 characters, no spaces or '<', '>'")
        self.hub = hub
        self.bus_name = bus_name
        self.handshake_gap = handshake_gap
        if client_queue_bytes < 64:
            raise ValueError(f"client_queue_bytes {client_queue_bytes}: at least 64 (one frame)")
        self.client_queue_bytes = int(client_queue_bytes)
        if not 0.0 <= job_batch_s <= 0.1:
            raise ValueError(f"job_batch_s {job_batch_s}: 0 to 0.1 s")
        self.job_batch_s = float(job_batch_s)  # BCM jobs faster than this: batched (_CyclicJob)
        self.dropped_by_closed = 0  # frames dropped for clients that have disconnected since
        self._lock = threading.Lock()
        self._clients: set[_Client] = set()
        self._closed = False
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(16)
        except OSError:
            self._listener.close()
            raise
        self._wake_r, self._wake_w = socket.socketpair()
        addr = self._listener.getsockname()
        self._address: tuple[str, int] = (addr[0], addr[1])
        self._acceptor = threading.Thread(
            target=self._accept_loop, name=f"socketcand-{bus_name}-accept", daemon=True
        )
        self._acceptor.start()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        return self._address

    def stats(self) -> dict[str, object]:
        """Per client: frames sent to it and dropped for it (its send queue full), its queue;
        frames dropped for clients gone since; the BCM send jobs of every client (how late their
        thread carried each frame) and the hub's own counters."""
        with self._lock:
            clients = list(self._clients)
            dropped_by_closed = self.dropped_by_closed
        jobs = {
            f"{c.name} {cid:03X}": job.stats()
            for c in clients
            for (cid, _), job in list(c.jobs.items())
        }
        return {
            "clients": len(clients),
            "per_client": {c.name: c.stats() for c in clients},
            "frames_dropped_for_closed_clients": dropped_by_closed,
            "jobs": jobs,
            "hub": self.hub.stats(),
        }

    @property
    def client_count(self) -> int:
        """Connections open now."""
        with self._lock:
            return len(self._clients)

    def python_can_kwargs(self) -> SocketcandKwargs:
        """Keyword arguments for ``can.Bus(**...)`` (or ``canopen.Network().connect(**...)``)."""
        return {
            "interface": "socketcand",
            "channel": self.bus_name,
            "host": self._address[0],
            "port": self._address[1],
        }

    def close(self) -> None:
        """Stop listening and close every connection and its threads (idempotent, < ~0.5 s)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._acceptor.join(_JOIN_S)
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.shutdown()
        deadline = time.monotonic() + _JOIN_S
        for c in clients:
            c.join(deadline)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals
    def _accept_loop(self) -> None:
        name_this_thread("socketcand-acc")
        while True:
            try:
                ready, _, _ = select.select([self._listener, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                return
            try:
                sock, peer = self._listener.accept()
            except OSError:
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(self, sock, (peer[0], peer[1]))
            with self._lock:
                if self._closed:
                    sock.close()
                    return
                self._clients.add(client)
            client.start()

    def _forget(self, client: _Client) -> None:
        dropped = client.port.dropped if client.port is not None else 0
        with self._lock:
            self._clients.discard(client)
            self.dropped_by_closed += dropped
        if dropped:
            log.warning("%s: closed; %d frames were dropped for it", client.name, dropped)
