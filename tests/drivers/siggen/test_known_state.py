"""The generator put in a known state at connect (issue 25), end to end: another client
(pyvisa, nobody here wrote it) leaves the simulated 33511B in burst with voltage limits on and an
error in its queue; our driver connects over the LAN socket, and the plant receives a clean sine."""

from __future__ import annotations

import math

import numpy as np
import pytest

pyvisa = pytest.importorskip("pyvisa")

from drivers.core.clock import VirtualClock  # noqa: E402 - after the skip
from drivers.core.errors import SCPIError  # noqa: E402
from drivers.siggen.driver import SignalGenerator  # noqa: E402
from drivers.siggen.sim import SimSignalGenerator  # noqa: E402
from drivers.siggen.sim_tcp import ScpiTcpServer  # noqa: E402
from drivers.simkit.plant import Plant  # noqa: E402

F_HZ = 225.0
K = 1e5 / (1e5 + 50)  # the amplifier's 100 kΩ input divider


@pytest.fixture
def bench():
    clock = VirtualClock()
    plant = Plant(clock=clock, seed=0)
    plant.set_amplifier(enabled=True, gain=1.0)
    sim = SimSignalGenerator(plant)
    server = ScpiTcpServer(sim)
    yield clock, plant, sim, server
    server.close()


def leave_dirty(server: ScpiTcpServer, *commands: str) -> None:
    """Another user's session: its commands, then an undefined header left in the queue."""
    rm = pyvisa.ResourceManager("@py")
    inst = rm.open_resource(
        server.resource, read_termination="\n", write_termination="\n", timeout=2000
    )
    for c in commands:
        inst.write(c)
    inst.write("SOUR1:BOGUS 1")  # -113 "Undefined header", never read out
    assert inst.query("*OPC?") == "1"
    inst.close()
    rm.close()


def our_driver(server: ScpiTcpServer, clock: VirtualClock) -> SignalGenerator:
    host, port = server.address
    return SignalGenerator.open(f"socket://{host}:{port}", clock, timeout_s=1.0)


def cycle_peaks(plant: Plant, t0: float, n_cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """The coil voltage U on the plant's 10 kHz output grid from t0, and its peak |U| in each of
    n_cycles cycles of F_HZ."""
    t = t0 + np.arange(int(round(n_cycles / F_HZ * 1e4))) * 1e-4
    u = plant.samples(t, keys=["U"])["U"]
    k = np.floor((t - t0) * F_HZ).astype(int)
    return u, np.array([np.max(np.abs(u[k == i])) for i in range(n_cycles)])


def test_left_in_burst_with_limits_the_next_connect_drives_a_clean_sine(bench):
    clock, plant, sim, server = bench
    leave_dirty(
        server,
        "*RST",
        "OUTP:LOAD INF",
        f"FREQ {F_HZ:g}",
        "VOLT 2",
        "BURS:NCYC 3;INT:PER 0.04;:BURS:STAT ON",
        "VOLT:LIM:HIGH 0.6;LOW -0.6;STAT ON",
        "OUTP ON",
    )
    # what the coil gets while the generator is left so: 3 of every 9 cycles, clipped at 0.6 V
    _, peaks = cycle_peaks(plant, 0.0, 45)
    assert peaks.max() <= 0.6 * K + 1e-9 and peaks.min() < 0.01  # gaps between the bursts
    clock.advance_to(0.25)
    g = our_driver(server, clock)
    try:
        rep = g.known_state()
        g.apply_sine(F_HZ, 2.0, 0.0)
        g.output(True)
    finally:
        g.close()
    assert (-113, "Undefined header") in rep.stale_errors
    assert {"burst", "voltage_limit", "output"} <= set(rep.changed)
    assert not sim.modes.any_on and not sim.modes.limit_on
    # from 50 ms after the drive, 90 cycles: every cycle's peak is the amplitude (1 V, times
    # the divider). Tolerance 0.5 %: on a 10 kHz grid a 225 Hz peak can fall half a sample
    # (0.07 rad) off, 1 - cos(0.07) = 0.25 %; a burst gap or a clip would be 40-100 % off.
    u, peaks = cycle_peaks(plant, 0.30, 90)
    assert peaks == pytest.approx(np.full(90, 1.0 * K), rel=5e-3)
    # and it is a sine: a least-squares 225 Hz fit leaves under 0.1 % of the amplitude
    t = 0.30 + np.arange(u.size) * 1e-4
    basis = np.stack([np.sin(2 * math.pi * F_HZ * t), np.cos(2 * math.pi * F_HZ * t), t * 0 + 1])
    coef, *_ = np.linalg.lstsq(basis.T, u, rcond=None)
    assert math.hypot(coef[0], coef[1]) == pytest.approx(K, rel=1e-3)
    assert np.sqrt(np.mean((basis.T @ coef - u) ** 2)) < 1e-3 * K


def test_left_in_am_the_next_connect_drives_full_amplitude(bench):
    """AM at 0 % depth halves the drive (the envelope is (1 + d m)/2): after connect it is the
    full amplitude again."""
    clock, plant, sim, server = bench
    leave_dirty(
        server, "OUTP:LOAD INF", f"FREQ {F_HZ:g};VOLT 2", "AM:DEPT 0;:AM:STAT ON", "OUTP ON"
    )
    _, peaks = cycle_peaks(plant, 0.0, 20)
    assert peaks == pytest.approx(np.full(20, 0.5 * K), rel=5e-3)  # half: the leftover AM
    clock.advance_to(0.25)
    g = our_driver(server, clock)
    try:
        rep = g.known_state()
        g.apply_sine(F_HZ, 2.0, 0.0)
        g.output(True)
    finally:
        g.close()
    assert rep.changed["am"] == ("1", "0")
    _, peaks = cycle_peaks(plant, 0.30, 45)
    assert peaks == pytest.approx(np.full(45, 1.0 * K), rel=5e-3)  # tolerance as above


def test_a_stale_error_no_longer_aborts_the_first_drive(bench):
    """Without the queue read out, the first setting reports the other client's -113 as its own
    (the failure of issue 25); after `known_state` the first drive goes through."""
    clock, plant, sim, server = bench
    leave_dirty(server)
    g = our_driver(server, clock)
    try:
        with pytest.raises(SCPIError, match="-113"):
            g.apply_sine(F_HZ, 2.0, 0.0)  # the old path: someone else's error taken for ours
    finally:
        g.close()
    leave_dirty(server)
    g = our_driver(server, clock)
    try:
        assert g.known_state().stale_errors == ((-113, "Undefined header"),)
        s = g.apply_sine(F_HZ, 2.0, 0.0)
        assert (s.frequency_hz, s.vpp_v, s.load_ohm) == (F_HZ, 2.0, math.inf)
    finally:
        g.close()


def test_limits_that_survive_rst_are_switched_off_explicitly(bench):
    """A generator whose *RST leaves the voltage limits on (not confirmed either way [A]): the
    driver switches them off itself, so LOAD INF goes through (it is refused while they are on)."""
    clock, plant, sim, server = bench
    sim.rst_clears_limits = False
    leave_dirty(server, "VOLT:LIM:HIGH 1;LOW -1;STAT ON")
    g = our_driver(server, clock)
    try:
        rep = g.known_state()
    finally:
        g.close()
    assert rep.changed["voltage_limit"] == ("1", "0") and not sim.modes.limit_on
    assert "SOUR1:VOLT:LIM:STAT OFF" in sim.received and sim.state.load_ohm == math.inf
