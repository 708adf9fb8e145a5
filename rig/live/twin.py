"""The live twin: the model running beside every step, predicting every measured channel at the
measurement timestamps, and the residuals (measured - model).

It runs in its own process (`TwinProcess`), so that acquisition never waits for it: the runner
hands it what the rig applied at the start of each step and then every block it measures (through
a queue; the call never blocks), and collects model and residual blocks, step results and the lag
whenever it likes. If the twin falls behind, acquisition goes on; the lag is reported and a step
whose model never caught up is marked incomplete; more than MAX_BEHIND_S of work behind, the
twin gives up its oldest unfinished steps (no model for them) and goes on with the newest.

Per step the model carries on from the previous step's state (held under the previous drive up to
the rig time this step's drive was applied, the piston re-centred as the rig does between steps),
with the step's load, driven by the generator's read-back settings times the amplifier's gain; the
first step, and any step after an accumulator recharge, start at the bias equilibrium. The generator's phase is not known to the host: it is found from the
measured coil current's fundamental (least squares over the first few cycles) minus the model
amplifier's own phase lag arg G(j 2 pi f) (eq 1). With `drive="current"` the model is driven by
the measured coil current itself instead (then the coil current has no residual).

`TwinCore` (here) is the same thing without a process (used by the process, by `rig report`
offline and by the tests); `TwinProcess` (rig.live.twin_process) runs it
in its own process.
"""

from __future__ import annotations

from drivers.channels import MODEL_SIGNAL
from drivers.channels import RELATIVE as _RELATIVE

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from model import M3S_TO_LPM, State
from rig.live.twin_stats import cycle_window, first_order_lag, fundamental_phase, residual_stats
from rig.run.flow import flow_from_displacement

if TYPE_CHECKING:
    from drivers.core.blocks import Block

__all__ = [
    "CHANNEL_MAP",
    "RELATIVE",
    "X_REF_GUARD_S",
    "StepInput",
    "TwinCore",
    "cycle_window",
    "fundamental_phase",
    "residual_stats",
]

# measured channel -> model signal
CHANNEL_MAP = MODEL_SIGNAL  # measured channel -> model signal (the one table: drivers/channels.py)
RELATIVE = set(_RELATIVE)  # compared as displacement from the start of the step's drive
X_REF_GUARD_S = 2e-3  # x_L is referenced and compared from this long after the drive on


@dataclass
class StepInput:
    """What the rig applied for one step (SI; accumulator gauge)."""

    index: int
    t_apply_s: float
    frequency_hz: float
    vpp_v: float
    offset_v: float
    gain: float
    accumulator_pa: float
    load_kg: float
    amp_enabled: bool = True
    output_on: bool = True


@dataclass
class _Step:
    inp: StepInput
    state: State | None = None
    phase: float | None = None
    t_done: float = 0.0
    grid_t: list = field(default_factory=list)
    grid_v: dict = field(default_factory=dict)
    pending: list = field(default_factory=list)  # (channel, t, value, valid, units)
    i_t: list = field(default_factory=list)
    i_v: list = field(default_factory=list)
    x_offset: float | None = None  # measured - model x_L (the piston's reference)
    measured: dict = field(default_factory=dict)  # channel -> list of (t, v)
    model: dict = field(default_factory=dict)
    measure: tuple[float, float] | None = None
    result: dict | None = None
    final: State | None = None  # the model state when the step finished
    q_filt: float | None = None  # the flow meter filter's last output
    given_up: bool = False  # the model fell too far behind to compute it (TwinCore.max_behind_s)


#: finished steps the twin keeps (the newest is the next step's start: its final model state);
#: all of them, with their results and states, grew the twin's process ~6 kB a step in a soak
KEEP_DONE = 4

#: how far (rig time) the model may fall behind a step's start before the unfinished steps before
#: that step are given up: no model, no residuals, no result for them (the run's record says how
#: many). A machine too slow for the model in real time (or a --fast run) would otherwise leave
#: the twin ever further behind and its process holding every step not reached, for hours. In the
#: 1-hour and 2-hour soaks the twin's lag was 0 at the median, 9.7 s at most.
MAX_BEHIND_S = 60.0


