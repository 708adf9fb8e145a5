"""Coverage (issue 28): over many seeded simulated sensors, each drawing its own error from its
channel's budget (drivers.bench.simulated.sensor_errors, `simulation.sensor_errors: budget`) and
its noise, the true value (the model plant's) lies inside measured +- U in about 95 % of them.

One step of the plant is computed once (the model, ~0.2 s); each seed reads it through the
simulated sensors' own reading code (drivers.canopen.sim.products) at the CAN SYNC's 1 kHz, and
the runner's result code gives each result and its U (rig.run.results, rig.run.result_u).
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.bench.calibration import budgets
from drivers.bench.rigfile import load_rig
from drivers.bench.simulated import sensings
from drivers.canopen.sim.products import _Channel, normals
from model.params import load_params
from model.simulate import Conditions, Model
from model.units import M3S_TO_LPM
from rig.run.result_u import result_uncertainties
from rig.run.results import step_results

F_HZ, SETTLE_S, MEASURE_S = 200.0, 0.3, 0.5
SEEDS = 300
KEYS = {"p_h": "p_h", "p_acc": "p_acc", "x_L": "x_L", "i_coil": "i"}  # window name: plant key


@pytest.fixture(scope="module")
def truth():
    p = load_params()
    m = Model(p)
    s = m.start(Conditions(F_HZ, 4.0, 2.0, 0.4e6, 4.0))
    s, _ = m.advance(s, SETTLE_S, t_out=np.array([SETTLE_S]), signals=False)
    t = SETTLE_S + np.arange(int(MEASURE_S * 1e3)) * 1e-3
    s, r = m.advance(s, float(t[-1]), t_out=t)
    true = {
        "p_h_mean_mpa": float(np.mean(r["p_h"])) / 1e6,
        "p_acc_mean_mpa": float(np.mean(r["p_acc"])) / 1e6,
        "i_peak_a": float(np.max(np.abs(r["i"]))),
        "flow_lpm": float(np.mean(r["flow"])) * M3S_TO_LPM,  # the plant's own: A_L v_L
    }
    return t, {k: np.asarray(r[k], float) for k in KEYS.values()}, true, float(p.A_L)


def _coverage(truth) -> dict[str, tuple[float, float]]:
    t, series, true, area = truth
    cfg, _, _ = load_rig(None)
    hits = {k: 0 for k in true}
    ratio = {k: 0.0 for k in true}
    for seed in range(SEEDS):
        sim = cfg.simulation.model_copy(update={"sensor_errors": "budget", "seed": seed})
        c = cfg.model_copy(update={"simulation": sim})
        sens = sensings(c)
        window = {}
        for n, (name, key) in enumerate(KEYS.items()):
            # a channel's noise from its own generator, drawn in blocks as a node draws it
            # (products.normals: the same numbers as one standard_normal() call per read, at a
            # fraction of the cost); the true series as Python floats, read one sample a SYNC
            ch = _Channel(key, sens[key], normals(np.random.default_rng([seed, 99, n])))
            v = np.array([ch.read({key: x}) for x in series[key].tolist()])
            window[name] = (t, v, np.ones(t.size, bool))
        t0, t1 = SETTLE_S, SETTLE_S + MEASURE_S
        r = step_results(window, t0, t1, F_HZ, area)
        u = result_uncertainties(window, t0, t1, F_HZ, area, budgets(c))
        for k, x in true.items():
            e = abs(r[k] - x) / u[f"{k}_U"]
            hits[k] += e <= 1.0
            ratio[k] += e / SEEDS
    return {k: (hits[k] / SEEDS, ratio[k]) for k in true}


def test_the_true_value_is_inside_measured_plus_minus_u_in_about_95_percent(truth):
    cov = _coverage(truth)
    # Tolerance: a budget's sum of rectangular terms at k = 2 covers 95-100 % (a lone rectangle
    # +-a is inside +-2a/sqrt(3) always; the Danfoss's 0.5 % + 0.2 % + 0.05 % of span: 98.5 %),
    # and 300 seeds estimate a 95 % coverage to +-1.3 % (1 sd): 0.91 is three below 95 %. A U
    # at k = 1 (68 %) or without its type B (the drawn offsets: ~0 %) fails it.
    for k in ("p_h_mean_mpa", "p_acc_mean_mpa", "i_peak_a"):
        assert cov[k][0] >= 0.91, (k, cov)
        # not covered by an inflated U: the errors use a fair part of it (a U ten times too
        # large would give a mean |error|/U below 0.1)
        assert cov[k][1] > 0.3, (k, cov)
    # the displacement flow's U is conservative by construction: its area and clock terms are
    # not errors the simulated rig makes (its plant's A_L is the runner's), and a position
    # offset cancels in x2 - x1; it must cover at least as well
    assert cov["flow_lpm"][0] >= 0.91, cov
