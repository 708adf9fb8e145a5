"""Reading a session from the catalog (issue 31): what travels and how long it takes. Prints one
JSON object.

    python benchmarks/catalog_read.py [--steps 6] [--samples 200000]

One session of STEPS steps, two channels of SAMPLES samples each per step (the session writer),
registered in a Tiled server on 127.0.0.1 (SQLite, as `rig catalog serve` starts it). Over HTTP,
bytes received (response bodies, as sent) and wall seconds, the median of 5:
  - open: a RemoteSession (the reader's values: one metadata node);
  - summary: its summary table (what rig fit and rig trend read besides the values);
  - channel: one step's p_h, whole (Tiled's array client; requests counted);
  - slice: 1000 samples of it;
  - whole_file: the file's raw asset (Tiled's `raw_export`: what the commands fetched before).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rig import session as S
from rig.catalog import client as C

from tests.rig.catalog import helpers as H

_seen = {"bytes": 0, "requests": 0}
_send = httpx.HTTPTransport.handle_request


class _Counting(httpx.SyncByteStream):
    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def __iter__(self) -> Iterator[bytes]:
        for chunk in self.inner:
            _seen["bytes"] += len(chunk)
            yield chunk

    def close(self) -> None:
        self.inner.close()


def _handle(self: httpx.HTTPTransport, request: httpx.Request) -> httpx.Response:
    r = _send(self, request)
    _seen["requests"] += 1
    r.stream = _Counting(r.stream)
    return r


def make_session(d: Path, steps: int, samples: int) -> Path:
    plan = [{"frequency_hz": 200.0, "vpp_v": 4.0, "settle_s": 0.1, "measure_s": 0.1}] * steps
    w = S.SessionWriter(
        d,
        "bench",
        plan,
        {"p_h": "Pa", "flow": "m^3/s"},
        started=_dt.datetime(2026, 12, 24, tzinfo=_dt.timezone.utc),
        attrs={"rig_name": "bench-read"},
        autoflush=False,
    )
    rng = np.random.default_rng(31)
    for i in range(steps):
        w.begin_step(i, t_s=float(i * samples) * 1e-3)
        for a in range(0, samples, 50_000):
            t = (i * samples + a + np.arange(min(50_000, samples - a))) * 1e-3
            w.write_block(i, "channels", "p_h", t, 1e5 + rng.normal(0, 1e3, t.size))
            w.write_block(i, "channels", "flow", t, rng.normal(1e-6, 1e-8, t.size))
        w.end_step(i, "completed", t_s=float((i + 1) * samples) * 1e-3)
    return w.close("completed")


def timed(f: Callable[[], Any], n: int = 5) -> dict[str, float | int]:
    walls, sent = [], []
    for _ in range(n):
        _seen.update(bytes=0, requests=0)
        t = time.perf_counter()
        f()
        walls.append(time.perf_counter() - t)
        sent.append((_seen["bytes"], _seen["requests"]))
    return {
        "median_s": round(statistics.median(walls), 4),
        "bytes": sent[-1][0],
        "requests": sent[-1][1],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--samples", type=int, default=200_000)
    a = ap.parse_args()
    httpx.HTTPTransport.handle_request = _handle  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "sessions"
        d.mkdir()
        p = make_session(d, a.steps, a.samples)
        with H.tiled_server([d]) as s:
            (r,) = C.register_paths(s.url, [p], s.api_key)
            root = C.connect(s.url, s.api_key)
            (src,) = C.sources(C.search(root, None), s.url)
            key = C.catalog_key(C.session_metadata(p))
            node = root[key]["reader"]["steps"]["1"]["channels"]["p_h"]
            sess = src.open_session()
            out_dir = Path(tmp) / "export"
            out = {
                "benchmark": "catalog_read",
                "steps": a.steps,
                "samples_per_channel_step": a.samples,
                "file_bytes": p.stat().st_size,
                "open": timed(src.open_session),
                "summary": timed(lambda: type(sess).summary.func(sess)),  # uncached
                "channel": timed(lambda: sess.channel(1, "p_h")),
                "slice_1000": timed(lambda: node[:, 5000:6000]),
                "whole_file": timed(lambda: _raw(root[key], out_dir)),
                "load_avg_1min": round(os.getloadavg()[0], 2),
            }
    print(json.dumps(out))


def _raw(entry: Any, d: Path) -> None:
    with contextlib.redirect_stdout(sys.stderr):  # Tiled's progress bar
        entry.raw_export(destination=d)
    for f in d.glob("*.h5"):
        f.unlink()


if __name__ == "__main__":
    main()
