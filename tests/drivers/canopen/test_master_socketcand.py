"""drivers/canopen/master_socketcand.py: the rig's socketcand client received in bulk.

The protocol's forms as linux-can/socketcand writes them (/work/shared/INSTRUMENTS.md §8) parsed;
a hand-made server's bytes, cut anywhere (mid-frame, the handshake and the first frame in one
segment), give the frames in order; and on the simulated bus served as socketcand, python-can's
own client (a witness nobody here wrote) receives what the bulk client sends, and both receive
the same frames, stamps included.
"""

from __future__ import annotations

import socket
import threading
import time

import can
import pytest

from drivers.canopen.master_socketcand import FrameDispatch, SocketcandBus, parse_frames

# a frame over a local TCP connection comes within milliseconds; 3 s is a generous budget for
# a loaded 2-core machine (a budget, not a measurement)
BUDGET_S = 3.0


def test_the_protocols_frame_forms_are_parsed():
    text = (
        "< frame 080 1766663431.000100  >"  # DLC 0 as socketcand writes it (an empty data field)
        "< frame 080 1766663431.001100 >"  # DLC 0, no second space
        "< frame 181 1766663431.001200 11223344AABBCCDD >"  # contiguous upper-case hex
        "< frame 701 1766663431.001300 05 >"
        "< frame 18FF0102 1766663431.001400 01 02 0a >"  # extended id; spaced bytes (the doc's)
        "< ok >< error 00000004 1766663431.0015 >< echo >"
    )
    frames, errors, other = parse_frames(text)
    assert frames == [
        (0x080, b"", 1766663431.0001),
        (0x080, b"", 1766663431.0011),
        (0x181, bytes.fromhex("11223344AABBCCDD"), 1766663431.0012),
        (0x701, b"\x05", 1766663431.0013),
        (0x18FF0102, b"\x01\x02\x0a", 1766663431.0014),
    ]
    assert (errors, other) == (1, 2)


class _Server:
    """A hand-made socketcand server for one client: the handshake, then `segments` sent as
    they are after the ok of open (each a separate send, with a pause so that they arrive apart;
    the first carries the ok of rawmode); what the client
    sends is kept in `received`."""

    def __init__(self, segments: list[bytes]) -> None:
        self.segments = segments
        self.received = b""
        self._ls = socket.create_server(("127.0.0.1", 0))
        self.port = self._ls.getsockname()[1]
        self._t = threading.Thread(target=self._serve, daemon=True)
        self._t.start()

    def _serve(self) -> None:
        c, _ = self._ls.accept()
        with c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c.sendall(b"< hi >")
            self.received += c.recv(256)  # < open meha >
            c.sendall(b"< ok >")
            self.received += c.recv(256)  # < rawmode >
            for seg in self.segments:
                c.sendall(seg)
                time.sleep(0.02)
            c.settimeout(BUDGET_S)
            try:
                while chunk := c.recv(256):
                    self.received += chunk
            except OSError:
                pass

    def close(self) -> None:
        self._ls.close()
        self._t.join(BUDGET_S)


def _frames_until(bus: SocketcandBus, n: int) -> list:
    got: list = []
    end = time.monotonic() + BUDGET_S
    while len(got) < n and time.monotonic() < end:
        got += bus.recv_frames(0.1)
    return got


def test_a_stream_cut_anywhere_gives_every_frame_once_in_order():
    """The ok of rawmode and the first frame in one segment, a frame cut in its stamp, one cut
    just before its '>', one per byte: each frame comes once, whole, in order."""
    stream = b"".join(
        f"< frame {0x181 + i:03X} 1000.{i:06d} {i:02X}{i:02X} >".encode() for i in range(6)
    )
    cuts = [b"< ok >" + stream[:10], stream[10:40], stream[40:93], stream[93:95]]
    cuts += [stream[j : j + 1] for j in range(95, 120)] + [stream[120:]]
    server = _Server(cuts)
    bus = SocketcandBus("meha", "127.0.0.1", server.port)
    try:
        got = _frames_until(bus, 6)
        assert got == [(0x181 + i, bytes([i, i]), 1000.0 + i * 1e-6) for i in range(6)]
        assert bus.other_messages == 0
    finally:
        bus.shutdown()
        server.close()
    assert server.received == b"< open meha >< rawmode >"


