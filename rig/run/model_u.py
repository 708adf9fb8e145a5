"""The model flow's uncertainty, for E_n (rig.run.verdict.agreement; docs/uncertainty.md).

U_model (`flow_model_lpm_U`, k = 2) comes from the parameters' uncertainty,
propagated through the model by perturbed runs: for each parameter with a standard uncertainty
u_i, Delta_i = flow(p + u_i e_i) - flow(p) at the step's set-points (the model's operating point,
SETTLE_S then WINDOW_S: one run ~1/12 of its simulated time), u_model = sqrt(sum Delta_i^2)
(the GUM's law with finite-difference sensitivities). A parameter's u_i is the fit's `std_error`
where the session's parameter file has one (`rig fit`: 1 standard error), else its `tol_pct` in
model/parameters.yaml (a +-tol_pct % bound, rectangular: u = tol/sqrt(3)); a parameter with
neither counts as exact. The effective area A_L is left out: it scales the measured flow as much
as the model's, and is in U_meas (drivers.uncertainty.AREA_L).

ModelU computes each step's U_model in the background at low priority from the run's start, in
the plan's order, once per distinct set-points: in a thread (the kernel releases the GIL), or —
`start(process=True)`, a run in real time — in a process of its own, so that the acquisition's
process carries none of the model's work (~0.1 core in a real-time sweep_200Hz; NOTES.md: heavy
Python work out of the acquisition process). A step asked for before its turn is computed at
once, here. The same runs give the U_model of the channels the live interlock judges on E_n
(CHANNELS: `channel_u`, `peek`).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import threading
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Connection

import yaml

from model.params import Params, ParameterSet, nominal_path
from model.simulate import Conditions, Model
from model.units import M3S_TO_LPM
from rig.protocol.plan import Setpoints
from rig.session import model_runs

__all__ = ["SETTLE_S", "WINDOW_S", "CHANNELS", "parameter_u", "ModelU"]

#: the perturbed runs' settle and window (s): the sensitivity of the steady flow, not its level
SETTLE_S, WINDOW_S = 0.2, 0.1
#: the background's nice value: below acquisition and the twin (both 0)
NICE = 10
#: the measured channels whose model value's uncertainty the perturbed runs give (the flow meter's
#: flow, the load's velocity, the pressures the operating point averages); p_l, i_coil and x_L
#: have none here (rig.live.window_en does not judge them on E_n)
CHANNELS = ("flow", "v_L", "p_ch", "p_h", "p_acc")


def _entries(doc: object) -> dict[str, dict]:
    """name -> entry of a parameter file, grouped or flat."""
    out: dict[str, dict] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            if isinstance(v, dict) and "value" in v:
                out[str(k)] = v
            elif isinstance(v, dict):
                out.update({str(n): e for n, e in v.items() if isinstance(e, dict)})
    return out


def parameter_u(params_text: str | None, ps: ParameterSet) -> dict[str, float]:
    """Each parameter's standard uncertainty (SI) where one is stated (module docstring)."""
    values = ps.params().as_dict()
    u: dict[str, float] = {}
    for name, e in _entries(yaml.safe_load(nominal_path().read_text())).items():
        tol = e.get("tol_pct")
        if isinstance(tol, (int, float)) and name in values and name != "A_L":
            u[name] = abs(values[name]) * float(tol) / 100.0 / math.sqrt(3.0)
    if params_text:
        for name, e in _entries(yaml.safe_load(params_text)).items():
            se = e.get("std_error")
            if isinstance(se, (int, float)) and name in ps.specs and name != "A_L":
                spec = ps.specs[name]
                u[name] = abs(spec.to_si(float(se)) - spec.to_si(0.0))
    return {k: v for k, v in u.items() if math.isfinite(v) and v > 0}


