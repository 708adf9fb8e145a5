"""The rig file, the rig factory on the built-in simulated rig, and `rig devices`."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.core.blocks import Block
from drivers.core.errors import InstrumentError, SensorSilent
from drivers.bench.rig import Rig
from drivers.bench.rigfile import RigFileError, builtin_path, load_rig

from tests.procs import running


def builtin_text():
    return builtin_path().read_text()


def test_builtin_rig_is_valid_and_simulated():
    cfg, text, path = load_rig()
    assert cfg.simulated and cfg.simulation is not None
    assert cfg.can.sync_hz == 1000 and cfg.current_monitor is not None
    # the products' factory settings: A1230 9600 baud at address 1, Promass 247 19200 8E1 1-0-3-2
    assert (cfg.amplifier.baudrate, cfg.amplifier.address, cfg.amplifier.input) == (9600, 1, "100k")
    assert (
        cfg.flowmeter.device_id,
        cfg.flowmeter.baudrate,
        cfg.flowmeter.parity,
        cfg.flowmeter.byte_order,
    ) == (247, 19200, "E", "1-0-3-2")
    assert cfg.generator.load_ohm == float("inf")
    assert 10 <= cfg.flowmeter.poll_hz <= 20
    assert text == builtin_text()


@pytest.mark.parametrize(
    "edit, words",
    [
        (
            ("  max_pressure_mpa: 6.0", "  max_presure_mpa: 6.0"),
            ["limits.max_presure_mpa", "Extra inputs"],
        ),
        (
            ("bitrate: 1000000, sync_hz: 1000", "bitrate: 1000000, sync_hz: -5"),
            ["can.sync_hz", "greater than 0"],
        ),
        (("simulated: true", "simulated: false"), ["port is 'sim'"]),
        (
            ("direct_access_ms: [0, 0]", "direct_access_ms: [50, 25]"),
            ["simulation.flowmeter", "direct_access_ms must be [low, high]"],
        ),
    ],
)
def test_bad_rig_file_names_file_line_field(tmp_path, edit, words):
    f = tmp_path / "rig.yaml"
    assert edit[0] in builtin_text()
    f.write_text(builtin_text().replace(*edit))
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    msg = str(e.value)
    assert str(f) in msg
    for w in words:
        assert w in msg
    if "limits" in words[0]:  # the line of the misspelt key
        line = 1 + f.read_text().splitlines().index("  max_presure_mpa: 6.0")
        assert f"{f}:{line}:" in msg


def test_malformed_and_unsafe_rig_files(tmp_path):
    f = tmp_path / "r.yaml"
    f.write_text("name: [x\n")
    with pytest.raises(RigFileError, match="not valid YAML"):
        load_rig(f)
    f.write_text("!!python/object/apply:os.system ['true']\n")
    with pytest.raises(RigFileError):
        load_rig(f)


def test_fast_mode_refused_on_real_hardware(tmp_path):
    f = tmp_path / "hw.yaml"
    f.write_text(
        "name: bench rig\nsimulated: false\ncan: {interface: socketcan, channel: can0}\n"
        "generator: {port: /dev/ttyUSB0}\namplifier: {port: /dev/ttyUSB1}\n"
        "flowmeter: {port: /dev/ttyUSB2}\n"
    )
    cfg, _, _ = load_rig(f)
    assert not cfg.simulated and cfg.simulation is None
    with pytest.raises(RigFileError, match="--fast"):
        Rig.open(f, fast=True)


def collect(rig, seconds):
    parts = {}
    t_end = rig.clock.now() + seconds
    while rig.clock.now() < t_end:
        for b in rig.read_blocks():
            parts.setdefault(b.channel, []).append(b)
        time.sleep(0.01)
    return {c: Block.concat(bs) for c, bs in parts.items()}


def test_simulated_rig_acquires_every_channel_on_one_clock():
    with Rig.open(fast=True) as rig:
        assert set(rig.identities()) >= {"generator", "amplifier", "flowmeter"}
        # the flow meter's scan list, written at connect: one request a reading, 15 Hz reachable
        polling = rig.identities()["flowmeter polling"]
        assert "scan list [2009, 2610, 6859] written once" in polling and "WARNING" not in polling
        assert rig.sim["flowmeter"].write_requests == 1
        rig.start()
        applied = rig.apply_drive(200.0, 4.0, 2.0)
        # the generator's read-back (the simulated 33500B reports what it was programmed with)
        assert (applied.frequency_hz, applied.vpp_v, applied.offset_v) == (200.0, 4.0, 2.0)
        rig.drive_on()
        b = collect(rig, 0.5)
        rig.check()
        assert set(b) == set(rig.channels)
        for ch in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil", "u_coil"):
            assert b[ch].units == rig.channels[ch]
            # the SYNC grid: one sample per ms on the virtual clock
            assert np.allclose(np.diff(b[ch].t_s), 1e-3, atol=1e-9), ch
            # in fast mode the SYNC master waits 50 ms of wall time for each node's reply; on a
            # loaded 2-core machine a node thread can miss that and its sample is flagged
            # invalid (never invented): allow 1 %. Zero loss in real time: benchmarks/acquisition.py
            assert b[ch].n_invalid <= 0.01 * len(b[ch]), (ch, rig.can.stats())
        # the coil current follows the drive: a 4 Vpp sine at 2 V bias through K ~ 0.8 A/V
        i = b["i_coil"].value[b["i_coil"].t_s > b["i_coil"].t_s[0] + 0.1]
        assert 0.5 < np.ptp(i) < 5.0
        fl = b["flow"]
        rate = (len(fl) - 1) / (fl.t_s[-1] - fl.t_s[0])  # polled at 15 Hz of rig time
        assert fl.valid.any() and 10 <= rate <= 20
        # pressures near the accumulator pre-charge; the pump raises the high side
        assert 0.3e6 < np.nanmean(b["p_acc"].value) < 0.5e6
        assert np.nanmax(b["p_h"].value) > np.nanmean(b["p_acc"].value)
        assert rig.safe_state().ok
        st = rig.status()
        assert st.generator.output_on is False and st.amplifier.enabled is False
        # the typed status is what `rig devices --json` prints, field for field
        doc = st.to_json()
        assert doc["generator"]["load_ohm"] == st.generator.load_ohm
        assert set(doc["can"]["nodes"]) == set(st.can.nodes)


@pytest.mark.parametrize("fast", [True, False], ids=["fast-inline", "real-time-separate"])
def test_silent_sensor_is_reported_by_check(fast):
    # real time: the simulated node is in the simulated rig's own process, reached by proxy
    with Rig.open(fast=fast) as rig:
        assert rig.separate_simulation is (not fast)
        rig.start()
        rig.sim["can"]["p_h"].silence()
        deadline = time.monotonic() + 5.0
        err = None
        while time.monotonic() < deadline:
            rig.read_blocks()
            try:
                rig.check()
            except InstrumentError as e:
                err = e
                break
            time.sleep(0.02)
        assert isinstance(err, SensorSilent) and "p_h" in str(err)


@pytest.mark.parametrize("fast", [True, False], ids=["fast-inline", "real-time-separate"])
def test_amplifier_fault_is_reported_and_safe_state_still_runs(fast):
    with Rig.open(fast=fast) as rig:
        rig.start()
        rig.apply_drive(200.0, 4.0, 2.0)
        rig.drive_on()
        rig.sim["amplifier"].inject_fault("over_temperature")
        deadline = time.monotonic() + 5.0
        err = None
        while time.monotonic() < deadline and err is None:
            rig.read_blocks()
            try:
                rig.check()
            except InstrumentError as e:
                err = e
            time.sleep(0.02)
        assert err is not None and "over" in str(err).lower()
        errors = rig.safe_state()  # generator off even with the fault
        assert rig.sim["generator"].state.output_on is False
        assert rig.sim["amplifier"].enabled is False
        assert errors.generator_off_s is not None and errors.standby_s is not None


def test_fast_rig_time_does_not_pass_an_amplifier_read_unmade():
    """On a virtual clock the amplifier's poller holds the clock at its next read, as the flow
    meter's does: with its reads made slow (0.3 s of wall each, a busy machine), a fault there
    from the start is known to check() once the clock is past its reads at 0 and 0.2 s; before,
    the clock ran on unread and check() said nothing until later in rig time."""
    with Rig.open(fast=True) as rig:
        amp = rig.amplifier
        read = amp.check_faults

        def slow() -> None:
            time.sleep(0.3)
            read()

        amp.check_faults = slow  # type: ignore[method-assign]
        rig.sim["amplifier"].inject_fault("over_temperature")
        rig.start()  # the SYNC drives the clock on, as fast as the nodes answer
        assert rig.clock.wait_until(0.21)
        with pytest.raises(InstrumentError, match="over"):
            rig.check()


def test_real_time_simulation_runs_in_its_own_process_and_ends_with_the_rig():
    import os

    with Rig.open() as rig:
        host = rig._host
        assert rig.separate_simulation and host.pid != os.getpid() and running(host.pid)
        rig.start()
        b = collect(rig, 0.6)
        rig.check()
        for ch in ("p_h", "x_L", "i_coil"):  # CAN through the simulated bench's socketcand
            assert b[ch].valid.sum() > 300, ch
        # what a person does, through the control pipe: the plant in the other process changes
        rig.set_load(3.5)
        assert rig.plant.conditions.load_kg == 3.5
        assert rig.plant.inputs.output_on is False
        with pytest.raises(ValueError, match="outside 0..1000 kg"):
            rig.set_load(-1.0)  # the plant's own error, raised here
        pid = host.pid
    deadline = time.monotonic() + 5
    while running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not running(pid)


@pytest.mark.parametrize("client", ["bulk", "python-can"])
def test_real_time_can_through_either_socketcand_client(tmp_path, client):
    """The simulated bench's socketcand bus read by the rig's bulk client (the default) or, as
    the rig file may ask, by python-can's own client with canopen's Notifier: every CAN channel
    delivered either way, the master's bus the one asked for."""
    f = tmp_path / "rig.yaml"
    text = builtin_text()
    old = "can: {interface: socketcand, "
    assert old in text
    f.write_text(text.replace(old, f"can: {{socketcand_client: {client}, interface: socketcand, "))
    with Rig.open(f) as rig:
        bus = rig.can.network.bus
        want = "SocketcandBus" if client == "bulk" else "SocketCanDaemonBus"
        assert type(bus).__name__ == want
        assert (rig.can.network.notifier is None) is (client == "bulk")
        rig.start()
        b = collect(rig, 0.6)
        rig.check()
        for ch in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil", "u_coil"):
            assert b[ch].valid.sum() > 300, ch


