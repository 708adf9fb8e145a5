"""cli: the `rig` command, one module per command group (`app` wires them).
May import every room of rig; nothing below imports cli. Errors become one-line messages here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rig.cli.errors import RigUsageError

if TYPE_CHECKING:
    from rig.cli.app import main

__all__ = ["main", "RigUsageError"]


def __getattr__(name: str) -> object:
    """`main` (the `rig` group) is imported on first use, not with the package: so that
    `python -m rig.cli.run` runs that module as __main__ without a second copy of it imported
    already by the group's wiring."""
    if name == "main":
        from rig.cli.app import main

        return main
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
