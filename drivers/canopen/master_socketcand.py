"""The master's network on a socketcand server, received in bulk.

python-can's socketcand client reads 1024 bytes at a time and turns every ``< frame ... >`` into a
``can.Message`` on its own; canopen's Notifier thread then takes them one by one through
``Bus.recv`` (filters), the Notifier's listeners and canopen's MessageListener to
``Network.notify``. At the rig's 1 kHz SYNC with seven TPDOs per SYNC that is about 8000 frames/s,
and the Python around each frame cost more than the master's own handling of it (issue 29).

:class:`SocketcandBus` is a python-can bus (``can.BusABC``: ``send``, ``recv``, filters, shutdown)
speaking socketcand's raw mode (/work/shared/INSTRUMENTS.md §8, linux-can/socketcand's protocol):
greeting ``< hi >``, ``< open BUS >`` -> ``< ok >``, ``< rawmode >`` -> ``< ok >``; frames in as
``< frame ID SEC.USEC DATA >`` (ID 3 hex digits standard, 8 extended; DATA contiguous hex or
spaced bytes; empty for DLC 0), out as ``< send ID LEN b0 ... >``; ``< error ... >`` is an error
frame. Besides ``recv`` it offers :meth:`SocketcandBus.recv_frames`: everything the socket holds,
parsed in one pass (one regular expression over the text), as ``(can_id, data, timestamp)``
tuples, no ``can.Message`` in between. :class:`FrameDispatch` is the receive thread that hands
those to canopen's ``Network.notify`` (what canopen documents for a custom interface), in bus
order: every subscriber (the master's SYNC/TPDO/EMCY callbacks, heartbeats, SDO replies) sees
exactly what canopen's own Notifier would have handed it.

Only the socketcand interface goes this way; socketcan, pcan, kvaser and virtual stay python-can's
own with canopen's Notifier (drivers/canopen/network.py's ``open_network``).
"""

from __future__ import annotations

import logging
import re
import select
import socket
import threading
from collections import deque
from typing import Callable

import can
import canopen

log = logging.getLogger(__name__)

#: (COB-ID / arbitration id, data (a bytearray, as python-can's Message.data), the server's
#: receive stamp in wall-clock seconds)
Frame = tuple[int, bytearray, float]

#: one raw-mode frame; data: contiguous or spaced hex, possibly empty (DLC 0)
_FRAME = re.compile(r"< frame ([0-9A-Fa-f]{1,8}) ([0-9]+(?:\.[0-9]*)?) ?([0-9A-Fa-f ]*)>")
_ERROR = "< error "
_RECV_BYTES = 1 << 16


def parse_frames(text: str) -> tuple[list[Frame], int, int]:
    """The frames of `text` (complete ``< ... >`` messages only) -> (frames, error frames,
    other messages: ``< ok >``, ``< echo >``, anything unknown)."""
    frames = [(int(i, 16), bytearray.fromhex(d), float(ts)) for i, ts, d in _FRAME.findall(text)]
    errors = text.count(_ERROR)
    return frames, errors, text.count("<") - len(frames) - errors


