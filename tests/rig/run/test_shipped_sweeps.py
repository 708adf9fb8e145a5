"""The bias and accumulator sweeps (protocols/bias_sweep.yaml, accumulator_sweep.yaml) run on the
simulated rig in --fast, and the measured flow follows what their descriptions say the model
expects (the simulated plant is the model with sensor noise: the shapes must agree)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.bench.rig import Rig
from rig import session as S
from rig.protocol import load as P
from rig.run import runner as R


def _run(name: str, tmp_path) -> "S.Session":
    plan = P.load(name)
    out = R.Runner(
        plan,
        Rig.open(None, fast=True),
        out_dir=tmp_path,
        yes=True,
        live=None,
        echo=lambda s: None,
        progress=False,
    ).run()
    assert out.status == "completed", out.reason
    return S.open(out.path)


@pytest.mark.parametrize("name", ["bias_sweep.yaml", "accumulator_sweep.yaml"])
def test_listed_and_checked(name):
    assert name in {p.name for p in P.shipped()}
    assert P.load(name).steps


#: the model's operating points, nominal parameters (`rig model sweep`, as in the protocols' comments)
BIAS_MODEL_LPM = {
    200.0: [1.1759, 1.2252, 1.2981, 1.3490, 1.3662, 1.3267, 1.2427, 1.1344],
    225.0: [1.2488, 1.3245, 1.4045, 1.4577, 1.4478, 1.3793, 1.2735, 1.1518],
}
ACC_MODEL_LPM = [1.2998, 1.2946, 1.2735, 1.2420, 1.2002, 1.1646, 1.1419]


def test_bias_sweep_follows_the_model_and_peaks_at_2_25_to_2_5_V(tmp_path):
    with _run("bias_sweep.yaml", tmp_path) as s:
        t = s.summary
    assert len(t) == 16
    for f, model in BIAS_MODEL_LPM.items():
        rows = t[t["frequency_hz"] == f].sort_values("bias_v")
        assert list(np.round(rows["bias_v"], 3)) == [1.5, 1.75, 2.0, 2.25, 2.5, 2.75, 3.0, 3.25]
        flow = rows["flow_lpm"].to_numpy()
        best = float(rows["bias_v"].to_numpy()[int(np.argmax(flow))])
        assert best in (2.25, 2.5), (f, list(flow))
        # each step within 3 % of the model's operating point: the plant is the model, but a step
        # starts from the last one's state and settles 0.4 s (the operating point: from rest, its
        # own settle), which moved the accumulator sweep's flow by up to 1.6 % (measured)
        assert np.allclose(flow, model, rtol=0.03), (f, list(flow), model)


def test_accumulator_sweep_follows_the_model_and_falls_with_the_pre_charge(tmp_path):
    with _run("accumulator_sweep.yaml", tmp_path) as s:
        t = s.summary.sort_values("accumulator_pa")
    assert len(t) == 7
    acc = t["accumulator_pa"].to_numpy()
    assert np.allclose(acc, np.arange(0.2e6, 0.81e6, 0.1e6), rtol=1e-6)
    flow = t["flow_lpm"].to_numpy()
    assert np.allclose(flow, ACC_MODEL_LPM, rtol=0.03), list(flow)  # (as above)
    # from 0.3 MPa on each 0.1 MPa step lowers the model's flow by 0.02-0.04 L/min, 10x what a
    # step's history moved it: monotone there; below, the model's flow is flat (0.005 L/min)
    assert np.all(np.diff(flow[1:]) < 0), list(flow)
    assert 0.08 < 1.0 - flow[-1] / flow[0] < 0.18, list(flow)
