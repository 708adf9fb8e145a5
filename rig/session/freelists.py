"""HDF5's free lists, emptied: the library keeps blocks it frees on lists of its own for reuse
(by default up to 16 MB for its block lists alone, more for the others), and a writer that opens
and closes a few datasets every step of a run of hours grows with them. h5py does not expose
`H5garbage_collect`; it is called here through ctypes on the very library h5py loaded, under
h5py's lock (its HDF5 is not built thread-safe: every call into it holds that lock).

Measured (a SessionWriter alone, 2000 steps of 9 series: 5 channels at two clocks, 2 model, 2
residual; this machine, 2026-12-24): its process grew 0.98 kB a step without, 0.25 kB a step
with a collection at every step's end; one collection with nothing to free costs ~0.5 us.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os
import re
from typing import Callable

import h5py
from h5py._objects import phil  # h5py's lock around every HDF5 call

_LIBHDF5 = re.compile(r"/libhdf5(_serial)?(-[0-9a-f]+)?\.so[.0-9]*$")  # not _hl, _cpp


def _loaded_paths() -> list[str]:
    """Paths of the libhdf5 this process has mapped (Linux: /proc/self/maps), then the one
    h5py's wheel ships beside it."""
    paths: list[str] = []
    try:
        with open("/proc/self/maps") as f:
            paths = [ln.split()[-1] for ln in f if _LIBHDF5.search(ln.rstrip())]
    except OSError:
        pass
    here = os.path.dirname(h5py.__file__)
    paths += sorted(glob.glob(os.path.join(here, "..", "h5py.libs", "libhdf5-*.so*")))
    return [p for p in paths if _LIBHDF5.search(p)]


@functools.lru_cache(maxsize=1)
def _collector() -> Callable[[], int] | None:
    for path in _loaded_paths():
        try:
            fn = ctypes.CDLL(path).H5garbage_collect
        except (OSError, AttributeError):
            continue
        fn.restype = ctypes.c_int
        fn.argtypes = []
        return fn
    return None


def release_free_lists() -> bool:
    """Give HDF5's free lists back to the C heap; False when the library was not found (then
    nothing is done: the lists stay bounded by HDF5's own limits)."""
    fn = _collector()
    if fn is None:
        return False
    with phil:
        return fn() >= 0