class SocketcandBus(can.BusABC):
    """A python-can bus on a socketcand server in raw mode (the module docstring).

    ``recv`` and ``recv_frames`` read the same stream: use one of them (FrameDispatch uses
    ``recv_frames``; any python-can listener or Notifier may use ``recv``). Filters apply to
    ``recv``; ``recv_frames`` hands out every frame (canopen's ``notify`` drops the ones nobody
    subscribed to)."""

    def __init__(
        self,
        channel: str,
        host: str,
        port: int,
        can_filters: can.typechecking.CanFilters | None = None,
        connect_timeout_s: float = 3.0,
        **kwargs: object,
    ) -> None:
        self._sock = socket.create_connection((host, int(port)), timeout=connect_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._text = ""  # received, not yet a complete message
        self._messages: deque[can.Message] = deque()
        self._send_lock = threading.Lock()
        self.error_frames = 0
        self.other_messages = 0
        try:
            self._expect("< hi >")
            self._sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect("< ok >")
            self._sock.sendall(b"< rawmode >")
            self._expect("< ok >")
        except (OSError, can.CanError):
            self._sock.close()
            raise
        self._sock.settimeout(None)
        self.channel = channel
        self.channel_info = f"socketcand (bulk) on {channel}@{host}:{port}"
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _expect(self, want: str) -> None:
        """Read one whole ``< ... >`` message of the handshake; it must be `want`."""
        while ">" not in self._text:
            chunk = self._sock.recv(256)
            if not chunk:
                raise can.CanOperationError(f"socketcand closed the connection before {want!r}")
            self._text += chunk.decode("ascii")
        end = self._text.index(">") + 1
        got, self._text = self._text[:end].strip(), self._text[end:]
        if got != want:
            raise can.CanOperationError(f"socketcand: expected {want!r}, got {got!r}")

    def recv_frames(self, timeout: float | None) -> list[Frame]:
        """Every complete frame the socket holds, waiting up to `timeout` seconds for the first
        bytes (None: forever); [] if none came. A closed connection raises CanOperationError."""
        try:
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return []
            chunk = self._sock.recv(_RECV_BYTES)
        except (OSError, ValueError) as e:
            raise can.CanOperationError(f"socketcand: receive failed: {e}") from e
        if not chunk:
            raise can.CanOperationError("socketcand closed the connection")
        text = self._text + chunk.decode("ascii")
        end = text.rfind(">") + 1
        self._text = text[end:]
        if len(self._text) > 4096:  # no '>' for this long: not socketcand; drop it
            self.other_messages += 1
            self._text = ""
        frames, errors, other = parse_frames(text[:end])
        self.error_frames += errors
        self.other_messages += other
        return frames

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._messages:
            for can_id, data, ts in self.recv_frames(timeout):
                self._messages.append(
                    can.Message(
                        timestamp=ts,
                        arbitration_id=can_id,
                        is_extended_id=can_id > 0x7FF,
                        data=data,
                        is_rx=True,
                        channel=self.channel,
                    )
                )
        return (self._messages.popleft() if self._messages else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """``< send ID LEN b0 ... >`` (ID 3 hex digits, 8 for an extended id)."""
        cid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        data = bytes(msg.data[: msg.dlc])
        body = " ".join(f"{b:02X}" for b in data)
        line = f"< send {cid} {len(data):X} {body} >" if data else f"< send {cid} 0 >"
        try:
            with self._send_lock:
                self._sock.sendall(line.encode("ascii"))
        except OSError as e:
            raise can.CanOperationError(f"socketcand: send failed: {e}") from e

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


class FrameDispatch:
    """The receive thread of a :class:`SocketcandBus`: each batch of frames to `notify` (canopen's
    ``Network.notify``), in bus order. A callback's error is logged and counted, never stops the
    thread (as canopen's MessageListener has it); the bus failing stops it (``exception``)."""

    def __init__(
        self,
        bus: SocketcandBus,
        notify: Callable[[int, bytearray, float], None],
        cycle_s: float = 0.1,
    ) -> None:
        self.bus, self.notify, self.cycle_s = bus, notify, cycle_s
        self.exception: BaseException | None = None
        self.callback_errors = 0
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"CAN receive ({bus.channel_info})", daemon=True
        )

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        notify, recv, stop = self.notify, self.bus.recv_frames, self._stop
        try:
            while not stop.is_set():
                frames = recv(self.cycle_s)
                self.frames += len(frames)
                for can_id, data, ts in frames:
                    try:
                        notify(can_id, data, ts)
                    except Exception as e:  # noqa: BLE001 - one callback must not stop receiving
                        self.callback_errors += 1
                        if self.callback_errors == 1:
                            log.error("CAN receive: a callback failed: %r", e)
        except can.CanError as e:
            if not stop.is_set():
                self.exception = e


def open_socketcand_network(
    channel: str, host: str, port: int
) -> tuple[canopen.Network, FrameDispatch]:
    """A canopen Network on a :class:`SocketcandBus`, received by a started
    :class:`FrameDispatch` (no canopen Notifier). Close: ``dispatch.stop()``, then
    ``network.disconnect()`` (which shuts the bus down)."""
    bus = SocketcandBus(channel, host, port)
    net = canopen.Network(bus)
    dispatch = FrameDispatch(bus, net.notify)
    dispatch.start()
    return net, dispatch
