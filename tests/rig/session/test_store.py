"""Session files: round trip, layout, naming, crash safety with a real SIGKILL, `rig sessions`
(the speed of appending is in benchmarks/session.py)."""

from __future__ import annotations

import datetime as dt
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import click
import h5py
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from rig.protocol import load as P
from rig import session as S
from rig.cli.sessions import sessions

CHANNELS = {
    "p_h": "Pa",
    "p_l": "Pa",
    "p_acc": "Pa",
    "q": "m^3/s",
    "x_L": "m",
    "i_coil": "A",
    "v_drive": "V",
    "T_oil": "K",
}
RESULTS = {"flow_mean_m3_s": "m^3/s", "p_h_peak_pa": "Pa"}
T0 = dt.datetime(2026, 12, 14, 1, 30, 0, tzinfo=dt.timezone.utc)


def block(i: int, b: int, n: int = 1000, seed: int = 0):
    rng = np.random.default_rng(seed + 1000 * i + b)
    t = i * 10.0 + (b * n + np.arange(n)) * 1e-4
    return t, rng.normal(size=n)


def test_round_trip(tmp_path):
    plan = P.load("smoke")
    params = "a: 1\nb: [2, 3]\n"
    w = S.SessionWriter.from_plan(
        plan,
        CHANNELS,
        tmp_path,
        results=RESULTS,
        params_text=params,
        rig_text=b"rig: sim\n",
        started=T0,
        model={"p_h": "Pa"},
    )
    assert w.path.name == "20261214T013000Z_smoke.h5"
    written = {}
    for s in plan:
        w.begin_step(s.index, t_s=s.index * 10.0)
        w.event("prompt", "; ".join(p.text for p in s.prompts), step=s.index)
        for b in range(3):
            t, v = block(s.index, b)
            valid = np.ones(t.size, bool)
            valid[::97] = False
            for c, u in CHANNELS.items():
                w.write_block(s.index, "channels", c, t, v * (1 + len(c)), valid, units=u)
            w.write_block(s.index, "model", "p_h", t, v * 2)
            written.setdefault(s.index, []).append((t, v, valid))
        w.end_step(s.index, results={"flow_mean_m3_s": 1e-5 * s.index, "p_h_peak_pa": 1e6})
    w.close("completed")
    assert w.closed

    with S.open(w.path) as r:
        assert r.status == "completed" and r.stored_status == "completed"
        assert r.protocol == "smoke" and r.steps_done == 3 and r.n_steps == 3
        m = r.meta
        assert m["started"] == "2026-12-14T01:30:00.000Z" and m["ended"]
        assert m["package_version"] and m["host"] and "git_commit" in m
        assert m["files"]["protocol.yaml"] == plan.text
        assert m["files"]["parameters.yaml"] == params
        assert m["files"]["rig.yaml"] == "rig: sim\n"
        assert all(r.verify().values())
        steps = r.steps
        assert [s.status for s in steps] == ["completed"] * 3
        assert steps[2].setpoints["accumulator_pa"] == 4e5 and steps[2].setpoints["load_kg"] == 2
        assert steps[0].prompts == [p.text for p in plan.steps[0].prompts]
        for i, blocks in written.items():
            df = r.step(i, mask_invalid=False)
            t = np.concatenate([b[0] for b in blocks])
            v = np.concatenate([b[1] for b in blocks])
            ok = np.concatenate([b[2] for b in blocks])
            assert list(df.columns) == list(CHANNELS)
            np.testing.assert_array_equal(df.index.to_numpy(), t)
            # p_h is one of the rig's 32-bit channels: stored (and read back) as float32, exactly
            np.testing.assert_array_equal(df["p_h"].to_numpy(), (v * 4).astype(np.float32))
            # q is not a rig channel: float64, bit for bit
            np.testing.assert_array_equal(df["q"].to_numpy(), v * 2)
            assert df.attrs["units"] == CHANNELS
            masked = r.step(i)
            assert masked["q"].isna().to_numpy().tolist() == (~ok).tolist()
            ch = r.channel(i, "q")
            assert ch.units == "m^3/s" and ch.t_s.dtype == np.float64
            np.testing.assert_array_equal(ch.valid, ok)
            np.testing.assert_array_equal(
                r.step(i, kind="model")["p_h"].to_numpy(), (v * 2).astype(np.float32)
            )
        f = r.file
        # one table per clock: the rig's CAN channels share theirs, q (no clock) has its own
        can = f["steps/000/channels.can"]
        # the stamps: ticks of the clock's period and a rest (layout 5, rig.session.times)
        assert can.dtype["time:tick"] == np.int64 and can.dtype["time:rest"] == np.float64
        assert can.dtype["p_h"] == np.float32
        assert can.dtype["p_h:valid"] == np.uint8 and "q" not in can.dtype.names
        assert f["steps/000/channels.q"].dtype["q"] == np.float64
        assert f["steps/000/twin.can"].dtype.names == (
            "time:tick",
            "time:rest",
            "model.p_h",
            "model.p_h:valid",
        )
        assert f["steps/001"].attrs["frequency_hz"] == 200.0
        summ = r.summary
        assert isinstance(summ, pd.DataFrame) and list(summ.index) == [0, 1, 2]
        assert summ.loc[1, "flow_mean_m3_s"] == pytest.approx(1e-5)
        assert summ.loc[2, "load_kg"] == 2 and summ.loc[0, "status"] == "completed"
        assert summ.attrs["units"]["flow_mean_m3_s"] == "m^3/s"
        assert summ.attrs["units"]["accumulator_pa"] == "Pa"
        # automatic statistics over valid samples
        v0 = np.concatenate([b[1] for b in written[0]]) * 4
        ok0 = np.concatenate([b[2] for b in written[0]])
        assert summ.loc[0, "p_h_mean"] == pytest.approx(v0[ok0].mean())
        assert summ.loc[0, "p_h_max"] == pytest.approx(v0[ok0].max())
        assert summ.loc[0, "n_samples"] == 3000 * len(CHANNELS)
        ev = r.events
        assert len(ev) == 3 and ev.loc[0, "kind"] == "prompt"
    # a closed file opens with plain h5py too; the mutable state is in /state
    with h5py.File(w.path, "r") as f:
        st = f["state"][0]
        assert st["status"] == b"completed" and st["ended"] and st["steps_done"] == 3
        assert f.attrs["protocol"] == "smoke" and f.attrs["status_dataset"] == "/state"
    assert not list(tmp_path.glob(".*part"))  # the temporary name is gone


