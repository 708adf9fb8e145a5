"""The size check's class measure (.ci/sizes.py, issue 30): a class counted with its bases defined
in the checked files, found through the module's imports."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests import ci_script


@pytest.fixture(scope="module")
def sizes():
    return ci_script.load("sizes")


def _class(name: str, n_lines: int, bases: str = "") -> str:
    """A class of exactly n_lines lines (its `class` line, a docstring, n_lines - 2 attributes)."""
    body = "".join(f"    a{k} = {k}\n" for k in range(n_lines - 2))
    return f"class {name}{f'({bases})' if bases else ''}:\n    '''{name}.'''\n{body}"


def _package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from pkg.base import Base\n")  # a re-export
    (pkg / "sub" / "__init__.py").write_text("")
    for name, text in files.items():
        (pkg / name).write_text(text)
    return pkg


def test_a_class_over_the_limit_with_its_bases_is_caught(tmp_path, sizes):
    pkg = _package(
        tmp_path,
        {
            "base.py": _class("Base", 200) + "\n\n" + _class("Mixin", 100, "Base"),
            # a relative import, a base's base; and a diamond (Base counted once: 400, not 600)
            "sub/child.py": "from ..base import Base, Mixin\n\n\n"
            + _class("Child", 250, "Mixin")
            + "\n\n"
            + _class("Diamond", 100, "Mixin, Base"),
            "sub/other.py": "import pkg.base as b\n\n\n" + _class("Other", 301, "b.Base"),
            "again.py": "from pkg import Base as B\n\n\n"
            + _class("Again", 301, "B"),  # re-exported
        },
    )
    found = sizes.oversize_classes(sorted(pkg.rglob("*.py")), 500)
    assert sorted(line.split(": ", 1)[1] for line in found) == [
        "class Again 501 lines (with Base) > 500",
        "class Child 550 lines (with Mixin, Base) > 500",
        "class Other 501 lines (with Base) > 500",
    ], found
    assert sizes.main([str(pkg)]) == 1  # the default --max-class is 500


def test_a_family_under_the_limit_and_a_composed_class_are_not(tmp_path, sizes):
    pkg = _package(
        tmp_path,
        {
            "base.py": _class("Base", 300),
            # 300 + 200 = 500: at the limit, not over it
            "child.py": "from pkg.base import Base\n\n\n" + _class("Child", 200, "Base"),
            # the same lines composed: the part is an attribute, not a base
            "owner.py": "from pkg.base import Base\n\n\n"
            + _class("Owner", 250).replace("    a0 = 0\n", "    part = Base()\n"),
            # a base from outside the checked files (the standard library) adds nothing
            "errors.py": _class("Failure", 490, "RuntimeError"),
        },
    )
    assert sizes.oversize_classes(sorted(pkg.rglob("*.py")), 500) == []
    assert sizes.main(["--max-class", "500", str(pkg)]) == 0
    found = sizes.oversize_classes(sorted(pkg.rglob("*.py")), 499)
    assert [line.split(": ", 1)[1] for line in found] == ["class Child 500 lines (with Base) > 499"]
