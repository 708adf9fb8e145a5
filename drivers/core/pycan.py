"""python-can, imported without the import of its optional MF4 log format.

`import can` imports `can.io.mf4`, which imports asammdf if it is installed (it is here: the
session export's MDF4 writer, rig/offline/export). That import is 0.6 CPU-s quiet, ~1 s at
load 10: more than five times python-can and canopen together, in every process that talks CAN
(the rig's, the simulated bench's), on the path of every `rig run`'s connect. Those processes
never use python-can's MF4 reader or writer (a session is HDF5; `rig export --format mdf4`
writes with asammdf itself, in its own process), so they import python-can with asammdf held
back for the duration of that one import: python-can takes it as not installed (its own
`except ImportError`) and says so only if its MF4 format is asked for. Where asammdf is imported
already, nothing changes; asammdf itself stays importable afterwards (the finder is gone).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from importlib.abc import MetaPathFinder
from importlib.machinery import ModuleSpec
from types import ModuleType

#: the optional dependency of python-can's MF4 format
HELD_BACK = "asammdf"


class _HoldBack(MetaPathFinder):
    """Refuses HELD_BACK and its submodules, as a missing package would be refused."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if fullname == HELD_BACK or fullname.startswith(HELD_BACK + "."):
            raise ModuleNotFoundError(f"No module named {fullname!r}", name=fullname)
        return None


def import_python_can() -> ModuleType:
    """The `can` module, imported (if not yet) without importing asammdf. Call it before any
    other import of python-can or canopen in the process (later imports find `can` done)."""
    if "can" in sys.modules:
        return sys.modules["can"]
    if HELD_BACK in sys.modules:  # imported already: python-can's format costs nothing more
        import can

        return can
    finder = _HoldBack()
    sys.meta_path.insert(0, finder)
    try:
        import can
    finally:
        sys.meta_path.remove(finder)
    return can
