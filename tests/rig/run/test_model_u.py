"""The model flow's uncertainty from its parameters' (rig/run/model_u.py): the stated tolerances
of model/parameters.yaml, a fit's std_error in their place, propagated by perturbed runs."""

from __future__ import annotations

import math

import pytest

from model.params import ParameterSet
from rig.run.model_u import ModelU, parameter_u
from rig.protocol.plan import Setpoints

SP = Setpoints(200.0, 4.0, 2.0, 4e5, 4.0)


def test_the_stated_tolerances_and_a_fits_standard_error_in_their_place():
    ps = ParameterSet()
    u = parameter_u(None, ps)
    p = ps.params()
    # K: tol_pct 0.5 in model/parameters.yaml, a rectangular bound: u = 0.5 % / sqrt(3)
    assert u["K"] == pytest.approx(p.K * 0.005 / math.sqrt(3))
    assert "k_R" not in u and "A_L" not in u  # no tolerance stated / in U_meas
    fitted = "electromagnetic:\n  K: {value: 0.8, unit: A/V, std_error: 0.002}\n"
    assert parameter_u(fitted, ps)["K"] == pytest.approx(0.002)  # 1 s.e., A/V is SI
    mpa = "hydraulic:\n  p_atm: {value: 0.101325, unit: MPa, std_error: 0.001}\n"
    assert parameter_u(mpa, ps)["p_atm"] == pytest.approx(1000.0)  # MPa -> Pa


def test_u_model_is_the_law_over_the_perturbed_runs():
    p = ParameterSet().params()
    none = ModelU(p, {}, [SP], 1.0)
    assert none.get(0) == 0.0  # no parameter with an uncertainty: the model counts as exact
    one = ModelU(p, {"K": 0.01 * p.K}, [SP, SP], 1.0)
    u1 = one.get(0)
    two = ModelU(p, {"K": 0.01 * p.K, "lam_s": 0.01 * p.lam_s}, [SP], 1.0)
    u2 = two.get(0)
    # flow rises with K and lam_s (Fig 3's level): both terms count, in quadrature
    assert 0 < u1 < u2 < 2 * u1 + 1e-12 + u2  # (u2 > u1: a second term adds)
    assert u2 > u1 * 1.05
    assert one.get(1) == u1  # the same set-points: computed once
    assert math.isnan(one.get(5))


def test_the_background_process_gives_the_same_numbers_and_ends_when_stopped():
    """A run in real time computes U_model in a process of its own (the acquisition's process
    carries none of it): every step gets the numbers computed here, and stop() ends it."""
    import time

    p = ParameterSet().params()
    u = {"K": 0.01 * p.K}
    sp2 = Setpoints(200.0, 6.0, 3.0, 4e5, 8.0)
    mu = ModelU(p, u, [SP, sp2, SP], 1.0)
    mu.start(process=True)
    # a budget, not a measurement: a spawn and 4 short runs (~2 s quiet)
    t_end = time.monotonic() + 60.0
    while any(mu.peek(i) is None for i in range(3)) and time.monotonic() < t_end:
        time.sleep(0.05)
    here = ModelU(p, u, [SP, sp2], 1.0)
    assert mu.peek(0) == here.get_channels(0)  # the same code and kernel: the same numbers
    assert mu.peek(1) == here.get_channels(1)
    assert mu.peek(2) is mu.peek(0)  # the same set-points: one result
    mu.stop()
    assert mu._proc is not None and not mu._proc.is_alive()

    many = ModelU(p, u, [Setpoints(200.0, 6.0, 3.0, 4e5, float(k)) for k in range(40)], 1.0)
    many.start(process=True)
    t0 = time.monotonic()
    many.stop()  # mid-way (or before its first result): ended, not waited for
    assert many._proc is not None and not many._proc.is_alive()
    assert time.monotonic() - t0 < 30.0  # a budget: stop_process's joins are 1 + 1 s


def test_stop_without_waiting_signals_the_process_and_a_later_stop_reaps_it():
    """The run's clean-up ends the background process at its start and waits for it once the
    session is closed (rig/run/run_ends.py): stop(wait=False) only sends the SIGTERM."""
    import signal

    p = ParameterSet().params()
    mu = ModelU(
        p, {"K": 0.01 * p.K}, [Setpoints(200.0, 6.0, 3.0, 4e5, float(k)) for k in range(40)], 1.0
    )
    mu.start(process=True)
    mu.stop(wait=False)
    assert mu._proc is not None
    mu.stop()  # (a second stop: waits, once more signalled if it is still there)
    assert not mu._proc.is_alive() and mu._proc.exitcode == -signal.SIGTERM
