"""The rerun stream (rig/live/stream.py) and `rig replay`: read the .rrd back and compare it with what was
logged / with the HDF5 session; no display -> no spawn; back-pressure drops and never blocks;
a failing or hung viewer never reaches the caller; `serve` listens on 127.0.0.1 only."""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

rr = pytest.importorskip("rerun")
pytest.importorskip("rerun.chunk")

from drivers.core.blocks import Block  # noqa: E402
from rig import session as S  # noqa: E402
from rig.live import stream as R  # noqa: E402
from rig.live.stream_process import StreamProcess  # noqa: E402
from rig.live.stream_sink import relay_path  # noqa: E402
from rig.cli.replay import replay  # noqa: E402

T0 = dt.datetime(2026, 12, 14, 1, 30, 0, tzinfo=dt.timezone.utc)
RIG = {
    "p_h": "Pa",
    "p_l": "Pa",
    "x_L": "m",
    "v_L": "m/s",
    "i_coil": "A",
    "u_coil": "V",
    "flow": "m^3/s",
}


# ------------------------------------------------------------------ reading an .rrd back


def read_rrd(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """entity path -> {"t_ns": rig_time (int ns), "v": values, plus "step" / other sequence
    timelines} from the non-static chunks of an .rrd (rerun 0.41: rr.chunk.RrdReader)."""
    acc: dict[str, dict[str, list]] = {}
    for ch in rr.chunk.RrdReader(str(path)).stream():
        if ch.is_static or ch.num_rows == 0:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        d = acc.setdefault(ch.entity_path, {})
        for n in names:
            col = rb.column(n)
            if n == "rig_time":
                d.setdefault("t_ns", []).append(col.cast("int64").to_numpy(zero_copy_only=False))
            elif n in ("step",) or n.startswith("sweep_"):
                d.setdefault(n, []).append(col.cast("int64").to_numpy(zero_copy_only=False))
            elif n == "Scalars:scalars":
                d.setdefault("v", []).append(np.asarray([x[0] for x in col.to_pylist()]))
            elif n == "TextLog:text":
                d.setdefault("text", []).append(np.asarray([x[0] for x in col.to_pylist()]))
    out = {}
    for p, d in acc.items():
        cat = {k: np.concatenate(v) for k, v in d.items()}
        key = "t_ns" if "t_ns" in cat else ("step" if "step" in cat else None)
        if key is not None:
            order = np.argsort(cat[key], kind="stable")
            cat = {k: v[order] for k, v in cat.items()}
        out[p] = cat
    return out


def ns(t: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(t) * 1e9).astype(np.int64)


def make_blocks(channels: dict[str, str], t0: float, n: int, seed: int, bad_every: int = 37):
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) * 1e-3
    out = []
    for c, u in channels.items():
        v = rng.normal(size=n) * {"Pa": 1e6, "m": 1e-3, "m/s": 1e-2, "m^3/s": 1e-5}.get(u, 1.0)
        ok = np.ones(n, bool)
        ok[(seed % bad_every) :: bad_every] = False
        v[~ok] = np.nan
        out.append(Block(c, t, v, ok, u))
    return out


# ------------------------------------------------------------------ save mode round trip


