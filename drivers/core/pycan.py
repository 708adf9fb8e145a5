"""python-can, imported without the import of its optional MF4 log format.

`import can` imports `can.io.mf4`, which imports asammdf if it is installed (it is here: the
session export's MDF4 writer, rig/offline/export). That import is 0.6 CPU-s quiet, ~1 s at
load 10: more than five times python-can and canopen together, in every process that talks CAN
(the rig's, the simulated bench's, the suite's workers), on the path of every `rig run`'s
connect, and it pulls in pandas, pyarrow, canmatrix and openpyxl. Those processes never use
python-can's MF4 reader or writer (a session is HDF5; `rig export --format mdf4` writes with
asammdf itself, in its own process), so they import python-can with asammdf held back for the
duration of that one import: python-can takes it as not installed (its own `except
ImportError`) and says so only if its MF4 format is asked for. Where asammdf is imported
already, nothing changes; asammdf itself imports as before afterwards.
"""

from __future__ import annotations

import sys
from types import ModuleType

#: the optional dependency of python-can's MF4 format
HELD_BACK = "asammdf"


def import_python_can() -> ModuleType:
    """The `can` module, imported (if not yet) without importing asammdf. Call it before any
    other import of python-can or canopen in the process (later imports find `can` done)."""
    if "can" not in sys.modules and HELD_BACK not in sys.modules:
        sys.modules[HELD_BACK] = None  # type: ignore[assignment]  # import -> ImportError
        try:
            import can
        finally:
            del sys.modules[HELD_BACK]
    import can

    return can
