"""`settle: auto` (issue 15): the schema's keys and bounds, the drift criterion, the settle's
decision on a scripted clock, and a run on the simulated rig in --fast against the fixed settle."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest

from rig.protocol import load as P
from rig.protocol.plan import SettleAuto
from rig.run.settle import drift_pct, estimate_cycles, settle_auto

BASE = textwrap.dedent("""\
    name: t
    description: settle auto
    limits: {max_pressure_mpa: 4.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
             min_frequency_hz: 1.0, max_frequency_hz: 450.0, max_load_kg: 18.0}
    defaults:
      frequency_hz: 200
      accumulator_mpa: 0.4
      settle_s: 0.4
      measure_s: 0.5
      ramp_s: 0.1
    {extra}
    sweeps:
      - axis: vpp_v
        values: [4, 6]
    {sweep}
    """)


def plan_of(extra: str = "", sweep: str = "") -> P.Plan:
    return P.parse(BASE.replace("{extra}", extra).replace("{sweep}", sweep), "t.yaml")


# ---------------------------------------------------------------- the schema


def test_fixed_by_default():
    assert all(st.settle_auto is None for st in plan_of().steps)


def test_auto_in_the_defaults_takes_its_bounds_from_the_settle_and_the_ramp():
    plan = plan_of("  settle: auto")
    for st in plan.steps:
        assert st.settle_auto == SettleAuto(0.5, pytest.approx(0.1 + 4 / 200), 0.4)
        assert st.settle_s == 0.4  # the planned duration counts the longest settle
        assert st.as_dict()["settle"] == "auto"
    assert plan.total_s == pytest.approx(2 * 0.9)


def test_auto_bounds_given_in_a_sweep_override_the_defaults():
    plan = plan_of(
        "  settle: auto\n  settle_tolerance_pct: 1.0",
        "    settle_min_s: 0.2\n    settle_max_s: 0.6\n    settle_tolerance_pct: 0.3",
    )
    assert {st.settle_auto for st in plan.steps} == {SettleAuto(0.3, 0.2, 0.6)}
    assert plan.steps[0].settle_s == 0.6
    plan = plan_of("", "    settle: auto")  # auto for one sweep only
    assert plan.steps[0].settle_auto is not None


@pytest.mark.parametrize(
    "extra, field, words",
    [
        ("  settle: sometimes", "defaults.settle", "'fixed' or 'auto'"),
        (
            "  settle: auto\n  settle_tolerance_pct: 0",
            "defaults.settle_tolerance_pct",
            "greater than 0",
        ),
        (
            "  settle: auto\n  settle_tolerance_pct: 101",
            "defaults.settle_tolerance_pct",
            "less than or equal to 100",
        ),
        (
            "  settle: auto\n  settle_min_s: -0.1",
            "defaults.settle_min_s",
            "greater than or equal to 0",
        ),
        (
            "  settle: auto\n  settle_max_s: 1.0e+6",
            "defaults.settle_max_s",
            "less than or equal to 86400",
        ),
        (
            "  settle: auto\n  settle_min_s: 0.3\n  settle_max_s: 0.2",
            "defaults",
            "must not be above",
        ),
        ("  settle: auto\n  settle_min_s: 0.5", "defaults.settle_min_s", "between 0 and 0.4 s"),
        ("  setle: auto", "defaults.setle", "did you mean 'settle'"),
    ],
)
def test_refused_with_file_field_and_allowed_range(extra, field, words):
    with pytest.raises(P.ProtocolError) as e:
        plan_of(extra)
    err = e.value.errors[0]
    assert err.file == "t.yaml" and err.line is not None
    assert err.field == field, str(e.value)
    assert words in err.message, str(e.value)


def test_rig_check_prints_the_bounds(tmp_path):
    from click.testing import CliRunner

    from rig.cli.protocols import check

    p = tmp_path / "t.yaml"
    p.write_text(BASE.replace("{extra}", "  settle: auto").replace("{sweep}", ""))
    r = CliRunner().invoke(check, [str(p), "-q"])
    assert r.exit_code == 0, r.output
    assert "settle: auto on 2 step(s)" in r.output
    assert "settle_min_s 0.12 s and settle_max_s 0.4 s" in r.output


# ---------------------------------------------------------------- the criterion

F = 200.0


def displacement(t: np.ndarray, tau: float = 0.03, noise: float = 0.0) -> np.ndarray:
    """x_L of a flow rising to 1 (m/s of piston speed) with time constant tau, with the pump's
    ripple and some noise."""
    rng = np.random.default_rng(1)
    x = t - tau * (1 - np.exp(-t / tau)) + 2e-4 * np.sin(2 * np.pi * F * t)
    return x + noise * rng.standard_normal(t.size)


def test_drift_large_in_a_transient_small_once_steady_nan_with_too_few_cycles():
    n = estimate_cycles(F)
    assert n == 10
    t = np.arange(0, 0.5, 1e-3)
    x = displacement(t)
    early = drift_pct(t[t < 0.16], x[t < 0.16], 0.0, F)
    late = drift_pct(t, x, 0.0, F)
    assert early > 5 and late < 0.1
    assert math.isnan(drift_pct(t[t < 0.1], x[t < 0.1], 0.0, F))  # 3 x 50 ms not there yet


class Clock:
    """A scripted rig: its clock advances as the settle waits; x_L samples up to now."""

    def __init__(self, tau: float) -> None:
        self.t, self.tau = 0.0, tau
        self.t_all = np.arange(0, 2.0, 1e-3)
        self.x_all = displacement(self.t_all, tau)

    def wait(self, T: float) -> None:
        self.t = max(self.t, T)

    def measured(self):
        sel = self.t_all <= self.t
        return self.t_all[sel], self.x_all[sel]


def _settle(tau: float, lo: float = 0.12, hi: float = 0.4, tol: float = 0.5, model=None):
    c = Clock(tau)
    st = plan_of("  settle: auto").steps[0]
    st = type(st)(**{**st.__dict__, "settle_auto": SettleAuto(tol, lo, hi)})
    return settle_auto(
        st, 0.0, 0.1, now=lambda: c.t, wait_clock=c.wait, measured=c.measured, model=model
    )


def test_settles_by_the_criterion_between_min_and_max_and_the_same_every_time():
    a = _settle(0.02)
    assert a.by_criterion is True and a.twin is None
    assert 0.12 <= a.used_s < 0.4
    assert _settle(0.02) == a  # deterministic on a scripted clock


def test_a_slow_transient_ends_at_the_max_and_a_fast_one_at_the_min():
    slow = _settle(0.5)
    assert slow.by_criterion is False and slow.used_s == pytest.approx(0.4)
    fast = _settle(0.001, lo=0.3)
    assert fast.by_criterion is True and fast.used_s == pytest.approx(0.3)
    assert slow.results()["settle_used_s"] == pytest.approx(0.4)
    assert slow.results()["settle_by_criterion"] == 0.0


def test_the_twin_steady_too_or_its_absence_recorded():
    steady = Clock(0.001)
    a = _settle(0.02, model=lambda: steady.measured())  # (the model's x_L at t = 0: none)
    assert a.by_criterion is True and a.twin is False  # nothing usable: the measured alone
    t = np.arange(0, 2.0, 1e-3)
    x = displacement(t, 0.2)  # the twin still in its transient: waited for
    b = _settle(0.02, model=lambda: (t, x))
    assert b.used_s > a.used_s and b.twin is not None


# ---------------------------------------------------------------- on the simulated rig


def _run_sim(plan: P.Plan, tmp_path):
    from drivers.bench.rig import Rig
    from rig import session as S
    from rig.run import runner as R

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
    with S.open(out.path) as s:
        return s.summary, s.events


def test_auto_on_the_simulated_rig_settles_between_its_bounds_with_the_fixed_settles_flow(tmp_path):
    fixed, _ = _run_sim(plan_of(), tmp_path / "fixed")
    auto, _ = _run_sim(plan_of("  settle: auto"), tmp_path / "auto")
    assert "settle_used_s" in auto.columns and "settle_by_criterion" in auto.columns
    used = auto["settle_used_s"].to_numpy()
    assert np.all(used >= 0.12 - 1e-9) and np.all(used <= 0.4 + 1e-9), list(used)
    assert np.all(fixed["settle_used_s"].to_numpy() >= 0.4 - 1e-9)
    assert auto["settle_by_criterion"].sum() >= 1  # (shorter than the fixed 0.4 s)
    assert np.all(np.isnan(fixed["settle_by_criterion"].to_numpy()))
    q_fixed, q_auto = fixed["flow_lpm"].to_numpy(), auto["flow_lpm"].to_numpy()
    assert np.allclose(q_auto, q_fixed, rtol=0.01), (list(q_auto), list(q_fixed))
    # the measurement starts where the settle ended
    m0 = auto["measure_start_s"].to_numpy()
    assert np.all(m0 - auto["t_start_s"].to_numpy() >= used - 0.05)
