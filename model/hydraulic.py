"""Stage 3 — elastic-hydraulic transformation (paper §2.3, eqs 8-34).

Effective bulk modulus with entrained air (eqs 8-18), pump chamber continuity (eqs 19-20), reed valve
orifice flows (eqs 21-22) and reed vibration with seats (eqs 23-24), node volumes between the reeds
and the pipes (ERRATA 'Pipe nodes'), pipes with inertance, laminar and minor losses (eqs 26-30, 34),
the cylinder high side (eqs 25/31), the return line (eq 32) and the accumulator (eq 33 corrected).

Pressures named p_* are gauge unless a name ends in _abs. Gas laws use absolute pressure.
"""

import math

from ._jit import jit


@jit
def bulk_modulus(p_abs, beta_f, dV_air, p_atm, p_min):
    """Eq 18: beta_e = 1 / (delta p_a / p^2 + (1 - delta p_a / p) / beta_f), p absolute.

    delta is the air fraction at p_a = p_atm; the air shrinks by Boyle's law (eq 14). Eq 18 goes
    negative for p < delta p_a, so p is floored at p_min (ERRATA 'Gauge vs absolute').
    With delta = 0 this is beta_f.
    """
    p = p_abs if p_abs > p_min else p_min
    a = dV_air * p_atm  # the air fraction at pressure p is x = a / p (Boyle), at most 1
    if a >= p:
        return p  # all air (x = 1): 1 / (1 / p)
    # eq 18 with x = a / p over one denominator: 1 / (a / p^2 + (p - a) / (p beta_f)),
    # one division instead of four (the hot path: four volumes at every evaluation)
    return p * p * beta_f / (a * beta_f + p * (p - a))


@jit
def air_fraction(p_abs, dV_air, p_atm, p_min):
    """Volume fraction of entrained air at absolute pressure p by Boyle's law (eq 14)."""
    p = p_abs if p_abs > p_min else p_min
    x = dV_air * p_atm / p
    return x if x < 1.0 else 1.0


@jit
def orifice_flow(x_R, dp, c_d, w, A_port, rho, p_tr):
    """Eqs 21-22: q = c_d A sqrt(2|dp|/rho) sgn(dp), A = w x_R (capped at the port area A_port).

    Zero when the reed is closed (x_R <= 0). The square root has infinite slope at dp = 0: it is
    smoothed as dp / (dp^2 + p_tr^2)^(1/4) (odd in dp, -> sqrt|dp| for |dp| >> p_tr; ERRATA).
    """
    if x_R <= 0.0:
        return 0.0
    A = w * x_R
    if A > A_port:
        A = A_port
    # sqrt(2/rho) / (dp^2 + p_tr^2)^(1/4) under one root: two roots and a division fewer
    return c_d * A * dp * math.sqrt(2.0 / (rho * math.sqrt(dp * dp + p_tr * p_tr)))


@jit
def reed_force(x_R, v_R, dp, c_R, k_R, A_R, k_seat, c_seat):
    """Eqs 23-24's right side: m x'' = dp A_R - c x' - k x, with the seat at x = 0 as a stiff
    penalty contact (ERRATA 'Valve seats'): for x < 0 the seat pushes back with k_seat |x| +
    c_seat (-x')."""
    F = dp * A_R - c_R * v_R - k_R * x_R
    if x_R < 0.0:
        F -= k_seat * x_R + c_seat * v_R
    return F


@jit
def reed_accel(x_R, v_R, dp, m_R, c_R, k_R, A_R, k_seat, c_seat):
    """Eqs 23-24: x'' = `reed_force` / m (the kernel multiplies by the packed 1/m instead)."""
    return reed_force(x_R, v_R, dp, c_R, k_R, A_R, k_seat, c_seat) / m_R


@jit
def pressure_rate(beta, V, q_net):
    """Continuity of a lumped volume (eqs 20, 25, 31 and the node volumes): p' = beta q_net / V."""
    return beta * q_net / V


@jit
def chamber_volume(A_p, L_p, x_p):
    """Pump chamber volume A_p (L_p - x_p) (eq 19-20), kept positive."""
    V = A_p * (L_p - x_p)
    return V if V > 1e-3 * A_p * L_p else 1e-3 * A_p * L_p


@jit
def pipe_drop(q, R_lam, K_minor):
    """Eqs 28-29 (minor losses as q|q|, ERRATA): dp = R q + K q|q|,
    R = 8 pi mu l / A^2, K = rho/2 sum(xi) / A^2."""
    return R_lam * q + K_minor * q * abs(q)


@jit
def pipe_dqdt(dp, q, I_pipe, R_lam, K_minor):
    """Eqs 26-27, 30, 34: (rho l / A) q' = dp - R q - K q|q| (inertance I = rho l / A)."""
    return (dp - pipe_drop(q, R_lam, K_minor)) / I_pipe


@jit
def pipe_flow_static(dp, R_lam, K_minor):
    """The pipe without inertance ('fluid inertance off' ablation): solve dp = R q + K q|q| for q."""
    a = abs(dp)
    if K_minor <= 0.0:
        q = a / R_lam
    else:
        q = 2.0 * a / (R_lam + math.sqrt(R_lam * R_lam + 4.0 * K_minor * a))
    return q if dp >= 0.0 else -q


@jit
def accumulator_rate(p_abs, q_in_net, V_g0, p0_abs, n_poly):
    """Eq 33, corrected (ERRATA): the gas of the accumulator, p V^n = const, gives
    p' = n p q / V_gas, V_gas = V_g0 (p0/p)^(1/n); q_in_net is the oil flowing into the accumulator."""
    if n_poly == 1.0:
        return p_abs * p_abs * q_in_net / (V_g0 * p0_abs)  # isothermal: V = V_g0 p0 / p
    V = V_g0 * (p0_abs / p_abs) ** (1.0 / n_poly)
    return n_poly * p_abs * q_in_net / V
