"""The runner's listener seam (rig/run/listener.py): the live twin (rig.live.residuals.Live)
conforms to RunListener, and rig.run does not import rig.live."""

from __future__ import annotations

import ast
import inspect
import textwrap
from pathlib import Path

import pytest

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
