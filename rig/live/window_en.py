"""The live residual interlock on E_n (issue 28; docs/uncertainty.md): each residual window of a
step's measure phase judged within the uncertainties instead of (or beside) a fixed band.

For each channel of JUDGED that the window holds (those of rig.run.model_u.CHANNELS, whose model
value's uncertainty the perturbed runs give, but the flow meter's), with r̄ its residual mean
(measured - model) over the window's whole cycles and m̄ the model's mean over the same samples:

    E_n = -r̄ / sqrt(U_meas^2 + U_model^2)        (the step's sign: model - measured)

U_meas = the channel's budget (drivers.uncertainty, the rig file's and its calibrations', as
rig.run.result_u uses them) expanded (k = 2) at the measured mean m̄ + r̄: the budget's type B
terms, systematic, so not reduced by the window's averaging; the window mean's own scatter (the
sensor noise over the window's samples, σ/√n) is left out: for a pressure channel it is a few
hundred Pa against a U_meas of tens of kPa. U_model = the step's from the parameters'
uncertainty (rig.run.model_u.ModelU, the same perturbed runs as the step's flow_model_lpm_U):
the flow's over A_L for `v_L` (a window's mean load velocity is its mean flow over A_L), the
whole-cycle means' for the pressures. The flow meter (`flow`) is not judged per window: polled
at the rig file's flowmeter.poll_hz (15 Hz on the simulated rig) and damped, it gives a window
one or two samples whose scatter (type A) and lag no budget covers; the step's E_n judges the
flow (rig.run.verdict.agreement).

**Where the step's U_model is not yet known** (its perturbed runs still under way in their
low-priority thread, and the interlock never waits for them; or never, when the runner could not
compute the model's uncertainty and said so): the window is judged on U_meas alone
(U_model taken as 0). |E_n| can then only come out larger than with U_model, so the interlock is
stricter meanwhile, never laxer, and never silently passes a window; the event's message and the
window's `U_model_known` (0) say so. The fixed bands (`pressure_rms_mpa`, ...) are checked as
before, whatever the E_n.

The window's row gets `<ch>_En` for each channel judged; `residuals.warn.en` and
`residuals.abort.en` are the limits on |E_n| (absent: not checked).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.core.blocks import Block
from drivers.uncertainty import Budget
from rig.run.model_u import CHANNELS

__all__ = ["JUDGED", "UModelOf", "EnVerdict", "window_en", "WindowEn"]

#: the channels a window's E_n is judged on (module docstring)
JUDGED = tuple(ch for ch in CHANNELS if ch != "flow")

#: step index -> U_model of each channel (SI, k = 2), or None while not yet computed
UModelOf = Callable[[int], Mapping[str, float] | None]


@dataclass(frozen=True)
class EnVerdict:
    """One channel's E_n over one window (its inputs kept for the message)."""

    channel: str
    en: float
    residual_mean: float
    u_meas: float
    u_model: float
    u_model_known: bool

    def line(self, units: str) -> str:
        how = "" if self.u_model_known else " (the step's U_model not yet known: U_meas alone)"
        return (
            f"E_n of {self.channel} {self.en:+.2f}: residual mean {self.residual_mean:+.4g} "
            f"{units}, U_meas {self.u_meas:.3g}, U_model {self.u_model:.3g}{how}"
        )


def window_en(
    channel: str, residual_mean: float, model_mean: float, budget: Budget, u_model: float | None
) -> EnVerdict | None:
    """A window's E_n of one channel (module docstring); None: nothing to judge it with."""
    if not (math.isfinite(residual_mean) and math.isfinite(model_mean)):
        return None
    u_meas = budget.expanded(model_mean + residual_mean)
    known = u_model is not None and math.isfinite(u_model)
    um = float(u_model) if known and u_model is not None else 0.0
    u = math.hypot(u_meas, um)
    if not (math.isfinite(u) and u > 0):
        return None
    return EnVerdict(channel, -residual_mean / u, residual_mean, u_meas, um, known)


class WindowEn:
    """The residual windows' E_n: the model's samples of the measure phase kept (for a window's
    model mean) until its window has closed."""

    def __init__(self, budgets: Mapping[str, Budget], u_model_of: UModelOf) -> None:
        self.budgets = {ch: b for ch, b in budgets.items() if ch in JUDGED}
        self.u_model_of = u_model_of
        self._model: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._from = math.inf  # model samples before this are not kept (none outside a measure)

    def begin(self, t_from: float = math.inf) -> None:
        """A step begins (t_from = inf: nothing kept) or its measure phase does at t_from."""
        self._model, self._from = {}, t_from

    def model_blocks(self, blocks: list[Block]) -> None:
        """The twin's model blocks of the step being measured."""
        for b in blocks:
            if b.channel in self.budgets and b.t_s.size:
                ok = b.valid & np.isfinite(b.value) & (b.t_s >= self._from)
                self._model.setdefault(b.channel, []).append((b.t_s[ok], b.value[ok]))

    def judge(self, row: dict[str, float], step: int, t0: float, t1: float) -> list[EnVerdict]:
        """Each channel's E_n over the window [t0, t1) (added to its row as `<ch>_En`); the
        model's samples before t1 are let go."""
        u_model = self.u_model_of(step)
        out: list[EnVerdict] = []
        for ch, budget in self.budgets.items():
            parts = self._model.get(ch)
            if not parts or f"{ch}_mean" not in row:
                continue
            t = np.concatenate([p[0] for p in parts])
            v = np.concatenate([p[1] for p in parts])
            sel = (t >= t0) & (t < t1)
            self._model[ch] = [(t[t >= t1], v[t >= t1])]
            if not sel.any():
                continue
            um = None if u_model is None else u_model.get(ch)
            e = window_en(ch, row[f"{ch}_mean"], float(np.mean(v[sel])), budget, um)
            if e is not None:
                row[f"{ch}_En"] = e.en
                out.append(e)
        if out:
            row["U_model_known"] = float(all(e.u_model_known for e in out))
        return out


class _Bands(Protocol):
    """What beyond_limits reads of the protocol's `residuals` (rig.protocol.schema.Residuals)."""

    @property
    def window_cycles(self) -> int: ...
    @property
    def abort(self) -> _Band: ...
    @property
    def warn(self) -> _Band: ...


class _Band(Protocol):
    @property
    def en(self) -> float | None: ...


def beyond_limits(
    verdicts: list[EnVerdict], cfg: _Bands, units: Mapping[str, str]
) -> list[tuple[str, EnVerdict, float, str]]:
    """A window's E_n against residuals.abort.en, then warn.en: (level, the first channel's
    verdict beyond the limit, the limit, the message) for each level a channel is beyond."""
    out = []
    for level, band in (("abort", cfg.abort), ("warn", cfg.warn)):
        lim = band.en
        e = next((e for e in verdicts if lim is not None and abs(e.en) > lim), None)
        if e is not None and lim is not None:
            line = e.line(units.get(e.channel, ""))
            msg = f"{line} over {cfg.window_cycles} cycles beyond the {level} limit |E_n| {lim:g}"
            out.append((level, e, lim, msg))
    return out
