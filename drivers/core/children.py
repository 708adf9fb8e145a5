"""Child processes that never outlive the rig's process, never take its Ctrl-C, never hold up its exit.

The rig's process starts three kinds of child (multiprocessing, spawn): the simulated rig
(drivers/bench/simhost.py), the twin (rig/live/twin.py) and the rerun stream (rig/live/stream.py). Each must

- ignore Ctrl-C from its first instant: the terminal sends SIGINT to the whole process group,
  and the rig's process owns it (it still needs the simulated instruments for the safe state, and
  a child's KeyboardInterrupt traceback on the terminal is noise). The parent blocks SIGINT in
  the starting thread while the child is made (`spawning()`); the block is inherited through
  fork and exec, so the child's interpreter starts with SIGINT held back, and `child_init` (the
  first line of the child's entry) ignores it and lifts the block: a Ctrl-C that came meanwhile
  is discarded;
- end when the rig's process ends, however it ends (kill -9 included), from its first instant:
  Linux's prctl(PR_SET_PDEATHSIG) asks the kernel to signal the child when the thread that made
  it ends (set only when that thread is the main thread, which lives as long as the process),
  and a watch thread waits on the pipe multiprocessing leaves open to the parent (at EOF the
  parent is gone) and checks the parent's pid, for the other cases. multiprocessing's resource
  tracker ends by itself once no process holds its pipe, i.e. once the rig and its children
  are gone;
- never hold the rig's exit: `stop_process` joins with a timeout, then SIGTERM, then SIGKILL
  (a SIGSTOPped child ignores SIGTERM until it is continued; multiprocessing's exit handler
  would join it for ever), and queues are made with `cancel_join_thread()` so that exit never
  waits for a feeder thread blocked on a full pipe whose reader is gone or hung.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Protocol

PR_SET_PDEATHSIG = 1  # linux/prctl.h
PR_SET_NAME = 15
WATCH_INTERVAL_S = 0.25  # the watch thread's fallback check of the parent's pid


class _Proc(Protocol):
    """What `stop_process` needs of a multiprocessing.Process."""

    @property
    def pid(self) -> int | None: ...

    def join(self, timeout: float | None = None) -> None: ...
    def is_alive(self) -> bool: ...
    def terminate(self) -> None: ...
    def kill(self) -> None: ...


# ----------------------------------------------------------------------------- parent side
@contextlib.contextmanager
def spawning() -> Iterator[bool]:
    """Around `Process.start()`: SIGINT blocked in this thread, so the child begins with it
    blocked (it is inherited), and lifted again after. Yields whether the child may ask for
    PR_SET_PDEATHSIG (this is the main thread: the signal follows the starting thread's end).
    A Ctrl-C meanwhile is not lost here: the kernel hands it to another thread of this process,
    or keeps it pending until the block is lifted."""
    main = threading.current_thread() is threading.main_thread()
    # the resource tracker first: its start (at a first spawn) ends with SIG_UNBLOCK of SIGINT,
    # which would lift this block before the child is made
    with contextlib.suppress(Exception):
        from multiprocessing import resource_tracker

        resource_tracker.ensure_running()
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    except (AttributeError, OSError, ValueError):  # not POSIX: nothing to inherit
        yield main
        return
    try:
        yield main
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def stop_process(proc: _Proc, join_s: float = 2.0, term_s: float = 1.0, kill_s: float = 1.0) -> str:
    """End a child: wait up to `join_s` for it to end by itself, then SIGTERM and wait `term_s`,
    then SIGKILL and wait `kill_s`. Returns how it ended ("exited", "terminated", "killed" or
    "not started"); at most join_s + term_s + kill_s."""
    if proc.pid is None:
        return "not started"
    proc.join(max(0.0, join_s))
    if not proc.is_alive():
        return "exited"
    with contextlib.suppress(OSError, ValueError, AttributeError):
        proc.terminate()
    proc.join(max(0.0, term_s))
    if not proc.is_alive():
        return "terminated"
    with contextlib.suppress(OSError, ValueError, AttributeError):
        proc.kill()  # a stopped (SIGSTOP) or wedged child
    proc.join(max(0.0, kill_s))
    return "killed"


# ----------------------------------------------------------------------------- child side
def _prctl(option: int, arg: int | ctypes.Array[ctypes.c_char]) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(option, arg, 0, 0, 0) == 0
    except (OSError, AttributeError, ctypes.ArgumentError):
        return False


def set_parent_death_signal(signum: int) -> bool:
    """Ask Linux to send `signum` to this process when its parent (the thread that made it)
    ends. False where prctl is not available (not Linux)."""
    return _prctl(PR_SET_PDEATHSIG, int(signum))


def set_process_name(name: str) -> bool:
    """The name `ps`, `top` and /proc/PID/comm show for this process (15 bytes at most)."""
    return _prctl(PR_SET_NAME, ctypes.create_string_buffer(name.encode()[:15]))


def _parent_sentinel() -> int | None:
    """The read end of the pipe multiprocessing keeps open to the parent (EOF: the parent is
    gone), or None outside a multiprocessing child."""
    import multiprocessing as mp

    parent = mp.parent_process()
    return getattr(parent, "sentinel", None) if parent is not None else None


def _exit_now() -> None:
    os._exit(0)  # no joining queue feeders nobody reads, no threads to wait for


def watch_parent(parent_pid: int, on_orphan: Callable[[], None] = _exit_now) -> threading.Thread:
    """A daemon thread that calls `on_orphan()` once the parent is gone: the multiprocessing
    pipe to the parent at EOF, or this process re-parented."""
    sentinel = _parent_sentinel()

    def watch() -> None:
        from multiprocessing.connection import wait

        while True:
            if sentinel is not None:
                try:
                    if wait([sentinel], WATCH_INTERVAL_S):
                        break
                except (OSError, ValueError):
                    time.sleep(WATCH_INTERVAL_S)
            else:
                time.sleep(WATCH_INTERVAL_S)
            if os.getppid() != parent_pid:
                break
        on_orphan()

    th = threading.Thread(target=watch, name="parent-watch", daemon=True)
    th.start()
    return th


def child_init(
    parent_pid: int,
    *,
    pdeath: bool = True,
    death_signal: int = signal.SIGKILL,
    on_orphan: Callable[[], None] = _exit_now,
    name: str = "",
) -> None:
    """The first line of a child's entry function: ignore SIGINT (and lift the block
    `spawning()` passed down), die with the parent (PR_SET_PDEATHSIG `death_signal` if `pdeath`,
    and a watch thread calling `on_orphan`). If the parent is already gone, `on_orphan()` now.
    `name`: the process's name for ps and /proc (e.g. "meha-twin")."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(AttributeError, OSError, ValueError):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if name:
        set_process_name(name)
    if pdeath:
        set_parent_death_signal(death_signal)
    if os.getppid() != parent_pid:  # it died before the prctl: nobody will signal us
        on_orphan()
        return
    watch_parent(parent_pid, on_orphan)


def exit_guard(code: int, after_s: float = 4.0) -> threading.Thread:
    """Make sure this process is gone `after_s` from now: a daemon thread that flushes stdout and
    stderr and calls os._exit(code) if the interpreter's exit (atexit handlers, joins of
    threads and queue feeders) has not finished by then."""

    def guard() -> None:
        time.sleep(after_s)
        for f in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                f.flush()
        os._exit(code)

    th = threading.Thread(target=guard, name="exit-guard", daemon=True)
    th.start()
    return th
