"""The import contracts (pyproject.toml [tool.importlinter]) break on the imports they forbid: a
mutant import added to a copy of the packages is caught by `lint-imports`, naming its contract."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

MUTANTS = {  # module file -> the import it must not have, and the contract that says so
    "rig/protocol/limits.py": ("import drivers.bench.fake", "through RigLike only"),
    "rig/live/twin.py": ("import drivers.canopen.master", "through RigLike only"),
    "rig/session/naming.py": ("from drivers.bench.rig import Rig", "through RigLike only"),
    "rig/offline/windows.py": ("import drivers.siggen.driver", "through RigLike only"),
    "model/units.py": ("import rig.session", "model imports neither"),
    "rig/protocol/plan.py": ("import drivers.siggen.sim", "simulators are used by"),
    "drivers/canopen/master.py": ("from model import kernel", "model's vocabulary only"),
    "drivers/bench/rigfile.py": ("import model.params", "model's vocabulary only"),
}


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("contracts")
    for pkg in ("rig", "drivers", "model"):
        shutil.copytree(REPO / pkg, d / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", d / "pyproject.toml")
    return d


def lint(d: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT), "--no-cache"],
        cwd=d,
        env={**os.environ, "PYTHONPATH": str(d)},
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_copy_keeps_every_contract(tree):
    r = lint(tree)
    assert r.returncode == 0 and " 0 broken" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("module", sorted(MUTANTS))
def test_a_mutant_import_breaks_its_contract(tree, module):
    line, contract = MUTANTS[module]
    f = tree / module
    text = f.read_text()
    try:
        f.write_text(text + f"\n{line}  # mutant\n")
        r = lint(tree)
    finally:
        f.write_text(text)
    assert r.returncode != 0, r.stdout
    broken = " ".join(r.stdout.split("Broken contracts", 1)[-1].split())  # (names wrap)
    assert contract in broken and "mutant" not in r.stderr, r.stdout
