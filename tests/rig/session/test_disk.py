"""A session on a disk that fills, for real: a 4 MB tmpfs, a writer in its own process (so that
a crash at its exit, as h5py's ObjectID.__dealloc__ after "No space left on device" was, shows
as its exit code)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import h5py
import pytest

from rig import session as S

REPO = Path(__file__).resolve().parents[3]

CHILD = textwrap.dedent("""\
    import sys, numpy as np
    from rig import session as S
    out, mode = sys.argv[1], sys.argv[2]
    chans = {c: "Pa" for c in ("p_ch", "p_h", "p_l", "p_acc")}
    chans.update({"x_L": "m", "v_L": "m/s", "i_coil": "A", "u_coil": "V"})
    steps = [{"frequency_hz": 200.0, "vpp_v": 4.0, "settle_s": 1.0, "measure_s": 1.0}] * 200
    kw = {"reserve_bytes": 0} if mode == "raw" else {}
    w = S.SessionWriter(out, "full", steps, chans, flush_interval_s=0.2, **kw)
    if mode == "raw":            # no free-space check: HDF5 itself meets ENOSPC
        w._space_needed = lambda: 0
    print("PATH", w.path, flush=True)
    rng = np.random.default_rng(0)
    try:
        for i in range(len(steps)):
            w.begin_step(i, t_s=2.0 * i)
            total = 0
            for b in range(20):
                t = 2.0 * i + (total + np.arange(100)) * 1e-3
                for c in chans:          # noise: it hardly compresses, the disk fills fast
                    w.write_block(i, "channels", c, t, rng.normal(size=100))
                total += 100
                if b % 5 == 4:
                    w.flush()
                    print("FLUSHED", i, total, flush=True)
                if mode == "filler" and i == 2 and b == 0:
                    print("FILL", flush=True)
                    sys.stdin.readline()             # the test fills the disk meanwhile
            w.end_step(i, "completed")
            print("DONE", i, flush=True)
    except S.SessionDiskFull as e:
        print("FULL", e.step, str(e), flush=True)
        try:
            w.write_block(e.step, "channels", "p_h", [1e6], [0.0])
        except S.SessionDiskFull as again:
            print("AGAIN", type(again).__name__, flush=True)
        print("CLOSE", w.close("failed", "x"), flush=True)      # closed already: no error
    print("EXIT", flush=True)
""")


@pytest.fixture
def small_disk(tmp_path):
    d = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    d.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(d)], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(
            f"cannot mount a 4 MB tmpfs here ({r.stderr.strip() or r.returncode}): "
            f"the full disk needs root or a user namespace"
        )
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _run(disk: Path, mode: str) -> tuple[int, dict, Path | None, str]:
    script = disk.parent / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(disk), mode],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    seen: dict = {"FLUSHED": {}, "DONE": -1}
    path = None
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            parts = line.split()
            if parts[0] == "PATH":
                path = Path(parts[1])
            elif parts[0] == "FLUSHED":
                seen["FLUSHED"][int(parts[1])] = int(parts[2])
            elif parts[0] == "DONE":
                seen["DONE"] = int(parts[1])
            elif parts[0] == "FILL":  # another program takes the free space
                fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
                try:
                    while os.write(fd, b"\0" * 65536):
                        pass
                except OSError:  # ENOSPC: the disk is full
                    pass
                finally:
                    os.close(fd)
                proc.stdin.write("\n")
                proc.stdin.flush()
            elif parts[0] in ("FULL", "AGAIN", "CLOSE"):
                seen[parts[0]] = line.strip()
        err = proc.stderr.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, seen, path, "".join(lines) + err


@pytest.mark.parametrize("mode", ["grow", "filler", "raw"])
def test_a_full_disk_is_one_typed_error_and_a_valid_file(small_disk, mode):
    """grow: the session fills the disk itself; filler: another program takes the free space
    between two flushes; raw: no free-space check and no reserve, HDF5 itself meets ENOSPC."""
    code, seen, path, out = _run(small_disk, mode)
    assert code == 0, out  # no SIGSEGV (-11) at exit, no traceback
    assert "Traceback" not in out
    m = re.match(
        r"FULL (-?\d+) no space left on (\S+): session kept up to step (\d+)$", seen.get("FULL", "")
    )
    assert m, out
    step = int(m.group(1))
    assert m.group(2) == str(small_disk) and int(m.group(3)) == step
    assert seen.get("AGAIN") == "AGAIN SessionDiskFull" and seen.get("CLOSE"), out
    assert step == seen["DONE"] + 1  # the step being written when the disk filled
    assert path is not None and path.is_file()
    assert not list(small_disk.glob(".*reserve")) and not list(small_disk.glob(".*part"))
    (small_disk / "filler").unlink(missing_ok=True)
    if mode != "raw":  # closed: plain HDF5 readers open it
        assert not S.superblock(path).swmr_writing
        h5py.File(path, "r").close()
    with S.open(path) as s:  # valid up to its last flush, every chunk sound
        s.check()
        assert [st.status for st in s.steps[:step]] == ["completed"] * step
        assert len(s.step(step - 1)) == 2000 if step else True
        kept = len(s.step(step)) if s.steps[step].n_samples else 0
        assert kept >= seen["FLUSHED"].get(step, 0) if mode != "raw" else kept >= 0
        if mode != "raw":
            assert s.status == "failed" and s.reason.startswith("no space left on")
            # incomplete; or completed, when the disk filled as its end was being flushed
            assert s.steps[step].status in ("incomplete", "completed")


def test_rig_run_refuses_a_session_that_cannot_fit(small_disk):
    """Before it connects anything: sweep_200Hz's session may need up to ~11 MB
    (estimate_session_bytes, twin on), the 4 MB disk cannot hold it: bad input, exit 2."""
    from click.testing import CliRunner

    from rig.cli import main

    res = CliRunner().invoke(
        main,
        ["run", "sweep_200Hz.yaml", "--fast", "--yes", "--rerun", "off", "--out", str(small_disk)],
    )
    assert res.exit_code == 2, res.output
    assert "not enough space" in res.output and str(small_disk) in res.output
    assert "connected" not in res.output and not list(small_disk.iterdir())