def test_compaction_repacks_the_appended_records_in_large_chunks(tmp_path):
    """/event_text, /events and /summary are appended in small chunks while the run is written
    (each append rewrites one); the compaction at close rewrites them in large chunks at deflate
    level 9: the same rows, the same attributes, fewer bytes (JSON deflated whole, not 4 kB at a
    time)."""
    import json

    sizes, rows = {}, {}
    for compact in (False, True):
        w = S.SessionWriter(tmp_path / str(compact), "repack", [{}] * 3, CHANNELS, compact=compact)
        for i in range(3):
            w.begin_step(i, t_s=float(i))
            rec = [{"window": k, "p_ch_rms_Pa": 1234.5 + k * 0.37, "step": i} for k in range(300)]
            w.event("residual_windows", json.dumps(rec), t_s=float(i), step=i)
            w.end_step(i, t_s=i + 0.5)
        path = w.close()
        assert w.compacted == compact
        with h5py.File(path, "r") as f:
            et = f["event_text"]
            sizes[compact] = et.id.get_storage_size()
            rows[compact] = [  # (the rest differs by the wall-clock times)
                et[()].tobytes(),
                f["events"]["message"].tolist(),
                f["summary"]["index"].tolist(),
            ]
            attrs = {n: dict(f[n].attrs) for n in ("event_text", "events", "summary")}
            if compact:
                assert et.chunks == et.shape and et.compression_opts == 9 and et.fletcher32
                assert f["events"].chunks == f["events"].shape
    assert rows[True] == rows[False] and attrs["summary"]["units"]
    # measured here: 0.75 of the 4096-byte chunks' bytes; 0.9 leaves room for zlib's versions
    assert sizes[True] < 0.9 * sizes[False], sizes


