"""The two-process CAN bus (drivers/canpipe.py) and the SYNC log in shared memory."""
import multiprocessing as mp
import threading
import time

import can
import numpy as np
import pytest

from drivers.canbus import SyncLog
from drivers.canpipe import PipeBus, pack, unpack


@pytest.mark.parametrize("msg", [
    can.Message(arbitration_id=0x80, data=b"\x07", is_extended_id=False),
    can.Message(arbitration_id=0x191, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE12, data=b"\x01\x02", is_extended_id=True),
    can.Message(arbitration_id=0x711, is_remote_frame=True, dlc=1, is_extended_id=False),
    can.Message(arbitration_id=0x701, data=b"", is_extended_id=False),
])
def test_frame_round_trip_keeps_id_flags_and_data(msg):
    raw = pack(msg)
    assert len(raw) == 16                                  # SocketCAN's struct can_frame
    back = unpack(raw, 123.5, "x")
    assert back.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)
    assert back.timestamp == 123.5


def test_fd_and_long_frames_are_refused():
    with pytest.raises(can.CanOperationError):
        pack(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))


def _pair(tmp_path):
    path = str(tmp_path / "can.sock")
    server = PipeBus.listen(path)
    client = PipeBus(path)
    server.accept(timeout_s=2)
    return server, client


def test_frames_cross_in_order_both_ways_with_receive_timestamps(tmp_path):
    a, b = _pair(tmp_path)
    try:
        t0 = time.time()

        def burst():                  # a third of a second of the rig's traffic, sent at once
            for k in range(2000):     # (a thread: where the kernel caps the buffer, send waits)
                a.send(can.Message(arbitration_id=0x180 + (k % 5), data=k.to_bytes(2, "little"),
                                   is_extended_id=False))
        th = threading.Thread(target=burst)
        th.start()
        got = [b.recv(2.0) for _ in range(2000)]
        th.join(5)
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(2000))
        assert all(t0 - 5 < m.timestamp <= time.time() for m in got)
        b.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        assert a.recv(1.0).arbitration_id == 0x80
        assert a.recv(0.05) is None                        # nothing echoed back to its sender
    finally:
        a.shutdown()
        b.shutdown()


def test_other_end_gone_is_a_silent_bus_not_an_error(tmp_path):
    a, b = _pair(tmp_path)
    b.shutdown()
    t0 = time.monotonic()
    assert a.recv(0.2) is None                             # no frames, no exception
    assert time.monotonic() - t0 < 1.0
    a.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))   # goes nowhere
    a.shutdown()


def test_connecting_to_nobody_says_where():
    with pytest.raises(can.CanInitializationError, match="nobody listens on /nonexistent/x.sock"):
        PipeBus("/nonexistent/x.sock", connect_timeout_s=0.1)


def _echo_child(path, handle, q):
    log = SyncLog.attach(handle)
    bus = PipeBus(path)
    while True:
        m = bus.recv(5.0)
        if m is None or m.arbitration_id == 0x7FF:
            break
        k = log.k_of_counter(m.data[0])
        with log.lock:                                     # the simulated nodes' check + reply
            bus.send(can.Message(arbitration_id=0x190, data=int(k).to_bytes(4, "little"),
                                 is_extended_id=False))
    q.put(float(log.time_of(log.latest)))
    log.release()
    bus.shutdown()


def test_another_process_reads_the_sync_log_and_answers_on_the_pipe_bus(tmp_path):
    ctx = mp.get_context("spawn")
    log = SyncLog.shared(ctx)
    path = str(tmp_path / "can.sock")
    server = PipeBus.listen(path)
    q = ctx.Queue()
    p = ctx.Process(target=_echo_child, args=(path, log.handle(), q))
    p.start()
    try:
        server.accept(timeout_s=60)
        for k in range(300):
            with log.lock:
                log.record(k, 0.001 * k, time.time())
                server.send(can.Message(arbitration_id=0x80, data=bytes([log.counter(k)]),
                                        is_extended_id=False))
            reply = server.recv(5.0)
            # the child mapped the counter byte back to k through the shared log
            assert int.from_bytes(reply.data, "little") == k
        server.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        assert q.get(timeout=10) == pytest.approx(0.299)
        p.join(10)
        assert p.exitcode == 0
    finally:
        if p.is_alive():
            p.kill()
        server.shutdown()
        log.release(unlink=True)
    assert log.latest == 299 and np.isclose(log.time_of(299), 0.299)   # readable after release
