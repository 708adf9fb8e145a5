"""The rerun stream's worker side: how the queued items become rerun calls on one
`RecordingStream` (series sent column-wise, step boundaries, setpoints, events and the sweep
curve). Used by `Stream`'s worker thread only; every call here may raise (the Stream counts it).
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from drivers.core.blocks import Block

if TYPE_CHECKING:
    from rerun import RecordingStream

from rig.live.stream_envelope import Envelope
from rig.live.stream_layout import (
    KIND_COLOR,
    NOT_SETPOINTS,
    RIG_TIME,
    SETPOINT_DISPLAY,
    STEP_TIMELINE,
    display_units,
    entity_path,
    to_display,
)


def _g(x: float) -> str:
    return f"{x:g}"


class Renderer:
    """Items in, rerun calls out, on `rec` (a rerun.RecordingStream; `rr` is the rerun module).
    `call(what, fn, *a, **kw)` makes a rerun call that must not raise (False if it failed);
    `count(**n)` adds to the stream's counters. `rate_hz`: None sends every valid sample; a
    rate sends each series' min/max envelope in bins of 1/rate_hz s (rig.live.stream_envelope),
    the newest bin held back until the next batch or `flush_held`. `hold_s` (a saved stream's):
    a series' points are kept until they span this much rig time (or `send_pending`), so that
    a chunk (~1.4 kB of overhead in the file) covers as much rig time whatever the wall's pace
    (a paced clock on a loaded machine: rig time slower than the batches)."""

    def __init__(
        self,
        rr: ModuleType,
        rec: RecordingStream,
        call: Callable[..., bool],
        count: Callable[..., None],
        max_call_samples: int,
        rate_hz: float | None = None,
        hold_s: float = 0.0,
    ) -> None:
        self.rr, self.rec = rr, rec
        self.hold_s = hold_s
        self._meta: dict[str, tuple[str, str, str]] = {}  # entity -> kind, channel, units
        self._pending: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self.call, self.count = call, count
        self.max_call_samples = max_call_samples
        self.rate_hz = rate_hz
        self._static_sent: set[str] = set()
        self._env: dict[str, Envelope] = {}
        #: the stream is closing: this batch is the last, no bin is held back (each held bin
        #: sent apart at the end would be one more chunk per series, ~1.1 kB each in the file)
        self.closing = False

    def forget_static(self) -> None:
        """A new .rrd part: its static rows (the series' styles) are sent again, as first."""
        self._static_sent.clear()

    def _static_series(self, p: str, kind: str, name: str) -> None:
        if p in self._static_sent:
            return
        self._static_sent.add(p)
        rr = self.rr
        self.call(
            "series style",
            self.rec.log,
            p,
            rr.SeriesLines(
                names=[name], colors=[KIND_COLOR.get(kind, (128, 128, 128))], widths=[1.5]
            ),
            static=True,
        )

    def items(
        self, items: list[tuple[str, Any]], error: Callable[[str, BaseException], None]
    ) -> None:
        """A batch of queued items: the data blocks joined per entity (one `series` each),
        then the step, event and sweep items in order; an item's error goes to `error`."""
        data: dict[str, list[Block]] = {}
        units: dict[str, tuple[str, str, str]] = {}
        ctl = []
        for what, payload in items:
            if what == "data":
                k, b = payload
                p = entity_path(k, b.channel, b.units)
                data.setdefault(p, []).append(b)
                units[p] = (k, b.channel, b.units)
            else:
                ctl.append((what, payload))
        for p, blocks in data.items():
            self.series(p, *units[p], blocks)
        handlers: dict[str, Callable[..., None]] = {
            "step": self.step,
            "step_end": self.step_end,
            "event": self.event,
            "sweep": self.sweep,
        }
        for what, payload in ctl:
            try:
                handlers[what](*payload)
            except Exception as e:  # noqa: BLE001
                error(what, e)

    def series(self, p: str, kind: str, channel: str, units: str, blocks: list[Block]) -> None:
        """One entity's queued blocks in send_columns calls (invalid samples left out; with a
        rate, the envelope of the bins closed so far)."""
        t = np.concatenate([np.asarray(b.t_s, dtype=np.float64) for b in blocks])
        v = np.concatenate([np.asarray(b.value, dtype=np.float64) for b in blocks])
        ok = np.concatenate([np.asarray(b.valid, dtype=bool) for b in blocks])
        ok &= np.isfinite(v) & np.isfinite(t)
        n_bad = int(ok.size - np.count_nonzero(ok))
        self.count(invalid_samples=n_bad, sent_blocks=len(blocks))
        if not ok.any():
            return
        t, v = t[ok], v[ok]
        self._meta[p] = (kind, channel, units)
        if self.rate_hz is not None:
            env = self._env.setdefault(p, Envelope(1.0 / self.rate_hz))
            n_in = t.size
            t, v = env.push(t, v)
            if self.closing:
                t, v = (np.concatenate(x) for x in zip((t, v), env.flush()))
            self.count(reduced_samples=n_in - t.size)  # (the held back: taken back at send)
        self._hold(p, t, v)

    def _hold(self, p: str, t: np.ndarray, v: np.ndarray) -> None:
        """Points of `p` sent once its pending points span hold_s of rig time (or closing)."""
        pend = self._pending.setdefault(p, [])
        if t.size:
            pend.append((t, v))
        if pend and (self.closing or pend[-1][0][-1] - pend[0][0][0] >= self.hold_s):
            self._send(p, *self._meta[p], *(np.concatenate(x) for x in zip(*pend)))
            pend.clear()

    def send_pending(self) -> None:
        """Every series' pending points now (a part's end), the open envelope bins kept."""
        for p, pend in self._pending.items():
            if pend:
                self._send(p, *self._meta[p], *(np.concatenate(x) for x in zip(*pend)))
                pend.clear()

    def flush_held(self) -> None:
        """The held back bins' points and the pending points of every series (the end)."""
        for p, env in self._env.items():
            t, v = env.flush()
            self.count(reduced_samples=-t.size)
            if t.size:
                self._pending.setdefault(p, []).append((t, v))
        self.send_pending()

    def _send(
        self, p: str, kind: str, channel: str, units: str, t: np.ndarray, v: np.ndarray
    ) -> None:
        if not t.size:
            return
        rr = self.rr
        du, _ = display_units(units)
        self._static_series(p, kind, f"{channel} {kind} [{du}]")
        ns = np.rint(t * 1e9).astype(np.int64).view("timedelta64[ns]")
        v = to_display(units, v)
        # at most max_call_samples per call: a send_columns call holds the GIL for about its
        # length (~2 ms per 10k samples), and acquisition threads must not wait behind it
        for a in range(0, v.size, self.max_call_samples):
            z = slice(a, a + self.max_call_samples)
            if self.call(
                "send_columns",
                self.rec.send_columns,
                p,
                indexes=[rr.TimeColumn(RIG_TIME, duration=ns[z])],
                columns=rr.Scalars.columns(scalars=v[z]),
            ):
                self.count(send_calls=1, sent_samples=int(v[z].size))

    def _set_times(self, t_s: float | None, step: int | None) -> None:
        rec = self.rec
        rec.reset_time()
        if t_s is not None and math.isfinite(t_s):
            rec.set_time(RIG_TIME, duration=np.timedelta64(int(round(t_s * 1e9)), "ns"))
        if step is not None:
            rec.set_time(STEP_TIMELINE, sequence=int(step))

    def step(self, index: int, setpoints: dict[str, Any], t_s: float | None, label: str) -> None:
        rr, rec = self.rr, self.rec
        self._set_times(t_s, index)
        parts = []
        for k, v in setpoints.items():
            if k in NOT_SETPOINTS:
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                continue
            name, u = SETPOINT_DISPLAY.get(k, (k, ""))
            x = to_display(u, x)
            parts.append(f"{name}={_g(x)}")
            p = f"/steps/setpoints/{name}"
            if p not in self._static_sent:
                self._static_sent.add(p)
                rec.log(p, rr.SeriesPoints(names=[name], marker_sizes=[3.0]), static=True)
            rec.log(p, rr.Scalars(x))
        text = f"step {index} begins" + (f" ({label})" if label else "") + ": " + ", ".join(parts)
        rec.log("/steps/log", rr.TextLog(text, level="INFO"))
        rec.reset_time()

    def step_end(self, index: int, status: str, t_s: float | None, reason: str) -> None:
        rr, rec = self.rr, self.rec
        self._set_times(t_s, index)
        level = "INFO" if status == "completed" else "WARN"
        rec.log(
            "/steps/log",
            rr.TextLog(f"step {index} {status}" + (f": {reason}" if reason else ""), level=level),
        )
        rec.reset_time()

    def event(self, text: str, t_s: float | None, level: str, step: int | None) -> None:
        self._set_times(t_s, step)
        self.rec.log("/steps/log", self.rr.TextLog(text, level=level))
        self.rec.reset_time()

    def sweep(
        self,
        axis: str,
        x: float,
        measured: float,
        model: float | None,
        step: int,
        t_s: float | None,
    ) -> None:
        rr, rec = self.rr, self.rec
        # logged as rows (the batcher's: a saved stream's in chunks of many points, not one
        # chunk of ~1.4 kB per point)
        self._set_times(t_s, step)
        rec.set_time(f"sweep_{axis}_x1000", sequence=int(round(x * 1000)))
        series = [
            ("/sweep/flow/measured", measured, "measured"),
            ("/sweep/flow/model", model, "model"),
        ]
        for p, val, kind in series:
            if val is None or not math.isfinite(val):
                continue
            if p not in self._static_sent:
                self._static_sent.add(p)
                rec.log(
                    p,
                    rr.SeriesPoints(
                        names=[f"flow {kind} [L/min]"],
                        colors=[KIND_COLOR[kind]],
                        marker_sizes=[4.0],
                    ),
                    static=True,
                )
            rec.log(p, rr.Scalars(val))
        rec.log(f"/sweep/x/{axis}", rr.Scalars(x))
        rec.reset_time()
