"""Stage 4 — hydraulic-mechanical transformation (paper §2.4, eqs 35-36).

The cylinder piston and the load as one mass m_L, driven by p_h - p_l, against gravity, seal damping
and Karnopp friction.
"""

from ._jit import jit


@jit
def karnopp(v, F, F_s, v_min):
    """Eq 36 (corrected, ERRATA): outside the stick band |v| > v_min, F_f = sgn(v) F_d, F_d = F_s/3;
    inside it, F_f = sgn(F) min(|F|, F_s), F the net non-friction force on the piston."""
    if v > v_min:
        return F_s / 3.0
    if v < -v_min:
        return -F_s / 3.0
    aF = abs(F)
    f = aF if aF < F_s else F_s
    return f if F >= 0.0 else -f


@jit
def load_accel(v, F_drive, m_eff, c_L, F_s, v_min):
    """Eq 35: m x_L'' = F_drive - c_L v - F_f, F_drive = (p_h - p_l) A_L - m_L g (excluding the
    return-pipe inertia, which is in m_eff: ERRATA 'Eq 32 and eq 35 form an algebraic loop').

    In the stick band a net force below F_s holds the piston (acceleration zero)."""
    F = F_drive - c_L * v
    return (F - karnopp(v, F, F_s, v_min)) / m_eff
