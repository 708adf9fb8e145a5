"""Stiffness-aware steps tried for the full model, against the kernel's RK4. Prints one JSON object.

    python benchmarks/model_steppers.py [--rtols 1e-3,3e-4] [--sim-s 0.2]

Not the model's integrator (that is model/kernel.py's `integrate`): two alternatives measured for
issue 29 (benchmarks/model_stiffness.py says what limits the kernel's step), each a drop-in for
`kernel.integrate` with stage 1 kept as the kernel does it (its own RK4 steps and knots):

- rosenbrock_w: ROS34PW2 (Rang & Angermann 2005, BIT 45; a W-method: order 3, embedded 2, for
  any matrix T in the linear solves), T the analytic stiff block of states x_p..p_th (piston on
  the oil spring, the chamber's flow through the reeds, the reeds with their seats, the reed-side
  nodes): a 9x9 LU per step, four right-hand sides per step as RK4;
- rk4_exact_seats: the kernel's RK4, but a reed pressed into its seat at a step's start (a
  linear, damped oscillator driven by its pressure difference, moving nothing else) is stepped
  exactly, its pressure difference quadratic through the step's stages, and left out of the error
  norm; rk4_copy is the kernel's RK4 compiled as these are, the CPU figure to compare them with
  (a copy here calls the kernel's right-hand side across compiled modules: it runs slower than the
  kernel itself);
- lawson_rk4: RK4 on the integrating-factor form with the linear block of (x_p, v_p, p_ch), the
  inlet reed and the outlet reed (seat included while pressed into it) frozen at each step's
  start and exponentiated (scaling and squaring), the rest explicit.

For each stepper and rtol: accepted steps per simulated second, CPU seconds per simulated second
(median of --repeats runs of --sim-s at benchmarks/model_speed.py's point, 225 Hz / 6 Vpp / 3 V /
0.4 MPa / free load), and p_ch against the committed reference (reference_p_ch_deviation_pct, as
model_speed.py: max |dev| in % of peak-to-peak over four cycles from 0 s and from 0.2 s; the
target is 0.1 %).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from numba import njit

from model import kernel as kn
from model.kernel import (
    EM,
    EM_RTOL,
    LOG_1E_4,
    N_KNOTS,
    _beta,
    _em_step,
    _hermite,
    _knot_value,
    _step_factor,
)

# ROS34PW2: alpha (A), gamma (G) off the diagonal, gamma, weights B and the embedded weights' B-BH
GAM = 0.435866521508459
A21, A31, A32 = 0.871733043016918, 0.844570600153694, -0.112990642364842
G21, G31, G32 = -0.871733043016918, -0.903380570130441, 0.0541806723880953
G41, G42, G43 = 0.242123807060953, -1.22325058390451, 0.545260255335102
B1, B2, B3, B4 = 0.242123807060953, -1.22325058390451, 1.54526025533510, 0.435866521508459
E1, E2 = B1 - 0.378109031458194, B2 + 0.0960422922124232
E3, E4 = B3 - 0.5, B4 - 0.217933260754230
C2, C3 = A21, A31 + A32
S0, NS = kn.XP, kn.PTH - kn.XP + 1  # the W-method's stiff block: x_p .. p_th
NL = kn.VRO - kn.XP + 1  # Lawson's linear block: (x_p, v_p, p_ch), (x_Ri, v_Ri), (x_Ro, v_Ro)


@njit(inline="always")
def _orifice_slopes(x_R, dp, P):
    """(dq/d dp, dq/d x_R) of eqs 21-22 as the kernel evaluates them (smoothed square root)."""
    if x_R <= 0.0:
        return 0.0, 0.0
    A = P[kn.P_W] * x_R
    C = P[kn.P_CD] * math.sqrt(2.0 / P[kn.P_RHO])
    pt2 = P[kn.P_PTR] * P[kn.P_PTR]
    s2 = dp * dp + pt2
    s = math.sqrt(math.sqrt(s2))
    dqdx = 0.0
    if A > P[kn.P_APORT]:
        A = P[kn.P_APORT]
    else:
        dqdx = C * P[kn.P_W] * dp / s
    return C * A * (0.5 * dp * dp + pt2) / (s * s2), dqdx


@njit(inline="always")
def _piston_and_reeds(y, P, flags, T, gi, go):
    """The rows of the piston (x_p, v_p), the chamber p_ch and the two reeds into T (indices from
    x_p), gi/go the reeds' orifice conductances. Returns beta/V of the chamber."""
    m = P[kn.P_MPE]
    T[0, 1] = 1.0
    T[1, 0] = -P[kn.P_KPT] / m
    T[1, 1] = -P[kn.P_CPT] / m
    T[1, 2] = -P[kn.P_AP] / m
    V = max(P[kn.P_AP] * (P[kn.P_LP] - y[kn.XP]), 1e-3 * P[kn.P_AP] * P[kn.P_LP])
    bV = _beta(y[kn.PCH], P, flags) / V
    T[2, 1] = bV * P[kn.P_AP]
    T[2, 2] = -bV * (gi + go)
    for r in (3, 5):
        k, c = P[kn.P_KR], P[kn.P_CR]
        if y[kn.XP + r] < 0.0:
            k += P[kn.P_KSEAT]
            c += P[kn.P_CSEAT]
        T[r, r + 1] = 1.0
        T[r + 1, r] = -k / P[kn.P_MR]
        T[r + 1, r + 1] = -c / P[kn.P_MR]
    return bV


