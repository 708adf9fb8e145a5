"""Stage 2: magnetostriction with pre-stress (eqs 4-5), force (eq 6), piston (eq 7)."""

import math

import pytest

from model import load_params
from model.magnetoelastic import (
    magnetostriction,
    magnetostrictive_force,
    piston_accel,
    prestress,
    prestress_factor,
)

P = load_params()


def test_quadratic_law_and_even_in_M():
    for M in (1e4, 3e5, P.Ms):
        lam = magnetostriction(M, P.Ms, P.lam_s, 0.0, P.sig_opt, P.sig_max)
        assert lam == pytest.approx(P.lam_s * (M / P.Ms) ** 2, rel=1e-14)  # factor 1 at sigma = 0
        assert magnetostriction(-M, P.Ms, P.lam_s, 0.0, P.sig_opt, P.sig_max) == lam


def test_eq5_tends_to_eq4():
    # with a vanishing optimal stress and no upper reduction the factor is 3/2: eq 4
    lam = magnetostriction(P.Ms / 2, P.Ms, P.lam_s, 1e6, 1e-6, 1e30)
    assert lam == pytest.approx(1.5 * P.lam_s * 0.25, rel=1e-9)


def test_prestress_factor_peaks_near_optimum_and_falls_above():
    s_opt = P.sig_opt
    assert prestress_factor(0.0, s_opt, P.sig_max) == 1.0
    assert prestress_factor(s_opt, s_opt, P.sig_max) == pytest.approx(
        1 + 0.5 * 0.964027580, rel=1e-8
    )
    above = prestress_factor(s_opt + 0.5 * P.sig_max, s_opt, P.sig_max)
    assert above == pytest.approx(
        0.5 * (1 + 0.5 * math.tanh(2 * (s_opt + 0.5 * P.sig_max) / s_opt))
    )
    assert prestress_factor(s_opt + 2 * P.sig_max, s_opt, P.sig_max) == 0.0


def test_prestress_follows_chamber_pressure_or_is_constant():
    assert prestress(0.4e6, P.sig0, P.A_p, P.A_G, True) == pytest.approx(
        P.sig0 + 0.4e6 * P.A_p / P.A_G
    )
    assert P.A_p / P.A_G == pytest.approx((23.4 / 6.4) ** 2)  # ~13, ERRATA
    assert prestress(0.4e6, P.sig0, P.A_p, P.A_G, False) == P.sig0
    assert prestress(-1e9, P.sig0, P.A_p, P.A_G, True) == 0.5 * P.sig0  # floor


def test_force_and_piston_equilibrium():
    lam = 5e-4
    F_b = magnetostrictive_force(lam, P.A_G, P.E_G)
    assert F_b == pytest.approx(P.A_G * P.E_G * lam)
    k = P.k_d + P.k_s + P.k_G
    x_eq = (F_b - 0.4e6 * P.A_p) / k
    assert piston_accel(
        x_eq, 0.0, F_b, 0.4e6, P.m_p + P.m_G / 3, P.c_p + P.c_G, k, P.A_p
    ) == pytest.approx(0.0, abs=1e-6)
    assert P.k_G == pytest.approx(P.E_G * P.A_G / P.l_G)
    # damping opposes velocity
    assert piston_accel(x_eq, 1.0, F_b, 0.4e6, 0.1, 100.0, k, P.A_p) == pytest.approx(
        -100.0 / 0.1, rel=1e-6
    )


def test_prestress_factor_by_one_exp_is_the_tanh_of_eq_5():
    # eq 5's 1 + tanh(2 sigma/sigma_opt)/2 (below sigma_opt), against the exp form the
    # kernel evaluates; the tolerance: a few roundings, and an absolute floor near sigma = 0
    s_opt = P.sig_opt
    for sigma in (0.0, 1e3, 0.05 * s_opt, 0.3 * s_opt, 0.99 * s_opt):
        want = 1.0 + 0.5 * math.tanh(2.0 * sigma / s_opt)
        assert prestress_factor(sigma, s_opt, P.sig_max) == pytest.approx(
            want, rel=1e-14, abs=1e-15
        )
    # far above (tanh = 1 exactly): the factor is 1.5 times the reduction
    assert prestress_factor(1e3 * s_opt, s_opt, 1e9 * s_opt) == pytest.approx(1.5 * (1 - 999e-9))


def test_piston_force_is_mass_times_eq_7():
    from model.magnetoelastic import piston_force

    m_eff, c_tot, k_tot = P.m_p + P.m_G / 3, P.c_p + P.c_G, P.k_d + P.k_s + P.k_G
    for x, v, F_b, p in ((1e-6, 0.01, 500.0, 4e5), (-2e-6, -0.03, 0.0, 1e6)):
        F = piston_force(x, v, F_b, p, c_tot, k_tot, P.A_p)
        assert F / m_eff == piston_accel(x, v, F_b, p, m_eff, c_tot, k_tot, P.A_p)
