"""What the model must reproduce (paper §3-4, issue 2). 6 Vpp / 3 V / 0.4 MPa unless stated.

The integrator's flow is converged to better than 0.1 % at the default tolerance
(benchmarks/model_speed.py prints the figure), so every bound below has margin for the numerics;
the bounds themselves are the paper's shapes as the issue states them.
"""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from model import ABLATIONS, Conditions, Model, load_params

FREQS = list(range(25, 401, 25))
LOADS = list(range(0, 17, 2))


@pytest.fixture(scope="module")
def model():
    return Model(load_params())


def flows(model, conds):
    # the kernel releases the GIL, so threads use both cores
    with ThreadPoolExecutor(2) as pool:
        return np.array(list(pool.map(lambda c: model.operating_point(c).flow_lpm, conds)))


@pytest.fixture(scope="module")
def free_sweep(model):
    return flows(model, [Conditions(frequency_hz=f) for f in FREQS])


def test_free_load_flow_rises_then_falls_with_peak_200_to_250_hz(free_sweep):
    f = np.array(FREQS)
    k = int(np.argmax(free_sweep))
    assert 200 <= f[k] <= 250
    assert 1.1 <= free_sweep[k] <= 1.4
    assert free_sweep[f == 100][0] < 0.75 * free_sweep[k]
    assert free_sweep[f == 400][0] < 0.75 * free_sweep[k]
    # rises over the first half, falls over the last quarter
    assert np.all(np.diff(free_sweep[f <= 200]) > 0)
    assert np.all(np.diff(free_sweep[f >= 300]) < 0)


@pytest.mark.parametrize("freq", [200, 250])
def test_flow_falls_linearly_with_load(model, freq):
    q = flows(model, [Conditions(frequency_hz=freq, load_kg=m) for m in LOADS])
    assert np.all(np.diff(q[q > 0]) < 0), q  # monotone until blocked
    assert np.all(q[1:] <= q[:-1])
    line = q[0] + (q[-1] - q[0]) * np.array(LOADS) / LOADS[-1]
    assert np.max(np.abs(q - line)) <= 0.15, q
    assert q[-1] < 0.15


@pytest.mark.parametrize("load", [2, 4])
def test_peak_frequency_under_load(model, load):
    q = flows(model, [Conditions(frequency_hz=f, load_kg=load) for f in FREQS])
    assert 175 <= FREQS[int(np.argmax(q))] <= 275


def test_flow_grows_with_drive_voltage(model):
    q = flows(model, [Conditions(vpp_v=v, bias_v=v / 2) for v in (3, 4, 5, 6)])
    assert np.all(np.diff(q) > 0), q


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_each_ablation_changes_the_flow(model, ablation):
    full = model.operating_point(Conditions()).flow_lpm
    ablated = Model(load_params(), ablate=[ablation]).operating_point(Conditions()).flow_lpm
    # 1 %: ten times the numerical convergence of the flow
    assert abs(ablated - full) > 0.01 * full, (ablation, full, ablated)


def test_zero_frequency_pumps_nothing(model):
    assert model.operating_point(Conditions(frequency_hz=0.0)).flow_lpm == pytest.approx(
        0.0, abs=1e-6
    )


def test_no_drive_no_flow_and_bias_equilibrium_is_at_rest(model):
    # starting at the bias equilibrium with a constant drive, nothing moves
    r = model.simulate(Conditions(frequency_hz=0.0), 0.05, t_out=np.linspace(0, 0.05, 51))
    assert np.ptp(r["x_p"]) < 1e-9  # 1 nm: the equilibrium is exact up to the JA start
    assert np.ptp(r["p_ch"]) < 10.0  # 10 Pa
    assert np.max(np.abs(r["x_L"])) < 1e-9
