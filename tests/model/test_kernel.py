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
