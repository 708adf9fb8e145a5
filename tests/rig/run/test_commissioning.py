"""The commissioning checks as pure functions: synthetic rest and probe samples with closed-form
expectations (a pump's ripple is a sine, the piston moves at a constant speed), each wiring fault
applied to them, and the instrument it must name."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.run import commissioning as cm
from rig.run.probe_checks import Probe, probe_checks

A_L = 1.9e-4  # m^2 (the nominal model's piston area)
P0 = 0.4e6
F = 200.0
V = 0.036  # m/s, the piston's speed in the probe
RNG = np.random.default_rng(1)


def _rest(**scale: float) -> dict[str, cm.Series]:
    t = np.arange(0.0, 0.3, 1e-3)
    out = {}
    for ch, p in (("p_ch", P0), ("p_h", P0 + 15e3), ("p_l", P0), ("p_acc", P0)):
        out[ch] = (t, scale.get(ch, 1.0) * (p + 2e3 * RNG.standard_normal(t.size)))
    out["x_L"] = (t, 1e-6 * RNG.standard_normal(t.size))
    out["i_coil"] = (t, 0.002 * RNG.standard_normal(t.size))
    return out


def _model(t: np.ndarray) -> dict[str, cm.Series]:
    w = 2 * math.pi * F * t
    return {
        "p_ch": (t, np.r_[P0, P0 + 50e3 + 120e3 * np.sin(w[1:])]),
        "p_h": (t, np.r_[P0 + 15e3, P0 + 15e3 + 40e3 + 45e3 * np.sin(w[1:])]),
        "p_l": (t, np.full(t.size, P0)),
        "p_acc": (t, np.full(t.size, P0)),
        "x_L": (t, V * t),
        "v_L": (t, np.full(t.size, V)),
        "i_coil": (t, 0.8 + 0.72 * np.sin(w)),
    }


def _probe(**wrong) -> Probe:
    """The measured probe = the model plus noise, with one fault applied."""
    tm = np.linspace(0.0, 0.7, 1401)
    model = _model(tm)
    t = np.arange(0.0, 0.7, 1e-3)
    meas = {ch: (t, np.interp(t, *model[ch])) for ch in model}
    for ch in cm.PRESSURES:
        meas[ch] = (t, meas[ch][1] + 2e3 * RNG.standard_normal(t.size))
    tf = np.arange(0.0, 0.7, 1 / 15)
    meas["flow"] = (tf, np.full(tf.size, A_L * V))
    if wrong.get("swap"):
        meas["p_h"], meas["p_l"] = meas["p_l"], meas["p_h"]
    for ch, k in wrong.get("scale", {}).items():
        meas[ch] = (meas[ch][0], meas[ch][1] * k)
    return Probe(meas, model, _rest(), 0.3, 0.7, F, A_L)


TOL = cm.Tolerances()


def _failed(checks: list[cm.Check]) -> list[cm.Check]:
    return [c for c in checks if not c.ok]


def test_a_right_rig_passes_every_check():
    rest = cm.rest_checks(_rest(), TOL, 18.0, A_L, 0.3)
    assert rest and not _failed(rest), [c.line() for c in _failed(rest)]
    probe = probe_checks(_probe(), TOL)
    assert {c.name for c in probe} == {"flow", "pressure", "current", "velocity"}
    assert not _failed(probe), [c.line() for c in _failed(probe)]
    assert cm.first_failure(rest + probe) is None


@pytest.mark.parametrize("ch", ["p_ch", "p_h", "p_l", "p_acc"])
@pytest.mark.parametrize("k", [10.0, 0.1])
def test_a_calibration_off_by_ten_is_refused_at_rest_naming_the_transmitter(ch, k):
    bad = _failed(cm.rest_checks(_rest(**{ch: k}), TOL, 18.0, A_L, 0.3))
    worst = cm.first_failure(bad)
    assert worst is not None and worst.channel == ch and ch in worst.instrument
    assert "calibration" in worst.line()


def test_p_h_below_the_low_side_at_rest_fails():
    rest = _rest()
    t, v = rest["p_h"]
    rest["p_h"] = (t, v - 200e3)  # 0.2 MPa below: beyond two transmitters' ±0.5 % of 10 MPa
    (bad,) = _failed(cm.rest_checks(rest, TOL, 18.0, A_L, 0.3))
    assert bad.channel == "p_h"


def test_a_load_on_the_piston_is_within_the_rest_check_and_estimated():
    rest = _rest()
    t, v = rest["p_h"]
    load_pa = 2.0 * cm.G / A_L  # 2 kg more on the piston
    rest["p_h"] = (t, v + load_pa)
    assert not _failed(cm.rest_checks(rest, TOL, 18.0, A_L, 0.3))
    # 15 kPa is the piston's own 0.3 kg: the estimate is the 2 kg (to the noise of the means)
    assert cm.rest_load_kg(rest, A_L, 0.3, 18.0) == pytest.approx(2.0, abs=0.05)


def test_a_moving_piston_and_a_current_at_rest_fail():
    rest = _rest()
    t = rest["x_L"][0]
    rest["x_L"] = (t, 0.002 * t / 0.3)  # 2 mm in 0.3 s: 6.7 mm/s
    rest["i_coil"] = (t, np.full(t.size, 0.3))
    names = {c.name for c in _failed(cm.rest_checks(rest, TOL, 18.0, A_L, 0.3))}
    assert names == {"rest_position", "rest_current"}


def test_swapped_p_h_and_p_l_are_named_as_a_pair():
    bad = _failed(probe_checks(_probe(swap=True), TOL))
    assert {c.channel for c in bad} == {"p_h", "p_l"}
    worst = cm.first_failure(bad)
    assert worst is not None and "p_h and p_l" in worst.instrument
    assert "swapped" in worst.line() and "pressure.nodes" in worst.line()


def test_a_meter_off_by_sixty_names_the_meter():
    worst = cm.first_failure(probe_checks(_probe(scale={"flow": 1 / 60}), TOL))
    assert worst is not None and worst.name == "flow" and worst.instrument == "flow meter"
    assert "byte order" in worst.line() and "unit" in worst.line()


def test_a_meter_without_a_valid_reading_names_the_meter():
    p = _probe()
    meas = dict(p.measured)
    meas["flow"] = (np.empty(0), np.empty(0))
    worst = cm.first_failure(probe_checks(Probe(meas, p.model, p.rest, p.t0, p.t1, F, A_L), TOL))
    assert worst is not None and worst.instrument == "flow meter" and "no valid" in worst.detail


def test_x_L_off_by_ten_names_the_position_sensor_in_flow_and_velocity():
    bad = _failed(probe_checks(_probe(scale={"x_L": 10.0}), TOL))
    assert {c.name for c in bad} == {"flow", "velocity"}
    assert all(c.instrument == "position sensor (x_L)" for c in bad)


def test_a_reversed_coil_current_names_the_current_monitor_and_the_sign():
    (bad,) = _failed(probe_checks(_probe(scale={"i_coil": -1.0}), TOL))
    assert bad.name == "current" and "current monitor" in bad.instrument
    assert "sign is reversed" in bad.detail
    # a gain off by two: named too, without the sign
    (bad,) = _failed(probe_checks(_probe(scale={"i_coil": 2.0}), TOL))
    assert bad.name == "current" and "sign" not in bad.detail


def test_a_velocity_off_by_ten_names_v_L():
    (bad,) = _failed(probe_checks(_probe(scale={"v_L": 10.0}), TOL))
    assert bad.name == "velocity" and bad.instrument == "position sensor (v_L)"


def test_tolerances_follow_the_transmitters_span():
    # two ±0.5 % transmitters of 10 MPa: 100 kPa, plus the 10 kPa margin
    assert TOL.rest_pair_pa("p_h", "p_l") == pytest.approx(110e3)
    small = cm.Tolerances(span_pa={"p_h": 1e6, "p_l": 1e6})
    assert small.rest_pair_pa("p_h", "p_l") == pytest.approx(20e3)


def test_a_swapped_pair_is_named_even_when_the_ripple_scatters():
    # on the served bench p_h's ripple, sampled five times a pump cycle, came out 1.5x the
    # model's: swapped, the pair must still be named as a pair
    p = _probe(swap=True)
    meas = dict(p.measured)
    t, v = meas["p_l"]  # (p_h's samples, under p_l's name)
    meas["p_l"] = (t, v.mean() + 1.5 * (v - v.mean()))
    bad = _failed(probe_checks(Probe(meas, p.model, p.rest, p.t0, p.t1, F, A_L), TOL))
    worst = cm.first_failure(bad)
    assert worst is not None and "p_h and p_l" in worst.instrument


def _commissioning_with_probes(probes: list, notes: list):
    """A Commissioning on the fake rig whose probes return `probes` in turn (t_on 1.0 s)."""
    from drivers.bench.fake import FakeRig
    from rig.run.acquisition import Acquisition
    from rig.run.drive import Drive
    from rig.run.probe import Commissioning
    from rig.run.probe import rig_limits

    rig = FakeRig()
    lim = rig_limits(rig)
    drive = Drive(rig, lim, lambda trip: trip)
    acq = Acquisition(rig.channels, lambda c: None)
    c = Commissioning(
        rig, drive, acq, lim, 1.9e-4, "", lambda: 0, 0.0, lambda: None, note=notes.append
    )
    given = iter(probes)
    c._drive_probe = lambda f, vpp, off: (1.0, next(given))  # type: ignore[method-assign]
    return c


def _probe_samples(t: np.ndarray) -> dict:
    return {ch: (t, np.zeros(t.size)) for ch in ("x_L", "v_L", "p_h", "i_coil")}


def test_a_probe_whose_samples_came_in_one_burst_is_not_judged_and_said():
    from rig.run.probe import JUDGE_S, PROBE_S

    full = _probe_samples(np.arange(1.0, 1.0 + PROBE_S, 1e-3))
    burst = _probe_samples(1.0 + PROBE_S - JUDGE_S + 0.2 + 6e-6 * np.arange(80))
    for probe, said in ((full, 0), (burst, 1)):
        notes: list[str] = []
        c = _commissioning_with_probes([probe], notes)
        t_on, got = c._judged_probe(200.0, 1.0, 0.5)
        assert got is probe and t_on == 1.0 and len(notes) == said, notes
    assert "not judged: x_L's samples covered 1 % of its 0.3 s window" in notes[0]
    assert "short of CPU for the rig" in notes[0]
    t1 = 1.0 + PROBE_S
    pr = Probe(burst, {}, {}, t1 - JUDGE_S, t1, 200.0, 1.9e-4)
    assert probe_checks(pr, cm.Tolerances()) == []  # no verdict on the sensors
