"""The simulated CAN wire (drivers/canopen/sim/hub.py): hub order, SYNC windows, python-can and canopen
clients over the socketcand server, the exact wire text, disconnects and shutdown."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator

import can
import canopen
import canopen.objectdictionary as odm
import pytest

from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_port import Port
from drivers.canopen.sim.hub_bus import HubBus
from drivers.canopen.sim.socketcand import SocketcandServer

# Generous deadline for anything that should take milliseconds: only reached when a test fails,
# so it costs nothing on success and absorbs a loaded 2-core machine (GIL, scheduler) otherwise.
DEADLINE_S = 5.0
# "Nothing more comes": a stray frame (an echo, a refused reply) would travel right behind the
# last expected one, well under a millisecond here; 20 ms is many times that and cheap.
QUIET_S = 0.02


@pytest.fixture
def hub_server() -> Iterator[tuple[CanHub, SocketcandServer]]:
    hub = CanHub(name="meha")
    server = SocketcandServer(hub, bus_name="meha")
    yield hub, server
    server.close()
    hub.close()


@pytest.fixture
def buses() -> Iterator[list[can.BusABC]]:
    """Buses to shut down after the test (clients first: their server goes away after them)."""
    made: list[can.BusABC] = []
    yield made
    for b in made:
        b.shutdown()


def pc_client(server: SocketcandServer, buses: list[can.BusABC]) -> can.BusABC:
    bus = can.Bus(**server.python_can_kwargs())
    buses.append(bus)
    return bus


def recv_n(bus: can.BusABC, n: int, deadline_s: float = DEADLINE_S) -> list[can.Message]:
    out: list[can.Message] = []
    end = time.monotonic() + deadline_s
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.1)
        if m is not None:
            out.append(m)
    return out


def port_recv_n(
    port: Port, n: int, deadline_s: float = DEADLINE_S
) -> list[tuple[can.Message, int]]:
    out: list[tuple[can.Message, int]] = []
    end = time.monotonic() + deadline_s
    while len(out) < n and time.monotonic() < end:
        got = port.recv(0.1)
        if got is not None:
            out.append(got)
    return out


def key(m: can.Message) -> tuple[int, bool, bytes]:
    return m.arbitration_id, m.is_extended_id, bytes(m.data)


def frames_of(sender: int, n: int) -> list[can.Message]:
    """n frames from sender 1..3, the sender in the id of each (SYNCs: only sender 1 sends them).
    Mixes SYNCs with no data, 8-byte frames, extended ids and DLC-0 frames."""
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0 and sender == 1:
            out.append(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        elif kind in (0, 1):
            out.append(
                can.Message(
                    arbitration_id=0x100 * sender + 1,
                    is_extended_id=False,
                    data=struct.pack("<HHI", i, sender, 0xA5A5A5A5),
                )
            )
        elif kind == 2:
            out.append(
                can.Message(
                    arbitration_id=0x1ABC0000 + sender,
                    is_extended_id=True,
                    data=struct.pack("<H", i),
                )
            )
        else:
            out.append(
                can.Message(arbitration_id=0x100 * sender + 2, data=b"", is_extended_id=False)
            )
    return out


def sender_of(m: can.Message) -> int:
    if m.arbitration_id == 0x80:
        return 1
    return m.arbitration_id & 0xF if m.is_extended_id else m.arbitration_id >> 8


# ------------------------------------------------------------------------------------ ordering
def test_every_frame_reaches_every_other_client_in_one_bus_order(hub_server, buses):
    hub, server = hub_server
    a, b = pc_client(server, buses), pc_client(server, buses)  # socketcand clients 1 and 2
    h = HubBus(hub, "inproc")  # in-process client 3
    buses.append(h)
    observer = hub.attach("observer")  # sends nothing, so sees the whole bus order
    n = 200  # frames per sender
    plan = {1: (a, frames_of(1, n)), 2: (b, frames_of(2, n)), 3: (h, frames_of(3, n))}
    t0 = time.time()

    def run(bus: can.BusABC, msgs: list[can.Message]) -> None:
        for m in msgs:
            bus.send(m)

    threads = [threading.Thread(target=run, args=p) for p in plan.values()]  # concurrently
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    bus_order = [m for m, _ in port_recv_n(observer, 3 * n)]
    got = {1: recv_n(a, 2 * n), 2: recv_n(b, 2 * n), 3: recv_n(h, 2 * n)}
    t1 = time.time()
    assert len(bus_order) == 3 * n
    for s, (_, msgs) in plan.items():  # each sender's frames in its send order
        assert [key(m) for m in bus_order if sender_of(m) == s] == [key(m) for m in msgs]

    for s, msgs in got.items():
        # exactly the bus order without the receiver's own frames: all others', none of its own
        assert [key(m) for m in msgs] == [key(m) for m in bus_order if sender_of(m) != s], s
        ts = [m.timestamp for m in msgs]
        assert ts == sorted(ts), "timestamps go back"
        # hub stamps are time.time() taken between t0 and t1; the socketcand text rounds them
        # to the microsecond, hence the 1 µs margin
        assert t0 - 1e-6 <= ts[0] and ts[-1] <= t1 + 1e-6
        assert all(m.dlc == len(m.data) for m in msgs)
    for s in (2, 3):  # a SYNC with no data, from a socketcand client
        assert sum(m.arbitration_id == 0x80 and m.dlc == 0 for m in got[s]) == n // 4
    for s in (1, 2):  # DLC 0, 8 bytes, extended id, to socketcand clients
        assert any(m.dlc == 0 and sender_of(m) == 3 for m in got[s])
        assert any(m.dlc == 8 for m in got[s]) and any(m.is_extended_id for m in got[s])
    assert hub.sync_count == n // 4
    assert a.recv(QUIET_S) is None and h.recv(QUIET_S) is None  # nothing more, no echo


# ---------------------------------------------------------------------------------- SYNC window
def test_unless_sync_after_and_sync_count_in_callbacks():
    hub = CanHub(sync_cob_id=0x80)
    seen: list[tuple[int, int]] = []
    got = threading.Event()

    def on_frame(msg: can.Message, sync_count: int) -> None:
        seen.append((msg.arbitration_id, sync_count))
        if len(seen) == 5:
            got.set()

    try:
        node = hub.attach("node", on_frame)
        master = hub.attach("master")
        sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        assert master.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert master.send(sync)  # SYNC 1
        # an extended id 0x80 is not a SYNC
        assert master.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=True))
        assert hub.sync_count == 1
        # the reply to SYNC 1 goes out while SYNC 1 is the latest ...
        assert node.send(
            can.Message(arbitration_id=0x181, data=b"\x11", is_extended_id=False),
            unless_sync_after=1,
        )
        r = master.recv(1.0)
        assert r is not None and r[1] == 1
        assert master.send(sync)  # SYNC 2
        # ... and is refused once SYNC 2 is on the bus (a late reply to SYNC 1)
        late = can.Message(arbitration_id=0x181, data=b"\x12", is_extended_id=False)
        assert not node.send(late, unless_sync_after=1)
        assert node.send(
            can.Message(arbitration_id=0x181, data=b"\x13", is_extended_id=False),
            unless_sync_after=2,
        )
        assert master.send(can.Message(arbitration_id=0x124, data=b"", is_extended_id=False))
        r = master.recv(1.0)
        assert r is not None and bytes(r[0].data) == b"\x13" and r[1] == 2  # not b"\x12"
        assert master.recv(QUIET_S) is None
        assert got.wait(DEADLINE_S)
        # sync_count includes the frame itself when it is a SYNC
        assert seen == [(0x123, 0), (0x80, 1), (0x80, 1), (0x80, 2), (0x124, 2)]
        st = hub.stats()
        assert st["frames"] == 7 and st["sync_count"] == 2
        ports = st["ports"]
        assert isinstance(ports, dict)
        assert ports["node"]["dropped_by_window"] == 1 and ports["node"]["sent"] == 2
        assert ports["node"]["delivered"] == 5 and ports["master"]["delivered"] == 2
    finally:
        hub.close()


def test_callback_answers_each_sync_within_its_window():
    hub = CanHub()
    try:

        def answer(msg: can.Message, k: int) -> None:
            if msg.arbitration_id == 0x80:
                responder.send(
                    can.Message(
                        arbitration_id=0x185, data=struct.pack("<I", k), is_extended_id=False
                    ),
                    unless_sync_after=k,
                )

        responder = hub.attach("responder", answer)
        master = hub.attach("master")
        for k in range(1, 51):
            master.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
            r = master.recv(DEADLINE_S)  # wait for the reply: never late
            assert r is not None and struct.unpack("<I", r[0].data)[0] == k and r[1] == k
    finally:
        hub.close()


def test_a_burst_answering_a_sync_goes_out_as_its_frames_one_by_one(hub_server, buses):
    """Port.send_burst (the simulated nodes' answers to one SYNC in one hold of the hub): a
    python-can socketcand client and an in-process port get the frames in order, each stamped a
    microsecond after the one before (as inline answers sent one by one are), with the SYNC's
    count; a burst answering a SYNC that a later one has overtaken is refused whole."""
    hub, server = hub_server
    rx = pc_client(server, buses)
    burst = [(0x181, b"\x01"), (0x182, b"\x02\x03"), (0x2A0, bytes(range(8))), (0x183, b"")]
    sent: list[bool] = []

    def answer(msg: can.Message, k: int) -> None:
        if msg.arbitration_id == 0x80:
            sent.append(nodes.send_burst(burst, unless_sync_after=k))

    nodes = hub.attach("nodes", answer, inline=True)
    master = hub.attach("master")
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    assert master.send(sync)
    got = recv_n(rx, 1 + len(burst))
    assert [key(m) for m in got] == [key(sync)] + [(a, False, d) for a, d in burst]
    here = port_recv_n(master, len(burst))
    assert [(key(m), k) for m, k in here] == [((a, False, d), 1) for a, d in burst]
    # the hub's stamps: a microsecond apart after the SYNC's (within a float's step at today's
    # epoch, 2.4e-7 s), as answers sent one by one are; the wire text carries them to the
    # microsecond (python-can's float of it is within a quarter of one)
    t_sync = sync.timestamp  # (the hub stamps the frame it carries)
    steps = [m.timestamp - t_sync for m, _ in here]
    assert all(abs(d - 1e-6 * (i + 1)) < 0.3e-6 for i, d in enumerate(steps)), steps
    assert [round(m.timestamp * 1e6) for m in got[1:]] == [
        round(m.timestamp * 1e6) for m, _ in here
    ]
    assert sent == [True]
    # a burst for SYNC 1 once SYNC 2 is out: nothing of it is carried
    assert master.send(sync)
    assert recv_n(rx, 1 + len(burst))[0].arbitration_id == 0x80
    port_recv_n(master, len(burst))
    assert not nodes.send_burst(burst, unless_sync_after=1)
    assert rx.recv(QUIET_S) is None and master.recv(QUIET_S) is None
    st = hub.stats()["ports"]
    assert isinstance(st, dict)
    assert st["nodes"]["sent"] == 2 * len(burst) and st["nodes"]["dropped_by_window"] == len(burst)


def test_bad_frames_are_refused():
    hub = CanHub()
    try:
        p = hub.attach("p")
        with pytest.raises(ValueError):
            hub.attach("p")
        bad = [
            can.Message(arbitration_id=0x800, is_extended_id=False, data=b""),
            can.Message(arbitration_id=0x20000000, is_extended_id=True, data=b"", check=False),
            can.Message(arbitration_id=0x1, is_extended_id=False, data=bytes(12), is_fd=True),
            can.Message(arbitration_id=0x1, is_extended_id=False, data=bytes(9), check=False),
            can.Message(arbitration_id=0x1, is_extended_id=False, is_error_frame=True),
        ]
        for m in bad:
            with pytest.raises(can.CanOperationError):
                p.send(m)
        assert hub.frames == 0
        p.close()
        with pytest.raises(can.CanOperationError):
            p.send(can.Message(arbitration_id=0x1, is_extended_id=False, data=b""))
    finally:
        hub.close()


# -------------------------------------------------------------------------------------- canopen
def small_od() -> odm.ObjectDictionary:
    od = odm.ObjectDictionary()
    for index, name, access, default in [
        (0x1000, "Device type", "ro", 0x00000194),
        (0x1017, "Producer heartbeat time", "rw", 20),
        (0x2000, "Setting", "rw", 0),
    ]:
        v = odm.ODVariable(name, index)
        v.data_type = odm.UNSIGNED16 if index == 0x1017 else odm.UNSIGNED32
        v.access_type = access
        v.default = default
        od.add_object(v)
    return od


def test_canopen_remote_node_through_socketcand_talks_to_local_node(hub_server):
    hub, server = hub_server
    sim = canopen.Network(HubBus(hub, "sim"))
    sim.NOTIFIER_CYCLE = 0.1  # fast disconnect (NOTES.md: ~0.9 s otherwise)
    sim.connect()
    master = canopen.Network()
    master.NOTIFIER_CYCLE = 0.1
    master.connect(**server.python_can_kwargs())
    local = canopen.LocalNode(5, small_od())
    sim.add_node(local)
    remote = canopen.RemoteNode(5, small_od())
    master.add_node(remote)
    try:
        assert remote.sdo[0x1000].raw == 0x194
        remote.sdo[0x2000].raw = 0xDEADBEEF
        assert local.sdo[0x2000].raw == 0xDEADBEEF
        assert remote.sdo[0x2000].raw == 0xDEADBEEF
        # INITIALISING -> PRE-OPERATIONAL starts the node's 20 ms heartbeat (0x1017)
        local.nmt.state = "PRE-OPERATIONAL"
        assert remote.nmt.wait_for_heartbeat(timeout=DEADLINE_S) == "PRE-OPERATIONAL"
        remote.nmt.state = "OPERATIONAL"  # NMT start over socketcand
        end = time.monotonic() + DEADLINE_S
        state = ""
        while state != "OPERATIONAL" and time.monotonic() < end:
            state = remote.nmt.wait_for_heartbeat(
                timeout=DEADLINE_S
            )  # one old one may be in flight
        assert state == "OPERATIONAL" and local.nmt.state == "OPERATIONAL"
    finally:
        local.nmt.stop_heartbeat()
        master.disconnect()
        sim.disconnect()


# ------------------------------------------------------------------------------- the wire text
def read_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    sock.settimeout(DEADLINE_S)
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            break
        buf += chunk
    return buf


def expect(sock: socket.socket, text: str) -> None:
    assert read_exact(sock, len(text)).decode("ascii") == text


def stamp_text(t: float) -> str:
    sec, usec = divmod(round(t * 1e6), 1_000_000)
    return f"{sec}.{usec:06d}"


def test_exact_wire_text(hub_server):
    hub, server = hub_server
    inproc = hub.attach("inproc")
    with socket.create_connection(server.address, timeout=DEADLINE_S) as s:
        expect(s, "< hi >")
        s.sendall(b"< echo >")  # no bus open yet: socketcand does not echo here
        expect(s, "< error unknown command >")
        s.sendall(b"< open meha >")
        expect(s, "< ok >")
        s.sendall(b"< echo >")
        expect(s, "< echo >")
        s.sendall(b"< frobnicate 1 2 >")
        expect(s, "< error unknown command >")
        s.sendall(b"< rawmode >")
        expect(s, "< ok >")
        sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        ext = can.Message(
            arbitration_id=0x1ABCDEF, data=bytes([0x01, 0xAB, 0xFF]), is_extended_id=True
        )
        inproc.send(sync)
        inproc.send(ext)
        lines = (
            f"< frame 080 {stamp_text(sync.timestamp)}  >"
            f"< frame 01ABCDEF {stamp_text(ext.timestamp)} 01ABFF >"
        )
        expect(s, lines)
        # a client's frames: hex in any case, unpadded bytes, 8-digit id = extended; DLC 0
        s.sendall(b"< send 1aBcDeF0 3 1 a FF >< send 123 0 >")
        s.sendall(b"< send 123 2 1 >")  # malformed (LEN 2, one byte): ignored, no reply
        s.sendall(b"< send 800 0 >")  # an 11-bit id out of range: ignored
        s.sendall(b"<echo>")
        expect(s, "< echo >")  # nothing else came back: no own frames
        got = port_recv_n(inproc, 2)
        assert [key(m) for m, _ in got] == [
            (0x1ABCDEF0, True, b"\x01\x0a\xff"),
            (0x123, False, b""),
        ]
        assert inproc.recv(QUIET_S) is None
        s.sendall(b"< bcmmode >")
        expect(s, "< ok >")
        inproc.send(sync)  # BCM mode without subscriptions: not sent
        s.sendall(b"< echo >")
        expect(s, "< echo >")
    with socket.create_connection(server.address, timeout=DEADLINE_S) as s:
        expect(s, "< hi >")
        s.sendall(b"< open can0 >")
        expect(s, "< error could not open bus >")
        assert read_exact(s, 1) == b""  # and the connection is closed


# --------------------------------------------------------------------- disconnects and shutdown
def wait_until(cond, deadline_s: float = DEADLINE_S) -> bool:
    end = time.monotonic() + deadline_s
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def test_abrupt_disconnect_and_garbage_close_only_that_client(hub_server, buses):
    hub, server = hub_server
    a, b = pc_client(server, buses), pc_client(server, buses)
    inproc = hub.attach("inproc")
    for payload in (None, b"hello there\n"):
        s = socket.create_connection(server.address, timeout=DEADLINE_S)
        expect(s, "< hi >")
        s.sendall(b"< open meha >")
        expect(s, "< ok >")
        s.sendall(b"< rawmode >")
        expect(s, "< ok >")
        assert wait_until(lambda: server.client_count == 3)
        if payload is None:  # reset, not a clean close
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        else:
            s.sendall(payload)
            assert read_exact(s, 1) == b""  # the server hung up on it
        s.close()
        assert wait_until(lambda: server.client_count == 2)
        assert len(hub.stats()["ports"]) == 3  # a, b, inproc
        a.send(can.Message(arbitration_id=0x111, data=b"\x01", is_extended_id=False))
        # a's frame crosses TCP: wait until it is on the hub before inproc sends
        assert [key(m) for m, _ in port_recv_n(inproc, 1)] == [(0x111, False, b"\x01")]
        inproc.send(can.Message(arbitration_id=0x222, data=b"\x02", is_extended_id=False))
        assert [key(m) for m in recv_n(b, 2)] == [(0x111, False, b"\x01"), (0x222, False, b"\x02")]
        assert [key(m) for m in recv_n(a, 1)] == [(0x222, False, b"\x02")]


def test_close_stops_every_thread_promptly():
    before = set(threading.enumerate())
    hub = CanHub()
    server = SocketcandServer(hub)
    client = can.Bus(**server.python_can_kwargs())
    raw = socket.create_connection(server.address, timeout=DEADLINE_S)
    expect(raw, "< hi >")
    raw.sendall(b"< open meha >")
    expect(raw, "< ok >")
    hub.attach("callback", lambda m, k: None)
    hub.attach("queue")
    inproc = HubBus(hub)
    inproc.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))
    assert len(set(threading.enumerate()) - before) >= 5  # accept, 2 x (rx, tx), callback
    t0 = time.monotonic()
    server.close()
    hub.close()
    elapsed = time.monotonic() - t0
    # every thread wakes on a socket shutdown or a condition notify: milliseconds; a thread that
    # did not would hold close() for its full join bound (0.5 s each, 5 threads): 2 s tells the two
    # apart on a busy machine
    assert elapsed < 2.0
    assert wait_until(lambda: set(threading.enumerate()) <= before, 1.0), [
        t.name for t in set(threading.enumerate()) - before
    ]
    server.close()  # idempotent
    hub.close()
    with pytest.raises(OSError):
        socket.create_connection(server.address, timeout=0.5)
    with pytest.raises(can.CanOperationError):  # a bus whose hub is gone says so
        inproc.recv(None)
    inproc.shutdown()
    client.shutdown()
    raw.close()


def test_context_manager_and_kwargs():
    hub = CanHub(name="rig")
    with SocketcandServer(hub, bus_name="rig") as server:
        host, port = server.address
        assert host == "127.0.0.1" and port > 0
        assert server.python_can_kwargs() == {
            "interface": "socketcand",
            "channel": "rig",
            "host": "127.0.0.1",
            "port": port,
        }
        with HubBus(hub, "x") as bus:
            assert "rig" in bus.channel_info and "x" in bus.channel_info
    assert server.client_count == 0
    hub.close()


# ------------------------------------------------------------------------------------ throughput
def test_6000_frames_through_the_server_arrive_complete_and_in_order(hub_server, buses):
    hub, server = hub_server
    client = pc_client(server, buses)
    src = hub.attach("source")
    n = 6000
    for i in range(n):
        src.send(
            can.Message(
                arbitration_id=0x180 + (i % 8),
                is_extended_id=False,
                data=struct.pack("<IHBB", i, i & 0xFFFF, 0, 0),
            )
        )
    # no speed assertion, only loss and order: ~0.1 s measured; 10 s is reached only on failure
    got = recv_n(client, n, deadline_s=10.0)
    assert len(got) == n
    assert [struct.unpack_from("<I", m.data)[0] for m in got] == list(range(n))
    assert [m.arbitration_id for m in got] == [0x180 + (i % 8) for i in range(n)]
    assert client.recv(QUIET_S) is None


def test_a_bus_that_only_sends_queues_nothing():
    """The rig's SYNC bus only sends: its port must not hold the bus's frames (it held every one,
    ~110 MB a minute, found by the soak)."""
    from drivers.canopen.sim.hub import CanHub
    from drivers.canopen.sim.hub_bus import HubBus

    hub = CanHub()
    sender, listener, quiet = HubBus(hub, "a"), HubBus(hub, "b"), HubBus(hub, "sync", listen=False)
    try:
        for k in range(100):
            sender.send(
                can.Message(arbitration_id=0x181, data=bytes([k % 256]), is_extended_id=False)
            )
        quiet.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert quiet.port.queued == 0
        assert listener.port.queued == 101  # the others still see every frame
    finally:
        for b in (sender, listener, quiet):
            b.shutdown()


# ------------------------------------------------------------------------------ slow clients
def raw_client(server: SocketcandServer, rcvbuf: int | None = None) -> socket.socket:
    """A hand-made socketcand client in raw mode (each handshake line read on its own)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf is not None:  # before connect: the window it offers stays small
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(DEADLINE_S)
    s.connect(server.address)
    assert s.recv(64) == b"< hi >"
    s.sendall(b"< open meha >")
    assert s.recv(64) == b"< ok >"
    s.sendall(b"< rawmode >")
    assert s.recv(64) == b"< ok >"
    return s


def wire_stats(server: SocketcandServer, sock: socket.socket) -> dict:
    """The server's counters of the client on `sock`."""
    host, port = sock.getsockname()[:2]
    per_client = server.stats()["per_client"]
    assert isinstance(per_client, dict)
    return per_client[f"socketcand:{host}:{port}"]


def test_a_stalled_reader_has_its_frames_dropped_and_counted_the_others_get_every_one():
    """One client stops reading: its bounded queue fills and its frames are dropped (counted,
    for it alone); a normal client beside it gets every frame, in order."""
    hub = CanHub(name="meha")
    server = SocketcandServer(hub, bus_name="meha", client_queue_bytes=4096)
    sender = hub.attach("sender")
    stalled = raw_client(server, rcvbuf=4096)
    normal = raw_client(server)
    got = bytearray()
    lock = threading.Lock()

    def read() -> None:
        while True:
            try:
                chunk = normal.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            with lock:
                got.extend(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    time.sleep(2 * server.handshake_gap)  # both past the hold after their rawmode ack
    # 10,000 frames or more, ~0.5 MB of text: past what the kernel's socket buffers hold for
    # the stalled one (its send buffer autotuned up to a few MB on loopback: in one fresh-clone
    # CI run 10,000 were not enough, so it goes on, up to 100,000, until the stalled one drops);
    # in bursts of 50 (~2.5 kB, within the queue), each read by the normal one before the next
    bursts, per_burst = 0, 50
    try:
        for b in range(2000):
            if b >= 200 and wire_stats(server, stalled)["frames_dropped"] > 0:
                break
            bursts = b + 1
            for i in range(per_burst):
                n = b * per_burst + i
                sender.send(can.Message(arbitration_id=0x181, data=struct.pack("<Q", n)))
            end = time.monotonic() + DEADLINE_S
            while time.monotonic() < end:
                with lock:
                    if got.count(b"< frame ") >= (b + 1) * per_burst:
                        break
                time.sleep(0.001)
            else:
                break  # the normal reader is stuck: the check below says so
        total = bursts * per_burst
        with lock:
            lines = bytes(got).split(b">")[:-1]
        values = [int.from_bytes(bytes.fromhex(ln.split()[-1].decode()), "little") for ln in lines]
        assert values == list(range(total))  # every frame, in bus order, none twice
        ok, slow = wire_stats(server, normal), wire_stats(server, stalled)
        assert ok["frames_dropped"] == 0 and ok["frames_sent"] == total
        assert slow["frames_dropped"] > 0
        # each frame is sent to it, queued for it or dropped for it: nothing else
        # (frames, not bytes over a line's length: a frame's text varies with its timestamp)
        assert slow["frames_sent"] + slow["queued_frames"] + slow["frames_dropped"] == total, slow
        assert slow["queued_bytes_max"] <= 4096
        dropped = slow["frames_dropped"]
        stalled.close()
        end = time.monotonic() + DEADLINE_S
        while server.client_count > 1 and time.monotonic() < end:
            time.sleep(0.01)
        assert server.stats()["frames_dropped_for_closed_clients"] == dropped
    finally:
        stalled.close()
        normal.close()
        server.close()
        hub.close()


def test_a_send_job_whose_client_is_gone_leaves_nothing_due():
    """A BCM job ended by its port's detach (its client gone) must not leave its slot due: the
    hub would then hold every other sender's frames behind it for ever."""
    from drivers.canopen.sim.socketcand_client import _CyclicJob

    hub = CanHub(name="meha")
    a, b, c = hub.attach("a"), hub.attach("b"), hub.attach("c")
    try:
        job = _CyclicJob(a, can.Message(arbitration_id=0x80, data=b""), 0.001, "job")
        assert port_recv_n(c, 5)  # it runs
        a.close()  # its port detached: the job's next send fails and the thread ends
        job._thread.join(DEADLINE_S)
        assert not job._thread.is_alive()
        time.sleep(0.01)  # past any slot it had left due
        b.send(can.Message(arbitration_id=0x181, data=b"\x01"))
        end = time.monotonic() + DEADLINE_S
        seen = []
        while time.monotonic() < end and not any(m.arbitration_id == 0x181 for m in seen):
            got = c.recv(0.1)
            if got is not None:
                seen.append(got[0])
        assert any(m.arbitration_id == 0x181 for m in seen)  # carried, not held for ever
        job.stop()
    finally:
        hub.close()


def test_a_frame_held_behind_a_late_timed_sender_goes_out_once_its_slots_are_carried():
    """A timed sender (the SYNC job) that stays behind must not hold another sender's frame
    for as long as it is late: the frame goes out once the slots from before it are carried
    (on a bus the SYNC wins arbitration, then the heartbeat goes), not only once the timed
    sender has caught up with the present."""
    hub = CanHub(name="meha")
    b, c = hub.attach("b"), hub.attach("c")
    try:
        t0 = time.time()
        hub._set_due(1, t0 - 1.0)  # a timed sender 1 s late
        b.send(can.Message(arbitration_id=0x711, data=b"\x05"))  # a heartbeat: held behind it
        assert c.recv(QUIET_S) is None and hub.held_frames == 1
        hub._set_due(1, t0 - 0.5)  # still behind, on slots from before the heartbeat
        assert c.recv(QUIET_S) is None
        time.sleep(0.01)
        hub._set_due(1, time.time() - 0.005)  # past the heartbeat's time, still 5 ms late
        got = c.recv(DEADLINE_S)
        assert got is not None and got[0].arbitration_id == 0x711
        hub._set_due(1, None)
    finally:
        hub.close()


def test_a_fast_send_job_carries_its_slots_in_batches_each_with_its_slots_stamp():
    """A BCM job faster than the server's batch (the rig's 1 kHz SYNC) wakes once per batch and
    carries the slots passed since back to back: each frame still with its own slot's stamp,
    slot after slot, none carried before its slot."""
    from drivers.canopen.sim.socketcand_client import _CyclicJob

    hub = CanHub(name="meha")
    carried: list[tuple[float, float]] = []  # (bus stamp, wall time it was carried)
    a = hub.attach("a")
    hub.attach("c", lambda m, _: carried.append((m.timestamp, time.time())), inline=True)
    T = 0.001
    try:
        job = _CyclicJob(a, can.Message(arbitration_id=0x80, data=b""), T, "job", batch_s=0.04)
        end = time.monotonic() + DEADLINE_S
        while len(carried) < 150 and time.monotonic() < end:
            time.sleep(0.01)
        job.stop()
    finally:
        hub.close()
    got = carried[:150]
    assert len(got) == 150
    stamps = [s for s, _ in got]
    # slot after slot: wall0 + k T, to the rounding of a double near 1.7e9 s (~0.3 us)
    assert all(abs((b - a_) - T) < 2e-6 for a_, b in zip(stamps, stamps[1:])), stamps[:5]
    assert all(at >= s - 1e-6 for s, at in got)  # never before its slot (1 us: the rounding)
    # carried in batches: frames carried within 0.3 ms of the one before (one slot apart would
    # be 1 ms) form a group; one wake-up per slot makes groups of one
    groups, n = [], 1
    for (_, t0), (_, t1) in zip(got, got[1:]):
        if t1 - t0 < 3e-4:
            n += 1
        else:
            groups.append(n)
            n = 1
    groups.append(n)
    assert sorted(groups)[len(groups) // 2] >= 10, groups
