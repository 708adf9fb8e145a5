"""The report's figures drawn in one place: the HTML is written with a placeholder for each
figure (`FigureBatch.add`), then every figure is drawn and put in its place (`FigureBatch.fill`).
A figure is a pure function of the report's data to a base64 PNG (rig/offline/report_figures.py).

They were drawn on forked worker processes until a `rig report` hung at load for two hours: a
worker forked from a process with other threads waited forever on a lock one of them held at the
fork, and its parent on it (two such processes found orphaned after a run of the suite beside two
CPU-bound processes); the workers had brought no measured gain (issue 29's report benchmark).
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

FigureCall = tuple[Callable[..., str], tuple[Any, ...], dict[str, Any]]


def render_all(calls: Sequence[FigureCall]) -> list[str]:
    """Every call's figure, in order."""
    return [fn(*a, **kw) for fn, a, kw in calls]


@dataclass
class FigureBatch:
    """Figures asked for while the HTML is written, drawn together by `fill`."""

    calls: list[FigureCall] = field(default_factory=list)
    nonce: str = field(default_factory=lambda: secrets.token_hex(8))  # no text can look like one

    def add(self, fn: Callable[..., str], *args: object, **kwargs: object) -> str:
        """A placeholder for fn(*args, **kwargs) (a base64 PNG), replaced by `fill`."""
        self.calls.append((fn, args, kwargs))
        return self._token(len(self.calls) - 1)

    def _token(self, k: int) -> str:
        return f"@@figure-{self.nonce}-{k}@@"

    def fill(self, page: str) -> str:
        """The page with every placeholder replaced by its figure."""
        pngs = render_all(self.calls)
        for k, png in enumerate(pngs):
            page = page.replace(self._token(k), png, 1)
        return page
