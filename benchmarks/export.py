"""`rig export` speed and sizes: a recorded sweep_200Hz session (twin on: measured, model and
residual) to MDF4, TDMS, CSV and parquet. Prints one JSON object.

    python benchmarks/export.py [--session FILE.h5] [--repeats 3]

Without --session, sweep_200Hz is recorded first (`rig run sweep_200Hz.yaml --fast`, ~30-60 s).
Per format: wall time of `rig.offline.export.export_session` in this process (min / median / max over the
repeats: reading the session through the reader, grouping, writing), the files' total size, the
samples written, and, for MDF4 and TDMS, the time to read every channel back with asammdf /
npTDMS. Target (issue 16): an export of a sweep_200Hz session under 10 s. The machine's load
average is reported too.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TARGET_S = 10.0


def _record(d: Path) -> Path:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "run",
            "sweep_200Hz.yaml",
            "--fast",
            "--rerun",
            "off",
            "--out",
            str(d),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    if r.returncode != 0:
        raise SystemExit(f"recording sweep_200Hz failed ({r.returncode}): {r.stderr[-2000:]}")
    (p,) = sorted(d.glob("*.h5"))
    return p


def _read_back(fmt: str, path: Path) -> float:
    t0 = time.perf_counter()
    if fmt == "mdf4":
        from asammdf import MDF

        with MDF(path) as m:
            for gi, g in enumerate(m.groups):
                for c in g.channels[1:]:
                    m.get(c.name, group=gi, ignore_invalidation_bits=True)
    elif fmt == "tdms":
        from nptdms import TdmsFile

        f = TdmsFile.read(path)
        for g in f.groups():
            for c in g.channels():
                c[:]
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--session", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    from rig.offline import export as E

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        session = a.session or _record(tmp / "rec")
        out: dict = {
            "session": session.name,
            "session_mb": round(session.stat().st_size / 1e6, 2),
            "loadavg_1min": round(os.getloadavg()[0], 2),
            "target_s": TARGET_S,
            "formats": {},
        }
        for fmt in E.FORMATS:
            times = []
            for k in range(a.repeats):
                dest = tmp / f"{fmt}{k}" / f"x{E.SUFFIX[fmt]}"
                t0 = time.perf_counter()
                data, paths = E.export_session(session, fmt, dest)
                times.append(time.perf_counter() - t0)
            n = sum(c.value.size for g in data.groups for c in g.channels)
            rec = {
                "export_s": {
                    "min": round(min(times), 3),
                    "median": round(statistics.median(times), 3),
                    "max": round(max(times), 3),
                },
                "files": len(paths),
                "mb": round(sum(p.stat().st_size for p in paths) / 1e6, 2),
                "samples": n,
                "steps": len(data.steps),
                "groups": len(data.groups),
                "met": max(times) < TARGET_S,
            }
            if fmt in ("mdf4", "tdms"):
                rec["read_back_s"] = round(_read_back(fmt, paths[0]), 3)
            out["formats"][fmt] = rec
        out["all_met"] = all(r["met"] for r in out["formats"].values())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
