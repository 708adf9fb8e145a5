"""Acquisition: what the runner knows of each channel as its blocks arrive, and the one buffer
between the rig and the session, for measured and model blocks alike.

Blocks stay whole on their way (`drivers.core.blocks.Block`): a block is buffered as it came, joined
per channel when it is written and cut at a step's end of measurement (the later samples wait
for the next step). Writes are batched by the runner (every 0.25 s in real time, 1 s on a
virtual clock: `write_interval_of`) so that HDF5 sees blocks, not single samples. Per channel it
tracks the newest sample, the newest valid one (for the silence check), the sample interval
(for knowing when the data have reached a rig time) and the samples in the measure window (for
the step's results).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

import numpy as np

from drivers.core.blocks import Block

if TYPE_CHECKING:
    from rig.session import SessionWriter

__all__ = ["Channel", "Acquisition", "SessionBuffer", "Window", "write_interval_of"]

#: a measure window's samples of one channel: (t, value, valid)
Window = tuple[np.ndarray, np.ndarray, np.ndarray]


class Channel:
    """What the runner knows about one channel while running."""

    __slots__ = (
        "name",
        "units",
        "last_t",
        "last_valid_t",
        "dt",
        "kind",
        "limit",
        "absolute",
        "win",
    )

    def __init__(self, name: str, units: str, t_start: float) -> None:
        self.name, self.units = name, units
        self.last_t = -math.inf  # newest sample time
        self.last_valid_t = t_start  # newest valid sample (silence is judged from here)
        self.dt = math.nan  # sample interval estimate
        self.win: list[Block] = []  # measure window
        self.kind = ""  # 'pressure' | 'current' | '' (rig.run.safety.classify)
        self.limit = math.inf
        self.absolute = False

    def track(self, b: Block) -> None:
        """Sample interval, newest sample, newest valid sample, from one (non-empty) block."""
        m = len(b.t_s)
        t, v, ok = b.t_s, b.value, b.valid
        # sample interval: the mean over a block of several samples, smoothed; the gap
        # before a one-sample block only while nothing better is known. A gap (a stall of
        # the SYNC) must never enter it: a one-sample block after one once made every CAN
        # channel look 'slow', and the step ended before its samples had come
        if m >= 3:
            new = _median_diff(t)  # (a gap inside the block: one diff)
        elif m == 2 and not math.isfinite(self.dt):
            new = float(t[1] - t[0])
        elif (
            m == 1
            and not math.isfinite(self.dt)
            and math.isfinite(self.last_t)
            and t[-1] > self.last_t
        ):
            new = float(t[-1] - self.last_t)
        else:
            new = math.nan
        if math.isfinite(new):
            # a block's median spacing well below the estimate: the estimate came from a gap
            # (a first one-sample block): take the block's
            self.dt = (
                new
                if not math.isfinite(self.dt) or (m >= 3 and new < 0.5 * self.dt)
                else 0.7 * self.dt + 0.3 * new
            )
        self.last_t = max(self.last_t, float(t[-1]))
        good = ok & np.isfinite(v)
        if good.any():
            self.last_valid_t = max(self.last_valid_t, float(t[good][-1]))


#: the session's writes of buffered blocks, every so much wall time: in real time 0.25 s; on
#: a virtual clock (the simulated rig, paced or --fast) 1 s: a write costs ~0.2 ms a channel
#: whatever its length (250 or 1000 samples alike, rig/session/appending.py), and ~30
#: channel-kinds a write (measured, model, residual) were a quarter of the paced rig's runner
#: thread (issue 29). The samples are the same; a crash loses what is not yet written either way
WRITE_INTERVAL_S = 0.25
VIRTUAL_WRITE_INTERVAL_S = 1.0


def write_interval_of(virtual: bool) -> float:
    """The default interval between the session's writes (s of wall time) on this clock."""
    return VIRTUAL_WRITE_INTERVAL_S if virtual else WRITE_INTERVAL_S


def _median_diff(t: np.ndarray) -> float:
    """np.median(np.diff(t)), the same number, without np.median's ~15 us of Python on a poll's
    ~20 samples (called for every channel's block at every poll)."""
    d = np.sort(np.diff(t))
    h = d.size // 2
    return float(d[h]) if d.size % 2 else float(0.5 * (d[h - 1] + d[h]))


def _join(blocks: list[Block]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.concatenate([b.t_s for b in blocks]),
        np.concatenate([b.value for b in blocks]),
        np.concatenate([b.valid for b in blocks]),
    )


