"""The saved rerun stream's size and its process's CPU, at the default rate and at full rate, in one
run. Prints one JSON object.

    python benchmarks/stream_size.py [--protocol smoke.yaml] [--rate 25] [--modes fast,wall]

For each mode (fast: the simulated rig's virtual clock as fast as the plant computes, what
`rig run --fast` does; wall: real time, the benchmarks' mode) the protocol runs once on the
simulated rig with the twin, and the run's live stream goes to two rerun stream processes side
by side: one at `--rate` (the min/max envelope, `rig run`'s default) and one at full rate
(`--rerun-rate full`, every sample), so both see the very same data. Reported per stream: the
.rrd's bytes, kB per second of rig time (the bytes over the session's span, first step's start
to last step's end), the same net of what any saved stream of this rig starts with (the
recording's name, the layout and the series' styles: an .rrd of the same stream given no data,
`fixed_kB`), the points sent, and the stream process's CPU: seconds in all (its rerun import
included), from its sink being open to its close (the import excluded), that per second of rig
time (a real-time run's share of a core) and per second of wall time (the two processes share
the machine, and its load, said as `loadavg`).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any


def _proc_cpu_s(pid: int) -> float:
    try:
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


class Tee:
    """Two rerun streams fed the same calls (Live's stream)."""

    def __init__(self, named: dict[str, Any]) -> None:
        self.named = named
        self.cpu_ready: dict[str, float] = {}
        self.t_ready = 0.0
        self.stats: dict[str, Any] = {}
        self.t_closed = 0.0

    enabled = True

    @property
    def answered(self) -> bool:
        return all(s.answered for s in self.named.values())

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        # both imports over before the run measures (on a loaded machine they take > 5 s)
        ok = all([s.wait_ready(max(timeout_s, 60.0)) for s in self.named.values()])
        if ok and not self.cpu_ready:  # both sinks open: the imports are over
            self.t_ready = time.perf_counter()
            self.cpu_ready = {k: _proc_cpu_s(s.pid) for k, s in self.named.items()}
        return ok

    def __getattr__(self, name: str) -> Any:  # log_step, log_event, ...: to both
        def both(*a: Any, **kw: Any) -> None:
            for s in self.named.values():
                getattr(s, name)(*a, **kw)

        return both

    calls = blocks = 0

    def log_blocks(self, kind: str, blocks: Any) -> None:
        blocks = list(blocks)
        self.calls += 1
        self.blocks += len(blocks)
        for s in self.named.values():
            s.log_blocks(kind, blocks)

    def close(self, timeout: float | None = None) -> Any:
        self.stats = {k: s.close(timeout) for k, s in self.named.items()}
        self.t_closed = time.perf_counter()
        return next(iter(self.stats.values()))


def _fixed_bytes(channels: dict[str, str], name: str, out: Path) -> int:
    """An .rrd of the same stream given no data: what every saved stream of this rig starts with."""
    from rig.live.stream import Stream

    p = out / "empty.rrd"
    s = Stream("save", path=p, channels=channels, recording_name=name)
    s.log_blocks("measured", [])
    st = s.close()
    assert st.errors == 0, st
    return p.stat().st_size


def _rig_span_s(rrd: Path) -> float:
    """Rig seconds from the first measured sample the stream got to its last (the full-rate
    .rrd's /measured series)."""
    import numpy as np
    import rerun as rr

    t0, t1 = np.inf, -np.inf
    for ch in rr.chunk.RrdReader(str(rrd)).stream():
        if ch.is_static or not ch.entity_path.startswith("/measured/") or not ch.num_rows:
            continue
        t = ch.to_record_batch().column("rig_time").cast("int64").to_numpy(zero_copy_only=False)
        t0, t1 = min(t0, float(t.min())), max(t1, float(t.max()))
    return (t1 - t0) / 1e9


def run_once(protocol: str, rate_hz: float, mode: str) -> dict[str, Any]:
    from drivers.bench.rig import Rig
    from rig.live.residuals import make_live
    from rig.live.stream_process import StreamProcess
    from rig.live.stream_sink import rrd_parts, rrd_path_for
    from rig.protocol.load import load
    from rig.run.runner import Runner

    plan = load(protocol)
    live = make_live(plan, rerun="off")
    out = Path(tempfile.mkdtemp(prefix="stream-size-"))
    tee: dict[str, Tee] = {}

    def on_session(h5_path: Path) -> None:  # the two streams, where Live would open its one
        kw = dict(channels=dict(live.all_channels), recording_name=plan.name)
        base = rrd_path_for(h5_path)
        tee["t"] = live.stream = Tee(
            {
                "default": StreamProcess("save", path=base, rate_hz=rate_hz, **kw),
                "full": StreamProcess("save", path=base.with_suffix(".full.rrd"), **kw),
            }
        )

    live.on_session = on_session  # type: ignore[method-assign]
    rig = Rig.open(fast=mode == "fast", paced=mode == "paced")
    runner = Runner(plan, rig, out_dir=out, live=live, progress=False, echo=lambda s: None)
    outcome = runner.run()
    t = tee["t"]
    span = _rig_span_s(Path(t.stats["full"].target))
    fixed = _fixed_bytes(dict(live.all_channels), plan.name, out)
    res: dict[str, Any] = {
        "status": outcome.status,
        "rig_time_s": round(span, 3),
        "fixed_kB": round(fixed / 1e3, 1),
        "log_blocks_calls_per_wall_s": round(t.calls / max(1e-9, t.t_closed - t.t_ready), 1),
        "blocks_per_call": round(t.blocks / max(1, t.calls), 1),
        "wall_s_open_to_close": round(t.t_closed - t.t_ready, 1),
    }
    for k, st in t.stats.items():
        size = sum(p.stat().st_size for p in rrd_parts(st.target))
        cpu_total = st.cpu_s if st.cpu_s is not None else float("nan")
        res[k] = {
            "rate_hz": st.rate_hz,
            "rrd_kB": round(size / 1e3, 1),
            "kB_per_rig_s": round(size / 1e3 / span, 1),
            "kB_per_rig_s_net_of_fixed": round((size - fixed) / 1e3 / span, 1),
            "points_sent": st.sent_samples,
            "samples_in": st.sent_samples + st.reduced_samples,
            "dropped_samples": st.dropped_samples,
            "errors": st.errors,
            "cpu_s": round(cpu_total, 2),
            "cpu_s_open_to_close": round(cpu_total - t.cpu_ready[k], 2),
            # per second of rig time: a real-time run's share of a core (a paced run's wall
            # is longer than its rig time on a loaded machine, its share per wall s smaller)
            "cpu_s_per_rig_s": round((cpu_total - t.cpu_ready[k]) / span, 3),
            "cpu_share_open_to_close": round(
                (cpu_total - t.cpu_ready[k]) / max(1e-9, t.t_closed - t.t_ready), 3
            ),
        }
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="smoke.yaml")
    ap.add_argument("--rate", type=float, default=None, help="Hz (default: rig run's)")
    ap.add_argument("--modes", default="fast,paced", help="of fast, paced, wall")
    a = ap.parse_args()
    from rig.live.stream_envelope import DEFAULT_RATE_HZ

    rate = a.rate or DEFAULT_RATE_HZ
    out: dict[str, Any] = {"protocol": a.protocol, "rate_hz": rate}
    for mode in a.modes.split(","):
        out[mode] = run_once(a.protocol, rate, mode)
    out["loadavg"] = os.getloadavg()
    out["target"] = {"default kB_per_rig_s": "<= 40"}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