@njit(inline="always")
def _stiff_T(y, P, flags, T):
    """T: the W-method's approximate Jacobian of the block x_p .. p_th (zero elsewhere)."""
    T[:, :] = 0.0
    gi, dxi = _orifice_slopes(y[kn.XRI], y[kn.PTL] - y[kn.PCH], P)
    go, dxo = _orifice_slopes(y[kn.XRO], y[kn.PCH] - y[kn.PTH], P)
    bV = _piston_and_reeds(y, P, flags, T, gi, go)
    T[2, 3] = bV * dxi
    T[2, 5] = -bV * dxo
    if flags & kn.F_INERTANCE:
        T[2, 7] = bV * gi
        T[2, 8] = bV * go
        btl = _beta(y[kn.PTL], P, flags) / P[kn.P_VTL]
        bth = _beta(y[kn.PTH], P, flags) / P[kn.P_VTH]
        T[7, 7], T[7, 2], T[7, 3] = -btl * gi, btl * gi, -btl * dxi
        T[8, 8], T[8, 2], T[8, 5] = -bth * go, bth * go, bth * dxo
    AR = P[kn.P_AR] / P[kn.P_MR]
    T[4, 2], T[4, 7], T[6, 2], T[6, 8] = -AR, AR, AR, -AR


@njit(inline="always")
def _lu(W, piv):
    """In-place LU with partial pivoting."""
    n = W.shape[0]
    for k in range(n):
        p = k
        for r in range(k + 1, n):
            if abs(W[r, k]) > abs(W[p, k]):
                p = r
        piv[k] = p
        if p != k:
            for c in range(n):
                W[k, c], W[p, c] = W[p, c], W[k, c]
        d = 1.0 / W[k, k]
        for r in range(k + 1, n):
            W[r, k] *= d
            for c in range(k + 1, n):
                W[r, c] -= W[r, k] * W[k, c]


@njit(inline="always")
def _solve(W, piv, x):
    """x[S0:S0+NS] := W^-1 x[S0:S0+NS] (W factored by _lu)."""
    n = W.shape[0]
    for k in range(n):
        p = piv[k]
        x[S0 + k], x[S0 + p] = x[S0 + p], x[S0 + k]
    for r in range(1, n):
        for c in range(r):
            x[S0 + r] -= W[r, c] * x[S0 + c]
    for r in range(n - 1, -1, -1):
        for c in range(r + 1, n):
            x[S0 + r] -= W[r, c] * x[S0 + c]
        x[S0 + r] /= W[r, r]


@njit(inline="always")
def _add_hT(T, u, h, out):
    """out[S0:S0+NS] += h T u[S0:S0+NS]."""
    for a in range(NS):
        s = 0.0
        for b in range(NS):
            s += T[a, b] * u[S0 + b]
        out[S0 + a] += h * s