def _cut(b: Block, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sel = (b.t_s >= t0) & (b.t_s < t1)
    return b.t_s[sel], b.value[sel], b.valid[sel]


class SessionBuffer:
    """Blocks not yet written: measured ones per channel (their step is decided when written,
    by the split at its end of measurement), model and residual ones per (step, kind, channel)
    (the twin says their step). One append per channel and write: written block by block
    (~3000 appends/s, each holding the GIL) they starved acquisition."""

    def __init__(self) -> None:
        self.measured: dict[str, list[Block]] = {}
        self.model: dict[tuple[int, str, str], list[Block]] = {}
        self.model_errors = 0  # model writes that failed (the first one is said)

    def add(self, b: Block) -> None:
        self.measured.setdefault(b.channel, []).append(b)

    def add_model(self, step: int, kind: str, b: Block) -> None:
        self.model.setdefault((step, kind, b.channel), []).append(b)

    def write_measured(
        self, session: SessionWriter, step: int, until: float, declared: Mapping[str, str]
    ) -> None:
        """The buffered samples with t < until to `step`; the rest stays. A channel the session
        has no place for (not declared by the rig) is dropped (it was checked)."""
        for name in list(self.measured):
            parts = self.measured[name]
            if not parts:
                continue
            if name not in declared:
                self.measured[name] = []
                continue
            t, v, ok = _join(parts)
            if math.isfinite(until):
                k = int(np.searchsorted(t, until, side="left"))
                self.measured[name] = (
                    [Block(name, t[k:], v[k:], ok[k:], parts[0].units)] if k < t.size else []
                )
                t, v, ok = t[:k], v[:k], ok[:k]
            else:
                self.measured[name] = []
            if t.size:
                session.write_block(step, "channels", name, t, v, ok)

    def write_model(self, session: SessionWriter, only_step: int | None = None) -> str | None:
        """The model and residual blocks (of one step, or all) to the session; -> the first
        error's message (the model's data may be lost, never the measurement)."""
        first: str | None = None
        for key in [k for k in self.model if only_step is None or k[0] == only_step]:
            i, kind, ch = key
            t, v, ok = _join(self.model.pop(key))
            try:
                session.write_block(i, kind, ch, t, v, ok)
            except Exception as e:  # noqa: BLE001 - the model's data may be lost, never the measurement
                self.model_errors += 1
                if self.model_errors == 1:
                    first = f"{type(e).__name__}: {e}"
        return first


class Acquisition:
    """The channels as their blocks arrive: tracked, buffered, windowed. `classify(channel)`
    marks the channels whose samples are checked against a limit (rig.run.safety.classify)."""

    def __init__(self, declared: Mapping[str, str], classify: Callable[[Channel], None]) -> None:
        self.declared = dict(declared)  # the rig's channels: the session has a place for them
        self.classify = classify
        self.channels: dict[str, Channel] = {}
        self.buffer = SessionBuffer()
        self.t_start = 0.0
        self.window: tuple[float, float] | None = None  # the measure window, while measuring

    def start(self, t_start: float) -> None:
        """Acquisition started at rig time t_start: every declared channel is tracked from it."""
        self.t_start = t_start
        for name, units in self.declared.items():
            self.classify(self.channels.setdefault(name, Channel(name, units, t_start)))

    def channel(self, name: str, units: str) -> Channel:
        c = self.channels.get(name)
        if c is None:  # a channel the rig did not announce: track it, don't write it
            c = self.channels[name] = Channel(name, units, self.t_start)
            self.classify(c)
        return c

    def ingest(self, blocks: Iterable[Block]) -> None:
        win = self.window
        for b in blocks:
            if not len(b.t_s):
                continue
            c = self.channel(b.channel, b.units)
            self.buffer.add(b)
            c.track(b)
            if win is not None:
                sel = (b.t_s >= win[0]) & (b.t_s < win[1])
                if sel.any():
                    c.win.append(Block(b.channel, b.t_s[sel], b.value[sel], b.valid[sel], b.units))

    def clear_window(self) -> None:
        self.window = None
        for c in self.channels.values():
            c.win = []

    def narrow(self, t0: float, t1: float) -> None:
        """The window becomes [t0, t1): what it holds outside is dropped (a settle: auto
        watches x_L from the ramp's end, then measures from where it was steady)."""
        self.window = (t0, t1)
        for c in self.channels.values():
            w = [Block(b.channel, *_cut(b, t0, t1), b.units) for b in c.win]
            c.win = [b for b in w if len(b.t_s)]

    def samples(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """One channel's valid samples in the window: (t, value)."""
        c = self.channels.get(name)
        if c is None or not c.win:
            return np.empty(0), np.empty(0)
        t, v, ok = _join(c.win)
        sel = ok.astype(bool) & np.isfinite(v)
        return t[sel], v[sel]

    def window_data(self) -> dict[str, Window]:
        """The measure window's samples: channel -> (t, value, valid)."""
        return {c.name: _join(c.win) for c in self.channels.values() if c.win}

    def no_valid_in_window(self) -> list[str]:
        """The declared channels with no valid sample in the measure window."""
        bad = []
        for name in self.declared:
            c = self.channels.get(name)
            if c is None or not any(bool(np.any(w.valid & np.isfinite(w.value))) for w in c.win):
                bad.append(name)
        return bad

    def newest(self) -> float:
        return max((c.last_t for c in self.channels.values()), default=-math.inf)

    def frontier(self, slow: bool) -> float:
        """Rig time up to which the channels' data have arrived: each channel's newest sample
        plus its sample interval (channels not heard yet are left out). slow=False: only the
        channels sampled every 20 ms or faster (the flow meter, polled at ~15 Hz, is not)."""
        f = math.inf
        for c in self.channels.values():
            if math.isfinite(c.last_t) and math.isfinite(c.dt) and (slow or c.dt <= 0.02):
                f = min(f, c.last_t + c.dt)
        return f

    def reached(self, T: float, now: float, slow: bool = False) -> bool:
        """Have the data reached rig time T (now: the rig clock)?"""
        # the fast channels (CAN, coil current) are always waited for until they reach T,
        # however late (the SYNC master may run up to 0.25 s behind before it skips slots; a
        # silent channel trips on its own). Before, any channel past T plus 0.1 s ended the
        # wait, so CAN samples running 0.2 s late went to the next step's group
        fast = self.frontier(False)
        if math.isfinite(fast) and fast < T - 1e-9:
            return False
        f = fast if not slow else self.frontier(True)
        if math.isfinite(f) and f >= T - 1e-9:
            return True
        # a slow channel (the flow meter) may be late: at the end of a measurement it is waited
        # for, but not more than 0.1 s of rig time (a silent one trips on its own)
        return slow and self.newest() >= T and now >= T + 0.1
