"""Size check for CI: no module over 500 lines, no function over 60 lines (issue 14), no class
over 500 lines with its bases defined in the checked files (issue 30).

A function is measured from its `def` line to its last line, nested functions included (so a click
command's option decorators do not count, its inner helpers do). Numba kernels are written as one
long loop on purpose and are exempt, by path, in EXEMPT.

drivers/ is checked too (issue 30), modules and classes at 500 lines, functions at 80 (.ci/run):
eleven functions there are between 60 and 80 lines, most of them constructors taking an
instrument's whole configuration one keyword or check a line (CanMaster, SimFlowMeter,
TemposonicsE) and the per-frame paths (CanHub._carry, the master's TPDO callback) where each call
costs on every frame. Its large classes, first split into mixins, are composed of parts now (the
simulated CANopen Node, the CAN sensors, CanMaster, the Rig, the simulated generator), so the class
measure runs there too.

A class is measured from its `class` line to its last, plus each of its bases (and theirs) that
is defined in the checked files, found through the module's imports (`from a.b import C`,
`import a.b as m` ... `m.C`, relative imports, re-exports by a package's __init__).

usage: python .ci/sizes.py [--max-module N] [--max-function M] [--max-class K] [PATH ...]
(default PATH: rig)
Prints each module and function over its limit and exits 1 if there is any.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator
from pathlib import Path

#: Files whose functions are not measured: the numba kernel (one loop per integration step).
EXEMPT = frozenset({"model/kernel.py", "model/_jit.py"})


def python_files(paths: list[str]) -> Iterator[Path]:
    """Every .py file under the given files and folders, sorted within each folder."""
    for name in paths:
        path = Path(name)
        yield from sorted(path.rglob("*.py")) if path.is_dir() else [path]


def is_exempt(path: Path) -> bool:
    """True for a file in EXEMPT, whatever the folder the check was started from."""
    posix = path.resolve().as_posix()
    return any(posix.endswith("/" + rel) for rel in EXEMPT)


def oversize(path: Path, max_module: int, max_function: int) -> list[str]:
    """The findings for one file, one line each."""
    source = path.read_text(encoding="utf-8")
    found = []
    n_lines = source.count("\n")
    if n_lines > max_module:
        found.append(f"{path}: module {n_lines} lines > {max_module}")
    if is_exempt(path):
        return found
    for node in ast.walk(ast.parse(source, filename=str(path))):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            length = (node.end_lineno or node.lineno) - node.lineno + 1
            if length > max_function:
                found.append(
                    f"{path}:{node.lineno}: function {node.name} {length} lines > {max_function}"
                )
    return found


def module_name(path: Path) -> str:
    """The dotted name a file is imported by: its folders up to the first without __init__.py."""
    path = path.resolve()
    parts = [] if path.name == "__init__.py" else [path.stem]
    folder = path.parent
    while (folder / "__init__.py").exists():
        parts.insert(0, folder.name)
        folder = folder.parent
    return ".".join(parts)


class Module:
    """One checked file's classes (by name) and the names it imports (name -> (module, name);
    name None: the module itself, `import a.b as m`)."""

    def __init__(self, path: Path) -> None:
        self.path, self.name = path, module_name(path)
        self.is_package = path.name == "__init__.py"
        self.tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        self.classes = {n.name: n for n in self.tree.body if isinstance(n, ast.ClassDef)}
        self.imports: dict[str, tuple[str, str | None]] = {}
        for node in ast.walk(self.tree):
            if isinstance(node, ast.ImportFrom):
                source = self._absolute(node.module or "", node.level)
                for a in node.names:
                    self.imports[a.asname or a.name] = (source, a.name)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname:
                        self.imports[a.asname] = (a.name, None)

    def _absolute(self, module: str, level: int) -> str:
        """A relative import's module, as an absolute name."""
        if not level:
            return module
        package = self.name.split(".") if self.is_package else self.name.split(".")[:-1]
        base = package[: len(package) - (level - 1)]
        return ".".join([*base, module] if module else base)


def _class_of(
    modules: dict[str, Module],
    module: str,
    name: str,
    seen: frozenset[tuple[str, str]] = frozenset(),
) -> tuple[Module, ast.ClassDef] | None:
    """The class `name` of `module` among the checked files, through re-exports; None if it is
    not defined in them (a base from the standard library or a dependency)."""
    m = modules.get(module)
    if m is None or (module, name) in seen:
        return None
    if name in m.classes:
        return m, m.classes[name]
    if name in m.imports and m.imports[name][1] is not None:
        source, original = m.imports[name]
        return _class_of(modules, source, original or name, seen | {(module, name)})
    return None


def _base_of(
    modules: dict[str, Module], m: Module, expr: ast.expr
) -> tuple[Module, ast.ClassDef] | None:
    """A base class expression (`Name`, `module.Name`, `Generic[T]`'s `Generic`) resolved."""
    if isinstance(expr, ast.Subscript):
        return _base_of(modules, m, expr.value)
    if isinstance(expr, ast.Name):
        if expr.id in m.classes:
            return m, m.classes[expr.id]
        if expr.id in m.imports:
            source, original = m.imports[expr.id]
            return _class_of(modules, source, original) if original is not None else None
        return None
    if isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name):
        target = m.imports.get(expr.value.id)
        if target is not None:  # `import a.b as m` (m.Cls) or `from a import b` (b.Cls)
            source, original = target
            module = source if original is None else f"{source}.{original}"
            return _class_of(modules, module, expr.attr)
        return _class_of(modules, expr.value.id, expr.attr)  # `import a` (a.Cls)
    return None


def _lines(node: ast.ClassDef) -> int:
    return (node.end_lineno or node.lineno) - node.lineno + 1


def oversize_classes(paths: list[Path], max_class: int) -> list[str]:
    """Each class over `max_class` lines counted with its bases defined in these files (their
    bases too, each once): a class split into a base and a subclass that reads the base's
    attributes is still one class (issue 30)."""
    modules = {m.name: m for m in map(Module, paths)}
    found = []
    for m in modules.values():
        for cls in m.classes.values():
            family: dict[tuple[str, str], int] = {}
            todo = [(m, cls)]
            while todo:
                mod, c = todo.pop()
                if (mod.name, c.name) in family:
                    continue
                family[(mod.name, c.name)] = _lines(c)
                todo.extend(b for e in c.bases if (b := _base_of(modules, mod, e)) is not None)
            total = sum(family.values())
            if total > max_class:
                bases = ", ".join(n for (_, n) in list(family)[1:])
                with_bases = f" (with {bases})" if bases else ""
                found.append(
                    f"{m.path}:{cls.lineno}: class {cls.name} {total} lines{with_bases} > {max_class}"
                )
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-module", type=int, default=500)
    parser.add_argument("--max-function", type=int, default=60)
    parser.add_argument("--max-class", type=int, default=500, help="0: classes not measured")
    parser.add_argument("paths", nargs="*", default=["rig"])
    args = parser.parse_args(argv)
    findings = [
        line
        for path in python_files(args.paths)
        for line in oversize(path, args.max_module, args.max_function)
    ]
    if args.max_class > 0:
        findings += oversize_classes(list(python_files(args.paths)), args.max_class)
    for line in findings:
        print(line)
    print(f"{len(findings)} over")
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
