"""Signals to a real `rig run` (a subprocess in a session of its own) at several moments, and its
children killed or hung mid-run: exit 130 (or the run's own outcome for a child), a message, no
traceback, the session marked, and nothing of the run left running.

Bounds used below (functional, not speeds: each is the issue's requirement, on a machine that
may be loaded by other work):
- EXIT_AFTER_LAST_LINE_S = 5: every `rig` command exits within 5 s of its last line;
- LEFT_AFTER_S = 5: nothing of the run (children, multiprocessing's resource tracker) is left
  5 s after the rig's process has ended, however it ended.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import time
from pathlib import Path

import pytest

from rig import session as S

from tests.procs import RigRun, wait_gone

REPO = Path(__file__).resolve().parents[3]
SMOKE = REPO / "protocols" / "smoke.yaml"
EXIT_AFTER_LAST_LINE_S = 5.0
LEFT_AFTER_S = 5.0


def sessions(d: Path) -> list[Path]:
    return sorted(Path(d).glob("*.h5"))


def ended_cleanly(run: RigRun, *, tracebacks_allowed: bool = False) -> None:
    """The exit came promptly after the last line and nothing of the run is left."""
    assert run.last_line_to_exit_s() < EXIT_AFTER_LAST_LINE_S, (
        run.last_line_to_exit_s(),
        run.stdout,
        run.stderr,
    )
    left = wait_gone(run.pid, LEFT_AFTER_S)
    run.kill()
    assert not left, f"left running: {left}"
    if not tracebacks_allowed:
        assert "Traceback" not in run.stderr and "KeyboardInterrupt" not in run.stderr, run.stderr


def test_sigterm_before_connecting_exits_130_with_nothing_written(tmp_path):
    run = RigRun([SMOKE, "--fast", "--out", tmp_path / "out"], cwd=tmp_path)
    run.wait_line(r"sensor silent", 60)  # the limits printed: the twin starts next
    run.signal(signal.SIGTERM)
    rc = run.wait(60)
    assert rc == 130, (run.stdout, run.stderr)
    assert "stopping: terminated (SIGTERM)" in run.stderr
    assert "no session was written" in run.stderr and not sessions(tmp_path / "out")
    ended_cleanly(run)


def test_ctrl_c_to_the_group_while_connecting(tmp_path):
    """Real time: the simulated rig's process exists, the rig is connecting to it. The Ctrl-C
    reaches every process of the group: only the rig's acts on it."""
    run = RigRun([SMOKE, "--clock", "wall", "--out", tmp_path / "out"], cwd=tmp_path)
    run.wait_child("meha-sim", 60)
    run.signal(signal.SIGINT, group=True)
    rc = run.wait(60)
    assert rc == 130, (run.stdout, run.stderr)
    assert "stopping: interrupted by operator while connecting the rig" in run.stderr
    assert not sessions(tmp_path / "out")
    ended_cleanly(run)


def test_ctrl_c_while_the_model_compiles(tmp_path):
    """A first run on a machine compiles the plant's and the twin's model (numba, tens of
    seconds; an empty cache here makes it so): a Ctrl-C 2 s into it is honoured at once."""
    run = RigRun(
        [SMOKE, "--fast", "--out", tmp_path / "out"],
        cwd=tmp_path,
        env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")},
    )
    # the compile is announced (rig/cli/model.py ensure_model_compiled) before the twin starts
    run.wait_line(r"compiling the model", 60, stream="stderr")
    time.sleep(2.0)
    assert not any("connected in" in line for _, line in run.out), run.stdout  # still compiling
    run.signal(signal.SIGINT, group=True)
    rc = run.wait(60)
    assert rc == 130, (run.stdout, run.stderr)
    assert "stopping: interrupted by operator" in run.stderr and not sessions(tmp_path / "out")
    ended_cleanly(run)


def test_ctrl_c_right_after_connected(tmp_path):
    """The moment a user saw ignored (the run carried on, exit 0) or exit 1: either set-up is
    cut short (no session) or the runner stops before its first step (session aborted)."""
    run = RigRun([SMOKE, "--fast", "--out", tmp_path / "out"], cwd=tmp_path)
    run.wait_line(r"^connected in ", 60)
    run.signal(signal.SIGINT, group=True)
    rc = run.wait(60)
    assert rc == 130, (run.stdout, run.stderr)
    assert "stopping" in run.stderr and "interrupted by operator" in run.stderr
    assert "safe state: generator output off, amplifier standby" in run.stdout
    for path in sessions(tmp_path / "out"):
        with S.open(path) as s:
            assert s.status == "aborted" and s.reason == "interrupted by operator"
    ended_cleanly(run)


