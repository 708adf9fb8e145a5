"""`rig sim serve` / `rig sim set`: the simulated bench as standalone instruments that outside
clients (canopen, plain python-can) join, and the rig reaches as real hardware."""

from __future__ import annotations

import json
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import can
import canopen
import pytest
import yaml

RIG = [sys.executable, "-m", "rig"]


@pytest.fixture
def served(tmp_path):
    state = tmp_path / "state.json"
    p = subprocess.Popen(
        RIG + ["sim", "serve", "--json", "--state", str(state)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = p.stdout.readline()  # one JSON line once the bench is up
        assert line, p.stderr.read()
        info = json.loads(line)
        info["state"] = str(state)
        yield info
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)  # SIGTERM ends it promptly, the state file removed
        finally:
            if p.poll() is None:
                p.kill()
    assert p.returncode == 0, p.stderr.read()
    assert not state.exists()
    assert not Path(info["rig_file"]).parent.exists()  # the served rig file's folder with it


def _od(device_type: int) -> canopen.ObjectDictionary:
    """The little an outside client needs: written from CiA 301 (0x1000, 0x1017, 0x1018)."""
    od = canopen.ObjectDictionary()
    for idx, name, dt in (
        (0x1000, "device type", canopen.objectdictionary.UNSIGNED32),
        (0x1017, "producer heartbeat time", canopen.objectdictionary.UNSIGNED16),
    ):
        v = canopen.objectdictionary.ODVariable(name, idx, 0)
        v.data_type, v.access_type = dt, "rw"
        od.add_object(v)
    return od


def test_outside_clients_join_the_served_bus(served):
    assert set(served) >= {"generator", "amplifier", "flowmeter", "can", "rig_file", "control"}
    # the generator on its LAN socket, for a VISA client (pyvisa with the pure-Python backend)
    import pyvisa

    host, port = served["generator"].removeprefix("socket://").rsplit(":", 1)
    rm = pyvisa.ResourceManager("@py")
    gen = rm.open_resource(
        f"TCPIP0::{host}::{port}::SOCKET",
        read_termination="\n",
        write_termination="\n",
        timeout=5000,
    )
    try:
        assert "33511B" in gen.query("*IDN?")
        assert float(gen.query("OUTPut:LOAD?")) == 50.0  # the factory setting
    finally:
        gen.close()
        rm.close()
    kw = served["can"]
    assert kw["interface"] == "socketcand" and kw["host"] == "127.0.0.1"
    # a canopen master nobody here wrote, over python-can's own socketcand interface
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.1
    net.connect(**kw)
    watcher = can.Bus(**kw)  # and a second, plain python-can client
    try:
        for nid, profile in ((0x11, 0x194), (0x13, 0x194), (0x20, 0x196), (0x30, 0x191)):
            node = net.add_node(nid, _od(0))
            node.sdo.RESPONSE_TIMEOUT = 1.0
            assert node.sdo[0x1000].raw & 0xFFFF == profile, hex(nid)
        pos = net[0x20]
        pos.sdo[0x1017].raw = 50  # heartbeat on (off at the factory)
        pos.nmt.wait_for_heartbeat(2.0)
        # python-can's own command-line logger joins too (a third client, nobody's code here)
        logger = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "can.logger",
                "-i",
                "socketcand",
                "-c",
                kw["channel"],
                "--bus-kwargs",
                f"host={kw['host']}",
                f"port={kw['port']}",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        lines: list[str] = []  # read as it prints (a full pipe would stall it)
        reader = threading.Thread(target=lambda: lines.extend(logger.stdout), daemon=True)
        reader.start()
        time.sleep(1.5)  # its start-up (imports, connect) before traffic
        pos.nmt.state = "OPERATIONAL"  # the Temposonics streams on its 1 ms timer
        t_end = time.monotonic() + 1.0
        n = 0
        while time.monotonic() < t_end:
            m = watcher.recv(0.1)
            if m is not None and m.arbitration_id == 0x1A0:
                assert m.dlc == 7
                n += 1
        assert n > 100  # ~1000 in 1 s; a busy machine still gives >100

        def logged() -> int:
            return sum(" 1a0 " in ln.lower() or "id: 1a0" in ln.lower() for ln in list(lines))

        # on a busy machine its start-up may take longer than the 1.5 s: give it the stream's
        # time to show up in its output before stopping it (the point is that it joined)
        deadline = time.monotonic() + 20.0
        while logged() <= 100 and time.monotonic() < deadline:
            time.sleep(0.1)
        pos.nmt.state = "PRE-OPERATIONAL"
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(timeout=10)
        except subprocess.TimeoutExpired:  # its own exit is python-can's business
            logger.kill()
            logger.wait()
        reader.join(5)
        assert logged() > 100, "".join(lines)[-500:]
    finally:
        watcher.shutdown()
        net.disconnect()


def test_operator_settings_and_the_rig_as_real_hardware(served, tmp_path):
    r = subprocess.run(
        RIG + ["sim", "set", "load_kg=2", "accumulator_mpa=0.4", "--state", served["state"]],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    assert "load_kg = 2 kg" in r.stdout
    r = subprocess.run(
        RIG + ["sim", "set", "nozzle=3", "--state", served["state"]],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "load_kg" in r.stderr and "Traceback" not in r.stderr
    # a value the bench refuses (out of its range) is a bad input too: exit 2, one line
    r = subprocess.run(
        RIG + ["sim", "set", "load_kg=1e9", "--state", served["state"]],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "refused" in r.stderr and "Traceback" not in r.stderr, r.stderr
    rig_file = served["rig_file"]
    doc = yaml.safe_load(open(rig_file))
    assert doc["simulated"] is False and doc["can"]["interface"] == "socketcand"
    r = subprocess.run(
        RIG + ["devices", "--rig", rig_file, "--json"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["rig"]["simulated"] is False
    assert set(d["can"]["nodes"]) == {"0x11", "0x12", "0x13", "0x14", "0x20", "0x30"}
    # another user leaves the generator in burst with voltage limits on and an error in its queue
    # (issue 25: the run then aborted at its first drive, "OUTP1:LOAD INF: SCPI error -113")
    _leave_generator_dirty(served["generator"])
    # the real-rig path end to end: commissioning from factory defaults, the operator's prompt
    # (answered by --yes), a session on disk
    out = tmp_path / "sessions"
    r = subprocess.run(
        RIG
        + [
            "run",
            "protocols/smoke.yaml",
            "--rig",
            rig_file,
            "--yes",
            "--rerun",
            "off",
            "--no-twin",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(Path(__file__).resolve().parents[3]),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "[3/3]" in r.stdout and "answered yes" in r.stdout
    (path,) = list(out.glob("*.h5"))
    # the session says what connect found and changed on the generator
    import rig.session

    ev = rig.session.open(path).events
    (msg,) = ev.loc[ev["kind"] == "generator_connect", "message"]
    record = json.loads(msg)
    assert record["stale_errors"] == [[-113, "Undefined header"]]
    assert record["changed"]["burst"] == {"found": "1", "set": "0"}
    assert record["changed"]["voltage_limit"] == {"found": "1", "set": "0"}
    assert record["changed"]["load_ohm"] == {"found": "50", "set": "INF"}


def _leave_generator_dirty(url: str) -> None:
    """A pyvisa session on the served generator: burst, voltage limits, an undefined header."""
    import pyvisa

    host, port = url.removeprefix("socket://").rsplit(":", 1)
    rm = pyvisa.ResourceManager("@py")
    inst = rm.open_resource(
        f"TCPIP0::{host}::{port}::SOCKET",
        read_termination="\n",
        write_termination="\n",
        timeout=5000,
    )
    for c in ("*RST", "BURS:STAT ON", "VOLT:LIM:STAT ON", "SOUR1:BOGUS 1"):
        inst.write(c)
    assert inst.query("*OPC?") == "1"
    inst.close()
    rm.close()


def test_no_bench_served_is_a_clear_error(tmp_path):
    r = subprocess.run(
        RIG + ["sim", "set", "load_kg=1", "--state", str(tmp_path / "none.json")],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 1 and "rig sim serve" in r.stderr and "Traceback" not in r.stderr


def test_absent_port_or_node_on_a_real_rig_is_one_clear_line(served, tmp_path):
    doc = yaml.safe_load(open(served["rig_file"]))
    cases = []
    d = json.loads(json.dumps(doc))
    d["generator"]["port"] = "/dev/ttyUSB9"
    cases.append((d, "signal generator: open /dev/ttyUSB9: cannot open the port"))
    d = json.loads(json.dumps(doc))
    d["flowmeter"]["port"] = "socket://127.0.0.1:9"
    cases.append((d, "flow meter: open socket://127.0.0.1:9: cannot open the port"))
    d = json.loads(json.dumps(doc))
    d["pressure"]["nodes"]["p_l"] = 0x33  # no node answers there
    cases.append((d, "CAN node 0x33 (p_l)"))
    # an absent bus, or an interface whose vendor library is not installed (none is, here)
    for can_section, words in (
        (
            {"interface": "socketcan", "channel": "can9"},
            "CAN bus (interface socketcan, channel can9): open: cannot open",
        ),
        (
            {"interface": "pcan", "channel": "PCAN_USBBUS1"},
            "CAN bus (interface pcan, channel PCAN_USBBUS1): open: cannot open",
        ),
        (
            {"interface": "kvaser", "channel": 0},
            "CAN bus (interface kvaser, channel 0): open: cannot open",
        ),
    ):
        d = json.loads(json.dumps(doc))
        d["can"].update(can_section)
        cases.append((d, words))
    for i, (d, words) in enumerate(cases):
        f = tmp_path / f"rig{i}.yaml"
        f.write_text(yaml.safe_dump(d))
        for cmd in (
            ["devices", "--rig", str(f)],
            [
                "run",
                "smoke.yaml",
                "--rig",
                str(f),
                "--yes",
                "--rerun",
                "off",
                "--out",
                str(tmp_path / "s"),
            ],
        ):
            r = subprocess.run(RIG + cmd, capture_output=True, text=True, timeout=60)
            assert r.returncode == 1, (cmd, r.stdout, r.stderr)
            assert words in r.stderr and "Traceback" not in r.stderr, r.stderr
            assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # one line, no log noise


def test_served_builtin_flowmeter_has_the_manuals_timing_the_suites_rig_fast():
    from drivers.bench.rigfile import load_rig
    from rig.cli.sim import _with_manual_flowmeter_timing

    config, _, _ = load_rig(None)
    fm = config.simulation.flowmeter
    assert (fm.reply_delay_ms, fm.direct_access_ms, fm.scan_access_ms) == (2, (0, 0), (0, 0))
    served = _with_manual_flowmeter_timing(config).simulation.flowmeter
    assert (served.reply_delay_ms, served.direct_access_ms, served.scan_access_ms) == (
        10.0,
        (25.0, 50.0),
        (3.0, 5.0),
    )


def test_a_served_run_beside_three_listeners_completes_and_each_gets_what_it_was_sent(
    served, tmp_path
):
    """The rig run on the served bench with three python-can clients joined (issue 25): it
    completes, and once the bus is quiet each listener has received exactly the frames the
    server sent it (`rig sim stats`), none dropped."""
    import logging

    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    kw = served["can"]
    stop = threading.Event()
    buses = [can.Bus(**kw) for _ in range(3)]
    counts = [0, 0, 0]

    def read(i: int) -> None:
        while not stop.is_set():
            if buses[i].recv(0.1) is not None:
                counts[i] += 1

    readers = [threading.Thread(target=read, args=(i,), daemon=True) for i in range(3)]
    for t in readers:
        t.start()
    try:
        out = tmp_path / "sessions"
        r = subprocess.run(
            RIG
            + ["run", "protocols/smoke.yaml", "--rig", served["rig_file"], "--yes"]
            + ["--rerun", "off", "--no-twin", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=180,
            cwd=str(Path(__file__).resolve().parents[3]),
        )
        assert r.returncode == 0 and "(completed, 3/3 steps)" in r.stdout, r.stdout + r.stderr
        # a quiet bus (the nodes pre-operational after the run; heartbeats off), then compare
        net = canopen.Network()
        net.connect(**kw)
        try:
            for nid in (0x11, 0x12, 0x13, 0x14, 0x20, 0x30):
                node = net.add_node(nid, _od(0))
                node.sdo.RESPONSE_TIMEOUT = 2.0
                node.sdo[0x1017].raw = 0
        finally:
            net.disconnect()
        names = [
            "socketcand:{}:{}".format(*b._SocketCanDaemonBus__socket.getsockname()[:2])
            for b in buses
        ]

        def per_client() -> dict:
            s = subprocess.run(
                RIG + ["sim", "stats", "--state", served["state"]],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert s.returncode == 0, s.stderr
            return json.loads(s.stdout)["per_client"]

        deadline = time.monotonic() + 30.0  # a budget for the readers to drain, not a measure
        while time.monotonic() < deadline:
            sent = [per_client()[n]["frames_sent"] for n in names]
            if list(counts) == sent:
                break
            time.sleep(0.2)
        stats = per_client()
        assert [stats[n]["frames_sent"] for n in names] == counts
        assert [stats[n]["frames_dropped"] for n in names] == [0, 0, 0]
        assert min(counts) > 10_000  # the run's SYNCs and TPDOs: ~7,000 frames a second of it
    finally:
        stop.set()
        for t in readers:
            t.join(2)
        for b in buses:
            b.shutdown()


def test_the_served_bench_wakes_on_its_signal_not_at_its_next_look():
    """`rig sim serve` waits on a wakeup pipe: a signal ends the wait at once, however long
    the plant's look (`every_s`) is. A watchdog fails the plant after 30 s (a budget, not a
    measurement: the test would otherwise wait the hour)."""
    import os
    import threading

    from rig.cli.sim import _serve_until_stopped

    class Plant:
        error: BaseException | None = None

    plant, stopping = Plant(), []
    old = signal.signal(signal.SIGUSR1, lambda signum, _frame: stopping.append(signum))
    watchdog = threading.Timer(30.0, lambda: setattr(plant, "error", RuntimeError("watchdog")))
    sender = threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGUSR1))
    try:
        watchdog.start()
        sender.start()
        _serve_until_stopped(stopping, plant, every_s=3600.0)  # type: ignore[arg-type]
    finally:
        watchdog.cancel()
        sender.join()
        signal.signal(signal.SIGUSR1, old)
    assert stopping == [signal.SIGUSR1] and plant.error is None