def test_inline_simulation_when_the_rig_file_asks(tmp_path):
    f = tmp_path / "rig.yaml"
    text = builtin_text()
    assert "  process: separate" in text
    f.write_text(text.replace("  process: separate", "  process: inline", 1))
    with Rig.open(f) as rig:
        assert not rig.separate_simulation and rig._host is None
        assert type(rig.plant).__name__ == "Plant"


def test_bad_plant_parameters_in_the_separate_process_name_the_rig_file(tmp_path):
    f = tmp_path / "rig.yaml"
    f.write_text(builtin_text().replace("  set: []", "  set: [no_such_param=1]", 1))
    with pytest.raises(RigFileError) as e:
        Rig.open(f)
    assert str(f) in str(e.value) and "no_such_param" in str(e.value)


def test_rig_devices_cli():
    r = subprocess.run(
        [sys.executable, "-m", "rig", "devices", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["rig"]["simulated"] and d["can"]["bus_load"] < 0.8
    assert "33511B" in d["generator"]["identity"]
    assert set(d["can"]["nodes"]) == {"0x11", "0x12", "0x13", "0x14", "0x20", "0x30"}
    # every instrument's Instrument.describe() rows, with units where the value has one
    assert set(d["describe"]) == {
        "generator",
        "amplifier",
        "flowmeter",
        "p_ch",
        "p_h",
        "p_l",
        "p_acc",
        "x_L",
        "i_coil",
    }
    assert {
        "name": "frequency_hz",
        "value": d["describe"]["generator"][2]["value"],
        "units": "Hz",
    } in d["describe"]["generator"]
    r = subprocess.run(
        [sys.executable, "-m", "rig", "devices"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and "CAN bus" in r.stdout and "Pa" in r.stdout
    # the text is a loop over the instruments: a line naming each, then its rows
    lines = r.stdout.splitlines()
    for name in d["describe"]:
        k = next(i for i, line in enumerate(lines) if line.split()[:1] == [name])
        assert lines[k + 1].startswith("    ") and d["describe"][name][0]["name"] in lines[k + 1]


def test_rig_devices_bad_rig_file(tmp_path):
    f = tmp_path / "r.yaml"
    f.write_text("name: x\nfoo: 1\n")
    r = subprocess.run(
        [sys.executable, "-m", "rig", "devices", "--rig", str(f)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and "r.yaml" in r.stderr


@pytest.mark.parametrize("fault", ["corrupt", "truncate", "drop2", "generator_drop"])
def test_safe_state_completes_over_a_bad_reply_and_is_timed(fault):
    """Generator off and standby, each confirmed and retried: one corrupted or truncated
    amplifier reply, two lost ones, a generator that misses a reply — the safe state still
    completes, and says how long each took (each on its own: neither waits on the other)."""
    with Rig.open(paced=True) as rig:
        rig.start()
        rig.apply_drive(200.0, 4.0, 2.0)
        rig.drive_on()
        amp, gen = rig.sim["amplifier"], rig.sim["generator"]
        if fault == "corrupt":
            amp.corrupt_next_reply("command")
        elif fault == "truncate":
            amp.corrupt_next_reply("truncate")
        elif fault == "drop2":
            amp.drop_replies(2)
        else:
            gen.drop_replies(1)
        rep = rig.safe_state()
        assert rep.ok, rep.errors
        assert gen.state.output_on is False and amp.enabled is False
        assert rep.generator_off_s is not None and rep.standby_s is not None
        assert rep.generator_off_s >= 0 and rep.standby_s >= 0
        assert rep.attempts > 2  # a retry was needed and made
        assert rep.by_hand == ()


@pytest.mark.parametrize("mute", ["generator", "amplifier"])
def test_a_mute_instrument_does_not_hold_the_other_part_of_the_safe_state(mute):
    """A generator (amplifier) that stopped answering: the amplifier's standby (the generator's
    output off) is confirmed before the mute one's first attempt has even ended, and the mute
    one is retried within its own budget, every attempt on record (order, not speed: each
    attempt of the mute one lasts its request timeouts, the other's a round trip)."""
    from drivers.bench.safe_state import SAFE_ATTEMPTS, SAFE_BUDGET_S

    other = "amplifier" if mute == "generator" else "generator"
    with Rig.open(paced=True) as rig:
        rig.start()
        rig.apply_drive(200.0, 4.0, 2.0)
        rig.drive_on()
        rig.sim[mute].drop_replies(10**6)
        try:
            rep = rig.safe_state()
        finally:
            rig.sim[mute].clear_reply_faults()  # (the close below stays quick)
        tries = [a for a in rep.log if a.part == mute]
        [done] = [a for a in rep.log if a.part == other]
        assert done.ok and done.attempt == 1
        assert done.t_end_s < tries[0].t_end_s  # confirmed before the mute one's 1st try ended
        assert [a.attempt for a in tries] == list(range(1, SAFE_ATTEMPTS + 1))
        assert all(not a.ok for a in tries) and all(a.t_start_s < SAFE_BUDGET_S for a in tries)
        if mute == "generator":
            assert rig.sim["amplifier"].enabled is False and rep.generator_off_s is None
        else:
            assert rig.sim["generator"].state.output_on is False and rep.standby_s is None
        assert len(rep.by_hand) == 1 and mute in rep.by_hand[0]


def test_safe_state_that_cannot_complete_says_what_to_do_by_hand():
    with Rig.open(paced=True) as rig:
        rig.start()
        rig.sim["amplifier"].drop_replies(100)  # the amplifier stopped answering
        rep = rig.safe_state()
        assert not rep.ok and rep.standby_s is None and rep.generator_off_s is not None
        assert "amplifier standby failed after 3 attempts" in rep.errors[0]
        assert len(rep.by_hand) == 1 and "amplifier" in rep.by_hand[0]
        rig.sim["amplifier"].drop_replies(-100)  # (the close below stays quick)


def test_flow_poll_hz_out_of_reach_is_said_at_connect(tmp_path):
    # 50 Hz is above what one scan-list request allows at the Promass manual's worst case: 30
    # characters of 11 bits at 19200 baud (17.2 ms) + max(the built-in rig's 2 ms reply delay,
    # 5 ms scan access) = 45.1 Hz. Connect says so, naming poll_hz and the rate reachable
    f = tmp_path / "rig.yaml"
    text = builtin_text().replace("poll_hz: 15}", "poll_hz: 50}")
    assert text != builtin_text()
    f.write_text(text)
    with Rig.open(f, fast=True) as rig:
        polling = rig.identities()["flowmeter polling"]
    assert "WARNING: poll_hz 50 is not reachable" in polling and "about 45.1 Hz" in polling


def test_meanwhile_runs_once_while_the_simulated_bench_s_process_starts():
    """Rig.open's `meanwhile` (rig run: the model loaded into the rig's process) runs while the
    bench's process is starting, before any instrument of the rig is opened."""
    import multiprocessing as mp

    seen: list[tuple[bool, bool]] = []

    def meanwhile() -> None:
        bench = [p for p in mp.active_children() if p.name == "meha-sim"]
        seen.append((len(bench) == 1 and bench[0].is_alive(), bench[0].pid is not None))

    with Rig.open(meanwhile=meanwhile) as rig:
        assert rig.separate_simulation
        assert seen == [(True, True)]


@pytest.mark.parametrize("fast", [True, False], ids=["fast-inline", "paced-inline"])
def test_meanwhile_runs_once_before_an_inline_bench_is_built(fast):
    calls: list[int] = []
    with Rig.open(fast=fast, paced=not fast, meanwhile=lambda: calls.append(1)) as rig:
        assert not rig.separate_simulation and calls == [1]
