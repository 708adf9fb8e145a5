"""The simulated CAN wire under a rig-like load. Prints one JSON object.

    python benchmarks/canhub.py [--seconds 5] [--rate 1000] [--replies 6]

One python-can socketcand client sends SYNC (COB-ID 0x80, no data) at ``--rate`` Hz for
``--seconds`` s (absolute deadlines, host clock); an in-process hub port answers each SYNC from
its delivery callback with ``--replies`` frames (8 bytes, ``unless_sync_after`` the SYNC's
count, as a sensor's TPDO); a second socketcand client receives everything. All in this one
process (hub, server, both clients, the responder), so the CPU figure covers all of it.

Reported: frames lost (SYNCs sent plus replies the hub accepted, minus what the receiver got),
replies refused by the SYNC window, SYNC-to-last-reply latency per SYNC in ms — on the receiving
client's timestamps (the hub stamps carried in ``< frame >``) and on its arrival time
(``time.time()`` when ``recv`` returned, minus the SYNC's hub stamp) — as median / p99 / max,
the sender's lateness, the receiver port's deepest queue, and CPU seconds of this process per
wall second (``time.process_time``).
"""

from __future__ import annotations

import argparse
import json
import logging
import struct
import threading
import time

import can
import numpy as np

from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.socketcand import SocketcandServer

REPLY = struct.Struct("<IB3x")  # SYNC count, reply index, pad to 8 bytes


def pct(a: list[float]) -> dict[str, float | None]:
    """median / p99 / max of ``a`` (ms), rounded to µs."""
    if not a:
        return {"median": None, "p99": None, "max": None}
    x = np.asarray(a)
    return {
        "median": round(float(np.median(x)), 3),
        "p99": round(float(np.percentile(x, 99)), 3),
        "max": round(float(x.max()), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=1000.0, help="SYNC rate (Hz)")
    ap.add_argument("--replies", type=int, default=6, help="reply frames per SYNC")
    a = ap.parse_args()
    # python-can's socketcand client logs a warning each time one of its recv(1024) reads ends
    # inside a "< frame >" element (it keeps the part and waits for the rest): harmless, and
    # frequent once the receiver reads behind
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)

    hub = CanHub()
    server = SocketcandServer(hub)
    accepted = [0]
    refused = [0]

    def answer(msg: can.Message, k: int) -> None:
        if msg.arbitration_id != 0x80 or msg.is_extended_id:
            return
        for j in range(a.replies):
            ok = responder.send(
                can.Message(arbitration_id=0x181 + j, is_extended_id=False, data=REPLY.pack(k, j)),
                unless_sync_after=k,
            )
            if ok:
                accepted[0] += 1
            else:
                refused[0] += 1

    responder = hub.attach("responder", answer)
    sender = can.Bus(**server.python_can_kwargs())
    receiver = can.Bus(**server.python_can_kwargs())
    n_sync = round(a.seconds * a.rate)
    # what the receiver got, in preallocated arrays: a growing list of tuples would make the
    # garbage collector's full passes (~16 ms stalls here) part of the figures
    cap = n_sync * (a.replies + 1) + 1000
    rx_arrival, rx_stamp = np.zeros(cap), np.zeros(cap)  # time.time() at recv, hub stamp (s)
    rx_k = np.zeros(cap, dtype=np.int64)  # SYNC count a reply answers; 0: SYNC
    n_rx = [0]
    stop = threading.Event()

    def receive() -> None:
        while not stop.is_set():
            m = receiver.recv(0.05)
            if m is None:
                continue
            i = n_rx[0]
            if i < cap:
                rx_arrival[i], rx_stamp[i] = time.time(), m.timestamp
                rx_k[i] = 0 if m.arbitration_id == 0x80 else REPLY.unpack(m.data)[0]
            n_rx[0] = i + 1

    rt = threading.Thread(target=receive, name="bench-receiver", daemon=True)
    rt.start()
    time.sleep(2 * server.handshake_gap)  # both clients past the server's post-handshake hold
    period = 1.0 / a.rate
    late: list[float] = []
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    start = wall0 + 0.01
    for i in range(n_sync):
        due = start + i * period
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        late.append((time.perf_counter() - due) * 1e3)
        sender.send(sync)
    # drain: until everything expected is in, or nothing arrived for 0.5 s
    last_n, quiet_since = -1, time.perf_counter()
    while n_rx[0] < n_sync + accepted[0] and time.perf_counter() - quiet_since < 0.5:
        if n_rx[0] != last_n:
            last_n, quiet_since = n_rx[0], time.perf_counter()
        time.sleep(0.01)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    stats = hub.stats()
    stop.set()
    rt.join()
    sender.shutdown()
    receiver.shutdown()
    server.close()
    hub.close()

    n = min(n_rx[0], cap)
    arrival, stamp, k_of = rx_arrival[:n], rx_stamp[:n], rx_k[:n]
    is_sync = k_of == 0
    stamps = stamp[is_sync]  # the receiver's k-th SYNC is SYNC k
    # SYNCs closer than half a period to the previous one (a late sender catching up): the
    # replies to the first of such a pair are refused once the second is on the hub
    bunched = int(np.count_nonzero(np.diff(stamps) < 0.5 * period)) if len(stamps) > 1 else 0
    ks = k_of[~is_sync]
    n_rep = np.bincount(ks, minlength=len(stamps) + 1)[1 : len(stamps) + 1]
    last_arr = np.zeros(len(stamps) + 1)
    last_ts = np.zeros(len(stamps) + 1)
    np.maximum.at(last_arr, ks, arrival[~is_sync])
    np.maximum.at(last_ts, ks, stamp[~is_sync])
    full = n_rep == a.replies
    lat_stamp = list((last_ts[1:][full] - stamps[full]) * 1e3)
    lat_arrival = list((last_arr[1:][full] - stamps[full]) * 1e3)
    incomplete = int(np.count_nonzero(~full))
    ports = stats["ports"]
    assert isinstance(ports, dict)
    rx_port = next(v for name, v in ports.items() if name != "responder" and v["sent"] == 0)
    print(
        json.dumps(
            {
                "seconds": a.seconds,
                "sync_hz": a.rate,
                "replies_per_sync": a.replies,
                "syncs_sent": n_sync,
                "replies_accepted": accepted[0],
                "replies_refused_by_window": refused[0],
                "frames_expected": n_sync + accepted[0],
                "frames_received": n_rx[0],
                "frames_lost": n_sync + accepted[0] - n_rx[0],
                "syncs_with_missing_replies": incomplete,
                "syncs_under_half_period_after_previous": bunched,
                "sync_to_last_reply_ms_hub_stamps": pct(lat_stamp),
                "sync_to_last_reply_ms_arrival": pct(lat_arrival),
                "sync_send_late_ms": pct(late),
                "receiver_queue_max_frames": rx_port["queued_max"],
                "cpu_s_per_wall_s": round(cpu / wall, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
