"""Session files as other programs meet them: HDF5 1.10's tools, a crash's SWMR flag cleared by
`rig recover` / `rig sessions`, untrusted files given to every command that reads sessions."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from rig import session as S
from rig.cli import main as rig_cli

from tests.rig.session.test_store import T0, _run_and_kill

REPO = Path(__file__).resolve().parents[3]
H5DUMP, H5LS = shutil.which("h5dump"), shutil.which("h5ls")
needs_tools = pytest.mark.skipif(
    H5DUMP is None or H5LS is None,
    reason="HDF5's command-line tools are not installed "
    "(Debian: apt-get install hdf5-tools; .ci/run does)",
)


def write_session(directory: Path, steps: int = 3, n: int = 2000) -> Path:
    """A closed session with the runner's kinds: CAN channels, the flow meter, model, residual."""
    chans = {"p_ch": "Pa", "p_h": "Pa", "x_L": "m", "i_coil": "A", "flow": "m^3/s"}
    twin = {"p_ch": "Pa", "p_h": "Pa"}
    plan = [
        {
            "frequency_hz": 200.0,
            "vpp_v": 4.0,
            "bias_v": 2.0,
            "accumulator_pa": 4e5,
            "load_kg": float(k),
            "settle_s": 1.0,
            "measure_s": 1.0,
        }
        for k in range(steps)
    ]
    w = S.SessionWriter(
        directory,
        "files",
        plan,
        chans,
        model=twin,
        residual=twin,
        results={"flow_lpm": "L/min"},
        started=T0,
        autoflush=False,
    )
    rng = np.random.default_rng(1)
    for i in range(steps):
        w.begin_step(i, t_s=2.0 * i)
        t = 2.0 * i + np.arange(n) * 1e-3
        for c in chans:
            tt = t[::67] if c == "flow" else t
            w.write_block(i, "channels", c, tt, np.round(rng.normal(size=tt.size) * 1e4) * 10)
        for kind in ("model", "residual"):
            for c in twin:
                w.write_block(i, kind, c, t, rng.normal(size=n) * 1e5)
        w.end_step(i, "completed", results={"flow_lpm": 1.0 + i}, t_s=2.0 * i + 2.0)
    return w.close("completed")