def test_long_event_messages_are_kept_whole(tmp_path):
    """A JSON record (the acquisition's statistics, a step's residual windows) is often longer
    than an event row's 256-byte message field: the whole message is kept, read back while the
    file is being written and after, byte for byte (non-ASCII too)."""
    import json

    plan = P.load("smoke")
    w = S.SessionWriter.from_plan(plan, CHANNELS, tmp_path, started=T0)
    long = json.dumps(
        [{"window": k, "p_ch_rms_Pa": 1234.5 + k, "note": "Δp über"} for k in range(40)]
    )
    assert len(long.encode()) > 2000
    w.event("residual_windows", long, step=0)
    w.event("prompt", "short")
    w.event("empty", "")
    with S.open(w.path) as r:  # while it is being written (SWMR)
        assert list(r.events["message"]) == [long, "short", ""]
    w.close("completed")
    with S.open(w.path) as r:
        ev = r.events
        assert list(ev["message"]) == [long, "short", ""]
        assert json.loads(ev.loc[0, "message"])[-1]["window"] == 39
        assert list(ev.columns) == ["t_s", "time", "step", "kind", "message"]
    with h5py.File(w.path, "r") as f:  # the row's own field: the first 256 bytes
        assert len(f["events"][0]["message"]) <= 256 and f.attrs["layout_version"] == 5
    # a file without /event_text (layout 1) reads its rows' 256 bytes, and no windows from them
    with h5py.File(w.path, "r+") as f:
        del f["event_text"]
    with S.open(w.path) as r:
        assert r.events.loc[0, "message"] == long.encode()[:256].decode("utf-8", "ignore")
        assert r.events.loc[1, "message"] == "short"
        assert r.residual_windows.empty


def test_tables_are_compact_checksummed_and_sized_to_their_step(tmp_path):
    """Every step's tables: shuffle + deflate + fletcher32 (built-in filters, in h5py's order, as
    its high-level create_dataset makes them), chunked to the step's expected samples (settle +
    measure at the clock's rate, plus CHUNK_MARGIN), NaN / NOT_WRITTEN as fill; the file in the
    HDF5 1.10 format."""
    plan = P.load("sweep_200Hz")
    chans = {"p_ch": "Pa", "p_h": "Pa", "x_L": "m", "flow": "m^3/s"}
    w = S.SessionWriter.from_plan(
        plan, chans, tmp_path / "w", model={"p_h": "Pa"}, residual={"p_h": "Pa"}, autoflush=False
    )
    path = w.close("completed")
    with h5py.File(tmp_path / "ref.h5", "w", libver=S.LIBVER) as ref:
        d = ref.create_dataset(
            "d",
            shape=(0,),
            maxshape=(None,),
            chunks=(100,),
            dtype="f4",
            shuffle=True,
            compression="gzip",
            compression_opts=S.DEFLATE_LEVEL,
            fletcher32=True,
        )
        rpl = d.id.get_create_plist()
        want = [rpl.get_filter(k)[:2] for k in range(rpl.get_nfilters())]  # (filter, flags)
    assert [f[0] for f in want] == [
        h5py.h5z.FILTER_SHUFFLE,
        h5py.h5z.FILTER_DEFLATE,
        h5py.h5z.FILTER_FLETCHER32,
    ]
    with h5py.File(path, "r") as f:
        # HDF5 1.10's format: superblock version 3 (SWMR's), not 2.0's newer object versions
        assert S.superblock(path).version == 3 and not S.superblock(path).swmr_writing
        steps = f["steps"]
        assert sorted(steps) == [f"{i:03d}" for i in range(36)]
        for sname, sg in steps.items():
            st = plan.steps[int(sname)]
            assert sorted(sg) == ["channels.can", "channels.flow", "twin.can"]
            for tname, rate in (
                ("channels.can", 1000.0),
                ("channels.flow", 15.0),
                ("twin.can", 1000.0),
            ):
                ds = sg[tname]
                pl = ds.id.get_create_plist()
                got = [pl.get_filter(k) for k in range(pl.get_nfilters())]
                assert [g[:2] for g in got] == want
                # shuffle by the row's size (bytes of one field sit together), deflate's level
                assert got[0][2] == (ds.dtype.itemsize,) and got[1][2] == (S.DEFLATE_LEVEL,)
                expect = S.chunk_samples_for(st.settle_s + st.measure_s, rate)
                assert ds.chunks == (expect,) and ds.maxshape == (None,) and ds.shape == (0,)
                # 0.9 s steps: at 1 kHz 945 + 16 samples (the margin); at 15 Hz the cap, 2 s
                assert expect == (
                    math.ceil((st.settle_s + st.measure_s) * rate * 1.05) + 16
                    if rate > 100
                    else math.ceil(S.MAX_CHUNK_S * rate)
                )
                fill = ds.fillvalue
                assert (
                    fill["time:tick"] == 0
                    and np.isnan(fill["time:rest"])
                    and all(
                        fill[n] == S.NOT_WRITTEN for n in ds.dtype.names if n.endswith(":valid")
                    )
                )
        # the texts: one compressed fixed-length UTF-8 string each
        assert f["meta/protocol.yaml"][0].decode() == plan.text