@njit(inline="always")
def _cover(Kt, Ky, Kf, nk, t, h, t1, P, flags, dmode, dpar, ts, us, rtol, scale, ctl_em, W5):
    """Stage 1's knots (as the kernel keeps them) reaching t + h. Returns (nk, h, rejected,
    em_steps, status)."""
    while nk > 2 and Kt[1] <= t:
        nk -= 1
        for k in range(nk):
            Kt[k] = Kt[k + 1]
            Ky[k, :] = Ky[k + 1, :]
            Kf[k, :] = Kf[k + 1, :]
    rej_all, n_em = 0, 0
    while Kt[nk - 1] < t + h:
        if nk == N_KNOTS:
            h = Kt[nk - 1] - t
            break
        rej, status = _em_step(
            Kt, Ky, Kf, nk, t1, P, flags, dmode, dpar, ts, us, rtol * EM_RTOL, scale, ctl_em, W5
        )
        rej_all += rej
        if status:
            return nk, h, rej_all, n_em, status
        nk += 1
        n_em += 1
    return nk, h, rej_all, n_em, 0


@njit(inline="always")
def _w_step(y, f0, t, h, Kt, Ky, Kf, nk, P, flags, T, Wm, piv, K, yt, g, y4, rtol, scale):
    """One ROS34PW2 step of the hydraulic stages from (t, y), f0 = f(t, y): y4, the error norm."""
    n = y.shape[0]
    no_obs = np.empty(0)
    _stiff_T(y, P, flags, T)
    for a in range(NS):
        for b in range(NS):
            Wm[a, b] = -h * GAM * T[a, b]
        Wm[a, a] += 1.0
    _lu(Wm, piv)
    K[:, :EM] = 0.0
    for q in range(EM, n):
        K[0, q] = h * f0[q]
    _solve(Wm, piv, K[0])
    alpha = ((A21, 0.0, 0.0), (A31, A32, 0.0), (0.0, 0.0, 1.0))
    gamma = ((G21, 0.0, 0.0), (G31, G32, 0.0), (G41, G42, G43))
    cs = (C2, C3, 1.0)
    for i in range(3):
        for q in range(EM, n):
            yt[q] = y[q] + alpha[i][0] * K[0, q] + alpha[i][1] * K[1, q] + alpha[i][2] * K[2, q]
        yt[kn.MM] = _knot_value(Kt, Ky, Kf, nk, t + cs[i] * h, kn.MM)
        kn.rhs_mech(t + cs[i] * h, yt, P, flags, g, no_obs)
        for q in range(EM, n):
            K[i + 1, q] = h * g[q]
            yt[q] = gamma[i][0] * K[0, q] + gamma[i][1] * K[1, q] + gamma[i][2] * K[2, q]
        _add_hT(T, yt, h, K[i + 1])
        _solve(Wm, piv, K[i + 1])
    err = 0.0
    for q in range(EM, n):
        y4[q] = y[q] + B1 * K[0, q] + B2 * K[1, q] + B3 * K[2, q] + B4 * K[3, q]
        e = E1 * K[0, q] + E2 * K[1, q] + E3 * K[2, q] + E4 * K[3, q]
        r = e / (rtol * (max(abs(y[q]), abs(y4[q])) + scale[q]))
        err += r * r
    return math.sqrt(err / (n - EM))


@njit(inline="always")
def _step_factor3(err, ctl):
    """The kernel's PI step factor for an order-3 pair (exponents over 3 instead of 4)."""
    e = err if err > 1e-10 else 1e-10
    le = math.log(e)
    fac = min(5.0, max(0.2, 0.9 * math.exp(-0.7 / 3.0 * le + 0.4 / 3.0 * ctl[1])))
    ctl[1] = le if e > 1e-4 else LOG_1E_4
    return fac