@pytest.mark.parametrize("cls", [R.Stream, StreamProcess], ids=["thread", "process"])
def test_save_round_trip(tmp_path, cls):
    # StreamProcess: the same Stream in a child process (what `rig run` uses): same file
    path = tmp_path / "live.rrd"
    s = cls("save", path=path, channels=RIG, batch_interval_s=0.02)
    logged: dict[str, list[Block]] = {}
    for step in range(3):
        s.log_step(
            step,
            {
                "frequency_hz": 200.0,
                "vpp_v": 4.0 + step,
                "accumulator_pa": 4e5,
                "load_kg": 2.0 * step,
                "index": step,
                "settle_s": 0.3,
                "prompts": ["mount 2 kg"],
                "label": "",
            },
            t_s=step * 1.0,
        )
        for b in range(4):
            for kind in ("measured", "model", "residual"):
                chans = RIG if kind != "residual" else {"p_h": "Pa", "flow": "m^3/s"}
                blocks = make_blocks(
                    chans, step + b * 0.2, 200, seed=100 * step + 10 * b + len(kind)
                )
                s.log_blocks(kind, blocks)
                for blk in blocks:
                    logged.setdefault(R.entity_path(kind, blk.channel, blk.units), []).append(blk)
            time.sleep(0.005)
        s.log_step_end(step, "completed", t_s=step + 0.9)
        s.log_sweep_point(
            "load_kg",
            2.0 * step,
            measured_lpm=0.5 + step,
            model_lpm=0.55 + step,
            step=step,
            t_s=step + 0.9,
        )
    st = s.close()
    assert st.errors == 0 and st.dropped_blocks == 0 and not st.failed, st
    assert path.stat().st_size > 0

    got = read_rrd(path)
    data_paths = {p for p in got if p.startswith(("/measured/", "/model/", "/residual/"))}
    assert data_paths == set(logged)
    assert "/measured/pressure/p_h" in got and "/model/pressure/p_h" in got
    assert "/residual/pressure/p_h" in got and "/measured/position/x_L" in got
    assert "/measured/coil/i_coil" in got and "/measured/coil/u_coil" in got
    assert "/measured/flow/flow" in got and "/measured/velocity/v_L" in got
    total = 0
    for p, blocks in logged.items():
        b = Block.concat(blocks)
        ok = b.valid
        np.testing.assert_array_equal(got[p]["t_ns"], ns(b.t_s[ok]), err_msg=p)
        np.testing.assert_array_equal(got[p]["v"], R.to_display(b.units, b.value[ok]), err_msg=p)
        assert got[p]["v"].size == int(ok.sum()) < b.t_s.size  # invalid samples not sent
        total += int(ok.sum())
    assert st.sent_samples == total and st.invalid_samples == sum(
        Block.concat(b).n_invalid for b in logged.values()
    )
    # display units: pressure in MPa, flow in L/min
    assert R.display_units("Pa") == ("MPa", 1e-6) and R.display_units("m^3/s") == ("L/min", 6e4)
    assert R.to_display("Pa", 4e5) == 0.4 and R.to_display("m^3/s", 1e-5) == pytest.approx(0.6)

    # steps: text log entries and setpoints (accumulator in MPa)
    logtext = got["/steps/log"]["text"]
    assert sum("begins" in x for x in logtext) == 3 and sum("completed" in x for x in logtext) == 3
    np.testing.assert_array_equal(got["/steps/setpoints/vpp_v"]["v"], [4.0, 5.0, 6.0])
    np.testing.assert_array_equal(got["/steps/setpoints/vpp_v"]["t_ns"], ns([0.0, 1.0, 2.0]))
    np.testing.assert_array_equal(got["/steps/setpoints/accumulator_mpa"]["v"], [0.4] * 3)
    assert {p for p in got if p.startswith("/steps/setpoints/")} == {
        f"/steps/setpoints/{k}" for k in ("frequency_hz", "vpp_v", "accumulator_mpa", "load_kg")
    }
    # the sweep curve: on the step timeline and against the swept value (x1000)
    sm = got["/sweep/flow/measured"]
    np.testing.assert_array_equal(sm["step"], [0, 1, 2])
    np.testing.assert_array_equal(sm["v"], [0.5, 1.5, 2.5])
    np.testing.assert_array_equal(sm["sweep_load_kg_x1000"], [0, 2000, 4000])
    np.testing.assert_allclose(got["/sweep/flow/model"]["v"], [0.55, 1.55, 2.55])
    np.testing.assert_array_equal(got["/sweep/x/load_kg"]["v"], [0.0, 2.0, 4.0])

    # a blueprint is in the file; the DataFusion reader sees the same rows
    reader = rr.chunk.RrdReader(str(path))
    assert any(e.kind == "blueprint" for e in reader.blueprints())
    table = (
        reader.stream()
        .collect()
        .reader(index="rig_time", contents="/measured/pressure/p_h")
        .to_arrow_table()
    )
    assert table.num_rows == got["/measured/pressure/p_h"]["v"].size


# ------------------------------------------------------------------ rig replay


def write_session(tmp_path: Path) -> Path:
    chans = {"p_h": "Pa", "p_acc": "Pa", "x_L": "m", "i_coil": "A", "u_coil": "V", "flow": "m^3/s"}
    steps = [
        {
            "frequency_hz": 200.0,
            "vpp_v": 4.0,
            "bias_v": 2.0,
            "accumulator_pa": 4e5,
            "load_kg": float(k),
            "settle_s": 0.1,
            "measure_s": 0.2,
            "ramp_s": 0.0,
        }
        for k in (0, 4, 8)
    ]
    w = S.SessionWriter(
        tmp_path,
        "replaytest",
        steps,
        chans,
        model={"p_h": "Pa", "flow": "m^3/s"},
        residual={"p_h": "Pa", "flow": "m^3/s"},
        results={"flow_mean_m3_s": "m^3/s", "model_flow_mean_m3_s": "m^3/s"},
        started=T0,
        autoflush=False,
    )
    for i in range(3):
        w.begin_step(i, t_s=i * 1.0)
        for b in range(3):
            for blk in make_blocks(chans, i + b * 0.25, 250, seed=7 * i + b):
                w.write(i, blk)
            if i != 1:  # step 1 has no model/residual data
                for kind in ("model", "residual"):
                    for blk in make_blocks(
                        {"p_h": "Pa", "flow": "m^3/s"}, i + b * 0.25, 250, seed=100 + 7 * i + b
                    ):
                        w.write(i, blk, kind=kind)
        w.end_step(
            i,
            "completed",
            results={"flow_mean_m3_s": 1e-5 * (i + 1), "model_flow_mean_m3_s": 1.1e-5 * (i + 1)},
            t_s=i + 0.9,
        )
    return w.close("completed")