def test_send_writes_the_protocols_send_command():
    server = _Server([b"< ok >"])
    bus = SocketcandBus("meha", "127.0.0.1", server.port)
    try:
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        bus.send(
            can.Message(
                arbitration_id=0x601, data=bytes.fromhex("4000100000000000"), is_extended_id=False
            )
        )
        bus.send(can.Message(arbitration_id=0x18FF0102, data=b"\x0a", is_extended_id=True))
    finally:
        bus.shutdown()
        server.close()
    assert server.received == (
        b"< open meha >< rawmode >"
        b"< send 080 0 >< send 601 8 40 00 10 00 00 00 00 00 >< send 18FF0102 1 0A >"
    )


def _open(kwargs: dict) -> SocketcandBus:
    return SocketcandBus(str(kwargs["channel"]), str(kwargs["host"]), int(kwargs["port"]))


MESSAGES = [
    can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x711, data=b"\x05", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF, data=b"\xff\x00", is_extended_id=True),
]


def test_python_cans_client_and_the_bulk_one_agree_on_a_served_bus(served_hub):
    """python-can's client sends; python-can's client and the bulk one (recv, and recv_frames)
    receive the same ids, data and stamps. Then the bulk one sends, python-can's receives."""
    sender = can.Bus(**served_hub)
    theirs = can.Bus(**served_hub)
    mine, mine_bulk = _open(served_hub), _open(served_hub)
    try:
        time.sleep(0.05)  # (the server binds a new client's port just after "ok")
        for m in MESSAGES:
            sender.send(m)
        ref = [theirs.recv(BUDGET_S) for _ in MESSAGES]
        got = [mine.recv(BUDGET_S) for _ in MESSAGES]
        bulk = _frames_until(mine_bulk, len(MESSAGES))
        assert all(r is not None for r in ref) and all(g is not None for g in got)
        want = [(r.arbitration_id, bytes(r.data), r.timestamp, r.is_extended_id) for r in ref]
        assert [(g.arbitration_id, bytes(g.data), g.timestamp, g.is_extended_id) for g in got] == (
            want
        )
        assert [(i, d, t) for i, d, t, _ in want] == bulk
        assert [w[:2] for w in want] == [(m.arbitration_id, bytes(m.data)) for m in MESSAGES]
        for m in MESSAGES:
            mine.send(m)
        back = [theirs.recv(BUDGET_S) for _ in MESSAGES]
        assert [(b.arbitration_id, bytes(b.data), b.is_extended_id) for b in back if b] == [
            (m.arbitration_id, bytes(m.data), m.is_extended_id) for m in MESSAGES
        ]
    finally:
        for b in (sender, theirs, mine, mine_bulk):
            b.shutdown()


def test_dispatch_hands_every_frame_in_bus_order_and_survives_a_callback_error(served_hub):
    sender = can.Bus(**served_hub)
    bus = _open(served_hub)
    seen: list[tuple[int, bytes]] = []

    def notify(can_id: int, data: bytearray, ts: float) -> None:
        if can_id == 0x666:
            raise RuntimeError("a subscriber's bug")
        seen.append((can_id, data))

    rx = FrameDispatch(bus, notify, cycle_s=0.05)
    rx.start()
    try:
        time.sleep(0.05)
        sent = [(0x80, b"")] + [(0x181 + (i % 7), bytes([i])) for i in range(200)]
        sender.send(can.Message(arbitration_id=0x666, data=b"", is_extended_id=False))
        for cid, data in sent:
            sender.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        end = time.monotonic() + BUDGET_S
        while len(seen) < len(sent) and time.monotonic() < end:
            time.sleep(0.01)
        assert seen == sent
        assert rx.callback_errors == 1 and rx.exception is None and rx.frames == len(sent) + 1
    finally:
        rx.stop()
        bus.shutdown()
        sender.shutdown()


def test_a_refused_or_wrong_handshake_is_an_error_not_a_hang():
    ls = socket.create_server(("127.0.0.1", 0))
    port = ls.getsockname()[1]

    def wrong() -> None:
        c, _ = ls.accept()
        with c:
            c.sendall(b"< hello >")
            time.sleep(0.2)

    t = threading.Thread(target=wrong, daemon=True)
    t.start()
    with pytest.raises(can.CanError, match="expected '< hi >'"):
        SocketcandBus("meha", "127.0.0.1", port)
    t.join(BUDGET_S)
    ls.close()
    with pytest.raises(OSError):
        SocketcandBus("meha", "127.0.0.1", port)
