"""Time stamps stored as ticks of their clock's period and a rest (layout 5, docs/sessions.md
"Time stamps").

A table's stamps are float64 rig-clock seconds; on the virtual clock (`--fast`) every one is a
SYNC slot `t0 + k x T` (drivers/canopen/sync.py), which as float64 seconds deflates to ~1.4
bytes a row (a sweep_200Hz run, measured). So a table stores each stamp as two columns,
`time:tick` (int64: the stamp over its clock's period, rounded; it moves by one a row and
deflates to almost nothing) and `time:rest` (float64: the stamp minus tick x period, in float64:
one to three values on that grid), ~0.5 bytes a row together. The period is the root attribute
`time_tick_s` (JSON: table -> seconds). A block of stamps off a grid (a real bus's receive times:
a jitter in every rest, which deflates worse than the stamps themselves) keeps its stamps whole
in `time:rest` with tick 0, as layout 4 stored them; so would any stamp whose
`tick x period + rest`, in float64, were not the stamp bit for bit. The writer checks each,
as a guard: for a finite stamp tick x period is within a factor 2 of it, so the subtraction is
exact (Sterbenz's lemma) and so is the sum; NaN and +-inf get tick 0. The reader takes tick 0
as "the rest is the stamp". `decode` is the one formula both sides use.
"""

from __future__ import annotations

import json
from typing import Mapping

import numpy as np

#: the fields of a table's stamps (layout 5); layouts 3-4 have one float64 field `time`
TICK = "time:tick"
REST = "time:rest"
#: the root attribute: table name -> its clock's period (s), JSON
TICKS_ATTR = "time_tick_s"
#: a block's stamps are on a grid if their rests take at most this many values (or an eighth
#: of the block's: the virtual clock's t0 + k x T rounds to 1-3 rests, measured)
GRID_RESTS = 4
#: ticks beyond this are not taken (float64 holds integers exactly up to 2^53)
_LIMIT = float(2**52)


def decode(ticks: np.ndarray, rest: np.ndarray, tick_s: float) -> np.ndarray:
    """The stamps (float64 s): tick x tick_s + rest, or the rest itself where the tick is 0."""
    t = ticks.astype(np.float64) * tick_s + rest
    return np.where(ticks == 0, rest, t)


def encode(t: np.ndarray, tick_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (float64) as (ticks int64, rests float64) that `decode` gives back bit for bit:
    each stamp's nearest tick and what is left where the block's stamps are on a grid (their
    rests take a few values: the virtual clock's t0 + k x T), else tick 0 and the stamp itself
    (a receive time's jitter makes every rest a different value, which deflates worse than the
    stamps: ~4.6-4.8 bytes a row against 4.4, measured on a 30-us jitter), and so wherever the
    decoded stamp would not be the stamp bit for bit (a guard: see the module's docstring)."""
    t = np.asarray(t, np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        k = np.rint(t / tick_s)
        fits = np.isfinite(k) & (np.abs(k) <= _LIMIT)
        ki = np.where(fits, k, 0.0).astype(np.int64)
        rest = t - ki.astype(np.float64) * tick_s
    same = decode(ki, rest, tick_s).view(np.int64) == t.view(np.int64)
    if np.unique(rest[same]).size > max(GRID_RESTS, t.size // 8):
        same[:] = False  # not a grid: the stamps whole
    if same.all():
        return ki, rest
    return np.where(same, ki, 0), np.where(same, rest, t)


def ticks_text(ticks: Mapping[str, float]) -> str:
    """The root attribute: table -> period (JSON: floats round-trip exactly)."""
    return json.dumps(dict(ticks))


def ticks_of(attr: object) -> dict[str, float]:
    """The attribute back: table -> period (s)."""
    text = attr.decode() if isinstance(attr, bytes) else str(attr)
    return {k: float(v) for k, v in json.loads(text).items()}


def is_time_field(name: str) -> bool:
    """A field of a table's stamps (`time`, layouts 3-4; `time:tick`, `time:rest`, layout 5)."""
    return name in ("time", TICK, REST)


def time_fields(names: tuple[str, ...]) -> list[str]:
    """The fields a table's stamps are read from."""
    return [TICK, REST] if TICK in names else ["time"]
