"""Re-export check for CI: one import path per name (issue 30).

A name is imported from the module that defines it, never through a module (not a package) that
only imports it: `from rig.protocol.load import Step` where rig/protocol/load.py itself has `from
rig.protocol.plan import Step` is a second path to the same name, and two modules that import each
other's names make an import circle. Packages (`__init__.py`) are rooms, not re-exporters: theirs
are three lines with no names.

usage: python .ci/reexports.py [--fix] [PATH ...]      (default PATH: model drivers rig tests benchmarks)
Prints each `from M import name` whose M only imports name (and where it is defined) and exits 1
if there is any; --fix rewrites those imports to the defining module (then run `ruff check --fix`
and `ruff format` to sort and wrap them).
"""

from __future__ import annotations

import argparse
import ast
import io
import sys
import tokenize
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "drivers", "rig")


@dataclass(frozen=True)
class Module:
    name: str
    path: Path
    defined: frozenset[str]  # top-level def/class/assignment names
    imported: dict[str, tuple[str, str]]  # local name -> (module, its name there), absolute


def module_name(path: Path) -> str:
    rel = path.resolve().relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _absolute(node: ast.ImportFrom, here: str, is_package: bool) -> str | None:
    if node.level == 0:
        return node.module
    base = here.split(".") if is_package else here.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
    return ".".join(base + ([node.module] if node.module else []))


def _top_level(tree: ast.Module) -> Iterator[ast.stmt]:
    """Top-level statements, with those inside top-level if/try blocks (TYPE_CHECKING, ...)."""
    stack = list(tree.body)
    while stack:
        stmt = stack.pop(0)
        yield stmt
        if isinstance(stmt, ast.If | ast.Try):
            stack[:0] = [*stmt.body, *getattr(stmt, "orelse", []), *getattr(stmt, "finalbody", [])]
            for h in getattr(stmt, "handlers", []):
                stack[:0] = h.body


#: each file's `from ... import` statements by (its resolved path, its text): read_module
#: finds them as it parses a file, findings reads them without a second parse of it (half the
#: check's parses). Only the statements are kept, not the trees: ~400 trees alive made every
#: later parse slower (the garbage collector walks them)
_IMPORTS: dict[tuple[str, str], list[ast.ImportFrom]] = {}


def parse(path: Path) -> ast.Module:
    """A file's tree; its imports kept in _IMPORTS."""
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text, filename=str(path))
    _IMPORTS[(str(path.resolve()), text)] = [
        n for n in statements(tree) if isinstance(n, ast.ImportFrom)
    ]
    return tree


def imports_of(path: Path) -> list[ast.ImportFrom]:
    """The `from ... import` statements of a file (parsed only if parse has not seen this text:
    a file --fix rewrote is parsed again)."""
    key = (str(path.resolve()), path.read_text(encoding="utf-8"))
    if key not in _IMPORTS:
        parse(path)
    return _IMPORTS[key]


#: the fields of a statement (or of an except handler, a match case) that hold statements
_BODIES = ("body", "orelse", "finalbody", "handlers", "cases")


def statements(tree: ast.Module) -> Iterator[ast.AST]:
    """Every statement of the tree, nested ones included (with the except handlers and match
    cases that hold some), never an expression: an import is a statement, and the expressions
    were most of ast.walk's nodes (most of the check's time: the imports' order is this walk's)."""
    stack: list[ast.AST] = list(tree.body)
    while stack:
        node = stack.pop()
        yield node
        for field in _BODIES:
            stack.extend(getattr(node, field, ()))


