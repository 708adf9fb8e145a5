"""One import path per name (issue 30): a name of drivers/ is imported from the module that defines
it, never through another module that merely imports it, and a drivers module's `__all__` lists
only its own names. Read from the sources (ast), nothing imported."""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

from tests import ci_script

#: every statement of a tree, nested ones too, never an expression (.ci/reexports.py's walk:
#: imports, defs and assignments are statements; ast.walk's expressions were most of this
#: module's 1.8 CPU s)
statements = ci_script.load("reexports").statements

REPO = Path(__file__).resolve().parents[2]
IMPORTERS = ("drivers", "rig", "model", "tests", "benchmarks")


def _targets(node: ast.stmt) -> set[str]:
    """The names a top-level statement binds (assignments, defs, classes; inside if/try too)."""
    found: set[str] = set()
    for n in statements(ast.Module(body=[node], type_ignores=[])):
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            found.add(n.name)
        elif isinstance(n, ast.Assign | ast.AnnAssign | ast.AugAssign):
            targets = n.targets if isinstance(n, ast.Assign) else [n.target]
            for t in targets:
                found.update(x.id for x in ast.walk(t) if isinstance(x, ast.Name))
    return found


@cache
def defined_in(module: str) -> frozenset[str] | None:
    """The names a drivers module defines itself, or None for a package or a non-module."""
    path = REPO / (module.replace(".", "/") + ".py")
    if not path.is_file():
        return None
    tree = ast.parse(path.read_text(encoding="utf-8"))
    own: set[str] = set()
    for node in tree.body:
        if not isinstance(node, ast.Import | ast.ImportFrom):
            own |= _targets(node)
    return frozenset(own)


def _sources() -> list[Path]:
    return sorted(
        p for room in IMPORTERS for p in (REPO / room).rglob("*.py") if "__pycache__" not in p.parts
    )


#: a source that imports from a drivers module has this (ast.parse of the other half of the 400
#: files was half of the test's 1.8 CPU s)
FROM_DRIVERS = re.compile(r"\bfrom[\s\\]+drivers\.")


def test_every_drivers_name_is_imported_from_its_own_module():
    through = []
    for path in _sources():
        text = path.read_text(encoding="utf-8")
        if not FROM_DRIVERS.search(text):
            continue
        for node in statements(ast.parse(text)):
            if not (
                isinstance(node, ast.ImportFrom) and (node.module or "").startswith("drivers.")
            ):
                continue
            own = defined_in(node.module or "")
            if own is None:  # a package: its own API
                continue
            through += [
                f"{path.relative_to(REPO)}:{node.lineno}: {a.name} from {node.module}"
                for a in node.names
                if a.name not in own
            ]
    assert through == []


def test_a_drivers_modules_all_lists_its_own_names_only():
    foreign = []
    for path in sorted((REPO / "drivers").rglob("*.py")):
        module = ".".join(path.relative_to(REPO).with_suffix("").parts)
        own = defined_in(module)
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
            ):
                names = [
                    e.value for e in getattr(node.value, "elts", []) if isinstance(e, ast.Constant)
                ]
                foreign += [
                    f"{module}.__all__: {n}" for n in names if own is not None and n not in own
                ]
    assert foreign == []
