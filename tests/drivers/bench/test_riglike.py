"""Every rig the runner can be given conforms to drivers.bench.riglike.RigLike: the real Rig and the
tests' fake, member by member and parameter by parameter (a method the runner calls cannot exist
on one side only)."""

from __future__ import annotations

import inspect

import pytest

from drivers.bench.rig import Rig
from drivers.bench.riglike import RigLike
from drivers.bench.fake import FakeRig

METHODS = [n for n, v in vars(RigLike).items() if callable(v) and not n.startswith("_")]
ATTRS = list(RigLike.__annotations__)


def _params(fn) -> list[str]:
    return [p.name for p in inspect.signature(fn).parameters.values() if p.name != "self"]


@pytest.mark.parametrize("cls", [Rig, FakeRig], ids=["Rig", "FakeRig"])
@pytest.mark.parametrize("name", METHODS)
def test_every_method_with_the_protocols_parameters(cls, name):
    assert hasattr(cls, name), f"{cls.__name__} has no {name}()"
    assert _params(getattr(cls, name)) == _params(getattr(RigLike, name)), name


def test_the_protocol_names_what_the_runner_calls():
    import pkgutil
    import re

    import rig
    from rig.run import run_ends, runner, step_results

    src = "".join(inspect.getsource(m) for m in (runner, run_ends, step_results))  # its parts too
    modules = {
        m.name for m in pkgutil.iter_modules(rig.__path__)
    }  # rig.session, rig.live.residuals, ...
    called = set(re.findall(r"\brig\.([a-z_]+)\b", src)) - modules
    missing = {n for n in called if n not in METHODS and n not in ATTRS}
    assert not missing, f"the runner uses rig members outside RigLike: {sorted(missing)}"


def test_instances_conform():
    fake = FakeRig()
    assert isinstance(fake, RigLike)
    with Rig.open(fast=True) as rig:
        assert isinstance(rig, RigLike)
        for a in ATTRS:
            assert hasattr(rig, a), a


def test_a_type_checker_agrees(tmp_path):
    """mypy on tests/drivers/bench/riglike_conformance.py: Rig and the fake are RigLike as typed (it
    found the fake's clock typed narrower than the Protocol's when it was first run)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            "--follow-imports=silent",
            "--ignore-missing-imports",
            "--cache-dir",
            str(tmp_path / "cache"),
            "tests/drivers/bench/riglike_conformance.py",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
