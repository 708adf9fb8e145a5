"""The CAN master's per-frame cost, in process, no bus. Prints one JSON object.

    python benchmarks/master_frames.py [--frames 20000] [--repeats 7]

A CanMaster with one stub sensor (an INT16 TPDO decoded by one struct.unpack_from and a scale,
as the products' decode does) is handed SYNC and TPDO frames through canopen's own dispatch
(``Network.notify``, what canopen's receive thread calls for every frame), alternately, as on
the bus. Reported: microseconds per SYNC + TPDO pair and per TPDO alone (the minimum over the
repeats, and the median), the frames' samples delivered by read_blocks (all of them, valid), and
the load (os.getloadavg()) at the start and the end. Only public names and the master's
subscriptions are used, so the same script measures any version of drivers/canopen/master.py
(issue 30: the receive path moved from a mixin into a part; its TPDO callback must not cost more).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import time

import can
import canopen


class _Sensor:
    """What CanMaster reads of a SyncSensor, with a decode like the products' (one unpack, a scale)."""

    KIND = "stub sensor"
    name, node_id, channels = "p_x", 0x11, (("p_x", "Pa"),)
    payload_bytes, stuck_limit, cob_id, heartbeat_ms = 2, None, 0x191, 100

    def __init__(self, network: canopen.Network) -> None:
        self.node = canopen.RemoteNode(self.node_id, canopen.ObjectDictionary())
        network.add_node(self.node)
        self._unpack = struct.Struct("<h").unpack_from

    def decode(self, data: bytes) -> tuple[float, ...]:
        return (self._unpack(data)[0] * 0.5 + 0.0,)

    def reported(self, data: bytes) -> tuple[float, ...]:
        return self.decode(data)


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    from drivers.canopen.master import CanMaster
    from drivers.core.clock import WallClock

    load0 = os.getloadavg()
    net = canopen.Network()
    sync_bus = can.Bus(interface="virtual", channel="master_frames_bench")
    sensor = _Sensor(net)
    master = CanMaster(net, WallClock(), [sensor], sync_bus=sync_bus, grace_s=0.0)  # type: ignore[list-item]
    master.subscribe()
    master._subscribe_pdos()
    frames = [struct.pack("<h", (k * 7) % 30000) for k in range(a.frames)]
    pair_us, tpdo_us, delivered, valid = [], [], 0, 0
    notify, perf = net.notify, time.perf_counter
    for _ in range(a.repeats):
        t_tpdo = 0.0
        t0 = perf()
        for data in frames:
            ts = time.time()
            notify(0x80, b"", ts)
            t1 = perf()
            notify(0x191, data, ts + 1e-4)
            t_tpdo += perf() - t1
        total = perf() - t0
        (block,) = master.read_blocks()
        delivered += len(block.value)
        valid += int(block.valid.sum())
        pair_us.append(total / a.frames * 1e6)
        tpdo_us.append(t_tpdo / a.frames * 1e6)
    sync_bus.shutdown()
    print(
        json.dumps(
            {
                "frames_per_repeat": a.frames,
                "repeats": a.repeats,
                "pair_us_min": round(min(pair_us), 3),
                "pair_us_median": round(statistics.median(pair_us), 3),
                "tpdo_us_min": round(min(tpdo_us), 3),
                "tpdo_us_median": round(statistics.median(tpdo_us), 3),
                "samples_delivered": delivered,
                "samples_valid": valid,
                "samples_expected": a.frames * a.repeats,
                "load_start": [round(x, 2) for x in load0],
                "load_end": [round(x, 2) for x in os.getloadavg()],
            }
        )
    )


if __name__ == "__main__":
    main()