class ModelU:
    """U_model (k = 2, L/min) of each step's model flow (module docstring)."""

    def __init__(
        self, params: Params, u: Mapping[str, float], steps: Sequence[Setpoints], gain: float
    ) -> None:
        self.params, self.u, self.steps, self.gain = params, dict(u), list(steps), gain
        self._done: dict[int, dict[str, float]] = {}
        self._memo: dict[Setpoints, dict[str, float]] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._proc: mp.process.BaseProcess | None = None
        self._stop = threading.Event()

    def channel_u(self, sp: Setpoints) -> dict[str, float]:
        """U_model (k = 2, SI) at these set-points of each of CHANNELS: the steady flow (m^3/s),
        the load's mean velocity (the flow over A_L, m/s) and the pressures' whole-cycle means
        (Pa), from the same perturbed runs; kept on disk (rig.session.model_runs: a protocol
        run again has its U_model without the model)."""
        what = (self.params, sorted(self.u.items()), sp, self.gain, SETTLE_S, WINDOW_S)
        key = model_runs.run_key(repr(("channel_u", *what)), __file__)
        hit = model_runs.get(key)
        if (
            hit is not None
            and set(hit) == {*CHANNELS}
            and all(type(v) is float for v in hit.values())
        ):
            return {k: float(hit[k]) for k in CHANNELS}
        out = self._channel_u(sp)
        model_runs.put(key, out)
        return out

    def _channel_u(self, sp: Setpoints) -> dict[str, float]:
        c = Conditions(
            sp.frequency_hz, sp.vpp_v * self.gain, sp.bias_v * self.gain, sp.accumulator_pa,
            sp.load_kg,
        )  # fmt: skip

        def levels(p: Params) -> dict[str, float]:
            op = Model(p).operating_point(c, settle_s=SETTLE_S, window_s=WINDOW_S)
            return {
                "flow": op.flow_lpm / M3S_TO_LPM,
                "p_ch": op.p_ch_mean_pa,
                "p_h": op.p_h_mean_pa,
                "p_acc": op.p_acc_mean_pa,
            }

        d2 = {"flow": 0.0, "p_ch": 0.0, "p_h": 0.0, "p_acc": 0.0}
        if self.u:
            f0 = levels(self.params)
            for name, ui in self.u.items():
                v = getattr(self.params, name)
                f1 = levels(self.params.replace(**{name: v + ui}))
                d2 = {k: d2[k] + (f1[k] - f0[k]) ** 2 for k in d2}
        out = {k: 2.0 * math.sqrt(v) for k, v in d2.items()}
        out["v_L"] = out["flow"] / float(self.params.A_L)
        return out

    def flow_u(self, sp: Setpoints) -> float:
        """U_model of the steady flow at these set-points (L/min, k = 2)."""
        return self.channel_u(sp)["flow"] * M3S_TO_LPM

    def get(self, i: int) -> float:
        """Step i's U_model of the flow (L/min), computed now if the thread has not come to
        it."""
        return self.get_channels(i).get("flow", math.nan) * M3S_TO_LPM

    def get_channels(self, i: int) -> dict[str, float]:
        """Step i's U_model of each of CHANNELS (SI, k = 2), computed now if not yet."""
        if not 0 <= i < len(self.steps):
            return {}
        with self._lock:
            if i not in self._done:
                sp = self.steps[i]
                if sp not in self._memo:
                    self._memo[sp] = self.channel_u(sp)
                self._done[i] = self._memo[sp]
            return self._done[i]

    def _offer(self, sp: Setpoints, u: dict[str, float]) -> None:
        """The background process's result for these set-points, to every step of them (a step
        computed here meanwhile keeps its own: the same runs, the same numbers)."""
        with self._lock:
            got = self._memo.setdefault(sp, u)
            for i, s in enumerate(self.steps):
                if s == sp:
                    self._done.setdefault(i, got)

    def peek(self, i: int) -> Mapping[str, float] | None:
        """Step i's U_model of each of CHANNELS if computed already, else None: never waits
        (the live interlock's, rig.live.window_en; a dict read needs no lock)."""
        return self._done.get(i)

    def start(self, process: bool = False) -> None:
        """Compute every step's in the background: a thread, or (`process`) a process of its
        own that sends each distinct set-points' result back (a thread here receives them)."""
        if process:
            self._start_process()
            return

        def work() -> None:
            try:  # below acquisition, as the twin's process (Linux: nice is per thread)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), NICE)
            except (AttributeError, OSError):
                pass
            for i in range(len(self.steps)):
                if self._stop.is_set():
                    return
                self.get(i)

        self._thread = threading.Thread(target=work, name="model-u", daemon=True)
        self._thread.start()

    def _start_process(self) -> None:
        from drivers.core.children import spawning

        ctx = mp.get_context("spawn")
        todo = list(dict.fromkeys(self.steps))  # distinct set-points, in the plan's order
        r, w = ctx.Pipe(duplex=False)
        args = (w, self.params.as_dict(), self.u, todo, self.gain, os.getpid())
        with spawning() as pdeath:
            self._proc = ctx.Process(
                target=_worker, args=(*args, pdeath), name="model-u", daemon=True
            )
            self._proc.start()
        pid = self._proc.pid
        try:  # at once, so that its start (an interpreter, numpy, the model) runs at NICE too
            if pid:  # (never 0: that would be this process)
                os.setpriority(os.PRIO_PROCESS, pid, NICE)
        except (AttributeError, OSError):
            pass
        w.close()  # this end's copy: the reader sees the end when the child's goes

        def receive() -> None:
            with r:
                while not self._stop.is_set():
                    try:
                        j, u = r.recv()
                    except (EOFError, OSError):
                        return
                    self._offer(todo[j], u)

        self._thread = threading.Thread(target=receive, name="model-u-recv", daemon=True)
        self._thread.start()

    def stop(self, wait: bool = True) -> None:
        """Stop the background; a process is ended at once (it only computes): SIGTERM, then,
        unless `wait` is False (a later stop() waits: its end meanwhile), waited for."""
        self._stop.set()
        if self._proc is not None:
            from drivers.core.children import stop_process

            if not wait:
                with contextlib.suppress(OSError, ValueError, AttributeError):
                    self._proc.terminate()
                return
            stop_process(self._proc, join_s=0.0)


def _worker(
    conn: Connection,
    params: dict[str, float],
    u: dict[str, float],
    todo: list[Setpoints],
    gain: float,
    parent_pid: int,
    pdeath: bool,
) -> None:
    """The background process: each of `todo`'s U_model, sent as (index, channels)."""
    from drivers.core.children import child_init

    child_init(parent_pid, pdeath=pdeath, name="meha-model-u")
    try:  # (the parent set it already, at our start)
        os.setpriority(os.PRIO_PROCESS, 0, max(NICE, os.getpriority(os.PRIO_PROCESS, 0)))
    except (AttributeError, OSError):
        pass
    mu = ModelU(Params(**params), u, todo, gain)
    with conn:
        for j, sp in enumerate(todo):
            try:
                conn.send((j, mu.channel_u(sp)))
            except (BrokenPipeError, OSError):  # the rig's process is done with us
                return
