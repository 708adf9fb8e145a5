"""A CAN bus between two processes: python-can's `BusABC` over a Unix-domain packet socket.

python-can's `virtual` interface only links buses inside one process, and there is no vcan
here. The simulated rig runs in its own process in real time (drivers/sim/host.py), so its CAN
nodes and the rig's master need a bus that crosses processes. This is it: one endpoint listens on
a socket path, the other connects, and every CAN frame travels as one datagram in SocketCAN's
`struct can_frame` layout (16 bytes: 32-bit identifier with the EFF/RTR/ERR flags in its top bits,
the DLC, three pad bytes, eight data bytes). SOCK_SEQPACKET keeps frames whole and in order and
never drops one; a reader that falls behind shows as latency, as on the virtual bus (until the
socket's buffer, ~4 MB asked, is full: then the sender waits).

Receive timestamps are `time.time()` at reception (the time base python-can's interfaces use and
the collector expects). Classic CAN only (no CAN FD). Like the virtual bus, a frame a bus sends
is not received back by that bus. When the other end goes away the bus just carries no more
frames (as an unplugged bus: the master notices the nodes' heartbeats stop).

    server = PipeBus.listen("/tmp/x/can.sock")   # returns at once; accept() waits for the peer
    client = PipeBus("/tmp/x/can.sock")          # connects
    server.accept(timeout_s=10)
"""
from __future__ import annotations

import select
import socket
import struct
import time

import can

_FRAME = struct.Struct("=IB3x8s")           # SocketCAN struct can_frame
_EFF, _RTR, _ERR = 0x80000000, 0x40000000, 0x20000000
_EFF_MASK, _SFF_MASK = 0x1FFFFFFF, 0x7FF
BUFFER_BYTES = 4 << 20        # asked per direction (the kernel may cap it at net.core.*mem_max)


def _buffers(s: socket.socket) -> socket.socket:
    # a datagram's cost in the socket buffer is ~1 kB whatever its size: the default ~200 kB
    # holds only ~30 ms of the rig's 6,000 frames/s, after which a sender would wait for a
    # stalled reader; ask for more so that a stall shows as latency, not as back-pressure
    for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
        try:
            s.setsockopt(socket.SOL_SOCKET, opt, BUFFER_BYTES)
        except OSError:
            pass
    return s


def pack(msg: can.Message) -> bytes:
    """A python-can Message as a SocketCAN can_frame."""
    if msg.is_fd:
        raise can.CanOperationError("the pipe bus carries classic CAN frames only (no CAN FD)")
    cid = msg.arbitration_id & (_EFF_MASK if msg.is_extended_id else _SFF_MASK)
    if msg.is_extended_id:
        cid |= _EFF
    if msg.is_remote_frame:
        cid |= _RTR
    if msg.is_error_frame:
        cid |= _ERR
    data = bytes(msg.data or b"")
    if len(data) > 8:
        raise can.CanOperationError(f"a classic CAN frame carries at most 8 bytes, not {len(data)}")
    return _FRAME.pack(cid, msg.dlc if msg.is_remote_frame else len(data), data)


def unpack(raw: bytes, timestamp: float, channel: str) -> can.Message:
    cid, dlc, data = _FRAME.unpack(raw)
    eff = bool(cid & _EFF)
    rtr = bool(cid & _RTR)
    return can.Message(timestamp=timestamp, arbitration_id=cid & (_EFF_MASK if eff else _SFF_MASK),
                       is_extended_id=eff, is_remote_frame=rtr, is_error_frame=bool(cid & _ERR),
                       dlc=dlc, data=b"" if rtr else data[:dlc], channel=channel, is_rx=True)


class PipeBus(can.BusABC):
    """One end of a two-process CAN bus. `channel`: the socket path. Connects at once (the
    listening end must exist), unless made by `listen`."""

    def __init__(self, channel: str, *, connect_timeout_s: float = 5.0, **kwargs) -> None:
        self.channel_info = f"pipe bus {channel}"
        self._path = str(channel)
        self._listener: socket.socket | None = None
        self._eof = False
        self._sock = self._connect(self._path, connect_timeout_s)
        super().__init__(channel=channel, **kwargs)

    @staticmethod
    def _connect(path: str, timeout_s: float) -> socket.socket:
        deadline = time.monotonic() + timeout_s
        while True:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                s.connect(path)
                return _buffers(s)
            except (FileNotFoundError, ConnectionRefusedError) as e:
                s.close()
                if time.monotonic() > deadline:
                    raise can.CanInitializationError(
                        f"pipe bus: nobody listens on {path} ({e.strerror})") from None
                time.sleep(0.01)

    @classmethod
    def listen(cls, path: str) -> "PipeBus":
        """The listening end: bound now; `accept` takes the peer."""
        ls = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        ls.bind(path)
        ls.listen(1)
        bus = cls.__new__(cls)
        bus.channel_info = f"pipe bus {path}"
        bus._path = path
        bus._listener = ls
        bus._eof = False
        bus._sock = None
        can.BusABC.__init__(bus, channel=path)
        return bus

    def accept(self, timeout_s: float = 10.0) -> "PipeBus":
        if self._listener is None:
            raise can.CanOperationError("accept() is for the listening end")
        self._listener.settimeout(timeout_s)
        try:
            sock, _ = self._listener.accept()
            self._sock = _buffers(sock)
        except socket.timeout:
            raise can.CanInitializationError(
                f"pipe bus: nobody connected to {self._path} within {timeout_s:g} s") from None
        finally:
            self._listener.close()
            self._listener = None
        self._sock.settimeout(None)
        return self

    # -- python-can's interface
    def fileno(self) -> int:
        return self._sock.fileno()

    def _recv_internal(self, timeout: float | None):
        sock = self._sock
        if sock is None or self._eof:
            # not connected, or the other end has gone: no frames (as on an unplugged bus;
            # the master sees its nodes' heartbeats stop)
            time.sleep(0.1 if timeout is None else min(timeout, 0.1))
            return None, False
        try:
            r, _, _ = select.select([sock], [], [], timeout)
        except (OSError, ValueError):            # closed meanwhile
            return None, False
        if not r:
            return None, False
        try:
            raw = sock.recv(64)
        except (ConnectionResetError, BrokenPipeError):
            raw = b""
        except OSError as e:
            raise can.CanOperationError(f"pipe bus {self._path}: {e}") from e
        if not raw:
            self._eof = True
            return None, False
        return unpack(raw, time.time(), self._path), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._sock is None:
            raise can.CanOperationError(f"pipe bus {self._path} is not connected")
        if self._eof:
            return                           # nobody on the other end any more: nothing hears it
        try:
            self._sock.send(pack(msg))
        except (BrokenPipeError, ConnectionResetError):
            self._eof = True
        except OSError as e:
            raise can.CanOperationError(f"pipe bus {self._path}: send failed: {e}") from e

    def shutdown(self) -> None:
        for s in (self._sock, self._listener):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        self._sock = self._listener = None
        super().shutdown()
