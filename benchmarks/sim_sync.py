"""The simulated bench's CPU per SYNC. Prints one JSON object.

    python benchmarks/sim_sync.py [--seconds 4] [--rate 1000] [--batch-s 0.005] [--profile N]

Builds the built-in simulated rig's far side in this process (plant in real time, the CAN
nodes, the flow meter and the serial instruments on their pseudo-terminals), joins its bus with
a wire port (the queue a socketcand client's writer thread sends from), configures and starts
every node as the rig's commissioning does (its TPDO on every SYNC; NMT start) and sends SYNC at ``--rate`` Hz as the socketcand server's cyclic job does (each
carried with its slot's stamp from one thread; with ``--batch-s`` (default the server's
``job_batch_s``, 5 ms) it wakes once per batch and sends the slots passed since back to back, as
the server's job does; ``--batch-s 0``: one wake-up per slot). The drive is on (225 Hz, 6 Vpp, 3 V bias on
the plant), so the plant's compute-ahead thread does its real work.

Reported: SYNCs sent, frames carried per SYNC (the nodes' TPDOs), the CPU microseconds per
SYNC of the sending thread (it runs the nodes' answers inline: plant sample, TPDO packing, the
hub's carrying and the socketcand text), of the plant's thread and of the whole process
(``time.process_time``) per wall second, and the load; the sending thread's also as the median
and the best of its windows of 200 SYNCs (less of the machine's other load in them), and the
CPU per slot of the same paced loop sending nothing (its sleeps: part of every figure).
``--profile N``: the N functions of the sending thread's largest own time (cProfile) instead
of nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import threading
import time

WINDOW = 200  # SYNCs per window of the sending thread's CPU


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--profile", type=int, default=0)
    ap.add_argument("--batch-s", type=float, default=None, help="slots per wake-up (s of them)")
    a = ap.parse_args()
    import can

    from drivers.bench.rigfile import load_rig
    from drivers.canopen.sim.socketcand_client import TX_COALESCE_S
    from drivers.bench.simulated import build
    from drivers.core.clock import WallClock

    config, _, _ = load_rig(None)
    clock = WallClock()
    with contextlib.ExitStack() as stack:
        sim = build(config, clock, stack)
        hub = sim.hub
        wire = hub.attach_wire("client", 1 << 24)  # the rig's raw-mode connection
        master = hub.attach_wire("bcm", 1 << 24)  # its BCM-mode one, which sends the SYNC
        master._set_listening(False)  # (BCM mode: no frames to it)
        nodes = sim.instruments["can"]
        for node in nodes.nodes:  # what the rig's commissioning does: every SYNC, no event timer
            for p in node.tpdos:
                if p.valid and p.map_count:
                    node.set_value(p.comm_index, 2, 1)
                    node.set_value(p.comm_index, 5, 0)
        master.send(can.Message(arbitration_id=0, data=bytes((1, 0)), is_extended_id=False))
        sim.plant.start()
        sim.plant.set_amplifier(enabled=True, gain=1.0)
        sim.plant.set_generator(frequency_hz=225.0, vpp_v=6.0, offset_v=3.0, output_on=True)
        time.sleep(0.5)  # the plant's first chunks
        wire.take_lines(0)
        sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        plant_tid = next(t.native_id for t in threading.enumerate() if t.name == "plant")
        T = 1.0 / a.rate
        batch_s = TX_COALESCE_S if a.batch_s is None else a.batch_s
        per_wake = max(1, int(batch_s / T + 1e-9))  # slots per wake-up (as _CyclicJob)
        prof = None
        if a.profile:
            import cProfile

            prof = cProfile.Profile(time.thread_time)  # CPU, not wall (a loaded machine)
        pacing_us = 1e6 * _pacing_only_s(T, min(a.seconds, 1.0) * a.rate, per_wake)
        frames = hub.frames
        cpu0, th0, pl0 = time.process_time(), time.thread_time(), _tid_cpu_s(plant_tid)
        mono0, wall0 = time.monotonic(), time.time()
        n = int(a.seconds * a.rate)
        windows: list[float] = []  # the sending thread's CPU [s] per WINDOW SYNCs
        th_w = th0
        for k in range(n):
            delay = mono0 + (k + per_wake - 1) * T - time.monotonic()
            if k % per_wake == 0 and delay > 0:  # the batch's last slot (k itself: one a wake)
                time.sleep(delay)
            if prof is not None:
                prof.enable()
            master.send(sync, at=wall0 + k * T)
            if prof is not None:
                prof.disable()
            if k % 20 == 0:
                wire.take_lines(0)  # (the writer thread's part, not measured)
            if (k + 1) % WINDOW == 0:
                th_k = time.thread_time()
                windows.append(th_k - th_w)
                th_w = time.thread_time()  # (the reading itself not counted)
        wall = time.monotonic() - mono0
        th = time.thread_time() - th0
        cpu = time.process_time() - cpu0
        pl = _tid_cpu_s(plant_tid) - pl0
        carried = hub.frames - frames
    out = {
        "syncs": n,
        "frames_per_sync": (carried - n) / n,
        "sync_thread_cpu_us_per_sync": 1e6 * th / n,
        # per window of WINDOW SYNCs: on a loaded machine the mean carries other processes'
        # cache and frequency effects; the median and best window show the path's own cost
        "sync_thread_cpu_us_per_sync_median_window": 1e6 * statistics.median(windows) / WINDOW,
        "sync_thread_cpu_us_per_sync_best_window": 1e6 * min(windows) / WINDOW,
        # the same loop with no SYNC sent: the sleeps' own CPU, in every figure above (a floor
        # no simulated node can lower)
        "pacing_only_cpu_us_per_slot": pacing_us,
        "slots_per_wake": per_wake,
        "plant_thread_cpu_share": pl / wall,
        "process_cpu_share": cpu / wall,
        "wall_s": wall,
        "load": os.getloadavg(),
    }
    if prof is not None:
        import pstats

        st = pstats.Stats(prof)
        rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[: a.profile]  # type: ignore[attr-defined]
        out["profile_own_us_per_sync"] = {
            f"{f[0].rsplit('/', 2)[-1]}:{f[2]}": round(1e6 * v[2] / n, 2) for f, v in rows
        }
    print(json.dumps(out, indent=1))


def _pacing_only_s(period_s: float, slots: float, per_wake: int = 1) -> float:
    """The sending loop's CPU [s] per slot with nothing sent: its sleeps and clock readings."""
    n = int(slots)
    mono0, th0 = time.monotonic(), time.thread_time()
    for k in range(n):
        delay = mono0 + (k + per_wake - 1) * period_s - time.monotonic()
        if k % per_wake == 0 and delay > 0:
            time.sleep(delay)
    return (time.thread_time() - th0) / n


def _tid_cpu_s(tid: int) -> float:
    with open(f"/proc/self/task/{tid}/stat") as f:
        s = f.read().rsplit(")", 1)[1].split()
    return (int(s[11]) + int(s[12])) / os.sysconf("SC_CLK_TCK")


if __name__ == "__main__":
    main()
