"""Stage 2 — magneto-elastic transformation (paper §2.2, eqs 4-7).

Magnetisation M -> magnetostriction lambda (quadratic domain rotation with the pre-stress factor,
eqs 4-5) -> magnetostrictive force F_b (eq 6) -> pump piston motion x_p (eq 7).
"""

import math

from ._jit import jit


@jit
def prestress(p_ch_gauge, sig0, A_p, A_G, dynamic):
    """Rod pre-stress sigma [Pa] (decision, ERRATA 'Pre-stress').

    The chamber pressure acting on the piston loads the rod by p_ch A_p / A_G on top of the spring
    pre-stress sig0; with `dynamic` false sigma is the constant sig0 (the paper's 'pre-stress constant'
    ablation, Figs 8-9). Negative gauge pressure does not unload the rod below sig0/2 (floor).
    """
    if not dynamic:
        return sig0
    s = sig0 + p_ch_gauge * A_p / A_G
    if s < 0.5 * sig0:
        s = 0.5 * sig0
    return s


@jit
def prestress_factor(sigma, sig_opt, sig_max):
    """The pre-stress factor of eq 5: (1 + tanh(2 sigma/sigma_opt)/2), reduced by
    (1 - (sigma - sigma_opt)/sigma_max) above sigma_opt (floored at zero)."""
    # tanh(u) = sgn(u) (1 - e) / (1 + e), e = exp(-2|u|) <= 1: one exp, a third of tanh's cost
    # on the hot path (the same value to rounding)
    u = 2.0 * sigma / sig_opt
    e = math.exp(-2.0 * abs(u))
    th = (1.0 - e) / (1.0 + e)
    f = 1.0 + 0.5 * (th if u >= 0.0 else -th)
    if sigma > sig_opt:
        r = 1.0 - (sigma - sig_opt) / sig_max
        if r < 0.0:
            r = 0.0
        f *= r
    return f


@jit
def magnetostriction(M, Ms, lam_s, sigma, sig_opt, sig_max):
    """Eq 5: lambda = factor(sigma) lambda_s M^2 / M_s^2 (eq 4 is the limit factor -> 3/2)."""
    m = M / Ms
    return prestress_factor(sigma, sig_opt, sig_max) * lam_s * m * m


@jit
def magnetostrictive_force(lam, A_G, E_G):
    """Eq 6: F_b = A_G E_G lambda."""
    return A_G * E_G * lam


@jit
def piston_force(x_p, v_p, F_b, p_ch_gauge, c_tot, k_tot, A_p):
    """Eq 7's right side: (m_p + m_G/3) x_p'' = F_b - p_ch A_p - (c_p + c_G) x_p' - (k_d + k_s
    + k_G) x_p. x_p > 0 compresses the pump chamber; p_ch is gauge (forces use gauge pressure,
    ERRATA)."""
    return F_b - p_ch_gauge * A_p - c_tot * v_p - k_tot * x_p


@jit
def piston_accel(x_p, v_p, F_b, p_ch_gauge, m_eff, c_tot, k_tot, A_p):
    """Eq 7: x_p'' = `piston_force` / (m_p + m_G/3) (the kernel multiplies by the packed 1/m)."""
    return piston_force(x_p, v_p, F_b, p_ch_gauge, c_tot, k_tot, A_p) / m_eff
