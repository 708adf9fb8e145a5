"""The report's provenance says which clock a simulated run ran on: a default (paced) run is not
labelled "fast" (a newcomer's report said "(simulated, fast)" of a paced run)."""

from __future__ import annotations

import dataclasses

import pytest

from drivers.bench.fake import FakeRig
from drivers.core.clock import VirtualClock, WallClock
from rig.offline.report_data import Provenance
from rig.offline.report_html import _clock_label, _provenance_html
from rig.run.records import clock_name


def _prov(**kw) -> Provenance:
    base = {f.name: None for f in dataclasses.fields(Provenance)}
    base.update(
        path="x.h5",
        protocol="smoke",
        description="",
        status="completed",
        reason="",
        started_utc="2026-12-24T00:00:00Z",
        ended_utc="",
        duration_s=1.0,
        n_steps=1,
        steps_completed=1,
        package_version="0",
        git_commit="",
        host="h",
        rig="simulated MEHA rig",
        simulated=True,
        files={},
        stopped_at=None,
        events=[],
    )
    base.update(kw)
    return Provenance(**base)


@pytest.mark.parametrize(
    "clock, fast, label",
    [
        ("paced", True, "paced clock"),
        ("fast", True, "--fast clock"),
        ("wall", False, "wall clock"),
        (None, True, "virtual clock"),  # a session written before the `clock` attribute
        (None, False, "wall clock"),
    ],
)
def test_the_report_names_the_clock(clock, fast, label):
    pv = _prov(clock=clock, fast=fast)
    assert _clock_label(pv) == label
    html = _provenance_html(pv)
    assert f"(simulated, {label})" in html and "fast)" not in html.replace("--fast clock)", "")


def test_the_session_records_which_clock():
    rig = FakeRig()
    rig.clock = VirtualClock(paced=True)
    assert clock_name(rig) == "paced"
    rig.clock = VirtualClock()
    assert clock_name(rig) == "fast"
    rig.clock = WallClock()
    assert clock_name(rig) == "wall"


def test_the_step_table_gives_u_e_n_and_the_budgets_top_contributors():
    """Issue 28: each measured flow with its U, the live twin's E_n, the U's largest shares."""
    from rig.offline.report_html import _contributors, _pm

    m = {"flow_lpm": 0.7925, "flow_lpm_U": 0.0048, "flow_En": -0.06}
    assert _pm(m, "flow_lpm") == " ± 0.0048"
    assert _pm({"flow_lpm_U": float("nan")}, "flow_lpm") == ""  # a session without U
    # 0.5 % area bound (rectangular) on 0.7925 L/min: u 0.00229 of u = 0.0024, 91 % of u^2
    assert _contributors(m) == "effective area 91 %, x_L and cycle scatter 9 %"
    assert _contributors({}) == "n/a"


@pytest.mark.parametrize(
    "criterion, words",
    [
        ("en", "on E_n: |E_n| ≤ 1 agrees"),
        ("band", "on the flow band (residuals.verdict.flow_error_pct)"),
        (None, "the session does not record it"),  # a session before the choice (issue 28)
    ],
)
def test_the_report_says_which_criterion_judged_the_twins_verdict(criterion, words):
    html = _provenance_html(_prov(model_criterion=criterion))
    assert "the twin&#x27;s verdict" in html or "the twin's verdict" in html
    assert words in html
