"""Stage 3: bulk modulus (eq 18), orifices (eqs 21-22), reeds (23-24), pipes, accumulator."""

import math

import pytest

from model import load_params
from model.hydraulic import (
    accumulator_rate,
    air_fraction,
    bulk_modulus,
    chamber_volume,
    orifice_flow,
    pipe_drop,
    pipe_dqdt,
    pipe_flow_static,
    pressure_rate,
    reed_accel,
)

P = load_params()


def test_no_air_gives_beta_f():
    for p in (1e5, 1e6, 1e7):
        assert bulk_modulus(p, P.beta_f, 0.0, P.p_atm, P.p_min) == pytest.approx(
            P.beta_f, rel=1e-14
        )


def test_air_fraction_follows_boyle_and_stiffens_the_oil():
    p1, p2 = 2e5, 8e5
    x1, x2 = (air_fraction(p, P.dV_air, P.p_atm, P.p_min) for p in (p1, p2))
    assert x1 * p1 == pytest.approx(x2 * p2, rel=1e-14)  # p V = const (eq 14)
    assert air_fraction(P.p_atm, P.dV_air, P.p_atm, P.p_min) == pytest.approx(P.dV_air)
    b1, b2 = (bulk_modulus(p, P.beta_f, P.dV_air, P.p_atm, P.p_min) for p in (p1, p2))
    assert b1 < b2 < P.beta_f
    # eq 18 closed form at p2
    d = P.dV_air
    expect = 1 / (d * P.p_atm / p2**2 + (1 - d * P.p_atm / p2) / P.beta_f)
    assert b2 == pytest.approx(expect, rel=1e-12)


def test_bulk_modulus_floored_at_low_pressure():
    b = bulk_modulus(-5e5, P.beta_f, P.dV_air, P.p_atm, P.p_min)
    assert b == bulk_modulus(P.p_min, P.beta_f, P.dV_air, P.p_atm, P.p_min)
    assert b > 0


def test_orifice_zero_when_closed_and_odd():
    args = (P.c_d, P.w, P.A_port, P.rho, P.p_tr)
    assert orifice_flow(0.0, 1e5, *args) == 0.0
    assert orifice_flow(-1e-5, 1e5, *args) == 0.0
    for dp in (1.0, 1e3, 1e5, 1e6):
        assert orifice_flow(1e-4, -dp, *args) == -orifice_flow(1e-4, dp, *args)
    assert orifice_flow(1e-4, 0.0, *args) == 0.0


def test_orifice_tends_to_square_root_law_and_caps_at_port():
    x, dp = 1e-4, 1e6  # dp >> p_tr: smoothing error (p_tr/dp)^2/4 ~ 1e-6
    sqrt_law = P.c_d * P.w * x * math.sqrt(2 * dp / P.rho)
    assert orifice_flow(x, dp, P.c_d, P.w, P.A_port, P.rho, P.p_tr) == pytest.approx(
        sqrt_law, rel=1e-5
    )
    wide = orifice_flow(1.0, dp, P.c_d, P.w, P.A_port, P.rho, P.p_tr)
    assert wide == pytest.approx(P.c_d * P.A_port * math.sqrt(2 * dp / P.rho), rel=1e-5)


def test_reed_static_opening_and_seat():
    dp = 2e5
    x_eq = dp * P.A_R / P.k_R
    assert reed_accel(
        x_eq, 0.0, dp, P.m_R, P.c_R, P.k_R, P.A_R, P.k_seat, P.c_seat
    ) == pytest.approx(0.0, abs=1e-6)
    # closed on its seat by a reverse pressure: penalty equilibrium
    x_seat = -dp * P.A_R / (P.k_R + P.k_seat)
    assert reed_accel(
        x_seat, 0.0, -dp, P.m_R, P.c_R, P.k_R, P.A_R, P.k_seat, P.c_seat
    ) == pytest.approx(0.0, abs=1e-6)


