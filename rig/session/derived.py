"""Residuals stored as what they are, measured - model (layout 4, docs/sessions.md "Residuals").

The twin's residual of a channel is `measured - model` at the channel's own time stamps
(rig.live.twin: `np.where(ok, v - mv, nan)`). Stored as float32 it was the largest part of a
session (about 3.7 bytes a value after compression: noise does not compress); yet the measured
value and the model are both in the file. So the writer checks each residual sample against
the measured sample and the model it was given for that step: where the residual is exactly
(float64, bit for bit) the measured value minus the model at the same stamp, it stores validity
DERIVED (2) and 0.0 in place of the value; any other sample (no measured sample of that stamp in
the step, a model not given first, a different value, an invalid one) is stored as before. The
reader gives a DERIVED sample as the step's measured value minus the stored model: it differs
from the twin's float64 residual by the stored model's rounding (to its step, 1/128 of a count
at most, rig.session.counts.model_step, and float32's: far below every sensor's resolution),
and by the measured value's where that is stored as float32 (a channel not stored as counts).

`Witness` is the writer's side (what it was given this step), `residual_values` the reader's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: a residual's validity code: valid, and derived (measured - model), its stored value 0.0
DERIVED = 2


@dataclass
class _Series:
    """One channel's samples of one kind in one step, as given (float64), in blocks."""

    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    _joined: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        self.parts.append((t, v, ok))
        self._joined = None

    def joined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._joined is None:
            if len(self.parts) == 1:
                self._joined = self.parts[0]
            else:
                t, v, ok = (np.concatenate([p[k] for p in self.parts]) for k in range(3))
                self.parts = [(t, v, ok)]
                self._joined = (t, v, ok)
        return self._joined


def _at(s: _Series | None, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where series s has a sample at each stamp of t (exactly), its value and validity there."""
    if s is None or not s.parts:
        n = t.size
        return np.zeros(n, bool), np.full(n, np.nan), np.zeros(n, np.uint8)
    st, sv, sok = s.joined()
    idx = np.searchsorted(st, t)
    idx_c = np.minimum(idx, max(st.size - 1, 0))
    hit = (idx < st.size) & (st[idx_c] == t)
    return hit, sv[idx_c], sok[idx_c]


class Witness:
    """The writer's record of a step's measured values and model (float64, as given) for the
    channels that have a residual, kept until the step ends: what a residual is checked
    against."""

    def __init__(self, residual_channels: set[str]) -> None:
        self.channels = set(residual_channels)
        self._seen: dict[tuple[int, str, str], _Series] = {}

    def keep(
        self, step: int, kind: str, channel: str, t: np.ndarray, v: np.ndarray, ok: np.ndarray
    ) -> None:
        """A measured or model block of a channel with a residual: remembered for the step (a
        copy: the caller may reuse its arrays)."""
        if channel in self.channels and kind in ("channels", "model"):
            self._seen.setdefault((step, kind, channel), _Series()).add(
                t.copy(), v.copy(), ok.copy()
            )

    def split(
        self, step: int, channel: str, t: np.ndarray, r: np.ndarray, ok: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """A residual block as stored: (values, validity), DERIVED (value 0.0) where the residual
        is bit for bit the measured value minus the model given at that stamp."""
        hit_m, v, ok_m = _at(self._seen.get((step, "channels", channel)), t)
        hit_p, mv, ok_p = _at(self._seen.get((step, "model", channel)), t)
        with np.errstate(invalid="ignore"):
            d = v - mv
        same = hit_m & hit_p & (ok == 1) & (ok_m == 1) & (ok_p == 1)
        same &= np.isfinite(r) & (d.view(np.int64) == r.view(np.int64))
        if not same.any():
            return r, ok
        r2 = np.where(same, 0.0, r)
        ok2 = np.where(same, np.uint8(DERIVED), ok).astype(np.uint8)
        return r2, ok2

    def drop(self, step: int) -> None:
        """Step `step` has ended: nothing more is checked against it."""
        for key in [k for k in self._seen if k[0] == step]:
            del self._seen[key]


def residual_values(
    t: np.ndarray,
    stored: np.ndarray,
    code: np.ndarray,
    model: np.ndarray,
    measured: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """A residual as read: (value float64, valid bool). code: its validity bytes; model: the
    stored model at the same rows; measured: the step's measured (time, value, valid) of the
    channel. A DERIVED sample whose measured sample is missing (a crash lost it) is NaN, invalid."""
    value = stored.astype(np.float64)
    valid = (code == 1) | (code == DERIVED)
    der = code == DERIVED
    if not der.any():
        return value, valid
    s = _Series()
    if measured is not None:
        s.add(*measured)
    hit, v, _ok = _at(s, t[der])
    value[der] = np.where(hit, v - model[der].astype(np.float64), np.nan)
    valid[der] = hit
    return value, valid
