"""cli: the `rig` command, one module per command group (`app` wires them).
May import every room of rig; nothing below imports cli. Errors become one-line messages here.
"""
from rig.cli.app import main
from rig.cli.errors import RigUsageError

__all__ = ["main", "RigUsageError"]
