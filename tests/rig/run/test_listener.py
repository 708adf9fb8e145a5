"""The runner's listener seam (rig/run/listener.py): the live twin (rig.live.residuals.Live)
conforms to RunListener, and rig.run does not import rig.live."""

from __future__ import annotations

import ast
import inspect
import textwrap
from pathlib import Path

import pytest
from types import SimpleNamespace

from rig.run.listener import RunListener, sweep_axis

ROOT = Path(__file__).resolve().parents[3]


def _members(proto: type) -> list[str]:
    return [
        n
        for n, v in vars(proto).items()
        if not n.startswith("_") and (inspect.isfunction(v) or isinstance(v, property))
    ]


def test_live_has_every_member_the_runner_calls_with_its_parameters():
    from rig.live.residuals import Live

    for name in _members(RunListener):
        member = getattr(RunListener, name)
        assert hasattr(Live, name) or name in ("channels", "events", "windows"), name
        if inspect.isfunction(member):
            want = list(inspect.signature(member).parameters)
            got = list(inspect.signature(getattr(Live, name)).parameters)
            assert got[: len(want)] == want, (name, got, want)


def test_a_live_instance_is_a_run_listener():
    from rig.live.residuals import Live
    from rig.protocol import load as P

    plan = P.parse(
        textwrap.dedent("""\
        name: t
        description: a listener test
        operator: tester
        limits: {max_pressure_mpa: 2.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
                 min_frequency_hz: 1, max_frequency_hz: 450, max_load_kg: 16}
        defaults: {frequency_hz: 200, accumulator_mpa: 0.4, settle_s: 0.3, measure_s: 0.5}
        sweeps:
          - axis: vpp_v
            values: [4, 6]
        """)
    )
    live = Live(plan, {"p_h": "Pa", "x_L": "m"}, params=None, twin=False)
    assert isinstance(live, RunListener)
    assert sweep_axis(plan) == "vpp_v"


@pytest.mark.parametrize("path", sorted((ROOT / "rig" / "run").glob("*.py")), ids=lambda p: p.name)
def test_rig_run_imports_nothing_above_it(path):
    """rig.run may import rig.session, drivers and model; never rig.live, rig.offline, rig.cli."""
    tree = ast.parse(path.read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    bad = [
        n
        for n in names
        if n.split(".")[:2] in (["rig", "live"], ["rig", "offline"], ["rig", "cli"])
    ]
    assert not bad, f"{path.name} imports {bad}"


def test_every_rig_member_rig_run_uses_is_in_riglike():
    """What tests/drivers/bench/test_riglike.py checks of runner.py, over every module of rig/run (the
    rig's calls moved into drive, safety, prompts, records with the runner's split)."""
    import pkgutil
    import re

    import rig
    from drivers.bench.riglike import RigLike

    modules = {m.name for m in pkgutil.iter_modules(rig.__path__)}
    members = set(dir(RigLike)) | set(RigLike.__annotations__)
    for path in sorted((ROOT / "rig" / "run").glob("*.py")):
        called = set(re.findall(r"\brig\.([a-z_]+)\b", path.read_text())) - modules
        missing = {n for n in called if n not in members}
        assert not missing, f"{path.name} uses rig members outside RigLike: {sorted(missing)}"


class _Hooks:
    """Stands in for Live at the router: records each hook called with its arguments, and
    answers the drains' waits as a live twin would."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.events: list = ["warning 1"]
        self.windows: list[dict] = [{"step": 0, "t0_s": 0.0, "t1_s": 0.05}]
        self.channels = {"p_h": "Pa"}

    def __getattr__(self, name):
        def hook(*a, **k):
            self.calls.append((name, *a, *k.values()))
            return {
                "poll": [("model", 0, "poll block")],
                "take_pending": [("model", 0, "pending block")],
                "step_result": ({"flow_model_lpm": 1.5}, [("residual", 0, "result block")]),
                "result_ready": False,
                "wait_stream": True,
                "wait_ready": False,
            }.get(name)

        return hook


def test_every_document_reaches_its_hook_of_the_live_twin():
    """One document per kind, each routed to the Live hook that handles it, arguments in order
    (a kind with no case would fail here: assert_never raises)."""
    from rig.live.listening import route
    from rig.run import listener_docs as D

    step = object()
    docs_calls = [
        (D.RigAttached({"p_h": "Pa"}), ("attach", {"p_h": "Pa"})),
        (D.SessionOpened(Path("s.h5")), ("on_session", Path("s.h5"))),
        (D.StepBegan(step, {"vpp_v": 4.0}, 1.5), ("begin_step", step, {"vpp_v": 4.0}, 1.5)),
        (D.BlocksMeasured(step, ("b",)), ("measured", step, ["b"])),
        (D.MeasureBegan(step, 1.0, 2.0), ("begin_measure", step, 1.0, 2.0)),
        (D.MeasureEnded(step, 1.0, 2.0), ("end_measure", step, 1.0, 2.0)),
        (D.WindowsDiscarded(3), ("forget_windows", 3)),
        (D.SweepPoint("vpp_v", 4.0, 1.0, 1.1), ("sweep_point", "vpp_v", 4.0, 1.0, 1.1)),
        (
            D.RunStateChanged("suspended", "p_acc", step, 2.0, (200.0, 0.0, 0.0), False),
            ("run_state", "suspended", "p_acc", step, 2.0, (200.0, 0.0, 0.0), False),
        ),
    ]
    for doc, call in docs_calls:
        live = _Hooks()
        route(live, doc)  # (the stand-in, not a Live)
        assert live.calls == [call], doc
    with pytest.raises(AssertionError):
        route(_Hooks(), "not a document")


def test_a_drain_hands_each_verdict_and_window_once_and_answers_what_it_waited_for():
    from rig.live.listening import drain
    from rig.run.listener_docs import Until

    live = _Hooks()
    step = SimpleNamespace(index=0)
    d = drain(live, None)
    assert list(d.blocks) == [("model", 0, "poll block")] and d.ready and d.results is None
    assert list(d.events) == ["warning 1"] and [w["step"] for w in d.windows] == [0]
    assert d.channels == {"p_h": "Pa"}
    again = drain(live, None)
    assert not again.events and not again.windows  # handed over: not twice
    d = drain(live, Until("arrived", 0.0, step))
    assert not d.ready and list(d.blocks) == [("model", 0, "pending block")]
    d = drain(live, Until("result", 5.0, step))
    assert d.results == {"flow_model_lpm": 1.5} and list(d.blocks) == [
        ("residual", 0, "result block")
    ]
    assert ("step_result", step, 5.0) in live.calls
    assert drain(live, Until("stream", 1.0)).ready
    assert not drain(live, Until("twin", 1.0)).ready
    with pytest.raises(ValueError, match="needs a step"):
        drain(live, Until("result", 1.0))
