"""The hot loop: the MEHA state derivative (all four stages assembled) and its integrator.

This is the only place that assembles the stage functions into a right-hand side and steps it.
Everything here is numba-compiled (`model._jit.jit`), releases the GIL, and is cached on disk.
`ENTRIES` are the kernel's functions the Python side calls, each with its one signature (the
types `model.simulate` passes): `model.warm_up` compiles them, once per machine.

State vector y (SI units, pressures gauge):
  0 x_a   1 x_a'   amplifier second-order state (eq 1)      [A], [A/s]
  2 H               applied field after the eddy lag (eq 2)  [A/m]
  3 M               magnetisation (eq 3)                     [A/m]
  4 x_p   5 v_p     pump piston (eq 7)                       [m], [m/s]
  6 p_ch            pump chamber (eq 20)                     [Pa]
  7 x_Ri  8 v_Ri    inlet reed (eq 23)                       [m], [m/s]
  9 x_Ro 10 v_Ro    outlet reed (eq 24)                      [m], [m/s]
 11 p_tl            inlet node, between pipe and inlet reed  [Pa]
 12 p_th            outlet node, between outlet reed and pipe[Pa]
 13 q_tl            inlet pipe flow, accumulator -> node (eq 34)  [m^3/s]
 14 q_th            outlet pipe flow, node -> cylinder (eq 30)    [m^3/s]
 15 p_h             cylinder high side (eqs 25/31)           [Pa]
 16 p_acc           accumulator (eq 33 corrected)            [Pa]
 17 x_L  18 v_L     cylinder piston + load (eq 35)           [m], [m/s]

Drive modes: 0 = sine voltage U = bias + Vpp/2 sin(2 pi f t + phase) (dpar = f, Vpp, bias, phase);
1 = sampled voltage (ts, us), linear between samples; 2 = sampled coil current (ts, us) in A,
which bypasses the amplifier (eq 1).
"""

import math

import numpy as np
from numba import types as nt

from . import _jit, electromagnetic, hydraulic, magnetoelastic, mechanical
from ._jit import Entry, jit, jit_ieee, jit_inline
from .electromagnetic import (
    amplifier_accel,
    amplifier_current,
    anhysteretic,
    static_field,
    eddy_dHdt,
    ja_dMdH,
)
from .magnetoelastic import prestress, magnetostriction, magnetostrictive_force, piston_force
from .hydraulic import (
    bulk_modulus,
    orifice_flow,
    reed_force,
    pressure_rate,
    chamber_volume,
    pipe_drop,
    pipe_flow_static,
    accumulator_rate,
)
from .mechanical import load_accel

N_STATES = 19
(XA, XAD, HH, MM, XP, VP, PCH, XRI, VRI, XRO, VRO, PTL, PTH, QTL, QTH, PH, PACC, XL, VL) = range(19)
STATE_NAMES = (
    "x_a",
    "x_a_dot",
    "H",
    "M",
    "x_p",
    "v_p",
    "p_ch",
    "x_Ri",
    "v_Ri",
    "x_Ro",
    "v_Ro",
    "p_tl",
    "p_th",
    "q_tl",
    "q_th",
    "p_h",
    "p_acc",
    "x_L",
    "v_L",
)

# Flags (bit mask): which physics is switched on. All on = the paper's full model.
F_EDDY, F_INERTANCE, F_BULK, F_PRESTRESS = 1, 2, 4, 8
F_ALL = F_EDDY | F_INERTANCE | F_BULK | F_PRESTRESS

