"""`rig sim`: the simulated bench as standalone instruments, and what the operator does to it.

`rig sim serve` builds the simulated rig of a rig file (the built-in one by default) in this
process and leaves it running until Ctrl-C or SIGTERM: the generator, amplifier and flow meter on
pseudo-terminals, the CAN nodes on a simulated bus served as socketcand on 127.0.0.1. It writes a
rig file with `simulated: false` naming only those addresses, so `rig run --rig THAT_FILE` takes
the real-hardware path end to end, and any python-can or canopen client can join the bus.
`rig sim set load_kg=4` (or `accumulator_mpa=0.6`, or `recentre=0`: the piston pushed back to
x_L = 0 m) does what the operator does on the bench, through a control socket on 127.0.0.1 whose
address `serve` records in a state file; `rig sim stats` prints the served bus's counters (per
client: frames sent, dropped for it) from it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import tempfile
import threading
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import click

if TYPE_CHECKING:
    from drivers.bench.faults import FaultSchedule
    from drivers.bench.rigfile import RigConfig
    from drivers.simkit.plant import Plant
    from drivers.siggen.sim import SimSignalGenerator

#: what `rig sim set` can change: name -> (plant method, factor from the given unit to SI, unit)
SETTABLE: dict[str, tuple[str, float, str]] = {
    "load_kg": ("set_load", 1.0, "kg"),
    "accumulator_mpa": ("set_accumulator", 1e6, "MPa"),
    "recentre": ("recentre_to", 1.0, "m"),  # the operator pushes the piston to x_L = VALUE
}


def default_state_file() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return Path(base) / f"meha-rig-sim-{os.getuid()}.json"


def hardware_rig_file(
    config: RigConfig, ports: dict[str, str], can_kwargs: Mapping[str, Any]
) -> dict[str, Any]:  # YAML-shaped
    """A rig file (as a mapping) for the served bench: `simulated: false`, only its addresses."""
    c = config
    doc: dict = {
        "name": f"{c.name} (served by rig sim serve)",
        "description": "instruments of a simulated bench reached as real hardware",
        "simulated": False,
        "can": {
            "interface": "socketcand",
            "channel": can_kwargs["channel"],
            "host": can_kwargs["host"],
            "port": int(can_kwargs["port"]),
            "bitrate": c.can.bitrate,
            "sync_hz": c.can.sync_hz,
            "heartbeat_ms": c.can.heartbeat_ms,
            "heartbeat_timeout_s": c.can.heartbeat_timeout_s,
            **(
                {"heartbeat_consumer_ms": c.can.heartbeat_consumer_ms}
                if c.can.heartbeat_consumer_ms is not None
                else {}
            ),
        },
        "pressure": {"nodes": dict(c.pressure.nodes), "remap": dict(c.pressure.remap)},
        "position": {
            "node_id": c.position.node_id,
            "range_m": None if c.position.range_m is None else list(c.position.range_m),
        },
        "cylinder": c.cylinder.model_dump(),  # the served plant's end stops
        "generator": {
            "port": ports["generator"],
            "baudrate": c.generator.baudrate,
            "timeout_s": c.generator.timeout_s,
            "max_output_v": c.generator.max_output_v,
            "load_ohm": c.generator.load_ohm,
        },
        "amplifier": {
            "port": ports["amplifier"],
            "baudrate": c.amplifier.baudrate,
            "timeout_s": c.amplifier.timeout_s,
            "address": c.amplifier.address,
            "input": c.amplifier.input,
            "gain": c.amplifier.gain,
        },
        # a pseudo-terminal carries no parity bit, and Linux refuses a second client's PARENB on
        # it (EINVAL): the served meter is reached 8N1, whatever the simulated product's setting
        "flowmeter": {
            "port": ports["flowmeter"],
            **{k: v for k, v in c.flowmeter.model_dump().items() if k not in ("port", "parity")},
            "parity": "N",
        },
        "channels": {k: v.model_dump() for k, v in c.channels.items()},
        "calibration": {k: v.model_dump() for k, v in c.calibration.items()},
        "limits": c.limits.model_dump(),
    }
    if c.current_monitor is not None:
        doc["current_monitor"] = c.current_monitor.model_dump()
        doc["current_monitor"]["inputs"] = list(c.current_monitor.inputs)
    return doc


class _Control:
    """One JSON request per line on 127.0.0.1: {"set": {"load_kg": 4}} -> {"ok": true} or
    {"error": "..."}; {"stats": true} -> {"ok": true, "stats": the served bus's counters}."""

    def __init__(self, plant, stats: Callable[[], dict[str, object]] | None = None) -> None:
        self.plant = plant
        self._stats = stats
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()[:2]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-control", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            with conn:
                conn.settimeout(2.0)
                try:
                    line = conn.makefile("r").readline()
                    reply = self.handle(json.loads(line))
                except (OSError, ValueError) as e:
                    reply = {"error": f"bad request: {e}"}
                try:
                    conn.sendall((json.dumps(reply) + "\n").encode())
                except OSError:
                    pass

    def handle(self, req: dict) -> dict:
        if isinstance(req, dict) and req.get("stats") and self._stats is not None:
            return {"ok": True, "stats": self._stats()}
        changes = req.get("set") if isinstance(req, dict) else None
        if not isinstance(changes, dict) or not changes:
            return {"error": 'expected {"set": {NAME: VALUE, ...}}'}
        done = {}
        for name, value in changes.items():
            if name not in SETTABLE:
                return {"error": f"unknown setting {name!r} (settable: {', '.join(SETTABLE)})"}
            method, factor, unit = SETTABLE[name]
            try:
                getattr(self.plant, method)(float(value) * factor)
            except (TypeError, ValueError) as e:
                return {"error": f"{name}={value}: {e}"}
            done[name] = f"{float(value):g} {unit}"
        return {"ok": True, "set": done}

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(1.0)


@click.group()
def sim() -> None:
    """The simulated bench as standalone instruments (serve), and the operator's hand on it (set)."""


@sim.command()
@click.option(
    "--rig",
    "rig_file",
    type=click.Path(dir_okay=False),
    help="A simulated rig file (default: the built-in simulated rig).",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print one JSON line: the instruments' addresses, python-can arguments of the "
    "CAN bus, and the rig file that names them.",
)
@click.option(
    "--state",
    "state_file",
    type=click.Path(dir_okay=False),
    help=f"Where to record the control address for `rig sim set` (default: "
    f"{default_state_file()}).",
)
def serve(rig_file, as_json, state_file):
    """Run the simulated bench until Ctrl-C or SIGTERM: generator, amplifier and flow meter on
    pseudo-terminals, the CAN nodes on a simulated bus served as socketcand on 127.0.0.1."""
    import contextlib
    import sys

    config, path = _simulated_rig(rig_file)
    if rig_file is None:  # the built-in rig's flow meter is fast for the suite: serve the manual's
        config = _with_manual_flowmeter_timing(config)
    from drivers.bench.simhost import SWITCH_INTERVAL_S

    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as the simulated rig's own process does
    # the handler only appends: an Event's set() takes a plain lock the interrupted main thread
    # may be holding (inside wait()), and a handler that blocks on it never returns
    stopping: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stopping.append(signum))
    state = Path(state_file) if state_file else default_state_file()
    from rig.cli.model_compile import ensure_model_compiled

    ensure_model_compiled()  # the plant's model, announced
    with contextlib.ExitStack() as stack:
        # the served rig file's folder goes with the bench (691 were left in /tmp by the suite)
        workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="meha-sim-serve-")))
        plant, info = _serve_bench(config, path, stack, workdir)
        # what is built lives as long as the process: out of the cyclic collector's reach, as
        # in the simulated rig's own process (drivers/bench/simhost.py). A full collection
        # walks every tracked object holding the GIL (~180,000 here: 0.2 s measured), and
        # meanwhile no node sends a heartbeat and no client gets a frame
        import gc

        gc.collect()
        gc.freeze()
        from rig.session.outfiles import replace_file

        replace_file(state, json.dumps(info))  # (in /tmp: never through a planted symlink)
        stack.callback(lambda: state.unlink(missing_ok=True))
        _announce(info, path, as_json)
        sys.stdout.flush()
        _serve_until_stopped(stopping, plant)
    _end_served()


