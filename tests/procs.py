"""Process helpers for tests that check what a rig leaves running (Linux /proc), and a rig run
in a subprocess with its output lines timed."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time


def running(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except OSError:
                pass
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")[:200]
    except OSError:
        return "?"


def comm(pid: int) -> str:
    """The process's name (/proc/PID/comm: the children name themselves meha-twin, meha-sim,
    rerun-stream)."""
    try:
        with open(f"/proc/{pid}/comm") as f:
            return f.read().strip()
    except OSError:
        return "?"


def session_members(sid: int) -> list[int]:
    """Every live (not zombie) process of session `sid`: a process started with
    start_new_session=True and everything it started, however re-parented (none of ours calls
    setsid)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z" and int(fields[3]) == sid:
                out.append(int(d))
    return out


def wait_gone(sid: int, timeout_s: float) -> dict[int, str]:
    """Wait up to timeout_s for session `sid` to have no process; returns what is left
    (pid -> name and command line)."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = session_members(sid)
        if not left or time.monotonic() >= deadline:
            return {p: f"{comm(p)}: {cmdline(p)}" for p in left}
        time.sleep(0.05)


def kill_session(sid: int) -> None:
    """SIGKILL whatever is left of session `sid` (a failed test leaves nothing behind)."""
    for p in session_members(sid):
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


class RigRun:
    """`python -m rig.cli.run ARGS` (or another `command`) in a session of its own (so that every process it starts can
    be found, and the terminal's Ctrl-C, sent to its process group, simulated), its stdout and
    stderr read line by line with their arrival times."""

    def __init__(
        self,
        args: list,
        cwd: str | os.PathLike,
        env: dict[str, str] | None = None,
        command: tuple[str, ...] = ("-m", "rig.cli.run"),
    ) -> None:
        # this checkout's code, whatever is installed
        repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        path = os.pathsep.join(p for p in (repo, os.environ.get("PYTHONPATH", "")) if p)
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=path, **(env or {}))
        self.t0 = time.monotonic()
        self.p = subprocess.Popen(
            [sys.executable, *command, *map(str, args)],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        self.pid = self.p.pid
        self.out: list[tuple[float, str]] = []
        self.err: list[tuple[float, str]] = []
        self._new = threading.Condition()
        self._readers = [
            threading.Thread(target=self._read, args=(s, d), daemon=True)
            for s, d in ((self.p.stdout, self.out), (self.p.stderr, self.err))
        ]
        for t in self._readers:
            t.start()
        self.exit_t: float | None = None

    def _read(self, stream, dest) -> None:
        for line in stream:
            with self._new:
                dest.append((time.monotonic(), line))
                self._new.notify_all()

    @property
    def stdout(self) -> str:
        return "".join(line for _, line in self.out)

    @property
    def stderr(self) -> str:
        return "".join(line for _, line in self.err)

    def wait_line(self, pattern: str, timeout_s: float, stream: str = "stdout") -> None:
        """Until a line of `stream` (stdout or stderr) matches `pattern` (AssertionError if not
        within timeout_s)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        lines = self.out if stream == "stdout" else self.err
        with self._new:
            while not any(rx.search(line) for _, line in lines):
                if self.p.poll() is not None and not any(t.is_alive() for t in self._readers):
                    break
                if (
                    not self._new.wait(max(0.0, min(0.1, deadline - time.monotonic())))
                    and time.monotonic() >= deadline
                ):
                    break
            else:
                return
        self.kill()
        raise AssertionError(
            f"{pattern!r} not seen; stdout:\n{self.stdout}\nstderr:\n{self.stderr}"
        )

    def wait_child(self, name: str, timeout_s: float) -> int:
        """Until a process named `name` runs in the run's session; its pid."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for p in session_members(self.pid):
                if comm(p) == name:
                    return p
            if self.p.poll() is not None:
                break
            time.sleep(0.01)
        self.kill()
        raise AssertionError(
            f"no process {name!r} seen; stdout:\n{self.stdout}\nstderr:\n{self.stderr}"
        )

    def signal(self, sig: int, group: bool = False) -> None:
        """To the rig's process, or (group) to its process group, as the terminal's Ctrl-C."""
        if group:
            os.killpg(self.pid, sig)
        else:
            self.p.send_signal(sig)

    def wait(self, timeout_s: float) -> int:
        """The exit code (the test fails, and everything is killed, if it does not come)."""
        try:
            rc = self.p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(
                f"no exit within {timeout_s} s; stdout:\n{self.stdout}\nstderr:\n{self.stderr}"
            ) from None
        self.exit_t = time.monotonic()
        for t in self._readers:
            t.join(2.0)
        return rc

    def last_line_to_exit_s(self) -> float:
        """Wall seconds from the last line (stdout or stderr) to the exit."""
        assert self.exit_t is not None
        last = max((t for t, _ in self.out + self.err), default=self.t0)
        return self.exit_t - last

    def kill(self) -> None:
        kill_session(self.pid)


def sleeper(parent_pid: int, pdeath: bool) -> None:
    """A child's entry for tests/rig/cli/test_children.py: set up as the rig's children are, then
    wait for ever."""
    from drivers.core.children import child_init

    child_init(parent_pid, pdeath=pdeath, name="test-sleeper")
    while True:
        time.sleep(1.0)
