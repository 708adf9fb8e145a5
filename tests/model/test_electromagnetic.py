"""Stage 1: amplifier (eq 1), eddy current (eq 2), Jiles-Atherton (eq 3)."""

import math

import numpy as np
import pytest

from model import load_params
from model.electromagnetic import (
    amplifier_accel,
    amplifier_current,
    amplifier_response,
    anhysteretic_M,
    eddy_dHdt,
    ja_dMdH,
    langevin,
    langevin_both,
    langevin_deriv,
    static_field,
)

P = load_params()


@pytest.mark.parametrize("x", [1e-6, 1e-4, 9.9e-4, -5e-4])
def test_langevin_series_near_zero(x):
    # the series x/3 - x^3/45 is used below 1e-3; the next term (2x^5/945) is < 1e-15 relative there
    assert langevin(x) == pytest.approx(x / 3 - x**3 / 45, rel=1e-12)
    assert langevin_deriv(x) == pytest.approx(1 / 3 - x * x / 15, rel=1e-12)


def test_langevin_continuous_at_series_switch():
    # closed form evaluated just above the switch; cancellation in coth(x) - 1/x at x ~ 1e-3 costs
    # about 1e-10 relative, so the two branches must agree to 1e-8
    x = 1.0001e-3
    closed = 1 / math.tanh(x) - 1 / x
    assert langevin(x) == pytest.approx(closed, rel=1e-8)
    assert langevin(0.999e-3) == pytest.approx(1 / math.tanh(0.999e-3) - 1 / 0.999e-3, rel=1e-6)


@pytest.mark.parametrize("x", [0.01, 0.3, 1.0, 3.0, 10.0, 29.0, 31.0, 100.0])
def test_langevin_closed_form_odd_and_saturating(x):
    assert langevin(x) == pytest.approx(1 / math.tanh(x) - 1 / x, rel=1e-12)
    assert langevin(-x) == -langevin(x)
    assert 0.0 < langevin(x) < 1.0
    L, dL = langevin_both(x)
    assert L == pytest.approx(langevin(x), rel=1e-12)
    assert dL == pytest.approx(langevin_deriv(x), rel=1e-9, abs=1e-15)
    h = 1e-6 * max(1.0, x)  # central difference, error O(h^2) ~ 1e-12
    assert langevin_deriv(x) == pytest.approx(
        (langevin(x + h) - langevin(x - h)) / (2 * h), rel=1e-5
    )


def test_langevin_saturation_limit():
    # L(x) -> 1 - 1/x for large x (the exponential part is e^-2x, negligible at x = 50)
    assert langevin(50.0) == pytest.approx(1 - 1 / 50.0, rel=1e-15)
    assert anhysteretic_M(1e9, P.Ms, P.a_JA, P.alpha) == pytest.approx(P.Ms, rel=1e-4)


def test_anhysteretic_self_consistent():
    M = anhysteretic_M(2e4, P.Ms, P.a_JA, P.alpha)
    assert M == pytest.approx(P.Ms * langevin((2e4 + P.alpha * M) / P.a_JA), rel=1e-8)


