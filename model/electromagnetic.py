"""Stage 1 — electrical-magnetic transformation (paper §2.1, eqs 1-3).

Voltage U -> coil current i (amplifier + coil, eq 1) -> applied field H (eddy current, eq 2)
-> magnetisation M (Jiles-Atherton, eq 3).
"""

import math

from ._jit import jit


@jit
def amplifier_accel(x, xd, U, K, wn, zeta):
    """Eq 1 in state-space form (ERRATA): x'' + 2 zeta wn x' + wn^2 x = K wn^2 U; returns x''."""
    return K * wn * wn * U - 2.0 * zeta * wn * xd - wn * wn * x


@jit
def amplifier_current(x, xd, T_lead):
    """Eq 1 output: i = x + T x' (the RC lead; T is a time constant in seconds, ERRATA)."""
    return x + T_lead * xd


def amplifier_response(f_hz, K, wn, zeta, T_lead):
    """Eq 1 as a complex frequency response G(j 2 pi f) = I/U (closed form, for tests and reports)."""
    s = 2j * math.pi * f_hz
    return K * wn * wn * (1.0 + T_lead * s) / (s * s + 2.0 * zeta * wn * s + wn * wn)


@jit
def static_field(i, N, k_f, l_G):
    """Eq 2 without the eddy-current lag: H0 = N i / (k_f l_G)."""
    return N * i / (k_f * l_G)


@jit
def eddy_dHdt(H, H0, tau):
    """Eq 2 as a first-order lag: tau dH/dt = H0 - H, tau = mu0 mu_G R_G^2 / (4 k_L rho_G)."""
    return (H0 - H) / tau


@jit
def langevin(x):
    """L(x) = coth(x) - 1/x (eq 3 with the bracket corrected, ERRATA); series near 0."""
    ax = abs(x)
    if ax < 1e-3:
        return x / 3.0 - x * x * x / 45.0
    if ax > 30.0:
        return math.copysign(1.0, x) - 1.0 / x
    return 1.0 / math.tanh(x) - 1.0 / x


@jit
def langevin_deriv(x):
    """dL/dx = 1/x^2 - 1/sinh^2(x); series 1/3 - x^2/15 near 0."""
    ax = abs(x)
    if ax < 1e-3:
        return 1.0 / 3.0 - x * x / 15.0
    if ax > 30.0:
        return 1.0 / (x * x)
    s = math.sinh(x)
    return 1.0 / (x * x) - 1.0 / (s * s)


@jit
def anhysteretic(He, Ms, a):
    """M_an = M_s L(H_e / a) (eq 3)."""
    return Ms * langevin(He / a)


@jit
def langevin_both(x):
    """(L(x), dL/dx) from one exponential (the hot path of eq 3)."""
    ax = abs(x)
    if ax < 1e-3:
        return x / 3.0 - x * x * x / 45.0, 1.0 / 3.0 - x * x / 15.0
    if ax > 30.0:
        return math.copysign(1.0, x) - 1.0 / x, 1.0 / (x * x)
    e = math.exp(-2.0 * ax)  # coth|x| = (1 + e)/(1 - e), 1/sinh^2|x| = 4e/(1 - e)^2
    d = 1.0 - e
    L = (1.0 + e) / d - 1.0 / ax
    dL = 1.0 / (x * x) - 4.0 * e / (d * d)
    return (L if x > 0.0 else -L), dL


@jit
def ja_dMdH(H, M, delta, Ms, a, alpha, c, k):
    """Jiles-Atherton differential susceptibility dM/dH (eq 3, standard form per ERRATA).

    H_e = H + alpha M; M = M_irr + c (M_an - M_irr), so M_irr = (M - c M_an)/(1 - c);
    dM_irr/dH_e = (M_an - M_irr)/(k delta), clipped to zero when it would be negative (H reversing);
    dM/dH = chi / (1 - alpha chi), chi = (1 - c) dM_irr/dH_e + c dM_an/dH_e, with 1 - alpha chi
    kept away from zero.
    """
    He = H + alpha * M
    L, dL = langevin_both(He / a)
    Man = Ms * L
    dMan = Ms * dL / a
    Mirr = (M - c * Man) / (1.0 - c)
    dMirr = (Man - Mirr) / (k * delta)
    if dMirr < 0.0:
        dMirr = 0.0
    chi = (1.0 - c) * dMirr + c * dMan
    den = 1.0 - alpha * chi
    if den < 0.05:
        den = 0.05
    return chi / den


@jit
def anhysteretic_M(H, Ms, a, alpha):
    """Self-consistent anhysteretic magnetisation M = M_s L((H + alpha M)/a), by fixed point.

    Converges because alpha M_s / (3 a) < 1 (the slope of the map is below one).
    """
    M = 0.0
    for _ in range(200):
        Mn = Ms * langevin((H + alpha * M) / a)
        if abs(Mn - M) < 1e-9 * Ms:
            return Mn
        M = Mn
    return M
