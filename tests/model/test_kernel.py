"""The kernel's helpers, checked against solutions made here without them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model import Conditions, Model, load_params
from model import kernel as kn
from model.simulate import _drive_arrays, pack_params

NO_INERTANCE = kn.F_ALL & ~kn.F_INERTANCE


def _orifice(x_R: float, dp: float, P: np.ndarray) -> float:
    """Eqs 21-22 as model/hydraulic.py states them (curtain area capped at the port)."""
    if x_R <= 0.0:
        return 0.0
    A = min(P[kn.P_W] * x_R, P[kn.P_APORT])
    return P[kn.P_CD] * A * math.sqrt(2 / P[kn.P_RHO]) * dp / (dp * dp + P[kn.P_PTR] ** 2) ** 0.25


def _series(p_up: float, p_down: float, x_R: float, P: np.ndarray, R: float, K: float) -> float:
    """The flow through an orifice then a pipe (dp = R q + K q|q|) in series, from the node
    pressure between them found by Brent's method to 1e-9 Pa."""
    if x_R <= 0.0 or p_up == p_down:
        return 0.0
    from scipy.optimize import brentq  # (imported at collection: ~0.35 s in every worker)

    def pipe(dp: float) -> float:  # R q + K q|q| = dp for q
        a = abs(dp)
        q = 2 * a / (R + math.sqrt(R * R + 4 * K * a))
        return math.copysign(q, dp)

    pn = brentq(
        lambda pn: _orifice(x_R, p_up - pn, P) - pipe(pn - p_down),
        min(p_up, p_down),
        max(p_up, p_down),
        xtol=1e-9,
        rtol=1e-15,
    )
    return pipe(pn - p_down)


def _states() -> tuple[np.ndarray, list[np.ndarray]]:
    """The no-inertance model's states over two pump cycles after 20 ms (reeds open and shut),
    and each with p_ch moved by +-0.3 MPa (flows both ways through both reeds)."""
    c = Conditions()
    m = Model(load_params(), ablate=("inertance",))
    s, _ = m.advance(m.start(c), 0.02, t_out=np.array([0.02]), signals=False)
    t = np.linspace(0.02, 0.02 + 2 / c.frequency_hz, 60)
    _, r = m.advance(s, float(t[-1]), t_out=t, signals=False)
    ys = []
    for y in r.states:
        for dp in (0.0, 0.3e6, -0.3e6):
            z = y.copy()
            z[kn.PCH] += dp
            ys.append(z)
    return t, ys


def test_no_inertance_series_flows_are_converged_to_rounding():
    c = Conditions()
    P = pack_params(load_params(), c)
    mode, dpar, ts, us = _drive_arrays(Model(load_params()).start(c).drive)
    dy, obs = np.empty(kn.N_STATES), np.empty(kn.N_OBS)
    _, ys = _states()
    open_in = open_out = 0
    for y in ys:
        kn.rhs(0.03, y, P, NO_INERTANCE, mode, dpar, ts, us, dy, obs)
        p_acc, p_ch, p_h = y[kn.PACC], y[kn.PCH], y[kn.PH]
        q_in = _series(p_acc, p_ch, y[kn.XRI], P, P[kn.P_RTL], P[kn.P_KTL])
        q_out = _series(p_ch, p_h, y[kn.XRO], P, P[kn.P_RTH], P[kn.P_KTH])
        open_in += y[kn.XRI] > 0
        open_out += y[kn.XRO] > 0
        # 1e-9 relative: the kernel's solve stops at 1e-13; Brent's node pressure to 1e-9 Pa
        # moves q by < 1e-15 m^3/s (the pipe's conductance is ~2e-7 m^3/s/Pa)
        assert obs[kn.O_QIN] == pytest.approx(q_in, rel=1e-9, abs=1e-15)
        assert obs[kn.O_QOUT] == pytest.approx(q_out, rel=1e-9, abs=1e-15)
    assert open_in > 10 and open_out > 10  # the states do exercise open reeds


def test_packed_reciprocals_are_those_of_their_parameters():
    # the kernel multiplies by these instead of dividing (eqs 7, 23-24, 30, 34, the node volumes)
    P = pack_params(load_params(), Conditions())
    for name in ("m_pe", "m_R", "I_tl", "I_th", "V_tl", "V_th"):
        inv = P[kn.P_NAMES.index("inv_" + name)]
        assert inv == 1.0 / P[kn.P_NAMES.index(name)]


def test_kernel_accelerations_by_reciprocal_match_the_stage_functions():
    # rhs_mech's dv_p, dv_R, dq and dp of the nodes against eq 7, eqs 23-24, eqs 30/34 and the
    # continuity law evaluated by the stage functions (division by m, I, V); the tolerance: one
    # rounding of x * (1/m) against x / m, and the sum of a few terms around it
    from model.hydraulic import pipe_dqdt, pressure_rate, reed_accel, bulk_modulus
    from model.magnetoelastic import (
        magnetostriction,
        magnetostrictive_force,
        piston_accel,
        prestress,
    )

    p, c = load_params(), Conditions(frequency_hz=225, vpp_v=6, bias_v=3, accumulator_pa=4e5)
    m = Model(p)
    P = pack_params(p, c)
    s, _ = m.advance(m.start(c), 0.02, t_out=np.array([0.02]), signals=False)
    y = s.y.copy()
    y[kn.XRI], y[kn.XRO] = 2e-5, -1e-6  # one reed open, one on its seat
    dy = np.zeros(kn.N_STATES)
    kn.rhs_mech(0.02, y, P, m.flags, dy, np.empty(0))
    sig = prestress(y[kn.PCH], p.sig0, p.A_p, p.A_G, True)
    lam = magnetostriction(y[kn.MM], p.Ms, p.lam_s, sig, p.sig_opt, p.sig_max)
    F_b = magnetostrictive_force(lam, p.A_G, p.E_G)
    want_vp = piston_accel(
        y[kn.XP], y[kn.VP], F_b, y[kn.PCH], P[kn.P_MPE], P[kn.P_CPT], P[kn.P_KPT], p.A_p
    )
    assert dy[kn.VP] == pytest.approx(want_vp, rel=1e-12)
    reed = (P[kn.P_MR], P[kn.P_CR], P[kn.P_KR], P[kn.P_AR], P[kn.P_KSEAT], P[kn.P_CSEAT])
    dp_in, dp_out = y[kn.PTL] - y[kn.PCH], y[kn.PCH] - y[kn.PTH]
    assert dy[kn.VRI] == pytest.approx(reed_accel(y[kn.XRI], y[kn.VRI], dp_in, *reed), rel=1e-12)
    assert dy[kn.VRO] == pytest.approx(reed_accel(y[kn.XRO], y[kn.VRO], dp_out, *reed), rel=1e-12)
    want_q = pipe_dqdt(y[kn.PACC] - y[kn.PTL], y[kn.QTL], P[kn.P_ITL], P[kn.P_RTL], P[kn.P_KTL])
    assert dy[kn.QTL] == pytest.approx(want_q, rel=1e-12)
    beta = bulk_modulus(y[kn.PTH] + p.p_atm, p.beta_f, p.dV_air, p.p_atm, p.p_min)
    obs = np.empty(kn.N_OBS)
    kn.rhs_mech(0.02, y, P, m.flags, dy, obs)
    want_pth = pressure_rate(beta, P[kn.P_VTH], obs[kn.O_QOUT] - y[kn.QTH])
    assert dy[kn.PTH] == pytest.approx(want_pth, rel=1e-12)
