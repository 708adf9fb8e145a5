"""The runner: walks a validated protocol plan on a rig and writes one session file.

    from rig.run import protocol
    from rig.run import runner
    from drivers.rig import Rig
    plan = protocol.load("smoke.yaml")
    with Rig.open(None, fast=True) as rig:          # None: the built-in simulated rig
        outcome = runner.Runner(plan, rig, out_dir="sessions").run()
    outcome.status, outcome.reason, outcome.path

What one run does (the runner owns safety):

1. The protocol's limits and the rig's hard limits are combined, the stricter of each wins
   (`effective_limits`); every step is checked against them (`check_plan`) before anything moves.
2. The session file is opened (every step and channel pre-created), the rig is brought to its safe
   state (generator output off, amplifier standby) and acquisition is started.
3. Each step: the operator prompts (simulated rig: the plant is set directly and the prompt answers
   itself; real rig: the drive is switched off and a person confirms, unless `yes`), the piston is
   re-centred (simulated rig), then the rig settles for `settle_s` counted from the moment the
   drive starts to change: during its first `ramp_s` the drive is ramped from the previous
   setpoints to the new ones in a few generator settings (first step: the generator is set to
   0.01 Vpp at the step's frequency, `drive_on`, then the ramp; switching on counts towards
   `ramp_s`); then it is measured for `measure_s`, all on the rig clock. A step thus takes
   `settle_s + measure_s` (the protocol refuses a `ramp_s` longer than `settle_s`); only if the
   generator's settings take longer than the whole settle does the measurement start later, when
   the ramp is done.
4. Then the safe state again; the session is closed `completed`; the rig is closed.

Time: the runner never sleeps on wall time to wait for rig time. It polls `rig.read_blocks()`
(5 ms of wall sleep between polls in real time, 10 ms in virtual time) until the rig clock
reaches the end of a ramp setting or of the settling, and until the data of every channel reach
the end of the measurement, so the same code runs in real time and in `--fast` (virtual time, as
fast as the plant computes). Ramp settings are spaced RAMP_DT_S (20 ms) apart, or 1.5x the time
one generator setting takes if that is longer, 2 to 10 of them. A step's summary row, its
remaining samples and its result line are written at the next step's first write after its ramp
(before its prompts, if it has any): the next drive setting is not held up by the writing. A
result line on the terminal therefore means: that step is in the file.

Safety: every sample of every block is checked as it arrives: any pressure channel above
`max_pressure`, the coil current's magnitude above `max_coil_current_a`, a channel with no valid
sample for the rig's `sensor_timeout_s` (for the channels without a limit: no sample at all, valid
or flagged), `rig.check()` raising (it is called every 0.1 s of rig or wall time), any
`InstrumentError` from a rig call, a generator read-back above the limits. Any of these is a TRIP:
`rig.safe_state()` at once, then the trip is recorded (`/events`, kind `trip`: what, the channel,
the value, the limit, the rig time), the step and the session end `aborted` with that reason.
SIGINT (Ctrl-C) and SIGTERM do the same ("interrupted by operator"); their handlers only set a
flag, so a second Ctrl-C cannot skip the safe state or the cleanup. Any other exception: the safe
state, the session `failed` with the reason. Cleanup always runs and is guarded call by call.

Data: every block goes to the session (ramp, settle and measure alike) as it arrives; writes are
batched for ~0.25 s so that HDF5 sees blocks, not single samples (the session flushes itself at
least twice a second). Blocks are split at each step's end of measurement: later samples go to the
next step. After the last step's measurement and after a trip, the samples up to the safe state
are kept in the last step (they do not count towards its summary statistics).

Per-step results (the summary's extra columns, `RESULTS`): `flow_lpm` is the mean of
A_L·dx_L/dt over whole pump cycles of the measure window, computed from the displacement channel
`x_L`: the window is cut to n = floor(measure_s·f) whole cycles, split into two halves of m =
floor(n/2) cycles each, and flow = A_L·(mean x over the 2nd half − mean x over the 1st half)/(m/f)
(the means are integrals of the linearly interpolated signal, so the pump ripple cancels over whole
cycles and sensor noise averages out). A_L is the model's effective piston area,
`model.load_params().A_L` (nominal parameter file), so the measured flow is only as right as that
area. With fewer than two cycles the slope of a least-squares line is used. `flow_meter_lpm` is the
mean of the flow meter's valid readings in the window. Peaks and means are over valid samples.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Callable

import numpy as np

from drivers.riglike import RigLike, SafeStateReport

from rig.run.flow import flow_from_displacement

__all__ = ["Runner", "RunOutcome", "Limits", "LimitsError", "Trip", "Interrupted", "RigStalled",
           "effective_limits", "check_plan", "step_results", "RESULTS", "format_step_line"]

MPA = 1e6
M3S_TO_LPM = 60_000.0

#: the per-step results written to the session summary (name -> units)
RESULTS: dict[str, str] = {
    "flow_lpm": "L/min",            # A_L * dx_L/dt over whole pump cycles of the measure window
    "flow_meter_lpm": "L/min",      # mean of the flow meter's readings in the measure window
    "p_ch_peak_mpa": "MPa",
    "p_h_peak_mpa": "MPa",
    "p_h_mean_mpa": "MPa",
    "p_acc_mean_mpa": "MPa",
    "i_peak_a": "A",                # peak of |coil current|
    "flow_cycles": "1",             # whole pump cycles used for flow_lpm
    "measure_samples": "1",         # samples (all channels) in the measure window
    "invalid_samples": "1",         # of them, flagged invalid
    "measure_start_s": "s",         # the measure window on the rig clock (the last step's group
    "measure_end_s": "s",           #   stays open to the safe state: its t_end_s is later)
}

#: generator settings during a ramp: one every RAMP_DT_S at least, between 2 and RAMP_MAX_STEPS
RAMP_DT_S = 0.02
RAMP_MAX_STEPS = 10
#: lowest amplitude the generator is set to when a ramp starts from zero (it refuses 0 Vpp)
RAMP_MIN_VPP = 0.01


# --------------------------------------------------------------------------------------------
# limits

class LimitsError(ValueError):
    """The plan cannot run on this rig: a step is outside the limits in force."""


@dataclass(frozen=True)
class Limits:
    """The limits in force: the stricter of the protocol's and the rig's, in SI units.
    `source[name]` says which one set it ('protocol', 'rig' or 'both')."""
    max_pressure_pa: float
    max_coil_current_a: float
    max_vpp_v: float
    min_frequency_hz: float
    max_frequency_hz: float
    max_load_kg: float
    sensor_timeout_s: float
    max_output_v: float = math.inf          # generator output window, |bias| + Vpp/2
    source: dict[str, str] = field(default_factory=dict)

    def describe(self) -> list[str]:
        s = self.source
        return [
            f"  pressure      <= {self.max_pressure_pa / MPA:g} MPa ({s.get('max_pressure_pa', '?')})",
            f"  coil current  <= {self.max_coil_current_a:g} A ({s.get('max_coil_current_a', '?')})",
            f"  drive         <= {self.max_vpp_v:g} Vpp ({s.get('max_vpp_v', '?')})",
            f"  frequency     {self.min_frequency_hz:g} .. {self.max_frequency_hz:g} Hz",
            f"  load mass     <= {self.max_load_kg:g} kg ({s.get('max_load_kg', '?')})",
            f"  sensor silent > {self.sensor_timeout_s:g} s trips (rig)",
        ]

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in (
            "max_pressure_pa", "max_coil_current_a", "max_vpp_v", "min_frequency_hz",
            "max_frequency_hz", "max_load_kg", "sensor_timeout_s", "max_output_v")}


def _pick(proto: float, rig: float, stricter: Callable[[float, float], float]) -> tuple[float, str]:
    v = stricter(proto, rig)
    if proto == rig:
        return v, "both"
    return v, ("protocol" if v == proto else "rig")


def effective_limits(plan: Any, config: Any) -> Limits:
    """The stricter of the plan's limits (`plan.limits_si`) and the rig file's hard limits
    (`config.limits`, MPa) for each quantity."""
    p = plan.limits_si
    r = config.limits
    src: dict[str, str] = {}
    vals: dict[str, float] = {}
    for name, pv, rv, fn in (
            ("max_pressure_pa", p["max_pressure_pa"], r.max_pressure_mpa * MPA, min),
            ("max_coil_current_a", p["max_coil_current_a"], r.max_coil_current_a, min),
            ("max_vpp_v", p["max_vpp_v"], r.max_vpp_v, min),
            ("min_frequency_hz", p["min_frequency_hz"], r.min_frequency_hz, max),
            ("max_frequency_hz", p["max_frequency_hz"], r.max_frequency_hz, min),
            ("max_load_kg", p["max_load_kg"], r.max_load_kg, min)):
        vals[name], src[name] = _pick(float(pv), float(rv), fn)
    gen = getattr(config, "generator", None)
    max_out = float(getattr(gen, "max_output_v", math.inf))
    return Limits(sensor_timeout_s=float(r.sensor_timeout_s), max_output_v=max_out, source=src,
                  **vals)


def check_plan(plan: Any, lim: Limits) -> None:
    """Raise LimitsError if any step's setpoints are outside the limits in force."""
    problems: list[str] = []
    for s in plan.steps:
        sp = s.setpoints
        what = []
        if sp.vpp_v > lim.max_vpp_v:
            what.append(f"vpp_v = {sp.vpp_v:g} V is above max_vpp_v = {lim.max_vpp_v:g} V "
                        f"({lim.source.get('max_vpp_v')})")
        if not lim.min_frequency_hz <= sp.frequency_hz <= lim.max_frequency_hz:
            what.append(f"frequency_hz = {sp.frequency_hz:g} Hz is outside "
                        f"{lim.min_frequency_hz:g}..{lim.max_frequency_hz:g} Hz")
        if sp.load_kg > lim.max_load_kg:
            what.append(f"load_kg = {sp.load_kg:g} kg is above max_load_kg = "
                        f"{lim.max_load_kg:g} kg ({lim.source.get('max_load_kg')})")
        peak = abs(sp.bias_v) + sp.vpp_v / 2
        if peak > lim.max_output_v + 1e-12:
            what.append(f"|bias| + Vpp/2 = {peak:g} V is beyond the generator's output window "
                        f"±{lim.max_output_v:g} V (rig file)")
        problems += [f"{s.describe()}: {w}" for w in what]
    if problems:
        more = f"\n... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise LimitsError("the protocol exceeds the rig's hard limits:\n"
                          + "\n".join(problems[:10]) + more)


