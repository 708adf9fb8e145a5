"""The model's compile: one signature per kernel, the cached/uncached query, a cache that survives
a process exiting right after compiling, a cache that follows its sources, and compiled code that
computes what its Python source does.

Cold compiles run in subprocesses on a copy of the model package with its own NUMBA_CACHE_DIR, so
they neither use nor disturb the cache of the tree under test (two compiles, ~12 s each quiet:
one cold, shared by the two cache tests, and one after a source changed).
"""

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import model
from model import Conditions, Model, SampledDrive, SineDrive, load_params
from model import kernel as kn
from model.simulate import _SCALE

MODEL_DIR = Path(model.__file__).parent
JIT_ON = model.compile_status().jit_enabled

# prints one JSON line: the query before anything is loaded, what warm_up did, the flow; then
# leaves at once (os._exit: no interpreter shutdown, no atexit; whatever is not on disk is lost)
PROBE = r"""
import json, os, sys
import model
from model import kernel as kn
st = model.compile_status()
before = {"ready": model.is_compiled(), "functions": st.functions,
          "integrate_loaded": len(kn.integrate.signatures)}
w = model.warm_up() if sys.argv[1] == "warm" else None
out = {"before": before, "sources": w.sources if w else None}
if w:
    out["flow_lpm"] = model.Model(model.load_params()).operating_point(model.Conditions()).flow_lpm
print(json.dumps(out), flush=True)
os._exit(0)
"""