def read_module(path: Path) -> Module:
    tree = parse(path)
    name = module_name(path)
    is_package = path.name == "__init__.py"
    defined: set[str] = set()
    imported: dict[str, tuple[str, str]] = {}
    for stmt in _top_level(tree):
        if isinstance(stmt, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            defined.add(stmt.name)
        elif isinstance(stmt, ast.Assign):
            for t in stmt.targets:
                defined |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(stmt, ast.AnnAssign | ast.AugAssign) and isinstance(stmt.target, ast.Name):
            defined.add(stmt.target.id)
        elif isinstance(stmt, ast.ImportFrom):
            src = _absolute(stmt, name, is_package)
            if src:
                for a in stmt.names:
                    imported[a.asname or a.name] = (src, a.name)
    return Module(name, path, frozenset(defined - set(imported)), imported)


def python_files(paths: list[str]) -> Iterator[Path]:
    for p in paths:
        path = Path(p)
        yield from sorted(path.rglob("*.py")) if path.is_dir() else [path]


def resolve(modules: dict[str, Module], mod: str, name: str) -> tuple[str, str] | None:
    """Where `from mod import name` really comes from, if mod is a project module that only
    imports it (followed through chains); None when mod defines it or is not ours."""
    seen = set()
    origin = None
    while mod in modules and (mod, name) not in seen:
        seen.add((mod, name))
        m = modules[mod]
        if name in m.defined or name not in m.imported or m.path.name == "__init__.py":
            break
        mod, name = m.imported[name]
        origin = (mod, name)
    return origin


@dataclass(frozen=True)
class Finding:
    path: Path
    node: ast.ImportFrom
    alias: ast.alias
    origin: tuple[str, str]


def findings(modules: dict[str, Module], files: list[Path]) -> list[Finding]:
    out = []
    for path in files:
        here = module_name(path) if path.resolve().is_relative_to(ROOT) else ""
        for node in imports_of(path):
            src = _absolute(node, here, path.name == "__init__.py")
            if not src or src.split(".")[0] not in (*PACKAGES, "tests"):
                continue
            for a in node.names:
                origin = resolve(modules, src, a.name)
                if origin and origin[0] in modules:
                    out.append(Finding(path, node, a, origin))
    return out


def fix(path: Path, found: list[Finding]) -> None:
    """Rewrite each import statement with findings as one statement per source module (same
    indentation), the moved names imported from where they are defined."""
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    by_node: dict[int, list[Finding]] = {}
    nodes: dict[int, ast.ImportFrom] = {}
    for f in found:
        by_node.setdefault(id(f.node), []).append(f)
        nodes[id(f.node)] = f.node
    for key in sorted(nodes, key=lambda k: -nodes[k].lineno):
        node = nodes[key]
        moved = {id(f.alias): f.origin for f in by_node[key]}
        indent = lines[node.lineno - 1][: node.col_offset]
        src = "." * node.level + (node.module or "")
        groups: dict[str, list[str]] = {}
        for a in node.names:
            mod, real = moved.get(id(a), (src, a.name))
            local = a.asname or a.name
            groups.setdefault(mod, []).append(real if real == local else f"{real} as {local}")
        comment = _comment(lines[node.lineno - 1])
        new = [f"{indent}from {m} import {', '.join(ns)}{comment}\n" for m, ns in groups.items()]
        lines[node.lineno - 1 : node.end_lineno] = new
    path.write_text("".join(lines), encoding="utf-8")


def _comment(line: str) -> str:
    """The trailing comment of an import's first line ("  # noqa: ..."), kept on each rewrite."""
    tokens = tokenize.generate_tokens(io.StringIO(line).readline)
    try:
        for tok in tokens:
            if tok.type == tokenize.COMMENT:
                return "  " + tok.string
    except tokenize.TokenError:  # the first line of a parenthesised import
        pass
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fix", action="store_true")
    ap.add_argument("paths", nargs="*", default=[*PACKAGES, "tests", "benchmarks"])
    a = ap.parse_args(argv)
    everything = list(python_files([str(ROOT / p) for p in (*PACKAGES, "tests")]))
    modules = {m.name: m for m in map(read_module, everything)}
    files = list(python_files(a.paths))
    found = findings(modules, files)
    for f in found:
        print(
            f"{f.path}:{f.node.lineno}: {f.alias.name} from {f.node.module or '.'}: "
            f"defined in {f.origin[0]}"
        )
    if a.fix:
        for path in {f.path for f in found}:
            fix(path, [f for f in found if f.path == path])
    print(f"{len(found)} re-exported name(s)", file=sys.stderr)
    return 1 if found and not a.fix else 0


if __name__ == "__main__":
    sys.exit(main())