@njit
def integrate_w(y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps):
    """kernel.integrate's contract with ROS34PW2 for the hydraulic stages."""
    n = y.shape[0]
    f0, f1, yt, g, y4 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    K = np.zeros((4, n))
    T, Wm, piv = np.zeros((NS, NS)), np.zeros((NS, NS)), np.zeros(NS, np.int64)
    no_obs = np.empty(0)
    Kt, Ky, Kf, W5 = (
        np.empty(N_KNOTS),
        np.empty((N_KNOTS, EM)),
        np.empty((N_KNOTS, EM)),
        np.empty((5, EM)),
    )
    h = h0 if h0 > 0.0 else 1e-7
    ctl_em, ctl = np.array([4.0 * h, LOG_1E_4]), np.array([h, LOG_1E_4])
    Kt[0] = t0
    Ky[0, :] = y[:EM]
    kn.rhs_em(t0, Ky[0], P, flags, dmode, dpar, ts, us, Kf[0])
    nk = 1
    kn.rhs_mech(t0, y, P, flags, f0, no_obs)
    t, j, n_out = t0, 0, t_out.shape[0]
    while j < n_out and t_out[j] <= t0:
        if t_out[j] == t0:
            Y_out[j, :] = y
        j += 1
    steps, rejected, em_steps = 0, 0, 0
    while t < t1:
        if steps + rejected + em_steps >= max_steps:
            return h, steps, rejected, 1
        h = min(h, t1 - t)
        nk, h, rej, n_em, status = _cover(
            Kt, Ky, Kf, nk, t, h, t1, P, flags, dmode, dpar, ts, us, rtol, scale, ctl_em, W5
        )
        rejected += rej
        em_steps += n_em
        if status:
            return h, steps, rejected, status
        err = _w_step(y, f0, t, h, Kt, Ky, Kf, nk, P, flags, T, Wm, piv, K, yt, g, y4, rtol, scale)
        if not math.isfinite(err) or err > 1.0:
            h *= 0.1 if not math.isfinite(err) else max(0.1, 0.9 * err ** (-1.0 / 3.0))
            rejected += 1
            if h < 1e-14:
                return h, steps, rejected, 2
            continue
        y4[kn.MM] = _knot_value(Kt, Ky, Kf, nk, t + h, kn.MM)
        kn.rhs_mech(t + h, y4, P, flags, f1, no_obs)
        while j < n_out and t_out[j] <= t + h:
            th = (t_out[j] - t) / h
            for q in range(EM, n):
                Y_out[j, q] = _hermite(th, h, y[q], f0[q], y4[q], f1[q])
            for q in range(EM):
                Y_out[j, q] = _knot_value(Kt, Ky, Kf, nk, t_out[j], q)
            j += 1
        y[EM:] = y4[EM:]
        f0[EM:] = f1[EM:]
        t += h
        steps += 1
        h *= _step_factor3(err, ctl)
    if nk >= 2:
        for q in range(EM):
            y[q] = _knot_value(Kt, Ky, Kf, nk, t, q)
    return h, steps, rejected, 0


@njit(inline="always")
def _matmul_into(A, ao, B, bo, n, C):
    """C[:n, :n] = A[ao:ao+n, ao:ao+n] B[bo:bo+n, bo:bo+n]."""
    for r in range(n):
        for c in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[ao + r, ao + k] * B[bo + k, bo + c]
            C[r, c] = acc


@njit(inline="always")
def _expm_block(L, o, n, s, E, X, Y):
    """E[o:o+n, o:o+n] = exp(s L[o:o+n, o:o+n]): Taylor to order 8 after scaling to norm 1/4,
    then squaring."""
    nrm = 0.0
    for r in range(n):
        row = 0.0
        for c in range(n):
            row += abs(L[o + r, o + c])
        nrm = max(nrm, s * row)
    sq = 0
    while nrm > 0.25:
        nrm *= 0.5
        sq += 1
    sc = s / (1 << sq)
    for r in range(n):
        for c in range(n):
            X[r, c] = 1.0 if r == c else 0.0
    for k in range(8, 0, -1):  # Horner: I + A (I + A/2 (I + ...))
        _matmul_into(L, o, X, 0, n, Y)
        for r in range(n):
            for c in range(n):
                X[r, c] = (1.0 if r == c else 0.0) + (sc / k) * Y[r, c]
    for _ in range(sq):
        _matmul_into(X, 0, X, 0, n, Y)
        for r in range(n):
            for c in range(n):
                X[r, c] = Y[r, c]
    for r in range(n):
        for c in range(n):
            E[o + r, o + c] = X[r, c]