# --------------------------------------------------------------------------------------------
# outcomes

class Trip(Exception):
    """A limit or a fault stopped the run (the rig was put in its safe state first)."""

    def __init__(self, kind: str, message: str, *, channel: str = "", value: float = math.nan,
                 limit: float = math.nan, units: str = "", t_s: float = math.nan,
                 step: int | None = None) -> None:
        self.kind, self.channel, self.value, self.limit = kind, channel, value, limit
        self.units, self.t_s, self.step = units, t_s, step
        self.safe_state_errors: list[str] = []
        self.safe_state: SafeStateReport | None = None     # the safe state this trip ran
        super().__init__(message)

    @property
    def reason(self) -> str:
        return f"trip: {self}"


def _safe_timing(rep: SafeStateReport) -> str:
    """'generator output off in 12 ms, amplifier standby in 45 ms' (from the trip's detection)."""
    def one(what: str, t: float | None) -> str:
        return f"{what} in {1e3 * t:.0f} ms" if t is not None else f"{what} NOT CONFIRMED"
    return (one("generator output off", rep.generator_off_s) + ", "
            + one("amplifier standby", rep.standby_s) + f" ({rep.attempts} requests)")


class Interrupted(Exception):
    """Ctrl-C (SIGINT) or SIGTERM."""


class RigStalled(RuntimeError):
    """The rig delivered no data for a long (wall) time: its clock or acquisition stopped."""


@dataclass
class RunOutcome:
    status: str                       # completed / aborted / failed
    reason: str
    path: Path | None
    steps_done: int
    n_steps: int
    trip: Trip | None = None
    error: BaseException | None = None
    traceback: str = ""
    safe_state_errors: list[str] = field(default_factory=list)
    by_hand: tuple[str, ...] = ()     # what the operator must do when the safe state failed
    cleanup_errors: list[str] = field(default_factory=list)
    wall_setup_s: float = math.nan    # session created, safe state, acquisition started
    wall_steps_s: float = math.nan    # first step begun .. last measurement done
    wall_cleanup_s: float = math.nan  # safe state, drain, session and rig closed
    wall_total_s: float = math.nan
    rig_steps_s: float = math.nan     # rig time from the first step's start to the last measurement
    results: list[dict[str, float]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == "completed"


# --------------------------------------------------------------------------------------------
# results

def step_results(window: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], t0: float,
                 t1: float, frequency_hz: float, area_m2: float) -> dict[str, float]:
    """The RESULTS of one step from its measure-window samples: channel -> (t, value, valid)."""
    def valid(ch: str) -> tuple[np.ndarray, np.ndarray]:
        if ch not in window:
            return np.empty(0), np.empty(0)
        t, v, ok = window[ch]
        sel = ok.astype(bool) & np.isfinite(v)
        return t[sel], v[sel]

    def peak(ch: str, scale: float = 1.0, absolute: bool = False) -> float:
        _, v = valid(ch)
        if not v.size:
            return math.nan
        return float((np.abs(v) if absolute else v).max()) / scale

    def mean(ch: str, scale: float = 1.0) -> float:
        _, v = valid(ch)
        return float(v.mean()) / scale if v.size else math.nan

    tx, x = valid("x_L")
    flow, cycles = flow_from_displacement(tx, x, t0, t1, frequency_hz, area_m2)
    n = sum(int(w[0].size) for w in window.values())
    bad = sum(int(w[2].size - np.count_nonzero(w[2])) for w in window.values())
    return {
        "flow_lpm": flow * M3S_TO_LPM,
        "flow_meter_lpm": mean("flow", 1.0 / M3S_TO_LPM),
        "p_ch_peak_mpa": peak("p_ch", MPA), "p_h_peak_mpa": peak("p_h", MPA),
        "p_h_mean_mpa": mean("p_h", MPA), "p_acc_mean_mpa": mean("p_acc", MPA),
        "i_peak_a": peak("i_coil", absolute=True),
        "flow_cycles": float(cycles), "measure_samples": float(n), "invalid_samples": float(bad),
    }


def _f(x: float, fmt: str) -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, fmt)


def format_step_line(step: Any, n_steps: int, r: dict[str, float], status: str = "") -> str:
    """One line per step: setpoints with units, mean flow, peak pressures, peak current."""
    sp = step.setpoints
    w = len(str(n_steps))
    head = (f"[{step.index + 1:>{w}}/{n_steps}] {sp.frequency_hz:g} Hz  {sp.vpp_v:g} Vpp  "
            f"bias {sp.bias_v:g} V  acc {sp.accumulator_mpa:g} MPa  load {sp.load_kg:g} kg")
    tail = (f"flow {_f(r.get('flow_lpm'), '.3f')} L/min (meter {_f(r.get('flow_meter_lpm'), '.3f')})"
            f"  peak p_ch {_f(r.get('p_ch_peak_mpa'), '.3f')} MPa"
            f"  p_h {_f(r.get('p_h_peak_mpa'), '.3f')} MPa  i {_f(r.get('i_peak_a'), '.2f')} A")
    if r.get("flow_model_lpm") is not None and "flow_model_lpm" in r:
        if r.get("model_complete", 1.0) >= 1.0:
            tail += (f"  | model {_f(r.get('flow_model_lpm'), '.3f')} L/min, error "
                     f"{_f(r.get('flow_error_pct'), '+.1f')} %")
        else:
            tail += "  | model incomplete (the twin did not catch up)"
    line = f"{head}  ->  {tail}"
    if status and status != "completed":
        line += f"  [{status}]"
    return line


# --------------------------------------------------------------------------------------------
# the runner

