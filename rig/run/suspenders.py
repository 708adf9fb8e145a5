"""The protocol's suspenders, one class per rule (as bluesky's suspenders.py): what each watches,
when it holds, and how `rig check` describes it. A new condition is one class here, listed in
RULES, and its fields in rig.protocol.suspend_schema.Suspend.

Every rule sees everything the runner observes (`Seen`: the measured blocks, the silence check at
each poll, an instrument's event, a residual warning of the listener, the step's re-run) and
ignores what it does not judge; it reports to the `Board` (rig.run.suspend.Conditions): a level
condition set while it holds and cleared when it stops (`set`), or an instant event (`event`).
The operator's pause is not a rule: the terminal's keys drive it (rig.run.suspend).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from drivers.bench.riglike import RigEvent
from drivers.core.blocks import Block
from model.units import MPA_TO_PA
from rig.run.safety import silence_s

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from rig.run.acquisition import Acquisition
    from rig.protocol.limits import LimitsInForce
    from rig.protocol.plan import Step
    from rig.protocol.suspend_schema import Suspend

__all__ = [
    "RULES", "Board", "Checked", "EmcyWarning", "Measured", "Rule", "RuleClass", "ReRun",
    "ResidualHeld", "RigEventSeen", "Seen", "SensorSilent", "AccumulatorBand", "WarningSeen",
    "P_ACC_SAMPLES",
]  # fmt: skip

#: the accumulator's band is judged on the mean of this many p_acc samples in a row (5 ms at
#: the 1 kHz SYNC: a 2 kPa sensor noise becomes 0.9 kPa)
P_ACC_SAMPLES = 5


# ------------------------------------------------------------------- what a rule sees
@dataclass(frozen=True)
class Measured:
    """A poll's blocks, during `step` (None: between steps)."""

    blocks: Iterable[Block]
    step: Step | None


@dataclass(frozen=True)
class Checked:
    """A poll's silence check, judged at rig time `ref` (the newest sample's)."""

    acq: Acquisition
    ref: float


@dataclass(frozen=True)
class RigEventSeen:
    event: RigEvent


@dataclass(frozen=True)
class WarningSeen:
    """A residual warning at the end of its window (period_s long, of `step`'s measurement)."""

    t_window_end: float
    step: int
    period_s: float


@dataclass(frozen=True)
class ReRun:
    """The suspended step is re-run: what counted towards a condition counts afresh."""


Seen = Measured | Checked | RigEventSeen | WarningSeen | ReRun


class Board(Protocol):
    """Where a rule reports (rig.run.suspend.Conditions)."""

    def set(self, kind: str, on: bool, cause: str, t: float) -> None: ...
    def event(self, kind: str, cause: str, t: float) -> None: ...
    def holds(self, kind: str) -> bool: ...


class Rule(Protocol):
    def observe(self, seen: Seen, board: Board) -> None: ...


class RuleClass(Protocol):
    """A rule's class: built from the suspend block (None: the block turns it off), and its
    phrases for `rig check` ([] when off)."""

    def __call__(self, cfg: Suspend, limits: LimitsInForce, config: RigConfig) -> Rule: ...
    def enabled(self, cfg: Suspend) -> bool: ...
    def describe(self, cfg: Suspend, sensor_timeout_s: float) -> list[str]: ...


