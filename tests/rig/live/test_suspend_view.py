"""What the live side and the terminal show of a suspension: the rerun view logs it (a WARN
entry in /steps/log, then the resume), the twin gets the hold's drive and no residual window
runs meanwhile; the status line says SUSPENDED and the keys."""

from __future__ import annotations

import io
import textwrap

from rig.live.residuals import Live
from rig.protocol import load as P
from rig.run.terminal import Terminal

PLAN = P.parse(
    textwrap.dedent("""\
    name: t
    description: a suspend view test
    limits: {max_pressure_mpa: 2.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
             min_frequency_hz: 1, max_frequency_hz: 450, max_load_kg: 16}
    defaults: {frequency_hz: 200, vpp_v: 4, accumulator_mpa: 0.4, settle_s: 0.3, measure_s: 0.5}
    sweeps:
      - axis: vpp_v
        values: [4, 6]
    """)
)


class Stream:
    def __init__(self) -> None:
        self.logged: list[tuple] = []

    def log_event(self, text, t_s=None, level="INFO", step=None):
        self.logged.append((text, t_s, level, step))

    def log_step(self, *a, **kw):
        self.logged.append(("step",))


class Twin:
    def __init__(self) -> None:
        self.steps: list = []

    def begin_step(self, inp) -> None:
        self.steps.append(inp)


def test_the_rerun_view_and_the_twin_are_told():
    live = Live(PLAN, {"p_h": "Pa"}, params=None, twin=False, stream=Stream())
    twin = live.twin = Twin()  # type: ignore[assignment]
    step = PLAN.steps[1]
    live.begin_step(step, {"frequency_hz": 200, "vpp_v": 6, "offset_v": 3, "gain": 2.0}, 1.0)
    live.begin_measure(step, 1.3, 1.8)
    assert live._win is not None
    live.run_state(
        "suspended", "p_acc = 0.9 MPa outside [0.2, 0.8] MPa", step, 1.4, (200, 0, 0), False
    )
    assert live._win is None and live._measure is None  # no residual window while held
    held = twin.steps[-1]
    assert (held.vpp_v, held.amp_enabled, held.output_on, held.t_apply_s) == (0, False, False, 1.4)
    assert held.gain == 2.0  # as the step was told
    live.run_state("resumed", "clear for 1 s", step, 2.5, None, False)
    logged = [x for x in live.stream.logged if x[0] != "step"]
    assert logged == [
        ("suspended: p_acc = 0.9 MPa outside [0.2, 0.8] MPa", 1.4, "WARN", 1),
        ("resumed: clear for 1 s", 2.5, "INFO", 1),
    ]


def test_the_status_line_says_suspended_and_the_keys(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr("sys.stderr", err)
    t = Terminal(PLAN, echo=lambda line: None, progress=True)
    t.open()
    step = PLAN.steps[0]
    t.keys(True)
    t.update(step, 0.1, 0.0)
    assert t.bar is not None and "(p: pause)" in t.bar.desc
    t.suspended("operator pause (key p)", True)
    t.update(step, 0.2, 0.0)  # shown at once, not 0.25 s later
    assert "SUSPENDED: operator pause (key p) (r: resume)" in t.bar.desc
    t.suspended(None, True)
    t.update(step, 0.3, 0.0)
    assert "SUSPENDED" not in t.bar.desc and "(p: pause)" in t.bar.desc
    t.keys(False)
    t.suspended("p_acc", False)
    t.update(step, 0.4, 0.0)
    assert t.bar.desc.endswith("SUSPENDED: p_acc")
    t.close()
