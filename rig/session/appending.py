"""Appending samples to a session, for the writer: a channel's block checked against the plan
(its step, kind, name and units), its rows to its step's table (whole rows only:
`rig.session.tables._Table`), and its valid samples of the measurement counted in the step's
statistics for /summary.
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import ArrayLike

from drivers.core.blocks import Block

from rig.session.derived import Witness
from rig.session.flushing import Flushing
from rig.session.tables import _Chan, _Stats, as_samples

__all__ = ["Appending"]


class Appending:
    """The SessionWriter's sample path (a part it owns, `SessionWriter._in`).

    kinds : kind -> channel -> units, as declared. n_steps : the plan's steps. chans : the
    writer's channels by (step, kind, name) (the writer lets an ended step's go). measure_from,
    stats : by step, the rig time its statistics count from and the statistics (the writer's,
    read at each step's end). step_ended : the writer's steps ended. witness : what a residual is checked against (rig.session.derived). lock :
    the writer's. disk : the file kept on disk (rows put, samples counted, flushes)."""

    def __init__(
        self,
        kinds: dict[str, dict[str, str]],
        n_steps: int,
        chans: dict[tuple[int, str, str], _Chan],
        measure_from: dict[int, float],
        stats: dict[int, dict[str, _Stats]],
        step_ended: set[int],
        witness: Witness,
        lock: threading.RLock,
        disk: Flushing,
    ) -> None:
        self.kinds, self.n_steps, self._chans = kinds, n_steps, chans
        self._measure_from, self._stats = measure_from, stats
        self._step_ended = step_ended
        self._witness, self._lock, self._disk = witness, lock, disk

    def check_step(self, i: int) -> None:
        if not (0 <= i < self.n_steps):
            raise IndexError(f"step {i} is not in the plan (0..{self.n_steps - 1})")

    def check_running(self, i: int) -> None:
        """Step i is in the plan and has not ended."""
        self.check_step(i)
        if i in self._step_ended:
            raise ValueError(f"step {i} has already ended")

    def write_block(
        self,
        step: int,
        kind: str,
        channel: str,
        t: ArrayLike,
        value: ArrayLike,
        valid: ArrayLike | None = None,
        units: str | None = None,
    ) -> None:
        """Append samples of one channel to a step. kind: 'channels' | 'model' | 'residual'.
        t: rig-clock seconds; value: SI units; valid: bool mask (default all valid)."""
        t, v, ok = as_samples(channel, t, value, valid)
        with self._lock:
            self._disk.check_open()
            try:
                ch = self._chans[(step, kind, channel)]
            except KeyError:
                self.check_running(step)  # (an ended step's channels are let go)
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
            self.check_running(step)
            m = t.size
            if m:
                if kind == "residual":  # DERIVED where it is measured - model (derived.py)
                    v, ok = self._witness.split(step, channel, t, v, ok)
                else:
                    self._witness.keep(step, kind, channel, t, v, ok)
                self._append(ch, t, v, ok)
                self._disk.wrote(step, m)
                if kind == "channels":
                    self._stat(step, channel, t, v, ok)
            self._disk.maybe_flush()

    def _append(self, ch: _Chan, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        """Append to a channel (`_Table.take`); the rows every channel has go to the file."""
        tb = ch.table
        lowest = tb.take(ch, t, v, ok)
        if lowest > tb.done:  # rows every channel has: to the file, once
            self._disk.put_rows(tb, lowest)
            tb.trim(lowest)

    def write(self, step: int, block: Block, kind: str = "channels") -> None:
        """Append a block (drivers.core.blocks.Block: channel, t_s, value, valid, units)."""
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