def _serve_until_stopped(stopping: list[int], plant: Plant, every_s: float = 0.2) -> None:
    """Until a signal's handler has appended to `stopping` (woken at once: the signal's byte on
    a wakeup pipe, so no sleep outlasts it) or the plant has failed (looked at every `every_s`)."""
    import select

    r, w = os.pipe()
    os.set_blocking(w, False)
    old = signal.set_wakeup_fd(w)
    try:
        while not stopping:
            select.select([r], [], [], every_s)
            if plant.error is not None:
                click.echo(f"the simulated plant failed: {plant.error!r}", err=True)
                break
    finally:
        signal.set_wakeup_fd(old)
        os.close(r)
        os.close(w)


def _end_served() -> None:
    """The bench closed (its sockets, ptys, threads, state file and folder): as the program,
    the process ends now, without an interpreter's teardown with numba loaded; invoked by a
    caller (a test), it returns."""
    import sys

    from rig.cli.stopping import is_program

    if is_program():
        for f in (sys.stdout, sys.stderr):
            f.flush()
        os._exit(0)


def _with_manual_flowmeter_timing(config: RigConfig) -> RigConfig:
    """`config` with its simulated flow meter at its manual's timing (10 ms, 25-50 ms, 3-5 ms)."""
    from drivers.bench.rigfile_sim import SimFlowMeterTiming

    sim = config.simulation
    if sim is None:
        return config
    timed = sim.model_copy(update={"flowmeter": SimFlowMeterTiming()})
    return config.model_copy(update={"simulation": timed})


