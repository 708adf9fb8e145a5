"""The simulated plant: the model on the rig clock, inputs applied at exact rig times."""

import threading
import time

import numpy as np
import pytest

from drivers.core.clock import VirtualClock, WallClock
from drivers.simkit.plant import CHANNELS, Plant
from model import Conditions, Model, SineDrive, load_params


def running(clock, **kw):
    p = Plant(clock=clock, **kw)
    p.set_amplifier(enabled=True, gain=1.0)
    p.set_generator(frequency_hz=225, vpp_v=6, offset_v=3, output_on=True)
    return p


def test_plant_equals_the_model_run_directly():
    c = VirtualClock()
    p = running(c)
    t = np.linspace(0.05, 0.2, 1501)
    c.advance_to(0.2)
    d = p.samples(t)
    assert set(d) == set(CHANNELS)
    # the same history run directly: at rest with no drive, the sine switched on at t = 0
    m = Model(load_params())
    cond = Conditions(frequency_hz=0, vpp_v=0, bias_v=0)
    s = m.start(cond, SineDrive(0.0, 0.0, 0.0))
    _, r = m.advance(s, 0.2, t_out=t, drive=SineDrive(225.0, 6.0, 3.0))
    # chunking changes the integrator's step sequence only; the reeds' bounces amplify that a
    # little: RMS within 1 % of each signal's range
    for k in ("p_ch", "p_h", "x_L", "i", "flow"):
        rms = np.sqrt(np.mean((d[k] - r[k]) ** 2))
        assert rms < 1e-2 * np.ptp(r[k]), k


def test_output_off_means_no_current_and_no_flow():
    c = VirtualClock()
    p = Plant(clock=c)
    c.advance_to(0.1)
    d = p.samples(np.linspace(0.0, 0.1, 101))
    assert np.max(np.abs(d["i"])) < 1e-9 and np.max(np.abs(d["flow"])) < 1e-12


def test_change_applies_at_the_command_time_even_if_computed_ahead():
    c = VirtualClock()
    p = running(c)
    c.advance_to(0.1)
    p.sample(0.15)  # computed beyond "now"
    p.set_generator(frequency_hz=225, vpp_v=6, offset_v=3, output_on=False)  # at t = 0.1
    U = p.samples(np.array([0.099, 0.1005, 0.12]))["U"]
    assert U[0] != 0.0 and U[1] == 0.0 and U[2] == 0.0


def test_frequency_change_keeps_phase_continuous():
    c = VirtualClock()
    p = running(c)
    c.advance_to(0.0123)
    p.set_generator(frequency_hz=150, vpp_v=6, offset_v=3, output_on=True)
    U = p.samples(np.array([0.0123 - 1e-7, 0.0123 + 1e-7]))["U"]
    # dU/dt <= pi f Vpp ~ 4e3 V/s: 0.2 us apart the voltage moves < 1e-3 V unless the phase jumps
    assert abs(U[1] - U[0]) < 1e-3


def test_load_recentre_accumulator_and_fault_offset():
    c = VirtualClock()
    p = running(c)
    c.advance_to(0.3)
    x = p.sample(0.3)["x_L"]
    assert x > 0
    p.recentre()
    d = p.sample(0.3 + 1e-4)
    assert abs(d["x_L"]) < 1e-4 and d["volume"] > 0.9 * p.params.A_L * x
    p.set_load(8.0)
    assert p.conditions.load_kg == 8.0
    p.set_accumulator(0.6e6)
    assert p.sample(0.3 + 2e-4)["p_acc"] == pytest.approx(0.6e6, rel=1e-3)
    p.inject_pressure_offset("p_h", 5e6)
    assert p.sample(0.31)["p_h"] > 5e6
    with pytest.raises(ValueError):
        p.set_load(-1)


def test_real_time_thread_keeps_ahead_of_the_wall_clock():
    w = WallClock()
    p = running(w)
    p.start()
    try:
        time.sleep(0.3)
        t_now = w.now()
        ahead = p._state.t - t_now
        v = p.sample(t_now)
    finally:
        p.stop()
    # the horizon is ahead of now, so the sample was served from what was computed (how fast
    # that is, is a benchmark's question: benchmarks/acquisition.py)
    assert ahead > 0
    assert np.isfinite(v["p_h"])


def test_real_time_thread_is_not_niced_below_the_instruments():
    """The compute-ahead thread holds the GIL between integrations: niced, it was preempted
    holding it and stalled the process's every thread (the SYNC answers among them)."""
    import os

    w = WallClock()
    p = running(w)
    p.start()
    try:
        t_end = time.monotonic() + 30.0  # a budget for the thread's first loop, not a measurement
        while p._state.t < w.now() and time.monotonic() < t_end:
            time.sleep(0.01)
        assert p._thread is not None and p._thread.native_id is not None
        nice = os.getpriority(os.PRIO_PROCESS, p._thread.native_id)
    finally:
        p.stop()
    assert nice == os.getpriority(os.PRIO_PROCESS, 0)