def test_a_clock_s_channels_must_share_their_stamps(tmp_path):
    w = S.SessionWriter(
        tmp_path, "x", [{"vpp_v": 1.0}], {"p_h": "Pa", "p_l": "Pa"}, autoflush=False
    )
    t = np.arange(5) * 1e-3
    w.write_block(0, "channels", "p_h", t, np.ones(5))
    with pytest.raises(ValueError, match="time stamps differ"):
        w.write_block(0, "channels", "p_l", t + 1e-4, np.ones(5))
    w.write_block(0, "channels", "p_l", t[:3], np.full(3, 2.0))  # behind p_h: fine
    w.write_block(0, "channels", "p_l", np.arange(3, 8) * 1e-3, np.full(5, 3.0))  # and ahead
    w.close()
    with S.open(w.path) as r:
        np.testing.assert_array_equal(r.channel(0, "p_l").value, [2, 2, 2, 3, 3, 3, 3, 3])
        assert r.channel(0, "p_h").t_s.size == 5  # p_h has written 5 of the 8 rows
        assert r.steps[0].n_samples == 13


def test_a_corrupted_chunk_is_an_error_not_a_value(tmp_path):
    """fletcher32: flipping bytes inside a stored chunk makes its read fail, with the file named."""
    w = S.SessionWriter(tmp_path, "x", [{"vpp_v": 1.0}], {"p_h": "Pa"}, autoflush=False)
    w.write_block(0, "channels", "p_h", np.arange(4000) * 1e-3, np.sin(np.arange(4000.0)))
    path = w.close()
    with h5py.File(path, "r") as f:
        info = f["steps/000/channels.can"].id.get_chunk_info(0)
    with path.open("r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        b = fh.read(4)
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(bytes(x ^ 0x5A for x in b))
    with S.open(path) as r:
        with pytest.raises(S.SessionFileError, match=f"{path.name}.*damaged"):
            r.channel(0, "p_h")


def test_never_overwrites(tmp_path):
    paths = []
    for _ in range(3):
        w = S.SessionWriter(
            tmp_path, "smoke", [{"frequency_hz": 1.0}], {"a": "V"}, started=T0, autoflush=False
        )
        paths.append(w.close())
    assert [p.name for p in paths] == [
        "20261214T013000Z_smoke.h5",
        "20261214T013000Z_smoke_2.h5",
        "20261214T013000Z_smoke_3.h5",
    ]
    other = tmp_path / "20261214T013000Z_smoke_4.h5"
    other.write_bytes(b"precious")
    w = S.SessionWriter(tmp_path, "smoke", [], {}, started=T0, autoflush=False)
    assert w.close().name == "20261214T013000Z_smoke_5.h5"
    assert other.read_bytes() == b"precious"


@pytest.mark.parametrize(
    "name,expect",
    [
        ("../../etc/passwd", "etc_passwd"),
        ("a/b\\c", "a_b_c"),
        ("..", "session"),
        (".hidden", "hidden"),
        ("sweep 200 Hz!", "sweep_200_Hz"),
        ("x..y", "x_y"),
        ("Ünïcôdé", "Unicode"),
        ("", "session"),
        ("a" * 200, "a" * 64),
    ],
)
def test_sanitize(name, expect):
    assert S.sanitize_name(name) == expect


def test_sanitized_name_stays_in_dir(tmp_path):
    w = S.SessionWriter(tmp_path / "out", "../../evil/name", [], {}, started=T0, autoflush=False)
    p = w.close()
    assert p.parent == tmp_path / "out" and p.name == "20261214T013000Z_evil_name.h5"


def test_bad_use_is_refused(tmp_path):
    with pytest.raises(ValueError):
        S.SessionWriter(tmp_path, "x", [{}], {"a/b": "V"})
    w = S.SessionWriter(
        tmp_path, "x", [{"vpp_v": 1.0}], {"a": "V"}, results={"r": "1"}, autoflush=False
    )
    with pytest.raises(ValueError, match="not declared"):
        w.write_block(0, "channels", "nope", [0.0], [1.0])
    with pytest.raises(ValueError, match="units"):
        w.write_block(0, "channels", "a", [0.0], [1.0], units="mV")
    with pytest.raises(IndexError):
        w.write_block(1, "channels", "a", [0.0], [1.0])
    with pytest.raises(ValueError, match="kind"):
        w.write_block(0, "residual", "a", [0.0], [1.0])
    with pytest.raises(ValueError, match="not declared"):
        w.end_step(0, results={"typo": 1.0})
    w.end_step(0)
    with pytest.raises(ValueError, match="already ended"):
        w.write_block(0, "channels", "a", [0.0], [1.0])
    with pytest.raises(ValueError):
        w.close("running")
    w.close("aborted", "over-pressure p_h 4.2 MPa")
    with S.open(w.path) as r:
        assert r.status == "aborted" and r.reason == "over-pressure p_h 4.2 MPa"


def test_an_ended_steps_tables_are_let_go(tmp_path):
    """A run of hours must not keep what it wrote: once a step has ended, the writer holds none
    of its tables or channels (a 2-hour soak's rig process grew with their sample counters), and
    the steps not yet ended keep theirs."""
    steps = [{"vpp_v": 1.0}] * 3
    w = S.SessionWriter(
        tmp_path, "x", steps, {"a": "V", "b": "Pa"}, model={"a": "V"}, autoflush=False
    )

    def held(i):
        return [k for k in (*w._tables, *w._chans) if k[0] == i]

    assert all(held(i) for i in range(3))
    w.begin_step(0, t_s=0.0)
    w.write_block(0, "channels", "a", [0.0, 0.001], [1.0, 2.0])
    w.write_block(0, "model", "a", [0.0], [1.0])
    w.end_step(0)
    assert held(0) == [] and held(1) and held(2)
    with pytest.raises(ValueError, match="already ended"):
        w.write_block(0, "model", "a", [0.002], [1.0])  # a late model block
    w.begin_step(1, t_s=1.0)
    w.write_block(1, "channels", "b", [1.0], [5.0])
    w.close("aborted", "test")
    with S.open(w.path) as r:
        assert r.step(0)["a"].tolist() == [1.0, 2.0]
        assert r.step(1)["b"].tolist() == [5.0]


def test_context_manager_marks_failure(tmp_path):
    with pytest.raises(RuntimeError):
        with S.SessionWriter(tmp_path, "x", [{"vpp_v": 1.0}], {"a": "V"}) as w:
            w.begin_step(0)
            w.write_block(0, "channels", "a", [0.0, 1.0], [1.0, 2.0])
            raise RuntimeError("amplifier fault")
    with S.open(w.path) as r:
        assert r.status == "failed" and "amplifier fault" in r.reason
        assert r.steps[0].status == "failed" and r.steps[0].n_samples == 2


# ---------------------------------------------------------------- crash safety

CHILD = textwrap.dedent("""\
    import sys, numpy as np
    from rig import session as S
    out = sys.argv[1]
    channels = {"p_h": "Pa", "q": "m^3/s", "x_L": "m", "i_coil": "A"}
    steps = [{"frequency_hz": 200.0, "vpp_v": 4.0, "load_kg": float(i)} for i in range(40)]
    w = S.SessionWriter(out, "crash test", steps, channels, results={"r": "1"},
                        flush_interval_s=0.2)
    print("PATH", w.path, flush=True)
    n = 1000
    for i in range(len(steps)):
        w.begin_step(i, t_s=float(i))
        total = 0
        for b in range(30):
            t = i + (total + np.arange(n)) * 1e-5
            for c in channels:
                w.write_block(i, "channels", c, t, np.full(n, i + b / 100.0))
            total += n
            if b % 3 == 2:
                w.flush()
                print("FLUSHED", i, total, flush=True)
        w.end_step(i, results={"r": float(i)})
        print("DONE", i, flush=True)
    w.close("completed")
    print("CLOSED", flush=True)
""")


def _run_and_kill(tmp_path: Path, kill_after_step: int, extra_delay_s: float):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "out")],
        stdout=subprocess.PIPE,
        text=True,
        bufsize=1,
    )
    path, done, flushed = None, -1, {}
    live_checked = False
    try:
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "PATH":
                path = Path(parts[1])
            elif parts[0] == "FLUSHED":
                flushed[int(parts[1])] = int(parts[2])
            elif parts[0] == "DONE":
                done = int(parts[1])
                if not live_checked:
                    # a viewer can read the file while it is being written (SWMR)
                    with S.open(path) as r:
                        assert r.status == "running"
                        assert r.steps[0].status == "completed"
                    live_checked = True
            if done >= kill_after_step and flushed.get(done + 1, 0) > 0:
                time.sleep(extra_delay_s)
                break
            assert time.monotonic() < deadline, "child too slow"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        # whatever it printed before dying was flushed before it printed it (a line cut short
        # by the kill does not count)
        for line in proc.stdout.read().splitlines(keepends=True):
            parts = line.split()
            if not line.endswith("\n") or len(parts) < 2:
                continue
            if parts[0] == "FLUSHED" and len(parts) == 3:
                flushed[int(parts[1])] = int(parts[2])
            elif parts[0] == "DONE":
                done = int(parts[1])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return path, done, flushed