@njit(inline="always")
def _apply(E, x, out):
    """out = x, with out[x_p .. v_Ro] = E x[x_p .. v_Ro]."""
    for q in range(x.shape[0]):
        out[q] = x[q]
    for r in range(NL):
        acc = 0.0
        for c in range(NL):
            acc += E[r, c] * x[S0 + c]
        out[S0 + r] = acc


@njit(inline="always")
def _minus_L(L, y, f):
    """f[x_p .. v_Ro] -= L y[x_p .. v_Ro] (the non-linear rest N = f - L y)."""
    for r in range(NL):
        acc = 0.0
        for c in range(NL):
            acc += L[r, c] * y[S0 + c]
        f[S0 + r] -= acc


@njit
def integrate_l(y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps):
    """kernel.integrate's contract with Lawson's integrating-factor RK4 for the hydraulic stages."""
    n = y.shape[0]
    f0, f5, k1, k2, k3, k4, k5 = (
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
    )
    yt, y4, a1, a2 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    L, E, E2, X, Yw = (
        np.zeros((NL, NL)),
        np.zeros((NL, NL)),
        np.zeros((NL, NL)),
        np.zeros((3, 3)),
        np.zeros((3, 3)),
    )
    no_obs = np.empty(0)
    Kt, Ky, Kf, W5 = (
        np.empty(N_KNOTS),
        np.empty((N_KNOTS, EM)),
        np.empty((N_KNOTS, EM)),
        np.empty((5, EM)),
    )
    h = h0 if h0 > 0.0 else 1e-7
    ctl_em, ctl = np.array([4.0 * h, LOG_1E_4]), np.array([h, LOG_1E_4])
    Kt[0] = t0
    Ky[0, :] = y[:EM]
    kn.rhs_em(t0, Ky[0], P, flags, dmode, dpar, ts, us, Kf[0])
    nk = 1
    kn.rhs_mech(t0, y, P, flags, f0, no_obs)
    t, j, n_out = t0, 0, t_out.shape[0]
    while j < n_out and t_out[j] <= t0:
        if t_out[j] == t0:
            Y_out[j, :] = y
        j += 1
    steps, rejected, em_steps = 0, 0, 0
    while t < t1:
        if steps + rejected + em_steps >= max_steps:
            return h, steps, rejected, 1
        h = min(h, t1 - t)
        nk, h, rej, n_em, status = _cover(
            Kt, Ky, Kf, nk, t, h, t1, P, flags, dmode, dpar, ts, us, rtol, scale, ctl_em, W5
        )
        rejected += rej
        em_steps += n_em
        if status:
            return h, steps, rejected, status
        L[:, :] = 0.0
        gi, _ = _orifice_slopes(y[kn.XRI], y[kn.PTL] - y[kn.PCH], P)
        go, _ = _orifice_slopes(y[kn.XRO], y[kn.PCH] - y[kn.PTH], P)
        _piston_and_reeds(y, P, flags, L, gi, go)
        hh, h6 = 0.5 * h, h / 6.0
        for o, m in ((0, 3), (3, 2), (5, 2)):
            _expm_block(L, o, m, hh, E, X, Yw)
        _matmul_into(E, 0, E, 0, NL, E2)
        k1[EM:] = f0[EM:]
        _minus_L(L, y, k1)
        a1[EM:] = y[EM:] + hh * k1[EM:]
        _apply(E, a1, yt)  # stage 2: E (y + h/2 k1)
        yt[kn.MM] = _knot_value(Kt, Ky, Kf, nk, t + hh, kn.MM)
        kn.rhs_mech(t + hh, yt, P, flags, k2, no_obs)
        _minus_L(L, yt, k2)
        _apply(E, y, a2)  # stage 3: E y + h/2 k2
        yt[EM:] = a2[EM:] + hh * k2[EM:]
        kn.rhs_mech(t + hh, yt, P, flags, k3, no_obs)
        _minus_L(L, yt, k3)
        _apply(E, k3, a1)  # stage 4: E^2 y + h E k3
        _apply(E2, y, yt)
        yt[EM:] += h * a1[EM:]
        yt[kn.MM] = _knot_value(Kt, Ky, Kf, nk, t + h, kn.MM)
        kn.rhs_mech(t + h, yt, P, flags, k4, no_obs)
        _minus_L(L, yt, k4)
        a1[EM:] = y[EM:] + h6 * k1[EM:]  # y4 = E^2 (y + h/6 k1) + h/3 E (k2 + k3) + h/6 k4
        _apply(E2, a1, y4)
        a2[EM:] = k2[EM:] + k3[EM:]
        _apply(E, a2, a1)
        y4[EM:] += 2.0 * h6 * a1[EM:] + h6 * k4[EM:]
        y4[kn.MM] = yt[kn.MM]
        kn.rhs_mech(t + h, y4, P, flags, f5, no_obs)
        k5[EM:] = f5[EM:]
        _minus_L(L, y4, k5)
        err = 0.0
        for q in range(EM, n):
            r = h6 * (k4[q] - k5[q]) / (rtol * (max(abs(y[q]), abs(y4[q])) + scale[q]))
            err += r * r
        err = math.sqrt(err / (n - EM))
        if not math.isfinite(err) or err > 1.0:
            h *= 0.1 if not math.isfinite(err) else max(0.1, 0.9 * err**-0.25)
            rejected += 1
            if h < 1e-14:
                return h, steps, rejected, 2
            continue
        while j < n_out and t_out[j] <= t + h:
            th = (t_out[j] - t) / h
            for q in range(EM, n):
                Y_out[j, q] = _hermite(th, h, y[q], f0[q], y4[q], f5[q])
            for q in range(EM):
                Y_out[j, q] = _knot_value(Kt, Ky, Kf, nk, t_out[j], q)
            j += 1
        y[EM:] = y4[EM:]
        f0[EM:] = f5[EM:]
        t += h
        steps += 1
        h *= _step_factor(err, ctl)
    if nk >= 2:
        for q in range(EM):
            y[q] = _knot_value(Kt, Ky, Kf, nk, t, q)
    return h, steps, rejected, 0


