"""Session files: their size per measured sample, the append rate, the set-up. Prints one JSON
object.

    python benchmarks/session.py [--protocol sweep_200Hz.yaml] [--repeats 7] [--realtime]
                                 [--repo DIR] [--only memory|bytes_per_sample|append|create]
                                 [--size-protocol protocols/sweep_200Hz.yaml]

bytes_per_sample   `rig run protocols/smoke.yaml --fast` (twin on, and with --no-twin), and
                   with --realtime the same in real time: the session file's size over its
                   measured samples (every channel of kind `channels`, all steps). Model and
                   residual series, time stamps, validity, texts and metadata are in the file's
                   size. Target <= 4 bytes per measured sample (issue 29). Each run's
                   `breakdown`: the stored bytes of each kind of dataset (the steps' tables
                   by scope and clock, /commissioning, the records, /meta) and the rest
                   (object headers, attributes, chunk indexes, free space), also per
                   measured sample. --size-protocol protocols/sweep_200Hz.yaml adds that run.
append             SessionWriter.write_block of the runner's CAN channels (8 at one clock, the
                   SYNC), blocks of 1000 samples for 100 blocks, the flushes included (every
                   0.5 s, as the writer does) and the last one timed too: samples per second in
                   all channels. Target >= 1 M samples/s. Then close (with its compaction).
memory             SessionWriter alone over --memory-steps steps (0.9 s of the runner's channels
                   at their clocks, model and residual series too, in 0.1-s blocks, and the
                   step's residual windows as the runner records them: one "residual_windows"
                   event of ~7 kB of JSON; each step begun, written, ended): this process's
                   VmRSS after step 250 and at the end,
                   kB per step between. Target <= 1 kB a step (a 2-hour soak's 8000 steps:
                   8 MB, under 2 % of the rig process: the soak's budget is 5 %).
create             SessionWriter.from_plan for `--protocol` without the twin and with it: the
                   file set up (every step's tables made, SWMR on, flushed, published):
                   min / median / max over --repeats, and a step's first writes.

--repo DIR measures another source tree (e.g. an export of an earlier commit) with the same
script: "before" figures. The machine's load average is reported too.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _stats(xs: list[float]) -> dict[str, float]:
    return {"min": min(xs), "median": statistics.median(xs), "max": max(xs)}


def _count_datasets(path: Path) -> int:
    import h5py

    n = 0

    def visit(_name: str, obj: object) -> None:
        nonlocal n
        n += isinstance(obj, h5py.Dataset)

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return n


def bench_create(
    plan, channels: dict[str, str], model: dict[str, str] | None, repeats: int
) -> dict:
    from rig.run import runner as R
    from rig import session as S

    kw = {"model": model, "residual": model} if model else {}
    create, first, close = [], [], []
    datasets = 0
    t = np.arange(5) / 1000.0
    v = np.ones(5)
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            w0 = time.perf_counter()
            w = S.SessionWriter.from_plan(
                plan,
                channels,
                d,
                results=R.RESULTS,
                rig_text="rig: bench\n",
                params_text="params: bench\n",
                **kw,
            )
            w1 = time.perf_counter()
            w.begin_step(0, t_s=0.0)
            for k in range(2):
                for kind, chans in w.kinds.items():
                    for name in chans:
                        w.write_block(0, kind, name, t + 0.005 * k, v)
            w2 = time.perf_counter()
            path = w.close("completed")
            w3 = time.perf_counter()
            create.append(w1 - w0)
            first.append(w2 - w1)
            close.append(w3 - w2)
            datasets = _count_datasets(path)
    return {
        "kinds": ["channels"] + (["model", "residual"] if model else []),
        "datasets_in_file": datasets,
        "create_s": _stats(create),
        "first_writes_s": _stats(first),
        "close_s": _stats(close),
        "repeats": repeats,
    }


def bench_append(channels: dict[str, str], n_blocks: int = 100, n: int = 1000) -> dict:
    """The CAN channels, each block to every channel (as the runner writes them)."""
    from rig import session as S

    rng = np.random.default_rng(0)
    values = {c: np.round(rng.normal(size=n) * 1e4) * 10 for c in channels}
    with tempfile.TemporaryDirectory() as d:
        w = S.SessionWriter(
            d, "append", [{"vpp_v": 1.0}], channels, autoflush=False, flush_interval_s=0.5
        )
        t0 = time.perf_counter()
        for b in range(n_blocks):
            t = (b * n + np.arange(n)) * 1e-3
            for c in channels:
                w.write_block(0, "channels", c, t, values[c])
        w.flush()
        dt = time.perf_counter() - t0
        c0 = time.perf_counter()
        path = w.close()
        close_s = time.perf_counter() - c0
        size = path.stat().st_size
    total = n_blocks * n * len(channels)
    return {
        "channels": len(channels),
        "block_samples": n,
        "blocks": n_blocks,
        "samples": total,
        "seconds": dt,
        "samples_per_s": total / dt,
        "per_channel_samples_per_s": n_blocks * n / dt,
        "close_s": close_s,
        "file_bytes_per_sample": size / total,
    }


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS:"))


def bench_memory(channels: dict[str, str], model: dict[str, str], n_steps: int) -> dict:
    """The writer's own growth per step over a long plan (see the module's docstring)."""
    from drivers.channels import CAN_CHANNELS
    from rig import session as S

    rng = np.random.default_rng(0)
    slow = [c for c in channels if c not in CAN_CHANNELS]
    rss: dict[int, int] = {}
    first = min(250, n_steps // 2)
    # a step's residual windows as rig.run.listener records them (~7 kB a step in the 2-hour
    # soak's file: 48 MB of /event_text for 8028 steps)
    windows = [
        {"window": k, "t0_s": 0.4 + 0.05 * k, "t1_s": 0.45 + 0.05 * k, "step": 0}
        | {f"{c}_rms": 1234.5678 + k for c in model}
        | {f"{c}_band": "ok" for c in model}
        for k in range(18)
    ]
    with tempfile.TemporaryDirectory() as d:
        w = S.SessionWriter(
            d, "memory", [{"vpp_v": 6.0}] * n_steps, channels, model=model, residual=model
        )
        t = 0.0
        for i in range(n_steps):
            w.begin_step(i, t_s=t)
            w.begin_measure(i, t_s=t + 0.4)
            for _ in range(9):
                tt = t + np.arange(100) * 1e-3
                for c in CAN_CHANNELS:
                    w.write_block(i, "channels", c, tt, rng.normal(size=100))
                for c in slow:
                    w.write_block(i, "channels", c, tt[:2], rng.normal(size=2))
                for kind in ("model", "residual"):
                    for c in model:
                        w.write_block(i, kind, c, tt, rng.normal(size=100))
                t += 0.1
            w.event("residual_windows", json.dumps(windows), t_s=t, step=i)
            w.end_step(i)
            if i + 1 in (first, n_steps):
                rss[i + 1] = _rss_kb()
        w.close()
    return {
        "steps": n_steps,
        "rss_kb": rss,
        "event_bytes_per_step": len(json.dumps(windows)),
        "kb_per_step": (rss[n_steps] - rss[first]) / (n_steps - first),
    }


def _kind_of(name: str) -> str:
    """A dataset's part of the file: steps' tables by scope and clock, else its top group."""
    parts = name.split("/")
    if parts[0] == "steps":
        return "steps/" + parts[-1]  # channels.can, twin.can, ...
    return parts[0] if parts[0] in ("commissioning", "meta") else name


def _breakdown(path: Path, measured: int) -> dict:
    """Where the file's bytes go: each kind of dataset's stored (compressed) bytes, and the
    rest (object headers, attributes, chunk indexes, free space), per measured sample too."""
    import h5py

    kinds: dict[str, int] = {}

    def visit(name: str, obj: object) -> None:
        if isinstance(obj, h5py.Dataset):
            k = _kind_of(name)
            kinds[k] = kinds.get(k, 0) + obj.id.get_storage_size()

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    kinds["headers, attributes, indexes, free space"] = path.stat().st_size - sum(kinds.values())
    return {
        k: {"bytes": v, "per_measured_sample": v / measured if measured else None}
        for k, v in sorted(kinds.items(), key=lambda kv: -kv[1])
    }


def bench_size(repo: Path, realtime: bool, protocols: list[str]) -> list[dict]:
    """`rig run protocols/smoke.yaml` into a temporary directory; the file's bytes per measured
    sample, read with the measured tree's own reader."""
    from rig import session as S

    out = []
    modes = [("fast, twin", ["--fast"]), ("fast, no twin", ["--fast", "--no-twin"])]
    modes += [(f"{p} fast, twin", ["--fast"]) for p in protocols]
    if realtime:
        modes += [("real time, twin", []), ("real time, no twin", ["--no-twin"])]
    extra_runs = {f"{p} fast, twin" for p in protocols}
    for label, extra in modes:
        with tempfile.TemporaryDirectory() as d:
            cmd = [
                sys.executable,
                "-m",
                "rig",
                "run",
                label.split(" ", 1)[0] if label in extra_runs else "protocols/smoke.yaml",
                "--yes",
                "--rerun",
                "off",
                "--out",
                d,
                *extra,
            ]
            t0 = time.perf_counter()
            r = subprocess.run(
                cmd,
                cwd=repo,
                capture_output=True,
                text=True,
                timeout=600,
                env={**os.environ, "PYTHONPATH": str(repo)},
            )
            wall = time.perf_counter() - t0
            files = sorted(Path(d).glob("*.h5"))
            if r.returncode != 0 or not files:
                out.append({"run": label, "error": (r.stderr or r.stdout).strip()[-300:]})
                continue
            p = files[-1]
            with S.open(p) as s:
                measured = sum(st.n_samples for st in s.steps)
                twin = sum(
                    s._n_samples(s._step_group(st.index), k)
                    for st in s.steps
                    for k in ("model", "residual")
                )
                status = s.status
            size = p.stat().st_size
            out.append(
                {
                    "run": label,
                    "status": status,
                    "file_bytes": size,
                    "measured_samples": measured,
                    "model_and_residual_samples": twin,
                    "bytes_per_measured_sample": size / measured if measured else None,
                    "run_wall_s": wall,
                    "breakdown": _breakdown(p, measured),
                }
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="sweep_200Hz.yaml")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--realtime", action="store_true", help="also run smoke in real time")
    ap.add_argument("--repo", type=Path, default=REPO, help="the source tree to measure")
    ap.add_argument("--memory-steps", type=int, default=2000)
    ap.add_argument(
        "--size-protocol",
        action="append",
        help="bytes_per_sample: also `rig run PROTOCOL --fast` (a path in the tree; repeatable)",
    )
    parts = ("memory", "bytes_per_sample", "append", "create")
    ap.add_argument("--only", choices=parts, action="append", help="this part (repeatable)")
    a = ap.parse_args()
    only = set(a.only or parts)
    repo = a.repo.resolve()
    sys.path.insert(0, str(repo))
    from drivers.channels import CAN_CHANNELS, CHANNEL_UNITS
    from rig.protocol import load as P
    from rig.live.twin import CHANNEL_MAP

    plan = P.load(a.protocol)
    channels = dict(CHANNEL_UNITS)
    model = {c: u for c, u in channels.items() if c in CHANNEL_MAP}
    out: dict = {
        "repo": str(repo),
        "load_average_before": os.getloadavg(),
        "protocol": plan.name,
        "steps": len(plan.steps),
        "channels": len(channels),
        "model_channels": len(model),
    }
    if "memory" in only:
        out["memory"] = bench_memory(channels, model, a.memory_steps)
    if "bytes_per_sample" in only:
        out["bytes_per_sample"] = bench_size(repo, a.realtime, a.size_protocol or [])
    if "append" in only:
        bench_append(dict(CAN_CHANNELS), n_blocks=5)  # warm-up: imports, h5py's first file
        out["append"] = bench_append(dict(CAN_CHANNELS))
    if "create" in only:
        bench_create(plan, channels, None, 1)
        out["create_no_twin"] = bench_create(plan, channels, None, a.repeats)
        out["create_twin"] = bench_create(plan, channels, model, a.repeats)
    out["load_average_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