# ------------------------------------------------------------------------------ rules
class AccumulatorBand:
    """p_acc outside [p_acc_min_mpa, p_acc_max_mpa] and/or more than p_acc_tolerance_pct off the
    step's accumulator_mpa: the mean of every P_ACC_SAMPLES valid samples in a row (a moving
    mean, blocks joined: one noisy sample does not decide, a block's bounds do not either)."""

    kind = "p_acc"

    def __init__(self, cfg: Suspend, limits: LimitsInForce, config: RigConfig) -> None:
        self.cfg = cfg
        self._last: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))  # the last few

    @staticmethod
    def enabled(cfg: Suspend) -> bool:
        return (
            cfg.p_acc_min_mpa is not None
            or cfg.p_acc_max_mpa is not None
            or cfg.p_acc_tolerance_pct is not None
        )

    @staticmethod
    def describe(cfg: Suspend, sensor_timeout_s: float) -> list[str]:
        out = []
        lo, hi = cfg.p_acc_min_mpa, cfg.p_acc_max_mpa
        if lo is not None or hi is not None:
            out.append(
                f"the accumulator outside [{lo if lo is not None else 0:g}, "
                f"{hi if hi is not None else math.inf:g}] MPa"
            )
        if cfg.p_acc_tolerance_pct is not None:
            out.append(f"the accumulator more than {cfg.p_acc_tolerance_pct:g} % off the step's")
        return out

    def band(self, step: Step | None) -> tuple[float, float] | None:
        """The band in force (MPa), or None: none."""
        lo, hi = self.cfg.p_acc_min_mpa, self.cfg.p_acc_max_mpa
        tol = self.cfg.p_acc_tolerance_pct
        if tol is not None and step is not None:
            a = step.accumulator_pa / MPA_TO_PA
            lo = max(lo, a * (1 - tol / 100)) if lo is not None else a * (1 - tol / 100)
            hi = min(hi, a * (1 + tol / 100)) if hi is not None else a * (1 + tol / 100)
        if lo is None and hi is None:
            return None
        return (lo if lo is not None else -math.inf, hi if hi is not None else math.inf)

    def observe(self, seen: Seen, board: Board) -> None:
        if not isinstance(seen, Measured):
            return
        band = self.band(seen.step)
        parts = [b for b in seen.blocks if b.channel == "p_acc" and len(b.t_s)]
        if band is None or not parts:
            return
        t = np.concatenate([self._last[0]] + [b.t_s[b.valid.astype(bool)] for b in parts])
        v = np.concatenate([self._last[1]] + [b.value[b.valid.astype(bool)] for b in parts])
        ok = np.isfinite(v)
        t, v = t[ok], v[ok] / MPA_TO_PA
        w = P_ACC_SAMPLES
        self._last = (t[-(w - 1) :], v[-(w - 1) :] * MPA_TO_PA)
        if t.size < w:
            return
        mean = np.convolve(v, np.ones(w) / w, mode="valid")  # mean[k]: v[k:k + w], at t[k + w-1]
        tm = t[w - 1 :]
        lo, hi = band
        out = (mean < lo) | (mean > hi)
        shown = f"[{max(lo, 0):.4g}, {hi:.4g}]"
        if not board.holds(self.kind) and out.any():
            k = int(np.argmax(out))
            board.set(
                self.kind, True, f"p_acc = {mean[k]:.4g} MPa outside {shown} MPa", float(tm[k])
            )
        if board.holds(self.kind) and not out[-1]:  # clear since its last sample out
            k = int(np.flatnonzero(out)[-1]) + 1 if out.any() else 0
            board.set(self.kind, False, "", float(tm[k]))


class ResidualHeld:
    """The twin's residual warning held for `residual_windows` windows in a row (each a period
    after the one before, in one step; several channels' warnings of one window count once)."""

    kind = "residual"

    def __init__(self, cfg: Suspend, limits: LimitsInForce, config: RigConfig) -> None:
        assert cfg.residual_windows is not None
        self.n = cfg.residual_windows
        self._run = 0  # residual windows in a row with a warning
        self._last_warned = (-1, -math.inf)  # the last one: (step, its window's end)

    @staticmethod
    def enabled(cfg: Suspend) -> bool:
        return cfg.residual_windows is not None

    @staticmethod
    def describe(cfg: Suspend, sensor_timeout_s: float) -> list[str]:
        n = cfg.residual_windows
        return [] if n is None else [f"the residual warning for {n} windows in a row"]

    def observe(self, seen: Seen, board: Board) -> None:
        if isinstance(seen, ReRun):
            self._run, self._last_warned = 0, (-1, -math.inf)
            return
        if not isinstance(seen, WarningSeen):
            return
        t, step = round(float(seen.t_window_end), 9), seen.step
        if (step, t) == self._last_warned:
            return
        step0, t0 = self._last_warned
        p = seen.period_s
        in_row = step == step0 and abs(t - t0 - p) <= 1e-6 + 1e-6 * p
        self._run = self._run + 1 if in_row else 1
        self._last_warned = (step, t)
        if self._run >= self.n:
            self._run = 0
            board.event(self.kind, f"residual warning held for {self.n} windows", t)