def ja_loop(k, H_amp=8e4, n_cycles=3, n=4000):
    """Integrate dM/dH along a triangular H history (midpoint rule)."""
    H_path = np.concatenate(
        [np.linspace(0, H_amp, n // 4, endpoint=False)]
        + [
            np.concatenate(
                [
                    np.linspace(H_amp, -H_amp, n // 2, endpoint=False),
                    np.linspace(-H_amp, H_amp, n // 2, endpoint=False),
                ]
            )
        ]
        * n_cycles
        + [np.array([H_amp])]
    )
    M = np.zeros_like(H_path)
    for j in range(1, len(H_path)):
        dH = H_path[j] - H_path[j - 1]
        d = 1.0 if dH >= 0 else -1.0
        Hm = H_path[j - 1] + dH / 2
        Mm = M[j - 1] + 0.5 * dH * ja_dMdH(
            H_path[j - 1], M[j - 1], d, P.Ms, P.a_JA, P.alpha, P.c_JA, k
        )
        M[j] = M[j - 1] + dH * ja_dMdH(Hm, Mm, d, P.Ms, P.a_JA, P.alpha, P.c_JA, k)
    return H_path, M, n


def _branch(H, M, n, cycle, descending):
    start = n // 4 + cycle * n + (0 if descending else n // 2)
    return H[start : start + n // 2], M[start : start + n // 2]


def coercivity(H, M, n, cycle=2):
    Hd, Md = _branch(H, M, n, cycle, True)
    j = np.nonzero(np.diff(np.sign(Md)))[0][0]
    return -np.interp(0.0, [Md[j + 1], Md[j]], [Hd[j + 1], Hd[j]])


def test_ja_loop_closes_after_a_cycle():
    H, M, n = ja_loop(P.k_JA)
    end2 = M[n // 4 + 2 * n]  # at +H_amp after cycle 2
    end3 = M[-1]  # at +H_amp after cycle 3
    # after the initial curve the loop repeats; 0.1 % of Ms covers the midpoint-rule error
    assert abs(end3 - end2) < 1e-3 * P.Ms


def test_ja_loop_point_symmetric():
    H, M, n = ja_loop(P.k_JA)
    Hd, Md = _branch(H, M, n, 2, True)
    Ha, Ma = _branch(H, M, n, 2, False)
    # descending branch at H equals minus the ascending branch at -H (odd symmetry of the loop);
    # 1 % of Ms: the discretisation of the reversal points
    Ma_at = np.interp(-Hd[::-1], Ha, Ma)[::-1]
    assert np.max(np.abs(Md + Ma_at)) < 1e-2 * P.Ms


def test_ja_has_hysteresis_and_coercivity_grows_with_k():
    Hc = [coercivity(*ja_loop(k)) for k in (1000.0, 4000.0, 12000.0)]
    assert Hc[0] > 0
    assert Hc[0] < Hc[1] < Hc[2]


def test_ja_irreversible_slope_clipped_on_reversal():
    # just after H reverses, M_an - M_irr has the old sign: dM_irr/dH would be negative and is
    # clipped, leaving only the reversible part c dM_an/dH_e (times the mean-field factor)
    M = anhysteretic_M(3e4, P.Ms, P.a_JA, P.alpha) * 0.9  # below the anhysteretic: rising branch
    up = ja_dMdH(3e4, M, 1.0, P.Ms, P.a_JA, P.alpha, P.c_JA, P.k_JA)
    down = ja_dMdH(3e4, M, -1.0, P.Ms, P.a_JA, P.alpha, P.c_JA, P.k_JA)
    assert up > down > 0


def test_amplifier_dc_gain_is_K():
    wn = 2 * math.pi * P.fn_amp
    assert abs(amplifier_response(0.0, P.K, wn, P.zeta, P.T_lead)) == pytest.approx(P.K, rel=1e-12)
    # the state-space form has its equilibrium at x = K U with i = x
    assert amplifier_accel(P.K * 3.0, 0.0, 3.0, P.K, wn, P.zeta) == pytest.approx(0.0, abs=1e-9)
    assert amplifier_current(P.K * 3.0, 0.0, P.T_lead) == P.K * 3.0


def test_amplifier_lead_adds_phase():
    wn = 2 * math.pi * P.fn_amp
    for f in (50.0, 225.0, 400.0):
        with_lead = np.angle(amplifier_response(f, P.K, wn, P.zeta, P.T_lead))
        without = np.angle(amplifier_response(f, P.K, wn, P.zeta, 0.0))
        assert with_lead - without == pytest.approx(math.atan(2 * math.pi * f * P.T_lead), rel=1e-9)


def test_amplifier_state_space_matches_transfer_function():
    # integrate eq 1 in state-space form with a sine and compare the steady amplitude with |G|
    wn, f = 2 * math.pi * P.fn_amp, 225.0
    dt, x, xd = 1e-6, 0.0, 0.0
    t_end = 0.06
    n = int(t_end / dt)
    i_hist = np.empty(n)
    for k in range(n):  # RK2 (midpoint); error ~ (wn dt)^2 ~ 3e-6
        t = k * dt
        U = math.sin(2 * math.pi * f * t)
        a1 = amplifier_accel(x, xd, U, P.K, wn, P.zeta)
        xm, xdm = x + 0.5 * dt * xd, xd + 0.5 * dt * a1
        Um = math.sin(2 * math.pi * f * (t + dt / 2))
        am = amplifier_accel(xm, xdm, Um, P.K, wn, P.zeta)
        x, xd = x + dt * xdm, xd + dt * am
        i_hist[k] = amplifier_current(x, xd, P.T_lead)
    amp = np.max(np.abs(i_hist[n // 2 :]))  # transient (decay time 1/(zeta wn) ~ 0.8 ms) gone
    assert amp == pytest.approx(abs(amplifier_response(f, P.K, wn, P.zeta, P.T_lead)), rel=2e-3)


def test_eddy_time_constant_closed_form_and_lag():
    tau = P.mu0 * P.mu_G * P.r_G**2 / (4 * P.k_L * P.rho_G)
    assert P.tau_eddy == pytest.approx(tau, rel=1e-15)
    assert 1e-5 < tau < 1e-3  # ~0.1 ms for a solid Terfenol-D rod of 6.4 mm radius
    H0 = static_field(2.0, P.N, P.k_f, P.l_G)
    assert H0 == pytest.approx(P.N * 2.0 / (P.k_f * P.l_G))
    assert eddy_dHdt(0.0, H0, tau) == pytest.approx(H0 / tau)
    assert eddy_dHdt(H0, H0, tau) == 0.0