def test_replay_matches_session(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    h5 = write_session(tmp_path)
    run_rrd = h5.with_suffix(".rrd")
    run_rrd.write_bytes(b"the run's own stream")  # what `rig run` leaves beside its session
    # no display: save beside the .h5; every sample (the default rate: below)
    res = CliRunner().invoke(replay, [str(h5), "--rerun-rate", "full"])
    assert res.exit_code == 0, res.output
    rrd = h5.with_suffix(".replay.rrd")
    assert rrd.is_file() and "0 dropped" in res.output and "0 errors" in res.output
    assert run_rrd.read_bytes() == b"the run's own stream"  # left as it is
    # a second replay: one line before anything is streamed, naming --out (was exit 1, 3 times)
    again = CliRunner().invoke(replay, [str(h5), "--rerun-rate", "full"])
    assert again.exit_code == 2 and "--out" in again.output and "exists already" in again.output
    assert again.output.count("exists already") == 1 and "Traceback" not in again.output
    got = read_rrd(rrd)
    expect = set()
    with S.open(h5) as s:
        for st in s.steps:
            for kind, chans in s.channels.items():
                for c, units in chans.items():
                    ch = s.channel(st.index, c, kind=kind)
                    if not ch.t_s.size:
                        continue
                    p = R.entity_path(kind, c, units)
                    expect.add(p)
            # per entity: all steps concatenated
        for kind, chans in s.channels.items():
            for c, units in chans.items():
                p = R.entity_path(kind, c, units)
                parts = [s.channel(st.index, c, kind=kind) for st in s.steps]
                t = np.concatenate([x.t_s for x in parts])
                v = np.concatenate([x.value for x in parts])
                ok = np.concatenate([x.valid for x in parts])
                np.testing.assert_array_equal(got[p]["t_ns"], ns(t[ok]), err_msg=p)
                np.testing.assert_array_equal(got[p]["v"], R.to_display(units, v[ok]), err_msg=p)
                assert got[p]["v"].size == int(ok.sum()) > 0
        summary = s.summary
    assert {p for p in got if p.startswith(("/measured", "/model", "/residual"))} == expect
    assert "/model/pressure/p_h" in expect and "/residual/flow/flow" in expect
    # step boundaries and the sweep curve (load_kg has the most distinct values)
    np.testing.assert_array_equal(got["/steps/setpoints/load_kg"]["v"], [0.0, 4.0, 8.0])
    np.testing.assert_array_equal(got["/steps/setpoints/load_kg"]["t_ns"], ns([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(
        got["/sweep/flow/measured"]["v"], summary["flow_mean_m3_s"].to_numpy() * 6e4
    )
    np.testing.assert_allclose(
        got["/sweep/flow/model"]["v"], summary["model_flow_mean_m3_s"].to_numpy() * 6e4
    )
    np.testing.assert_array_equal(
        got["/sweep/flow/measured"]["sweep_load_kg_x1000"], [0, 4000, 8000]
    )

    # --out, at the default rate (rig run's): each series' min/max envelope, every marker
    from rig.live.stream_envelope import envelope

    out = tmp_path / "other.rrd"
    res = CliRunner().invoke(replay, [str(h5), "--rerun", "save", "--out", str(out)])
    assert res.exit_code == 0 and f"{R.DEFAULT_RATE_HZ:g} Hz min/max envelope" in res.output
    env = read_rrd(out)
    assert env.keys() == got.keys()
    with S.open(h5) as s:
        for kind, chans in s.channels.items():
            for c, units in chans.items():
                p = R.entity_path(kind, c, units)
                parts = [s.channel(st.index, c, kind=kind) for st in s.steps]
                ok = np.concatenate([x.valid for x in parts])
                te, ve = envelope(
                    np.concatenate([x.t_s for x in parts])[ok],
                    np.concatenate([x.value for x in parts])[ok],
                    1 / R.DEFAULT_RATE_HZ,
                )
                np.testing.assert_array_equal(env[p]["t_ns"], ns(te), err_msg=p)
                np.testing.assert_array_equal(env[p]["v"], R.to_display(units, ve), err_msg=p)
                assert env[p]["v"].size < got[p]["v"].size / 5
    np.testing.assert_array_equal(env["/steps/log"]["text"], got["/steps/log"]["text"])
    bad = CliRunner().invoke(replay, [str(h5), "--rerun", "off", "--rerun-rate", "0"])
    assert bad.exit_code == 2 and "--rerun-rate" in bad.output and "from 1 to 1000" in bad.output
    assert "Traceback" not in bad.output
    res = CliRunner().invoke(replay, [str(h5), "--rerun", "off"])
    assert res.exit_code == 0 and "rerun off" in res.output


def test_replay_bad_input(tmp_path):
    r = CliRunner().invoke(replay, [str(tmp_path / "missing.h5")])
    assert r.exit_code == 2 and "no such session file" in r.output
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    r = CliRunner().invoke(replay, [str(junk), "--rerun", "off"])
    assert r.exit_code == 2 and "not a meha-rig session" in r.output
    import h5py

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    r = CliRunner().invoke(replay, [str(tmp_path / "other.h5"), "--rerun", "off"])
    assert r.exit_code == 2 and "not a meha-rig session" in r.output
    h5 = write_session(tmp_path)
    r = CliRunner().invoke(replay, [str(h5), "--rerun", "connect"])
    assert r.exit_code == 2 and "--url" in r.output


# ------------------------------------------------------------------ no display


def test_no_display_never_spawns(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not R.has_display() and R.default_sink() == "save"
    assert R.default_sink({"DISPLAY": ":0"}) == "spawn"
    assert R.default_sink({"WAYLAND_DISPLAY": "wayland-0"}) == "spawn"
    calls = []
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(rr, "spawn", lambda *a, **k: calls.append(a))
    with pytest.warns(RuntimeWarning, match="no display"):
        s = R.Stream("spawn", path=tmp_path / "x.rrd")
    assert s.sink == "save" and s.requested_sink == "spawn" and "no display" in s.notes[0]
    s.log_blocks("measured", make_blocks({"p_h": "Pa"}, 0.0, 100, 1))
    st = s.close()
    assert not calls and st.sent_samples > 0
    assert "/measured/pressure/p_h" in read_rrd(tmp_path / "x.rrd")
    h5 = write_session(tmp_path)  # rig replay --rerun spawn: saves
    res = CliRunner().invoke(replay, [str(h5), "--rerun", "spawn"])
    assert res.exit_code == 0 and "no display" in res.output, res.output
    assert not calls and h5.with_suffix(".replay.rrd").is_file()
    with pytest.warns(RuntimeWarning):
        s = R.Stream("spawn")  # nowhere to save: off, not spawn
    assert s.sink == "off"
    s.log_blocks("measured", make_blocks({"p_h": "Pa"}, 0.0, 10, 1))
    s.close()
    assert not calls


# ------------------------------------------------------------------ back-pressure


def test_back_pressure_drops_and_never_blocks(tmp_path):
    # A tiny queue (4 blocks) and a worker that sends at most every 0.5 s: nearly all of the 2000
    # blocks below must be dropped, and log_blocks must stay a queue append. One call is ~10 us;
    # had log_blocks waited for the worker (0.5 s between its sends), 2000 calls would take
    # minutes and one would take ~0.5 s: 10 s in all and 0.4 s for the worst leave a shared
    # 2-core box with a CPU-bound neighbour its scheduling delays (not a speed target).
    s = R.Stream("save", path=tmp_path / "bp.rrd", max_queue_blocks=4, batch_interval_s=0.5)
    blk = make_blocks({"p_h": "Pa"}, 0.0, 1000, 3)[0]
    worst = 0.0
    t0 = time.perf_counter()
    for k in range(2000):
        b = Block("p_h", blk.t_s + k, blk.value, blk.valid, "Pa")
        a = time.perf_counter()
        s.log_blocks("measured", [b])
        worst = max(worst, time.perf_counter() - a)
    elapsed = time.perf_counter() - t0
    st = s.close()
    assert elapsed < 10.0 and worst < 0.4, (elapsed, worst)
    assert st.queued_blocks == 2000
    assert st.dropped_blocks > 1000 and st.dropped_samples == 1000 * st.dropped_blocks
    assert st.dropped_blocks + st.sent_blocks == 2000
    got = read_rrd(tmp_path / "bp.rrd")["/measured/pressure/p_h"]
    assert got["v"].size == st.sent_samples
    # the newest block survived: the oldest are dropped first
    assert got["t_ns"][-1] == ns(blk.t_s[blk.valid][-1] + 1999)


def test_hung_or_failing_viewer_never_reaches_the_caller(tmp_path, monkeypatch):
    # a hung sink: the worker blocks in its first rerun call; the caller does not notice
    gate = __import__("threading").Event()
    monkeypatch.setattr(R.Stream, "_process", lambda self, items: gate.wait(30))
    s = R.Stream(
        "save",
        path=tmp_path / "hung.rrd",
        max_queue_blocks=16,
        batch_interval_s=0.01,
        max_queue_events=100,
    )
    blk = make_blocks({"p_h": "Pa"}, 0.0, 1000, 3)[0]
    t0 = time.perf_counter()
    for _ in range(500):
        s.log_blocks("measured", [blk])
        s.log_step(0, {"vpp_v": 1.0}, t_s=0.0)
    assert time.perf_counter() - t0 < 1.0
    t1 = time.perf_counter()
    st = s.close(timeout=0.5)
    assert time.perf_counter() - t1 < 2.0 and st.dropped_blocks > 400
    assert st.dropped_events >= 390  # the step items are bounded too
    gate.set()
    monkeypatch.undo()

    # every rerun call failing: counted, reported once, never raised
    def boom(*a, **k):
        raise RuntimeError("viewer went away")

    monkeypatch.setattr(rr.RecordingStream, "send_columns", boom)
    monkeypatch.setattr(rr.RecordingStream, "log", boom)
    s = R.Stream("save", path=tmp_path / "fail.rrd", batch_interval_s=0.01)
    for k in range(20):
        s.log_blocks("measured", [Block("p_h", blk.t_s + k, blk.value, blk.valid, "Pa")])
        s.log_step(k, {"vpp_v": 1.0}, t_s=float(k))
        time.sleep(0.002)
    s.log_sweep_point("vpp_v", 1.0, 0.5)
    st = s.close()
    assert st.errors >= 20 and "viewer went away" in st.first_error and st.sent_samples == 0


# ------------------------------------------------------------------ serve


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp) listening on `port`."""
    out = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(f).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, state = parts[1], parts[3]
            if state == "0A" and int(addr.rsplit(":", 1)[1], 16) == port:  # 0A = LISTEN
                out.append(addr.rsplit(":", 1)[0])
    return out


def test_serve_binds_localhost(tmp_path):
    s = R.Stream("serve", port=0)
    assert s.wait_ready(10)
    port = s.port
    st = s.stats
    # rerun's own URL for the server ("/relay" from rerun-sdk 0.47, "/proxy" before)
    assert not st.failed and st.target == f"rerun+http://127.0.0.1:{port}/{relay_path()}"
    if Path("/proc/net/tcp").exists():
        deadline = time.monotonic() + 5
        while not _listening(port) and time.monotonic() < deadline:
            time.sleep(0.05)
        addrs = _listening(port)
        assert addrs and all(a == "0100007F" for a in addrs), addrs  # 127.0.0.1 only
    # a client can stream into it over loopback
    s.log_blocks("measured", make_blocks({"p_h": "Pa"}, 0.0, 100, 1))
    st = s.close()
    assert st.errors == 0 and st.sent_samples > 0
    with pytest.raises(ValueError, match="rerun sink"):
        R.Stream("nowhere")
    with pytest.raises(ValueError, match="rerun\\+http"):
        R.Stream("connect", url="http://example.org")


def test_replay_serve_and_aborted_session(tmp_path):
    steps = [{"frequency_hz": float(f), "vpp_v": 4.0} for f in (100, 200, 300)]
    w = S.SessionWriter(tmp_path, "aborted", steps, {"p_h": "Pa"}, started=T0, autoflush=False)
    w.begin_step(0, t_s=0.0)
    blk = make_blocks({"p_h": "Pa"}, 0.0, 300, 5)[0]
    w.write(0, blk)
    w.end_step(0, "aborted", t_s=0.5)
    h5 = w.close("aborted", "trip: p_h")
    res = CliRunner().invoke(replay, [str(h5), "--rerun", "save", "--rerun-rate", "full"])
    assert res.exit_code == 0, res.output
    got = read_rrd(h5.with_suffix(".replay.rrd"))
    assert got["/steps/setpoints/frequency_hz"]["v"].tolist() == [100.0]  # steps not run: skipped
    assert any("aborted" in x for x in got["/steps/log"]["text"])
    # the session stores p_h in its source's width, float32 (docs/sessions.md)
    np.testing.assert_array_equal(
        got["/measured/pressure/p_h"]["v"],
        blk.value[blk.valid].astype(np.float32).astype(float) / 1e6,
    )
    res = CliRunner().invoke(
        replay, [str(h5), "--rerun", "serve", "--port", "0", "--serve-seconds", "0.2"]
    )
    assert res.exit_code == 0, res.output
    assert "serving rerun+http://127.0.0.1:" in res.output and "0 errors" in res.output


def test_stream_process_checks_its_sink_at_once_and_off_starts_nothing(tmp_path):
    with pytest.raises(ValueError, match="sink must be one of"):
        StreamProcess("nowhere")
    with pytest.raises(ValueError, match="rerun URL must start with"):
        StreamProcess("connect", url="http://example.org")
    s = StreamProcess("off")
    assert s.pid is None and not s.enabled
    s.close()
    w = StreamProcess()  # started early, never opened: closes quietly
    assert w.pid is not None
    st = w.close()
    assert not st.failed and st.sent_blocks == 0
    s = StreamProcess("off")
    s.log_blocks("measured", make_blocks({"p_h": "Pa"}, 0.0, 10, seed=1))
    st = s.close()
    assert st.sink == "off" and st.sent_blocks == 0 and not st.failed


def test_stream_process_that_cannot_set_up_is_reported_failed_not_raised(tmp_path):
    # a save path under a regular file: the child's sink set-up fails; the caller just gets it
    blocker = tmp_path / "file"
    blocker.write_text("x")
    s = StreamProcess("save", path=blocker / "sub" / "x.rrd", batch_interval_s=0.01)
    s.log_blocks("measured", make_blocks({"p_h": "Pa"}, 0.0, 100, seed=2))
    st = s.close()
    assert st.failed and st.errors >= 1 and st.sent_blocks == 0


def test_stream_process_ready_once_its_sink_is_open(tmp_path):
    # the runner waits for this before acquiring: the import of rerun (about a second of CPU)
    # then does not fall in the first steps. The ready message is not taken for the stats
    path = tmp_path / "r.rrd"
    s = StreamProcess("save", path=path, channels={"p_h": "Pa"}, batch_interval_s=0.01)
    assert s.wait_ready(30.0) is True and s.wait_ready(0.0) is True  # (asked twice: the same)
    blocks = make_blocks({"p_h": "Pa"}, 0.0, 100, seed=3)
    s.log_blocks("measured", blocks)
    st = s.close()
    assert not st.failed and st.errors == 0 and st.sent_blocks == len(blocks)
    assert path.stat().st_size > 0


def test_the_stream_s_flow_unit_is_the_model_s():
    from model.units import M3S_TO_LPM
    from rig.live import stream_layout

    assert stream_layout.M3S_TO_LPM == M3S_TO_LPM


def test_saved_stream_sends_few_chunks(tmp_path):
    """Every send_columns call is a chunk, and rerun's file encoder keeps a row per chunk (the
    .rrd footer's index) in memory until the file closes: a saved stream batches for
    SAVE_BATCH_S (a bounded memory growth in a run of hours), a viewer's for LIVE_BATCH_S."""
    assert R.SAVE_BATCH_S >= 1.0 > R.LIVE_BATCH_S
    s = R.Stream("save", path=tmp_path / "few.rrd")
    try:
        assert s.batch_interval_s == R.SAVE_BATCH_S
        assert s.max_queue_blocks == R.SAVE_QUEUE_BLOCKS  # (room for the longer batches)
        t = np.arange(0.0, 4.0, 1e-3)
        for a in range(0, t.size, 100):  # 40 blocks of 0.1 s, given 0.1 s apart
            z = slice(a, a + 100)
            s.log_blocks("measured", [Block("p_h", t[z], t[z], np.ones(100, bool), "Pa")])
            time.sleep(0.1)
    finally:
        st = s.close()
    assert st.sent_samples == t.size and st.send_calls <= 4  # (40 at 0.1 s)
    off = R.Stream("off", batch_interval_s=0.5)
    assert off.batch_interval_s == 0.5 and off.max_queue_blocks == R.LIVE_QUEUE_BLOCKS


def _static_paths(path: Path) -> set[str]:
    return {ch.entity_path for ch in rr.chunk.RrdReader(str(path)).stream() if ch.is_static}


@pytest.mark.parametrize("cls", [R.Stream, StreamProcess], ids=["thread", "process"])
def test_a_saved_stream_goes_on_in_parts(tmp_path, cls):
    """rerun holds a file's footer index (a row per chunk) in memory until the file closes: a
    saved stream closes its .rrd every part_s and goes on in the next part. Every sample is in
    exactly one part, in order; each part opens on its own (`rerun rrd verify`, the series'
    styles in it); the layout is in the first part only (rerun keeps every blueprint sent)."""
    import subprocess
    import sys

    path = tmp_path / "long.rrd"
    s = cls(
        "save",
        path=path,
        channels=RIG,
        batch_interval_s=0.05,
        part_s=0.4,
        recording_name="long run",
    )
    assert s.wait_ready(60)  # (a StreamProcess imports rerun first)
    logged: list[Block] = []
    for k in range(30):  # 30 blocks of 0.1 s of rig time, ~40 ms apart: ~1.2 s of wall time
        b = make_blocks({"p_h": "Pa"}, k * 0.1, 100, seed=k)[0]
        s.log_blocks("measured", [b])
        logged.append(b)
        if k % 10 == 0:
            s.log_step(k // 10, {"frequency_hz": 200.0, "vpp_v": 4.0}, t_s=k * 0.1)
        time.sleep(0.04)
    st = s.close()
    assert st.errors == 0 and st.dropped_blocks == 0 and not st.failed, st
    parts = R.rrd_parts(path)
    # 1.2 s of wall time in parts of 0.4 s: 2 to 4 parts (a batch boundary ends a part). The
    # child of StreamProcess runs at nice 5: beside two CPU-bound processes (load ~6) it took all
    # 30 blocks in one batch, one part. The split is the same Stream's in either flavour and is
    # held to 2-4 on the thread's; the process's parts are held to whole and in order below.
    fewest = 2 if cls is R.Stream else 1
    assert fewest <= st.parts == len(parts) <= 4, (st.parts, parts)
    assert parts[0] == path
    assert len(parts) == 1 or parts[1] == tmp_path / "long.part002.rrd"
    p = "/measured/pressure/p_h"
    t_all = []
    for part in parts:
        ok = subprocess.run(
            [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(part)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert ok.returncode == 0, (part, ok.stderr[-2000:])
        got = read_rrd(part)
        if p in got:
            t_all.append(got[p]["t_ns"])
            assert p in _static_paths(part), part  # the style, again in each part with data
        has_layout = any(e.kind == "blueprint" for e in rr.chunk.RrdReader(str(part)).blueprints())
        assert has_layout == (part == path), part
    b = Block.concat(logged)
    t = np.concatenate(t_all)
    np.testing.assert_array_equal(t, ns(b.t_s[b.valid]))  # all, once each, in order
    assert st.sent_samples == t.size


def test_parts_are_for_files_only(tmp_path):
    s = R.Stream("off", part_s=1.0)
    assert s.part_s is None  # (no file: no parts)
    one = R.Stream("save", path=tmp_path / "one.rrd", part_s=None)
    try:
        assert one.part_s is None  # one file however long the run
    finally:
        assert one.close().parts == 1


@pytest.mark.parametrize("cls", [R.Stream, StreamProcess], ids=["thread", "process"])
def test_a_stream_at_a_rate_sends_the_envelope_and_every_marker(tmp_path, cls):
    """rate_hz (the CLI's default): each series as its min/max envelope (the one
    rig.live.stream_envelope computes from the raw valid samples, whatever the batches), the
    spike in it, every step, event and sweep item as logged; the file passes `rerun rrd verify`."""
    import subprocess
    import sys

    from rig.live.stream_envelope import envelope

    path = tmp_path / "env.rrd"
    s = cls("save", path=path, channels=RIG, batch_interval_s=0.05, rate_hz=R.DEFAULT_RATE_HZ)
    assert s.wait_ready(60)  # (a StreamProcess imports rerun first: seconds on a loaded machine)
    logged: dict[str, list[Block]] = {}
    for k in range(12):  # 12 blocks of 0.25 s: 3 s of rig time, some bins across blocks
        for kind in ("measured", "model"):
            blocks = make_blocks({"p_h": "Pa", "x_L": "m"}, k * 0.25, 250, seed=k + len(kind))
            if k == 5 and kind == "measured":
                blocks[0].value[101] = 3.9e6  # a spike, one sample wide
            s.log_blocks(kind, blocks)
            for b in blocks:
                logged.setdefault(R.entity_path(kind, b.channel, b.units), []).append(b)
        if k % 4 == 0:
            s.log_step(k // 4, {"frequency_hz": 200.0, "vpp_v": 4.0}, t_s=k * 0.25)
            s.log_event(
                f"trip {k}: p_h over its limit", t_s=k * 0.25 + 0.1, level="WARN", step=k // 4
            )
        if k % 4 == 3:
            s.log_step_end(k // 4, "completed", t_s=k * 0.25 + 0.2)
        time.sleep(0.02)
    st = s.close(timeout=60)  # (a generous budget: a loaded machine's nice-5 child is slow)
    assert st.errors == 0 and st.dropped_blocks == 0 and not st.failed, st
    assert st.rate_hz == R.DEFAULT_RATE_HZ
    got = read_rrd(path)
    n_valid = 0
    for p, blocks in logged.items():
        b = Block.concat(blocks)
        te, ve = envelope(b.t_s[b.valid], b.value[b.valid], 1 / R.DEFAULT_RATE_HZ)
        np.testing.assert_array_equal(got[p]["t_ns"], ns(te), err_msg=p)
        np.testing.assert_array_equal(got[p]["v"], R.to_display(b.units, ve), err_msg=p)
        assert got[p]["v"].size <= 2 * (3.0 * R.DEFAULT_RATE_HZ + 2)  # (a part-bin each end)
        n_valid += int(b.valid.sum())
    assert got["/measured/pressure/p_h"]["v"].max() == 3.9  # MPa: the spike is there
    assert st.sent_samples + st.reduced_samples == n_valid and st.sent_samples < n_valid / 5
    text = list(got["/steps/log"]["text"])
    assert sum("begins" in x for x in text) == 3 and sum("completed" in x for x in text) == 3
    assert [x for x in text if x.startswith("trip")] == [
        f"trip {k}: p_h over its limit" for k in (0, 4, 8)
    ]
    ok = subprocess.run(
        [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr[-2000:]
    with pytest.raises(ValueError, match="rate_hz"):
        R.Stream("off", rate_hz=0.0)


def test_a_saved_series_chunk_spans_its_rig_time_whatever_the_wall(tmp_path, monkeypatch):
    """Every chunk costs ~1.4 kB in the .rrd: a saved stream sends a series once its points span
    SAVE_HOLD_S of rig time (here 0.2 s), so a rig slower than the wall (a paced clock on a
    loaded machine) does not make more chunks per second of rig time. Here 0.4 s of rig time
    comes over ~2 s of wall time in batches of 0.2 s: per batch that would be ~10 sends; held,
    2 and the close's (the wall's scheduling may split one more)."""
    monkeypatch.setattr(R, "SAVE_HOLD_S", 0.2)
    s = R.Stream("save", path=tmp_path / "slow.rrd", batch_interval_s=0.2)
    assert s.wait_ready(30)
    logged = []
    for k in range(40):  # 10 ms of rig time every 50 ms of wall time
        b = make_blocks({"p_h": "Pa"}, k * 0.01, 10, seed=k)[0]
        s.log_blocks("measured", [b])
        logged.append(b)
        time.sleep(0.05)
    st = s.close()
    b = Block.concat(logged)
    assert st.errors == 0 and st.sent_samples == int(b.valid.sum())
    assert 1 <= st.send_calls <= 4, st.send_calls
    got = read_rrd(tmp_path / "slow.rrd")["/measured/pressure/p_h"]
    np.testing.assert_array_equal(got["t_ns"], ns(b.t_s[b.valid]))  # all, once each, in order


def test_stream_process_hands_blocks_over_gathered(tmp_path, monkeypatch):
    """The child's CPU went mostly into taking items off its queue (~0.2 ms each): the caller's
    side gathers data blocks for COALESCE_S (or COALESCE_BLOCKS) and hands them over as one item;
    a step or event item hands over what is gathered first. Nothing is lost or reordered."""
    from rig.live import stream_process as SP

    items: list[str] = []
    send = SP.StreamProcess._send
    monkeypatch.setattr(
        SP.StreamProcess,
        "_send",
        lambda self, item, *a: (items.append(item[0]), send(self, item, *a)),
    )
    path = tmp_path / "g.rrd"
    s = StreamProcess("save", path=path, channels={"p_h": "Pa"}, batch_interval_s=0.05)
    assert s.wait_ready(60)
    logged = []
    t0 = time.monotonic()
    for k in range(300):  # 300 calls as fast as the loop goes (well under a second)
        b = make_blocks({"p_h": "Pa"}, k * 0.01, 10, seed=k)[0]
        s.log_blocks("measured", [b])
        logged.append(b)
        if k == 149:
            s.log_event("half way", t_s=1.5, step=0)
    elapsed = time.monotonic() - t0
    st = s.close(timeout=60)
    b = Block.concat(logged)
    assert st.errors == 0 and st.dropped_blocks == 0 and st.sent_samples == int(b.valid.sum())
    n_data = items.count("blocks_of")
    # one per COALESCE_S of the loop's time (and one each side of the event), not one per call
    assert 1 <= n_data <= elapsed / SP.COALESCE_S + 3 < 300, (n_data, elapsed)
    assert items.index("call") > items.index("blocks_of")  # the first 150 went over before it
    got = read_rrd(path)["/measured/pressure/p_h"]
    np.testing.assert_array_equal(got["t_ns"], ns(b.t_s[b.valid]))


def _child(code: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", code])


def test_close_waits_on_for_a_child_still_working_and_not_for_a_hung_one(monkeypatch):
    """StreamProcess.close: past CLOSE_TIMEOUT_S it waits on while the child's CPU time goes
    on (importing rerun and writing a saved stream's tail at nice 5 on a loaded machine took
    longer than 5 s: the .rrd's end was cut), up to CLOSE_WORKING_MAX_S; a child that uses no
    CPU (hung) is given up at CLOSE_TIMEOUT_S. Here the child is a spinning or a sleeping
    process and its answer a pipe written after 3.5 s of a 1.5 s timeout."""
    import multiprocessing as mp
    import threading

    from rig.live import stream_process as SP

    monkeypatch.setattr(SP, "CLOSE_WORKING_MAX_S", 20.0)
    for code, answered in (("while True: pass", True), ("import time; time.sleep(60)", False)):
        proc = _child(code)
        try:
            sp = SP.StreamProcess.__new__(SP.StreamProcess)
            sp._proc = type("P", (), {"pid": proc.pid, "is_alive": lambda self: True})()
            sp._reply, w = mp.Pipe(duplex=False)
            later = threading.Timer(3.5, w.send, args=({"sent_blocks": 7},))
            later.start()
            t0 = time.monotonic()
            got = sp._last_word(time.monotonic() + 1.5)
            took = time.monotonic() - t0
            later.cancel()
            if answered:  # the spinning child: waited for past the timeout, its word taken
                assert got == {"sent_blocks": 7}, took
            else:  # the sleeping one: given up after the timeout and the 1 s look at its CPU
                assert got == {} and took < 3.5, took
        finally:
            proc.kill()
            proc.wait()
