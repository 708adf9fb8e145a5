"""Size check for CI: no module over 500 lines, no function over 60 lines (issue 14).

A function is measured from its `def` line to its last line, nested functions included (so a click
command's option decorators do not count, its inner helpers do). Numba kernels are written as one
long loop on purpose and are exempt, by path, in EXEMPT.

drivers/ is checked too (issue 30), modules at 500 lines, functions at 80 (.ci/run): eleven functions
there are between 60 and 80 lines, most of them constructors taking an instrument's whole
configuration one keyword or check a line (CanMaster, SimFlowMeter, TemposonicsE) and the per-frame
paths (CanHub._carry, the master's TPDO callback) where each call costs on every frame; splitting
them to 60 is a pass of its own, not part of the move that brought drivers/ under the check.

usage: python .ci/sizes.py [--max-module N] [--max-function M] [PATH ...]   (default PATH: rig)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-module", type=int, default=500)
    parser.add_argument("--max-function", type=int, default=60)
    parser.add_argument("paths", nargs="*", default=["rig"])
    args = parser.parse_args(argv)
    findings = [
        line
        for path in python_files(args.paths)
        for line in oversize(path, args.max_module, args.max_function)
    ]
    for line in findings:
        print(line)
    print(f"{len(findings)} over")
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
