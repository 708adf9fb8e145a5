"""Appending samples to a session, for the writer: a channel's block checked against the plan
(its step, kind, name and units), its rows to its step's table (whole rows only:
`rig.session.tables._Table`), and its valid samples of the measurement counted in the step's
statistics for /summary.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rig.session.derived import Witness
from rig.session.flushing import Flushing
from rig.session.tables import _Chan, _Stats, as_samples

__all__ = ["Appending"]


class Appending(Flushing):
    """The SessionWriter's sample path (a base of rig.session.writer.SessionWriter, whose
    __init__ sets the parts declared here)."""

    kinds: dict[str, dict[str, str]]
    n_steps: int
    _chans: dict[tuple[int, str, str], _Chan]
    _chans_of: dict[int, list[_Chan]]  # by step, its "channels" kind only
    _measure_from: dict[int, float]
    _stats: dict[int, dict[str, _Stats]]
    _witness: Witness  # what a residual is checked against (rig.session.derived)

    def _check_step(self, i: int) -> None:
        if not (0 <= i < self.n_steps):
            raise IndexError(f"step {i} is not in the plan (0..{self.n_steps - 1})")

    def _check_running(self, i: int) -> None:
        """Step i is in the plan and has not ended."""
        self._check_step(i)
        if i in self._step_ended:
            raise ValueError(f"step {i} has already ended")

    def write_block(
        self,
        step: int,
        kind: str,
        channel: str,
        t: Any,
        value: Any,
        valid: Any = None,
        units: str | None = None,
    ) -> None:
        """Append samples of one channel to a step. kind: 'channels' | 'model' | 'residual'.
        t: rig-clock seconds; value: SI units; valid: bool mask (default all valid)."""
        t, v, ok = as_samples(channel, t, value, valid)
        with self._lock:
            self._check_open()
            try:
                ch = self._chans[(step, kind, channel)]
            except KeyError:
                self._check_running(step)  # (an ended step's channels are let go)
                if kind not in self.kinds:
                    raise ValueError(
                        f"kind {kind!r} was not declared (declared: {list(self.kinds)})"
                    ) from None
                raise ValueError(
                    f"{kind} channel {channel!r} was not declared (declared: "
                    f"{list(self.kinds[kind])})"
                ) from None
            if units is not None and units != ch.units:
                raise ValueError(
                    f"{channel}: units {units!r}, but the channel was declared in {ch.units!r}"
                )
            self._check_running(step)
            m = t.size
            if m:
                if kind == "residual":  # DERIVED where it is measured - model (derived.py)
                    v, ok = self._witness.split(step, channel, t, v, ok)
                else:
                    self._witness.keep(step, kind, channel, t, v, ok)
                self._append(ch, t, v, ok)
                self._written.add(step)
                self._samples += m
                self._dirty = True
                if kind == "channels":
                    self._stat(step, channel, t, v, ok)
            self._maybe_flush()

    def _append(self, ch: _Chan, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        """Append to a channel (`_Table.take`); the rows every channel has go to the file."""
        tb = ch.table
        lowest = tb.take(ch, t, v, ok)
        if lowest > tb.done:  # rows every channel has: to the file, once
            self._put_rows(tb, lowest)
            tb.trim(lowest)

    def write(self, step: int, block: Any, kind: str = "channels") -> None:
        """Append a block (anything with channel, t_s, value, valid, units: drivers.core.blocks.Block)."""
        self.write_block(
            step,
            kind,
            block.channel,
            block.t_s,
            block.value,
            block.valid,
            getattr(block, "units", None),
        )

    def _stat(self, step: int, channel: str, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        sel = ok.astype(bool) & np.isfinite(v)
        t0 = self._measure_from.get(step)
        if t0 is not None:
            sel &= t >= t0
        if not sel.any():
            return
        self._stats.setdefault(step, {}).setdefault(channel, _Stats()).add(v[sel])
