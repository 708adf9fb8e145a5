"""The simulated rig in its own process (real time).

Why: in one process the simulated instruments (five CAN nodes answering every SYNC, the plant's
thread, the generator's, amplifier's and flow meter's pseudo-terminal servers) share one GIL with
the rig's drivers, the runner, the session writer and the rerun stream. Measured on this 2-core
machine (benchmarks/live.py, sweep_200Hz with twin and stream), that process used 0.94-0.97 of a
core and the SYNC master, which waits for each SYNC's replies before the next, reached only
75-92 % of its 1 kHz slots. Real instruments do not share the rig computer's interpreter either.

What crosses the process boundary is what crosses it on a real rig: the serial instruments'
pseudo-terminals (the driver opens the path, as it would open /dev/ttyUSB0), and CAN frames on
the simulated bus, served as socketcand on 127.0.0.1 (drivers/canopen/sim/hub.py): the rig's master
joins it as any python-can client would, and so can anyone else. One simulation-only link
remains: a control pipe for what a person does to a real rig (change the load, recharge the
accumulator) and for tests' fault injection (`SimProxy`). Both processes read the same
CLOCK_MONOTONIC, so the rig time of a frame's bus stamp is the same in both.

The child ignores Ctrl-C from its first instant (the rig's process handles it and must still be
able to put the simulated instruments in their safe state), and ends when its parent dies
(drivers/core/children.py: PR_SET_PDEATHSIG and a watch of the parent) or closes the pipe; a hung one
is killed by `close`.
On a virtual clock (`--fast`) the simulation stays in the rig's process: the clock's holds tie
every thread to one process (drivers/core/clock.py).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import threading
import time
from typing import TYPE_CHECKING, Callable

from drivers.core.children import child_init, spawning, stop_process

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from drivers.core.clock import WallClock

START_TIMEOUT_S = 120.0
REQUEST_TIMEOUT_S = 5.0  # a control request's answer (a hung simulation: it has failed)
#: the GIL hand-over interval of the simulated rig's process (see _main)
SWITCH_INTERVAL_S = 0.002


class SimHostError(RuntimeError):
    pass


class SimHost:
    """Starts the simulated rig's process and talks to it. `ports`: the pty paths to open;
    `can_kwargs`: python-can's arguments for the simulated bus (socketcand on 127.0.0.1);
    `call(path, ...)` / `proxy(name)`: control. `meanwhile()`, if given, runs in this process
    while the simulated rig's starts (its model loaded, its instruments built), before the wait."""

    def __init__(
        self,
        config: RigConfig,
        rig_path: str,
        clock: WallClock,
        meanwhile: Callable[[], object] | None = None,
    ) -> None:
        ctx = mp.get_context("spawn")
        self._dir = tempfile.mkdtemp(prefix="meha-sim-")
        self._lock = threading.Lock()
        self._closed = False
        try:
            self._conn, child = ctx.Pipe()
            with spawning() as pdeath:
                self._proc = ctx.Process(
                    target=_main,
                    name="meha-sim",
                    daemon=True,
                    args=(config, rig_path, clock.origin, child, os.getpid(), pdeath),
                )
                self._proc.start()
            child.close()
            if meanwhile is not None:
                meanwhile()
            reply = self._recv(START_TIMEOUT_S, "start")
            if reply[0] == "error":
                raise (ValueError if reply[1] == "ValueError" else SimHostError)(reply[2])
            self.ports: dict[str, str] = reply[1]
            self.can_kwargs: dict[str, str | int] = reply[2]  # socketcand.SocketcandKwargs
        except BaseException:
            self.close()
            raise
        self.pid = self._proc.pid
        self._error_checked = 0.0

    def _recv(self, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while not self._conn.poll(0.1):
            if not self._proc.is_alive():
                raise SimHostError(
                    f"the simulated rig's process ended during {what} "
                    f"(exit code {self._proc.exitcode})"
                )
            if time.monotonic() > deadline:
                raise SimHostError(
                    f"the simulated rig's process did not answer {what} within {timeout_s:g} s"
                )
        try:
            return self._conn.recv()
        except EOFError:
            raise SimHostError(
                f"the simulated rig's process closed its pipe during {what}"
            ) from None

    def request(self, op: str, path: str, *args, **kwargs):
        with self._lock:
            if self._closed:
                raise SimHostError("the simulated rig's process is closed")
            try:
                self._conn.send((op, path, args, kwargs))
            except (OSError, EOFError) as e:
                raise SimHostError(f"the simulated rig's process is gone ({e})") from None
            reply = self._recv(REQUEST_TIMEOUT_S, f"{op} {path}")
        if reply[0] == "error":
            kind, text = reply[1], reply[2]
            exc = {
                "ValueError": ValueError,
                "NotImplementedError": NotImplementedError,
                "KeyError": KeyError,
                "AttributeError": AttributeError,
            }.get(kind, SimHostError)
            raise exc(text)
        return reply[1]

    def call(self, path: str, *args, **kwargs):
        """Call the simulated object at `path` (e.g. 'plant.set_load', 'can.nodes.p_h.silence')."""
        return self.request("call", path, *args, **kwargs)

    def proxy(self, path: str) -> "SimProxy":
        return SimProxy(self, path)

    def check(self, every_s: float = 0.5) -> str | None:
        """None while the simulation is healthy; otherwise what failed (the plant's error, or the
        process gone). Asks the process at most every `every_s`."""
        if self._closed:
            return None
        if not self._proc.is_alive():
            return f"the simulated rig's process ended (exit code {self._proc.exitcode})"
        now = time.monotonic()
        if now - self._error_checked < every_s:
            return None
        self._error_checked = now
        err = self.request("get", "plant.error")
        return None if err is None else f"the simulated plant failed: {err}"

    def close(self) -> None:
        """Stop the simulation (its instruments, ptys and CAN nodes) and the process."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            proc = getattr(self, "_proc", None)
            conn = getattr(self, "_conn", None)
            if conn is not None and proc is not None and proc.is_alive():
                with contextlib.suppress(Exception):
                    conn.send(("close", "", (), {}))
            if proc is not None:
                # it ends at once on "close"; a hung (SIGSTOPped) one is killed
                stop_process(proc, join_s=2.0, term_s=1.0, kill_s=1.0)
            if conn is not None:
                conn.close()
        shutil.rmtree(self._dir, ignore_errors=True)


class SimProxy:
    """A simulated object in the other process, reached by attribute and item paths:
    ``proxy.set_load(2.0)``, ``proxy.inputs`` (a value, copied), ``proxy.nodes["p_h"].silence()``."""

    def __init__(self, host: SimHost, path: str) -> None:
        self._host = host
        self._path = path

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        path = f"{self._path}.{name}"
        kind, value = self._host.request("describe", path)
        if kind == "callable":
            return lambda *a, **k: self._host.call(path, *a, **k)
        if kind == "object":
            return SimProxy(self._host, path)
        return value

    def __getitem__(self, key: str) -> "SimProxy":
        return SimProxy(self._host, f"{self._path}.{key}")

    def __repr__(self) -> str:
        return f"<simulated {self._path} in process {self._host.pid}>"


# ----------------------------------------------------------------------------- the child
def _resolve(root: dict, path: str):
    head, *rest = path.split(".")
    obj = root[head]
    for part in rest:
        if isinstance(obj, dict):
            obj = obj[part]
        elif hasattr(obj, part) or not hasattr(obj, "__getitem__"):
            obj = getattr(obj, part)
        else:
            obj = obj[part]  # e.g. the CAN node set by channel: can.p_h
    return obj


def _plain(value):
    """A value that pickles (exceptions and objects become their repr)."""
    import pickle

    if isinstance(value, BaseException):
        return repr(value)
    try:
        pickle.dumps(value)
        return value
    except Exception:  # noqa: BLE001
        return repr(value)


def _describe(obj: object) -> tuple[str, object]:
    import pickle

    if isinstance(obj, BaseException):
        return ("value", repr(obj))
    try:
        pickle.dumps(obj)
    except Exception:  # noqa: BLE001 - not a value: reach it by proxy
        return ("object", None)
    return ("value", obj)


def _main(config, rig_path, origin, conn, parent_pid, pdeath: bool = False) -> None:
    # first: no Ctrl-C (the rig's process owns it), and end with the rig's process whatever this
    # one is doing (a first run compiles the plant for tens of seconds)
    child_init(parent_pid, pdeath=pdeath, name="meha-sim")
    # the CAN nodes answer in the thread that carries the SYNC (inline, socketcand_client's
    # batched job), so no answer waits for a hand-over; the other threads (serial instruments,
    # a client's commands, the plant between integrations) get the GIL within 2 ms rather than
    # Python's default 5 ms. 0.5 ms (the choice when each node answered in a thread of its
    # own) cost 0.025-0.035 of a core more in forced hand-overs (in-process bench, load 6-10)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    from drivers.core.clock import WallClock
    from drivers.bench.simulated import build
    from drivers.canopen.sim.socketcand import SocketcandServer

    clock = WallClock(origin)
    with contextlib.ExitStack() as stack:
        try:
            sim = build(config, clock, stack, rig_path=rig_path)
            server = stack.enter_context(SocketcandServer(sim.hub, bus_name=sim.hub.name))
            sim.plant.start()
        except BaseException as e:  # noqa: BLE001 - reported to the rig
            conn.send(("error", type(e).__name__, str(e) if isinstance(e, ValueError) else repr(e)))
            return
        root = {"plant": sim.plant, **sim.instruments, "bus": server}
        # what is built lives as long as the process: out of the cyclic collector's reach, so that
        # a full collection (which holds the GIL while it walks every object) stays short
        import gc

        gc.collect()
        gc.freeze()
        conn.send(("ready", sim.ports, server.python_can_kwargs()))
        while True:
            # switched off (close), or the rig's process gone (EOF, a new parent): the process
            # ends at once. Its ptys, sockets and threads end with it; a
            # tidy teardown (CAN nodes, Modbus server, plant thread) took ~0.3 s of every run's
            # clean-up, and after a kill -9 of the rig could hang on the vanished far ends
            try:
                if not conn.poll(0.5):
                    if os.getppid() != parent_pid:
                        os._exit(0)
                    continue
                op, path, args, kwargs = conn.recv()
            except (EOFError, OSError):
                os._exit(0)
            if op == "close":
                os._exit(0)
            try:
                obj = _resolve(root, path)
                if op == "call":
                    out = _plain(obj(*args, **kwargs))
                elif op == "describe":
                    out = ("callable", None) if callable(obj) else _describe(obj)
                else:  # get
                    out = _plain(obj)
                conn.send(("ok", out))
            except Exception as e:  # noqa: BLE001 - the caller raises it
                conn.send(("error", type(e).__name__, str(e)))