def _copy_model(dst: Path) -> Path:
    shutil.copytree(MODEL_DIR, dst / "model", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _probe(root: Path, cache: Path, what: str = "warm") -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), NUMBA_CACHE_DIR=str(cache))
    env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run(
        [sys.executable, "-c", PROBE, what],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        cwd=root,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@dataclass(frozen=True)
class Compiled:
    """A copy of the model package, its own cache, and what three processes said of it: the first
    compiled it cold and left at once, the second asked, the third warmed up from that cache."""

    root: Path
    cache: Path
    first: dict
    second: dict
    third: dict


@pytest.fixture(scope="module")
def compiled(tmp_path_factory) -> Compiled:
    """The one cold compile the two tests below share (each took one of its own: ~12 s quiet,
    40-80 s in CI at load), all three processes run before either test looks: the second test
    then edits this copy's sources, so the order they run in does not matter."""
    root = _copy_model(tmp_path_factory.mktemp("compiled"))
    cache = root / "cache"
    first = _probe(root, cache)
    second = _probe(root, cache, "query")
    return Compiled(root, cache, first, second, _probe(root, cache))


@pytest.mark.skipif(not JIT_ON, reason="NUMBA_DISABLE_JIT: nothing is compiled")
def test_cache_written_by_a_process_that_exits_at_once_and_found_by_the_next(compiled):
    first, second, third = compiled.first, compiled.second, compiled.third
    assert first["before"]["ready"] is False
    assert set(first["before"]["functions"].values()) == {"missing"}
    assert first["sources"]["integrate"] == "compiled"
    assert first["sources"]["rhs"] == "compiled"
    # the second process: the query says cached, and has loaded nothing to say so
    assert second["before"]["ready"] is True
    assert set(second["before"]["functions"].values()) == {"cache"}
    assert second["before"]["integrate_loaded"] == 0
    assert set(third["sources"].values()) == {"cache"}  # nothing compiled again
    assert third["flow_lpm"] == first["flow_lpm"]  # the same code: bit for bit


@pytest.mark.skipif(not JIT_ON, reason="NUMBA_DISABLE_JIT: nothing is compiled")
def test_cache_is_compiled_again_when_a_stage_source_changes_and_the_cli_says_so(compiled):
    root, cache, first = compiled.root, compiled.cache, compiled.first
    assert set(compiled.third["sources"].values()) == {"cache"}  # (the cache as first wrote it)
    hyd = root / "model" / "hydraulic.py"
    text = hyd.read_text()
    old = "return c_d * A * dp * math.sqrt("
    assert text.count(old) == 1
    hyd.write_text(text.replace(old, "return 0.5 * c_d * A * dp * math.sqrt("))
    # the integrator's own file (kernel.py) is unchanged: numba alone would load its old code
    query = _probe(root, cache, "query")
    assert query["before"]["ready"] is False
    assert query["before"]["functions"]["integrate"] == "stale"
    # the user's command says it compiles, on stderr, before it does; its JSON stays clean
    again = _cli_point(root, cache)
    assert "compiling the model (first run on this machine" in again.stderr
    assert "model compiled in" in again.stderr
    flow = json.loads(again.stdout)["flow_lpm"]
    # half the valves' orifice area passes visibly less flow (it was 1.27 L/min, became 1.07)
    assert flow < 0.95 * first["flow_lpm"]
    assert _probe(root, cache, "query")["before"]["ready"] is True
    quiet = _cli_point(root, cache)
    assert "compiling" not in quiet.stderr
    assert json.loads(quiet.stdout)["flow_lpm"] == flow


def _cli_point(root: Path, cache: Path) -> subprocess.CompletedProcess:
    """`rig model point --json` with the copied model package (rig itself from this tree)."""
    env = dict(
        os.environ,
        NUMBA_CACHE_DIR=str(cache),
        PYTHONPATH=os.pathsep.join([str(root), str(MODEL_DIR.parent)]),
    )
    env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run(
        [sys.executable, "-m", "rig", "model", "point", "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        cwd=root,
    )
    assert out.returncode == 0, out.stderr
    return out


@pytest.mark.skipif(not JIT_ON, reason="NUMBA_DISABLE_JIT: nothing is compiled")
def test_each_kernel_is_compiled_for_its_one_signature_whatever_the_drive():
    m = Model(load_params())
    t = np.linspace(0.0, 0.004, 81)
    for drive in (
        SineDrive(200.0, 5.0, 2.5, 0.3),
        SampledDrive(t, 3 + 3 * np.sin(1e3 * t)),
        SampledDrive(t, 2 + 2 * np.sin(1e3 * t), "current"),
    ):
        s = m.start(Conditions(load_kg=2), drive)
        s, _ = m.advance(s, 0.002)
        s, _ = m.advance(s, 0.004, t_out=np.array([0.003, 0.004, 0.01]))  # one outside
    Model(load_params(), ablate=("inertance", "eddy")).simulate(Conditions(), 0.002)
    for e in kn.ENTRIES:  # (the stage functions' own tests call them with other types)
        assert e.function.signatures == [e.signature], e.name
    assert model.is_compiled()
    # an exclusive kernel refuses a type it would otherwise have compiled a second time for
    y = np.zeros(kn.N_STATES)
    with pytest.raises(TypeError):
        kn.integrate(
            y.astype(np.float32),
            0.0,
            1e-4,
            np.zeros(1),
            np.zeros((1, kn.N_STATES)),
            np.zeros(kn.N_P),
            kn.F_ALL,
            0,
            np.zeros(4),
            np.empty(0),
            np.empty(0),
            1e-3,
            _SCALE,
            1e-7,
            100,
        )


RUN_BOTH = r"""
import sys, numpy as np
from model import Conditions, Model, SampledDrive, load_params
p = load_params()
t = np.linspace(0.0, 0.002, 41)
runs = [Model(p).simulate(Conditions(load_kg=5), 0.002),
        Model(p).simulate(Conditions(), 0.002,
                          drive=SampledDrive(t, 2 + 2 * np.sin(2 * np.pi * 225 * t), "current")),
        Model(p, ablate=("inertance",)).simulate(Conditions(), 0.002)]
np.savez(sys.argv[1], *[r.states for r in runs],
         *[np.column_stack([r[k] for k in sorted(r.signals)]) for r in runs])
"""


@pytest.mark.skipif(not JIT_ON, reason="NUMBA_DISABLE_JIT: nothing is compiled")
def test_compiled_kernel_computes_what_its_python_source_does(tmp_path):
    # the same source as plain Python (NUMBA_DISABLE_JIT=1) and compiled (this tree's cache):
    # whatever the compile does (calls instead of inlining, the signatures) must not change a
    # number beyond rounding. Sine, sampled current and the no-inertance path, 2 ms each
    # (~130-160 steps, all four RK stages and the observer).
    files = {}
    for name, off in (("py", "1"), ("jit", "0")):
        env = dict(os.environ, PYTHONPATH=str(MODEL_DIR.parent), NUMBA_DISABLE_JIT=off)
        f = tmp_path / f"{name}.npz"
        out = subprocess.run(
            [sys.executable, "-c", RUN_BOTH, str(f)],
            env=env,
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert out.returncode == 0, out.stderr
        files[name] = np.load(f)
    py, jit = files["py"], files["jit"]
    assert py.files == jit.files
    for k in py.files:
        a, b = jit[k], py[k]
        scale = _SCALE if a.shape[1] == kn.N_STATES else np.nanmax(np.abs(b), axis=0)
        # 1e-9 of each quantity's scale: libm and compiled transcendental functions may differ
        # by an ulp (1e-16) per evaluation; over ~600 right-hand sides of a stable system that
        # stays far below 1e-12. A change of the physics or the integrator moves states by 1e-6
        # or more.
        assert np.all(np.isnan(a) == np.isnan(b)), k
        ok = ~np.isnan(b)
        err = np.abs(a - b) / (np.abs(b) + scale + 1e-300)  # (a signal that is all zero)
        assert np.max(err[ok]) <= 1e-9, k
