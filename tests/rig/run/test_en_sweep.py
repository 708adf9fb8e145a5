"""E_n can fail (issue 28): sweep_200Hz's 36 steps on the model plant read through the
simulated sensors (their errors drawn from the budgets, seeded; rig.run.result_u's U; the model
flow's U_model from model/parameters.yaml's tolerances, rig.run.model_u): with the nominal
plant every step has |E_n| <= 1; with the plant's k_R +10 % (what `simulation.set: [k_R=...]`
does to the simulated rig's plant) the steps the change moves by more than their uncertainty
are flagged, and none of the others.

The plant is the model run from rest for each step's settle and measure (as the twin, which is
the nominal model, computes its flow over the same window); the move is the noise-free
difference of the two plants' flows. The full `rig run` of the sweep on the simulated rig takes
minutes on this machine (a run is in docs/uncertainty.md's worked example)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.bench.calibration import budgets
from drivers.bench.rigfile import load_rig
from drivers.bench.simulated import sensings
from drivers.canopen.sim.products import _Channel
from model.params import Params, load_params
from model.simulate import Conditions, Model
from model.units import M3S_TO_LPM
from rig.protocol import load as P
from rig.run.model_u import ModelU, parameter_u
from rig.protocol.plan import Step
from rig.run.result_u import result_uncertainties
from rig.run.results import step_results
from rig.run.verdict import agreement
from model.params import ParameterSet

KEYS = {"p_h": "p_h", "p_acc": "p_acc", "x_L": "x_L", "i_coil": "i"}


def _step(p: Params, step: Step, cfg, seed: int) -> tuple[dict[str, float], float]:
    """(results with their U, the plant's noise-free flow over the window in L/min)."""
    sp = step.setpoints
    m = Model(p)
    s = m.start(Conditions(sp.frequency_hz, sp.vpp_v, sp.bias_v, sp.accumulator_pa, sp.load_kg))
    s, _ = m.advance(s, step.settle_s, t_out=np.array([step.settle_s]), signals=False)
    t = step.settle_s + np.arange(int(round(step.measure_s * 1e3))) * 1e-3
    s, r = m.advance(s, float(t[-1]), t_out=t)
    sens = sensings(cfg)
    window = {}
    for n, (name, key) in enumerate(KEYS.items()):
        ch = _Channel(key, sens[key], np.random.default_rng([seed, 99, n]))
        v = np.array([ch.read({key: x}) for x in np.asarray(r[key], float)])
        window[name] = (t, v, np.ones(t.size, bool))
    t0, t1 = float(t[0]), float(t[-1]) + 1e-3
    area = float(p.A_L)
    res = step_results(window, t0, t1, sp.frequency_hz, area)
    res.update(result_uncertainties(window, t0, t1, sp.frequency_hz, area, budgets(cfg)))
    x = np.asarray(r["x_L"], float)
    return res, area * float(x[-1] - x[0]) / float(t[-1] - t[0]) * M3S_TO_LPM


@pytest.fixture(scope="module")
def sweep():
    plan = P.load("sweep_200Hz.yaml")
    cfg, _, _ = load_rig(None)
    sim = cfg.simulation.model_copy(update={"sensor_errors": "budget", "seed": 5})
    cfg = cfg.model_copy(update={"simulation": sim})
    nominal = load_params()
    changed = nominal.replace(k_R=1.1 * nominal.k_R)
    mu = ModelU(nominal, parameter_u(None, ParameterSet()), [s.setpoints for s in plan.steps], 1.0)
    rows = []
    for st in plan.steps:
        u_model = mu.get(st.index)
        meas_nom, model_flow = _step(nominal, st, cfg, st.index)  # the twin: the nominal model
        meas_kr, true_kr = _step(changed, st, cfg, st.index)
        common = {"flow_model_lpm": model_flow, "flow_model_lpm_U": u_model, "model_complete": 1.0}
        en_nom = agreement({**meas_nom, **common})["flow_En"]
        en_kr = agreement({**meas_kr, **common})["flow_En"]
        u = float(np.hypot(meas_kr["flow_lpm_U"], u_model))
        rows.append((st.index, en_nom, en_kr, abs(model_flow - true_kr) / u))
    return rows


def test_nominal_plant_every_step_agrees_within_uncertainty(sweep):
    assert len(sweep) == 36
    bad = [(i, round(e, 2)) for i, e, _, _ in sweep if not abs(e) <= 1.0]
    assert not bad, bad


def test_k_r_plus_10_percent_flags_the_steps_it_moves_beyond_their_uncertainty(sweep):
    # the measured E_n scatters about -move/U by the window's noise: the nominal plant's |E_n|
    # stay below ~0.5 (test above), so a step moved by more than 1.5 U must be flagged and one
    # moved by less than 0.67 U must not; between them either answer is honest
    moved = [(i, e, r) for i, _, e, r in sweep if r > 1.5]
    still = [(i, e, r) for i, _, e, r in sweep if r < 0.67]
    assert len(moved) >= 5 and len(still) >= 2, sweep  # the test says something both ways
    assert all(abs(e) > 1.0 for _, e, _ in moved), moved
    assert all(abs(e) <= 1.0 for _, e, _ in still), still
