"""drivers/core/children.py: children that ignore Ctrl-C from their first instant, end with their
parent however it ends, and are ended even when hung; rig/session/outfiles.py: outputs never written
through a symlink."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from drivers.core.children import spawning, stop_process
from rig.session.outfiles import (
    OutputExistsError,
    create_new,
    library_file,
    replace_file,
    write_new,
)

from tests.procs import comm, kill_session, running, session_members, sleeper, wait_gone

REPO = Path(__file__).resolve().parents[3]

PARENT = textwrap.dedent("""
    import multiprocessing as mp, os, signal, sys, threading, time
    from drivers.core.children import spawning
    from tests.procs import sleeper
    signal.signal(signal.SIGINT, lambda *a: None)   # a handler (exec resets it in the child)
    print("ready", flush=True)
    time.sleep(0.1)
    def start():
        with spawning() as pdeath:
            p = mp.get_context("spawn").Process(target=sleeper, args=(os.getpid(), pdeath),
                                                daemon=True)
            p.start()
        print(p.pid, pdeath, flush=True)
    if sys.argv[1] == "thread":        # started from a thread that then ends
        t = threading.Thread(target=start); t.start(); t.join()
    else:
        start()
    time.sleep(60)
""")


@pytest.mark.parametrize("where", ["main", "thread"])
def test_child_ignores_ctrl_c_from_its_first_instant_and_ends_with_its_parent(where):
    p = subprocess.Popen(
        [sys.executable, "-c", PARENT, where],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    try:
        assert p.stdout.readline() == "ready\n"
        # Ctrl-C to the whole group every 10 ms from before the child's start until well after
        # (its interpreter's start, its imports and its entry all fall in it)
        child = None
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:
            os.killpg(p.pid, signal.SIGINT)
            time.sleep(0.01)
            if child is None:
                kids = [k for k in session_members(p.pid) if comm(k) == "test-sleeper"]
                if kids:
                    child = kids[0]
                    t_end = min(t_end, time.monotonic() + 1.0)
        assert child is not None, p.stderr.read() if p.poll() is not None else "no child"
        assert running(child) and p.poll() is None
        line = p.stdout.readline().split()
        assert int(line[0]) == child
        # PR_SET_PDEATHSIG only from the main thread: it fires when the starting thread ends
        assert line[1] == ("True" if where == "main" else "False")
        p.kill()  # kill -9 of the parent
        p.wait(10)
        # gone: by the kernel's signal, or the watch of the parent (from a thread); the
        # resource tracker follows once no process holds its pipe. 5 s: the bound
        left = wait_gone(p.pid, 5.0)
        assert not left, left
        err = p.stderr.read()
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    finally:
        p.kill()
        kill_session(p.pid)


def test_stop_process_ends_a_stopped_child():
    ctx = mp.get_context("spawn")
    with spawning() as pdeath:
        p = ctx.Process(target=sleeper, args=(os.getpid(), pdeath), daemon=True)
        p.start()
    try:
        os.kill(p.pid, signal.SIGSTOP)  # hung: SIGTERM stays pending, join never ends
        assert stop_process(p, join_s=0.2, term_s=0.2, kill_s=5.0) == "killed"
        assert not p.is_alive() and p.exitcode == -signal.SIGKILL
    finally:
        if p.is_alive():
            p.kill()


def test_stop_process_lets_a_child_end_by_itself():
    p = mp.get_context("spawn").Process(target=time.sleep, args=(0.0,))
    p.start()
    assert stop_process(p, join_s=30.0) == "exited" and p.exitcode == 0


# ------------------------------------------------------------------------------ output files


def test_create_new_refuses_every_existing_name(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    (tmp_path / "link").symlink_to(victim)
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "file").write_text("old")
    for name in ("link", "dangling", "file"):
        with pytest.raises(OutputExistsError, match=f"{name}: a (symlink|file) of that name"):
            write_new(tmp_path / name, "new")
    assert victim.read_text() == "precious" and not (tmp_path / "nowhere").exists()
    assert (tmp_path / "file").read_text() == "old"
    fd = create_new(tmp_path / "fresh")
    os.close(fd)
    assert (tmp_path / "fresh").stat().st_size == 0


def test_replace_file_replaces_a_link_never_its_target(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    out = tmp_path / "report.html"
    out.symlink_to(victim)
    replace_file(out, "<html/>")
    assert not out.is_symlink() and out.read_text() == "<html/>"
    assert victim.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html", "victim"]


def test_library_file_publishes_the_librarys_file_or_refuses(tmp_path):
    final = tmp_path / "x.rrd"
    with library_file(final) as tmp:
        assert tmp.parent != tmp_path and oct(tmp.parent.stat().st_mode & 0o777) == "0o700"
        fh = open(tmp, "wb")  # the library opens by name and keeps writing
        fh.write(b"head")
    fh.write(b"+tail")
    fh.close()
    assert final.read_bytes() == b"head+tail" and final.stat().st_nlink == 1
    assert [p.name for p in tmp_path.iterdir()] == ["x.rrd"]  # no temporary left
    victim = tmp_path / "victim"
    victim.write_text("precious")
    planted = tmp_path / "y.rrd"
    planted.symlink_to(victim)
    with pytest.raises(OutputExistsError):
        with library_file(planted) as tmp:
            tmp.write_bytes(b"data")
    assert victim.read_text() == "precious" and planted.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["victim", "x.rrd", "y.rrd"]