@pytest.mark.parametrize("kill_after_step,extra_delay_s", [(1, 0.0), (3, 0.013), (5, 0.031)])
def test_kill_9_leaves_a_readable_file(tmp_path, kill_after_step, extra_delay_s):
    path, done, flushed = _run_and_kill(tmp_path, kill_after_step, extra_delay_s)
    assert path is not None and path.exists()
    with pytest.raises(OSError):  # a plain open refuses a crashed SWMR file ...
        h5py.File(path, "r").close()
    with S.open(path) as r:  # ... the reader opens it
        assert r.stored_status == "running"
        assert r.status == "crashed"
        assert "without closing" in r.reason
        steps = r.steps
        assert r.steps_done >= done + 1
        for i in range(done + 1):  # every completed step is there, in full
            assert steps[i].status == "completed"
            df = r.step(i)
            assert len(df) == 30_000 and set(df.columns) == {"p_h", "q", "x_L", "i_coil"}
            assert df["p_h"].iloc[-1] == pytest.approx(i + 0.29)
        summ = r.summary
        assert list(summ.index[: done + 1]) == list(range(done + 1))
        assert (summ["r"].to_numpy()[: done + 1] == np.arange(done + 1)).all()
        # the step being written holds at least what was flushed
        cur = max(flushed)
        for c in ("p_h", "q", "x_L", "i_coil"):
            ch = r.channel(cur, c)  # channels may be a block apart (a flush between them)
            assert ch.t_s.size >= flushed[cur]
            assert np.isfinite(ch.value).all() and ch.valid.all()
            assert (np.diff(ch.t_s) > 0).all()
        assert len(r.step(cur)) >= flushed[cur]
        if cur > done:
            assert steps[cur].status == "incomplete"
        # the writer may have begun one more step and its 0.2 s autoflush put some of it on disk
        # before the kill, with no FLUSHED line printed for it: that step may be incomplete; it
        # can begin only after the previous one ended, so every step after it never ran
        nxt = steps[cur + 1 : cur + 2]
        for s in nxt:
            assert s.status in ("not run", "incomplete")
        for s in steps[cur + 1 + (1 if nxt and nxt[0].status == "incomplete" else 0) :]:
            assert s.status == "not run" and s.n_samples == 0