@njit(inline="always")
def _hold(y, yt, seat_i, seat_o):
    """A seated reed keeps its step-start state in the stages (it moves nothing else)."""
    if seat_i:
        yt[kn.XRI], yt[kn.VRI] = y[kn.XRI], y[kn.VRI]
    if seat_o:
        yt[kn.XRO], yt[kn.VRO] = y[kn.XRO], y[kn.VRO]


@njit(inline="always")
def _seated(x0, v0, dpa, dpm, dpb, h, P):
    """(x, v) after h of a reed on its seat, m x'' + (c_R + c_seat) x' + (k_R + k_seat) x =
    A_R dp(s) (eq 23/24 with the seat) solved exactly for dp quadratic through dpa, dpm, dpb at
    s = 0, h/2, h: a polynomial particular solution plus the damped free oscillation."""
    m, c, k = P[kn.P_MR], P[kn.P_CR] + P[kn.P_CSEAT], P[kn.P_KR] + P[kn.P_KSEAT]
    AR = P[kn.P_AR]
    F0 = AR * dpa
    F1 = AR * (4.0 * dpm - 3.0 * dpa - dpb) / h
    F2 = AR * (2.0 * dpa + 2.0 * dpb - 4.0 * dpm) / (h * h)
    q2 = F2 / k
    q1 = (F1 - 2.0 * c * q2) / k
    q0 = (F0 - c * q1 - 2.0 * m * q2) / k
    a = 0.5 * c / m
    w2 = k / m - a * a
    u0 = x0 - q0
    B = v0 - q1 + a * u0
    z = w2 * h * h
    if z > 1e-6:
        wd = math.sqrt(w2)
        C, S = math.cos(wd * h), math.sin(wd * h) / wd
    elif z < -1e-6:
        kap = math.sqrt(-w2)
        C, S = math.cosh(kap * h), math.sinh(kap * h) / kap
    else:
        C, S = 1.0 - 0.5 * z + z * z / 24.0, h * (1.0 - z / 6.0 + z * z / 120.0)
    e = math.exp(-a * h)
    u = e * (u0 * C + B * S)
    du = e * (-a * u - w2 * u0 * S + B * C)
    return u + q0 + (q1 + q2 * h) * h, du + q1 + 2.0 * q2 * h