# Packed, derived parameter vector (built by model.simulate.pack_params).
P_NAMES = (
    "K",
    "wn",
    "zeta",
    "T_lead",
    "H_per_A",
    "tau",  # eqs 1-2
    "Ms",
    "a",
    "alpha",
    "c",
    "k",  # eq 3
    "lam_s",
    "sig0",
    "sig_opt",
    "sig_max",
    "A_G",
    "E_G",  # eqs 5-6
    "m_pe",
    "c_pt",
    "k_pt",
    "A_p",
    "L_p",  # eq 7
    "beta_f",
    "dV_air",
    "p_atm",
    "p_min",
    "beta_const",  # eq 18
    "c_d",
    "w",
    "A_port",
    "rho",
    "p_tr",  # eqs 21-22
    "m_R",
    "c_R",
    "k_R",
    "A_R",
    "k_seat",
    "c_seat",  # eqs 23-24
    "V_tl",
    "V_th",  # node volumes
    "I_tl",
    "R_tl",
    "K_tl",
    "I_th",
    "R_th",
    "K_th",  # pipes (eqs 27-30, 34)
    "I_r",
    "R_r",
    "K_r",  # return line (eq 32)
    "A_L",
    "l_0",
    "m_L",
    "c_L",
    "F_s",
    "v_min",
    "g",  # eqs 31, 35-36
    "V_g0",
    "p0_acc_abs",
    "n_poly",  # eq 33
    "inv_m_pe",
    "inv_m_R",
    "inv_I_tl",
    "inv_I_th",
    "inv_V_tl",
    "inv_V_th",  # reciprocals of the above: a multiplication on the hot path, not a division
)
(
    P_K,
    P_WN,
    P_ZETA,
    P_T,
    P_HA,
    P_TAU,
    P_MS,
    P_A,
    P_ALPHA,
    P_C,
    P_KJA,
    P_LAMS,
    P_SIG0,
    P_SIGOPT,
    P_SIGMAX,
    P_AG,
    P_EG,
    P_MPE,
    P_CPT,
    P_KPT,
    P_AP,
    P_LP,
    P_BETAF,
    P_DVAIR,
    P_PATM,
    P_PMIN,
    P_BETAC,
    P_CD,
    P_W,
    P_APORT,
    P_RHO,
    P_PTR,
    P_MR,
    P_CR,
    P_KR,
    P_AR,
    P_KSEAT,
    P_CSEAT,
    P_VTL,
    P_VTH,
    P_ITL,
    P_RTL,
    P_KTL,
    P_ITH,
    P_RTH,
    P_KTH,
    P_IR,
    P_RR,
    P_KR_,
    P_AL,
    P_L0,
    P_ML,
    P_CL,
    P_FS,
    P_VMIN,
    P_G,
    P_VG0,
    P_P0ACC,
    P_NPOLY,
    P_INV_MPE,
    P_INV_MR,
    P_INV_ITL,
    P_INV_ITH,
    P_INV_VTL,
    P_INV_VTH,
) = range(65)
N_P = 65

# Derived signals (observe): name, unit
OBS_NAMES = (
    "U",
    "i",
    "H",
    "M",
    "lambda",
    "sigma",
    "x_p",
    "p_ch",
    "x_Ri",
    "x_Ro",
    "q_in",
    "q_out",
    "p_tl",
    "p_th",
    "p_h",
    "p_l",
    "p_acc",
    "x_L",
    "v_L",
    "flow",
    "beta_ch",
)
(
    O_U,
    O_I,
    O_H,
    O_M,
    O_LAM,
    O_SIG,
    O_XP,
    O_PCH,
    O_XRI,
    O_XRO,
    O_QIN,
    O_QOUT,
    O_PTL,
    O_PTH,
    O_PH,
    O_PL,
    O_PACC,
    O_XL,
    O_VL,
    O_FLOW,
    O_BETA,
) = range(21)
N_OBS = 21


@jit_inline
def _interp(ts, us, t):
    """Linear interpolation of a sampled input and its slope; held constant outside the samples."""
    n = ts.shape[0]
    if n == 0:
        return 0.0, 0.0
    if t <= ts[0]:
        return us[0], 0.0
    if t >= ts[n - 1]:
        return us[n - 1], 0.0
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if ts[mid] <= t:
            lo = mid
        else:
            hi = mid
    dt = ts[hi] - ts[lo]
    s = (us[hi] - us[lo]) / dt
    return us[lo] + s * (t - ts[lo]), s


@jit_inline
def drive_voltage(t, dmode, dpar, ts, us):
    """The applied voltage U(t) (modes 0 and 1)."""
    if dmode == 0:
        return dpar[2] + 0.5 * dpar[1] * math.sin(2.0 * math.pi * dpar[0] * t + dpar[3])
    u, _ = _interp(ts, us, t)
    return u


@jit_inline
def _beta(p_gauge, P, flags):
    if flags & F_BULK:
        return bulk_modulus(p_gauge + P[P_PATM], P[P_BETAF], P[P_DVAIR], P[P_PATM], P[P_PMIN])
    return P[P_BETAC]


