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

ModelU computes each step's U_model in a background thread at low priority from the run's start
(the kernel releases the GIL), in the plan's order; a step asked for before its turn is computed
at once.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Mapping, Sequence

import yaml

from model.params import Params, ParameterSet, nominal_path
from model.simulate import Conditions, Model
from rig.protocol.plan import Setpoints

__all__ = ["SETTLE_S", "WINDOW_S", "parameter_u", "ModelU"]

#: the perturbed runs' settle and window (s): the sensitivity of the steady flow, not its level
SETTLE_S, WINDOW_S = 0.2, 0.1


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
        self._done: dict[int, float] = {}
        self._memo: dict[Setpoints, float] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def flow_u(self, sp: Setpoints) -> float:
        """U_model of the steady flow at these set-points (L/min, k = 2)."""
        if not self.u:
            return 0.0
        c = Conditions(
            sp.frequency_hz, sp.vpp_v * self.gain, sp.bias_v * self.gain, sp.accumulator_pa,
            sp.load_kg,
        )  # fmt: skip

        def flow(p: Params) -> float:
            return Model(p).operating_point(c, settle_s=SETTLE_S, window_s=WINDOW_S).flow_lpm

        f0 = flow(self.params)
        d2 = 0.0
        for name, ui in self.u.items():
            v = getattr(self.params, name)
            d2 += (flow(self.params.replace(**{name: v + ui})) - f0) ** 2
        return 2.0 * math.sqrt(d2)

    def get(self, i: int) -> float:
        """Step i's U_model, computed now if the thread has not come to it."""
        if not 0 <= i < len(self.steps):
            return math.nan
        with self._lock:
            if i not in self._done:
                sp = self.steps[i]
                if sp not in self._memo:
                    self._memo[sp] = self.flow_u(sp)
                self._done[i] = self._memo[sp]
            return self._done[i]

    def start(self) -> None:
        def work() -> None:
            try:  # below acquisition, as the twin's process (Linux: nice is per thread)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
            except (AttributeError, OSError):
                pass
            for i in range(len(self.steps)):
                if self._stop.is_set():
                    return
                self.get(i)

        self._thread = threading.Thread(target=work, name="model-u", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
