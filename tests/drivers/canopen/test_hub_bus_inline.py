"""The simulated bus's inline end (drivers/canopen/sim/hub_bus.py, ``HubBus(inline=True)``): frames
handed to canopen's ``Network.notify`` in the thread that carried them, a SYNC before the inline
nodes' answers to it, the frames before ``deliver_to`` kept; the master on it on a virtual clock."""

from __future__ import annotations

import threading

import can
import numpy as np

from drivers.canopen.network import open_network
from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_bus import HubBus
from drivers.core.clock import VirtualClock

from tests.drivers.canopen.test_master_on_hub import Bench, check_values


def _msg(arb: int, data: bytes = b"", remote: bool = False) -> can.Message:
    return can.Message(
        arbitration_id=arb, data=data, is_extended_id=False, is_remote_frame=remote, dlc=len(data)
    )


def test_inline_bus_hands_frames_in_the_senders_thread_and_keeps_the_early_ones():
    hub = CanHub()
    bus = HubBus(hub, "master", inline=True)
    other = HubBus(hub, "node")
    got: list[tuple[int, bytes, int]] = []
    try:
        assert bus.port._thread is None  # no delivery thread
        other.send(_msg(0x701, b"\x05"))  # before deliver_to: kept
        other.send(_msg(0x181, b"\x01\x02"))
        bus.deliver_to(lambda i, d, ts: got.append((i, bytes(d), threading.get_ident())))
        assert [g[:2] for g in got] == [(0x701, b"\x05"), (0x181, b"\x01\x02")]
        other.send(_msg(0x182, b"\x03"))
        other.send(_msg(0x183, remote=True))  # no remote frames (canopen's MessageListener)
        assert got[-1] == (0x182, b"\x03", threading.get_ident())  # at once, in this thread
        assert len(got) == 3
        kinds: list[type] = []
        bus._notify = lambda i, d, ts: kinds.append(type(d))
        other.port.send_burst([(0x184, b"\x01"), (0x185, b"")])  # (a node's answers)
        other.send(_msg(0x186, b"\x02"))
        assert kinds == [bytearray] * 3  # data as python-can's Message gives it
        assert bus.recv(0.01) is None  # nothing comes through recv
    finally:
        bus.shutdown()
        other.shutdown()
        hub.close()


def test_inline_bus_sees_a_sync_before_the_inline_answers_to_it():
    hub = CanHub()

    def answer(msg: can.Message, count: int) -> None:  # a node answering inline, as a CAN node
        if msg.arbitration_id == 0x80:
            port.send(_msg(0x181, bytes([count])))

    port = hub.attach("node", answer, inline=True)  # attached before the master's bus
    bus = HubBus(hub, "master", inline=True)
    sync = HubBus(hub, "sync", listen=False)
    got: list[tuple[int, bytes]] = []
    bus.deliver_to(lambda i, d, ts: got.append((i, bytes(d))))
    try:
        sync.send(_msg(0x80))
        sync.send(_msg(0x80))
        # each SYNC first, then the answer it caused (an answer before its SYNC would count
        # for the SYNC before: the master's sample k would be taken for k - 1)
        assert got == [(0x80, b""), (0x181, b"\x01"), (0x80, b""), (0x181, b"\x02")]
    finally:
        bus.shutdown()
        port.close()
        sync.shutdown()
        hub.close()


def test_inline_bus_applies_its_filters():
    hub = CanHub()
    bus = HubBus(hub, "master", inline=True, can_filters=[{"can_id": 0x80, "can_mask": 0x7FF}])
    other = HubBus(hub, "node")
    got: list[int] = []
    bus.deliver_to(lambda i, d, ts: got.append(i))
    try:
        for arb in (0x181, 0x80, 0x701):
            other.send(_msg(arb))
        assert got == [0x80]
    finally:
        bus.shutdown()
        other.shutdown()
        hub.close()


def test_open_network_on_an_inline_bus_starts_no_notifier():
    hub = CanHub()
    bus = HubBus(hub, "master", inline=True)
    other = HubBus(hub, "node")
    net = open_network(bus=bus)
    try:
        assert net.notifier is None
        seen: list[bytes] = []
        net.subscribe(0x181, lambda i, d, ts: seen.append(bytes(d)))
        other.send(_msg(0x181, b"\x2a"))
        assert seen == [b"\x2a"]
    finally:
        net.disconnect()
        other.shutdown()
        hub.close()


def test_master_on_an_inline_bus_on_a_virtual_clock_every_sample_at_its_sync():
    hub = CanHub()
    b = Bench(VirtualClock(), hub=hub, master_bus=HubBus(hub, "master", inline=True))
    try:
        m = b.master
        m.connect()
        m.start()
        blocks = b.collect(0.6)
        m.check()
        assert set(blocks) == {"p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil", "u_coil"}
        for blk in blocks.values():
            assert len(blk) > 100
            # the SYNC grid of the virtual clock: one sample per ms (1e-9 s: the stamps' sums)
            np.testing.assert_allclose(np.diff(blk.t_s), 1e-3, atol=1e-9)
        check_values(blocks)
        st = m.stats()
        assert all(n["missing"] == 0 and n["bad_frames"] == 0 for n in st["nodes"].values())
        assert st["sync"]["reply_timeouts"] == 0
        assert b.net.notifier is None
    finally:
        b.close()


def test_the_simulated_bench_on_a_virtual_clock_gives_the_master_an_inline_bus():
    import contextlib

    from drivers.bench.rigfile import load_rig
    from drivers.bench.simulated import build
    from drivers.core.clock import WallClock

    config = load_rig(None)[0]
    for clock, inline in ((VirtualClock(), True), (WallClock(), False)):
        with contextlib.ExitStack() as stack:
            sim = build(config, clock, stack)
            master, sync = sim.bus("rig master"), sim.bus("rig SYNC", listen=False)
            try:
                assert (master.inline, sync.inline) == (inline, False)
            finally:
                master.shutdown()
                sync.shutdown()