@jit_inline
def _series_flow(p_up, p_down, x_R, P, R_pipe, K_pipe):
    """Inertance off: a reed orifice and a resistive pipe in series carry one flow q (eqs 21/22
    and 28-29 without the inertia term), whichever comes first. With D = |p_up - p_down| and
    d(q) = R q + K q^2 the pipe's drop, q >= 0 solves F(q) = q - G(D - d(q)) = 0, G the orifice
    law (eqs 21-22, smoothed); F is increasing (F' = 1 + G' d' >= 1) and F(0) <= 0 <= F(q_hi), q_hi
    = min(G(D), pipe(D)), so Newton's method kept inside the bracket [lo, hi] (a bisection step
    where Newton's would leave it) converges, to rounding, in a few iterations."""
    if x_R <= 0.0:
        return 0.0
    D = p_up - p_down
    sgn = 1.0
    if D < 0.0:
        D, sgn = -D, -1.0
    A = P[P_W] * x_R
    if A > P[P_APORT]:
        A = P[P_APORT]
    C = P[P_CD] * A * math.sqrt(2.0 / P[P_RHO])
    pt2 = P[P_PTR] * P[P_PTR]
    lo = 0.0
    hi = C * D / math.sqrt(math.sqrt(D * D + pt2))  # G(D): the orifice alone
    q_pipe = pipe_flow_static(D, R_pipe, K_pipe)  # the pipe alone
    if q_pipe < hi:
        hi = q_pipe
    if hi <= 0.0:
        return 0.0
    q = hi
    for _ in range(60):
        x = D - (R_pipe + K_pipe * q) * q  # the orifice's drop
        s = math.sqrt(math.sqrt(x * x + pt2))
        F = q - C * x / s
        if F > 0.0:
            hi = q
        else:
            lo = q
        dG = C * (0.5 * x * x + pt2) / (s * s * s * s * s)  # G'(x)
        q_new = q - F / (1.0 + dG * (R_pipe + 2.0 * K_pipe * q))
        if not lo < q_new < hi:
            q_new = 0.5 * (lo + hi)
        if abs(q_new - q) <= 1e-13 * q_new or hi - lo <= 1e-13 * hi:
            q = q_new
            break
        q = q_new
    return sgn * q


@jit_inline
def _stage1(t, y, P, flags, dmode, dpar, ts, us, dy):
    """Stage 1, electrical-magnetic (eqs 1-3): dy[XA], dy[XAD], dy[HH], dy[MM] from t and
    y[XA], y[XAD], y[HH], y[MM] alone (no other state feeds back into it). Returns U, i, H."""
    if dmode == 2:
        i, didt = _interp(ts, us, t)
        U = 0.0
        dy[XA] = 0.0
        dy[XAD] = 0.0
    else:
        U = drive_voltage(t, dmode, dpar, ts, us)
        xadd = amplifier_accel(y[XA], y[XAD], U, P[P_K], P[P_WN], P[P_ZETA])  # eq 1
        dy[XA] = y[XAD]
        dy[XAD] = xadd
        i = amplifier_current(y[XA], y[XAD], P[P_T])  # eq 1
        didt = y[XAD] + P[P_T] * xadd
    H0 = static_field(i, P[P_HA], 1.0, 1.0)  # eq 2, N/(k_f l_G) packed
    if flags & F_EDDY:
        H = y[HH]
        dH = eddy_dHdt(H, H0, P[P_TAU])  # eq 2
    else:
        H = H0
        dH = P[P_HA] * didt
    dy[HH] = dH
    delta = 1.0 if dH >= 0.0 else -1.0
    dy[MM] = ja_dMdH(H, y[MM], delta, P[P_MS], P[P_A], P[P_ALPHA], P[P_C], P[P_KJA]) * dH  # eq 3
    return U, i, H


