"""The simulated 33500B served over TCP (SCPI on a socket, as the instrument's LAN port on 5025)."""

from __future__ import annotations

import select
import socket
import threading

from drivers.siggen.sim import SimSignalGenerator


class ScpiTcpServer:
    """`sim` on a raw SCPI TCP socket (the 33500B's LAN port 5025 [C]; here `port=0`, an
    ephemeral port): LF framing, one client at a time, clients served one after another.
    `address` is (host, port); `close()` stops the thread and closes every socket. Replies
    delayed by `delay_next_reply` go to the client connected when they fall due."""

    def __init__(self, sim: SimSignalGenerator, host: str = "127.0.0.1", port: int = 0) -> None:
        self.sim = sim
        self._listen = socket.create_server((host, port))
        self._listen.setblocking(False)
        self._client: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._stopping = False
        self._wake_r, self._wake_w = socket.socketpair()
        sim.attach(self)
        self._thread = threading.Thread(target=self._run, name="scpi-tcp", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._listen.getsockname()[:2]
        return host, port

    @property
    def resource(self) -> str:
        """The VISA resource name of this socket."""
        host, port = self.address
        return f"TCPIP0::{host}::{port}::SOCKET"

    def send(self, data: bytes) -> None:
        with self._send_lock:
            if self._client is not None:
                try:
                    self._client.sendall(data)
                except OSError:
                    pass

    def _run(self) -> None:
        while not self._stopping:
            r, _, _ = select.select([self._listen, self._wake_r], [], [])
            if self._stopping or self._wake_r in r:
                break
            try:
                conn, _ = self._listen.accept()
            except (BlockingIOError, OSError):
                continue
            conn.setblocking(True)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.sim.new_connection()
            with self._send_lock:
                self._client = conn
            try:
                self._serve(conn)
            finally:
                with self._send_lock:
                    self._client = None
                conn.close()

    def _serve(self, conn: socket.socket) -> None:
        while not self._stopping:
            r, _, _ = select.select([conn, self._wake_r], [], [])
            if self._stopping or self._wake_r in r:
                return
            try:
                data = conn.recv(65536)
            except OSError:
                return
            if not data:
                return
            reply = self.sim.receive(data)
            if reply:
                self.send(reply)

    def close(self) -> None:
        if self._stopping:
            return
        self._stopping = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for s in (self._listen, self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> ScpiTcpServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