class _Chan:
    """What the runner knows about one channel while running."""
    __slots__ = ("name", "units", "last_t", "last_valid_t", "dt", "buf", "kind", "limit",
                 "absolute", "win")

    def __init__(self, name: str, units: str, t_start: float) -> None:
        self.name, self.units = name, units
        self.last_t = -math.inf            # newest sample time
        self.last_valid_t = t_start        # newest valid sample (silence is judged from here)
        self.dt = math.nan                 # sample interval estimate
        self.buf: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []   # not yet written
        self.win: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []   # measure window
        self.kind = ""                     # 'pressure' | 'current' | ''
        self.limit = math.inf
        self.absolute = False


def _default_confirm(text: str) -> bool:
    import click
    return bool(click.confirm(text, default=True))


class Runner:
    """Runs one plan on one (opened, connected) rig. `run()` never raises for a trip, a Ctrl-C or
    an instrument failure: it returns a RunOutcome (and the session says the same).

    out_dir: where the session goes (created if missing). yes: answer operator prompts on a real
    rig without asking. confirm(text) -> bool: how a person is asked (default click.confirm).
    echo(line): result and status lines (default: stdout, above the progress bar). progress: a
    tqdm bar on stderr (None: only if stderr is a terminal). close_rig: close the rig at the end.
    """

    def __init__(self, plan: Any, rig: RigLike, *, out_dir: str | os.PathLike = "sessions",
                 yes: bool = False, confirm: Callable[[str], bool] | None = None,
                 echo: Callable[[str], None] | None = None, progress: bool | None = None,
                 params_text: str | None = None, area_m2: float | None = None,
                 close_rig: bool = True, handle_signals: bool = True,
                 write_interval_s: float = 0.25, check_interval_s: float = 0.1,
                 stall_timeout_s: float = 10.0, poll_s: float | None = None,
                 attrs: dict[str, Any] | None = None, live: Any = None) -> None:
        self.plan = plan
        self.live = live                    # rig.live.residuals.Live: the twin and the rerun stream, or None
        self._live_seen = 0                 # live events already acted on
        self._ended: set[int] = set()       # steps whose summary row is written
        self._closing_busy = False          # a forced close is waiting for the twin
        self._closing_deadline: float | None = None
        self._live_buf: dict[tuple[int, str, str], list] = {}   # twin blocks not yet written
        self._results_units = dict(RESULTS)
        if live is not None:
            from rig.live.residuals import RESULT_UNITS
            self._results_units.update(RESULT_UNITS)
        self.rig = rig
        self.out_dir = Path(out_dir)
        self.yes = yes
        self.confirm = confirm or _default_confirm
        self._echo = echo
        self.progress = progress
        self.close_rig = close_rig
        self.handle_signals = handle_signals
        self.write_interval_s = write_interval_s
        self.check_interval_s = check_interval_s
        self.stall_timeout_s = stall_timeout_s
        self.virtual = bool(getattr(rig.clock, "virtual", False))
        # wall nap between polls: 20 ms in real time (a sample is checked at most ~20 ms after it
        # arrives; polling every 5 ms cost the rig's process 0.1 core for nothing); 10 ms in
        # virtual time, where polling more often only slows the plant down
        self.poll_s = poll_s if poll_s is not None else (0.01 if self.virtual else 0.02)
        self.extra_attrs = dict(attrs or {})
        self.limits = effective_limits(plan, rig.config)
        check_plan(plan, self.limits)
        self.simulated = bool(getattr(rig, "simulated", False))
        if params_text is None or area_m2 is None:
            from model import load_params
            from model.params import ParameterSet
            if params_text is None:
                params_text = ParameterSet().to_yaml()
            if area_m2 is None:
                area_m2 = float(load_params().A_L)
        self.params_text = params_text
        self.area_m2 = float(area_m2)
        # run state
        self.session: Any = None
        self._chans: dict[str, _Chan] = {}
        self._open_step: int | None = None
        self._open_results: dict[str, float] | None = None
        self._t_end = math.inf             # current step's end of measurement (split point)
        self._win: tuple[float, float] | None = None
        self._drive_on = False
        self._last_safe: SafeStateReport | None = None
        self._invalid: dict[int, list[str]] = {}  # step -> channels with no valid sample
        self._by_hand: dict[str, None] = {}  # what the operator must do (ordered, no repeats)
        self._drive = (0.0, 0.0, 0.0)      # last applied (frequency, vpp, offset)
        self._stop_signal = 0
        self._stop_reason = ""
        self._last_write = 0.0
        self._last_check = -math.inf        # wall time of the last rig.check()
        self._last_check_rig = -math.inf    # and its rig time: whichever is 0.1 s old first
        self._last_data_wall = time.monotonic()
        self._bar: Any = None
        self._bar_last = -math.inf
        self._bar_step = -1
        self._done_s = 0.0                 # planned rig seconds of the steps done
        self._step_t0 = 0.0
        self._steps_done = 0
        self.results: list[dict[str, float]] = []
        self.timeline: list[tuple[str, int | None, float, float]] = []
        self._apply_cost = 0.0              # rig seconds one generator setting takes (smoothed)
        self._closing: tuple[int, float, dict[str, float], Any] | None = None
        self._in_ramp = False
        self._declared: dict[str, str] = dict(rig.channels)
        self._t_start = 0.0

    # ---------------------------------------------------------------- output
    def echo(self, line: str) -> None:
        if self._echo is not None:
            self._echo(line)
            return
        try:
            from tqdm import tqdm
            tqdm.write(line, file=sys.stdout)
        except Exception:  # noqa: BLE001
            print(line)
        sys.stdout.flush()

    def _bar_open(self) -> None:
        show = self.progress if self.progress is not None else sys.stderr.isatty()
        if not show:
            return
        from tqdm import tqdm
        self._bar = tqdm(total=round(self.plan.total_s, 3), unit="s", file=sys.stderr,
                         leave=False, mininterval=0.25, dynamic_ncols=True,
                         bar_format="{desc} |{bar}| {n:.1f}/{total:.1f} s")

    def _bar_update(self, step: Any, t_now: float) -> None:
        if self._bar is None:
            return
        wall = time.monotonic()
        # a terminal is slow: 4 updates a second, and one at each new step
        if wall - self._bar_last < 0.25 and step.index == self._bar_step:
            return
        self._bar_last, self._bar_step = wall, step.index
        into = min(max(t_now - self._step_t0, 0.0), step.duration_s)
        done = min(self._done_s + into, self.plan.total_s)
        left = max(self.plan.total_s - done, 0.0)
        self._bar.n = round(done, 3)
        self._bar.set_description_str(f"step {step.index + 1}/{len(self.plan.steps)}, "
                                      f"{left:.1f} s of rig time left", refresh=False)
        self._bar.refresh()

    # ---------------------------------------------------------------- signals
    def _on_signal(self, signum: int, frame: Any) -> None:
        self._stop_signal += 1
        if self._stop_signal == 1:
            self._stop_reason = ("interrupted by operator" if signum == signal.SIGINT
                                 else f"terminated ({signal.Signals(signum).name})")
            msg = ("\nstopping: putting the rig in its safe state and closing the session "
                   "(Ctrl-C again will not skip it)\n")
        else:
            msg = "\nstill stopping: the safe state and the cleanup always run\n"
        try:
            os.write(2, msg.encode())
        except OSError:
            pass

    def _install_signals(self) -> dict[int, Any]:
        old: dict[int, Any] = {}
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return old
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old[sig] = signal.signal(sig, self._on_signal)
            except (ValueError, OSError):
                pass
        return old

    # ---------------------------------------------------------------- data path
    def _now(self) -> float:
        return float(self.rig.clock.now())

    def _chan(self, name: str, units: str) -> _Chan:
        c = self._chans.get(name)
        if c is None:              # a channel the rig did not announce: track it, don't write it
            c = self._chans[name] = _Chan(name, units, self._t_start)
            self._classify(c)
        return c

    def _classify(self, c: _Chan) -> None:
        if c.units == "Pa" and c.name.startswith("p_"):
            c.kind, c.limit = "pressure", self.limits.max_pressure_pa
        elif c.name.startswith("i_coil") or (c.units == "A" and c.name.startswith("i")):
            c.kind, c.limit, c.absolute = "current", self.limits.max_coil_current_a, True

    def _trip_now(self, trip: Trip) -> Trip:
        """Safe state first, record second (the caller raises the trip)."""
        trip.safe_state_errors = self._safe_state()
        trip.safe_state = self._last_safe
        if trip.step is None:
            trip.step = self._open_step
        return trip

    def _poll(self) -> int:
        """Read every block that arrived, check each sample, buffer it for the session.
        Raises Trip (after the safe state) or Interrupted."""
        rig = self.rig
        for kind, message, t_s in rig.take_events():   # e.g. a CAN node's EMCY, as read
            self.session.event(kind, message, t_s=t_s, step=self._open_step)
        try:
            blocks = rig.read_blocks()
        except Exception as e:
            if _is_instrument_error(e):
                raise self._trip_now(Trip("instrument fault", f"instrument fault: {e}",
                                          t_s=self._now())) from e
            raise
        n_new = 0
        worst: tuple[float, _Chan, float] | None = None     # earliest over-limit sample
        for b in blocks:
            m = len(b.t_s)
            if not m:
                continue
            n_new += m
            c = self._chan(b.channel, b.units)
            if c.kind:
                v = b.value
                vv = np.abs(v) if c.absolute else v
                over = b.valid & np.isfinite(v) & (vv > c.limit)
                if over.any():
                    k = int(np.argmax(over))
                    if worst is None or b.t_s[k] < worst[0]:
                        worst = (float(b.t_s[k]), c, float(v[k]))
        if worst is not None:
            t, c, v = worst
            what = "over-pressure" if c.kind == "pressure" else "over-current"
            lim_name = "max_pressure" if c.kind == "pressure" else "max_coil_current"
            src = self.limits.source.get("max_pressure_pa" if c.kind == "pressure"
                                         else "max_coil_current_a", "")
            if c.kind == "pressure":
                msg = (f"{what}: {c.name} = {v / MPA:.4g} MPa > {lim_name} {c.limit / MPA:g} MPa "
                       f"({src}) at t = {t:.4f} s")
                trip = Trip(what, msg, channel=c.name, value=v, limit=c.limit, units="Pa", t_s=t)
            else:
                msg = (f"{what}: {c.name} = {v:.4g} A (|i| > {lim_name} {c.limit:g} A, {src}) "
                       f"at t = {t:.4f} s")
                trip = Trip(what, msg, channel=c.name, value=v, limit=c.limit, units="A", t_s=t)
            self._trip_now(trip)      # safe state AT ONCE, before anything is written
            self._ingest(blocks)
            raise trip
        self._ingest(blocks)
        if self.live is not None:
            self._live_poll(blocks)
        wall = time.monotonic()
        if n_new:
            self._last_data_wall = wall
        elif wall - self._last_data_wall > self.stall_timeout_s:
            raise RigStalled(f"the rig delivered no data for {self.stall_timeout_s:g} s (wall "
                             f"time); rig clock at {self._now():.3f} s")
        self._check_silence()
        t_rig = self._now()
        if (wall - self._last_check >= self.check_interval_s
                or t_rig - self._last_check_rig >= self.check_interval_s):
            self._last_check, self._last_check_rig = wall, t_rig
            try:
                rig.check()
            except Exception as e:
                if _is_instrument_error(e):
                    ch = getattr(e, "channel", "")
                    kind = "sensor silent" if type(e).__name__ == "SensorSilent" else "instrument fault"
                    raise self._trip_now(Trip(kind, f"{kind}: {e}", channel=ch,
                                              t_s=self._now())) from e
                raise
        if self._stop_signal:
            raise Interrupted(self._stop_reason or "interrupted by operator")
        if wall - self._last_write >= self.write_interval_s:
            self._write_pending(self._t_end)     # what is past this step's end waits for the next
        return n_new

    # ---------------------------------------------------------------- the live twin
    def _live_write(self, out: list) -> None:
        """Buffer the twin's model and residual blocks for their step of the session; they are
        written with the measured data (every write_interval_s), one append per channel: written
        block by block (~3000 appends/s, each holding the GIL) they starved acquisition."""
        for kind, i, b in out:
            if len(b.t_s) and b.channel in self.live.channels:
                if i in self._ended:                # past its step's end: the next step's ramp
                    self.live.late_blocks += 1
                    continue
                self._live_buf.setdefault((i, kind, b.channel), []).append((b.t_s, b.value, b.valid))

    def _live_flush(self, only_step: int | None = None) -> None:
        if self.session is None:
            return
        for key in [k for k in self._live_buf if only_step is None or k[0] == only_step]:
            i, kind, ch = key
            parts = self._live_buf.pop(key)
            try:
                self.session.write_block(i, kind, ch, np.concatenate([p[0] for p in parts]),
                                         np.concatenate([p[1] for p in parts]),
                                         np.concatenate([p[2] for p in parts]))
            except Exception as e:  # noqa: BLE001 - the model's data may be lost, never the measurement
                self._live_write_errors = getattr(self, "_live_write_errors", 0) + 1
                if self._live_write_errors == 1:
                    self.echo(f"warning: model data not written: {type(e).__name__}: {e}")

    def _live_events(self) -> None:
        """Residual windows to the session; warnings printed; an abort band trips the rig."""
        live = self.live
        for e in live.events[self._live_seen:]:
            self._live_seen += 1
            if e.level == "abort":
                raise self._trip_now(Trip("residual", f"residual interlock: {e.message} at t = "
                                          f"{e.t_s:.4f} s", channel=e.channel, value=e.value,
                                          limit=e.limit, units="", t_s=e.t_s))
            self.session.event("residual_warning", e.message, t_s=e.t_s, step=e.step)
            self.echo(f"  warning: {e.message}")

    def _live_poll(self, blocks: list[Any]) -> None:
        self.live.measured(self.plan.steps[self._open_step] if self._open_step is not None
                           else None, blocks)
        now = time.monotonic()
        if now - getattr(self, "_live_polled", 0.0) >= 0.05:     # the twin's answers: 20 Hz
            self._live_polled = now
            self._live_write(self.live.poll())
            self._live_events()

    def _live_windows(self, i: int) -> None:
        """The step's residual windows as one event (a JSON list of rows): one flush per step."""
        rows = [r for r in self.live.windows if r["step"] == i]
        if rows:
            self.session.event("residual_windows", _json(rows), t_s=rows[-1]["t1_s"], step=i)

    def _live_results(self, step: Any, wait_s: float) -> dict[str, float]:
        r, out = self.live.step_result(step, wait_s)
        self._live_write(out)
        self._live_events()
        return r

    def _ingest(self, blocks: list[Any]) -> None:
        win = self._win
        for b in blocks:
            m = len(b.t_s)
            if not m:
                continue
            c = self._chan(b.channel, b.units)
            t, v, ok = b.t_s, b.value, b.valid
            c.buf.append((t, v, ok))
            # sample interval: the mean over a block of several samples, smoothed; the gap
            # before a one-sample block only while nothing better is known. A gap (a stall of
            # the SYNC) must never enter it: a one-sample block after one once made every CAN
            # channel look 'slow', and the step ended before its samples had come
            if m >= 3:
                new = float(np.median(np.diff(t)))       # (a gap inside the block: one diff)
            elif m == 2 and not math.isfinite(c.dt):
                new = float(t[1] - t[0])
            elif m == 1 and not math.isfinite(c.dt) and math.isfinite(c.last_t) and t[-1] > c.last_t:
                new = float(t[-1] - c.last_t)
            else:
                new = math.nan
            if math.isfinite(new):
                # a block's median spacing well below the estimate: the estimate came from a gap
                # (a first one-sample block): take the block's
                c.dt = new if not math.isfinite(c.dt) or (m >= 3 and new < 0.5 * c.dt) \
                    else 0.7 * c.dt + 0.3 * new
            c.last_t = max(c.last_t, float(t[-1]))
            good = ok & np.isfinite(v)
            if good.any():
                c.last_valid_t = max(c.last_valid_t, float(t[good][-1]))
            if win is not None:
                sel = (t >= win[0]) & (t < win[1])
                if sel.any():
                    c.win.append((t[sel], v[sel], ok[sel]))

    def _check_silence(self) -> None:
        # reference: rig time now (real time); in virtual time the data's own frontier, as the
        # virtual clock may run ahead of what the runner has read (stalls: the wall watchdog)
        if self.virtual:
            ref = max((c.last_t for c in self._chans.values()), default=-math.inf)
            if not math.isfinite(ref):
                return
        else:
            ref = self._now()
        for c in self._chans.values():
            # a channel the limits are checked on (pressures, coil current) must keep giving
            # *valid* samples: flagged ones cannot be checked; the others must keep giving samples
            # (a reading flagged invalid is a sample; a lost instrument shows in rig.check())
            last = c.last_valid_t if c.kind else max(c.last_t, self._t_start)
            silent = ref - last
            timeout = self._silence_s(c.name)
            if silent > timeout:
                what = "no valid reading" if c.kind else "no reading"
                raise self._trip_now(Trip(
                    "sensor silent", f"sensor silent: {c.name}: {what} for {silent:.3f} s "
                    f"(sensor_timeout_s {timeout:g} s) at t = {ref:.4f} s", channel=c.name,
                    value=silent, limit=timeout, units="s", t_s=ref))

    def _silence_s(self, channel: str) -> float:
        """How long a channel may be silent: the rig's sensor_timeout_s; for a polled instrument
        (the flow meter) at least one request timeout plus two poll periods, so that one missed
        reply does not trip (five in a row are the poller's fault)."""
        t = self.limits.sensor_timeout_s
        fm = self.rig.config.flowmeter
        if channel in ("flow", "volume"):
            t = max(t, float(fm.timeout_s) + 2.0 / float(fm.poll_hz))
        return t

    def _frontier(self, slow: bool) -> float:
        """Rig time up to which the channels' data have arrived: each channel's newest sample
        plus its sample interval (channels not heard yet are left out). slow=False: only the
        channels sampled every 20 ms or faster (the flow meter, polled at ~15 Hz, is not)."""
        f = math.inf
        for c in self._chans.values():
            if math.isfinite(c.last_t) and math.isfinite(c.dt) and (slow or c.dt <= 0.02):
                f = min(f, c.last_t + c.dt)
        return f

    def _reached(self, T: float, slow: bool = False) -> bool:
        # the fast channels (CAN, coil current) are always waited for until they reach T,
        # however late (the SYNC master may run up to 0.25 s behind before it skips slots; a
        # silent channel trips on its own). Before, any channel past T plus 0.1 s ended the
        # wait, so CAN samples running 0.2 s late went to the next step's group
        fast = self._frontier(False)
        if math.isfinite(fast) and fast < T - 1e-9:
            return False
        f = fast if not slow else self._frontier(True)
        if math.isfinite(f) and f >= T - 1e-9:
            return True
        # a slow channel (the flow meter) may be late: at the end of a measurement it is waited
        # for, but not more than 0.1 s of rig time (a silent one trips on its own)
        newest = max((c.last_t for c in self._chans.values()), default=-math.inf)
        return slow and newest >= T and self._now() >= T + 0.1

    def _wait_clock(self, T: float, step: Any) -> None:
        """Poll until the rig clock reaches T (ramp and settle: time passing is all they need;
        the data keep being checked and written meanwhile)."""
        while True:
            self._poll()
            now = self._now()
            self._bar_update(step, min(now, T))
            if now >= T - 1e-9:
                return
            time.sleep(min(self.poll_s, max(T - now, 0.0)) if not self.virtual else self.poll_s)

    def _wait_until(self, T: float, step: Any, slow: bool = False) -> None:
        """Poll until the data reach rig time T (never a wall sleep to wait for rig time)."""
        while True:
            self._poll()
            self._bar_update(step, min(self._now(), T))
            if self._reached(T, slow):
                return
            # a short wall nap between polls (never to wait for rig time): polling flat out
            # would take the GIL from the acquisition threads and slow the rig down
            time.sleep(self.poll_s)

    def _write_pending(self, until: float = math.inf) -> None:
        """Write the buffered samples with t < until to the open step; keep the rest. The
        step before it, if it is still being closed, gets its samples first."""
        if self._in_ramp:                   # not while the generator is being stepped
            return
        self._last_write = time.monotonic()
        self._finish_closing()
        if self._open_step is not None:
            self._write_to(self._open_step, until)
        if self.live is not None:
            self._live_flush()

    def _finish_closing(self, force: bool = False, poll: bool = True) -> None:
        """End the previous step: its samples (t < its end of measurement), its summary row
        (flushed), its result line. Deferred from the end of its measurement to the next step's
        first write after its ramp (or before its prompts), so that the drive change of the next
        step is not held up by the writing: the settle has the time. With the twin, the step also
        waits for the twin's result: at each poll (never holding acquisition back) up to a
        deadline; force=True waits for it now, polling the rig meanwhile (poll=False: without,
        after the safe state), and marks it model-incomplete if it does not come."""
        if self._closing is None or self._closing_busy:
            return
        i, t_end, results, step = self._closing
        # its samples first, whether or not the twin's result has come: the caller writes what
        # is left to the open step (a step waiting for the twin once lost its later samples to
        # the next step's group)
        self._write_to(i, t_end)
        if self.live is not None and "flow_model_lpm" not in results:
            ready = self.live.result_ready(step)
            self._live_write(self.live.take_pending())
            deadline = self._closing_deadline
            if deadline is None:
                deadline = self._closing_deadline = time.monotonic() + max(3.0, step.measure_s)
            if not ready and force:
                deadline = max(deadline, time.monotonic() + 5.0)
                self._closing_busy = True
                try:
                    while not ready and time.monotonic() < deadline:
                        if poll:
                            self._poll()
                        time.sleep(self.poll_s)
                        ready = self.live.result_ready(step)
                        self._live_write(self.live.take_pending())
                finally:
                    self._closing_busy = False
            if not ready and not force and time.monotonic() < deadline:
                return
            results.update(self._live_results(step, wait_s=0.0))
        self._closing = None
        self._closing_deadline = None
        if self.live is not None:
            self.live.sweep_point(self._sweep_axis(), getattr(step.setpoints, self._sweep_axis()),
                                  results.get("flow_lpm", math.nan),
                                  results.get("flow_model_lpm", math.nan))
        self._write_to(i, t_end)
        if self.live is not None:
            self._live_flush(i)
            self._live_windows(i)
        self._ended.add(i)
        st = "invalid_data" if i in self._invalid else "completed"
        self.session.end_step(i, st, results=results, t_s=t_end,
                              reason="" if st == "completed" else
                              f"no valid {', '.join(self._invalid[i])}")
        self._steps_done += 1
        self.echo(format_step_line(step, len(self.plan.steps), results, st))

    def _acquisition_event(self, s: Any, t_now: float) -> None:
        """What acquisition delivered and lost, into /events; a line on the terminal if the CAN
        side fell behind or lost samples (the samples are flagged or absent, never invented)."""
        d = self.rig.acquisition_stats()
        s.event("acquisition", _json(d), t_s=t_now)
        sent, skipped, missing = d["can_sync_sent"], d["can_sync_skipped"], d["can_missing"]
        if skipped or missing:
            total = sent + skipped
            self.echo(f"warning: acquisition fell behind: {sent} of {total} CAN SYNC slots sent "
                      f"({100.0 * sent / max(total, 1):.1f} %), {missing} sensor samples missing "
                      f"(flagged invalid); this machine is short of CPU for the rig")
        elif sent:
            on_time, slots = d.get("can_sync_on_time", sent), d.get("can_sync_slots", sent)
            self.echo(f"acquisition: {sent} CAN SYNCs ({100.0 * on_time / max(slots, 1):.2f} % "
                      f"within half a period of their slot), none skipped, no sample missing")

    def _live_close(self, s: Any) -> None:
        """The last step's sweep point, then stop the twin and the stream; their statistics
        (the twin's largest lag, its errors, what the stream sent and dropped) go in /events."""
        if self.results and self._open_results is not None:
            step = self.plan.steps[-1] if self._steps_done == len(self.plan.steps) else None
            if step is not None:
                self.live.sweep_point(self._sweep_axis(), getattr(step.setpoints, self._sweep_axis()),
                                      self._open_results.get("flow_lpm", math.nan),
                                      self._open_results.get("flow_model_lpm", math.nan))
        stats = self.live.close()
        s.event("twin", _json(stats), t_s=self._now())
        self.live_stats = stats

    def _sweep_axis(self) -> str:
        """The setpoint that varies most across the plan (the sweep curve's x)."""
        ax = getattr(self, "_axis", None)
        if ax is None:
            names = ("frequency_hz", "load_kg", "vpp_v", "accumulator_pa", "bias_v")
            ax = max(names, key=lambda n: len({getattr(st.setpoints, n) for st in self.plan.steps}))
            self._axis = ax
        return ax

    def _write_to(self, i: int, until: float) -> None:
        if self.session is None:
            return
        for c in self._chans.values():
            if not c.buf:
                continue
            if c.name not in self._declared:     # checked, but the session has no place for it
                c.buf = []
                continue
            t = np.concatenate([x[0] for x in c.buf])
            v = np.concatenate([x[1] for x in c.buf])
            ok = np.concatenate([x[2] for x in c.buf])
            if math.isfinite(until):
                k = int(np.searchsorted(t, until, side="left"))
                c.buf = [(t[k:], v[k:], ok[k:])] if k < t.size else []
                t, v, ok = t[:k], v[:k], ok[:k]
            else:
                c.buf = []
            if t.size:
                self.session.write_block(i, "channels", c.name, t, v, ok)

    # ---------------------------------------------------------------- rig actions
    def _safe_state(self) -> list[str]:
        try:
            rep = self.rig.safe_state()
        except Exception as e:  # noqa: BLE001 - safe_state never raises, but be sure
            rep = SafeStateReport(errors=(f"safe_state raised {type(e).__name__}: {e}",),
                                  generator_off_s=None, standby_s=None)
        self._drive_on = False
        self._last_safe = rep
        self._by_hand.update(dict.fromkeys(rep.by_hand))
        return list(rep.errors)

    def _rig_call(self, what: str, fn: Callable[..., Any], *a: Any) -> Any:
        try:
            return fn(*a)
        except Exception as e:
            if _is_instrument_error(e):
                raise self._trip_now(Trip("instrument fault", f"instrument fault ({what}): {e}",
                                          t_s=self._now())) from e
            raise

    @contextlib.contextmanager
    def _frozen(self) -> Iterator[float]:
        """On a virtual clock: rig time stands still while the instruments are set (a drive
        change is an instant in rig time, the one the twin is told). Otherwise a loaded
        machine's stall between the setting and the runner's reading of the clock let virtual
        time run on, and the twin took a drive change up to 0.7 s late (every x_L sample of the
        step then fell before its reference). Yields the rig time now."""
        if not self.virtual:
            yield self._now()
            return
        t = self._now()
        self.rig.clock.hold("runner-apply", t)
        try:
            yield t
        finally:
            self.rig.clock.release("runner-apply")

    def _apply(self, f: float, vpp: float, off: float) -> float:
        """Set the generator, check the read-back against the limits; -> the rig time applied."""
        t_a = self._now()
        with self._frozen():
            got = self._rig_call("apply_drive", self.rig.apply_drive, f, vpp, off)
        cost = max(self._now() - t_a, 0.0)
        self._apply_cost = cost if self._apply_cost == 0 else 0.7 * self._apply_cost + 0.3 * cost
        # the generator's read-back, never the command in its place (a read-back that is not
        # there is the driver's error, raised there)
        t, g_vpp, g_f = float(got.t_s), float(got.vpp_v), float(got.frequency_hz)
        lim = self.limits
        if g_vpp > lim.max_vpp_v * (1 + 1e-9) + 1e-9 or g_f > lim.max_frequency_hz * (1 + 1e-9):
            raise self._trip_now(Trip(
                "generator", f"generator read back {g_f:g} Hz, {g_vpp:g} Vpp: beyond the limits "
                f"in force (max_vpp_v {lim.max_vpp_v:g} V, max_frequency_hz "
                f"{lim.max_frequency_hz:g} Hz) at t = {t:.4f} s", channel="generator",
                value=g_vpp, limit=lim.max_vpp_v, units="V", t_s=t))
        self._drive = (f, vpp, off)
        return t

    def _ramp(self, step: Any, ramp_s: float) -> float:
        """From the previous drive to this step's over ramp_s (switching the drive on, on the
        first step, is part of it); -> the rig time the ramp ends."""
        f1, v1, b1 = step.setpoints.drive()
        t0 = self._now()
        if not self._drive_on:
            # from (almost) zero amplitude at the new frequency; output on once that is set
            if ramp_s > 0:
                self._apply(f1, min(RAMP_MIN_VPP, v1), 0.0)
            else:
                self._apply(f1, v1, b1)
            with self._frozen():
                self._rig_call("drive_on", self.rig.drive_on)
            self._drive_on = True
            self.session.event("drive", "drive on (amplifier enabled, generator output on)",
                               t_s=self._now(), step=step.index)
        f0, v0, b0 = self._drive
        if (f0, v0, b0) == (f1, v1, b1):
            return max(t0 + ramp_s, self._now()) if ramp_s > 0 else self._now()
        if ramp_s <= 0:
            return self._apply(f1, v1, b1)
        # one setting every RAMP_DT_S, but never closer than 1.5x what one setting takes (the
        # generator's settings are serial round trips: ~10-40 ms each), 2..RAMP_MAX_STEPS of them
        ta = self._now()
        left = max(t0 + ramp_s - ta, 0.0)
        dt = max(RAMP_DT_S, 1.5 * self._apply_cost)
        n = int(min(RAMP_MAX_STEPS, max(2, math.floor(left / dt + 1e-9))))
        for k in range(1, n + 1):
            if k > 1:
                self._wait_clock(ta + (k - 1) * left / n, step)
            a = k / n
            t_last = self._apply(f0 + (f1 - f0) * a, v0 + (v1 - v0) * a, b0 + (b1 - b0) * a)
        return max(t0 + ramp_s, t_last)

    def _prompts(self, step: Any) -> bool:
        """Handle the operator prompts of a step; -> whether the drive was switched off."""
        drive_was_off = False
        for p in step.prompts:
            if self.simulated:
                fn = self.rig.set_load if p.quantity == "load_kg" else self.rig.set_accumulator
                self._rig_call(f"set {p.quantity}", fn, p.value)
                self.echo(f"  operator: {p.text} (simulated rig: set directly, answered automatically)")
                self.session.event("prompt", f"{p.text}: set on the simulated plant",
                                   t_s=self._now(), step=step.index)
                continue
            if self._drive_on:
                self._rig_call("drive_off", self.rig.drive_off)
                self._drive_on = False
                drive_was_off = True
                self.session.event("drive", "drive off for an operator action", t_s=self._now(),
                                   step=step.index)
            if self.yes:
                self.echo(f"  operator: {p.text} (answered yes: --yes)")
                self.session.event("prompt", f"{p.text}: answered by --yes", t_s=self._now(),
                                   step=step.index)
                continue
            if self._bar is not None:
                self._bar.clear()
            answer = self._ask(step, f"  operator: {p.text}. Done?")
            if not answer:
                self.session.event("prompt", f"{p.text}: declined", t_s=self._now(), step=step.index)
                raise Interrupted(f"operator declined: {p.text}")
            self.session.event("prompt", f"{p.text}: confirmed by the operator", t_s=self._now(),
                               step=step.index)
        return drive_was_off

    def _ask(self, step: Any, text: str) -> bool:
        """Ask in a helper thread while acquisition keeps being checked here."""
        box: dict[str, Any] = {}

        def ask() -> None:
            try:
                box["answer"] = bool(self.confirm(text))
            except BaseException as e:  # noqa: BLE001 - EOF / Abort: not confirmed
                box["answer"] = False
                box["error"] = e
        th = threading.Thread(target=ask, name="operator-prompt", daemon=True)
        th.start()
        while th.is_alive():
            self._poll()
            time.sleep(0.01)
        return bool(box.get("answer"))

    # ---------------------------------------------------------------- one step
    def _mark(self, what: str, step: int | None = None) -> None:
        """The run's timeline (what, step, wall, rig time): where the time goes."""
        self.timeline.append((what, step, time.monotonic(), self._now()))

    def _run_step(self, step: Any, last: bool) -> None:
        s = self.session
        i = step.index
        self._step_t0 = self._now()
        self._mark("step", i)
        s.begin_step(i, t_s=self._step_t0)
        # the session's statistics: nothing counts until the measure start is known (from
        # begin_measure(t_m0) on, samples with t >= t_m0 count; the split at t_m1 ends it)
        s.begin_measure(i, t_s=math.inf)
        self._open_step, self._open_results = i, None
        self._t_end, self._win = math.inf, None
        for c in self._chans.values():
            c.win = []
        if step.prompts:                        # the previous step's line before the prompts
            self._finish_closing(force=True)
        was_off = self._prompts(step)
        if self.simulated:
            self._rig_call("recentre", self.rig.recentre)
        self._mark("ramp", i)
        ramp_s = step.ramp_s
        if was_off:     # back on from zero after an operator action: ramp, inside the settle
            ramp_s = max(ramp_s, min(float(getattr(self.plan.protocol.defaults, "ramp_s", 0.0)),
                                     step.settle_s))
        t_change = self._now()                  # the settle counts from the drive change on
        self._in_ramp = True                    # writing waits: the settle has time for it
        try:
            t_ramp_end = self._ramp(step, ramp_s)
        finally:
            self._in_ramp = False
        t_m0 = max(t_change + step.settle_s, t_ramp_end)
        t_m1 = t_m0 + step.measure_s
        self._win, self._t_end = (t_m0, t_m1), t_m1
        s.begin_measure(i, t_s=t_m0)
        if self.live is not None:
            f, vpp, off = self._drive
            self.live.begin_step(step, {"frequency_hz": f, "vpp_v": vpp, "offset_v": off,
                                        "gain": float(self.rig.config.amplifier.gain)},
                                 t_ramp_end)
            self.live.begin_measure(step, t_m0, t_m1)
        self._mark("settle", i)
        self._wait_clock(t_m0, step)            # settle
        self._mark("measure", i)
        self._wait_until(t_m1, step, slow=True)  # measure: every channel, the flow meter too
        self._mark("measured", i)
        results = self._results(step)
        self._check_invalid(i, t_m0, t_m1)
        if self.live is not None:
            self.live.end_measure(step, t_m0, t_m1)
            if last:        # nothing follows: give the twin a moment to finish the last step
                # on a virtual clock, hold it meanwhile: time running on for nothing took both
                # cores from the (low-priority) twin, which then missed its 5 s (seen in 1 of 4
                # --fast runs once the amplifier's stream no longer paced the clock)
                hold = getattr(self.rig.clock, "hold", None) if self.virtual else None
                if hold is not None:       # (past the window by a few samples: the twin
                    hold("runner-twin", max(self._now(), t_m1 + 0.02))   # needs one after it)
                try:
                    # the twin's model must reach the window's end: it runs on the measured
                    # samples, and the window ends between two of them (the last one read may be
                    # up to a sample interval before it), so read on until a sample past it
                    self._wait_until(t_m1 + 0.002, step)
                    results.update(self._live_results(step, wait_s=5.0))
                finally:
                    if hold is not None:
                        self.rig.clock.release("runner-twin")
        self._done_s += step.duration_s
        self.results.append(results)
        if last:
            # keep the step open: the samples up to the safe state go in it too, but no longer
            # count towards its statistics (begin_measure(inf): "from t = inf on")
            self._write_pending(until=t_m1)
            s.begin_measure(i, t_s=math.inf)
            self._open_results = results
            self._t_end = math.inf
        else:
            # ended at the next step's first poll (or before its prompts): _finish_closing
            if self._closing is not None:          # the one before still waits for the twin
                self._finish_closing(force=True)
            self._closing = (i, t_m1, results, step)
            self._open_step = None
        self._win = None

    def _check_invalid(self, i: int, t0: float, t1: float) -> None:
        """A channel with no valid sample in the whole measurement is never a silent success:
        per the rig file it trips (pressures, position, coil current by default) or marks the
        step invalid_data (the flow meter by default; the session then ends
        completed_with_invalid_data)."""
        bad = []
        for name in self._declared:
            c = self._chans.get(name)
            if c is None or not any(bool(np.any(w[2] & np.isfinite(w[1]))) for w in c.win):
                bad.append(name)
        marked = []
        for name in bad:
            if self.rig.config.when_invalid_of(name) == "trip":
                raise self._trip_now(Trip(
                    "channel invalid", f"channel invalid: {name}: no valid sample in the whole "
                    f"measurement of step {i + 1} ({t0:.3f} .. {t1:.3f} s)", channel=name,
                    t_s=t1, step=i))
            marked.append(name)
        if marked:
            self._invalid[i] = marked
            self.session.event("invalid_data", f"step {i + 1}: no valid sample of "
                               f"{', '.join(marked)} in its measurement ({t0:.3f} .. {t1:.3f} s)",
                               t_s=t1, step=i)

    def _results(self, step: Any) -> dict[str, float]:
        if self._win is None:
            return {}
        t0, t1 = self._win
        window = {}
        for c in self._chans.values():
            if c.win:
                window[c.name] = (np.concatenate([w[0] for w in c.win]),
                                  np.concatenate([w[1] for w in c.win]),
                                  np.concatenate([w[2] for w in c.win]))
        return {**step_results(window, t0, t1, step.frequency_hz, self.area_m2),
                "measure_start_s": float(t0), "measure_end_s": float(t1)}

    # ---------------------------------------------------------------- the run
    def run(self) -> RunOutcome:
        from rig.session import SessionWriter
        wall0 = time.monotonic()
        plan, rig = self.plan, self.rig
        old_handlers = self._install_signals()
        status, reason = "failed", "not started"
        trip: Trip | None = None
        error: BaseException | None = None
        tb = ""
        safe_errors: list[str] = []
        cleanup_errors: list[str] = []
        wall_setup = wall_steps = rig_steps = math.nan
        self._declared = dict(rig.channels)
        self._t_start = 0.0
        try:
            attrs = {"rig_name": str(rig.config.name), "rig_simulated": self.simulated,
                     "fast": self.virtual, "limits_in_force": _json(self.limits.as_dict()),
                     "limits_source": _json(self.limits.source),
                     "flow_area_m2": self.area_m2,
                     # a step's settle_s counts from the start of its drive ramp (sessions
                     # without this attribute: the settle followed the ramp)
                     "settle_includes_ramp": True}
            try:
                attrs["identities"] = _json(rig.identities())
            except Exception as e:  # noqa: BLE001 - identities are informative only
                attrs["identities"] = _json({"error": f"{type(e).__name__}: {e}"})
            attrs.update(self.extra_attrs)
            if self.live is not None:
                self.live.attach(rig.channels)
            self.session = SessionWriter.from_plan(
                plan, self._declared, self.out_dir, rig_text=rig.rig_text,
                params_text=self.params_text, results=self._results_units, attrs=attrs,
                **({"model": self.live.channels, "residual": self.live.channels}
                   if self.live is not None else {}))
            if self.live is not None:
                self.live.on_session(self.session.path)
                stopping = lambda: self._stop_signal  # noqa: E731 - a Ctrl-C cuts the waits short
                if not self.live.wait_stream(5.0, stop=stopping) and not self._stop_signal:
                    self.session.event("stream", "the rerun stream was not ready within 5 s "
                                       "(or failed): the run starts without it",
                                       t_s=self._now())
                if not self.live.wait_ready(30.0, stop=stopping) and not self._stop_signal:
                    self.session.event("twin", "the twin did not start within 30 s: its steps "
                                       "will be marked incomplete", t_s=self._now())
            if self._stop_signal:          # a signal during the set-up: no step is begun
                raise Interrupted(self._stop_reason)
            errs = self._safe_state()
            self.session.event("safe_state", "initial safe state: " + ("; ".join(errs) or "ok"),
                               t_s=self._now())
            if errs:
                raise RuntimeError("could not bring the rig to its safe state before the run: "
                                   + "; ".join(errs))
            self._rig_call("start", rig.start)
            self._t_start = self._now()
            for name, units in self._declared.items():
                self._classify(self._chans.setdefault(name, _Chan(name, units, self._t_start)))
            self._last_data_wall = time.monotonic()
            self._bar_open()
            wall_setup = time.monotonic() - wall0
            w1, r1 = time.monotonic(), self._now()
            n = len(plan.steps)
            for k, step in enumerate(plan.steps):
                if self._stop_signal:
                    raise Interrupted(self._stop_reason)
                self._run_step(step, last=(k == n - 1))
            wall_steps, rig_steps = time.monotonic() - w1, self._now() - r1
            status, reason = "completed", ""
        except Trip as e:
            trip, status, reason = e, "aborted", e.reason
        except Interrupted as e:
            status, reason = "aborted", str(e)
        except KeyboardInterrupt:          # signal handlers not installed (not the main thread)
            status, reason = "aborted", "interrupted by operator"
        except BaseException as e:  # noqa: BLE001 - any failure: safe state, session failed
            if _is_instrument_error(e):        # an instrument fault from an unguarded call
                trip = self._trip_now(Trip("instrument fault", f"instrument fault: {e}",
                                           t_s=self._now()))
                status, reason = "aborted", trip.reason
                error = e
            else:
                error, status = e, "failed"
                reason = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            tb = traceback.format_exc()
        finally:
            wall_c = time.monotonic()
            outcome = self._cleanup(status, reason, trip, safe_errors, cleanup_errors)
            status, reason = outcome
            if old_handlers:
                for sig, h in old_handlers.items():
                    try:
                        signal.signal(sig, h)
                    except (ValueError, OSError):
                        pass
        return RunOutcome(
            status=status, reason=reason, path=getattr(self.session, "path", None),
            steps_done=self._steps_done, n_steps=len(plan.steps), trip=trip, error=error,
            traceback=tb, safe_state_errors=safe_errors, by_hand=tuple(self._by_hand),
            cleanup_errors=cleanup_errors,
            wall_setup_s=wall_setup, wall_steps_s=wall_steps,
            wall_cleanup_s=time.monotonic() - wall_c, wall_total_s=time.monotonic() - wall0,
            rig_steps_s=rig_steps, results=list(self.results))

    def _cleanup(self, status: str, reason: str, trip: Trip | None, safe_errors: list[str],
                 cleanup_errors: list[str]) -> tuple[str, str]:
        """Safe state, last samples, the open step, the session, the rig: each guarded."""
        errs = self._safe_state()          # idempotent; after a trip it ran already, once more
        safe_errors.extend(trip.safe_state_errors if trip else [])
        safe_errors.extend(e for e in errs if e not in safe_errors)
        s = self.session
        t_now = math.nan
        try:
            t_now = self._now()
        except Exception:  # noqa: BLE001
            pass
        if self._bar is not None:
            try:
                self._bar.close()
            except Exception:  # noqa: BLE001
                pass
            self._bar = None
        if s is not None and not s.closed:
            def guard(what: str, fn: Callable[[], Any]) -> None:
                try:
                    fn()
                except Exception as e:  # noqa: BLE001
                    cleanup_errors.append(f"{what}: {type(e).__name__}: {e}")
            if trip is not None:
                guard("trip event", lambda: s.event("trip", str(trip), t_s=trip.t_s,
                                                    step=trip.step))
                if trip.safe_state is not None:
                    guard("safe_state event", lambda: s.event(
                        "safe_state", "after the trip: " + _safe_timing(trip.safe_state),
                        t_s=trip.t_s, step=trip.step))
            msg = "generator output off, amplifier standby"
            guard("safe_state event", lambda: s.event(
                "safe_state", msg + ("" if not safe_errors else " - FAILED: " + "; ".join(safe_errors)),
                t_s=t_now, step=self._open_step))
            if status != "completed":
                guard("stop event", lambda: s.event(status, reason, t_s=t_now, step=self._open_step))
            # a step measured completely but not yet ended is completed
            guard("previous step", lambda: self._finish_closing(force=True, poll=False))
            # nothing measured is lost: what arrived up to the safe state goes to the open step
            if self._open_step is not None:
                if self._win is not None and status != "completed":
                    # partial results of an interrupted measurement
                    guard("results", lambda: setattr(self, "_open_results",
                                                     self._results(self.plan.steps[self._open_step])))
                guard("write", lambda: self._write_pending())
                # what comes after the safe state is kept but not counted in the statistics
                guard("stats", lambda: s.begin_measure(self._open_step, math.inf))
                try:
                    blocks = self.rig.read_blocks()
                    self._ingest(blocks)
                except Exception as e:  # noqa: BLE001
                    cleanup_errors.append(f"read_blocks: {type(e).__name__}: {e}")
                guard("write", lambda: self._write_pending())
                i = self._open_step
                st = "completed" if status == "completed" else status
                if st == "completed" and i in self._invalid:
                    st = "invalid_data"
                res = {k: v for k, v in (self._open_results or {}).items()
                       if k in self._results_units}
                if self.live is not None:
                    guard("model data", lambda: (self._live_flush(i), self._live_windows(i)))
                guard("end_step", lambda: s.end_step(
                    i, st, results=res, t_s=t_now,
                    reason="" if st == "completed" else
                    f"no valid {', '.join(self._invalid[i])}" if st == "invalid_data" else reason))
                if st in ("completed", "invalid_data"):
                    self._steps_done += 1
                step = self.plan.steps[i]
                if self._open_results:
                    self.echo(format_step_line(step, len(self.plan.steps), self._open_results, st))
                self._open_step = None
            if safe_errors and status == "completed":
                status, reason = "failed", "safe state failed: " + "; ".join(safe_errors)
            elif status == "completed" and self._invalid:
                status = "completed_with_invalid_data"
                reason = "; ".join(f"step {k + 1}: no valid {', '.join(v)}"
                                   for k, v in sorted(self._invalid.items()))
            guard("acquisition", lambda: self._acquisition_event(s, t_now))
            if self.live is not None:
                guard("live", lambda: self._live_close(s))
            try:
                s.close(status, reason)
            except Exception as e:  # noqa: BLE001
                cleanup_errors.append(f"session close: {type(e).__name__}: {e}")
        if self.close_rig:
            try:
                self.rig.close()
            except Exception as e:  # noqa: BLE001
                cleanup_errors.append(f"rig close: {type(e).__name__}: {e}")
        return status, reason


def record_failed_connect(plan: Any, rig_text: str, channels: Mapping[str, str],
                          out_dir: str | os.PathLike, reason: str,
                          identified: Sequence[str] = ()) -> Path:
    """The session of a run whose rig did not connect: status failed, the reason, and what was
    opened and identified before it failed (its `connect` event), like a run's start and stop
    documents. No step was run."""
    from rig.session import SessionWriter
    w = SessionWriter.from_plan(plan, channels, out_dir, rig_text=rig_text,
                                attrs={"connect_failed": True})
    try:
        w.event("connect", "before it failed: " + ("; ".join(identified) or "nothing opened"))
    finally:
        w.close("failed", f"cannot connect the rig: {reason}")
    return w.path


def _is_instrument_error(e: BaseException) -> bool:
    try:
        from drivers.errors import InstrumentError
    except Exception:  # noqa: BLE001
        return False
    return isinstance(e, InstrumentError)


def _json(x: Any) -> str:
    import json
    return json.dumps(x, default=str, sort_keys=True)