@jit_inline
def _stages234(t, y, P, flags, dy, obs, U, i, H):
    """Stages 2-4 (eqs 4-36): dy[XP:] from y (of stage 1 only the magnetisation y[MM]); the
    derived signals into obs if it has N_OBS entries (U, i, H: stage 1's, for obs only)."""
    # ---- stage 2: magneto-elastic (eqs 4-7) ----
    p_ch = y[PCH]
    sigma = prestress(p_ch, P[P_SIG0], P[P_AP], P[P_AG], (flags & F_PRESTRESS) != 0)
    lam = magnetostriction(y[MM], P[P_MS], P[P_LAMS], sigma, P[P_SIGOPT], P[P_SIGMAX])  # eq 5
    F_b = magnetostrictive_force(lam, P[P_AG], P[P_EG])  # eq 6
    dy[XP] = y[VP]
    F_p = piston_force(y[XP], y[VP], F_b, p_ch, P[P_CPT], P[P_KPT], P[P_AP])
    dy[VP] = F_p * P[P_INV_MPE]  # eq 7

    # ---- stage 3: elastic-hydraulic (eqs 8-34) ----
    p_tl, p_th, p_h, p_acc = y[PTL], y[PTH], y[PH], y[PACC]
    x_Ri, x_Ro = y[XRI], y[XRO]
    v_L = y[VL]
    q_L = P[P_AL] * v_L  # cylinder flow (both sides, double rod)
    inert = (flags & F_INERTANCE) != 0
    if inert:
        q_in = orifice_flow(
            x_Ri, p_tl - p_ch, P[P_CD], P[P_W], P[P_APORT], P[P_RHO], P[P_PTR]
        )  # eq 21
        q_out = orifice_flow(
            x_Ro, p_ch - p_th, P[P_CD], P[P_W], P[P_APORT], P[P_RHO], P[P_PTR]
        )  # eq 22
        q_tl, q_th = y[QTL], y[QTH]
        # the pipes (eqs 34 and 30, I q' = dp - R q - K q|q|) and the nodes (p' = beta q_net / V)
        # by the packed 1/I and 1/V: four divisions fewer
        dy[QTL] = (p_acc - p_tl - pipe_drop(q_tl, P[P_RTL], P[P_KTL])) * P[P_INV_ITL]  # eq 34
        dy[QTH] = (p_th - p_h - pipe_drop(q_th, P[P_RTH], P[P_KTH])) * P[P_INV_ITH]  # eq 30
        dy[PTL] = _beta(p_tl, P, flags) * (q_tl - q_in) * P[P_INV_VTL]  # inlet node
        dy[PTH] = _beta(p_th, P, flags) * (q_out - q_th) * P[P_INV_VTH]  # outlet node
        V_h = P[P_AL] * (P[P_L0] + y[XL])
        q_h = q_th
    else:
        # no inertance: pipe flow = valve flow (eqs 21/22 with 30/34 lacking the inertia term); the
        # outlet-line compliance V_th joins the cylinder high side; node pressures are algebraic.
        q_in = _series_flow(p_acc, p_ch, x_Ri, P, P[P_RTL], P[P_KTL])
        q_out = _series_flow(p_ch, p_h, x_Ro, P, P[P_RTH], P[P_KTH])
        q_tl, q_th = q_in, q_out
        dy[QTL] = 0.0
        dy[QTH] = 0.0
        dy[PTL] = 0.0
        dy[PTH] = 0.0
        V_h = P[P_AL] * (P[P_L0] + y[XL]) + P[P_VTH]
        q_h = q_out
    dy[XRI] = y[VRI]
    F_Ri = reed_force(x_Ri, y[VRI], p_tl - p_ch, P[P_CR], P[P_KR], P[P_AR], P[P_KSEAT], P[P_CSEAT])
    dy[VRI] = F_Ri * P[P_INV_MR]  # eq 23
    dy[XRO] = y[VRO]
    F_Ro = reed_force(x_Ro, y[VRO], p_ch - p_th, P[P_CR], P[P_KR], P[P_AR], P[P_KSEAT], P[P_CSEAT])
    dy[VRO] = F_Ro * P[P_INV_MR]  # eq 24
    beta_ch = _beta(p_ch, P, flags)
    V_ch = chamber_volume(P[P_AP], P[P_LP], y[XP])
    dy[PCH] = pressure_rate(beta_ch, V_ch, q_in - q_out + P[P_AP] * y[VP])  # eq 20
    dy[PH] = pressure_rate(_beta(p_h, P, flags), V_h, q_h - q_L)  # eqs 25/31
    dy[PACC] = accumulator_rate(
        p_acc + P[P_PATM], q_L - q_tl, P[P_VG0], P[P_P0ACC], P[P_NPOLY]
    )  # eq 33 corrected
    # ---- stage 4: hydraulic-mechanical (eqs 32, 35-36) ----
    # eq 32 without its inertia term (that is in m_L through P_ML, ERRATA): p_l = p_acc + losses
    p_l = p_acc + pipe_drop(q_L, P[P_RR], P[P_KR_])
    m_eff = P[P_ML] + (P[P_IR] * P[P_AL] * P[P_AL] if inert else 0.0)
    F_drive = (p_h - p_l) * P[P_AL] - P[P_ML] * P[P_G]
    dy[XL] = v_L
    dy[VL] = load_accel(v_L, F_drive, m_eff, P[P_CL], P[P_FS], P[P_VMIN])  # eqs 35-36

    if obs.shape[0] == N_OBS:
        obs[O_U] = U
        obs[O_I] = i
        obs[O_H] = H
        obs[O_M] = y[MM]
        obs[O_LAM] = lam
        obs[O_SIG] = sigma
        obs[O_XP] = y[XP]
        obs[O_PCH] = p_ch
        obs[O_XRI] = x_Ri if x_Ri > 0.0 else 0.0
        obs[O_XRO] = x_Ro if x_Ro > 0.0 else 0.0
        obs[O_QIN] = q_in
        obs[O_QOUT] = q_out
        obs[O_PTL] = p_tl if inert else p_acc - pipe_drop(q_in, P[P_RTL], P[P_KTL])
        obs[O_PTH] = p_th if inert else p_h + pipe_drop(q_out, P[P_RTH], P[P_KTH])
        obs[O_PH] = p_h
        obs[O_PL] = p_l
        obs[O_PACC] = p_acc
        obs[O_XL] = y[XL]
        obs[O_VL] = v_L
        obs[O_FLOW] = q_L
        obs[O_BETA] = beta_ch


