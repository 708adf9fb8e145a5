"""The re-export check (.ci/reexports.py, issue 30): a name imported through a module that only
imports it is found, and --fix imports it from where it is defined."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests import ci_script


@pytest.fixture(scope="module")
def rx():
    return ci_script.load("reexports")


def _modules(rx):
    """rig.a defines X; rig.b imports it (a re-export if anyone imports X from rig.b); rig.c
    imports it from rig.b (a chain); the package rig re-exports Y on purpose (a facade)."""
    M = rx.Module
    return {
        "rig.a": M("rig.a", Path("rig/a.py"), frozenset({"X", "Y"}), {}),
        "rig.b": M("rig.b", Path("rig/b.py"), frozenset({"Z"}), {"X": ("rig.a", "X")}),
        "rig.c": M("rig.c", Path("rig/c.py"), frozenset(), {"X": ("rig.b", "X")}),
        "rig": M("rig", Path("rig/__init__.py"), frozenset(), {"Y": ("rig.a", "Y")}),
    }


def test_a_name_through_a_module_that_only_imports_it_is_found_and_fixed(rx, tmp_path: Path):
    user = tmp_path / "user.py"
    user.write_text(
        "from rig.b import X, Z  # noqa: E402\nfrom rig.c import X as X2\nfrom rig import Y\n"
    )
    found = rx.findings(_modules(rx), [user])
    assert sorted((f.alias.name, f.origin) for f in found) == [
        ("X", ("rig.a", "X")),
        ("X", ("rig.a", "X")),  # through the chain rig.c -> rig.b -> rig.a
    ]
    rx.fix(user, found)
    assert user.read_text().splitlines() == [
        "from rig.a import X  # noqa: E402",
        "from rig.b import Z  # noqa: E402",
        "from rig.a import X as X2",
        "from rig import Y",  # a package's facade is its API: left
    ]
    assert rx.findings(_modules(rx), [user]) == []


def test_an_import_nested_in_functions_and_handlers_is_found(rx, tmp_path: Path):
    """The check reads every statement (not every node, since issue 29): an import inside a
    function, an except handler, a match case or a with block is found as one at the top."""
    user = tmp_path / "nested.py"
    user.write_text(
        "def f():\n    try:\n        pass\n    except ImportError:\n        from rig.b import X\n"
        "    match 1:\n        case 1:\n            with open('x'):\n"
        "                from rig.c import X as X2\n"
        "class C:\n    from rig.b import Z\n"
    )
    found = rx.findings(_modules(rx), [user])
    assert sorted((f.node.lineno, f.alias.name) for f in found) == [(5, "X"), (9, "X")]


def test_this_repository_has_none(rx):
    """What CI runs (.ci/run): every name of model, drivers, rig, tests, benchmarks imported
    from its own module."""
    root = ci_script.CI.parent
    assert rx.main([str(root / p) for p in ("model", "drivers", "rig", "tests", "benchmarks")]) == 0