def _free(st: _Step) -> None:
    """A step's data let go (finished or given up); its final model state stays."""
    st.grid_t.clear()
    st.grid_v.clear()
    st.measured.clear()
    st.model.clear()
    st.pending.clear()
    st.i_t.clear()
    st.i_v.clear()
    st.state = None


class TwinCore:
    """The twin's computation, in whatever process it is called."""

    def __init__(
        self,
        params,
        *,
        drive: str = "voltage",
        rate_hz: float = 10_000.0,
        chunk_s: float = 0.02,
        phase_cycles: int = 5,
        phase_delay_s: float = 0.02,
        flow_meter_tau_s: float = 0.05,
        max_behind_s: float = MAX_BEHIND_S,
    ):
        from model import Model

        self.params = params
        self.model = Model(params)
        self.drive_mode = drive
        self.rate_hz, self.chunk_s = rate_hz, chunk_s
        self.phase_cycles, self.phase_delay_s = phase_cycles, phase_delay_s
        self.flow_meter_tau_s = flow_meter_tau_s
        self.max_behind_s = max_behind_s
        self.given_up_total = 0  # steps given up in the run
        self._given_up: list[int] = []  # given up, not yet taken (take_given_up)
        self.steps: dict[int, _Step] = {}
        self.order: list[int] = []  # steps in the order they began
        self.current: int | None = None  # the step being computed (the oldest unfinished)
        self.latest_measured_s = 0.0
        self._out: list[tuple[str, int, Block]] = []  # model and residual blocks not yet taken

    # -- input --
    def warm_up(self) -> None:
        """Load (or compile) the model's kernel before the first step needs it."""
        from model import Conditions

        s = self.model.start(Conditions())
        self.model.advance(s, 1e-3)
        t = np.linspace(0.0, 0.01, 50)
        fundamental_phase(t, np.sin(2 * math.pi * 225.0 * t), 225.0)

    def begin_step(self, inp: StepInput) -> None:
        self.steps[inp.index] = _Step(inp=inp, t_done=inp.t_apply_s)
        self.order.append(inp.index)
        if self.current is None:
            self.current = inp.index
        self._give_up_behind(inp)

    def _give_up_behind(self, new: StepInput) -> None:
        """If the model's backlog before `new` (the rig time it has still to compute for the
        unfinished steps begun before it, each up to its measure window's end or the next
        step's start) is over max_behind_s, the oldest of those steps are given up until it is
        not (see MAX_BEHIND_S). A long pause between two steps (an operator's prompt) adds
        nothing to it: it is work to do, not time gone by."""
        behind = [i for i in dict.fromkeys(self.order) if i != new.index]
        behind = [i for i in behind if not self._done(self.steps[i])]
        starts = [self.steps[i].inp.t_apply_s for i in behind[1:]] + [new.t_apply_s]
        backlog = []
        for i, t_next in zip(behind, starts):
            st = self.steps[i]
            end = t_next
            if st.measure is not None and math.isfinite(st.measure[1]):
                end = min(end, st.measure[1])
            backlog.append(max(0.0, end - st.t_done))
        total = sum(backlog)
        for i, b in zip(behind, backlog):
            if total <= self.max_behind_s:
                break
            st = self.steps[i]
            _free(st)
            st.given_up = True
            self.given_up_total += 1
            self._given_up.append(i)
            total -= b
        self._forget()

    def take_given_up(self) -> list[int]:
        """The steps given up since the last call."""
        out, self._given_up = self._given_up, []
        return out

    def _done(self, st: _Step) -> bool:
        return st.result is not None or st.given_up

    def set_measure_window(self, index: int, t0: float, t1: float) -> None:
        self.steps[index].measure = (t0, t1)

    def feed(self, blocks) -> None:
        """Each sample goes to the step whose drive was in force: t_apply(i) <= t < t_apply(i+1)."""
        live = [self.steps[i] for i in self.order if not self._done(self.steps[i])]
        for b in blocks:
            if len(b.t_s):
                self.latest_measured_s = max(self.latest_measured_s, float(b.t_s[-1]))
            if not live or b.channel not in CHANNEL_MAP:
                continue
            for j, st in enumerate(live):
                t_next = live[j + 1].inp.t_apply_s if j + 1 < len(live) else math.inf
                keep = (b.t_s >= st.inp.t_apply_s) & (b.t_s < t_next)
                if st.measure is not None and math.isfinite(st.measure[1]):
                    keep &= b.t_s <= st.measure[1] + 2e-3  # nothing needed past the window
                if not keep.any():
                    continue
                t, v, ok = b.t_s[keep], b.value[keep], b.valid[keep]
                if b.channel == "i_coil":
                    st.i_t.append(t[ok])
                    st.i_v.append(v[ok])
                st.pending.append((b.channel, t, v, ok, b.units))

    # -- computing --
    def _drive(self, st: _Step):
        from model import SampledDrive, SineDrive

        p = st.inp
        if not (p.amp_enabled and p.output_on):
            return SineDrive(0.0, 0.0, 0.0)
        if self.drive_mode == "current":
            t = np.concatenate(st.i_t) if st.i_t else np.array([p.t_apply_s])
            v = np.concatenate(st.i_v) if st.i_v else np.array([0.0])
            return SampledDrive(t, v, "current")
        return SineDrive(p.frequency_hz, p.vpp_v * p.gain, p.offset_v * p.gain, st.phase or 0.0)

    def _estimate_phase(self, st: _Step) -> bool:
        """Phase of the generator from the measured coil current (see the module docstring)."""
        from model.electromagnetic import amplifier_response

        f = st.inp.frequency_hz
        if f <= 0 or not (st.inp.amp_enabled and st.inp.output_on) or self.drive_mode == "current":
            st.phase = 0.0
            return True
        t0 = st.inp.t_apply_s + self.phase_delay_s
        t1 = t0 + self.phase_cycles / f
        if not st.i_t or np.concatenate(st.i_t)[-1] < t1:
            return False
        t = np.concatenate(st.i_t)
        v = np.concatenate(st.i_v)
        sel = (t >= t0) & (t <= t1)
        if sel.sum() < 8:
            st.phase = 0.0
            return True
        phi_i, _ = fundamental_phase(t[sel], v[sel], f)
        p = self.params
        lag = float(np.angle(amplifier_response(f, p.K, 2 * math.pi * p.fn_amp, p.zeta, p.T_lead)))
        st.phase = phi_i - lag
        return True

    def step_compute(self, budget_s: float = 0.05) -> bool:
        """Advance the oldest unfinished step's model by at most one chunk; True if it did work."""
        from model import Conditions

        st = None
        for i in self.order:
            if not self._done(self.steps[i]):
                st = self.steps[i]
                break
        if st is None:
            return False
        self.current = st.inp.index
        if st.phase is None and not self._estimate_phase(st):
            return False
        if self.drive_mode == "current" and st.state is not None:
            st.state.drive = self._drive(st)  # extend with the current measured so far
        if st.state is None:
            st.state = self._initial_state(st, Conditions)
        want = max((float(b[1][-1]) for b in st.pending), default=st.t_done)
        if self.drive_mode == "current" and st.i_t:
            want = min(want, float(np.concatenate(st.i_t)[-1]))
        if want <= st.t_done:
            self._answer(st)
            return False
        t1 = min(want, st.t_done + self.chunk_s)
        n = max(2, int(round((t1 - st.t_done) * self.rate_hz)) + 1)
        grid = np.linspace(st.t_done, t1, n)
        st.state, r = self.model.advance(st.state, t1, t_out=grid)
        st.grid_t.append(grid)
        for ch, sig in CHANNEL_MAP.items():
            v = r[sig]
            if ch == "flow":  # the meter's reading is damped: first-order lag
                v = self._meter_filter(st, grid, v)
            st.grid_v.setdefault(ch, []).append(v)
        st.t_done = t1
        self._answer(st)
        return True

    def _initial_state(self, st: _Step, Conditions):
        """Carry on from the previous step, as the actuator does: its final state, held under its
        drive up to this step's t_apply, with this step's load and drive and the piston
        re-centred (as the rig's operator, or the simulated rig, does between steps). After an
        accumulator recharge (the hydraulics restart at rest on the rig too), or with no
        previous step, start at the bias equilibrium."""
        import dataclasses

        p = st.inp
        cond = Conditions(
            frequency_hz=max(p.frequency_hz, 0.0),
            vpp_v=p.vpp_v,
            bias_v=p.offset_v,
            accumulator_pa=p.accumulator_pa,
            load_kg=p.load_kg,
        )
        k = self.order.index(p.index)
        prev = self.steps[self.order[k - 1]] if k > 0 else None
        if (
            prev is None
            or prev.final is None
            or prev.inp.accumulator_pa != p.accumulator_pa
            or prev.final.t > p.t_apply_s
        ):
            return self.model.start(cond, self._drive(st), t0=p.t_apply_s)
        s0 = prev.final
        if s0.t < p.t_apply_s:
            s0, _ = self.model.advance(
                s0, p.t_apply_s, t_out=np.array([p.t_apply_s]), signals=False
            )
        y = s0.y.copy()
        y[17] = 0.0  # x_L: the piston re-centred
        return dataclasses.replace(s0, y=y, conditions=cond, drive=self._drive(st))

    def _meter_filter(self, st: _Step, t: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The flow meter's damping (a first-order lag, tau = flow_meter_tau_s) applied to the
        model's instantaneous flow, so model and meter are compared like for like."""
        tau = self.flow_meter_tau_s
        if tau <= 0:
            return q
        dt = float(t[1] - t[0])
        a = math.exp(-dt / tau)
        y0 = q[0] if st.q_filt is None else st.q_filt
        y = first_order_lag(q, a, float(y0))
        st.q_filt = float(y[-1])
        return y

    def _answer(self, st: _Step) -> None:
        """Predict every pending sample the model has reached."""
        if not st.grid_t:
            return
        keep = []
        from drivers.core.blocks import Block

        g_all_t = np.concatenate(st.grid_t)  # once per call, not per block
        g_all_v = {ch: np.concatenate(vs) for ch, vs in st.grid_v.items()}
        for ch, t, v, ok, units in st.pending:
            if t[0] > st.t_done:
                keep.append((ch, t, v, ok, units))
                continue
            if t[-1] > st.t_done:  # answer up to the horizon, keep the rest
                j = int(np.searchsorted(t, st.t_done, side="right"))
                keep.append((ch, t[j:], v[j:], ok[j:], units))
                t, v, ok = t[:j], v[:j], ok[:j]
            mv = np.interp(t, g_all_t, g_all_v[ch])
            mv[t < g_all_t[0]] = np.nan
            if ch in RELATIVE:
                # the reference: the median offset over the first (up to 10) valid samples from
                # X_REF_GUARD_S after the drive's application on. The piston is re-centred just
                # before it, and a sample at about that instant may still show it before the
                # re-centring (seen in --fast on a loaded machine: one sample, 87 mm off), so
                # x_L is not compared before the guard either.
                mv[t <= st.inp.t_apply_s + X_REF_GUARD_S] = np.nan
                both = ok & np.isfinite(mv)
                if st.x_offset is None and both.any():
                    idx = np.flatnonzero(both)[:10]
                    st.x_offset = float(np.median(v[idx] - mv[idx]))
                # a block with nothing to take the reference from (all of it before the guard,
                # or no valid measurement) goes out now, its model NaN: held back, it once went
                # out after the next block and the session refused the channel's stamps as out
                # of order (the step's model x_L was lost)
                mv = mv + st.x_offset if st.x_offset is not None else np.full_like(mv, np.nan)
            res = np.where(ok, v - mv, np.nan)
            self._out.append(("model", st.inp.index, Block(ch, t, mv, np.isfinite(mv), units)))
            self._out.append(
                ("residual", st.inp.index, Block(ch, t, res, ok & np.isfinite(mv), units))
            )
            st.measured.setdefault(ch, []).append((t, np.where(ok, v, np.nan)))
            st.model.setdefault(ch, []).append((t, mv))
        st.pending = keep
        # the grid is only needed for samples still pending: keep it from the oldest of them on
        t_keep = min((float(p[1][0]) for p in keep), default=st.t_done)
        while len(st.grid_t) > 1 and st.grid_t[1][0] <= t_keep:
            st.grid_t.pop(0)
            for vs in st.grid_v.values():
                vs.pop(0)

    def take_output(self) -> list[tuple[str, int, Block]]:
        out, self._out = self._out, []
        return out

    def finish_step(self, index: int) -> dict | None:
        """The step's results, once the model has reached the end of its measure window."""
        st = self.steps.get(index)
        if st is None or st.measure is None or st.given_up:
            return None
        t0, t1 = st.measure
        if st.t_done < t1 - 1e-9 or any(p[1][0] <= t1 for p in st.pending):
            return None
        f = st.inp.frequency_hz
        w0, w1, n = cycle_window(t0, t1, f)
        out = {"model_complete": True, "cycles": n, "window_s": w1 - w0}
        A_L = self.params.A_L

        def series(d, ch):
            if ch not in d:
                return np.array([]), np.array([])
            t = np.concatenate([a for a, _ in d[ch]])
            v = np.concatenate([b for _, b in d[ch]])
            order = np.argsort(t, kind="stable")  # blocks held back for x_L's reference
            return t[order], v[order]  # come in late: in time order again

        tm, xm = series(st.measured, "x_L")
        tp, xp = series(st.model, "x_L")
        # the runner's definition (rig/run/flow.py) on both series, on the samples of the same
        # measure window [t0, t1) as the runner's
        im, ip = (tm >= t0) & (tm < t1), (tp >= t0) & (tp < t1)
        q_meas = flow_from_displacement(tm[im], xm[im], t0, t1, f, A_L)[0] * M3S_TO_LPM
        q_model = flow_from_displacement(tp[ip], xp[ip], t0, t1, f, A_L)[0] * M3S_TO_LPM
        out.update(
            flow_lpm_measured=q_meas,
            flow_lpm_model=q_model,
            flow_error_lpm=q_meas - q_model,
            flow_error_pct=100.0 * (q_meas - q_model) / abs(q_model)
            if q_model and math.isfinite(q_model) and abs(q_model) > 1e-9
            else float("nan"),
        )
        for ch in CHANNEL_MAP:
            t, m = series(st.measured, ch)
            _, p = series(st.model, ch)
            if not t.size:
                continue
            sel = (t >= w0) & (t <= w1)
            s = residual_stats(m[sel] - p[sel], m[sel])
            out.update({f"res_{ch}_{k}": v for k, v in s.items() if k != "n"})
        st.result = out
        st.final = st.state
        _free(st)
        self._forget()
        return out

    def _forget(self) -> None:
        """Let go of the oldest finished steps beyond KEEP_DONE (never one still computing:
        the steps finish in order, the oldest first)."""
        while len(self.order) > KEEP_DONE and self._done(self.steps[self.order[0]]):
            i = self.order.pop(0)
            if i not in self.order:  # (a step re-run after a suspension is in it twice)
                self.steps.pop(i, None)

    def lag_s(self) -> float:
        """Rig time between the newest measured sample and what the model has reached."""
        st = self.steps.get(self.current) if self.current is not None else None
        if st is None or self._done(st):
            return 0.0
        return max(0.0, self.latest_measured_s - st.t_done)