def _run(tool: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([tool, *args], capture_output=True, text=True, timeout=60)


# ---------------------------------------------------------------- HDF5 1.10's tools


@needs_tools
def test_h5dump_and_h5ls_read_a_real_session(tmp_path):
    path = write_session(tmp_path)
    head = _run(H5DUMP, "-H", str(path))
    assert head.returncode == 0 and not head.stderr, head.stderr
    assert 'DATASET "channels.can"' in head.stdout and "H5T_IEEE_F32LE" in head.stdout
    ls = _run(H5LS, "-r", str(path))
    assert ls.returncode == 0 and not ls.stderr, ls.stderr
    assert "/steps/002/twin.can" in ls.stdout and "/state " in ls.stdout
    # the data too, through the filters (shuffle, deflate, fletcher32): step 1's first row
    data = _run(H5DUMP, "-d", "/steps/001/channels.can", "-c", "1", str(path))
    assert data.returncode == 0 and not data.stderr, data.stderr
    assert "DATA {" in data.stdout and "(0): {" in data.stdout
    # and the whole of a small session, every dataset through its filters (layout 5's stamps)
    small = write_session(tmp_path / "small", steps=1, n=50)
    full = _run(H5DUMP, str(small))
    assert full.returncode == 0 and not full.stderr, full.stderr
    assert '"time:tick"' in full.stdout and 'ATTRIBUTE "time_tick_s"' in full.stdout


# ---------------------------------------------------------------- a crash's SWMR flag


def test_recover_of_an_hdf5_file_that_is_no_session_is_exit_2(tmp_path):
    f = tmp_path / "plain.h5"
    with h5py.File(f, "w") as h:
        h["x"] = [1.0]
    res = CliRunner().invoke(rig_cli, ["recover", str(f)])
    # was "nothing to recover (closed cleanly)", exit 0: as if it were a session
    assert res.exit_code == 2 and "not a meha-rig session" in res.output, res.output


def test_recover_clears_the_flag_of_a_session_killed_with_sigkill(tmp_path):
    path, done, flushed = _run_and_kill(tmp_path, 1, 0.0)
    assert S.superblock(path).swmr_writing
    with pytest.raises(OSError):  # what a plain HDF5 reader says ...
        h5py.File(path, "r").close()
    reserve = path.parent / f".{path.name}.reserve"  # the writer's room for a full disk
    assert reserve.exists()
    res = CliRunner().invoke(rig_cli, ["recover", str(path)])
    assert res.exit_code == 0, res.output
    assert "SWMR flag cleared" in res.output and "crashed" in res.output
    assert not reserve.exists()  # given back
    assert not S.superblock(path).swmr_writing and S.superblock(path).checksum_ok
    with h5py.File(path, "r") as f:  # ... and after: it opens, with its data
        assert f.attrs["layout"] == "meha-rig session"
    with S.open(path) as r:  # still a crashed session, every step there
        assert r.status == "crashed"
        assert [s.status for s in r.steps[: done + 1]] == ["completed"] * (done + 1)
        assert len(r.step(done)) == 30_000
    if H5DUMP:
        assert _run(H5DUMP, "-H", str(path)).returncode == 0
    res = CliRunner().invoke(rig_cli, ["recover", str(path)])  # a second time: nothing to do
    assert res.exit_code == 0 and "nothing to recover" in res.output


def _set_recorded_end(path: Path, eof: int) -> None:
    """Write `eof` into the superblock's end-of-file address (v2/v3), its checksum redone."""
    sb = S.superblock(path)
    with path.open("r+b") as fh:
        fh.seek(sb.offset)
        head = bytearray(fh.read(96))
        so, n = head[9], 12 + 4 * head[9]
        head[12 + 2 * so : 12 + 3 * so] = eof.to_bytes(so, "little")
        head[n : n + 4] = S.lookup3(bytes(head[:n])).to_bytes(4, "little")
        fh.seek(sb.offset)
        fh.write(bytes(head[: n + 4]))


@pytest.mark.parametrize("short_by", [1000, 8000])
def test_recover_moves_a_recorded_end_left_behind_the_chunks_on(tmp_path, short_by):
    """A writer killed between writing a chunk and its next superblock flush: fresh-clone CI met
    one whose recorded end was 8,874 bytes short of a chunk its index held (eoa 986564, chunk at
    995438: "addr overflow" on every read of that step after `rig recover`). Here the same state
    is made by hand from a killed writer's file: its recorded end moved back by `short_by`."""
    path, done, _flushed = _run_and_kill(tmp_path, 1, 0.0)
    sb = S.superblock(path)
    _set_recorded_end(path, sb.size - sb.base - short_by)
    res = CliRunner().invoke(rig_cli, ["recover", str(path)])
    assert res.exit_code == 0 and "SWMR flag cleared" in res.output, res.output
    after = S.superblock(path)
    assert after.eof == after.size - after.base and after.checksum_ok and not after.swmr_writing
    with S.open(path) as r:  # every step listed, the last one whole, nothing said damaged
        assert r.status == "crashed" and len(r.steps) == 40
        assert [s.status for s in r.steps[: done + 1]] == ["completed"] * (done + 1)
        assert len(r.step(done)) == 30_000
        assert all(s.n_samples >= 0 for s in r.steps)


def test_rig_sessions_recovers_crashed_sessions_and_says_so(tmp_path):
    path, _done, _flushed = _run_and_kill(tmp_path, 1, 0.0)
    res = CliRunner().invoke(rig_cli, ["sessions", str(path.parent)])
    assert res.exit_code == 0, res.output
    assert "crashed" in res.output and f"recovered {path.name}" in res.output
    h5py.File(path, "r").close()
    res = CliRunner().invoke(rig_cli, ["sessions", str(path.parent)])
    assert "crashed" in res.output and "recovered" not in res.output  # once is enough


def test_rig_sessions_removes_what_killed_writers_left(tmp_path):
    path = write_session(tmp_path, steps=1, n=10)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    pid = int(dead.stdout)  # a pid that has ended
    left = [tmp_path / f".{path.name}.{pid}.compact.part", tmp_path / f".{path.name}.{pid}.0.part"]
    alive = tmp_path / f".{path.name}.{os.getpid()}.compact.part"  # this process: running
    for q in (*left, alive):
        q.write_bytes(b"x")
    res = CliRunner().invoke(rig_cli, ["sessions", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert all(f"removed {q.name}" in res.output for q in left)
    assert not any(q.exists() for q in left) and alive.exists() and path.exists()


def test_rig_sessions_clears_the_control_file_of_a_dead_run(tmp_path):
    import json
    import socket

    path = write_session(tmp_path, steps=1, n=10)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    host = socket.gethostname()
    stale = tmp_path / f".{path.name}.run"  # what a run killed with -9 leaves
    stale.write_text(json.dumps({"pid": int(dead.stdout), "host": host, "session": str(path)}))
    request = tmp_path / f".{path.name}.request"
    request.write_text("{}")
    live = tmp_path / ".other.h5.run"  # a run of this very process: alive, kept
    live.write_text(json.dumps({"pid": os.getpid(), "host": host, "session": "other.h5"}))
    res = CliRunner().invoke(rig_cli, ["sessions", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert f"removed {stale.name}" in res.output and "gone" in res.output
    assert not stale.exists() and not request.exists() and live.exists()


def test_recover_leaves_a_live_session_alone(tmp_path):
    w = S.SessionWriter(tmp_path, "live", [{"vpp_v": 1.0}], {"p_h": "Pa"})
    try:
        w.write_block(0, "channels", "p_h", [0.0, 1e-3], [1.0, 2.0])
        w.flush()
        res = S.recover(w.path)
        assert not res.cleared and "still running" in res.message
        assert S.superblock(w.path).swmr_writing
    finally:
        w.close()
    assert not S.recover(w.path).cleared


def test_lookup3_is_hdf5_s_checksum():
    """The superblock's checksum as HDF5 wrote it, recomputed (and the published test vectors
    of lookup3's hashlittle: "" -> 0xdeadbeef, "Four score and seven years ago" -> 0x17770551)."""
    assert S.lookup3(b"") == 0xDEADBEEF
    assert S.lookup3(b"Four score and seven years ago") == 0x17770551


# ---------------------------------------------------------------- untrusted files


def _truncated(src: Path, dst: Path) -> None:
    shutil.copy(src, dst)
    os.truncate(dst, dst.stat().st_size // 2)


def _corrupted(src: Path, dst: Path) -> None:
    """Bytes overwritten in the first chunk of a step's table, as a bad disk block would."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r") as f:
        info = f["steps/001/channels.can"].id.get_chunk_info(0)
    with dst.open("r+b") as fh:
        fh.seek(info.byte_offset + info.size // 3)
        fh.write(bytes(range(64)))


def _foreign(_src: Path, dst: Path) -> None:
    with h5py.File(dst, "w") as f:
        f["x"] = np.arange(10)


def _random(_src: Path, dst: Path) -> None:
    dst.write_bytes(np.random.default_rng(3).bytes(200_000))


def _crafted(src: Path, dst: Path) -> None:
    """A whole HDF5 file with the session layout's attributes whose /summary is a string array."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        del f["summary"]
        f["summary"] = np.array([b"a", b"b"])


BAD = {
    "crafted": (_crafted, "/summary is not a table"),
    "truncated": (_truncated, "truncated"),
    "corrupted": (_corrupted, "damaged"),
    "foreign": (_foreign, "not a meha-rig session"),
    "random": (_random, "not an HDF5 file"),
}
COMMANDS = {
    "report": ["report", "{f}", "--out", "{d}/report.html", "--workers", "1"],
    "replay": ["replay", "{f}", "--rerun", "off"],
    "fit": ["fit", "{f}", "--params", "fn_amp", "--out", "{d}/fitted.yaml", "--workers", "1"],
    "sessions": ["sessions", "{f}"],
    "export": ["export", "{f}", "--format", "csv", "--out", "{d}/x.csv"],
    "trend": ["trend", "{f}", "--params", "k_R"],
}


@pytest.fixture(scope="module")
def good_session(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("good"))


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("damage", list(BAD))
def test_untrusted_files_give_one_line_and_exit_2(tmp_path, good_session, command, damage):
    make, said = BAD[damage]
    bad = tmp_path / f"{damage}.h5"
    make(good_session, bad)
    args = [a.format(f=bad, d=tmp_path) for a in COMMANDS[command]]
    # never a hang (a truncated file once hung report and replay > 30 s). The requirement,
    # an answer within 10 s, is measured by benchmarks/bad_input.py, not here: this bound only
    # catches a hang (1.5 s quiet, but over 10 s seen at load 4-5 on this 2-core machine)
    proc = subprocess.run(
        [sys.executable, "-m", "rig", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    err = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(err) == 1 and said in err[0] and bad.name in err[0], proc.stderr


def test_the_good_session_passes_those_commands_checks(good_session):
    with S.open(good_session) as s:
        s.check()
        assert s.status == "completed" and s.steps_done == 3


# ---------------------------------------------------------------- the size, before a run


def test_estimate_is_an_upper_bound_and_free_space_is_checked(tmp_path):
    path = write_session(tmp_path, steps=3, n=2000)
    chans = ("p_ch", "p_h", "x_L", "i_coil", "flow")
    clocks = S.default_clocks(chans)
    steps = [{"settle_s": 1.0, "measure_s": 1.0}] * 3
    est = S.estimate_session_bytes(steps, clocks, model=("p_ch", "p_h"), residual=("p_ch", "p_h"))
    # noise compresses little: the estimate (uncompressed widths + overheads) must still bound it
    assert path.stat().st_size <= est
    ok = S.check_free_space(tmp_path, est)
    assert ok.ok and ok.needed_bytes == est + S.RESERVE_BYTES and "MB free" in ok.message
    huge = S.check_free_space(tmp_path / "not" / "yet", 1 << 60)
    assert not huge.ok and "not enough space" in huge.message


# ---------------------------------------------------------------- earlier layouts


def test_a_layout_2_session_reads_as_before(tmp_path):
    """Sessions written before layout 3 (three float64 datasets per channel and step) keep
    reading through the same API (here one made by hand in that layout)."""
    path = tmp_path / "old.h5"
    t = np.arange(5) * 1e-3
    with h5py.File(path, "w") as f:
        f.attrs.update(
            {
                "layout": "meha-rig session",
                "layout_version": 2,
                "protocol": "old",
                "started": "2026-12-01T00:00:00.000Z",
                "n_steps": 1,
                "channels": '{"channels": {"p_h": "Pa"}}',
                "results": "{}",
            }
        )
        st = np.zeros(1, S._STATE_DT)
        st["status"], st["steps_done"] = b"completed", 1
        f["state"] = st
        f["summary"] = np.zeros(0, [("index", "i4"), ("status", "S16")])
        f["events"] = np.zeros(0, S._EVENT_DT)
        f.create_group("meta")["protocol.yaml"] = "name: old\n"
        g = f.create_group("steps/000")
        g.attrs["frequency_hz"] = 200.0
        c = g.create_group("channels/p_h")
        c["time"], c["value"], c["valid"] = t, np.arange(5.0), np.array([1, 1, 0, 1, 1], "u1")
        c["value"].attrs["units"] = "Pa"
    with S.open(path) as s:
        s.check()
        assert s.layout_version == 2 and s.status == "completed"
        assert s.step_channels(0) == {"channels": ["p_h"]} and s.steps[0].n_samples == 5
        ch = s.channel(0, "p_h")
        np.testing.assert_array_equal(ch.t_s, t)
        assert ch.units == "Pa" and ch.valid.tolist() == [True, True, False, True, True]
        assert s.step(0)["p_h"].isna().tolist() == [False, False, True, False, False]
        assert s.files["protocol.yaml"] == "name: old\n"