def test_kill_9_while_creating_leaves_no_broken_session(tmp_path):
    """Killed before the file is set up: no half-made file under a session name."""
    script = tmp_path / "child.py"
    script.write_text(CHILD.replace("range(40)", "range(400)"))  # a long set-up
    out = tmp_path / "out"
    for delay in (0.45, 0.7, 0.9):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True
        )
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=10)
    for p in out.glob("*.h5"):  # anything published opens
        with S.open(p) as r:
            assert r.status == "crashed"


# ---------------------------------------------------------------- rig sessions


@click.group()
def rig():
    pass


rig.add_command(sessions)


def test_rig_sessions_lists(tmp_path):
    w = S.SessionWriter(
        tmp_path, "sweep_200Hz", [{"vpp_v": 1.0}, {"vpp_v": 2.0}], {"a": "V"}, started=T0
    )
    w.begin_step(0)
    w.end_step(0)
    w.close("aborted", "over-pressure")
    w2 = S.SessionWriter(tmp_path, "smoke", [{"vpp_v": 1.0}], {"a": "V"}, started=T0)
    w2.close()
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    r = CliRunner().invoke(rig, ["sessions", str(tmp_path)])
    assert r.exit_code == 2, r.output  # every file listed, then: one is not a session
    out = r.output
    assert out.strip().splitlines()[-1].startswith("Error: 1 of 3 files cannot be read")
    assert "sweep_200Hz" in out and "aborted" in out and "1/2" in out
    assert "smoke" in out and "completed" in out and "0/1" in out
    assert "junk.h5" in out and "unreadable" in out
    r = CliRunner().invoke(rig, ["sessions", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "Traceback" not in r.output


def test_write_accepts_blocks(tmp_path):
    """The runner hands over blocks (drivers.core.blocks.Block: channel, t_s, value, valid, units)."""
    from types import SimpleNamespace

    w = S.SessionWriter(tmp_path, "b", [{"vpp_v": 1.0}], {"p_h": "Pa", "q": "m^3/s"})
    w.begin_step(0)
    w.write(
        0,
        SimpleNamespace(
            channel="p_h",
            t_s=np.arange(3.0),
            value=np.ones(3),
            valid=np.array([True, False, True]),
            units="Pa",
        ),
    )
    w.write(
        0,
        SimpleNamespace(
            channel="q",
            t_s=np.arange(0.5, 2.5),
            value=np.ones(2),
            valid=np.ones(2, bool),
            units="m^3/s",
        ),
    )
    w.end_step(0)
    w.close()
    with S.open(w.path) as r:
        df = r.step(0)  # different time bases: joined on time
        assert list(df.index) == [0.0, 0.5, 1.0, 1.5, 2.0]
        assert df["p_h"].isna().tolist() == [False, True, True, True, False]
        assert r.summary.loc[0, "n_samples"] == 5


def test_the_records_have_no_chunk_cache_and_an_open_table_has_one(tmp_path):
    """The records (written a row at a time, flushed at once) hold no HDF5 chunk cache while the
    session runs under SWMR (with the library's default, 8 MB each in HDF5 2.0, the rig process
    grew ~8 kB a step: rig/session/layout.py); a step's table, open while it fills, has one (its
    chunk rewritten once a flush). Checked on the open datasets' access lists after SWMR began,
    which reopens the datasets open then with the file's default (HDFGroup/hdf5 #1730)."""
    w = S.SessionWriter(tmp_path, "x", [{"vpp_v": 1.0}] * 2, {"a": "V"}, autoflush=False)
    w.begin_step(0, t_s=0.0)
    w.write_block(0, "channels", "a", [0.0, 0.001], [1.0, 2.0])
    w.event("note", "x" * 5000, t_s=0.001, step=0)
    w.flush()
    assert w._f.swmr_mode
    for ds in (w._state, w._summary, w._events, w._event_text):
        assert ds.id.get_access_plist().get_chunk_cache()[1] == 0, ds.name
    (tb,) = w._tables_of[0]
    assert tb.ds is not None
    nbytes = tb.ds.id.get_access_plist().get_chunk_cache()[1]
    assert nbytes >= tb.ds.chunks[0] * tb.ds.dtype.itemsize > 0  # its chunk fits in it
    w.end_step(0)
    w.close()
    with S.open(w.path) as r:  # what the uncached records hold is all there
        assert r.step(0)["a"].tolist() == [1.0, 2.0]
        ev = r.events
        assert list(ev.loc[ev["kind"] == "note", "message"]) == ["x" * 5000]