def test_ctrl_c_mid_step_then_sigterm_during_the_safe_state(tmp_path):
    run = RigRun([SMOKE, "--clock", "wall", "--out", tmp_path / "out"], cwd=tmp_path)
    run.wait_line(r"^\[1/3\] ", 60)
    run.signal(signal.SIGINT, group=True)
    time.sleep(0.05)
    run.signal(signal.SIGTERM)  # while it stops: it cannot skip the cleanup
    rc = run.wait(60)
    assert rc == 130, (run.stdout, run.stderr)
    assert "stopping: putting the rig in its safe state" in run.stderr
    assert "still stopping" in run.stderr
    assert "safe state: generator output off, amplifier standby" in run.stdout
    [path] = sessions(tmp_path / "out")
    with S.open(path) as s:
        assert s.status == "aborted" and s.reason == "interrupted by operator"
        assert s.steps_done >= 1
    ended_cleanly(run)


def test_kill_9_during_set_up_leaves_no_process(tmp_path):
    """The twin is warming up (it used to read its parent's pid only after that) and the
    simulated rig is starting: kill -9 of the rig."""
    run = RigRun([SMOKE, "--clock", "wall", "--out", tmp_path / "out"], cwd=tmp_path)
    run.wait_child("meha-twin", 60)
    run.wait_child("meha-sim", 60)
    run.signal(signal.SIGKILL)
    assert run.wait(60) == -signal.SIGKILL
    left = wait_gone(run.pid, LEFT_AFTER_S)
    run.kill()
    assert not left, f"left running: {left}"


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["killed", "hung"])
@pytest.mark.parametrize("child", ["meha-sim", "meha-twin", "rerun-stream"])
def test_a_child_that_dies_or_hangs_mid_run(tmp_path, child, sig):
    """The run goes on without the twin or the stream (the session says what happened to them)
    and stops on a trip or a failure without its simulated instruments; either way it exits
    promptly after its last line, and nothing is left running (a hung child is killed)."""
    run = RigRun(
        [SMOKE, "--clock", "wall", "--rerun", "save", "--out", tmp_path / "out"], cwd=tmp_path
    )
    pid = run.wait_child(child, 60)
    run.wait_line(r"^\[1/3\] ", 60)
    os.kill(pid, sig)
    rc = run.wait(120)
    [path] = sessions(tmp_path / "out")
    with S.open(path) as s:
        status = s.status
        twin = [json.loads(m) for m in s.events.loc[s.events["kind"] == "twin", "message"]]
    if child == "meha-sim":
        # the simulated instruments are gone or silent: a trip (3) or a failure (1)
        assert rc in (1, 3) and status in ("aborted", "failed"), (rc, status, run.stderr)
    else:
        # the run completes; or, on this 2-core machine shared with other work (load average
        # 5-7 seen), a real-time stall of acquisition trips the CAN heartbeat (0.3 s): that trip,
        # unrelated to the child, is the only other outcome accepted
        stall = rc == 3 and status == "aborted" and "trip: sensor silent" in run.stderr
        assert (rc == 0 and status == "completed") or stall, (rc, status, run.stdout, run.stderr)
        assert twin, "the twin's and stream's statistics are on record"
        if child == "meha-twin" and sig == signal.SIGKILL:
            assert any("the twin's process ended" in e for e in twin[-1]["twin_errors"]), twin
        if child == "rerun-stream":
            assert twin[-1]["stream"]["failed"] or twin[-1]["stream"]["notes"], twin
    # the drivers' threads print tracebacks when the simulated instruments vanish under them
    # (drivers/bench/rig.py pollers, outside this test's subject): allowed for that child only
    ended_cleanly(run, tracebacks_allowed=(child == "meha-sim"))


def test_a_planted_rrd_symlink_is_never_written_through(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    # the session's name is its start time to the second: plant every name of the next 2 min
    now = dt.datetime.now(dt.UTC)
    planted = [
        out / ((now + dt.timedelta(seconds=k)).strftime("%Y%m%dT%H%M%SZ") + "_smoke.rrd")
        for k in range(-2, 120)
    ]
    for p in planted:
        p.symlink_to(victim)
    run = RigRun([SMOKE, "--fast", "--no-twin", "--rerun", "save", "--out", out], cwd=tmp_path)
    rc = run.wait(120)
    assert rc == 0, (run.stdout, run.stderr)  # the stream is best effort: the run goes on
    assert victim.read_text() == "precious"
    assert all(p.is_symlink() and p.resolve() == victim for p in planted)
    [path] = sessions(out)
    assert path.with_suffix(".rrd") in planted  # the name was taken, and refused
    assert "a symlink of that name exists already" in run.stderr
    ended_cleanly(run)


def test_rig_devices_ctrl_c_while_connecting(tmp_path):
    run = RigRun(["devices"], cwd=tmp_path, command=("-m", "rig"))
    run.wait_child("meha-sim", 60)
    run.signal(signal.SIGINT, group=True)
    rc = run.wait(60)
    assert rc == 130, (run.stdout, run.stderr)
    assert "aborted: interrupted by operator; nothing was changed" in run.stderr
    ended_cleanly(run)