@njit(inline="always")
def _rk4(y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps, exact):
    """kernel.integrate's RK4 (the same steps, error norm and step control); with `exact`, a reed
    seated at a step's start is stepped by `_seated` and left out of the error norm (the step is
    taken again with it in the RK4 if it leaves its seat in the step)."""
    n = y.shape[0]
    k1, k2, k3, k4, k5 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    yt, y4 = np.zeros(n), np.zeros(n)
    no_obs = np.empty(0)
    Kt, Ky, Kf, W5 = (
        np.empty(N_KNOTS),
        np.empty((N_KNOTS, EM)),
        np.empty((N_KNOTS, EM)),
        np.empty((5, EM)),
    )
    h = h0 if h0 > 0.0 else 1e-7
    ctl_em, ctl = np.array([4.0 * h, LOG_1E_4]), np.array([h, LOG_1E_4])
    Kt[0] = t0
    Ky[0, :] = y[:EM]
    kn.rhs_em(t0, Ky[0], P, flags, dmode, dpar, ts, us, Kf[0])
    nk = 1
    kn.rhs_mech(t0, y, P, flags, k1, no_obs)
    t, j, n_out = t0, 0, t_out.shape[0]
    while j < n_out and t_out[j] <= t0:
        if t_out[j] == t0:
            Y_out[j, :] = y
        j += 1
    steps, rejected, em_steps = 0, 0, 0
    plain = not exact
    while t < t1:
        if steps + rejected + em_steps >= max_steps:
            return h, steps, rejected, 1
        h = min(h, t1 - t)
        nk, h, rej, n_em, status = _cover(
            Kt, Ky, Kf, nk, t, h, t1, P, flags, dmode, dpar, ts, us, rtol, scale, ctl_em, W5
        )
        rejected += rej
        em_steps += n_em
        if status:
            return h, steps, rejected, status
        seat_i = y[kn.XRI] < 0.0 and not plain
        seat_o = y[kn.XRO] < 0.0 and not plain
        hh, h6 = 0.5 * h, h / 6.0
        for q in range(EM, n):
            yt[q] = y[q] + hh * k1[q]
        yt[kn.MM] = _knot_value(Kt, Ky, Kf, nk, t + hh, kn.MM)
        _hold(y, yt, seat_i, seat_o)
        dpi = 0.5 * (yt[kn.PTL] - yt[kn.PCH])
        dpo = 0.5 * (yt[kn.PCH] - yt[kn.PTH])
        kn.rhs_mech(t + hh, yt, P, flags, k2, no_obs)
        for q in range(EM, n):
            yt[q] = y[q] + hh * k2[q]
        _hold(y, yt, seat_i, seat_o)
        dpi += 0.5 * (yt[kn.PTL] - yt[kn.PCH])
        dpo += 0.5 * (yt[kn.PCH] - yt[kn.PTH])
        kn.rhs_mech(t + hh, yt, P, flags, k3, no_obs)
        for q in range(EM, n):
            yt[q] = y[q] + h * k3[q]
        yt[kn.MM] = _knot_value(Kt, Ky, Kf, nk, t + h, kn.MM)
        _hold(y, yt, seat_i, seat_o)
        kn.rhs_mech(t + h, yt, P, flags, k4, no_obs)
        for q in range(EM, n):
            y4[q] = y[q] + h6 * (k1[q] + 2.0 * (k2[q] + k3[q]) + k4[q])
        y4[kn.MM] = yt[kn.MM]
        lift = False
        if seat_i:
            dpa, dpb = y[kn.PTL] - y[kn.PCH], y4[kn.PTL] - y4[kn.PCH]
            y4[kn.XRI], y4[kn.VRI] = _seated(y[kn.XRI], y[kn.VRI], dpa, dpi, dpb, h, P)
            lift = y4[kn.XRI] >= 0.0
        if seat_o:
            dpa, dpb = y[kn.PCH] - y[kn.PTH], y4[kn.PCH] - y4[kn.PTH]
            y4[kn.XRO], y4[kn.VRO] = _seated(y[kn.XRO], y[kn.VRO], dpa, dpo, dpb, h, P)
            lift = lift or y4[kn.XRO] >= 0.0
        if lift:
            plain = True
            continue
        kn.rhs_mech(t + h, y4, P, flags, k5, no_obs)
        err, cnt = 0.0, 0
        for q in range(EM, n):
            if (seat_i and (q == kn.XRI or q == kn.VRI)) or (
                seat_o and (q == kn.XRO or q == kn.VRO)
            ):
                continue
            r = h6 * (k4[q] - k5[q]) / (rtol * (max(abs(y[q]), abs(y4[q])) + scale[q]))
            err += r * r
            cnt += 1
        err = math.sqrt(err / cnt)
        if not math.isfinite(err) or err > 1.0:
            h *= 0.1 if not math.isfinite(err) else max(0.1, 0.9 * err**-0.25)
            rejected += 1
            if h < 1e-14:
                return h, steps, rejected, 2
            continue
        while j < n_out and t_out[j] <= t + h:
            th = (t_out[j] - t) / h
            for q in range(EM, n):
                Y_out[j, q] = _hermite(th, h, y[q], k1[q], y4[q], k5[q])
            for q in range(EM):
                Y_out[j, q] = _knot_value(Kt, Ky, Kf, nk, t_out[j], q)
            j += 1
        for q in range(EM, n):
            y[q] = y4[q]
            k1[q] = k5[q]
        t += h
        steps += 1
        plain = not exact
        h *= _step_factor(err, ctl)
    if nk >= 2:
        for q in range(EM):
            y[q] = _knot_value(Kt, Ky, Kf, nk, t, q)
    return h, steps, rejected, 0