def test_pipe_losses_and_static_inverse():
    R, K = 4e6, 3e10
    for q in (-3e-5, -1e-7, 0.0, 2e-6, 5e-5):
        dp = pipe_drop(q, R, K)
        assert dp == pytest.approx(R * q + K * q * abs(q))  # minor loss keeps its sign
        assert pipe_flow_static(dp, R, K) == pytest.approx(q, rel=1e-9, abs=1e-18)
        assert pipe_dqdt(dp, q, 1e6, R, K) == pytest.approx(0.0, abs=1e-9)
    assert pipe_flow_static(1e5, R, 0.0) == pytest.approx(1e5 / R)


def test_continuity_and_accumulator_gas_law():
    assert pressure_rate(1e9, 1e-6, 1e-6) == pytest.approx(1e9)
    assert chamber_volume(P.A_p, P.L_p, 0.0) == pytest.approx(P.A_p * P.L_p)
    p0 = 5e5
    # isothermal: at the pre-charge, dp/dt = p q / V_g0
    assert accumulator_rate(p0, 1e-6, 1e-4, p0, 1.0) == pytest.approx(p0 * 1e-6 / 1e-4)
    # at twice the pressure the gas has half the volume: dp/dt four times larger
    assert accumulator_rate(2 * p0, 1e-6, 1e-4, p0, 1.0) == pytest.approx(4 * p0 * 1e-6 / 1e-4)
    # polytropic n: V = V0 (p0/p)^(1/n)
    n = 1.4
    assert accumulator_rate(2 * p0, 1e-6, 1e-4, p0, n) == pytest.approx(
        n * 2 * p0 * 1e-6 / (1e-4 * 0.5 ** (1 / n))
    )


def test_one_division_bulk_modulus_is_eq_18_to_rounding():
    # eq 18 as the paper writes it, against the kernel's form over one denominator; the
    # tolerance: a few roundings of each form (the two differ in the last bits only)
    d = P.dV_air
    for p in (P.p_min, 2e4, 1e5, 4e5, 1e6, 5e6, 3e7):
        x = min(d * P.p_atm / p, 1.0)
        eq18 = 1 / (x / p + (1 - x) / P.beta_f)
        assert bulk_modulus(p, P.beta_f, d, P.p_atm, P.p_min) == pytest.approx(eq18, rel=1e-14)
    # all air (x capped at 1): beta_e = p
    assert bulk_modulus(1e4, P.beta_f, 0.5, 1e5, 1e3) == 1e4


def test_orifice_under_one_root_is_eqs_21_22_to_rounding():
    # the smoothed law written out (c_d A sqrt(2/rho) dp / (dp^2 + p_tr^2)^(1/4)); the
    # tolerance: a few roundings (one root and one division fewer on the kernel's side)
    A = P.w * 1e-4
    for dp in (-3e6, -1e5, -50.0, 1.0, 2e3, 7e5, 4e7):
        direct = P.c_d * A * math.sqrt(2 / P.rho) * dp / (dp * dp + P.p_tr**2) ** 0.25
        got = orifice_flow(1e-4, dp, P.c_d, P.w, P.A_port, P.rho, P.p_tr)
        assert got == pytest.approx(direct, rel=1e-14)


def test_isothermal_accumulator_is_the_polytropic_law_at_n_1():
    # the isothermal branch (no gas volume formed) against eq 33's general form at n = 1;
    # the tolerance: a few roundings
    p0 = 4e5 + P.p_atm
    for p in (0.5 * p0, p0, 3.0 * p0):
        V = 1e-4 * (p0 / p) ** (1.0 / 1.0)
        assert accumulator_rate(p, 2e-6, 1e-4, p0, 1.0) == pytest.approx(
            1.0 * p * 2e-6 / V, rel=1e-14
        )


def test_reed_force_is_mass_times_eqs_23_24():
    from model.hydraulic import reed_force

    args = (P.c_R, P.k_R, P.A_R, P.k_seat, P.c_seat)
    for x, v, dp in ((2e-5, 0.1, 3e5), (-1e-6, -0.02, -2e5), (0.0, 0.0, 0.0)):
        F = reed_force(x, v, dp, *args)
        assert F / P.m_R == reed_accel(x, v, dp, P.m_R, *args)
