"""The report's figures rendered side by side: the HTML is written with a placeholder for each
figure (`FigureBatch.add`), then every figure is drawn — on forked worker processes, one figure
each, when there are several figures and cores, else here — and put in its place
(`FigureBatch.fill`). A figure is a pure function of the report's data to a base64 PNG
(rig/offline/report_figures.py), so where it is drawn cannot change it.

The workers are forked after the calls are listed, so they inherit the calls (nothing is
pickled but the PNGs coming back). Where fork is not available they are drawn here.
"""

from __future__ import annotations

import multiprocessing
import os
import secrets
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

FigureCall = tuple[Callable[..., str], tuple[Any, ...], dict[str, Any]]

#: the calls of the batch being drawn, for the forked workers (set just before they fork)
_CALLS: Sequence[FigureCall] = ()


def _draw(k: int) -> str:
    fn, args, kwargs = _CALLS[k]
    return fn(*args, **kwargs)


def _warm() -> None:
    """matplotlib imported (and its font cache read) once, before the workers fork."""
    from rig.offline.report_figures import _plt

    _plt()


def render_all(calls: Sequence[FigureCall], workers: int | None = None) -> list[str]:
    """Every call's figure, in order: on up to `workers` forked processes (default: the cores;
    1: here)."""
    global _CALLS
    n = min(len(calls), workers or os.cpu_count() or 1)
    if n <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return [fn(*a, **kw) for fn, a, kw in calls]
    _warm()
    _CALLS = calls
    try:
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
            return list(pool.map(_draw, range(len(calls))))
    finally:
        _CALLS = ()


@dataclass
class FigureBatch:
    """Figures asked for while the HTML is written, drawn together by `fill`."""

    workers: int | None = None
    calls: list[FigureCall] = field(default_factory=list)
    nonce: str = field(default_factory=lambda: secrets.token_hex(8))  # no text can look like one

    def add(self, fn: Callable[..., str], *args: Any, **kwargs: Any) -> str:
        """A placeholder for fn(*args, **kwargs) (a base64 PNG), replaced by `fill`."""
        self.calls.append((fn, args, kwargs))
        return self._token(len(self.calls) - 1)

    def _token(self, k: int) -> str:
        return f"@@figure-{self.nonce}-{k}@@"

    def fill(self, page: str) -> str:
        """The page with every placeholder replaced by its figure."""
        pngs = render_all(self.calls, self.workers)
        for k, png in enumerate(pngs):
            page = page.replace(self._token(k), png, 1)
        return page