class SensorSilent:
    """A channel quiet for its share (sensor_silent_s of sensor_timeout_s, default half) of its
    trip time (the trip itself is rig.run.safety's)."""

    kind = "sensor_silent"

    def __init__(self, cfg: Suspend, limits: LimitsInForce, config: RigConfig) -> None:
        self.limits, self.config = limits, config
        timeout = limits.sensor_timeout_s
        silent_s = cfg.sensor_silent_s if cfg.sensor_silent_s is not None else timeout / 2
        self.share = min(silent_s / timeout, 1.0) if timeout > 0 else 1.0

    @staticmethod
    def enabled(cfg: Suspend) -> bool:
        return cfg.sensor_silent

    @staticmethod
    def describe(cfg: Suspend, sensor_timeout_s: float) -> list[str]:
        if not cfg.sensor_silent:
            return []
        t = cfg.sensor_silent_s if cfg.sensor_silent_s is not None else sensor_timeout_s / 2
        return [f"a channel silent {t:g} s (of its {sensor_timeout_s:g} s trip time)"]

    def observe(self, seen: Seen, board: Board) -> None:
        if not isinstance(seen, Checked) or not math.isfinite(seen.ref):
            return
        acq, ref = seen.acq, seen.ref
        worst: tuple[float, str, float] | None = None
        for c in acq.channels.values():
            last = c.last_valid_t if c.kind else max(c.last_t, acq.t_start)
            limit = silence_s(c.name, self.limits, self.config) * self.share
            if ref - last > limit and (worst is None or last < worst[0]):
                worst = (last, c.name, limit)
        if worst is None:
            board.set(self.kind, False, "", ref)
            return
        last, name, limit = worst
        board.set(self.kind, True, f"{name} silent for more than {limit:.3g} s", last + limit)


class EmcyWarning:
    """An EMCY of a CAN node whose code the rig file makes a warning (channels.<ch>.emcy)."""

    kind = "emcy"

    def __init__(self, cfg: Suspend, limits: LimitsInForce, config: RigConfig) -> None:
        pass

    @staticmethod
    def enabled(cfg: Suspend) -> bool:
        return cfg.emcy

    @staticmethod
    def describe(cfg: Suspend, sensor_timeout_s: float) -> list[str]:
        return ["an EMCY warning (rig file: channels.<ch>.emcy: warn)"] if cfg.emcy else []

    def observe(self, seen: Seen, board: Board) -> None:
        if isinstance(seen, RigEventSeen):
            ev = seen.event
            if ev.kind == "emcy" and ev.effect == "warn":
                board.event(self.kind, f"EMCY warning: {ev.message}", ev.t_s)


#: every rule, in the order `rig check` describes them
RULES: tuple[RuleClass, ...] = (AccumulatorBand, ResidualHeld, SensorSilent, EmcyWarning)


def describe(s: Suspend, sensor_timeout_s: float) -> list[str]:
    """What suspends and how, for `rig check` and `rig run` (two lines)."""
    conds = [phrase for rule in RULES for phrase in rule.describe(s, sensor_timeout_s)]
    if s.operator:
        conds.append("the operator's pause (key p, rig pause)")
    hold = "output off" if s.hold == "output_off" else "at hold_frequency_hz/hold_vpp_v"
    d = s.hold_drive(math.nan)
    if d is not None:
        f = "the step's frequency" if math.isnan(d[0]) else f"{d[0]:g} Hz"
        hold = f"at {f}, {d[1]:g} Vpp, bias {d[2]:g} V"
    return [
        "suspend: " + ("; ".join(conds) if conds else "nothing (operator: false)"),
        f"         the drive held {hold}; resume {s.resume_after_s:g} s after it is clear "
        f"(the step re-run from its settle); abort after {s.max_suspend_s:g} s "
        f"suspended or {s.max_suspensions} suspensions of a step",
    ]