def _simulated_rig(rig_file: str | None) -> tuple[RigConfig, Path]:
    """(config, path) of a simulated rig file; a usage error for an unreadable or real one."""
    from drivers.bench.rigfile import RigFileError, load_rig
    from rig.cli import RigUsageError

    try:
        config, _, path = load_rig(rig_file)
    except RigFileError as e:
        raise RigUsageError(str(e)) from None
    if not config.simulated:
        raise RigUsageError(
            f"{path}: describes real hardware (simulated: false); "
            f"rig sim serve needs a simulated rig file"
        )
    return config, path


def _serve_bench(
    config: RigConfig, path: Path, stack: ExitStack, workdir: Path
) -> tuple[Plant, dict[str, Any]]:
    """Build the simulated bench on `stack` and serve it: CAN as socketcand, the generator on its
    LAN port, the operator's control socket; write the hardware rig file naming them into
    `workdir`. Returns (the running plant, the addresses as `serve --json` prints them)."""
    import yaml

    from drivers.core.clock import WallClock
    from drivers.bench.simulated import build
    from drivers.canopen.sim.socketcand import SocketcandServer
    from rig.cli import RigUsageError

    try:
        s = build(config, WallClock(), stack, rig_path=str(path))
    except ValueError as e:
        raise RigUsageError(str(e)) from None
    # the fault schedule counts from now: the served bench has no run to start it
    cast("FaultSchedule", s.instruments["faults"]).start(0.0)
    server = stack.enter_context(SocketcandServer(s.hub, bus_name=s.hub.name))
    # the generator on its LAN port, as a 33500B is reached (raw SCPI over TCP; any VISA
    # client joins with TCPIP0::HOST::PORT::SOCKET)
    from drivers.siggen.sim_tcp import ScpiTcpServer

    scpi = ScpiTcpServer(cast("SimSignalGenerator", s.instruments["generator"]))
    stack.callback(scpi.close)
    s.ports["generator"] = "socket://{}:{}".format(*scpi.address)
    s.plant.start()
    control = _Control(s.plant, server.stats)
    stack.callback(control.close)
    can_kwargs = server.python_can_kwargs()
    rig_out = workdir / "served_rig.yaml"
    rig_out.write_text(
        "# written by `rig sim serve`: the served bench, reached as hardware\n"
        "# (the flow meter's pseudo-terminal carries no parity bit: 8N1 here)\n"
        + yaml.safe_dump(hardware_rig_file(config, s.ports, can_kwargs), sort_keys=False)
    )
    info = {
        "generator": s.ports["generator"],
        "amplifier": s.ports["amplifier"],
        "flowmeter": s.ports["flowmeter"],
        "can": can_kwargs,
        "rig_file": str(rig_out),
        "control": f"{control.address[0]}:{control.address[1]}",
        "pid": os.getpid(),
    }
    return s.plant, info


