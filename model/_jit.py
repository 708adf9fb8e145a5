"""The one place that decides how the model's physics is compiled.

Every physics function is a small numba `njit` function, compiled once and cached on disk
(`cache=True`), so the CLI starts fast. With NUMBA_DISABLE_JIT=1 the same functions run as plain
Python (used by the scipy baseline in benchmarks/model_speed.py).

`jit_inline` is for the right-hand side: inlined at numba IR level into the integrator, so that the
arrays it takes are not reference-counted (atomic increments) on each of its ~10^6 calls per
simulated second — measured at 39 % of the run time before inlining.
"""
from numba import njit

#: decorator for every physics function and the kernel
jit = njit(cache=True, nogil=True)
jit_inline = njit(cache=True, nogil=True, inline="always")