def test_a_value_read_ahead_of_the_clock_is_not_reused_after_a_change():
    """In --fast the SYNC thread has the plant compute t_k before the clock reaches it; the
    piston re-centred at t_c < t_k meanwhile must show in SYNC k's sample (seen once in CI: a
    stale pre-re-centring x_L became the twin's reference, a 90 mm offset for a whole step)."""
    clock = VirtualClock()
    plant = running(clock)
    clock.advance_to(0.2)
    t_k = 0.201
    before = plant.sample(t_k)["x_L"]  # computed ahead (the master's before_sync)
    assert abs(before) > 1e-3  # the piston has moved (0.2 s at 225 Hz, 6 Vpp)
    plant.recentre()  # at t_c = 0.2 < t_k
    clock.advance_to(t_k)
    after = plant.sample(t_k)["x_L"]  # what the nodes read when SYNC k arrives
    assert abs(after) < 1e-4, (before, after)  # ~0.1 mm/ms of travel since t_c


def test_computing_ahead_holds_no_lock_and_drops_a_chunk_an_input_change_overtook():
    c = VirtualClock()
    p = running(c)
    c.advance_to(0.05)
    p.sample(0.05)
    orig = p.model.advance
    changed = []

    def advance(*a, **k):
        if not changed and threading.current_thread() is threading.main_thread():
            changed.append(None)
            # an instrument changes an input while the background thread integrates: it must
            # not have to wait for the chunk (the lock is free), and the chunk must not be kept
            th = threading.Thread(
                target=p.set_generator,
                kwargs=dict(frequency_hz=225, vpp_v=6, offset_v=3, output_on=False),
            )
            th.start()
            th.join(2.0)
            changed[0] = not th.is_alive()
        return orig(*a, **k)

    p.model.advance = advance
    p._compute_ahead(0.12)
    assert changed == [True]  # the change went through during the integration
    assert p._state.t >= 0.12 - 1e-9
    U = p.samples(np.array([0.049, 0.0505, 0.1, 0.119]))["U"]
    assert U[0] != 0.0 and np.all(U[1:] == 0.0)  # the change holds from t = 0.05 on


def test_sample_is_the_linear_interpolation_of_its_chunk_bit_for_bit():
    """sample(t) (the per-SYNC path, on Python lists) gives exactly the floats of interpolating
    its chunk's arrays as numpy does it (a + w (b - a) between the grid points either side of t,
    the left one at a grid time): what the CAN nodes encode must not move by one ulp."""
    c = VirtualClock()
    p = running(c)
    c.advance_to(0.1)
    p.inject_pressure_offset("p_h", 1234.5)
    rng = np.random.default_rng(7)
    ts = np.concatenate([rng.uniform(0.001, 0.099, 200), np.arange(1, 990) * 1e-4])
    for t in map(float, ts):
        got = p.sample(t)
        k = max(i for i, ch in enumerate(p._chunks) if ch[0] <= t)
        _, _, tt, vals = p._chunks[k]
        if t > tt[-1]:
            _, _, tt, vals = p._chunks[k + 1]
        j = min(max(int(np.searchsorted(tt, t)), 1), len(tt) - 1)
        w = (t - tt[j - 1]) / (tt[j] - tt[j - 1])
        rows = np.array([vals[key] for key in CHANNELS])
        want = dict(zip(CHANNELS, (rows[:, j - 1] + w * (rows[:, j] - rows[:, j - 1])).tolist()))
        want["p_h"] += 1234.5
        assert got == want, t


def test_chunk_grid_is_numpys_linspace_bit_for_bit():
    """The chunks' output times (the plant thread's own grid) are the floats np.linspace gives,
    so that the model is integrated to exactly the same times as before."""
    from drivers.simkit.plant import _grid

    rng = np.random.default_rng(11)
    for i in range(3000):
        t0 = float(rng.uniform(0.0, 1e5 if i % 2 else 10.0))
        t1 = t0 + float(rng.choice([0.02, 1e-3, 1e-9, rng.uniform(0.0, 0.05)]))
        n = int(rng.integers(2, 5000))
        assert _grid(t0, t1, n).tobytes() == np.linspace(t0, t1, n).tobytes(), (t0, t1, n)
    assert _grid(2.0, 2.0, 5).tobytes() == np.linspace(2.0, 2.0, 5).tobytes()


def test_after_an_input_change_the_plant_computes_a_short_lead_then_the_full_one_again():
    """Right after a change of input (a ramp's next setting may come 20 ms later) the
    compute-ahead thread keeps CHANGE_LEAD_S ahead, not lead_s: what it computes beyond the next
    change is thrown away; CHANGE_HOLD_S later the full lead again."""
    from drivers.simkit.plant import CHANGE_HOLD_S, CHANGE_LEAD_S

    w = WallClock()
    p = running(w)
    t_c = w.now()
    p.set_generator(frequency_hz=100.0, vpp_v=2.0, offset_v=1.0, output_on=True)
    assert p._lead(t_c + 0.01) == CHANGE_LEAD_S < p.lead_s
    assert p._lead(t_c + CHANGE_HOLD_S + 0.05) == p.lead_s


def test_a_real_time_reader_past_the_horizon_computes_up_to_now_in_one_go():
    """A reader asking for a time the plant has not reached (the first SYNC after an input
    change) computes up to now, not only to its own time: the SYNCs carried after it in the
    same batch (up to now) find their values computed."""
    w = WallClock()
    p = running(w)  # (no compute-ahead thread: only readers compute)
    p.set_generator(frequency_hz=100.0, vpp_v=2.0, offset_v=1.0, output_on=True)
    t_c = p._state.t
    time.sleep(0.03)
    p.sample(t_c + 0.001)
    assert p._state.t >= t_c + 0.03  # up to the reading's now, not to t_c + 1 ms
