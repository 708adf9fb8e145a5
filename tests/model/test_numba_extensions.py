"""model._jit.skip_numba_extensions: with RIG_NUMBA_EXTENSIONS=off (the `rig` command sets it for
itself and its children) numba loads no third-party extension before the model's first compile
or cache load, in a fresh interpreter each (the point is what a process imports)."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

WARM = (
    "import sys\n"
    "import model.simulate as s\n"
    "from model import Conditions, Model, load_params\n"
    "s._ensure_warm()\n"
    "r = Model(load_params()).operating_point(Conditions(frequency_hz=200.0), 0.02, 0.01)\n"
    "print(sorted(m for m in ('awkward', 'sparse') if m in sys.modules), repr(r.flow_lpm))\n"
)


def _extensions() -> list[str]:
    """The `numba_extensions` entry points installed here (their modules' top packages)."""
    eps = importlib.metadata.entry_points(group="numba_extensions", name="init")
    return sorted({e.value.split(":")[0].split(".")[0] for e in eps})


def _run(code: str, value: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "RIG_NUMBA_EXTENSIONS"}
    if value is not None:
        env["RIG_NUMBA_EXTENSIONS"] = value
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_off_loads_no_extension_and_the_model_computes_the_same():
    exts = [e for e in _extensions() if e in ("awkward", "sparse")]
    if not exts:
        pytest.skip("no numba extension installed here (awkward, sparse): nothing to skip")
    on, off = _run(WARM, None), _run(WARM, "off")
    # without the variable numba loads them (the cost is real: if numba stops, this fails)
    assert on.split("]")[0] + "]" == repr(exts)
    assert off.split("]")[0] + "]" == "[]"
    assert on.split("] ")[1] == off.split("] ")[1]  # the same flow, to the last digit


def test_the_rig_command_sets_it_and_keeps_a_value_given(monkeypatch):
    from model._jit import EXTENSIONS_ENV
    from rig.cli import app

    assert app.NUMBA_EXTENSIONS_ENV == EXTENSIONS_ENV  # one name, spelt twice (app: no numba)
    for given, want in ((None, "off"), ("on", "on")):
        if given is None:
            monkeypatch.delenv(EXTENSIONS_ENV, raising=False)
        else:
            monkeypatch.setenv(EXTENSIONS_ENV, given)
        r = CliRunner().invoke(app.main, ["protocols"])
        assert r.exit_code == 0, r.output
        assert os.environ[EXTENSIONS_ENV] == want