def _announce(info: dict[str, Any], path: Path, as_json: bool) -> None:
    """Print the served addresses: one JSON line, or a table for the operator."""
    if as_json:
        click.echo(json.dumps(info), nl=True)
        return
    can_kwargs, rig_out = info["can"], info["rig_file"]
    click.echo(f"simulated bench of {path} (Ctrl-C to stop)")
    for k in ("generator", "amplifier", "flowmeter"):
        click.echo(f"  {k:10s} {info[k]}")
    click.echo(
        f"  CAN bus    socketcand {can_kwargs['host']}:{can_kwargs['port']}, "
        f"bus {can_kwargs['channel']!r}  (python-can: {can_kwargs})"
    )
    click.echo(f"  rig file   {rig_out}   (rig run PROTOCOL --rig {rig_out})")


@sim.command("set")
@click.argument("settings", nargs=-1, required=True, metavar="NAME=VALUE...")
@click.option(
    "--state",
    "state_file",
    type=click.Path(dir_okay=False),
    help="The state file `rig sim serve` wrote (default: its default).",
)
def set_(settings, state_file):
    """Do what the operator does on the bench: load_kg=KG (the mass on the rod),
    accumulator_mpa=MPA (the accumulator's pre-charge), recentre=M (the piston pushed to
    x_L = M metres, e.g. recentre=0)."""
    from rig.cli import RigUsageError

    changes = {}
    for item in settings:
        name, eq, value = item.partition("=")
        if not eq or name not in SETTABLE:
            raise RigUsageError(
                f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(SETTABLE)}"
            )
        try:
            changes[name] = float(value)
        except ValueError:
            raise RigUsageError(f"{item!r}: {value!r} is not a number") from None
    reply = _ask(state_file, {"set": changes})
    click.echo("set " + ", ".join(f"{k} = {v}" for k, v in reply["set"].items()))


@sim.command("stats")
@click.option(
    "--state",
    "state_file",
    type=click.Path(dir_okay=False),
    help="The state file `rig sim serve` wrote (default: its default).",
)
def stats(state_file):
    """Print the served CAN bus's counters as one JSON line: per socketcand client the frames
    sent to it and dropped for it (its send queue full), the hub's totals."""
    click.echo(json.dumps(_ask(state_file, {"stats": True})["stats"]))


def _ask(state_file: str | None, request: dict) -> dict:
    """One request to the served bench's control socket; its answer, or one clear error."""
    from rig.cli import RigUsageError

    state = Path(state_file) if state_file else default_state_file()
    try:
        info = json.loads(state.read_text())
        host, _, port = info["control"].rpartition(":")
    except (OSError, ValueError, KeyError):
        raise click.ClickException(
            f"no simulated bench is being served ({state} not found or "
            f"unreadable): start one with `rig sim serve`"
        ) from None
    try:
        with socket.create_connection((host, int(port)), timeout=5.0) as conn:
            conn.sendall((json.dumps(request) + "\n").encode())
            reply = json.loads(conn.makefile("r").readline() or "{}")
    except (OSError, ValueError) as e:
        raise click.ClickException(
            f"the simulated bench at {host}:{port} did not answer ({e})"
        ) from None
    if "error" in reply or not reply.get("ok"):
        # a value the bench refuses (out of its range) is a bad input: exit 2, as any other
        raise RigUsageError(f"the simulated bench refused: {reply.get('error', reply)}")
    return reply