@jit
def rhs(t, y, P, flags, dmode, dpar, ts, us, dy, obs):
    """dy = f(t, y), all four stages. If obs has N_OBS entries, the derived signals are written
    there too."""
    U, i, H = _stage1(t, y, P, flags, dmode, dpar, ts, us, dy)
    _stages234(t, y, P, flags, dy, obs, U, i, H)


@jit
def rhs_em(t, y, P, flags, dmode, dpar, ts, us, dy):
    """Stage 1 alone: dy[XA:MM + 1] (y and dy may hold only those four states)."""
    _stage1(t, y, P, flags, dmode, dpar, ts, us, dy)


@jit
def rhs_mech(t, y, P, flags, dy, obs):
    """Stages 2-4 alone: dy[XP:] (dy[XA:MM + 1] untouched), y[MM] given."""
    _stages234(t, y, P, flags, dy, obs, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------------------------
# The integrator.
#
# Stage 1 (eqs 1-3: x_a, x_a', H, M) feeds the rest through the magnetisation M and takes nothing
# back, so it is integrated on its own, with its own (longer) steps and error control: its four
# states are not carried through the short steps the reed seats and the oil spring impose on the
# hydraulics, and its transcendental functions (the drive's sine, the Langevin function) are
# evaluated once per stage-1 step stage instead of at every hydraulic stage. Stage 1's accepted
# steps are kept as knots (t, y, y'); the hydraulic stages read M from the cubic Hermite
# interpolant between the knots around them (fourth-order accurate, like the steps themselves).

EM = MM + 1  # states 0..MM are stage 1's
LOG_1E_4 = math.log(1e-4)  # the step control's floor of the previous error norm
N_KNOTS = 16  # stage-1 knots kept: the hydraulic step in progress needs two or three
#: stage 1's tolerance, as a fraction of the integrator's rtol. Eq 3 integrates M along H without
#: forgetting (hysteresis: an error in M stays), so stage 1 is held tighter than the hydraulics,
#: whose errors decay: at 0.03 its M is within 0.002 % of M's swing of the reference after 0.2 s,
#: as close as when it shared the hydraulics' short steps (0.1: 0.01 %; 1: 0.12 %)
EM_RTOL = 0.03


@jit_inline
def _hermite(th, h, ya, fa, yb, fb):
    """The cubic through (0, ya) and (1, yb) with slopes h fa and h fb, at th in [0, 1]."""
    h00 = (1.0 + 2.0 * th) * (1.0 - th) * (1.0 - th)
    h10 = th * (1.0 - th) * (1.0 - th)
    h01 = th * th * (3.0 - 2.0 * th)
    h11 = th * th * (th - 1.0)
    return h00 * ya + h10 * h * fa + h01 * yb + h11 * h * fb


@jit_inline
def _knot_value(Kt, Ky, Kf, nk, tau, q):
    """Stage-1 state q at time tau, from the knots 0..nk-1 (nk >= 2) around it."""
    k = 0
    while k < nk - 2 and Kt[k + 1] < tau:
        k += 1
    h = Kt[k + 1] - Kt[k]
    return _hermite((tau - Kt[k]) / h, h, Ky[k, q], Kf[k, q], Ky[k + 1, q], Kf[k + 1, q])


@jit_ieee
def _em_step(Kt, Ky, Kf, nk, t1, P, flags, dmode, dpar, ts, us, rtol, scale, ctl, W):
    """One accepted step of stage 1 (the integrator of `integrate`, on states 0..MM only) from
    knot nk-1, stored as knot nk. ctl = [h, log err_old] of stage 1's step control (updated); W a
    (5, EM) work array. Returns (rejected, status) with `integrate`'s status codes."""
    a = nk - 1
    t = Kt[a]
    h = ctl[0]
    rejected = 0
    k1 = Kf[a]
    y = Ky[a]
    k2, k3, k4, yt, y4 = W[0], W[1], W[2], W[3], W[4]
    h_full = 0.0  # the step size before it was shortened to a field reversal
    while True:
        if t + h > t1:
            h = t1 - t
        hh = 0.5 * h
        for q in range(EM):
            yt[q] = y[q] + hh * k1[q]
        rhs_em(t + hh, yt, P, flags, dmode, dpar, ts, us, k2)
        for q in range(EM):
            yt[q] = y[q] + hh * k2[q]
        rhs_em(t + hh, yt, P, flags, dmode, dpar, ts, us, k3)
        for q in range(EM):
            yt[q] = y[q] + h * k3[q]
        rhs_em(t + h, yt, P, flags, dmode, dpar, ts, us, k4)
        h6 = h / 6.0
        for q in range(EM):
            y4[q] = y[q] + h6 * (k1[q] + 2.0 * (k2[q] + k3[q]) + k4[q])
        k5 = Kf[nk]
        rhs_em(t + h, y4, P, flags, dmode, dpar, ts, us, k5)
        err = 0.0
        for q in range(EM):
            r = h6 * (k4[q] - k5[q]) / (rtol * (max(abs(y[q]), abs(y4[q])) + scale[q]))
            err += r * r
        err = math.sqrt(err / EM)
        if not math.isfinite(err):
            h *= 0.1
            rejected += 1
            if h < 1e-14:
                return rejected, 3
            continue
        if err <= 1.0:
            th = 1.0
            if h_full == 0.0:  # a switch of eq 3 inside the step: end the step there
                th = min(
                    _reversal(y[HH], k1[HH], y4[HH], k5[HH], h), _ja_release(y, k1, y4, k5, h, P)
                )
            if th < 0.999:
                h_full = h
                h *= th
                continue
            Kt[nk] = t + h
            for q in range(EM):
                Ky[nk, q] = y4[q]
            ctl[0] = (h_full if h_full > h else h) * _step_factor(err, ctl)
            return rejected, 0
        fac = 0.9 * err ** (-0.25)
        h *= fac if fac > 0.1 else 0.1
        rejected += 1
        if h < 1e-14:
            return rejected, 2


@jit_inline
def _reversal(Ha, fa, Hb, fb, h):
    """Where in a step (fraction in (0, 1), else 1) the field's rate H' changes sign, from the
    step's cubic Hermite H(theta): eq 3's direction delta = sgn(H') flips there, a kink in M'
    that the error estimate does not see (measured: 0.005 % of M's swing at rtol 1e-7)."""
    if fa * fb >= 0.0:
        return 1.0
    d = Ha - Hb  # dH/dtheta = a theta^2 + b theta + c
    a = 6.0 * d + 3.0 * h * (fa + fb)
    b = -6.0 * d - 4.0 * h * fa - 2.0 * h * fb
    c = h * fa
    if abs(a) < 1e-12 * (abs(b) + abs(c)):
        r = -c / b
    else:
        disc = b * b - 4.0 * a * c
        if disc < 0.0:
            return 1.0
        sq = math.sqrt(disc)
        q = -0.5 * (b + sq) if b >= 0.0 else -0.5 * (b - sq)
        r1, r2 = q / a, c / q
        r = r1 if 0.0 < r1 < 1.0 else r2
    return r if 0.001 < r < 1.0 else 1.0


@jit_inline
def _ja_gap(y, k1, y4, k5, h, th, P):
    """(M_an - M) delta at the fraction th of a stage-1 step (cubic Hermite of H and M): eq 3's
    irreversible rate dM_irr/dH_e = (M_an - M_irr)/(k delta) = (M_an - M)/((1 - c) k delta) is
    clipped at zero while this is negative, so M' has a kink where it changes sign."""
    H = _hermite(th, h, y[HH], k1[HH], y4[HH], k5[HH])
    M = _hermite(th, h, y[MM], k1[MM], y4[MM], k5[MM])
    delta = 1.0 if k1[HH] + k5[HH] >= 0.0 else -1.0
    return (anhysteretic(H + P[P_ALPHA] * M, P[P_MS], P[P_A]) - M) * delta


@jit_inline
def _ja_release(y, k1, y4, k5, h, P):
    """Where in a stage-1 step (fraction in (0, 1), else 1) eq 3's clip of dM_irr/dH_e begins or
    ends (`_ja_gap` changes sign with H' of one sign), by regula falsi (Illinois)."""
    if k1[HH] * k5[HH] < 0.0:
        return 1.0  # H turns in this step: `_reversal` ends it first
    a, b = 0.0, 1.0
    ga = _ja_gap(y, k1, y4, k5, h, a, P)
    gb = _ja_gap(y, k1, y4, k5, h, b, P)
    if ga * gb >= 0.0:
        return 1.0
    side = 0
    for _ in range(30):
        c = (a * gb - b * ga) / (gb - ga)
        gc = _ja_gap(y, k1, y4, k5, h, c, P)
        if gc * gb > 0.0:
            b, gb = c, gc
            if side == -1:
                ga *= 0.5
            side = -1
        else:
            a, ga = c, gc
            if side == 1:
                gb *= 0.5
            side = 1
        if b - a < 1e-6:
            break
    r = 0.5 * (a + b)
    return r if 0.001 < r < 1.0 else 1.0


@jit_inline
def _step_factor(err, ctl):
    """The PI step-size factor 0.9 err^(-0.7/4) err_old^(0.4/4) after an accepted step with error
    norm err; ctl[1] is log(err_old), the previous accepted step's (updated). One log and one exp
    instead of two powers: they were a sixth of the integrator's own work per step."""
    e = err if err > 1e-10 else 1e-10
    le = math.log(e)
    fac = 0.9 * math.exp(-0.7 / 4.0 * le + 0.4 / 4.0 * ctl[1])
    if fac > 5.0:
        fac = 5.0
    if fac < 0.2:
        fac = 0.2
    ctl[1] = le if e > 1e-4 else LOG_1E_4
    return fac


@jit_ieee
def integrate(y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps):
    """Advance y (in place) from t0 to t1; write y at each t_out[j] in [t0, t1] into Y_out[j].

    Classic RK4 with an FSAL third-order embedded estimate, adaptive step, cubic Hermite output,
    for stage 1 (states 0..MM, `_em_step`) and, with steps of its own, for stages 2-4 (states
    XP.., M read from stage 1's knots).

    y4 = y + h (k1 + 2 k2 + 2 k3 + k4)/6; k5 = f(t + h, y4); y3 = y + h (k1 + 2 k2 + 2 k3 + k5)/6
    satisfies the four third-order conditions, so err = h (k4 - k5)/6. Four new evaluations per
    step; RK4's stability interval on the imaginary axis (2.83) suits the lightly damped
    rod-piston mode on the oil spring, which sets the step size over most of a pump cycle
    (measured: ~8 % fewer evaluations and less wall time than Dormand-Prince 5(4) here).
    Error per state is measured against rtol (|y_i| + scale_i), RMS over each part's states.
    Returns (h_next, steps, rejected, status): steps of stages 2-4; rejected steps of both;
    status 0 ok, 1 too many steps, 2 step size underflow, 3 non-finite state.
    """
    n = y.shape[0]
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    k5 = np.empty(n)
    yt = np.empty(n)
    y4 = np.empty(n)
    no_obs = np.empty(0)
    # stage 1's knots, its step control [h, log err_old] and work space
    Kt = np.empty(N_KNOTS)
    Ky = np.empty((N_KNOTS, EM))
    Kf = np.empty((N_KNOTS, EM))
    W = np.empty((5, EM))
    h = h0 if h0 > 0.0 else 1e-7
    ctl_em = np.array([4.0 * h, LOG_1E_4])
    ctl = np.array([h, LOG_1E_4])
    Kt[0] = t0
    for q in range(EM):
        Ky[0, q] = y[q]
    rhs_em(t0, Ky[0], P, flags, dmode, dpar, ts, us, Kf[0])
    nk = 1
    rhs_mech(t0, y, P, flags, k1, no_obs)
    t = t0
    j = 0
    n_out = t_out.shape[0]
    while j < n_out and t_out[j] < t0:
        j += 1
    while j < n_out and t_out[j] == t0:
        for q in range(n):
            Y_out[j, q] = y[q]
        j += 1
    steps = 0
    rejected = 0
    em_steps = 0
    n_mech = n - EM
    while t < t1:
        if steps + rejected + em_steps >= max_steps:
            return h, steps, rejected, 1
        if t + h > t1:
            h = t1 - t
        while nk > 2 and Kt[1] <= t:  # drop the knots behind
            nk -= 1
            for k in range(nk):
                Kt[k] = Kt[k + 1]
                for q in range(EM):
                    Ky[k, q] = Ky[k + 1, q]
                    Kf[k, q] = Kf[k + 1, q]
        while Kt[nk - 1] < t + h:  # stage 1 must reach the step's end
            if nk == N_KNOTS:
                h = Kt[nk - 1] - t
                break
            rej, status = _em_step(
                Kt, Ky, Kf, nk, t1, P, flags, dmode, dpar, ts, us, rtol * EM_RTOL, scale, ctl_em, W
            )
            rejected += rej
            if status:
                return h, steps, rejected, status
            nk += 1
            em_steps += 1
        hh = 0.5 * h
        for q in range(EM, n):
            yt[q] = y[q] + hh * k1[q]
        yt[MM] = _knot_value(Kt, Ky, Kf, nk, t + hh, MM)
        rhs_mech(t + hh, yt, P, flags, k2, no_obs)
        for q in range(EM, n):
            yt[q] = y[q] + hh * k2[q]
        rhs_mech(t + hh, yt, P, flags, k3, no_obs)
        for q in range(EM, n):
            yt[q] = y[q] + h * k3[q]
        M_end = _knot_value(Kt, Ky, Kf, nk, t + h, MM)
        yt[MM] = M_end
        rhs_mech(t + h, yt, P, flags, k4, no_obs)
        h6 = h / 6.0
        for q in range(EM, n):
            y4[q] = y[q] + h6 * (k1[q] + 2.0 * (k2[q] + k3[q]) + k4[q])
        y4[MM] = M_end
        rhs_mech(t + h, y4, P, flags, k5, no_obs)
        err = 0.0
        for q in range(EM, n):
            r = h6 * (k4[q] - k5[q]) / (rtol * (max(abs(y[q]), abs(y4[q])) + scale[q]))
            err += r * r
        err = math.sqrt(err / n_mech)
        if not math.isfinite(err):
            h *= 0.1
            rejected += 1
            if h < 1e-14:
                return h, steps, rejected, 3
            continue
        if err <= 1.0:
            t_new = t + h
            while j < n_out and t_out[j] <= t_new:
                th = (t_out[j] - t) / h
                for q in range(EM, n):
                    Y_out[j, q] = _hermite(th, h, y[q], k1[q], y4[q], k5[q])
                for q in range(EM):
                    Y_out[j, q] = _knot_value(Kt, Ky, Kf, nk, t_out[j], q)
                j += 1
            for q in range(EM, n):
                y[q] = y4[q]
                k1[q] = k5[q]
            t = t_new
            steps += 1
            h *= _step_factor(err, ctl)
        else:
            fac = 0.9 * err ** (-0.25)
            if fac < 0.1:
                fac = 0.1
            h *= fac
            rejected += 1
            if h < 1e-14:
                return h, steps, rejected, 2
    if nk >= 2:  # stage 1 at the end (the hydraulic stages read M from the knots meanwhile)
        for q in range(EM):
            y[q] = _knot_value(Kt, Ky, Kf, nk, t, q)
    return h, steps, rejected, 0


@jit
def observe_all(T, Y, P, flags, dmode, dpar, ts, us, Obs):
    """Derived signals Obs[j, :] at the states Y[j, :] (times T[j])."""
    n = Y.shape[1]
    dy = np.empty(n)
    obs = np.empty(N_OBS)
    for j in range(T.shape[0]):
        rhs(T[j], Y[j], P, flags, dmode, dpar, ts, us, dy, obs)
        for q in range(N_OBS):
            Obs[j, q] = obs[q]


# ---------------------------------------------------------------------------------------------
# The signatures the Python side calls the kernel with (model.simulate makes every array a
# contiguous float64 one and passes Python floats and ints).

_F = nt.float64
_I = nt.int64
_V = nt.float64[::1]  # 1-D contiguous float64
_M = nt.float64[:, ::1]  # 2-D C-contiguous float64

#: t, y, P, flags, dmode, dpar, ts, us, dy, obs
RHS_SIG = (_F, _V, _V, _I, _I, _V, _V, _V, _V, _V)
#: t, y, P, flags, dmode, dpar, ts, us, dy
RHS_EM_SIG = (_F, _V, _V, _I, _I, _V, _V, _V, _V)
#: t, y, P, flags, dy, obs
RHS_MECH_SIG = (_F, _V, _V, _I, _V, _V)
#: Kt, Ky, Kf, nk, t1, P, flags, dmode, dpar, ts, us, rtol, scale, ctl, W
EM_STEP_SIG = (_V, _M, _M, _I, _F, _V, _I, _I, _V, _V, _V, _F, _V, _V, _M)
#: y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps
INTEGRATE_SIG = (_V, _F, _F, _V, _M, _V, _I, _I, _V, _V, _V, _F, _V, _F, _I)
#: T, Y, P, flags, dmode, dpar, ts, us, Obs
OBSERVE_SIG = (_V, _M, _V, _I, _I, _V, _V, _V, _M)
#: t, dmode, dpar, ts, us
DRIVE_VOLTAGE_SIG = (_F, _I, _V, _V, _V)

#: every source file the kernel's compiled code comes from (the cache's stamp: model/_jit.py)
SOURCES: tuple[str, ...] = tuple(
    str(m.__file__) for m in (_jit, electromagnetic, magnetoelastic, hydraulic, mechanical)
) + (__file__,)

#: in the order they are best compiled: the right-hand sides first (the integrator's and the
#: observer's compiles then reuse them), stage 1's step, the integrator, the observer, the
#: initial drive value. Every function with a disk cache of its own that the integrator calls is
#: here, so that a change of a stage's source compiles it again (model/_jit.py).
ENTRIES: tuple[Entry, ...] = (
    Entry("rhs", rhs, RHS_SIG),
    Entry("rhs_em", rhs_em, RHS_EM_SIG, exclusive=True),
    Entry("rhs_mech", rhs_mech, RHS_MECH_SIG, exclusive=True),
    Entry("em_step", _em_step, EM_STEP_SIG, exclusive=True),
    Entry("integrate", integrate, INTEGRATE_SIG, exclusive=True),
    Entry("observe_all", observe_all, OBSERVE_SIG, exclusive=True),
    Entry("drive_voltage", drive_voltage, DRIVE_VOLTAGE_SIG),
)