@njit
def integrate_rk4_copy(
    y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps
):
    """The kernel's RK4 compiled here, as the alternatives are (the CPU figure to compare them
    with: the kernel's own compile runs faster)."""
    return _rk4(
        y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps, False
    )


@njit
def integrate_rk4_seats(
    y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps
):
    """RK4 with the seated reeds stepped exactly (`_rk4` with exact)."""
    return _rk4(
        y, t0, t1, t_out, Y_out, P, flags, dmode, dpar, ts, us, rtol, scale, h0, max_steps, True
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtols", default="1e-3,3e-4", help="comma-separated")
    ap.add_argument("--sim-s", type=float, default=0.2)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()

    import model
    from model import Conditions, Model, load_params
    from model_speed import reference_deviation_pct  # this directory is on sys.path

    model.warm_up()
    c = Conditions(frequency_hz=225, vpp_v=6, bias_v=3, accumulator_pa=0.4e6, load_kg=0)
    kernel_rk4 = kn.integrate
    out: dict[str, dict[str, dict]] = {}
    for name, stepper in (
        ("kernel_rk4", kernel_rk4),
        ("rk4_copy", integrate_rk4_copy),
        ("rk4_exact_seats", integrate_rk4_seats),
        ("rosenbrock_w", integrate_w),
        ("lawson_rk4", integrate_l),
    ):
        kn.integrate = stepper  # model.simulate calls kernel.integrate through the module
        try:
            out[name] = {}
            for rtol in (float(r) for r in a.rtols.split(",")):
                m = Model(load_params(), rtol=rtol)
                m.advance(m.start(c), 1e-3, t_out=np.array([1e-3]), signals=False)  # compile
                cpus, steps = [], 0
                for _ in range(a.repeats):
                    s = m.start(c)
                    c0 = time.thread_time()
                    s, _ = m.advance(s, a.sim_s, t_out=np.array([a.sim_s]), signals=False)
                    cpus.append(time.thread_time() - c0)
                    steps = s.steps
                out[name][f"{rtol:g}"] = {
                    "steps_per_sim_s": steps / a.sim_s,
                    "cpu_s_per_sim_s": statistics.median(cpus) / a.sim_s,
                    "reference_p_ch_deviation_pct": reference_deviation_pct(m, c),
                }
        finally:
            kn.integrate = kernel_rk4
    print(
        json.dumps(
            {"sim_s": a.sim_s, "load_average": os.getloadavg()[0], "steppers": out}, indent=1
        )
    )


if __name__ == "__main__":
    main()
