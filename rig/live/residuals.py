"""Live: the twin and the rerun stream beside a run, and the residual-driven interlock.

The runner calls these hooks; none of them blocks on the twin or the viewer:

    live = Live(plan, rig_channels, params=..., stream=Stream(...) or None)
    live.begin_step(step, applied, t_apply)      # what the rig applied
    live.measured(step, blocks)                  # every block as it arrives
    live.begin_measure(step, t0, t1) / live.end_measure(step, t0, t1)
    for kind, i, block in live.poll(): ...       # model/residual blocks for the session
    live.events                                  # warnings and trips from the residual bands
    r = live.step_result(step, wait_s)           # model flow, flow error, residual statistics

Residual windows: during the measure phase every `window_cycles` whole pump cycles, each
channel's residual mean, amplitude (half the peak-to-peak) and RMS are computed; pressure and
coil-current RMS are checked against the protocol's bands (`residuals.warn`, `residuals.abort`),
and the step's flow error at its end. The windows are kept in `live.windows` until the runner has
stored them in the session (`forget_windows`: a run of hours keeps only its open steps').
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from rig.live.stream_envelope import DEFAULT_RATE_HZ
from rig.live.twin import CHANNEL_MAP, StepInput
from rig.live.twin_process import TwinProcess
from rig.live.window_en import UModelOf, WindowEn, beyond_limits
from rig.live.listening import drain, route
from rig.run.results import RESULT_UNITS  # the per-step results the twin adds (name -> units)

if TYPE_CHECKING:
    from drivers.core.blocks import Block
    from drivers.uncertainty import Budget
    from model import Params
    from rig.protocol.plan import Plan, Step
    from rig.run.listener_docs import Document, Drained, Until

PRESSURES = ("p_ch", "p_h", "p_l", "p_acc")


@dataclass
class LiveEvent:
    level: str  # "warn" or "abort"
    step: int
    t_s: float
    channel: str
    value: float
    limit: float
    message: str


class LiveStream(Protocol):
    """The rerun stream as Live uses it: rig.live.stream.Stream in this process, or
    rig.live.stream_process.StreamProcess (its own; `wait_ready` and `answered` it has alone)."""

    def log_step(
        self, index: int, setpoints: Mapping[str, object], t_s: float | None = ..., label: str = ...
    ) -> None: ...
    def log_blocks(self, kind: str, blocks: Iterable[Block]) -> None: ...
    def log_event(
        self, text: str, t_s: float | None = ..., level: str = ..., step: int | None = ...
    ) -> None: ...
    def log_sweep_point(
        self, axis: str, x: float, measured_lpm: float, model_lpm: float | None = ...
    ) -> None: ...
    def close(self, timeout: float | None = ...) -> object: ...


@dataclass
class _Window:
    t0: float
    t1: float
    data: dict = field(default_factory=dict)  # channel -> list of arrays
    reached: dict[str, float] = field(default_factory=dict)  # channel -> its newest sample's t


class Live:
    def __init__(
        self,
        plan: Plan,
        rig_channels: dict[str, str] | None = None,
        *,
        params: Params | None,
        stream: LiveStream | None = None,
        twin: bool = True,
    ) -> None:
        self.plan = plan
        self.cfg = plan.protocol.residuals
        self.params = params
        self.stream = stream
        self.attach(rig_channels or {})
        # started first: the process imports numba and loads the model while the rig connects
        self.twin = TwinProcess(params, drive=self.cfg.drive) if twin else None
        self.events: list[LiveEvent] = []
        self.windows: list[dict[str, float]] = []
        self._step: Step | None = None
        self._pending_out: list[tuple[str, int, Block]] = []  # collected by result_ready()
        #: (sink, url, bind) of the rerun stream on_session opens; None: no stream (make_live sets it)
        self.stream_args: tuple[str, str | None, str] | None = None
        #: its rate (rig.live.stream_envelope: bins a second, None: every sample; make_live sets it)
        self.stream_rate_hz: float | None = None
        self._win: _Window | None = None
        self._measure: tuple[float, float] | None = None
        self.lag_at_step_end: dict[int, float] = {}
        self._gain = 1.0  # the amplifier's gain, as the last step was told
        #: the windows' E_n (rig.live.window_en), once the runner gives the uncertainties
        self.en: WindowEn | None = None

    def uncertainties(self, budgets: Mapping[str, Budget], u_model_of: UModelOf) -> None:
        """The channels' budgets and each step's U_model: the windows get their E_n, judged
        against residuals.warn.en / abort.en (rig.live.window_en)."""
        self.en = WindowEn(budgets, u_model_of)

    def attach(self, rig_channels: dict[str, str]) -> None:
        """The rig's channels (name -> units): those the model predicts get model/residual."""
        self.channels = {ch: u for ch, u in rig_channels.items() if ch in CHANNEL_MAP}
        self.all_channels = dict(rig_channels)

    def wait_ready(
        self, timeout_s: float = 30.0, stop: Callable[[], object] = lambda: False
    ) -> bool:
        """Wait (wall time) until the twin's process has loaded the model; no longer once
        `stop()` is true (a Ctrl-C) or the twin's process has ended."""
        if self.twin is None:
            return True
        t_end = time.monotonic() + timeout_s
        while not self.twin.ready and time.monotonic() < t_end and not stop() and self.twin.alive:
            self.twin.poll()
            time.sleep(0.01)
        return self.twin.ready

    def wait_stream(
        self, timeout_s: float = 5.0, stop: Callable[[], object] = lambda: False
    ) -> bool:
        """Wait (wall time) until the rerun stream's process has imported rerun and opened its
        sink, so that its start does not compete with the first steps' acquisition for the CPU
        (in the first seconds of short real-time runs it shared two cores with the rig, the
        simulated rig and the twin, and the SYNC master stalled). False: not ready (or failed);
        the run goes on regardless."""
        wait = getattr(self.stream, "wait_ready", None)
        if wait is None:
            return True
        t_end = time.monotonic() + timeout_s
        while True:  # in slices, so that a Ctrl-C cuts it short
            if wait(min(0.1, max(0.0, t_end - time.monotonic()))):
                return True
            if stop() or time.monotonic() >= t_end or getattr(self.stream, "answered", False):
                return False

    def on_session(self, h5_path: Path) -> None:
        """The session file exists: open the rerun stream (an .rrd beside it when saving)."""
        args = self.stream_args
        if args is None or self.stream is not None:
            return
        sink, url, bind = args
        if sink == "off":
            return
        from rig.live.stream_process import StreamProcess
        from rig.live.stream_sink import default_sink, rrd_path_for

        if sink == "auto":
            sink = default_sink()
        # in its own process (rerun's conversions hold the GIL, which the rig's SYNC master
        # needs). Starting it earlier, in make_live before the rig connects, was tried: in A/B
        # live runs that made the SYNC skip 4,000-5,000 slots and every process use ~30 % more
        # CPU (cause not found), against 0 skipped started here
        self.stream = StreamProcess(
            sink,
            path=rrd_path_for(h5_path),
            url=url,
            bind=bind,
            channels=dict(self.all_channels),
            recording_name=self.plan.name,
            rate_hz=self.stream_rate_hz,
        )

    # ------------------------------------------------------------------ hooks
    def begin_step(
        self, step: Step, applied: dict[str, float], t_apply: float, *, amp_enabled: bool = True
    ) -> None:
        self._step = step
        self._measure = None
        self._win = None
        if self.en is not None:
            self.en.begin()
        self._gain = float(applied.get("gain", 1.0))
        if self.twin is not None:
            sp = step.setpoints
            self.twin.begin_step(
                StepInput(
                    index=step.index,
                    t_apply_s=float(t_apply),
                    frequency_hz=applied["frequency_hz"],
                    vpp_v=applied["vpp_v"],
                    offset_v=applied["offset_v"],
                    gain=applied.get("gain", 1.0),
                    accumulator_pa=sp.accumulator_pa,
                    load_kg=sp.load_kg,
                    amp_enabled=amp_enabled,
                    output_on=True,
                )
            )
        if self.stream is not None:
            self.stream.log_step(step.index, step.as_dict(), t_s=t_apply, label=step.describe())

    def measured(self, step: Step | None, blocks: list[Block]) -> None:
        if not blocks:
            return
        if self.twin is not None:
            self.twin.feed([b for b in blocks if b.channel in self.channels])
        if self.stream is not None:
            self.stream.log_blocks("measured", blocks)

    def begin_measure(self, step: Step, t0: float, t1: float = math.inf) -> None:
        """The measure phase [t0, t1] begins (t1: its planned end, so that no residual window
        runs past it even when data beyond it come back before end_measure)."""
        f = step.setpoints.frequency_hz
        self._measure = (t0, t1)
        if self.en is not None:
            self.en.begin(t0)
        if f > 0 and t0 + self.cfg.window_cycles / f <= t1 + 1e-9:
            self._win = _Window(t0, t0 + self.cfg.window_cycles / f)

    def end_measure(self, step: Step, t0: float, t1: float) -> None:
        self._measure = (t0, t1)
        if self.twin is not None:
            self.twin.end_measure(step.index, t0, t1)

    def poll(self) -> list[tuple[str, int, Block]]:
        """Model and residual blocks that came back from the twin (already streamed)."""
        if self.twin is None:
            return []
        return self._consume(self.twin.poll())

    def _consume(
        self, out: list[tuple[str, int, Block]], step_index: int | None = None
    ) -> list[tuple[str, int, Block]]:
        """Stream the twin's model/residual blocks and feed the residual windows of the step
        being measured (default: the current step)."""
        if self.stream is not None:
            for kind in ("model", "residual"):
                bl = [b for k, _, b in out if k == kind]
                if bl:
                    self.stream.log_blocks(kind, bl)
        if step_index is None and self._step is not None:
            step_index = self._step.index
        if self.en is not None:  # (first: a window closing below needs its model mean)
            self.en.model_blocks([b for kind, i, b in out if kind == "model" and i == step_index])
        self._window_feed([b for kind, i, b in out if kind == "residual" and i == step_index])
        return out

    # -------------------------------------------------------- residual windows
    def _window_feed(self, blocks: list[Block]) -> None:
        """A poll's residual blocks into the open window; it closes once every channel has
        reached its end (the twin sends a stretch of rig time per channel at once: one channel's
        block past the end must not close the window before the others' blocks are in)."""
        w = self._win
        if w is None:
            return
        for b in blocks:
            ok = b.valid & (b.t_s >= w.t0)
            w.data.setdefault(b.channel, []).append((b.t_s[ok], b.value[ok]))
            if b.t_s.size:
                w.reached[b.channel] = max(w.reached.get(b.channel, -math.inf), b.t_s[-1])
        while w is not None and w.reached and min(w.reached.values()) >= w.t1:
            self._window_close(w)
            period = w.t1 - w.t0
            end = self._measure[1] if self._measure else math.inf
            if w.t1 + period > end + 1e-9:
                self._win = w = None
                break
            nxt = _Window(w.t1, w.t1 + period, reached=dict(w.reached))
            for ch, parts in w.data.items():  # carry what lies beyond this window
                t = np.concatenate([p[0] for p in parts]) if parts else np.array([])
                v = np.concatenate([p[1] for p in parts]) if parts else np.array([])
                nxt.data[ch] = [(t[t >= nxt.t0], v[t >= nxt.t0])]
            self._win = w = nxt

    def _current_step(self) -> Step:
        if self._step is None:
            raise RuntimeError("Live: no step has begun (begin_step comes first)")
        return self._step

    def _window_close(self, w: _Window) -> None:
        row: dict[str, float] = {"step": self._current_step().index, "t0_s": w.t0, "t1_s": w.t1}
        for ch, parts in w.data.items():
            t = np.concatenate([p[0] for p in parts])
            v = np.concatenate([p[1] for p in parts])
            v = v[(t >= w.t0) & (t < w.t1)]
            if v.size < 2:
                continue
            row[f"{ch}_mean"] = float(np.mean(v))
            row[f"{ch}_amp"] = float(0.5 * np.ptp(v))
            row[f"{ch}_rms"] = float(np.sqrt(np.mean(v * v)))
        if self.en is not None:
            verdicts = self.en.judge(row, int(row["step"]), w.t0, w.t1)
            for level, e, lim, msg in beyond_limits(verdicts, self.cfg, self.channels):
                self._event(level, w.t1, e.channel, e.en, lim, msg)
        self.windows.append(row)
        for level, band in (("abort", self.cfg.abort), ("warn", self.cfg.warn)):
            if band.pressure_rms_mpa is not None:
                for ch in PRESSURES:
                    rms = row.get(f"{ch}_rms")
                    if rms is not None and rms > band.pressure_rms_mpa * 1e6:
                        self._event(
                            level,
                            w.t1,
                            ch,
                            rms / 1e6,
                            band.pressure_rms_mpa,
                            f"residual RMS of {ch} {rms / 1e6:.4f} MPa over "
                            f"{self.cfg.window_cycles} cycles exceeds the {level} band "
                            f"{band.pressure_rms_mpa:g} MPa",
                        )
                        break
            if band.coil_current_rms_a is not None:
                rms = row.get("i_coil_rms")
                if rms is not None and rms > band.coil_current_rms_a:
                    self._event(
                        level,
                        w.t1,
                        "i_coil",
                        rms,
                        band.coil_current_rms_a,
                        f"residual RMS of the coil current {rms:.4f} A exceeds the {level} "
                        f"band {band.coil_current_rms_a:g} A",
                    )

    def forget_windows(self, upto_step: int) -> None:
        """The windows of the steps up to `upto_step` are stored: not kept any more."""
        self.windows = [r for r in self.windows if r["step"] > upto_step]

    def _event(
        self, level: str, t: float, channel: str, value: float, limit: float, message: str
    ) -> None:
        self.events.append(
            LiveEvent(
                level,
                self._current_step().index,
                float(t),
                channel,
                float(value),
                float(limit),
                message,
            )
        )

    # -------------------------------------------------------------- results
    def step_result(
        self, step: Step, wait_s: float
    ) -> tuple[dict[str, float], list[tuple[str, int, Block]]]:
        """The twin's results for a step (waiting at most wait_s of wall time) and the
        model/residual blocks that arrived meanwhile. A twin that did not catch up gives
        model_complete = 0 and NaN model results."""
        blocks: list[tuple[str, int, Block]] = []
        res = None
        if self.twin is not None:
            res, blocks = self.twin.wait_result(step.index, wait_s)
            self._consume(blocks, step.index)
        out = {k: float("nan") for k in RESULT_UNITS}
        out["model_complete"] = 0.0
        out["twin_lag_s"] = self.twin.lag_s if self.twin is not None else float("nan")
        if res:
            out.update(
                flow_model_lpm=res["flow_lpm_model"],
                flow_error_lpm=res["flow_error_lpm"],
                flow_error_pct=res["flow_error_pct"],
                model_complete=1.0,
            )
            for k in RESULT_UNITS:
                if k.startswith("res_") and k in res:
                    out[k] = res[k]
        self.lag_at_step_end[step.index] = out["twin_lag_s"]
        for level, band in (("abort", self.cfg.abort), ("warn", self.cfg.warn)):
            e = out["flow_error_pct"]
            if (
                band.flow_error_pct is not None
                and math.isfinite(e)
                and abs(e) > band.flow_error_pct
            ):
                self._event(
                    level,
                    self._measure[1] if self._measure else 0.0,
                    "flow",
                    e,
                    band.flow_error_pct,
                    f"flow error {e:+.1f} % (measured against the "
                    f"model) exceeds the {level} band ±{band.flow_error_pct:g} %",
                )
                break
        return out, blocks

    def result_ready(self, step: Step) -> bool:
        """Has the twin's result for this step arrived (polls the twin once, never waits)?"""
        if self.twin is None:
            return True
        blocks = self.twin.poll()
        self._pending_out = self._pending_out + blocks
        # a twin that died or hung will not answer: not waited for (the step is model-incomplete)
        twin = self.twin
        return step.index in twin.results or step.index in twin.given_up or not twin.alive

    def take_pending(self) -> list[tuple[str, int, Block]]:
        """Blocks result_ready() collected (model/residual), for the session."""
        out, self._pending_out = self._pending_out, []
        return self._consume(out)

    def sweep_point(self, axis: str, x: float, measured_lpm: float, model_lpm: float) -> None:
        if self.stream is not None:
            self.stream.log_sweep_point(
                axis, x, measured_lpm, model_lpm if math.isfinite(model_lpm) else None
            )

    def run_state(
        self,
        state: str,
        cause: str,
        step: Step,
        t_s: float,
        drive: tuple[float, float, float] | None,
        output_on: bool,
    ) -> None:
        """The run suspended (the drive held at `drive`, output_on or off) or resumed: the twin
        goes on with the hold's drive (no residual windows meanwhile: nothing is measured), the
        rerun view logs it (a WARN entry in /steps/log)."""
        if state == "suspended":
            self._measure, self._win = None, None
            if self.twin is not None and drive is not None:
                sp = step.setpoints
                f, vpp, off = drive
                self.twin.begin_step(
                    StepInput(
                        index=step.index,
                        t_apply_s=float(t_s),
                        frequency_hz=float(f),
                        vpp_v=float(vpp),
                        offset_v=float(off),
                        gain=self._gain,
                        accumulator_pa=sp.accumulator_pa,
                        load_kg=sp.load_kg,
                        amp_enabled=output_on,
                        output_on=output_on,
                    )
                )
        if self.stream is not None:
            level = "WARN" if state == "suspended" else "INFO"
            self.stream.log_event(f"{state}: {cause}", t_s=t_s, level=level, step=step.index)

    def close(self) -> dict[str, object]:
        """Stop the twin and the stream together (the twin ends as the stream closes); stats."""
        stats: dict[str, object] = {}
        twin = self.twin
        if twin is not None:  # (steps given up: the twin was more than MAX_BEHIND_S of work behind)
            stats.update(twin_max_lag_s=twin.max_lag_s, twin_steps_given_up=twin.given_up_total)
            stats["twin_errors"] = list(twin.errors)
            twin.ask_stop()
        if self.stream is not None:
            s = self.stream.close()
            stats["stream"] = getattr(s, "__dict__", s)
        if twin is not None:
            twin.close()
        return stats

    # ------------------------------------------- the runner's listener (rig/run/listener.py)
    def emit(self, doc: Document) -> None:
        """One document of the run (rig/run/listener_docs.py), to the hook that handles it."""
        route(self, doc)

    def drain(self, until: Until | None = None) -> Drained:
        """What the runner takes back: blocks, verdicts, windows, results (rig.live.listening)."""
        return drain(self, until)


def make_live(
    plan: Plan,
    *,
    twin: bool = True,
    rerun: str = "auto",
    url: str | None = None,
    bind: str = "127.0.0.1",
    params: Params | None = None,
    rerun_rate_hz: float | None = DEFAULT_RATE_HZ,
) -> Live:
    """The Live of a `rig run`: the twin (unless twin=False) and a rerun stream whose sink is
    `rerun` (auto: spawn with a display, else save an .rrd beside the session), at
    `rerun_rate_hz` (min/max envelope bins a second; None: every sample). Make it before
    connecting the rig, then `attach(rig.channels)`."""
    from model import load_params

    live = Live(plan, params=params or load_params(), twin=twin)
    live.stream_args = (rerun, url, bind)
    live.stream_rate_hz = rerun_rate_hz
    return live
